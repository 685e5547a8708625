"""Interrupts of long commands (``compensate``, ``loop``, ``simulate``).

In the main process SIGINT and SIGTERM become :class:`Interrupted` (inside
:func:`interruptible`), so every ``finally`` runs: atomic writes remove their temporary
file, a batch stops its workers and writes its summary, the output folder's guard closes
its manifest. The CLI prints the exception's message as one line and exits with
``128 + signal`` (130, 143).

Worker processes (:func:`init_worker`, the pool's initializer) leave SIGINT to their
parent (a terminal's Ctrl+C reaches the whole process group), stop on SIGTERM through an
exception too (:func:`run_in_worker`), and on Linux ask the kernel for SIGTERM when their
parent dies (``prctl(PR_SET_PDEATHSIG)``), so none runs on as an orphan.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator

__all__ = ["Interrupted", "init_worker", "interruptible", "run_in_worker", "stop_processes"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM during a command: ``signum``, ``exit_status`` (128 + signum) and
    the one-line message for the user as ``str()``. A KeyboardInterrupt, not an Exception,
    so ``except Exception`` around one step does not swallow it."""

    def __init__(self, signum: int, message: str | None = None):
        self.signum = int(signum)
        self.exit_status = 128 + self.signum
        super().__init__(
            message or "interrupted; the files written are whole, run the same command again"
        )

    def __str__(self) -> str:
        return str(self.args[0])


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread inside the block
    (the first one only: a second signal does not cut the clean-up short). The previous
    handlers come back on exit. Outside the main thread (where Python delivers no signal)
    a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum, frame):
        if fired:
            return
        fired.append(signum)
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in _SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)


class _Stop(SystemExit):
    """SIGTERM in a worker: unwinds the task (temporary files removed), then the worker
    exits; between tasks multiprocessing's bootstrap exits quietly with its code."""


def _stop_worker(signum, frame):
    raise _Stop(128 + signum)


def init_worker(parent_pid: int) -> None:
    """Initializer of a worker process started by ``parent_pid``: SIGINT ignored (the
    parent decides), SIGTERM stops it cleanly, and on Linux the parent's death sends it
    SIGTERM. Exits at once if the parent is already gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
        except (OSError, AttributeError):  # no libc prctl: the parent's termination only
            pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(128 + signal.SIGTERM)


def run_in_worker(fn: Callable, *args):
    """``fn(*args)`` in a worker; a SIGTERM during it ends the process once the call has
    unwound (the pool would otherwise report the exit as the task's result and go on)."""
    try:
        return fn(*args)
    except _Stop as stop:
        os._exit(int(stop.code))


def stop_processes(processes: Iterable, timeout: float = 2.0) -> None:
    """Terminate ``processes`` (multiprocessing processes), wait up to ``timeout`` s for
    all together, then kill those still alive."""
    procs = [p for p in processes if p.is_alive()]
    for p in procs:
        with contextlib.suppress(OSError, ValueError):
            p.terminate()
    deadline = time.monotonic() + timeout
    for p in procs:
        p.join(max(deadline - time.monotonic(), 0.0))
    for p in procs:
        if p.is_alive():
            with contextlib.suppress(OSError, ValueError):
                p.kill()
            p.join(1.0)
