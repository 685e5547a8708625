"""Import of measured points: robomill's ``points.csv``, tracker-software CSV/TXT exports
and dense scans (PLY, XYZ, PCD), all into one :class:`metrology.points.PointSet`.

:func:`load_points` picks the reader by the file's suffix and first line:

- ``.csv`` / ``.txt`` starting with ``# robomill-points v1``: robomill's own format (header
  lines ``# units: mm``, ``# frame: ...``, ``# probe_radius: ...``; columns
  ``label,feature,x,y,z[,t]``).
- any other ``.csv`` / ``.txt``: a table with a header row, as tracker software exports it.
  ``columns`` maps robomill's names (``label``, ``feature``, ``x``, ``y``, ``z``, ``t``) to the
  file's column names or 0-based indices, e.g. ``{"x": "X [mm]", "y": "Y [mm]", "z": "Z [mm]",
  "label": "Point"}``; without it the columns are found by name (``x``/``y``/``z``, ``label``
  or ``name``/``point``/``id``, ``feature``, ``t``/``time``; case and a unit tag such as
  ``[mm]`` ignored). Only x, y and z are required: a missing label column gives generated
  labels (``P000001``, ...), a missing feature column makes every point ``surface``. The
  delimiter is sniffed from the header row (``,``, ``;``, tab, ``|``, else whitespace) unless
  given. ``units`` (``mm``, ``m`` or ``in``) says what the coordinates are in; when it is not
  given, a unit tag of the x/y/z column names (``X [m]``) or a ``# units:`` comment line
  decides, else mm. The probe radius (mm) must be given (``probe_radius=``, or a
  ``# probe_radius:`` comment line): 0 for points that already lie on the surface.
- ``.ply``, ``.pcd``, ``.xyz``, ``.xyzn``, ``.xyzrgb``: a dense scan read by Open3D; every
  point is a ``surface`` point, labels are generated (``S0000001``, ...), the probe radius is
  0 unless given, and the units are mm unless given.

Every problem raises :class:`cam.errors.InputFileError` naming the file, the line (where
the problem has one) and the problem: malformed rows, numbers that are not numbers, NaN or
infinity, duplicate labels, unknown features (``surface``, ``reference`` and
``datum_<name>`` are known; with ``datums`` given only those datum names), units other than
mm/m/in, and too few points for what is asked (``min_surface`` surface points, e.g. 6 for a
fine alignment; ``min_datum`` points on each datum plane of ``datums``, e.g. 3 for a coarse
alignment on planes). The input file is only read, never written.

Features: ``surface`` (points on the measured surface), ``datum_<name>`` (points on a datum
face of the part file) and ``reference`` (points with known part-frame coordinates, e.g.
tooling balls, for a coarse alignment from reference points). Units: coordinates in mm
after import (converted), ``t`` in s, ``probe_radius`` in mm.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from cam.errors import InputFileError
from cam.heap import collector_paused
from metrology.points import COORDINATE_LIMIT_MM, POINTS_HEADER, PointSet
from metrology.rows import (
    FEATURE_REFERENCE,
    FEATURE_SURFACE,
    check_feature,
    parse_rows,
    split_row,
)

__all__ = [
    "COLUMN_KEYS",
    "DENSE_SUFFIXES",
    "FEATURE_REFERENCE",
    "FEATURE_SURFACE",
    "TABLE_SUFFIXES",
    "UNITS",
    "check_feature",
    "load_points",
]

UNITS = {"mm": 1.0, "m": 1000.0, "in": 25.4}  # factor to mm
_UNIT_ALIASES = {"mm": "mm", "m": "m", "in": "in", "inch": "in", "inches": "in", '"': "in"}
# Length units a user might write that robomill does not convert: refused, not guessed.
_OTHER_LENGTHS = {"cm", "dm", "um", "µm", "μm", "nm", "ft", "yd", "mil", "thou"}
COLUMN_KEYS = ("label", "feature", "x", "y", "z", "t")
TABLE_SUFFIXES = (".csv", ".txt")
DENSE_SUFFIXES = {".ply": "ply", ".pcd": "pcd", ".xyz": "xyz", ".xyzn": "xyzn", ".xyzrgb": "xyzrgb"}
_XYZ_TOKENS = {"xyz": 3, "xyzn": 6, "xyzrgb": 6}
_DELIMITERS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "|": "|", " ": None, "space": None}
_DELIMITERS["whitespace"] = None
_AUTO_NAMES = {
    "label": ("label", "name", "point", "point name", "pointname", "id", "point id"),
    "feature": ("feature", "group"),
    "x": ("x",),
    "y": ("y",),
    "z": ("z",),
    "t": ("t", "time"),
}
_UNIT_TAG = re.compile(r"[\[(]\s*([^\])]*?)\s*[\])]\s*$")


def load_points(
    path: str | Path,
    *,
    columns: Mapping[str, str | int] | None = None,
    units: str | None = None,
    delimiter: str | None = None,
    probe_radius: float | None = None,
    decimal: str = ".",
    datums: Sequence[str] | None = None,
    min_surface: int = 0,
    min_datum: int = 0,
) -> PointSet:
    """Read measured points from ``path`` (see the module docstring for the formats).

    columns : robomill name -> file column name or 0-based index (tables only);
    units : ``mm``, ``m`` or ``in``, the unit of the file's coordinates (converted to mm);
    delimiter : ``,``, ``;``, ``\\t``/``tab``, ``|``, or ``space``/``whitespace``; None
    sniffs it (tables only); probe_radius : mm, the ball radius of the probe (overrides
    nothing: a file that states another radius is refused); decimal : ``.`` or ``,``
    (tables only); datums : the part's datum plane names (``[d.name for d in part.datums]``):
    features must name one of them, and each needs ``min_datum`` points; min_surface :
    least number of ``surface`` points.

    Returns a PointSet with xyz : (n, 3) mm in the file's frame (``tracker`` unless the
    file says otherwise), t : (n,) s (NaN when not given). Raises InputFileError.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES and suffix not in DENSE_SUFFIXES:
        known = ", ".join([*TABLE_SUFFIXES, *DENSE_SUFFIXES])
        raise InputFileError(path, "", f"unknown point file type {suffix!r} (known: {known})")
    if not path.is_file():
        raise InputFileError(path, "", "file not found")
    unit = None if units is None else _unit(path, "units", units, None)
    if probe_radius is not None and not (math.isfinite(probe_radius) and probe_radius >= 0):
        raise InputFileError(path, "probe_radius", f"must be a length >= 0 mm, got {probe_radius}")
    if decimal not in (".", ","):
        raise InputFileError(path, "decimal", f"must be '.' or ',', got {decimal!r}")
    if suffix in DENSE_SUFFIXES:
        if columns is not None or delimiter is not None:
            raise InputFileError(
                path, "columns", "column mappings and delimiters apply to CSV/TXT tables only"
            )
        points, lines = _read_dense(path, DENSE_SUFFIXES[suffix], unit, probe_radius)
        header_line = None
    else:
        points, lines, header_line = _read_table(
            path, columns, unit, delimiter, probe_radius, decimal, datums
        )
    _check_range(path, points, lines)
    _check_counts(path, points, lines, header_line, datums, min_surface, min_datum)
    return points


# --- tables (robomill's points.csv and tracker exports) -------------------------------


def _read_text(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        raise InputFileError(
            path, "", f"not UTF-8 text (byte {exc.start}); export the file as UTF-8"
        ) from None
    except OSError as exc:
        raise InputFileError(path, "", f"cannot read file ({exc})") from None


def _unit(path: Path, field: str, name: str, line: int | None) -> str:
    key = _UNIT_ALIASES.get(name.strip().lower())
    if key is None:
        raise InputFileError(
            path, field, f"units must be mm, m or in (converted to mm), got {name!r}", line
        )
    return key


def _sniff(header: str) -> str | None:
    """The delimiter of a header row: the most frequent of , ; tab | outside quotes."""
    bare = re.sub(r'"[^"]*"', "", header)
    counts = {d: bare.count(d) for d in (",", ";", "\t", "|")}
    best = max(counts, key=counts.get)
    return best if counts[best] else None


def _column_index(path: Path, header: list[str], key: str, want: str | int, line: int) -> int:
    if isinstance(want, bool) or not isinstance(want, (str, int)):
        raise InputFileError(
            path, f"columns.{key}", f"must be a column name or index, got {want!r}", line
        )
    if isinstance(want, int):
        if not 0 <= want < len(header):
            raise InputFileError(
                path,
                f"columns.{key}",
                f"column index {want} is outside the {len(header)} columns (0-based)",
                line,
            )
        return want
    if want in header:
        return header.index(want)
    folded = [h.casefold() for h in header]
    if want.strip().casefold() in folded:
        return folded.index(want.strip().casefold())
    raise InputFileError(
        path,
        f"columns.{key}",
        f"no column {want!r} in the header (columns: {', '.join(map(repr, header))})",
        line,
    )


def _auto_columns(path: Path, header: list[str], line: int) -> dict[str, int]:
    def bare(h: str) -> str:
        return _UNIT_TAG.sub("", h).strip().casefold()

    names = [bare(h) for h in header]
    found = {}
    for key, options in _AUTO_NAMES.items():
        hit = next((i for i, n in enumerate(names) if n in options), None)
        if hit is not None:
            found[key] = hit
    missing = [k for k in ("x", "y", "z") if k not in found]
    if missing:
        raise InputFileError(
            path,
            "columns",
            f"cannot find the {', '.join(missing)} column(s) among "
            f"{', '.join(map(repr, header))}: pass a column mapping, "
            "e.g. columns={'x': 'X [mm]', 'y': 'Y [mm]', 'z': 'Z [mm]'}",
            line,
        )
    return found


def _tag_units(path: Path, header: list[str], cols: dict[str, int], line: int) -> str | None:
    """The length unit the x, y, z column names state (``X [m]``), if any."""
    tags = {}
    for key in ("x", "y", "z"):
        m = _UNIT_TAG.search(header[cols[key]])
        if not m:
            continue
        tag = m.group(1).strip().lower()
        if tag in _OTHER_LENGTHS:
            raise InputFileError(
                path,
                f"columns.{key}",
                f"column {header[cols[key]]!r} is in {tag}: robomill converts mm, m and in "
                "only; convert the file or export it in mm",
                line,
            )
        if tag in _UNIT_ALIASES:
            tags[key] = _UNIT_ALIASES[tag]
    if len(set(tags.values())) > 1:
        raise InputFileError(
            path, "columns", f"the coordinate columns state different units: {tags}", line
        )
    return next(iter(tags.values()), None)


def _read_table(path, columns, unit, delimiter, probe_radius, decimal, datums):
    lines = _read_text(path)
    first = next((i for i, s in enumerate(lines) if s.strip()), None)
    if first is None:
        raise InputFileError(path, "", "the file is empty", 1)
    native = lines[first].strip() == POINTS_HEADER
    if native and columns is not None:
        raise InputFileError(
            path, "columns", "a robomill-points file has fixed columns; no mapping applies", 1
        )
    if native and first != 0:
        raise InputFileError(path, "", f"first line must be '{POINTS_HEADER}'", 1)
    if lines[first].startswith("# robomill-points") and not native:
        raise InputFileError(
            path, "", f"unsupported header {lines[first].strip()!r} (this robomill reads v1)", 1
        )
    # Comment lines before the header row carry metadata (``# key: value``).
    meta: dict[str, tuple[str, int]] = {}
    header_no = None
    for i in range(first, len(lines)):
        s = lines[i].strip()
        if not s:
            continue
        if s.startswith("#"):
            key, sep, value = s[1:].partition(":")
            if sep:
                meta[key.strip().lower()] = (value.strip(), i + 1)
            continue
        header_no = i
        break
    if header_no is None:
        raise InputFileError(path, "", "no header row with column names", len(lines))
    line = header_no + 1
    if delimiter is None:
        delim = "," if native else _sniff(lines[header_no])
    elif delimiter in _DELIMITERS:
        delim = _DELIMITERS[delimiter]
    else:
        known = ", ".join(repr(d) for d in _DELIMITERS)
        raise InputFileError(path, "delimiter", f"must be one of {known}; got {delimiter!r}")
    if delim == "," and decimal == ",":
        raise InputFileError(path, "decimal", "a decimal comma needs another delimiter")
    header = split_row(lines[header_no], delim)

    if native:
        if header[:5] != ["label", "feature", "x", "y", "z"] or header[5:] not in ([], ["t"]):
            raise InputFileError(path, "columns", "must be label,feature,x,y,z[,t]", line)
        cols = {k: i for i, k in enumerate(header)}
    elif columns is not None:
        unknown = sorted(set(columns) - set(COLUMN_KEYS))
        if unknown:
            raise InputFileError(
                path,
                "columns",
                f"unknown key(s) {', '.join(unknown)} (allowed: {', '.join(COLUMN_KEYS)})",
                line,
            )
        missing = [k for k in ("x", "y", "z") if k not in columns]
        if missing:
            raise InputFileError(
                path, "columns", f"the mapping needs {', '.join(missing)} as well", line
            )
        cols = {k: _column_index(path, header, k, v, line) for k, v in columns.items()}
    else:
        cols = _auto_columns(path, header, line)
    taken = [k for k in cols if list(cols.values()).count(cols[k]) > 1]
    if taken:
        raise InputFileError(
            path, "columns", f"{', '.join(taken)} are mapped to the same column", line
        )

    unit = _resolve_units(path, native, unit, meta, _tag_units(path, header, cols, line))
    radius = _resolve_radius(path, probe_radius, meta, required=True)
    frame = meta["frame"][0] if "frame" in meta else "tracker"

    with collector_paused():  # a million (line number, text) pairs, none cyclic
        rows = [
            (no, s)
            for no, s in enumerate(lines[header_no + 1 :], start=header_no + 2)  # 1-based
            if s.strip() and not s.lstrip().startswith("#")
        ]
        labels, features, xyz, ts, line_of = parse_rows(
            path, rows, delim, header, cols, decimal, datums
        )
    return (
        PointSet(
            tuple(labels),
            tuple(features),
            np.array(xyz, dtype=float).reshape(-1, 3) * UNITS[unit],
            np.array(ts, dtype=float),
            frame,
            radius,
        ),
        np.array(line_of, dtype=int),
        line,
    )


def _resolve_units(path, native, unit, meta, tagged) -> str:
    stated = meta.get("units")
    if native:
        if stated is None:
            raise InputFileError(path, "units", "the header needs a '# units: mm' line")
        if stated[0] != "mm":
            raise InputFileError(
                path,
                "units",
                f"a robomill-points v1 file is in mm, got {stated[0]!r}",
                stated[1],
            )
    file_unit = _unit(path, "units", stated[0], stated[1]) if stated else None
    if file_unit and tagged and file_unit != tagged:
        raise InputFileError(
            path,
            "units",
            f"the header says {file_unit} but the coordinate columns say {tagged}",
            stated[1],
        )
    file_unit = file_unit or tagged
    if unit is not None and file_unit is not None and unit != file_unit:
        line = stated[1] if stated else None
        raise InputFileError(path, "units", f"units={unit!r} but the file says {file_unit}", line)
    return unit or file_unit or "mm"


def _resolve_radius(path, probe_radius, meta, required) -> float:
    stated = meta.get("probe_radius")
    if stated is not None:
        try:
            r = float(stated[0])
        except ValueError:
            r = float("nan")
        if not (math.isfinite(r) and r >= 0):
            raise InputFileError(
                path, "probe_radius", f"must be a length >= 0 in mm, got {stated[0]!r}", stated[1]
            )
        if probe_radius is not None and abs(probe_radius - r) > 1e-12:
            raise InputFileError(
                path,
                "probe_radius",
                f"the file says {r:g} mm but probe_radius={probe_radius:g} was given",
                stated[1],
            )
        return r
    if probe_radius is None:
        if required:
            raise InputFileError(
                path,
                "probe_radius",
                "the probe radius is not stated: pass probe_radius (mm; 0 for points "
                "already on the surface) or add a '# probe_radius: 3.0' line",
            )
        return 0.0
    return float(probe_radius)


# --- dense scans through Open3D ---------------------------------------------------------


@contextlib.contextmanager
def _native_output() -> Iterator[list[str]]:
    """Collect what is printed meanwhile, by native code to the process's stdout and
    stderr and by Python code to sys.stdout and sys.stderr.

    Open3D reports a failed or truncated read only by printing (RPly to the C stderr, its
    logger through Python's sys.stdout) and still returns a cloud, so its messages are
    caught and turned into errors instead of reaching the console.
    """
    try:
        import ctypes

        flush = ctypes.CDLL(None).fflush
    except (OSError, AttributeError):  # no C library to flush (not POSIX)
        flush = None
    sys.stdout.flush()
    sys.stderr.flush()
    box: list[str] = []
    saved = os.dup(1), os.dup(2)
    py_out = io.StringIO()
    with (
        tempfile.TemporaryFile() as tmp,
        contextlib.redirect_stdout(py_out),
        contextlib.redirect_stderr(py_out),
    ):
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield box
        finally:
            if flush is not None:
                flush(None)
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            tmp.seek(0)
            text = tmp.read().decode("utf-8", errors="replace") + "\n" + py_out.getvalue()
            box.extend(re.sub(r"\x1b\[[0-9;]*m", "", text).strip().splitlines())


def _dense_layout(path: Path, fmt: str) -> tuple[list[int] | None, int | None, int | None]:
    """Where the points of a dense scan stand in its text: (rows, n_values, first_line).

    rows : 1-based line numbers of the data rows (text formats with one point per row,
    else None); n_values : numbers each row holds; first_line : the line of the first
    vertex of an ASCII PLY (vertex k on first_line + k), else None. All None for binary
    encodings.
    """
    if fmt in _XYZ_TOKENS:
        lines = _read_text(path)
        rows = [i + 1 for i, s in enumerate(lines) if s.strip() and not s.lstrip().startswith("#")]
        return rows, _XYZ_TOKENS[fmt], None
    head = path.read_bytes()[:65536]
    if fmt == "ply":
        end = head.find(b"end_header")
        elements = re.findall(rb"^element\s+(\S+)", head[: max(end, 0)], re.MULTILINE)
        if end < 0 or b"format ascii" not in head[:end] or elements[:1] != [b"vertex"]:
            return None, None, None
        return None, None, head[:end].count(b"\n") + 2
    text = head.decode("latin-1")  # PCD
    m = re.search(r"^DATA\s+(\S+)", text, re.MULTILINE)
    if not m or m.group(1) != "ascii":
        return None, None, None
    counts = re.search(r"^COUNT\s+(.+)$", text, re.MULTILINE)
    fields = re.search(r"^FIELDS\s+(.+)$", text, re.MULTILINE)
    if counts:
        n_values = sum(int(c) for c in counts.group(1).split())
    else:
        n_values = len(fields.group(1).split()) if fields else 3
    start = text[: m.start()].count("\n") + 1
    lines = _read_text(path)
    return [i + 1 for i in range(start, len(lines)) if lines[i].strip()], n_values, None


def _first_bad_row(path: Path, rows: list[int], n_values: int, exact: bool):
    """(line, problem) of the first data row without ``n_values`` numbers, or None."""
    lines = _read_text(path)
    for no in rows:
        cells = lines[no - 1].split()
        if len(cells) < n_values or (exact and len(cells) != n_values):
            return no, f"expected {n_values} numbers, got {len(cells)}"
        for c in cells[:n_values]:
            try:
                float(c)
            except ValueError:
                return no, f"{c!r} is not a number"
    return None


def _read_dense(path: Path, fmt: str, unit: str | None, probe_radius: float | None):
    import open3d as o3d

    with _native_output() as log:
        cloud = o3d.io.read_point_cloud(str(path), format=fmt)
    xyz = np.asarray(cloud.points, dtype=float)
    rows, n_values, first_line = _dense_layout(path, fmt)
    problems = [s for s in log if s]
    if problems:
        m = re.search(r"'vertex' number (\d+)", " ".join(problems))
        line = first_line + int(m.group(1)) if (m and first_line) else None
        raise InputFileError(
            path, "", f"Open3D cannot read it as {fmt.upper()}: {'; '.join(problems)}", line
        )
    if rows is not None and len(rows) != len(xyz):
        bad = _first_bad_row(path, rows, n_values, exact=fmt == "pcd")
        if bad is None:
            bad = (
                rows[-1] if rows else None,
                f"the header announces {len(xyz)} points but {len(rows)} data rows follow "
                "(truncated file?)",
            )
        raise InputFileError(path, "", bad[1], bad[0])
    if len(xyz) == 0:
        raise InputFileError(path, "", f"no points in the {fmt.upper()} file")
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        line = rows[k] if rows is not None else (first_line + k if first_line else None)
        where = "" if line else f" (point {k + 1} of {len(xyz)})"
        raise InputFileError(
            path,
            "",
            f"NaN or infinity in the coordinates{where}; {int(bad.sum())} such points",
            line,
        )
    n = len(xyz)
    width = max(3, len(str(n)))
    if rows is None and first_line:
        rows = list(range(first_line, first_line + n))
    return (
        PointSet(
            tuple(f"S{i:0{width}d}" for i in range(1, n + 1)),
            (FEATURE_SURFACE,) * n,
            xyz * UNITS[unit or "mm"],
            np.full(n, np.nan),
            "tracker",
            _resolve_radius(path, probe_radius, {}, required=False),
        ),
        np.array(rows or [], dtype=int),
    )


# --- range and counts --------------------------------------------------------------------


def _check_range(path, points, lines) -> None:
    """Every coordinate (mm, after the unit conversion) within +-COORDINATE_LIMIT_MM."""
    far = np.abs(points.xyz).max(axis=1, initial=0.0) > COORDINATE_LIMIT_MM
    if far.any():
        k = int(np.flatnonzero(far)[0])
        axis = int(np.argmax(np.abs(points.xyz[k])))
        value = points.xyz[k, axis]
        line = int(lines[k]) if k < lines.size else None
        where = "" if line else f" (point {k + 1} of {len(far)})"
        raise InputFileError(
            path,
            "xyz"[axis],
            f"coordinate {value:g} mm{where} is beyond {COORDINATE_LIMIT_MM:g} mm (farther "
            f"than any tracker measures); {int(far.sum())} such point(s)",
            line,
        )


def _check_counts(path, points, lines, header_line, datums, min_surface, min_datum) -> None:
    """At least ``min_surface`` surface points and ``min_datum`` points per datum plane."""
    feats = np.array(points.features)

    def where(mask) -> tuple[int | None, str]:
        if lines.size == 0 or not mask.any():
            return header_line, ""
        at = lines[mask]
        return int(at[-1]), (f" (lines {at[0]}-{at[-1]})" if at.size > 1 else f" (line {at[0]})")

    n_surface = int((feats == FEATURE_SURFACE).sum())
    if n_surface < min_surface:
        line, span = where(feats == FEATURE_SURFACE)
        raise InputFileError(
            path,
            "surface",
            f"{n_surface} surface points{span}; at least {min_surface} are needed",
            line,
        )
    for name in datums or ():
        mask = feats == f"datum_{name}"
        if mask.sum() < min_datum:
            line, span = where(mask)
            raise InputFileError(
                path,
                f"datum_{name}",
                f"{int(mask.sum())} points on datum plane {name}{span}; fitting a plane "
                f"needs at least {min_datum}",
                line,
            )
