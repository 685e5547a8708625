"""The dynamic model's right-hand side, its Jacobian, the motors' command and the static
equilibrium, and the small matrix exponential of the integrator.

State x = [q, q', theta, theta'] (4n,): link-side joint angles and rates, motor angles / gear
ratio and their rates (see :mod:`robotprog.dynamics` for the equations). Units: rad, rad/s,
N m on the link side of the gears; wrenches as force (N) and moment (N mm), base-frame
components, at the TCP frame.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from robotprog.dynamics.drives import DriveParams, DriveState
from robotprog.dynamics.links import external_torque, tcp_model

__all__ = [
    "equilibrium",
    "friction_torque",
    "jacobian_template",
    "motor_reference",
    "pade_expm",
    "rhs_and_jacobian",
]


def friction_torque(p: DriveParams, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Friction torque tau_f(w) (n,) N m and its slope d tau_f / dw (n,) N m s/rad."""
    th = np.tanh(w / p.coulomb_velocity)
    return (
        p.coulomb * th + p.viscous * w,
        p.coulomb / p.coulomb_velocity * (1.0 - th * th) + p.viscous,
    )


def rhs_and_jacobian(model, data, p: DriveParams, x, u, tau_ext, out_A):
    """f(x) (4n,) of the drives and links for the state x = [q, q', theta, theta'] with the
    motor torques u and external joint torques tau_ext (both (n,), N m, held); the Jacobian
    df/dx is written into out_A (4n, 4n). The external torque's change with q is left out
    (the process force's lever changes by mm; its stiffness is 1e-4 of the gears')."""
    n = p.n
    q, v, th, w = x[:n], x[n : 2 * n], x[2 * n : 3 * n], x[3 * n :]
    K, D, B = p.stiffness, p.damping, p.rotor_inertia
    spring = K * (th - q) + D * (w - v)
    dq_dq, dq_dv, Minv = pin.computeABADerivatives(model, data, q, v, spring + tau_ext)
    tf, dtf = friction_torque(p, w)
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


def motor_reference(model, data, p: DriveParams, q_ref: np.ndarray) -> np.ndarray:
    """The motors' position command (k, n) for link references q_ref (k, n), rad: with sag
    compensation q_ref + K^-1 g(q_ref) (the gears' deflection under gravity at rest)."""
    q_ref = np.atleast_2d(q_ref)
    if not p.sag_compensation:
        return q_ref
    g = np.array([pin.computeGeneralizedGravity(model, data, q) for q in q_ref])
    return q_ref + g / p.stiffness


def jacobian_template(n: int) -> np.ndarray:
    """(4n, 4n) the Jacobian's constant part: dq/dt = q' and d theta/dt = theta' (ones),
    zeros elsewhere; :func:`rhs_and_jacobian` fills in the rest."""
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


def pade_expm(A: np.ndarray) -> np.ndarray:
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
    model, fid = tcp_model(robot, T_flange_tcp)
    data = model.createData()
    q_ref = np.asarray(q_ref, float)
    W = np.zeros(6) if wrench is None else np.asarray(wrench, float)
    v = np.zeros_like(q_ref) if qd is None else np.asarray(qd, float)
    ki, hold = params.ki, params.kv * params.kp
    held = (ki > 0) | (hold > 0)
    cmd = motor_reference(model, data, params, q_ref)[0]
    u_f = friction_torque(params, v)[0]
    q = cmd.copy()
    for _ in range(max_iter):
        tau = pin.nonLinearEffects(model, data, q, v) - external_torque(model, data, fid, q, W)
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
