"""Argument checks, experiment handling and least squares shared by the estimators."""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.linalg as sla
from numpy.lib.stride_tricks import sliding_window_view

__all__ = [
    "RANK_TOL",
    "ParameterStats",
    "as_signal",
    "as_tf",
    "check_siso",
    "cov_from_R",
    "int_arg",
    "is_experiment_list",
    "lagged_columns",
    "lstsq_qr",
    "positive_arg",
    "read_only",
    "split_experiments",
]  # for the package's own modules; not re-exported


RANK_TOL = 1e12  # condition number past which a regression counts as rank-deficient


def read_only(x) -> np.ndarray:
    """A read-only float (or complex) copy of x."""
    a = np.array(x)
    a.setflags(write=False)
    return a


def int_arg(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def positive_arg(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def as_signal(x, name: str, *, channels: int | None = None) -> np.ndarray:
    """x as a finite (N, c) float array; (N,) becomes (N, 1)."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name} must have shape (N,) or (N, channels), got {np.shape(x)}")
    if a.shape[1] == 0:
        raise ValueError(f"{name} has no channels (shape {a.shape})")
    if channels is not None and a.shape[1] != channels:
        raise ValueError(
            f"{name} must have {channels} channel(s) in every experiment, got {a.shape[1]}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite samples")
    return a


def is_experiment_list(x) -> bool:
    """A list/tuple of arrays (experiments), not a plain list of samples."""
    return isinstance(x, list | tuple) and len(x) > 0 and all(np.ndim(e) >= 1 for e in x)


def split_experiments(u, y) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(u, y) as matching lists of (N_e, m) and (N_e, l) arrays, one per experiment."""
    u_many, y_many = is_experiment_list(u), is_experiment_list(y)
    if u_many != y_many:
        raise ValueError("u and y must both be arrays or both be lists of experiments")
    us = list(u) if u_many else [u]
    ys = list(y) if y_many else [y]
    if not us:
        raise ValueError("u holds no experiment")
    if len(us) != len(ys):
        raise ValueError(f"u has {len(us)} experiment(s) but y has {len(ys)}")
    us_out, ys_out = [], []
    for e, (ue, ye) in enumerate(zip(us, ys, strict=True)):
        tag = f"[{e}]" if len(us) > 1 else ""
        ua = as_signal(ue, f"u{tag}", channels=us_out[0].shape[1] if us_out else None)
        ya = as_signal(ye, f"y{tag}", channels=ys_out[0].shape[1] if ys_out else None)
        if ua.shape[0] != ya.shape[0]:
            raise ValueError(
                f"u{tag} and y{tag} must have the same number of samples, "
                f"got {ua.shape[0]} and {ya.shape[0]}"
            )
        us_out.append(ua)
        ys_out.append(ya)
    return us_out, ys_out


def check_siso(us: list[np.ndarray], ys: list[np.ndarray], who: str) -> None:
    if us[0].shape[1] != 1:
        raise ValueError(f"{who}: u must be a single input channel, got {us[0].shape[1]}")
    if ys[0].shape[1] != 1:
        raise ValueError(f"{who}: y must be a single output channel, got {ys[0].shape[1]}")


def as_tf(b, a) -> tuple[np.ndarray, np.ndarray]:
    b = np.atleast_1d(np.asarray(b, dtype=float))
    a = np.atleast_1d(np.asarray(a, dtype=float))
    if b.ndim != 1 or b.size == 0:
        raise ValueError(f"b must be a non-empty 1-D coefficient array, got shape {b.shape}")
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"a must be a non-empty 1-D coefficient array, got shape {a.shape}")
    if a[0] == 0:
        raise ValueError("a[0] must be nonzero (the convention is a[0] == 1)")
    return b / a[0], a / a[0]


def lstsq_qr(Phi: np.ndarray, Y: np.ndarray, who: str, what: str):
    """theta, R (upper triangular), cond(Phi) for min ||Y - Phi theta|| by a Householder QR.
    Raises ValueError when Phi is (numerically) rank-deficient."""
    Q, R = sla.qr(Phi, mode="economic")
    s = sla.svdvals(R)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
    if not cond < RANK_TOL:
        raise ValueError(
            f"{who}: the regression is rank-deficient (condition number {cond:.3g}): {what}"
        )
    theta = sla.solve_triangular(R, Q.T @ Y)
    return theta, R, cond


def cov_from_R(R: np.ndarray, sigma2: float) -> np.ndarray:
    Ri = sla.solve_triangular(R, np.eye(R.shape[0]))
    cov = sigma2 * (Ri @ Ri.T)
    return 0.5 * (cov + cov.T)


class ParameterStats:
    """Standard deviations and confidence intervals from ``theta`` and ``cov``."""

    theta: np.ndarray
    cov: np.ndarray

    @cached_property
    def std(self) -> np.ndarray:
        """(p,) standard deviation of each parameter."""
        return read_only(np.sqrt(np.maximum(np.diag(self.cov), 0.0)))

    def confidence_interval(self, level: float = 0.95) -> np.ndarray:
        """(p, 2) lower and upper bounds of the two-sided normal interval at ``level``."""
        if not 0 < level < 1:
            raise ValueError(f"level must lie in (0, 1), got {level}")
        from scipy.stats import norm

        h = norm.ppf(0.5 + 0.5 * level) * self.std
        return np.stack([self.theta - h, self.theta + h], axis=1)


def lagged_columns(x: np.ndarray, first: int, count: int, t0: int, n_rows: int) -> np.ndarray:
    """(n_rows, count) matrix of x[t - first - j], j = 0..count-1, t = t0..t0+n_rows-1."""
    if count == 0:
        return np.zeros((n_rows, 0))
    start = t0 - first - count + 1
    w = sliding_window_view(x[start : start + n_rows + count - 1], count)
    return w[:, ::-1]
