"""Alignment of measured points to the part: probe-radius compensation, coarse alignment
(datum planes or labelled reference points) and fine alignment (point to surface).

Frames and units. Measured points are ball centres in the tracker frame, mm. Every
alignment returns ``T_part_tracker`` (4, 4): it maps tracker coordinates to part (design)
coordinates, ``y = R x + t``.

Probe radius. The tracker reports the centre c of the probe's ball (radius r), which
touches the surface on its outward side: c = p + r n. So a centre's distance to the design
surface is d(c, S) = e + r for a surface error e, and fitting uses the residual
d(c, S) - r; :func:`compensate_probe` gives the contact points c - r n. Datum points are
ball centres too: the plane through them is the datum face moved by r along its outward
normal.

One module per step: :mod:`~metrology.align.coarse` (planes, datum frame, rigid fit of
reference points), :mod:`~metrology.align.probe` (probe-radius compensation),
:mod:`~metrology.align.fine` (point-to-surface least squares over SE(3), its twist
coordinates and covariance), :mod:`~metrology.align.fit` (does the measurement fit its
part: scale, datum angles, distances), :mod:`~metrology.align.pipeline` (coarse, the fit
check, then fine) and
:mod:`~metrology.align.status` (the outcome shared by all). The reasoning behind the
methods: ``docs/methods/alignment.md``.
"""

from metrology.align.coarse import (
    ROLES,
    CoarseAlignment,
    DatumFit,
    PlaneFit,
    coarse_align_datums,
    coarse_align_references,
    fit_plane,
    rigid_fit,
)
from metrology.align.fine import (
    DOF_NAMES,
    SUBSET_POINTS,
    AlignmentResult,
    fine_align,
    free_dofs,
    robust_sigma,
    spread_subset,
)
from metrology.align.fit import FitCheck, MisfitError, check_fit, check_scale, fit_threshold
from metrology.align.pipeline import align
from metrology.align.probe import compensate_probe, surface_residuals
from metrology.align.status import Status

__all__ = [
    "DOF_NAMES",
    "ROLES",
    "SUBSET_POINTS",
    "AlignmentResult",
    "CoarseAlignment",
    "DatumFit",
    "FitCheck",
    "MisfitError",
    "PlaneFit",
    "Status",
    "align",
    "check_fit",
    "check_scale",
    "coarse_align_datums",
    "coarse_align_references",
    "compensate_probe",
    "fine_align",
    "fit_plane",
    "fit_threshold",
    "free_dofs",
    "rigid_fit",
    "robust_sigma",
    "spread_subset",
    "surface_residuals",
]
