"""The noise model of the measured errors: Sigma = sigma^2 I + B B^T + P P^T (white point
noise, the datum frame's random rigid motion seen at the points, the robot's path wander),
its pieces and the tests that use it (units mm, s, rad; part frame).

The datum frame's error is not fitted but carried in the covariance of every fit (a fitted
rigid motion would hide every effect that looks like one); why, and how its covariance is
propagated through the coarse alignment, is in ``docs/methods/diagnosis.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.stats import chi2, norm

from compensation.diagnose.contact import generating_samples, hint_key, predict
from compensation.model import build_effects
from metrology.moran import moran_residuals

__all__ = [
    "NoiseModel",
    "StackedNoise",
    "chi2_z",
    "datum_frame_covariance",
    "low_rank",
    "moran_z",
    "noise_covariance",
    "path_factor",
    "point_noise",
    "time_factor",
    "tracker_sigma",
    "wander_noise",
    "white_sigma",
]


def time_factor(t: np.ndarray, tau: float) -> np.ndarray:
    """(k, r) low-rank factor F of the correlation of a unit-variance first-order
    (exponential) process at times t (k,) s with correlation time tau s: F F^T ~
    exp(-|t_i - t_j| / tau) (:func:`compensation.effects.library.smooth_noise`). The
    kernel is eigendecomposed on a time grid of tau / 8 (interpolated linearly to t),
    keeping the components that carry 99.8 % of its trace (docs/methods/diagnosis.md)."""
    t = np.asarray(t, float)
    if t.size == 0:
        return np.zeros((0, 0))
    t0, span = float(t.min()), float(np.ptp(t))
    m = int(min(max(math.ceil(span / (tau / 8)) + 1, 2), 800))
    h = span / (m - 1) if span > 0 else 1.0
    grid = t0 + h * np.arange(m)
    lam, V = np.linalg.eigh(np.exp(-np.abs(grid[:, None] - grid[None, :]) / tau))
    lam, V = lam[::-1], V[:, ::-1]
    keep = max(int(np.searchsorted(np.cumsum(lam) / lam.sum(), 0.998)) + 1, 1)
    V = V[:, :keep] * np.sqrt(np.clip(lam[:keep], 0, None))
    pos = np.clip((t - t0) / h, 0, m - 1)
    i0 = np.minimum(pos.astype(int), m - 2) if m > 1 else np.zeros(t.size, int)
    w = (pos - i0)[:, None]
    return (1 - w) * V[i0] + w * V[np.minimum(i0 + 1, m - 1)]


def path_factor(t: np.ndarray, n: np.ndarray, sigma: float, tau: float) -> np.ndarray:
    """(k, r) low-rank factor P of the covariance of the robot's path wander at points cut
    at times t (k,) s with outward normals n (k, 3): P P^T ~ sigma^2 exp(-|t_i - t_j| / tau)
    (n_i . n_j), the normal part of a per-axis first-order (exponential) process of sigma
    mm and correlation time tau s (:func:`time_factor`)."""
    t = np.asarray(t, float)
    if sigma <= 0 or t.size == 0:
        return np.zeros((t.size, 0))
    phi = time_factor(t, tau)
    return sigma * np.hstack([n[:, a : a + 1] * phi for a in range(3)])


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """Noise of the measured errors: covariance Sigma = sigma^2 I + B B^T + P P^T.
    sigma : white point noise (tracker); B = U diag(s) Vt (n, <= 6) : the datum frame's
    random rigid motion seen at the points (B = rows L, Cov_T = L L^T); P : the robot's
    path wander (:func:`path_factor`, none when the model states none). Uc, sc : Sigma's
    low-rank part B B^T + P P^T; Up, sp : P P^T alone."""

    sigma: float
    U: np.ndarray
    s: np.ndarray
    Vt: np.ndarray | None = None
    L: np.ndarray | None = None
    P: np.ndarray | None = None
    Uc: np.ndarray | None = None
    sc: np.ndarray | None = None
    Up: np.ndarray | None = None
    sp: np.ndarray | None = None

    def solve(self, r: np.ndarray) -> np.ndarray:
        """Sigma^-1 r (Woodbury), r (n,) or (n, c)."""
        c = self.Uc.T @ r
        g = self.sc**2 / (self.sigma**2 + self.sc**2)
        return (r - self.Uc @ (c * (g[:, None] if r.ndim == 2 else g))) / self.sigma**2

    def frame_twist(self, r: np.ndarray) -> np.ndarray:
        """(6,) the datum frame's twist as best predicted from the residual r (n,):
        Cov_T R^T Sigma^-1 r (R the frame rows)."""
        return self.L @ (self.Vt.T @ (self.s * (self.U.T @ self.solve(r))))

    @property
    def n(self) -> int:
        """The number of points."""
        return self.U.shape[0]

    def whiten(self, y: np.ndarray) -> np.ndarray:
        """Sigma^-1/2 y (dimensionless), along axis 0."""
        return _whiten(y, self.sigma, self.Uc, self.sc)

    def whiten_points(self, y: np.ndarray) -> np.ndarray:
        """(sigma^2 I + P P^T)^-1/2 y: the point noise whitened, the datum frame left (the
        Moran test projects the frame's directions out instead)."""
        return _whiten(y, self.sigma, self.Up, self.sp)

    def frame_part(self, r: np.ndarray) -> np.ndarray:
        """The datum frame's error in r (n,) as best predicted from it (its prior and the
        point noise): B B^T Sigma^-1 r, mm."""
        return self.U @ (self.s**2 * (self.U.T @ self.solve(r)))

    def rms_in_frame(self, r: np.ndarray) -> float:
        """RMS (mm) of r (n,) less its datum frame's error (:meth:`frame_part`): what is
        left to compare with the point noise sigma. The frame's part is not dropped
        unseen: :meth:`frame_z` tests it against the frame's covariance."""
        return float(np.sqrt(np.mean((r - self.frame_part(r)) ** 2)))

    @property
    def sigma_d(self) -> float:
        """RMS over the points of the datum frame's error, mm."""
        return float(np.sqrt(np.sum(self.s**2) / max(self.n, 1)))

    @property
    def sigma_path(self) -> float:
        """RMS over the points of the path wander's normal part, mm."""
        return float(np.sqrt(np.sum(self.sp**2) / max(self.n, 1)))

    @property
    def point_sigma(self) -> float:
        """The point noise, white and path wander, mm."""
        return math.hypot(self.sigma, self.sigma_path)

    @property
    def floor(self) -> float:
        """The non-repeatable floor: the point noise and the datum frame's error in
        quadrature, mm."""
        return math.hypot(self.point_sigma, self.sigma_d)

    def frame_chi2(self, r: np.ndarray) -> tuple[float, int]:
        """(chi-square, dof) of the residual's part in the datum frame's directions against
        what the frame's error explains."""
        if self.s.size == 0:
            return 0.0, 0
        c = self.U.T @ r
        UP = self.U.T @ self.Up * self.sp
        M = np.diag(self.sigma**2 + self.s**2) + UP @ UP.T
        return float(c @ np.linalg.solve(M, c)), int(self.s.size)

    def frame_z(self, r: np.ndarray) -> float:
        """The residual's part in the datum frame's directions against what the frame's
        error explains: chi-square (r dof) turned into a one-sided normal z."""
        return chi2_z(*self.frame_chi2(r))


def chi2_z(q: float, dof: int) -> float:
    """A chi-square q with dof degrees of freedom as a one-sided normal z (0 for no dof)."""
    if dof == 0:
        return 0.0
    return float(norm.isf(max(chi2.sf(q, dof), 1e-300)))


@dataclass(frozen=True, eq=False)
class StackedNoise:
    """The noise of several runs' points one after another: each run's
    :class:`NoiseModel` on its own block (independent runs: their own datum frames,
    tracker noise and path wander), with the same interface."""

    parts: tuple[NoiseModel, ...]

    @cached_property
    def _slices(self) -> list[slice]:
        ends = np.cumsum([p.n for p in self.parts])
        return [slice(int(a), int(b)) for a, b in zip(np.r_[0, ends[:-1]], ends, strict=True)]

    def _each(self, method: str, y: np.ndarray) -> np.ndarray:
        return np.concatenate(
            [getattr(p, method)(y[sl]) for p, sl in zip(self.parts, self._slices, strict=True)]
        )

    @property
    def n(self) -> int:
        return int(sum(p.n for p in self.parts))

    @cached_property
    def sp(self) -> np.ndarray:
        """The runs' path-wander singular values (their count is what callers test)."""
        return np.concatenate([p.sp for p in self.parts])

    def solve(self, r: np.ndarray) -> np.ndarray:
        return self._each("solve", r)

    def whiten(self, y: np.ndarray) -> np.ndarray:
        return self._each("whiten", y)

    def whiten_points(self, y: np.ndarray) -> np.ndarray:
        return self._each("whiten_points", y)

    def frame_part(self, r: np.ndarray) -> np.ndarray:
        return self._each("frame_part", r)

    def rms_in_frame(self, r: np.ndarray) -> float:
        return float(np.sqrt(np.mean((r - self.frame_part(r)) ** 2)))

    def _rms(self, values) -> float:
        """The points-weighted RMS of per-run figures."""
        n = np.array([p.n for p in self.parts], float)
        return float(np.sqrt(np.sum(n * np.square(values)) / max(n.sum(), 1)))

    @property
    def sigma(self) -> float:
        return self._rms([p.sigma for p in self.parts])

    @property
    def sigma_d(self) -> float:
        return self._rms([p.sigma_d for p in self.parts])

    @property
    def sigma_path(self) -> float:
        return self._rms([p.sigma_path for p in self.parts])

    @property
    def point_sigma(self) -> float:
        return math.hypot(self.sigma, self.sigma_path)

    @property
    def floor(self) -> float:
        return math.hypot(self.point_sigma, self.sigma_d)

    def frame_chi2(self, r: np.ndarray) -> tuple[float, int]:
        qs = [p.frame_chi2(r[sl]) for p, sl in zip(self.parts, self._slices, strict=True)]
        return float(sum(q for q, _ in qs)), int(sum(d for _, d in qs))

    def frame_z(self, r: np.ndarray) -> float:
        """The runs' datum-frame chi-squares summed (independent frames), as one z."""
        return chi2_z(*self.frame_chi2(r))


def datum_frame_covariance(part, points, T_part_tracker: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of the datum frame's twist (part frame: v mm, w rad) from the
    noise of the datum points. The frame depends on the points only through each face's
    plane: its offset and two tilts (o, a, b), least squares over the face's points with
    covariance s^2 (M^T M)^-1 (M = [1, p, q], p, q the points' in-plane coordinates). The
    coarse alignment is differentiated by those 9 plane parameters (central differences:
    the face's points moved along its normal by o + a p + b q), so the cost does not grow
    with the points per face. The noise s is pooled over the three faces (one instrument;
    27 degrees of freedom with 12 points a face instead of 9 for a face alone, whose
    spread may be unluckily small). Gross outliers the alignment rejected stay out."""
    from cam import se3
    from metrology.align import coarse_align_datums
    from metrology.points import PointSet

    feats = np.array(points.features).astype(str)
    base = coarse_align_datums(points, part.datums)
    dropped = set(base.rejected)
    # The datum points and a few surface points (the alignment orients each plane away from
    # the other points): the same frame, without carrying a dense scan through every call.
    datum = np.flatnonzero(np.char.startswith(feats, "datum_"))
    datum = datum[[points.labels[i] not in dropped for i in datum]]
    other = np.flatnonzero(~np.char.startswith(feats, "datum_"))[:200]
    keep = np.r_[datum, other]
    labels = tuple(points.labels[i] for i in keep)
    feats_k = tuple(points.features[i] for i in keep)
    xyz0 = np.asarray(points.xyz, float)[keep]
    t = None if points.t is None else np.asarray(points.t)[keep]
    feats = feats[keep]
    T0 = coarse_align_datums(
        PointSet(labels, feats_k, xyz0, t, points.frame, points.probe_radius),
        part.datums,
        reject=None,
    ).T_part_tracker
    R_tp = se3.invert(T_part_tracker)[:3, :3]
    rss = sum(p.centres.rms**2 * p.centres.count for p in base.planes)
    dof = sum(p.centres.count - 3 for p in base.planes)
    var = rss / max(dof, 1)
    cov = np.zeros((6, 6))
    h = 1e-3
    for d in part.datums:
        sel = np.flatnonzero(feats == f"datum_{d.name}")
        n_tr = R_tp @ d.normal  # the plane's normal in the tracker frame
        P = xyz0[sel] - xyz0[sel].mean(axis=0)
        e1 = np.linalg.svd(P, full_matrices=False)[2][0]
        e2 = np.cross(n_tr, e1)
        M = np.column_stack([np.ones(sel.size), P @ e1, P @ e2])
        G = np.zeros((6, 3))
        for j in range(3):
            cols = []
            for sgn in (1, -1):
                xyz = xyz0.copy()
                xyz[sel] += sgn * h * M[:, j : j + 1] * n_tr
                pts = PointSet(labels, feats_k, xyz, t, points.frame, points.probe_radius)
                T = coarse_align_datums(pts, part.datums, reject=None).T_part_tracker
                cols.append(se3.log_se3(T @ se3.invert(T0)))
            G[:, j] = (cols[0] - cols[1]) / (2 * h)
        cov += var * G @ np.linalg.inv(M.T @ M) @ G.T
    return cov


def _whiten(y, sigma, U, s):
    """(sigma^2 I + U diag(s^2) U^T)^-1/2 y along axis 0 (U orthonormal)."""
    shrink = 1.0 - sigma / np.sqrt(sigma**2 + s**2)
    c = U.T @ y
    c = c * (shrink[:, None] if y.ndim == 2 else shrink)
    return (y - U @ c) / sigma


def low_rank(C: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """U (n, r) orthonormal and s (r,) with U diag(s^2) U^T = C C^T (negligible parts
    dropped)."""
    if C.size == 0:
        return np.zeros((C.shape[0], 0)), np.zeros(0)
    n, r = C.shape
    if n < 4 * r:
        U, s, _ = np.linalg.svd(C, full_matrices=False)
        keep = s > 1e-6 * max(sigma, 1e-300)
        return U[:, keep], s[keep]
    # Tall: from the Gram matrix (r x r), four times cheaper than the SVD at 1e5 points.
    # Its squared condition costs accuracy only in directions below the cut anyway.
    lam, V = np.linalg.eigh(C.T @ C)
    s = np.sqrt(np.clip(lam, 0.0, None))
    keep = s > max(1e-6 * max(sigma, 1e-300), 1e-6 * s.max(initial=0.0))
    V, s = V[:, keep][:, ::-1], s[keep][::-1]
    # Contiguous: a reversed view slows every later product with U four times.
    return np.ascontiguousarray((C @ V) / s), np.ascontiguousarray(s)


def noise_covariance(
    sigma: float, rows: np.ndarray, cov: np.ndarray, P: np.ndarray | None = None
) -> NoiseModel:
    """The noise model for points with frame rows (n, 6) = [n, x x n], the datum frame's
    covariance cov (6, 6) and the path wander's factor P (n, r) (or None)."""
    w, V = np.linalg.eigh(cov)
    L = V * np.sqrt(np.clip(w, 0, None))
    B = rows @ L
    U, s, Vt = np.linalg.svd(B, full_matrices=False)
    keep = s > 1e-9 * max(s.max(initial=0), 1e-300)
    P = np.zeros((rows.shape[0], 0)) if P is None else P
    Uc, sc = low_rank(np.hstack([B, P]), sigma)
    Up, sp = low_rank(P, sigma)
    return NoiseModel(float(sigma), U[:, keep], s[keep], Vt[keep], L, P, Uc, sc, Up, sp)


def moran_z(resid, weights, X, frame, noise) -> float:
    """Residual-corrected Moran Z of ``resid`` with the constant, the frame rows and X
    projected out, after whitening the point noise: the path wander, correlated along the
    path, is not a spatial pattern."""
    design = np.column_stack([np.ones(resid.size), frame, X])
    if np.sqrt(np.mean(resid**2)) == 0:
        return 0.0
    if noise.sp.size:
        resid, design = noise.whiten_points(resid), noise.whiten_points(design)
    return float(moran_residuals(resid, weights, design).z)


def point_noise(part, cell, model, program, dexels, cache, m, x_s, n_s, history=None):
    """(white sigma mm, path factor P or None) of the measured points. Without a stated
    path repeatability: the decomposition's random sigma, no P. With it: P at the times
    the model's cutter generates the points, and the white sigma the decomposition's less
    the wander's share, but not below the tracker's own noise on the datum faces (pooled
    plane-fit sigma). ``history``: what the cell did before the run
    (:class:`robotprog.execution.History`)."""
    sigma = float(m.decomposition.sigma)
    if model.path_noise is None:
        return sigma, None
    key = (id(program), tuple(dexels), model.to_toml(), history)
    pred = cache.get(key)
    if pred is None:
        effects = build_effects(model, part, cell)
        pred = cache[key] = predict(part, program, effects, dexels, history)
    # The generating samples serve as the contact map's hint too (a second full search).
    run, hkey = pred.execution, hint_key(x_s)
    j = generating_samples(part, run.T_part_tool, run.radius, x_s, n_s, hint=cache.get(hkey))
    cache[hkey] = j
    return wander_noise(part, m, run, model.path_noise, x_s, n_s, samples=j)


def wander_noise(part, m, run, path_noise, x_s, n_s, samples=None):
    """(white sigma mm, path factor P) of measured points x_s, n_s (k, 3) that the
    execution ``run`` cut, under a path repeatability ``path_noise`` (sigma mm, corr_time
    s): P at the times its cutter generates the points, and the white sigma the tracker's
    own noise on the datum faces (:func:`tracker_sigma`; without datum planes
    :func:`white_sigma`). ``samples``: the points' generating samples
    (:func:`generating_samples`), when already found."""
    j = (
        generating_samples(part, run.T_part_tool, run.radius, x_s, n_s)
        if samples is None
        else samples
    )
    P = path_factor(run.context.t[j], n_s, *path_noise)
    # The surface's random part would take up short-wavelength systematic error (a
    # waviness below the field's knot spacing): with the path's wander stated, the floor
    # is the tracker's noise and that statement, nothing the surface's residual says.
    sigma = tracker_sigma(m)
    return (white_sigma(m, P) if sigma is None else sigma), P


def tracker_sigma(m) -> float | None:
    """The tracker's own noise (mm) in measurement ``m``: the pooled plane-fit sigma of its
    datum faces, which no misfit of a model on the surface can raise; None without datum
    planes."""
    planes = m.alignment.coarse.planes if m.alignment.coarse is not None else ()
    dof = sum(p.centres.count - 3 for p in planes)
    if dof <= 0:
        return None
    return math.sqrt(sum(p.centres.rms**2 * p.centres.count for p in planes) / dof)


def white_sigma(m, P: np.ndarray) -> float:
    """The white point noise (mm) of the measurement ``m`` once the correlated noise of
    factor P (k, r) is counted apart: the decomposition's random sigma less P's mean
    variance, but not below the tracker's own noise on the datum faces
    (:func:`tracker_sigma`) nor a quarter of the decomposition's sigma. What the closed
    loop's frame-free tests take; the diagnosis's floor takes :func:`tracker_sigma`."""
    sigma = float(m.decomposition.sigma)
    tracker = tracker_sigma(m) or 0.0
    shared = float(np.sum(P**2)) / max(P.shape[0], 1)
    return math.sqrt(max(sigma**2 - shared, tracker**2, 0.0625 * sigma**2))
