"""Simulated laser tracker with T-probe, and point files."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy.stats import chi

from cam import se3
from cam.errors import InputFileError
from cam.part import load_part
from cam.stats import CHI3_95
from metrology.points import PointSet, read_points, write_points
from metrology.tracker import Tracker, sampling_grid
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


def _tracker(**kw) -> Tracker:
    T = se3.from_rotation_translation(
        se3.exp_se3([0, 0, 0, 0.1, -0.2, 2.0])[:3, :3], [2000.0, -500.0, 300.0]
    )
    return Tracker(T, **kw)


def test_chi3_quantile():
    assert chi(3).ppf(0.95) == pytest.approx(CHI3_95, abs=1e-4)


def test_noise_free_probe_puts_the_ball_centre_r_along_the_normal(rng):
    s = load_part(XIONG).surface
    u, v = sampling_grid(s)
    p, n = s.evaluate(u, v), s.normals(u, v)
    tr = _tracker(mpe_const=0.0, mpe_per_m=0.0, probe_accuracy=0.0)
    res = tr.probe(p, n, rng)
    back = se3.apply(tr.T_world_tracker, res.measured)
    np.testing.assert_allclose(back - p, 3.0 * n, atol=1e-10)
    np.testing.assert_allclose(res.measured, res.true_centre, atol=0)
    assert len(u) == 175  # the paper's 25 x 7 plan


def test_empirical_noise_matches_the_stated_sigma(rng):
    tr = _tracker()
    # 1e4 probings of one point about 2 m from the tracker.
    p_tracker = np.array([[1200.0, 1400.0, 700.0]])
    p = se3.apply(tr.T_world_tracker, np.repeat(p_tracker, 10000, axis=0))
    n = np.tile([0.0, 0.0, 1.0], (10000, 1))
    res = tr.probe(p, n, rng)
    err = res.measured - res.true_centre
    sigma = tr.sigma(np.linalg.norm(res.true_centre[0]))
    # The standard error of a sigma estimate from 1e4 samples is about 0.7 %.
    np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.03)
    # 95 % of the 3-D errors stay within the combined bound.
    bound = np.hypot(0.015 + 0.006 * np.linalg.norm(p_tracker) / 1000, 0.035)
    assert np.mean(np.linalg.norm(err, axis=1) < bound) == pytest.approx(0.95, abs=0.01)


def test_outliers_at_the_configured_rate(rng):
    tr = _tracker(outlier_rate=0.05)
    s = load_part(XIONG).surface
    u, v = np.repeat(0.5, 4000), np.repeat(0.5, 4000)
    res = tr.probe(s.evaluate(u, v), s.normals(u, v), rng)
    assert res.outlier.mean() == pytest.approx(0.05, abs=0.012)
    gross = np.linalg.norm(res.measured - res.true_centre, axis=1)[res.outlier]
    assert gross.min() > 0.4 and gross.max() < 5.1


def test_same_seed_same_file_different_seed_different_noise(tmp_path):
    s = load_part(XIONG).surface
    u, v = sampling_grid(s)
    files = []
    for seed in (1, 1, 2):
        res = _tracker().probe(s.evaluate(u, v), s.normals(u, v), np.random.default_rng(seed))
        pts = PointSet(
            tuple(f"S{i + 1:03d}" for i in range(len(u))),
            ("surface",) * len(u),
            res.measured,
            res.t,
            "tracker",
            3.0,
        )
        files.append(write_points(tmp_path / f"p{len(files)}.csv", pts))
    digest = [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]
    assert digest[0] == digest[1] != digest[2]


def test_points_file_round_trip_and_errors(tmp_path, rng):
    xyz = rng.normal(0, 100, (20, 3))
    pts = PointSet(
        tuple(f"P{i}" for i in range(20)),
        ("surface",) * 10 + ("datum_A",) * 10,
        xyz,
        np.arange(20.0),
        "tracker",
        3.0,
    )
    path = write_points(tmp_path / "points.csv", pts)
    back = read_points(path)
    np.testing.assert_allclose(back.xyz, xyz, atol=1e-6)
    assert back.labels == pts.labels and back.frame == "tracker" and back.probe_radius == 3.0
    assert back.select("datum_A").tolist() == list(range(10, 20))
    text = path.read_text().splitlines()
    for lines, needle in [
        ([*text[:6], text[6].replace("P1", "P0"), *text[7:]], r"points.csv:7: label"),
        ([*text[:7], text[7].replace(",", ",nan,", 1), *text[8:]], r"points.csv:8: expected"),
        ([text[0], "# units: m", *text[2:]], "units"),
    ]:
        path.write_text("\n".join(lines) + "\n")
        with pytest.raises(InputFileError, match=needle):
            read_points(path)
