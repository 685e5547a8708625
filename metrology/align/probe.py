"""Probe-radius compensation: the surface error a ball centre sees, and its contact point.

The tracker reports the centre c of the probe's ball (radius r), which touches the surface
on its outward side: c = p + r n. So a centre's distance to the design surface is
d(c, S) = e + r for a surface error e. Units: mm, part frame.
"""

from __future__ import annotations

import numpy as np

from cam.distance import FootPoints, signed_distance
from cam.surface import Surface

__all__ = ["compensate_probe", "surface_residuals"]


def surface_residuals(
    surface: Surface, centres: np.ndarray, probe_radius: float, fp: FootPoints | None = None
) -> np.ndarray:
    """(n,) d(c, S) - r, mm: the surface error seen by each ball centre ``centres`` : (n, 3)
    (part frame, mm); NaN where no signed distance is defined (foot point held by an edge
    or not converged). ``fp``: the centres' foot points, if already computed."""
    fp = signed_distance(surface, centres) if fp is None else fp
    return np.where(fp.valid, fp.signed - probe_radius, np.nan)


def compensate_probe(
    surface: Surface, centres: np.ndarray, probe_radius: float, fp: FootPoints | None = None
) -> np.ndarray:
    """(n, 3) contact points c - r n, mm, part frame: each ball centre ``centres`` : (n, 3)
    moved back by the probe radius along the outward normal at its foot point; NaN rows
    where the foot point is not valid. The contact point lies at distance d(c, S) - r from
    the surface, along the same normal."""
    fp = signed_distance(surface, centres) if fp is None else fp
    contact = fp.points - probe_radius * fp.normal
    return np.where(fp.valid[:, None], contact, np.nan)
