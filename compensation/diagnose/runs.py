"""The runs of a measurement as the diagnosis sees them: each run's observation (its valid
points aligned and decomposed, :func:`observe`), set-up (cell, program, history:
:class:`RunSetup`) and the stacking of several runs into one (:func:`stack_observations`),
with the per-run figures a joint diagnosis reports. Units mm, s; part frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from compensation.diagnose.contact import hint_key
from compensation.diagnose.noise import datum_frame_covariance
from metrology.align import spread_subset
from metrology.report import measure
from robotprog.program import nominal_program

__all__ = [
    "DIAGNOSE_POINTS",
    "Observation",
    "RunPoints",
    "RunSetup",
    "block_diag",
    "observe",
    "prepared_runs",
    "run_figures",
    "run_hint_key",
    "run_slices",
    "setups_of",
    "stack_observations",
]

# The most measured points a diagnosis compares models on: above it, a spread subset
# (:func:`metrology.align.spread_subset`, seeded). Every step after the measurement works on
# the points, some with (n, q) and (n, r) blocks per candidate; 20,000 evenly spread points
# already resolve the effects' signatures far below the floor, and a 1e6-point scan
# diagnosed whole needed 9.4 GB (docs/methods/diagnosis.md, "Large measurements").
DIAGNOSE_POINTS = 20_000


@dataclass(frozen=True, eq=False)
class Observation:
    """The valid measured points of a measurement ``m`` (a spread subset of
    :data:`DIAGNOSE_POINTS` of its ``n_valid`` when there are more): uv (n, 2); xyz (n, 3)
    aligned ball centres; y (n,) measured errors, mm; x_s, n_s (n, 3) their foot points and
    outward normals on the design surface; frame_rows (n, 6) [n, xyz x n]; frame_cov
    (6, 6) the datum frame's twist covariance (part frame: v mm, w rad)."""

    m: object
    uv: np.ndarray
    xyz: np.ndarray
    y: np.ndarray
    x_s: np.ndarray
    n_s: np.ndarray
    frame_rows: np.ndarray
    frame_cov: np.ndarray
    n_valid: int = 0


def observe(part, points, measurement, cache: dict) -> Observation:
    """The :class:`Observation` of ``points`` (aligned and decomposed unless a ready
    ``measurement`` is given); the datum frame's covariance is kept in ``cache``."""
    m = measurement if measurement is not None else measure(part, points)
    ok = np.flatnonzero(m.valid)
    n_valid = ok.size
    if n_valid > DIAGNOSE_POINTS:
        ok = ok[spread_subset(m.centres[ok], DIAGNOSE_POINTS)]
    uv = np.column_stack([m.u[ok], m.v[ok]])
    xyz, y = m.centres[ok], m.error[ok]
    x_s = part.surface.evaluate(uv[:, 0], uv[:, 1])
    n_s = part.surface.normals(uv[:, 0], uv[:, 1])
    frame_rows = np.hstack([n_s, np.cross(xyz, n_s)])
    fkey = ("datum frame", id(m))
    if fkey not in cache:
        cache[fkey] = (m, datum_frame_covariance(part, m.points, m.T_part_tracker))
    return Observation(m, uv, xyz, y, x_s, n_s, frame_rows, cache[fkey][1], n_valid)


@dataclass(frozen=True, eq=False)
class RunPoints:
    """One run of a measurement as the diagnosis sees it: its points (a PointSet), the
    cell it was cut in (None: the diagnosis's cell), its program (None: the part's nominal
    program in that cell), what the cell did before it (:class:`robotprog.execution.History`,
    None: cold, a new cutter), its label and a ready measurement of the points (None: align
    and decompose them). An arm run (the tracker's measurement of the arm): ``points`` a
    :class:`metrology.poses.PoseSet`, no program, ``t0`` the run's start on the poses'
    clock (their time stamps less t0 are the run's own time) and a ready measurement an
    :class:`~compensation.diagnose.arm.ArmMeasurement`."""

    points: object
    cell: object = None
    program: object = None
    history: object = None
    label: str = ""
    measurement: object = None
    t0: float = 0.0

    @property
    def arm(self) -> bool:
        """Whether this is a tracker measurement of the arm."""
        from metrology.poses import PoseSet

        return isinstance(self.points, PoseSet)


@dataclass(frozen=True, eq=False)
class RunSetup:
    """A run ready for the fit: its cell, program, history, observation and the cache key
    suffix of its generating samples (none for a single run, as before runs existed)."""

    cell: object
    program: object
    history: object
    obs: Observation
    label: str
    hint_extra: tuple = ()

    @property
    def arm(self) -> bool:
        """Whether the run is a tracker measurement of the arm (no program, no surface)."""
        return getattr(self.obs.m, "arm", False)


def run_hint_key(su: RunSetup) -> tuple:
    return (hint_key(su.obs.x_s), *su.hint_extra)


def block_diag(blocks) -> np.ndarray:
    """Dense block-diagonal matrix of 2-D blocks."""
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for blk in blocks:
        out[r : r + blk.shape[0], c : c + blk.shape[1]] = blk
        r, c = r + blk.shape[0], c + blk.shape[1]
    return out


def stack_observations(observations) -> Observation:
    """The observations of several runs as one: points one after another, each run's datum
    frame a block of its own (frame rows (n, 6 runs), covariance (6 runs, 6 runs)); ``m``
    is the first run's measurement. One observation is returned as it is."""
    obs = list(observations)
    if len(obs) == 1:
        return obs[0]
    cat = {
        k: np.concatenate([getattr(o, k) for o in obs]) for k in ("uv", "xyz", "y", "x_s", "n_s")
    }
    return Observation(
        obs[0].m,
        frame_rows=block_diag([o.frame_rows for o in obs]),
        frame_cov=block_diag([o.frame_cov for o in obs]),
        n_valid=sum(o.n_valid for o in obs),
        **cat,
    )


def run_slices(setups) -> list[slice]:
    ends = np.cumsum([su.obs.y.size for su in setups])
    return [slice(int(a), int(b)) for a, b in zip(np.r_[0, ends[:-1]], ends, strict=True)]


def _as_runs(points, program, measurement) -> list:
    """``points`` as a list of :class:`RunPoints`, the cuts first (an arm run's rows
    follow the surfaces', so the first run, whose surface the report maps, is a cut).
    ValueError without a cut."""
    if not isinstance(points, (list, tuple)):
        return [RunPoints(points, None, program, None, "", measurement)]
    runs = [r for r in points if not r.arm] + [r for r in points if r.arm]
    if runs and runs[0].arm:
        raise ValueError(
            "the diagnosis needs at least one cut: tracker measurements of the arm alone "
            "say nothing about the machined surface"
        )
    return runs


def _arm_measurement(part, cell, run):
    from compensation.diagnose.arm import register_arm

    if run.measurement is not None:
        return run.measurement
    return register_arm(cell, part.tool, run.points, run.history, run.t0)


def setups_of(part, cell, points, program, measurement, cache) -> list[RunSetup]:
    """The runs of ``points`` (a PointSet, or a sequence of :class:`RunPoints`) observed and
    with their programs (``program``, ``measurement``: of a single PointSet); the cuts
    first, then the arm runs."""
    from compensation.diagnose.arm import arm_observation

    points = _as_runs(points, program, measurement)
    single = len(points) == 1
    out = []
    for k, run in enumerate(points):
        cell_k = run.cell if run.cell is not None else cell
        label = run.label or f"run {k + 1}"
        if run.arm:
            am = _arm_measurement(part, cell_k, run)
            obs = arm_observation(am)
            out.append(RunSetup(cell_k, None, run.history, obs, label, ("arm", id(am))))
            continue
        prog = run.program if run.program is not None else nominal_program(part, cell_k)
        obs = observe(part, run.points, run.measurement, cache)
        extra = () if single else (id(prog), k)
        out.append(RunSetup(cell_k, prog, run.history, obs, label, extra))
    return out


def prepared_runs(part, cell, points, program=None, measurement=None) -> list[RunPoints]:
    """``points`` (a PointSet, or a sequence of :class:`RunPoints`) as runs with their
    programs and measurements made once, for several diagnoses of the same data."""
    from metrology.report import measure as measure_points

    out = []
    for run in _as_runs(points, program, measurement):
        cell_k = run.cell if run.cell is not None else cell
        if run.arm:
            out.append(replace(run, cell=cell_k, measurement=_arm_measurement(part, cell_k, run)))
            continue
        out.append(
            replace(
                run,
                cell=cell_k,
                program=run.program if run.program is not None else nominal_program(part, cell_k),
                measurement=run.measurement
                if run.measurement is not None
                else measure_points(part, run.points),
            )
        )
    return out


def run_figures(setups, resid, parts) -> tuple[dict, ...]:
    """Per run: its label, points, the residual's RMS (mm), its floor (mm) and its
    datum-frame offset z; an arm run (its points: coordinates, three a pose) its
    lack-of-fit z (``misfit_z``) in place of the offset."""
    out = []
    for su, sl, nz in zip(setups, run_slices(setups), parts, strict=True):
        r = resid[sl]
        row = {
            "label": su.label,
            "points": int(r.size),
            "rms_mm": float(np.sqrt(np.mean(r**2))),
            "floor_mm": float(nz.floor),
            "offset_z": float(nz.frame_z(r)),
        }
        if su.arm:
            row["kind"] = "arm"
            row["misfit_z"] = float(nz.misfit_z(r))
            row["registered"] = bool(su.obs.m.converged)
        out.append(row)
    return tuple(out)
