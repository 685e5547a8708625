"""Dynamic execution of robot programs: cascaded joint servos on flexible joints.

Per joint a two-mass drive: the motor (rotor inertia J_m, gear ratio n) is position and
velocity controlled from its resolver, and drives the link through a gear of stiffness K and
damping D; the links are the robot's rigid-body tree (Pinocchio: mass matrix M(q), Coriolis
and gravity). Everything is written on the link side of the gears (the convention of the
path-accuracy paper's joint-space model): theta = motor angle / n, the rotor inertia seen
there B = J_m n^2, the motor torque tau_m = n x (torque at the rotor). With q the link-side
joint angles,

    M(q) q'' + h(q, q') = K (theta - q) + D (theta' - q') + J(q)^T W          (links)
    B theta'' = tau_m - K (theta - q) - D (theta' - q') - tau_f(theta')        (motors)
    tau_f(w) = F_c tanh(w / w_c) + F_v w     (Coulomb, smoothed, and viscous friction)

W is the external wrench on the tool centre point (process force), J its Jacobian. The servo
runs at a fixed rate (1 kHz by default) on the resolver side: a P position loop, a PI velocity
loop and velocity feed-forward from the reference,

    e = K_p (q_ref - theta) + q_ref' - theta',   z += e dt,   tau_m = K_v (e + z / T_i),

the torque held over the servo period (an ideal current loop). The reference is the
program's joint trajectory, interpolated from its cycle by cubic splines.

Integration (:func:`simulate`): exponential Rosenbrock-Euler at the servo period, x+ = x +
dt phi1(dt A) f(x), with A the Jacobian of the whole right-hand side at the step's start
(Pinocchio's analytical ABA derivatives for the links, the spring, damper, rotor and friction
slope exactly). It is exact for the linear part, whatever its stiffness: the robot files'
gear stiffness on the small, unloaded wrist inertias puts the wrist's elastic modes at 1 to
7 kHz, above the servo rate, where explicit Euler or RK4 would need 20 to 50 sub-steps per
servo period and implicit Euler would damp the 10 to 30 Hz modes that matter. The nonlinear
rigid-body terms (configuration-dependent M, Coriolis, gravity) are integrated to second
order in dt. One Pinocchio call and one 25 x 25 matrix exponential per servo step.

Outputs (:class:`DynamicRun`): the resolver side y_r (theta and the tool centre point's
pose from it by forward kinematics), the arm side y_n (q, and the TCP pose a tracker sees),
the wrist force/torque signal f, motor torques and the TCP error against the reference.
:func:`execute_dynamic` puts the model behind :func:`robotprog.execution.execute`: the same
effects, the same deflection/engagement coupling, tool poses in the part frame for the cut
simulation. :func:`modes` gives the closed-loop model's linearised modes at a
configuration, :func:`excite` runs identification experiments. An outer loop at the
interpolation cycle (a laser tracker's online correction, :mod:`robotprog.tracking`) acts
inside :func:`simulate` through its ``correction`` argument (:class:`ReferenceCorrection`).

Units: rad, rad/s, N m and N m s/rad on the link side of the gears, kg m^2; Cartesian
poses in mm in the robot's base frame; wrenches as force (N) and moment (N mm).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Protocol

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline

from robotprog.execution import Execution, ExecutionContext, execute

__all__ = [
    "CycleSignals",
    "DriveParams",
    "DriveState",
    "DynamicExecution",
    "DynamicRun",
    "Modes",
    "ReferenceCorrection",
    "closed_loop_matrix",
    "drive_params",
    "equilibrium",
    "excite",
    "execute_dynamic",
    "modes",
    "part_wrench_to_tcp",
    "simulate",
    "tcp_frame",
]

# Defaults of drive_params (see its docstring for the reasoning).
GEAR_RATIO = (200.0, 200.0, 160.0, 120.0, 120.0, 60.0)
ROTOR_TO_LINK = (2.0, 2.0, 2.0, 60.0, 60.0, 60.0)
VELOCITY_BANDWIDTH_HZ = (12.0, 12.0, 12.0, 40.0, 40.0, 40.0)


def _readonly(a, dtype=float) -> np.ndarray:
    a = np.array(a, dtype=dtype)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class DriveParams:
    """Drive parameters per joint, (n,) arrays, link side of the gears.

    gear_ratio : motor rad per link rad; motor_inertia : rotor inertia J_m at the motor,
    kg m^2 (B = J_m n^2 on the link side); stiffness, damping : gear K (N m/rad) and D
    (N m s/rad); kp : position-loop gain, 1/s; kv : velocity-loop gain, N m s/rad;
    ti : velocity-loop integral time, s (inf: none); coulomb : F_c, N m; viscous : F_v,
    N m s/rad; coulomb_velocity : w_c of the tanh, rad/s (link side); feedforward :
    velocity feed-forward gain (1: the reference's velocity); sag_compensation : the motors
    are commanded q_ref + K^-1 g(q_ref), so that gravity's static deflection of the gears is
    taken out (as robot controllers' absolute-accuracy option does, and as the calibrated
    robot of the quasi-static execution assumes); servo_dt : servo period, s.
    """

    gear_ratio: np.ndarray
    motor_inertia: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    kp: np.ndarray
    kv: np.ndarray
    ti: np.ndarray
    coulomb: np.ndarray
    viscous: np.ndarray
    coulomb_velocity: float = 1e-2
    feedforward: float = 1.0
    sag_compensation: bool = True
    servo_dt: float = 1e-3

    def __post_init__(self) -> None:
        arrays = ("gear_ratio", "motor_inertia", "stiffness", "damping", "kp", "kv", "ti")
        arrays += ("coulomb", "viscous")
        n = np.size(self.gear_ratio)
        for name in arrays:
            a = np.broadcast_to(np.asarray(getattr(self, name), float), (n,))
            object.__setattr__(self, name, _readonly(a))
        if np.any(self.motor_inertia <= 0) or np.any(self.gear_ratio <= 0):
            raise ValueError("motor inertia and gear ratio must be positive")
        if np.any(self.stiffness <= 0) or not np.all(np.isfinite(self.stiffness)):
            raise ValueError("gear stiffness must be positive and finite on every joint")
        if np.any(self.ti <= 0):
            raise ValueError("integral times must be positive (inf for none)")
        if self.servo_dt <= 0 or self.coulomb_velocity <= 0:
            raise ValueError("servo_dt and coulomb_velocity must be positive")

    @property
    def n(self) -> int:
        return self.gear_ratio.size

    @property
    def rotor_inertia(self) -> np.ndarray:
        """B = J_m n^2 (n,), kg m^2: the rotor's inertia seen on the link side."""
        return self.motor_inertia * self.gear_ratio**2

    @property
    def ki(self) -> np.ndarray:
        """Velocity-loop integral gain K_v / T_i (n,), N m/rad (0 without integral action)."""
        return np.where(np.isfinite(self.ti), self.kv / self.ti, 0.0)

    def replace(self, **changes) -> DriveParams:
        """A copy with some fields replaced (arrays or scalars broadcast to every joint)."""
        return replace(self, **changes)


def _mass_matrix(model: pin.Model, q: np.ndarray) -> np.ndarray:
    M = pin.crba(model, model.createData(), np.asarray(q, float))
    return np.triu(M) + np.triu(M, 1).T


def drive_params(
    robot,
    q_nominal: np.ndarray | None = None,
    *,
    velocity_bandwidth_hz: tuple[float, ...] = VELOCITY_BANDWIDTH_HZ,
    position_gain: float = 75.0,
    integral_ratio: float = 0.25,
    gear_damping_ratio: float = 0.1,
    gear_ratio: tuple[float, ...] = GEAR_RATIO,
    rotor_to_link: tuple[float, ...] = ROTOR_TO_LINK,
    coulomb_acceleration: float = 0.5,
    viscous_rate: float = 1.0,
    servo_dt: float = 1e-3,
) -> DriveParams:
    """Drive parameters of ``robot`` with robomill's documented defaults.

    From the robot file: the gear stiffness K (``stiffness_nm_per_rad``) and, through
    Pinocchio, the link inertia each joint sees, M_ii at ``q_nominal`` (default: the middle
    of the joint ranges). No drive data of the sample robots is public, so the rest are
    choices of the usual order for gear-driven arms, made so that the closed loop shows what
    the source papers report, a servo resonance of about 10-20 Hz and a first elastic mode
    of about 7-35 Hz, both moving with the configuration (:func:`modes`). On the KR 210 along
    the xiong2020 blade's path: servo 11.61-11.67 Hz (damping 0.25), first elastic mode
    20.50-20.63 Hz (0.31); over its workspace (axes 2 and 3 through their ranges) 7.4-14.7
    Hz and 8.6-27 Hz, lowest when the arm is stretched (the inertia of axes 2 and 3
    triples), damping 0.06 or more below 100 Hz.

    - gear ratios ``gear_ratio`` (1:200 on the main axes to 1:60 at the hand, the usual
      range of cycloid and harmonic gears);
    - rotor inertia on the link side B = ``rotor_to_link`` x M_ii: twice the link inertia
      on axes 1-3 (heavy arms' rotors n^2 J_m are of the order of the arm's inertia), 60
      times it on the wrist, whose motors dominate the small inertia of the unloaded hand
      (on the KR 210 J_m = B / n^2 ~ 1e-3 kg m^2 at axes 4 and 5, the size of a wrist
      servo motor). The rotors lower the elastic mode from sqrt(K / M) (motor held) towards
      sqrt(K (1/B + 1/M)) and, on the wrist, keep the hand from flopping under the arm's
      coupling torques;
    - gear damping D = 2 ``gear_damping_ratio`` sqrt(K mu), mu = B M / (B + M): a damping
      ratio of 0.1 of the free two-mass mode (gears dissipate a few to 10 %);
    - velocity loops K_v = w_v (B + M_ii), w_v = 2 pi ``velocity_bandwidth_hz``: 12 Hz on
      axes 1-3, about half their elastic mode, the usual limit of a velocity loop on a
      flexible joint; 40 Hz on the wrist, whose elastic modes lie above 700 Hz, so that only
      the servo rate limits it; integral times T_i = 1 / (``integral_ratio`` w_v);
    - one position gain K_p = ``position_gain`` (75 /s, the main axes' velocity bandwidth)
      on every axis, so that all axes lag alike along a path. On a rigid main axis this
      places the servo pole pair at about 12 Hz with damping 0.3;
    - friction F_c = ``coulomb_acceleration`` (B + M_ii) and F_v = ``viscous_rate``
      (B + M_ii): a Coulomb torque that alone would brake the joint at 0.5 rad/s^2 and a
      viscous time constant of 1 s, orders of magnitude for identified drives (replace them
      by identified values: the path-accuracy paper identifies F_c and F_v per joint).
    """
    model = robot.model
    n = model.nv
    choices = (velocity_bandwidth_hz, gear_ratio, rotor_to_link)
    if any(len(c) != n for c in choices):
        raise ValueError(f"velocity_bandwidth_hz, gear_ratio and rotor_to_link need {n} values")
    K = np.asarray(robot.stiffness, float)
    if not np.all(np.isfinite(K) & (K > 0)):
        raise ValueError(
            f"{robot.name}: the robot file gives no stiffness_nm_per_rad for every joint"
        )
    q_nom = (robot.lower + robot.upper) / 2 if q_nominal is None else np.asarray(q_nominal)
    M_ii = np.diag(_mass_matrix(model, q_nom))
    if np.any(M_ii <= 0):
        raise ValueError(f"{robot.name}: a joint sees no link inertia (masses missing?)")
    nr = np.asarray(gear_ratio, float)
    B = np.asarray(rotor_to_link, float) * M_ii
    J = B + M_ii
    mu = B * M_ii / J
    wv = 2 * np.pi * np.asarray(velocity_bandwidth_hz, float)
    return DriveParams(
        gear_ratio=nr,
        motor_inertia=B / nr**2,
        stiffness=K,
        damping=2 * gear_damping_ratio * np.sqrt(K * mu),
        kp=np.full(n, float(position_gain)),
        kv=wv * J,
        ti=1.0 / (integral_ratio * wv),
        coulomb=coulomb_acceleration * J,
        viscous=viscous_rate * J,
        servo_dt=servo_dt,
    )


@dataclass(frozen=True, eq=False)
class DriveState:
    """The drives' state: q_link, qd_link (link side of the gears), q_motor, qd_motor
    (resolver angle / gear ratio and its rate), integral (the velocity loops' integrators,
    rad), all (n,)."""

    q_link: np.ndarray
    qd_link: np.ndarray
    q_motor: np.ndarray
    qd_motor: np.ndarray
    integral: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_link", "qd_link", "q_motor", "qd_motor", "integral"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))

    @classmethod
    def at_rest(cls, q: np.ndarray) -> DriveState:
        """Motors and links at q (rad), still, gears relaxed, integrators empty."""
        q = np.asarray(q, float)
        z = np.zeros_like(q)
        return cls(q, z, q, z, z)


# --- the model's pieces --------------------------------------------------------------


def _tcp_model(robot, T_flange_tcp: np.ndarray | None) -> tuple[pin.Model, int]:
    """A copy of the robot's model with a "tcp" frame at T_flange_tcp (mm) on the flange."""
    model = pin.Model(robot.model)
    fl = robot.model.frames[robot.flange_frame]
    T = np.eye(4) if T_flange_tcp is None else np.asarray(T_flange_tcp, float)
    placement = fl.placement * pin.SE3(T[:3, :3], T[:3, 3] / 1000.0)
    fid = model.addFrame(pin.Frame("tcp", fl.parentJoint, placement, pin.FrameType.OP_FRAME))
    return model, fid


def _external_torque(model, data, fid, q, W) -> np.ndarray:
    """Joint torques J^T W (n,), N m, of the wrench W (6,) (N, N mm) at the TCP frame,
    base-frame components."""
    J = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return J[:3].T @ W[:3] + J[3:].T @ (W[3:] / 1000.0)


def _friction(p: DriveParams, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Friction torque tau_f(w) (n,) N m and its slope d tau_f / dw (n,) N m s/rad."""
    th = np.tanh(w / p.coulomb_velocity)
    return (
        p.coulomb * th + p.viscous * w,
        p.coulomb / p.coulomb_velocity * (1.0 - th * th) + p.viscous,
    )


def _rhs_and_jacobian(model, data, p: DriveParams, x, u, tau_ext, out_A):
    """f(x) (4n,) of the drives and links for the state x = [q, q', theta, theta'] with the
    motor torques u and external joint torques tau_ext (both (n,), N m, held); the Jacobian
    df/dx is written into out_A (4n, 4n). The external torque's change with q is left out
    (the process force's lever changes by mm; its stiffness is 1e-4 of the gears')."""
    n = p.n
    q, v, th, w = x[:n], x[n : 2 * n], x[2 * n : 3 * n], x[3 * n :]
    K, D, B = p.stiffness, p.damping, p.rotor_inertia
    spring = K * (th - q) + D * (w - v)
    dq_dq, dq_dv, Minv = pin.computeABADerivatives(model, data, q, v, spring + tau_ext)
    tf, dtf = _friction(p, w)
    f = np.concatenate([v, data.ddq, w, (u - spring - tf) / B])
    MK, MD = Minv * K, Minv * D  # M^-1 diag(K), M^-1 diag(D)
    A = out_A
    A[n : 2 * n, :n] = dq_dq - MK
    A[n : 2 * n, n : 2 * n] = dq_dv - MD
    A[n : 2 * n, 2 * n : 3 * n] = MK
    A[n : 2 * n, 3 * n :] = MD
    i = np.arange(n)
    A[3 * n + i, i] = K / B
    A[3 * n + i, n + i] = D / B
    A[3 * n + i, 2 * n + i] = -K / B
    A[3 * n + i, 3 * n + i] = -(D + dtf) / B
    return f


def _motor_reference(model, data, p: DriveParams, q_ref: np.ndarray) -> np.ndarray:
    """The motors' position command (k, n) for link references q_ref (k, n), rad: with sag
    compensation q_ref + K^-1 g(q_ref) (the gears' deflection under gravity at rest)."""
    q_ref = np.atleast_2d(q_ref)
    if not p.sag_compensation:
        return q_ref
    g = np.array([pin.computeGeneralizedGravity(model, data, q) for q in q_ref])
    return q_ref + g / p.stiffness


def _jacobian_template(n: int) -> np.ndarray:
    A = np.zeros((4 * n, 4 * n))
    A[np.arange(n), n + np.arange(n)] = 1.0
    A[2 * n + np.arange(n), 3 * n + np.arange(n)] = 1.0
    return A


# Pade(13) coefficients of scaling-and-squaring (Higham 2005, the method of scipy's expm):
# called once per servo step on a 25 x 25 matrix, where scipy's checks cost as much as the
# arithmetic.
_PADE13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)


def _expm(A: np.ndarray) -> np.ndarray:
    """exp(A) of a small square matrix by Pade(13) scaling and squaring (relative error
    ~1e-15 for any norm; the caller balances A so that few squarings are needed)."""
    norm = np.abs(A).sum(axis=0).max()
    s = max(0, int(np.ceil(np.log2(norm / 5.371920351148152)))) if norm > 0 else 0
    A = A * 0.5**s
    b = _PADE13
    eye = np.eye(A.shape[0])
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2)
    U += b[1] * A
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2
    V += b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        R = R @ R
    return R


# --- equilibrium ---------------------------------------------------------------------


def equilibrium(
    robot,
    q_ref: np.ndarray,
    params: DriveParams,
    wrench: np.ndarray | None = None,
    T_flange_tcp: np.ndarray | None = None,
    *,
    qd: np.ndarray | None = None,
    tol: float = 1e-13,
    max_iter: int = 50,
) -> DriveState:
    """The drives holding q_ref (n,) rad under gravity and a constant wrench (6,) (N, N mm,
    base-frame components, at the TCP T_flange_tcp), at rest or passing q_ref at the steady
    velocity qd (n,) rad/s (no acceleration; the start of a program already in motion):
    K (theta - q) = h(q, qd) - J^T W (gravity and Coriolis), the motors at their command
    (q_ref, plus the sag compensation), the velocity loops' integrators carrying the torque
    and the friction tau_f(qd) (without integral action the motors stand off by
    tau / (K_v K_p)). Solved by fixed-point iteration on q, which contracts as long as the
    gears are stiffer than gravity's change with q. Raises ValueError when a joint is not
    held or the iteration does not converge."""
    model, fid = _tcp_model(robot, T_flange_tcp)
    data = model.createData()
    q_ref = np.asarray(q_ref, float)
    W = np.zeros(6) if wrench is None else np.asarray(wrench, float)
    v = np.zeros_like(q_ref) if qd is None else np.asarray(qd, float)
    ki, hold = params.ki, params.kv * params.kp
    held = (ki > 0) | (hold > 0)
    cmd = _motor_reference(model, data, params, q_ref)[0]
    u_f = _friction(params, v)[0]
    q = cmd.copy()
    for _ in range(max_iter):
        tau = pin.nonLinearEffects(model, data, q, v) - _external_torque(model, data, fid, q, W)
        th = np.where(ki > 0, cmd, cmd - (tau + u_f) / np.where(hold > 0, hold, np.inf))
        q_new = th - tau / params.stiffness
        step = np.max(np.abs(q_new - q))
        q = q_new
        if step < tol:
            break
    else:
        raise ValueError(f"static equilibrium not converged (last step {step:.1e} rad)")
    # A joint without position or integral gain balances only if it needs no torque.
    loose = ~held & (np.abs(tau + u_f) > 1e-9 * (1.0 + np.abs(tau).max()))
    if loose.any():
        raise ValueError(
            f"joints {(np.flatnonzero(loose) + 1).tolist()} have no position or integral gain "
            "and cannot hold the torque they need"
        )
    z = np.where(ki > 0, (tau + u_f) / np.where(ki > 0, ki, 1.0), 0.0)
    return DriveState(q, v, th, v, z)


# --- simulation ----------------------------------------------------------------------

WrenchInput = np.ndarray | Callable[[float, np.ndarray, np.ndarray], np.ndarray] | None


@dataclass(frozen=True, eq=False)
class DynamicRun:
    """One dynamic execution, per servo sample (or resampled with :meth:`at`).

    t : (K,) s; q_ref : (K, n) reference, rad; q_motor : (K, n) resolver angles / gear ratio
    (y_r in joint space), rad; q_link : (K, n) arm-side joint angles (y_n in joint space);
    qd_motor, qd_link : (K, n) rad/s; tau_motor : (K, n) motor torques, N m on the link side
    (rotor torque x gear ratio); T_tcp_ref, T_tcp_resolver, T_tcp_arm : (K, 4, 4) mm, base
    frame: the TCP of the reference, of the resolvers (y_r) and of the arm (y_n, what a
    tracker sees); wrench : (K, 6) the wrist force/torque signal f, the external wrench on
    the tool seen at the flange in the flange frame (N; N mm about the flange origin);
    tcp_error : (K,) mm, |TCP position of the arm - of the reference|.
    """

    t: np.ndarray
    q_ref: np.ndarray
    q_motor: np.ndarray
    q_link: np.ndarray
    qd_motor: np.ndarray
    qd_link: np.ndarray
    tau_motor: np.ndarray
    T_tcp_ref: np.ndarray
    T_tcp_resolver: np.ndarray
    T_tcp_arm: np.ndarray
    wrench: np.ndarray
    tcp_error: np.ndarray
    robot: object = field(repr=False)
    T_flange_tcp: np.ndarray = field(repr=False)
    params: DriveParams = field(repr=False)

    def __len__(self) -> int:
        return self.t.size

    @cached_property
    def T_base_flange_arm(self) -> np.ndarray:
        """(K, 4, 4) mm: the arm side's flange poses (for cells that carry the part)."""
        return self.robot.fk_many(self.q_link)

    def at(self, t: np.ndarray) -> DynamicRun:
        """The run at other times t (s, within the run): joint signals and wrench
        interpolated linearly between servo samples, poses by forward kinematics of the
        interpolated joints (exact at servo samples)."""
        t = np.asarray(t, float)
        if t.min() < self.t[0] - 1e-9 or t.max() > self.t[-1] + 1e-9:
            raise ValueError(f"times outside the run [{self.t[0]}, {self.t[-1]}] s")

        def lin(a):
            return np.column_stack([np.interp(t, self.t, c) for c in a.T])

        q_ref, q_m, q_l = lin(self.q_ref), lin(self.q_motor), lin(self.q_link)
        return _assemble(
            self.robot,
            self.T_flange_tcp,
            self.params,
            t,
            q_ref,
            q_m,
            q_l,
            lin(self.qd_motor),
            lin(self.qd_link),
            lin(self.tau_motor),
            lin(self.wrench),
            wrench_in_flange=True,
        )


def _assemble(
    robot, T_ft, params, t, q_ref, q_m, q_l, qd_m, qd_l, tau, W, wrench_in_flange
) -> DynamicRun:
    """A DynamicRun from joint signals: poses by FK, the F/T signal in the flange frame."""
    T_ref = robot.fk_many(q_ref) @ T_ft
    T_res = robot.fk_many(q_m) @ T_ft
    T_bf = robot.fk_many(q_l)
    T_arm = T_bf @ T_ft
    if not wrench_in_flange:
        # Base-frame wrench at the TCP -> flange frame, moment about the flange origin.
        R = T_bf[:, :3, :3]
        arm = T_arm[:, :3, 3] - T_bf[:, :3, 3]
        M_f = W[:, 3:] + np.cross(arm, W[:, :3])
        W = np.hstack([np.einsum("kji,kj->ki", R, W[:, :3]), np.einsum("kji,kj->ki", R, M_f)])
    err = np.linalg.norm(T_arm[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    return DynamicRun(
        *(_readonly(a) for a in (t, q_ref, q_m, q_l, qd_m, qd_l, tau, T_ref, T_res, T_arm, W, err)),
        robot=robot,
        T_flange_tcp=_readonly(T_ft),
        params=params,
    )


@dataclass(frozen=True, eq=False)
class CycleSignals:
    """What an outer loop sees at one interpolation cycle of :func:`simulate`: the servo
    samples since its previous call, the current one last. t : (m,) s; q_ref : (m, n) the
    uncorrected joint reference, rad; q_link : (m, n) arm-side joint angles (what a tracker
    sees, through forward kinematics); q_motor : (m, n) resolver angles / gear ratio;
    offset : (n,) rad, the correction in force up to now."""

    t: np.ndarray
    q_ref: np.ndarray
    q_link: np.ndarray
    q_motor: np.ndarray
    offset: np.ndarray


class ReferenceCorrection(Protocol):
    """An online correction of the joint reference (an outer loop at the interpolation
    cycle, e.g. a laser tracker's; :mod:`robotprog.tracking`). ``cycle`` : s, a multiple
    of the servo period; called at t[0] and every ``cycle`` after with the
    :class:`CycleSignals` of the cycle, it returns the additive joint-reference offset
    (n,) rad that the motors' command carries from that servo sample until the next call."""

    cycle: float

    def __call__(self, signals: CycleSignals) -> np.ndarray: ...


def simulate(
    robot,
    t: np.ndarray,
    q_ref: np.ndarray,
    params: DriveParams,
    *,
    wrench: WrenchInput = None,
    T_flange_tcp: np.ndarray | None = None,
    state0: DriveState | None = None,
    correction: ReferenceCorrection | None = None,
) -> DynamicRun:
    """Run the joint reference q_ref (M, n) rad at times t (M,) s (the program's cycle) on
    the dynamic model, from ``state0`` (default: :func:`equilibrium` at q_ref[0] with the
    reference's initial velocity and the initial wrench, so that a program that starts in
    motion starts without a transient), at the servo period ``params.servo_dt`` from t[0] to
    t[-1] (or up to one period beyond, the reference extrapolated).

    wrench: the external wrench on the TCP (T_flange_tcp, mm, on the flange; default the
    flange), base-frame components, force N and moment N mm: None, an (M, 6) series at the
    times t (interpolated linearly), or a callable f(t, q_link, qd_link) -> (6,) evaluated
    at every servo step (a load release, a force from the state). Held over each servo
    period, like the motor torques.

    correction: an outer loop (:class:`ReferenceCorrection`) whose joint offset is added
    to the motors' command, held over its cycle (the reference's velocity feed-forward
    does not see it). The run's q_ref, T_tcp_ref and tcp_error stay those of the
    uncorrected reference, so that they measure what the correction achieved. None: the
    run is exactly the one without the argument.
    """
    p = params
    t = np.asarray(t, float)
    q_ref = np.asarray(q_ref, float)
    n = robot.model.nv
    if q_ref.shape != (t.size, n):
        raise ValueError(f"q_ref must be ({t.size}, {n}), got {q_ref.shape}")
    if p.n != n:
        raise ValueError(f"drive parameters for {p.n} joints, the robot has {n}")
    dt = p.servo_dt
    steps = int(np.ceil((t[-1] - t[0]) / dt - 1e-9))  # the last servo sample >= t[-1]
    ts = t[0] + dt * np.arange(steps + 1)
    if t.size > 1:
        spline = CubicSpline(t, q_ref, axis=0)
        r, rd = spline(ts), spline(ts, 1)
    else:
        r, rd = np.repeat(q_ref, ts.size, axis=0), np.zeros((ts.size, n))
    ff = rd * p.feedforward
    model, fid = _tcp_model(robot, T_flange_tcp)
    data = model.createData()
    cmd = _motor_reference(model, data, p, r)
    T_ft = np.eye(4) if T_flange_tcp is None else np.asarray(T_flange_tcp, float)
    Ws = None  # the wrench per servo sample, when given as a series
    if wrench is not None and not callable(wrench):
        Wt = np.asarray(wrench, float)
        if Wt.shape != (t.size, 6):
            raise ValueError(f"wrench must be ({t.size}, 6), got {Wt.shape}")
        Ws = np.column_stack([np.interp(ts, t, c) for c in Wt.T])
    loaded = callable(wrench) or (Ws is not None and Ws.any())

    def wrench_at(k: int, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return np.asarray(wrench(ts[k], q, qd), float) if callable(wrench) else Ws[k]

    if state0 is None:
        W0 = wrench_at(0, r[0], rd[0]) if loaded else None
        state0 = equilibrium(robot, r[0], p, W0, T_flange_tcp, qd=rd[0])

    x0 = np.concatenate([state0.q_link, state0.qd_link, state0.q_motor, state0.qd_motor])
    x = x0.copy()
    z = np.array(state0.integral, float)
    X = np.empty((ts.size, 4 * n))
    U = np.empty((ts.size, n))
    Wlog = np.zeros((ts.size, 6))
    G = np.zeros((4 * n + 1, 4 * n + 1))  # augmented [[A, f], [0, 0]] dt
    A = _jacobian_template(n)
    # Balance the exponential: velocities scaled by 1 / w_max (w_max ~ the stiffest mode)
    # make A's entries of the order of its eigenvalues, so that few squarings are needed.
    Minv0 = np.linalg.inv(_mass_matrix(model, x0[:n]))
    w_max = np.sqrt(np.max(p.stiffness * np.maximum(np.diag(Minv0), 1.0 / p.rotor_inertia)))
    d = np.ones(4 * n)
    d[n : 2 * n] = d[3 * n :] = 1.0 / w_max
    scale = d[:, None] / d[None, :] * dt
    kp, kv, ki = p.kp, p.kv, p.ki
    tau_ext = np.zeros(n)
    if correction is not None:
        every = round(correction.cycle / float(dt))
        if every < 1 or abs(every * dt - correction.cycle) > 1e-6 * dt:
            raise ValueError(
                f"the correction's cycle {correction.cycle} s is not a multiple of the servo "
                f"period {dt} s"
            )
        offset = np.zeros(n)
    for k in range(ts.size):
        th, w = x[2 * n : 3 * n], x[3 * n :]
        c_k = cmd[k]
        if correction is not None:
            if k % every == 0:
                X[k] = x
                k0 = max(0, k - every + 1)
                sig = CycleSignals(
                    ts[k0 : k + 1],
                    r[k0 : k + 1],
                    X[k0 : k + 1, :n].copy(),
                    X[k0 : k + 1, 2 * n : 3 * n].copy(),
                    offset.copy(),
                )
                offset = np.asarray(correction(sig), float)
                if offset.shape != (n,) or not np.all(np.isfinite(offset)):
                    raise ValueError(f"the correction must return {n} finite joint offsets")
            c_k = c_k + offset
        # Servo: P position loop, PI velocity loop, velocity feed-forward (resolver side).
        e = kp * (c_k - th) + ff[k] - w
        z += e * dt
        u = kv * e + ki * z
        X[k], U[k] = x, u
        if loaded:
            Wlog[k] = wrench_at(k, x[:n], x[n : 2 * n])
            tau_ext = _external_torque(model, data, fid, x[:n], Wlog[k])
        if k == ts.size - 1:
            break
        f = _rhs_and_jacobian(model, data, p, x, u, tau_ext, A)
        # Exponential Rosenbrock-Euler: x+ = x + dt phi1(dt A) f, the last column of
        # exp([[A, f], [0, 0]] dt) (in balanced coordinates).
        G[: 4 * n, : 4 * n] = A * scale
        G[: 4 * n, 4 * n] = f * (d * dt)
        x = x + _expm(G)[: 4 * n, 4 * n] / d
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"the dynamic model diverged at t = {ts[k]:.4f} s")
    return _assemble(
        robot,
        T_ft,
        p,
        ts,
        r,
        X[:, 2 * n : 3 * n],
        X[:, :n],
        X[:, 3 * n :],
        X[:, n : 2 * n],
        U,
        Wlog,
        wrench_in_flange=False,
    )


# --- linearised modes ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Modes:
    """Oscillating modes of the closed-loop model linearised at a configuration, by
    frequency: frequency_hz (k,) undamped natural frequencies |lambda| / 2 pi; damping (k,)
    ratios -Re(lambda) / |lambda|; damped_hz (k,) Im(lambda) / 2 pi; kind (k,) "servo" or
    "elastic"; shapes (5n, k) complex eigenvectors over [q, q', theta, theta', z]. A mode
    is elastic when its gears store more strain energy, sum K |theta - q|^2, than the
    position loops, sum K_v K_p |theta|^2 (the servo's stiffness acting on the motor)."""

    frequency_hz: np.ndarray
    damping: np.ndarray
    damped_hz: np.ndarray
    kind: np.ndarray
    shapes: np.ndarray

    @property
    def servo_hz(self) -> float:
        """The lowest servo mode's natural frequency, Hz (NaN if none oscillates)."""
        f = self.frequency_hz[self.kind == "servo"]
        return float(f[0]) if f.size else float("nan")

    @property
    def elastic_hz(self) -> float:
        """The first elastic mode's natural frequency, Hz (NaN if none oscillates)."""
        f = self.frequency_hz[self.kind == "elastic"]
        return float(f[0]) if f.size else float("nan")


def closed_loop_matrix(
    robot,
    q: np.ndarray,
    params: DriveParams,
    *,
    T_flange_tcp: np.ndarray | None = None,
    wrench: np.ndarray | None = None,
    coulomb: bool = False,
) -> np.ndarray:
    """A (5n, 5n): the closed loop linearised about the drives holding q (n,) rad at rest
    (:func:`equilibrium`), state [q, q', theta, theta', z], the servo taken as continuous
    (its period is 1/20 of the modes' periods or less). Coulomb friction is left out unless
    ``coulomb``: the slope of its tanh at rest is a sticking joint, not small-signal
    damping of a moving one."""
    p = params if coulomb else params.replace(coulomb=0.0)
    n = p.n
    st = equilibrium(robot, q, p, wrench, T_flange_tcp)
    model, fid = _tcp_model(robot, T_flange_tcp)
    data = model.createData()
    W = np.zeros(6) if wrench is None else np.asarray(wrench, float)
    tau_ext = _external_torque(model, data, fid, st.q_link, W)
    x = np.concatenate([st.q_link, st.qd_link, st.q_motor, st.qd_motor])
    u = p.stiffness * (st.q_motor - st.q_link)
    A4 = _jacobian_template(n)
    _rhs_and_jacobian(model, data, p, x, u, tau_ext, A4)
    A = np.zeros((5 * n, 5 * n))
    A[: 4 * n, : 4 * n] = A4
    i, B = np.arange(n), p.rotor_inertia
    A[3 * n + i, 2 * n + i] -= p.kv * p.kp / B
    A[3 * n + i, 3 * n + i] -= p.kv / B
    A[3 * n + i, 4 * n + i] = p.ki / B
    A[4 * n + i, 2 * n + i] = -p.kp
    A[4 * n + i, 3 * n + i] = -1.0
    return A


def modes(
    robot,
    q: np.ndarray,
    params: DriveParams,
    *,
    T_flange_tcp: np.ndarray | None = None,
    wrench: np.ndarray | None = None,
    coulomb: bool = False,
) -> Modes:
    """The oscillating modes (complex pole pairs) of :func:`closed_loop_matrix` at q."""
    n = params.n
    lam, V = np.linalg.eig(
        closed_loop_matrix(
            robot, q, params, T_flange_tcp=T_flange_tcp, wrench=wrench, coulomb=coulomb
        )
    )
    # Oscillating pairs only; the rigid-body zeros of an unheld joint split into +-1e-8 i.
    keep = (lam.imag > 1e-9 * np.abs(lam)) & (np.abs(lam) > 1e-6 * np.abs(lam).max())
    lam, V = lam[keep], V[:, keep]
    order = np.argsort(np.abs(lam))
    lam, V = lam[order], V[:, order]
    dq, dth = V[:n], V[2 * n : 3 * n]
    gear = np.sum(params.stiffness[:, None] * np.abs(dth - dq) ** 2, axis=0)
    servo = np.sum((params.kv * params.kp)[:, None] * np.abs(dth) ** 2, axis=0)
    return Modes(
        _readonly(np.abs(lam) / (2 * np.pi)),
        _readonly(-lam.real / np.abs(lam)),
        _readonly(lam.imag / (2 * np.pi)),
        _readonly(np.where(gear > servo, "elastic", "servo"), dtype=str),
        V,
    )


# --- experiments and execution -------------------------------------------------------


def excite(
    robot,
    q0: np.ndarray,
    signal: np.ndarray,
    dt: float,
    params: DriveParams,
    *,
    wrench: WrenchInput = None,
    T_flange_tcp: np.ndarray | None = None,
) -> DynamicRun:
    """An identification experiment: the reference q0 + signal, signal (N, n) rad an
    additive joint excitation (chirp, multisine, ...) sampled every dt s from t = 0, q0 (n,)
    the configuration it is applied around (or (N, n), a trajectory). The run starts at
    equilibrium with the reference's initial position and velocity; its outputs (resolver,
    arm side, TCP poses, wrist wrench, motor torques) are per servo sample."""
    signal = np.asarray(signal, float)
    if signal.ndim != 2 or signal.shape[1] != robot.model.nv:
        raise ValueError(f"signal must be (N, {robot.model.nv}), got {signal.shape}")
    t = dt * np.arange(len(signal))
    q_ref = np.broadcast_to(np.asarray(q0, float), signal.shape) + signal
    return simulate(robot, t, q_ref, params, wrench=wrench, T_flange_tcp=T_flange_tcp)


def tcp_frame(cell) -> np.ndarray:
    """T_flange_tcp (4, 4) mm of a cell: the tool tip on the flange when the robot holds the
    spindle, the part frame when it holds the part (what the tracker follows)."""
    return np.asarray(cell.T_tool if cell.setup == "robot_holds_spindle" else cell.T_part)


def part_wrench_to_tcp(cell, q: np.ndarray, T_part_tool: np.ndarray, W: np.ndarray):
    """The process wrench W (N, 6) on the tool at its tip, part frame (N, N mm), as the
    wrench on the robot at its TCP (:func:`tcp_frame`) in base-frame components, (N, 6),
    at joint angles q (N, n). With the robot holding the spindle the wrench acts at the
    tool tip as it is; with the robot holding the part its reaction -W acts on the part at
    the contact point T_part_tool[:, :3, 3], moved to the part frame's origin (M + p x F)."""
    W = np.asarray(W, float)
    T_base_world = np.linalg.inv(cell.T_world_base)
    if cell.setup == "robot_holds_spindle":
        R = np.broadcast_to((T_base_world @ cell.T_part)[:3, :3], (len(W), 3, 3))
        F, M = W[:, :3], W[:, 3:]
    else:
        R = (cell.robot.fk_many(q) @ cell.T_part)[:, :3, :3]  # part -> base, moving
        p = np.asarray(T_part_tool)[:, :3, 3]
        F, M = -W[:, :3], -(W[:, 3:] + np.cross(p, W[:, :3]))
    return np.hstack([np.einsum("kij,kj->ki", R, F), np.einsum("kij,kj->ki", R, M)])


@dataclass(frozen=True, eq=False)
class DynamicExecution(Execution):
    """An :class:`~robotprog.execution.Execution` by the dynamic model: T_part_tool (N, 4,
    4) at the program's samples, radius, wrench (the process wrench, part frame at the tip),
    context, iterations and converged as there, and ``run``, the last dynamic run (servo
    rate: resolver and arm signals, wrist force/torque)."""

    run: DynamicRun


class _GivenWrench:
    """A wrench series given by the caller, as a cutting-force stage of :func:`execute`."""

    stage = "cutting_force"

    def __init__(self, W: np.ndarray) -> None:
        self.W = W

    def apply(self, ctx) -> np.ndarray:
        return self.W


def execute_dynamic(
    program,
    part=None,
    effects=(),
    *,
    wrench: np.ndarray | None = None,
    params: DriveParams | None = None,
    iterations: int = 15,
    tol: float = 1e-5,
) -> DynamicExecution:
    """Execute ``program`` on the dynamic model: the tool poses T_part_tool (N, 4, 4) the
    arm really takes at the program's samples, in the form the quasi-static
    :func:`~robotprog.execution.execute` gives them to the cut simulation.

    With a part, this is ``execute`` with the dynamic arm behind it: the cutting-force
    effects give the wrench (plus ``wrench``, (N, 6) part frame at the tool tip, if given),
    the deflection/engagement coupling iterates (each iteration a dynamic run; ``tol`` mm
    on the radial depth), tool-pose effects compose on the arm's poses, tool-geometry
    effects give the radius. The arm's compliance is the model's own: a JointCompliance
    effect would count it twice and is refused. Without a part the program runs once under
    ``wrench`` (zero if None); radius is NaN (no cutter known) and effects are refused.
    ``params`` default to :func:`drive_params` of the cell's robot."""
    cell = program.cell
    robot = cell.robot
    p = drive_params(robot) if params is None else params
    T_ft = tcp_frame(cell)
    if any(type(e).__name__ == "JointCompliance" for e in effects):
        raise ValueError(
            "the dynamic model has its own joint compliance: leave out JointCompliance"
        )
    if wrench is not None and np.shape(wrench) != (len(program), 6):
        raise ValueError(f"wrench must be ({len(program)}, 6), got {np.shape(wrench)}")
    runs: list[DynamicRun] = []

    def arm(ctx: ExecutionContext) -> np.ndarray:
        W = part_wrench_to_tcp(cell, ctx.q, ctx.T_part_tool, ctx.wrench)
        run = simulate(robot, ctx.t, ctx.q, p, wrench=W, T_flange_tcp=T_ft)
        runs.append(run)
        return cell.tool_in_part(run.at(ctx.t).T_base_flange_arm)

    if part is not None:
        extra = [] if wrench is None else [_GivenWrench(np.asarray(wrench, float))]
        ex = execute(program, part, [*effects, *extra], iterations=iterations, tol=tol, arm=arm)
        return DynamicExecution(
            ex.T_part_tool, ex.radius, ex.wrench, ex.context, ex.iterations, ex.converged, runs[-1]
        )
    if effects:
        raise ValueError("effects need the part (engagement, cutter): pass part=")
    W = np.zeros((len(program), 6)) if wrench is None else np.asarray(wrench, float)
    T_nom = program.tcp_path()
    ctx = ExecutionContext(program.t, program.q, T_nom, np.zeros(len(program)), cell, None, W, None)
    T = arm(ctx)
    return DynamicExecution(T, np.full(len(program), np.nan), W, ctx, 1, True, runs[-1])
