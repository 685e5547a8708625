"""The closed loop of the dynamic model linearised at a configuration, and its modes.

State [q, q', theta, theta', z] (5n,): the drives' state and the velocity loops'
integrators (see :mod:`robotprog.dynamics`). Units: rad, rad/s, Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cam.arrays import readonly
from robotprog.dynamics.drives import DriveParams
from robotprog.dynamics.links import external_torque, tcp_model
from robotprog.dynamics.model import equilibrium, jacobian_template, rhs_and_jacobian

__all__ = ["Modes", "closed_loop_matrix", "modes"]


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
    model, fid = tcp_model(robot, T_flange_tcp)
    data = model.createData()
    W = np.zeros(6) if wrench is None else np.asarray(wrench, float)
    tau_ext = external_torque(model, data, fid, st.q_link, W)
    x = np.concatenate([st.q_link, st.qd_link, st.q_motor, st.qd_motor])
    u = p.stiffness * (st.q_motor - st.q_link)
    A4 = jacobian_template(n)
    rhs_and_jacobian(model, data, p, x, u, tau_ext, A4)
    A = np.zeros((5 * n, 5 * n))
    A[: 4 * n, : 4 * n] = A4
    i, B = np.arange(n), p.rotor_inertia
    A[3 * n + i, 2 * n + i] -= p.kv * p.kp / B
    A[3 * n + i, 3 * n + i] -= p.kv / B
    A[3 * n + i, 4 * n + i] = p.ki / B
    A[4 * n + i, 2 * n + i] = -p.kp
    A[4 * n + i, 3 * n + i] = -1.0
    return A


def modes(robot, q: np.ndarray, params: DriveParams, **linearisation) -> Modes:
    """The oscillating modes (complex pole pairs) of :func:`closed_loop_matrix` at q (n,)
    rad; ``linearisation`` : its keyword arguments (T_flange_tcp, wrench, coulomb)."""
    n = params.n
    lam, V = np.linalg.eig(closed_loop_matrix(robot, q, params, **linearisation))
    # Oscillating pairs only; the rigid-body zeros of an unheld joint split into +-1e-8 i.
    keep = (lam.imag > 1e-9 * np.abs(lam)) & (np.abs(lam) > 1e-6 * np.abs(lam).max())
    lam, V = lam[keep], V[:, keep]
    order = np.argsort(np.abs(lam))
    lam, V = lam[order], V[:, order]
    dq, dth = V[:n], V[2 * n : 3 * n]
    gear = np.sum(params.stiffness[:, None] * np.abs(dth - dq) ** 2, axis=0)
    servo = np.sum((params.kv * params.kp)[:, None] * np.abs(dth) ** 2, axis=0)
    return Modes(
        readonly(np.abs(lam) / (2 * np.pi)),
        readonly(-lam.real / np.abs(lam)),
        readonly(lam.imag / (2 * np.pi)),
        readonly(np.where(gear > servo, "elastic", "servo"), dtype=str),
        V,
    )
