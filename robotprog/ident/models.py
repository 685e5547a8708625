"""Identified models used: simulation, one-step prediction, frequency responses, poles and
resonances, fit figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal as ssig

from robotprog.ident._common import as_tf, positive_arg

__all__ = [
    "Resonance",
    "freqresp_ss",
    "freqresp_tf",
    "nrmse_fit",
    "pole_frequency_damping",
    "poles",
    "predict",
    "resonances",
    "simulate",
]


def simulate(b, a, u) -> np.ndarray:
    """y = B(q) / A(q) u from rest (zero initial state): ``scipy.signal.lfilter(b, a, u)``
    along axis 0. u : (N,) or (N, k), every column filtered alike; y has u's shape."""
    b, a = as_tf(b, a)
    u = np.asarray(u, dtype=float)
    if u.ndim not in (1, 2):
        raise ValueError(f"u must have shape (N,) or (N, k), got {u.shape}")
    return ssig.lfilter(b, a, u, axis=0)


def predict(b, a, u, y) -> np.ndarray:
    """One-step-ahead ARX prediction y_hat[t] = (1 - A(q)) y[t] + B(q) u[t], with samples
    before t = 0 taken as zero. u, y : (N,) (or matching (N, k)); returns y's shape."""
    b, a = as_tf(b, a)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim not in (1, 2):
        raise ValueError(
            f"u and y must have the same shape (N,) or (N, k), got {u.shape}, {y.shape}"
        )
    ar = np.concatenate([[0.0], -a[1:]])
    return ssig.lfilter(b, [1.0], u, axis=0) + ssig.lfilter(ar, [1.0], y, axis=0)


def freqresp_tf(b, a, f, dt: float) -> np.ndarray:
    """G(e^{j 2 pi f dt}) = B(z^-1) / A(z^-1) at the frequencies f (Hz). Returns (nf,) complex
    (the shape of f)."""
    b, a = as_tf(b, a)
    dt = positive_arg(dt, "dt")
    f = np.asarray(f, dtype=float)
    zi = np.exp(-2j * np.pi * f * dt)  # z^-1
    return np.polyval(b[::-1], zi) / np.polyval(a[::-1], zi)


def _ss(A, B, C, D) -> tuple[np.ndarray, ...]:
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    D = np.asarray(D, dtype=float)
    n = A.shape[0]
    if A.ndim != 2 or A.shape != (n, n):
        raise ValueError(f"A must be square (n, n), got {A.shape}")
    B = B.reshape(n, -1) if B.ndim < 2 else B
    C = C.reshape(-1, n) if C.ndim < 2 else C
    if B.ndim != 2 or B.shape[0] != n:
        raise ValueError(f"B must have shape ({n}, m), got {B.shape}")
    if C.ndim != 2 or C.shape[1] != n:
        raise ValueError(f"C must have shape (l, {n}), got {C.shape}")
    D = np.broadcast_to(D, (C.shape[0], B.shape[1])) if D.ndim < 2 else D
    if D.shape != (C.shape[0], B.shape[1]):
        raise ValueError(f"D must have shape ({C.shape[0]}, {B.shape[1]}), got {D.shape}")
    return A, B, C, np.array(D)


def freqresp_ss(A, B, C, D, f, dt: float) -> np.ndarray:
    """C (zI - A)^-1 B + D at z = e^{j 2 pi f dt}, f (nf,) Hz. Returns (nf, l, m) complex,
    for SISO too (``[:, 0, 0]`` is the scalar response)."""
    A, B, C, D = _ss(A, B, C, D)
    dt = positive_arg(dt, "dt")
    f = np.atleast_1d(np.asarray(f, dtype=float))
    if f.ndim != 1:
        raise ValueError(f"f must be 1-D, got shape {f.shape}")
    z = np.exp(2j * np.pi * f * dt)
    n = A.shape[0]
    if n == 0:
        return np.broadcast_to(D.astype(complex), (f.size, *D.shape)).copy()
    M = z[:, None, None] * np.eye(n) - A
    X = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (f.size, *B.shape)))
    return C @ X + D


def poles(model) -> np.ndarray:
    """Discrete-time poles (z-plane) of ``(b, a)``, ``(A, B, C, D)`` or a result of
    :func:`arx`, :func:`fir` or :func:`n4sid`."""
    if hasattr(model, "poles"):
        return np.asarray(model.poles)
    if isinstance(model, tuple | list) and len(model) == 2:
        _, a = as_tf(*model)
        return np.roots(a) if a.size > 1 else np.zeros(0, complex)
    if isinstance(model, tuple | list) and len(model) == 4:
        A = _ss(*model)[0]
        return np.linalg.eigvals(A) if A.size else np.zeros(0, complex)
    raise ValueError("model must be (b, a), (A, B, C, D) or an identification result")


def pole_frequency_damping(p, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Natural frequency (Hz) and damping ratio of discrete poles p through s = ln(p) / dt:
    f_n = |s| / (2 pi), zeta = -Re(s) / |s|. A pole at z = 0 gives (inf, 1); an unstable
    pole has zeta < 0."""
    dt = positive_arg(dt, "dt")
    p = np.asarray(p, dtype=complex)
    fn = np.full(p.shape, np.inf)
    zeta = np.ones(p.shape)
    ok = np.abs(p) > 0
    s = np.log(p[ok]) / dt
    wn = np.abs(s)
    fn[ok] = wn / (2 * np.pi)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(wn > 0, -s.real / wn, -1.0)  # p = 1 exactly: an integrator
    zeta[ok] = z
    return fn, zeta


@dataclass(frozen=True, eq=False)
class Resonance:
    """A lightly damped complex pole pair: natural frequency (Hz), damping ratio, damped
    frequency (Hz) f_n sqrt(1 - zeta^2), and the z-plane pole with positive imaginary part."""

    frequency: float
    damping: float
    damped_frequency: float
    pole: complex


def resonances(
    model,
    dt: float,
    max_damping: float = 0.2,
    f_min: float = 0.0,
    f_max: float | None = None,
) -> tuple[Resonance, ...]:
    """The lightly damped poles of a discrete model, sorted by natural frequency.

    model: ``(b, a)``, ``(A, B, C, D)`` or an :func:`arx` / :func:`n4sid` result. A pole pair
    is kept when its imaginary part is positive (one per conjugate pair; real poles are no
    resonance), its damping ratio is below ``max_damping`` (unstable poles, zeta < 0, are
    kept: they are the least damped of all) and f_min <= f_n <= f_max (Hz).
    """
    dt = positive_arg(dt, "dt")
    if not 0 < max_damping <= 1:
        raise ValueError(f"max_damping must lie in (0, 1], got {max_damping}")
    p = poles(model)
    p = p[p.imag > 1e-12 * np.maximum(1.0, np.abs(p))]
    fn, zeta = pole_frequency_damping(p, dt)
    f_hi = np.inf if f_max is None else float(f_max)
    keep = (zeta < max_damping) & (fn >= f_min) & (fn <= f_hi)
    order = np.argsort(fn[keep])
    out = []
    for pk, fk, zk in zip(p[keep][order], fn[keep][order], zeta[keep][order], strict=True):
        fd = fk * np.sqrt(max(0.0, 1 - zk**2))
        out.append(Resonance(float(fk), float(zk), float(fd), complex(pk)))
    return tuple(out)


def nrmse_fit(y, y_hat) -> float | np.ndarray:
    """Fit % = 100 (1 - ||y - y_hat|| / ||y - mean(y)||) per channel (along axis 0), as
    system-identification tools report it: 100 is perfect, 0 is no better than the mean,
    negative is worse. y, y_hat : (N,) gives a float, (N, m) gives (m,)."""
    y = np.asarray(y, dtype=float)
    y_hat = np.asarray(y_hat, dtype=float)
    if y.shape != y_hat.shape:
        raise ValueError(f"y and y_hat must have the same shape, got {y.shape} and {y_hat.shape}")
    if y.ndim not in (1, 2) or y.shape[0] < 2:
        raise ValueError(f"y must have shape (N,) or (N, m) with N >= 2, got {y.shape}")
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    if np.any(den == 0):
        raise ValueError("y is constant in a channel: the fit is undefined")
    fit = 100.0 * (1.0 - np.linalg.norm(y - y_hat, axis=0) / den)
    return float(fit) if y.ndim == 1 else fit
