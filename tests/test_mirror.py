"""Mirror compensation and the closed loop in simulation."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from cam.distance import signed_distance
from cam.part import load_part
from cam.plan import plan_tool_path
from compensation.mirror import (
    CompensationWarning,
    compensate_path,
    compensate_with_response,
    envelope_offset,
    mirror_points,
    response_gain,
)
from compensation.sim import FEATURE_POINTS, closed_loop, load_world
from robotprog.cell import load_cell
from robotprog.ik import same_configuration, solve_path
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"
CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
WORLD = ROOT / "samples" / "worlds" / "default.toml"


def _field(u, v):
    return -0.2 + 0.1 * u - 0.05 * v**2  # mm, smooth, mostly gouge


def test_mirror_points_are_the_reflection_of_the_measured_surface(sample_part):
    rng = np.random.default_rng(4)
    u, v = rng.uniform(0.05, 0.95, 200), rng.uniform(0.05, 0.95, 200)
    pm = mirror_points(sample_part.surface, _field, u, v)
    # Independent: the paper's p_m = p_hat - 2 d(p_hat, S) n with the foot point found by
    # the signed-distance solver, p_hat the point of the systematic surface.
    S = sample_part.surface
    p_hat = S.evaluate(u, v) + _field(u, v)[:, None] * S.normals(u, v)
    fp = signed_distance(sample_part.surface, p_hat)
    ref = p_hat - 2 * fp.signed[:, None] * fp.normal
    np.testing.assert_allclose(pm, ref, atol=1e-8)


def test_compensated_envelope_moves_by_minus_the_field():
    part = load_part(XIONG)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CompensationWarning)
        comp = compensate_path(part, _field, nominal)
    c = comp.path.check
    U, V = np.meshgrid(c.u, c.v, indexing="ij")
    want = -_field(U.ravel(), V.ravel())
    # The cutter envelope is the offset of a ruled surface: it follows -e_s to within the
    # fit's minimax residual, and the predicted error after the recut is that residual.
    assert np.abs(c.error - want).max() < 0.02
    assert np.nanmax(np.abs(comp.predicted)) < 0.02
    np.testing.assert_allclose(comp.radial_depth, part.cutting.radial_depth - c.error)
    assert 0.0 < comp.radial_depth.min() and comp.radial_depth.max() < 0.5
    assert not comp.warnings
    # A 0.4 mm gouge asks for a path 0.4 mm out: deeper than the 0.3 mm stock allowance,
    # so the commanded radial depth goes negative, outside the paper's 0 to 0.5 mm.
    with pytest.warns(CompensationWarning, match="radial depth"):
        compensate_path(part, lambda u, v: np.full_like(u, -0.4), nominal)


def test_a_field_no_ruled_envelope_can_follow_is_reported():
    """A step of 0.2 mm across the flank height (v): a straight cutter cannot bend along
    its ruling, so only the step's straight-line part is mirrored (which the fit reaches),
    the compensation says so, and the predicted error keeps the rest (about 0.1 mm).
    Mirrored whole, the fit stalled about 0.1 mm from its targets."""
    part = load_part(XIONG)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    with pytest.warns(CompensationWarning, match="bends along the rulings by up to"):
        comp = compensate_path(part, lambda u, v: 0.1 * np.sign(v - 0.5), nominal)
    assert comp.path.fit.objective < 0.01
    p = comp.predicted[np.isfinite(comp.predicted)]
    assert 0.06 < np.abs(p).max() < 0.15


def test_compensation_is_relative_to_the_path_that_was_cut():
    """A compensation moves the envelope of the path that was cut: a zero measured error
    leaves a compensated path's envelope where it was (to the chordal tolerance), however
    far it is from the design, and a second field adds to the first. The entry and exit
    poses are carried along with the first and last cutting poses, not re-derived from the
    axis curves' end tangents."""
    part = load_part(XIONG)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CompensationWarning)
        first = compensate_path(part, _field, nominal)
        same = compensate_path(part, lambda u, v: np.zeros_like(u), first.path)
        more = compensate_path(part, lambda u, v: np.full_like(u, 0.05), first.path)
    c1, c0, c2 = first.path.check.error, same.path.check.error, more.path.check.error
    # Two chordal tolerances (1 um each) and what the refit leaves at its targets.
    assert np.abs(c0 - c1).max() < 0.002 + same.path.fit.objective
    np.testing.assert_allclose(c2 - c1, -0.05, atol=0.005)
    for lead, ref in ((0, 1), (-1, -2)):
        a, b = first.path.cl.axis, more.path.cl.axis
        turn = np.arccos(np.clip(a[ref] @ b[ref], -1, 1))
        assert np.arccos(np.clip(a[lead] @ b[lead], -1, 1)) <= turn + 1e-9
        d_ref = more.path.cl.tip[ref] - first.path.cl.tip[ref]
        d_lead = more.path.cl.tip[lead] - first.path.cl.tip[lead]
        assert np.linalg.norm(d_lead - d_ref) <= turn * 50 + 1e-6  # lead <= 50 mm away


def _linear_response(gain):
    """A cut whose error is gain x the envelope's offset plus a fixed field (mm): the
    closed form the model-based compensation must invert."""

    def response(path):
        return lambda u, v: gain * envelope_offset(path, u, v) + 0.02 * np.sin(3 * u)

    return response


@pytest.mark.slow
def test_model_gain_is_recovered_and_divides_the_mirror():
    """With a cut that gives back 40 % of every envelope change (gain 0.6), the gain is
    found from the probe, and the compensation divided by it leaves the predicted error
    near zero, where the plain mirror leaves 40 % of the field."""
    part = load_part(XIONG)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    resp = _linear_response(0.6)
    field = lambda u, v: 0.08 + 0.04 * u  # noqa: E731  (mm, undercut)
    np.testing.assert_allclose(response_gain(part, nominal, resp, field), 0.6, rtol=1e-9)
    mc = compensate_with_response(part, field, nominal, resp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CompensationWarning)
        plain = compensate_path(part, field, nominal)
    rng = np.random.default_rng(8)
    u, v = rng.uniform(0.05, 0.95, 300), rng.uniform(0.05, 0.95, 300)
    base = resp(nominal)(u, v)

    def after(path):  # measured error plus the cut's change, as the model has it
        return field(u, v) + resp(path)(u, v) - base

    assert np.abs(after(mc.compensated.path)).max() < 0.005
    np.testing.assert_allclose(after(plain.path), 0.4 * field(u, v), atol=0.005)
    # The reported prediction is that same closed form on the check grid.
    c = mc.compensated.path.check
    U, V = np.meshgrid(c.u, c.v, indexing="ij")
    want = field(U.ravel(), V.ravel()) + 0.6 * (c.error - nominal.check.error)
    np.testing.assert_allclose(mc.compensated.predicted, want, atol=1e-12)


def test_a_model_whose_cut_does_not_respond_is_refused():
    part = load_part(XIONG)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    with pytest.raises(ValueError, match="did not respond"):
        response_gain(part, nominal, lambda path: lambda u, v: np.full(np.shape(u), np.nan), _field)


def test_same_configuration_keeps_the_reference_rotation():
    part = load_part(XIONG)
    cell = load_cell(CELL)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    ik0 = solve_path(cell, nominal.cl.tip, nominal.cl.axis)
    phi, q0 = same_configuration(nominal.cl, ik0, nominal.cl)
    np.testing.assert_allclose(phi, np.unwrap(ik0.phi), atol=1e-12)
    again = solve_path(cell, nominal.cl.tip, nominal.cl.axis, phi=phi, q0=q0)
    np.testing.assert_allclose(again.q, ik0.q, atol=1e-6)


@pytest.mark.slow
def test_one_compensation_removes_most_of_the_default_worlds_error():
    """The acceptance of one iteration on the paper's part: mean |e| down by >= 85 % and
    max |e| by >= 75 % (the paper reached 52.5 % and 39.2 %), truth over the probed
    region, with every non-repeatable effect in place."""
    part = load_part(XIONG)
    world = load_world(WORLD, part)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = closed_loop(part, load_cell(CELL), world, iterations=1, floor_runs=0)
    before, after = res.iterations
    assert before.mean_abs == pytest.approx(0.3555, rel=0.10)
    assert after.mean_abs <= 0.15 * before.mean_abs
    assert after.max_abs <= 0.25 * before.max_abs
    # The measurement sees the same: it is what the compensation works from.
    assert after.measured_mean_abs <= 0.2 * before.measured_mean_abs
    assert before.features.shape == (len(FEATURE_POINTS),)


@pytest.mark.slow
def test_loop_cli_writes_the_iteration_table(tmp_path):
    from click.testing import CliRunner

    from compensation.cli import main

    res = CliRunner().invoke(
        main,
        [
            "loop",
            str(XIONG),
            "--cell",
            str(CELL),
            "--iterations",
            "1",
            "--floor-runs",
            "2",
            "--model",
            str(ROOT / "samples" / "models" / "load-tested.toml"),
            "-o",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "compensation scaled by model load-tested" in res.output
    out = tmp_path / "xiong2020-blade" / "loop"
    rows = (out / "loop.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,mean_abs_mm") and len(rows) == 3
    feats = (out / "feature_points.csv").read_text().splitlines()
    assert len(feats) == 1 + 15
    import json

    summary = json.loads((out / "loop.json").read_text())
    assert summary["floor_mm"] > 0 and len(summary["iterations"]) == 2
    # The blade's cut gives back about a tenth of an envelope change (the model's force
    # and compliance); the last cut is not compensated, so it has no gain.
    gains = [it["model_gain"] for it in summary["iterations"]]
    assert 0.8 < gains[0] < 0.97 and gains[1] is None
    assert f"{gains[0]:.3f}" in res.output
    assert (out / "loop.png").read_bytes()[:4] == b"\x89PNG"
    md = (out / "loop.md").read_text()
    assert md.count("\n| 0 |") == 1 and "![loop](loop.png)" in md and md.count("%") == 15


def test_frame_error_field_recovers_an_injected_rigid_error(default_cut):
    """Known truth: errors = true error + the signature of a known small rigid motion of
    the frame + white noise; the projection returns the rigid part to the noise's share."""
    from dataclasses import replace

    from compensation.sim import frame_error_field
    from metrology.report import measure

    sim = default_cut("xiong2020-blade")
    part = sim.part
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = measure(part, sim.points, max_patches=4)
    truth = sim.cut.error_at(np.column_stack([m.u, m.v]))
    n = part.surface.normals(m.u, m.v)
    v, w = np.array([0.004, -0.006, 0.003]), np.array([2e-5, -1e-5, 3e-5])  # mm, rad
    rigid = n @ v + np.einsum("ij,ij->i", np.cross(m.centres, n), np.tile(w, (len(n), 1)))
    noise = np.random.default_rng(5).normal(0, 0.015, len(n))
    got = frame_error_field(part, replace(m, error=truth + rigid + noise), truth)
    want = rigid[m.valid]
    # six coordinates fitted to ~170 points: the noise leaves about 0.015 sqrt(6/170) RMS
    assert np.sqrt(np.mean((got - want) ** 2)) < 3 * 0.015 * np.sqrt(6 / want.size)
    assert np.sqrt(np.mean(want**2)) > 0.005

    # The loop's frame-free tests on known truth (white noise 15 um): the frame's error as
    # the datum points' noise makes it (a draw of its covariance) is structure to the
    # plain Moran test but not to the frame-free one nor to the rigid z; six times that is
    # beyond the frame (rigid z); a wave along the cut is structure to both Moran tests,
    # and a broad bump, which the rigid signatures of the curved blade partly take in, is
    # found by the rigid z.
    from compensation.diagnose import datum_frame_covariance
    from compensation.sim import frame_free_tests, systematic_z

    rows = np.column_stack([n, np.cross(m.centres, n)])
    cov = datum_frame_covariance(part, m.points, m.T_part_tracker)
    frame = rows @ np.random.default_rng(8).multivariate_normal(np.zeros(6), cov)
    z_frame, rigid_z = frame_free_tests(part, replace(m, error=frame + noise))
    assert z_frame < 2.33 and rigid_z < 2.33
    z_frame, rigid_z = frame_free_tests(part, replace(m, error=6 * frame + noise))
    assert systematic_z(replace(m, error=6 * frame + noise)) >= 2.33
    assert z_frame < 2.33 and rigid_z >= 2.33
    wave = 0.02 * np.sin(4 * np.pi * m.u)
    z_frame, _ = frame_free_tests(part, replace(m, error=wave + noise))
    assert z_frame >= 2.33
    bump = 0.03 * np.exp(-(((m.u - 0.5) / 0.12) ** 2))
    z_frame, rigid_z = frame_free_tests(part, replace(m, error=bump + noise))
    assert max(z_frame, rigid_z) >= 2.33


def test_frame_free_tests_take_the_stated_path_wander_as_noise(default_cut):
    """Known truth: measured errors = a draw of the path wander a model states (15 um,
    0.5 s, on the times the nominal program cuts the points) + a draw of the frame's error
    + white noise. On the 15 mm blade the wander moves the part almost rigidly: read as
    error it fails the rigid z; stated as noise it does not, while a larger rigid error
    is still found."""
    from dataclasses import replace

    from compensation.diagnose import datum_frame_covariance, predict, wander_noise
    from compensation.model import build_effects, load_model
    from compensation.sim import CutNoise, frame_free_tests
    from metrology.report import measure
    from robotprog.program import nominal_program

    sim = default_cut("xiong2020-blade")
    part, cell = sim.part, load_cell(CELL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = measure(part, sim.points, max_patches=4)
    model = load_model(ROOT / "samples" / "models" / "nominal.toml")
    run = predict(part, nominal_program(part, cell), build_effects(model, part, cell)).execution
    ok = m.valid
    n = part.surface.normals(m.u, m.v)
    x_s = part.surface.evaluate(m.u[ok], m.v[ok])
    wander = CutNoise(run, (0.015, 0.5))
    _, P = wander_noise(part, m, run, wander.path, x_s, n[ok])
    rng = np.random.default_rng(12)
    path = np.zeros(len(n))
    path[ok] = P @ rng.normal(size=P.shape[1])
    rows = np.column_stack([n, np.cross(m.centres, n)])
    cov = datum_frame_covariance(part, m.points, m.T_part_tracker)
    frame = rows @ rng.multivariate_normal(np.zeros(6), cov)
    noise = rng.normal(0, 0.01, len(n))
    e = path + frame + noise
    assert frame_free_tests(part, replace(m, error=e))[1] >= 2.33
    z_frame, rigid_z = frame_free_tests(part, replace(m, error=e), wander)
    assert z_frame < 2.33 and rigid_z < 2.33
    # On one part a rigid error is told from the wander only where it is larger than the
    # wander's own rigid part: 2.5 times that is found.
    X = rows[ok]
    rigid_rms = lambda y: np.sqrt(np.mean((X @ np.linalg.lstsq(X, y[ok])[0]) ** 2))  # noqa: E731
    big = frame * 2.5 * rigid_rms(path) / rigid_rms(frame)
    assert frame_free_tests(part, replace(m, error=e + big), wander)[1] >= 2.33


@pytest.mark.slow
def test_loop_cuts_the_program_that_program_fn_returns():
    """The hook for an ILC- or tracker-corrected program: the loop cuts what program_fn
    returns. A 0.2 mrad turn of joint 1 moves the tool about 0.5 mm sideways at the KR 210's
    reach, so the first cut's error must change by far more than the noise."""
    part = load_part(XIONG)
    cell, world = load_cell(CELL), load_world(WORLD, part)
    seen = []

    def turned(program):
        seen.append(len(program))
        dq = np.zeros((len(program), program.robot.nq))
        dq[:, 0] = 2e-4
        return program.with_joint_correction(dq)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = closed_loop(part, cell, world, iterations=0, floor_runs=0)
        moved = closed_loop(part, cell, world, iterations=0, floor_runs=0, program_fn=turned)
    assert len(seen) == 1
    assert abs(moved.iterations[0].mean_abs - plain.iterations[0].mean_abs) > 0.05


def test_loop_names_a_bad_model_file(tmp_path):
    from click.testing import CliRunner

    from compensation.cli import main

    bad = tmp_path / "model.toml"
    bad.write_text('format = "robomill-model"\nversion = 1\n[[effect]]\ntype = "Bogus"\n')
    out = tmp_path / "out"  # not the folder holding the model file: that one is the user's
    args = ["loop", str(XIONG), "--cell", str(CELL), "-o", str(out), "--model", str(bad)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert f"{bad}:4: effect[0].type: must be one of" in res.output


def test_rigid_filter_mirrors_the_kalman_share_of_the_rigid_part(default_cut):
    """Closed forms of one Kalman step on the field's rigid part: before any compensation
    everything is mirrored; with a prior equal to the measurement's noise covariance R
    half of it is (K = R (2R)^-1), the non-rigid part is untouched, and the posterior is
    R / 2 plus the applied correction's gain-error term."""
    from compensation.sim import (
        GAIN_ERROR,
        RigidPrior,
        noise_terms,
        rigid_filter,
        rigid_signature,
    )
    from metrology.report import measure

    sim = default_cut("xiong2020-blade")
    part = sim.part
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = measure(part, sim.points, max_patches=4)
    theta = np.array([0.004, -0.006, 0.01, 3e-4, -2e-4, 1e-4])  # mm, rad
    rigid = rigid_signature(part, theta)

    def field(u, v):
        return rigid(u, v) + 0.01 * np.sin(6 * np.asarray(u))

    ok = m.valid
    rows, sigma, _, cov = noise_terms(part, m)
    pinv = np.linalg.pinv(rows)
    R = cov + sigma**2 * pinv @ pinv.T
    r = pinv @ field(m.u[ok], m.v[ok])
    # The signature on the design surface is the rows' on the ball centres (c x n = S x n).
    np.testing.assert_allclose(pinv @ rigid(m.u[ok], m.v[ok]), theta, rtol=1e-3, atol=1e-7)
    f0, post0, share0 = rigid_filter(part, m, field, None)
    u, v = np.random.default_rng(3).uniform(0.05, 0.95, (2, 50))
    np.testing.assert_allclose(f0(u, v), field(u, v), atol=1e-15)
    assert share0 == 1.0

    def q(a):  # the gain-error term of an applied correction a
        return GAIN_ERROR**2 * (np.outer(a, a) + a @ np.linalg.solve(R, a) / 6 * R)

    np.testing.assert_allclose(post0.known, R, rtol=1e-9)
    np.testing.assert_allclose(post0.gain, q(r), rtol=1e-9)
    f1, post1, share1 = rigid_filter(part, m, field, RigidPrior(R, np.zeros((6, 6))))
    np.testing.assert_allclose(f1(u, v), field(u, v) - rigid_signature(part, r / 2)(u, v))
    assert share1 == pytest.approx(0.5)
    np.testing.assert_allclose(post1.known, R / 2, rtol=1e-9)
    np.testing.assert_allclose(post1.gain, q(r / 2), rtol=1e-9)
    # A noise scale from repeat cuts scales R: with the prior R, K = R (R + 2 R)^-1.
    _, post2, share2 = rigid_filter(part, m, field, RigidPrior(R, np.zeros((6, 6))), scale=2.0)
    assert share2 == pytest.approx(1 / 3)
    np.testing.assert_allclose(post2.known, 2 * R / 3, rtol=1e-9)


def test_along_rulings_keeps_the_straight_line_part_of_the_field():
    """A field linear along v is kept as it is (beyond the span too); of a curved one, the
    least-squares line through its samples over the span (np.polyfit as the reference)."""
    from compensation.mirror import along_rulings

    rng = np.random.default_rng(2)
    u, v = rng.uniform(0, 1, 40), rng.uniform(0, 1, 40)

    def line(uu, vv):
        return 0.01 * np.sin(3 * uu) + 0.02 * uu * vv

    np.testing.assert_allclose(along_rulings(line, u, v, (0.1, 0.9)), line(u, v), atol=1e-15)

    def curved(uu, vv):
        return line(uu, vv) + 0.03 * (vv - 0.2) ** 3

    got = along_rulings(curved, u, v, (0.1, 0.9))
    vs = np.linspace(0.1, 0.9, 9)
    for ui, vi, gi in zip(u, v, got, strict=True):
        b, a = np.polyfit(vs, curved(np.full(9, ui), vs), 1)
        assert gi == pytest.approx(a + b * vi, abs=1e-14)


def test_gain_scale_is_the_maximum_likelihood_scale():
    """Against the Gaussian likelihood of r ~ N(0, known + b gain + R) on a fine grid of b,
    evaluated directly (log det and solve, no eigenvectors)."""
    from compensation.sim import gain_scale

    rng = np.random.default_rng(5)

    def spd(scale):
        A = rng.standard_normal((6, 6))
        return scale * (A @ A.T + 0.1 * np.eye(6))

    known, R = spd(1.0), spd(1.0)
    a = rng.standard_normal(6)
    gain = np.outer(a, a) + 0.2 * R
    grid = np.linspace(0, 100, 200_001)
    for b_true in (0.0, 3.0, 30.0):
        C = known + b_true * gain + R
        r = np.linalg.cholesky(C) @ rng.standard_normal(6)

        def nll(b, r=r):
            M = known + b * gain + R
            return np.linalg.slogdet(M)[1] + r @ np.linalg.solve(M, r)

        ref = grid[np.argmin([nll(b) for b in grid[::100]]) * 100]
        fine = grid[max(0, np.searchsorted(grid, ref) - 100) : np.searchsorted(grid, ref) + 101]
        ref = fine[np.argmin([nll(b) for b in fine])]
        b = gain_scale(r, known, gain, R)
        assert nll(b) <= nll(ref) + 1e-6
        assert b == pytest.approx(ref, abs=2e-3)


@pytest.mark.slow
def test_repeat_scale_is_the_spread_of_repeat_cuts_against_the_stated_noise(default_cut):
    """Parts whose rigid parts differ by draws of N(0, c R): the scale is tr(R^-1 S) / 6 of
    their sample covariance S (c = 2: 2 within 5 % over 400 parts), never below 1."""
    from dataclasses import replace

    from compensation.sim import repeat_scale, rigid_part, rigid_rows
    from metrology.report import measure

    sim = default_cut("xiong2020-blade")
    part = sim.part
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = measure(part, sim.points, max_patches=4)
    X = rigid_rows(part, m)
    R = rigid_part(part, m)[1]
    L = np.linalg.cholesky(R)
    rng = np.random.default_rng(8)
    for c, k in ((2.0, 400), (0.3, 50)):
        th = (L @ rng.standard_normal((6, k))).T * np.sqrt(c)
        parts = []
        for t in th:
            e = m.error.copy()
            e[m.valid] += X @ t
            parts.append(replace(m, error=e))
        scale, dof = repeat_scale(part, parts)
        S = np.cov(th.T)
        assert dof == 6 * (k - 1)
        assert scale == pytest.approx(max(1.0, np.trace(np.linalg.solve(R, S)) / 6), rel=1e-6)
        if c > 1:
            assert scale == pytest.approx(c, rel=0.05)
        else:
            assert scale == 1.0


@pytest.fixture(scope="module")
def twisted_measured(default_cut):
    """One twisted blade cut in the default world and measured, with the cut's clock."""
    from compensation.sim import CutNoise
    from metrology.report import measure
    from robotprog.execution import execute
    from robotprog.program import nominal_program

    sim = default_cut("twisted-blade")
    part, cell = sim.part, load_cell(CELL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = measure(part, sim.points, max_patches=4)
    return part, m, CutNoise(execute(nominal_program(part, cell), part, []))


def _noise_draws(part, m, noise, shared, white, k, seed):
    """k copies of ``m`` whose errors are its own plus known noise: a draw of the frame's
    error (its covariance from the datum points), white noise of sigma ``white`` mm and an
    error shared along the rulings, (sigma mm, tau s) ``shared``, drawn from its exact
    exponential kernel at the times the cut generated the points. Their decomposition's
    random sigma is that of the noise (white and shared), as a split of such a part gives."""
    from dataclasses import replace

    from compensation.diagnose import datum_frame_covariance
    from compensation.sim import rigid_rows

    ok = m.valid
    rows = rigid_rows(part, m)
    cov = datum_frame_covariance(part, m.points, m.T_part_tracker)
    t = noise.times(part, m)
    C = shared[0] ** 2 * np.exp(-np.abs(t[:, None] - t[None, :]) / shared[1])
    L = np.linalg.cholesky(C + 1e-14 * np.eye(t.size))
    rng = np.random.default_rng(seed)
    dec = replace(m.decomposition, sigma=float(np.hypot(white, shared[0])))
    out = []
    for _ in range(k):
        e = m.error.copy()
        e[ok] += rows @ rng.multivariate_normal(np.zeros(6), cov)
        e[ok] += rng.normal(0, white, ok.sum()) + L @ rng.standard_normal(t.size)
        out.append(replace(m, error=e, decomposition=dec))
    return out


@pytest.mark.slow
def test_shared_noise_recovers_a_known_error_along_the_rulings(twisted_measured):
    """Known truth: repeat measurements that differ by the frame's error, 8 um of white
    noise and 15 um shared by the points cut at one instant (0.2 s): maximum likelihood
    over 8 repeats gives them back; without the shared error it finds next to none."""
    from compensation.sim import shared_noise

    part, m, noise = twisted_measured
    draws = _noise_draws(part, m, noise, (0.015, 0.2), 0.008, 8, 5)
    (s, tau), info = shared_noise(part, draws, noise)
    assert s == pytest.approx(0.015, rel=0.2)
    assert 0.1 <= tau <= 0.4
    assert info["white_sigma_mm"] == pytest.approx(0.008, rel=0.15)
    assert info["converged"] and info["loglik_gain"] > 20
    draws = _noise_draws(part, m, noise, (1e-9, 0.2), 0.008, 8, 6)
    (s0, _), info0 = shared_noise(part, draws, noise)
    assert s0 < 0.003 and info0["loglik_gain"] < 3


@pytest.mark.slow
def test_frame_free_tests_take_the_shared_error_as_noise(twisted_measured):
    """Noise alone, with 15 um moving each ruling whole and 20 um of white noise: counted
    as noise the frame-out Moran Z is a standard normal (mean of 10 draws within 1 of 0);
    left out, the moved rulings read as a pattern (mean above 2.33). An offset is left to
    the rigid z."""
    from dataclasses import replace

    from compensation.diagnose import white_sigma
    from compensation.sim import frame_free_tests

    part, m, noise = twisted_measured
    # The white noise is not taken below the tracker's on the datum faces: inject more.
    assert white_sigma(m, np.ones((int(m.valid.sum()), 1))) < 0.02
    flat = replace(m, error=np.where(m.valid, 0.0, m.error))
    draws = _noise_draws(part, flat, noise, (0.015, 0.2), 0.02, 10, 7)
    stated = replace(noise, shared=(0.015, 0.2))
    z_out = [frame_free_tests(part, d, noise)[0] for d in draws]
    z_in = [frame_free_tests(part, d, stated)[0] for d in draws]
    assert np.mean(z_out) > 2.33
    assert abs(np.mean(z_in)) < 1.0
    # A uniform offset of 60 um (a size error the last correction left) is no pattern to
    # the Moran test (the same Z to rounding), but the rigid z, which tests the constant
    # with the six signatures, finds it in every draw.
    for d, z in zip(draws[:3], z_in[:3], strict=True):
        shifted = replace(d, error=d.error + 0.06)
        z_m, z_r = frame_free_tests(part, shifted, stated)
        assert z_m == pytest.approx(z, abs=1e-6)
        assert z_r >= 2.33
