"""Measured point files (``points.csv``, ``# robomill-points v1``): writing, and reading
back robomill's own files.

Layout::

    # robomill-points v1
    # units: mm
    # frame: tracker
    # probe_radius: 3.0
    label,feature,x,y,z,t
    S001,surface,...

``feature`` is ``surface`` or ``datum_<name>`` (the datum planes of the part file); ``t``
is the probing time in s (optional column). The coordinates are ball centres, as the
tracker reports them. Files from real trackers enter the same way; the full importer with
column mappings and dense-scan formats belongs to the metrology import.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cam import atomic
from cam.errors import InputFileError

__all__ = ["COORDINATE_LIMIT_MM", "POINTS_HEADER", "PointSet", "read_points", "write_points"]

POINTS_HEADER = "# robomill-points v1"
# The largest |coordinate| a reader accepts, mm: 100 km, beyond a laser tracker's range (tens
# of metres) even in a file of mm read as m (x1000), which the fit check then names as such;
# far from where squared distances overflow.
COORDINATE_LIMIT_MM = 1e8


@dataclass(frozen=True, eq=False)
class PointSet:
    """labels, features : (n,) str; xyz : (n, 3) mm in ``frame``; t : (n,) s (NaN if not
    given); probe_radius : mm."""

    labels: tuple[str, ...]
    features: tuple[str, ...]
    xyz: np.ndarray
    t: np.ndarray
    frame: str
    probe_radius: float

    def select(self, feature: str) -> np.ndarray:
        """(k,) indices of the points of one feature."""
        return np.flatnonzero(np.array(self.features) == feature)


def write_points(path: str | Path, points: PointSet) -> Path:
    """Write a point file atomically (coordinates with 6 decimals, 1 nm)."""
    lines = [
        POINTS_HEADER,
        "# units: mm",
        f"# frame: {points.frame}",
        f"# probe_radius: {points.probe_radius:g}",
        "label,feature,x,y,z,t",
    ]
    for lab, feat, (x, y, z), t in zip(
        points.labels, points.features, points.xyz, points.t, strict=True
    ):
        tt = "" if not np.isfinite(t) else f"{t:.3f}"
        lines.append(f"{lab},{feat},{x:.6f},{y:.6f},{z:.6f},{tt}")
    return atomic.write_text(path, "\n".join(lines) + "\n")


def read_points(path: str | Path) -> PointSet:
    """Read a ``robomill-points v1`` file; InputFileError names the line of any problem."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise InputFileError(
            path, "", f"not UTF-8 text (byte {exc.start}); export the file as UTF-8"
        ) from None
    except OSError as exc:
        raise InputFileError(path, "", f"cannot read file ({exc})") from None
    if not lines or lines[0].strip() != POINTS_HEADER:
        raise InputFileError(path, "", f"first line must be '{POINTS_HEADER}'", 1)
    meta, labels, feats, xyz, ts, header = {}, [], [], [], [], None
    seen: set[str] = set()  # a list's `in` made a 1e6-point file quadratic
    for no, line in enumerate(lines[1:], start=2):
        if line.startswith("#"):
            key, _, value = line[1:].partition(":")
            meta[key.strip()] = value.strip()
            continue
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header = cells
            if header[:5] != ["label", "feature", "x", "y", "z"]:
                raise InputFileError(path, "columns", "must start label,feature,x,y,z", no)
            continue
        if len(cells) != len(header):
            raise InputFileError(path, "", f"expected {len(header)} values, got {len(cells)}", no)
        try:
            p = [float(c) for c in cells[2:5]]
            t = float(cells[5]) if len(cells) > 5 and cells[5] else float("nan")
        except ValueError:
            raise InputFileError(path, "", "coordinates must be numbers", no) from None
        if not np.all(np.isfinite(p)):
            raise InputFileError(path, "", "NaN or infinity in the coordinates", no)
        if max(map(abs, p)) > COORDINATE_LIMIT_MM:
            axis = max(range(3), key=lambda i: abs(p[i]))
            raise InputFileError(
                path,
                "xyz"[axis],
                f"coordinate {p[axis]:g} mm is beyond {COORDINATE_LIMIT_MM:g} mm "
                "(farther than any tracker measures)",
                no,
            )
        if cells[0] in seen:
            raise InputFileError(path, "label", f"duplicate label {cells[0]!r}", no)
        seen.add(cells[0])
        labels.append(cells[0])
        feats.append(cells[1])
        xyz.append(p)
        ts.append(t)
    if meta.get("units") != "mm":
        raise InputFileError(path, "units", f"must be mm, got {meta.get('units')!r}")
    try:
        radius = float(meta.get("probe_radius", "nan"))
    except ValueError:
        radius = float("nan")
    if not np.isfinite(radius) or radius < 0:
        raise InputFileError(path, "probe_radius", "needs a probe_radius in mm")
    return PointSet(
        tuple(labels),
        tuple(feats),
        np.array(xyz).reshape(-1, 3),
        np.array(ts),
        meta.get("frame", ""),
        radius,
    )
