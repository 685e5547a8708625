"""Regressions on lagged signals: ARX by least squares, FIR with regularised (kernel) estimates."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.optimize as sopt
from numpy.lib.stride_tricks import sliding_window_view
from scipy.special import expit

from robotprog.ident._common import (
    RANK_TOL,
    ParameterStats,
    check_siso,
    cov_from_R,
    int_arg,
    lagged_columns,
    lstsq_qr,
    positive_arg,
    read_only,
    split_experiments,
)

__all__ = ["FIR_KINDS", "ARXResult", "FIRResult", "arx", "fir"]


FIR_KINDS = ("ls", "ridge", "tc", "dc")  # the estimate kinds fir() returns


@dataclass(frozen=True, eq=False)
class ARXResult(ParameterStats):
    """An ARX model A(q) y = B(q) u + e.

    b : (nk + nb,) and a : (na + 1,) in the lfilter convention; theta : (na + nb,) =
    [a_1 .. a_na, b_nk .. b_{nk+nb-1}]; cov : (p, p) = sigma2 (Phi^T Phi)^-1, the
    asymptotic covariance of theta; sigma2 : residual (equation-error) variance with
    n_obs - p degrees of freedom; cond : condition number of the regression Phi;
    residuals : (n_obs,) one-step errors over the rows used (experiments in order);
    dt : s or None.
    """

    b: np.ndarray
    a: np.ndarray
    theta: np.ndarray
    cov: np.ndarray
    sigma2: float
    cond: float
    n_obs: int
    na: int
    nb: int
    nk: int
    residuals: np.ndarray
    dt: float | None = None

    @property
    def poles(self) -> np.ndarray:
        return np.roots(self.a) if self.a.size > 1 else np.zeros(0, complex)


def arx(u, y, na: int, nb: int, nk: int = 1, dt: float | None = None) -> ARXResult:
    """Least-squares ARX fit y[t] + a_1 y[t-1] + ... + a_na y[t-na]
    = b_nk u[t-nk] + ... + b_{nk+nb-1} u[t-nk-nb+1] + e[t].

    u, y : (N,) SISO, or lists of (N_e,) arrays for several experiments (each contributes
    rows t >= max(na, nk + nb - 1) of its own samples only). Solved by QR of the
    regression, not the normal equations. dt (s) is carried into the result.
    """
    na = int_arg(na, "na", 0)
    nb = int_arg(nb, "nb", 1)
    nk = int_arg(nk, "nk", 0)
    if dt is not None:
        dt = positive_arg(dt, "dt")
    us, ys = split_experiments(u, y)
    check_siso(us, ys, "arx")
    t0 = max(na, nk + nb - 1)
    p = na + nb
    blocks, targets = [], []
    for ue, ye in zip(us, ys, strict=True):
        ue, ye = ue[:, 0], ye[:, 0]
        rows = ue.size - t0
        if rows <= 0:
            continue
        blocks.append(
            np.hstack([-lagged_columns(ye, 1, na, t0, rows), lagged_columns(ue, nk, nb, t0, rows)])
        )
        targets.append(ye[t0:])
    n_obs = sum(b.shape[0] for b in blocks)
    if n_obs <= p:
        raise ValueError(
            f"arx: too little data for na={na}, nb={nb}, nk={nk}: {n_obs} usable rows "
            f"(each experiment loses its first {t0} samples) for {p} parameters; y needs more "
            "samples"
        )
    Phi = np.vstack(blocks)
    Y = np.concatenate(targets)
    theta, R, cond = lstsq_qr(
        Phi, Y, "arx", "u is not persistently exciting of order nb, or na/nb exceed the system"
    )
    e = Y - Phi @ theta
    sigma2 = float(e @ e / (n_obs - p))
    a = np.concatenate([[1.0], theta[:na]])
    b = np.concatenate([np.zeros(nk), theta[na:]])
    return ARXResult(
        b=read_only(b),
        a=read_only(a),
        theta=read_only(theta),
        cov=read_only(cov_from_R(R, sigma2)),
        sigma2=sigma2,
        cond=cond,
        n_obs=n_obs,
        na=na,
        nb=nb,
        nk=nk,
        residuals=read_only(e),
        dt=dt,
    )


@dataclass(frozen=True, eq=False)
class FIRResult(ParameterStats):
    """Impulse-response estimate y[t] = sum_k taps[k] u[t-k] + e[t].

    taps : (n,) = theta; cov : (n, n) covariance of the estimate (for kind "ls" the usual
    sigma2 (Phi^T Phi)^-1; "ridge": the sandwich covariance of the biased estimator; "tc"/"dc":
    the Bayesian posterior covariance); sigma2 : noise variance (residual with the effective
    degrees of freedom, or the marginal-likelihood estimate for the kernels); cond :
    condition number of the Toeplitz regression; kind : one of ``FIR_KINDS``; hyperparameters :
    the kernel's (c, alpha[, rho]) or {"reg": reg}; log_marginal_likelihood for the kernels
    (NaN otherwise); dt : s or None.
    """

    taps: np.ndarray
    cov: np.ndarray
    sigma2: float
    cond: float
    n_obs: int
    kind: str
    hyperparameters: dict = field(default_factory=dict)
    log_marginal_likelihood: float = np.nan
    residuals: np.ndarray | None = None
    dt: float | None = None

    @property
    def theta(self) -> np.ndarray:
        return self.taps

    @property
    def b(self) -> np.ndarray:
        return self.taps

    @property
    def a(self) -> np.ndarray:
        return np.ones(1)

    @property
    def poles(self) -> np.ndarray:
        return np.zeros(max(self.taps.size - 1, 0), complex)


def _kernel(kind: str, n: int, c: float, alpha: float, rho: float = 0.0) -> np.ndarray:
    """(n, n) TC: c alpha^max(i, j); DC: c alpha^((i + j) / 2) rho^|i - j|, i, j = 1..n."""
    i = np.arange(1, n + 1)
    if kind == "tc":
        return c * alpha ** np.maximum.outer(i, i)
    return c * alpha ** (np.add.outer(i, i) / 2) * rho ** np.abs(np.subtract.outer(i, i))


def _kernel_factor(kind: str, n: int, c: float, alpha: float, rho: float) -> np.ndarray:
    """(n, n) L with L L^T = the kernel. TC: c min(alpha^i, alpha^j) is the covariance of a
    Brownian motion at the times alpha^i, a sum of independent increments, so
    L[i, m] = sqrt(c (alpha^m - alpha^(m+1))) for m >= i (alpha^(n+1) read as 0); DC: from
    the eigendecomposition."""
    if kind == "tc":
        s = alpha ** np.arange(1, n + 2, dtype=float)
        s[-1] = 0.0
        return np.triu(np.broadcast_to(np.sqrt(c * (s[:-1] - s[1:])), (n, n)))
    w, V = np.linalg.eigh(_kernel(kind, n, c, alpha, rho))
    return V * np.sqrt(np.clip(w, 0.0, None))


def _kernel_params(kind: str, eta: np.ndarray) -> tuple[float, float, float, float]:
    """(c, alpha, rho, sigma2) from the unconstrained eta."""
    eta = np.clip(eta, -700.0, 700.0)
    rho = np.tanh(eta[2]) if kind == "dc" else 0.0
    return float(np.exp(eta[0])), float(expit(eta[1])), float(rho), float(np.exp(eta[-1]))


def _kernel_fit(kind: str, R: np.ndarray, ry: np.ndarray, yy: float, n_obs: int, s2_init: float):
    """Empirical Bayes: hyperparameters maximising the marginal likelihood of
    y ~ N(0, Phi P Phi^T + sigma2 I), everything in the n-dimensional QR coordinates."""
    n = R.shape[1]
    c_ref = max(yy / max(float(np.sum(R * R)), np.finfo(float).tiny), np.finfo(float).tiny)

    def parts(eta):
        c, alpha, rho, s2 = _kernel_params(kind, eta)
        L = _kernel_factor(kind, n, c, alpha, rho)
        K = R @ L
        S = s2 * np.eye(n) + K.T @ K
        cf = sla.cho_factor(S, lower=True)
        Kty = K.T @ ry
        v = sla.cho_solve(cf, Kty)
        logdet = 2 * np.sum(np.log(np.diag(cf[0])))
        quad = (yy - Kty @ v) / s2
        nll = 0.5 * ((n_obs - n) * np.log(s2) + logdet + quad + n_obs * np.log(2 * np.pi))
        return nll, L, cf, v, s2

    def nll(eta):
        try:
            with np.errstate(all="ignore"):
                value = parts(eta)[0]
        except (np.linalg.LinAlgError, ValueError):
            return np.inf
        return value if np.isfinite(value) else np.inf

    best = None
    for alpha0 in (0.5, 0.8, 0.9, 0.95, 0.98, 0.995):
        for c0 in (1e-2, 1.0, 1e2):
            eta0 = [np.log(c0 * c_ref), np.log(alpha0 / (1 - alpha0))]
            if kind == "dc":
                eta0.append(np.arctanh(0.5))
            eta0.append(np.log(max(s2_init, 1e-300)))
            val = nll(np.array(eta0))
            if best is None or val < best[0]:
                best = (val, np.array(eta0))
    res = sopt.minimize(
        nll, best[1], method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000}
    )
    eta = res.x if res.fun <= best[0] else best[1]
    value, L, cf, v, s2 = parts(eta)
    c, alpha, rho, _ = _kernel_params(kind, eta)
    taps = L @ v
    Sinv_Lt = sla.cho_solve(cf, L.T)
    cov = s2 * (L @ Sinv_Lt)
    hyper = {"c": c, "alpha": alpha} | ({"rho": rho} if kind == "dc" else {})
    return taps, 0.5 * (cov + cov.T), s2, hyper, -float(value)


def fir(
    u,
    y,
    n_taps: int,
    reg: float = 0.0,
    kernel: str | None = None,
    dt: float | None = None,
) -> FIRResult:
    """Impulse response taps g[0..n_taps-1] of y[t] = sum_k g[k] u[t-k] + e[t] (g[0] is the
    direct feedthrough; a sampled plant with ZOH has g[0] = 0).

    Rows t >= n_taps - 1 of every experiment (u, y : (N,) or lists of them), the Toeplitz
    regression built by strides. reg > 0: ridge, min ||y - Phi g||^2 + reg ||g||^2 (solved
    as an augmented QR). kernel="tc" / "dc": regularised with a TC (c alpha^max(i,j)) or DC
    kernel whose hyperparameters and noise variance maximise the marginal likelihood
    (empirical Bayes, Chen, Ohlsson & Ljung 2012); then reg must be 0.
    """
    n = int_arg(n_taps, "n_taps", 1)
    reg = float(reg)
    if not np.isfinite(reg) or reg < 0:
        raise ValueError(f"reg must be a finite number >= 0, got {reg}")
    if kernel not in (None, "tc", "dc"):
        raise ValueError(f'kernel must be None, "tc" or "dc", got {kernel!r}')
    if kernel is not None and reg > 0:
        raise ValueError("reg and kernel are exclusive: the kernel sets its own scale")
    if dt is not None:
        dt = positive_arg(dt, "dt")
    us, ys = split_experiments(u, y)
    check_siso(us, ys, "fir")
    blocks, targets = [], []
    for ue, ye in zip(us, ys, strict=True):
        if ue.shape[0] >= n:
            blocks.append(sliding_window_view(ue[:, 0], n)[:, ::-1])
            targets.append(ye[n - 1 :, 0])
    n_obs = sum(b.shape[0] for b in blocks)
    if n_obs == 0 or (kernel is None and reg == 0 and n_obs <= n):
        raise ValueError(
            f"fir: too little data for n_taps={n}: {n_obs} usable rows (each experiment "
            f"loses its first {n - 1} samples); y needs more samples or n_taps fewer"
        )
    Phi = np.vstack(blocks)
    Y = np.concatenate(targets)
    what = "u is not persistently exciting of order n_taps"
    if kernel is None and reg == 0:
        taps, R, cond = lstsq_qr(Phi, Y, "fir", what)
        e = Y - Phi @ taps
        sigma2 = float(e @ e / (n_obs - n))
        return FIRResult(
            taps=read_only(taps),
            cov=read_only(cov_from_R(R, sigma2)),
            sigma2=sigma2,
            cond=cond,
            n_obs=n_obs,
            kind="ls",
            hyperparameters={},
            residuals=read_only(e),
            dt=dt,
        )
    # One QR of the data; the regularised problems then live in n dimensions.
    Q, R = sla.qr(Phi, mode="economic")  # R : (min(n_obs, n), n)
    ry = Q.T @ Y
    sv = sla.svdvals(R)
    cond = float(sv[0] / sv[-1]) if sv.size == n and sv[-1] > 0 else np.inf
    if kernel is None:
        # min ||ry - R g||^2 + reg ||g||^2 as the QR of [R; sqrt(reg) I].
        Q2, R2 = sla.qr(np.vstack([R, np.sqrt(reg) * np.eye(n)]), mode="economic")
        taps = sla.solve_triangular(R2, Q2[: R.shape[0]].T @ ry)
        e = Y - Phi @ taps
        dof = float(np.sum(sv**2 / (sv**2 + reg)))  # trace of the hat matrix
        sigma2 = float(e @ e / max(n_obs - dof, 1.0))
        Ri = sla.solve_triangular(R2, np.eye(n))
        Minv = Ri @ Ri.T  # (Phi^T Phi + reg I)^-1
        cov = sigma2 * Minv @ (R.T @ R) @ Minv
        return FIRResult(
            taps=read_only(taps),
            cov=read_only(0.5 * (cov + cov.T)),
            sigma2=sigma2,
            cond=cond,
            n_obs=n_obs,
            kind="ridge",
            hyperparameters={"reg": reg},
            residuals=read_only(e),
            dt=dt,
        )
    yy = float(Y @ Y)
    if n_obs > n and cond < RANK_TOL:
        s2_init = float((yy - ry @ ry) / (n_obs - n))
    else:
        s2_init = yy / n_obs
    if not s2_init > 0:
        s2_init = 1e-12 * max(yy / n_obs, np.finfo(float).tiny)
    taps, cov, sigma2, hyper, logml = _kernel_fit(kernel, R, ry, yy, n_obs, s2_init)
    e = Y - Phi @ taps
    return FIRResult(
        taps=read_only(taps),
        cov=read_only(cov),
        sigma2=sigma2,
        cond=cond,
        n_obs=n_obs,
        kind=kernel,
        hyperparameters=hyper,
        log_marginal_likelihood=logml,
        residuals=read_only(e),
        dt=dt,
    )
