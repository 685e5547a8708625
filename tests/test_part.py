"""Part files: every sample loads; every kind of bad file gets a message naming the file,
the line, the field and the problem."""

from __future__ import annotations

import hashlib
import re
import subprocess
import sys

import numpy as np
import pytest

from cam.errors import InputFileError
from cam.part import load_part
from cam.ruled import RuledSurface
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


def test_every_sample_loads_with_consistent_units(sample_part):
    p = sample_part
    assert p.surface.outward in (1, -1)
    assert p.tool.radius == p.tool.diameter / 2
    assert 0 < p.cutting.radial_depth < p.tool.radius
    assert p.cutting.feed > 0 and p.cutting.spindle_speed > 0
    assert {d.role for d in p.datums} == {"primary", "secondary", "tertiary"}
    for d in p.datums:
        assert np.isclose(np.linalg.norm(d.normal), 1.0)


def test_xiong_sample_is_table_b1_with_table_1_conditions():
    p = load_part(XIONG)
    assert isinstance(p.surface, RuledSurface)
    np.testing.assert_array_equal(p.surface.p.knots, [0, 0, 0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(
        p.surface.p.control_points, [[-65, 55, -2], [-53, 60, -2], [-30, 55, -2], [-15, 50, -2]]
    )
    np.testing.assert_array_equal(
        p.surface.q.control_points, [[-65, 55, -17], [-53, 65, -17], [-30, 60, -17], [-15, 55, -17]]
    )
    assert (p.tool.diameter, p.tool.flutes) == (10.0, 3)
    assert p.cutting.mode == "down" and p.cutting.radial_depth == 0.3
    assert p.cutting.spindle_speed == pytest.approx(6000 * 2 * np.pi / 60)
    assert p.cutting.feed == pytest.approx(10.0)  # 600 mm/min in mm/s
    assert p.cutting.feed_per_tooth(3) == pytest.approx(600 / 6000 / 3)


def _edit(tmp_path, old, new, count=1):
    text = XIONG.read_text()
    assert old in text, old
    path = tmp_path / "part.toml"
    path.write_text(text.replace(old, new, count))
    return path


BAD = [
    # (id, old text, new text, field in message, words in message, key on the reported line)
    ("missing-field", "flutes = 3\n", "", "tool.flutes", "missing required key", "[tool]"),
    (
        "wrong-shape",
        "p = [[-65, 55, -2], [-53, 60, -2]",
        "p = [[-65, 55], [-53, 60, -2]",
        "surface.p",
        "shape",
        "p =",
    ),
    (
        "points-shape",
        "p = [[-65, 55, -2], [-53, 60, -2], [-30, 55, -2], [-15, 50, -2]]",
        "p = [[-65, 55, -2], [-53, 60, -2], [-30, 55, -2]]",
        "surface.p",
        "has 3 control points but the 8 knots of degree 3 need 4",
        "p =",
    ),
    (
        "non-monotone-knots",
        "knots = [0, 0, 0, 0, 1, 1, 1, 1]",
        "knots = [0, 0, 0, 0, 1, 0.5, 1, 1]",
        "surface.knots",
        "non-decreasing",
        "knots =",
    ),
    ("missing-units", 'units = "mm"\n', "", "units", "missing required key", None),
    ("wrong-units", 'units = "mm"', 'units = "inch"', "units", "must be in mm", "units ="),
    (
        "unknown-key",
        "flutes = 3",
        'flutes = 3\ncolour = "red"',
        "tool.colour",
        "unknown key",
        "colour =",
    ),
    ("unknown-section", "[stock]", "[stocks]", "stocks", "unknown key or section", "[stocks]"),
    (
        "wrong-type",
        "diameter = 10.0",
        'diameter = "ten"',
        "tool.diameter",
        "must be a number",
        "diameter =",
    ),
    (
        "negative",
        "radial_depth = 0.3",
        "radial_depth = -0.3",
        "cutting.radial_depth",
        "must be positive",
        "radial_depth =",
    ),
    ("bad-choice", 'mode = "down"', 'mode = "climb"', "cutting.mode", "one of down, up", "mode ="),
    ("nan", "max = [-5.0, 62.0, -2.0]", "max = [-5.0, nan, -2.0]", "stock.max", "NaN", "max ="),
    ("bad-toml", "flutes = 3", "flutes = = 3", "", "not valid TOML", "flutes = = 3"),
    (
        "short-flutes",
        "flute_length = 22.0",
        "flute_length = 12.0",
        "tool.flute_length",
        "longest ruling",
        "flute_length =",
    ),
    (
        "outside-stock",
        "min = [-75.0, 20.0, -22.0]",
        "min = [-60.0, 20.0, -22.0]",
        "stock",
        "does not lie inside the stock",
        "[stock]",
    ),
    (
        "duplicate-datum",
        'role = "secondary"',
        'role = "primary"',
        "datum",
        "exactly one primary",
        None,
    ),
    ("datum-role", 'role = "tertiary"', 'role = "fourth"', "datum[2].role", "one of", "role ="),
    (
        "zero-normal",
        "normal = [-1.0, 0.0, 0.0]",
        "normal = [0.0, 0.0, 0.0]",
        "datum[2].normal",
        "zero vector",
        "normal =",
    ),
    (
        "degenerate-datums",
        "normal = [-1.0, 0.0, 0.0]",
        "normal = [0.0, -1.0, 0.0]",
        "datum",
        "coplanar",
        None,
    ),
]


@pytest.mark.parametrize(
    ("old", "new", "field", "words", "line_key"), [b[1:] for b in BAD], ids=[b[0] for b in BAD]
)
def test_bad_part_file_message(tmp_path, old, new, field, words, line_key):
    path = _edit(tmp_path, old, new)
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    with pytest.raises(InputFileError) as info:
        load_part(path)
    err = info.value
    msg = str(err)
    assert msg.startswith(str(path)), msg
    assert words in msg and field in msg, msg
    if field:
        assert err.field == field
    if line_key is not None:
        assert err.line is not None, msg
        assert path.read_text().splitlines()[err.line - 1].strip().startswith(line_key), msg
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before


# Ranges of docs/formats.md: (old text, new text, field; None = accepted), at and beyond.
RANGES = [
    ("flutes = 3", "flutes = 20", None),
    ("flutes = 3", "flutes = 21", "tool.flutes"),
    ("helix_angle_deg = 30.0", "helix_angle_deg = 89.9", None),
    ("helix_angle_deg = 30.0", "helix_angle_deg = 90.0", "tool.helix_angle_deg"),
    ("spindle_speed_rpm = 6000.0", "spindle_speed_rpm = 200000.0", None),
    ("spindle_speed_rpm = 6000.0", "spindle_speed_rpm = 200001.0", "cutting.spindle_speed_rpm"),
    ("feed_mm_per_min = 600.0", "feed_mm_per_min = 120000.0", None),
    ("feed_mm_per_min = 600.0", "feed_mm_per_min = 120001.0", "cutting.feed_mm_per_min"),
    ("= 600000.0", "= 1200000.0", None),
    ("= 600000.0", "= 1300000.0", "tool.youngs_modulus_n_per_mm2"),
    ("stick_out = 35.0", "stick_out = 500.0", None),
    ("stick_out = 35.0", "stick_out = 501.0", "tool.stick_out"),
    ("k_te_n_per_mm = 7.53", "k_te_n_per_mm = 1001.0", "material.k_te_n_per_mm"),
    ("min = [-75.0, 20.0, -22.0]", "min = [-1e6, 20.0, -22.0]", None),
    ("min = [-75.0, 20.0, -22.0]", "min = [-1.000001e6, 20.0, -22.0]", "stock.min"),
    ("[-65, 55, -2]", '["-65", 55, -2]', "surface.p"),
    ("[-65, 55, -2]", "[-65, true, -2]", "surface.p"),
    ('name = "C"', 'name = "C-2_x"', None),
    ('name = "C"', 'name = "A"', "datum[2].name"),
    ('name = "C"', 'name = "../C"', "datum[2].name"),
    ('name = "C"', 'name = "C D"', "datum[2].name"),
    ('name = "C"', 'name = ""', "datum[2].name"),
]


@pytest.mark.parametrize(("old", "new", "field"), RANGES, ids=[r[1] for r in RANGES])
def test_field_ranges(tmp_path, old, new, field):
    path = _edit(tmp_path, old, new)
    if field is None:
        load_part(path)
        return
    with pytest.raises(InputFileError) as info:
        load_part(path)
    assert info.value.field == field, str(info.value)
    assert info.value.line is not None
    key = field.split(".")[-1]
    assert path.read_text().splitlines()[info.value.line - 1].startswith(f"{key} ="), key


def test_missing_file():
    with pytest.raises(InputFileError, match="file not found"):
        load_part(ROOT / "no-such-part.toml")


def test_cli_reports_bad_file_in_one_line_without_traceback(tmp_path):
    path = _edit(tmp_path, "knots = [0, 0, 0, 0, 1, 1, 1, 1]", "knots = [0, 0, 0, 1, 1, 1, 1]")
    run = subprocess.run(
        [sys.executable, "-c", "from compensation.cli import main; main()", "part-info", str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 2
    assert "Traceback" not in run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1
    assert re.match(rf"robomill: error: {re.escape(str(path))}:\d+: surface.knots: ", lines[0])
