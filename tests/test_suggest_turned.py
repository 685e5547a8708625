"""The suggestion's turned cuts: the arm turned about the tool axis turns what is fixed in
the tool frame (closed forms on the contact maps of the configured programs: a lateral
offset's signature rotates with the turn)."""

from __future__ import annotations

import numpy as np
import pytest

from cam.part import load_part
from cam.surface import unit_normals
from compensation.diagnose.contact import contact_map, predict
from compensation.effects import ToolFrameError
from compensation.experiments import Experiment, configured
from robotprog.cell import load_cell
from tests.conftest import CELL, ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


@pytest.fixture(scope="module")
def maps():
    """{phi_deg: contact map} of the blade's cut with the arm turned by phi, at a grid of
    design-surface points inside the flank (its outward normals)."""
    part = load_part(XIONG)
    cell = load_cell(CELL)
    (u0, u1), (v0, v1) = part.surface.domain
    U, V = np.meshgrid(np.linspace(u0, u1, 9)[1:-1], np.linspace(v0, v1, 5)[1:-1])
    d = part.surface.derivatives(U.ravel(), V.ravel())
    x, n = d.S, unit_normals(d.Su, d.Sv, part.surface.outward)
    out = {}
    for phi in (0.0, 90.0, 180.0):
        _, program = configured(part, cell, Experiment("t", "cut", phi_deg=phi))
        out[phi] = contact_map(part, predict(part, program, [], dexels=(60, 12)), x, n, [])
    return out


def _sig(cmap, effect, **values):
    e = type(effect)(**values)
    return cmap.signature(e, e.theta, effect.theta)


def test_an_offset_across_the_tool_axis_turns_with_the_arm(maps):
    tf = ToolFrameError()
    sx = {phi: _sig(m, tf, dx=0.05) for phi, m in maps.items()}
    sy = {phi: _sig(m, tf, dy=0.05) for phi, m in maps.items()}
    # Turned 180 degrees the tool frame's x and y point the other way: the error flips.
    np.testing.assert_allclose(sx[180.0], -sx[0.0], atol=2e-4)
    np.testing.assert_allclose(sy[180.0], -sy[0.0], atol=2e-4)
    # Turned 90 degrees (about +z, the tool axis), x lies where y was and y where -x was.
    a = np.sign(np.dot(sx[90.0], sy[0.0]))
    np.testing.assert_allclose(sx[90.0], a * sy[0.0], atol=2e-4)
    np.testing.assert_allclose(sy[90.0], -a * sx[0.0], atol=2e-4)
    # What one cut cannot see of an offset (along the feed) the turned cut sees: the weaker
    # of the two directions at 0 degrees is the stronger at 90.
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in (("x", sx[0.0]), ("y", sy[0.0]))}
    weak = min(rms, key=rms.get)
    turned = sx[90.0] if weak == "x" else sy[90.0]
    assert np.sqrt(np.mean(turned**2)) == pytest.approx(max(rms.values()), rel=1e-2)
    # On the blade the tool frame's y lies near the feed: 0.05 mm along it shows as 9.7 um
    # RMS in the first cut, along x as 49 um.
    assert max(rms.values()) > 0.04 and min(rms.values()) < 0.3 * max(rms.values())
