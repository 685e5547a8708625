"""A few threads for array work that releases the GIL (scipy's sparse products, BLAS).

``ROBOMILL_THREADS`` sets their number (default: the cores this process may run on, at
most 8; 1 runs everything in the calling thread). Results never depend on it: callers
combine the pieces in their own order.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from cam.errors import InputFileError

__all__ = ["ENV_VAR", "ordered_map", "thread_count"]

T = TypeVar("T")
R = TypeVar("R")
ENV_VAR = "ROBOMILL_THREADS"
_MAX_THREADS = 8
_pool: ThreadPoolExecutor | None = None


def thread_count() -> int:
    """Threads :func:`ordered_map` uses: ``ROBOMILL_THREADS`` or the usable cores (1..8).
    A malformed variable is an InputFileError naming it (as ``ROBOMILL_MEMORY_LIMIT``)."""
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        n = int(env) if env.isdigit() else 0
        if n < 1:
            raise InputFileError(ENV_VAR, "", f"needs a whole number of threads >= 1, got {env!r}")
        return min(n, _MAX_THREADS)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, _MAX_THREADS))


def _reset_after_fork() -> None:
    global _pool
    _pool = None  # the parent's threads do not exist in a forked child


os.register_at_fork(after_in_child=_reset_after_fork)


def ordered_map(fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
    """``fn`` of each item, yielded in the items' order, computed on :func:`thread_count`
    threads with at most twice that many pieces in flight (bounded memory)."""
    n = thread_count()
    if n == 1:
        yield from map(fn, items)
        return
    global _pool
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="robomill")
    pending: deque = deque()
    for item in items:
        pending.append(_pool.submit(fn, item))
        if len(pending) >= 2 * n:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()
