"""Mirror compensation (the flank-milling paper's loop, its section 8).

The systematic error field e_s(u, v) (mm, + undercut) of a measured part says where the
surface came out: p_hat = S(u, v) + e_s n. Mirrored about the design surface it gives the
surface to aim for, p_m = S(u, v) - e_s n. The tool-axis surface is fitted to these mirror
points with the same minimax solver as the nominal path (:func:`compensate_path`), and
:func:`compensated_program` turns it into a robot program in the measured part's arm
configuration. Only the systematic field is mirrored, never the random residuals. Units
mm, part frame. The method and the experiments behind it: docs/methods/compensation.md.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from cam.envelope import interpolate_poses, swept_distance
from cam.part import Part
from cam.plan import ToolPath, plan_tool_path
from cam.toolpath import ToolPathWarning
from robotprog.cell import Cell
from robotprog.ik import PathIK
from robotprog.program import RobotProgram, program_like

__all__ = [
    "COMPENSATION_PATCHES",
    "FIT_WARN",
    "PAPER_RADIAL_DEPTH",
    "CompensatedPath",
    "CompensationWarning",
    "ModelCompensation",
    "along_rulings",
    "compensate_path",
    "compensate_with_response",
    "compensated_program",
    "envelope_offset",
    "mirror_points",
    "response_gain",
]

PAPER_RADIAL_DEPTH = (0.0, 0.5)
# mm: the compensation cuts of the paper (its Table 1)
FIT_WARN = 0.05  # mm: a compensated fit this far from a target is reported
# The compensation mirrors at most a 2 x 2-patch field: from the 175 probed points of the
# samples' plan a finer one mostly fits what does not repeat (docs/methods/compensation.md).
COMPENSATION_PATCHES = 4

Field = Callable[[np.ndarray, np.ndarray], np.ndarray]


class CompensationWarning(UserWarning):
    """A compensated path outside the range the method was shown to work in."""


def mirror_points(surface, field: Field, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mirror points (k, 3), mm, of the systematic field ``field`` (callable on (u, v),
    mm, + undercut) at the parameters u, v : (k,): S(u, v) - e_s(u, v) n(u, v)."""
    u, v = np.asarray(u, float), np.asarray(v, float)
    e = np.asarray(field(u, v), float)
    return surface.evaluate(u, v) - e[:, None] * surface.normals(u, v)


@dataclass(frozen=True, eq=False)
class CompensatedPath:
    """A compensated tool path.

    path : the fitted path (its envelope check is against the design surface, so it shows
    the deliberate offset -e_s); targets : (k, 3) the mirror points fitted; radial_depth :
    (n,) on the check grid, mm: the stock allowance less the envelope's offset, what the
    compensated cutter takes off a fresh blank; predicted : (n,) mm, the error expected
    after the recut if the systematic error repeats: e_s plus the change of the envelope
    against the path that was measured, inside the fitted region (NaN beyond it); warnings : why the
    result may not hold.
    """

    path: ToolPath
    targets: np.ndarray
    radial_depth: np.ndarray
    predicted: np.ndarray
    warnings: tuple[str, ...]

    def summary(self) -> dict:
        c = self.path.check
        return {
            "fit_status": self.path.fit.status,
            "fit_max_abs_mm": self.path.fit.objective,
            "envelope_offset_mm": {"min": c.min, "max": c.max},
            "radial_depth_mm": {
                "min": float(self.radial_depth.min()),
                "max": float(self.radial_depth.max()),
            },
            "predicted_after": {  # over the region the field was measured in
                "mean_abs_mm": float(np.nanmean(np.abs(self.predicted))),
                "max_abs_mm": float(np.nanmax(np.abs(self.predicted))),
            },
            "warnings": list(self.warnings),
        }


def envelope_offset(
    path: ToolPath, u: np.ndarray, v: np.ndarray, extend: float = 0.0
) -> np.ndarray:
    """Signed offset (k,) mm of the cutter envelope of ``path`` from the design surface at
    the parameters u, v : (k,), + where it leaves material (the envelope check's sign).
    ``extend`` (mm) lengthens the cutter at both ends: the offset of its cylindrical
    flank even where a point lies beyond the end face."""
    part = path.part
    R, L = part.tool.radius, part.tool.flute_length
    X = part.surface.evaluate(np.asarray(u, float), np.asarray(v, float))
    t, a = interpolate_poses(path.cl.tip, path.cl.axis, L, float(np.sqrt(8 * R * 1e-4)))
    return swept_distance(X, t - extend * a, a, R, L + 2 * extend)


def along_rulings(field: Field, u: np.ndarray, v: np.ndarray, span, samples: int = 9):
    """(k,) mm: the straight-line part along the rulings of ``field`` at (u, v) (k,): per u,
    the least-squares line in v through the field at ``samples`` points of ``span``
    (v0, v1), evaluated at v (continued as a line beyond the span). A straight flank cutter
    moves its contact with a ruling by an offset and a tilt, nothing more."""
    u, v = np.asarray(u, float), np.asarray(v, float)
    vs = np.linspace(span[0], span[1], samples)
    F = np.asarray(field(np.repeat(u, samples), np.tile(vs, u.size)), float).reshape(-1, samples)
    A = np.column_stack([np.ones(samples), vs - vs.mean()])
    coef = np.linalg.lstsq(A, F.T, rcond=None)[0]  # (2, k)
    return coef[0] + coef[1] * (v - vs.mean())


def compensate_path(
    part: Part,
    field: Field,
    previous: ToolPath | None = None,
    *,
    grid: tuple[int, int] = (40, 10),
    check_grid: tuple[int, int] = (40, 8),
    region: tuple[tuple[float, float], tuple[float, float]] | None = None,
    depth_range: tuple[float, float] = PAPER_RADIAL_DEPTH,
    fit_tol: float = 1e-3,
) -> CompensatedPath:
    """Move the envelope of ``previous`` (the path that was cut and measured; default the
    nominal path, planned here) by -``field`` (that cut's systematic error, callable on
    (u, v), mm) on a ``grid`` of the design surface (40 x 10, twice the paper's 20 x 10
    along the cut). ``fit_tol`` (mm) stops the minimax fit once every target is that close.
    ``region`` ((u0, u1), (v0, v1)) is where
    the field was measured (default: the whole domain); beyond it the field is held at
    its value on the region's edge along the cut rather than extrapolated. Along each
    ruling only the field's straight-line part is mirrored (:func:`along_rulings`), the
    part a straight cutter can follow; ``predicted`` keeps the rest.

    The targets are the envelope points of ``previous`` moved by the mirrored field,
    S + (c - e_s) n with c the envelope's offset from S; the minimax fit starts from the
    axis surface of ``previous`` and keeps its entry and exit, so a second compensation
    corrects the first one's fit error instead of adding its own. Warns
    (:class:`CompensationWarning`) when the
    compensated radial depth leaves ``depth_range`` (the paper's 0 to 0.5 mm) or the fit
    does not converge."""
    (du0, du1), (dv0, dv1) = part.surface.domain
    (u0, u1), (v0, v1) = part.surface.domain if region is None else region
    U, V = np.meshgrid(
        np.linspace(du0, du1, grid[0]), np.linspace(dv0, dv1, grid[1]), indexing="ij"
    )
    U, V = U.ravel(), V.ravel()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ToolPathWarning)
        if previous is None:
            previous = plan_tool_path(part, grid=grid, check_grid=check_grid)
        # The flank's offset, also where a design point lies beyond the cutter's end face
        # (the end edge's distance steps along the tip curve: docs/methods/compensation.md).
        c = envelope_offset(previous, U, V, extend=part.tool.radius)

        # Beyond the region the field is held at its edge value along the cut: targets
        # over the whole surface keep the axis curves from drifting where nothing was
        # measured. Along each ruling only its straight-line part is mirrored.
        e_line = along_rulings(field, np.clip(U, u0, u1), V, (v0, v1))
        span = (V >= v0) & (V <= v1)
        bent = np.asarray(field(np.clip(U, u0, u1)[span], V[span]), float) - e_line[span]

        def moved(u, v):
            return e_line - c

        targets = mirror_points(part.surface, moved, U, V)
        path = plan_tool_path(
            part,
            grid=grid,
            check_grid=check_grid,
            targets=targets,
            initial_axis=previous.fit.axis,
            leads_of=previous.cl,
            tol=fit_tol,
        )
    found = [str(w.message) for w in caught if issubclass(w.category, ToolPathWarning)]
    chk, prev = path.check, previous.check
    if chk.error.shape != prev.error.shape:
        raise ValueError("the previous path was checked on another grid")
    Uc, Vc = np.meshgrid(chk.u, chk.v, indexing="ij")
    e_s = np.asarray(field(Uc.ravel(), Vc.ravel()), float)
    inside = (Uc.ravel() >= u0) & (Uc.ravel() <= u1) & (Vc.ravel() >= v0) & (Vc.ravel() <= v1)
    # Beyond the region the field is not known, so nothing is predicted there.
    predicted = np.where(inside, e_s + (chk.error - prev.error), np.nan)
    radial = part.cutting.radial_depth - chk.error
    lo, hi = depth_range
    if radial.min() < lo - 1e-9 or radial.max() > hi + 1e-9:
        found.append(
            f"the compensated radial depth runs from {radial.min():.3f} to {radial.max():.3f} "
            f"mm, outside the {lo:g} to {hi:g} mm the paper compensated with"
        )
    if bent.size and np.abs(bent).max() > FIT_WARN:
        found.append(
            f"the measured field bends along the rulings by up to {np.abs(bent).max():.3f} mm "
            "beyond a straight line: a straight cutter cannot follow that part, it stays in "
            "the predicted error"
        )
    if path.fit.objective > FIT_WARN:
        # The fit's stall test calls a fit that stopped improving converged: say when the
        # envelope it stopped at is far from the targets.
        found.append(
            f"the compensated envelope misses its targets by up to {path.fit.objective:.3f} "
            "mm: a ruled envelope cannot follow this field"
        )
    for msg in found:
        warnings.warn(msg, CompensationWarning, stacklevel=2)
    return CompensatedPath(path, targets, radial, predicted, tuple(found))


Response = Callable[[ToolPath], Field]


@dataclass(frozen=True, eq=False)
class ModelCompensation:
    """A mirror compensation divided by a model's gain.

    compensated : the compensated path (its ``predicted``: the error expected after the
    recut, the measured field plus the gain times the envelope's change); gain : the
    model's change of machined error per change of envelope (1 where the cut only moves
    with the envelope, below 1 where cutting deeper deflects the tool more and gives part
    of the change back)."""

    compensated: CompensatedPath
    gain: float


def _moved(part: Part, previous: ToolPath, by: Field) -> ToolPath:
    """``previous`` with its envelope moved by -``by`` (a probe path: no warnings)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CompensationWarning)
        return compensate_path(part, by, previous).path


def response_gain(
    part: Part,
    previous: ToolPath,
    response: Response,
    measured: Field,
    *,
    probe: float = 0.1,
    grid: tuple[int, int] = (30, 8),
    region: tuple[tuple[float, float], tuple[float, float]] | None = None,
    gain_range: tuple[float, float] = (0.3, 1.2),
) -> float:
    """A model's change of machined error per change of envelope, about the cut that was
    measured. ``response(path)`` is the model's error field (callable on (u, v), mm) of the
    cut of ``path``; ``measured`` the measured error of the cut of ``previous``.

    The model does not know the robot's errors, so on ``previous`` it engages the blank
    elsewhere than the real cut did, and about a compensated path it may even cut air. So
    it is asked about a path that puts its own cut where the measured one came out: ``previous``
    moved by the measured error less the model's, e - M(previous). There the model's cut
    takes the real radial depth. Then that path is moved ``probe`` mm deeper everywhere,
    and the median over a ``grid`` over ``region`` of (change of the model's error) /
    (change of the envelope) is the gain, clipped to ``gain_range``; dexels the model
    left uncut, and points the probe moved less than half its size, are left out."""
    (u0, u1), (v0, v1) = part.surface.domain if region is None else region
    U, V = (
        a.ravel()
        for a in np.meshgrid(
            np.linspace(u0, u1, grid[0]), np.linspace(v0, v1, grid[1]), indexing="ij"
        )
    )
    m_prev = response(previous)

    def to_measured(u, v):  # the field that moves the model's cut onto the measured one
        uu, vv = np.clip(u, u0, u1), np.clip(v, v0, v1)
        return np.nan_to_num(np.asarray(m_prev(uu, vv), float) - measured(uu, vv))

    here = _moved(part, previous, to_measured)
    deeper = _moved(part, here, lambda u, _v: np.full(np.shape(u), probe))
    R = part.tool.radius
    dc = envelope_offset(deeper, U, V, extend=R) - envelope_offset(here, U, V, extend=R)
    dm = np.asarray(response(deeper)(U, V), float) - np.asarray(response(here)(U, V), float)
    ok = np.isfinite(dm) & (np.abs(dc) > probe / 2)
    if not ok.any():
        raise ValueError("the model's cut did not respond to the probe: no gain")
    return float(np.clip(np.median(dm[ok] / dc[ok]), *gain_range))


def compensate_with_response(
    part: Part,
    field: Field,
    previous: ToolPath,
    response: Response,
    *,
    region: tuple[tuple[float, float], tuple[float, float]] | None = None,
    **kw,
) -> ModelCompensation:
    """Mirror ``field`` (the measured systematic error of the cut of ``previous``) divided
    by the model's gain (:func:`response_gain`): the plain mirror assumes the error stays
    where it was when the envelope moves, but cutting deeper raises the force and the
    deflection. The measurement gives the error, the model only
    how the cut answers a change. ``kw`` go to :func:`compensate_path`."""
    g = response_gain(part, previous, response, field, region=region)

    def scaled(u, v):
        return np.asarray(field(u, v), float) / g

    comp = compensate_path(part, scaled, previous, region=region, **kw)
    chk, prev = comp.path.check, previous.check
    Uc, Vc = np.meshgrid(chk.u, chk.v, indexing="ij")
    e_s = np.asarray(field(Uc.ravel(), Vc.ravel()), float)
    # The error after the recut: what was measured plus the gain times the envelope's change.
    predicted = np.where(np.isfinite(comp.predicted), e_s + g * (chk.error - prev.error), np.nan)
    return ModelCompensation(replace(comp, predicted=predicted), g)


def compensated_program(
    part: Part,
    cell: Cell,
    field: Field,
    nominal: ToolPath,
    nominal_ik: PathIK,
    *,
    region: tuple[tuple[float, float], tuple[float, float]] | None = None,
    previous: ToolPath | None = None,
) -> tuple[CompensatedPath, RobotProgram, PathIK]:
    """(compensated path, its program, its IK): ``field`` (the measured systematic error,
    callable on (u, v), mm) mirrored on ``previous``, the path that was cut (default
    ``nominal``), over ``region`` (:func:`compensate_path`), and the compensated path's
    program with the arm as on ``nominal`` solved as ``nominal_ik``
    (:func:`robotprog.program.program_like`): the configuration the measured part was cut
    in. Raises :class:`robotprog.ik.IKError` or ``ValueError`` as the IK and the program
    do."""
    comp = compensate_path(part, field, nominal if previous is None else previous, region=region)
    program, path_ik = program_like(cell, comp.path.cl, nominal.cl, nominal_ik)
    return comp, program, path_ik
