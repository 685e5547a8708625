"""The cyclic garbage collector paused while millions of acyclic objects are made."""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["collector_paused"]


@contextmanager
def collector_paused() -> Iterator[None]:
    """Run the block with the cyclic collector off (restored after, also on errors).

    For code that builds millions of lists or tuples none of which refer back to each
    other (the rows of a point file): each allocation of 700 objects starts a collection
    pass over the young ones, and the passes then cost several times the work itself.
    """
    was_on = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_on:
            gc.enable()
