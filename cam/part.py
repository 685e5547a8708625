"""Part files (``part.toml``, schema ``robomill-part`` version 1) and the Part they describe.

Lengths are in mm (the file must say ``units = "mm"``); every other quantity carries its
unit in its key (``spindle_speed_rpm``, ``feed_mm_per_min``, ``helix_angle_deg``, ...) and is
converted to robomill's internal units (mm, s, N, rad) on reading. docs/formats.md documents the
schema; ``samples/*/part.toml`` are complete examples. A bad file raises
:class:`cam.errors.InputFileError` naming the file, line, field and problem; the file is only
read.
"""

from __future__ import annotations

import json
import math
import re
import unicodedata
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cam.bspline import BSplineCurve, BSplineSurface, check_knots
from cam.errors import InputFileError, line_of_key, read_toml
from cam.ruled import RuledSurface

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "Cutting",
    "DatumPlane",
    "Material",
    "Part",
    "Stock",
    "Tool",
    "dump_surface",
    "load_part",
    "load_surface",
]

SCHEMA = "robomill-part"
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Tool:
    """Cylindrical flat-end mill. Lengths mm, helix angle rad, Young's modulus N/mm^2."""

    kind: str
    diameter: float
    flutes: int
    flute_length: float
    stick_out: float
    helix_angle: float
    youngs_modulus: float

    @property
    def radius(self) -> float:
        return self.diameter / 2


@dataclass(frozen=True, eq=False)
class Stock:
    """Workblank before machining: an axis-aligned box in the part frame, mm."""

    kind: str
    min: np.ndarray
    max: np.ndarray


@dataclass(frozen=True)
class Cutting:
    """Finishing-cut conditions: radial depth mm, spindle speed rad/s, feed mm/s."""

    mode: str  # "down" or "up" milling
    tip_curve: str  # "p" or "q": the design curve the cutter's end face runs along
    radial_depth: float
    spindle_speed: float
    feed: float

    def feed_per_tooth(self, flutes: int) -> float:
        """Feed per tooth, mm."""
        return self.feed / (self.spindle_speed / (2 * math.pi) * flutes)


@dataclass(frozen=True)
class Material:
    """Linear edge-force cutting coefficients: K_tc, K_rc in N/mm^2; K_te, K_re in N/mm."""

    name: str
    k_tc: float
    k_rc: float
    k_te: float
    k_re: float
    source: str


@dataclass(frozen=True, eq=False)
class DatumPlane:
    """A datum face of the workblank: a point on it and its outward unit normal (part frame)."""

    name: str
    role: str  # primary, secondary or tertiary
    point: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True, eq=False)
class Part:
    """Everything robomill knows about a part, read from a part file."""

    name: str
    description: str
    surface: RuledSurface | BSplineSurface
    tool: Tool
    stock: Stock
    cutting: Cutting
    material: Material
    datums: tuple[DatumPlane, ...]
    path: Path | None = None

    @property
    def file_name(self) -> str:
        """The part's name as a file or folder name (:func:`cam.outdir.safe_name`): what an
        output path uses, never ``name`` itself."""
        from cam.outdir import safe_name

        return safe_name(self.name, "part")


_SECTIONS = {
    "": {"format", "version", "name", "description", "units"},
    "surface": {
        "type",
        "outward",
        "degree",
        "knots",
        "p",
        "q",
        "degree_u",
        "degree_v",
        "knots_u",
        "knots_v",
        "control_points",
    },
    "tool": {
        "type",
        "diameter",
        "flutes",
        "flute_length",
        "stick_out",
        "helix_angle_deg",
        "youngs_modulus_n_per_mm2",
    },
    "stock": {"type", "min", "max"},
    "cutting": {"mode", "tip_curve", "radial_depth", "spindle_speed_rpm", "feed_mm_per_min"},
    "material": {
        "name",
        "k_tc_n_per_mm2",
        "k_rc_n_per_mm2",
        "k_te_n_per_mm",
        "k_re_n_per_mm",
        "source",
    },
    "datum": {"name", "role", "point", "normal"},
}
_RULED_KEYS = {"type", "outward", "degree", "knots", "p", "q"}


@dataclass(frozen=True)
class _Limit:
    """The physical range of one numeric field: lo <= x <= hi, strict at an open end."""

    lo: float
    hi: float
    unit: str
    why: str
    lo_open: bool = False
    hi_open: bool = False

    def problem(self, x: float) -> str | None:
        """None when ``x`` lies in the range, else the reason, with the unit."""
        under = x <= self.lo if self.lo_open else x < self.lo
        over = x >= self.hi if self.hi_open else x > self.hi
        if not (under or over):
            return None
        unit = f" {self.unit}" if self.unit else ""
        low = f"above {self.lo:g}" if self.lo_open else f"at least {self.lo:g}"
        high = f"below {self.hi:g}" if self.hi_open else f"at most {self.hi:g}"
        return f"must be {low} and {high}{unit} ({self.why}), got {x:g}{unit}"


# The range of each numeric field (docs/formats.md, "Ranges", says where each bound comes from).
_LIMITS = {
    ("tool", "diameter"): _Limit(0.01, 100.0, "mm", "a real end mill's diameter"),
    ("tool", "flute_length"): _Limit(0.01, 300.0, "mm", "a real end mill's length of cut"),
    ("tool", "stick_out"): _Limit(0.01, 500.0, "mm", "a real end mill's overhang"),
    ("tool", "flutes"): _Limit(1, 20, "", "the flutes of a real end mill"),
    ("tool", "helix_angle_deg"): _Limit(
        0.0, 90.0, "degrees", "at 90 degrees a flute runs round the tool", hi_open=True
    ),
    ("tool", "youngs_modulus_n_per_mm2"): _Limit(
        1e4, 1.2e6, "N/mm^2", "from below any metal to diamond"
    ),
    ("cutting", "spindle_speed_rpm"): _Limit(
        0.0, 200_000.0, "rpm", "the fastest milling spindles", lo_open=True
    ),
    ("cutting", "feed_mm_per_min"): _Limit(
        0.0, 120_000.0, "mm/min", "2 m/s, a fast machine's top feed", lo_open=True
    ),
    ("material", "k_tc_n_per_mm2"): _Limit(0.0, 2e4, "N/mm^2", "4x the hardest alloys' value"),
    ("material", "k_rc_n_per_mm2"): _Limit(0.0, 2e4, "N/mm^2", "4x the hardest alloys' value"),
    ("material", "k_te_n_per_mm"): _Limit(0.0, 1e3, "N/mm", "10x the largest measured value"),
    ("material", "k_re_n_per_mm"): _Limit(0.0, 1e3, "N/mm", "10x the largest measured value"),
}
# Coordinates (mm) and the other array entries (knots, datum normals): 1 km, larger than any
# robot cell, and far from where squares and cross products overflow.
_COORDINATE_LIMIT = 1e6
# Datum names end up in labels (``datum_<name>``) and file names.
_DATUM_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")
_BSPLINE_KEYS = {"type", "outward", "degree_u", "degree_v", "knots_u", "knots_v", "control_points"}


class _Reader:
    """Typed access to one parsed file, raising InputFileError with file, line and field."""

    def __init__(self, path: Path, text: str, data: dict):
        self.path, self.text, self.data = path, text, data

    def fail(self, table: str, key: str | None, problem: str, index: int = 0):
        field = ".".join(x for x in (table, key) if x)
        if table == "datum":
            field = f"datum[{index}]" + (f".{key}" if key else "")
        raise InputFileError(self.path, field, problem, line_of_key(self.text, table, key, index))

    def table(self, name: str) -> dict:
        t = self.data.get(name)
        if t is None:
            self.fail(name, None, f"missing section [{name}]")
        if not isinstance(t, dict):
            self.fail(name, None, f"[{name}] must be a table")
        self.unknown(name, t)
        return t

    def unknown(self, name: str, t: dict, allowed: set | None = None, index: int = 0) -> None:
        allowed = _SECTIONS[name] if allowed is None else allowed
        for key in t:
            if key not in allowed:
                near = ", ".join(sorted(allowed))
                self.fail(name, key, f"unknown key (allowed here: {near})", index)

    def get(self, table: str, t: dict, key: str, index: int = 0, default: Any = ...) -> Any:
        if key in t:
            return t[key]
        if default is not ...:
            return default
        field = (
            f"datum[{index}].{key}" if table == "datum" else ".".join(x for x in (table, key) if x)
        )
        line = line_of_key(self.text, table, None, index) if table else None
        raise InputFileError(self.path, field, "missing required key", line)

    def number(
        self, table, t, key, *, positive=False, nonneg=False, index=0, default=..., integer=False
    ) -> float:
        x = self.get(table, t, key, index, default)
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            self.fail(table, key, f"must be a number, got {x!r}", index)
        if integer and int(x) != x:
            self.fail(table, key, f"must be a whole number, got {x!r}", index)
        if not math.isfinite(x):
            self.fail(table, key, "must be finite", index)
        if positive and x <= 0:
            self.fail(table, key, f"must be positive, got {x!r}", index)
        if nonneg and x < 0:
            self.fail(table, key, f"must not be negative, got {x!r}", index)
        limit = _LIMITS.get((table, key))
        if limit is not None and (problem := limit.problem(x)):
            self.fail(table, key, problem, index)
        return int(x) if integer else float(x)

    def string(self, table, t, key, *, choices=None, index=0, default=...) -> str:
        x = self.get(table, t, key, index, default)
        if not isinstance(x, str):
            self.fail(table, key, f"must be a string, got {x!r}", index)
        if choices and x not in choices:
            self.fail(table, key, f"must be one of {', '.join(choices)}; got {x!r}", index)
        return x

    def array(self, table, t, key, shape: tuple, index=0, unit="mm") -> np.ndarray:
        """Numeric array, each entry within +-1e6 ``unit``; ``shape`` uses None for free
        sizes, e.g. (None, 3)."""
        x = self.get(table, t, key, index)
        want = "x".join("n" if s is None else str(s) for s in shape)
        try:
            raw = np.array(x)  # no dtype: numpy would turn the string "-65" into -65.0
        except (TypeError, ValueError):  # ragged
            raw = None
        # A boolean among numbers becomes 1.0 or 0.0 in numpy: looked for in the lists.
        if raw is None or raw.dtype.kind not in "iuf" or _has_bool(x, raw.ndim):
            bad = _non_number(x)
            if bad is not None:
                self.fail(table, key, f"must be numbers, got {bad[1]!r}{bad[0]}", index)
        try:
            a = None if raw is None else raw.astype(float)
        except (TypeError, ValueError, OverflowError):
            a = None
        if a is None:
            problem = f"must be numbers of shape {want}"
            if isinstance(x, list) and len(shape) == 2 and shape[1] is not None:
                for i, row in enumerate(x):
                    if not isinstance(row, list) or len(row) != shape[1]:
                        n = len(row) if isinstance(row, list) else "no list of"
                        problem += f", but row {i + 1} has {n} values"
                        break
            self.fail(table, key, problem, index)
        sizes_ok = a.ndim == len(shape) and all(
            s is None or s == n for s, n in zip(shape, a.shape, strict=True)
        )
        if not sizes_ok:
            self.fail(
                table, key, f"must have shape {want}, got {'x'.join(map(str, a.shape))}", index
            )
        if not np.all(np.isfinite(a)):
            self.fail(table, key, "contains NaN or infinity", index)
        if a.size and (worst := float(np.max(np.abs(a)))) > _COORDINATE_LIMIT:
            at = np.unravel_index(int(np.argmax(np.abs(a))), a.shape)
            where = f" (row {at[0] + 1})" if a.ndim > 1 else ""
            u = f" {unit}" if unit else ""
            self.fail(
                table,
                key,
                f"has a value of magnitude {worst:g}{u}{where}, beyond "
                f"{_COORDINATE_LIMIT:g}{u} (larger than any robot cell)",
                index,
            )
        return a


def _has_bool(x, depth: int) -> bool:
    """Whether the regular nested lists ``x`` (``depth`` levels) hold a boolean."""
    for _ in range(depth - 1):
        x = [v for row in x for v in row]
    return any(v is True or v is False for v in x) if depth else isinstance(x, bool)


def _non_number(x, where: str = "") -> tuple[str, Any] | None:
    """The first entry of nested lists ``x`` that is not a number (a string, a boolean, a
    table) and where it is (" (row i)"), or None."""
    if isinstance(x, list):
        for i, item in enumerate(x):
            kind = "row" if isinstance(item, list) else "entry"
            found = _non_number(item, where or f" ({kind} {i + 1})")
            if found is not None:
                return found
        return None
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return where, x
    return None


def _check_count(r: _Reader, key: str, knots, degree: int, users, what="control points"):
    """Knots on their own first (blamed on the knots), then the control-point count."""
    problem = check_knots(knots, degree)
    if problem:
        r.fail("surface", key, problem)
    for name, n in users:
        need = len(knots) - degree - 1
        if n != need:
            r.fail(
                "surface",
                name,
                f"has {n} {what} but the {len(knots)} knots of degree {degree} need {need}",
            )


def _surface(r: _Reader) -> RuledSurface | BSplineSurface:
    t = r.table("surface")
    kind = r.string("surface", t, "type", choices=("ruled", "bspline"))
    r.unknown("surface", t, _RULED_KEYS if kind == "ruled" else _BSPLINE_KEYS)
    outward = {"du_x_dv": 1, "dv_x_du": -1}[
        r.string("surface", t, "outward", choices=("du_x_dv", "dv_x_du"))
    ]
    if kind == "ruled":
        k = r.number("surface", t, "degree", positive=True, integer=True)
        knots = r.array("surface", t, "knots", (None,), unit="")
        p = r.array("surface", t, "p", (None, 3))
        q = r.array("surface", t, "q", (None, 3))
        _check_count(r, "knots", knots, k, (("p", p.shape[0]), ("q", q.shape[0])))
        return RuledSurface(BSplineCurve(knots, p, k), BSplineCurve(knots, q, k), outward)
    ku = r.number("surface", t, "degree_u", positive=True, integer=True)
    kv = r.number("surface", t, "degree_v", positive=True, integer=True)
    tu = r.array("surface", t, "knots_u", (None,), unit="")
    tv = r.array("surface", t, "knots_v", (None,), unit="")
    c = r.array("surface", t, "control_points", (None, None, 3))
    _check_count(r, "knots_u", tu, ku, (("control_points", c.shape[0]),), "rows in u")
    _check_count(r, "knots_v", tv, kv, (("control_points", c.shape[1]),), "columns in v")
    return BSplineSurface(tu, tv, c, ku, kv, outward)


def _datums(r: _Reader) -> tuple[DatumPlane, ...]:
    entries = r.data.get("datum")
    if entries is None:
        raise InputFileError(
            r.path,
            "datum",
            "missing [[datum]] planes (three are needed: primary, secondary, tertiary)",
        )
    if not isinstance(entries, list):
        r.fail("datum", None, "datum planes must be written as [[datum]] entries")
    out = []
    for i, d in enumerate(entries):
        r.unknown("datum", d, index=i)
        name = r.string("datum", d, "name", index=i)
        if not _DATUM_NAME.fullmatch(name):
            r.fail(
                "datum",
                "name",
                f"{_printable(name)!r} must be 1 to 32 letters, digits, _ or - (it names "
                "point features datum_<name> and output files)",
                i,
            )
        if name in (seen := [d.name for d in out]):
            r.fail("datum", "name", f"{name!r} is already the name of datum[{seen.index(name)}]", i)
        role = r.string("datum", d, "role", choices=("primary", "secondary", "tertiary"), index=i)
        point = r.array("datum", d, "point", (3,), index=i)
        normal = r.array("datum", d, "normal", (3,), index=i, unit="")
        length = np.linalg.norm(normal)
        if length < 1e-9:
            r.fail("datum", "normal", "must not be the zero vector", i)
        out.append(DatumPlane(name, role, point, normal / length))
    roles = [d.role for d in out]
    for role in ("primary", "secondary", "tertiary"):
        if roles.count(role) != 1:
            raise InputFileError(
                r.path, "datum", f"need exactly one {role} datum plane, found {roles.count(role)}"
            )
    by_role = {d.role: d.normal for d in out}
    det = abs(
        np.linalg.det(np.array([by_role["primary"], by_role["secondary"], by_role["tertiary"]]))
    )
    if det < 0.1:
        raise InputFileError(
            r.path,
            "datum",
            "the three datum normals are nearly coplanar "
            f"(|det| = {det:.3g}); they cannot fix a frame",
        )
    return tuple(out)


SURFACE_SCHEMA = "robomill-surface"


def _header(r: _Reader, schema: str, sections: set[str]) -> None:
    for key in r.data:
        if key not in _SECTIONS[""] and key not in sections:
            table, k = (key, None) if isinstance(r.data[key], (dict, list)) else ("", key)
            known = ", ".join(
                ["format", "version", "name", "description", "units"]
                + [f"[{s}]" for s in sorted(sections)]
            )
            raise InputFileError(
                r.path,
                key,
                f"unknown key or section (known: {known})",
                line_of_key(r.text, table, k),
            )
    fmt = r.string("", r.data, "format")
    if fmt != schema:
        r.fail("", "format", f"must be {schema!r}, got {fmt!r}")
    version = r.number("", r.data, "version", integer=True)
    if version != SCHEMA_VERSION:
        r.fail("", "version", f"this robomill reads version {SCHEMA_VERSION}, got {version}")
    units = r.get("", r.data, "units")
    if units != "mm":
        r.fail("", "units", f'lengths must be in mm (units = "mm"), got {units!r}')


def load_surface(path: str | Path) -> RuledSurface | BSplineSurface:
    """Read a surface file (``robomill-surface`` v1: the header keys and a [surface] table
    exactly as in part files), e.g. a tool-axis surface written by ``robomill toolpath``."""
    path = Path(path)
    text, data = read_toml(path)
    r = _Reader(path, text, data)
    _header(r, SURFACE_SCHEMA, {"surface"})
    return _surface(r)


def _rows(a: np.ndarray, indent: str = "    ") -> str:
    inner = ",\n".join(indent + "[" + ", ".join(f"{x:.9f}" for x in row) + "]" for row in a)
    return "[\n" + inner + ",\n]"


def _printable(text: str) -> str:
    """``text`` with each control character (tab, newline, ESC, NUL ...) as its escape."""
    return "".join(
        c.encode("unicode_escape").decode("ascii") if unicodedata.category(c) == "Cc" else c
        for c in text
    )


def _toml_string(text: str) -> str:
    """``text`` as a TOML basic string (JSON's escapes are TOML's; DEL escaped too)."""
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def dump_surface(surface: RuledSurface, name: str, description: str = "") -> str:
    """TOML text of a ruled surface in the ``robomill-surface`` v1 schema."""
    if surface.p.degree != surface.q.degree or not np.array_equal(surface.p.knots, surface.q.knots):
        raise ValueError("the file schema needs p and q with the same degree and knots")
    knots = ", ".join(repr(float(x)) for x in surface.p.knots)  # exact: knots must stay distinct
    outward = "du_x_dv" if surface.outward == 1 else "dv_x_du"
    return (
        f'format = "{SURFACE_SCHEMA}"\nversion = {SCHEMA_VERSION}\nname = {_toml_string(name)}\n'
        f'description = {_toml_string(description)}\nunits = "mm"\n\n[surface]\ntype = "ruled"\n'
        f'outward = "{outward}"\ndegree = {surface.p.degree}\nknots = [{knots}]\n'
        f"p = {_rows(surface.p.control_points)}\nq = {_rows(surface.q.control_points)}\n"
    )


def load_part(path: str | Path) -> Part:
    """Read and check a part file; raises InputFileError on any problem."""
    path = Path(path)
    text, data = read_toml(path)
    r = _Reader(path, text, data)
    top = data
    _header(r, SCHEMA, set(_SECTIONS) - {""})
    # Shown on terminals and in plots: control characters as their escapes, never raw.
    name = _printable(r.string("", top, "name"))
    description = r.string("", top, "description", default="")

    surface = _surface(r)

    t = r.table("tool")
    tool = Tool(
        kind=r.string("tool", t, "type", choices=("flat_end_mill",)),
        diameter=r.number("tool", t, "diameter", positive=True),
        flutes=r.number("tool", t, "flutes", positive=True, integer=True),
        flute_length=r.number("tool", t, "flute_length", positive=True),
        stick_out=r.number("tool", t, "stick_out", positive=True),
        helix_angle=math.radians(r.number("tool", t, "helix_angle_deg", nonneg=True)),
        youngs_modulus=r.number("tool", t, "youngs_modulus_n_per_mm2", positive=True),
    )
    if tool.stick_out < tool.flute_length:
        r.fail(
            "tool",
            "stick_out",
            f"{tool.stick_out} mm is shorter than the flute length {tool.flute_length} mm",
        )

    t = r.table("stock")
    stock = Stock(
        kind=r.string("stock", t, "type", choices=("box",)),
        min=r.array("stock", t, "min", (3,)),
        max=r.array("stock", t, "max", (3,)),
    )
    if np.any(stock.max <= stock.min):
        r.fail("stock", "max", "every coordinate of max must exceed min")

    t = r.table("cutting")
    cutting = Cutting(
        mode=r.string("cutting", t, "mode", choices=("down", "up")),
        tip_curve=r.string("cutting", t, "tip_curve", choices=("p", "q")),
        radial_depth=r.number("cutting", t, "radial_depth", positive=True),
        spindle_speed=r.number("cutting", t, "spindle_speed_rpm", positive=True) * 2 * math.pi / 60,
        feed=r.number("cutting", t, "feed_mm_per_min", positive=True) / 60.0,
    )
    if cutting.radial_depth >= tool.radius:
        r.fail(
            "cutting",
            "radial_depth",
            f"{cutting.radial_depth} mm is not below the tool "
            f"radius {tool.radius} mm (flank finishing)",
        )

    t = r.table("material")
    material = Material(
        name=r.string("material", t, "name"),
        k_tc=r.number("material", t, "k_tc_n_per_mm2", nonneg=True),
        k_rc=r.number("material", t, "k_rc_n_per_mm2", nonneg=True),
        k_te=r.number("material", t, "k_te_n_per_mm", nonneg=True),
        k_re=r.number("material", t, "k_re_n_per_mm", nonneg=True),
        source=r.string("material", t, "source"),
    )
    datums = _datums(r)

    part = Part(name, description, surface, tool, stock, cutting, material, datums, path)
    _check_geometry(r, part)
    return part


def _check_geometry(r: _Reader, part: Part) -> None:
    """Cross-field checks: the tool reaches the full ruling, the surface lies in the stock."""
    s = part.surface
    (u0, u1), (v0, v1) = s.domain
    u, v = np.meshgrid(np.linspace(u0, u1, 101), np.linspace(v0, v1, 11))
    d = s.derivatives(u.ravel(), v.ravel())
    if np.min(np.linalg.norm(np.cross(d.Su, d.Sv), axis=1)) < 1e-9:
        r.fail(
            "surface",
            None,
            "the surface is degenerate somewhere (S_u x S_v = 0): "
            "check for repeated control points or crossing curves",
        )
    if isinstance(s, RuledSurface):
        longest = float(s.ruling_lengths(np.linspace(u0, u1, 201)).max())
        if longest > part.tool.flute_length:
            r.fail(
                "tool",
                "flute_length",
                f"{part.tool.flute_length} mm is shorter than the "
                f"longest ruling of the surface ({longest:.3f} mm): flank milling needs "
                "the flutes to cover every ruling",
            )
    tol = 1e-6
    if np.any(d.S < part.stock.min - tol) or np.any(d.S > part.stock.max + tol):
        lo, hi = d.S.min(axis=0), d.S.max(axis=0)
        r.fail(
            "stock",
            None,
            f"the design surface (bounding box {np.round(lo, 3).tolist()} "
            f"to {np.round(hi, 3).tolist()} mm) does not lie inside the stock box",
        )
