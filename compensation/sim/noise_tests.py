"""Is anything systematic left in a measured part? The plain test (:func:`systematic_z`)
and the frame-free tests (:func:`frame_free_tests`), which take the datum frame's error and
the cut's noise out of the test, as the diagnosis does.

Units mm; part frame. Why the frame is taken out and the cut's noise counted:
docs/methods/closed-loop.md.
"""

from __future__ import annotations

import numpy as np

from cam.part import Part
from compensation.sim.noise import CutNoise, noise_terms
from metrology.moran import inverse_distance_weights, moran_residuals
from metrology.report import Measurement

__all__ = ["frame_free_tests", "systematic_z"]


def systematic_z(m: Measurement) -> float:
    """Corrected Moran Z of the measured errors about their mean (design: a constant)."""
    e = m.error[m.valid]
    w = inverse_distance_weights(m.feet[m.valid])
    return float(moran_residuals(e - e.mean(), w, np.ones((e.size, 1))).z)


def frame_free_tests(
    part: Part, m: Measurement, noise: CutNoise | None = None, scale: float = 1.0
) -> tuple[float, float]:
    """(Moran Z, rigid z) of the measured errors with the datum frame's error taken out of
    the test, as the diagnosis takes it (:mod:`compensation.diagnose`): the residual-
    corrected Moran Z with the constant and the six rigid-motion signatures of the frame
    projected out, and the errors' part along a constant and those signatures against
    what the noise explains (the frame's covariance from the datum points' noise, the
    cut's, the white noise), as a one-sided z (:func:`_rigid_offset_z`).

    ``noise``: the cut's own noise (:class:`~compensation.sim.noise.CutNoise`), the path
    wander a model states and the error shared along the rulings that repeat cuts show;
    noise too, not error left to compensate, and correlated. It enters both tests'
    covariance as the wander does in the diagnosis
    (:func:`compensation.diagnose.wander_noise`).

    ``scale`` multiplies the whole noise covariance: the repeat cuts' measured spread
    against it (:func:`compensation.sim.noise.repeat_scale`)."""
    from compensation.diagnose import moran_z, noise_covariance

    rows, sigma, P, cov = noise_terms(part, m, noise, scale)
    e = m.error[m.valid]
    cov_e = noise_covariance(sigma, rows, cov, P)
    z = moran_z(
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
    is in the test: a uniform offset is error left too, and neither Moran test sees it."""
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
