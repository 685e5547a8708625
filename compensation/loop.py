"""The closed loop in simulation: cut, probe, align, decompose, compensate, cut again.

Every iteration machines a fresh blank of the part in the same world (same repeatable
effects, new noise: the world's seed plus the iteration), measures it with the world's
tracker, and moves the envelope of the path it cut by minus the systematic field it
measured (:func:`compensation.mirror.compensate_path`). Figures are reported from both sides: the
machined truth (the world's error field over the cut dexels) and the measurement.

The non-repeatable floor is what no compensation from one measured part can remove:

- the machining noise: the nominal program cut under ``floor_runs`` different seeds; the
  spread of every dexel about its mean, scaled by sqrt(K / (K - 1)), gives its RMS;
- the measured frame's error: the datum planes are probed with noise, so every measured
  part sits in a slightly wrong frame; the rigid-motion part of measured minus true error
  over the same ``floor_runs`` parts, less what the probing noise alone puts into six
  fitted coordinates, gives its RMS at the surface (rms_frame; over the default world's
  four floor parts 10.7 um RMS on the blade, 11.2 um on the cylinder section, with 48
  points a datum face; 23 um with 12). It is smooth, so the compensation
  mirrors it, and it changes with every part;
- the measurement noise carried into the compensation: a field of p coefficients fitted to
  n points with random sigma s has an RMS error of about s sqrt(p / n).

floor (mean |e|) = sqrt(2 / pi) sqrt(rms_machining^2 + rms_frame^2 + s^2 p / n), the mean
absolute value of a normal error of that RMS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cam.part import Part
from cam.plan import plan_tool_path
from compensation.diagnose import Z_CRIT
from compensation.mirror import compensate_path, compensate_with_response
from compensation.world import World, simulate
from metrology.moran import inverse_distance_weights, moran_residuals
from metrology.report import Measurement, measure
from robotprog.cell import Cell
from robotprog.execution import execute
from robotprog.ik import solve_path
from robotprog.program import build_program

__all__ = [
    "COMPENSATION_PATCHES",
    "FEATURE_POINTS",
    "GAIN_ERROR",
    "SHARED_TAUS",
    "CutNoise",
    "Iteration",
    "LoopResult",
    "RigidPrior",
    "closed_loop",
    "frame_error_field",
    "frame_free_tests",
    "gain_scale",
    "non_repeatable_floor",
    "repeat_scale",
    "rigid_filter",
    "rigid_part",
    "rigid_signature",
    "same_configuration",
    "shared_noise",
    "write_loop",
]

# The compensation mirrors at most a 2 x 2-patch field. From 175 probed points a finer one
# mostly fits what does not repeat (probing noise, the datum frame's error, path noise):
# on the default world's first compensated xiong blade the test kept rejecting up to
# 6 x 6 patches, and mirroring that field made the next cut diverge.
COMPENSATION_PATCHES = 4

# Relative error of an applied correction: the share of it the next cut may not follow
# (the model's gain or the plain mirror's assumption of 1 are not known better).
GAIN_ERROR = 0.1

# The paper's 15 feature points (its Table 2): u in {0.2, ..., 1.0} x v in {0.2, 0.5, 0.8}.
FEATURE_POINTS = np.array([(u, v) for u in (0.2, 0.4, 0.6, 0.8, 1.0) for v in (0.2, 0.5, 0.8)])


@dataclass(frozen=True, eq=False)
class Iteration:
    """One cut of the loop: truth figures (mm) over the probed dexels, the measured ones, the
    corrected Moran Z of the measured errors about their mean (is anything systematic
    left?), the decomposition's patches, and the profile error at the feature points."""

    index: int
    mean_abs: float
    max_abs: float
    rms: float
    measured_mean_abs: float
    measured_max_abs: float
    moran_z: float
    patches: int
    features: np.ndarray
    measurement: Measurement
    warnings: tuple[str, ...]
    moran_z_frame: float = float("nan")  # the same test with the frame's signatures out
    rigid_z: float = float("nan")  # the offset and rigid-motion part against the noise's
    model_gain: float = float("nan")  # the model's error change per envelope change (model=)
    rigid_share: float = float("nan")  # share of the measured rigid part mirrored (filter)

    def row(self) -> dict:
        return {
            "iteration": self.index,
            "mean_abs_mm": self.mean_abs,
            "max_abs_mm": self.max_abs,
            "rms_mm": self.rms,
            "measured_mean_abs_mm": self.measured_mean_abs,
            "measured_max_abs_mm": self.measured_max_abs,
            "moran_z": self.moran_z,
            "moran_z_frame_out": self.moran_z_frame,
            "rigid_z": self.rigid_z,
            "patches": self.patches,
            "model_gain": self.model_gain if np.isfinite(self.model_gain) else None,
            "rigid_share": self.rigid_share if np.isfinite(self.rigid_share) else None,
        }


@dataclass(frozen=True, eq=False)
class LoopResult:
    part: Part
    iterations: tuple[Iteration, ...]
    floor: float
    floor_parts: dict

    def table(self) -> list[dict]:
        return [it.row() for it in self.iterations]


def _systematic_z(m: Measurement) -> float:
    """Corrected Moran Z of the measured errors about their mean (design: a constant)."""
    e = m.error[m.valid]
    w = inverse_distance_weights(m.feet[m.valid])
    return float(moran_residuals(e - e.mean(), w, np.ones((e.size, 1))).z)


@dataclass(frozen=True, eq=False)
class CutNoise:
    """What does not repeat from one cut to the next besides the probing noise and the
    measured frame's error, on the cut's clock.

    execution : the cut (a :class:`robotprog.execution.Execution`): its times and cutter
    poses tell which instant generates each measured point
    (:func:`compensation.diagnose.generating_samples`).
    path : (sigma mm, corr_time s) the robot's path wander as a model states it
    (``PathRepeatability``), or None.
    shared : (sigma mm, corr_time s) an error along the normal that the points cut at one
    instant share, or None: a flank cutter generates a whole ruling at once, so anything
    that moves it for a moment (the material's force scatter, vibration) moves the ruling
    whole. Only repeat cuts show it (:func:`shared_noise`)."""

    execution: object
    path: tuple[float, float] | None = None
    shared: tuple[float, float] | None = None

    def times(self, part: Part, m: Measurement) -> np.ndarray:
        """(k,) s: when the cut generated the k valid points of ``m``."""
        from compensation.diagnose import generating_samples

        ok = m.valid
        run = self.execution
        x_s = part.surface.evaluate(m.u[ok], m.v[ok])
        n = part.surface.normals(m.u[ok], m.v[ok])
        return run.context.t[generating_samples(part, run.T_part_tool, run.radius, x_s, n)]

    def factor(self, part: Part, m: Measurement, t: np.ndarray | None = None) -> np.ndarray:
        """(k, r) low-rank factor of this noise's covariance at the k valid points of ``m``
        (generated at times ``t``, found when None); r = 0 when it states nothing."""
        from compensation.diagnose import path_factor, time_factor

        ok = m.valid
        cols = [np.zeros((int(ok.sum()), 0))]
        if self.path is None and self.shared is None:
            return cols[0]
        t = self.times(part, m) if t is None else t
        if self.path is not None:
            cols.append(path_factor(t, part.surface.normals(m.u[ok], m.v[ok]), *self.path))
        if self.shared is not None and self.shared[0] > 0:
            cols.append(self.shared[0] * time_factor(t, self.shared[1]))
        return np.hstack(cols)


def frame_free_tests(
    part: Part, m: Measurement, noise: CutNoise | None = None, scale: float = 1.0
) -> tuple[float, float]:
    """(Moran Z, rigid z) of the measured errors with the datum frame's error taken out of
    the test, as the diagnosis takes it (:mod:`compensation.diagnose`): the residual-
    corrected Moran Z with the constant and the six rigid-motion signatures of the frame
    projected out, and the errors' part along a constant and those signatures against
    what the noise explains (the frame's covariance from the datum points' noise, the
    cut's, the white noise), as a one-sided z (:func:`_rigid_offset_z`). The frame's error
    is a smooth rigid motion of about 10 um at the surface, so the plain test finds it as
    "structure" however well the part was cut; a rigid error or an offset of the part
    itself larger than the noise's still shows in the rigid z.

    ``noise``: the cut's own noise (:class:`CutNoise`), the path wander a model states and
    the error shared along the rulings that repeat cuts show. It is noise too, not error
    left to compensate, and correlated: on a 15 mm blade cut in 7 s the wander moves the
    whole part almost rigidly (the machining noise was 7 um RMS on xiong2020-blade), and on
    the 140 mm twisted blade the cut's noise moved each ruling whole by 12 to 19 um RMS.
    Without it the rigid z reads the wander as a rigid error and the Moran test the moved
    rulings as a pattern (on the twisted blade the differences of repeat cuts, noise
    alone, gave a frame-out Z of 1.4 to 4.3, mean 3.4 over eight). It enters both tests'
    covariance as the wander does in the diagnosis
    (:func:`compensation.diagnose.wander_noise`).

    ``scale`` multiplies the whole noise covariance: the repeat cuts' measured spread
    against it (:func:`repeat_scale`)."""
    from compensation.diagnose import moran_z as _moran
    from compensation.diagnose import noise_covariance as _noise

    rows, sigma, P, cov = _noise_terms(part, m, noise, scale)
    e = m.error[m.valid]
    cov_e = _noise(sigma, rows, cov, P)
    z = _moran(
        e - e.mean(),
        inverse_distance_weights(m.feet[m.valid]),
        np.zeros((e.size, 0)),
        rows,
        cov_e,
    )
    return float(z), _rigid_offset_z(e, rows, cov_e)


def _rigid_offset_z(e: np.ndarray, rows: np.ndarray, noise) -> float:
    """One-sided normal z of the part of the errors e (k,) in the span of a constant and
    the six rigid-motion signatures ``rows`` (k, 6), against the covariance the noise
    gives that part: chi-square with the span's rank as degrees of freedom. The constant
    is in the test: a uniform offset is error left too (the plain mirror's gain of 0.89 on
    the cylinder section left one of about 20 um), and neither Moran test sees it."""
    from scipy.stats import chi2, norm

    X = np.column_stack([np.ones(e.size), rows])
    size = np.linalg.norm(X, axis=0)
    # A signature can vanish (c x n along the axis of a cylinder about it): drop it.
    X = X[:, size > 0] / size[size > 0]
    Q, s, _ = np.linalg.svd(X, full_matrices=False)
    Q = Q[:, s > 1e-8 * s[0]]
    c = Q.T @ e
    G = noise.Uc.T @ Q * noise.sc[:, None]
    V = noise.sigma**2 * np.eye(Q.shape[1]) + G.T @ G
    q = float(c @ np.linalg.solve(V, c))
    return float(norm.isf(max(chi2.sf(q, Q.shape[1]), 1e-300)))


def _rigid_rows(part: Part, m: Measurement) -> np.ndarray:
    """(k, 6) the rigid-motion signatures [n, c x n] at the k valid ball centres c."""
    ok = m.valid
    n = part.surface.normals(m.u[ok], m.v[ok])
    return np.column_stack([n, np.cross(m.centres[ok], n)])


def _noise_terms(part: Part, m: Measurement, noise: CutNoise | None = None, scale: float = 1.0):
    """(rows (k, 6), white sigma mm, cut noise factor P (k, r) or None, frame covariance
    (6, 6)) of the k valid points of ``m``: the rigid-motion signatures [n, c x n] of the
    ball centres c, and the noise of the measured errors (see :func:`frame_free_tests`),
    its covariance times ``scale``."""
    from compensation.diagnose import datum_frame_covariance, white_sigma

    rows = _rigid_rows(part, m)
    sigma, P = float(m.decomposition.sigma), None
    if noise is not None:
        P = noise.factor(part, m)
        if P.shape[1]:
            sigma = white_sigma(m, P)
        else:
            P = None
    cov = datum_frame_covariance(part, m.points, m.T_part_tracker)
    k = math.sqrt(scale)
    return rows, k * sigma, None if P is None else k * P, scale * cov


def rigid_part(part: Part, m: Measurement, noise: CutNoise | None = None, scale: float = 1.0):
    """(r (6,), R (6, 6)): the least-squares rigid-motion coordinates (v mm, w rad) of the
    measured errors at the valid points and the covariance the noise gives them (the
    frame's, the cut's and the white noise's, times ``scale``)."""
    rows, sigma, P, cov = _noise_terms(part, m, noise, scale)
    pinv = np.linalg.pinv(rows)
    A = pinv * sigma
    R = cov + A @ A.T
    if P is not None:
        B = pinv @ P
        R = R + B @ B.T
    return pinv @ m.error[m.valid], R


# Correlation times (s) tried for the noise shared along the rulings: from much less than
# one sample row's cutting time to more than the whole cut of a small part.
SHARED_TAUS = tuple(np.geomspace(0.02, 5.0, 13))


def shared_noise(
    part: Part, measurements, noise: CutNoise, max_points: int = 1500
) -> tuple[tuple[float, float], dict]:
    """((sigma mm, corr_time s), info): the error shared by the points cut at one instant
    (see :class:`CutNoise`), by maximum likelihood from K >= 2 repeat cuts of one program.

    The K measured error fields at the points valid in all of them differ by noise only:
    their K - 1 Helmert contrasts are independent draws of N(0, C) with
    C = a I + F + c K_tau, F the mean over the parts of the frame's covariance at the
    points and of ``noise``'s stated path wander, K_tau(i, j) = exp(-|t_i - t_j| / tau) at
    the times t the cut generated the points. The white variance a, the shared variance c
    (both >= 0) and tau (on :data:`SHARED_TAUS`) maximise the likelihood; the stated parts
    are measured (datum points) or stated (the model), so they are not refitted. On the
    twisted blade's four repeat cuts this found 14.9 um at 0.20 s (the world's force
    scatter is correlated over 0.2 s) where the truth's spread was 15.4 um RMS at the
    points. Beyond ``max_points`` common points an evenly spaced subset is used (the
    likelihood is dense). info: white sigma, log-likelihood gain over c = 0, points and
    contrasts used, and whether the search converged (with its message)."""
    from scipy.optimize import minimize

    from compensation.diagnose import datum_frame_covariance

    ms = list(measurements)
    K = len(ms)
    if K < 2:
        raise ValueError("shared_noise needs at least 2 repeat cuts")
    n_all = len(ms[0].labels)
    if any(len(m.labels) != n_all or m.labels != ms[0].labels for m in ms):
        raise ValueError("shared_noise needs repeat measurements of one plan (same labels)")
    common = np.logical_and.reduce([m.valid for m in ms])
    idx = np.flatnonzero(common)
    if idx.size > max_points:
        idx = idx[:: math.ceil(idx.size / max_points)]
    sel = np.zeros(n_all, bool)
    sel[idx] = True
    E = np.array([m.error[sel] for m in ms])
    F = np.zeros((idx.size, idx.size))
    T = []
    for m in ms:
        mk = replace(m, valid=sel)
        rows = _rigid_rows(part, mk)
        cov = datum_frame_covariance(part, m.points, m.T_part_tracker)
        F += rows @ cov @ rows.T / K
        t = noise.times(part, mk)
        T.append(t)
        P = replace(noise, shared=None).factor(part, mk, t)
        F += P @ P.T / K
    t = np.mean(T, axis=0)
    # Helmert contrasts: orthonormal rows orthogonal to the mean.
    H = np.linalg.qr(np.column_stack([np.ones(K), np.eye(K)[:, : K - 1]]))[0][:, 1:].T
    Z = H @ E  # (K - 1, n): K - 1 draws of the noise
    dt = np.abs(t[:, None] - t[None, :])
    unit = 1e-3  # mm -> um, for a well-scaled search
    a0 = float(np.mean(Z**2))

    def nll(x, kern):
        a, c = x * unit**2
        C = a * np.eye(idx.size) + F + c * kern
        try:
            L = np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            return 1e300
        Y = np.linalg.solve(L, Z.T)
        return float((K - 1) * np.sum(np.log(np.diag(L))) + 0.5 * np.sum(Y**2))

    best = None
    for tau in SHARED_TAUS:
        kern = np.exp(-dt / tau)
        res = minimize(
            nll,
            np.array([0.5, 0.5]) * a0 / unit**2,
            args=(kern,),
            method="L-BFGS-B",
            bounds=[(1e-6, None), (0.0, None)],
        )
        if best is None or res.fun < best[0]:
            best = (float(res.fun), float(tau), res.x * unit**2, res)
    f, tau, (a, c), res = best
    c0 = minimize(  # the same without the shared part, for the likelihood gain
        lambda x: nll(np.array([x[0], 0.0]), np.zeros_like(dt)),
        [a0 / unit**2],
        method="L-BFGS-B",
        bounds=[(1e-6, None)],
    )
    info = {
        "white_sigma_mm": math.sqrt(a),
        "loglik_gain": float(c0.fun - f),
        "points": int(idx.size),
        "contrasts": K - 1,
        "converged": bool(res.success),
        "message": str(res.message),
    }
    return (math.sqrt(c), tau), info


def repeat_scale(part: Part, measurements, noise: CutNoise | None = None) -> tuple[float, int]:
    """(scale >= 1, degrees of freedom): how much more the rigid-motion parts of parts cut
    by one program spread than the noise covariance says, tr(R^-1 S) / 6 pooled over the
    repeats (S their sample covariance, R the mean stated one). The frame's error and the
    probing noise are measured (datum points, decomposition), the path wander is what
    the model states and the shared error along the rulings what :func:`shared_noise`
    found; what else the cut adds only the rigid parts' spread shows. On xiong2020-blade,
    before the shared error was counted, the machining noise was 7.2 um RMS, almost rigid
    over the 15 mm flank, against 5 um of stated wander: the loop took the rest for error
    left and mirrored it into the next part. Never below 1: the stated terms are measured."""
    parts = [rigid_part(part, m, noise) for m in measurements]
    k = len(parts)
    if k < 2:
        return 1.0, 0
    r = np.array([p[0] for p in parts])
    R = np.mean([p[1] for p in parts], axis=0)
    d = r - r.mean(axis=0)
    q = float(np.sum(d * np.linalg.solve(R, d.T).T))
    return max(1.0, q / (6 * (k - 1))), 6 * (k - 1)


def rigid_signature(part: Part, theta: np.ndarray):
    """The field (callable on (u, v), mm) of a rigid motion theta = (v mm, w rad) (6,) of
    the part: n . v + (S x n) . w on the design surface S with normals n."""

    def f(u, v):
        u, v = np.asarray(u, float), np.asarray(v, float)
        S = part.surface.evaluate(u.ravel(), v.ravel())
        n = part.surface.normals(u.ravel(), v.ravel())
        return (n @ theta[:3] + np.cross(S, n) @ theta[3:]).reshape(u.shape)

    return f


@dataclass(frozen=True)
class RigidPrior:
    """Covariance (6, 6) of the rigid error a compensation left, in two parts: ``known``,
    what earlier parts' noise and estimates leave (it follows from the noise covariance),
    and ``gain``, the error of the cut following the applied correction by a share off by
    ``GAIN_ERROR`` (a guess: its scale is estimated from the next measurement)."""

    known: np.ndarray
    gain: np.ndarray


def gain_scale(r: np.ndarray, known: np.ndarray, gain: np.ndarray, R: np.ndarray) -> float:
    """Maximum-likelihood scale b >= 0 (at most 100) of the gain-error covariance from the
    measured rigid part r (6,) ~ N(0, known + b gain + R): the measurement shows how far the
    cut really followed the last correction (covariance matching of the innovation)."""
    from scipy.optimize import minimize_scalar

    C = known + R
    L = np.linalg.cholesky(0.5 * (C + C.T))
    Li = np.linalg.inv(L)
    lam, U = np.linalg.eigh(Li @ gain @ Li.T)
    lam = np.clip(lam, 0.0, None)
    z2 = (U.T @ (Li @ r)) ** 2

    def nll(b):
        d = 1.0 + b * lam
        return float(np.sum(np.log(d) + z2 / d))

    res = minimize_scalar(nll, bounds=(0.0, 100.0), method="bounded")
    b = float(res.x)
    return 0.0 if nll(0.0) <= nll(b) else b


def rigid_filter(
    part: Part,
    m: Measurement,
    field,
    prior: RigidPrior | None,
    noise: CutNoise | None = None,
    gain_error: float = GAIN_ERROR,
    scale: float = 1.0,
):
    """One Kalman step on the rigid-motion part of the systematic field, so that the loop
    does not mirror each part's noise into the next one.

    The field's rigid part r = X^+ f (X the six signatures at the measured points) is the
    part's rigid error plus what does not repeat: the measured frame's error (its
    covariance from the datum points), the cut's noise (``noise``) and the white noise. On a small
    part these are nearly rigid (on xiong2020-blade the machining noise is 7 um RMS and
    the frame's error 11 um, both moving the 15 mm flank almost rigidly), and a loop that
    mirrors r whole adds one part's noise to the next: the rigid z stayed near 5 after two
    compensations. ``prior`` is the covariance of the rigid error left by the compensations
    so far (None before the first: everything measured is mirrored). The gain
    K = P (P + R)^-1 mirrors K r; the rest is taken out of the field. P is the prior's
    known part plus its gain part scaled by :func:`gain_scale`: the 10 % gain error of a
    0.4 mm first correction would allow 40 um, and taken at face value it mirrored 73 to
    88 % of the next part's noise on the blade. The error left has the known covariance
    (I - K) P (R after the first) and the gain part ``gain_error``^2 times
    ((K r)(K r)^T + (K r)^T R^-1 (K r) / 6 R) for the share of the applied correction the
    cut does not follow: along it, and as large again in every direction of the noise,
    since the cut's gain varies over the part (without the second term the plain mirror's
    9 % gain error on the blade was taken for noise).
    ``scale``: the noise covariance's factor from repeat cuts (:func:`repeat_scale`).
    Returns (field less (I - K) r, posterior :class:`RigidPrior`, trace share of K)."""
    ok = m.valid
    R = rigid_part(part, m, noise, scale)[1]
    r = np.linalg.pinv(_rigid_rows(part, m)) @ np.asarray(field(m.u[ok], m.v[ok]), float)
    if prior is None:
        K, known = np.eye(6), R
    else:
        Pk = prior.known + gain_scale(r, prior.known, prior.gain, R) * prior.gain
        K = Pk @ np.linalg.inv(Pk + R)
        known = (np.eye(6) - K) @ Pk
    applied = K @ r
    # The cut may follow the correction by a share off by gain_error, along the correction
    # and (the gain varies over the part) as much again spread like the noise.
    size = float(applied @ np.linalg.solve(R, applied)) / 6
    gain = gain_error**2 * (np.outer(applied, applied) + size * R)
    held = rigid_signature(part, r - applied)

    def shrunk(u, v):
        return np.asarray(field(u, v), float) - held(u, v)

    post = RigidPrior(0.5 * (known + known.T), 0.5 * (gain + gain.T))
    return shrunk, post, float(np.trace(K) / 6)


def frame_error_field(part: Part, m: Measurement, truth: np.ndarray) -> np.ndarray:
    """(k,) mm at the k valid points: the part of the measurement error (measured minus
    true error, ``truth`` (n,) at all points) that a rigid error of the measured frame
    explains, its least-squares projection on the six rigid-motion signatures
    n . (v + w x c) = n . v + (c x n) . w of the ball centres c (part frame)."""
    ok = m.valid
    c = m.centres[ok]
    n = part.surface.normals(m.u[ok], m.v[ok])
    X = np.column_stack([n, np.cross(c, n)])
    coef, *_ = np.linalg.lstsq(X, m.error[ok] - truth[ok], rcond=None)
    return X @ coef


def non_repeatable_floor(
    part: Part, cell: Cell, world: World, program, runs: int = 4, seed: int = 10_000
) -> tuple[float, float]:
    """(machining RMS, frame RMS), mm, from ``program`` cut and measured under ``runs``
    seeds, over the probed dexels and points:

    - the machining noise: the spread of each dexel about its mean (scaled to an unbiased
      estimate);
    - the measured frame's error: the rigid-motion part of measured minus true error at
      the measured points (:func:`frame_error_field`), less what the probing noise alone
      puts into six fitted coordinates (sigma^2 6 / k). A compensation mirrors it with the
      field, since it is smooth, but it changes with every measured part.
    """
    return _floor_of(part, _repeat_cuts(part, cell, world, program, runs, seed))


def _repeat_cuts(part, cell, world, program, runs, seed):
    """[(simulation, measurement)] of ``program`` cut under ``runs`` seeds."""
    out = []
    for k in range(runs):
        sim = simulate(part, cell, world, program, seed=seed + k)
        out.append((sim, measure(part, sim.points, max_patches=COMPENSATION_PATCHES)))
    return out


def _floor_of(part, cuts) -> tuple[float, float]:
    errs, cut, frame = [], None, []
    for sim, m in cuts:
        errs.append(sim.cut.error)
        cut = sim.probed if cut is None else cut & sim.probed
        truth = sim.cut.error_at(np.column_stack([m.u, m.v]))
        f = frame_error_field(part, m, truth)
        noise = m.decomposition.sigma**2 * 6 / f.size
        frame.append(max(float(np.mean(f**2)) - noise, 0.0))
    runs = len(cuts)
    E = np.array(errs)[:, cut]
    d = (E - E.mean(axis=0)) * np.sqrt(runs / (runs - 1))
    return float(np.sqrt(np.mean(d**2))), float(np.sqrt(np.mean(frame)))


def closed_loop(
    part: Part,
    cell: Cell,
    world: World,
    iterations: int = 3,
    *,
    floor_runs: int = 4,
    max_patches: int = COMPENSATION_PATCHES,
    progress=None,
    program_fn=None,
    model=None,
) -> LoopResult:
    """Run the loop: the nominal cut, then up to ``iterations`` compensated ones; it stops
    early when a compensated cut measures worse than the one before, or when both
    frame-free tests (:func:`frame_free_tests`) find nothing systematic in it and
    ``GAIN_ERROR`` of the last correction (RMS at the points) is below the measurement's
    random sigma. ``floor_runs`` repeat cuts of the first program give the floor and the
    cut's noise (:func:`shared_noise`, :func:`repeat_scale`); below 2 they are skipped, the
    floor is then NaN and the tests take the stated noise only. The systematic
    field that is mirrored has at most ``max_patches`` patches (see
    :data:`COMPENSATION_PATCHES`). ``progress`` (callable taking a message) reports each
    stage. ``program_fn`` (RobotProgram -> RobotProgram) replaces the nominal program
    before the first cut, e.g. by its ILC-corrected one
    (:func:`compensation.ilc_run.corrected_program`); the compensated programs are built
    from their paths as before, so it acts on the first cut and the floor only.

    ``model`` (a :class:`compensation.model.Model`, its "fit" parameters at their starting
    values) makes each compensation model-based: the mirrored field is divided by the
    model's gain, its change of error per change of envelope about the path that was cut
    (:func:`compensation.mirror.compensate_with_response`). Without it the field is
    mirrored as measured. A model's ``PathRepeatability`` enters the frame-free tests as
    noise (:func:`frame_free_tests`). Either way the field's rigid-motion part passes a
    Kalman filter first (:func:`rigid_filter`): after the first compensation, what is
    left of it is mostly one part's frame error and wander, which should not be mirrored
    into the next part whole."""
    say = progress or (lambda _msg: None)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    ik0 = solve_path(cell, nominal.cl.tip, nominal.cl.axis)

    # A path's program and a program's model prediction are each made once: the path that
    # was cut is asked about again by the next compensation (the objects are kept with
    # their ids, so an id is not reused while its entry lives).
    programs: dict = {}
    predictions: dict = {}

    def program_of(path):
        if id(path) not in programs:
            phi, q0 = same_configuration(nominal.cl, ik0, path.cl)
            ik = solve_path(cell, path.cl.tip, path.cl.axis, phi=phi, q0=q0)
            programs[id(path)] = (path, build_program(cell, path.cl, ik))
        return programs[id(path)][1]

    response = None
    if model is not None:
        from compensation.diagnose import predict
        from compensation.model import build_effects

        effects = build_effects(model, part, cell)

        def prediction(prog):
            if id(prog) not in predictions:
                predictions[id(prog)] = (prog, predict(part, prog, effects))
            return predictions[id(prog)][1]

        def response(path):
            cut = prediction(program_of(path)).cut
            return lambda u, v: cut.error_at(np.column_stack([u, v]))

    program = build_program(cell, nominal.cl, ik0)
    programs[id(nominal)] = (nominal, program)
    if program_fn is not None:
        say("corrected program")
        program = program_fn(program)
    # The cut's noise runs on its clock: the first program's times serve every cut. The
    # model's execution when there is one (its wander is stated on it), else the rigid
    # arm's, which only the repeat cuts' shared noise needs.
    noise = None
    if model is not None:
        noise = CutNoise(prediction(program).execution, model.path_noise)
    elif floor_runs >= 2:
        noise = CutNoise(execute(program, part, []))
    rms_machining = rms_frame = np.nan
    scale, scale_dof, shared, shared_info = 1.0, 0, None, {}
    if floor_runs >= 2:
        say("non-repeatable floor")
        cuts = _repeat_cuts(part, cell, world, program, floor_runs, 10_000)
        rms_machining, rms_frame = _floor_of(part, cuts)
        # The floor's parts are repeat cuts: they show the noise shared along the rulings
        # and, beyond what is stated, the spread of the rigid parts (the noise scale).
        repeats = [m for _, m in cuts]
        shared, shared_info = shared_noise(part, repeats, noise)
        noise = replace(noise, shared=shared)
        scale, scale_dof = repeat_scale(part, repeats, noise)
    path, its, prior, applied = nominal, [], None, np.inf
    for k in range(iterations + 1):
        say(f"iteration {k}: cut and probe")
        sim = simulate(part, cell, world, program, seed=world.seed + k)
        m = measure(part, sim.points, max_patches=max_patches)
        st = sim.error_stats()
        its.append(
            Iteration(
                k,
                st["mean_abs_mm"],
                st["max_abs_mm"],
                st["rms_mm"],
                float(np.abs(m.error[m.valid]).mean()),
                float(np.abs(m.error[m.valid]).max()),
                _systematic_z(m),
                m.decomposition.patches,
                sim.cut.error_at(FEATURE_POINTS),
                m,
                (),
                *frame_free_tests(part, m, noise, scale),
            )
        )
        if k == iterations:
            break
        if k >= 1 and its[-1].measured_mean_abs > its[-2].measured_mean_abs:
            # Compensating again would add a field fitted mostly to what does not repeat.
            say(f"iteration {k}: the measured error rose, the loop stops")
            its[-1] = _with_warnings(its[-1], ("the measured error rose: the loop stops",))
            break
        quiet = max(its[-1].moran_z_frame, its[-1].rigid_z) < Z_CRIT
        if k >= 1 and quiet and GAIN_ERROR * applied < m.decomposition.sigma:
            # Nothing systematic is left to mirror: another cut would only mirror this
            # part's noise into the next (on the blade the third compensation did, and the
            # frame-out Z went from 0.14 to 3.12). But a test that finds nothing cannot rule
            # out what the last correction's gain error may have left when that is larger
            # than the noise: after the plain mirror's first correction on the cylinder
            # section an offset of 20 um was left, against 8.9 um of uncertainty the datum
            # frame puts into the mean.
            say(f"iteration {k}: no systematic error left, the loop stops")
            its[-1] = _with_warnings(its[-1], ("no systematic error left: the loop stops",))
            break
        say(f"iteration {k}: compensate")
        ok = m.valid
        region = ((m.u[ok].min(), m.u[ok].max()), (m.v[ok].min(), m.v[ok].max()))
        field, prior, share = rigid_filter(
            part, m, m.decomposition.field, prior, noise, scale=scale
        )
        # RMS (mm) of the correction mirrored, at the measured points.
        applied = float(np.sqrt(np.mean(np.asarray(field(m.u[ok], m.v[ok]), float) ** 2)))
        its[-1] = replace(its[-1], rigid_share=share)
        # Each cut's field moves the envelope of the path that was cut (see compensate_path).
        if response is None:
            comp = compensate_path(part, field, path, region=region)
        else:
            say(f"iteration {k}: model-based compensation")
            mc = compensate_with_response(part, field, path, response, region=region)
            comp = mc.compensated
            its[-1] = replace(its[-1], model_gain=mc.gain)
        its[-1] = _with_warnings(its[-1], comp.warnings)
        path = comp.path
        program = program_of(path)
    last = its[-1].measurement
    s, n = last.decomposition.sigma, int(last.valid.sum())
    p = last.decomposition.history[-1].rank
    rms = float(np.sqrt(rms_machining**2 + rms_frame**2 + s**2 * p / n))
    floor = float(np.sqrt(2 / np.pi) * rms)
    parts = {
        "machining_rms_mm": rms_machining,
        "frame_rms_mm": rms_frame,
        "estimation_rms_mm": float(s * np.sqrt(p / n)),
        "random_sigma_mm": s,
        "coefficients": p,
        "points": n,
        "repeat_scale": scale,
        "repeat_scale_dof": scale_dof,
        "shared_sigma_mm": float(shared[0]) if shared else None,
        "shared_corr_time_s": float(shared[1]) if shared else None,
        **{f"shared_{k}": v for k, v in shared_info.items()},
    }
    return LoopResult(part, tuple(its), floor, parts)


def same_configuration(ref_cl, ref_ik, cl) -> tuple[np.ndarray, np.ndarray]:
    """(phi (k,), q0 (n,)) for the CL poses ``cl`` that keep the arm as it was on the
    reference path: its rotation about the tool axis at the same fraction of the path
    length, and its first joint angles as the start. A compensated path moves the tool by
    tenths of a millimetre; cut in another configuration, the robot's repeatable errors
    would change and the compensation would no longer fit them."""

    def frac(c):
        return c.s / max(float(c.s[-1]), 1e-12)

    phi = np.interp(frac(cl), frac(ref_cl), np.unwrap(ref_ik.phi))
    return phi, ref_ik.q[0]


def _with_warnings(it: Iteration, found: tuple[str, ...]) -> Iteration:
    return replace(it, warnings=found)


def _loop_png(res: LoopResult) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    k = [it.index for it in res.iterations]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(k, [it.mean_abs * 1000 for it in res.iterations], "o-", label="mean |e| (truth)")
    ax.plot(k, [it.max_abs * 1000 for it in res.iterations], "s-", label="max |e| (truth)")
    ax.plot(
        k,
        [it.measured_mean_abs * 1000 for it in res.iterations],
        "x--",
        label="mean |e| (measured)",
    )
    if np.isfinite(res.floor):
        ax.axhline(res.floor * 1000, color="k", ls=":", label="non-repeatable floor")
    ax.set_yscale("log")
    ax.set_xlabel("iteration (0 = nominal path)")
    ax.set_ylabel("error (um)")
    ax.set_xticks(k)
    ax.legend()
    ax.set_title(f"Closed loop on {res.part.name}")
    fig.tight_layout()
    return png_bytes(fig)


def write_loop(res: LoopResult, out_dir) -> list:
    """loop.md (the report), loop.csv (one row per iteration), feature_points.csv (the
    paper's 15 points, first and last cut, change in %), loop.json and loop.png, each
    atomically."""
    import json
    from pathlib import Path

    from cam import atomic

    out = Path(out_dir)
    rows = res.table()
    keys = list(rows[0])
    cells = [["" if r[k] is None else f"{r[k]}" for k in keys] for r in rows]
    csv = "\n".join([",".join(keys)] + [",".join(c) for c in cells])
    first, last = res.iterations[0].features, res.iterations[-1].features
    feat = ["u,v,before_mm,after_mm,improvement_pct"] + [
        f"{u:g},{v:g},{b:.6f},{a:.6f},{100 * (1 - abs(a) / max(abs(b), 1e-12)):.1f}"
        for (u, v), b, a in zip(FEATURE_POINTS, first, last, strict=True)
    ]
    summary = {
        "part": res.part.name,
        "iterations": rows,
        "floor_mm": res.floor if np.isfinite(res.floor) else None,
        "floor_parts": {
            k: (None if isinstance(v, float) and not np.isfinite(v) else v)
            for k, v in res.floor_parts.items()
        },
        "warnings": {it.index: list(it.warnings) for it in res.iterations if it.warnings},
    }
    from compensation.report import write_loop_report

    return [
        write_loop_report(out, res),
        atomic.write_text(out / "loop.csv", csv + "\n"),
        atomic.write_text(out / "feature_points.csv", "\n".join(feat) + "\n"),
        atomic.write_text(out / "loop.json", json.dumps(summary, indent=2) + "\n"),
        atomic.write_bytes(out / "loop.png", _loop_png(res)),
    ]
