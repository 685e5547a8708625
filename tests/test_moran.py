"""Moran's I: weights, the plain test against esda, the residual-corrected moments against
dense formulas and Monte Carlo."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.distance import cdist

from cam.part import load_part
from metrology import moran as moran_module
from metrology.decompose import field_design, uniform_knots
from metrology.moran import (
    DEFAULT_NEIGHBOURS,
    design_factor,
    inverse_distance_weights,
    moran,
    moran_residuals,
    residual_moments,
)
from metrology.tracker import sampling_grid
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


@pytest.fixture(scope="module")
def esda_libpysal():
    # Third-party import-time deprecations are not ours to fix; only those are silenced,
    # and only while importing.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        import esda
        import libpysal
    return esda, libpysal


@pytest.fixture(scope="module")
def blade_points() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's 25 x 7 measuring grid on the xiong2020 blade: u, v (175,), xyz (175, 3) mm."""
    s = load_part(XIONG).surface
    u, v = sampling_grid(s)
    return u, v, s.evaluate(u, v)


def _esda_moran(esda_libpysal, y, weights):
    esda, libpysal = esda_libpysal
    w = libpysal.weights.WSP(weights.matrix).to_W()
    return esda.Moran(y, w, transformation="r", permutations=0, two_tailed=True)


def _reference_weights(X: np.ndarray, exponent: float, k: int | None) -> np.ndarray:
    """Brute force: d^-exponent over the k nearest other points (all when None), rows to 1."""
    D = cdist(X, X)
    np.fill_diagonal(D, np.inf)
    K = D**-exponent
    if k is not None:
        far = np.argsort(D, axis=1)[:, k:]
        np.put_along_axis(K, far, 0.0, axis=1)
    return K / K.sum(axis=1, keepdims=True)


@pytest.mark.parametrize(
    "case", ["blade-xyz-exact", "blade-uv-exact", "scatter-knn8", "scatter-knn8-skewed"]
)
def test_plain_moran_matches_esda(case, esda_libpysal, blade_points):
    rng = np.random.default_rng(7)
    if case.startswith("blade"):
        u, v, xyz = blade_points
        coords = xyz if "xyz" in case else np.column_stack([u, v])
        W = inverse_distance_weights(coords)
        assert W.exact
        y = 0.05 * np.sin(6 * u) + rng.normal(0, 0.02, u.size)  # autocorrelated
    else:
        coords = rng.uniform(0, 50, (400, 3))
        W = inverse_distance_weights(coords, neighbours=8)  # asymmetric kNN weights
        assert not W.exact
        y = rng.exponential(1.0, 400) if "skewed" in case else rng.normal(size=400)
    ours, ref = moran(y, W), _esda_moran(esda_libpysal, y, W)
    assert ours.method == "randomisation"
    assert ours.statistic == pytest.approx(ref.I, abs=1e-10)
    assert ours.expected == pytest.approx(ref.EI, abs=1e-12)
    assert ours.variance == pytest.approx(ref.VI_rand, rel=1e-10)
    assert ours.z == pytest.approx(ref.z_rand, abs=1e-10)
    assert ours.p_value == pytest.approx(ref.p_rand, abs=1e-10)


def test_constant_design_gives_esdas_normal_moments(esda_libpysal, blade_points):
    """The residual moments with X = 1 (fitting only the mean) are the textbook moments
    under normality: E = -1/(n-1) and esda's VI_norm."""
    _, _, xyz = blade_points
    W = inverse_distance_weights(xyz)
    y = np.random.default_rng(3).normal(size=xyz.shape[0])
    ref = _esda_moran(esda_libpysal, y, W)
    mom = residual_moments(W, np.ones((xyz.shape[0], 1)))
    assert mom.expected == pytest.approx(ref.EI, abs=1e-14)
    assert mom.variance == pytest.approx(ref.VI_norm, rel=1e-10)
    res = moran_residuals(y, W, np.ones((xyz.shape[0], 1)))
    assert res.statistic == pytest.approx(ref.I, abs=1e-12)
    assert res.z == pytest.approx(ref.z_norm, abs=1e-10)


def _dense_moments(W: np.ndarray, X: np.ndarray) -> tuple[float, float]:
    """Independent dense evaluation of the Cliff-Ord formulas for regression residuals."""
    n = W.shape[0]
    p = np.linalg.matrix_rank(X)
    M = np.eye(n) - X @ np.linalg.pinv(X)
    MW = M @ W
    S0 = W.sum()
    E = n / S0 * np.trace(MW) / (n - p)
    num = np.trace(MW @ M @ W.T) + np.trace(MW @ MW) + np.trace(MW) ** 2
    V = (n / S0) ** 2 * num / ((n - p) * (n - p + 2)) - E**2
    return E, V


def _scatter_design(rng, n=150, m=1):
    u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    X = field_design(u, v, uniform_knots(m), uniform_knots(m))
    return u, v, X


@pytest.mark.parametrize("neighbours", [None, 6])
@pytest.mark.parametrize("design", ["bspline", "rank-deficient", "filled"])
@pytest.mark.parametrize("blocks", ["one-dense", "dense", "sparse"])
def test_residual_moments_match_dense_formulas(neighbours, design, blocks, monkeypatch):
    rng = np.random.default_rng(11)
    u, v, X = _scatter_design(rng)
    if design == "rank-deficient":  # a repeated column and one that is a sum of two others
        Xd = X.toarray()
        X = sp.csr_array(np.column_stack([Xd, Xd[:, 3], Xd[:, 0] + Xd[:, 5]]))
    if design == "filled":  # few, full columns (a whitened design): the dense products
        X = sp.csr_array(X.toarray() @ rng.standard_normal((X.shape[1], 25)))
        assert moran_module._is_dense(X)
    else:  # the row blocks (a B-spline design on 1e5 points)
        monkeypatch.setattr(moran_module, "_is_dense", lambda X: False)
    if blocks != "one-dense":  # several row blocks, multiplied dense or sparse
        monkeypatch.setattr(moran_module, "CHUNK_ROWS", 37)
    if blocks == "sparse":
        monkeypatch.setattr(moran_module, "DENSE_COLUMNS", 0)
    W = inverse_distance_weights(np.column_stack([u, v]), neighbours=neighbours)
    mom = residual_moments(W, X)
    E, V = _dense_moments(W.matrix.toarray(), X.toarray())
    assert mom.rank == np.linalg.matrix_rank(X.toarray()) == 25
    assert mom.expected == pytest.approx(E, rel=1e-10)
    assert mom.variance == pytest.approx(V, rel=1e-9)
    # Far from the plain E[I] = -1/(n-1): the correction matters.
    assert mom.expected < -5 / (W.n - 1)


def test_residual_moments_match_monte_carlo():
    """Mean and variance of I over 20000 simulated regression residuals (normal errors)."""
    rng = np.random.default_rng(5)
    u, v, X = _scatter_design(rng, n=80, m=0)
    W = inverse_distance_weights(np.column_stack([u, v]), neighbours=10)
    f = design_factor(X)
    mom = residual_moments(W, f)
    nsim = 20000
    E = rng.normal(size=(W.n, nsim))
    Xd = X.toarray()
    R = E - Xd @ np.linalg.lstsq(Xd, E, rcond=None)[0]
    Wd = W.matrix.toarray()
    I = W.n / W.s0 * np.sum(R * (Wd @ R), axis=0) / np.sum(R * R, axis=0)  # noqa: E741
    se_mean = np.sqrt(mom.variance / nsim)
    assert I.mean() == pytest.approx(mom.expected, abs=4 * se_mean)
    # The variance of a sample variance: (m4 - s^4) / nsim, from the sample itself.
    c = I - I.mean()
    se_var = np.sqrt((np.mean(c**4) - np.mean(c**2) ** 2) / nsim)
    assert I.var() == pytest.approx(mom.variance, abs=4 * se_var)
    assert abs(I.mean() - (-1 / (W.n - 1))) > 20 * se_mean  # the plain E[I] is wrong here


def test_residual_test_projects_raw_values(blade_points):
    u, v, xyz = blade_points
    W = inverse_distance_weights(xyz)
    X = field_design(u, v, uniform_knots(0), uniform_knots(0))
    e = np.random.default_rng(2).normal(size=u.size) + 0.3 * u
    f = design_factor(X)
    raw, res = moran_residuals(e, W, f), moran_residuals(f.residuals(e), W, f)
    assert raw.statistic == pytest.approx(res.statistic, abs=1e-14)
    assert res.regressors == 16
    assert res.method == "residual"


def test_design_factor_gives_minimum_norm_least_squares():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(40, 5))
    X = np.column_stack([A, A[:, 0] - A[:, 2]])  # rank 5 of 6
    y = rng.normal(size=40)
    f = design_factor(X)
    assert f.rank == 5
    assert not f.full_rank
    ref = np.linalg.lstsq(X, y, rcond=None)[0]  # minimum-norm solution
    np.testing.assert_allclose(f.coefficients(y), ref, atol=1e-12)
    Q = sp.csr_array(X) @ f.transform
    np.testing.assert_allclose(Q.T @ Q, np.eye(5), atol=1e-12)


def test_knn_weights_with_all_neighbours_equal_the_exact_weights(blade_points):
    _, _, xyz = blade_points
    n = xyz.shape[0]
    exact = inverse_distance_weights(xyz)
    knn = inverse_distance_weights(xyz, neighbours=n - 1)
    assert exact.exact and knn.exact
    assert knn.neighbours == exact.neighbours == n - 1
    np.testing.assert_allclose(knn.matrix.toarray(), exact.matrix.toarray(), rtol=1e-13, atol=0)
    np.testing.assert_allclose(exact.matrix.toarray(), _reference_weights(xyz, 4.0, None))
    more = inverse_distance_weights(xyz, neighbours=10 * n)  # capped at n - 1
    assert more.neighbours == n - 1


def test_large_point_sets_use_sparse_knn_weights():
    rng = np.random.default_rng(8)
    X = rng.uniform(0, 100, (2500, 3))
    W = inverse_distance_weights(X, dense_max=2000)
    assert not W.exact
    assert W.neighbours == DEFAULT_NEIGHBOURS
    assert W.matrix.nnz == 2500 * DEFAULT_NEIGHBOURS
    assert W.order.shape == (2500,)
    assert not np.array_equal(W.order, np.arange(2500))  # the locality order is used
    M = W.matrix.toarray()
    np.testing.assert_allclose(M, _reference_weights(X, 4.0, DEFAULT_NEIGHBOURS), atol=1e-15)
    np.testing.assert_allclose(M.sum(axis=1), 1.0)
    assert np.all(np.diag(M) == 0)
    assert W.s0 == pytest.approx(2500)
    small = inverse_distance_weights(X[:300], dense_max=2000)
    assert small.exact


def test_weights_ignore_the_length_unit_and_rigid_motions(blade_points):
    _, _, xyz = blade_points
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    a = inverse_distance_weights(xyz, neighbours=12).matrix.toarray()
    b = inverse_distance_weights(1e-3 * xyz @ R.T + 5.0, neighbours=12).matrix.toarray()
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("neighbours", [None, 4])
def test_coincident_points_are_rejected(neighbours):
    X = np.random.default_rng(1).uniform(size=(50, 2))
    X[17] = X[3]
    with pytest.raises(ValueError, match="coincide"):
        inverse_distance_weights(X, neighbours=neighbours)


def test_bad_input_is_refused():
    W = inverse_distance_weights(np.random.default_rng(0).uniform(size=(30, 2)))
    with pytest.raises(ValueError, match="shape"):
        moran(np.zeros(29), W)
    with pytest.raises(ValueError, match="constant"):
        moran(np.ones(30), W)
    with pytest.raises(ValueError, match="NaN"):
        moran(np.full(30, np.nan), W)
    with pytest.raises(ValueError, match="rows"):
        residual_moments(W, np.ones((31, 1)))
    with pytest.raises(ValueError, match="at least 4"):
        inverse_distance_weights(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="whole number"):
        inverse_distance_weights(np.random.default_rng(0).uniform(size=(30, 2)), neighbours=0)
