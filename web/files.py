"""The files the UI offers: what kind a file in a data folder is, the lists by kind, and
the names the page gives them.

Files are only ever chosen from these lists (the data folders' part, cell, point, model
and world files, plus the files named on the command line): :meth:`DataFiles.resolve`
refuses a name that is not listed, so no typed path is ever opened.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cam.errors import InputFileError

__all__ = [
    "KINDS",
    "NONE",
    "DataFiles",
    "Sources",
    "is_points_file",
    "list_data_files",
]

KINDS = ("part", "cell", "points", "model", "world")
NONE = "(none)"  # the dropdown entry of an optional file left out
_POINT_FOLDERS = {"points", "measured", "measurements", "scans"}
_TABLES = (".csv", ".txt")
_SCANS = (".pcd", ".xyz", ".xyzn", ".xyzrgb")
_SKIP_DIRS = {"__pycache__", "node_modules", "krl", "rapid", "site-packages"}
_MAX_FILES = 5000  # a data folder is a project folder, not a disk: stop listing beyond this
_MAX_DEPTH = 5


def is_points_file(path: Path) -> bool:
    """Whether ``path`` is offered as measured points: a robomill point file (its first
    line says so), a scan (PCD/XYZ), or a table or PLY inside a folder named points,
    measured, measurements or scans."""
    suffix = path.suffix.lower()
    if suffix in _SCANS:
        return True
    in_folder = path.parent.name.lower() in _POINT_FOLDERS
    if suffix == ".ply":
        return in_folder
    if suffix not in _TABLES:
        return False
    if in_folder:
        return True
    try:
        with path.open("rb") as f:
            return f.read(20).startswith(b"# robomill-points")
    except OSError:
        return False


def _kind_of(path: Path) -> str | None:
    name, parent, suffix = path.name.lower(), path.parent.name.lower(), path.suffix.lower()
    if name == "part.toml":
        return "part"
    if suffix == ".toml":
        for kind, folder in (("cell", "cells"), ("world", "worlds"), ("model", "models")):
            if parent == folder or name.endswith(f"{kind}.toml"):
                return kind
        return None
    return "points" if is_points_file(path) else None


def list_data_files(dirs: Iterable[Path]) -> dict[str, list[Path]]:
    """Files of every kind (:data:`KINDS`) under the folders ``dirs``, sorted; hidden
    folders, caches and program exports are skipped, at most 5 levels deep."""
    found: dict[str, list[Path]] = {k: [] for k in KINDS}
    seen = 0
    for root in dirs:
        root = Path(root)
        if not root.is_dir():
            continue
        for here, subdirs, files in os.walk(root):
            depth = len(Path(here).relative_to(root).parts)
            subdirs[:] = sorted(
                d
                for d in subdirs
                if not d.startswith(".") and d not in _SKIP_DIRS and depth < _MAX_DEPTH
            )
            for name in sorted(files):
                seen += 1
                if seen > _MAX_FILES:
                    break
                p = Path(here) / name
                kind = _kind_of(p)
                if kind is not None and p.resolve() not in found[kind]:
                    found[kind].append(p.resolve())
    return {k: sorted(v) for k, v in found.items()}


@dataclass(frozen=True)
class Sources:
    """The files the workspace works on (None: left out)."""

    part: Path | None = None
    cell: Path | None = None
    points: Path | None = None
    model: Path | None = None
    world: Path | None = None


class DataFiles:
    """The files of every kind the page offers: those under the folders ``dirs`` (resolved
    paths) as last listed by :meth:`refresh`, plus those added by :meth:`allow`."""

    def __init__(self, dirs: Iterable[Path]) -> None:
        self.dirs = tuple(dirs)
        self._extra: dict[str, list[Path]] = {k: [] for k in KINDS}
        self._files: dict[str, list[Path]] = {k: [] for k in KINDS}

    def refresh(self) -> None:
        """List the folders again (new exports and simulated points appear)."""
        found = list_data_files(self.dirs)
        for k in KINDS:
            found[k] = sorted(set(found[k]) | set(self._extra[k]))
        self._files = found

    def label(self, path: Path | None) -> str:
        """How a file is named in the page: relative to the data folder holding it (with
        that folder's name in front), else its full path; :data:`NONE` for None."""
        if path is None:
            return NONE
        for d in self.dirs:
            try:
                return str(Path(d.name) / Path(path).resolve().relative_to(d))
            except ValueError:
                continue
        return str(path)

    def choices(self, kind: str) -> list[str]:
        """Names of the files of ``kind`` (:data:`NONE` first for the optional kinds)."""
        names = [self.label(p) for p in self._files[kind]]
        return names if kind in ("part", "cell") else [NONE, *names]

    def resolve(self, kind: str, name: str | Path | None) -> Path | None:
        """The listed file called ``name`` (a name from :meth:`choices`, or a path that is in
        the lists); None for None or :data:`NONE`; InputFileError for anything else."""
        if name is None or name == NONE:
            return None
        if isinstance(name, Path):
            p = name.resolve()
            if p in self._files[kind]:
                return p
        else:
            for p in self._files[kind]:
                if self.label(p) == name:
                    return p
        raise InputFileError(str(name), "", f"not one of the {kind} files of the data folders")

    def allow(self, kind: str, path: str | Path) -> Path:
        """Add ``path`` to the ``kind`` list (it may lie outside the folders), list the
        folders again and return its resolved path."""
        p = Path(path).resolve()
        if p not in self._extra[kind]:
            self._extra[kind].append(p)
        self.refresh()
        return p
