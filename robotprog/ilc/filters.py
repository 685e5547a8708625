"""Filters the laws apply: the zero-phase low-pass Q, stable approximate inverses, transfer
functions and matrices of them on signals, the process-force model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse
import scipy.sparse.linalg

from robotprog.ilc._common import TF, TFMatrix, as2d, restore

__all__ = [
    "StableInverse",
    "ZeroPhaseLowpass",
    "apply_inverse",
    "apply_tf",
    "apply_tf_matrix",
    "process_force_model",
    "stable_inverse",
    "tf_diagonal",
    "zero_phase_lowpass",
]


_PADS = ("odd", "even", "constant", "zero")


@dataclass(frozen=True, eq=False)
class ZeroPhaseLowpass:
    """Zero-phase Butterworth low-pass (forward-backward), the ILC robustness filter Q.

    cutoff_hz : Hz, the design cut-off of the Butterworth prototype (the forward-backward
    filter has |H|^2: -6 dB there); dt : s; order : of the prototype (the zero-phase
    filter's attenuation is twice its order's). pad : how the record is extended at both
    ends before filtering, over ``padlen`` samples (default: until the slowest pole has
    decayed to 1e-6, at most N - 1):

    - "even" (default): mirror about the edge sample; keeps the edge value;
    - "odd" (scipy's filtfilt default): point reflection, extrapolates the edge slope;
    - "constant": holds the edge value;
    - "zero": no extension and zero initial states, so Q = F'F is symmetric with
      sigma_max(Q) <= 1, at the price of pulling the edges towards zero.

    Why "even" for ILC: the last samples of a record (within the plant's delay and the
    inverse's preview) cannot be corrected, so the update keeps adding to them; a padding
    that extrapolates ("odd", and slowly "constant") feeds that tail back amplified and the
    iteration diverges at the record's end, while mirror and zero padding converge (see
    tests/test_ilc.py). Only "zero" guarantees sigma_max(Q) <= 1, which matters for the
    monotone-convergence bound (:func:`convergence_factor`).

    Except for "zero" the passes start from the filter's steady state for the first sample
    (as filtfilt does), so a record that starts at an offset has no start-up transient.
    The operator is linear in x; :meth:`adjoint` applies its exact transpose.
    """

    cutoff_hz: float
    dt: float
    order: int = 4
    pad: str = "even"
    padlen: int | None = None

    def __post_init__(self) -> None:
        nyquist = 0.5 / self.dt
        if not 0.0 < self.cutoff_hz < nyquist:
            raise ValueError(f"cutoff {self.cutoff_hz} Hz must lie in (0, {nyquist:g}) Hz")
        if self.pad not in _PADS:
            raise ValueError(f"pad must be one of {_PADS}, got {self.pad!r}")

    @property
    def sos(self) -> np.ndarray:
        return scipy.signal.butter(
            self.order, self.cutoff_hz, btype="low", output="sos", fs=1.0 / self.dt
        )

    def magnitude(self, f_hz) -> np.ndarray:
        """Closed-form magnitude of the zero-phase filter at f (Hz): the bilinear-transform
        Butterworth |H|^2 = 1 / (1 + (tan(pi f dt) / tan(pi fc dt))^(2 order))."""
        ratio = np.tan(np.pi * np.asarray(f_hz, float) * self.dt) / np.tan(
            np.pi * self.cutoff_hz * self.dt
        )
        return 1.0 / (1.0 + ratio ** (2 * self.order))

    def _pad_length(self, n: int) -> int:
        if self.pad == "zero" or n < 2:
            return 0
        if self.padlen is not None:
            return int(min(self.padlen, n - 1))
        rho = np.abs(scipy.signal.sos2zpk(self.sos)[1]).max()
        # samples until the slowest pole's transient is down to 1e-6
        return int(min(np.ceil(np.log(1e-6) / np.log(rho)), n - 1))

    def _zi(self, n_cols: int) -> np.ndarray | None:
        if self.pad == "zero":
            return None
        zi = scipy.signal.sosfilt_zi(self.sos)
        return np.repeat(zi[:, :, None], n_cols, axis=2)

    def _extend(self, x: np.ndarray, p: int) -> np.ndarray:
        if p == 0:
            return x
        if self.pad == "odd":
            left, right = 2 * x[0] - x[p:0:-1], 2 * x[-1] - x[-2 : -p - 2 : -1]
        elif self.pad == "even":
            left, right = x[p:0:-1], x[-2 : -p - 2 : -1]
        else:  # constant
            left, right = np.repeat(x[:1], p, axis=0), np.repeat(x[-1:], p, axis=0)
        return np.concatenate([left, x, right])

    def _extend_adjoint(self, v: np.ndarray, n: int, p: int) -> np.ndarray:
        if p == 0:
            return v.copy()
        x = v[p : p + n].copy()
        left, right = v[:p], v[p + n :]
        if self.pad in ("odd", "even"):
            sign = -1.0 if self.pad == "odd" else 1.0
            x[1 : p + 1] += sign * left[::-1]
            x[n - 1 - p : n - 1] += sign * right[::-1]
            if self.pad == "odd":
                x[0] += 2 * left.sum(axis=0)
                x[-1] += 2 * right.sum(axis=0)
        else:
            x[0] += left.sum(axis=0)
            x[-1] += right.sum(axis=0)
        return x

    def _pass(self, v: np.ndarray, zi: np.ndarray | None) -> np.ndarray:
        if zi is None:
            return scipy.signal.sosfilt(self.sos, v, axis=0)
        return scipy.signal.sosfilt(self.sos, v, axis=0, zi=zi * v[0])[0]

    def _pass_adjoint(self, w: np.ndarray, zi: np.ndarray | None) -> np.ndarray:
        # the pass is F v + h v[0] (h: response to the unit initial state), so its transpose
        # is F' w + e_0 (h . w), with F' w = reverse(F reverse(w)) for a Toeplitz F
        out = scipy.signal.sosfilt(self.sos, w[::-1], axis=0)[::-1].copy()
        if zi is not None:
            h = scipy.signal.sosfilt(self.sos, np.zeros(len(w)), zi=zi[:, :, 0])[0]
            out[0] += h @ w
        return out

    def __call__(self, x) -> np.ndarray:
        """Q x for x (N,) or (N, m) (each column filtered)."""
        x2, was_1d = as2d(x)
        n = len(x2)
        p = self._pad_length(n)
        zi = self._zi(x2.shape[1])
        y = self._pass(self._extend(x2, p), zi)
        y = self._pass(y[::-1], zi)[::-1]
        return restore(np.ascontiguousarray(y[p : p + n]), was_1d)

    def adjoint(self, w) -> np.ndarray:
        """Q' w, the exact transpose of :meth:`__call__` (for singular-value estimates)."""
        w2, was_1d = as2d(w)
        n = len(w2)
        p = self._pad_length(n)
        zi = self._zi(w2.shape[1])
        v = np.zeros((n + 2 * p, w2.shape[1]))
        v[p : p + n] = w2
        v = self._pass_adjoint(v[::-1], zi)[::-1]
        v = self._pass_adjoint(v, zi)
        return restore(self._extend_adjoint(v, n, p), was_1d)

    def matrix(self, n: int) -> np.ndarray:
        """The (n, n) matrix of Q on a record of n samples (small n only)."""
        return self(np.eye(n))


def zero_phase_lowpass(
    x, cutoff_hz: float, dt: float, order: int = 4, pad: str = "even", padlen: int | None = None
) -> np.ndarray:
    """Zero-phase Butterworth low-pass of x (N,) or (N, m) along time; see
    :class:`ZeroPhaseLowpass` for the edge padding."""
    return ZeroPhaseLowpass(cutoff_hz, dt, order, pad, padlen)(x)


@dataclass(frozen=True, eq=False)
class StableInverse:
    """A stable approximate inverse of G = b / a: ``num / den`` (powers of z^-1, den[0] = 1)
    applied ``preview`` samples ahead (non-causally over a finite record).

    delay : samples of pure delay in G (leading zeros of b); mirrored : the zeros of G moved
    (original -> new, complex); preview : delay plus the rounded low-frequency group delay
    of the all-pass left by the moved zeros, so that L~ G is about 1 in magnitude and phase
    in the passband.
    """

    num: np.ndarray
    den: np.ndarray
    delay: int
    preview: int
    mirrored: tuple[tuple[complex, complex], ...] = ()

    @property
    def poles(self) -> np.ndarray:
        """Poles of the inverse (z-plane): all strictly inside the unit circle."""
        return np.roots(self.den) if len(self.den) > 1 else np.zeros(0, complex)


def stable_inverse(b, a, max_radius: float = 0.999) -> StableInverse:
    """Stable approximate inverse of the discrete model G = b / a (powers of z^-1).

    Zeros of G outside the unit circle are mirrored inside (z -> 1 / conj(z)); any zero
    still outside ``max_radius`` (on or next to the circle) is pulled in to it. The gain is
    set so that the modified numerator has the DC gain of the original: mirroring keeps
    |G| at every frequency, so L~ = a / b~ satisfies |L~ G| = 1 exactly for mirrored zeros
    (G's remaining phase is an all-pass whose low-frequency delay goes into the preview).
    Raises ValueError when G has no DC gain (a zero at z = 1).
    """
    b = np.atleast_1d(np.asarray(b, dtype=float))
    a = np.atleast_1d(np.asarray(a, dtype=float))
    if a[0] == 0:
        raise ValueError("a[0] must be non-zero")
    scale = np.abs(b).max() if b.size else 0.0
    nonzero = np.flatnonzero(np.abs(b) > 1e-14 * scale) if scale > 0 else []
    if len(nonzero) == 0:
        raise ValueError("G = 0 has no inverse")
    delay = int(nonzero[0])
    bp = np.trim_zeros(b[delay:], "b")
    if abs(bp.sum()) <= 1e-12 * np.abs(bp).sum():
        raise ValueError("G has a zero at z = 1 (no DC gain): no DC-preserving inverse")
    zeros = np.roots(bp) if len(bp) > 1 else np.zeros(0, complex)
    new = zeros.astype(complex)
    outside = np.abs(new) > 1.0
    new[outside] = 1.0 / np.conj(new[outside])
    big = np.abs(new) > max_radius
    new[big] *= max_radius / np.abs(new[big])
    moved = outside | big
    bt = np.real(np.poly(new)) if len(new) else np.ones(1)
    bt = bt * (bp.sum() / bt.sum())
    # group delay at omega = 0 of (1 - z0 q)/(1 - z1 q) is -Re(z0/(1-z0)) + Re(z1/(1-z1))
    z0, z1 = zeros[moved], new[moved]
    extra = float(np.sum(-np.real(z0 / (1 - z0)) + np.real(z1 / (1 - z1))))
    return StableInverse(
        num=a / bt[0],
        den=bt / bt[0],
        delay=delay,
        preview=delay + round(extra),
        mirrored=tuple(zip(z0.tolist(), z1.tolist(), strict=True)),
    )


def apply_inverse(inv: StableInverse, e) -> np.ndarray:
    """L~ e over a finite record: filter e (N,) or (N, m) with num / den from the steady
    state of its first sample, then advance by ``inv.preview`` samples (the record's last
    value is held for the samples looked ahead past the end)."""
    e2, was_1d = as2d(e)
    ext = np.concatenate([e2, np.repeat(e2[-1:], inv.preview, axis=0)])
    zi = scipy.signal.lfilter_zi(inv.num, inv.den)
    if zi.size:
        v = scipy.signal.lfilter(inv.num, inv.den, ext, axis=0, zi=zi[:, None] * ext[0])[0]
    else:
        v = scipy.signal.lfilter(inv.num, inv.den, ext, axis=0)
    return restore(v[inv.preview :], was_1d)


def apply_tf(b, a, x) -> np.ndarray:
    """y = (b / a) x along time, zero initial state, x (N,) or (N, m)."""
    return scipy.signal.lfilter(np.asarray(b, float), np.asarray(a, float), x, axis=0)


def tf_diagonal(tfs: Sequence[TF]) -> dict[tuple[int, int], TF]:
    """Per-axis transfer functions as a diagonal transfer-function matrix."""
    return {(i, i): tf for i, tf in enumerate(tfs)}


def apply_tf_matrix(tfs: TFMatrix, x) -> np.ndarray:
    """y_i = sum_j G_ij x_j for a transfer-function matrix {(i, j): (b, a)} (missing entries
    are zero); x (N, m) -> y (N, m)."""
    x2, was_1d = as2d(x)
    y = np.zeros_like(x2)
    for (i, j), (b, a) in tfs.items():
        y[:, i] += apply_tf(b, a, x2[:, j])
    return restore(y, was_1d)


def process_force_model(gain: float, tau: float, dt: float) -> TF:
    """Discrete (zero-order hold) G_M(s) = K s / (1 + tau s)^2: process force (N) from the
    feed position (mm) through its velocity. gain : N s / mm; tau : s (short against the
    milling dynamics; keeps G_M strictly proper)."""
    num, den, _ = scipy.signal.cont2discrete(
        ([gain, 0.0], [tau**2, 2 * tau, 1.0]), dt, method="zoh"
    )
    b = np.atleast_1d(np.squeeze(num))
    b[np.abs(b) < 1e-15 * np.abs(b).max()] = 0.0
    return b / den[0], den / den[0]
