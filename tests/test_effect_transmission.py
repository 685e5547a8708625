"""TransmissionError: a joint's periodic gear error, against the robot model itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cam import se3
from cam.part import load_part
from cam.plan import plan_tool_path
from compensation.effects.transmission import TransmissionError
from robotprog.cell import load_cell
from robotprog.execution import ExecutionContext, compose_poses, execute
from robotprog.ik import solve_path
from robotprog.program import build_program
from tests.conftest import ROOT
from tests.test_effects import _context

CELLS = ("kr210-flank.toml", "irb2400-holds-part.toml")
# Half an arcmin each way (1 arcmin peak to peak, a robot RV reducer's catalogue figure).
A1, B1 = 1.2e-4, -8e-5


@pytest.fixture(scope="module", params=CELLS)
def ctx(request):
    return _context(request.param)


@pytest.fixture(scope="module")
def kr210():
    return _context("kr210-flank.toml")


@pytest.fixture(scope="module")
def blade():
    """The sample part and its program in the kr210-flank cell."""
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    cell = load_cell(ROOT / "samples" / "cells" / "kr210-flank.toml")
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    return part, build_program(cell, cl, solve_path(cell, cl.tip, cl.axis))


def _error(q_j, order, a1=0.0, b1=0.0, a2=0.0, b2=0.0):
    """The closed form dq_j of the class docstring, written out again."""
    return (
        a1 * np.cos(order * q_j)
        + b1 * np.sin(order * q_j)
        + a2 * np.cos(2 * order * q_j)
        + b2 * np.sin(2 * order * q_j)
    )


def _periods(q_j, order):
    """Periods of cos(order q_j + phi) along the samples, counted from its sign changes
    (two a period) on q_j interpolated ten times finer (the program's joints are smooth),
    averaged over 16 phases phi so that the count has fractions of a period."""
    n = len(q_j)
    fine = np.interp(np.linspace(0, n - 1, 10 * n), np.arange(n), q_j)
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)[:, None]
    return np.count_nonzero(np.diff(np.sign(np.cos(order * fine + phi)), axis=1)) / 32


def test_deviation_is_the_robot_model_with_the_joint_turned(ctx):
    vals = {"a1": 1e-3, "b1": -7e-4, "a2": 4e-4, "b2": 6e-4}
    eff = TransmissionError(joint=2, order=7, **vals)
    moved = compose_poses(ctx.T_part_tool, [eff.apply(ctx)])
    q = ctx.q.copy()
    q[:, 1] += _error(ctx.q[:, 1], 7, **vals)
    ref = ctx.cell.tool_in_part(ctx.cell.robot.fk_many(q))
    np.testing.assert_allclose(moved, ref, atol=1e-9)
    assert np.abs(moved[:, :3, 3] - ctx.T_part_tool[:, :3, 3]).max() > 0.1  # mm: it moved
    # The design matrix (chain rule through dq_j) against differences of the deviation.
    theta = eff.theta
    D = eff.design_matrix(ctx)
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-6
        fd = (eff.deviation(ctx, theta + e) - eff.deviation(ctx, theta - e)).ravel() / 2e-6
        np.testing.assert_allclose(D[:, i], fd, atol=1e-6 * np.abs(fd).max())


def test_error_repeats_when_the_joint_turns_by_one_period(ctx):
    """Turning joint j by 2 pi / N along the whole program moves the arm, but not its gear
    error, nor therefore the error in the frames the arm carries beyond joint j: the tool
    frame when it holds the spindle (T_nom^-1 T_act), the part frame when it holds the
    part (T_act T_nom^-1). Half a period reverses a pure fundamental instead."""
    joint, order = 2, 3

    def carried_error(eff, shift):
        q = ctx.q.copy()
        q[:, joint - 1] += shift
        c = dataclasses.replace(
            ctx, q=q, T_part_tool=ctx.cell.tool_in_part(ctx.cell.robot.fk_many(q))
        )
        T_act = compose_poses(c.T_part_tool, [eff.apply(c)])
        if ctx.cell.setup == "robot_holds_spindle":
            E = np.linalg.inv(c.T_part_tool) @ T_act
        else:
            E = T_act @ np.linalg.inv(c.T_part_tool)
        return eff.joint_error(c, eff.theta), se3.log_se3_many(E), c.T_part_tool

    eff = TransmissionError(joint=joint, order=order, a1=A1, b1=B1, a2=3e-5, b2=-2e-5)
    dq0, e0, T0 = carried_error(eff, 0.0)
    dq1, e1, T1 = carried_error(eff, 2 * np.pi / order)
    assert np.abs(T1[:, :3, 3] - T0[:, :3, 3]).max() > 100.0  # mm: another configuration
    np.testing.assert_allclose(dq1, dq0, atol=1e-15)
    np.testing.assert_allclose(dq0, _error(ctx.q[:, joint - 1], order, A1, B1, 3e-5, -2e-5))
    assert np.abs(e0).max() > 1e-4
    np.testing.assert_allclose(e1, e0, atol=1e-10)
    # The control: half a period flips the fundamental, so the error changes.
    fundamental = TransmissionError(joint=joint, order=order, a1=A1)
    _, h0, _ = carried_error(fundamental, 0.0)
    _, h1, _ = carried_error(fundamental, np.pi / order)
    np.testing.assert_allclose(h1, -h0, atol=1e-8)


def test_fit_finds_the_order_of_a_simulated_cut_and_not_a_neighbour(blade):
    """A cut run through ``execute`` with the error of joint 1 at the order of an 8 mm
    wavelength: the right order recovers the amplitudes down to the noise; a neighbour
    10 % off drifts by most of a period over the cut and explains little of it."""
    part, prog = blade[0], blade[1].resample(0.05)
    span = np.ptp(prog.q[:, 0])
    path = np.linalg.norm(np.diff(prog.tcp_path()[:, :3, 3], axis=0), axis=1).sum()
    order = round(2 * np.pi * path / (8.0 * np.abs(np.diff(prog.q[:, 0])).sum()))
    world = TransmissionError(joint=1, order=order, a1=A1, b1=B1)
    run = execute(prog, part, [world])
    ctx = run.context
    rng = np.random.default_rng(11)
    sigma = np.array([2e-3] * 3 + [1e-6] * 3)  # 2 um and 1 urad: a good tracker's noise
    observed = se3.relative_twists(run.T_part_tool, ctx.T_part_tool) + rng.normal(
        0, sigma, (ctx.n, 6)
    )
    right = TransmissionError(joint=1, order=order).fit(ctx, observed)
    assert right.fit_status_[0] == "SUCCESS"
    np.testing.assert_allclose(right.coef_[:2], [A1, B1], rtol=0.02)
    np.testing.assert_allclose(right.coef_[2:], 0.0, atol=3e-6)
    noise_rms = np.sqrt(np.mean(sigma**2))
    assert right.residual_rms_ < 1.5 * noise_rms
    off = round(1.1 * order)
    assert (off - order) * span / (2 * np.pi) > 0.5  # periods it drifts by over the cut
    wrong = TransmissionError(joint=1, order=off).fit(ctx, observed)
    assert wrong.residual_rms_ > 10 * right.residual_rms_
    assert not np.allclose(wrong.coef_[:2], [A1, B1], rtol=0.2)


def test_variants_bracket_the_order_of_an_8_mm_wavelength(blade):
    part, prog = blade[0], blade[1].resample(0.01)  # 0.1 mm a sample
    T = prog.tcp_path()
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    ctx = ExecutionContext(
        prog.t, prog.q, T, np.concatenate([[0.0], np.cumsum(steps)]), prog.cell, part.tool
    )
    variants = TransmissionError.variants(ctx)
    assert variants and all(set(v) == {"joint", "order"} for v in variants)
    assert len(variants) <= 60
    joints = sorted({v["joint"] for v in variants})
    # Joint 6 of this cell turns the tool about its own axis (the tool is on the flange's
    # z): its error leaves the cutter where it is, so it is not worth a fit.
    assert 6 not in joints and {1, 4} <= set(joints)
    still = compose_poses(ctx.T_part_tool, [TransmissionError(joint=6, a1=2e-3).apply(ctx)])
    np.testing.assert_allclose(still[:, :3, 3], ctx.T_part_tool[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(still[:, :3, 2], ctx.T_part_tool[:, :3, 2], atol=1e-12)
    path = np.linalg.norm(np.diff(ctx.T_part_tool[:, :3, 3], axis=0), axis=1).sum()
    for j in joints:
        orders = [v["order"] for v in variants if v["joint"] == j]
        assert orders == sorted(set(orders)) and len(orders) <= 12
        step = np.diff(np.log(orders))  # geometric: equal steps in log-order, but rounding
        assert np.abs(step - step.mean()).max() <= 1.0 / orders[0]
        q_j = ctx.q[:, j - 1]
        # The grid's ends, counted on cos(N q_j) itself: the lowest order shows 1.5 periods
        # over the angles the joint passes, the highest a wavelength of 2 mm along the path
        # (this program's samples, 0.1 mm apart, are not the limit).
        assert 1.4 <= _periods(np.sort(q_j), orders[0]) <= 1.6
        assert 1.95 <= path / _periods(q_j, orders[-1]) <= 2.05
        # The hidden order: the one giving a counted 8 mm (periods grow in proportion to
        # the order), bracketed by two neighbours of the grid.
        hidden = round(path / 8.0 * orders[-1] / _periods(q_j, orders[-1]))
        assert path / _periods(q_j, hidden) == pytest.approx(8.0, rel=0.01)
        k = np.searchsorted(orders, hidden)
        below, above = orders[k - 1], orders[k]
        assert below <= hidden <= above and above / below < 1.4, (j, hidden, orders)


def test_the_finer_scan_narrows_about_each_joints_best(kr210):
    """variants_near: about the best order of each of the three best joints, the orders
    between its nearest tried neighbours not tried yet (whole orders once few enough),
    so that rounds of it reach every whole order near the best."""
    grid = TransmissionError.variants(kr210)
    j = grid[0]["joint"]
    orders = [v["order"] for v in grid if v["joint"] == j]
    n = orders[len(orders) // 2]
    ranked = [{"joint": j, "order": n}] + [v for v in grid if v != {"joint": j, "order": n}]
    near = TransmissionError.variants_near(kr210, ranked, most=1000)
    mine = sorted(v["order"] for v in near if v["joint"] == j)
    k = orders.index(n)
    assert mine == [o for o in range(orders[k - 1] + 1, orders[k + 1]) if o != n]
    assert len({v["joint"] for v in near}) == min(3, len({v["joint"] for v in grid}))
    assert not any(v in grid for v in near)  # nothing twice
    # Rounds of it reach the whole orders about a true one between two grid points.
    true, tried = (orders[k] + orders[k + 1]) // 2 + 1, list(grid)
    for _ in range(6):
        # The ranking a fit would give: the nearer an order of joint j, the better.
        tried.sort(key=lambda v: (v["joint"] != j, abs(v["order"] - true)))
        new = TransmissionError.variants_near(kr210, tried, joints=1)
        if not new:
            break
        tried += new
    assert {"joint": j, "order": true} in tried
    assert len(tried) - len(grid) <= 4 * 24  # narrowing, not a sweep


def test_variants_keep_four_samples_a_period(kr210):
    """On a program sampled every 0.05 s (0.5 mm) the 2 mm end would be 4 samples a period
    on average but fewer where a joint turns fastest: the grid stops before that."""
    ctx = kr210
    path = np.linalg.norm(np.diff(ctx.T_part_tool[:, :3, 3], axis=0), axis=1).sum()
    variants = TransmissionError.variants(ctx)
    for j in sorted({v["joint"] for v in variants}):
        top = max(v["order"] for v in variants if v["joint"] == j)
        fastest = np.abs(np.diff(ctx.q[:, j - 1])).max()  # rad a sample
        assert 4.0 <= 2 * np.pi / (top * fastest) < 4.1
        assert path / _periods(ctx.q[:, j - 1], top) > 2.4  # mm: longer than asked


def test_settings_are_checked(kr210):
    for bad in (0, 2.5, -1, True, float("nan"), "3"):
        with pytest.raises(ValueError, match="order must be a whole number"):
            TransmissionError(order=bad)
        with pytest.raises(ValueError, match="joint must be a whole number"):
            TransmissionError(joint=bad)
    assert TransmissionError(order=3.0).order == 3
    with pytest.raises(ValueError, match="joint 7 is not a joint of KUKA KR 210"):
        TransmissionError(joint=7, a1=1e-4).apply(kr210)
    with pytest.raises(TypeError, match="no parameter"):
        TransmissionError(a3=1e-4)
