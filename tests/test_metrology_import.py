"""Point-file import: robomill's points.csv, tracker CSV/TXT exports with column mappings and
units, dense scans through Open3D, and a clear InputFileError (file, line, problem) for
every bad input, which is never modified."""

from __future__ import annotations

import hashlib
import string

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cam.errors import InputFileError
from metrology.importers import check_feature, load_points
from metrology.points import PointSet, read_points, write_points

DATUMS = ("A", "B", "C")


def _points(rng, n_surface=12, n_datum=4) -> PointSet:
    feats = ("surface",) * n_surface + tuple(f"datum_{d}" for d in DATUMS for _ in range(n_datum))
    n = len(feats)
    labels = tuple(f"S{i + 1:03d}" for i in range(n_surface)) + tuple(
        f"{d}{i + 1:03d}" for d in DATUMS for i in range(n_datum)
    )
    return PointSet(labels, feats, rng.normal(0, 500, (n, 3)), np.arange(n) * 2.0, "tracker", 3.0)


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fails(path, line, needle, **kw) -> InputFileError:
    """load_points raises InputFileError naming the file and ``line`` (None: no line) with
    ``needle`` in the message, and leaves the file as it was."""
    before = _digest(path)
    with pytest.raises(InputFileError) as info:
        load_points(path, **kw)
    exc = info.value
    assert exc.path == str(path) and str(path) in str(exc)
    assert exc.line == line, str(exc)
    if line is not None:
        assert f"{path}:{line}:" in str(exc)
    assert needle in str(exc), str(exc)
    assert _digest(path) == before
    return exc


# --- robomill's own format ----------------------------------------------------------------


def test_round_trip_of_write_points(tmp_path, rng):
    pts = _points(rng)
    path = write_points(tmp_path / "points.csv", pts)
    before = _digest(path)
    back = load_points(path, datums=DATUMS, min_surface=6, min_datum=3)
    ref = read_points(path)
    assert back.labels == pts.labels == ref.labels
    assert back.features == pts.features == ref.features
    np.testing.assert_allclose(back.xyz, pts.xyz, atol=5e-7)
    np.testing.assert_array_equal(back.xyz, ref.xyz)
    np.testing.assert_allclose(back.t, pts.t, atol=5e-4)
    assert back.frame == "tracker" and back.probe_radius == 3.0
    assert _digest(path) == before


@given(
    st.lists(
        st.tuples(
            st.text(string.ascii_letters + string.digits + "_-", min_size=1, max_size=8),
            st.sampled_from(["surface", "datum_A", "datum_B", "reference"]),
            st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=3, max_size=3),
            st.one_of(st.none(), st.floats(0, 1e5)),
        ),
        min_size=1,
        max_size=20,
        unique_by=lambda row: row[0],
    )
)
def test_round_trip_property(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("prop") / "points.csv"
    pts = PointSet(
        tuple(r[0] for r in rows),
        tuple(r[1] for r in rows),
        np.array([r[2] for r in rows]),
        np.array([np.nan if r[3] is None else r[3] for r in rows]),
        "tracker",
        2.5,
    )
    back = load_points(write_points(path, pts))
    assert back.labels == pts.labels and back.features == pts.features
    np.testing.assert_allclose(back.xyz, pts.xyz, atol=5.1e-7)
    np.testing.assert_array_equal(np.isnan(back.t), np.isnan(pts.t))
    np.testing.assert_allclose(back.t[~np.isnan(pts.t)], pts.t[~np.isnan(pts.t)], atol=5.1e-4)


def test_feature_names():
    assert check_feature("surface") is None and check_feature("reference") is None
    assert check_feature("datum_top") is None
    assert "unknown datum" in check_feature("datum_D", DATUMS)
    assert "unknown feature 'sufrace'" in check_feature("sufrace")
    assert "unknown feature" in check_feature("datum_")


# --- tracker exports -----------------------------------------------------------------------


def test_generic_csv_with_a_mapping_in_metres(tmp_path):
    path = tmp_path / "export.txt"
    path.write_text(
        "Point;X [m];Y [m];Z [m];Group;Time [s]\n"
        "P1;0.1;-0.25;1.5;surface;0\n"
        "P2;0.2;0.5;1.25;datum_A;2.5\n"
        "P3;0.3;0.75;1;;\n",
        encoding="utf-8",
    )
    mapping = {"label": "Point", "x": "X [m]", "y": "Y [m]", "z": "Z [m]"}
    mapping |= {"feature": "Group", "t": "Time [s]"}
    pts = load_points(path, columns=mapping, units="m", probe_radius=3.0)
    np.testing.assert_allclose(
        pts.xyz, [[100, -250, 1500], [200, 500, 1250], [300, 750, 1000]], atol=1e-9
    )
    assert pts.labels == ("P1", "P2", "P3")
    assert pts.features == ("surface", "datum_A", "surface")  # empty feature: surface
    np.testing.assert_array_equal(pts.t[:2], [0.0, 2.5])
    assert np.isnan(pts.t[2]) and pts.frame == "tracker" and pts.probe_radius == 3.0
    # The same without units: the column names say [m].
    np.testing.assert_array_equal(load_points(path, columns=mapping, probe_radius=3).xyz, pts.xyz)
    # Columns found by name, by index, explicit delimiter.
    auto = load_points(path, probe_radius=3.0, delimiter=";")
    assert auto.labels == pts.labels
    np.testing.assert_array_equal(auto.xyz, pts.xyz)
    by_index = load_points(path, columns={"x": 1, "y": 2, "z": 3}, units="m", probe_radius=3)
    np.testing.assert_array_equal(by_index.xyz, pts.xyz)
    assert by_index.labels == ("P000001", "P000002", "P000003")
    assert by_index.features == ("surface",) * 3


@pytest.mark.parametrize(
    ("text", "kw", "factor"),
    [
        ("x,y,z\n1,2,3\n4,5,6\n", {}, 1.0),
        ("X\tY\tZ\n1\t2\t3\n4\t5\t6\n", {"units": "in"}, 25.4),
        ("# exported by a tracker\nx y z\n1 2 3\n\n4   5   6\n", {"delimiter": "space"}, 1.0),
        ('"Name","X (mm)","Y (mm)","Z (mm)"\n"a,1",1,2,3\n"b",4,5,6\n', {}, 1.0),
        ("name;x;y;z\na;1,0;2,0;3,0\nb;4;5;6\n", {"decimal": ","}, 1.0),
        ("# units: m\n# probe_radius: 3\nx,y,z\n0.001,0.002,0.003\n0.004,0.005,0.006\n", {}, 1.0),
    ],
    ids=["comma", "tab-inch", "whitespace", "quoted", "decimal-comma", "header-units"],
)
def test_table_dialects(tmp_path, text, kw, factor):
    path = tmp_path / "scan.csv"
    path.write_text(text, encoding="utf-8")
    kw = {"probe_radius": 3.0, **kw}
    pts = load_points(path, **kw)
    np.testing.assert_allclose(pts.xyz, np.array([[1, 2, 3], [4, 5, 6]]) * factor, rtol=1e-12)
    assert pts.probe_radius == 3.0


# --- dense scans ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "ascii_", "atol"),
    [
        ("scan.ply", False, 0.0),
        ("scan.ply", True, 1e-6),
        ("scan.pcd", False, 2e-4),  # Open3D writes PCD coordinates as float32
        ("scan.pcd", True, 2e-4),
        ("scan.xyz", True, 1e-9),
    ],
)
def test_dense_scans_through_open3d(tmp_path, rng, name, ascii_, atol):
    import open3d as o3d

    xyz = rng.uniform(-1000, 1000, (2000, 3)).round(3)
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(xyz)
    path = tmp_path / name
    assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii_)
    before = _digest(path)
    pts = load_points(path)
    np.testing.assert_allclose(pts.xyz, xyz, atol=atol, rtol=1e-7)
    assert pts.features == ("surface",) * 2000
    assert pts.labels[0] == "S0001" and pts.labels[-1] == "S2000"
    assert len(set(pts.labels)) == 2000
    assert pts.probe_radius == 0.0 and np.isnan(pts.t).all()
    metres = load_points(path, units="m", probe_radius=3.0)
    np.testing.assert_allclose(metres.xyz, pts.xyz * 1000)
    assert metres.probe_radius == 3.0
    assert _digest(path) == before


# --- bad input -----------------------------------------------------------------------------


@pytest.fixture
def native(tmp_path, rng):
    """A good points.csv and its lines (header on lines 1-5, data from line 6)."""
    path = write_points(tmp_path / "points.csv", _points(rng))
    return path, path.read_text().splitlines()


def _edit(path, lines, no, new):
    """Replace 1-based line ``no`` by ``new`` (None deletes it)."""
    out = [*lines[: no - 1], *([] if new is None else [new]), *lines[no:]]
    path.write_text("\n".join(out) + "\n")


@pytest.mark.parametrize(
    ("no", "edit", "line", "needle", "kw"),
    [
        (7, lambda s: s + ",9", 7, "expected 6 values", {}),
        (8, lambda s: s.replace(",", ",x", 3).replace(",x", ",", 2), 8, "is not a number", {}),
        (9, lambda s: ",".join([*s.split(",")[:2], "nan", *s.split(",")[3:]]), 9, "NaN", {}),
        (
            10,
            lambda s: ",".join([*s.split(",")[:3], "inf", *s.split(",")[4:]]),
            10,
            "NaN or inf",
            {},
        ),
        (11, lambda s: "S001" + s[4:], 11, "duplicate label 'S001' (first on line 6)", {}),
        (12, lambda s: s.replace("surface", "sufrace"), 12, "unknown feature 'sufrace'", {}),
        (
            22,
            lambda s: s.replace("datum_B", "datum_D"),
            22,
            "unknown datum 'datum_D'",
            {"datums": DATUMS},
        ),
        (2, lambda s: "# units: m", 2, "a robomill-points v1 file is in mm, got 'm'", {}),
        (1, lambda s: "# robomill-points v2", 1, "this robomill reads v1", {}),
        (5, lambda s: "label,feature,x,y", 5, "must be label,feature,x,y,z[,t]", {}),
        (9, lambda s: ",".join([*s.split(",")[:5], "soon"]), 9, "time 'soon' is not a number", {}),
        (6, lambda s: ",".join(["", *s.split(",")[1:]]), 6, "empty label", {}),
    ],
    ids=[
        "columns",
        "number",
        "nan",
        "inf",
        "duplicate",
        "feature",
        "datum",
        "units",
        "version",
        "header",
        "time",
        "label",
    ],
)
def test_bad_rows_name_the_file_and_line(native, no, edit, line, needle, kw):
    path, lines = native
    _edit(path, lines, no, edit(lines[no - 1]))
    _fails(path, line, needle, **kw)


def test_missing_header_values(native):
    path, lines = native
    _edit(path, lines, 4, None)  # no probe radius
    _fails(path, None, "probe radius is not stated")
    _edit(path, lines, 2, None)  # no units line
    _fails(path, None, "needs a '# units: mm' line")
    _edit(path, lines, 4, "# probe_radius: -1")
    _fails(path, 4, "must be a length >= 0")
    _edit(path, lines, 4, "# probe_radius: 3.0")
    _fails(path, 4, "the file says 3 mm but probe_radius=2 was given", probe_radius=2.0)


def test_too_few_points_for_the_alignment_asked(native):
    path, _ = native
    # 12 surface points on lines 6-17; datum B on lines 22-25 (checked first here).
    _fails(path, 17, "12 surface points (lines 6-17); at least 20 are needed", min_surface=20)
    _fails(
        path,
        25,
        "4 points on datum plane B (lines 22-25); fitting a plane needs at least 5",
        datums=("B", "A", "C"),
        min_datum=5,
    )
    _fails(path, 5, "0 points on datum plane D", datums=(*DATUMS, "D"), min_datum=3)
    load_points(path, datums=DATUMS, min_surface=12, min_datum=4)  # exactly enough


def test_bad_tables(tmp_path):
    path = tmp_path / "export.csv"
    path.write_text("Point,X [mm],Y [mm],Z [mm]\nP1,1,2,3\nP2,4,5\nP3,7,8,nan\n")
    _fails(path, 3, "expected 4 values", probe_radius=3)
    _fails(path, None, "units must be mm, m or in", probe_radius=3, units="ft")
    _fails(path, None, "units='m' but the file says mm", probe_radius=3, units="m")
    _fails(path, 1, "no column 'X'", probe_radius=3, columns={"x": "X", "y": 2, "z": 3})
    _fails(path, 1, "column index 7", probe_radius=3, columns={"x": 7, "y": 2, "z": 3})
    _fails(path, 1, "unknown key(s) q", probe_radius=3, columns={"x": 1, "y": 2, "z": 3, "q": 0})
    _fails(path, 1, "the mapping needs z", probe_radius=3, columns={"x": 1, "y": 2})
    _fails(
        path,
        1,
        "x, y are mapped to the same column",
        probe_radius=3,
        columns={"x": 1, "y": 1, "z": 3},
    )
    _fails(path, None, "probe radius is not stated")
    _fails(path, None, "delimiter", probe_radius=3, delimiter=":")
    path.write_text("Point,X [mm],Y [mm],Z [mm]\nP1,1,2,3\nP3,7,8,nan\n")
    _fails(path, 3, "NaN or infinity", probe_radius=3)
    path.write_text("Point,X [cm],Y [cm],Z [cm]\nP1,1,2,3\n")
    _fails(path, 1, "is in cm", probe_radius=3)
    path.write_text("Point,East,North,Up\nP1,1,2,3\n")
    _fails(path, 1, "cannot find the x, y, z column(s)", probe_radius=3)
    path.write_text("Point;X;Y;Z\nP1;1,5;2;3\n")
    _fails(path, 2, "decimal comma? pass decimal=','", probe_radius=3)
    path.write_text("\n\n")
    _fails(path, 1, "the file is empty", probe_radius=3)
    path.write_bytes("x,y,z\n1,2,3\n\xb5".encode("latin-1"))
    _fails(path, None, "not UTF-8", probe_radius=3)


def test_bad_dense_scans(tmp_path):
    path = tmp_path / "scan.xyz"
    path.write_text("1 2 3\n\n4 5 6\n7 8\n9 10 11\n")
    _fails(path, 4, "expected 3 numbers, got 2")
    path.write_text("1 2 3\n4 five 6\n")
    _fails(path, 2, "'five' is not a number")
    path.write_text("1 2 3\n# a comment\n4 nan 6\n")
    _fails(path, 3, "NaN or infinity")
    ply = tmp_path / "scan.ply"
    head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    ply.write_text(head + "property float z\nend_header\n1 2 3\n4 5 nan\n7 8 9\n")
    _fails(ply, 9, "NaN or infinity")
    ply.write_text(head + "property float z\nend_header\n1 2 3\n4 5 6\n7 8\n")
    _fails(ply, 10, "Open3D cannot read it as PLY")
    ply.write_text("not a ply file\n")
    _fails(ply, None, "Open3D cannot read it as PLY")
    ply.write_text(head + "property float z\nend_header\n")
    _fails(ply, 8, "Open3D cannot read it as PLY")

    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.arange(300.0).reshape(100, 3))
    binary = tmp_path / "binary.ply"
    o3d.io.write_point_cloud(str(binary), cloud)
    binary.write_bytes(binary.read_bytes()[:-100])
    _fails(binary, None, "Open3D cannot read it as PLY")
    pcd = tmp_path / "scan.pcd"
    o3d.io.write_point_cloud(str(pcd), cloud, write_ascii=True)
    pcd.write_text("\n".join(pcd.read_text().splitlines()[:-10]) + "\n")
    _fails(pcd, 101, "the header announces 100 points but 90 data rows follow")
    o3d.io.write_point_cloud(str(pcd), cloud)
    pcd.write_bytes(pcd.read_bytes()[:-50])
    _fails(pcd, None, "Open3D cannot read it as PCD")
    o3d.io.write_point_cloud(str(pcd), cloud)
    _fails(pcd, None, "column mappings and delimiters apply to CSV/TXT tables only", columns={})
    _fails(pcd, None, "100 surface points; at least 175 are needed", min_surface=175)


def test_unknown_and_missing_files(tmp_path):
    path = tmp_path / "points.stl"
    path.write_text("solid\n")
    _fails(path, None, "unknown point file type '.stl'")
    with pytest.raises(InputFileError, match="file not found"):
        load_points(tmp_path / "nothing.csv")
    path.with_suffix(".csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputFileError, match="probe_radius: must be a length >= 0"):
        load_points(path.with_suffix(".csv"), probe_radius=-3.0)


def test_coordinates_beyond_100_km_are_refused_after_the_unit_conversion(tmp_path):
    path = tmp_path / "export.csv"
    rows = ["P1,99999.0,0,0", "P2,0,-150000,0", "P3,0,0,1"]  # metres: P2 1.5e8 mm away
    path.write_text("Point,X [m],Y [m],Z [m]\n" + "\n".join(rows) + "\n", encoding="utf-8")
    exc = _fails(path, 3, "coordinate -1.5e+08 mm", probe_radius=0)
    assert exc.field == "y"
    path.write_text("Point,X [m],Y [m],Z [m]\n" + "\n".join(rows[::2]) + "\n", encoding="utf-8")
    assert load_points(path, probe_radius=0).xyz[0, 0] == pytest.approx(99999e3)
