"""A static load test of the arm in a simulated cell, as a user makes one: known forces
hung or pulled at the tool tip at several poses near the cut, the tip's displacement
measured with the world's tracker (loaded against unloaded, a reflector at the tip), and
the joint compliances fitted to the displacements by least squares, linear in them.

Physics: a force F (N, base frame) at the tip loads the joints with tau = J_t^T F (J_t the
tip's (3, n) translational Jacobian, mm/rad); each joint turns by c_i tau_i (c rad/(N m));
the tip moves by J_t diag(c) J_t^T F (mm, with tau in N mm turned to N m). The world's
true compliances (its ``JointCompliance``, else the robot file's 1/K) make the truth; the
tracker's noise (its MPE at the tip's distance over CHI3_95, per axis, twice: both
readings) the measurement. A joint the forces cannot load (the last one, whose axis runs
through the tip) is not identified: its estimate is the robot file's value and said so.
Units mm, N, rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cam import se3
from cam.stats import CHI3_95

__all__ = ["LOAD_N", "LoadTest", "load_point", "load_test", "load_test_poses", "tip_jacobians"]

LOAD_N = 200.0  # the test force, N: a few hundred N are hung or pulled in a load test
_IDENTIFIED = 5.0  # a compliance is identified when its estimate is this many sigmas off 0


@dataclass(frozen=True)
class LoadTest:
    """The fitted compliances ``c`` (n,) rad/(N m), their covariance (n, n), which were
    identified (bool (n,); the others are the robot file's), the residual RMS of the
    displacements (mm), the tracker sigma per axis and reading (mm) and the number of
    displacement readings (poses x forces)."""

    c: np.ndarray
    covariance: np.ndarray
    identified: np.ndarray
    residual_rms: float
    sigma: float
    readings: int

    def values(self) -> dict[str, float]:
        """{"c1": ..., ...}: the model file's ``JointCompliance`` values."""
        return {f"c{i + 1}": float(v) for i, v in enumerate(self.c)}


def load_point(cell) -> np.ndarray:
    """(3,) mm, flange frame: where the test loads the arm: the tool tip when the arm
    carries the spindle, the part frame's origin when it carries the part."""
    T = cell.T_tool if cell.setup == "robot_holds_spindle" else cell.T_part
    return np.asarray(T[:3, 3], float)


def tip_jacobians(cell, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((P, 3, n) translational Jacobians of the load point (:func:`load_point`), mm/rad,
    base frame; (P, 3) its positions, mm, base frame) at joints q (P, n)."""
    robot = cell.robot
    J = robot.jacobians(q)
    T = robot.fk_many(q)
    r = np.einsum("pij,j->pi", T[:, :3, :3], load_point(cell))  # flange origin to the point
    # v_point = v_flange + w x r, column by column
    Jt = J[:, :3, :] + np.cross(J[:, 3:, :], r[:, :, None], axisa=1, axisb=1, axisc=1)
    return Jt, T[:, :3, 3] + r


def load_test_poses(q_centre: np.ndarray, n: int, spread_deg: float, rng) -> np.ndarray:
    """(n, dof) poses about ``q_centre`` (rad): the centre first, then uniform draws within
    +-``spread_deg`` on every joint (a test near the cut's configurations)."""
    q0 = np.asarray(q_centre, float)
    d = rng.uniform(-1.0, 1.0, (n - 1, q0.size)) * np.radians(spread_deg)
    return np.vstack([q0, q0 + d])


def _design(Jt: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(P * F * 3, n): the displacement per unit compliance, mm per rad/(N m), of every
    pose's tip under every force (N, base frame)."""
    tau = np.einsum("pai,fa->pfi", Jt, F) / 1000.0  # N m per rad/... : (P, F, n)
    A = np.einsum("pai,pfi->pfai", Jt, tau)  # (P, F, 3, n)
    return A.reshape(-1, Jt.shape[2])


def load_test(cell, world, q_poses: np.ndarray, *, load_n: float = LOAD_N, seed: int = 0):
    """Simulate the load test of ``cell``'s arm in ``world`` at poses ``q_poses`` (P, n):
    forces of ``load_n`` N along +-x, +-y, +-z of the base at the tip, each reading the
    tracker's; fit the compliances by least squares. Returns a :class:`LoadTest`."""
    robot = cell.robot
    n = robot.model.nq
    nominal = 1.0 / np.asarray(robot.stiffness, float)
    true = nominal.copy()
    if world is not None:
        for we in world.effects:
            if type(we.effect).__name__ == "JointCompliance":
                true = np.array([we.effect.values[f"c{i + 1}"] for i in range(n)], float)
    F = load_n * np.vstack([np.eye(3), -np.eye(3)])
    Jt, tips = tip_jacobians(cell, np.asarray(q_poses, float))
    A = _design(Jt, F)
    truth = A @ true
    if world is not None:
        tr = world.tracker
        p_world = se3.apply(cell.T_world_base, tips)
        d = np.linalg.norm(p_world - tr.T_world_tracker[:3, 3], axis=1)
        sig_pose = (tr.mpe_const + tr.mpe_per_m * d / 1000.0) / CHI3_95
    else:
        sig_pose = np.full(len(tips), 0.01)
    sig = np.repeat(sig_pose * np.sqrt(2.0), len(F) * 3)  # loaded minus unloaded
    rng = np.random.default_rng([seed, 7331])
    y = truth + rng.normal(0.0, 1.0, truth.shape) * sig
    Aw, yw = A / sig[:, None], y / sig
    # Columns the forces barely load carry no information: fit the others only.
    scale = np.linalg.norm(Aw, axis=0)
    keep = scale > 1e-6 * scale.max()
    c = nominal.copy()
    cov = np.zeros((n, n))
    if keep.any():
        Ak = Aw[:, keep]
        P = np.linalg.pinv(Ak.T @ Ak)
        ck = P @ (Ak.T @ yw)
        c[keep] = ck
        cov[np.ix_(keep, keep)] = P
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    identified = keep & (c > _IDENTIFIED * sd)
    c = np.where(identified, c, nominal)
    resid = y - A @ c
    return LoadTest(
        c, cov, identified, float(np.sqrt(np.mean(resid**2))), float(np.median(sig)), int(y.size)
    )
