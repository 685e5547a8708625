"""Quasi-static execution: effects composed along a program, deflection/engagement coupling."""

from __future__ import annotations

import numpy as np
import pytest

from cam.cutsim import simulate_cut
from cam.part import load_part
from cam.plan import plan_tool_path
from compensation.effects import (
    CuttingForce,
    JointCompliance,
    SpindleRunout,
    ThermalDrift,
    ToolBending,
    ToolWear,
)
from robotprog.cell import load_cell
from robotprog.execution import History, execute, thermal_state
from robotprog.ik import solve_path
from robotprog.program import build_program
from tests.conftest import ROOT

# Synthetic joint compliances (rad per N m) of a heavy robot: no sample robot has a sourced
# value, so these only exercise the physics.
C = {f"c{i + 1}": v for i, v in enumerate([3e-7, 3e-7, 5e-7, 2e-6, 2e-6, 3e-6])}


@pytest.fixture(scope="module")
def setup():
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    cell = load_cell(ROOT / "samples" / "cells" / "kr210-flank.toml")
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    prog = build_program(cell, cl, solve_path(cell, cl.tip, cl.axis)).resample(0.02)
    return part, prog


def test_no_effects_is_the_nominal_path(setup):
    part, prog = setup
    run = execute(prog, part, [])
    np.testing.assert_allclose(run.T_part_tool, prog.tcp_path(), atol=0)
    np.testing.assert_allclose(run.radius, part.tool.radius)
    assert run.converged and not run.wrench.any()


def test_force_and_compliance_deflect_away_from_the_material(setup):
    part, prog = setup
    effects = [
        CuttingForce.from_material(part.material),
        JointCompliance(**C),
        ToolBending(scale=1.0),
    ]
    run = execute(prog, part, effects)
    assert run.converged and run.iterations >= 2
    eng = run.context.engagement
    cut = eng.radial_depth > 0
    nominal = part.cutting.radial_depth
    # Down milling pushes the cutter off the material, so it cuts less deep than planned.
    assert np.all(eng.radial_depth[cut] < nominal)
    dp = run.T_part_tool[:, :3, 3] - prog.tcp_path()[:, :3, 3]
    assert np.all(np.einsum("ni,ni->n", dp[cut], eng.material_dir[cut]) < 0)
    # The machined part keeps material where the cutter was pushed away: undercut.
    R, L = part.tool.radius, part.tool.flute_length
    res = simulate_cut(
        part.surface,
        run.T_part_tool[:, :3, 3],
        -run.T_part_tool[:, :3, 2],
        run.radius,
        L,
        grid=(40, 8),
        allowance=nominal,
    )
    inner = res.error.reshape(40, 8)[4:-4]
    assert np.mean(inner) > 0
    assert R == part.tool.radius


def test_deflection_scales_with_the_cutting_coefficients(setup):
    part, prog = setup
    base = CuttingForce.from_material(part.material)
    small = CuttingForce(**{k: 0.01 * v for k, v in base.values.items()})
    twice = CuttingForce(**{k: 0.02 * v for k, v in base.values.items()})
    # With tiny forces the coupling to the radial depth vanishes: linear in the forces.
    d1 = execute(prog, part, [small, JointCompliance(**C)])
    d2 = execute(prog, part, [twice, JointCompliance(**C)])
    n1 = d1.T_part_tool[:, :3, 3] - prog.tcp_path()[:, :3, 3]
    n2 = d2.T_part_tool[:, :3, 3] - prog.tcp_path()[:, :3, 3]
    # (up to the coupling: the radial depth moves by 1e-3 of itself here)
    np.testing.assert_allclose(n2, 2 * n1, rtol=0, atol=3e-3 * np.abs(n2).max())


def test_tool_geometry_and_drift_compose(setup):
    part, prog = setup
    run = execute(
        prog,
        part,
        [ToolWear(rate=0.05), SpindleRunout(runout=0.01), ThermalDrift(dz=0.02, tau=1.0)],
    )
    cut_len = run.context.cut_length
    np.testing.assert_allclose(run.radius, part.tool.radius + 0.01 - 0.05 * cut_len / 1000)
    along = np.einsum(
        "ni,ni->n", run.T_part_tool[:, :3, 3] - prog.tcp_path()[:, :3, 3], prog.tcp_path()[:, :3, 2]
    )
    np.testing.assert_allclose(along, 0.02 * (1 - np.exp(-prog.t)), atol=1e-12)


def test_unknown_stage_is_refused(setup):
    part, prog = setup

    class Odd:
        stage = "coolant"

    with pytest.raises(ValueError, match="unknown stage"):
        execute(prog, part, [Odd()])


def _integrated_state(times, tau, on):
    """x(times) of dx/dt = (u - x) / tau by scipy's ODE solver, u = on(t) in {0, 1}."""
    from scipy.integrate import solve_ivp

    sol = solve_ivp(
        lambda t, x: (on(t) - x) / tau,
        (times[0], times[-1]),
        [0.0],
        t_eval=times,
        max_step=0.05,
        rtol=1e-10,
        atol=1e-12,
    )
    return sol.y[0]


@pytest.mark.parametrize("heating", [True, False])
def test_thermal_state_matches_integrating_heat_over_cuts_and_pauses(heating):
    # Two earlier cuts (-30..-20 s and -12..-8 s), then this run from t = 0 heating or not.
    running = ((-30.0, -20.0), (-12.0, -8.0))
    tau = 7.0

    def on(t):
        return float(any(a <= t < b for a, b in running) or (heating and t >= 0))

    grid = np.linspace(-40.0, 15.0, 2201)
    ref = _integrated_state(grid, tau, on)
    t = grid[grid >= 0]
    x, dx = thermal_state(t, tau, History(running, heating=heating))
    np.testing.assert_allclose(x, ref[grid >= 0], atol=2e-6)
    # A cold start is the plain warm-up curve.
    np.testing.assert_allclose(thermal_state(t, tau, None)[0], 1 - np.exp(-t / tau))
    # The derivative in tau against central differences.
    h = 1e-5
    fd = (
        thermal_state(t, tau + h, History(running, heating=heating))[0]
        - thermal_state(t, tau - h, History(running, heating=heating))[0]
    ) / (2 * h)
    np.testing.assert_allclose(dx, fd, atol=1e-8)


def test_history_refuses_intervals_after_the_run_or_out_of_order():
    with pytest.raises(ValueError, match="ordered intervals"):
        History(((-5.0, 1.0),))
    with pytest.raises(ValueError, match="ordered intervals"):
        History(((-5.0, -4.0), (-9.0, -8.0)))
    with pytest.raises(ValueError, match="cut_length"):
        History(cut_length=-1.0)


def test_an_earlier_cut_length_wears_the_tool_on(setup):
    part, prog = setup
    wear = ToolWear(rate=0.05)
    fresh = execute(prog, part, [wear])
    worn = execute(prog, part, [wear], history=History(cut_length=2000.0))
    # 2 m more of cut at 0.05 mm/m: 0.1 mm less radius everywhere.
    np.testing.assert_allclose(fresh.radius - worn.radius, 0.1, atol=1e-12)


def test_a_recut_meets_the_material_the_earlier_cut_left(setup):
    # The stock a recut starts from sets its commanded depth: an earlier cut that left
    # 0.3 mm everywhere gives the part file's engagement, one that left 0.5 mm one 0.2 mm
    # deeper on every cutting sample, and the deeper cut pushes the cutter off further.
    import dataclasses

    from robotprog.execution import nominal_engagement

    part, prog = setup
    fresh = simulate_cut(
        part.surface,
        np.array([[1e4, 0, 0]]),
        np.array([[0, 0, 1.0]]),
        5.0,
        22.0,
        grid=(40, 7),
        allowance=0.3,
    )
    left = dataclasses.replace(fresh, error=np.full_like(fresh.error, 0.5))
    e0, e3, e5 = (nominal_engagement(prog, part, s) for s in (None, fresh, left))
    cutting = np.isfinite(e0.commanded_depth)
    np.testing.assert_allclose(e3.commanded_depth[cutting], e0.commanded_depth[cutting])
    np.testing.assert_allclose(e5.commanded_depth[cutting] - e0.commanded_depth[cutting], 0.2)
    effects = [CuttingForce.from_material(part.material), JointCompliance(**C)]
    d3 = execute(prog, part, effects, stock=fresh).wrench[:, :3]
    d5 = execute(prog, part, effects, stock=left).wrench[:, :3]
    assert (
        np.linalg.norm(d5[cutting], axis=1).mean()
        > 1.3 * np.linalg.norm(d3[cutting], axis=1).mean()
    )
