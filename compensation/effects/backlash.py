"""Lost motion at joint velocity reversals (backlash) as a fittable tool-pose effect.

Each joint i has a play of width b_i (rad, at the joint's output): while the drive turns one
way the gear's flank on that side carries the output, which trails the command by half the
play; after a reversal the other flank is taken up and the output trails on the other side.
With the engagement state z_i(t) in [-1, 1] (+1: the last motion was positive),

    q_actual = q - (b / 2) z,

and the tool pose follows through the robot model and the cell, FK(q_actual) against FK(q)
(:func:`compensation.effects.library.pose_deviations`, exact, as for joint zero offsets).

Conventions: t (N,) s; q (N, n) commanded joint angles, rad; the motion that reaches sample
k is q[k] - q[k-1], "significant" when faster than a deadband (rad/s). z follows the sign
of the latest significant motion, held through stops and slower motion (hysteresis); before
the first significant motion a joint rests on the flank of that first motion (it approached
its start from that side); a joint that never moves rests on its positive flank (+1, a
convention: its side is not observable from its motion). With a ``transition`` of w rad,
z moves from one flank to the other over w rad of significant travel after a reversal (the
stop operator z_k = clip(z_(k-1) + 2 dq_k / w, -1, 1)); w = b is the classical play
operator (dead zone) of width b.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from compensation.effects.base import Effect, ExecutionContext, Param
from compensation.effects.library import pose_deviations

__all__ = ["JointBacklash", "engagement_state", "motion_sign"]


def _significant_motion(t: np.ndarray, q: np.ndarray, deadband: float):
    """(dq (N-1, n) rad, moved (N-1, n) bool): the motion reaching samples 1..N-1 and
    whether it is faster than ``deadband`` rad/s (a jump at a repeated time counts)."""
    if deadband < 0:
        raise ValueError(f"deadband must be >= 0 rad/s, not {deadband}")
    t = np.asarray(t, float)
    q = np.asarray(q, float)
    dq = np.diff(q, axis=0)
    # |dq| > deadband dt: no division, so repeated time stamps need no special case.
    moved = np.abs(dq) > deadband * np.diff(t)[:, None]
    return dq, moved


def motion_sign(t: np.ndarray, q: np.ndarray, deadband: float = 1e-4) -> np.ndarray:
    """s (N, n) in {-1, +1}: the sign of each joint's latest motion faster than
    ``deadband`` rad/s, held through stops; before a joint's first such motion its sign,
    +1 for a joint that never moves. t (N,) s; q (N, n) rad."""
    q = np.asarray(q, float)
    N, n = q.shape
    dq, moved = _significant_motion(t, q, deadband)
    # Row k: the motion that reaches sample k (none reaches sample 0).
    moved = np.vstack([np.zeros((1, n), bool), moved])
    signs = np.sign(np.vstack([np.zeros((1, n)), dq]))
    # Forward fill: the latest sample a significant motion reached, 0 before the first;
    # those take the first such sample instead (argmax: the first True, 0 if none).
    last = np.maximum.accumulate(np.where(moved, np.arange(N)[:, None], 0), axis=0)
    last = np.where(last == 0, np.argmax(moved, axis=0)[None, :], last)
    s = np.take_along_axis(signs, last, axis=0)
    s[:, ~moved.any(axis=0)] = 1.0
    return s


def engagement_state(
    t: np.ndarray,
    q: np.ndarray,
    deadband: float = 1e-4,
    transition: float | Sequence[float] = 0.0,
) -> np.ndarray:
    """z (N, n) in [-1, 1]: which flank of each joint's play carries it (see the module).

    transition : rad of significant travel over which z crosses from -1 to +1 after a
    reversal, a float or one per joint (0: at once, z = :func:`motion_sign`). A reversal
    before the crossing ends starts from where z got to (the stop operator), so this loops
    over each joint's reversals (a handful on a cut), not over the samples.
    """
    q = np.asarray(q, float)
    s = motion_sign(t, q, deadband)
    w = np.broadcast_to(np.asarray(transition, float), (q.shape[1],))
    if np.any(w < 0):
        raise ValueError(f"transition must be >= 0 rad, not {transition}")
    if not np.any(w > 0):
        return s
    dq, moved = _significant_motion(t, q, deadband)
    z = s.copy()
    for j in np.nonzero(w > 0)[0]:
        travel = np.concatenate([[0.0], np.cumsum(np.where(moved[:, j], np.abs(dq[:, j]), 0.0))])
        # Segments of one direction start where s flips: at a reversal's first sample.
        start = np.concatenate([[0], np.nonzero(np.diff(s[:, j]))[0] + 1])
        seg = np.cumsum(np.isin(np.arange(len(s)), start)) - 1
        before = travel[np.maximum(start - 1, 0)]  # travel before each segment's first step
        base = np.empty(len(start))  # z just before each segment's first step
        base[0] = s[0, j]
        for m in range(1, len(start)):
            gone = travel[start[m] - 1] - before[m - 1]
            base[m] = np.clip(base[m - 1] + s[start[m - 1], j] * 2.0 * gone / w[j], -1.0, 1.0)
        z[:, j] = np.clip(base[seg] + s[:, j] * 2.0 * (travel - before[seg]) / w[j], -1.0, 1.0)
    return z


class JointBacklash(Effect):
    """Lost motion in the joints' gears: joint i's output trails its command by b_i / 2 on
    the side of its last motion, q_actual = q - (b / 2) z (z of :func:`engagement_state`,
    +1 after positive motion), so a reversal moves the joint by b_i. Exact through the
    robot model and the cell; linear in b to first order only (design matrix by finite
    differences). A joint that does not reverse on a path gives the constant joint zero
    offset -b_i / 2 s_i.

    Settings: ``deadband`` rad/s, the speed below which a joint counts as stopped (its
    flank is held); ``transition`` rad (float or one per joint), the travel over which the
    play is taken up after a reversal (0: at once), or None for the width b_i itself: the
    classical play operator, where the output stands still until the command has crossed
    the play (then z depends on b too, still by finite differences).
    """

    stage = "tool_pose"
    params = tuple(Param(f"b{i + 1}", "rad", 0.0, (0.0, 0.005)) for i in range(6))

    def __init__(
        self,
        deadband: float = 1e-4,
        transition: float | Sequence[float] | None = 0.0,
        **values: float,
    ) -> None:
        super().__init__(**values)
        self.deadband = deadband
        self.transition = transition

    def state(self, ctx: ExecutionContext, theta: np.ndarray) -> np.ndarray:
        """z (N, n) in [-1, 1] along the program (:func:`engagement_state`) for the
        widths theta (n,) rad (used only with ``transition`` None)."""
        w = np.abs(np.asarray(theta, float)) if self.transition is None else self.transition
        return engagement_state(ctx.t, ctx.q, self.deadband, w)

    def joint_offsets(self, ctx: ExecutionContext, theta: np.ndarray) -> np.ndarray:
        """q_actual - q (N, n) rad for the widths theta (n,) rad."""
        theta = np.asarray(theta, float)
        return -0.5 * theta[None, :] * self.state(ctx, theta)

    def deviation(self, ctx, theta):
        robot = ctx.cell.robot
        return pose_deviations(ctx, robot.fk_many(ctx.q + self.joint_offsets(ctx, theta)))
