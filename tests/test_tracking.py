"""Online laser-tracker correction: the servo hook, the tracker's noise and delay, the
integral loop against its closed form, and the real-time pose-control paper's figures
(static load removed, the release's vibration left, 3DoF blind to orientation)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt
from scipy.stats import chi

from cam.part import load_part
from cam.plan import plan_tool_path
from robotprog.cell import load_cell
from robotprog.dynamics import CycleSignals, drive_params, modes, simulate, tcp_frame
from robotprog.ik import solve_path
from robotprog.program import RobotProgram, build_program
from robotprog.tracking import (
    PoseTracker,
    TrackerCorrection,
    corrected_program,
    error_summary,
    pose_errors,
    tcp_jacobian,
)
from tests.conftest import ROOT

CYCLE = 0.004  # the kr210 cell's interpolation cycle, s
COMPLIANCE_SCALE = 4.4  # the default world's arm: 4.4 x the robot file's 1/K


@pytest.fixture(scope="module")
def scene():
    """The KR 210 at the middle of the xiong2020 blade's path, the default world's arm
    compliance, and the lateral direction (across the tool) in which it is most compliant."""
    cell = load_cell(ROOT / "samples" / "cells" / "kr210-flank.toml")
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    prog = build_program(cell, cl, solve_path(cell, cl.tip, cl.axis))
    q0 = prog.q[len(prog) // 2]
    robot, T_ft = cell.robot, tcp_frame(cell)
    p = drive_params(robot)
    p = p.replace(stiffness=p.stiffness / COMPLIANCE_SCALE)
    J = tcp_jacobian(robot, q0, T_ft)[:3]
    C = J @ np.diag(1.0 / p.stiffness) @ J.T / 1000.0  # mm/N (J^T F in N mm)
    z = (robot.fk(q0) @ T_ft)[:3, 2]
    P = np.eye(3) - np.outer(z, z)
    lateral = np.linalg.eigh(P @ C @ P)[1][:, -1]
    return cell, robot, T_ft, p, q0, lateral


def _hold(cell, q, duration):
    t = np.arange(0.0, duration + 1e-12, CYCLE)
    z = np.zeros(t.size)
    return RobotProgram(t, np.tile(q, (t.size, 1)), z, z, cell)


def _noiseless(mode, **kw):
    return PoseTracker(mode, mpe_const=0.0, mpe_per_m=0.0, orientation_mpe=0.0, **kw)


class _Stub:
    """A correction that records its calls and returns a step on axis 1 from t_step."""

    cycle = 0.008

    def __init__(self, step=0.0, t_step=0.0):
        self.step, self.t_step, self.calls = step, t_step, []

    def __call__(self, sig: CycleSignals):
        self.calls.append(sig)
        u = np.zeros(sig.q_ref.shape[1])
        u[0] = self.step if sig.t[-1] >= self.t_step - 1e-12 else 0.0
        return u


# --- the hook in the servo simulation -------------------------------------------------


def test_hook_is_called_every_cycle_and_a_zero_offset_changes_nothing(scene):
    _, robot, T_ft, p, q0, _ = scene
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 0.3 + 1e-12, CYCLE)
    q = q0 + 1e-3 * np.sin(2 * np.pi * t[:, None] * rng.uniform(1, 5, 6))
    plain = simulate(robot, t, q, p, T_flange_tcp=T_ft)
    stub = _Stub()
    hooked = simulate(robot, t, q, p, T_flange_tcp=T_ft, correction=stub)
    for name in ("q_motor", "q_link", "tau_motor", "T_tcp_arm"):
        np.testing.assert_array_equal(getattr(hooked, name), getattr(plain, name))
    # Called at t[0] and every 8 ms, with the servo samples since the previous call.
    starts = np.array([c.t[-1] for c in stub.calls])
    np.testing.assert_allclose(starts, np.arange(0.0, 0.3 + 1e-9, 0.008), atol=1e-12)
    assert stub.calls[0].t.size == 1 and all(c.t.size == 8 for c in stub.calls[1:])
    i = 8 * 5  # the 6th call's last sample is servo sample 40
    np.testing.assert_array_equal(stub.calls[5].q_link[-1], plain.q_link[i])
    np.testing.assert_array_equal(stub.calls[5].q_ref[-1], plain.q_ref[i])


def test_hook_offset_acts_from_the_call_on(scene):
    _, robot, T_ft, p, q0, _ = scene
    t = np.array([0.0, 0.7])
    q = np.vstack([q0, q0])
    plain = simulate(robot, t, q, p, T_flange_tcp=T_ft)
    run = simulate(robot, t, q, p, T_flange_tcp=T_ft, correction=_Stub(1e-4, 0.104))
    k = round(0.104 / p.servo_dt)  # a call (every 8 ms)
    # The motors' state at the call's own sample is still the old one; the torque there
    # already carries the offset (the P loop's K_p x offset through the PI velocity loop),
    # and the motor follows.
    np.testing.assert_array_equal(run.q_motor[: k + 1], plain.q_motor[: k + 1])
    np.testing.assert_array_equal(run.tau_motor[:k], plain.tau_motor[:k])
    dtau = run.tau_motor[k, 0] - plain.tau_motor[k, 0]
    expected = (p.kv[0] + p.ki[0] * p.servo_dt) * p.kp[0] * 1e-4
    np.testing.assert_allclose(dtau, expected, rtol=1e-6)
    assert run.q_motor[-1, 0] - plain.q_motor[-1, 0] == pytest.approx(1e-4, rel=1e-2)
    with pytest.raises(ValueError, match="multiple of the servo period"):
        bad = _Stub()
        bad.cycle = 0.0045
        simulate(robot, t, q, p, correction=bad)


# --- the tracker ----------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["6dof", "3dof"])
def test_tracker_noise_matches_the_mpe_model(mode):
    T_base_tracker = np.eye(4)
    T_base_tracker[:3, 3] = [0.0, 3000.0, 0.0]
    tr = PoseTracker(mode, T_base_tracker=T_base_tracker, seed=11)
    T = np.eye(4)
    T[:3, 3] = [0.0, 1000.0, 0.0]  # 2 m from the tracker: MPE 15 + 12 = 27 um
    N = 40000
    Ts = np.broadcast_to(T, (N, 4, 4))
    M = tr.measure(Ts, np.random.default_rng(5))
    dp = M[:, :3, 3] - T[:3, 3]
    mpe = 0.027
    # The MPE is the 95 % bound of the 3-D error's length: chi(3) of sigma = MPE / q95.
    sigma = mpe / chi(3).ppf(0.95)
    np.testing.assert_allclose(dp.std(axis=0), sigma, rtol=0.02)
    assert abs(np.mean(np.linalg.norm(dp, axis=1) <= mpe) - 0.95) < 0.004
    np.testing.assert_allclose(dp.mean(axis=0), 0.0, atol=4 * sigma / np.sqrt(N))
    if mode == "6dof":
        angle = np.degrees(np.linalg.norm(pose_errors(M, Ts)[:, 3:], axis=1))
        assert abs(np.mean(angle <= 0.01) - 0.95) < 0.004
    else:
        assert np.isnan(M[:, :3, :3]).all()  # a reflector has no orientation
    np.testing.assert_array_equal(M, tr.measure(Ts, np.random.default_rng(5)))  # seeded


@pytest.mark.parametrize("mode", ["6dof", "3dof"])
def test_a_pose_change_reaches_the_correction_exactly_one_cycle_later(scene, mode):
    _, robot, T_ft, _, q0, _ = scene
    corr = TrackerCorrection(robot, T_ft, _noiseless(mode), CYCLE)
    t_step, dq = 0.2, np.array([0.0, 2e-4, 0.0, 0.0, 1e-4, 0.0])
    offsets = []
    for k in range(80):  # a rigid arm whose pose jumps at t_step, sampled every 1 ms
        ts = np.arange(max(0, 4 * k - 3), 4 * k + 1) * 1e-3
        q_link = np.where(ts[:, None] >= t_step - 1e-12, q0 + dq, q0)
        r = np.tile(q0, (ts.size, 1))
        offsets.append(corr(CycleSignals(ts, r, q_link, q_link, np.zeros(6))))
    log = corr.log()
    calls = np.flatnonzero(np.abs(offsets).max(axis=1) > 0)
    assert log.t[calls[0]] == pytest.approx(t_step + CYCLE, abs=1e-12)
    first = np.flatnonzero(np.abs(log.error).max(axis=1) > 1e-9)[0]
    assert log.t_sample[first] == pytest.approx(t_step, abs=1e-12)
    assert log.delivered[first] - log.t_sample[first] == pytest.approx(CYCLE, abs=1e-12)
    done = np.isfinite(log.delivered)
    lag = log.delivered[done] - log.t_sample[done]
    assert lag.min() >= CYCLE - 1e-12 and lag.max() < 2 * CYCLE  # the next call after a cycle
    period = np.diff(log.t_sample).mean()
    assert period == pytest.approx(0.01 if mode == "6dof" else 0.001, rel=1e-9)


def test_integral_loop_on_a_rigid_plant_matches_the_closed_form(scene):
    """Per axis u_k = u_(k-1) + K T e_(k-1) with e_j = -(d + u_(j-1)) (one cycle of delay,
    rigid arm): v = u + d obeys v_k = v_(k-1) - K T v_(k-2), solved by the roots of
    z^2 - z + K T."""
    _, robot, T_ft, _, q0, _ = scene
    K = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    d = np.array([1e-3, -8e-4, 5e-4, 2e-3, -1.5e-3, 1e-3])
    corr = TrackerCorrection(robot, T_ft, _noiseless("6dof", rate_hz=1 / CYCLE), CYCLE, K)
    u = np.zeros(6)
    got = []
    for k in range(300):
        q_link = (q0 + d + u)[None]
        u = corr(CycleSignals(np.array([k * CYCLE]), q0[None], q_link, q_link, u))
        got.append(u)
    got = np.array(got)
    k = np.arange(300)[:, None]
    a = K * CYCLE
    z1, z2 = (1 + np.sqrt(1 - 4 * a)) / 2, (1 - np.sqrt(1 - 4 * a)) / 2
    # v_0 = d, v_(-1) = d: A + B = d, A / z1 + B / z2 = d.
    B = d * (1 - 1 / z1) / (1 / z2 - 1 / z1)
    A = d - B
    expected = A * z1**k + B * z2**k - d
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert np.abs(got[-1] + d).max() < 0.2 * np.abs(d).max()  # it did converge a good way
    # Small gain (K T = 0.004 on axis 1): close to a first-order loop's exponential.
    first_order = -d[0] * (1 - np.exp(-K[0] * CYCLE * (k[:, 0] - 1)))
    np.testing.assert_allclose(got[:, 0], first_order, atol=0.03 * abs(d[0]))


# --- the paper's figures ----------------------------------------------------------------


def test_6dof_correction_removes_a_static_load(scene):
    cell, robot, T_ft, p, q0, lateral = scene
    prog = _hold(cell, q0, 2.5)
    W = np.tile(np.r_[220.0 * lateral, 0, 0, 0], (len(prog), 1))  # 220 N across the tool
    free = simulate(robot, prog.t, prog.q, p, wrench=W, T_flange_tcp=T_ft)
    corr = TrackerCorrection(robot, T_ft, PoseTracker("6dof", seed=1), CYCLE)
    run = simulate(robot, prog.t, prog.q, p, wrench=W, T_flange_tcp=T_ft, correction=corr)
    assert 0.4 < free.tcp_error.mean() < 0.6  # the paper: 0.5 mm uncontrolled
    after = error_summary(run.t, pose_errors(run.T_tcp_arm, run.T_tcp_ref), settle=1.5)
    assert after["position_mean_mm"] < 0.02  # the paper: none with 6D control
    assert after["position_max_mm"] < 0.03
    # The corrected program replayed without the tracker holds the load off as well.
    fixed = corrected_program(prog, corr.log())
    assert np.abs(fixed.q - prog.q).max() > 1e-5
    again = simulate(robot, fixed.t, fixed.q, p, wrench=W, T_flange_tcp=T_ft)
    assert np.abs(again.T_tcp_arm[-1, :3, 3] - free.T_tcp_ref[-1, :3, 3]).max() < 0.02


def test_vibration_after_a_load_release_is_beyond_the_loop(scene):
    cell, robot, T_ft, p, q0, lateral = scene
    p = p.replace(coulomb=0.0)  # linear friction: the linearised modes hold
    F, t_off = np.r_[220.0 * lateral, 0, 0, 0], 1.2
    prog = _hold(cell, q0, 2.2)

    def load(t, q, qd):
        return F if t < t_off else np.zeros(6)

    first = modes(robot, q0, p, T_flange_tcp=T_ft).frequency_hz[0]
    rings = []
    for corr in (None, TrackerCorrection(robot, T_ft, PoseTracker("6dof", seed=2), CYCLE)):
        run = simulate(robot, prog.t, prog.q, p, wrench=load, T_flange_tcp=T_ft, correction=corr)
        d = (run.T_tcp_arm[:, :3, 3] - run.T_tcp_ref[:, :3, 3]) @ lateral
        if corr is not None:
            assert np.abs(d[(run.t > 1.0) & (run.t < t_off)]).max() < 0.02  # load removed
        hp = sosfiltfilt(butter(2, 3.0, "highpass", fs=1 / p.servo_dt, output="sos"), d)
        after = hp[run.t > t_off]
        spectrum = np.abs(np.fft.rfft(after, 2**15))
        f = np.fft.rfftfreq(2**15, p.servo_dt)
        peak = f[np.argmax(np.where(f > 2.0, spectrum, 0.0))]
        assert abs(peak - first) < 0.06 * first, (peak, first)
        rings.append(np.abs(after[:300]).max())
    assert 7 < first < 20
    assert rings[0] > 0.2  # mm: the release rings
    assert 0.7 < rings[1] / rings[0] < 1.5  # and the tracker loop does not take it out


def test_3dof_is_blind_to_orientation_errors(scene):
    cell, robot, T_ft, p, q0, _ = scene
    prog = _hold(cell, q0, 2.0)
    delta = np.array([0.0, 0.0, 0.0, 0.0, 1e-3, 0.0])  # a wrist zero offset the model lacks
    T_nom = robot.fk(q0) @ T_ft
    mean = {}
    for mode in ("6dof", "3dof"):
        tr = PoseTracker(mode, seed=3)
        corr = TrackerCorrection(robot, T_ft, tr, CYCLE, target=(prog.t, prog.q))
        run = simulate(robot, prog.t, prog.q + delta, p, T_flange_tcp=T_ft, correction=corr)
        e = pose_errors(run.T_tcp_arm, np.broadcast_to(T_nom, run.T_tcp_arm.shape))
        mean[mode] = error_summary(run.t, e, settle=1.2)["position_mean_mm"]
    # 3DoF puts the reflector right and leaves the tool's rotation: omega x lever at the tip.
    T_true = robot.fk(q0 + delta) @ T_ft
    omega = pose_errors(T_true[None], T_nom[None])[0, 3:]
    lever = T_nom[:3, :3] @ PoseTracker().T_tcp_target[:3, 3]
    expected = np.linalg.norm(np.cross(omega, -lever))
    assert mean["3dof"] == pytest.approx(expected, rel=0.1)
    assert mean["6dof"] < 0.02 and mean["3dof"] > 3 * mean["6dof"]


# --- the command line ----------------------------------------------------------------


@pytest.mark.slow
def test_track_command_writes_its_files(tmp_path):
    from click.testing import CliRunner

    from compensation.cli import main
    from robotprog.export import read_joint_csv

    part = ROOT / "samples" / "xiong2020-blade" / "part.toml"
    cell = ROOT / "samples" / "cells" / "kr210-flank.toml"
    args = ["track", str(part), "--cell", str(cell), "--mode", "6dof", "-o", str(tmp_path)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    out = tmp_path / "xiong2020-blade" / "track"
    report = json.loads((out / "track.json").read_text())
    before, after = report["iterations"]
    assert before["name"] == "uncorrected" and after["name"] == "corrected"
    # The default world's arm: about 0.5 mm off uncorrected, a few hundredths with the loop.
    assert 0.3 < before["position_mean_mm"] < 0.8
    assert after["position_mean_mm"] < 0.1 * before["position_mean_mm"]
    rows = np.loadtxt(out / "track.csv", delimiter=",", comments="#", skiprows=2)
    assert rows.shape[1] == 15 and np.all(np.diff(rows[:, 0]) > 0)
    assert (out / "track.png").read_bytes()[:4] == b"\x89PNG"
    joints = read_joint_csv(out / "program" / "joints.csv")
    assert joints.q_deg.shape[1] == 6 and (out / "program" / "krl").is_dir()
    assert "corrected" in res.output and "uncorrected" in res.output
