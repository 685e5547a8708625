"""Periodic transmission error of a joint's gear train, as a fittable tool-pose effect.

A reducer's output lags or leads its ideal position by an error that repeats with the
rotation of each of its stages: once per revolution of the output (eccentricity of the
output stage), once per revolution of an intermediate or input stage (a crankshaft, the
motor shaft), and at the meshes' tooth passing. Seen from the joint, every one of these is
a harmonic of the joint (output) angle q_j with a whole number of cycles per joint
revolution, its *order*. :class:`TransmissionError` models one order N and its second
harmonic on one joint; :meth:`TransmissionError.variants` lists the (joint, order) pairs
worth trying on a given program when neither is known.

Units: rad (joint angles and errors), mm (lengths along the path); twists (N, 6) in the
part frame as in :mod:`compensation.effects.base`.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

from cam import se3
from compensation.effects.base import Effect, ExecutionContext, Param

__all__ = ["TransmissionError"]

_STEP = 1e-6  # rad: joint-angle step of the kinematic central differences
_BOUND = 0.002  # rad (6.9 arcmin): several times a robot reducer's catalogue error
_SAMPLES_PER_PERIOD = 4  # fewer program samples than this to a period alias


def _whole(name: str, value: object) -> int:
    """``value`` as an int >= 1, or a ValueError naming the setting."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 1 or value != int(value):
        raise ValueError(f"TransmissionError: {name} must be a whole number >= 1, got {value!r}")
    return int(value)


def _travel(ctx: ExecutionContext) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(path, span, turned, step) of the cut: path (mm) the tool tip covers while cutting,
    span (n,) rad between each joint's extreme angles, turned (n,) rad each joint turns in
    all (its angle's total variation), step (n,) rad the largest turn of each joint from
    one sample to the next, over the cutting steps (those where ``ctx.cut_length``
    grows), or over the whole program if it never cuts."""
    if ctx.n < 2:  # a single pose: nothing turns
        none = np.zeros(ctx.q.shape[1])
        return 0.0, none, none, none
    cutting = np.diff(ctx.cut_length) > 0
    if not cutting.any():
        cutting = np.ones(ctx.n - 1, bool)
    tip = ctx.T_part_tool[:, :3, 3]
    path = float(np.linalg.norm(np.diff(tip, axis=0), axis=1)[cutting].sum())
    q = ctx.q
    steps = np.abs(np.diff(q, axis=0))[cutting]
    on = np.zeros(ctx.n, bool)
    on[:-1] |= cutting
    on[1:] |= cutting
    span = q[on].max(axis=0) - q[on].min(axis=0)
    return path, span, steps.sum(axis=0), steps.max(axis=0)


def _levers(ctx: ExecutionContext, samples: int = 64) -> np.ndarray:
    """(n,) mm per rad: the median, over up to ``samples`` poses spread along the program,
    of how far an error of joint j moves the cutter, the larger of the motions of its tip
    and of the top of its flutes (the span a flank cut uses). Central differences through
    the cell, so either set-up is covered."""
    cell, robot = ctx.cell, ctx.cell.robot
    q = ctx.q[np.unique(np.linspace(0, ctx.n - 1, min(samples, ctx.n)).astype(int))]
    up = float(getattr(ctx.tool, "flute_length", 0.0))

    def ends(Q):
        T = cell.tool_in_part(robot.fk_many(Q))
        return T[:, :3, 3], T[:, :3, 3] - up * T[:, :3, 2]  # tip, top of the flutes (-z)

    out = np.empty(robot.nq)
    for j in range(robot.nq):
        dq = np.zeros(robot.nq)
        dq[j] = _STEP
        (tp, up_p), (tm, up_m) = ends(q + dq), ends(q - dq)
        move = np.maximum(np.linalg.norm(tp - tm, axis=1), np.linalg.norm(up_p - up_m, axis=1))
        out[j] = float(np.median(move)) / (2 * _STEP)
    return out


class TransmissionError(Effect):
    """Angular transmission error of joint ``joint`` (1-based), periodic in its angle q_j
    with ``order`` N cycles per joint revolution, and its second harmonic:

        dq_j(q) = a1 cos(N q_j) + b1 sin(N q_j) + a2 cos(2 N q_j) + b2 sin(2 N q_j)  (rad),

    q_j the commanded joint angle of the robot model (rad, its own zero). The robot reaches
    FK(q + dq_j e_j) where the nominal model expects FK(q); the deviation is the left twist
    (N, 6) in the part frame between the two tool poses through the cell, exact through
    the robot model (as :class:`~compensation.effects.library.JointZeroOffsets`) for
    either set-up. A positive error turns the joint further in its positive sense.

    Order 1 is the output stage's eccentricity; a crankshaft or cycloid stage gives orders
    of a few tens, the motor shaft an order equal to the reduction ratio (a few hundred),
    which along a cut are wavelengths of a few mm to tens of mm. Linear in (a, b) to first
    order only (the kinematics are not): ``linear`` is False, and the design matrix is
    d(twist)/d(dq_j) by central differences of the joint angle times the harmonics.

    Raises ValueError for an order or a joint that is not a whole number >= 1 (here) and
    for a joint the robot does not have (at use).
    """

    stage = "tool_pose"
    params = tuple(Param(name, "rad", 0.0, (-_BOUND, _BOUND)) for name in ("a1", "b1", "a2", "b2"))
    # Its default settings (joint 1, order 1) are a zero offset and a slope on one cut; it
    # is worth trying only with the settings of :meth:`variants`.
    default_candidate = True  # see Effect.default_candidate

    def __init__(self, joint: int = 1, order: int = 1, **values: float) -> None:
        super().__init__(**values)
        self.joint, self.order = _whole("joint", joint), _whole("order", order)

    # --- the error in the joint and its effect on the tool --------------------------------
    def _index(self, ctx: ExecutionContext) -> int:
        robot = ctx.cell.robot
        if self.joint > robot.nq:
            raise ValueError(
                f"TransmissionError: joint {self.joint} is not a joint of {robot.name} "
                f"(it has joints 1 to {robot.nq})"
            )
        return self.joint - 1

    def harmonics(self, q_j: np.ndarray) -> np.ndarray:
        """(N, 4) columns cos(N q), sin(N q), cos(2 N q), sin(2 N q) of joint angles q_j
        (N,) rad: the joint error is harmonics(q_j) @ (a1, b1, a2, b2)."""
        phase = self.order * np.asarray(q_j, float)
        return np.column_stack([np.cos(phase), np.sin(phase), np.cos(2 * phase), np.sin(2 * phase)])

    def joint_error(self, ctx: ExecutionContext, theta: np.ndarray) -> np.ndarray:
        """(N,) rad: the error dq_j of the joint along the program for theta (a1, b1, a2,
        b2) rad."""
        return self.harmonics(ctx.q[:, self._index(ctx)]) @ np.asarray(theta, float)

    def _twists(self, ctx: ExecutionContext, dq: np.ndarray) -> np.ndarray:
        """Left twists (N, 6), part frame, of the joint turned by dq (N,) rad."""
        q = np.array(ctx.q, float)
        q[:, self._index(ctx)] += dq
        actual = ctx.cell.tool_in_part(ctx.cell.robot.fk_many(q))
        return se3.relative_twists(actual, ctx.T_part_tool)  # as JointZeroOffsets does

    def deviation(self, ctx, theta):
        return self._twists(ctx, self.joint_error(ctx, theta))

    def design_matrix(self, ctx, theta=None):
        # Each sample's twist depends on the parameters only through its own dq_j, so the
        # chain rule needs the kinematics twice (at dq_j +- a step), not twice per parameter.
        theta = self.theta if theta is None else np.asarray(theta, float)
        H = self.harmonics(ctx.q[:, self._index(ctx)])
        dq = H @ theta
        g = (self._twists(ctx, dq + _STEP) - self._twists(ctx, dq - _STEP)) / (2 * _STEP)
        return (g[:, :, None] * H[:, None, :]).reshape(ctx.n * 6, H.shape[1])

    def wavelength_mm(self, ctx: ExecutionContext) -> float:
        """Mean wavelength (mm) of the fundamental along the cut: the tip's path while
        cutting over the periods it spans, 2 pi path / (N turned_j); inf if the joint
        does not turn."""
        path, _, turned, _ = _travel(ctx)
        t = float(turned[self._index(ctx)])
        return 2 * np.pi * path / (self.order * t) if t > 0 else math.inf

    # --- the settings worth trying -------------------------------------------------------
    @classmethod
    def variants(
        cls,
        ctx: ExecutionContext,
        min_periods: float = 1.5,
        min_wavelength_mm: float = 2.0,
        max_orders: int = 12,
        max_settings: int = 60,
        min_lever_mm: float = 10.0,
    ) -> list[dict[str, int]]:
        """Settings {"joint": j, "order": N} worth trying on this program, by joint, then
        order (each dict goes to ``cls(**setting)``).

        Over the cut (the steps where ``ctx.cut_length`` grows; the whole program if it
        never cuts) joint j spans s_j rad between its extremes and turns t_j rad in all,
        while the tip covers a path of L mm. Order N then shows N s_j / (2 pi) periods and
        a mean wavelength along the path of 2 pi L / (N t_j) mm. For each joint the orders
        run from the one giving ``min_periods`` periods (fewer cannot be told from a zero
        offset and a slope) to the one giving ``min_wavelength_mm`` (shorter is a few
        samples per period, and the cutter's own diameter smooths it off the surface), on
        a geometric grid of at most ``max_orders`` whole numbers: equal steps in log-order,
        as a gear train's orders are products of tooth counts spread over decades. Orders
        whose period would take fewer than 4 program samples where the joint turns fastest
        are left out too (the program could not carry them; this binds on programs sampled
        more coarsely than a controller cycle).

        The grid screens which joint and which decade. A variant of order N' captures a
        true order N only while the two differ by less than about half a period over the
        cut, |N' - N| s_j < pi, which the grid's steps exceed towards its short-wavelength
        end: there a finer scan around the best variant has to follow.

        Left out: joints that do not turn, or span too little for ``min_periods`` before
        ``min_wavelength_mm`` is reached (they go back and forth), and joints whose error
        hardly moves the cutter, under ``min_lever_mm`` per rad at its tip and at the top
        of its flutes (joint 6 when the tool lies on its axis: it only spins the cutter):
        at the parameters' bound, 0.002 rad, they would move it by less than 0.02 mm.
        Beyond ``max_settings`` in all, every joint's grid is thinned alike (two orders
        each at least), then the joints of the smallest lever are dropped.
        """
        path, span, turned, step = _travel(ctx)
        levers = _levers(ctx)
        bands = {}  # joint (1-based) -> (lowest, highest order)
        for j in range(ctx.cell.robot.nq):
            if span[j] <= 0 or turned[j] <= 0 or levers[j] < min_lever_mm:
                continue
            lo = max(1, round(min_periods * 2 * np.pi / span[j]))
            hi = math.floor(2 * np.pi * path / (turned[j] * min_wavelength_mm))
            hi = min(hi, math.floor(2 * np.pi / (_SAMPLES_PER_PERIOD * step[j])))
            if hi >= lo:
                bands[j + 1] = (lo, hi)
        if len(bands) * 2 > max_settings:  # even two orders each are too many
            keep = sorted(bands, key=lambda j: -levers[j - 1])[: max(1, max_settings // 2)]
            bands = {j: bands[j] for j in sorted(keep)}
        per = max_orders
        if bands and len(bands) * per > max_settings:
            per = max(2, max_settings // len(bands))
        out = []
        for j, (lo, hi) in bands.items():
            orders = np.unique(np.round(np.geomspace(lo, hi, min(per, hi - lo + 1))))
            out += [{"joint": j, "order": int(n)} for n in orders]
        return out

    @classmethod
    def variants_near(
        cls, ctx: ExecutionContext, ranked: list[dict], joints: int = 3, most: int = 24
    ) -> list[dict]:
        """For the best order of each of the ``joints`` best joints in ``ranked`` (every
        setting tried, best fit first), the orders of that joint between its nearest tried
        neighbours not tried yet: every whole order when there are at most ``most``, else
        ``most`` on a geometric grid. A grid variant captures a true order N only within
        about half a period over the cut (:meth:`variants`), and two joints that turn
        together alias one another on the grid (joint 1 at order 450 on the blade looked
        like joint 4 at 108): so the scan narrows about each joint's best, a round at a
        time, until whole orders are reached."""
        out, seen_joints = [], []
        tried = {(t["joint"], t["order"]) for t in ranked}
        for best in ranked:
            j = best["joint"]
            if j in seen_joints:
                continue
            seen_joints.append(j)
            if len(seen_joints) > joints:
                break
            n = best["order"]
            grid = sorted(o for jj, o in tried if jj == j)
            k = grid.index(n)
            lo = grid[k - 1] if k > 0 else max(0, 2 * n - grid[k + 1]) if len(grid) > 1 else 0
            hi = grid[k + 1] if k + 1 < len(grid) else 2 * n - lo
            orders = np.arange(max(lo, 0) + 1, hi)
            if orders.size > most:
                orders = np.unique(np.round(np.geomspace(orders[0], orders[-1], most)))
            out += [{"joint": j, "order": int(o)} for o in orders if (j, int(o)) not in tried]
        return out

    def __repr__(self) -> str:
        vals = "".join(f", {k}={v:g}" for k, v in self.values.items())
        return f"{type(self).__name__}(joint={self.joint}, order={self.order}{vals})"
