"""N-buffer cut simulation against closed forms, brute force and the envelope check."""

from __future__ import annotations

import numpy as np
import pytest

from cam.cutsim import dexel_cylinder_entry, simulate_cut
from cam.envelope import interpolate_poses
from cam.part import load_part
from cam.plan import plan_tool_path
from tests.conftest import ROOT

CYLINDER = ROOT / "samples" / "cylinder-section" / "part.toml"


def test_untouched_stock_keeps_its_allowance():
    part = load_part(CYLINDER)
    far = np.array([[500.0, 500.0, 0.0]])
    cut = simulate_cut(
        part.surface, far, np.array([[0, 0, 1.0]]), 5.0, 25.0, grid=(20, 5), allowance=0.3
    )
    np.testing.assert_allclose(cut.error, 0.3)
    assert not cut.cut.any()


def test_one_pose_gouges_by_the_closed_form_amount():
    # A 5 mm cutter parallel to the cylinder's axis at 44.9 mm from it cuts the R = 40 mm
    # surface down to r = 39.9 mm: 0.1 mm of gouge at its angle, and along the normal the
    # depth of a circle chord elsewhere.
    part = load_part(CYLINDER)
    th = np.radians(75.0)
    tip = np.array([[44.9 * np.cos(th), 44.9 * np.sin(th), -22.0]])
    cut = simulate_cut(
        part.surface, tip, np.array([[0, 0, 1.0]]), 5.0, 25.0, grid=(181, 5), allowance=0.3
    )
    ang = np.arctan2(cut.points[:, 1], cut.points[:, 0])
    # Along the radial dexel at angle a the cutter's circle (centre c, radius 5) is entered
    # where |r e_a - c| = 5 with r = 40 + s.
    c = 44.9
    disc = 25 - (c * np.sin(ang - th)) ** 2
    r_in = c * np.cos(ang - th) - np.sqrt(np.where(disc > 0, disc, 0.0))
    expect = np.where(disc > 0, np.clip(r_in - 40.0, -1.0, 0.3), 0.3)
    np.testing.assert_allclose(cut.error, expect, atol=1e-9)
    assert cut.error.min() == pytest.approx(-0.1, abs=1e-9)


def test_entry_points_against_sampling(rng):
    p = rng.normal(0, 3, (200, 3))
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tip, axis = np.zeros(3), np.array([0.0, 0.0, 1.0])
    s = dexel_cylinder_entry(p, n, tip, axis, 2.0, 4.0)
    grid = np.linspace(-10, 10, 40001)
    x = p[:, None, :] + grid[None, :, None] * n[:, None, :]
    inside = (np.hypot(x[..., 0], x[..., 1]) <= 2.0) & (x[..., 2] >= 0) & (x[..., 2] <= 4.0)
    first = np.where(inside.any(axis=1), grid[np.argmax(inside, axis=1)], np.inf)
    hit = np.isfinite(first)
    assert np.array_equal(hit, np.isfinite(s))
    np.testing.assert_allclose(s[hit], first[hit], atol=1e-3)  # the sampling step is 5e-4


@pytest.fixture(scope="module")
def xiong():
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    path = plan_tool_path(part)
    R, L = part.tool.radius, part.tool.flute_length
    t, a = interpolate_poses(path.cl.tip, path.cl.axis, L, float(np.sqrt(8 * R * 1e-4)))
    return part, path, t, a


def test_culled_equals_brute_force(xiong):
    part, _, t, a = xiong
    R, L = part.tool.radius, part.tool.flute_length
    fast = simulate_cut(part.surface, t, a, R, L, grid=(40, 8))
    slow = simulate_cut(part.surface, t, a, R, L, grid=(40, 8), cull=False)
    np.testing.assert_allclose(fast.error, slow.error, rtol=0, atol=1e-9)


def test_nominal_cut_equals_the_envelope_check(xiong):
    part, path, t, a = xiong
    cut = simulate_cut(
        part.surface,
        t,
        a,
        part.tool.radius,
        part.tool.flute_length,
        grid=(200, 30),
        allowance=part.cutting.radial_depth,
    )
    # Distance along the normal and Euclidean distance agree to second order in the
    # micrometre-sized errors.
    np.testing.assert_allclose(cut.error, path.check.error, atol=1e-6)
    assert cut.cut.all()
    mesh = cut.mesh()
    assert len(mesh.faces) == 2 * 199 * 29


@pytest.mark.slow
@pytest.mark.parametrize("name", ["xiong2020-blade", "twisted-blade", "cylinder-section"])
def test_window_search_equals_the_exact_cut(name):
    part = load_part(ROOT / "samples" / name / "part.toml")
    R, L = part.tool.radius, part.tool.flute_length
    path = plan_tool_path(part, check_grid=(20, 5))
    # A densely interpolated path (about 1e4 poses), the case the window search is for.
    t, a = interpolate_poses(path.cl.tip, path.cl.axis, L, 0.01)
    exact = simulate_cut(part.surface, t, a, R, L, grid=(60, 12))
    window = simulate_cut(part.surface, t, a, R, L, grid=(60, 12), method="window")
    np.testing.assert_allclose(window.error, exact.error, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="method"):
        simulate_cut(part.surface, t, a, R, L, grid=(5, 3), method="fast")


def test_window_search_seeded_between_columns_equals_the_exact_cut():
    """A grid fine along u, where most dexels start from a pose interpolated between
    searched columns (the 60 x 12 grid above mostly exercises the fallback)."""
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    R, L = part.tool.radius, part.tool.flute_length
    path = plan_tool_path(part, check_grid=(20, 5))
    t, a = interpolate_poses(path.cl.tip, path.cl.axis, L, 0.01)
    exact = simulate_cut(part.surface, t, a, R, L, grid=(400, 5))
    window = simulate_cut(part.surface, t, a, R, L, grid=(400, 5), method="window")
    np.testing.assert_allclose(window.error, exact.error, rtol=0, atol=1e-12)


def test_window_search_falls_back_where_the_seed_is_wrong():
    """Dexels shuffled out of grid order: the interpolated seeds are wrong, the searches
    end on their windows' edges or find nothing, and the full search takes over."""
    from cam.cutsim import _window_entries

    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    R, L = part.tool.radius, part.tool.flute_length
    path = plan_tool_path(part, check_grid=(20, 5))
    t, a = interpolate_poses(path.cl.tip, path.cl.axis, L, 0.01)
    exact = simulate_cut(part.surface, t, a, R, L, grid=(60, 12))
    perm = np.random.default_rng(0).permutation(len(exact.points))
    entry = _window_entries(
        exact.points[perm], exact.normals[perm], t, a, np.full(len(t), R), L, 0.3, 1.0, (60, 12)
    )
    np.testing.assert_allclose(
        np.clip(np.minimum(entry, 0.3), -1.0, 0.3), exact.error[perm], rtol=0, atol=1e-12
    )


def test_a_recut_removes_only_what_stands_above_the_earlier_cut():
    # On the cylinder section (closed form above): a first cut at 44.9 mm from the axis
    # leaves r = 39.9 mm where it passed; recut from that surface, a cutter further out
    # (45.1 mm: it reaches r = 40.1 only) removes nothing more, one further in (44.8 mm)
    # leaves what a single cut of it from the fresh stock leaves wherever it reaches
    # below the first cut, and the first cut's surface elsewhere.
    part = load_part(CYLINDER)
    th = np.radians(75.0)
    axis = np.array([[0, 0, 1.0]])

    def cut(c, allowance=0.3):
        tip = np.array([[c * np.cos(th), c * np.sin(th), -22.0]])
        return simulate_cut(part.surface, tip, axis, 5.0, 25.0, grid=(181, 5), allowance=allowance)

    first = cut(44.9)
    np.testing.assert_allclose(cut(45.1, first.error).error, first.error, atol=1e-12)
    deeper, alone = cut(44.8, first.error), cut(44.8)
    np.testing.assert_allclose(deeper.error, np.minimum(first.error, alone.error), atol=1e-12)
    assert deeper.error.min() == pytest.approx(-0.2, abs=1e-9)
    np.testing.assert_array_equal(deeper.allowance, first.error)
    with pytest.raises(ValueError, match="shape"):
        cut(44.8, first.error[:-1])
