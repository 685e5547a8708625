"""Tracker measurements of the arm itself: ``poses.csv`` (``# robomill-poses v1``).

Per pose the joint values the controller reported and the tracker's measurement of one
reflector on the moving body (on the spindle when the robot holds it, on the part when it
holds the part), tracker frame, mm; joint values in degrees in the file, radians in memory.
The format: docs/formats.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cam import atomic
from cam.errors import InputFileError

__all__ = ["POSES_HEADER", "PoseSet", "read_poses", "write_poses"]

POSES_HEADER = "# robomill-poses v1"


@dataclass(frozen=True, eq=False)
class PoseSet:
    """labels (n,), q (n, nq) joint values, rad; xyz (n, 3) the reflector, mm, in
    ``frame``; t (n,) s (NaN where not stamped); reflector (3,) mm where the reflector sits
    on the moving body (tool frame, or part frame when the robot holds the part); u95 (n,)
    mm the instrument's stated 95 % bound of each point's 3-D error, or None."""

    labels: tuple[str, ...]
    q: np.ndarray
    xyz: np.ndarray
    t: np.ndarray
    frame: str = "tracker"
    reflector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    u95: np.ndarray | None = None


def write_poses(path: str | Path, poses: PoseSet) -> Path:
    """Write a poses file atomically (joint values to 1e-6 deg, points to 1 nm)."""
    nq = poses.q.shape[1]
    rx, ry, rz = poses.reflector
    lines = [
        POSES_HEADER,
        "# units: mm, deg",
        f"# frame: {poses.frame}",
        f"# reflector: {rx:g} {ry:g} {rz:g}",
        ",".join(
            ["label", *(f"q{i + 1}" for i in range(nq)), "x", "y", "z", "t"]
            + ([] if poses.u95 is None else ["u95"])
        ),
    ]
    qd = np.degrees(poses.q)
    for k, lab in enumerate(poses.labels):
        t = poses.t[k]
        cells = [lab, *(f"{v:.6f}" for v in qd[k]), *(f"{v:.6f}" for v in poses.xyz[k])]
        cells.append("" if not np.isfinite(t) else f"{t:.3f}")
        if poses.u95 is not None:
            cells.append(f"{poses.u95[k]:.6f}")
        lines.append(",".join(cells))
    return atomic.write_text(path, "\n".join(lines) + "\n")


def read_poses(path: str | Path) -> PoseSet:
    """Read a ``robomill-poses v1`` file; InputFileError names the line of any problem."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(path, "", f"cannot read file ({exc})") from None
    if not lines or lines[0].strip() != POSES_HEADER:
        raise InputFileError(path, "", f"first line must be '{POSES_HEADER}'", 1)
    meta, header, rows = {}, None, []
    for no, line in enumerate(lines[1:], start=2):
        if line.startswith("#"):
            key, _, value = line[1:].partition(":")
            meta[key.strip()] = (value.strip(), no)
            continue
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header = cells
            has_u = bool(header) and header[-1] == "u95"
            nq = len(header) - 5 - has_u
            want = ["label", *(f"q{i + 1}" for i in range(nq)), "x", "y", "z", "t"]
            want += ["u95"] if has_u else []
            if nq < 1 or header != want:
                raise InputFileError(
                    path, "", f"header must be {','.join(want[:2])},...,q<n>,x,y,z,t[,u95]", no
                )
            continue
        if len(cells) != len(header):
            raise InputFileError(
                path, "", f"{len(cells)} columns where the header has {len(header)}", no
            )
        end = len(cells) - 1 - has_u  # the time's column
        try:
            values = [float(c) for c in cells[1:end]]
            t = float(cells[end]) if cells[end] else math.nan
        except ValueError:
            raise InputFileError(
                path, "", "joint values and coordinates must be numbers", no
            ) from None
        if not all(math.isfinite(v) for v in values):
            raise InputFileError(path, "", "joint values and coordinates must be finite", no)
        u = math.nan
        if has_u:
            try:
                u = float(cells[-1])
            except ValueError:
                u = math.nan
            if not (math.isfinite(u) and u > 0):
                raise InputFileError(
                    path, "u95", f"must be a number of mm above 0, got {cells[-1]!r}", no
                )
        rows.append((cells[0], values, t, no, u))
    if header is None or not rows:
        raise InputFileError(path, "", "no poses (a header line and one row per pose)")
    labels = [r[0] for r in rows]
    if len(set(labels)) != len(labels):
        dup = next(r for i, r in enumerate(rows) if r[0] in labels[:i])
        raise InputFileError(path, "", f"label {dup[0]!r} is used twice", dup[3])
    units, uline = meta.get("units", ("mm, deg", None))
    if units.replace(" ", "") != "mm,deg":
        raise InputFileError(path, "units", f"must be 'mm, deg', got {units!r}", uline)
    refl, rline = meta.get("reflector", ("0 0 0", None))
    try:
        reflector = tuple(float(v) for v in refl.split())
        assert len(reflector) == 3
    except (ValueError, AssertionError):
        raise InputFileError(
            path, "reflector", f"needs three numbers x y z (mm), got {refl!r}", rline
        ) from None
    nq = len(header) - 5 - has_u
    arr = np.array([r[1] for r in rows], float)
    return PoseSet(
        tuple(labels),
        np.radians(arr[:, :nq]),
        arr[:, nq:],
        np.array([r[2] for r in rows], float),
        meta.get("frame", ("tracker", None))[0],
        reflector,
        np.array([r[4] for r in rows], float) if has_u else None,
    )
