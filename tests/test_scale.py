"""Large inputs: part-info on a part of 2000 control points per curve, and the decomposition
of a dense, real-cut-like error field bounded by the data rather than by a patch count."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.interpolate import make_lsq_spline

from cam.part import load_part
from cam.ruled import ruled_surface_facts
from compensation.cli import main
from metrology.decompose import MIN_MORAN, decompose
from metrology.tracker import sampling_grid
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


def _rows(a: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{x:.9f}" for x in r) + "]" for r in a) + "]"


def _refit_part(src, n_ctrl: int, dst) -> None:
    """``src``'s part file with both boundary curves refitted (least squares on 8 n_ctrl
    samples) as cubic B-splines of ``n_ctrl`` control points on uniform knots."""
    s = load_part(src).surface
    t = np.concatenate([[0.0] * 3, np.linspace(0, 1, n_ctrl - 2), [1.0] * 3])
    x = np.linspace(0, 1, 8 * n_ctrl)
    fitted = {k: make_lsq_spline(x, c.evaluate(x), t, 3).c for k, c in (("p", s.p), ("q", s.q))}
    lines = []
    for line in src.read_text().splitlines():
        if line.startswith("knots ="):
            line = "knots = [" + ", ".join(repr(float(k)) for k in t) + "]"
        elif line[:4] in ("p = ", "q = "):
            line = f"{line[0]} = {_rows(fitted[line[0]])}"
        lines.append(line)
    dst.write_text("\n".join(lines) + "\n")


def test_part_info_on_2000_control_points_per_curve_is_right_and_small(tmp_path):
    """Its time (goal: under 10 s) is a benchmark's, tests/benchmarks/part_info.py."""
    big = tmp_path / "part.toml"
    _refit_part(XIONG, 2000, big)
    args = ["part-info", str(big), "-o", str(tmp_path / "out"), "--json"]
    tracemalloc.start()
    res = CliRunner().invoke(main, args)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert res.exit_code == 0, res.output
    # Before: (points x 4 rulings per knot span) start matrices, 8.4 GB; now the sampling's.
    assert peak < 1024**3, f"peak {peak / 1024**2:.0f} MB"
    import json

    facts = json.loads(res.output)
    assert facts["surface"]["control_points"] == [2000, 2000]
    # The refit follows the sample's curves to well under a micrometre: same facts.
    ref = ruled_surface_facts(load_part(XIONG).surface)
    assert facts["surface"]["area_mm2"] == pytest.approx(ref.area_mm2, abs=1e-3)
    assert facts["surface"]["p_length_mm"] == pytest.approx(ref.p_length_mm, abs=1e-4)
    assert facts["surface"]["twist_max_abs_deg"] == pytest.approx(ref.twist_max_abs_deg, abs=1e-3)
    assert facts["mesh"]["chord_error_mm"] <= 0.01


SIGMA = 0.016  # mm, the white part of a real cut's residual (the 1e6-point default cut)


def _smooth(u, v):
    """Injected systematic field (mm): an offset, a tilt, a bow and a twist."""
    return -0.38 + 0.15 * u * (1 - 0.5 * v) + 0.05 * np.sin(np.pi * u) * v - 0.04 * v**2


def test_dense_real_cut_like_errors_stop_at_a_field_the_data_bound():
    """1e5 points: a smooth field, a 2 mm ripple of 4 um (what a cut leaves finer than any
    compensable field: detectable at this density (Z about 9), but a few per cent of the
    variance) and 16 um of white noise. The plain rule refines until max_patches; the
    data-bounded one stops at the field the injected truth needs and recovers it."""
    s = load_part(XIONG).surface
    gu, gv = sampling_grid(s)
    rng = np.random.default_rng(21)
    n = 100_000
    u = rng.uniform(gu.min(), gu.max(), n)
    v = rng.uniform(gv.min(), gv.max(), n)
    xyz = s.evaluate(u, v)
    ripple = 0.004 * np.sin(2 * np.pi * xyz[:, 0] / 2.0)
    e = _smooth(u, v) + ripple + rng.normal(0, SIGMA, n)
    d = decompose(u, v, e, coords=xyz)
    assert d.status == "resolved", d.message
    assert d.final.corrected.z > 5  # the ripple is significant ...
    share = d.final.corrected.statistic - d.final.corrected.expected
    assert 0 < share < MIN_MORAN  # ... but small: the stop is the effect size, not a count
    assert d.patches <= 4 and len(d.history) <= 2
    U, V = np.meshgrid(np.linspace(u.min(), u.max(), 80), np.linspace(v.min(), v.max(), 20))
    err = d.field(U.ravel(), V.ravel()) - _smooth(U.ravel(), V.ravel())
    assert np.sqrt(np.mean(err**2)) < 0.001  # mm: the injected field within 1 um RMS
    assert d.sigma == pytest.approx(np.sqrt(SIGMA**2 + 0.004**2 / 2), rel=0.02)


def test_a_decomposition_over_the_memory_limit_is_refused_before_the_work(monkeypatch):
    from cam.limits import ResourceLimitError

    rng = np.random.default_rng(5)
    u, v, e = rng.uniform(0, 1, 10_000), rng.uniform(0, 1, 10_000), rng.normal(0, 0.01, 10_000)
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", "10M")
    with pytest.raises(ResourceLimitError, match=r"10000 points needs about .* limit 10 MB"):
        decompose(u, v, e)
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", "1G")
    assert decompose(u, v, e).status == "converged"


def test_restricted_exact_weights_are_the_exact_weights_of_the_subset():
    from metrology.moran import inverse_distance_weights

    rng = np.random.default_rng(5)
    X = rng.random((300, 3))
    keep = rng.random(300) > 0.2
    W = inverse_distance_weights(X).restricted(keep)
    ref = inverse_distance_weights(X[keep])
    assert W.exact and W.n == keep.sum()
    assert abs(W.matrix - ref.matrix).max() < 1e-12


def test_restricted_knn_weights_keep_their_rows_and_locality_order():
    import scipy.sparse as sp

    from metrology.moran import inverse_distance_weights

    rng = np.random.default_rng(6)
    X = rng.random((5000, 3))
    keep = rng.random(5000) > 0.01
    W = inverse_distance_weights(X)
    R = W.restricted(keep)
    M, full = R.matrix, W.matrix
    assert np.allclose(M.sum(axis=1), 1.0)
    # Each kept row: its kept neighbours of the full weights, in the same proportions.
    idx = np.flatnonzero(keep)
    sub = full[idx][:, idx]
    ratio = sub.sum(axis=1)
    assert abs(M - sp.diags_array(1 / ratio) @ sub).max() < 1e-12
    assert np.array_equal(np.sort(R.order), np.arange(keep.sum()))


def test_a_split_started_at_given_knots_fits_those_first():
    rng = np.random.default_rng(7)
    u, v = rng.random(4000), rng.random(4000)
    e = 0.01 * np.sin(9 * u) * np.cos(7 * v) + 0.001 * rng.standard_normal(4000)
    d = decompose(u, v, e, start=(2, 3), min_moran=0)
    assert d.history[0].interior_knots == (2, 3)
    assert d.interior_knots[0] >= 2 and d.interior_knots[1] >= 3
    with pytest.raises(ValueError, match="start"):
        decompose(u, v, e, start=(-1, 0))


def test_alignment_of_a_dense_scan_on_a_subset_ends_at_the_all_points_fit():
    """Above SUBSET_POINTS the solve runs on a spread subset and finishes on all points:
    the pose lands within a small fraction of the fit's own 1-sigma of the all-points
    solve, with the same rejections (the subset size lowered here to keep it cheap)."""
    import dataclasses

    from compensation.sim import load_world, simulate
    from metrology.align import align
    from metrology.align.fine import spread_subset
    from robotprog.cell import load_cell

    part = load_part(XIONG)
    world = load_world(ROOT / "samples" / "worlds" / "default.toml", part)
    world = dataclasses.replace(world, plan=(120, 25))
    sim = simulate(part, load_cell(ROOT / "samples" / "cells" / "kr210-flank.toml"), world, seed=2)
    full = align(part, sim.points, reject=4.0, subset=None)
    sub = align(part, sim.points, reject=4.0, subset=600)
    assert "spread subset of 600" in sub.message and "spread subset" not in full.message
    sd = np.sqrt(np.diag(full.covariance))
    from cam import se3

    xi = se3.log_se3(sub.T_part_tracker @ se3.invert(full.T_part_tracker))
    assert np.all(np.abs(xi) < 0.05 * sd)
    assert set(sub.rejected) == set(full.rejected)
    assert sub.sigma == pytest.approx(full.sigma, rel=1e-4)
    # The subset is spread: each of 4 x 4 cells of the points' box holds its share.
    X = sim.points.xyz[sim.points.select("surface")]
    idx = spread_subset(X, 600)
    assert idx.size == 600 and np.unique(idx).size == 600
    A = (X - X.mean(axis=0)) @ np.linalg.svd(X - X.mean(axis=0), full_matrices=False)[2][:2].T
    cells = lambda a: np.minimum((4 * (a - A.min(0)) / np.ptp(A, 0)).astype(int), 3)  # noqa: E731
    share = np.bincount(cells(A[idx]) @ [4, 1], minlength=16) / 600
    assert np.allclose(share, np.bincount(cells(A) @ [4, 1], minlength=16) / len(X), atol=0.01)
    assert np.array_equal(spread_subset(X, 10**6), np.arange(len(X)))
