"""Subspace identification of state-space models (N4SID)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numpy.lib.stride_tricks import sliding_window_view

from robotprog.ident._common import int_arg, positive_arg, read_only, split_experiments

__all__ = ["SubspaceResult", "n4sid"]


@dataclass(frozen=True, eq=False)
class SubspaceResult:
    """A state-space model identified by :func:`n4sid`.

    A (n, n), B (n, m), C (l, n), D (l, m); dt : s or None; singular_values : all singular
    values of the oblique projection (choose the order at the gap); order, horizon as used;
    x0 : tuple of (n,) initial states, one per experiment; residual_var : (l,) variance of
    the simulation error y - y_sim on the data; fit : (l,) nrmse fit % of that simulation.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    singular_values: np.ndarray
    order: int
    horizon: int
    x0: tuple
    residual_var: np.ndarray
    fit: np.ndarray
    dt: float | None = None

    @property
    def ss(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.A, self.B, self.C, self.D

    @property
    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def markov(self, k: int) -> np.ndarray:
        """(k, l, m) Markov parameters D, CB, CAB, ... (the impulse response)."""
        out = [self.D]
        P = self.B
        for _ in range(1, k):
            out.append(self.C @ P)
            P = self.A @ P
        return np.array(out[:k])


def _hankel(x: np.ndarray, rows: int) -> np.ndarray:
    """(rows * c, N - rows + 1) block Hankel of x (N, c); block row k holds x[k + col]."""
    w = sliding_window_view(x, rows, axis=0)  # (cols, c, rows)
    return w.transpose(2, 1, 0).reshape(rows * x.shape[1], -1)


def _order_from_gap(s: np.ndarray, n_max: int) -> int:
    """The last n in 1..n_max whose drop log s_n - log s_{n+1} is at least half the largest
    such drop: the end of the signal singular values before the (flat) noise floor."""
    s = np.maximum(s[: n_max + 1], np.finfo(float).tiny)
    gaps = np.log(s[:-1]) - np.log(s[1:])
    return int(np.flatnonzero(gaps >= 0.5 * gaps.max())[-1] + 1)


def _output_regressors(A: np.ndarray, C: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, l, n (m + 1)) regressors: [:, :, j n + i] = response of y to B[i, j] = 1 from rest,
    [:, :, n m + i] = C A^t e_i (free response to x0[i])."""
    N, m = u.shape
    n = A.shape[0]
    X = np.zeros((n, n * (m + 1)))
    X[:, n * m :] = np.eye(n)
    rows = np.tile(np.arange(n), m)
    cols = np.arange(n * m)
    out = np.empty((N, C.shape[0], n * (m + 1)))
    for t in range(N):
        out[t] = C @ X
        X = A @ X
        X[rows, cols] += np.repeat(u[t], n)
    return out


def n4sid(
    u,
    y,
    order: int | None = None,
    horizon: int = 20,
    dt: float | None = None,
    feedthrough: bool = True,
) -> SubspaceResult:
    """Subspace identification of (A, B, C, D), SISO or MIMO.

    u : (N, nu) (or (N,)), y : (N, ny) (or (N,)), or lists of them for several experiments.
    ``horizon`` i is the number of block rows of the past and the future Hankel matrices;
    i dt should span a good part of the slowest period of interest (at 1 kHz, i = 10 leaves a
    15 Hz resonance poorly determined under 1 % noise; i = 20-30 pins it down).
    Steps (Van Overschee & De Moor, N4SID with unit weights): every channel scaled to unit
    rms; LQ (QR of the transpose) of [U_f; U_p; Y_p; Y_f]; oblique projection
    O_i = Y_f /_{U_f} W_p = L32 L22^+ W_p; its SVD gives the extended observability matrix
    Gamma_i = U_1 S_1^(1/2) (order = None: the last drop of the log singular values that is
    at least half the largest drop); C is its
    first block row and A solves the shift equation Gamma_up A = Gamma_down by least squares;
    B, D and each experiment's x0 then minimise the simulation error, a linear least-squares
    problem once A and C are fixed. ``feedthrough=False`` fixes D = 0.
    """
    i = int_arg(horizon, "horizon", 2)
    if dt is not None:
        dt = positive_arg(dt, "dt")
    us, ys = split_experiments(u, y)
    nu, ny = us[0].shape[1], ys[0].shape[1]
    n_max = (i - 1) * ny
    if order is not None:
        order = int_arg(order, "order", 1)
        if order > n_max:
            raise ValueError(
                f"order {order} needs horizon >= {-(-order // ny) + 1} for {ny} output(s): the "
                f"shift equation uses (horizon - 1) * ny = {n_max} rows"
            )
    short = [e for e, ue in enumerate(us) if ue.shape[0] < 2 * i]
    if short:
        raise ValueError(f"u/y experiment(s) {short} are shorter than 2 * horizon = {2 * i}")
    su = np.sqrt(np.mean(np.vstack(us) ** 2, axis=0))
    if np.any(su == 0):
        raise ValueError(f"u channel(s) {np.flatnonzero(su == 0).tolist()} are identically zero")
    sy = np.sqrt(np.mean(np.vstack(ys) ** 2, axis=0))
    sy = np.where(sy > 0, sy, 1.0)
    us_s = [ue / su for ue in us]
    ys_s = [ye / sy for ye in ys]
    H = np.hstack(
        [
            np.vstack([_hankel(ue, 2 * i), _hankel(ye, 2 * i)])
            for ue, ye in zip(us_s, ys_s, strict=True)
        ]
    )
    Hu, Hy = H[: 2 * i * nu], H[2 * i * nu :]
    M = np.vstack([Hu[i * nu :], Hu[: i * nu], Hy[: i * ny], Hy[i * ny :]])
    n_rows, n_cols = M.shape
    if n_cols < n_rows:
        raise ValueError(
            f"n4sid: too little data for horizon={i}: {n_cols} Hankel columns for {n_rows} "
            "rows; y needs more samples or horizon fewer"
        )
    L = sla.qr(M.T / np.sqrt(n_cols), mode="r")[0][:n_rows].T
    r1, r2 = i * nu, i * nu + i * (nu + ny)
    L22 = L[r1:r2, r1:r2]
    L32 = L[r2:, r1:r2]
    # O_i Q^T = L32 L22^+ [L21 L22 0]: the same left singular vectors and values as O_i.
    G = sla.lstsq(L22.T, L32.T, cond=1e-10)[0].T
    Oi = G @ L[r1:r2, :r2]
    Uo, s, _ = np.linalg.svd(Oi, full_matrices=False)
    n = _order_from_gap(s, min(n_max, s.size - 1)) if order is None else order
    Gam = Uo[:, :n] * np.sqrt(s[:n])
    C_s = Gam[:ny]
    A_s = sla.lstsq(Gam[:-ny], Gam[ny:])[0]
    # B, D, x0 by least squares on the simulation error.
    n_exp = len(us)
    nb, nd = n * nu, (ny * nu if feedthrough else 0)
    n_par = nb + nd + n * n_exp
    blocks, targets = [], []
    for e, (ue, ye) in enumerate(zip(us_s, ys_s, strict=True)):
        Ne = ue.shape[0]
        reg = _output_regressors(A_s, C_s, ue)
        Phi = np.zeros((Ne * ny, n_par))
        Phi[:, :nb] = reg[:, :, :nb].reshape(Ne * ny, nb)
        if feedthrough:
            Phi[:, nb : nb + nd] = np.einsum("tj,rs->trsj", ue, np.eye(ny)).reshape(Ne * ny, nd)
        c0 = nb + nd + n * e
        Phi[:, c0 : c0 + n] = reg[:, :, nb:].reshape(Ne * ny, n)
        blocks.append(Phi)
        targets.append(ye.reshape(-1))
    Phi = np.vstack(blocks)
    Yv = np.concatenate(targets)
    if Phi.shape[0] <= n_par:
        raise ValueError(
            f"n4sid: too little data: {Phi.shape[0]} output samples for "
            f"{n_par} parameters of B, D and x0"
        )
    theta, _, rank, _ = sla.lstsq(Phi, Yv)
    if rank < n_par:
        raise ValueError(
            f"n4sid: B, D and x0 are not determined by the data (rank {rank} < {n_par}): u is "
            "not persistently exciting, or order is above the system's"
        )
    B_s = theta[:nb].reshape(nu, n).T
    D_s = theta[nb : nb + nd].reshape(ny, nu) if feedthrough else np.zeros((ny, nu))
    x0 = tuple(read_only(theta[nb + nd + n * e : nb + nd + n * (e + 1)]) for e in range(n_exp))
    err = (Yv - Phi @ theta).reshape(-1, ny) * sy
    y_all = np.vstack(ys)
    residual_var = np.mean(err**2, axis=0)
    den = np.linalg.norm(y_all - y_all.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = 100.0 * (1.0 - np.linalg.norm(err, axis=0) / den)
    return SubspaceResult(
        A=read_only(A_s),
        B=read_only(B_s / su),
        C=read_only(sy[:, None] * C_s),
        D=read_only(sy[:, None] * D_s / su),
        singular_values=read_only(s),
        order=n,
        horizon=i,
        x0=x0,
        residual_var=read_only(residual_var),
        fit=read_only(fit),
        dt=dt,
    )
