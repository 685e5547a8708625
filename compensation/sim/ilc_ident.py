"""Identification experiments on the dynamic robot model for the ILC laws: chirps and
multisines around configurations of the path, measured with tracker-like noise (seeded),
fitted by :mod:`robotprog.ident`.

Models per Cartesian axis of the tool tip in the part frame (mm), or per joint (rad);
forces in part-frame axes (N). Which experiment serves which law: docs/methods/ilc.md.
"""

from __future__ import annotations

import numpy as np

from compensation.sim.ilc_plant import (
    FORCE_SIGMA_N,
    ROTATION_LEVER_MM,
    ILCSetup,
    force_part_frame,
    rotation_log,
    sag_offset,
    tool_jacobians,
    tool_poses_at,
)
from robotprog import ident
from robotprog import ilc as ilclaw
from robotprog.dynamics import excite, simulate, tcp_frame
from robotprog.program import RobotProgram

__all__ = [
    "identify_armside",
    "identify_compliance",
    "identify_impulse_responses",
    "identify_local_arx",
]


def _multisine(setup: ILCSetup, period_samples: int, f_min: float, f_max: float, amplitude, seed):
    """A random-phase multisine of two periods of ``period_samples`` at the cell's cycle
    (f_min to f_max Hz, ``amplitude`` peak), faded in over 64 samples, its phases from
    the seed (setup.seed, *seed)."""
    return ident.multisine(
        setup.cell.cycle,
        period_samples,
        2,
        f_min,
        f_max,
        amplitude,
        crest="random",
        seed=[setup.seed, *seed],
        ramp_samples=64,
    )


def _cartesian_experiment(setup: ILCSetup, q0: np.ndarray, signal: np.ndarray, axis: int, k):
    """Excite the tool tip along part-frame ``axis`` by signal (M,) mm around q0 (n,);
    returns the tracker's measured tip displacement (M,) mm along that axis at the
    program's cycle."""
    cell = setup.cell
    dt = cell.cycle
    J = tool_jacobians(cell, q0[None])[0]
    x = np.zeros(6)
    x[axis] = 1.0
    dq = np.linalg.solve(J, x)
    run = excite(
        cell.robot, q0, signal[:, None] * dq, dt, setup.params, T_flange_tcp=tcp_frame(cell)
    )
    t = dt * np.arange(len(signal))
    tip = tool_poses_at(cell, run.at(t).q_link)[:, :3, 3]
    p0 = tool_poses_at(cell, q0[None])[0, :3, 3]
    return tip[:, axis] - p0[axis] + setup.rng(k).standard_normal(len(signal)) * setup.sigma


def _configurations(program: RobotProgram, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n configurations evenly spaced in distance along the path (n, n_joints), and the
    path distance (N,) mm."""
    d = ilclaw.path_distance(program.tcp_path()[:, :3, 3])
    if d[-1] <= 0:
        d = np.arange(len(program), dtype=float)
    idx = np.searchsorted(d, np.linspace(d[0], d[-1], n)).clip(0, len(program) - 1)
    return program.q[idx], d


def identify_armside(
    setup: ILCSetup,
    na: int = 3,
    nb: int = 3,
    nk: int = 1,
    duration: float = 4.0,
    f_max: float = 30.0,
    amplitude: float = 0.2,
):
    """G_R per Cartesian axis: ARX (na, nb, nk) fits from chirp experiments (0.5 to
    ``f_max`` Hz, ``amplitude`` mm) at the middle of the path. Returns (3,) ARX results
    and their simulation fits (3,) % on the data."""
    q0, _ = _configurations(setup.program, 3)
    dt = setup.cell.cycle
    c = ident.chirp(dt, duration, 0.5, f_max, amplitude, ramp=0.25)
    models, fits = [], []
    for i in range(3):
        y = _cartesian_experiment(setup, q0[1], np.asarray(c.u), i, 1000 + i)
        m = ident.arx(c.u, y, na, nb, nk, dt=dt)
        models.append(m)
        fits.append(ident.nrmse_fit(y, ident.simulate(m.b, m.a, c.u)))
    return tuple(models), np.array(fits)


def identify_local_arx(
    setup: ILCSetup,
    n_models: int = 3,
    na: int = 5,
    nb: int = 3,
    nk: int = 1,
    f_max: float = 40.0,
    amplitude: float = 0.5,
    realisations: int = 2,
):
    """N_m local ARX models per Cartesian axis at configurations evenly spaced along the
    path, each from ``realisations`` random-phase multisines (<= f_max Hz, ``amplitude``
    mm peak), and the hat weights (N, N_m) of the path distance. Returns (models: list of
    3 lists of N_m (b, a), weights, fits (3, N_m) %)."""
    qs, d = _configurations(setup.program, n_models)
    dt = setup.cell.cycle
    models = [[None] * n_models for _ in range(3)]
    fits = np.zeros((3, n_models))
    for j, q0 in enumerate(qs):
        for i in range(3):
            us, ys = [], []
            for s in range(realisations):
                ms = _multisine(setup, 256, 0.5, f_max, amplitude, (j, i, s))
                k = 2000 + 100 * j + 10 * i + s
                us.append(np.asarray(ms.u))
                ys.append(_cartesian_experiment(setup, q0, np.asarray(ms.u), i, k))
            m = ident.arx(us, ys, na, nb, nk, dt=dt)
            models[i][j] = (np.asarray(m.b), np.asarray(m.a))
            fits[i, j] = ident.nrmse_fit(ys[-1], ident.simulate(m.b, m.a, us[-1]))
    return models, ilclaw.hat_weights(d, n_models), fits


def identify_compliance(
    setup: ILCSetup, amplitude: float = 200.0, f_max: float = 30.0, na: int = 4, nb: int = 4
):
    """G_K: force (N, part frame, as the wrist sensor measures it) -> deflection of the
    tool tip from its resolver-side pose (mm), a 3 x 3 matrix of ARX (na, nb, nk = 0)
    models from one force multisine per axis (``amplitude`` N peak, <= f_max Hz) at the
    middle of the path; the deflection measured by the tracker against the resolvers.
    Returns ({(i, j): (b, a)}, static compliance (3, 3) mm/N)."""
    cell = setup.cell
    robot = cell.robot
    dt = cell.cycle
    q0 = _configurations(setup.program, 3)[0][1]
    T_ft = tcp_frame(cell)
    R_base_part = (np.linalg.inv(cell.T_world_base) @ cell.T_part)[:3, :3]
    if cell.setup != "robot_holds_spindle":
        R_base_part = (robot.fk_many(q0[None])[0] @ cell.T_part)[:3, :3]
    tfs, static = {}, np.zeros((3, 3))
    for j in range(3):
        ms = _multisine(setup, 512, 0.3, f_max, amplitude, (7, j))
        F = np.zeros((len(ms.u), 3))
        F[:, j] = ms.u
        W = np.hstack([F @ R_base_part.T, np.zeros((len(F), 3))])
        if cell.setup != "robot_holds_spindle":
            W = -W  # the process force on the part is the reaction of the tool's
        t = ms.t
        q_ref = np.tile(q0, (len(t), 1))
        run = simulate(robot, t, q_ref, setup.params, wrench=W, T_flange_tcp=T_ft).at(t)
        rng = setup.rng(3000 + j)
        q_res = run.q_motor - sag_offset(robot, setup.params, run.q_ref)
        T_bf = robot.fk_many(q_res)
        y_res = cell.tool_in_part(T_bf)[:, :3, 3]
        y_arm = tool_poses_at(cell, run.q_link)[:, :3, 3]
        y_arm = y_arm + rng.standard_normal(y_arm.shape) * setup.sigma
        f = force_part_frame(cell, T_bf, run.wrench[:, :3])
        f = f + rng.standard_normal(f.shape) * FORCE_SIGMA_N
        defl = y_arm - y_res
        defl = defl - defl[:32].mean(axis=0)  # the unloaded start: the kinematic zero
        for i in range(3):
            m = ident.arx(f[:, j], defl[:, i], na, nb, 0, dt=dt)
            tfs[(i, j)] = (np.asarray(m.b), np.asarray(m.a))
            static[i, j] = m.b.sum() / m.a.sum()
    return tfs, static


def identify_impulse_responses(
    setup: ILCSetup, n_taps: int = 40, f_max: float = 40.0, amplitude: float = 2e-4
) -> np.ndarray:
    """g (n, n_taps): per joint, the impulse response from the joint reference to the
    arm-side joint angle (rad/rad), from a multisine on that joint at the middle of the
    path; the arm-side angle is the 6-D tracker's pose error mapped through the inverse
    Jacobian (as in the ILC runs). Ridge-regularised least squares (:func:`ident.fir`)."""
    cell = setup.cell
    dt = cell.cycle
    q0 = _configurations(setup.program, 3)[0][1]
    n = q0.size
    J = tool_jacobians(cell, q0[None])[0]
    T0 = tool_poses_at(cell, q0[None])[0]
    g = np.zeros((n, n_taps))
    for j in range(n):
        ms = _multisine(setup, 256, 0.5, f_max, amplitude, (11, j))
        sig = np.zeros((len(ms.u), n))
        sig[:, j] = ms.u
        run = excite(cell.robot, q0, sig, dt, setup.params, T_flange_tcp=tcp_frame(cell))
        T = tool_poses_at(cell, run.at(ms.t).q_link)
        rng = setup.rng(4000 + j)
        dx = np.hstack([T[:, :3, 3] - T0[:3, 3], rotation_log(T[:, :3, :3] @ T0[:3, :3].T)])
        dx[:, :3] += rng.standard_normal((len(dx), 3)) * setup.sigma
        dx[:, 3:] += rng.standard_normal((len(dx), 3)) * setup.sigma / ROTATION_LEVER_MM
        dq = np.linalg.solve(J, dx.T).T
        g[j] = ident.fir(
            ms.u, dq[:, j], n_taps, reg=1e-3 * float(ms.u @ ms.u) / len(ms.u), dt=dt
        ).taps
    return g
