"""Read-only array copies: the value objects of every package hold arrays nobody can change
in place."""

from __future__ import annotations

import numpy as np

__all__ = ["readonly", "set_readonly"]


def readonly(a, dtype=float) -> np.ndarray:
    """A read-only copy of ``a`` as an array of ``dtype`` (default float)."""
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


def set_readonly(obj: object, **fields) -> None:
    """In a frozen dataclass's ``__post_init__``: set each named field of ``obj`` to a
    read-only float copy of the value given (:func:`readonly`), in the order given."""
    for name, value in fields.items():
        object.__setattr__(obj, name, readonly(value))
