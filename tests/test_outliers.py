"""Gross outliers of a diagnosis: random rejections give no region (calibration over seeds),
a band of rejections is found where it lies (an injected truth)."""

from __future__ import annotations

import numpy as np
import pytest

from compensation.diagnose.outliers import ALPHA, clustered_rejections


def _plan(n_u: int, n_v: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """A probing plan's foot points: an n_u x n_v grid over (0.02..0.98, 0.1..0.9), jittered."""
    U, V = np.meshgrid(np.linspace(0.02, 0.98, n_u), np.linspace(0.1, 0.9, n_v), indexing="ij")
    return (U.ravel() + rng.normal(0, 0.003, U.size), V.ravel() + rng.normal(0, 0.01, U.size))


@pytest.mark.parametrize(("n_u", "n_v", "rate"), [(35, 5, 0.03), (100, 20, 0.01)])
def test_random_rejections_make_no_region_in_most_measurements(n_u, n_v, rate):
    """Under the null (each point rejected independently at one rate) a region is reported
    in at most ALPHA of the measurements (Bonferroni over the windows); 300 seeds."""
    hits = 0
    for seed in range(300):
        rng = np.random.default_rng(seed)
        u, v = _plan(n_u, n_v, rng)
        rejected = rng.random(u.size) < rate
        e = np.where(rejected, rng.normal(0, 0.5, u.size), 0.0)
        hits += bool(clustered_rejections(u, v, rejected, e))
    assert hits <= 300 * ALPHA + 3  # ALPHA is a bound: the binomial scan is conservative


def test_a_band_of_rejections_near_the_start_of_the_cut_is_a_region():
    """23 points of a 175-point cut rejected in a band (u < 0.16, an unmodelled periodic
    error there), 2 more at random: one region, over that band."""
    rng = np.random.default_rng(4)
    u, v = _plan(35, 5, rng)
    band = u < 0.16
    rejected = band & (rng.random(u.size) < 0.8)
    rejected[rng.choice(np.flatnonzero(~band), 2, replace=False)] = True
    e = np.where(band, 0.04 + 0.11 * rng.random(u.size), rng.normal(0, 0.3, u.size))
    regions = clustered_rejections(u, v, rejected, e)
    assert len(regions) == 1
    r = regions[0]
    assert r["u"][0] <= u.min() + 1e-9 and 0.1 < r["u"][1] < 0.3
    assert r["rejected"] >= 0.8 * rejected[band].sum() and r["rate_ratio"] > 10
    assert 0.04 <= r["errors_mm"][0] <= r["errors_mm"][1] <= 0.15


def test_too_few_rejections_are_never_a_region():
    rng = np.random.default_rng(1)
    u, v = _plan(35, 5, rng)
    rejected = np.zeros(u.size, bool)
    rejected[:2] = True  # two neighbours: below MIN_CLUSTER
    assert clustered_rejections(u, v, rejected, np.zeros(u.size)) == ()
