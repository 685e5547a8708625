"""A measurement that does not fit its part is refused with the reason and the figure:
another part's measurement, points in other units, a wrong probe radius, datum planes at
other angles. Good measurements (the default world's cuts of the sample parts) pass."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from cam.part import load_part
from compensation.cli import main
from metrology.align import align
from metrology.align.fit import MisfitError, check_fit, fit_threshold
from metrology.points import write_points
from tests.conftest import CELL, ROOT, SAMPLE_PARTS

NAMES = [p.parent.name for p in SAMPLE_PARTS]


def _part(name):
    return load_part(ROOT / "samples" / name / "part.toml")


def _report(points_file, part_name, out):
    """``robomill measure-report`` in process: (exit code, output)."""
    res = CliRunner().invoke(
        main,
        [
            "measure-report",
            str(points_file),
            "--part",
            str(ROOT / "samples" / part_name / "part.toml"),
            "-o",
            str(out),
        ],
    )
    return res.exit_code, res.output


def _refusal(output: str, points_file) -> str:
    """The one error line of a refused run, without its ``robomill: error: FILE: ``."""
    lines = output.strip().splitlines()
    assert "Traceback" not in output
    assert lines[-1].startswith(f"robomill: error: {points_file}: "), output
    return lines[-1].removeprefix(f"robomill: error: {points_file}: ")


@pytest.mark.parametrize("name", NAMES)
def test_good_measurements_fit_with_a_margin(default_cut, name):
    """The default world's cuts (mean |e| up to 0.4 mm, more than a radial depth of
    0.3 mm) stay below half the threshold; their datum angles below a fifth of it."""
    sim = default_cut(name)
    part = sim.part
    res = align(part, sim.points)  # the check runs inside; raises if it refuses
    fc = check_fit(part, sim.points, res.coarse.T_part_tracker, res.coarse)
    assert fc.threshold == fit_threshold(part) == max(1.0, 3 * part.cutting.radial_depth)
    assert fc.median_abs < fc.threshold / 2
    assert fc.datum_shift < fc.threshold / 5
    assert 0.9 < fc.points_extent / fc.part_extent < 1.2
    # The figure is the truth's: the median |machined error| the world made where it
    # was probed (plus probing noise of ~15 um).
    truth = float(np.median(np.abs(sim.cut.error[sim.probed])))
    assert fc.median_abs == pytest.approx(truth, abs=0.05)


def test_another_parts_measurement_is_refused_not_reported(default_cut, tmp_path):
    """The xiong blade's measurement against the twisted blade's part file: refused
    (exit 2, one line on the points file), no report written. Before: exit 0 and radial
    depths of -2.8 to 2.6 mm in the compensation."""
    pts = write_points(tmp_path / "xiong" / "points.csv", default_cut("xiong2020-blade").points)
    code, out = _report(pts, "twisted-blade", tmp_path / "out")
    assert code == 2
    why = _refusal(out, pts)
    assert "another part" in why and re.search(r"span [\d.]+ mm while the part spans", why)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.json"))
    # compensate: the input fails with the reason, the batch exits non-zero.
    res = CliRunner().invoke(
        main,
        [
            "compensate",
            str(pts),
            "--part",
            str(ROOT / "samples" / "twisted-blade" / "part.toml"),
            "--cell",
            str(CELL),
            "-o",
            str(tmp_path / "comp"),
        ],
    )
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert "1 failed" in res.output and "another part" in res.output
    assert not list((tmp_path / "comp").rglob("*.src"))


def test_a_measurement_far_from_the_surface_names_the_median_distance(default_cut):
    """Same extent, other surface (the cylinder section's cut against the xiong blade):
    the distance check, with the median distance and the threshold."""
    sim = default_cut("cylinder-section")
    part = _part("xiong2020-blade")
    with pytest.raises(MisfitError) as err:
        align(part, sim.points)
    assert err.value.reason == "distance"
    msg = str(err.value)
    m = re.search(r"median distance ([\d.]+) mm over (\d+) surface points, more than 1.00 mm", msg)
    assert m and float(m.group(1)) > 1.0 and "another part" in msg


@pytest.mark.parametrize(
    "factor, hint",
    [(1000.0, "about 1000: coordinates in mm read as m?"), (1 / 25.4, "about 1/25.4")],
)
def test_wrong_units_are_named_before_anything_else(default_cut, tmp_path, factor, hint):
    """Points scaled by a unit factor: "the points span X mm while the part spans Y mm:
    wrong units?" (before: "points N and N+1 coincide")."""
    sim = default_cut("xiong2020-blade")
    scaled = dataclasses.replace(sim.points, xyz=sim.points.xyz * factor)
    pts = write_points(tmp_path / "points.csv", scaled)
    code, out = _report(pts, "xiong2020-blade", tmp_path / "out")
    assert code == 2
    why = _refusal(out, pts)
    m = re.search(r"the points span ([\d.e+]+) mm while the part spans ([\d.]+) mm \(ratio", why)
    assert m and hint in why and "wrong units?" in why and "coincide" not in why
    ratio = float(m.group(1)) / float(m.group(2))
    assert ratio == pytest.approx(factor, rel=0.1)


def test_an_export_in_metres_fits_as_m_and_is_refused_as_mm(default_cut, tmp_path):
    """A tracker export (no robomill header) in metres: read with units m it is converted
    and fits; read as mm it is refused as wrong units."""
    from metrology.importers import load_points

    sim = default_cut("xiong2020-blade")
    p = sim.points
    rows = ["label,feature,x,y,z"] + [
        f"{lab},{f},{x / 1000:.9f},{y / 1000:.9f},{z / 1000:.9f}"
        for lab, f, (x, y, z) in zip(p.labels, p.features, p.xyz, strict=True)
    ]
    export = tmp_path / "export.csv"
    export.write_text("\n".join(rows) + "\n")
    align(sim.part, load_points(export, units="m", probe_radius=3.0))  # fits
    with pytest.raises(MisfitError, match=r"about 1/1000: coordinates in m read as mm\?"):
        align(sim.part, load_points(export, units="mm", probe_radius=3.0))


@pytest.mark.parametrize("radius", [0.0, 6.0])
def test_a_wrong_probe_radius_is_named_with_the_offset(default_cut, tmp_path, radius):
    """The file says r but the ball was 3 mm: every centre is off the surface by about
    3 - r alike, so the message names the radius."""
    sim = default_cut("xiong2020-blade")
    assert sim.points.probe_radius == 3.0
    pts = write_points(
        tmp_path / "points.csv", dataclasses.replace(sim.points, probe_radius=radius)
    )
    code, out = _report(pts, "xiong2020-blade", tmp_path / "out")
    assert code == 2
    why = _refusal(out, pts)
    m = re.search(r"they lie ([+-][\d.]+) mm off it alike", why)
    assert m and f"a probe radius other than the file's {radius:g} mm?" in why
    # A radius too small puts the centres outside; the datum faces move by the same
    # difference, so the offset is at least the difference (less the cut's 0.4 mm).
    offset = float(m.group(1))
    assert np.sign(offset) == np.sign(3.0 - radius) and abs(offset) > abs(3.0 - radius) - 0.5


def test_datum_planes_at_other_angles_are_refused(default_cut):
    """Datum C's points turned by 2 degrees about an axis in its face (a workblank cut
    at another angle than the part file's): the frame is off by 2 degrees, about 3 mm
    over the part, so the measurement is refused with the angle."""
    sim = default_cut("xiong2020-blade")
    pts = sim.points
    sel = pts.select("datum_C")
    c = pts.xyz[sel].mean(axis=0)
    _, _, Vt = np.linalg.svd(pts.xyz[sel] - c)
    turn = Rotation.from_rotvec(np.radians(2.0) * Vt[0]).as_matrix()  # in-plane axis
    xyz = pts.xyz.copy()
    xyz[sel] = (xyz[sel] - c) @ turn.T + c
    with pytest.raises(MisfitError) as err:
        align(sim.part, dataclasses.replace(pts, xyz=xyz))
    assert err.value.reason == "datum angles"
    m = re.search(r"angles up to ([\d.]+) deg off", str(err.value))
    assert m and float(m.group(1)) == pytest.approx(2.0, abs=0.2)


def test_the_check_can_be_skipped_by_library_callers(default_cut):
    """``align(..., check=False)``: the old behaviour, a PARTIAL result with numbers."""
    sim = default_cut("cylinder-section")
    res = align(_part("xiong2020-blade"), sim.points, check=False)
    assert np.isfinite(res.rms)
