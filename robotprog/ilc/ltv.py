"""Linear time-varying models along the path: state space and ARX, local models
interpolated by path distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse
import scipy.sparse.linalg

from robotprog.ilc._common import read_only

__all__ = [
    "LTVARX",
    "LTVStateSpace",
    "arx_from_tf",
    "hat_weights",
    "interpolate_arx",
    "interpolate_state_space",
    "lower_band",
    "path_distance",
    "upper_band",
]


@dataclass(frozen=True, eq=False)
class LTVStateSpace:
    """x[t+1] = A[t] x[t] + B[t] u[t], y[t] = C[t] x[t] + D[t] u[t], x[0] = 0.

    A (N, n, n), B (N, n, m), C (N, p, n), D (N, p, m); units those of the signals."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def __post_init__(self) -> None:
        for name in "ABCD":
            object.__setattr__(self, name, read_only(getattr(self, name)))
        N, n, m, p = self.N, self.n, self.m, self.p
        shapes = {"A": (N, n, n), "B": (N, n, m), "C": (N, p, n), "D": (N, p, m)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must be {shape}, got {getattr(self, name).shape}")

    @classmethod
    def lti(cls, A, B, C, D, N: int) -> LTVStateSpace:
        """A time-invariant model repeated over N samples."""
        return cls(*(np.broadcast_to(np.atleast_2d(M), (N, *np.atleast_2d(M).shape))
                     for M in (A, B, C, D)))  # fmt: skip

    N = property(lambda self: self.A.shape[0])
    n = property(lambda self: self.A.shape[1])
    m = property(lambda self: self.B.shape[2])
    p = property(lambda self: self.C.shape[1])

    def simulate(self, u) -> np.ndarray:
        """y = G u for u (N, m) (or (N, m, k): k signals at once); zero initial state."""
        u = np.asarray(u, float)
        x = np.zeros((self.n, *u.shape[2:]))
        y = np.empty((self.N, self.p, *u.shape[2:]))
        A, B, C, D = self.A, self.B, self.C, self.D
        for i in range(self.N):  # inherently recursive
            y[i] = C[i] @ x + D[i] @ u[i]
            x = A[i] @ x + B[i] @ u[i]
        return y

    def adjoint(self, y) -> np.ndarray:
        """G' y for y (N, p) (or (N, p, k)): the adjoint system run backwards in time."""
        y = np.asarray(y, float)
        lam = np.zeros((self.n, *y.shape[2:]))
        out = np.empty((self.N, self.m, *y.shape[2:]))
        A, B, C, D = self.A, self.B, self.C, self.D
        for i in range(self.N - 1, -1, -1):
            out[i] = B[i].T @ lam + D[i].T @ y[i]
            lam = A[i].T @ lam + C[i].T @ y[i]
        return out

    def lifted(self) -> np.ndarray:
        """Dense lifted matrix (N p, N m) of G (small N only)."""
        N, m = self.N, self.m
        eye = np.eye(N * m).reshape(N, m, N * m)
        return self.simulate(eye).reshape(N * self.p, N * m)


@dataclass(frozen=True, eq=False)
class LTVARX:
    """Time-varying ARX model sum_k a[t, k] y[t-k] = sum_k b[t, k] u[t-k], zero past.

    a : (N, na + 1, p, p) with a[:, 0] = I; b : (N, nb + 1, p, m), lag 0 first (leading
    zero lags = delay). The SISO (b, a) convention per sample, with matrix coefficients
    for several outputs (the elastic-robot paper's matrices A~, B~)."""

    a: np.ndarray
    b: np.ndarray

    def __post_init__(self) -> None:
        a, b = read_only(self.a), read_only(self.b)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        if a.ndim != 4 or b.ndim != 4 or a.shape[0] != b.shape[0]:
            raise ValueError("a must be (N, na+1, p, p) and b (N, nb+1, p, m)")
        if a.shape[2] != a.shape[3] or b.shape[2] != a.shape[2]:
            raise ValueError("a must be (N, na+1, p, p) and b (N, nb+1, p, m)")
        if not np.allclose(a[:, 0], np.eye(a.shape[2])):
            raise ValueError("a[:, 0] must be the identity (monic)")

    N = property(lambda self: self.a.shape[0])
    p = property(lambda self: self.a.shape[2])
    m = property(lambda self: self.b.shape[3])

    def _lifted_sparse(self, coef: np.ndarray, cols: int) -> scipy.sparse.csr_matrix:
        N, p = self.N, self.p
        rows_l, cols_l, data_l = [], [], []
        r = np.arange(p)[:, None]
        c = np.arange(cols)[None, :]
        for k in range(coef.shape[1]):
            i = np.arange(k, N)[:, None, None]
            rows_l.append(np.broadcast_to(i * p + r, (N - k, p, cols)).ravel())
            cols_l.append(np.broadcast_to((i - k) * cols + c, (N - k, p, cols)).ravel())
            data_l.append(coef[k:, k].ravel())
        data, rows, cols_ = (np.concatenate(v) for v in (data_l, rows_l, cols_l))
        keep = data != 0
        return scipy.sparse.csr_matrix(
            (data[keep], (rows[keep], cols_[keep])), shape=(N * p, N * cols)
        )

    @cached_property
    def _A_lift(self) -> scipy.sparse.csr_matrix:
        return self._lifted_sparse(self.a, self.p)

    @cached_property
    def _B_lift(self) -> scipy.sparse.csr_matrix:
        return self._lifted_sparse(self.b, self.m)

    @cached_property
    def _a_banded(self) -> tuple[np.ndarray, int]:
        """Lifted a as lower-banded storage for scipy.linalg.solve_banded."""
        return lower_band(self._A_lift)

    @cached_property
    def _at_banded(self) -> tuple[np.ndarray, int]:
        return upper_band(self._A_lift.T.tocsr())

    def simulate(self, u) -> np.ndarray:
        """y = G u (N, p) for u (N, m) (or (N, m, k)); a banded triangular solve."""
        u = np.asarray(u, float)
        rhs = self._B_lift @ u.reshape(self.N * self.m, -1)
        ab, kl = self._a_banded
        y = scipy.linalg.solve_banded((kl, 0), ab, rhs, check_finite=False)
        return y.reshape(self.N, self.p, *u.shape[2:])

    def adjoint(self, y) -> np.ndarray:
        """G' y (N, m) for y (N, p) (or (N, p, k))."""
        y = np.asarray(y, float)
        ab, ku = self._at_banded
        t = scipy.linalg.solve_banded((0, ku), ab, y.reshape(self.N * self.p, -1),
                                      check_finite=False)  # fmt: skip
        return (self._B_lift.T @ t).reshape(self.N, self.m, *y.shape[2:])

    def lifted(self) -> np.ndarray:
        """Dense lifted matrix (N p, N m) of G (small N only)."""
        return self.simulate(np.eye(self.N * self.m).reshape(self.N, self.m, -1)).reshape(
            self.N * self.p, -1
        )

    def to_state_space(self) -> LTVStateSpace:
        """Exact per-sample state-space form with the past outputs and inputs as state,
        x[t] = (y[t-1], ..., y[t-na], u[t-1], ..., u[t-nb]): it holds for coefficients that
        change every sample (a canonical form would not), n = na p + nb m."""
        N, p, m = self.N, self.p, self.m
        na, nb = self.a.shape[1] - 1, self.b.shape[1] - 1
        n = na * p + nb * m
        C = np.concatenate(
            [-self.a[:, 1:].transpose(0, 2, 1, 3).reshape(N, p, na * p),
             self.b[:, 1:].transpose(0, 2, 1, 3).reshape(N, p, nb * m)], axis=2,
        )  # fmt: skip
        D = self.b[:, 0].copy()
        A = np.zeros((N, n, n))
        B = np.zeros((N, n, m))
        if na:
            A[:, :p] = C
            B[:, :p] = D
            A[:, p : na * p, : (na - 1) * p] = np.eye((na - 1) * p)
        if nb:
            o = na * p
            B[:, o : o + m] = np.eye(m)
            A[:, o + m :, o : o + (nb - 1) * m] = np.eye((nb - 1) * m)
        return LTVStateSpace(A, B, C, D)


def lower_band(M) -> tuple[np.ndarray, int]:
    M = M.tocoo()
    kl = int((M.row - M.col).max(initial=0))
    ab = np.zeros((kl + 1, M.shape[1]))
    ab[M.row - M.col, M.col] = M.data
    return ab, kl


def upper_band(M) -> tuple[np.ndarray, int]:
    M = M.tocoo()
    ku = int((M.col - M.row).max(initial=0))
    ab = np.zeros((ku + 1, M.shape[1]))
    ab[ku + M.row - M.col, M.col] = M.data
    return ab, ku


def arx_from_tf(b, a, N: int) -> LTVARX:
    """A SISO (b, a) model (powers of z^-1, a[0] = 1) as a constant LTVARX over N samples."""
    a0 = float(np.asarray(a, float)[0])
    a, b = np.asarray(a, float) / a0, np.asarray(b, float) / a0
    return LTVARX(
        np.broadcast_to(a[None, :, None, None], (N, len(a), 1, 1)),
        np.broadcast_to(b[None, :, None, None], (N, len(b), 1, 1)),
    )


def path_distance(points) -> np.ndarray:
    """Cumulative distance along a sampled path (N, k) (mm for positions), starting at 0."""
    P = np.asarray(points, float)
    P = P[:, None] if P.ndim == 1 else P
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def hat_weights(distance, n_models: int) -> np.ndarray:
    """Interpolation weights p[t, j] (N, n_models) of n_models local models placed evenly
    along the path: hat functions of s = d[t] / D, D = d[-1] / (n_models - 1) (the
    elastic-robot paper's eq. 17); model j is exact at s = j and the weights sum to 1."""
    d = np.asarray(distance, float)
    if n_models == 1:
        return np.ones((d.size, 1))
    span = d[-1] - d[0]
    if span <= 0:
        raise ValueError("the distance along the path must increase")
    s = (d - d[0]) / (span / (n_models - 1))
    return np.clip(1.0 - np.abs(s[:, None] - np.arange(n_models)[None, :]), 0.0, None)


def _arx_arrays(model) -> tuple[np.ndarray, np.ndarray]:
    """A local model as (a (na+1, p, p), b (nb+1, p, m)) from a SISO (b, a) pair or from
    matrix-coefficient arrays (a, b)."""
    first, second = (np.asarray(x, float) for x in model)
    if first.ndim == 1:  # SISO (b, a)
        b, a = first, second
        return a[:, None, None] / a[0], b[:, None, None] / a[0]
    return first, second


def interpolate_arx(local_models: Sequence, weights) -> LTVARX:
    """LTV ARX model whose coefficients are the hat-weighted sums of N_m local models.

    local_models : N_m SISO ``(b, a)`` pairs, or matrix-coefficient pairs ``(a, b)`` with a
    (na+1, p, p) monic, b (nb+1, p, m) (orders may differ: they are zero-padded);
    weights : (N, N_m), e.g. :func:`hat_weights`. Coefficients, not outputs, are
    interpolated (the elastic-robot paper's eq. 16), so every sample is a proper ARX."""
    arrays = [_arx_arrays(mdl) for mdl in local_models]
    w = np.asarray(weights, float)
    if w.shape[1] != len(arrays):
        raise ValueError(f"{len(arrays)} models but weights for {w.shape[1]}")
    na = max(a.shape[0] for a, _ in arrays)
    nb = max(b.shape[0] for _, b in arrays)
    A = np.stack([np.pad(a, ((0, na - a.shape[0]), (0, 0), (0, 0))) for a, _ in arrays])
    B = np.stack([np.pad(b, ((0, nb - b.shape[0]), (0, 0), (0, 0))) for _, b in arrays])
    return LTVARX(np.einsum("tj,jkpq->tkpq", w, A), np.einsum("tj,jkpm->tkpm", w, B))


def interpolate_state_space(local_models: Sequence[Sequence], weights) -> LTVStateSpace:
    """LTV state space whose matrices are the hat-weighted sums of local (A, B, C, D).

    Interpolating matrices is only meaningful when the local models share one realisation
    (same state coordinates, e.g. all in the same canonical form); for identified ARX
    models interpolate the coefficients (:func:`interpolate_arx`) and convert."""
    w = np.asarray(weights, float)
    mats = [np.stack([np.atleast_2d(np.asarray(M[k], float)) for M in local_models])
            for k in range(4)]  # fmt: skip
    return LTVStateSpace(*(np.einsum("tj,j...->t...", w, M) for M in mats))
