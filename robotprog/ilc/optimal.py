"""Norm-optimal ILC on a time-varying model (Riccati recursion or banded solve, never
lifted matrices) and its monotone-convergence check.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse
import scipy.sparse.linalg

from robotprog.ilc._common import as2d, bmm, restore, time_weights
from robotprog.ilc.filters import ZeroPhaseLowpass
from robotprog.ilc.ltv import LTVARX, LTVStateSpace, lower_band

__all__ = ["ConvergenceCheck", "NormOptimalILC", "convergence_factor", "norm_optimal"]


def _tv_fir(coef: np.ndarray, x: np.ndarray) -> np.ndarray:
    """y[t] = sum_k coef[t, k] x[t - k] (zero past) for coef (N, K), x (N, c)."""
    y = coef[:, :1] * x
    for k in range(1, coef.shape[1]):
        y[k:] += coef[k:, k : k + 1] * x[:-k]
    return y


def _tv_fir_adjoint(coef: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Transpose of :func:`_tv_fir`: x[t] = sum_k coef[t + k, k] y[t + k]."""
    x = coef[:, :1] * y
    for k in range(1, coef.shape[1]):
        x[:-k] += coef[k:, k : k + 1] * y[k:]
    return x


def _gram_bands(coef: np.ndarray, inv_weight: np.ndarray, kd: int) -> np.ndarray:
    """Lower band storage (kd + 1, N) of T diag(inv_weight) T' for the lifted SISO
    time-varying FIR T[i, i-k] = coef[i, k]: entry (i, i-d) sums
    coef[i, k] coef[i-d, k-d] / weight[i-k] over the lags k."""
    N, K = coef.shape
    ab = np.zeros((kd + 1, N))
    for d in range(K):
        for k in range(d, K):
            ab[d, k - d : N - d] += coef[k:, k] * coef[k - d : N - d, k - d] * inv_weight[: N - k]
    return ab


class _BandedSolver:
    """(G'VG + W)^-1 (G'V r + z) for an LTVARX block G = Al^-1 Bl (lifted, banded) by the
    push-through identity: lambda = (Al V^-1 Al' + Bl W^-1 Bl')^-1 (Al r - Bl W^-1 z),
    du = W^-1 (z + Bl' lambda): one banded Cholesky factor, O(N bandwidth^2)."""

    def __init__(self, model: LTVARX, v: np.ndarray, w: np.ndarray) -> None:
        self.model = model
        self.v, self.w = v.ravel(), w.ravel()
        self.siso = model.p == model.m == 1
        if self.siso:  # bands straight from the coefficients, no sparse algebra
            self.a, self.b = model.a[:, :, 0, 0], model.b[:, :, 0, 0]
            kd = max(self.a.shape[1], self.b.shape[1]) - 1
            ab = _gram_bands(self.a, 1.0 / self.v, kd) + _gram_bands(self.b, 1.0 / self.w, kd)
        else:
            self.Al, self.Bl = model._A_lift, model._B_lift
            S = (self.Al @ scipy.sparse.diags(1.0 / self.v) @ self.Al.T) + (
                self.Bl @ scipy.sparse.diags(1.0 / self.w) @ self.Bl.T
            )
            ab, _ = lower_band(scipy.sparse.tril(S))
        self.chol = scipy.linalg.cholesky_banded(ab, lower=True, check_finite=False)

    def solve(self, r: np.ndarray, z: np.ndarray | None) -> np.ndarray:
        N, m = self.model.N, self.model.m
        r2 = r.reshape(N * self.model.p, -1)
        zz = None if z is None else z.reshape(N * m, -1)
        if self.siso:
            rhs = _tv_fir(self.a, r2)
            if zz is not None:
                rhs -= _tv_fir(self.b, zz / self.w[:, None])
        else:
            rhs = self.Al @ r2
            if zz is not None:
                rhs = rhs - self.Bl @ (zz / self.w[:, None])
        lam = scipy.linalg.cho_solve_banded((self.chol, True), rhs, check_finite=False)
        du = _tv_fir_adjoint(self.b, lam) if self.siso else self.Bl.T @ lam
        if zz is not None:
            du = du + zz
        return (du / self.w[:, None]).reshape(N, m, *r.shape[2:])


class _RiccatiSolver:
    """(G'VG + W)^-1 (G'V r + z) for LTV state-space blocks (stacked along a batch axis,
    padded to a common state size) as the finite-horizon LQ tracking problem
    min sum |r - y|_V^2 + |du|_W^2 - 2 z'du: the gains K[t] come from the backward
    Riccati recursion once; each solve is a backward costate and a forward state sweep."""

    def __init__(self, models: Sequence[LTVStateSpace], v: list, w: list) -> None:
        n = max(mdl.n for mdl in models)

        def pad(M, rows, cols):
            return np.pad(M, ((0, 0), (0, rows - M.shape[1]), (0, cols - M.shape[2])))

        m, p = models[0].m, models[0].p
        self.A = np.stack([pad(mdl.A, n, n) for mdl in models], axis=1)  # (N, nb, n, n)
        self.B = np.stack([pad(mdl.B, n, m) for mdl in models], axis=1)
        self.C = np.stack([pad(mdl.C, p, n) for mdl in models], axis=1)
        self.D = np.stack([mdl.D for mdl in models], axis=1)
        self.v = np.stack(v, axis=1)  # (N, nb, p)
        self.w = np.stack(w, axis=1)  # (N, nb, m)
        N, nb = self.A.shape[:2]
        self.K = np.empty((N, nb, m, n))
        self.Hinv = np.empty((N, nb, m, m))
        A, B, C, D = self.A, self.B, self.C, self.D
        At, Bt = A.swapaxes(-1, -2), B.swapaxes(-1, -2)
        CtV = C.swapaxes(-1, -2) * self.v[:, :, None, :]  # (N, nb, n, p)
        self.DtV = D.swapaxes(-1, -2) * self.v[:, :, None, :]  # (N, nb, m, p)
        # stage cost x'Qx x + 2 x'S u + u'R u: formed for all samples outside the loop
        Qx, St = bmm(CtV, C), bmm(CtV, D).swapaxes(-1, -2)
        R = bmm(self.DtV, D) + self.w[..., None] * np.eye(m)
        P = np.zeros((nb, n, n))
        K_out, H_out = self.K, self.Hinv
        for i in range(N - 1, -1, -1):  # inherently recursive; keep it tight
            PA = P @ A[i]
            Bti = Bt[i]
            G = St[i] + Bti @ PA
            H = R[i] + Bti @ (P @ B[i])
            Hinv = 1.0 / H if m == 1 else np.linalg.inv(H)
            K = Hinv @ G
            P = Qx[i] + At[i] @ PA - G.swapaxes(-1, -2) @ K
            P = 0.5 * (P + P.swapaxes(-1, -2))
            K_out[i], H_out[i] = K, Hinv
        # closed loop F = A - B K and the costate source (C - D K)' V, formed once
        self.F = A - bmm(B, self.K)
        self.E = (C - bmm(D, self.K)).swapaxes(-1, -2) * self.v[:, :, None, :]

    def solve(self, r: np.ndarray, z: np.ndarray | None) -> np.ndarray:
        """r (N, nb, p), z (N, nb, m) or None -> du (N, nb, m)."""
        N, nb, m, n = self.K.shape
        src = (self.E @ r[..., None])[..., 0]  # (N, nb, n)
        s = (self.DtV @ r[..., None])[..., 0]  # (N, nb, m)
        if z is not None:
            src = src - (self.K.swapaxes(-1, -2) @ z[..., None])[..., 0]
            s = s + z
        F, Ft, B, Bt = self.F, self.F.swapaxes(-1, -2), self.B, self.B.swapaxes(-1, -2)
        k = np.empty((N, nb, m, 1))
        pn = np.zeros((nb, n, 1))  # costate p[t+1]
        s, src = s[..., None], src[..., None]
        for i in range(N - 1, -1, -1):
            k[i] = self.Hinv[i] @ (s[i] + Bt[i] @ pn)
            pn = Ft[i] @ pn + src[i]
        du = np.empty((N, nb, m, 1))
        x = np.zeros((nb, n, 1))
        for i in range(N):
            du[i] = k[i] - self.K[i] @ x
            x = F[i] @ x + B[i] @ k[i]
        return du[..., 0]


@dataclass(frozen=True, eq=False)
class NormOptimalILC:
    """Norm-optimal ILC on a model G (one block or independent blocks, e.g. per axis):
    u+ = Q(u + L e), L = (G'VG + W)^-1 G'V, V and W diagonal per sample and channel.

    Build with :func:`norm_optimal`. ``blocks`` : the models; ``v`` (N, p), ``w`` (N, m)
    the weights; ``method`` : "banded" or "riccati". Signals are (N, p) errors and
    (N, m) inputs, the blocks' channels side by side in order.
    """

    blocks: tuple
    v: np.ndarray
    w: np.ndarray
    method: str
    _solvers: tuple = field(repr=False, default=())

    N = property(lambda self: self.blocks[0].N)
    m = property(lambda self: sum(b.m for b in self.blocks))
    p = property(lambda self: sum(b.p for b in self.blocks))

    def _split(self, x: np.ndarray, attr: str) -> list[np.ndarray]:
        edges = np.cumsum([0] + [getattr(b, attr) for b in self.blocks])
        return [x[:, lo:hi] for lo, hi in itertools.pairwise(edges)]

    def solve(self, r, z=None) -> np.ndarray:
        """(G'VG + W)^-1 (G'V r + z) for r (N, p) and z (N, m) or None -> (N, m); r (N,) for
        a single-channel model returns (N,)."""
        r2, was_1d = as2d(r)
        rs = self._split(r2, "p")
        zs = [None] * len(rs) if z is None else self._split(as2d(z)[0], "m")
        if self.method == "banded":
            out = [s.solve(ri, zi) for s, ri, zi in zip(self._solvers, rs, zs, strict=True)]
        else:
            out = []
            for solver, idx in self._solvers:
                rr = np.stack([rs[i] for i in idx], axis=1)
                zz = None if z is None else np.stack([zs[i] for i in idx], axis=1)
                du = solver.solve(rr, zz)
                out.extend((i, du[:, j]) for j, i in enumerate(idx))
            out = [du for _, du in sorted(out, key=lambda t: t[0])]
        return restore(np.concatenate(out, axis=1), was_1d)

    def learn(self, e) -> np.ndarray:
        """L e, the input step that minimises the model-predicted next error."""
        return self.solve(e)

    def update(self, u, e, q: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """u+ = Q(u + L e) for u (N, m) and e (N, p) (e = measured error d - G u)."""
        out = np.asarray(u, float) + self.learn(e)
        return out if q is None else q(out)

    def simulate(self, u) -> np.ndarray:
        """The model's output G u (N, p) for u (N, m)."""
        u2, was_1d = as2d(u)
        ys = [b.simulate(ui) for b, ui in zip(self.blocks, self._split(u2, "m"), strict=True)]
        return restore(np.concatenate(ys, axis=1), was_1d)

    def adjoint(self, y) -> np.ndarray:
        """G' y (N, m) for y (N, p)."""
        y2, was_1d = as2d(y)
        us = [b.adjoint(yi) for b, yi in zip(self.blocks, self._split(y2, "p"), strict=True)]
        return restore(np.concatenate(us, axis=1), was_1d)

    def lifted(self) -> np.ndarray:
        """Dense lifted G (N p, N m), time-major (small N only)."""
        N = self.N
        G = np.zeros((N, self.p, N, self.m))
        po = mo = 0
        for b in self.blocks:
            G[:, po : po + b.p, :, mo : mo + b.m] = b.lifted().reshape(N, b.p, N, b.m)
            po, mo = po + b.p, mo + b.m
        return G.reshape(N * self.p, N * self.m)


def norm_optimal(model, V=1.0, W=0.5, method: str = "auto") -> NormOptimalILC:
    """Set up norm-optimal ILC for a model along the path.

    model : an :class:`LTVStateSpace` or :class:`LTVARX` (MIMO allowed), or a sequence of
    them as independent blocks (e.g. one per axis); V, W : positive weights on the error and
    on the input step, scalar (times I), (N,) per sample or (N, p) / (N, m) per sample and
    channel (the elastic-robot paper: V = I, W = 0.5 I). method : "banded" (ARX blocks:
    banded Cholesky, no recursion in Python), "riccati" (state-space blocks, ARX converted
    exactly), or "auto" (banded when every block is ARX). Both cost O(N).
    """
    blocks = tuple(model) if isinstance(model, Sequence) else (model,)
    if not blocks:
        raise ValueError("no model")
    N = blocks[0].N
    if any(b.N != N for b in blocks):
        raise ValueError("all blocks must have the same number of samples")
    if method == "auto":
        method = "banded" if all(isinstance(b, LTVARX) for b in blocks) else "riccati"
    if method not in ("banded", "riccati"):
        raise ValueError(f"method must be 'auto', 'banded' or 'riccati', got {method!r}")
    p, m = sum(b.p for b in blocks), sum(b.m for b in blocks)
    v = time_weights(V, N, p, "V", strict=method == "banded")
    w = time_weights(W, N, m, "W", strict=True)
    tmp = NormOptimalILC(blocks, v, w, method)
    vs, ws = tmp._split(v, "p"), tmp._split(w, "m")
    if method == "banded":
        if not all(isinstance(b, LTVARX) for b in blocks):
            raise ValueError("the banded solver needs LTVARX blocks")
        solvers = tuple(_BandedSolver(b, vi, wi) for b, vi, wi in zip(blocks, vs, ws, strict=True))
    else:
        ss = [b.to_state_space() if isinstance(b, LTVARX) else b for b in blocks]
        groups: dict[tuple[int, int], list[int]] = {}
        for i, b in enumerate(ss):  # blocks of equal (m, p) share one batched recursion
            groups.setdefault((b.m, b.p), []).append(i)
        solvers = tuple(
            (_RiccatiSolver([ss[i] for i in idx], [vs[i] for i in idx], [ws[i] for i in idx]),
             tuple(idx))
            for idx in groups.values()
        )  # fmt: skip
    return NormOptimalILC(blocks, v, w, method, solvers)


@dataclass(frozen=True, eq=False)
class ConvergenceCheck:
    """sigma : sigma_max(Q (I - L G)) (the inputs converge monotonically in 2-norm when
    < 1); method : "dense" or "lanczos"; converged : whether the estimate converged;
    message : how it was obtained."""

    sigma: float
    method: str
    converged: bool
    message: str

    @property
    def monotone(self) -> bool:
        return self.converged and self.sigma < 1.0


def convergence_factor(
    ilc: NormOptimalILC,
    q: ZeroPhaseLowpass | None = None,
    plant=None,
    method: str = "auto",
    dense_max: int = 1500,
    tol: float = 1e-10,
    seed: int = 0,
) -> ConvergenceCheck:
    """The monotone-convergence quantity sigma_max(Q (I - L G)) of norm-optimal ILC.

    L is the learning operator of ``ilc`` (its model G^), G the true plant: ``plant`` (an
    LTV model, a sequence of per-axis blocks, or a :class:`NormOptimalILC` whose model is
    used) or the model itself when None. method : "dense" builds the lifted matrices
    (N m <= dense_max); "lanczos" runs ARPACK's Lanczos on matrix-vector products through
    the recursions only (Q', G' by adjoint runs, L' = V G^ (G^'VG^ + W)^-1); "auto" picks
    dense for small problems.
    """
    N, m = ilc.N, ilc.m
    if plant is None:
        true = ilc
    elif isinstance(plant, NormOptimalILC):
        true = plant
    else:
        true = NormOptimalILC(tuple(plant) if isinstance(plant, Sequence) else (plant,),
                              ilc.v, ilc.w, ilc.method)  # fmt: skip
    if true.m != m or true.p != ilc.p:
        raise ValueError("the plant must have the model's inputs and outputs")
    if method == "auto":
        method = "dense" if N * m <= dense_max else "lanczos"
    if method == "dense":
        Gh, G = ilc.lifted(), true.lifted()
        Vd, Wd = np.diag(ilc.v.ravel()), np.diag(ilc.w.ravel())
        L = np.linalg.solve(Gh.T @ Vd @ Gh + Wd, Gh.T @ Vd)
        M = np.eye(N * m) - L @ G
        if q is not None:  # Q acts along time on every input channel
            Qm = q.matrix(N)
            M = np.einsum("ts,smk->tmk", Qm, M.reshape(N, m, N * m)).reshape(N * m, N * m)
        sigma = float(np.linalg.norm(M, 2))
        return ConvergenceCheck(sigma, "dense", True, f"dense SVD of the ({N * m})^2 matrix")
    if method != "lanczos":
        raise ValueError(f"method must be 'auto', 'dense' or 'lanczos', got {method!r}")

    def mv(x):
        u = x.reshape(N, m)
        t = u - ilc.learn(true.simulate(u))
        return (t if q is None else q(t)).ravel()

    def rmv(y):
        w = y.reshape(N, m)
        w = w if q is None else q.adjoint(w)
        h = ilc.solve(np.zeros((N, ilc.p)), w)  # (G^'VG^ + W)^-1 w
        return (w - true.adjoint(ilc.v * ilc.simulate(h))).ravel()

    op = scipy.sparse.linalg.LinearOperator((N * m, N * m), matvec=mv, rmatvec=rmv, dtype=float)
    v0 = np.random.default_rng(seed).standard_normal(N * m)
    try:
        s = scipy.sparse.linalg.svds(op, k=1, tol=tol, v0=v0, return_singular_vectors=False,
                                     solver="arpack", maxiter=20 * N * m)  # fmt: skip
    except scipy.sparse.linalg.ArpackNoConvergence as exc:
        vals = getattr(exc, "eigenvalues", np.array([np.nan]))
        sigma = float(np.sqrt(np.max(np.abs(vals)))) if len(vals) else float("nan")
        return ConvergenceCheck(sigma, "lanczos", False, f"ARPACK did not converge: {exc}")
    return ConvergenceCheck(float(s[0]), "lanczos", True, f"ARPACK Lanczos, tol {tol:g}")
