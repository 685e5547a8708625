"""What does not repeat from one cut to the next, at the measured points: the cut's noise
(:class:`CutNoise`), the rigid-motion signatures and the noise covariance of a
measurement's rigid part (:func:`rigid_part`), and what repeat cuts of one program show
beyond it (:func:`shared_noise`, :func:`repeat_scale`).

Units mm, s, rad; part frame. The reasoning and the experiments behind these estimates:
docs/methods/closed-loop.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cam.part import Part
from metrology.report import Measurement

__all__ = [
    "SHARED_TAUS",
    "CutNoise",
    "noise_terms",
    "repeat_scale",
    "rigid_part",
    "rigid_rows",
    "shared_noise",
]

# Correlation times (s) tried for the noise shared along the rulings: from much less than
# one sample row's cutting time to more than the whole cut of a small part.
SHARED_TAUS = tuple(np.geomspace(0.02, 5.0, 13))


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


def rigid_rows(part: Part, m: Measurement) -> np.ndarray:
    """(k, 6) the rigid-motion signatures [n, c x n] at the k valid ball centres c."""
    ok = m.valid
    n = part.surface.normals(m.u[ok], m.v[ok])
    return np.column_stack([n, np.cross(m.centres[ok], n)])


def noise_terms(part: Part, m: Measurement, noise: CutNoise | None = None, scale: float = 1.0):
    """(rows (k, 6), white sigma mm, cut noise factor P (k, r) or None, frame covariance
    (6, 6)) of the k valid points of ``m``: the rigid-motion signatures [n, c x n] of the
    ball centres c, and the noise of the measured errors (the datum frame's, the cut's
    ``noise`` and the white noise), its covariance times ``scale``."""
    from compensation.diagnose import datum_frame_covariance, white_sigma

    rows = rigid_rows(part, m)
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
    rows, sigma, P, cov = noise_terms(part, m, noise, scale)
    pinv = np.linalg.pinv(rows)
    A = pinv * sigma
    R = cov + A @ A.T
    if P is not None:
        B = pinv @ P
        R = R + B @ B.T
    return pinv @ m.error[m.valid], R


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
    are measured (datum points) or stated (the model), so they are not refitted. Beyond
    ``max_points`` common points an evenly spaced subset is used (the likelihood is
    dense). info: white sigma, log-likelihood gain over c = 0, points and contrasts used,
    and whether the search converged (with its message)."""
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
        rows = rigid_rows(part, mk)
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
    found; what else the cut adds only the rigid parts' spread shows. Never below 1: the
    stated terms are measured."""
    parts = [rigid_part(part, m, noise) for m in measurements]
    k = len(parts)
    if k < 2:
        return 1.0, 0
    r = np.array([p[0] for p in parts])
    R = np.mean([p[1] for p in parts], axis=0)
    d = r - r.mean(axis=0)
    q = float(np.sum(d * np.linalg.solve(R, d.T).T))
    return max(1.0, q / (6 * (k - 1))), 6 * (k - 1)
