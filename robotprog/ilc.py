"""Offline iterative learning control (ILC) laws: the robot program's reference is run,
its path error measured and the reference corrected, iteration after iteration.

Pure functions on sampled signals; the plant is whatever the caller simulates or measures.
Four laws, after the papers in the project's digest:

- arm-side ILC (milling, tracker measurement): ``u+ = Q(u + L~ (I - G_K G_M) e)`` with
  ``L~`` a stable approximate inverse of the controlled robot ``G_R``
  (:func:`arm_side_update`, :func:`stable_inverse`);
- force-measurement ILC (no tracker): the same update on ``e = r - y_r - G_K f``, the
  resolver-side output plus compliance times measured force
  (:func:`force_measurement_error`); it cannot see a constant (kinematic) offset;
- norm-optimal ILC on a linear time-varying model along the path:
  ``u+ = Q(u + L e)``, ``L = (G'VG + W)^-1 G'V``, computed in O(N) by a Riccati recursion
  (state-space models) or a banded solve (time-varying ARX models), never with lifted
  N x N matrices (:func:`norm_optimal`); its monotone-convergence quantity
  ``sigma_max(Q(I - L G))`` (:func:`convergence_factor`);
- ELS-regularised ILC on an impulse-response model (:func:`els_update`).

:func:`run_ilc` iterates any of them, records the error per iteration and stops with a
reason when the error grows.

Conventions. Discrete SISO transfer functions are ``(b, a)`` in powers of z^-1 as in
``scipy.signal.lfilter(b, a, u)``, ``a[0] == 1``, delay = leading zeros of ``b``.
State-space models x[t+1] = A x[t] + B u[t], y = C x + D u, time-varying ones stacked
along a leading time axis: A (N, n, n), B (N, n, m), C (N, p, n), D (N, p, m), x[0] = 0.
Signals are (N,) or (N, m) (one column per axis) sampled at ``dt`` s; errors in mm or rad.
A lifted vector is the (N, m) signal flattened time-major (row-major).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse
import scipy.sparse.linalg

__all__ = [
    "LTVARX",
    "ConvergenceCheck",
    "ILCResult",
    "IterationRecord",
    "LTVStateSpace",
    "NormOptimalILC",
    "StableInverse",
    "Status",
    "ZeroPhaseLowpass",
    "apply_inverse",
    "apply_tf",
    "apply_tf_matrix",
    "arm_side_update",
    "arx_from_tf",
    "cartesian_to_joint",
    "convergence_factor",
    "els_correction",
    "els_update",
    "error_stats",
    "force_measurement_error",
    "hat_weights",
    "interpolate_arx",
    "interpolate_state_space",
    "norm_optimal",
    "path_distance",
    "process_force_model",
    "run_ilc",
    "stable_inverse",
    "tf_diagonal",
    "zero_phase_lowpass",
]

TF = tuple[np.ndarray, np.ndarray]  # (b, a) in powers of z^-1
TFMatrix = Mapping[tuple[int, int], TF]  # (output axis i, input axis j) -> (b, a)


def _as2d(x) -> tuple[np.ndarray, bool]:
    """(N,) or (N, m) -> (N, m) float and whether the input was 1-D."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        return x[:, None], True
    if x.ndim != 2:
        raise ValueError(f"signals are (N,) or (N, m), got shape {x.shape}")
    return x, False


def _restore(x: np.ndarray, was_1d: bool) -> np.ndarray:
    return x[:, 0] if was_1d else x


# ---------------------------------------------------------------------------------------
# Filters: the Q filter and the stable approximate inverse
# ---------------------------------------------------------------------------------------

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
        x2, was_1d = _as2d(x)
        n = len(x2)
        p = self._pad_length(n)
        zi = self._zi(x2.shape[1])
        y = self._pass(self._extend(x2, p), zi)
        y = self._pass(y[::-1], zi)[::-1]
        return _restore(np.ascontiguousarray(y[p : p + n]), was_1d)

    def adjoint(self, w) -> np.ndarray:
        """Q' w, the exact transpose of :meth:`__call__` (for singular-value estimates)."""
        w2, was_1d = _as2d(w)
        n = len(w2)
        p = self._pad_length(n)
        zi = self._zi(w2.shape[1])
        v = np.zeros((n + 2 * p, w2.shape[1]))
        v[p : p + n] = w2
        v = self._pass_adjoint(v[::-1], zi)[::-1]
        v = self._pass_adjoint(v, zi)
        return _restore(self._extend_adjoint(v, n, p), was_1d)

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
    e2, was_1d = _as2d(e)
    ext = np.concatenate([e2, np.repeat(e2[-1:], inv.preview, axis=0)])
    zi = scipy.signal.lfilter_zi(inv.num, inv.den)
    if zi.size:
        v = scipy.signal.lfilter(inv.num, inv.den, ext, axis=0, zi=zi[:, None] * ext[0])[0]
    else:
        v = scipy.signal.lfilter(inv.num, inv.den, ext, axis=0)
    return _restore(v[inv.preview :], was_1d)


# ---------------------------------------------------------------------------------------
# Transfer-function blocks and the milling ILC laws (arm-side and force measurement)
# ---------------------------------------------------------------------------------------


def apply_tf(b, a, x) -> np.ndarray:
    """y = (b / a) x along time, zero initial state, x (N,) or (N, m)."""
    return scipy.signal.lfilter(np.asarray(b, float), np.asarray(a, float), x, axis=0)


def tf_diagonal(tfs: Sequence[TF]) -> dict[tuple[int, int], TF]:
    """Per-axis transfer functions as a diagonal transfer-function matrix."""
    return {(i, i): tf for i, tf in enumerate(tfs)}


def apply_tf_matrix(tfs: TFMatrix, x) -> np.ndarray:
    """y_i = sum_j G_ij x_j for a transfer-function matrix {(i, j): (b, a)} (missing entries
    are zero); x (N, m) -> y (N, m)."""
    x2, was_1d = _as2d(x)
    y = np.zeros_like(x2)
    for (i, j), (b, a) in tfs.items():
        y[:, i] += apply_tf(b, a, x2[:, j])
    return _restore(y, was_1d)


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
    u2, was_1d = _as2d(u)
    e2, _ = _as2d(e)
    if len(inverses) != e2.shape[1]:
        raise ValueError(f"one inverse per axis: got {len(inverses)} for {e2.shape[1]} axes")
    v = e2
    if g_k is not None and g_m is not None:
        v = e2 - apply_tf_matrix(g_k, apply_tf_matrix(g_m, e2))
    step = np.column_stack([apply_inverse(inv, v[:, i]) for i, inv in enumerate(inverses)])
    out = u2 + step
    if q is not None:
        out = q(out)
    return _restore(out, was_1d)


def force_measurement_error(r, y_r, f, g_k: TFMatrix) -> np.ndarray:
    """Error estimate of the force-measurement ILC, e = r - y_r - G_K f.

    r : (N, m) reference, mm; y_r : (N, m) position from the joint resolvers through the
    nominal kinematics, mm; f : (N, m) measured force, N; g_k : compliance, N -> mm. The
    estimate of the arm-side position y_r + G_K f holds no information on an arm-side
    error that neither the resolvers nor the force sensor see (a kinematic offset), so the
    update (:func:`arm_side_update` on this error) leaves such an offset in place.
    """
    r2, was_1d = _as2d(r)
    return _restore(r2 - _as2d(y_r)[0] - _as2d(apply_tf_matrix(g_k, f))[0], was_1d)


# ---------------------------------------------------------------------------------------
# Linear time-varying models along the path
# ---------------------------------------------------------------------------------------


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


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
            object.__setattr__(self, name, _ro(getattr(self, name)))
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
        a, b = _ro(self.a), _ro(self.b)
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
        return _lower_band(self._A_lift)

    @cached_property
    def _at_banded(self) -> tuple[np.ndarray, int]:
        return _upper_band(self._A_lift.T.tocsr())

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


def _lower_band(M) -> tuple[np.ndarray, int]:
    M = M.tocoo()
    kl = int((M.row - M.col).max(initial=0))
    ab = np.zeros((kl + 1, M.shape[1]))
    ab[M.row - M.col, M.col] = M.data
    return ab, kl


def _upper_band(M) -> tuple[np.ndarray, int]:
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


# ---------------------------------------------------------------------------------------
# Norm-optimal ILC
# ---------------------------------------------------------------------------------------


def _weights(value, N: int, k: int, name: str, strict: bool) -> np.ndarray:
    w = np.asarray(value, float)
    if w.ndim == 0:
        w = np.full((N, k), float(w))
    elif w.shape == (N,):
        w = np.repeat(w[:, None], k, axis=1)
    elif w.shape != (N, k):
        raise ValueError(f"{name} must be a scalar, (N,) or (N, {k}); got {w.shape}")
    if (w <= 0).any() if strict else (w < 0).any():
        raise ValueError(f"{name} must be {'positive' if strict else 'non-negative'}")
    return w


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Stacked a @ b; an outer product (inner size 1) by broadcasting, much faster than
    numpy's matmul on many tiny matrices."""
    return a * b if a.shape[-1] == 1 else a @ b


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
            ab, _ = _lower_band(scipy.sparse.tril(S))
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
        Qx, St = _mm(CtV, C), _mm(CtV, D).swapaxes(-1, -2)
        R = _mm(self.DtV, D) + self.w[..., None] * np.eye(m)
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
        self.F = A - _mm(B, self.K)
        self.E = (C - _mm(D, self.K)).swapaxes(-1, -2) * self.v[:, :, None, :]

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
        r2, was_1d = _as2d(r)
        rs = self._split(r2, "p")
        zs = [None] * len(rs) if z is None else self._split(_as2d(z)[0], "m")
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
        return _restore(np.concatenate(out, axis=1), was_1d)

    def learn(self, e) -> np.ndarray:
        """L e, the input step that minimises the model-predicted next error."""
        return self.solve(e)

    def update(self, u, e, q: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """u+ = Q(u + L e) for u (N, m) and e (N, p) (e = measured error d - G u)."""
        out = np.asarray(u, float) + self.learn(e)
        return out if q is None else q(out)

    def simulate(self, u) -> np.ndarray:
        """The model's output G u (N, p) for u (N, m)."""
        u2, was_1d = _as2d(u)
        ys = [b.simulate(ui) for b, ui in zip(self.blocks, self._split(u2, "m"), strict=True)]
        return _restore(np.concatenate(ys, axis=1), was_1d)

    def adjoint(self, y) -> np.ndarray:
        """G' y (N, m) for y (N, p)."""
        y2, was_1d = _as2d(y)
        us = [b.adjoint(yi) for b, yi in zip(self.blocks, self._split(y2, "p"), strict=True)]
        return _restore(np.concatenate(us, axis=1), was_1d)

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
    v = _weights(V, N, p, "V", strict=method == "banded")
    w = _weights(W, N, m, "W", strict=True)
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


# ---------------------------------------------------------------------------------------
# Monotone convergence: sigma_max(Q (I - L G))
# ---------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------
# ELS-regularised ILC on an impulse-response model
# ---------------------------------------------------------------------------------------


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
    e2, was_1d = _as2d(e)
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
    return _restore(out, was_1d)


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


# ---------------------------------------------------------------------------------------
# Iteration driver
# ---------------------------------------------------------------------------------------


class Status(StrEnum):
    """COMPLETED: all iterations ran; CONVERGED: the error reached the tolerance;
    DIVERGED: the error grew beyond the tolerance (the best input is returned);
    NOT_MONOTONE: the given convergence factor is >= 1, nothing was run."""

    COMPLETED = "COMPLETED"
    CONVERGED = "CONVERGED"
    DIVERGED = "DIVERGED"
    NOT_MONOTONE = "NOT_MONOTONE"


@dataclass(frozen=True, eq=False)
class IterationRecord:
    """Error of one run: rms and max over all axes, per-axis rms and max (m,)."""

    iteration: int
    rms: float
    max: float
    rms_axis: np.ndarray
    max_axis: np.ndarray


def error_stats(e, iteration: int = 0) -> IterationRecord:
    """RMS and max |e| of an error (N,) or (N, m), overall and per axis."""
    e2, _ = _as2d(e)
    a = np.abs(e2)
    return IterationRecord(iteration, float(np.sqrt(np.mean(e2**2))), float(a.max()),
                           np.sqrt(np.mean(e2**2, axis=0)), a.max(axis=0))  # fmt: skip


@dataclass(frozen=True, eq=False)
class ILCResult:
    """u : the best input (lowest RMS error) of the runs; e : its error; best : its
    iteration; history : one record per run (run 0 is u0); inputs, errors : every run's;
    status, message : why the iteration stopped."""

    u: np.ndarray
    e: np.ndarray
    best: int
    history: tuple[IterationRecord, ...]
    inputs: tuple[np.ndarray, ...]
    errors: tuple[np.ndarray, ...]
    status: Status
    message: str

    @property
    def ok(self) -> bool:
        return self.status in (Status.COMPLETED, Status.CONVERGED)

    @property
    def rms(self) -> np.ndarray:
        return np.array([h.rms for h in self.history])


def run_ilc(
    plant_step: Callable[[np.ndarray], np.ndarray],
    update: Callable[[np.ndarray, np.ndarray], np.ndarray],
    u0,
    r,
    iterations: int,
    *,
    growth_tol: float = 0.05,
    atol: float = 0.0,
    sigma: float | ConvergenceCheck | None = None,
) -> ILCResult:
    """Iterate an ILC law: run the plant, measure, update the input.

    plant_step(u) -> y : the measured output (N, m) for input u (a simulation or a real
    run); the error is e = r - y. update(u, e) -> u+ : one of the laws (e.g.
    ``lambda u, e: ilc.update(u, e, q)``). u0 : the first input; r : (N, m) reference;
    iterations : number of updates. Stops early with DIVERGED when the RMS error exceeds
    (1 + growth_tol) times the best so far (returning the best input, not the last), with
    CONVERGED when it falls to ``atol``, and does not start (NOT_MONOTONE) when ``sigma``
    (the monotone-convergence quantity, a number or a :class:`ConvergenceCheck`) is >= 1.
    """
    u = np.asarray(u0, float)
    r = np.asarray(r, float)
    if sigma is not None:
        s = sigma.sigma if isinstance(sigma, ConvergenceCheck) else float(sigma)
        if not s < 1.0:
            e = r - plant_step(u)
            return ILCResult(u, e, 0, (error_stats(e, 0),), (u,), (e,), Status.NOT_MONOTONE,
                             f"sigma_max(Q(I - L G)) = {s:.6g} >= 1: monotone convergence "
                             "is not guaranteed; not iterating")  # fmt: skip
    inputs, errors, history = [], [], []
    status, message = Status.COMPLETED, f"{iterations} iterations"
    for k in range(iterations + 1):
        e = r - plant_step(u)
        rec = error_stats(e, k)
        inputs.append(u)
        errors.append(e)
        history.append(rec)
        best = min(history, key=lambda h: h.rms)
        if rec.rms > (1.0 + growth_tol) * best.rms:
            status = Status.DIVERGED
            message = (f"RMS error grew to {rec.rms:.4g} at iteration {k}, more than "
                       f"{growth_tol:.0%} above the best {best.rms:.4g} (iteration "
                       f"{best.iteration}); stopped and kept the best input")  # fmt: skip
            break
        if rec.rms <= atol:
            status, message = Status.CONVERGED, f"RMS error {rec.rms:.4g} <= {atol:g}"
            break
        if k < iterations:
            u = np.asarray(update(u, e), float)
    b = min(range(len(history)), key=lambda i: history[i].rms)
    return ILCResult(inputs[b], errors[b], b, tuple(history), tuple(inputs), tuple(errors),
                     status, message)  # fmt: skip
