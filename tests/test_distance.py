"""Signed distances and foot points against brute force, closed forms and finite
differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cam import se3
from cam.distance import (
    EDGE_U0,
    EDGE_V1,
    control_point_jacobian,
    rigid_motion_jacobian,
    signed_distance,
)
from cam.part import load_part
from tests.conftest import ROOT
from tests.reference import brute_force_foot_points, points_around


@pytest.mark.slow
@pytest.mark.parametrize("form", ["ruled", "bspline"])
def test_distance_matches_brute_force_within_1e6_mm(sample_part, rng, form):
    surface = sample_part.surface if form == "ruled" else sample_part.surface.to_bspline_surface()
    X = points_around(sample_part.surface, rng, 240)
    fp = signed_distance(surface, X)
    ref_d, _, _ = brute_force_foot_points(surface, X)
    assert fp.converged.all()
    # The solver may only be closer than brute force by brute force's own sampling error.
    assert np.max(np.abs(fp.distance - ref_d)) < 1e-6
    assert np.all(fp.distance <= ref_d + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(fp.points - fp.foot, axis=1), fp.distance)
    ok = fp.valid
    assert ok.mean() > 0.5
    np.testing.assert_allclose(np.abs(fp.signed[ok]), fp.distance[ok], atol=1e-9)
    assert np.isnan(fp.signed[fp.on_boundary]).all()


@pytest.mark.parametrize("form", ["ruled", "bspline"])
def test_warm_started_foot_points_equal_the_sampled_ones(sample_part, rng, form):
    """Newton from each point's earlier foot point (the points moved by 20 um since) gives
    the foot points of the full sampled search; a start far off falls back to it."""
    surface = sample_part.surface if form == "ruled" else sample_part.surface.to_bspline_surface()
    X = points_around(sample_part.surface, rng, 240)
    before = signed_distance(surface, X)
    moved = X + rng.normal(0, 0.02, X.shape)
    ref = signed_distance(surface, moved)
    u0, v0 = before.u.copy(), before.v.copy()
    u0[:5] = surface.domain[0][0]  # a few starts at the domain's corner
    warm = signed_distance(surface, moved, start=(u0, v0))
    np.testing.assert_allclose(warm.distance, ref.distance, atol=1e-9)
    np.testing.assert_allclose(warm.u, ref.u, atol=1e-7)
    np.testing.assert_allclose(warm.v, ref.v, atol=1e-7)
    np.testing.assert_array_equal(warm.on_boundary, ref.on_boundary)


def test_cylinder_distance_is_radial_offset_with_outward_sign(rng):
    part = load_part(ROOT / "samples" / "cylinder-section" / "part.toml")
    n = 2000
    theta = rng.uniform(np.radians(31), np.radians(119), n)
    r = rng.uniform(10.5, 70.0, n)  # inside the axis and far outside
    z = rng.uniform(-19.5, -0.5, n)
    X = np.column_stack([r * np.cos(theta), r * np.sin(theta), z])
    fp = signed_distance(part.surface, X)
    assert fp.valid.all()
    np.testing.assert_allclose(fp.signed, r - 40.0, atol=1e-8)
    np.testing.assert_allclose(np.arctan2(fp.foot[:, 1], fp.foot[:, 0]), theta, atol=1e-9)
    np.testing.assert_allclose(fp.foot[:, 2], z, atol=1e-9)


def test_points_beyond_an_edge_are_flagged_and_get_no_signed_distance():
    part = load_part(ROOT / "samples" / "cylinder-section" / "part.toml")
    # Beyond the z = -20 edge (v = 1) and beyond the 30 degree end (u = 0).
    X = np.array(
        [[0.0, 45.0, -25.0], [45 * np.cos(np.radians(20)), 45 * np.sin(np.radians(20)), -10]]
    )
    fp = signed_distance(part.surface, X)
    assert fp.on_boundary.all() and np.isnan(fp.signed).all()
    assert fp.edge[0] & EDGE_V1 and fp.edge[1] & EDGE_U0
    np.testing.assert_allclose(fp.distance[0], np.hypot(5.0, 5.0), atol=1e-9)
    # A point exactly below the edge along the normal line is not held by it.
    fp = signed_distance(part.surface, np.array([[0.0, 47.0, -20.0]]))
    assert not fp.on_boundary[0] and fp.signed[0] == pytest.approx(7.0, abs=1e-9)


def test_sign_convention_outward_is_positive(sample_part, rng):
    s = sample_part.surface
    (u0, u1), _ = s.domain
    u, v = rng.uniform(u0 + 0.05, u1 - 0.05, 200), rng.uniform(0.05, 0.95, 200)
    d = s.derivatives(u, v)
    n = np.cross(d.Su, d.Sv) * s.outward
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for off in (0.3, -0.3):
        fp = signed_distance(s, d.S + off * n)
        np.testing.assert_allclose(fp.signed, off, atol=1e-9)
        np.testing.assert_allclose(fp.u, u, atol=1e-8)


def test_control_point_jacobian_against_finite_differences(sample_part, rng):
    s = sample_part.surface
    X = points_around(s, rng, 60, max_offset=3.0, near_fraction=0.0)
    fp = signed_distance(s, X)
    Jsp = control_point_jacobian(s, fp)
    J = Jsp.toarray()
    assert J.shape == (60, 3 * s.n_ctrl)
    ok = fp.valid
    assert (~ok).any(), "the sample should include points beyond an edge"
    assert np.isnan(Jsp[np.flatnonzero(~ok)].data).all()
    assert np.isfinite(J[ok]).all()
    w = s.control_points.ravel()
    h = 1e-5
    cols = rng.choice(w.size, size=min(w.size, 18), replace=False)
    for j in cols:
        wp, wm = w.copy(), w.copy()
        wp[j] += h
        wm[j] -= h
        dp = signed_distance(s.with_control_points(wp.reshape(-1, 3)), X).signed
        dm = signed_distance(s.with_control_points(wm.reshape(-1, 3)), X).signed
        fd = (dp - dm) / (2 * h)
        np.testing.assert_allclose(J[ok, j], fd[ok], atol=2e-6)


def test_rigid_motion_jacobian_against_finite_differences(sample_part, rng):
    s = sample_part.surface
    X = points_around(s, rng, 80, max_offset=5.0, near_fraction=0.0)
    fp = signed_distance(s, X)
    J = rigid_motion_jacobian(fp)
    ok = fp.valid
    h = 1e-6
    for _ in range(6):
        xi = rng.normal(size=6)
        xi[3:] *= 0.01  # rad against mm, a comparable motion at 100 mm
        dp = signed_distance(s, se3.apply(se3.exp_se3(h * xi), X)).signed
        dm = signed_distance(s, se3.apply(se3.exp_se3(-h * xi), X)).signed
        np.testing.assert_allclose(J[ok] @ xi, ((dp - dm) / (2 * h))[ok], atol=1e-5)


@given(
    u=st.floats(0.02, 0.98),
    v=st.floats(0.02, 0.98),
    offset=st.floats(-4.0, 4.0),
)
def test_a_point_on_the_normal_line_has_that_signed_distance(u, v, offset):
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    s = part.surface
    d = s.derivatives(np.array([u]), np.array([v]))
    n = s.normals(np.array([u]), np.array([v]))
    fp = signed_distance(s, d.S + offset * n)
    assert fp.valid[0]
    assert fp.signed[0] == pytest.approx(offset, abs=1e-9)


def test_empty_and_bad_point_arrays():
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    assert len(signed_distance(part.surface, np.zeros((0, 3)))) == 0
    with pytest.raises(ValueError, match="shape"):
        signed_distance(part.surface, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        signed_distance(part.surface, np.array([[0.0, np.nan, 0.0]]))


def test_chunked_progress_reports_every_batch(rng):
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    X = points_around(part.surface, rng, 1000)
    calls = []
    fp = signed_distance(part.surface, X, chunk=300, progress=lambda a, b: calls.append((a, b)))
    assert calls == [(300, 1000), (600, 1000), (900, 1000), (1000, 1000)]
    whole = signed_distance(part.surface, X)
    np.testing.assert_array_equal(fp.distance, whole.distance)
