"""ILC laws against independent references: dense lifted solutions, closed forms (the
Butterworth magnitude, the converged error of the elastic-robot paper, a ZOH step
response), brute-force difference equations and known truth injected into simulations."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from robotprog import ilc

DT = 0.004  # 250 Hz, the elastic-robot paper's set-point rate


def lifted_tf(b, a, N):
    """Dense lower-triangular Toeplitz matrix of b / a over N samples (impulse response)."""
    h = scipy.signal.lfilter(b, a, np.r_[1.0, np.zeros(N - 1)])
    return scipy.linalg.toeplitz(h, np.zeros(N))


def lifted_tf_matrix(tfs, m, N):
    """Dense (N m, N m) time-major lifted matrix of a transfer-function matrix."""
    G = np.zeros((N, m, N, m))
    for (i, j), (b, a) in tfs.items():
        G[:, i, :, j] = lifted_tf(b, a, N)
    return G.reshape(N * m, N * m)


def arx_loop(a, b, u):
    """Brute-force time-varying difference equation sum_k a[t,k] y[t-k] = sum_k b[t,k] u[t-k]
    (SISO, coefficient arrays (N, K))."""
    N = len(u)
    y = np.zeros(N)
    for t in range(N):
        acc = sum(b[t, k] * u[t - k] for k in range(b.shape[1]) if t - k >= 0)
        acc -= sum(a[t, k] * y[t - k] for k in range(1, a.shape[1]) if t - k >= 0)
        y[t] = acc
    return y


def ss_lifted_loop(A, B, C, D):
    """Dense lifted G from the Markov parameters C_i Phi(i, j+1) B_j and D_i, by loops."""
    N, _, m = B.shape
    p = C.shape[1]
    G = np.zeros((N * p, N * m))
    for j in range(N):
        G[j * p : (j + 1) * p, j * m : (j + 1) * m] = D[j]
        X = B[j]
        for i in range(j + 1, N):
            G[i * p : (i + 1) * p, j * m : (j + 1) * m] = C[i] @ X
            X = A[i] @ X
    return G


def dense_learning(G, v, w):
    """L = (G'VG + W)^-1 G'V with diagonal V, W (vectors)."""
    return np.linalg.solve(G.T @ (v[:, None] * G) + np.diag(w), G.T * v[None, :])


# local ARX models along the path (N_a = 5, N_b = 3, delay N_k = 2 as in the elastic-robot
# paper), stable, unit DC gain, resonances moving along the path
def local_arx(f_servo, f_elastic, zeta=0.15):
    poles = []
    for f in (f_servo, f_elastic):
        r, th = np.exp(-zeta * 2 * np.pi * f * DT), 2 * np.pi * f * DT
        poles += [r * np.exp(1j * th), r * np.exp(-1j * th)]
    a = np.real(np.poly([*poles, 0.6]))
    b = np.r_[0.0, 0.0, np.array([1.0, 0.5, 0.2, 0.1])]
    return b * a.sum() / b.sum(), a


LOCAL = [local_arx(12.0, 31.0), local_arx(15.0, 30.0), local_arx(18.0, 32.0)]


# ---------------------------------------------------------------------------------------
# Q filter
# ---------------------------------------------------------------------------------------


def test_q_filter_is_zero_phase(rng):
    x = rng.standard_normal(4000)
    q = ilc.ZeroPhaseLowpass(20.0, DT, order=4)
    lags = np.arange(-30, 31)

    def xcorr_peak(y):
        c = [np.dot(y[200 + k : -200 + k], x[200:-200]) for k in lags]
        return lags[int(np.argmax(c))]

    assert xcorr_peak(q(x)) == 0
    # the causal Butterworth alone lags: the check can tell
    assert xcorr_peak(scipy.signal.sosfilt(q.sos, x)) > 0


@pytest.mark.parametrize("order", [2, 4])
def test_q_filter_magnitude_is_butterworth_squared(order):
    q = ilc.ZeroPhaseLowpass(25.0, DT, order=order)
    t = np.arange(5000) * DT
    f = np.array([2.0, 10.0, 20.0, 25.0, 30.0, 45.0])
    gains = []
    for fi in f:
        y = q(np.sin(2 * np.pi * fi * t))
        mid = slice(1500, 3500)
        # least-squares amplitude and phase of the steady-state middle
        M = np.column_stack([np.sin(2 * np.pi * fi * t[mid]), np.cos(2 * np.pi * fi * t[mid])])
        c = np.linalg.lstsq(M, y[mid], rcond=None)[0]
        gains.append(c[0])
        assert abs(c[1]) < 1e-6  # no quadrature part: zero phase
    closed = 1.0 / (1.0 + (np.tan(np.pi * f * DT) / np.tan(np.pi * 25.0 * DT)) ** (2 * order))
    np.testing.assert_allclose(gains, closed, atol=1e-6)
    _, h = scipy.signal.sosfreqz(q.sos, worN=f, fs=1 / DT)
    np.testing.assert_allclose(q.magnitude(f), np.abs(h) ** 2, rtol=1e-9)


def test_q_filter_odd_padding_is_sosfiltfilt(rng):
    x = rng.standard_normal((300, 3)).cumsum(axis=0)
    q = ilc.ZeroPhaseLowpass(15.0, DT, order=3, pad="odd")
    ref = scipy.signal.sosfiltfilt(q.sos, x, axis=0, padlen=q._pad_length(300))
    np.testing.assert_allclose(q(x), ref, atol=1e-12)


@pytest.mark.parametrize("pad", ["odd", "even", "constant", "zero"])
def test_q_filter_adjoint_is_the_transpose(pad, rng):
    q = ilc.ZeroPhaseLowpass(30.0, DT, order=4, pad=pad)
    N = 120
    Qm = q.matrix(N)
    np.testing.assert_allclose(q.adjoint(np.eye(N)), Qm.T, atol=1e-12)
    x, y = rng.standard_normal((N, 2)), rng.standard_normal((N, 2))
    assert abs(np.sum(q(x) * y) - np.sum(x * q.adjoint(y))) < 1e-10
    if pad == "zero":  # F'F: symmetric and a contraction
        np.testing.assert_allclose(Qm, Qm.T, atol=1e-13)
        assert np.linalg.norm(Qm, 2) <= 1.0 + 1e-12


# ---------------------------------------------------------------------------------------
# Stable inverse
# ---------------------------------------------------------------------------------------


def nmp_model():
    """Third-order robot axis, ZOH-sampled: the sampling zero lies outside the unit
    circle (about -3.2), a non-minimum-phase discrete model."""
    wn, zeta, tau = 2 * np.pi * 8.0, 0.3, 0.01
    num, den = [wn**2], np.polymul([1, 2 * zeta * wn, wn**2], [tau, 1])
    b, a, _ = scipy.signal.cont2discrete((num, den), DT, method="zoh")
    return np.squeeze(b), a


def test_stable_inverse_of_non_minimum_phase_model():
    b, a = nmp_model()
    assert np.abs(np.roots(np.trim_zeros(b, "f"))).max() > 1.0  # really NMP
    inv = ilc.stable_inverse(b, a)
    assert inv.mirrored and np.all(np.abs(inv.poles) < 1.0)
    f = np.linspace(0.0, 0.5 / DT, 400, endpoint=False)
    _, hg = scipy.signal.freqz(b, a, worN=f, fs=1 / DT)
    _, hl = scipy.signal.freqz(inv.num, inv.den, worN=f, fs=1 / DT)
    np.testing.assert_allclose(np.abs(hg * hl), 1.0, rtol=1e-9)  # |L~ G| = 1 everywhere
    # with the preview the phase is nearly zero in the passband (below 10 Hz)
    phase = np.angle(hg * hl * np.exp(2j * np.pi * f * DT * inv.preview))
    assert np.abs(phase[f < 10.0]).max() < 0.15
    # time domain: G then the inverse gives back a smooth signal (record interior)
    t = np.arange(1000) * DT
    x = np.sin(2 * np.pi * 1.5 * t) * np.sin(np.pi * t / t[-1]) ** 2
    back = ilc.apply_inverse(inv, scipy.signal.lfilter(b, a, x))
    assert np.abs(back - x)[: -inv.preview - 5].max() < 0.02 * np.abs(x).max()


def test_stable_inverse_of_minimum_phase_model_is_exact(rng):
    a = np.real(np.poly([0.9, 0.7 + 0.2j, 0.7 - 0.2j]))
    b = np.r_[0.0, 0.0, 1.0, -0.5]
    inv = ilc.stable_inverse(b, a)
    assert inv.mirrored == () and inv.delay == inv.preview == 2
    x = rng.standard_normal(300)
    x[:5] = 0.0
    back = ilc.apply_inverse(inv, scipy.signal.lfilter(b, a, x))
    np.testing.assert_allclose(back[:-2], x[:-2], atol=1e-9)


def test_stable_inverse_rejects_zero_dc_gain():
    with pytest.raises(ValueError, match="DC"):
        ilc.stable_inverse([0.0, 1.0, -1.0], [1.0, -0.5])


def test_process_force_model_step_response_is_the_closed_form():
    K, tau = 20.0, 0.01
    b, a = ilc.process_force_model(K, tau, DT)
    t = np.arange(200) * DT
    step = scipy.signal.lfilter(b, a, np.ones(200))
    # step response of K s / (1 + tau s)^2: K t / tau^2 exp(-t / tau); ZOH is exact here
    np.testing.assert_allclose(step, K * t / tau**2 * np.exp(-t / tau), atol=1e-9)
    assert b[0] == 0.0 and abs(b.sum()) < 1e-12  # strictly proper, no static force


# ---------------------------------------------------------------------------------------
# Milling ILC (arm-side and force measurement), two axes X, Z with cross-axis process force
# ---------------------------------------------------------------------------------------


def milling_models(N):
    a_r = np.real(np.poly([0.85, 0.8 + 0.25j, 0.8 - 0.25j]))  # 3rd order G_R per axis
    b_r = np.r_[0.0, 1.0, -0.4]
    b_r = b_r * a_r.sum() / b_r.sum()
    g_r = [(b_r, a_r), (b_r * 1.0, a_r)]
    wn, zeta, compliance = 2 * np.pi * 12.0, 0.2, 0.5e-3  # mm / N, resonance 12 Hz
    bk, ak, _ = scipy.signal.cont2discrete(
        ([compliance * wn**2], [1, 2 * zeta * wn, wn**2]), DT, method="zoh"
    )
    g_k = ilc.tf_diagonal([(np.squeeze(bk), ak)] * 2)
    gm = ilc.process_force_model(4.0, 0.005, DT)  # N s / mm (loop gain < 1)
    g_m = {(0, 1): gm, (1, 0): gm}  # force in X from velocity in Z and vice versa
    GR = lifted_tf_matrix(ilc.tf_diagonal(g_r), 2, N)
    GKGM = lifted_tf_matrix(g_k, 2, N) @ lifted_tf_matrix(g_m, 2, N)
    T = np.linalg.solve(np.eye(2 * N) - GKGM, GR)  # (I - G_K G_M)^-1 G_R
    return g_r, g_k, g_m, GR, GKGM, T


def milling_reference(N):
    t = np.arange(N) * DT
    w = np.sin(np.pi * t / t[-1]) ** 2
    return np.column_stack(
        [
            2.0 * w + 0.3 * np.sin(2 * np.pi * 3.0 * t) * w,
            1.0 * w + 0.2 * np.sin(2 * np.pi * 5 * t) * w,
        ]
    )


def test_arm_side_ilc_perfect_model_removes_the_error_in_one_step():
    N = 300
    g_r, g_k, g_m, _, _, T = milling_models(N)
    r = milling_reference(N)
    inverses = [ilc.stable_inverse(*tf) for tf in g_r]

    def y(u):
        return (T @ (r + u).ravel()).reshape(N, 2)

    e0 = r - y(np.zeros((N, 2)))
    u1 = ilc.arm_side_update(np.zeros((N, 2)), e0, inverses, q=None, g_k=g_k, g_m=g_m)
    e1 = r - y(u1)
    edge = inverses[0].preview + 1
    assert np.abs(e1[:-edge]).max() < 1e-9 * np.abs(e0).max()
    # inverting G_R alone (ignoring the process loop) leaves a clear error
    u_naive = ilc.arm_side_update(np.zeros((N, 2)), e0, inverses)
    assert np.abs((r - y(u_naive))[:-edge]).max() > 1e-3 * np.abs(e0).max()


def test_force_ilc_cannot_remove_a_constant_offset():
    N = 400
    g_r, g_k, g_m, GR, _, T = milling_models(N)
    r = milling_reference(N)
    c = np.array([0.12, -0.08])  # mm, a kinematic offset the resolvers cannot see
    inverses = [ilc.stable_inverse(*tf) for tf in g_r]
    q = ilc.ZeroPhaseLowpass(30.0, DT, order=4)

    def world(u):
        y_dyn = (T @ (r + u).ravel()).reshape(N, 2)
        y_r = (GR @ (r + u).ravel()).reshape(N, 2)  # resolver side
        f = ilc.apply_tf_matrix(g_m, y_dyn)  # the offset shifts the path, not the force
        return y_dyn + c, y_r, f

    y_n, _, _ = world(np.zeros((N, 2)))
    e0 = r - y_n
    dyn0 = np.std(e0, axis=0)
    u_f = u_a = np.zeros((N, 2))
    for _ in range(6):
        y_n, y_r, f = world(u_f)
        e_hat = ilc.force_measurement_error(r, y_r, f, g_k)
        np.testing.assert_allclose(e_hat, r - y_n + c, atol=1e-9)  # blind to c
        u_f = ilc.arm_side_update(u_f, e_hat, inverses, q=q, g_k=g_k, g_m=g_m)
        u_a = ilc.arm_side_update(u_a, r - world(u_a)[0], inverses, q=q, g_k=g_k, g_m=g_m)
    # the record interior: at t = 0 the offset is already there while the robot is at
    # rest, which no input can undo within the first samples
    inner = slice(60, -10)
    e_force, e_arm = (r - world(u_f)[0])[inner], (r - world(u_a)[0])[inner]
    np.testing.assert_allclose(e_force.mean(axis=0), -c, rtol=0.02)  # the offset stays
    assert np.all(np.std(e_force, axis=0) < 0.02 * dyn0)  # the dynamic part is gone
    assert np.all(np.abs(e_arm).max(axis=0) < 0.02 * np.abs(c))  # arm-side removes both


def test_q_padding_that_extrapolates_makes_the_record_end_diverge():
    # the last samples cannot be corrected (delay and preview); odd padding feeds them back
    # amplified every iteration, mirror padding (the default) does not
    N = 400
    g_r, g_k, g_m, _, _, T = milling_models(N)
    r = milling_reference(N)
    inverses = [ilc.stable_inverse(*tf) for tf in g_r]
    worst = {}
    for pad in ("odd", "even"):
        q = ilc.ZeroPhaseLowpass(30.0, DT, order=4, pad=pad)
        u, hist = np.zeros((N, 2)), []
        for _ in range(16):
            e = r - (T @ (r + u).ravel()).reshape(N, 2)
            hist.append(np.abs(e).max())
            u = ilc.arm_side_update(u, e, inverses, q=q, g_k=g_k, g_m=g_m)
        worst[pad] = hist
    assert worst["odd"][-1] > 10 * worst["odd"][4]  # grows geometrically
    assert worst["even"][-1] < 1.01 * worst["even"][4] < 2e-3 * worst["even"][0]


# ---------------------------------------------------------------------------------------
# LTV models
# ---------------------------------------------------------------------------------------


def test_hat_weights_interpolate_between_neighbours():
    d = np.linspace(0.0, 80.0, 161) ** 1.3  # uneven speed along the path
    w = ilc.hat_weights(d, 3)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert (w >= 0).all() and (np.count_nonzero(w > 0, axis=1) <= 2).all()
    np.testing.assert_allclose(w[0], [1, 0, 0])
    np.testing.assert_allclose(w[-1], [0, 0, 1])
    s = d / (d[-1] / 2)  # the paper's s = d / D
    i = np.argmin(np.abs(s - 0.25))
    np.testing.assert_allclose(w[i, :2], [1 - s[i], s[i]])
    np.testing.assert_allclose(ilc.path_distance(np.c_[d, 0 * d]), d - d[0])


def test_ltv_arx_matches_the_difference_equation_and_its_state_space(rng):
    N = 150
    w = ilc.hat_weights(np.linspace(0, 1, N) ** 2, 3)
    model = ilc.interpolate_arx(LOCAL, w)
    u = rng.standard_normal(N)
    ref = arx_loop(model.a[:, :, 0, 0], model.b[:, :, 0, 0], u)
    np.testing.assert_allclose(model.simulate(u[:, None])[:, 0], ref, atol=1e-10)
    ss = model.to_state_space()
    np.testing.assert_allclose(ss.simulate(u[:, None])[:, 0], ref, atol=1e-10)
    G = ss_lifted_loop(ss.A, ss.B, ss.C, ss.D)
    np.testing.assert_allclose(model.lifted(), G, atol=1e-12)
    y = rng.standard_normal((N, 1))
    np.testing.assert_allclose(model.adjoint(y), G.T @ y, atol=1e-10)
    np.testing.assert_allclose(ss.adjoint(y), G.T @ y, atol=1e-10)


def test_state_space_interpolation_matches_arx_interpolation():
    # the past-values realisation is linear in the ARX coefficients, so interpolating the
    # local state-space matrices equals converting the interpolated ARX model
    N = 90
    w = ilc.hat_weights(np.linspace(0, 1, N), 3)
    local_ss = []
    for b, a in LOCAL:
        ss = ilc.arx_from_tf(b, a, 1).to_state_space()
        local_ss.append((ss.A[0], ss.B[0], ss.C[0], ss.D[0]))
    got = ilc.interpolate_state_space(local_ss, w)
    ref = ilc.interpolate_arx(LOCAL, w).to_state_space()
    for name in "ABCD":
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), atol=1e-14)


# ---------------------------------------------------------------------------------------
# Norm-optimal ILC against the dense lifted solution
# ---------------------------------------------------------------------------------------


def random_ltv_ss(rng, N, n, m, p, varying=True):
    A0 = rng.standard_normal((n, n))
    A0 *= 0.9 / np.abs(np.linalg.eigvals(A0)).max()
    dA = 0.05 * rng.standard_normal((n, n)) if varying else 0
    s = np.sin(np.linspace(0, 3, N))[:, None, None]
    A = A0 + s * dA
    B = rng.standard_normal((N if varying else 1, n, m)) * np.ones((N, 1, 1))
    C = rng.standard_normal((p, n)) * np.ones((N, 1, 1))
    D = 0.3 * rng.standard_normal((p, m)) * np.ones((N, 1, 1))
    return ilc.LTVStateSpace(A, B, C, D)


CASES = ["lti_siso", "ltv_siso", "ltv_3axes", "mimo_arx", "ltv_ss_mimo"]


def build_case(name, rng):
    if name in ("lti_siso", "ltv_siso", "ltv_3axes"):
        N = 200
        if name == "lti_siso":
            blocks = [ilc.arx_from_tf(*LOCAL[1], N)]
        else:
            w = ilc.hat_weights(np.linspace(0, 1, N), 3)
            blocks = [ilc.interpolate_arx(LOCAL[k:] + LOCAL[:k], w)
                      for k in range(1 if name == "ltv_siso" else 3)]  # fmt: skip
        v = 1.0 + 0.5 * np.sin(np.arange(N) / 7.0)  # time-varying error weight
        return blocks, v, 0.5
    if name == "mimo_arx":  # two coupled outputs (the paper's y', z'), matrix coefficients
        N = 80
        a1 = np.array([np.eye(2), [[-1.2, 0.1], [0.05, -1.0]], [[0.5, 0.0], [-0.02, 0.3]]])
        b1 = np.array([np.zeros((2, 2)), np.zeros((2, 2)), [[0.3, 0.05], [0.0, 0.25]]])
        a2, b2 = a1 * np.array([1, 0.9, 0.9])[:, None, None], 1.2 * b1
        blocks = [ilc.interpolate_arx([(a1, b1), (a2, b2)], ilc.hat_weights(np.arange(N), 2))]
        return blocks, 1.0, 0.5 + 0.2 * np.cos(np.arange(N))
    N = 60
    blocks = [random_ltv_ss(rng, N, 4, 2, 2), random_ltv_ss(rng, N, 3, 2, 2, varying=False)]
    return blocks, 2.0, 0.3


@pytest.mark.parametrize(
    ("name", "method"),
    [(c, m) for c in CASES for m in ("banded", "riccati") if (c, m) != ("ltv_ss_mimo", "banded")],
)
def test_norm_optimal_matches_the_dense_lifted_solution(name, method, rng):
    blocks, V, W = build_case(name, rng)
    no = ilc.norm_optimal(blocks, V=V, W=W, method=method)
    N, m, p = no.N, no.m, no.p
    # dense reference from the test's own Markov-parameter loops, block-diagonal per axis
    G = np.zeros((N, p, N, m))
    po = mo = 0
    for blk in blocks:
        ss = blk.to_state_space() if isinstance(blk, ilc.LTVARX) else blk
        Gb = ss_lifted_loop(ss.A, ss.B, ss.C, ss.D).reshape(N, blk.p, N, blk.m)
        G[:, po : po + blk.p, :, mo : mo + blk.m] = Gb
        po, mo = po + blk.p, mo + blk.m
    G = G.reshape(N * p, N * m)
    v, w = no.v.ravel(), no.w.ravel()
    e = rng.standard_normal((N, p))
    z = rng.standard_normal((N, m))
    ref = (dense_learning(G, v, w) @ e.ravel()).reshape(N, m)
    got = no.learn(e)
    assert np.linalg.norm(got - ref) <= 1e-9 * np.linalg.norm(ref)
    ref_z = np.linalg.solve(G.T @ (v[:, None] * G) + np.diag(w), G.T @ (v * e.ravel()) + z.ravel())
    assert np.linalg.norm(no.solve(e, z).ravel() - ref_z) <= 1e-9 * np.linalg.norm(ref_z)
    np.testing.assert_allclose(no.lifted(), G, atol=1e-11)


def test_norm_optimal_rejects_what_it_cannot_solve(rng):
    ss = random_ltv_ss(rng, 20, 3, 1, 1)
    with pytest.raises(ValueError, match="LTVARX"):
        ilc.norm_optimal(ss, method="banded")
    with pytest.raises(ValueError, match="positive"):
        ilc.norm_optimal(ss, W=0.0)


def test_norm_optimal_with_tiny_input_weight_inverts_a_perfect_model(rng):
    # closed form: e1 = (I - G L) e0 = W (G G' + W)^-1 e0 -> 0 as W -> 0, except the first
    # N_k = 2 samples, which no input reaches (delay 2)
    N = 200
    model = ilc.arx_from_tf(*LOCAL[0], N)
    d = scipy.signal.lfilter([1.0], [1.0, -0.95], rng.standard_normal(N))
    worst = []
    for W in (1e-8, 1e-10):
        no = ilc.norm_optimal(model, V=1.0, W=W)
        e1 = d - model.simulate(no.update(np.zeros((N, 1)), d[:, None]))[:, 0]
        np.testing.assert_allclose(e1[:2], d[:2], atol=1e-12)
        worst.append(np.abs(e1[2:]).max())
    assert worst[1] < 1e-4 * np.abs(d).max()
    assert 50 < worst[0] / worst[1] < 200  # the residual scales with W


def mismatched_plant(N, stretch):
    """The model's local ARX models with every resonance moved by a factor."""
    w = ilc.hat_weights(np.linspace(0, 1, N), 3)
    bad = [local_arx(12.0 * stretch, 31.0 * stretch), local_arx(15.0 * stretch, 30.0 * stretch),
           local_arx(18.0 * stretch, 32.0 * stretch)]  # fmt: skip
    return ilc.interpolate_arx(LOCAL, w), ilc.interpolate_arx(bad, w)


def test_converged_error_is_the_papers_closed_form(rng):
    N = 160
    model, plant = mismatched_plant(N, 1.05)
    q = ilc.ZeroPhaseLowpass(30.0, DT, order=4, pad="zero")
    no = ilc.norm_optimal(model, V=1.0, W=0.5)
    G = plant.lifted()
    L = dense_learning(model.lifted(), np.ones(N), 0.5 * np.ones(N))
    Q = q.matrix(N)
    d = scipy.signal.lfilter([1.0], [1.0, -0.97], rng.standard_normal(N))
    # e_inf = (I - G (I - Q + Q L G)^-1 Q L) d  (eq. 15), u_inf likewise
    u_inf = np.linalg.solve(np.eye(N) - Q + Q @ L @ G, Q @ L @ d)
    e_inf = d - G @ u_inf
    check = ilc.convergence_factor(no, q=q, plant=plant, method="dense")
    assert check.monotone
    u = np.zeros(N)
    dist = []
    for _ in range(60):
        e = d - plant.simulate(u[:, None])[:, 0]
        dist.append(np.linalg.norm(u - u_inf))
        u = no.update(u, e, q)
    # the inputs approach u_inf monotonically, at least as fast as sigma_max says
    dist = np.array(dist)
    live = dist[:-1] > 1e-9 * dist[0]  # above the round-off floor
    assert live.sum() > 10
    assert np.all((dist[1:] / dist[:-1])[live] <= check.sigma + 1e-9)
    np.testing.assert_allclose(d - plant.simulate(u[:, None])[:, 0], e_inf, atol=1e-6)


@pytest.mark.parametrize("pad", ["odd", "zero"])
def test_convergence_factor_lanczos_matches_dense(pad):
    N = 150
    model, plant = mismatched_plant(N, 1.1)
    w = ilc.hat_weights(np.linspace(0, 1, N), 3)
    blocks = [model, ilc.interpolate_arx(LOCAL[::-1], w)]
    no = ilc.norm_optimal(blocks, V=1.0, W=0.5)
    q = ilc.ZeroPhaseLowpass(25.0, DT, order=4, pad=pad)
    dense = ilc.convergence_factor(no, q=q, plant=[plant, blocks[1]], method="dense")
    lanczos = ilc.convergence_factor(no, q=q, plant=[plant, blocks[1]], method="lanczos")
    assert lanczos.converged
    assert abs(lanczos.sigma - dense.sigma) < 1e-7 * dense.sigma


# ---------------------------------------------------------------------------------------
# Iteration driver
# ---------------------------------------------------------------------------------------


def test_run_ilc_converges_and_detects_divergence(rng):
    N = 250
    model, plant = mismatched_plant(N, 1.03)
    t = np.arange(N) / N
    d = ilc.zero_phase_lowpass(rng.standard_normal(N).cumsum(), 8.0, DT) * np.sin(np.pi * t) ** 2
    r = d[:, None]  # a smooth reference (mostly below the Q cut-off); the plant starts at rest

    def plant_step(u):
        return plant.simulate(u) + 1e-4 * rng.standard_normal((N, 1))

    q = ilc.ZeroPhaseLowpass(30.0, DT, order=4, pad="zero")
    good = ilc.norm_optimal(model, V=1.0, W=0.5)
    res = ilc.run_ilc(plant_step, lambda u, e: good.update(u, e, q), np.zeros((N, 1)), r, 10)
    assert res.status is ilc.Status.COMPLETED and res.ok
    assert res.rms[-1] < 0.1 * res.rms[0] and res.best >= 8
    assert res.history[0].rms_axis.shape == (1,)

    # a model whose resonances sit 40 % too low and no Q filter: the learning pushes energy
    # where the plant's phase is off by more than 90 degrees, and the error grows
    wrong = ilc.interpolate_arx(
        [local_arx(12 * 0.6, 31 * 0.6), local_arx(15 * 0.6, 30 * 0.6),
         local_arx(18 * 0.6, 32 * 0.6)], ilc.hat_weights(np.linspace(0, 1, N), 3))  # fmt: skip
    bad = ilc.norm_optimal(wrong, V=1.0, W=0.05)
    check = ilc.convergence_factor(bad, plant=plant)
    assert check.sigma > 1.0 and not check.monotone
    res = ilc.run_ilc(plant_step, lambda u, e: bad.update(u, e), np.zeros((N, 1)), r, 30)
    assert res.status is ilc.Status.DIVERGED and not res.ok
    assert "grew" in res.message
    assert res.history[-1].rms > 1.05 * min(h.rms for h in res.history)
    assert res.best < len(res.history) - 1  # the returned input is the best, not the last
    np.testing.assert_array_equal(res.u, res.inputs[res.best])
    # handed the convergence quantity, the driver refuses to start
    res = ilc.run_ilc(plant_step, bad.update, np.zeros((N, 1)), r, 30, sigma=check)
    assert res.status is ilc.Status.NOT_MONOTONE and len(res.history) == 1
    assert ">= 1" in res.message


def test_run_ilc_stops_at_tolerance(rng):
    N = 100
    model = ilc.arx_from_tf(*LOCAL[0], N)
    no = ilc.norm_optimal(model, V=1.0, W=1e-8)
    r = np.r_[np.zeros(10), np.ones(N - 10)][:, None]
    res = ilc.run_ilc(model.simulate, no.update, np.zeros((N, 1)), r, 20, atol=1e-3)
    assert res.status is ilc.Status.CONVERGED and res.rms[-1] <= 1e-3 < res.rms[0]


# ---------------------------------------------------------------------------------------
# ELS-regularised ILC and the Jacobian helper
# ---------------------------------------------------------------------------------------


def step_toeplitz(g, N):
    w = np.cumsum(np.r_[g, np.zeros(N)])[:N]
    return scipy.linalg.toeplitz(w, np.zeros(N))


@pytest.mark.parametrize("h", [1000.0, 3.0])
def test_els_matches_the_papers_dense_formula(h, rng):
    N = 180
    g = [np.r_[0.0, 0.2, 0.45, 0.3, 0.1, -0.05], np.r_[0.1, 0.5, 0.3, 0.1], np.r_[1.0]]
    gm = max(len(x) for x in g)
    G = np.array([np.pad(x, (0, gm - len(x))) for x in g])
    e = rng.standard_normal((N, 3)).cumsum(axis=0) * 1e-3
    got = ilc.els_correction(e, G, h=h)
    for j in range(3):
        Psi = step_toeplitz(G[j], N)  # Psi_w, from the step response w(k)
        dq = np.linalg.solve(h * np.eye(N) + Psi.T @ Psi, Psi.T @ e[:, j])  # eq. 13
        np.testing.assert_allclose(got[:, j], np.cumsum(dq), rtol=1e-9, atol=1e-12)


def test_els_iterations_reduce_the_joint_error(rng):
    N = 2000  # 1 ms samples, 2 s of motion
    t = np.arange(N) * 1e-3
    # joint loop: 8 Hz, damping 0.4, 3 ms delay, as an identified impulse response of
    # m_g = 200 elements (the tail beyond is under 1 % of the peak)
    wn = 2 * np.pi * 8
    b, a, _ = scipy.signal.cont2discrete(([wn**2], [1, 0.8 * wn, wn**2]), 1e-3, method="zoh")
    g = np.r_[0.0, 0.0, 0.0, scipy.signal.lfilter(np.squeeze(b), a, np.r_[1.0, np.zeros(196)])]
    q_d = 0.3 * np.sin(np.pi * t / t[-1]) ** 2 * np.sin(2 * np.pi * 1.5 * t)  # rad
    cor = np.zeros(N)
    rms = []
    for _ in range(4):
        q = scipy.signal.lfilter(g, [1.0], q_d + cor)
        e = q_d - q
        rms.append(np.sqrt(np.mean(e**2)))
        cor = ilc.els_update(cor, e, g, h=1000.0)
    assert rms[1] < 0.5 * rms[0] and rms[3] < 0.1 * rms[0]
    assert np.all(np.diff(rms) < 0)


def test_cartesian_to_joint(rng):
    J = rng.standard_normal((40, 6, 6)) + 3 * np.eye(6)
    e = rng.standard_normal((40, 6))
    dq = ilc.cartesian_to_joint(J, e)
    np.testing.assert_allclose(np.einsum("tij,tj->ti", J, dq), e, atol=1e-10)
    J[7, :, 5] = J[7, :, 4]
    with pytest.raises(ValueError, match="sample 7"):
        ilc.cartesian_to_joint(J, e)
