"""Memoised pure steps: a step called again with the same inputs returns its earlier
result instead of computing it again.

The nominal tool path of a part, its robot program and a simulated cut are each asked for
many times in one process: a command plans the nominal path, then the loop, the diagnosis
and the UI ask for it again for their own use. :func:`memoized` keeps the last results of a
pure function in memory, keyed by a digest of its pickled arguments, so equal inputs (equal
content, not only the same objects) give the result computed first.

Contract: the function's result depends on its arguments only (no clock, no global state
that changes between calls), and its arguments and result pickle. What an object keeps in
its ``functools.cached_property`` attributes (a B-spline's basis, a robot's work buffer
and its last joint paths' kinematics) is left out of the key and of the stored result:
it is derived from the rest, and an object that has been used must give the key it gave
before. Arguments that do not
pickle (a lambda, an open file) make the call compute as usual. Every call returns its own
copy (unpickled from the stored bytes), so a caller that changes its result in place
changes nothing for the next caller. Exceptions are not stored: a call that raised
raises again by computing again. ``f.uncached`` is the plain function (for benchmarks),
``f.cache_clear()`` empties the store.
"""

from __future__ import annotations

import functools
import hashlib
import io
import pickle
import threading
from collections import OrderedDict

__all__ = ["memoized"]

_CACHED: dict[type, frozenset[str]] = {}


def _cached_names(cls: type) -> frozenset[str]:
    names = _CACHED.get(cls)
    if names is None:
        names = _CACHED[cls] = frozenset(
            k
            for klass in cls.__mro__
            for k, v in vars(klass).items()
            if isinstance(v, functools.cached_property)
        )
    return names


class _Pickler(pickle.Pickler):
    """Pickles objects without their cached properties (see the module docstring)."""

    def reducer_override(self, obj):
        cached = _cached_names(type(obj))
        if not cached or not any(k in getattr(obj, "__dict__", ()) for k in cached):
            return NotImplemented
        rv = obj.__reduce_ex__(pickle.HIGHEST_PROTOCOL)
        if not isinstance(rv, tuple) or len(rv) < 3 or not isinstance(rv[2], dict):
            return NotImplemented
        return (*rv[:2], {k: v for k, v in rv[2].items() if k not in cached}, *rv[3:])


def _dumps(obj) -> bytes:
    buf = io.BytesIO()
    _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


def memoized(maxsize: int = 64, max_bytes: int = 64 << 20):
    """Decorator: keep the results of the last ``maxsize`` distinct calls, at most
    ``max_bytes`` of them pickled (a result over a quarter of that is not kept: a dense
    cut simulation is computed again rather than held); see the module docstring. The
    store lives in this process and is shared by its threads."""

    def decorate(f):
        store: OrderedDict[bytes, bytes] = OrderedDict()
        lock = threading.Lock()

        @functools.wraps(f)
        def wrapper(*args, **kwargs):
            try:
                blob = _dumps((args, kwargs))
            except (pickle.PicklingError, TypeError, AttributeError):
                return f(*args, **kwargs)
            key = hashlib.sha256(blob).digest()
            with lock:
                hit = store.get(key)
                if hit is not None:
                    store.move_to_end(key)
            if hit is not None:
                return pickle.loads(hit)
            value = f(*args, **kwargs)
            try:
                kept = _dumps(value)
            except (pickle.PicklingError, TypeError, AttributeError):
                return value
            if len(kept) > max_bytes // 4:
                return value
            with lock:
                store[key] = kept
                while len(store) > maxsize or sum(map(len, store.values())) > max_bytes:
                    store.popitem(last=False)
            return value

        wrapper.uncached = f
        wrapper.cache_clear = store.clear
        return wrapper

    return decorate
