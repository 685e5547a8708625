"""Atomic output files: written to a temporary file beside the target, then renamed, so a
reader never sees half a file and an interrupted run leaves the old file intact.

Inside an output-folder guard (:class:`cam.outdir.OutputFolder`) every write is first
checked against the guard's rule (under the folder, never over an input). Files get the
mode ``0o666`` less the process's umask, as ``open()`` would give them."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["write_bytes", "write_text"]


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (creating parent folders); returns the path.
    InputFileError when an active output-folder guard refuses the path."""
    from cam import outdir  # imports cam.atomic back for its manifest

    path = Path(path)
    outdir.check_write(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes 0600; a file the user asked for is theirs to share as usual.
        os.fchmod(fd, 0o666 & ~outdir.umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    """UTF-8 text version of :func:`write_bytes`."""
    return write_bytes(path, text.encode("utf-8"))
