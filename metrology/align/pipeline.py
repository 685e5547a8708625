"""Coarse then fine alignment of a measured point file to a part (tracker frame to part
frame, mm)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from cam.part import Part
from metrology.align.coarse import coarse_align_datums, coarse_align_references
from metrology.align.fine import AlignmentResult, fine_align
from metrology.align.fit import check_fit, check_scale
from metrology.align.status import Status
from metrology.importers import FEATURE_SURFACE
from metrology.points import PointSet

__all__ = ["align"]


def align(
    part: Part,
    points: PointSet,
    *,
    T_part_tracker: np.ndarray | None = None,
    references: Mapping[str, Sequence[float]] | None = None,
    check: bool = True,
    **fine: object,
) -> AlignmentResult:
    """Coarse then fine alignment of measured ``points`` (tracker frame) to ``part``.

    The start: ``T_part_tracker`` if given, else :func:`coarse_align_references` with
    ``references`` if given, else :func:`coarse_align_datums` on the part's datum planes.
    Then :func:`fine_align` of the ``surface`` points with the file's probe radius;
    ``fine`` passes its options (lock, loss, reject, ...). The coarse result is attached
    (its message is added to the result's when it is not a SUCCESS).

    ``check``: refuse a measurement that does not fit the part (MisfitError, a ValueError,
    see :func:`~metrology.align.fit.check_fit`): its scale before anything, then the
    datum angles and the distances at the coarse pose, or at the fine pose when the start
    ``T_part_tracker`` was given (a guess, not a measured frame).
    """
    if check:
        check_scale(part, points)
    if T_part_tracker is not None:
        coarse, T0 = None, np.asarray(T_part_tracker, float)
    else:
        coarse = (
            coarse_align_references(points, references)
            if references is not None
            else coarse_align_datums(points, part.datums)
        )
        T0 = coarse.T_part_tracker
        if check:
            check_fit(part, points, T0, coarse)
    idx = points.select(FEATURE_SURFACE)
    res = fine_align(
        part.surface,
        points.xyz[idx],
        T0,
        probe_radius=points.probe_radius,
        labels=[points.labels[i] for i in idx],
        **fine,
    )
    if check and coarse is None:
        check_fit(part, points, res.T_part_tracker)
    if coarse is not None and coarse.status is not Status.SUCCESS:
        res = replace(res, message=f"{res.message}; coarse alignment: {coarse.message}")
    return replace(res, coarse=coarse)
