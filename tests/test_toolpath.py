"""Flank-milling tool paths: the minimax fit, cutter locations and the envelope check."""

from __future__ import annotations

import json
import warnings

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

import cam.toolpath as tp_mod
from cam.bspline import BSplineCurve
from cam.cl import CUT, closest_on_curve, read_cl, write_cl
from cam.envelope import cylinder_signed_distance, interpolate_poses, swept_distance
from cam.part import load_part, load_surface
from cam.plan import plan_tool_path
from cam.ruled import RuledSurface
from cam.toolpath import (
    ToolPathWarning,
    build_minimax_lp,
    check_design,
    design_grid,
    fit_tool_axis_surface,
    initial_axis_surface,
    min_concave_radius,
)
from compensation.cli import main
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"
CYLINDER = ROOT / "samples" / "cylinder-section" / "part.toml"


@pytest.fixture(scope="module")
def xiong_path():
    return plan_tool_path(load_part(XIONG))


def test_xiong_blade_meets_the_papers_tolerance(xiong_path):
    # The ruling-end offset path leaves tens of micrometres; the optimised one <= 5 um on
    # the dense 200 x 30 check grid (not the 20 x 10 fit targets).
    assert xiong_path.initial_check.max_abs > 0.04
    assert xiong_path.check.max_abs <= 0.005
    assert xiong_path.check.error.size == 200 * 30
    assert xiong_path.fit.status == "converged"


def test_developable_part_is_milled_within_a_micrometre():
    path = plan_tool_path(load_part(CYLINDER))
    assert path.check.max_abs <= 0.001


def test_accepted_objectives_decrease_monotonically(xiong_path):
    objs = xiong_path.fit.accepted_objectives
    assert objs.size > 3
    assert np.all(np.diff(objs) < 0)
    # Every rejected step was rejected because it did not lower the true objective.
    for s in xiong_path.fit.history:
        assert s.accepted == (s.trial < s.objective)


def test_lp_is_dpp_and_built_once(monkeypatch):
    prob, _ = build_minimax_lp(30, 12, 4)
    assert prob.is_dcp(dpp=True)
    calls, solves = [], []
    real_build = tp_mod.build_minimax_lp

    def counting(*a, **k):
        p, q = real_build(*a, **k)
        calls.append(p)
        real_solve = p.solve

        def solve(*sa, **sk):
            solves.append(q["J"].value.copy())
            return real_solve(*sa, **sk)

        p.solve = solve
        return p, q

    monkeypatch.setattr(tp_mod, "build_minimax_lp", counting)
    part = load_part(XIONG)
    R = part.tool.radius
    fit = tp_mod.fit_tool_axis_surface.uncached(  # the plain fit: it must build its LP
        design_grid(part.surface, 8, 4), R, initial_axis_surface(part.surface, R), max_iter=6
    )
    assert len(calls) == 1 and len(solves) >= 2
    assert not np.array_equal(solves[0], solves[-1])  # re-solved with new parameter values
    assert fit.history


def test_fit_recovers_a_known_offset_field():
    part = load_part(XIONG)
    s, R = part.surface, part.tool.radius
    U, V = np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 10), indexing="ij")
    u, v = U.ravel(), V.ravel()
    field = 0.05 + 0.03 * u  # mm, smooth: the part is to keep this much material
    targets = s.evaluate(u, v) + field[:, None] * s.normals(u, v)
    fit = fit_tool_axis_surface(targets, R, initial_axis_surface(s, R))
    assert fit.objective < 0.005
    # Measured from the design surface, the fitted envelope leaves exactly that field.
    from cam.distance import signed_distance
    from cam.toolpath import extended

    fp = signed_distance(extended(fit.axis, 0.1), s.evaluate(u, v))
    np.testing.assert_allclose(fp.side_distance - R, field, atol=0.005)


def test_envelope_check_equals_brute_force(xiong_path):
    design = xiong_path.part.surface
    R, L = xiong_path.part.tool.radius, xiong_path.part.tool.flute_length
    cl = xiong_path.cl
    t, a = interpolate_poses(cl.tip, cl.axis, L, 0.2)
    rng = np.random.default_rng(7)
    (u0, u1), _ = design.domain
    X = design.evaluate(rng.uniform(u0, u1, 400), rng.uniform(0, 1, 400))
    X = X + rng.normal(0, 0.5, X.shape)  # on both sides of the envelope
    culled = swept_distance(X, t, a, R, L)
    brute = swept_distance(X, t, a, R, L, cull=False)
    np.testing.assert_allclose(culled, brute, rtol=0, atol=1e-9)


def test_cylinder_distance_closed_forms():
    tip, k = np.zeros(3), np.array([0.0, 0.0, 1.0])
    X = np.array([[7.0, 0, 5], [2.0, 0, 5], [0, 0, -3], [8.0, 0, 13], [0, 1.0, 9.5]])
    d = cylinder_signed_distance(X, tip, k, 5.0, 10.0)
    np.testing.assert_allclose(d, [2.0, -3.0, 3.0, np.hypot(3, 3), -0.5])


def test_closest_point_on_curve_against_sampling(rng):
    c = load_part(XIONG).surface.q
    X = c.evaluate(rng.uniform(0, 1, 50)) + rng.normal(0, 3, (50, 3))
    s = closest_on_curve(c, X)
    dense = c.evaluate(np.linspace(0, 1, 200001))
    ref = np.linalg.norm(X[:, None] - dense[None], axis=2).min(axis=1)
    np.testing.assert_allclose(np.linalg.norm(c.evaluate(s) - X, axis=1), ref, atol=1e-6)


def test_cutter_locations_meet_the_chordal_tolerance_and_feed(xiong_path):
    cl, axis = xiong_path.cl, xiong_path.fit.axis
    cut = cl.kind == CUT
    assert cl.kind[0] != CUT and cl.kind[-1] != CUT and cut.sum() == len(cl) - 2
    np.testing.assert_allclose(np.linalg.norm(cl.axis, axis=1), 1.0)
    np.testing.assert_allclose(np.diff(cl.t), np.diff(cl.s) / xiong_path.part.cutting.feed)
    # Midpoints between neighbouring cutting poses stay within 1 um of the true tip path.
    from cam.cl import tip_points

    u = cl.u[cut]
    if u[0] > u[-1]:
        u = u[::-1]
    tips = tip_points(axis, u, xiong_path.part.surface.q, 0.1)[0]
    frac = np.linspace(0, 1, 21)[1:-1]
    dense = (u[:-1, None] * (1 - frac) + u[1:, None] * frac).ravel()
    true_tip, _ = tip_points(axis, dense, xiong_path.part.surface.q, 0.1)
    p0 = np.repeat(tips[:-1], frac.size, axis=0)
    p1 = np.repeat(tips[1:], frac.size, axis=0)
    e = (p1 - p0) / np.linalg.norm(p1 - p0, axis=1, keepdims=True)
    w = true_tip - p0
    off_chord = np.linalg.norm(w - np.einsum("ij,ij->i", w, e)[:, None] * e, axis=1)
    assert off_chord.max() <= 1.0e-3
    # The entry and exit poses are off the part by more than the radius.
    from cam.distance import signed_distance

    ends = signed_distance(xiong_path.part.surface, cl.tip[~cut]).distance
    assert ends.min() > xiong_path.part.tool.radius


def test_down_milling_keeps_the_material_on_the_right_of_the_feed(xiong_path):
    cl = xiong_path.cl
    f = np.diff(cl.tip, axis=0)[1:-1]
    k = cl.axis[1:-2]
    m = -xiong_path.part.surface.normals(np.full(len(k), 0.5), np.full(len(k), 0.5))
    assert np.all(np.einsum("ij,ij->i", np.cross(f, k), m) > 0)


def test_cl_file_round_trip(xiong_path, tmp_path):
    path = write_cl(tmp_path / "cl.csv", xiong_path.cl, {"part": "x"})
    back = read_cl(path)
    for name in ("t", "s", "tip", "axis", "feed", "kind"):
        np.testing.assert_allclose(
            getattr(back, name), getattr(xiong_path.cl, name), atol=1e-8, err_msg=name
        )
    text = path.read_text().splitlines()
    assert text[0] == "# robomill-cl v1"
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([*text[:12], text[12].replace(",", ",x", 1), *text[13:]]))
    with pytest.raises(Exception, match=r"bad.csv:13: values must be numbers"):
        read_cl(bad)


def _arc_surface(radius, outward, height=10.0):
    th = np.linspace(0, np.pi / 2, 4)
    k = 4 / 3 * np.tan(np.pi / 8) * radius  # the cubic quarter circle
    pts = np.array([[radius * np.cos(a), radius * np.sin(a), 0.0] for a in th])
    t0 = np.array([0.0, 1, 0]) * k
    t1 = np.array([-1.0, 0, 0]) * k
    ctrl = np.array([pts[0], pts[0] + t0, pts[-1] - t1, pts[-1]])
    knots = [0, 0, 0, 0, 1, 1, 1, 1]
    return RuledSurface(
        BSplineCurve(knots, ctrl, 3),
        BSplineCurve(knots, ctrl + np.array([0.0, 0.0, -height]), 3),
        outward,
    )


def test_concave_radius_and_gouging_warning():
    concave = _arc_surface(4.0, +1)  # S_u x S_v points to the axis: the tool is inside
    # The cubic quarter circle bends a little more than the circle at its ends.
    assert min_concave_radius(concave) == pytest.approx(4.0, rel=2e-2)
    assert min_concave_radius(_arc_surface(4.0, -1)) == np.inf
    msgs = check_design(concave, 5.0, 20.0)
    assert len(msgs) == 1 and "exceeds the smallest concave radius" in msgs[0]
    assert check_design(concave, 3.0, 20.0) == []


def test_bad_designs_raise_clear_errors():
    good = _arc_surface(40.0, -1)
    with pytest.raises(ValueError, match="shorter than the longest ruling"):
        check_design(good, 5.0, 8.0)
    c = good.p.control_points
    flat = RuledSurface(
        BSplineCurve(good.p.knots, c, 3),
        # Rulings of zero length at both ends.
        BSplineCurve(good.p.knots, c + np.array([[0, 0, 0], [0, 0, -9], [0, 0, -9], [0, 0, 0]]), 3),
    )
    with pytest.raises(ValueError, match="degenerate ruling"):
        check_design(flat, 5.0, 20.0)
    point = RuledSurface(BSplineCurve(good.p.knots, np.repeat(c[:1], 4, axis=0), 3), good.q)
    with pytest.raises(ValueError, match="zero length"):
        check_design(point, 5.0, 20.0)


def test_plan_warns_when_the_fit_cannot_converge():
    part = load_part(XIONG)
    with pytest.warns(ToolPathWarning, match="did not converge"):
        path = plan_tool_path(part, max_iter=2, check_grid=(20, 5))
    assert any("did not converge" in w for w in path.warnings)


@pytest.mark.slow
def test_toolpath_cli_writes_every_file(sample_part_path, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = CliRunner().invoke(main, ["toolpath", str(sample_part_path), "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    part = load_part(sample_part_path)
    out = tmp_path / part.name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fit"]["status"] == "converged"
    assert summary["envelope_check"]["max_abs_mm"] <= 0.005
    assert (
        summary["envelope_check"]["max_abs_mm"]
        < summary["envelope_check_initial"]["max_abs_mm"] + 1e-9
    )
    cl = read_cl(out / "cl.csv")
    assert len(cl) == summary["cl"]["poses"]
    axis = load_surface(out / "axis_surface.toml")
    assert isinstance(axis, RuledSurface)
    mesh = o3d.io.read_triangle_mesh(str(out / "envelope_error.ply"))
    assert mesh.has_vertex_colors() and len(mesh.vertices) == 200 * 30
    assert (out / "envelope_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "envelope_error.csv").read_text().splitlines()
    assert rows[0] == "u,v,x,y,z,error_mm" and len(rows) == 200 * 30 + 1
    assert "optimised path" in res.output
