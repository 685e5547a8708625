"""The outcome of an alignment, shared by the coarse and the fine alignment."""

from __future__ import annotations

from enum import StrEnum

__all__ = ["Status"]


class Status(StrEnum):
    """Outcome of an alignment: SUCCESS; PARTIAL (a result, with a reason to check it);
    FAILURE (no usable result; the transform is the start)."""

    SUCCESS = "SUCCESS"
    PARTIAL = "PARTIAL"
    FAILURE = "FAILURE"
