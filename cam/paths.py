"""Paths named inside user files (a model's plugin files, a cell's robot file, a robot's
URDF): resolved relative to the naming file's folder, with a note when they leave it.

A file that names an absolute path or one that climbs out of its folder with ``../`` may
reach anything the user can read (or, for a plugin, run): that is allowed, as a script
would be, but said once per path and process (:func:`note`). Targets inside robomill's
own bundled ``samples/`` folder are not noted (the sample cells name ``../robots/...``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["SAMPLES", "note", "resolve_file_path", "set_note_sink"]

SAMPLES = (Path(__file__).resolve().parents[1] / "samples").resolve()

_seen: set[str] = set()


def _stderr(text: str) -> None:
    sys.stderr.write(f"robomill: note: {text}\n")
    sys.stderr.flush()


_sink: Callable[[str], None] = _stderr


def set_note_sink(sink: Callable[[str], None] | None) -> Callable[[str], None]:
    """Send notes to ``sink(text)`` instead of stderr (None: back to stderr); returns the
    previous sink."""
    global _sink
    old, _sink = _sink, (sink or _stderr)
    return old


def note(text: str) -> bool:
    """Say ``text`` once per process (as ``robomill: note: TEXT`` on stderr unless another
    sink is set); True when it was said now, False when already said."""
    if text in _seen:
        return False
    _seen.add(text)
    _sink(text)
    return True


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def resolve_file_path(owner: str | Path, name: str, field: str, line: int | None = None) -> Path:
    """The file ``name`` given in field ``field`` (at ``line``) of the file ``owner``:
    ``owner``'s folder / ``name``, resolved (an absolute ``name`` stays as it is). A note
    (:func:`note`) when ``name`` is absolute or the result lies outside ``owner``'s folder,
    unless it lies inside robomill's bundled samples folder (:data:`SAMPLES`)."""
    owner = Path(owner)
    folder = owner.resolve().parent
    target = (folder / name).resolve()
    absolute = Path(name).is_absolute()
    if (absolute or not _inside(target, folder)) and not _inside(target, SAMPLES):
        where = f"{owner}:{line}" if line else str(owner)
        how = "is an absolute path" if absolute else "climbs out of the file's folder"
        note(f"{where}: {field}: {name!r} {how}: using {target}")
    return target
