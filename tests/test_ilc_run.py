"""Offline ILC end to end on the dynamic robot model (identified models, noisy measurements,
non-repeatable world noise): the acceptance figures of the milling, elastic-robot and
path-accuracy papers, each against a reference computed without the ILC (the uncorrected
run, the error the resolvers and force sensor cannot see, the cut simulator's field)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cam.cutsim import simulate_cut
from cam.part import load_part
from cam.plan import plan_tool_path
from compensation.sim import (
    ilc_setup,
    load_world,
    measure,
    run_method,
    tool_jacobians,
    write_ilc,
)
from robotprog.cell import load_cell
from robotprog.dynamics import execute_dynamic, modes, tcp_frame
from robotprog.execution import execute
from robotprog.export import read_joint_csv
from robotprog.ik import solve_path
from robotprog.program import RobotProgram, build_program
from tests.conftest import ROOT

PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
WORLD = ROOT / "samples" / "worlds" / "default.toml"


@pytest.fixture(scope="module")
def blade():
    cell = load_cell(CELL)
    part = load_part(PART)
    world = load_world(WORLD, part)
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    return part, world, build_program(cell, cl, solve_path(cell, cl.tip, cl.axis))


def _head(prog: RobotProgram, duration: float, speed: float = 1.0) -> RobotProgram:
    """The program's first ``duration`` s, run ``speed`` times faster (resampled at the
    cell's cycle)."""
    k = int(np.searchsorted(prog.t, duration)) + 1
    p = RobotProgram(
        prog.t[:k] / speed, prog.q[:k], prog.feed[:k] * speed, prog.cl_index[:k], prog.cell, prog.cl
    )
    return p if speed == 1.0 else p.resample(prog.cell.cycle)


def _offset(setup, program, k: int) -> np.ndarray:
    """(N, 3) mm: the error of run k that neither the resolvers nor the wrist force sensor
    see, in closed form: the world's effects on a perfectly rigid, perfectly tracking arm
    (kinematic errors, thermal drift, spindle tilt, tool bending, the run's repeatability
    draw), r - tip."""
    ex = execute(program, setup.part, setup.effects(k), arm=lambda ctx: ctx.T_part_tool)
    return program.tcp_path()[:, :3, 3] - ex.T_part_tool[:, :3, 3]


@pytest.fixture(scope="module")
def armside(blade):
    part, world, prog = blade
    head = _head(prog, 1.6)  # the cutter enters the material at about 0.7 s
    setup = ilc_setup(head, part, world)
    return setup, run_method(setup, "armside", 3)


@pytest.mark.slow
def test_armside_ilc_removes_85_percent_of_the_error_within_3_iterations(armside):
    setup, run = armside
    e0 = run.errors_true[0]
    # Reference: the uncorrected program's error in the same world, run on its own.
    ref = measure(setup, setup.program, 99).e_true
    rms = lambda e: np.sqrt(np.mean(np.sum(e**2, axis=1)))  # noqa: E731
    assert rms(ref) > 0.2 and abs(rms(ref) - rms(e0)) < 0.1 * rms(ref)
    assert run.result.ok, run.result.message
    assert len(run.errors_true) <= 4  # within 3 iterations
    best = run.errors_true[run.result.best]
    assert rms(best) <= 0.15 * rms(ref), run.true_rms  # the paper: about 85 % less
    # The measured error (tracker noise included) falls alike, most in the first step.
    h = run.result.rms
    assert h[1] < 0.3 * h[0] and h[run.result.best] <= 0.15 * h[0]


@pytest.mark.slow
def test_armside_corrected_program_cuts_a_better_surface(armside):
    setup, run = armside
    part = setup.part

    def machined(program):
        ex = execute_dynamic(program, part, setup.effects(50), params=setup.params)
        T = ex.T_part_tool
        return simulate_cut(part.surface, T[:, :3, 3], -T[:, :3, 2], ex.radius,
                            part.tool.flute_length, grid=(120, 12),
                            allowance=part.cutting.radial_depth)  # fmt: skip

    before, after = machined(run.nominal), machined(run.program)
    both = before.cut & after.cut
    assert both.sum() > 50  # the segment machines a strip of the blade
    e0, e1 = np.abs(before.error[both]), np.abs(after.error[both])
    assert e1.mean() < 0.4 * e0.mean(), (e0.mean(), e1.mean())
    assert np.percentile(e1, 90) < np.percentile(e0, 90)


@pytest.mark.slow
def test_force_ilc_halves_the_dynamic_error_and_leaves_the_offset(blade):
    part, world, prog = blade
    head = _head(prog, 3.0, speed=2.0)  # twice the feed: a dynamic error worth learning
    setup = ilc_setup(head, part, world)
    run = run_method(setup, "force", 2)
    k = run.result.best
    assert k >= 1
    # What the force ILC sees (resolvers + G_K f) falls, as the law promises.
    assert run.result.rms[k] < 0.3 * run.result.rms[0]
    # The dynamic part: the true error less what it cannot see (closed form per run).
    dyn = [np.sqrt(np.mean(np.sum((e - _offset(setup, head, i)) ** 2, axis=1)))
           for i, e in enumerate(run.errors_true)]  # fmt: skip
    assert dyn[k] <= 0.5 * dyn[0], dyn
    # The constant offset stays: the mean error converges to the unseen offset's mean
    # (closed-form limit of r - y_r - G_K f -> 0), far from zero.
    off = _offset(setup, head, k).mean(axis=0)
    mean = run.errors_true[k].mean(axis=0)
    assert np.linalg.norm(off) > 0.3
    assert np.linalg.norm(mean - off) < 0.1 * np.linalg.norm(off), (mean, off)


@pytest.fixture(scope="module")
def fast_moves(blade):
    """In air at the middle of the blade path: three 5 mm minimum-jerk moves in 0.12 s
    and back, one per axis, 1.2 s at the controller cycle (the seam-tracking case)."""
    cell = blade[2].cell
    q0 = blade[2].q[len(blade[2]) // 2]
    t = np.arange(0.0, 1.2 + 1e-9, cell.cycle)

    def mj(t0, A, T=0.12):
        s = np.clip((t - t0) / T, 0, 1)
        return A * (10 * s**3 - 15 * s**4 + 6 * s**5)

    p = np.column_stack([mj(0.15, 5) - mj(0.6, 5), mj(0.35, 5) - mj(0.8, 5),
                         mj(0.25, 2.5) - mj(0.7, 2.5)])  # fmt: skip
    J = tool_jacobians(cell, q0[None])[0]
    dq = np.linalg.solve(J, np.hstack([p, 0 * p]).T).T
    z = np.zeros(t.size)
    return RobotProgram(t, q0 + dq, z, z, cell)


@pytest.fixture(scope="module")
def norm_optimal_above(fast_moves):
    setup = ilc_setup(fast_moves, sigma=0.009, seed=5)
    return setup, run_method(setup, "norm-optimal", 3, q_cutoff_hz=40.0)


@pytest.mark.slow
def test_norm_optimal_converges_with_q_above_the_first_elastic_mode(norm_optimal_above):
    setup, above = norm_optimal_above
    cell = setup.cell
    m = modes(cell.robot, setup.program.q[0], setup.params, T_flange_tcp=tcp_frame(cell))
    elastic = m.elastic_hz
    assert 10.0 < elastic < 40.0  # the two cut-offs straddle it
    below = run_method(setup, "norm-optimal", 3, q_cutoff_hz=10.0, identified=above.identified)
    assert below.identified["local ARX models"] is above.identified["local ARX models"]
    assert above.true_max[0] >= 0.5  # the uncorrected path misses by half a mm or more
    assert np.all(np.diff(above.true_rms) < 0), above.true_rms  # monotone
    assert np.all(np.diff(above.result.rms) < 0)
    assert above.true_max[-1] < 0.1, above.true_max
    # sigma_max(Q (I - L G^)) on the identified model is reported; a mirror-padded Q has a
    # norm slightly above 1 at the record's ends, so it need not be below 1 here.
    conv = above.models["convergence_factor"]
    assert conv["method"] == "lanczos" and 0.0 < conv["sigma_max"] < 1.5
    # Q below the resonance cannot learn the error near it: it stays higher.
    assert below.true_max[-1] > 0.1 and below.true_max[-1] > 3 * above.true_max[-1]


@pytest.mark.slow
def test_els_ilc_reaches_its_low_error_within_3_iterations(blade):
    part, world, prog = blade
    head = _head(prog, 1.6)
    setup = ilc_setup(head, part, world)
    run = run_method(setup, "els", 5)
    rms = run.true_rms
    assert run.result.ok, run.result.message
    assert rms[3] < 0.15 * rms[0], rms  # the kinematic offset and most of the rest gone
    assert rms[3] < 1.25 * rms.min(), rms  # later iterations add little
    # The law's own quantity, the joint error from the 6-D tracker, falls alike.
    assert run.result.rms[3] < 0.3 * run.result.rms[0]


@pytest.mark.slow
def test_divergence_stops_and_keeps_the_best_program(norm_optimal_above):
    # A norm-optimal step four times the model's inverse overshoots: the error grows and
    # the run stops with the uncorrected program as the best one.
    setup, above = norm_optimal_above
    fast_moves = setup.program
    import compensation.sim.ilc as ir

    real = ir.ilclaw.norm_optimal

    def overshooting(blocks, V=1.0, W=0.5):
        no = real(blocks, V=V, W=1e-4)

        class Wrapped:
            def update(self, u, e, q=None):
                return no.update(u, 4.0 * e, q)

            def __getattr__(self, name):  # the rest (sizes, solves) as the real law's
                return getattr(no, name)

        return Wrapped()

    ir.ilclaw.norm_optimal = overshooting
    try:
        run = run_method(setup, "norm-optimal", 4, identified=above.identified)
    finally:
        ir.ilclaw.norm_optimal = real
    assert str(run.result.status) == "DIVERGED"
    assert "stopped and kept the best input" in run.result.message
    assert run.result.best == 0
    np.testing.assert_allclose(run.program.q, fast_moves.q, atol=1e-12)


@pytest.mark.slow
def test_files(armside, tmp_path):
    _setup, run = armside
    files = write_ilc(run, tmp_path / "lib", "blade")
    names = {f.name for f in files}
    assert {"ilc.json", "ilc.csv", "ilc.png", "joints.csv", "blade.src", "blade.mod"} <= names
    summary = json.loads((tmp_path / "lib" / "ilc.json").read_text())
    assert len(summary["iterations"]) == len(run.result.history)
    back = read_joint_csv(tmp_path / "lib" / "joints.csv")
    np.testing.assert_allclose(np.radians(back.q_deg), run.program.q, atol=1e-7)
    rows = (tmp_path / "lib" / "ilc.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,rms_mm,max_mm,rms_x_mm")
    assert len(rows) == 1 + len(run.result.history)


@pytest.mark.slow
def test_cli_ilc(tmp_path):
    from compensation.cli import main

    out = tmp_path / "cli"
    res = CliRunner().invoke(
        main,
        ["ilc", str(PART), "--cell", str(CELL), "--world", str(WORLD), "--method", "armside",
         "--iterations", "1", "--duration", "0.6", "-o", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "armside ILC of xiong2020-blade" in res.output
    folder = out / "xiong2020-blade" / "ilc-armside"
    assert (folder / "ilc.png").stat().st_size > 1000
    table = json.loads((folder / "ilc.json").read_text())["iterations"]
    assert table[-1]["true_rms_mm"] < table[0]["true_rms_mm"]
