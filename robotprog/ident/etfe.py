"""Empirical transfer-function estimates from periodic excitation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robotprog.ident._common import as_signal, int_arg, positive_arg, read_only

__all__ = ["ETFE", "etfe_periodic"]


@dataclass(frozen=True, eq=False)
class ETFE:
    """Empirical transfer function from P periods of a periodic experiment.

    f : (F,) Hz; lines : (F,) DFT bins of one period; G : (F,) or (F, l) complex,
    mean(Y) / mean(U) over periods; var_G : same shape, first-order variance of G from the
    period-to-period spread, (var_Y + |G|^2 var_U - 2 Re(G* cov_YU)) / |U|^2;
    var_Y, var_U, cov_YU : (co)variances of the period-averaged DFTs (numpy.fft.rfft scaling,
    i.e. the per-period variance / periods); periods : number averaged; dt in s.
    """

    f: np.ndarray
    lines: np.ndarray
    G: np.ndarray
    var_G: np.ndarray
    var_Y: np.ndarray
    var_U: np.ndarray
    cov_YU: np.ndarray
    periods: int
    dt: float

    @property
    def std_G(self) -> np.ndarray:
        return np.sqrt(self.var_G)


def etfe_periodic(
    u,
    y,
    period_samples: int,
    dt: float,
    lines=None,
    start: int = 0,
    skip_periods: int = 1,
) -> ETFE:
    """Average the DFTs of whole periods and divide: G = mean_p Y_p / mean_p U_p, with the noise
    variance from the spread between periods.

    u : (N,) one input; y : (N,) or (N, l). The first ``start`` samples (e.g. a
    :class:`Multisine`'s ``ramp_samples``) and then ``skip_periods`` whole periods
    (transients) are dropped; at least two periods must remain. lines : DFT bins to report
    (a multisine's ``lines``), default every bin but DC whose mean input amplitude exceeds
    1e-6 of the largest.
    """
    P = int_arg(period_samples, "period_samples", 2)
    dt = positive_arg(dt, "dt")
    start = int_arg(start, "start", 0)
    skip = int_arg(skip_periods, "skip_periods", 0)
    ua = as_signal(u, "u")
    if ua.shape[1] != 1:
        raise ValueError(f"u must be a single input channel, got {ua.shape[1]}")
    ya = as_signal(y, "y")
    if ya.shape[0] != ua.shape[0]:
        raise ValueError(
            f"u and y must have the same number of samples, got {ua.shape[0]} and {ya.shape[0]}"
        )
    begin = start + skip * P
    n_per = (ua.shape[0] - begin) // P
    if n_per < 2:
        raise ValueError(
            f"etfe_periodic: {max(n_per, 0)} whole period(s) of {P} samples left after start="
            f"{start} and skip_periods={skip}; y needs at least 2 for the noise variance"
        )
    stop = begin + n_per * P
    Uk = np.fft.rfft(ua[begin:stop, 0].reshape(n_per, P), axis=1)  # (periods, bins)
    Yk = np.fft.rfft(ya[begin:stop].reshape(n_per, P, -1), axis=1)  # (periods, bins, l)
    Um, Ym = Uk.mean(axis=0), Yk.mean(axis=0)
    if lines is None:
        mag = np.abs(Um)
        mag[0] = 0.0
        lines = np.flatnonzero(mag > 1e-6 * mag.max()) if mag.max() > 0 else np.zeros(0, int)
    lines = np.asarray(lines, dtype=int)
    if lines.ndim != 1 or lines.size == 0 or lines.min() < 0 or lines.max() > P // 2:
        raise ValueError(f"lines must be a non-empty 1-D array of bins in [0, {P // 2}]")
    U, Y = Um[lines], Ym[lines]
    if np.any(U == 0):
        raise ValueError("u has no energy on some of the requested lines")
    dU = Uk[:, lines] - U
    dY = Yk[:, lines] - Y
    var_U = np.sum(np.abs(dU) ** 2, axis=0) / (n_per - 1) / n_per
    var_Y = np.sum(np.abs(dY) ** 2, axis=0) / (n_per - 1) / n_per
    cov_YU = np.sum(dY * np.conj(dU)[:, :, None], axis=0) / (n_per - 1) / n_per
    G = Y / U[:, None]
    # dG = (dY - G dU) / U to first order.
    var_G = (var_Y + np.abs(G) ** 2 * var_U[:, None] - 2 * np.real(np.conj(G) * cov_YU)) / np.abs(
        U[:, None]
    ) ** 2
    var_G = np.maximum(var_G, 0.0)
    single = ya.shape[1] == 1 and np.ndim(y) == 1
    sq = (lambda x: x[:, 0]) if single else (lambda x: x)
    return ETFE(
        f=read_only(lines / (P * dt)),
        lines=read_only(lines),
        G=read_only(sq(G)),
        var_G=read_only(sq(var_G)),
        var_Y=read_only(sq(var_Y)),
        var_U=read_only(var_U),
        cov_YU=read_only(sq(cov_YU)),
        periods=n_per,
        dt=dt,
    )
