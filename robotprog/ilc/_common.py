"""Signal shapes, time-varying weights and batched products shared by the laws."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "TF",
    "TFMatrix",
    "as2d",
    "bmm",
    "read_only",
    "restore",
    "time_weights",
]  # for the package's own modules; not re-exported


TF = tuple[np.ndarray, np.ndarray]  # (b, a) in powers of z^-1


TFMatrix = Mapping[tuple[int, int], TF]  # (output axis i, input axis j) -> (b, a)


def as2d(x) -> tuple[np.ndarray, bool]:
    """(N,) or (N, m) -> (N, m) float and whether the input was 1-D."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        return x[:, None], True
    if x.ndim != 2:
        raise ValueError(f"signals are (N,) or (N, m), got shape {x.shape}")
    return x, False


def restore(x: np.ndarray, was_1d: bool) -> np.ndarray:
    return x[:, 0] if was_1d else x


def read_only(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def time_weights(value, N: int, k: int, name: str, strict: bool) -> np.ndarray:
    w = np.asarray(value, float)
    if w.ndim == 0:
        w = np.full((N, k), float(w))
    elif w.shape == (N,):
        w = np.repeat(w[:, None], k, axis=1)
    elif w.shape != (N, k):
        raise ValueError(f"{name} must be a scalar, (N,) or (N, {k}); got {w.shape}")
    if (w <= 0).any() if strict else (w < 0).any():
        raise ValueError(f"{name} must be {'positive' if strict else 'non-negative'}")
    return w


def bmm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Stacked a @ b; an outer product (inner size 1) by broadcasting, much faster than
    numpy's matmul on many tiny matrices."""
    return a * b if a.shape[-1] == 1 else a @ b
