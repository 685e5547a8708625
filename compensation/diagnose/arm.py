"""Tracker measurements of the arm (a reflector at N poses, ``poses.csv``) as runs of the
diagnosis: registered into the cell, observed as the 3 N - 9 rows of its coordinates that
no placement of tracker and reflector explains, with a noise of their own, predicted and
linearised like a cut (:class:`ArmMap` beside
:class:`~compensation.diagnose.contact.ContactMap`).

What the arm's measurement sees: only the effects that move the tool of the still arm, the
spindle off (:attr:`Effect.moves_still_arm`; the simulated tracker measurement applies the
same set): kinematic errors, a thermal drift, gravity, backlash. Cutting forces, a worn or
running-out cutter and the tool's bending give nothing there, which is what separates them
from the arm's own errors; a tilted spindle or a tool-frame error moves the reflector on
the spindle by a constant, which its unknown offset takes up. Units mm, s, rad; world
frame of the cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cam import se3
from cam.stats import CHI3_95
from compensation.diagnose.noise import NoiseModel, chi2_z
from compensation.diagnose.runs import Observation
from metrology.align.coarse import rigid_fit
from robotprog.execution import compose_poses, still_context

__all__ = [
    "ArmMap",
    "ArmMeasurement",
    "ArmNoise",
    "ArmPrediction",
    "arm_map",
    "arm_noise",
    "arm_observation",
    "arm_predict",
    "arm_sigma",
    "register_arm",
]

# A pose whose registered point lies this many times the median distance off its nominal
# position is a gross outlier (a broken beam, a knocked nest: 0.5 to 5 mm, against the
# effects' tenths smoothly over the poses), and at least OUTLIER_MIN mm off (ten times a
# tracker's noise: so that near-perfect data keep their poses); at most OUTLIER_SHARE of the
# poses is rejected. Free choices.
OUTLIER_FACTOR, OUTLIER_MIN, OUTLIER_SHARE = 5.0, 0.1, 0.2


@dataclass(frozen=True, eq=False)
class ArmMeasurement:
    """A poses file registered into the cell: ``points`` the :class:`PoseSet`, ``keep``
    (n,) the poses kept, ``T_world_tracker`` (4, 4) the registration, ``xyz`` (k, 3) the
    kept points and ``nominal`` (k, 3) their nominal positions (world, mm), ``ctx`` the
    still arm's execution context at the kept poses (times in the run's own time),
    ``basis`` (3 k, 3 k - 9) the run's rows (:meth:`rows`), ``reflector`` (3,) mm the
    reflector's offset as registered, ``rejected`` the gross outliers ({"label",
    "error_mm"}) and ``converged`` whether the registration's Gauss-Newton converged."""

    points: object
    keep: np.ndarray
    T_world_tracker: np.ndarray
    xyz: np.ndarray
    nominal: np.ndarray
    ctx: object
    basis: np.ndarray
    reflector: np.ndarray
    rejected: tuple[dict, ...] = ()
    converged: bool = True
    arm = True  # what tells a run's measurement from a cut's

    def stated_sigma(self) -> float | None:
        """The tracker's per-axis noise (mm) its poses file states (``u95``, a 95 % bound
        of the 3-D error: RMS over the kept poses over sqrt(chi2_3(0.95))), or None."""
        u = self.points.u95
        if u is None:
            return None
        s = float(np.sqrt(np.mean(np.asarray(u, float)[self.keep] ** 2))) / CHI3_95
        return s if s > 0 else None

    def rows(self, v: np.ndarray) -> np.ndarray:
        """(3 k - 9, ...) the run's rows of coordinates v (3 k, ...) (pose-major x y z):
        their part that no placement of the tracker and the reflector explains."""
        return self.basis.T @ v


def register_arm(cell, tool, poses, history=None, t0: float = 0.0) -> ArmMeasurement:
    """Register the tracker's points of ``poses`` (a :class:`metrology.poses.PoseSet`) to
    the reflector's nominal positions in ``cell``: the tracker's placement and the
    reflector's offset on the moving body (from the file's) fitted together, gross
    outliers rejected (:data:`OUTLIER_FACTOR`); ``history`` what the cell did before the
    run, ``t0`` the run's start on the poses' clock (their time stamps less t0 are the
    run's own time; missing stamps count as 0). ``tool``: the part file's cutter.
    ValueError with fewer than 4 poses or poses whose points lie on a line."""
    q = np.asarray(poses.q, float)
    if len(q) < 4:
        raise ValueError(f"an arm measurement needs at least 4 poses, got {len(q)}")
    T_nom = cell.tool_in_part(cell.robot.fk_many(q))
    # The position is affine in the reflector's offset: p = A r + b, per pose.
    b0 = cell.reflector_in_world(T_nom, np.zeros(3))
    A = np.stack([cell.reflector_in_world(T_nom, e) - b0 for e in np.eye(3)], axis=2)
    xyz = np.asarray(poses.xyz, float)
    keep = np.ones(len(q), bool)
    most = int(OUTLIER_SHARE * len(q))
    r = np.asarray(poses.reflector, float)
    for _ in range(10):
        T, r = _placements(xyz[keep], A[keep], b0[keep], r)
        p_nom = np.einsum("kij,j->ki", A, r) + b0
        dist = np.linalg.norm(se3.apply(T, xyz) - p_nom, axis=1)
        limit = max(OUTLIER_FACTOR * float(np.median(dist[keep])), OUTLIER_MIN)
        new = dist <= limit
        if (~new).sum() > most:  # not gross outliers but a misfit: keep the nearest
            new = dist <= np.sort(dist)[len(q) - most - 1]
        if np.array_equal(new, keep):
            break
        keep = new
    T, r, converged = _placements(xyz[keep], A[keep], b0[keep], r, report=True)
    p_nom = np.einsum("kij,j->ki", A, r) + b0
    dist = np.linalg.norm(se3.apply(T, xyz) - p_nom, axis=1)
    t = np.nan_to_num(np.asarray(poses.t, float) - t0, nan=0.0)
    ctx = still_context(cell, tool, q[keep], t[keep], history)
    rejected = tuple(
        {"label": poses.labels[i], "error_mm": float(dist[i])} for i in np.flatnonzero(~keep)
    )
    basis = _nuisance_basis(p_nom[keep], A[keep])
    return ArmMeasurement(
        poses, keep, T, se3.apply(T, xyz[keep]), p_nom[keep], ctx, basis, r, rejected, converged
    )


def _placements(xyz, A, b, r, iterations: int = 20, report: bool = False):
    """(T_world_tracker (4, 4), reflector r (3,) mm[, converged]): the tracker's placement
    and the reflector's offset that best map the points xyz (k, 3) onto their positions
    A r + b (A (k, 3, 3), b (k, 3)): a rigid fit from ``r``, then Gauss-Newton on all nine
    (a left twist of the placement and r) until a step is below 1e-7 mm and 1e-10 rad."""
    converged = False
    T = rigid_fit(xyz, np.einsum("kij,j->ki", A, r) + b)
    for _ in range(iterations):
        p = se3.apply(T, xyz)
        f = (p - np.einsum("kij,j->ki", A, r) - b).reshape(-1)
        skew = np.zeros((len(p), 3, 3))  # d(w x p)/dw = -[p]x
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = p[:, 2], -p[:, 1], p[:, 0]
        skew -= skew.transpose(0, 2, 1)
        J = np.concatenate([np.tile(np.eye(3), (len(p), 1, 1)), skew, -A], axis=2)
        step = np.linalg.lstsq(J.reshape(-1, 9), -f, rcond=None)[0]
        T = se3.exp_se3_many(step[None, :6])[0] @ T
        r = r + step[6:]
        if np.abs(step[[0, 1, 2, 6, 7, 8]]).max() < 1e-7 and np.abs(step[3:6]).max() < 1e-10:
            converged = True
            break
    return (T, r, converged) if report else (T, r)


def _nuisance_basis(p_nom: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(3 k, 3 k - 9) orthonormal: the coordinates' directions that neither the tracker's
    placement (a rigid motion of the world, 6) nor the reflector's offset on the moving
    body (3: A (k, 3, 3) the positions' derivative by it, exact) can take up; p_nom (k, 3)."""
    k = len(p_nom)
    x_s = np.repeat(p_nom, 3, axis=0)
    n_s = np.tile(np.eye(3), (k, 1))
    scale = max(float(np.abs(x_s).max()), 1.0)  # the rotations' columns in metres
    N = np.hstack([n_s, np.cross(x_s, n_s) / scale, A.reshape(3 * k, 3)])
    U = np.linalg.svd(N, full_matrices=True)[0]
    return np.ascontiguousarray(U[:, N.shape[1] :])


def _twist_rows(cell, T: np.ndarray, r) -> np.ndarray:
    """(3 k, 6): the reflector's world position (pose-major, x y z) by a left twist (v mm,
    w rad; part frame) of the tool poses T (k, 4, 4); central differences, exact for the
    first order the map is."""
    k, h = len(T), 1e-6
    out = np.empty((k, 3, 6))
    for j in range(6):
        xi = np.zeros((k, 6))
        xi[:, j] = h
        plus = cell.reflector_in_world(se3.exp_se3_many(xi) @ T, r)
        minus = cell.reflector_in_world(se3.exp_se3_many(-xi) @ T, r)
        out[:, :, j] = (plus - minus) / (2 * h)
    return out.reshape(3 * k, 6)


def arm_observation(am: ArmMeasurement) -> Observation:
    """The :class:`Observation` of an arm run: its 3 k - 9 rows (:meth:`ArmMeasurement.rows`)
    of the registered points less their nominal positions (mm); the tracker's and the
    reflector's placement, unknown, are projected out (exactly a flat prior on them), so
    the run has no datum frame; uv, xyz, x_s, n_s zero (its rows are no surface points)."""
    y = am.rows((am.xyz - am.nominal).reshape(-1))
    m = y.size
    zero = np.zeros((m, 3))
    return Observation(
        am, np.zeros((m, 2)), zero, y, zero, zero, np.zeros((m, 0)), np.zeros((0, 0)), m
    )


@dataclass(frozen=True, eq=False)
class ArmNoise(NoiseModel):
    """The noise of an arm run's rows: white, ``sigma`` the tracker's per-axis noise and
    the path repeatability in quadrature (:func:`arm_sigma`), no datum frame.
    :meth:`misfit_z` is the run's own lack-of-fit test."""

    def misfit_z(self, r: np.ndarray) -> float:
        """The whitened residual's chi-square (one dof a row) as a one-sided normal z."""
        w = self.whiten(r)
        return chi2_z(float(w @ w), max(self.n, 1))


def arm_noise(obs: Observation, sigma: float) -> ArmNoise:
    """The :class:`ArmNoise` of an arm run's observation with white noise ``sigma`` mm."""
    e, z = np.zeros((obs.y.size, 0)), np.zeros(0)
    return ArmNoise(float(sigma), e, z, np.zeros((0, 0)), np.zeros((0, 0)), e, e, z, e, z)


def arm_sigma(tracker: float, path_noise) -> float:
    """The white noise (mm) of an arm run's coordinates: the tracker's (as its poses file
    states it, else as the cuts' datum faces say it) and the model's stated path
    repeatability in quadrature (its wander's
    correlation time is far below the seconds between poses)."""
    path = 0.0 if path_noise is None else float(path_noise[0])
    return math.hypot(tracker, path)


@dataclass(frozen=True, eq=False)
class ArmPrediction:
    """The model's prediction of an arm run: its rows (3 k - 9,) of the reflector's motion
    off its nominal positions, mm, and the tool poses T (k, 4, 4) the model's effects give."""

    values: np.ndarray
    T_part_tool: np.ndarray

    def error_at(self, uv: np.ndarray) -> np.ndarray:
        """The run's predicted rows (``uv`` is not used: an arm run's rows are its poses)."""
        return self.values


def arm_predict(cell, am: ArmMeasurement, effects) -> ArmPrediction:
    """The model (its ``effects``) at the arm run's poses, exact through the poses."""
    ctx = am.ctx
    twists = [e.apply(ctx) for e in effects if e.moves_still_arm]
    T = compose_poses(ctx.T_part_tool, twists)
    p = cell.reflector_in_world(T, am.reflector)
    return ArmPrediction(am.rows((p - am.nominal).reshape(-1)), T)


@dataclass(frozen=True, eq=False)
class ArmMap:
    """The linear map from tool-pose deviations at the arm run's poses to its rows:
    ``rows`` (3 k, 6) d position / d twist at the model's poses, ``index`` (3 k,) the pose
    of each coordinate, ``ctx`` the still arm's context, ``basis`` the run's rows
    (:meth:`ArmMeasurement.rows`); the interface of
    :class:`~compensation.diagnose.contact.ContactMap` (``columns``, ``signature``)."""

    rows: np.ndarray
    index: np.ndarray
    ctx: object
    basis: np.ndarray

    @property
    def size(self) -> int:
        """The run's rows."""
        return self.basis.shape[1]

    def _map(self, d: np.ndarray) -> np.ndarray:
        d = d.reshape(self.ctx.n, 6, -1)
        return self.basis.T @ np.einsum("ri,ric->rc", self.rows, d[self.index])

    def columns(self, effect, theta: np.ndarray) -> np.ndarray:
        """(3 k, p) derivative of the rows by the effect's parameters (zero for an effect
        the still arm does not see)."""
        if not effect.moves_still_arm:
            return np.zeros((self.size, len(effect.params)))
        D = np.asarray(effect.design_matrix(self.ctx, np.asarray(theta, float)), float)
        return self._map(D)

    def signature(self, effect, theta: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """(3 k,) change of the rows from parameters ``ref`` to ``theta``."""
        if not effect.moves_still_arm:
            return np.zeros(self.size)
        d = effect.deviation(self.ctx, np.asarray(theta, float)) - effect.deviation(
            self.ctx, np.asarray(ref, float)
        )
        return self._map(np.asarray(d, float).reshape(-1, 1))[:, 0]


def arm_map(cell, am: ArmMeasurement, pred: ArmPrediction) -> ArmMap:
    """The :class:`ArmMap` of an arm run about the model's prediction ``pred``."""
    k = am.ctx.n
    rows = _twist_rows(cell, pred.T_part_tool, am.reflector)
    return ArmMap(rows, np.repeat(np.arange(k), 3), am.ctx, am.basis)
