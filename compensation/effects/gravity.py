"""Joint deflection under the arm's own weight (and a payload's), as a fittable effect.

Gravity loads every joint of the arm with a torque that depends on the configuration; each
joint's gear yields by its compliance, and the tool ends up where the deflected joint
angles put it. The link masses are the robot model's (the robot files give point masses at
the joint origins, :mod:`robotprog.robot`); a payload (the spindle, or the part the robot
holds) is a point mass on the carried body.

Conventions: joint torques in N m about each joint's axis (positive as the joint angle),
the torque gravity exerts on the joint: minus Pinocchio's generalised gravity g(q), which
is the torque that holds the arm, so that a joint yields by +c tau. Compliances in
rad/(N m). Gravity is the world's -z at the magnitude of the robot model's ``gravity``
(Pinocchio's 9.81 m/s^2), turned into the base frame by the cell's T_world_base (a tilted
or ceiling-mounted base); the model's own ``gravity`` direction is not used, since the
cell, not the robot file, knows how the base stands. Lengths: mm at this module's
boundary, m inside (the Pinocchio model is SI). Twists (N, 6) in the part frame as in
:mod:`compensation.effects.base`.

The kinematics of all the joints are evaluated here in numpy over all samples at once,
from the Pinocchio model's joint placements and axes (a serial chain of revolute joints),
so neither the torques nor the deviation loop over samples and nothing needs caching; the
tests check them against Pinocchio's ``computeGeneralizedGravity``, the potential energy
of its placements and the robot's forward kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cam import se3
from compensation.effects.base import Effect, ExecutionContext, Param

__all__ = ["GravityDeflection", "gravity_torques"]


@dataclass(frozen=True)
class _Chain:
    """The constants of a serial chain of n revolute joints, SI units.

    placements : (n, 4, 4) joint i's frame in its parent's at q_i = 0; axes : (n, 3) unit
    axis of joint i in its own frame; masses : (n,) kg of the body moved by joint i;
    coms : (n, 3) its mass centre in joint i's frame; flange_joint : index (0-based) of the
    joint that carries the flange; T_joint_flange : (4, 4) the flange in that joint's frame.
    """

    placements: np.ndarray
    axes: np.ndarray
    masses: np.ndarray
    coms: np.ndarray
    flange_joint: int
    T_joint_flange: np.ndarray


def _chain(robot) -> _Chain:
    """The chain of ``robot`` (a :class:`robotprog.robot.Robot`); ValueError unless its
    model is a serial chain of single-axis revolute joints (every robot file's model is)."""
    model = robot.model
    n = model.njoints - 1
    serial = all(model.parents[i] == i - 1 for i in range(1, n + 1))
    if not serial or any(model.nqs[i] != 1 or model.nvs[i] != 1 for i in range(1, n + 1)):
        raise ValueError(f"{robot.name}: gravity deflection needs a serial chain of 1-DoF joints")
    data = model.createData()
    pin.computeJointJacobians(model, data, pin.neutral(model))
    axes = np.empty((n, 3))
    for i in range(1, n + 1):
        # A joint's own column of its LOCAL Jacobian is its motion subspace S = (v, w):
        # a revolute joint turns about an axis through its origin, v = 0, |w| = 1.
        S = pin.getJointJacobian(model, data, i, pin.ReferenceFrame.LOCAL)[:, model.idx_vs[i]]
        if np.abs(S[:3]).max() > 1e-12 or abs(np.linalg.norm(S[3:]) - 1.0) > 1e-12:
            raise ValueError(f"{robot.name}: joint {i} is not revolute")
        axes[i - 1] = S[3:]
    frame = model.frames[robot.flange_frame]
    return _Chain(
        placements=np.array([model.jointPlacements[i].homogeneous for i in range(1, n + 1)]),
        axes=axes,
        masses=np.array([model.inertias[i].mass for i in range(1, n + 1)]),
        coms=np.array([model.inertias[i].lever for i in range(1, n + 1)]),
        flange_joint=int(frame.parentJoint) - 1,
        T_joint_flange=frame.placement.homogeneous,
    )


def _joint_frames(chain: _Chain, Q: np.ndarray) -> np.ndarray:
    """(N, n, 4, 4) every joint's frame in the base frame (m) at joint angles Q (N, n)."""
    Q = np.atleast_2d(np.asarray(Q, float))
    N, n = Q.shape
    out = np.empty((N, n, 4, 4))
    T = np.broadcast_to(np.eye(4), (N, 4, 4))
    eye = np.eye(3)
    for i in range(n):  # down the chain; each step is vectorised over the samples
        K = se3.hat(chain.axes[i])
        s, c = np.sin(Q[:, i])[:, None, None], np.cos(Q[:, i])[:, None, None]
        R = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
        R[:, :3, :3] = eye + s * K + (1.0 - c) * (K @ K)  # Rodrigues, about the joint axis
        T = T @ chain.placements[i] @ R
        out[:, i] = T
    return out


def _flange_mm(chain: _Chain, frames: np.ndarray) -> np.ndarray:
    """T_base_flange (N, 4, 4) in mm from the joint frames (N, n, 4, 4) in m."""
    T = frames[:, chain.flange_joint] @ chain.T_joint_flange
    T[:, :3, 3] *= 1000.0
    return T


def _gravity_base(cell, model) -> np.ndarray:
    """(3,) m/s^2: gravity in the base frame, the world's -z at the model's magnitude."""
    g0 = float(np.linalg.norm(model.gravity.linear))
    return cell.T_world_base[:3, :3].T @ np.array([0.0, 0.0, -g0])


def _payload_in_joint(cell, chain: _Chain, payload_com) -> np.ndarray:
    """(3,) m: the payload's mass centre in the frame of the joint carrying the flange.
    ``payload_com`` (3,) mm is given in the frame of the body the robot carries: the tool
    (origin at the cutter tip) with the spindle on the flange, the part with the part in
    the gripper."""
    com = np.asarray(payload_com, float)
    if com.shape != (3,) or not np.all(np.isfinite(com)):
        raise ValueError(f"payload_com must be three finite numbers (mm), got {payload_com!r}")
    T_flange_body = cell.T_tool if cell.setup == "robot_holds_spindle" else cell.T_part
    p = T_flange_body[:3, :3] @ com + T_flange_body[:3, 3]  # mm, flange frame
    return chain.T_joint_flange[:3, :3] @ (p / 1000.0) + chain.T_joint_flange[:3, 3]


def _torques(cell, chain, frames, payload_kg, payload_com) -> np.ndarray:
    """(N, n) N m: the torque gravity exerts about every joint axis, at the joint frames
    (N, n, 4, 4) m; see :func:`gravity_torques`."""
    m_p = float(payload_kg)
    if not np.isfinite(m_p) or m_p < 0:
        raise ValueError(f"payload_kg must be a finite mass >= 0 (kg), got {payload_kg!r}")
    R, o = frames[..., :3, :3], frames[..., :3, 3]
    p = np.einsum("nkij,kj->nki", R, chain.coms) + o  # mass centres, base frame, m
    # First moments of the mass beyond each joint: sum over k >= i of m_k p_k (serial chain).
    first = np.cumsum((chain.masses[:, None] * p)[:, ::-1], axis=1)[:, ::-1]
    mass = np.cumsum(chain.masses[::-1])[::-1] * np.ones(frames.shape[:2])
    if m_p > 0:
        j = chain.flange_joint
        pp = R[:, j] @ _payload_in_joint(cell, chain, payload_com) + o[:, j]
        first[:, : j + 1] += m_p * pp[:, None]
        mass[:, : j + 1] += m_p
    axis = np.einsum("nkij,kj->nki", R, chain.axes)
    g = _gravity_base(cell, cell.robot.model)
    # Moment of the weights beyond joint i about its origin o_i, along its axis a_i:
    # a_i . sum_k (p_k - o_i) x m_k g.
    tau = np.einsum("nki,nki->nk", axis, np.cross(first - mass[..., None] * o, g))
    # A joint that carries nothing (a vertical first axis, a wrist axis through the mass)
    # gets the rounding of the moments, 1e-16 of them: made 0, or a bounded fit would fill
    # its empty column with any compliance.
    scale = (np.linalg.norm(first, axis=2) + mass * np.linalg.norm(o, axis=2)) * np.linalg.norm(g)
    return np.where(np.abs(tau) <= 1e-12 * scale, 0.0, tau)


def gravity_torques(
    cell, q: np.ndarray, payload_kg: float = 0.0, payload_com=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """(N, n) N m: the torque that gravity exerts about every joint's axis, at joint angles
    q (N, n) rad, from the robot model's masses and a payload of ``payload_kg`` at
    ``payload_com`` (3,) mm in the carried body's frame (see :class:`GravityDeflection`).
    Gravity is the world's -z, in the base frame through ``cell.T_world_base``. This is
    the load on the gears: minus Pinocchio's ``computeGeneralizedGravity`` (which gives
    the torque that holds the arm) with the payload added and the gravity so turned."""
    chain = _chain(cell.robot)
    return _torques(cell, chain, _joint_frames(chain, q), payload_kg, payload_com)


class GravityDeflection(Effect):
    """Quasi-static deflection of the joints under the arm's own weight: gravity exerts
    tau_i(q) (N m) about joint i (:func:`gravity_torques`: the model's link masses plus a
    payload), the gear yields by dq_i = c_i tau_i(q) (c the joint compliances, 1/K, as in
    :class:`~compensation.effects.library.JointCompliance`), and the tool goes where
    FK(q + dq) puts it instead of FK(q), through the cell (with the robot holding the part,
    the part moves and the fixed tool moves the other way relative to it).

    The deviation is the first-order one, xi = sum_i dq_i xi_i(q), xi_i the twist of joint
    i's rotation carried to the part frame: exact for one joint at a time (a rotation about
    a fixed axis is the exponential of its twist), it leaves out only the commutators of
    different joints' rotations, of order dq_i dq_j (1e-4 mm at the KR 210's stiffness).
    The torques are taken at the commanded q, not at q + dq: a relative error of order |dq|
    (1e-3 or less), the same order. So linear in c, with an exact design matrix.

    Unlike the cutting load of :class:`~compensation.effects.library.JointCompliance`,
    this load is there without cutting and depends only on the configuration. An upright
    robot's vertical first axis carries none, nor does a wrist axis through the payload's
    mass centre: those compliances are not seen (their columns are zero).

    Settings: ``payload_kg`` (kg, >= 0, default 0): a point mass on the carried body, at
    ``payload_com`` (3,) mm in that body's frame: the tool frame (origin at the cutter tip,
    z towards the tip) with the robot holding the spindle, the part frame with the robot
    holding the part; default its origin. A spindle's mass centre lies on the tool axis
    behind the tip: ``payload_com = (0, 0, -d)`` for d mm from the tip.
    """

    stage = "tool_pose"
    params = tuple(Param(f"c{i + 1}", "rad/(N m)", 0.0, (0.0, 1e-4)) for i in range(6))
    linear = True

    def __init__(
        self, payload_kg: float = 0.0, payload_com=(0.0, 0.0, 0.0), **values: float
    ) -> None:
        super().__init__(**values)
        self.payload_kg = payload_kg
        self.payload_com = payload_com

    @classmethod
    def from_robot(cls, robot, scale: float = 1.0, **settings) -> GravityDeflection:
        """The compliances 1/K of the robot file's joint stiffness (times ``scale``), with
        the payload ``settings``; ValueError if the file gives no stiffness for a joint."""
        k = np.asarray(robot.stiffness, float)
        if not np.all(np.isfinite(k) & (k > 0)):
            raise ValueError(
                f"{robot.name}: the robot file gives no stiffness_nm_per_rad for every joint"
            )
        return cls(**settings, **{f"c{i + 1}": scale / ki for i, ki in enumerate(k)})

    def torques(self, ctx: ExecutionContext) -> np.ndarray:
        """(N, n) N m: the gravity torques about the joints along the program."""
        return gravity_torques(ctx.cell, ctx.q, self.payload_kg, self.payload_com)

    def _columns(self, ctx: ExecutionContext) -> np.ndarray:
        """(N * 6, n): the tool's twist (part frame) per unit compliance of each joint."""
        cell = ctx.cell
        chain = _chain(cell.robot)
        n = chain.axes.shape[0]
        if n != len(self.params):
            raise ValueError(f"GravityDeflection needs a 6-joint robot, {cell.robot.name} has {n}")
        frames = _joint_frames(chain, ctx.q)
        tau = _torques(cell, chain, frames, self.payload_kg, self.payload_com)
        axis = np.einsum("nkij,kj->nki", frames[..., :3, :3], chain.axes)  # base frame
        origin = frames[..., :3, 3] * 1000.0  # mm
        T_base_world = se3.invert(cell.T_world_base)
        if cell.setup == "robot_holds_spindle":
            T_part_base = np.broadcast_to(se3.invert(T_base_world @ cell.T_part), (ctx.n, 4, 4))
            sign = 1.0  # the tool turns with the joint
        else:
            T_part_base = np.linalg.inv(_flange_mm(chain, frames) @ cell.T_part)  # it moves
            sign = -1.0  # the fixed tool, seen from the turning part, turns the other way
        # Joint i turning by dq about axis a through o: the twist (o x a, a) dq in the base
        # frame (taken about its origin), moved to the part frame by Ad(T_part_base).
        R, t = T_part_base[:, None, :3, :3], T_part_base[:, None, :3, 3]
        w = np.einsum("nkij,nkj->nki", R, axis)
        v = np.einsum("nkij,nkj->nki", R, np.cross(origin, axis)) + np.cross(t, w)
        cols = sign * np.concatenate([v, w], axis=2) * tau[..., None]  # (N, n, 6)
        return cols.transpose(0, 2, 1).reshape(ctx.n * 6, n)

    def deviation(self, ctx, theta):
        return (self._columns(ctx) @ np.asarray(theta, float)).reshape(ctx.n, 6)

    def design_matrix(self, ctx, theta=None):
        return self._columns(ctx)
