"""Areas, tessellations and geometry facts against closed forms and independent checks."""

from __future__ import annotations

import numpy as np
import pytest

from cam.distance import signed_distance
from cam.part import load_part
from cam.ruled import ruled_surface_facts
from cam.surface import surface_area, tessellate
from tests.conftest import ROOT


def test_cylinder_area_and_facts_are_closed_form():
    part = load_part(ROOT / "samples" / "cylinder-section" / "part.toml")
    exact = 40.0 * (np.pi / 2) * 20.0
    assert surface_area(part.surface) == pytest.approx(exact, rel=1e-9)
    f = ruled_surface_facts(part.surface)
    assert f.developable and f.twist_max_abs_deg < 1e-9
    assert f.ruling_length_min_mm == pytest.approx(
        20.0
    ) and f.ruling_length_max_mm == pytest.approx(20.0)
    assert f.p_length_mm == pytest.approx(40.0 * np.pi / 2, rel=1e-9)


def test_xiong_rulings_and_twist_at_the_ends_are_closed_form():
    f = ruled_surface_facts(load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml").surface)
    # u = 0: q - p = (0, 0, -15); u = 1: (0, 5, -15).
    assert f.ruling_length_min_mm == pytest.approx(15.0)
    assert f.ruling_length_max_mm == pytest.approx(np.sqrt(250.0))
    # u = 0: tangents 3 (12, 5, 0) and 3 (12, 10, 0) against the vertical ruling; u = 1: both
    # 3 (15, -5, 0), so no twist there.
    a0 = np.degrees(np.arctan2(12, -10) - np.arctan2(12, -5))
    assert abs(f.twist_at_ends_deg[0]) == pytest.approx(a0, abs=1e-9)
    assert f.twist_at_ends_deg[1] == pytest.approx(0.0, abs=1e-9)
    assert not f.developable


def test_area_quadrature_converges(sample_part):
    s = sample_part.surface
    # The default (16 points per span) has converged to rounding; 8 points is already close.
    assert surface_area(s) == pytest.approx(surface_area(s, per_span=48), rel=1e-13)
    assert surface_area(s, per_span=8) == pytest.approx(surface_area(s, per_span=48), rel=1e-8)


@pytest.mark.slow
def test_tessellated_area_approaches_integrated_area(sample_part):
    s = sample_part.surface
    exact = surface_area(s)
    errors = [abs(tessellate(s, tol).mesh.area - exact) / exact for tol in (0.01, 0.001)]
    assert errors[1] < 2e-5
    assert errors[1] < errors[0] / 4  # second order in the mesh size


def test_tessellation_meets_its_chord_tolerance_at_random_mesh_points(sample_part, rng):
    s = sample_part.surface
    tess = tessellate(s, 0.01)
    assert tess.chord_error <= 0.01
    mesh = tess.mesh
    # Independent probes: random barycentric points, not the centroids the mesher checks.
    faces = rng.integers(0, len(mesh.faces), 4000)
    w = rng.dirichlet(np.ones(3), 4000)
    pts = np.einsum("ij,ijk->ik", w, mesh.triangles[faces])
    assert signed_distance(s, pts).distance.max() <= 0.0105
    # Faces are wound outward: their normals agree with the surface normals.
    fp = signed_distance(s, mesh.triangles_center)
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals, fp.normal) > 0.99)
    np.testing.assert_allclose(s.evaluate(tess.uv[:, 0], tess.uv[:, 1]), mesh.vertices)
