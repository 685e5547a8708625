"""Fine alignment: ball centres to the design surface by least squares over SE(3).

Frames and units. Measured points are ball centres in the tracker frame, mm; the result's
``T_part_tracker`` (4, 4) maps tracker coordinates to part (design) coordinates,
``y = R x + t``. The residual of a centre c is d(T c, S) - r (r the probe radius, see
:mod:`metrology.align.probe`).

Twist coordinates. A pose near the estimate T is written exp(xi) @ T with
xi = (v, w) = (tx, ty, tz, rx, ry, rz) in mm and rad: a left perturbation in the part
frame that moves a part-frame point y to about y + v + w x y (rotation about the part
frame's origin). Locked degrees of freedom, the Jacobian and the 6x6 covariance all refer
to these coordinates: the true pose is exp(xi) @ T_part_tracker with xi ~ N(0, covariance).

How well a point set fixes the pose. For a twist xi, the points' displacements are
G_i xi = v + w x q_i and the distances change by n_i . G_i xi, so the ratio
lambda = sum (n_i . G_i xi)^2 / sum |G_i xi|^2 (in [0, 1]) is the fraction of a motion that
the measurement sees. Its smallest value over the free twists (a generalised eigenvalue
problem) measures the weakest direction without mixing mm and rad: 0 for a surface that
slides onto itself (a cylinder turning about or moving along its axis).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from cam import se3
from cam.arrays import readonly
from cam.distance import FootPoints, rigid_motion_jacobian, signed_distance
from cam.surface import Surface
from metrology.align.coarse import CoarseAlignment
from metrology.align.status import Status

__all__ = [
    "DOF_NAMES",
    "SUBSET_POINTS",
    "AlignmentResult",
    "fine_align",
    "free_dofs",
    "robust_sigma",
    "spread_subset",
]

DOF_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
# Above this many points the solve iterates on a spread subset of this size first and
# finishes on all points (docs/methods/alignment.md, "Large point sets").
SUBSET_POINTS = 50_000
FINISH_XTOL = 1e-4  # mm: the finish on all points stops at steps below 0.1 um
# The finish starts at a converged subset fit, where Gauss-Newton's step is sound: with the
# usual starting damping the weakly seen direction (the surface sliding along itself, its
# curvature a small part of diag(J^T W J)) came in over 4 evaluations of a million points.
FINISH_DAMPING = 1e-10
_FTOL = 1e-10  # relative cost decrease below which a solve has converged
_MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4): MAD of a normal distribution -> sigma


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """Fine alignment of ball centres to a surface.

    T_part_tracker : (4, 4) the estimate; T_initial : (4, 4) the start; labels : (n,) the
    surface points; residuals : (n,) d(c, S) - r at the estimate, mm, NaN where excluded
    (foot point on the surface boundary or not converged); used : (n,) the points in the
    final fit; rejected : labels rejected as outliers; excluded : labels of the other
    points left out: without a signed distance at the estimate (foot point held by the
    surface's edge, or not converged) or going on and off an edge during the solve;
    n_excluded : their number; rms, max_abs : of the used residuals, mm;
    sigma : estimated standard deviation of one residual, mm; covariance : (6, 6) of the
    twist xi = (tx, ty, tz, rx, ry, rz) (mm, rad; see the module docstring), zero for
    locked degrees of freedom, inf on the diagonal (NaN beside it) for unconstrained
    ones; free : names of the free degrees of freedom; weakest : (6,) the least
    constrained free twist, scaled to move the points by 1 mm RMS; weakest_fraction : the
    fraction of that motion the distances see (in [0, 1]); weakest_std : 1-sigma RMS
    displacement along it, mm; iterations : Levenberg-Marquardt iterations (all rounds);
    rounds : solves (outlier rejection / Huber scale updates); history : (iterations + 1,)
    RMS of the used residuals after each accepted step, mm; status, message; coarse : the
    coarse alignment it started from, if any.
    """

    T_part_tracker: np.ndarray
    T_initial: np.ndarray
    labels: tuple[str, ...]
    residuals: np.ndarray
    used: np.ndarray
    rejected: tuple[str, ...]
    excluded: tuple[str, ...]
    n_excluded: int
    rms: float
    max_abs: float
    sigma: float
    covariance: np.ndarray
    free: tuple[str, ...]
    weakest: np.ndarray
    weakest_fraction: float
    weakest_std: float
    iterations: int
    rounds: int
    history: np.ndarray
    status: Status
    message: str
    coarse: CoarseAlignment | None = None


def free_dofs(lock: Sequence[str | int] = ()) -> np.ndarray:
    """(k,) indices of the free twist coordinates when the names (``tx`` ... ``rz``) or
    indices (0-5) in ``lock`` are held."""
    held = set()
    for item in lock:
        if isinstance(item, str) and item in DOF_NAMES:
            held.add(DOF_NAMES.index(item))
        elif isinstance(item, (int, np.integer)) and not isinstance(item, bool) and 0 <= item < 6:
            held.add(int(item))
        else:
            raise ValueError(f"cannot lock {item!r}: use {', '.join(DOF_NAMES)} or 0-5")
    return np.array([i for i in range(6) if i not in held], dtype=int)


def robust_sigma(residuals: np.ndarray) -> float:
    """1.4826 x the median absolute deviation from the median: the standard deviation of
    normal data, unmoved by up to half the values being outliers; NaNs ignored."""
    r = np.asarray(residuals, float)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return float("nan")
    return float(_MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


def spread_subset(X: np.ndarray, size: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of ``size`` of the points X (n, 3), spread evenly over them: the
    points are binned on a grid of about size / 4 cells over their two principal axes
    (a scanned surface is a sheet), ordered cell by cell in a seeded random order within
    each cell, and every (n / size)-th is taken, so each cell gives its share. All of them
    (``arange(n)``) when n <= size."""
    n = len(X)
    if n <= size:
        return np.arange(n)
    Y = X - X.mean(axis=0)
    _, _, Vt = np.linalg.svd(Y[:: max(1, n // 100_000)], full_matrices=False)
    A = Y @ Vt[:2].T  # (n, 2) coordinates in the sheet's plane
    g = int(np.ceil(np.sqrt(size / 4)))
    lo, span = A.min(axis=0), np.maximum(np.ptp(A, axis=0), 1e-300)
    cell = np.minimum((g * (A - lo) / span).astype(np.int64), g - 1)
    rng = np.random.default_rng(seed)
    key = (cell[:, 0] * g + cell[:, 1]) + rng.random(n)
    order = np.argsort(key, kind="stable")
    picks = (rng.random() + np.arange(size)) * (n / size)
    return np.sort(order[np.minimum(picks.astype(np.int64), n - 1)])


def _evaluate(surface, X, T, radius, near=None) -> tuple[FootPoints, np.ndarray]:
    """Foot points of the centres X (n, 3, tracker) mapped by T, and d - r (NaN invalid).
    ``near`` (T0, fp0): the foot points at a transform T0 close by; where T moves no point
    by more than 0.1 mm from it, Newton starts from them (the sampled starts took a third
    of a 1e5-point alignment)."""
    P = se3.apply(T, X)
    start = None
    if near is not None and np.abs(P - se3.apply(near[0], X)).max() < 0.1:
        start = (near[1].u, near[1].v)
    fp = signed_distance(surface, P, start=start)
    return fp, np.where(fp.valid, fp.signed - radius, np.nan)


def _rho(r: np.ndarray, delta: float | None) -> float:
    """Sum of the loss: r^2 / 2, or Huber's (quadratic inside delta, linear outside)."""
    if delta is None:
        return float(0.5 * r @ r)
    a = np.abs(r)
    return float(np.sum(np.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))))


def _weights(r: np.ndarray, delta: float | None) -> np.ndarray:
    """IRLS weights psi(r) / r: 1, or min(1, delta / |r|) for Huber."""
    if delta is None:
        return np.ones_like(r)
    return np.minimum(1.0, delta / np.maximum(np.abs(r), 1e-300))


@dataclass(frozen=True, eq=False)
class _Solve:
    T: np.ndarray
    fp: FootPoints
    res: np.ndarray
    iterations: int
    converged: bool
    last_step: float
    history: list[float]
    failure: str
    left: bool = False  # points of the set lost their signed distance on the last step


def _side_jacobian(fp: FootPoints) -> np.ndarray:
    """(n, 6) d side_distance / d twist: the rigid-motion rows [n, q x n] where a signed
    distance is defined, and [u, p x u] (u the unit vector from the foot point to the
    point, signed by the side) where an edge holds the foot point: there the distance is
    the Euclidean distance to the edge point, which to first order moves with u."""
    J = rigid_motion_jacobian(fp)
    held = ~fp.valid
    if held.any():
        d = fp.points[held] - fp.foot[held]
        dist = np.linalg.norm(d, axis=1)
        side = np.where(np.einsum("ij,ij->i", d, fp.normal[held]) < 0, -1.0, 1.0)
        u = np.where(
            (dist > 1e-12)[:, None],
            side[:, None] * d / np.maximum(dist, 1e-300)[:, None],
            fp.normal[held],
        )
        J[held] = np.hstack([u, np.cross(fp.points[held], u)])
    return J


def _lm(surface, X, T, radius, E, use, delta, max_iter, xtol, start=None, lam=1e-4) -> _Solve:
    """Levenberg-Marquardt on the free twist coordinates E (6, k) from T over the fixed
    set of points ``use`` (n,); ``start``: (fp, res) already evaluated at T; ``lam``: the
    starting damping. Stops when a step moves no point by ``xtol`` mm, lowers the cost by
    less than a fraction 1e-10 of it, or leaves a point of the set without a signed
    distance (``left``).

    The cost is sum rho(side_distance - r) over the set: the signed distance where one is
    defined, and for a point that a step pushes off the surface's edge its distance to
    the edge (:attr:`FootPoints.side_distance`, continuous), so no step can lower the cost
    by losing points, and the set does not change during a solve (which would make the
    steps cycle). A step is taken when it does not raise the cost. The damping is
    Marquardt's diag(J^T W J) plus 1e-6 of the displacement metric's diagonal (directions
    the points cannot see stay damped).
    """
    fp, res = _evaluate(surface, X, T, radius) if start is None else start
    it, step_size, history = 0, np.inf, []
    k = E.shape[1]
    if use.sum() < max(k, 1):
        return _Solve(T, fp, res, it, False, step_size, [np.nan], "too few valid points")
    r = fp.side_distance[use] - radius
    while True:
        history.append(float(np.sqrt(np.mean(r**2))))
        if it >= max_iter:
            return _Solve(T, fp, res, it, False, step_size, history, "")
        J = _side_jacobian(fp)[use] @ E  # (m, k)
        w = _weights(r, delta)
        Jw = J * w[:, None]
        H, g = Jw.T @ J, Jw.T @ r
        Y = fp.points[use]
        D = np.diag(H) + 1e-6 * np.diag(E.T @ _displacement_metric(Y) @ E)
        old = _rho(r, delta)
        while True:
            try:
                dz = -np.linalg.solve(H + lam * np.diag(D), g)
            except np.linalg.LinAlgError:
                dz = np.full(k, np.nan)
            if not np.isfinite(dz).all():
                return _Solve(T, fp, res, it, False, step_size, history, "singular step")
            xi = E @ dz
            step_size = float(np.linalg.norm(xi[:3] + np.cross(xi[3:], Y), axis=1).max())
            if step_size < xtol:
                return _Solve(T, fp, res, it, True, step_size, history, "")
            T_new = se3.exp_se3(xi) @ T
            fp_new, res_new = _evaluate(surface, X, T_new, radius, near=(T, fp))
            r_new = fp_new.side_distance[use] - radius
            new = _rho(r_new, delta)
            if new <= old * (1 + 1e-12):
                T, fp, res, r = T_new, fp_new, res_new, r_new
                lam = max(lam / 5, 1e-12)
                it += 1
                if not fp.valid[use].all():  # the set changes: the caller decides
                    history.append(float(np.sqrt(np.mean(r**2))))
                    return _Solve(T, fp, res, it, False, step_size, history, "", left=True)
                if old - new <= _FTOL * old:  # the cost is stationary
                    history.append(float(np.sqrt(np.mean(r**2))))
                    return _Solve(T, fp, res, it, True, step_size, history, "")
                break
            lam *= 10
            if lam > 1e12:  # no step lowers the cost: a minimum to rounding
                return _Solve(T, fp, res, it, True, step_size, history, "")


def _displacement_metric(Q: np.ndarray) -> np.ndarray:
    """(6, 6) M = sum_i G_i^T G_i, G_i = [I, -hat(q_i)]: sum of squared displacements of
    the points Q (m, 3) under a twist xi is xi^T M xi."""
    m = len(Q)
    s = Q.sum(axis=0)
    M = np.zeros((6, 6))
    M[:3, :3] = m * np.eye(3)
    M[:3, 3:] = -se3.hat(s)
    M[3:, :3] = se3.hat(s)
    M[3:, 3:] = np.sum(Q * Q) * np.eye(3) - Q.T @ Q
    return M


def _describe(xi: np.ndarray, centroid: np.ndarray, rms_radius: float) -> str:
    """Words for a twist: a translation, or a rotation/screw about an axis."""
    v, w = xi[:3], xi[3:]
    v_c = v + np.cross(w, centroid)  # velocity at the centroid
    turn = np.linalg.norm(w) * rms_radius / max(np.linalg.norm(v_c), 1e-300)
    u = v_c / max(np.linalg.norm(v_c), 1e-300)
    shift = f"translation along ({u[0]:.3f}, {u[1]:.3f}, {u[2]:.3f})"
    if turn < 0.1:
        return shift
    a = w / np.linalg.norm(w)
    p = np.cross(w, v) / (w @ w)  # the screw axis' point nearest the origin
    axis = (
        f"rotation about the axis through ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm along "
        f"({a[0]:.3f}, {a[1]:.3f}, {a[2]:.3f})"
    )
    return f"mostly a {shift}, as a {axis}" if turn < 0.5 else axis


def _result(head, T, res, used, rejected, status, message, **extra) -> AlignmentResult:
    """An AlignmentResult at the pose T (4, 4) with residuals res (n,) mm over the points
    ``used`` (n,) bool, the outliers ``rejected`` (n,) bool; ``head`` : (labels, T_initial,
    free indices); ``extra`` : the fields that differ from an unsolved result's."""
    labels, T0, free = head
    r = res[used]
    base = dict(
        T_part_tracker=readonly(T),
        T_initial=readonly(T0),
        labels=labels,
        residuals=readonly(res),
        used=readonly(used, bool),
        rejected=tuple(lab for lab, x in zip(labels, rejected, strict=True) if x),
        excluded=tuple(lab for lab, x in zip(labels, ~used & ~rejected, strict=True) if x),
        n_excluded=int((~used & ~rejected).sum()),
        rms=float(np.sqrt(np.mean(r**2))) if r.size else float("nan"),
        max_abs=float(np.abs(r).max()) if r.size else float("nan"),
        sigma=float("nan"),
        covariance=readonly(np.full((6, 6), np.nan)),
        free=tuple(DOF_NAMES[i] for i in free),
        weakest=readonly(np.full(6, np.nan)),
        weakest_fraction=float("nan"),
        weakest_std=float("nan"),
        iterations=0,
        rounds=0,
        history=readonly([]),
        status=status,
        message=message,
    )
    base.update(extra)
    return AlignmentResult(**base)


def _checked_inputs(
    centres, T_part_tracker, labels, loss
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """(X (n, 3), T0 (4, 4), labels (n,)) from fine_align's arguments; ValueError for a
    wrong shape, loss or number of labels."""
    X = np.asarray(centres, dtype=float)
    T0 = np.asarray(T_part_tracker, dtype=float)
    n = len(X)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"centres must be an (n, 3) array, got shape {X.shape}")
    if T0.shape != (4, 4):
        raise ValueError(f"T_part_tracker must be (4, 4), got {T0.shape}")
    if loss not in ("l2", "huber"):
        raise ValueError(f"loss must be 'l2' or 'huber', got {loss!r}")
    labels = tuple(labels) if labels is not None else tuple(f"S{i + 1:03d}" for i in range(n))
    if len(labels) != n:
        raise ValueError(f"{len(labels)} labels for {n} points")
    return X, T0, labels


@dataclass(frozen=True, eq=False)
class _Rounds:
    """The solves of fine_align until the point set settled: the last solve and its pose
    T, foot points fp and residuals res (n,); used, rejected : (n,) bool; settled; delta :
    the Huber threshold of the last solve (None for l2); iterations, rounds, history."""

    solve: _Solve
    T: np.ndarray
    fp: FootPoints
    res: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    settled: bool
    delta: float | None
    iterations: int
    rounds: int
    history: list[float]


def _outliers(res: np.ndarray, reject: float | None) -> np.ndarray:
    """(n,) bool: residuals (n,) mm more than ``reject`` robust sigmas from their median."""
    if reject is None:
        return np.zeros(res.size, bool)
    s = max(robust_sigma(res), 1e-6)
    return np.isfinite(res) & (np.abs(res - np.nanmedian(res)) > reject * s)


def _solve_rounds(surface, X, T0, start, radius, E, opts, screened=False, lam=1e-4) -> _Rounds:
    """Solve, then update the point set (foot points that reached or left an edge,
    outliers) and the Huber scale, until they settle. Points that make the set cycle (on
    and off an edge) are left out for good. ``start`` : (fp, res) at T0; ``opts`` : loss,
    huber_delta, huber_k, reject, max_iter, max_rounds, xtol of fine_align; ``screened``:
    the first solve leaves out the outliers at T0 already (T0 a converged fit's pose)."""
    loss, huber_delta, huber_k, reject, max_iter, max_rounds, xtol = opts
    fp, res = start
    n = len(X)
    T, rejected, banned = T0, np.zeros(n, bool), np.zeros(n, bool)
    if screened:
        rejected = _outliers(res, reject)
    use = np.isfinite(res) & ~rejected
    iterations, history, rounds, settled, delta = 0, [], 0, False, huber_delta
    seen: set[bytes] = set()
    solve = None
    while rounds < max_rounds:
        rounds += 1
        if loss == "huber" and huber_delta is None:
            delta = huber_k * max(robust_sigma(res[use]), 1e-9)
        solve = _lm(surface, X, T, radius, E, use, delta, max_iter, xtol, (fp, res), lam)
        T, fp, res = solve.T, solve.fp, solve.res
        iterations += solve.iterations
        history += solve.history if not history else solve.history[1:]
        if solve.failure:
            break
        valid = np.isfinite(res)
        if reject is not None:
            rejected = _outliers(res, reject)
        new_use = valid & ~rejected & ~banned
        seen.add(use.tobytes())
        if not np.array_equal(new_use, use) and new_use.tobytes() in seen:
            banned |= new_use ^ use
            new_use &= ~banned
        settled = bool(np.array_equal(new_use, use)) and not solve.left
        if loss == "huber" and huber_delta is None:
            new_delta = huber_k * max(robust_sigma(res[new_use]), 1e-9)
            settled = settled and abs(new_delta - delta) <= 0.05 * delta
        use = new_use
        if settled:
            break
    used = use if settled else np.isfinite(res) & ~rejected & ~banned
    return _Rounds(solve, T, fp, res, used, rejected, settled, delta, iterations, rounds, history)


def _subset_rounds(surface, X, T0, radius, E, opts, size, need) -> _Rounds | None:
    """The solves of fine_align on ``spread_subset(X, size)`` from T0, or None when they
    fail (too few points with a distance, a singular step): then all points go from T0."""
    sub = spread_subset(X, size)
    fp, res = _evaluate(surface, X[sub], T0, radius)
    if np.isfinite(res).sum() < need:
        return None
    fit = _solve_rounds(surface, X[sub], T0, (fp, res), radius, E, opts)
    return None if fit.solve.failure or fit.used.sum() < need else fit


@dataclass(frozen=True, eq=False)
class _Uncertainty:
    """Covariance and weakest direction of a fine alignment (see AlignmentResult): c, the
    variance factor of one residual, mm^2; covariance (6, 6); lam (k,) the seen fractions
    of the free directions, ascending; weakest (6,); weakest_std, mm; words : the weakest
    direction described."""

    c: float
    covariance: np.ndarray
    lam: np.ndarray
    weakest: np.ndarray
    weakest_std: float
    words: str


def _uncertainty(fit: _Rounds, E: np.ndarray, free: np.ndarray, loss: str) -> _Uncertainty:
    """Covariance and the weakest direction, over the used points at the estimate."""
    used, delta = fit.used, fit.delta
    m, k = int(used.sum()), E.shape[1]
    J = rigid_motion_jacobian(fit.fp)[used] @ E
    r = fit.res[used]
    if loss == "huber":
        psi = np.clip(r, -delta, delta)
        c = (psi @ psi / (m - k)) / max(np.mean(np.abs(r) <= delta), 1e-12) ** 2
    else:
        c = r @ r / (m - k)
    Q = fit.fp.foot[used]
    Mf = E.T @ _displacement_metric(Q) @ E
    lam, Z = scipy.linalg.eigh(J.T @ J, Mf)  # Z^T Mf Z = I, Z^T H Z = diag(lam)
    lam = np.clip(lam, 0.0, None)
    null = lam <= 1e-12
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, lam))
    cov_f = c * (Z * inv) @ Z.T
    if null.any():
        touched = (np.abs(Z[:, null]) > 1e-6 * np.abs(Z).max()).any(axis=1)
        cov_f[touched, :] = np.nan
        cov_f[:, touched] = np.nan
        cov_f[touched, touched] = np.inf
    cov = np.zeros((6, 6))
    cov[np.ix_(free, free)] = cov_f
    weakest = E @ Z[:, 0] * np.sqrt(m)  # RMS displacement of 1 mm
    weakest_std = float(np.sqrt(c / (lam[0] * m))) if lam[0] > 0 else float("inf")
    centroid = Q.mean(axis=0)
    rms_radius = float(np.sqrt(np.mean(np.sum((Q - centroid) ** 2, axis=1))))
    words = _describe(weakest, centroid, rms_radius)
    return _Uncertainty(c, cov, lam, weakest, weakest_std, words)


def _message(fit: _Rounds, unc: _Uncertainty, limits: tuple) -> tuple[str, bool]:
    """The result's message: the reasons it is PARTIAL (none for a SUCCESS), then a
    summary, and whether there are reasons. ``limits`` : max_iter, max_rounds,
    min_fraction of fine_align."""
    max_iter, max_rounds, min_fraction = limits
    solve, used, rejected, lam = fit.solve, fit.used, fit.rejected, unc.lam
    n, m = used.size, int(used.sum())
    r = fit.res[used]
    reasons = []
    if not solve.converged and not solve.left:
        reasons.append(
            f"not converged in {max_iter} iterations (last step moved points by up to "
            f"{solve.last_step:.2e} mm)"
        )
    if not fit.settled:
        reasons.append(
            f"the point set (edge points, outliers) or the Huber scale did not settle in "
            f"{max_rounds} solves"
        )
    weak = int((lam < min_fraction).sum())
    if weak:
        reasons.append(
            f"poorly constrained: {weak} direction(s) the distances barely see, e.g. "
            f"{unc.words} (seen fraction {lam[0]:.1e} < {min_fraction:g}); lock them "
            "(lock=...) or measure features that fix them"
        )
    if m < 0.5 * n:
        reasons.append(f"only {m} of {n} points used")
    summary = (
        f"{fit.iterations} iterations in {fit.rounds} solve(s); RMS "
        f"{np.sqrt(np.mean(r**2)):.4f} mm over {m} of {n} points "
        f"({int((~used & ~rejected).sum())} excluded: foot point on the surface boundary; "
        f"{int(rejected.sum())} rejected); weakest direction: {unc.words}, 1 sigma "
        f"{unc.weakest_std:.3g} mm"
    )
    return "; ".join([*reasons, summary]), bool(reasons)


def _finish(surface, X, first, T_eval, start, probe_radius, E, opts):
    """The solve on all points from ``T_eval``: the whole solve without a subset stage
    (``first`` None), else its finish (steps below ``FINISH_XTOL`` end it), with the
    subset's iterations counted in."""
    if first is None:
        return _solve_rounds(surface, X, T_eval, start, probe_radius, E, opts)
    finish = (*opts[:-1], max(opts[-1], FINISH_XTOL))
    fit = _solve_rounds(surface, X, T_eval, start, probe_radius, E, finish, True, FINISH_DAMPING)
    return replace(
        fit,
        iterations=first.iterations + fit.iterations,
        rounds=first.rounds + fit.rounds,
        history=first.history + fit.history,
    )


def fine_align(
    surface: Surface,
    centres: np.ndarray,
    T_part_tracker: np.ndarray,
    *,
    probe_radius: float = 0.0,
    labels: Sequence[str] | None = None,
    lock: Sequence[str | int] = (),
    loss: str = "l2",
    huber_delta: float | None = None,
    huber_k: float = 1.345,
    reject: float | None = None,
    max_iter: int = 50,
    max_rounds: int = 10,
    xtol: float = 1e-8,
    min_points: int = 6,
    min_fraction: float = 1e-7,
    subset: int | None = SUBSET_POINTS,
) -> AlignmentResult:
    """Minimise sum_i rho(d(T c_i, S) - r) over T in SE(3), from ``T_part_tracker``.

    surface : the design surface (part frame); centres : (n, 3) ball centres, tracker
    frame, mm; T_part_tracker : (4, 4) the start (a coarse alignment); probe_radius : r,
    mm; labels : (n,) names for the points (default ``S001``...); lock : twist coordinates
    held at the start (``tx`` ... ``rz`` or 0-5, part frame about its origin);
    loss : ``l2`` or ``huber`` (iteratively reweighted, threshold ``huber_delta`` mm or
    ``huber_k`` robust sigmas of the residuals, re-estimated each round); reject : k, drop
    points whose residual is more than k robust sigmas (:func:`robust_sigma`) from the
    median and solve again, until the set settles (points may come back), at most
    ``max_rounds`` solves (meant for gross outliers: on a part with a large systematic
    error a small k rejects the error itself); max_iter : Levenberg-Marquardt iterations
    per solve; xtol : stop when a step moves no point by more than this, mm; min_points :
    fewest usable points (at least the number of free coordinates + 1); min_fraction :
    a free direction whose motion the distances see less than this fraction of (see the
    module docstring) makes the result PARTIAL; subset : above this many points the solve
    runs on :func:`spread_subset` of that size first, then finishes on all points (outliers
    at the subset's pose left out from the start, steps below ``FINISH_XTOL`` ending it);
    None always uses all points. The result is of all points either way.

    Linearised with the rigid-motion derivative of the signed distance, rows
    [n_q, q x n_q] (first order: d moves by n_q . v + (q x n_q) . w), solved by damped
    Gauss-Newton steps (Marquardt scaling) that never raise the cost. Points whose foot
    point lies on the surface boundary have no signed distance: they are excluded and
    counted (``excluded``, ``n_excluded``). Covariance: c (J^T J)^-1 at the estimate over the used
    points, c = sum r^2 / (m - k) for l2 and Huber's [sum psi^2 / (m - k)] / mean(psi')^2.
    """
    X, T0, labels = _checked_inputs(centres, T_part_tracker, labels, loss)
    n = len(X)
    free = free_dofs(lock)
    E = np.eye(6)[:, free]
    k = free.size
    need = max(min_points, k + 1)
    head = (labels, T0, free)
    if n == 0 or not np.isfinite(X).all():
        raise ValueError("centres must be a non-empty array of finite coordinates")
    if subset is not None and not (int(subset) == subset and subset >= need):
        raise ValueError(f"subset must be a whole number of at least {need} points, got {subset}")
    opts = (loss, huber_delta, huber_k, reject, max_iter, max_rounds, xtol)
    first = None
    if subset is not None and n > subset:
        # Iterate on a spread subset, then finish on all points from its pose (a rigid fit
        # of 6 parameters needs no million points per iteration).
        first = _subset_rounds(surface, X, T0, probe_radius, E, opts, int(subset), need)
    T_eval, note = T0, ""
    if first is not None:
        T_eval = first.T
        note = f"; the first {first.iterations} iterations on a spread subset of {subset} "
        note += f"of the {n} points"
    fp0, res0 = _evaluate(surface, X, T_eval, probe_radius)
    valid = np.isfinite(res0)
    if valid.sum() < need:
        return _result(
            head,
            T_eval,
            res0,
            valid,
            np.zeros(n, bool),
            Status.FAILURE,
            f"too few points: {int(valid.sum())} of {n} have a signed distance "
            f"({int((~valid).sum())} with the foot point on the surface boundary); "
            f"{need} are needed for {k} free coordinates",
        )
    fit = _finish(surface, X, first, T_eval, (fp0, res0), probe_radius, E, opts)
    m, rejected = int(fit.used.sum()), fit.rejected
    extra = dict(iterations=fit.iterations, rounds=fit.rounds, history=readonly(fit.history))
    if fit.solve.failure or m < need:
        why = fit.solve.failure or "too few points left"
        return _result(
            head,
            T_eval,
            res0,
            np.isfinite(res0) & ~rejected,
            rejected,
            Status.FAILURE,
            f"{why}: {m} usable of {n} points ({int((~fit.fp.valid).sum())} with the foot "
            f"point on the surface boundary, {int(rejected.sum())} rejected) at the last "
            f"pose; {need} are needed for {k} free coordinates",
            **extra,
        )
    unc = _uncertainty(fit, E, free, loss)
    message, partial = _message(fit, unc, (max_iter, max_rounds, min_fraction))
    message += note
    return _result(
        head,
        fit.T,
        fit.res,
        fit.used,
        rejected,
        Status.PARTIAL if partial else Status.SUCCESS,
        message,
        sigma=float(np.sqrt(unc.c)),
        covariance=readonly(unc.covariance),
        weakest=readonly(unc.weakest),
        weakest_fraction=float(unc.lam[0]),
        weakest_std=unc.weakest_std,
        **extra,
    )
