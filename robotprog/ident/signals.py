"""Excitation signals: a faded linear chirp and a Schroeder-phased multisine."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robotprog.ident._common import int_arg, positive_arg, read_only

__all__ = ["Chirp", "Multisine", "chirp", "multisine"]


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
    dt = positive_arg(dt, "dt")
    T = positive_arg(duration, "duration")
    amplitude = positive_arg(amplitude, "amplitude")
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
    return Chirp(t=read_only(t), u=read_only(u), f_inst=read_only(f_inst), dt=dt, method=method)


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
    dt = positive_arg(dt, "dt")
    P = int_arg(period_samples, "period_samples", 4)
    periods = int_arg(periods, "periods", 1)
    ramp = int_arg(ramp_samples, "ramp_samples", 0)
    amplitude = positive_arg(amplitude, "amplitude")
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
        t=read_only(np.arange(u.size) * dt),
        u=read_only(u),
        dt=dt,
        period_samples=P,
        periods=periods,
        ramp_samples=ramp,
        lines=read_only(lines),
        freqs=read_only(lines * df),
        phases=read_only(np.mod(phases, 2 * np.pi)),
        amplitude=amplitude,
        crest_factor=crest_factor,
    )
