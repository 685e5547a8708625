"""Output safety: safe file names from names in files, and the output-folder guard.

A command that writes into an output folder does so inside an :class:`OutputFolder`:

- the folder is created (an unwritable one is an :class:`~cam.errors.InputFileError`,
  one line, exit status 2 in the CLI);
- an exclusive lock ``<folder>/.robomill.lock`` keeps two runs out of one folder;
- the manifest ``<folder>/.robomill-files`` lists the files robomill wrote there (size,
  mtime_ns); a file that is not in it, or changed since, is the user's and the folder is
  refused before any work;
- every write through :mod:`cam.atomic` is checked to lie under the folder and not to be
  one of the command's inputs (:class:`WriteRule`).

Writes with no active guard (library use) are not checked. The rule is described in
docs/formats.md ("Output folders").
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import threading
import time
import unicodedata
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from cam.errors import InputFileError

__all__ = [
    "LOCK_NAME",
    "MANIFEST_NAME",
    "NAME_LIMIT",
    "OutputFolder",
    "WriteRule",
    "active",
    "check_write",
    "claim",
    "protect",
    "safe_name",
    "umask",
]

LOCK_NAME = ".robomill.lock"
MANIFEST_NAME = ".robomill-files"
MANIFEST_FORMAT = "robomill-files"
NAME_LIMIT = 100
"""Longest name :func:`safe_name` returns (characters)."""

# Characters no file name may hold here (path separators) or that Windows refuses.
_FORBIDDEN = set('/\\<>:"|?*')
_RESERVED = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(10))}
_RESERVED |= {f"LPT{i}" for i in range(10)}
# cam.atomic's temporary files (".NAME.XXXXXXXX.tmp"): never a user's file, never listed.
_TMP = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")
# A file written by an interrupted run may be stamped slightly before the run's clock
# reading (coarse file-system timestamps).
_CLOCK_MARGIN_NS = 2_000_000_000
_MAX_NAMED = 3


def safe_name(name: object, what: str = "name") -> str:
    """``name`` (a part's name, an input file's stem) as one safe file-name component.

    No path separators, no control or format characters, no leading dot (hence no ``..``
    and nothing hidden), no run of dots, no trailing dot or space, no Windows device name,
    not empty (``what`` stands in), at most :data:`NAME_LIMIT` characters. A name that had
    to change gets ``-`` and 8 hex digits of its SHA-256, so the result is the same on
    every run and two different names do not meet.

    >>> safe_name("xiong2020-blade")
    'xiong2020-blade'
    >>> safe_name("../../x")
    '_._x-9cdf6a50'
    """
    raw = str(name)
    chars = ["_" if c in _FORBIDDEN or unicodedata.category(c).startswith("C") else c for c in raw]
    s = re.sub(r"\.{2,}", ".", "".join(chars)).lstrip(". ").rstrip(". ")
    if not s:
        s = what
    if s.split(".")[0].upper() in _RESERVED:
        s = "_" + s
    if s != raw or len(s) > NAME_LIMIT:
        tag = hashlib.sha256(raw.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        s = f"{s[: NAME_LIMIT - 9].rstrip('. ')}-{tag}"
    return s


def _read_umask() -> int:
    try:  # Linux: the umask without changing it (os.umask sets it; not thread-safe)
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return _UMASK_AT_IMPORT


def _umask_at_import() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


_UMASK_AT_IMPORT = _umask_at_import()


def umask() -> int:
    """The process's file-mode creation mask now (Linux) or at import (elsewhere)."""
    return _read_umask()


# --- the rule every guarded write obeys ------------------------------------------------

_active: list[WriteRule] = []
_active_lock = threading.Lock()


def _resolved_target(path: Path) -> Path:
    """Where a write to ``path`` lands: cam.atomic renames onto the name, so a symlink at
    the name itself is replaced, the folders above it are followed."""
    path = Path(os.path.abspath(path))
    return path.parent.resolve() / path.name


@dataclass(eq=False)
class WriteRule:
    """What a guarded write may touch: files under ``root`` (resolved) that are none of
    ``inputs``. Picklable, so a worker process can enforce its parent's rule
    (``with rule: ...``); entering pushes it on the active stack, leaving pops it."""

    root: Path
    inputs: tuple[Path, ...] = ()
    written: set[Path] = field(default_factory=set, repr=False)

    def __post_init__(self) -> None:
        self.root = Path(os.path.abspath(self.root)).resolve()
        self.inputs = tuple(dict.fromkeys(_input_forms(self.inputs)))

    def protect(self, *paths: str | Path) -> None:
        """Add input files that no write may replace."""
        self.inputs = tuple(dict.fromkeys((*self.inputs, *_input_forms(paths))))

    def check(self, path: str | Path) -> Path:
        """``path`` if a write to it is allowed, else InputFileError naming it; the allowed
        path is recorded in ``written``."""
        target = _resolved_target(Path(path))
        if target == self.root or not target.is_relative_to(self.root):
            raise InputFileError(
                path, "", f"would be written outside the output folder {_shown(self.root)}"
            )
        if target.name == LOCK_NAME:  # replacing it would break the lock of a run
            raise InputFileError(path, "", "is robomill's lock file of an output folder")
        for inp in self.inputs:
            if target == inp or _same_file(target, inp):
                raise InputFileError(
                    path,
                    "",
                    f"would overwrite the input file {_shown(inp)}; "
                    "choose another output folder (-o)",
                )
        self.written.add(target)
        return target

    def claim(self, folder: str | Path) -> Path:
        """Refuse up front (InputFileError) a ``folder`` that a command is about to fill
        when it lies outside ``root`` or holds one of the inputs; returns it."""
        target = Path(os.path.abspath(folder)).resolve()
        if not target.is_relative_to(self.root):
            raise InputFileError(
                folder, "", f"would be written outside the output folder {_shown(self.root)}"
            )
        for inp in self.inputs:
            if inp.is_relative_to(target):
                raise InputFileError(
                    inp,
                    "",
                    f"input file lies in the folder {_shown(target)} that this command "
                    "writes; choose another output folder (-o) or move the input",
                )
        return Path(folder)

    def __enter__(self) -> WriteRule:
        with _active_lock:
            _active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        with _active_lock:
            if self in _active:
                _active.reverse()
                _active.remove(self)  # the innermost one, in case it is entered twice
                _active.reverse()


def _input_forms(paths: Iterable[str | Path]) -> list[Path]:
    out = []
    for p in paths:
        if p is None:
            continue
        p = Path(os.path.abspath(p))
        out += [p, p.resolve(), _resolved_target(p)]
    return out


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _shown(path: Path) -> str:
    rel = os.path.relpath(path)
    return str(path) if rel.startswith("..") else rel


def active() -> WriteRule | None:
    """The innermost active rule (None outside any guard)."""
    with _active_lock:
        return _active[-1] if _active else None


def check_write(path: str | Path) -> None:
    """What :mod:`cam.atomic` calls before a write: the active rule's check (none: no
    check)."""
    rule = active()
    if rule is not None:
        rule.check(path)


def claim(folder: str | Path) -> Path:
    """The active rule's :meth:`WriteRule.claim` (no guard: ``folder`` as given)."""
    rule = active()
    return Path(folder) if rule is None else rule.claim(folder)


def protect(*paths: str | Path) -> None:
    """Protect more input files (e.g. a batch's expanded inputs) in the active rule; no-op
    outside a guard."""
    rule = active()
    if rule is not None:
        rule.protect(*paths)


# --- the output folder ---------------------------------------------------------------


def _scan(root: Path) -> dict[str, tuple[int, int]]:
    """Files under ``root`` (recursively, symlinks as themselves) -> (size, mtime_ns),
    keyed by POSIX path relative to root; robomill's lock, manifests and temporary files
    are left out."""
    found: dict[str, tuple[int, int]] = {}
    for folder, dirs, files in os.walk(root):
        base = Path(folder)
        for name in (*files, *(d for d in dirs if (base / d).is_symlink())):
            if name in (LOCK_NAME, MANIFEST_NAME) or _TMP.match(name):
                continue
            try:
                st = os.lstat(base / name)
            except FileNotFoundError:  # removed meanwhile
                continue
            found[(base / name).relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns)
    return found


def _open_lock(path: Path) -> int | None:
    """A descriptor of an existing lock file, or None (none there, or not ours to read)."""
    try:
        return os.open(path, os.O_RDONLY)
    except OSError:
        return None


def _try_flock(fd: int, kind: int) -> bool:
    """Whether ``kind`` (LOCK_EX or LOCK_SH) was taken on ``fd`` without waiting."""
    try:
        fcntl.flock(fd, kind | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def _locks_below(root: Path) -> list[Path]:
    """The lock files of the output folders under ``root`` (not its own)."""
    return [
        Path(folder) / LOCK_NAME
        for folder, _dirs, files in os.walk(root)
        if LOCK_NAME in files and Path(folder) != root
    ]


def _recorded(root: Path) -> tuple[set[tuple[str, int, int]], list[tuple[str, int]]]:
    """What the manifests under ``root`` (its own and those of guards on its subfolders)
    record: (path relative to root, size, mtime_ns) of each file, and (folder relative to
    root, "" for root; the earliest mtime_ns it may have written) of each run left open."""
    known: set[tuple[str, int, int]] = set()
    unfinished: list[tuple[str, int]] = []
    for folder, _dirs, files in os.walk(root):
        if MANIFEST_NAME not in files:
            continue
        prefix = Path(folder).relative_to(root).as_posix()
        prefix = "" if prefix == "." else prefix
        doc = _read_manifest(Path(folder) / MANIFEST_NAME)
        entries = doc.get("files") if isinstance(doc.get("files"), dict) else {}
        for rel, e in entries.items():
            if isinstance(e, dict) and isinstance(e.get("size"), int):
                key = f"{prefix}/{rel}" if prefix else rel
                if isinstance(e.get("mtime_ns"), int):
                    known.add((key, e["size"], e["mtime_ns"]))
        run = doc.get("open")
        if isinstance(run, dict) and isinstance(run.get("started_ns"), int):
            unfinished.append((prefix, run["started_ns"] - _CLOCK_MARGIN_NS))
    return known, unfinished


def _read_manifest(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        return {}
    return data


class OutputFolder:
    """Context manager guarding one command's output folder (see the module's docstring).

    ``inputs``: the command's input files, never written over (more with
    :meth:`protect` or :func:`protect`); ``command``: recorded in the manifest. Entered
    inside another guard whose folder holds ``path``, it only adds its inputs and narrows
    the writes to ``path`` (no second lock, no second manifest).

    Raises InputFileError on enter: the folder cannot be created or written, another run
    holds it, or it holds files robomill did not write (or that changed since).
    """

    def __init__(self, path: str | Path, inputs: Iterable[str | Path] = (), command: str = ""):
        self.path = Path(path)
        self.command = command
        self.rule = WriteRule(self.path, tuple(inputs))
        self._fds: list[int] = []  # the tree's lock descriptors this guard holds
        self._outer: WriteRule | None = None
        self._before: dict[str, tuple[int, int]] = {}

    @property
    def root(self) -> Path:
        """The folder, resolved."""
        return self.rule.root

    def protect(self, *paths: str | Path) -> None:
        """Add input files that no write may replace."""
        self.rule.protect(*paths)

    def check(self, path: str | Path) -> Path:
        """``path`` if a write to it is allowed here (see :meth:`WriteRule.check`)."""
        return self.rule.check(path)

    def __enter__(self) -> OutputFolder:
        outer = active()
        if outer is not None and (self.root == outer.root or self.root.is_relative_to(outer.root)):
            self._outer = outer
            self.rule.protect(*outer.inputs)
            outer.protect(*self.rule.inputs)
            self._mkdir()
            self.rule.__enter__()
            return self
        self._mkdir()
        self._lock()
        self.rule.__enter__()  # innermost from here: the manifest is written under it
        try:
            self._refuse_foreign()
            self._write_manifest(self._before, started_ns=time.time_ns())
        except BaseException:
            self.rule.__exit__()
            self._unlock()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self._outer is not None:
            self.rule.__exit__()
            self._outer.written |= self.rule.written
            return
        try:
            # Everything here now is robomill's: the folder held only its files on enter,
            # and what is new or changed was written by this run (its workers included).
            self._write_manifest(_scan(self.root), started_ns=None)
        except (OSError, InputFileError):
            pass  # the folder went away or filled up: the lock still has to go
        finally:
            self.rule.__exit__()
            self._unlock()

    # -- steps -------------------------------------------------------------------------

    def _fail(self, problem: str) -> InputFileError:
        return InputFileError(f"{_shown(self.root)}/", "", problem)

    def _mkdir(self) -> None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            if not os.access(self.path, os.W_OK | os.X_OK):
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
        except OSError as exc:
            raise self._fail(
                f"cannot write the output folder ({exc.strerror or type(exc).__name__})"
            ) from None

    def _lock(self) -> None:
        """Lock the folder's tree: the folder exclusively, a shared hold on the lock of
        every robomill output folder above it (a run there holds it exclusively, so one of
        the two is refused), and no run may hold a folder below it."""
        try:
            fd = os.open(self.root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise self._fail(
                f"cannot write the output folder ({exc.strerror or type(exc).__name__})"
            ) from None
        self._fds = [fd]
        try:
            if not _try_flock(fd, fcntl.LOCK_EX):
                raise self._fail(
                    "output folder is in use by another robomill run (wait for it to end, "
                    "or choose another output folder with -o)"
                )
            for above in self.root.parents:
                held = _open_lock(above / LOCK_NAME)
                if held is None:
                    continue
                self._fds.append(held)
                if not _try_flock(held, fcntl.LOCK_SH):
                    raise self._fail(
                        f"lies inside {_shown(above)}/, the output folder of another robomill "
                        "run (wait for it to end, or choose another output folder with -o)"
                    )
            for below in _locks_below(self.root):
                probe = _open_lock(below)
                if probe is None:
                    continue
                free = _try_flock(probe, fcntl.LOCK_SH)
                os.close(probe)  # closing drops the probe's hold
                if not free:
                    raise self._fail(
                        f"holds {_shown(below.parent)}/, the output folder of another robomill "
                        "run (wait for it to end, or choose another output folder with -o)"
                    )
        except BaseException:
            self._unlock()
            raise

    def _unlock(self) -> None:
        fds, self._fds = self._fds, []
        for fd in fds:
            os.close(fd)  # closing the descriptor releases its flock

    def _refuse_foreign(self) -> None:
        now = _scan(self.root)
        known, unfinished = _recorded(self.root)
        foreign = []
        for rel, (size, mtime) in now.items():
            # A run that was killed never closed its manifest: what it wrote counts as its.
            late = any(
                (not prefix or rel.startswith(prefix + "/")) and mtime >= since
                for prefix, since in unfinished
            )
            if (rel, size, mtime) not in known and not late:
                foreign.append(rel)
        if foreign:
            foreign.sort()
            named = ", ".join(foreign[:_MAX_NAMED])
            more = f" and {len(foreign) - _MAX_NAMED} more" if len(foreign) > _MAX_NAMED else ""
            raise self._fail(
                f"holds {len(foreign)} file(s) robomill did not write or that changed since "
                f"({named}{more}); move them away or choose another output folder (-o)"
            )
        self._before = now

    def _write_manifest(self, files: dict[str, tuple[int, int]], started_ns: int | None) -> None:
        from cam import atomic  # cam.atomic calls back into this module; checked by self.rule

        doc = {
            "format": MANIFEST_FORMAT,
            "version": 1,
            "command": self.command,
            "open": None if started_ns is None else {"pid": os.getpid(), "started_ns": started_ns},
            "files": {
                rel: {"size": size, "mtime_ns": mtime}
                for rel, (size, mtime) in sorted(files.items())
            },
        }
        atomic.write_text(self.root / MANIFEST_NAME, json.dumps(doc, indent=1) + "\n")
