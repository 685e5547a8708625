"""The Kalman filter on the rigid-motion part of a measured field (:func:`rigid_filter`),
so that a loop does not mirror each part's noise into the next one.

Rigid motions theta = (v mm, w rad) (6,) of the part frame; covariances (6, 6) in those
coordinates. Why the filter and its gain-error term are as they are:
docs/methods/closed-loop.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cam.part import Part
from compensation.sim.noise import CutNoise, rigid_part, rigid_rows
from metrology.report import Measurement

__all__ = ["GAIN_ERROR", "RigidPrior", "gain_scale", "rigid_filter", "rigid_signature"]

# Relative error of an applied correction: the share of it the next cut may not follow
# (the model's gain or the plain mirror's assumption of 1 are not known better).
GAIN_ERROR = 0.1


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
    """One Kalman step on the rigid-motion part of the systematic field ``field``
    (callable on (u, v), mm) of the measurement ``m``.

    The field's rigid part r = X^+ f (X the six signatures at the measured points) is the
    part's rigid error plus what does not repeat: the measured frame's error (its
    covariance from the datum points), the cut's noise (``noise``) and the white noise,
    with covariance R (:func:`compensation.sim.noise.rigid_part`, times ``scale``, the
    noise covariance's factor from repeat cuts). ``prior`` is the covariance of the rigid
    error left by the compensations so far (None before the first: everything measured is
    mirrored). The gain K = P (P + R)^-1 mirrors K r; the rest is taken out of the field.
    P is the prior's known part plus its gain part scaled by :func:`gain_scale`. The error
    left has the known covariance (I - K) P (R after the first) and the gain part
    ``gain_error``^2 times ((K r)(K r)^T + (K r)^T R^-1 (K r) / 6 R) for the share of the
    applied correction the cut does not follow: along it, and as large again in every
    direction of the noise, since the cut's gain varies over the part.
    Returns (field less (I - K) r, posterior :class:`RigidPrior`, trace share of K)."""
    ok = m.valid
    R = rigid_part(part, m, noise, scale)[1]
    r = np.linalg.pinv(rigid_rows(part, m)) @ np.asarray(field(m.u[ok], m.v[ok]), float)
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
