"""System identification on sampled signals: excitation, ARX, FIR, subspace, frequency response.

The toolbox the offline ILC laws use on identified models. Everything here works on plain
arrays and never imports the robot model.

Conventions (fixed, the ILC code relies on them):

- A discrete SISO transfer function is ``(b, a)``: coefficient arrays in powers of z^-1,
  exactly ``scipy.signal.lfilter(b, a, u)``, ``a[0] == 1``. An input delay nk is nk leading
  zeros in ``b``.
- A state-space model is ``(A, B, C, D)``: x[t+1] = A x[t] + B u[t], y[t] = C x[t] + D u[t];
  the sample time ``dt`` (s) travels alongside.
- Signals are (N,) for one channel or (N, m) for m channels, sampled every ``dt`` seconds.
  Several experiments are passed as a list of such arrays (``u=[u1, u2]``, ``y=[y1, y2]``);
  no regressor or Hankel column then straddles two experiments.

Every estimator returns a frozen result holding what is needed to trust it (residual
variance, parameter covariance and/or the condition number of its regression, singular
values) and raises ``ValueError`` naming the argument at fault for bad shapes or too little
data. Frequencies are in Hz throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.linalg as sla
import scipy.optimize as sopt
import scipy.signal as ssig
from numpy.lib.stride_tricks import sliding_window_view
from scipy.special import expit

__all__ = [
    "ETFE",
    "FIR_KINDS",
    "ARXResult",
    "Chirp",
    "FIRResult",
    "Multisine",
    "Resonance",
    "SubspaceResult",
    "arx",
    "chirp",
    "etfe_periodic",
    "fir",
    "freqresp_ss",
    "freqresp_tf",
    "multisine",
    "n4sid",
    "nrmse_fit",
    "pole_frequency_damping",
    "poles",
    "predict",
    "resonances",
    "simulate",
]

FIR_KINDS = ("ls", "ridge", "tc", "dc")  # the estimate kinds fir() returns
_RANK_TOL = 1e12  # condition number past which a regression counts as rank-deficient


def _ro(x) -> np.ndarray:
    """A read-only float (or complex) copy of x."""
    a = np.array(x)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------------------------
# Argument checks
# --------------------------------------------------------------------------------------------


def _int_arg(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _positive(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def _signal(x, name: str, *, channels: int | None = None) -> np.ndarray:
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


def _is_experiment_list(x) -> bool:
    """A list/tuple of arrays (experiments), not a plain list of samples."""
    return isinstance(x, list | tuple) and len(x) > 0 and all(np.ndim(e) >= 1 for e in x)


def _experiments(u, y) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(u, y) as matching lists of (N_e, m) and (N_e, l) arrays, one per experiment."""
    u_many, y_many = _is_experiment_list(u), _is_experiment_list(y)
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
        ua = _signal(ue, f"u{tag}", channels=us_out[0].shape[1] if us_out else None)
        ya = _signal(ye, f"y{tag}", channels=ys_out[0].shape[1] if ys_out else None)
        if ua.shape[0] != ya.shape[0]:
            raise ValueError(
                f"u{tag} and y{tag} must have the same number of samples, "
                f"got {ua.shape[0]} and {ya.shape[0]}"
            )
        us_out.append(ua)
        ys_out.append(ya)
    return us_out, ys_out


def _siso(us: list[np.ndarray], ys: list[np.ndarray], who: str) -> None:
    if us[0].shape[1] != 1:
        raise ValueError(f"{who}: u must be a single input channel, got {us[0].shape[1]}")
    if ys[0].shape[1] != 1:
        raise ValueError(f"{who}: y must be a single output channel, got {ys[0].shape[1]}")


def _tf(b, a) -> tuple[np.ndarray, np.ndarray]:
    b = np.atleast_1d(np.asarray(b, dtype=float))
    a = np.atleast_1d(np.asarray(a, dtype=float))
    if b.ndim != 1 or b.size == 0:
        raise ValueError(f"b must be a non-empty 1-D coefficient array, got shape {b.shape}")
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"a must be a non-empty 1-D coefficient array, got shape {a.shape}")
    if a[0] == 0:
        raise ValueError("a[0] must be nonzero (the convention is a[0] == 1)")
    return b / a[0], a / a[0]


# --------------------------------------------------------------------------------------------
# Excitation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Chirp:
    """A swept sine. t, u, f_inst : (N,) s, input units, Hz (closed-form instantaneous
    frequency); dt in s; method "linear" or "logarithmic"."""

    t: np.ndarray
    u: np.ndarray
    f_inst: np.ndarray
    dt: float
    method: str


def _fade(n: int, ramp: int) -> np.ndarray:
    """(n,) raised-cosine fade-in over the first `ramp` samples, 1 after."""
    w = np.ones(n)
    if ramp > 0:
        w[:ramp] = 0.5 - 0.5 * np.cos(np.pi * np.arange(ramp) / ramp)
    return w


def chirp(
    dt: float,
    duration: float,
    f0: float,
    f1: float,
    amplitude: float,
    method: str = "logarithmic",
    ramp: float = 0.0,
) -> Chirp:
    """Swept sine u(t) = amplitude * sin(phi(t)) sampled at t = k dt, k = 0..N-1,
    N = round(duration / dt).

    Linear: f(t) = f0 + (f1 - f0) t / T; logarithmic: f(t) = f0 (f1 / f0)^(t / T), with
    T = duration and phi(t) = 2 pi * integral of f, phi(0) = 0 (the sweep starts at zero).
    ``ramp`` (s) fades the sweep in and out with raised-cosine tapers so that the
    commanded motion starts and ends smoothly; 0 keeps the plain sweep.
    """
    dt = _positive(dt, "dt")
    T = _positive(duration, "duration")
    amplitude = _positive(amplitude, "amplitude")
    nyquist = 0.5 / dt
    f0, f1 = float(f0), float(f1)
    for name, f in (("f0", f0), ("f1", f1)):
        if not np.isfinite(f) or f < 0 or f >= nyquist:
            raise ValueError(f"{name} must lie in [0, Nyquist = {nyquist:g} Hz), got {f}")
    n = round(T / dt)
    if n < 2:
        raise ValueError(f"duration {T} s is shorter than two samples of dt = {dt} s")
    t = np.arange(n) * dt
    if method == "linear":
        f_inst = f0 + (f1 - f0) * t / T
        phi = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / T)
    elif method == "logarithmic":
        if f0 <= 0 or f1 <= 0:
            raise ValueError("a logarithmic chirp needs f0 > 0 and f1 > 0")
        if f0 == f1:
            f_inst = np.full(n, f0)
            phi = 2 * np.pi * f0 * t
        else:
            k = np.log(f1 / f0)
            f_inst = f0 * np.exp(k * t / T)
            phi = 2 * np.pi * f0 * T / k * np.expm1(k * t / T)
    else:
        raise ValueError(f'method must be "linear" or "logarithmic", got {method!r}')
    ramp_n = round(float(ramp) / dt)
    if ramp < 0 or 2 * ramp_n > n:
        raise ValueError(f"ramp must lie in [0, duration / 2], got {ramp}")
    w = _fade(n, ramp_n) * _fade(n, ramp_n)[::-1]
    u = amplitude * w * np.sin(phi)
    return Chirp(t=_ro(t), u=_ro(u), f_inst=_ro(f_inst), dt=dt, method=method)


@dataclass(frozen=True, eq=False)
class Multisine:
    """A periodic multisine experiment.

    t, u : (ramp_samples + periods * period_samples,) s and input units. u[:ramp_samples]
    is the last part of a period faded in, so that u[ramp_samples:] is exactly periodic
    from its first sample. lines : (F,) int DFT bins of one period (frequency
    lines * df, df = 1 / (period_samples dt)); freqs : (F,) Hz; phases : (F,) rad of the
    cosines; amplitude: peak |u| of the periodic part; crest_factor = peak / rms of a period.
    """

    t: np.ndarray
    u: np.ndarray
    dt: float
    period_samples: int
    periods: int
    ramp_samples: int
    lines: np.ndarray
    freqs: np.ndarray
    phases: np.ndarray
    amplitude: float
    crest_factor: float

    @property
    def df(self) -> float:
        """Frequency resolution of one period, Hz."""
        return 1.0 / (self.period_samples * self.dt)

    @property
    def period(self) -> np.ndarray:
        """(period_samples,) one period of the steady-state signal."""
        s = self.ramp_samples
        return self.u[s : s + self.period_samples]


def multisine(
    dt: float,
    period_samples: int,
    periods: int,
    f_min: float,
    f_max: float,
    amplitude: float,
    seed: int | np.random.Generator = 0,
    crest: str = "schroeder",
    ramp_samples: int = 0,
) -> Multisine:
    """Periodic multisine with equal-amplitude cosines on every DFT line of one period whose
    frequency lies in [f_min, f_max] (DC and Nyquist never excited), scaled so that the peak
    of the periodic part is ``amplitude``.

    crest="schroeder": Schroeder phases phi_k = -pi k (k - 1) / F (low crest factor,
    deterministic); crest="random": phases uniform in [0, 2 pi) from ``seed``.
    ``ramp_samples`` > 0 prepends that many samples of the signal's own periodic past,
    faded in by a raised cosine, so an experiment starts from zero without a step.
    """
    dt = _positive(dt, "dt")
    P = _int_arg(period_samples, "period_samples", 4)
    periods = _int_arg(periods, "periods", 1)
    ramp = _int_arg(ramp_samples, "ramp_samples", 0)
    amplitude = _positive(amplitude, "amplitude")
    f_min, f_max = float(f_min), float(f_max)
    if not (np.isfinite(f_min) and np.isfinite(f_max)) or f_min < 0 or f_max < f_min:
        raise ValueError(f"need 0 <= f_min <= f_max, got f_min={f_min}, f_max={f_max}")
    df = 1.0 / (P * dt)
    k = np.arange(1, (P - 1) // 2 + 1)  # strictly below Nyquist
    f = k * df
    tol = 1e-9 * df
    sel = (f >= f_min - tol) & (f <= f_max + tol)
    lines = k[sel]
    if lines.size == 0:
        raise ValueError(
            f"no DFT line of a {P}-sample period (df = {df:g} Hz, Nyquist {0.5 / dt:g} Hz) "
            f"lies in [f_min, f_max] = [{f_min:g}, {f_max:g}] Hz"
        )
    F = lines.size
    if crest == "schroeder":
        idx = np.arange(1, F + 1)
        phases = -np.pi * idx * (idx - 1) / F
    elif crest == "random":
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        phases = rng.uniform(0, 2 * np.pi, F)
    else:
        raise ValueError(f'crest must be "schroeder" or "random", got {crest!r}')
    X = np.zeros(P // 2 + 1, complex)
    X[lines] = 0.5 * P * np.exp(1j * phases)
    period = np.fft.irfft(X, P)  # sum_k cos(2 pi k n / P + phi_k)
    peak = np.max(np.abs(period))
    period *= amplitude / peak
    crest_factor = float(amplitude / np.sqrt(np.mean(period**2)))
    if ramp:
        lead = period[np.arange(-ramp, 0) % P] * _fade(ramp, ramp)  # the periodic past
    else:
        lead = np.zeros(0)
    u = np.concatenate([lead, np.tile(period, periods)])
    return Multisine(
        t=_ro(np.arange(u.size) * dt),
        u=_ro(u),
        dt=dt,
        period_samples=P,
        periods=periods,
        ramp_samples=ramp,
        lines=_ro(lines),
        freqs=_ro(lines * df),
        phases=_ro(np.mod(phases, 2 * np.pi)),
        amplitude=amplitude,
        crest_factor=crest_factor,
    )


# --------------------------------------------------------------------------------------------
# Transfer-function helpers
# --------------------------------------------------------------------------------------------


def simulate(b, a, u) -> np.ndarray:
    """y = B(q) / A(q) u from rest (zero initial state): ``scipy.signal.lfilter(b, a, u)``
    along axis 0. u : (N,) or (N, k), every column filtered alike; y has u's shape."""
    b, a = _tf(b, a)
    u = np.asarray(u, dtype=float)
    if u.ndim not in (1, 2):
        raise ValueError(f"u must have shape (N,) or (N, k), got {u.shape}")
    return ssig.lfilter(b, a, u, axis=0)


def predict(b, a, u, y) -> np.ndarray:
    """One-step-ahead ARX prediction y_hat[t] = (1 - A(q)) y[t] + B(q) u[t], with samples
    before t = 0 taken as zero. u, y : (N,) (or matching (N, k)); returns y's shape."""
    b, a = _tf(b, a)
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
    b, a = _tf(b, a)
    dt = _positive(dt, "dt")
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
    dt = _positive(dt, "dt")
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
        _, a = _tf(*model)
        return np.roots(a) if a.size > 1 else np.zeros(0, complex)
    if isinstance(model, tuple | list) and len(model) == 4:
        A = _ss(*model)[0]
        return np.linalg.eigvals(A) if A.size else np.zeros(0, complex)
    raise ValueError("model must be (b, a), (A, B, C, D) or an identification result")


def pole_frequency_damping(p, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Natural frequency (Hz) and damping ratio of discrete poles p through s = ln(p) / dt:
    f_n = |s| / (2 pi), zeta = -Re(s) / |s|. A pole at z = 0 gives (inf, 1); an unstable
    pole has zeta < 0."""
    dt = _positive(dt, "dt")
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
    dt = _positive(dt, "dt")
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


# --------------------------------------------------------------------------------------------
# Least squares (QR, never normal equations)
# --------------------------------------------------------------------------------------------


def _lstsq_qr(Phi: np.ndarray, Y: np.ndarray, who: str, what: str):
    """theta, R (upper triangular), cond(Phi) for min ||Y - Phi theta|| by a Householder QR.
    Raises ValueError when Phi is (numerically) rank-deficient."""
    Q, R = sla.qr(Phi, mode="economic")
    s = sla.svdvals(R)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
    if not cond < _RANK_TOL:
        raise ValueError(
            f"{who}: the regression is rank-deficient (condition number {cond:.3g}): {what}"
        )
    theta = sla.solve_triangular(R, Q.T @ Y)
    return theta, R, cond


def _cov_from_R(R: np.ndarray, sigma2: float) -> np.ndarray:
    Ri = sla.solve_triangular(R, np.eye(R.shape[0]))
    cov = sigma2 * (Ri @ Ri.T)
    return 0.5 * (cov + cov.T)


class _ParameterStats:
    """Standard deviations and confidence intervals from ``theta`` and ``cov``."""

    theta: np.ndarray
    cov: np.ndarray

    @cached_property
    def std(self) -> np.ndarray:
        """(p,) standard deviation of each parameter."""
        return _ro(np.sqrt(np.maximum(np.diag(self.cov), 0.0)))

    def confidence_interval(self, level: float = 0.95) -> np.ndarray:
        """(p, 2) lower and upper bounds of the two-sided normal interval at ``level``."""
        if not 0 < level < 1:
            raise ValueError(f"level must lie in (0, 1), got {level}")
        from scipy.stats import norm

        h = norm.ppf(0.5 + 0.5 * level) * self.std
        return np.stack([self.theta - h, self.theta + h], axis=1)


@dataclass(frozen=True, eq=False)
class ARXResult(_ParameterStats):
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


def _lagged(x: np.ndarray, first: int, count: int, t0: int, n_rows: int) -> np.ndarray:
    """(n_rows, count) matrix of x[t - first - j], j = 0..count-1, t = t0..t0+n_rows-1."""
    if count == 0:
        return np.zeros((n_rows, 0))
    start = t0 - first - count + 1
    w = sliding_window_view(x[start : start + n_rows + count - 1], count)
    return w[:, ::-1]


def arx(u, y, na: int, nb: int, nk: int = 1, dt: float | None = None) -> ARXResult:
    """Least-squares ARX fit y[t] + a_1 y[t-1] + ... + a_na y[t-na]
    = b_nk u[t-nk] + ... + b_{nk+nb-1} u[t-nk-nb+1] + e[t].

    u, y : (N,) SISO, or lists of (N_e,) arrays for several experiments (each contributes
    rows t >= max(na, nk + nb - 1) of its own samples only). Solved by QR of the
    regression, not the normal equations. dt (s) is carried into the result.
    """
    na = _int_arg(na, "na", 0)
    nb = _int_arg(nb, "nb", 1)
    nk = _int_arg(nk, "nk", 0)
    if dt is not None:
        dt = _positive(dt, "dt")
    us, ys = _experiments(u, y)
    _siso(us, ys, "arx")
    t0 = max(na, nk + nb - 1)
    p = na + nb
    blocks, targets = [], []
    for ue, ye in zip(us, ys, strict=True):
        ue, ye = ue[:, 0], ye[:, 0]
        rows = ue.size - t0
        if rows <= 0:
            continue
        blocks.append(np.hstack([-_lagged(ye, 1, na, t0, rows), _lagged(ue, nk, nb, t0, rows)]))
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
    theta, R, cond = _lstsq_qr(
        Phi, Y, "arx", "u is not persistently exciting of order nb, or na/nb exceed the system"
    )
    e = Y - Phi @ theta
    sigma2 = float(e @ e / (n_obs - p))
    a = np.concatenate([[1.0], theta[:na]])
    b = np.concatenate([np.zeros(nk), theta[na:]])
    return ARXResult(
        b=_ro(b),
        a=_ro(a),
        theta=_ro(theta),
        cov=_ro(_cov_from_R(R, sigma2)),
        sigma2=sigma2,
        cond=cond,
        n_obs=n_obs,
        na=na,
        nb=nb,
        nk=nk,
        residuals=_ro(e),
        dt=dt,
    )


# --------------------------------------------------------------------------------------------
# FIR / impulse response
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FIRResult(_ParameterStats):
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
    n = _int_arg(n_taps, "n_taps", 1)
    reg = float(reg)
    if not np.isfinite(reg) or reg < 0:
        raise ValueError(f"reg must be a finite number >= 0, got {reg}")
    if kernel not in (None, "tc", "dc"):
        raise ValueError(f'kernel must be None, "tc" or "dc", got {kernel!r}')
    if kernel is not None and reg > 0:
        raise ValueError("reg and kernel are exclusive: the kernel sets its own scale")
    if dt is not None:
        dt = _positive(dt, "dt")
    us, ys = _experiments(u, y)
    _siso(us, ys, "fir")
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
        taps, R, cond = _lstsq_qr(Phi, Y, "fir", what)
        e = Y - Phi @ taps
        sigma2 = float(e @ e / (n_obs - n))
        return FIRResult(
            taps=_ro(taps),
            cov=_ro(_cov_from_R(R, sigma2)),
            sigma2=sigma2,
            cond=cond,
            n_obs=n_obs,
            kind="ls",
            hyperparameters={},
            residuals=_ro(e),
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
            taps=_ro(taps),
            cov=_ro(0.5 * (cov + cov.T)),
            sigma2=sigma2,
            cond=cond,
            n_obs=n_obs,
            kind="ridge",
            hyperparameters={"reg": reg},
            residuals=_ro(e),
            dt=dt,
        )
    yy = float(Y @ Y)
    if n_obs > n and cond < _RANK_TOL:
        s2_init = float((yy - ry @ ry) / (n_obs - n))
    else:
        s2_init = yy / n_obs
    if not s2_init > 0:
        s2_init = 1e-12 * max(yy / n_obs, np.finfo(float).tiny)
    taps, cov, sigma2, hyper, logml = _kernel_fit(kernel, R, ry, yy, n_obs, s2_init)
    e = Y - Phi @ taps
    return FIRResult(
        taps=_ro(taps),
        cov=_ro(cov),
        sigma2=sigma2,
        cond=cond,
        n_obs=n_obs,
        kind=kernel,
        hyperparameters=hyper,
        log_marginal_likelihood=logml,
        residuals=_ro(e),
        dt=dt,
    )


# --------------------------------------------------------------------------------------------
# Subspace identification
# --------------------------------------------------------------------------------------------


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
    i = _int_arg(horizon, "horizon", 2)
    if dt is not None:
        dt = _positive(dt, "dt")
    us, ys = _experiments(u, y)
    nu, ny = us[0].shape[1], ys[0].shape[1]
    n_max = (i - 1) * ny
    if order is not None:
        order = _int_arg(order, "order", 1)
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
    x0 = tuple(_ro(theta[nb + nd + n * e : nb + nd + n * (e + 1)]) for e in range(n_exp))
    err = (Yv - Phi @ theta).reshape(-1, ny) * sy
    y_all = np.vstack(ys)
    residual_var = np.mean(err**2, axis=0)
    den = np.linalg.norm(y_all - y_all.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = 100.0 * (1.0 - np.linalg.norm(err, axis=0) / den)
    return SubspaceResult(
        A=_ro(A_s),
        B=_ro(B_s / su),
        C=_ro(sy[:, None] * C_s),
        D=_ro(sy[:, None] * D_s / su),
        singular_values=_ro(s),
        order=n,
        horizon=i,
        x0=x0,
        residual_var=_ro(residual_var),
        fit=_ro(fit),
        dt=dt,
    )


# --------------------------------------------------------------------------------------------
# Empirical transfer function from periodic data
# --------------------------------------------------------------------------------------------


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
    P = _int_arg(period_samples, "period_samples", 2)
    dt = _positive(dt, "dt")
    start = _int_arg(start, "start", 0)
    skip = _int_arg(skip_periods, "skip_periods", 0)
    ua = _signal(u, "u")
    if ua.shape[1] != 1:
        raise ValueError(f"u must be a single input channel, got {ua.shape[1]}")
    ya = _signal(y, "y")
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
        f=_ro(lines / (P * dt)),
        lines=_ro(lines),
        G=_ro(sq(G)),
        var_G=_ro(sq(var_G)),
        var_Y=_ro(sq(var_Y)),
        var_U=_ro(var_U),
        cov_YU=_ro(sq(cov_YU)),
        periods=n_per,
        dt=dt,
    )
