"""Dynamic execution: statics, the rigid limit, energy, modes, friction, load release, the
integrator against a reference solver, and the interface shared with the quasi-static path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

from cam import se3
from cam.part import load_part
from cam.plan import plan_tool_path
from compensation.effects import CuttingForce, ExecutionContext, JointCompliance
from robotprog.cell import load_cell
from robotprog.dynamics import (
    DriveParams,
    DriveState,
    drive_params,
    equilibrium,
    excite,
    execute_dynamic,
    modes,
    simulate,
    tcp_frame,
)
from robotprog.execution import execute
from robotprog.ik import solve_path
from robotprog.program import RobotProgram, build_program
from robotprog.robot import MDHJoint, Robot, build_mdh_model
from tests.conftest import ROOT

CELLS = ROOT / "samples" / "cells"


@pytest.fixture(scope="module")
def kr210():
    return load_cell(CELLS / "kr210-flank.toml")


@pytest.fixture(scope="module")
def blade(kr210):
    """The xiong2020 blade's program in the KR 210 cell (about 7 s at 4 ms)."""
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    return part, build_program(kr210, cl, solve_path(kr210, cl.tip, cl.axis))


def _hold(cell, q, duration: float, cycle: float = 0.004) -> RobotProgram:
    """A program that holds q (n,) for ``duration`` s."""
    t = np.arange(0.0, duration + 1e-12, cycle)
    z = np.zeros(t.size)
    return RobotProgram(t, np.tile(q, (t.size, 1)), z, z, cell)


def _head(prog: RobotProgram, duration: float) -> RobotProgram:
    """The program's first ``duration`` s."""
    k = int(np.searchsorted(prog.t, duration)) + 1
    return RobotProgram(
        prog.t[:k], prog.q[:k], prog.feed[:k], prog.cl_index[:k], prog.cell, prog.cl
    )


def _rhs(robot, p: DriveParams, x, u):
    """The drives' and links' equations written out again from the module docstring, with
    Pinocchio's ABA for the links (the reference for the integrator)."""
    n = p.n
    q, v, th, w = x[:n], x[n : 2 * n], x[2 * n : 3 * n], x[3 * n :]
    spring = p.stiffness * (th - q) + p.damping * (w - v)
    a = pin.aba(robot.model, robot.data, q, v, spring)
    friction = p.coulomb * np.tanh(w / p.coulomb_velocity) + p.viscous * w
    return np.concatenate([v, a, w, (u - spring - friction) / p.rotor_inertia])


# --- statics --------------------------------------------------------------------------


def test_gravity_deflection_settles_to_the_closed_form(kr210, blade):
    robot = kr210.robot
    q0 = blade[1].q[0]
    p = drive_params(robot).replace(sag_compensation=False)
    # From rest with relaxed gears and empty integrators: the arm sags, the servos settle.
    run = simulate(robot, [0.0, 2.0], np.vstack([q0, q0]), p, state0=DriveState.at_rest(q0))
    g = pin.computeGeneralizedGravity(robot.model, robot.data, run.q_link[-1])
    deflection = run.q_link[-1] - run.q_motor[-1]
    assert np.abs(run.q_link[0] - run.q_link[-1]).max() > 1e-4  # it did move
    np.testing.assert_allclose(deflection, -g / robot.stiffness, rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(run.q_motor[-1], q0, atol=1e-9)  # PI: no position error
    # With the sag compensated the arm side reaches the reference instead.
    comp = simulate(robot, [0.0, 2.0], np.vstack([q0, q0]), drive_params(robot))
    assert comp.tcp_error.max() < 1e-6


@pytest.mark.parametrize("cell_file", ["kr210-flank.toml", "irb2400-holds-part.toml"])
def test_tool_force_deflection_matches_joint_compliance(cell_file, blade):
    cell = load_cell(CELLS / cell_file)
    robot = cell.robot
    q0 = blade[1].q[0] if cell_file.startswith("kr210") else (robot.lower + robot.upper) / 2
    prog = _hold(cell, q0, 2.0)
    # A force and moment on the tool at its tip, part frame; switched on at 0.2 s.
    W = np.where(prog.t[:, None] >= 0.2, [[400.0, -250.0, 300.0, 2e4, -1e4, 5e3]], 0.0)
    loaded = execute_dynamic(prog, wrench=W)
    free = execute_dynamic(prog)
    T1, T0 = loaded.T_part_tool[-1], free.T_part_tool[-1]
    dp = T1[:3, 3] - T0[:3, 3]
    dw = se3.log_se3(T1 @ se3.invert(T0))[3:]
    # The quasi-static effect with the same stiffness: J K^-1 J^T W at the tip.
    ctx = ExecutionContext(
        prog.t[-1:], prog.q[-1:], prog.tcp_path()[-1:], np.zeros(1), cell, None, W[-1:]
    )
    xi = JointCompliance.from_robot(robot).apply(ctx)[0]
    p_tip = prog.tcp_path()[-1, :3, 3]
    dp_ref = xi[:3] + np.cross(xi[3:], p_tip)
    assert np.linalg.norm(dp_ref) > 1e-3  # a deflection worth comparing (mm)
    assert np.linalg.norm(dp - dp_ref) < 0.01 * np.linalg.norm(dp_ref)
    assert np.linalg.norm(dw - xi[3:]) < 0.01 * np.linalg.norm(xi[3:])


def test_equilibrium_in_steady_motion_carries_friction_and_coriolis(kr210, blade):
    robot = kr210.robot
    q0, qd = blade[1].q[0], np.array([0.1, -0.05, 0.08, 0.3, -0.2, 0.4])
    p = drive_params(robot)
    st = equilibrium(robot, q0, p, qd=qd)
    h = pin.nonLinearEffects(robot.model, robot.data, st.q_link, qd)
    tol = 1e-9 * np.abs(h).max()
    np.testing.assert_allclose(robot.stiffness * (st.q_motor - st.q_link), h, rtol=0, atol=tol)
    friction = p.coulomb * np.tanh(qd / p.coulomb_velocity) + p.viscous * qd
    np.testing.assert_allclose(p.ki * st.integral, h + friction, rtol=0, atol=tol)


# --- the rigid limit and energy -------------------------------------------------------


def test_rigid_limit_tracks_the_reference(kr210, blade):
    robot = kr210.robot
    q0 = blade[1].q[0]
    t = np.arange(0.0, 0.5 + 1e-12, 0.004)
    s = np.clip(t / 0.4, 0.0, 1.0)
    move = 0.05 * (10 * s**3 - 15 * s**4 + 6 * s**5)  # minimum jerk, 0.05 rad in 0.4 s
    q_ref = q0 + move[:, None] * np.array([1.0, -1.0, 1.0, 0.0, 0.0, 0.0])
    errors = []
    for scale in (1.0, 16.0, 256.0):
        # Stiffer gears let the servos be faster (their bandwidth ~ sqrt(K / J)).
        stiff = replace(robot, stiffness=robot.stiffness * scale)
        r = np.sqrt(scale)
        p = drive_params(
            stiff,
            velocity_bandwidth_hz=(12 * r,) * 3 + (40 * r,) * 3,
            position_gain=75 * r,
            servo_dt=1e-3 / r,
        )
        errors.append(simulate(stiff, t, q_ref, p).tcp_error.max())
    assert errors[0] > 0.01  # the flexible robot misses by tens of um
    assert errors[1] < 0.2 * errors[0] and errors[2] < 0.2 * errors[1]


def test_energy_is_conserved_without_control_friction_and_damping(kr210, blade):
    robot = kr210.robot
    q0 = blade[1].q[0]
    v0 = np.array([0.3, -0.2, 0.4, 1.0, -1.0, 2.0])
    model, data = robot.model, robot.data
    drift = []
    for dt in (1e-3, 5e-4):
        p = drive_params(robot).replace(
            kp=0.0,
            kv=0.0,
            ti=np.inf,
            coulomb=0.0,
            viscous=0.0,
            damping=0.0,
            sag_compensation=False,
            servo_dt=dt,
        )
        state = DriveState(q0, v0, q0, v0, np.zeros(6))  # the arm falls and swings for 2 s
        run = simulate(robot, [0.0, 2.0], np.vstack([q0, q0]), p, state0=state)
        kinetic = np.array(
            [
                pin.computeKineticEnergy(model, data, q, v)
                for q, v in zip(run.q_link, run.qd_link, strict=True)
            ]
        )
        potential = np.array([pin.computePotentialEnergy(model, data, q) for q in run.q_link])
        rotors = 0.5 * np.sum(p.rotor_inertia * run.qd_motor**2, axis=1)
        gears = 0.5 * np.sum(p.stiffness * (run.q_motor - run.q_link) ** 2, axis=1)
        E = kinetic + potential + rotors + gears
        assert np.abs(run.q_link - q0).max() > 1.0  # large, nonlinear motion
        drift.append(np.abs(E - E[0]).max() / np.ptp(kinetic))
    assert drift[0] < 1e-4
    assert drift[0] / drift[1] > 3.0  # second order in the step


# --- integrator against a reference solver ------------------------------------------


def test_integrator_matches_a_reference_solver(kr210, blade):
    # Axis 6's gear on its tiny link inertia rings at 7 kHz, which would take an explicit
    # reference solver millions of steps: softened 100 times (to 720 Hz) for this test.
    robot = replace(kr210.robot, stiffness=kr210.robot.stiffness * [1, 1, 1, 1, 1, 0.01])
    q0 = blade[1].q[0]
    errors = []
    for dt in (1e-3, 5e-4):
        p = drive_params(robot).replace(servo_dt=dt)
        start = DriveState.at_rest(q0)  # the arm sags into its gears, the servos catch it
        run = simulate(robot, [0.0, 0.05], np.vstack([q0, q0]), p, state0=start)
        # Replay the run's servo torques (held per period) through DOP853, tight tolerances.
        x = np.concatenate([q0, np.zeros(6), q0, np.zeros(6)])
        for k in range(len(run) - 1):
            sol = solve_ivp(
                lambda _t, y, u=run.tau_motor[k], p=p: _rhs(robot, p, y, u),
                (0.0, dt),
                x,
                method="DOP853",
                rtol=1e-11,
                atol=1e-14,
            )
            x = sol.y[:, -1]
        moved = np.abs(run.q_link[-1] - q0).max()
        assert moved > 1e-4
        err = max(np.abs(run.q_link[-1] - x[:6]).max(), np.abs(run.q_motor[-1] - x[12:18]).max())
        errors.append(err / moved)
        vmax = np.abs(run.qd_link).max()
        assert np.abs(run.qd_link[-1] - x[6:12]).max() < 1e-3 * vmax
    assert errors[0] < 3e-3
    assert errors[0] / errors[1] > 3.0  # second order in the step


# --- modes ----------------------------------------------------------------------------


def _one_joint(M: float) -> Robot:
    """One link of inertia M (kg m^2) about a vertical axis (no gravity torque)."""
    model = build_mdh_model([MDHJoint("j1", 1, 0.0, 0.0, 0.0, 0.0)], masses=[M * 1e3])
    return Robot(
        "one-joint",
        model,
        np.array([-3.0]),
        np.array([3.0]),
        np.array([1.0]),
        np.array([1e4]),
        model.getFrameId("flange"),
    )


def test_modes_of_one_joint_match_the_two_mass_closed_form():
    M, B, K, D, F = 0.5, 1.0, 4.0e4, 8.0, 2.0
    kv, kp, ti = 60.0, 40.0, 0.1
    robot = _one_joint(M)
    p = DriveParams(
        gear_ratio=[100.0],
        motor_inertia=[B / 100.0**2],
        stiffness=[K],
        damping=[D],
        kp=[kp],
        kv=[kv],
        ti=[ti],
        coulomb=[0.0],
        viscous=[F],
    )
    # det of the closed loop, written out: with c = D s + K,
    # T_i s [(B s^2 + F s)(M s^2 + c) + c M s^2] + K_v (T_i s + 1)(s + K_p)(M s^2 + c).
    c = np.array([D, K])
    Ms2c = np.polyadd([M, 0.0, 0.0], c)
    P = np.polyadd(
        np.polymul([ti, 0.0], np.polyadd(np.polymul([B, F, 0.0], Ms2c), np.polymul(c, [M, 0, 0]))),
        kv * np.polymul(np.polymul([ti, 1.0], [1.0, kp]), Ms2c),
    )
    roots = np.roots(P)
    roots = roots[roots.imag > 0]
    roots = roots[np.argsort(np.abs(roots))]
    m = modes(robot, np.zeros(1), p)
    np.testing.assert_allclose(m.frequency_hz, np.abs(roots) / (2 * np.pi), rtol=1e-7)
    np.testing.assert_allclose(m.damping, -roots.real / np.abs(roots), rtol=1e-6)
    assert list(m.kind) == ["servo", "elastic"]
    # Without control and losses: one free two-mass mode, w^2 = K (1/B + 1/M).
    free = modes(robot, np.zeros(1), p.replace(kv=0.0, kp=0.0, ti=np.inf, damping=0.0, viscous=0.0))
    assert free.frequency_hz.size == 1
    np.testing.assert_allclose(
        free.frequency_hz[0], np.sqrt(K * (1 / B + 1 / M)) / (2 * np.pi), rtol=1e-9
    )


def test_modes_along_the_blade_path_lie_in_the_papers_ranges(kr210, blade):
    robot = kr210.robot
    p = drive_params(robot)
    T_ft = tcp_frame(kr210)
    prog = blade[1]
    along = [modes(robot, q, p, T_flange_tcp=T_ft) for q in prog.q[:: len(prog) // 8]]
    servo = np.array([m.servo_hz for m in along])
    elastic = np.array([m.elastic_hz for m in along])
    assert np.all((servo > 10) & (servo < 20)), servo
    assert np.all((elastic > 7) & (elastic < 35)), elastic
    assert np.ptp(servo) > 0 and np.ptp(elastic) > 0  # they move along the path
    assert all(m.damping.min() > 0.05 for m in along)  # stable, a visible resonance
    # A stretched arm (the inertia of axes 2 and 3 triples) moves them far more.
    stretched = modes(robot, np.array([0.0, -0.2, 0.4, 0.3, 0.9, 0.0]), p, T_flange_tcp=T_ft)
    assert stretched.frequency_hz[0] < 0.8 * min(servo.min(), elastic.min())
    assert stretched.damping.min() > 0


# --- friction and the load release --------------------------------------------------


@pytest.mark.parametrize("speed", [0.2, 1e-2])  # full Coulomb; tanh(1) of it
def test_constant_velocity_shows_the_friction_torque(kr210, blade, speed):
    robot = kr210.robot
    q0 = blade[1].q[0]
    p = drive_params(robot)
    t = np.arange(0.0, 1.3 + 1e-12, 0.001)
    s = np.clip(t / 0.3, 0.0, 1.0)
    ramp = np.where(t < 0.3, 0.3 * (s**3 - s**4 / 2), t - 0.15)  # velocity 0 -> 1, smooth
    q_ref = np.tile(q0, (t.size, 1))
    q_ref[:, 0] += speed * ramp  # axis 1: vertical, no gravity, no Coriolis from itself
    run = simulate(robot, t, q_ref, p)
    window = run.t > 0.8
    np.testing.assert_allclose(run.qd_motor[window, 0], speed, rtol=1e-3)
    expected = p.coulomb[0] * np.tanh(speed / p.coulomb_velocity) + p.viscous[0] * speed
    np.testing.assert_allclose(run.tau_motor[window, 0], expected, rtol=5e-3)


def test_load_release_rings_at_the_first_mode(kr210, blade):
    robot = kr210.robot
    q0 = blade[1].q[0]
    p = drive_params(robot).replace(coulomb=0.0)  # linear friction: the linearised model holds
    T_ft = tcp_frame(kr210)
    F = np.array([300.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 300 N along base x at the tool tip
    t_off = 0.05

    def load(t, q, qd):
        return F if t < t_off else np.zeros(6)

    run = simulate(robot, [0.0, 1.5], np.vstack([q0, q0]), p, wrench=load, T_flange_tcp=T_ft)
    # y_n - y_r: the arm's deflection from its resolvers' pose (the milling-ILC paper's G_K f).
    d = (run.T_tcp_arm - run.T_tcp_resolver)[:, 0, 3]
    after = d[run.t > t_off + 1e-9]
    after = after - after[-1]
    spectrum = np.abs(np.fft.rfft(after, 2**15))
    f = np.fft.rfftfreq(2**15, p.servo_dt)
    peak = f[np.argmax(np.where(f > 2.0, spectrum, 0.0))]
    first = modes(robot, q0, p, T_flange_tcp=T_ft).frequency_hz[0]
    assert abs(peak - first) < 0.05 * first, (peak, first)
    assert 7 < peak < 20
    ring = np.abs(after)
    assert ring[:100].max() > 1e-3 and ring[-300:].max() < 1e-3 * ring[:100].max()  # decays
    assert run.wrench[0, 0] != 0 and not run.wrench[-1].any()  # the F/T signal saw it


# --- experiments and the interface ---------------------------------------------------


def test_excitation_response_is_linear_in_a_small_signal(kr210, blade):
    robot = kr210.robot
    q0 = blade[1].q[0]
    p = drive_params(robot).replace(coulomb=0.0)
    t = np.arange(0.0, 0.6, 0.004)
    rng = np.random.default_rng(7)
    phases = rng.uniform(0, 2 * np.pi, (6, 6))
    freqs = np.array([2.0, 5.0, 9.0, 14.0, 21.0, 30.0])  # a multisine per joint, Hz
    window = np.sin(np.pi * t / t[-1])[:, None] ** 2  # starts and ends at rest
    sig = 1e-4 * window * np.sin(2 * np.pi * freqs * t[:, None] + phases[:, 0])
    base = excite(robot, q0, 0 * sig, 0.004, p)
    one = excite(robot, q0, sig, 0.004, p)
    two = excite(robot, q0, 2 * sig, 0.004, p)
    np.testing.assert_allclose(one.q_ref[::4], q0 + sig, atol=1e-15)  # the reference given
    d1 = one.T_tcp_arm[:, :3, 3] - base.T_tcp_arm[:, :3, 3]
    d2 = two.T_tcp_arm[:, :3, 3] - base.T_tcp_arm[:, :3, 3]
    assert np.abs(d1).max() > 0.05  # a response the tracker sees (mm)
    np.testing.assert_allclose(d2, 2 * d1, rtol=0, atol=2e-3 * np.abs(d1).max())


def test_run_resamples_onto_its_own_samples_exactly(kr210, blade):
    prog = _head(blade[1], 0.3)
    run = simulate(kr210.robot, prog.t, prog.q, drive_params(kr210.robot))
    sub = run.at(run.t[::4])
    np.testing.assert_array_equal(sub.q_link, run.q_link[::4])
    np.testing.assert_allclose(sub.T_tcp_arm, run.T_tcp_arm[::4], atol=1e-12)
    np.testing.assert_allclose(sub.wrench, run.wrench[::4], atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        run.at([run.t[-1] + 1.0])


def test_arm_hook_of_execute_leaves_the_quasi_static_path_as_it_was(blade):
    part, prog = blade
    prog = prog.resample(0.02)
    effects = [CuttingForce.from_material(part.material), JointCompliance.from_robot(prog.robot)]
    plain = execute(prog, part, effects)
    hooked = execute(prog, part, effects, arm=lambda ctx: ctx.T_part_tool)
    np.testing.assert_array_equal(hooked.T_part_tool, plain.T_part_tool)
    assert hooked.iterations == plain.iterations


def test_execute_dynamic_through_the_cut_entry(blade):
    part, prog = blade
    head = _head(prog, 1.2)  # the cutter enters the material at about 0.7 s
    force = CuttingForce.from_material(part.material)
    dyn = execute_dynamic(head, part, [force])
    quasi = execute(head, part, [force, JointCompliance.from_robot(head.robot)])
    assert dyn.converged and dyn.T_part_tool.shape == (len(head), 4, 4)
    np.testing.assert_allclose(dyn.radius, quasi.radius)
    assert np.abs(dyn.wrench).max() > 1.0  # the cutting force came through
    assert len(dyn.run) == int(np.ceil(head.t[-1] / 1e-3 - 1e-9)) + 1
    # The tool is pushed off the material as in the quasi-static model, by the same order.
    cut = quasi.context.engagement.radial_depth > 0
    nominal = head.tcp_path()[:, :3, 3]
    m = quasi.context.engagement.material_dir
    push_d = np.einsum("ni,ni->n", dyn.T_part_tool[:, :3, 3] - nominal, m)[cut]
    push_q = np.einsum("ni,ni->n", quasi.T_part_tool[:, :3, 3] - nominal, m)[cut]
    assert np.all(push_q < 0) and np.median(push_d) < 0
    assert 0.5 < np.median(push_d) / np.median(push_q) < 2.0
    with pytest.raises(ValueError, match="JointCompliance"):
        execute_dynamic(head, part, [force, JointCompliance.from_robot(head.robot)])
    with pytest.raises(ValueError, match="part"):
        execute_dynamic(head, None, [force])


@pytest.mark.slow
def test_blade_dynamic_execution_agrees_with_the_quasi_static_one_in_steady_cutting(blade):
    part, prog = blade
    force = CuttingForce.from_material(part.material)
    dyn = execute_dynamic(prog, part, [force])
    free = execute_dynamic(prog)
    quasi = execute(prog, part, [force, JointCompliance.from_robot(prog.robot)])
    assert dyn.converged and quasi.converged
    nominal = prog.tcp_path()[:, :3, 3]
    # Without force the servos follow the program to within tens of um.
    assert np.linalg.norm(free.T_part_tool[:, :3, 3] - nominal, axis=1).max() < 0.1
    # In steady cutting (away from entry and exit) the dynamic deflection is the static one.
    cutting = np.flatnonzero(np.isfinite(quasi.context.engagement.commanded_depth))
    inner = cutting[(cutting > cutting[0] + 50) & (cutting < cutting[-1] - 50)]
    d_dyn = (dyn.T_part_tool[:, :3, 3] - free.T_part_tool[:, :3, 3])[inner]
    d_qs = (quasi.T_part_tool[:, :3, 3] - nominal)[inner]
    rel = np.linalg.norm(d_dyn - d_qs, axis=1) / np.linalg.norm(d_qs, axis=1)
    assert np.median(rel) < 0.05 and rel.max() < 0.15
