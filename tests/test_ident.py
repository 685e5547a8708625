"""System identification (robotprog.ident) against independent references: known systems
simulated with seeded noise (a lightly damped two-mass resonance at 15 Hz sampled at 1 kHz),
closed forms, scipy's own filters, chirps and frequency responses, a direct dense marginal
likelihood, and nfoursid's N4SID on the same data."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.signal as ssig
from scipy import stats

from robotprog import ident

DT = 1e-3  # s: 1 kHz


# --------------------------------------------------------------------------------------------
# Known systems
# --------------------------------------------------------------------------------------------


def two_mass_continuous(f_r=15.0, zeta=0.03, b_m=2.0):
    """Motor and load inertias (1 kg m^2 each) on a spring tuned to f_r Hz, with a damper set
    for zeta and viscous motor friction b_m. States: twist (rad), motor and load speed
    (rad/s); inputs: motor torque, load torque (N m); outputs: motor and load speed."""
    Jm = Jl = 1.0
    k = (2 * np.pi * f_r) ** 2 * Jm * Jl / (Jm + Jl)
    c = 2 * zeta * (2 * np.pi * f_r) * Jm * Jl / (Jm + Jl)
    A = np.array([[0.0, 1.0, -1.0], [-k / Jm, -(c + b_m) / Jm, c / Jm], [k / Jl, c / Jl, -c / Jl]])
    B = np.array([[0.0, 0.0], [1 / Jm, 0.0], [0.0, 1 / Jl]])
    C = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return A, B, C, np.zeros((2, 2))


@pytest.fixture(scope="module")
def plant():
    """The two-mass system, zero-order hold at 1 kHz: MIMO (A, B, C, D) and the SISO
    motor-torque to motor-speed transfer function (b, a)."""
    Ac, Bc, Cc, Dc = two_mass_continuous()
    A, B, C, D, _ = ssig.cont2discrete((Ac, Bc, Cc, Dc), DT, method="zoh")
    num, den = ssig.ss2tf(A, B[:, :1], C[:1], D[:1, :1])
    b = num[0]
    b[np.abs(b) < 1e-14] = 0.0
    return {
        "ss": (A, B, C, D),
        "siso_ss": (A, B[:, :1], C[:1], D[:1, :1]),
        "b": b,
        "a": den,
        "s_poles": np.linalg.eigvals(Ac),
    }


def simulate_ss(A, B, C, D, u, x0=None):
    """y (N, l) of x[t+1] = A x + B u, y = C x + D u, by scipy.signal.dlsim."""
    u = np.asarray(u, float).reshape(len(u), -1)
    x0 = np.zeros(A.shape[0]) if x0 is None else x0
    _, y, _ = ssig.dlsim((A, B, C, D, DT), u, x0=x0)
    return y


def markov(A, B, C, D, k):
    out, P = [D], B
    for _ in range(1, k):
        out.append(C @ P)
        P = A @ P
    return np.array(out)


def match_poles(p, q):
    """max |p_i - q_pi(i)| over the best pairing (small sets)."""
    from itertools import permutations

    p, q = np.asarray(p), np.asarray(q)
    return min(np.max(np.abs(p - q[list(perm)])) for perm in permutations(range(q.size)))


# --------------------------------------------------------------------------------------------
# Excitation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
def test_chirp_instantaneous_frequency_closed_form(method):
    f0, f1, T = 2.0, 80.0, 4.0
    c = ident.chirp(DT, T, f0, f1, amplitude=0.5, method=method)
    t = np.arange(round(T / DT)) * DT
    if method == "linear":
        f_ref = f0 + (f1 - f0) * t / T
    else:
        f_ref = f0 * (f1 / f0) ** (t / T)
    np.testing.assert_allclose(c.t, t)
    np.testing.assert_allclose(c.f_inst, f_ref, rtol=1e-12)
    # Zero crossings of the samples (linear interpolation; sin is straight at its zeros) sit
    # where the closed-form phase 2 pi * integral(f) is a multiple of pi ...
    if method == "linear":
        phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / T)
    else:
        k = np.log(f1 / f0)
        phase = 2 * np.pi * f0 * T / k * (np.exp(k * t / T) - 1)
    i = np.flatnonzero(c.u[1:-1] * c.u[2:] < 0) + 1
    tc = t[i] - c.u[i] * DT / (c.u[i + 1] - c.u[i])
    ph = np.interp(tc, t, phase) / np.pi
    np.testing.assert_allclose(ph, np.arange(1, ph.size + 1), atol=0.02)
    # ... and half the crossing interval is the instantaneous frequency between them.
    f_cross = 0.5 / np.diff(tc)
    mid = 0.5 * (tc[1:] + tc[:-1])
    f_mid = f0 + (f1 - f0) * mid / T if method == "linear" else f0 * (f1 / f0) ** (mid / T)
    np.testing.assert_allclose(f_cross, f_mid, rtol=2e-3)
    # Independent implementation: scipy's chirp (a cosine; -90 degrees makes it our sine).
    ref = 0.5 * ssig.chirp(t, f0, T, f1, method=method, phi=-90)
    np.testing.assert_allclose(c.u, ref, atol=1e-9)
    assert np.max(np.abs(c.u)) <= 0.5 + 1e-12


def test_chirp_ramp_starts_and_ends_at_rest():
    c = ident.chirp(DT, 2.0, 1.0, 50.0, 1.0, ramp=0.2)
    n = round(0.2 / DT)
    w = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
    plain = ident.chirp(DT, 2.0, 1.0, 50.0, 1.0)
    np.testing.assert_allclose(c.u[:n], w * plain.u[:n], atol=1e-15)
    np.testing.assert_allclose(c.u[-n:], w[::-1] * plain.u[-n:], atol=1e-15)
    np.testing.assert_array_equal(c.u[n:-n], plain.u[n:-n])


@pytest.mark.parametrize("crest", ["schroeder", "random"])
def test_multisine_energy_only_on_the_excited_lines(crest):
    P, periods = 1000, 4
    ms = ident.multisine(DT, P, periods, 5.0, 120.0, amplitude=2.0, seed=7, crest=crest)
    df = 1 / (P * DT)
    expected = np.arange(np.ceil(5.0 / df), np.floor(120.0 / df) + 1).astype(int)
    np.testing.assert_array_equal(ms.lines, expected)
    np.testing.assert_allclose(ms.freqs, expected * df)
    assert ms.u.size == P * periods
    # FFT of all periods: energy only at bins periods * k of the excited k, all equal.
    X = np.fft.rfft(ms.u)
    on = periods * ms.lines
    off = np.setdiff1d(np.arange(X.size), on)
    power = np.abs(X) ** 2
    assert power[off].max() < 1e-20 * power[on].max()
    np.testing.assert_allclose(power[on], power[on].mean(), rtol=1e-9)
    assert np.max(np.abs(ms.u)) == pytest.approx(2.0, rel=1e-12)
    rms = np.sqrt(np.mean(ms.period**2))
    assert ms.crest_factor == pytest.approx(2.0 / rms, rel=1e-12)
    # Flat-spectrum Schroeder phases give a low crest factor; sqrt(2) is the single sine's.
    if crest == "schroeder":
        assert ms.crest_factor < 2.0
    else:
        assert ms.crest_factor < 4.5


def test_multisine_random_phases_are_seeded():
    a = ident.multisine(DT, 512, 2, 1.0, 100.0, 1.0, seed=3, crest="random")
    b = ident.multisine(DT, 512, 2, 1.0, 100.0, 1.0, seed=3, crest="random")
    c = ident.multisine(DT, 512, 2, 1.0, 100.0, 1.0, seed=4, crest="random")
    np.testing.assert_array_equal(a.u, b.u)
    assert not np.allclose(a.u, c.u)


def test_multisine_ramp_in_is_the_faded_periodic_past():
    P, R = 400, 150
    ms = ident.multisine(DT, P, 3, 2.0, 60.0, 1.0, ramp_samples=R)
    assert ms.u.size == R + 3 * P and ms.ramp_samples == R
    period = ms.period
    np.testing.assert_array_equal(ms.u[R:], np.tile(period, 3))
    w = 0.5 - 0.5 * np.cos(np.pi * np.arange(R) / R)
    np.testing.assert_allclose(ms.u[:R], w * period[-R:], atol=1e-15)
    assert ms.u[0] == 0.0
    # Continues smoothly into the first period: no step larger than the signal's own.
    assert abs(ms.u[R] - ms.u[R - 1]) <= np.max(np.abs(np.diff(period))) + 1e-12


# --------------------------------------------------------------------------------------------
# Transfer functions, frequency responses, fit
# --------------------------------------------------------------------------------------------


def test_freqresp_tf_against_scipy_freqz(plant):
    f = np.linspace(0.5, 400.0, 300)
    _, ref = ssig.freqz(plant["b"], plant["a"], worN=f, fs=1 / DT)
    np.testing.assert_allclose(ident.freqresp_tf(plant["b"], plant["a"], f, DT), ref, rtol=1e-9)


def test_freqresp_ss_against_transfer_functions(plant):
    A, B, C, D = plant["ss"]
    f = np.linspace(0.5, 400.0, 200)
    G = ident.freqresp_ss(A, B, C, D, f, DT)
    assert G.shape == (f.size, 2, 2)
    for j in range(2):
        num, den = ssig.ss2tf(A, B, C, D, input=j)
        for r in range(2):
            _, ref = ssig.freqz(num[r], den, worN=f, fs=1 / DT)
            np.testing.assert_allclose(G[:, r, j], ref, rtol=1e-6, atol=1e-12)


def test_simulate_and_predict(plant, rng):
    b, a = plant["b"], plant["a"]
    u = rng.standard_normal(500)
    y = ident.simulate(b, a, u)
    # Direct difference equation.
    ref = np.zeros_like(u)
    for t in range(u.size):
        acc = sum(b[k] * u[t - k] for k in range(b.size) if t - k >= 0)
        acc -= sum(a[k] * ref[t - k] for k in range(1, a.size) if t - k >= 0)
        ref[t] = acc
    np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-15)
    # The one-step predictor of noise-free ARX data is exact; with noise it is the past.
    np.testing.assert_allclose(ident.predict(b, a, u, y), y, atol=1e-12)
    yn = y + 1e-3 * rng.standard_normal(u.size)
    t = 10
    expect = b @ u[t - np.arange(b.size)] - a[1:] @ yn[t - 1 - np.arange(a.size - 1)]
    assert ident.predict(b, a, u, yn)[t] == pytest.approx(expect, rel=1e-12)
    U2 = np.column_stack([u, 2 * u])
    np.testing.assert_allclose(ident.simulate(b, a, U2)[:, 1], 2 * y, rtol=1e-12)


def test_nrmse_fit_closed_forms():
    t = np.arange(1000) * DT
    y = 3.0 + np.sin(2 * np.pi * 5 * t)  # whole periods
    assert ident.nrmse_fit(y, y) == pytest.approx(100.0)
    assert ident.nrmse_fit(y, np.full_like(y, y.mean())) == pytest.approx(0.0, abs=1e-12)
    assert ident.nrmse_fit(y, y + 0.25 * (y - y.mean())) == pytest.approx(75.0)
    # An orthogonal error of relative size 0.1: 90 %.
    assert ident.nrmse_fit(y, y + 0.1 * np.cos(2 * np.pi * 5 * t)) == pytest.approx(90.0)
    assert ident.nrmse_fit(y, y.mean() - (y - y.mean())) == pytest.approx(-100.0)
    Y = np.column_stack([y, 2 * y])
    Yh = np.column_stack([y, 2 * y.mean() + 1.5 * (2 * y - 2 * y.mean())])
    np.testing.assert_allclose(ident.nrmse_fit(Y, Yh), [100.0, 50.0])
    with pytest.raises(ValueError, match="y_hat"):
        ident.nrmse_fit(y, y[:-1])
    with pytest.raises(ValueError, match="constant"):
        ident.nrmse_fit(np.ones(10), np.zeros(10))


def test_resonances_of_the_discretised_plant_are_the_continuous_poles(plant):
    s = plant["s_poles"]
    s_res = s[s.imag > 0][0]
    (res,) = ident.resonances(plant["ss"], DT)
    assert res.frequency == pytest.approx(abs(s_res) / (2 * np.pi), rel=1e-9)
    assert res.damping == pytest.approx(-s_res.real / abs(s_res), rel=1e-7)
    assert res.damped_frequency == pytest.approx(s_res.imag / (2 * np.pi), rel=1e-9)
    assert 14.9 < res.frequency < 15.1 and 0.02 < res.damping < 0.05
    # The same from the transfer function; the real friction pole is no resonance.
    (res_tf,) = ident.resonances((plant["b"], plant["a"]), DT)
    assert res_tf.frequency == pytest.approx(res.frequency, rel=1e-7)
    assert ident.resonances(plant["ss"], DT, max_damping=0.02) == ()


def test_resonances_sorted_and_filtered():
    modes = [(25.0, 0.02), (12.0, 0.05), (40.0, 0.5)]  # (Hz, zeta): last one heavily damped
    s = [-z * 2 * np.pi * f + 1j * 2 * np.pi * f * np.sqrt(1 - z * z) for f, z in modes]
    p = np.exp(np.array(s) * DT)
    a = np.real(np.poly(np.concatenate([p, p.conj(), [0.9]])))
    found = ident.resonances(([1.0], a), DT)
    np.testing.assert_allclose([r.frequency for r in found], [12.0, 25.0], rtol=1e-7)
    np.testing.assert_allclose([r.damping for r in found], [0.05, 0.02], rtol=1e-6)
    assert [r.frequency for r in ident.resonances(([1.0], a), DT, f_min=20.0)] == [
        pytest.approx(25.0)
    ]
    fn, zeta = ident.pole_frequency_damping(np.array([0.0, 1.0, 1.01]), DT)
    assert fn[0] == np.inf and zeta[0] == 1.0 and fn[1] == 0.0 and zeta[2] < 0


# --------------------------------------------------------------------------------------------
# ARX
# --------------------------------------------------------------------------------------------


def test_arx_noise_free_is_exact(plant, rng):
    b, a = plant["b"], plant["a"]
    u = rng.standard_normal(2000)
    y = ssig.lfilter(b, a, u)
    r = ident.arx(u, y, na=3, nb=3, nk=1, dt=DT)
    np.testing.assert_allclose(r.a, a, atol=1e-9)
    np.testing.assert_allclose(r.b, b, atol=1e-9)
    assert r.b[0] == 0.0 and r.b.size == 4 and r.dt == DT
    assert r.sigma2 < 1e-20 and np.isfinite(r.cond) and r.cond > 1
    assert r.n_obs == 2000 - 3
    np.testing.assert_allclose(np.sort_complex(r.poles), np.sort_complex(np.roots(a)), atol=1e-9)


def test_arx_covariance_coverage_over_seeds():
    """Equation-error data: every parameter inside its reported 95 % interval 95 % of the
    time, the reported standard deviations matching the spread of the estimates, sigma2 the
    noise variance. (A well-damped system: with poles near z = 1, such as the plant's at
    1 kHz, least squares on lagged outputs carries a finite-sample bias of order
    1 / sqrt(N (1 - |p|^2)) standard deviations, which only a very long record removes.)"""
    a = np.real(np.poly([0.6 + 0.37j, 0.6 - 0.37j, 0.5]))
    b = np.array([0.0, 1.0, 0.5, 0.2])
    theta0 = np.concatenate([a[1:], b[1:]])
    inside, z, s2 = [], [], []
    for seed in range(300):
        g = np.random.default_rng(1000 + seed)
        u = g.standard_normal(1000)
        e = 0.3 * g.standard_normal(1000)
        y = ssig.lfilter(b, a, u) + ssig.lfilter([1.0], a, e)
        r = ident.arx(u, y, 3, 3, 1)
        lo, hi = r.confidence_interval(0.95).T
        inside.append((lo <= theta0) & (theta0 <= hi))
        z.append((r.theta - theta0) / r.std)
        s2.append(r.sigma2)
    cover = np.mean(inside, axis=0)
    assert np.all((cover > 0.91) & (cover < 0.99)), cover
    assert 0.93 < np.mean(inside) < 0.97
    np.testing.assert_allclose(np.std(z, axis=0), 1.0, atol=0.12)
    np.testing.assert_allclose(np.mean(z, axis=0), 0.0, atol=0.2)
    assert np.mean(s2) == pytest.approx(0.09, rel=0.02)


def test_arx_several_experiments_do_not_straddle(plant, rng):
    """Two records cut from one run (neither starts at rest): the list is exact, one
    concatenated array is not (its regressors straddle the cut)."""
    b, a = plant["b"], plant["a"]
    u = rng.standard_normal(3000)
    y = ssig.lfilter(b, a, u)
    parts_u, parts_y = [u[200:1100], u[2000:2900]], [y[200:1100], y[2000:2900]]
    r = ident.arx(parts_u, parts_y, 3, 3, 1)
    np.testing.assert_allclose(r.a, a, atol=1e-8)
    np.testing.assert_allclose(r.b, b, atol=1e-8)
    assert r.n_obs == 2 * (900 - 3)
    naive = ident.arx(np.concatenate(parts_u), np.concatenate(parts_y), 3, 3, 1)
    assert np.max(np.abs(naive.a - a)) > 1e-6
    assert naive.sigma2 > 1e6 * max(r.sigma2, 1e-30)


def test_arx_bad_arguments_name_them(rng):
    u, y = rng.standard_normal(50), rng.standard_normal(50)
    with pytest.raises(ValueError, match="na"):
        ident.arx(u, y, -1, 2, 1)
    with pytest.raises(ValueError, match="nb"):
        ident.arx(u, y, 2, 0, 1)
    with pytest.raises(ValueError, match="same number of samples"):
        ident.arx(u, y[:-1], 2, 2, 1)
    with pytest.raises(ValueError, match="too little data"):
        ident.arx(u[:10], y[:10], 4, 4, 2)
    with pytest.raises(ValueError, match="single input"):
        ident.arx(np.ones((50, 2)), y, 2, 2, 1)
    with pytest.raises(ValueError, match="persistently exciting"):
        ident.arx(np.zeros(50), y, 2, 2, 1)
    with pytest.raises(ValueError, match="both"):
        ident.arx([u], y, 2, 2, 1)
    # A plain list of samples is one experiment, not many.
    np.testing.assert_allclose(
        ident.arx(list(u), list(y), 2, 2, 1).theta, ident.arx(u, y, 2, 2, 1).theta
    )
    with pytest.raises(ValueError, match="NaN"):
        ident.arx(np.where(np.arange(50) == 3, np.nan, u), y, 2, 2, 1)


# --------------------------------------------------------------------------------------------
# FIR
# --------------------------------------------------------------------------------------------

B_FIR, A_FIR = [0.0, 0.5, 0.3], [1.0, -1.2, 0.5]  # poles 0.6 +- 0.37j: dies out in ~60 taps


def true_impulse(n):
    return ssig.lfilter(B_FIR, A_FIR, np.eye(1, n)[0])


def test_fir_noise_free_taps_are_the_impulse_response(rng):
    u = rng.standard_normal(3000)
    y = ssig.lfilter(B_FIR, A_FIR, u)
    r = ident.fir(u, y, 80)
    np.testing.assert_allclose(r.taps, true_impulse(80), atol=1e-10)
    assert r.kind == "ls" and r.n_obs == 3000 - 79 and r.cond < 10
    # Several experiments, and a regularised kernel, give the same exact answer.
    r2 = ident.fir([u[:1500], u[1500:]], [y[:1500], y[1500:]], 80)
    np.testing.assert_allclose(r2.taps, true_impulse(80), atol=1e-10)


def test_fir_coverage_and_ridge_closed_form():
    g0 = true_impulse(30)
    inside = []
    for seed in range(200):
        g = np.random.default_rng(5000 + seed)
        u = g.standard_normal(400)
        y = np.convolve(u, g0)[:400] + 0.05 * g.standard_normal(400)
        r = ident.fir(u, y, 30)
        lo, hi = r.confidence_interval().T
        inside.append((lo <= g0) & (g0 <= hi))
    assert 0.935 < np.mean(inside) < 0.965
    # Ridge against its normal-equation closed form (the test's reference only).
    lam = 5.0
    rr = ident.fir(u, y, 30, reg=lam)
    Phi = np.array([[u[t - k] for k in range(30)] for t in range(29, 400)])
    ref = np.linalg.solve(Phi.T @ Phi + lam * np.eye(30), Phi.T @ y[29:])
    np.testing.assert_allclose(rr.taps, ref, rtol=1e-9, atol=1e-12)
    assert rr.kind == "ridge" and rr.hyperparameters == {"reg": lam}
    assert np.linalg.norm(ident.fir(u, y, 30, reg=1e9).taps) < 1e-3


def _tc(n, c, alpha):
    i = np.arange(1, n + 1)
    return c * alpha ** np.maximum(i[:, None], i[None, :])


def test_fir_tc_kernel_marginal_likelihood_and_accuracy():
    n = 50
    g0 = true_impulse(n)
    err_tc, err_ls = [], []
    for seed in range(6):
        g = np.random.default_rng(9000 + seed)
        u = g.standard_normal(160)
        y = np.convolve(u, g0)[:160] + 0.3 * g.standard_normal(160)
        tc = ident.fir(u, y, n, kernel="tc")
        ls = ident.fir(u, y, n)
        err_tc.append(np.sum((tc.taps - g0) ** 2))
        err_ls.append(np.sum((ls.taps - g0) ** 2))
    # Regularisation pays on short, noisy records.
    assert np.mean(err_tc) < 0.25 * np.mean(err_ls)
    assert tc.kind == "tc" and 0.5 < tc.hyperparameters["alpha"] < 1
    # Against the dense N x N Gaussian: the reported maximum, the posterior mean.
    Phi = np.array([[u[t - k] for k in range(n)] for t in range(n - 1, 160)])
    Y = y[n - 1 :]

    def logml(c, alpha, s2):
        return stats.multivariate_normal(
            np.zeros(Y.size), Phi @ _tc(n, c, alpha) @ Phi.T + s2 * np.eye(Y.size)
        ).logpdf(Y)

    c, alpha, s2 = tc.hyperparameters["c"], tc.hyperparameters["alpha"], tc.sigma2
    best = logml(c, alpha, s2)
    assert tc.log_marginal_likelihood == pytest.approx(best, rel=1e-9)
    for dc, da, ds in [(1.2, 1, 1), (0.8, 1, 1), (1, 1.01, 1), (1, 0.98, 1), (1, 1, 1.2)]:
        assert logml(c * dc, min(alpha * da, 0.9999), s2 * ds) < best + 1e-6
    P = _tc(n, c, alpha)
    mean = P @ Phi.T @ np.linalg.solve(Phi @ P @ Phi.T + s2 * np.eye(Y.size), Y)
    np.testing.assert_allclose(tc.taps, mean, rtol=1e-6, atol=1e-9)
    # Units do not matter: scaled data give scaled taps.
    scaled = ident.fir(1e-2 * u, 1e3 * y, n, kernel="tc")
    np.testing.assert_allclose(scaled.taps, 1e5 * tc.taps, rtol=1e-4, atol=1e-4 * 1e5)
    dc = ident.fir(u, y, n, kernel="dc")
    assert dc.kind == "dc" and dc.log_marginal_likelihood >= best - 1e-6  # TC is DC, rho = 0
    assert -1 < dc.hyperparameters["rho"] < 1


def test_fir_bad_arguments_name_them(rng):
    u, y = rng.standard_normal(40), rng.standard_normal(40)
    with pytest.raises(ValueError, match="n_taps"):
        ident.fir(u, y, 0)
    with pytest.raises(ValueError, match="too little data"):
        ident.fir(u, y, 30)
    with pytest.raises(ValueError, match="reg"):
        ident.fir(u, y, 5, reg=-1.0)
    with pytest.raises(ValueError, match="kernel"):
        ident.fir(u, y, 5, kernel="ss")
    with pytest.raises(ValueError, match="exclusive"):
        ident.fir(u, y, 5, reg=1.0, kernel="tc")


# --------------------------------------------------------------------------------------------
# Subspace identification
# --------------------------------------------------------------------------------------------


def test_n4sid_siso_noise_free_recovers_the_plant(plant, rng):
    A, B, C, D = plant["siso_ss"]
    u = rng.standard_normal(4000)
    y = simulate_ss(A, B, C, D, u)[:, 0]
    r = ident.n4sid(u, y, order=3, horizon=20, dt=DT)
    assert match_poles(r.poles, np.linalg.eigvals(A)) < 1e-9
    np.testing.assert_allclose(
        r.markov(200)[:, 0, 0],
        markov(A, B, C, D, 200)[:, 0, 0],
        atol=1e-9 * np.abs(markov(A, B, C, D, 200)).max(),
    )
    f = np.linspace(0.5, 200.0, 300)
    G0 = ident.freqresp_tf(plant["b"], plant["a"], f, DT)
    np.testing.assert_allclose(ident.freqresp_ss(*r.ss, f, DT)[:, 0, 0], G0, rtol=1e-7)
    s = r.singular_values
    assert s[3] < 1e-10 * s[2]  # three states above the numerical floor
    assert ident.n4sid(u, y, horizon=20).order == 3
    assert r.fit[0] == pytest.approx(100.0, abs=1e-6)
    (res,) = ident.resonances(r, DT)
    assert res.frequency == pytest.approx(ident.resonances(plant["ss"], DT)[0].frequency)


def test_n4sid_mimo_noise_free_markov_parameters(plant, rng):
    A, B, C, D = plant["ss"]
    u = rng.standard_normal((3000, 2))
    y = simulate_ss(A, B, C, D, u)
    r = ident.n4sid(u, y, horizon=10)
    assert r.order == 3
    assert r.B.shape == (3, 2) and r.C.shape == (2, 3) and r.D.shape == (2, 2)
    M0 = markov(A, B, C, D, 100)
    np.testing.assert_allclose(r.markov(100), M0, atol=1e-9 * np.abs(M0).max())
    assert match_poles(r.poles, np.linalg.eigvals(A)) < 1e-10


def test_n4sid_several_experiments_with_unknown_initial_states(plant, rng):
    A, B, C, D = plant["siso_ss"]
    us, ys, x0s = [], [], []
    for _ in range(2):
        x0 = rng.standard_normal(3)
        u = rng.standard_normal(1500)
        us.append(u)
        ys.append(simulate_ss(A, B, C, D, u, x0=x0)[:, 0])
        x0s.append(x0)
    r = ident.n4sid(us, ys, order=3, horizon=15)
    M0 = markov(A, B, C, D, 100)[:, 0, 0]
    np.testing.assert_allclose(r.markov(100)[:, 0, 0], M0, atol=1e-8 * np.abs(M0).max())
    # Each experiment's free response C A^t x0 is the true one.
    for x0, x0_hat in zip(x0s, r.x0, strict=True):
        free = np.array([C @ np.linalg.matrix_power(A, k) @ x0 for k in (0, 5, 50)])
        free_hat = np.array([r.C @ np.linalg.matrix_power(r.A, k) @ x0_hat for k in (0, 5, 50)])
        np.testing.assert_allclose(free_hat, free, atol=1e-8)


@pytest.fixture(scope="module")
def noisy_siso(plant):
    """4 s of white input through the SISO plant, 2 % white output noise."""
    A, B, C, D = plant["siso_ss"]
    g = np.random.default_rng(424242)
    u = g.standard_normal(4000)
    y0 = simulate_ss(A, B, C, D, u)[:, 0]
    return u, y0 + 0.02 * y0.std() * g.standard_normal(u.size)


def test_n4sid_noisy_poles_and_response_agree_with_truth_and_nfoursid(plant, noisy_siso):
    from nfoursid.nfoursid import NFourSID

    u, y = noisy_siso
    A = plant["siso_ss"][0]
    ours = ident.n4sid(u, y, order=None, horizon=30, dt=DT)
    assert ours.order == 3
    nf = NFourSID(
        pd.DataFrame({"u": u, "y": y}), output_columns=["y"], input_columns=["u"], num_block_rows=30
    )
    nf.subspace_identification()
    peer, _ = nf.system_identification(rank=3)
    true_poles = np.linalg.eigvals(A)
    assert match_poles(ours.poles, true_poles) < 2e-4
    assert match_poles(np.linalg.eigvals(peer.a), true_poles) < 1e-3
    assert match_poles(ours.poles, np.linalg.eigvals(peer.a)) < 1e-3
    (r_true,) = ident.resonances(plant["ss"], DT)
    (r_ours,) = ident.resonances(ours, DT)
    (r_peer,) = ident.resonances((peer.a, peer.b, peer.c, peer.d), DT)
    for r, tol_f, tol_z in [(r_ours, 0.002, 0.02), (r_peer, 0.005, 0.1)]:
        assert r.frequency == pytest.approx(r_true.frequency, rel=tol_f)
        assert r.damping == pytest.approx(r_true.damping, rel=tol_z)
    # Frequency response over the band, away from the very peak.
    f = np.linspace(1.0, 100.0, 200)
    G0 = ident.freqresp_tf(plant["b"], plant["a"], f, DT)
    G_ours = ident.freqresp_ss(*ours.ss, f, DT)[:, 0, 0]
    G_peer = ident.freqresp_ss(peer.a, peer.b, peer.c, peer.d, f, DT)[:, 0, 0]
    assert np.median(np.abs(G_ours - G0) / np.abs(G0)) < 0.005
    assert np.median(np.abs(G_peer - G0) / np.abs(G0)) < 0.015
    assert np.median(np.abs(G_ours - G_peer) / np.abs(G0)) < 0.015
    assert ours.residual_var[0] == pytest.approx((0.02 * y.std()) ** 2, rel=0.2)


def test_n4sid_bad_arguments_name_them(rng):
    u, y = rng.standard_normal(300), rng.standard_normal(300)
    with pytest.raises(ValueError, match="horizon"):
        ident.n4sid(u, y, order=3, horizon=1)
    with pytest.raises(ValueError, match="order"):
        ident.n4sid(u, y, order=12, horizon=10)
    with pytest.raises(ValueError, match="too little data"):
        ident.n4sid(u[:60], y[:60], order=2, horizon=20)
    with pytest.raises(ValueError, match="shorter than 2 \\* horizon"):
        ident.n4sid([u, u[:30]], [y, y[:30]], order=2, horizon=20)
    with pytest.raises(ValueError, match="identically zero"):
        ident.n4sid(np.zeros(300), y, order=2, horizon=5)
    with pytest.raises(ValueError, match="channel"):
        ident.n4sid([np.ones((300, 2)), np.ones((300, 1))], [y, y], order=2)


# --------------------------------------------------------------------------------------------
# Empirical transfer function from a multisine
# --------------------------------------------------------------------------------------------


def _steady_state(A, B, C, D, period: np.ndarray, periods: int) -> np.ndarray:
    """y of the periodic steady state: start from x with x = A^P x + (response of a period)."""
    x_end = ssig.dlsim((A, B, C, D, DT), period[:, None])[2][-1]
    xP = A @ x_end + B[:, 0] * period[-1]
    x_ss = np.linalg.solve(np.eye(A.shape[0]) - np.linalg.matrix_power(A, period.size), xP)
    return simulate_ss(A, B, C, D, np.tile(period, periods), x0=x_ss)[:, 0]


def test_etfe_noise_free_is_the_frequency_response(plant):
    A, B, C, D = plant["siso_ss"]
    ms = ident.multisine(DT, 1000, 4, 1.0, 150.0, 1.0)
    y = _steady_state(A, B, C, D, ms.period, 4)
    e = ident.etfe_periodic(ms.u, y, 1000, DT, lines=ms.lines, skip_periods=0)
    G0 = ident.freqresp_tf(plant["b"], plant["a"], ms.freqs, DT)
    np.testing.assert_allclose(e.G, G0, rtol=1e-8)
    np.testing.assert_allclose(e.f, ms.freqs)
    assert e.periods == 4 and np.all(e.var_G < 1e-20 * np.abs(G0) ** 2)
    # Default lines: the excited ones.
    auto = ident.etfe_periodic(ms.u, y, 1000, DT, skip_periods=0)
    np.testing.assert_array_equal(auto.lines, ms.lines)


def test_etfe_from_rest_with_ramp_and_noise_variance(plant):
    """A real experiment: ramp-in, transients skipped, white output noise of known sigma.
    The period-to-period variance is the noise's, and G's interval holds (F distribution)."""
    A, B, C, D = plant["siso_ss"]
    P, used, skip, sigma = 1000, 6, 5, 2e-4
    ms = ident.multisine(
        DT, P, skip + used, 1.0, 150.0, 1.0, crest="random", seed=11, ramp_samples=300
    )
    y0 = simulate_ss(A, B, C, D, ms.u)[:, 0]
    G0 = ident.freqresp_tf(plant["b"], plant["a"], ms.freqs, DT)
    F95 = stats.f.ppf(0.95, 2, 2 * (used - 1))
    ratios, inside = [], []
    for seed in range(4):
        y = y0 + sigma * np.random.default_rng(seed).standard_normal(y0.size)
        e = ident.etfe_periodic(
            ms.u, y, P, DT, lines=ms.lines, start=ms.ramp_samples, skip_periods=skip
        )
        assert e.periods == used
        # var of the mean of `used` period DFTs; one period's white noise has E|E_k|^2 = P s^2.
        ratios.append(np.mean(e.var_Y * used) / (P * sigma**2))
        inside.append(np.abs(e.G - G0) ** 2 / e.var_G < F95)
        assert np.all(e.var_U < 1e-24)  # the input is exactly periodic
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.06)
    assert 0.92 < np.mean(inside) < 0.98


def test_etfe_bad_arguments_name_them():
    u = np.sin(np.arange(3000) * 0.1)
    with pytest.raises(ValueError, match="at least 2"):
        ident.etfe_periodic(u, u, 1000, DT, skip_periods=2)
    with pytest.raises(ValueError, match="period_samples"):
        ident.etfe_periodic(u, u, 1, DT)
    with pytest.raises(ValueError, match="same number of samples"):
        ident.etfe_periodic(u, u[:-1], 1000, DT)
    with pytest.raises(ValueError, match="lines"):
        ident.etfe_periodic(u, u, 1000, DT, lines=[600])
    with pytest.raises(ValueError, match="f_min"):
        ident.multisine(DT, 1000, 2, 10.0, 5.0, 1.0)
    with pytest.raises(ValueError, match="no DFT line"):
        ident.multisine(DT, 100, 2, 1.0, 5.0, 1.0)
    with pytest.raises(ValueError, match="f1"):
        ident.chirp(DT, 1.0, 1.0, 600.0, 1.0)
    with pytest.raises(ValueError, match="method"):
        ident.chirp(DT, 1.0, 1.0, 60.0, 1.0, method="cubic")
