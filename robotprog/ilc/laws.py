"""The arm-side, force-measurement and ELS updates, and Cartesian errors taken to the joints."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse
import scipy.sparse.linalg

from robotprog.ilc._common import TFMatrix, as2d, restore
from robotprog.ilc.filters import (
    StableInverse,
    apply_inverse,
    apply_tf_matrix,
)

__all__ = [
    "arm_side_update",
    "cartesian_to_joint",
    "els_correction",
    "els_update",
    "force_measurement_error",
]


def arm_side_update(
    u,
    e,
    inverses: Sequence[StableInverse],
    q: Callable[[np.ndarray], np.ndarray] | None = None,
    g_k: TFMatrix | None = None,
    g_m: TFMatrix | None = None,
) -> np.ndarray:
    """Arm-side measurement ILC: u+ = Q(u + L~ (I - G_K G_M) e), per Cartesian axis.

    The milling system is y_n = G_R (r + u) + G_K f with f = G_M y_n, so the plant from u
    to the arm-side position is (I - G_K G_M)^-1 G_R; instead of inverting it whole the
    update inverts only the controlled robot G_R (``inverses``, one per axis, from
    :func:`stable_inverse`) and applies the process loop (I - G_K G_M) forward.

    u : (N, m) current reference correction, mm; e : (N, m) = r - y_n measured arm-side
    error, mm; q : Q filter (e.g. :class:`ZeroPhaseLowpass`) or None; g_k : compliance
    {(i, j): (b, a)}, N -> mm (diagonal per axis: :func:`tf_diagonal`); g_m : process
    force model {(i, j): (b, a)}, mm -> N (the milling paper's force in X comes from the
    velocity in Z and vice versa: off-diagonal entries). Returns u+ (N, m).
    """
    u2, was_1d = as2d(u)
    e2, _ = as2d(e)
    if len(inverses) != e2.shape[1]:
        raise ValueError(f"one inverse per axis: got {len(inverses)} for {e2.shape[1]} axes")
    v = e2
    if g_k is not None and g_m is not None:
        v = e2 - apply_tf_matrix(g_k, apply_tf_matrix(g_m, e2))
    step = np.column_stack([apply_inverse(inv, v[:, i]) for i, inv in enumerate(inverses)])
    out = u2 + step
    if q is not None:
        out = q(out)
    return restore(out, was_1d)


def force_measurement_error(r, y_r, f, g_k: TFMatrix) -> np.ndarray:
    """Error estimate of the force-measurement ILC, e = r - y_r - G_K f.

    r : (N, m) reference, mm; y_r : (N, m) position from the joint resolvers through the
    nominal kinematics, mm; f : (N, m) measured force, N; g_k : compliance, N -> mm. The
    estimate of the arm-side position y_r + G_K f holds no information on an arm-side
    error that neither the resolvers nor the force sensor see (a kinematic offset), so the
    update (:func:`arm_side_update` on this error) leaves such an offset in place.
    """
    r2, was_1d = as2d(r)
    return restore(r2 - as2d(y_r)[0] - as2d(apply_tf_matrix(g_k, f))[0], was_1d)


def els_correction(e, g, h: float = 1000.0) -> np.ndarray:
    """ELS step of the path-accuracy paper: the change of the joint correction for one
    iteration, per joint.

    The paper estimates the sample-to-sample increments dq of the correction change,
    dq = (h I + Psi_w' Psi_w)^-1 Psi_w' e, with Psi_w the lower-triangular Toeplitz matrix
    of the step response w(k) = sum_{j<=k} g(j); this returns delta = cumsum(dq). As
    Psi_w = G S (G the FIR Toeplitz, S the running sum), the same problem reads
    min |e - G delta|^2 + h |D delta|^2 with D = S^-1 the first difference, a banded
    system solved by banded Cholesky in O(N m_g^2) without any N x N matrix (so keep m_g to
    the samples where g matters). h penalises per-sample increments: it is not normalised
    by N or the sampling rate (the paper: 1 ms samples).

    e : (N,) or (N, k) joint error q_d - q, rad; g : impulse response (m_g,) in the
    lfilter(g, [1]) convention (g[0] at lag 0, leading zeros = delay), or (k, m_g) one per
    joint; h : regularisation (paper: 1000). Returns delta, e's shape, rad.
    """
    e2, was_1d = as2d(e)
    N, k = e2.shape
    g2 = np.atleast_2d(np.asarray(g, float))
    if g2.shape[0] == 1 and k > 1:
        g2 = np.repeat(g2, k, axis=0)
    if g2.shape[0] != k:
        raise ValueError(f"one impulse response per joint: got {g2.shape[0]} for {k}")
    if h <= 0:
        raise ValueError("h must be positive")
    out = np.empty_like(e2)
    for j in range(k):  # per joint: one banded solve each
        gj = g2[j, : min(g2.shape[1], N)]
        mg = len(gj)
        ab = np.zeros((mg if mg > 1 else 2, N))
        idx = np.arange(N)
        for d in range(mg):  # (G'G)[i, i+d] = sum_{t <= N-1-i-d} g[t] g[t+d]
            c = np.cumsum(gj[: mg - d] * gj[d:])
            last = np.minimum(mg - 1 - d, N - 1 - idx[: N - d] - d)
            ab[d, : N - d] = c[last]
        ab[0] += h * np.r_[np.full(N - 1, 2.0), 1.0]  # h D'D: 2 on the diagonal (1 last)
        ab[1, : N - 1] -= h
        rhs = scipy.signal.lfilter(gj[::-1], [1.0], np.r_[e2[:, j], np.zeros(mg - 1)])
        rhs = rhs[mg - 1 :]  # G' e: correlation of e with g
        out[:, j] = scipy.linalg.solveh_banded(ab, rhs, lower=True, check_finite=False)
    return restore(out, was_1d)


def els_update(correction, e, g, h: float = 1000.0) -> np.ndarray:
    """q_cor+ = q_cor + delta with delta from :func:`els_correction` (same shapes, rad)."""
    return np.asarray(correction, float) + els_correction(e, g, h)


def cartesian_to_joint(jacobians, e_x, rcond: float = 1e-9) -> np.ndarray:
    """Joint errors (N, 6) from Cartesian errors through the inverse Jacobian per sample.

    jacobians : (N, 6, 6) mapping joint rates (rad) to the twist (mm, rad) in which e_x is
    given; e_x : (N, 6) (translation mm, rotation rad). Raises ValueError naming the first
    sample whose Jacobian is singular (reciprocal condition number below rcond)."""
    J = np.asarray(jacobians, float)
    ex = np.asarray(e_x, float)
    if J.ndim != 3 or J.shape[1] != J.shape[2] or ex.shape != J.shape[:2]:
        raise ValueError(f"need (N, 6, 6) Jacobians and (N, 6) errors, got {J.shape}, {ex.shape}")
    s = np.linalg.svd(J, compute_uv=False)
    bad = np.flatnonzero(s[:, -1] <= rcond * s[:, 0])
    if bad.size:
        raise ValueError(f"singular Jacobian at sample {bad[0]} (and {bad.size - 1} more)")
    return np.linalg.solve(J, ex[..., None])[..., 0]
