"""Offline ILC of a robot program on robomill's dynamic robot model, end to end.

Each method runs the papers' pipeline on the simulated cell (:mod:`robotprog.dynamics`) in a
world (:mod:`compensation.world`):

1. identification experiments on the dynamic model around configurations of the path
   (chirp or multisine, tracker-like noise on the measured outputs, seeded), giving the
   models the laws need, by :mod:`robotprog.ident`;
2. iterations (:func:`robotprog.ilc.run_ilc`): the program runs on the dynamic model with
   the world's effects (cutting force, tool-pose effects, non-repeatable noise: every run
   draws new noise streams), is measured, and the reference is corrected by the law;
   divergence stops the run with the best program kept;
3. the corrected :class:`~robotprog.program.RobotProgram` (a joint correction) and its files.

The ILC sees only identified models and measurements, never the execution model.

Coordinates. armside, force and norm-optimal work per Cartesian axis on the tool tip's
position in the part frame (x, y, z, mm), as the milling and elastic-robot papers do per
axis; the correction u (N, 3) mm is a translation of the tool tip, applied to the joints by
the inverse tool Jacobian of the nominal program (corrections are tenths of a mm, where
the first-order map is exact to nm). els works in joint space (rad): the 6-D tracker
error (translation mm, rotation rad, part frame) is mapped to joints by the inverse
Jacobian (:func:`robotprog.ilc.cartesian_to_joint`), the path-accuracy paper's way.

Measurements: the arm side is a tracker on the tool tip (white noise sigma from the
world's tracker MPE at the part's distance, no probe), with a 6-D option for els
(orientation noise sigma / ``ROTATION_LEVER_MM``); the force ILC uses only the resolvers
(with the controller's own gravity sag compensation taken back out, which the controller
knows) and a wrist force sensor (``FORCE_SIGMA_N``). The world's JointCompliance effect is
left out: the dynamic model carries its own gear compliance.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from cam import atomic
from cam.part import Part
from compensation.world import World, reseeded
from metrology.tracker import CHI3_95
from robotprog import ident
from robotprog import ilc as ilclaw
from robotprog.dynamics import DriveParams, drive_params, excite, execute_dynamic, simulate
from robotprog.dynamics import tcp_frame as _tcp_frame
from robotprog.program import RobotProgram

__all__ = [
    "FORCE_SIGMA_N",
    "METHODS",
    "ROTATION_LEVER_MM",
    "ILCRun",
    "ILCSetup",
    "Measured",
    "cartesian_correction",
    "corrected_program",
    "identify_armside",
    "identify_compliance",
    "identify_impulse_responses",
    "identify_local_arx",
    "ilc_setup",
    "measure",
    "run_method",
    "tool_jacobians",
    "write_ilc",
]

METHODS = ("armside", "force", "norm-optimal", "els")
FORCE_SIGMA_N = 0.5  # wrist force sensor noise, N per axis (a few tenths of a N is usual)
ROTATION_LEVER_MM = 200.0  # a 6-D tracker's orientation noise: its position noise / 200 mm


@dataclass(frozen=True, eq=False)
class ILCSetup:
    """The simulated cell an ILC runs in.

    program : the nominal program; part : the machined part, or None for a run in air
    (no cutting, no effects); world : the world whose effects act (JointCompliance left
    out) or None; params : drive parameters of the dynamic model; sigma : tracker noise
    per axis, mm; seed : first seed of the runs' noise (identification uses seed + 1000
    onwards, iteration k seed + k)."""

    program: RobotProgram
    part: Part | None
    world: World | None
    params: DriveParams
    sigma: float
    seed: int

    @property
    def cell(self):
        return self.program.cell

    def effects(self, k: int) -> list:
        """The world's effects for run k, their random streams reseeded (non-repeatable)."""
        if self.world is None or self.part is None:
            return []
        w = reseeded(self.world, self.seed + k)
        return [e.effect for e in w.effects if type(e.effect).__name__ != "JointCompliance"]

    def rng(self, k: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, k])


def ilc_setup(
    program: RobotProgram,
    part: Part | None = None,
    world: World | None = None,
    *,
    params: DriveParams | None = None,
    sigma: float | None = None,
    seed: int | None = None,
) -> ILCSetup:
    """An :class:`ILCSetup`: the tracker sigma (mm) defaults to the world's tracker MPE at
    the part's distance over CHI3_95 (a reflector, no T-probe), 0.01 mm without a world;
    the seed defaults to the world's."""
    cell = program.cell
    if sigma is None:
        if world is None:
            sigma = 0.01
        else:
            tr = world.tracker
            p_world = (cell.T_part if cell.setup == "robot_holds_spindle" else np.eye(4))[:3, 3]
            d = np.linalg.norm(p_world - tr.T_world_tracker[:3, 3])
            sigma = (tr.mpe_const + tr.mpe_per_m * d / 1000.0) / CHI3_95
    if seed is None:
        seed = world.seed if world is not None else 0
    p = drive_params(cell.robot) if params is None else params
    return ILCSetup(program, part, world, p, float(sigma), int(seed))


# --- kinematics: tool Jacobians and Cartesian corrections ---------------------------------


def _tool_poses(cell, q: np.ndarray) -> np.ndarray:
    return cell.tool_in_part(cell.robot.fk_many(q))


def _rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (k, 3) of rotation matrices (k, 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def tool_jacobians(cell, q: np.ndarray, h: float = 1e-7) -> np.ndarray:
    """(N, 6, 6): d(tool tip position mm, tool rotation rad) / d(joints rad) in the part
    frame at q (N, n), by central differences of the cell's forward kinematics (any setup:
    the robot may hold the spindle or the part)."""
    q = np.asarray(q, float)
    N, n = q.shape
    J = np.empty((N, 6, n))
    for j in range(n):
        dq = np.zeros(n)
        dq[j] = h
        Tp, Tm = _tool_poses(cell, q + dq), _tool_poses(cell, q - dq)
        J[:, :3, j] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        dR = Tp[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2)  # spatial (part frame)
        J[:, 3:, j] = _rotation_log(dR) / (2 * h)
    return J


def cartesian_correction(program: RobotProgram, u: np.ndarray, jacobians=None) -> np.ndarray:
    """Joint correction dq (N, n) rad that moves the tool tip by u (N, 3) mm (part frame)
    and keeps its orientation: the inverse tool Jacobian of the nominal program."""
    J = tool_jacobians(program.cell, program.q) if jacobians is None else jacobians
    u = np.asarray(u, float)
    x = np.hstack([u, np.zeros_like(u)])
    return ilclaw.cartesian_to_joint(J, x)


# --- measurement --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Measured:
    """One run of a program, at its samples (N,), part frame, mm / N / rad.

    r : (N, 3) nominal tool tip; y_arm : (N, 3) the tracker's tool tip (noisy); rot_err :
    (N, 3) rotation vector of R_nominal R_measured^T (6-D tracker, noisy); y_res : (N, 3)
    the tool tip by the resolvers through the nominal kinematics (sag compensation taken
    out); force : (N, 3) the wrist force sensor's force, part frame axes (noisy);
    e_true : (N, 3) r - the true tool tip (no measurement noise)."""

    r: np.ndarray
    y_arm: np.ndarray
    rot_err: np.ndarray
    y_res: np.ndarray
    force: np.ndarray
    e_true: np.ndarray


def _sag(robot, params: DriveParams, q_ref: np.ndarray) -> np.ndarray:
    """The motor offset K^-1 g(q_ref) (N, n) rad the controller adds (its own sag
    compensation, so it knows it)."""
    if not params.sag_compensation:
        return np.zeros_like(q_ref)
    data = robot.model.createData()
    g = np.array([pin.computeGeneralizedGravity(robot.model, data, q) for q in q_ref])
    return g / params.stiffness


def _force_part_frame(cell, T_base_flange: np.ndarray, F_flange: np.ndarray) -> np.ndarray:
    """The sensor's force (N, 3), flange frame, in part-frame axes."""
    if cell.setup == "robot_holds_spindle":
        T_part_flange = cell.tool_in_part(T_base_flange) @ np.linalg.inv(cell.T_tool)
        return np.einsum("kij,kj->ki", T_part_flange[:, :3, :3], F_flange)
    return F_flange @ cell.T_part[:3, :3]  # R_flange_part^T F


def measure(setup: ILCSetup, program: RobotProgram, k: int) -> Measured:
    """Run ``program`` on the dynamic model (run k: its own noise) and measure it."""
    cell = program.cell
    robot = cell.robot
    ex = execute_dynamic(program, setup.part, setup.effects(k), params=setup.params)
    rng = setup.rng(k)
    N = len(program)
    T_nom = setup.program.tcp_path()
    T_act = ex.T_part_tool
    r = T_nom[:, :3, 3]
    y = T_act[:, :3, 3]
    noise = rng.standard_normal((N, 3)) * setup.sigma
    rot = _rotation_log(T_nom[:, :3, :3] @ np.swapaxes(T_act[:, :3, :3], 1, 2))
    rot = rot + rng.standard_normal((N, 3)) * setup.sigma / ROTATION_LEVER_MM
    run = ex.run.at(program.t)
    q_res = run.q_motor - _sag(robot, setup.params, run.q_ref)
    T_bf = robot.fk_many(q_res)
    y_res = cell.tool_in_part(T_bf)[:, :3, 3]
    f = _force_part_frame(cell, T_bf, run.wrench[:, :3])
    f = f + rng.standard_normal((N, 3)) * FORCE_SIGMA_N
    return Measured(r, y + noise, rot, y_res, f, r - y)


# --- identification -----------------------------------------------------------------------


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
        cell.robot, q0, signal[:, None] * dq, dt, setup.params, T_flange_tcp=_tcp_frame(cell)
    )
    t = dt * np.arange(len(signal))
    tip = _tool_poses(cell, run.at(t).q_link)[:, :3, 3]
    p0 = _tool_poses(cell, q0[None])[0, :3, 3]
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
                ms = ident.multisine(
                    dt,
                    256,
                    2,
                    0.5,
                    f_max,
                    amplitude,
                    crest="random",
                    seed=[setup.seed, j, i, s],
                    ramp_samples=64,
                )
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
    T_ft = _tcp_frame(cell)
    R_base_part = (np.linalg.inv(cell.T_world_base) @ cell.T_part)[:3, :3]
    if cell.setup != "robot_holds_spindle":
        R_base_part = (robot.fk_many(q0[None])[0] @ cell.T_part)[:3, :3]
    tfs, static = {}, np.zeros((3, 3))
    for j in range(3):
        ms = ident.multisine(
            dt,
            512,
            2,
            0.3,
            f_max,
            amplitude,
            crest="random",
            seed=[setup.seed, 7, j],
            ramp_samples=64,
        )
        F = np.zeros((len(ms.u), 3))
        F[:, j] = ms.u
        W = np.hstack([F @ R_base_part.T, np.zeros((len(F), 3))])
        if cell.setup != "robot_holds_spindle":
            W = -W  # the process force on the part is the reaction of the tool's
        t = ms.t
        q_ref = np.tile(q0, (len(t), 1))
        run = simulate(robot, t, q_ref, setup.params, wrench=W, T_flange_tcp=T_ft).at(t)
        rng = setup.rng(3000 + j)
        q_res = run.q_motor - _sag(robot, setup.params, run.q_ref)
        T_bf = robot.fk_many(q_res)
        y_res = cell.tool_in_part(T_bf)[:, :3, 3]
        y_arm = _tool_poses(cell, run.q_link)[:, :3, 3]
        y_arm = y_arm + rng.standard_normal(y_arm.shape) * setup.sigma
        f = _force_part_frame(cell, T_bf, run.wrench[:, :3])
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
    T0 = _tool_poses(cell, q0[None])[0]
    g = np.zeros((n, n_taps))
    for j in range(n):
        ms = ident.multisine(
            dt,
            256,
            2,
            0.5,
            f_max,
            amplitude,
            crest="random",
            seed=[setup.seed, 11, j],
            ramp_samples=64,
        )
        sig = np.zeros((len(ms.u), n))
        sig[:, j] = ms.u
        run = excite(cell.robot, q0, sig, dt, setup.params, T_flange_tcp=_tcp_frame(cell))
        T = _tool_poses(cell, run.at(ms.t).q_link)
        rng = setup.rng(4000 + j)
        dx = np.hstack([T[:, :3, 3] - T0[:3, 3], _rotation_log(T[:, :3, :3] @ T0[:3, :3].T)])
        dx[:, :3] += rng.standard_normal((len(dx), 3)) * setup.sigma
        dx[:, 3:] += rng.standard_normal((len(dx), 3)) * setup.sigma / ROTATION_LEVER_MM
        dq = np.linalg.solve(J, dx.T).T
        g[j] = ident.fir(
            ms.u, dq[:, j], n_taps, reg=1e-3 * float(ms.u @ ms.u) / len(ms.u), dt=dt
        ).taps
    return g


# --- the runs -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ILCRun:
    """An ILC run of one method.

    method; result : :class:`robotprog.ilc.ILCResult` (the measured error per iteration
    and the stop reason); true_rms, true_max : (iterations run,) RMS and max over the
    samples of the true tool-tip error |r - tip| (simulation only: no measurement
    noise), mm; program : the corrected program of
    the best iteration; nominal : the program it started from; models : what was
    identified (JSON-ready, for the report); identified : the identified models
    themselves (pass them to :func:`run_method` to skip identification on the same
    program and setup); t : (N,) s; errors_true : per run (N, 3) mm."""

    method: str
    result: ilclaw.ILCResult
    program: RobotProgram
    nominal: RobotProgram
    errors_true: tuple[np.ndarray, ...]
    models: dict = field(default_factory=dict)
    identified: dict = field(default_factory=dict, repr=False)

    @property
    def t(self) -> np.ndarray:
        return self.nominal.t

    @property
    def true_rms(self) -> np.ndarray:
        """(iterations run,) RMS over samples of |true error| (Euclidean), mm."""
        return np.array([np.sqrt(np.mean(np.sum(e**2, axis=1))) for e in self.errors_true])

    @property
    def true_max(self) -> np.ndarray:
        return np.array([np.linalg.norm(e, axis=1).max() for e in self.errors_true])

    def table(self) -> list[dict]:
        """One row per iteration: measured RMS / max overall and per axis, and the truth."""
        axes = (
            ("x", "y", "z")
            if self.method != "els"
            else tuple(f"j{i + 1}" for i in range(self.nominal.q.shape[1]))
        )
        unit = "mm" if self.method != "els" else "rad"
        rows = []
        for h, e in zip(self.result.history, self.errors_true, strict=True):
            row = {"iteration": h.iteration, f"rms_{unit}": h.rms, f"max_{unit}": h.max}
            row.update({f"rms_{a}_{unit}": float(v) for a, v in zip(axes, h.rms_axis, strict=True)})
            row.update({f"max_{a}_{unit}": float(v) for a, v in zip(axes, h.max_axis, strict=True)})
            d = np.linalg.norm(e, axis=1)
            row["true_rms_mm"] = float(np.sqrt(np.mean(d**2)))
            row["true_max_mm"] = float(d.max())
            row.update(
                {
                    f"true_rms_{a}_mm": float(v)
                    for a, v in zip("xyz", np.sqrt(np.mean(e**2, axis=0)), strict=True)
                }
            )
            rows.append(row)
        return rows


def _program_with(nominal: RobotProgram, dq: np.ndarray) -> RobotProgram:
    return nominal.with_joint_correction(dq)


def run_method(
    setup: ILCSetup,
    method: str,
    iterations: int = 3,
    *,
    q_cutoff_hz: float | None = None,
    h: float = 1000.0,
    weight: float = 0.5,
    growth_tol: float = 0.2,
    identified: dict | None = None,
    progress=None,
) -> ILCRun:
    """Identify the models of ``method`` on the dynamic model and iterate.

    method : "armside" (G_R per axis from chirps, L~ its stable inverse, G_K from force
    multisines and G_M the process stiffness estimated from the runs: u+ = Q(u + L~ (I -
    G_K G_M) e)); "force" (the same update on e = r - y_r - G_K f: resolvers and force
    sensor only); "norm-optimal" (N_m = 3 local ARX per axis from multisines, hat-
    interpolated along the path; u+ = Q(u + L e), V = I, W = ``weight`` I); "els" (FIR
    per joint, the ELS step with regularisation ``h``, joint errors from the 6-D tracker
    error by the inverse Jacobian). The run stops as DIVERGED when the measured RMS error
    grows ``growth_tol`` above the best so far (the best program is kept), as CONVERGED
    when a tracker-measured error is down to the tracker's noise. q_cutoff_hz : the
    zero-phase Q filter's cut-off (default 15 Hz for armside / force, 40 Hz for
    norm-optimal; els uses no Q). ``identified`` : the models of an earlier run of the
    same setup (:attr:`ILCRun.identified`), reused instead of identifying again.
    ``progress`` (callable taking a message) reports the stages."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    say = progress or (lambda _m: None)
    prog = setup.program
    dt = prog.cell.cycle
    if len(prog) > 2 and not np.allclose(np.diff(prog.t), dt, rtol=1e-6, atol=1e-9):
        raise ValueError("the program is not sampled at its cell's controller cycle")
    J = tool_jacobians(prog.cell, prog.q)
    runs: list[Measured] = []
    models: dict = {}
    known = dict(identified or {})

    def once(key: str, identify):
        # Identification is the expensive part; an earlier run's models are reused.
        if key not in known:
            say(f"identification: {key}")
            known[key] = identify(setup)
        return known[key]

    def measured(dq: np.ndarray) -> Measured:
        k = len(runs)
        say(f"run {k}")
        m = measure(setup, _program_with(prog, dq), k)
        runs.append(m)
        return m

    if method == "els":
        g = once("impulse responses", identify_impulse_responses)
        models["impulse_response_taps"] = g.shape[1]
        models["impulse_response_dc_gain"] = g.sum(axis=1).tolist()
        q_nom = prog.q

        def plant_els(u):
            m = measured(u)
            e_x = np.hstack([m.r - m.y_arm, m.rot_err])
            return q_nom - ilclaw.cartesian_to_joint(J, e_x)

        res = ilclaw.run_ilc(
            plant_els,
            lambda u, e: ilclaw.els_update(u, e, g, h),
            np.zeros_like(q_nom),
            q_nom,
            iterations,
            growth_tol=growth_tol,
        )
        best_dq = res.u
    else:
        fc = (
            q_cutoff_hz if q_cutoff_hz is not None else (40.0 if method == "norm-optimal" else 15.0)
        )
        Q = ilclaw.ZeroPhaseLowpass(fc, dt)
        models["q_cutoff_hz"] = fc
        r = prog.tcp_path()[:, :3, 3]
        if method == "norm-optimal":
            local, weights, fits = once("local ARX models", identify_local_arx)
            models["local_arx_fit_pct"] = fits.tolist()
            blocks = [ilclaw.interpolate_arx(local[i], weights) for i in range(3)]
            no = ilclaw.norm_optimal(blocks, V=1.0, W=weight)
            # The monotone-convergence quantity on the identified model (the true plant is
            # not known to the ILC): sigma_max(Q (I - L G^)), by Lanczos through the solves.
            chk = ilclaw.convergence_factor(no, Q, method="lanczos")
            models["convergence_factor"] = {
                "sigma_max": chk.sigma,
                "monotone": bool(chk.monotone),
                "method": chk.method,
                "message": chk.message,
            }
            update = lambda u, e: no.update(u, e, Q)  # noqa: E731
            plant = lambda u: measured(cartesian_correction(prog, u, J)).y_arm  # noqa: E731
        else:
            gr, fits = once("G_R", identify_armside)
            inverses = [ilclaw.stable_inverse(m.b, m.a) for m in gr]
            g_k, static = once("G_K", identify_compliance)
            models["g_r_fit_pct"] = fits.tolist()
            models["g_k_static_mm_per_n"] = static.tolist()
            if method == "force":

                def plant(u):
                    m = measured(cartesian_correction(prog, u, J))
                    return r - ilclaw.force_measurement_error(m.r, m.y_res, m.force, g_k)

                def update(u, e):
                    return ilclaw.arm_side_update(u, e, inverses, Q)
            else:
                g_m: dict = {}

                def plant(u):
                    return measured(cartesian_correction(prog, u, J)).y_arm

                def update(u, e):
                    if len(runs) >= 2 and not g_m:
                        g_m.update(_process_stiffness(runs[0], runs[1], models))
                    gm = g_m or None
                    return ilclaw.arm_side_update(u, e, inverses, Q, g_k if gm else None, gm)

        floor = 0.0 if method == "force" else 1.05 * setup.sigma  # tracker noise alone
        res = ilclaw.run_ilc(
            plant, update, np.zeros_like(r), r, iterations, growth_tol=growth_tol, atol=floor
        )
        best_dq = cartesian_correction(prog, res.u, J)
    return ILCRun(
        method,
        res,
        _program_with(prog, best_dq),
        prog,
        tuple(m.e_true for m in runs[: len(res.history)]),
        models,
        known,
    )


def _process_stiffness(m0: Measured, m1: Measured, models: dict) -> dict:
    """G_M as a static 3 x 3 process stiffness (N/mm), force change over position change
    between the first two runs (both measured: tracker and force sensor), ridge-
    regularised so that a correction along one direction only leaves the others at 0."""
    dy = m1.y_arm - m0.y_arm
    df = m1.force - m0.force
    A = dy.T @ dy
    lam = 1e-2 * np.trace(A) / 3 + 1e-12
    K = np.linalg.solve(A + lam * np.eye(3), dy.T @ df).T  # df = K dy
    models["g_m_static_n_per_mm"] = K.tolist()
    return {(i, j): (np.array([K[i, j]]), np.array([1.0])) for i in range(3) for j in range(3)}


def corrected_program(
    part: Part,
    program: RobotProgram,
    world: World,
    method: str = "armside",
    iterations: int = 3,
    **options,
) -> RobotProgram:
    """The ILC-corrected program of ``program`` cut in ``world`` (the best iteration's);
    what :func:`compensation.loop.closed_loop` can cut instead of the nominal program."""
    run = run_method(ilc_setup(program, part, world), method, iterations, **options)
    return run.program


# --- files --------------------------------------------------------------------------------


def _png(run: ILCRun) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    for k, e in enumerate(run.errors_true):
        ax1.plot(run.t, np.linalg.norm(e, axis=1) * 1000, lw=0.8, label=f"iteration {k}")
    ax1.set_xlabel("t (s)")
    ax1.set_ylabel("|tool tip error| (um, truth)")
    ax1.set_title(f"{run.method} ILC: error along the path")
    ax1.legend(fontsize=8)
    k = np.arange(len(run.errors_true))
    ax2.semilogy(k, run.true_rms * 1000, "o-", label="RMS (truth), um")
    ax2.semilogy(k, run.true_max * 1000, "s-", label="max (truth), um")
    if run.method != "els":
        ax2.semilogy(k, run.result.rms * 1000, "x--", label="RMS per axis (measured), um")
    ax2.set_xlabel("iteration")
    ax2.set_xticks(k)
    ax2.legend(fontsize=8)
    ax2.set_title("convergence")
    fig.tight_layout()
    return png_bytes(fig)


def write_ilc(run: ILCRun, out_dir, name: str = "program") -> list[Path]:
    """ilc.json (summary, models, stop reason), ilc.csv (per iteration RMS / max overall
    and per axis, measured and true), ilc.png, and the corrected program as joints.csv,
    KRL and RAPID; every file atomically."""
    from robotprog.export import write_joint_csv, write_krl, write_rapid

    out = Path(out_dir)
    rows = run.table()
    keys = list(rows[0])
    csv = "\n".join([",".join(keys)] + [",".join(f"{r[k]:.9g}" for k in keys) for r in rows])
    summary = {
        "method": run.method,
        "status": str(run.result.status),
        "message": run.result.message,
        "best_iteration": run.result.best,
        "iterations": rows,
        "models": run.models,
        "samples": len(run.nominal),
        "cycle_s": run.nominal.cycle,
    }
    files = [
        atomic.write_text(out / "ilc.json", json.dumps(summary, indent=2) + "\n"),
        atomic.write_text(out / "ilc.csv", csv + "\n"),
        atomic.write_bytes(out / "ilc.png", _png(run)),
        write_joint_csv(out / "joints.csv", run.program),
    ]
    files += write_krl(out / "krl", run.program, name)
    files.append(write_rapid(out / "rapid" / f"{name}.mod", run.program, name))
    return files
