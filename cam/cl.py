"""Cutter locations (CL) from a tool-axis surface, and the CL file.

A CL pose is the tool-tip point (centre of the cutter's end face) and the unit tool axis
pointing from the tip towards the spindle, with its arc length along the tip path and its
time stamp at the commanded feed. Poses are placed along u so that linear interpolation
between neighbours (what a controller does) leaves the tip path and the axis-surface top
curve by at most the chordal tolerance. Units: mm, s (mm/min only in the file); part frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cam import atomic
from cam.bspline import BSplineCurve
from cam.errors import InputFileError
from cam.ruled import RuledSurface

__all__ = [
    "CL_HEADER",
    "CUT",
    "ENTRY",
    "EXIT",
    "CutterLocations",
    "check_cl_for_part",
    "closest_on_curve",
    "cutter_locations",
    "read_cl",
    "tip_points",
    "write_cl",
]

ENTRY, CUT, EXIT = 0, 1, 2
CL_HEADER = "# robomill-cl v1"
_COLUMNS = ["index", "t", "s", "x", "y", "z", "i", "j", "k", "feed"]


@dataclass(frozen=True, eq=False)
class CutterLocations:
    """A flank-milling CL path in the part frame.

    t : (n,) s; s : (n,) tip arc length, mm; tip : (n, 3) mm; axis : (n, 3) unit, tip ->
    spindle; feed : (n,) mm/s; kind : (n,) ENTRY / CUT / EXIT; u : (n,) tool-axis-surface
    parameter of each cutting pose (NaN for entry and exit poses).
    """

    t: np.ndarray
    s: np.ndarray
    tip: np.ndarray
    axis: np.ndarray
    feed: np.ndarray
    kind: np.ndarray
    u: np.ndarray

    def __len__(self) -> int:
        return self.t.size

    @property
    def cutting(self) -> np.ndarray:
        return self.kind == CUT


def closest_on_curve(curve: BSplineCurve, X: np.ndarray, samples: int = 2000) -> np.ndarray:
    """Parameters (n,) of the points of ``curve`` closest to X : (n, 3): the nearest of
    ``samples`` dense samples (a k-d tree, not the (n, samples) distance table), then
    Newton on (C(s) - x) . C'(s) = 0 inside the domain."""
    from scipy.spatial import cKDTree

    lo, hi = curve.domain
    s_grid = np.linspace(lo, hi, samples)
    s = s_grid[cKDTree(curve.evaluate(s_grid)).query(np.asarray(X, float))[1]]
    for _ in range(8):
        r = curve.evaluate(s) - X
        d1, d2 = curve.evaluate(s, 1), curve.evaluate(s, 2)
        g = np.einsum("ij,ij->i", r, d1)
        h = np.einsum("ij,ij->i", d1, d1) + np.einsum("ij,ij->i", r, d2)
        s = np.clip(s - g / np.where(h > 0, h, np.einsum("ij,ij->i", d1, d1)), lo, hi)
    return s


def tip_points(
    axis_surface: RuledSurface, u: np.ndarray, tip_edge: BSplineCurve, overrun: float
) -> tuple[np.ndarray, np.ndarray]:
    """Tool tips and unit axes (n, 3) at u : (n,) of the axis surface (p = tip curve a,
    q = top curve b).

    The fit fixes each axis line, not where the tip sits on it, so the tip is placed from
    the design: ``overrun`` mm further down the axis than the point of the design's tip
    edge nearest to a(u). The end face then passes just below that edge and the flank is
    cut down to it, however the axis is tilted.
    """
    a, b = axis_surface.p.evaluate(u), axis_surface.q.evaluate(u)
    k = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    edge = tip_edge.evaluate(closest_on_curve(tip_edge, a))
    t_edge = np.einsum("ij,ij->i", edge - a, k)
    return a + (t_edge - overrun)[:, None] * k, k


def _segment_deviation(P0: np.ndarray, P1: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Distance of points Q from the segments P0-P1, all (n, 3) -> (n,)."""
    d = P1 - P0
    s = np.clip(
        np.einsum("ij,ij->i", Q - P0, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300), 0, 1
    )
    return np.linalg.norm(Q - P0 - s[:, None] * d, axis=1)


def cutter_locations(
    axis_surface: RuledSurface,
    tip_edge: BSplineCurve,
    R: float,
    feed: float,
    *,
    chord_tol: float = 1e-3,
    overrun: float = 0.1,
    approach: float | None = None,
    reverse: bool = False,
    leads_of: CutterLocations | None = None,
) -> CutterLocations:
    """CL poses along the axis surface at ``chord_tol`` (mm), plus one entry and one exit
    pose ``approach`` mm (default R + 2) off the part along the path tangent.

    feed : mm/s; reverse : cut from u = 1 to u = 0 (to get down or up milling right);
    leads_of : the entry and exit of these CL poses instead, carried along with their
    first and last cutting poses (a compensated path: the first-order continuation
    multiplies the small change of the axis curves' end tangents by the approach
    distance, and a few degrees of tilt swing the cutter into the part's corner).
    """
    if chord_tol <= 0 or feed <= 0:
        raise ValueError("chord_tol and feed must be positive")
    approach = R + 2.0 if approach is None else float(approach)
    (u0, u1), _ = axis_surface.domain
    b = axis_surface.span_breaks_u
    u = np.union1d(np.linspace(u0, u1, 8 * (b.size - 1) + 1), b)

    def poses(uu):
        tip, k = tip_points(axis_surface, uu, tip_edge, overrun)
        return tip, k, axis_surface.q.evaluate(uu)

    tip, k, top = poses(u)
    for _ in range(40):
        um = 0.5 * (u[:-1] + u[1:])
        quarter = np.concatenate([0.75 * u[:-1] + 0.25 * u[1:], um, 0.25 * u[:-1] + 0.75 * u[1:]])
        qt, _, qb = poses(quarter)
        n = u.size - 1
        dev = np.zeros(n)
        for j in range(3):
            sl = slice(j * n, (j + 1) * n)
            dev = np.maximum(dev, _segment_deviation(tip[:-1], tip[1:], qt[sl]))
            dev = np.maximum(dev, _segment_deviation(top[:-1], top[1:], qb[sl]))
        split = dev > chord_tol
        if not split.any():
            break
        u = np.sort(np.concatenate([u, um[split]]))
        tip, k, top = poses(u)
    else:
        raise RuntimeError(f"could not reach the chordal tolerance {chord_tol} mm")
    if reverse:
        u, tip, k = u[::-1], tip[::-1], k[::-1]
    if leads_of is None:
        entry, exit_ = (
            _lead(axis_surface, tip[i], k[i], u[i], sign, approach)
            for i, sign in ((0, -1.0), (-1, 1.0))
        )
    else:
        lt, la = leads_of.tip, leads_of.axis
        # (new cutting pose, old lead, old cutting pose next to it): entry, then exit.
        entry, exit_ = (
            _carried(lt[j], la[j], lt[r], la[r], tip[i], k[i])
            for i, j, r in ((0, 0, 1), (-1, -1, -2))
        )
    tips = np.vstack([entry[0], tip, exit_[0]])
    axes = np.vstack([entry[1], k, exit_[1]])
    kind = np.full(len(tips), CUT, dtype=np.int8)
    kind[0], kind[-1] = ENTRY, EXIT
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips, axis=0), axis=1))])
    return CutterLocations(
        t=s / feed,
        s=s,
        tip=tips,
        axis=axes,
        feed=np.full(len(tips), float(feed)),
        kind=kind,
        u=np.concatenate([[np.nan], u, [np.nan]]),
    )


def _carried(lead_tip, lead_axis, ref_tip, ref_axis, tip, axis):
    """The pose (lead_tip, lead_axis) moved rigidly as (ref_tip, ref_axis) moves to
    (tip, axis): the smallest rotation taking ref_axis to axis, then the translation."""
    c = float(np.dot(ref_axis, axis))
    w = np.cross(ref_axis, axis)
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    Rot = np.eye(3) + W + W @ W / (1.0 + c)  # Rodrigues for unit vectors (c > -1 here)
    return tip + Rot @ (lead_tip - ref_tip), Rot @ lead_axis


def _lead(axis_surface: RuledSurface, tip, k, u, sign, approach):
    """Entry or exit pose: the axis surface continued to first order beyond its end
    (a and b each along their own tangent, by the same parameter step), so that a twisted
    path does not swing the top of the cutter into the flank as a plain tangent move of the
    tip would. ``sign`` -1 leads in before u, +1 leads out after it."""
    uu = np.array([u])
    a, b = axis_surface.p.evaluate(uu)[0], axis_surface.q.evaluate(uu)[0]
    da, db = axis_surface.p.evaluate(uu, 1)[0], axis_surface.q.evaluate(uu, 1)[0]
    step = sign * approach / np.linalg.norm(da)
    a_e, b_e = a + step * da, b + step * db
    k_e = (b_e - a_e) / np.linalg.norm(b_e - a_e)
    below = np.dot(a - tip, k)  # how far the tip sits below a(u) on the axis
    return a_e - below * k_e, k_e


def write_cl(path: str | Path, cl: CutterLocations, comments: dict[str, str] | None = None) -> Path:
    """Write the CL file (``# robomill-cl v1``) atomically; returns the path."""
    cuts = np.flatnonzero(cl.kind == CUT)
    lines = [
        CL_HEADER,
        "# units: t s; s, x, y, z mm; i, j, k unit tool axis (tip towards spindle); feed mm/min",
        "# frame: part (the coordinates of the part file)",
        f"# poses: entry 0-{cuts[0] - 1}, cut {cuts[0]}-{cuts[-1]}, exit {cuts[-1] + 1}-"
        f"{len(cl) - 1}",
    ]
    for key, value in (comments or {}).items():
        lines.append(f"# {key}: {value}")
    lines.append(",".join(_COLUMNS))
    data = np.column_stack([cl.t, cl.s, cl.tip, cl.axis, cl.feed * 60.0])
    for i, row in enumerate(data):
        lines.append(f"{i}," + ",".join(f"{x:.9f}" for x in row))
    return atomic.write_text(path, "\n".join(lines) + "\n")


def check_cl_for_part(path: str | Path, cl: CutterLocations, part) -> None:
    """Refuse (InputFileError) a CL file read from ``path`` that is not a path for ``part``
    (a :class:`cam.part.Part`): its ``# part:`` comment names another part, or its tips lie
    farther outside the part's stock box than a tool diameter plus 10 mm (another part's
    path, or a path in other units). Entry and exit moves stay within a radius + 2 mm."""
    path = Path(path)
    with path.open(encoding="utf-8") as f:
        for no, line in enumerate(f, start=1):
            if not line.startswith("#"):
                break
            if line.startswith("# part:"):
                named = line.split(":", 1)[1].strip()
                if named and named != part.name:
                    raise InputFileError(
                        path, "part", f"the path was planned for {named!r}, not {part.name!r}", no
                    )
    outside = np.maximum(np.maximum(part.stock.min - cl.tip, cl.tip - part.stock.max), 0.0)
    far = np.linalg.norm(outside, axis=1)
    allowed = part.tool.diameter + 10.0
    if far.max() > allowed:
        k = int(np.argmax(far))
        raise InputFileError(
            path,
            "x,y,z",
            f"pose {k} lies {far[k]:.4g} mm outside the part's stock box (at most {allowed:g} "
            "mm): a path of another part, or in other units than mm?",
        )


def read_cl(path: str | Path) -> CutterLocations:
    """Read a CL file; raises InputFileError naming the line of any problem (also a path
    of fewer than two distinct poses, or a feed that is not positive)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputFileError(path, "", f"cannot read file ({exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise InputFileError(
            path, "", f"not UTF-8 text (byte {exc.start}: {raw[exc.start : exc.start + 1]!r})", line
        ) from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != CL_HEADER:
        raise InputFileError(path, "", f"first line must be '{CL_HEADER}'", 1)
    kinds = None
    rows, row_lines, header_seen = [], [], False
    for no, line in enumerate(lines, start=1):
        if line.startswith("#"):
            if line.startswith("# poses:"):
                kinds = line
            continue
        if not line.strip():
            continue
        if not header_seen:
            if [c.strip() for c in line.split(",")] != _COLUMNS:
                raise InputFileError(path, "columns", f"must be {','.join(_COLUMNS)}", no)
            header_seen = True
            continue
        parts = line.split(",")
        if len(parts) != len(_COLUMNS):
            raise InputFileError(path, "", f"expected {len(_COLUMNS)} values, got {len(parts)}", no)
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise InputFileError(path, "", "values must be numbers", no) from None
        if not np.all(np.isfinite(vals)):
            col = _COLUMNS[int(np.argmin(np.isfinite(vals)))]
            raise InputFileError(path, col, "NaN or infinity", no)
        if int(vals[0]) != len(rows):
            raise InputFileError(path, "index", f"expected {len(rows)}, got {parts[0]}", no)
        if vals[9] <= 0:
            raise InputFileError(path, "feed", f"must be > 0 mm/min, got {parts[9].strip()}", no)
        if rows and vals[1] < rows[-1][1]:
            raise InputFileError(path, "t", "time stamps must not decrease", no)
        rows.append(vals)
        row_lines.append(no)
    if not rows:
        raise InputFileError(path, "", "no poses")
    a = np.array(rows)
    if len(a) < 2:
        raise InputFileError(path, "", "one pose is no path: need at least 2", row_lines[0])
    if np.all(np.ptp(a[:, 3:9], axis=0) == 0):
        raise InputFileError(
            path, "x,y,z,i,j,k", "all poses are equal: the path does not move", row_lines[-1]
        )
    axis = a[:, 6:9]
    norm = np.linalg.norm(axis, axis=1)
    if np.any(np.abs(norm - 1) > 1e-6):
        bad = int(np.argmax(np.abs(norm - 1) > 1e-6))
        raise InputFileError(path, "i,j,k", "tool axis is not a unit vector", row_lines[bad])
    kind = np.full(len(a), CUT, dtype=np.int8)
    if kinds:
        nums = [int(x) for x in re.findall(r"\d+", kinds)]
        if len(nums) == 6:
            kind[nums[0] : nums[1] + 1] = ENTRY
            kind[nums[4] : nums[5] + 1] = EXIT
    return CutterLocations(
        t=a[:, 1],
        s=a[:, 2],
        tip=a[:, 3:6],
        axis=axis / norm[:, None],
        feed=a[:, 9] / 60.0,
        kind=kind,
        u=np.full(len(a), np.nan),
    )
