"""Resource estimates before large allocations: a request whose size the user sets (a grid,
a sampling plan, a controller cycle) is refused with the size asked and the limit, before
the work, instead of ending in a MemoryError or a swapping machine.

The limit (bytes) is ``ROBOMILL_MEMORY_LIMIT`` when set (``"4G"``, ``"512M"``, ``"2.5G"``,
``"1000000"``: suffixes K, M, G, T in powers of 1024), else half the memory the process
may have: the machine's physical memory, or less where a container's cgroup or an address
space limit (``ulimit -v``) allows less. The estimates are rough upper bounds of the
arrays a step keeps per element (the ``BYTES_PER_*`` constants); they guard against
requests that are off by orders of magnitude, not against the last 10 %.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

from cam.errors import InputFileError

__all__ = [
    "BYTES_PER_CHECK_POINT",
    "BYTES_PER_DEXEL",
    "BYTES_PER_FIT_TARGET",
    "BYTES_PER_PROBE_POINT",
    "BYTES_PER_SAMPLE",
    "ENV_VAR",
    "ResourceLimitError",
    "available_memory",
    "check_size",
    "format_bytes",
    "memory_limit",
    "parse_size",
]

ENV_VAR = "ROBOMILL_MEMORY_LIMIT"

# Rough bytes kept per element of each user-sized request (several float64 (n, 3) arrays,
# derivatives and work buffers; measured peaks of the default sizes, rounded up).
BYTES_PER_CHECK_POINT = 512  # envelope check: points, normals, distances, chunked sweeps
BYTES_PER_FIT_TARGET = 16_384  # tool-path fit: a dense LP row per target and its copies
BYTES_PER_DEXEL = 1_024  # cut simulation: dexel points, normals, entries, pose windows
BYTES_PER_PROBE_POINT = 1_024  # simulated probing and the point file, per point
BYTES_PER_SAMPLE = 4_096  # a program sample: joints, poses, Jacobians along the execution

_UNITS = {"": 1, "B": 1, "K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}


class ResourceLimitError(InputFileError):
    """A request larger than the memory limit: names the request, its size and the limit
    (and the file and field that set it, when one did)."""

    def __init__(
        self, what: str, n_bytes: float, limit: int, path=None, field: str = "", line=None
    ):
        problem = (
            f"{what} needs about {format_bytes(n_bytes)}, more than the memory limit "
            f"{format_bytes(limit)} ({ENV_VAR})"
        )
        super().__init__(path if path is not None else "", field, problem, line)
        if path is None:  # an option's request: no file to name
            self.path = None
            self.args = (f"{field}: {problem}" if field else problem,)

    def __str__(self) -> str:
        return str(self.args[0])


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human size, e.g. ``1.5 GB`` (powers of 1024)."""
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1024 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PB"  # pragma: no cover


def parse_size(text: str) -> int:
    """Bytes of a size such as ``"4G"``, ``"512M"``, ``"2.5G"`` or ``"1000000"``;
    ValueError when it is not one or not positive."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([KMGT]?)i?B?\s*", text, re.I)
    if not m:
        raise ValueError(f"not a size: {text!r} (write e.g. 4G, 512M)")
    n = float(m.group(1)) * _UNITS[m.group(2).upper()]
    if not math.isfinite(n) or n < 1:
        raise ValueError(f"not a positive size: {text!r}")
    return int(n)


def _physical_memory() -> int:
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 * 1024**3  # unknown machine: assume a small one


def _cgroup_memory() -> int | None:
    for name in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(name, encoding="ascii") as f:
                return int(f.read().strip())  # "max" (no limit): ValueError
        except (OSError, ValueError):
            continue
    return None


def _address_space_left() -> int | None:
    """Bytes the address space may still grow under RLIMIT_AS (None: no such limit)."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft == resource.RLIM_INFINITY:
            return None
        with open("/proc/self/status", encoding="ascii") as f:
            vm = next(int(x.split()[1]) * 1024 for x in f if x.startswith("VmSize:"))
        return max(soft - vm, 0)
    except (ImportError, OSError, ValueError, StopIteration):
        return None


def available_memory() -> int:
    """The memory this process may have, bytes: the least of the physical memory, the
    cgroup's limit and what RLIMIT_AS leaves."""
    limits = [_physical_memory(), _cgroup_memory(), _address_space_left()]
    return min(x for x in limits if x is not None)


def memory_limit() -> int:
    """The memory a single request may ask for, bytes: ``ROBOMILL_MEMORY_LIMIT`` or half
    of :func:`available_memory`. A malformed variable is an InputFileError naming it."""
    raw = os.environ.get(ENV_VAR)
    if raw is None or not raw.strip():
        return available_memory() // 2
    try:
        return parse_size(raw)
    except ValueError as exc:
        raise InputFileError(ENV_VAR, "", str(exc)) from None


def check_size(
    n_bytes: float,
    what: str,
    path: str | Path | None = None,
    field: str | None = None,
    line: int | None = None,
) -> None:
    """Refuse a request of about ``n_bytes`` (``what`` says what, e.g. "a 1000 x 1000 check
    grid") with :class:`ResourceLimitError` when it exceeds :func:`memory_limit`; ``path``,
    ``field`` and ``line`` name the file, field and line (or the option, path None) that
    asked for it."""
    limit = memory_limit()
    if not n_bytes <= limit:  # NaN or inf too
        raise ResourceLimitError(what, n_bytes, limit, path, field or "", line)
