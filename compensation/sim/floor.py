"""The non-repeatable floor: what no compensation from one measured part can remove,
from repeat cuts of one program in a world.

- the machining noise: the spread of every dexel about its mean over K repeat cuts,
  scaled by sqrt(K / (K - 1)), gives its RMS;
- the measured frame's error: the rigid-motion part of measured minus true error over the
  same parts, less what the probing noise alone puts into six fitted coordinates, gives
  its RMS at the surface;
- the measurement noise carried into the compensation: a field of p coefficients fitted to
  n points with random sigma s has an RMS error of about s sqrt(p / n).

floor (mean |e|) = sqrt(2 / pi) sqrt(rms_machining^2 + rms_frame^2 + s^2 p / n), the mean
absolute value of a normal error of that RMS. Units mm; part frame. The figures on the
samples: docs/methods/closed-loop.md.
"""

from __future__ import annotations

import numpy as np

from cam.part import Part
from compensation.mirror import COMPENSATION_PATCHES
from compensation.sim.cut import Simulation, simulate
from compensation.sim.world import World
from metrology.report import Measurement, measure
from robotprog.cell import Cell

__all__ = ["floor_of", "frame_error_field", "non_repeatable_floor", "repeat_cuts"]


def frame_error_field(part: Part, m: Measurement, truth: np.ndarray) -> np.ndarray:
    """(k,) mm at the k valid points: the part of the measurement error (measured minus
    true error, ``truth`` (n,) at all points) that a rigid error of the measured frame
    explains, its least-squares projection on the six rigid-motion signatures
    n . (v + w x c) = n . v + (c x n) . w of the ball centres c (part frame)."""
    ok = m.valid
    c = m.centres[ok]
    n = part.surface.normals(m.u[ok], m.v[ok])
    X = np.column_stack([n, np.cross(c, n)])
    coef, *_ = np.linalg.lstsq(X, m.error[ok] - truth[ok], rcond=None)
    return X @ coef


def non_repeatable_floor(
    part: Part, cell: Cell, world: World, program, runs: int = 4, seed: int = 10_000
) -> tuple[float, float]:
    """(machining RMS, frame RMS), mm, from ``program`` cut and measured under ``runs``
    seeds, over the probed dexels and points:

    - the machining noise: the spread of each dexel about its mean (scaled to an unbiased
      estimate);
    - the measured frame's error: the rigid-motion part of measured minus true error at
      the measured points (:func:`frame_error_field`), less what the probing noise alone
      puts into six fitted coordinates (sigma^2 6 / k). A compensation mirrors it with the
      field, since it is smooth, but it changes with every measured part.
    """
    return floor_of(part, repeat_cuts(part, cell, world, program, runs, seed))


def repeat_cuts(
    part: Part, cell: Cell, world: World, program, runs: int, seed: int, stock=None
) -> list[tuple[Simulation, Measurement]]:
    """[(simulation, measurement)] of ``program`` cut under the ``runs`` seeds from
    ``seed`` on, each measured with at most :data:`COMPENSATION_PATCHES` patches; each
    blank from ``stock`` (:func:`compensation.sim.cut.simulate`) when given."""
    out = []
    for k in range(runs):
        sim = simulate(part, cell, world, program, seed=seed + k, stock=stock)
        out.append((sim, measure(part, sim.points, max_patches=COMPENSATION_PATCHES)))
    return out


def floor_of(part: Part, cuts) -> tuple[float, float]:
    """(machining RMS, frame RMS), mm, of repeat ``cuts`` (:func:`repeat_cuts`), as
    :func:`non_repeatable_floor` states them."""
    errs, cut, frame = [], None, []
    for sim, m in cuts:
        errs.append(sim.cut.error)
        cut = sim.probed if cut is None else cut & sim.probed
        truth = sim.cut.error_at(np.column_stack([m.u, m.v]))
        f = frame_error_field(part, m, truth)
        noise = m.decomposition.sigma**2 * 6 / f.size
        frame.append(max(float(np.mean(f**2)) - noise, 0.0))
    runs = len(cuts)
    E = np.array(errs)[:, cut]
    d = (E - E.mean(axis=0)) * np.sqrt(runs / (runs - 1))
    return float(np.sqrt(np.mean(d**2))), float(np.sqrt(np.mean(frame)))
