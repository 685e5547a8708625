"""Alignment: planes and rigid fits, coarse alignment on datum planes and reference points,
fine point-to-surface alignment (known-truth recovery, covariance calibration, outliers,
locked directions) and a comparison with Open3D's point-to-plane ICP."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from cam import se3
from cam.distance import signed_distance
from cam.part import load_part
from metrology.align import (
    DOF_NAMES,
    Status,
    align,
    coarse_align_datums,
    coarse_align_references,
    compensate_probe,
    fine_align,
    fit_plane,
    free_dofs,
    rigid_fit,
    robust_sigma,
    surface_residuals,
)
from metrology.align.fine import _side_jacobian
from metrology.importers import load_points
from metrology.points import PointSet, write_points
from metrology.tracker import Tracker, sampling_grid
from tests.conftest import ROOT, SAMPLE_PARTS
from tests.reference import icp_target, point_to_plane_icp

R_PROBE = 3.0


# --- simulated measurements --------------------------------------------------------------


def _random_pose(rng, max_deg=20.0, max_mm=2000.0) -> np.ndarray:
    """T_tracker_part: a rotation up to max_deg about a random axis, a translation up to
    max_mm in a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_deg))).as_matrix()
    t = rng.normal(size=3)
    t *= rng.uniform(0, max_mm) / np.linalg.norm(t)
    return se3.from_rotation_translation(R, t)


def _datum_points(part, n=6, radius=8.0):
    """Contact points on a ring around each datum point, and their outward normals."""
    feats, pts, nrm = [], [], []
    for d in part.datums:
        a = np.cross(d.normal, [1.0, 0, 0] if abs(d.normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(d.normal, a)
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts.append(d.point + radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
        nrm.append(np.tile(d.normal, (n, 1)))
        feats += [f"datum_{d.name}"] * n
    return feats, np.vstack(pts), np.vstack(nrm)


def _tracker(T_tracker_part, noise=True, **kw) -> Tracker:
    """The tracker with the part frame as its world; noise as in metrology.tracker."""
    if not noise:
        kw.update(mpe_const=0.0, mpe_per_m=0.0, probe_accuracy=0.0)
    return Tracker(se3.invert(T_tracker_part), probe_radius=R_PROBE, **kw)


def _measure(part, T_tracker_part, rng, noise=True, plan=(25, 7)) -> PointSet:
    """Ball centres (tracker frame) of the 25 x 7 plan on the design surface and of six
    points per datum face, probed by the simulated tracker."""
    s = part.surface
    u, v = sampling_grid(s, *plan)
    feats, dp, dn = _datum_points(part)
    probe = _tracker(T_tracker_part, noise).probe(
        np.vstack([s.evaluate(u, v), dp]), np.vstack([s.normals(u, v), dn]), rng
    )
    labels = [f"S{i + 1:03d}" for i in range(len(u))]
    labels += [f"{f.removeprefix('datum_')}{i % 6 + 1:03d}" for i, f in enumerate(feats)]
    return PointSet(
        tuple(labels), ("surface",) * len(u) + tuple(feats), probe.measured, probe.t, "tracker", 3.0
    )


def _plan(part):
    u, v = sampling_grid(part.surface)
    return part.surface.evaluate(u, v), part.surface.normals(u, v)


def _errors(T_est, T_part_tracker, Q, free=None) -> tuple[float, float]:
    """(largest displacement of the part-frame points Q (mm), rotation angle (rad)) of the
    error T_est T_true^-1; with ``free``, of its free twist coordinates only (the locked
    ones move a surface onto itself and cannot be measured)."""
    D = T_est @ se3.invert(T_part_tracker)
    if free is not None:
        xi = np.zeros(6)
        xi[free] = se3.log_se3(D)[free]
        D = se3.exp_se3(xi)
    return float(np.linalg.norm(se3.apply(D, Q) - Q, axis=1).max()), se3.rotation_angle(D)


def _mahalanobis2(result, T_part_tracker, free, T_est=None) -> float:
    """xi^T C^-1 xi over the free coordinates, T_true = exp(xi) T_est, with C the
    result's covariance and T_est its transform (or another estimate)."""
    T_est = result.T_part_tracker if T_est is None else T_est
    e = se3.log_se3(T_part_tracker @ se3.invert(T_est))[free]
    C = result.covariance[np.ix_(free, free)]
    return float(e @ np.linalg.solve(C, e))


def _lock(part):
    """A quarter cylinder slides onto itself along and about its axis (the part z axis)."""
    return ("tz", "rz") if part.name == "cylinder-section" else ()


def _start(rng, free, t_mm=0.3, r_rad=3e-3) -> np.ndarray:
    """A random start error exp(xi), only in the free coordinates."""
    xi = np.concatenate([rng.normal(0, t_mm, 3), rng.normal(0, r_rad, 3)])
    xi[np.setdiff1d(np.arange(6), free)] = 0.0
    return se3.exp_se3(xi)


# --- planes and rigid fits ---------------------------------------------------------------


def test_fit_plane_gives_the_plane_its_flatness_and_rms(rng):
    n = np.array([1.0, 2.0, 2.0]) / 3
    a = np.cross(n, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    # A 4 x 4 grid, off the plane by +-0.01 mm in a checkerboard: orthogonal to the
    # in-plane coordinates, so the least-squares plane is the nominal one.
    i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    st_, tt = (10.0 * i - 15.0).ravel(), (8.0 * j - 12.0).ravel()
    off = 0.01 * (-1.0) ** (i + j).ravel()
    P = np.array([5.0, -3.0, 7.0]) + st_[:, None] * a + tt[:, None] * b + off[:, None] * n
    P = P[rng.permutation(16)]
    fit = fit_plane(P, towards=n)
    np.testing.assert_allclose(fit.normal, n, atol=1e-12)
    np.testing.assert_allclose(fit.point, [5.0, -3.0, 7.0], atol=1e-12)
    assert fit.count == 16
    assert fit.flatness == pytest.approx(0.02, abs=1e-12)
    assert fit.rms == pytest.approx(0.01, abs=1e-12)
    np.testing.assert_allclose(np.abs(fit.residuals), 0.01, atol=1e-12)
    assert fit_plane(P, towards=-n).normal @ n == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="at least 3"):
        fit_plane(P[:2])
    with pytest.raises(ValueError, match="collinear"):
        fit_plane(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]))


@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    st.floats(0.0, math.pi),
    st.lists(st.floats(-2000, 2000), min_size=3, max_size=3),
    st.integers(3, 8),
)
def test_rigid_fit_recovers_any_pose_without_reflection(axis, angle, t, n):
    axis = np.array(axis) + np.array([1e-3, 0, 0])
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    T = se3.from_rotation_translation(R, t)
    # n points, the first three coplanar with the origin (where a reflection would also fit).
    P = np.array([[10.0, 0, 0], [0, 12.0, 0], [-7.0, -5.0, 0], [3, 4, 9], [1, -8, 2]] * 2)[:n]
    T_fit = rigid_fit(P, se3.apply(T, P))
    assert np.linalg.det(T_fit[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T_fit, T, atol=1e-9)


def test_rigid_fit_refuses_collinear_and_too_few_points():
    line = np.outer(np.arange(4.0), [1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="collinear"):
        rigid_fit(line, line + 5)
    with pytest.raises(ValueError, match="at least 3"):
        rigid_fit(line[:2], line[:2])
    almost = line + np.array([[0, 0, 0], [0, 0, 1e-5], [0, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="collinear"):
        rigid_fit(almost, almost)


# --- coarse alignment --------------------------------------------------------------------


def test_coarse_datum_alignment_is_exact_without_noise(sample_part, rng):
    T_tp = _random_pose(rng)
    pts = _measure(sample_part, T_tp, rng, noise=False)
    c = coarse_align_datums(pts, sample_part.datums)
    assert c.status is Status.SUCCESS and c.method == "datum_planes"
    disp, ang = _errors(c.T_part_tracker, se3.invert(T_tp), _plan(sample_part)[0])
    assert disp < 1e-9 and ang < 1e-12
    assert c.rms < 1e-9 and np.abs(c.angle_errors).max() < 1e-12
    assert [f.role for f in c.planes] == ["primary", "secondary", "tertiary"]
    for f, d in zip(c.planes, sorted(sample_part.datums, key=lambda d: d.role), strict=True):
        assert f.centres.count == 6
        # The measured outward normal is the CAD one seen from the tracker.
        np.testing.assert_allclose(c.T_part_tracker[:3, :3] @ f.normal, d.normal, atol=1e-12)
    # Ignoring the ball radius would put every face 3 mm out: the frame would be off.
    flat = PointSet(pts.labels, pts.features, pts.xyz, pts.t, pts.frame, 0.0)
    off = coarse_align_datums(flat, sample_part.datums).T_part_tracker
    assert _errors(off, se3.invert(T_tp), _plan(sample_part)[0])[0] > 2.9


def test_coarse_datum_alignment_with_noise_is_a_good_start(sample_part, rng):
    T_tp = _random_pose(rng)
    c = coarse_align_datums(_measure(sample_part, T_tp, rng), sample_part.datums)
    disp, ang = _errors(c.T_part_tracker, se3.invert(T_tp), _plan(sample_part)[0])
    assert disp < 0.5 and ang < 0.01
    assert 0.005 < c.rms < 0.03  # per-axis sigma 0.016 mm
    assert all(f.centres.flatness > 0 for f in c.planes)


@pytest.mark.slow
def test_one_gross_outlier_on_a_datum_face_is_rejected_not_masked():
    """Known truth: 12 noisy points per datum face (the default world's former plan), one of them
    moved 0.5 to 1.5 mm along the face normal. A least-squares plane tilts towards it and
    masks it (it stood at 3.8 robust sigmas on the default world's seed 6); the least-median
    plane and the studentised deleted residual find exactly it, and over 300 clean faces
    reject almost nothing (a normal tail of 4 sigmas at the t quantile of 8 degrees of
    freedom, for the worst of 12 points: about 1 face in 1000 by chance)."""
    from scipy.stats import norm
    from scipy.stats import t as student_t

    from metrology.align.coarse import _deleted_t, _least_median_residuals

    t_max = student_t.isf(norm.sf(4.0), 12 - 4)  # what coarse_align_datums uses at 4 sigma
    rng = np.random.default_rng(17)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.column_stack([6 * np.cos(ang), 3 * np.sin(ang), np.zeros(12)])  # mm, small face
    found = false = 0
    for k in range(300):
        P = ring + rng.normal(0, 0.012, ring.shape)
        bad = k % 2 == 0
        if bad:
            P[k % 12, 2] += rng.choice([-1, 1]) * rng.uniform(0.5, 1.5)
        w = int(np.argmax(np.abs(_least_median_residuals(P))))
        hit = abs(_deleted_t(P, w)) > t_max
        found += bad and hit and w == k % 12
        false += (not bad) and hit
    assert found == 150
    assert false <= 2
    # Through coarse_align_datums on the default world's part that showed it (seed 6:
    # C002 probed 1.3 mm off; the face's least-squares RMS had been 0.35 mm).
    import warnings
    from dataclasses import replace
    from pathlib import Path

    from cam.part import load_part
    from compensation.sim import load_world, simulate
    from robotprog.cell import load_cell

    root = Path(__file__).resolve().parents[1] / "samples"
    part = load_part(root / "xiong2020-blade" / "part.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = simulate(
            part,
            load_cell(root / "cells" / "kr210-flank.toml"),
            # 12 points a face, as the default world probed them when this was found.
            replace(load_world(root / "worlds" / "default.toml", part), datum_points=12),
            seed=6,
        )
    datum_outliers = {
        lab
        for lab, f, o in zip(sim.points.labels, sim.points.features, sim.outlier, strict=True)
        if o and f.startswith("datum")
    }
    assert datum_outliers == {"C002"}
    c = coarse_align_datums(sim.points, part.datums)
    assert set(c.rejected) == datum_outliers
    assert c.rms < 0.02


def test_coarse_datum_alignment_refuses_swapped_features_and_few_points(rng):
    part = load_part(SAMPLE_PARTS[0])
    pts = _measure(part, _random_pose(rng), rng, noise=False)
    swap = {"datum_B": "datum_C", "datum_C": "datum_B"}
    swapped = PointSet(
        pts.labels, tuple(swap.get(f, f) for f in pts.features), pts.xyz, pts.t, "tracker", 3.0
    )
    with pytest.raises(ValueError, match="mirror image"):
        coarse_align_datums(swapped, part.datums)
    keep = [i for i, f in enumerate(pts.features) if f != "datum_B" or pts.labels[i] < "B003"]
    few = PointSet(
        tuple(pts.labels[i] for i in keep),
        tuple(pts.features[i] for i in keep),
        pts.xyz[keep],
        pts.t[keep],
        "tracker",
        3.0,
    )
    with pytest.raises(ValueError, match=r"datum plane B .* has 2 points"):
        coarse_align_datums(few, part.datums)


def test_coarse_reference_alignment(sample_part, rng):
    T_tp = _random_pose(rng)
    pts = _measure(sample_part, T_tp, rng, noise=False)
    # Reference points: ball centres with known part-frame positions.
    pick = ["S001", "S025", "S088", "S151", "S175"]
    T_pt = se3.invert(T_tp)
    refs = {lab: se3.apply(T_pt, pts.xyz[pts.labels.index(lab)][None])[0] for lab in pick}
    c = coarse_align_references(pts, refs)
    assert c.method == "reference_points" and c.labels == tuple(pick) and c.rms < 1e-9
    assert _errors(c.T_part_tracker, T_pt, _plan(sample_part)[0])[0] < 1e-9
    with pytest.raises(ValueError, match="not among the measured points"):
        coarse_align_references(pts, {**refs, "X999": [0, 0, 0]})
    res = align(sample_part, pts, references=refs, lock=_lock(sample_part))
    assert res.status is Status.SUCCESS and res.coarse.method == "reference_points"
    assert _errors(res.T_part_tracker, T_pt, _plan(sample_part)[0])[0] < 1e-6


def test_coarse_reference_alignment_refuses_collinear_points():
    xyz = np.outer([0.0, 1.0, 2.5], [10.0, 5.0, 1.0])
    pts = PointSet(("R1", "R2", "R3"), ("reference",) * 3, xyz, np.full(3, np.nan), "tracker", 0)
    with pytest.raises(ValueError, match="collinear"):
        coarse_align_references(pts, {lab: x + 100 for lab, x in zip(pts.labels, xyz, strict=True)})


# --- fine alignment: known truth ---------------------------------------------------------


def test_coarse_then_fine_recovers_a_random_pose_exactly_without_noise(sample_part, rng):
    T_tp = _random_pose(rng)
    T_pt = se3.invert(T_tp)
    pts = _measure(sample_part, T_tp, rng, noise=False)
    res = align(sample_part, pts, lock=_lock(sample_part))
    assert res.status is Status.SUCCESS, res.message
    disp, ang = _errors(res.T_part_tracker, T_pt, _plan(sample_part)[0])
    assert disp < 1e-6 and ang < 1e-8
    assert res.coarse is not None and res.coarse.method == "datum_planes"
    assert res.rms < 1e-9 and res.n_excluded == 0 and res.rejected == ()


def test_fine_alignment_converges_from_a_perturbed_start_without_noise(sample_part, rng):
    T_tp = _random_pose(rng)
    T_pt = se3.invert(T_tp)
    pts = _measure(sample_part, T_tp, rng, noise=False)
    free = free_dofs(_lock(sample_part))
    T0 = _start(rng, free, 0.5, 0.01) @ T_pt
    res = align(sample_part, pts, T_part_tracker=T0, lock=_lock(sample_part))
    assert res.status is Status.SUCCESS, res.message
    assert 1 <= res.iterations <= 15
    assert np.all(np.diff(res.history) <= 1e-12)  # never a step up
    disp, ang = _errors(res.T_part_tracker, T_pt, _plan(sample_part)[0], free)
    assert disp < 1e-6 and ang < 1e-8
    assert _errors(T0, T_pt, _plan(sample_part)[0])[0] > 0.1  # it had work to do


def test_alignment_through_a_points_file(sample_part, rng, tmp_path):
    T_tp = _random_pose(rng)
    path = write_points(tmp_path / "points.csv", _measure(sample_part, T_tp, rng, noise=False))
    datums = [d.name for d in sample_part.datums]
    pts = load_points(path, datums=datums, min_surface=6, min_datum=3)
    res = align(sample_part, pts, lock=_lock(sample_part))
    assert res.status is Status.SUCCESS, res.message
    # The file rounds coordinates to 1 nm; the weakest direction amplifies that a little.
    disp, ang = _errors(res.T_part_tracker, se3.invert(T_tp), _plan(sample_part)[0])
    assert disp < 1e-4 and ang < 1e-6
    assert res.labels == pts.labels[:175]


@pytest.mark.slow
def test_reported_covariance_is_calibrated(sample_part):
    """Mahalanobis distance of the error under the reported covariance, over 200 seeds of
    the paper's noise on the 25 x 7 plan: below the chi-square 99 % quantile in >= 97 %."""
    s = sample_part.surface
    p, n = _plan(sample_part)
    lock = _lock(sample_part)
    free = free_dofs(lock)
    T_tp = _random_pose(np.random.default_rng(7))
    T_pt = se3.invert(T_tp)
    tracker = _tracker(T_tp)
    q99 = chi2(free.size).ppf(0.99)
    d2 = []
    for seed in range(200):
        g = np.random.default_rng(seed)
        centres = tracker.probe(p, n, g).measured
        T0 = _start(g, free, 0.02, 2e-4) @ T_pt
        # Steps of 1e-6 mm are far below the 0.01-0.3 mm spread of the estimates.
        res = fine_align(s, centres, T0, probe_radius=R_PROBE, lock=lock, xtol=1e-6)
        assert res.status is Status.SUCCESS, res.message
        d2.append(_mahalanobis2(res, T_pt, free))
    d2 = np.array(d2)
    assert np.mean(d2 < q99) >= 0.97
    # The mean of a chi-square(k) is k (a little more with sigma estimated from 175 points).
    assert free.size * 0.85 < d2.mean() < free.size * 1.25


def test_gross_outliers_are_rejected(sample_part):
    """3 % gross outliers (0.5 to 5 mm, within 60 deg of the normal): every one is rejected
    or, when pushed past an edge, excluded; few good points are rejected; the estimate
    stays within its covariance. Huber without rejection also copes, plain l2 does not."""
    s = sample_part.surface
    p, n = _plan(sample_part)
    lock = _lock(sample_part)
    free = free_dofs(lock)
    labels = [f"S{i + 1:03d}" for i in range(len(p))]
    false, d2_huber, d2_l2 = 0, [], []
    for seed in range(8):
        g = np.random.default_rng(100 + seed)
        T_tp = _random_pose(g)
        T_pt = se3.invert(T_tp)
        centres = _tracker(T_tp).probe(p, n, g).measured
        k = round(0.03 * len(p))
        idx = g.choice(len(p), k, replace=False)
        nt = n[idx] @ T_tp[:3, :3].T
        side = g.normal(size=(k, 3))
        side -= np.einsum("ij,ij->i", side, nt)[:, None] * nt
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        cos = g.uniform(0.5, 1.0, k) * g.choice([-1.0, 1.0], k)
        direction = cos[:, None] * nt + np.sqrt(1 - cos**2)[:, None] * side
        centres[idx] += direction * g.uniform(0.5, 5.0, k)[:, None]
        T0 = _start(g, free) @ T_pt
        res = fine_align(s, centres, T0, probe_radius=R_PROBE, lock=lock, reject=3.5)
        assert res.status is Status.SUCCESS, res.message
        injected = {labels[i] for i in idx}
        assert injected <= set(res.rejected) | set(res.excluded)
        assert not res.used[idx].any()
        false += len(set(res.rejected) - injected)
        assert _mahalanobis2(res, T_pt, free) < chi2(free.size).ppf(0.999)
        huber = fine_align(s, centres, T0, probe_radius=R_PROBE, lock=lock, loss="huber")
        l2 = fine_align(s, centres, T0, probe_radius=R_PROBE, lock=lock)
        # Under the covariance of the clean fit (l2's own is inflated by the outliers).
        d2_huber.append(_mahalanobis2(res, T_pt, free, T_est=huber.T_part_tracker))
        d2_l2.append(_mahalanobis2(res, T_pt, free, T_est=l2.T_part_tracker))
    assert false <= 4  # of 8 x 170 good points, at k = 3.5 about 0.6 expected
    assert np.median(d2_huber) < 3 * free.size < 10 * 3 * free.size < np.median(d2_l2)


def test_tracker_outliers_that_the_distances_can_see_are_rejected():
    """The tracker's own outlier model moves points in a random direction: a mostly
    tangential move leaves the distance unchanged (harmless, undetectable); every outlier
    whose distance moved by more than 8 sigma is rejected or excluded."""
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    p, n = _plan(part)
    caught = 0
    for seed in range(8):
        g = np.random.default_rng(300 + seed)
        T_tp = _random_pose(g)
        probe = _tracker(T_tp, outlier_rate=0.03).probe(p, n, g)
        nt = n @ T_tp[:3, :3].T
        seen = np.abs(np.einsum("ij,ij->i", probe.measured - probe.true_centre, nt))
        T0 = _start(g, free_dofs()) @ se3.invert(T_tp)
        res = fine_align(part.surface, probe.measured, T0, probe_radius=R_PROBE, reject=3.5)
        visible = probe.outlier & (seen > 8 * res.sigma)
        assert not res.used[visible].any()
        caught += visible.sum()
    assert caught >= 20


# --- fine alignment: status, locks, edges ------------------------------------------------


def test_cylinder_slides_on_itself_partial_unless_locked(rng):
    part = load_part(ROOT / "samples" / "cylinder-section" / "part.toml")
    T_tp = _random_pose(rng)
    T_pt = se3.invert(T_tp)
    pts = _measure(part, T_tp, rng)
    T0 = _start(rng, free_dofs(("tz", "rz")), 0.1, 1e-3) @ T_pt
    free = align(part, pts, T_part_tracker=T0)
    assert free.status is Status.PARTIAL
    assert "poorly constrained: 2 direction(s)" in free.message
    assert free.weakest_fraction < 1e-12
    # The weakest twist is a screw about the z axis: no x, y motion, no tilt.
    np.testing.assert_allclose(free.weakest[[0, 1, 3, 4]], 0, atol=1e-6)
    assert np.isinf(free.covariance[2, 2]) and np.isinf(free.covariance[5, 5])
    assert np.isfinite(free.covariance[0, 0])
    locked = align(part, pts, T_part_tracker=T0, lock=("tz", "rz"))
    assert locked.status is Status.SUCCESS, locked.message
    assert locked.free == ("tx", "ty", "rx", "ry")
    assert np.all(locked.covariance[[2, 5]] == 0) and np.all(locked.covariance[:, [2, 5]] == 0)
    assert np.all(np.isfinite(locked.covariance))
    # The locked coordinates stay where they started.
    xi = se3.log_se3(locked.T_part_tracker @ se3.invert(T0))
    assert abs(xi[2]) < 1e-6 and abs(xi[5]) < 1e-8
    by_index = align(part, pts, T_part_tracker=T0, lock=(2, 5))
    np.testing.assert_array_equal(by_index.T_part_tracker, locked.T_part_tracker)


def test_lock_names_and_indices():
    assert free_dofs().tolist() == [0, 1, 2, 3, 4, 5]
    assert free_dofs(("rz", 0)).tolist() == [1, 2, 3, 4]
    assert DOF_NAMES[free_dofs(("tx", "ty", "tz"))[0]] == "rx"
    for bad in ("qz", 6, True):
        with pytest.raises(ValueError, match="cannot lock"):
            free_dofs((bad,))


def test_too_few_points_is_a_failure_with_a_reason(rng):
    part = load_part(SAMPLE_PARTS[-1])
    T_tp = _random_pose(rng)
    pts = _measure(part, T_tp, rng)
    res = fine_align(part.surface, pts.xyz[:5], se3.invert(T_tp), probe_radius=R_PROBE)
    assert res.status is Status.FAILURE
    assert "too few points" in res.message and "7 are needed" in res.message
    np.testing.assert_array_equal(res.T_part_tracker, se3.invert(T_tp))
    locked = fine_align(
        part.surface,
        pts.xyz[:5],
        se3.invert(T_tp),
        probe_radius=R_PROBE,
        lock=("tz",),
        min_points=5,
    )
    assert locked.status is Status.FAILURE and "6 are needed" in locked.message


def test_points_beyond_the_edges_are_excluded_and_counted(sample_part, rng):
    s = sample_part.surface
    T_tp = _random_pose(rng)
    T_pt = se3.invert(T_tp)
    p, n = _plan(sample_part)
    (u0, u1), (v0, v1) = s.domain
    # Four points past the u ends of the surface, and one past the v = 1 edge.
    end = s.evaluate(np.array([u0, u0, u1, u1, 0.5]), np.array([v0, v1, v0, v1, v1]))
    tangent = s.derivatives(np.array([u0, u0, u1, u1, 0.5]), np.array([v0, v1, v0, v1, v1]))
    out = np.vstack(
        [
            -tangent.Su[:2] / np.linalg.norm(tangent.Su[:2], axis=1, keepdims=True),
            tangent.Su[2:4] / np.linalg.norm(tangent.Su[2:4], axis=1, keepdims=True),
            tangent.Sv[4:] / np.linalg.norm(tangent.Sv[4:], axis=1, keepdims=True),
        ]
    )
    extra = end + 6.0 * out
    centres = se3.apply(T_tp, np.vstack([p + R_PROBE * n, extra]))
    labels = [f"S{i + 1:03d}" for i in range(len(p))] + [f"X{i}" for i in range(5)]
    T0 = _start(rng, free_dofs(_lock(sample_part)), 0.05, 5e-4) @ T_pt
    res = fine_align(s, centres, T0, probe_radius=R_PROBE, labels=labels, lock=_lock(sample_part))
    assert res.status is Status.SUCCESS, res.message
    assert res.n_excluded == 5 and res.excluded == tuple(f"X{i}" for i in range(5))
    assert np.isnan(res.residuals[-5:]).all() and not res.used[-5:].any()
    assert "5 excluded" in res.message
    base = fine_align(s, centres[:-5], T0, probe_radius=R_PROBE, lock=_lock(sample_part))
    assert _errors(res.T_part_tracker, base.T_part_tracker, p)[0] < 1e-9


def test_iteration_limit_gives_partial(rng):
    part = load_part(SAMPLE_PARTS[-1])
    T_tp = _random_pose(rng)
    pts = _measure(part, T_tp, rng)
    T0 = _start(rng, free_dofs(), 0.5, 0.01) @ se3.invert(T_tp)
    res = align(part, pts, T_part_tracker=T0, max_iter=1)
    assert res.status is Status.PARTIAL and "not converged in 1 iterations" in res.message
    assert res.iterations == 1


def test_side_jacobian_matches_finite_differences(sample_part, rng):
    """Rows where an edge holds the foot point (distance to the edge) and where a signed
    distance is defined (rigid-motion derivative), against central differences."""
    s = sample_part.surface
    p, n = _plan(sample_part)
    (u0, u1), (v0, v1) = s.domain
    d = s.derivatives(np.array([u0, u1]), np.array([0.5 * (v0 + v1)] * 2))
    beyond = d.S + np.array([-3.0, 3.0])[:, None] * d.Su / np.linalg.norm(d.Su, axis=1)[:, None]
    X = np.vstack(
        [
            p[::25] + 2.0 * n[::25],
            beyond + 2.0 * s.normals(np.array([u0, u1]), np.array([0.5, 0.5])),
        ]
    )
    fp = signed_distance(s, X)
    assert fp.on_boundary[-2:].all() and fp.valid[:-2].all()
    J = _side_jacobian(fp)
    h = 1e-4
    for j in range(6):
        xi = np.zeros(6)
        xi[j] = h
        plus = signed_distance(s, se3.apply(se3.exp_se3(xi), X)).side_distance
        minus = signed_distance(s, se3.apply(se3.exp_se3(-xi), X)).side_distance
        fd = (plus - minus) / (2 * h)
        assert np.all(np.abs(J[:, j] - fd) <= 1e-4 * (1 + np.abs(fd))), (j, J[:, j] - fd)


# --- probe compensation ------------------------------------------------------------------


def test_probe_compensation_gives_the_contact_points(sample_part, rng):
    s = sample_part.surface
    p, n = _plan(sample_part)
    e = rng.uniform(-0.5, 0.5, len(p))  # a surface error along the normal
    centres = p + e[:, None] * n + R_PROBE * n
    np.testing.assert_allclose(surface_residuals(s, centres, R_PROBE), e, atol=1e-9)
    contact = compensate_probe(s, centres, R_PROBE)
    np.testing.assert_allclose(contact, p + e[:, None] * n, atol=1e-9)
    fp = signed_distance(s, centres)
    np.testing.assert_array_equal(compensate_probe(s, centres, R_PROBE, fp), contact)
    (u0, _), (v0, _) = s.domain
    far = (
        s.evaluate(np.array([u0]), np.array([v0]))
        - 10.0 * s.derivatives(np.array([u0]), np.array([v0])).Su
    )
    assert np.isnan(compensate_probe(s, far, R_PROBE)).all()
    assert np.isnan(surface_residuals(s, far, R_PROBE)).all()


def test_robust_sigma_ignores_outliers(rng):
    x = rng.normal(0, 0.02, 2000)
    x[:100] += 5.0
    assert robust_sigma(x) == pytest.approx(0.02, rel=0.1)
    assert np.isnan(robust_sigma(np.array([np.nan])))


def test_results_are_frozen(rng):
    part = load_part(SAMPLE_PARTS[-1])
    res = align(part, _measure(part, _random_pose(rng), rng))
    with pytest.raises(AttributeError):
        res.rms = 0.0
    for a in (res.T_part_tracker, res.residuals, res.covariance, res.coarse.T_part_tracker):
        with pytest.raises(ValueError):
            a[0] = 1.0


# --- against Open3D's ICP ----------------------------------------------------------------


@functools.cache
def _icp_target(path):
    """The ICP target of a part's surface (tests.reference.icp_target), once per part."""
    return icp_target(load_part(path).surface, R_PROBE)[0]


def test_at_least_as_accurate_as_open3d_point_to_plane_icp(sample_part_path):
    """Same ball centres, same start: robomill against Open3D's point-to-plane ICP on a
    tessellation of the same surface. Without noise robomill is exact and ICP is off by
    its tessellation; with the paper's noise the Mahalanobis distance of the error under
    robomill's covariance is about the number of free coordinates for robomill and larger
    for ICP (its bias comes on top of the same noise)."""
    part = load_part(sample_part_path)
    s = part.surface
    p, n = _plan(part)
    lock = _lock(part)
    free = free_dofs(lock)
    ours, icp = [], []
    for seed in range(11):
        g = np.random.default_rng(500 + seed)
        T_tp = _random_pose(g)
        T_pt = se3.invert(T_tp)
        centres = _tracker(T_tp, noise=seed > 0).probe(p, n, g).measured
        T0 = _start(g, free) @ T_pt
        res = fine_align(s, centres, T0, probe_radius=R_PROBE, lock=lock)
        T_icp, _ = point_to_plane_icp(_icp_target(sample_part_path), centres, T0)
        if seed == 0:
            ours_err = _errors(res.T_part_tracker, T_pt, p, free)[0]
            icp_err = _errors(T_icp, T_pt, p, free)[0]
            assert ours_err < 1e-6 < icp_err
            continue
        ours.append(_mahalanobis2(res, T_pt, free))
        icp.append(_mahalanobis2(res, T_pt, free, T_est=T_icp))
    assert np.mean(ours) < 1.5 * free.size
    assert np.mean(ours) <= np.mean(icp)
