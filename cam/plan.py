"""Plan a flank-milling tool path for a part and write its files.

:func:`plan_tool_path` chains the stages: design checks, initial offset path, minimax fit of
the tool-axis surface, cutter locations, and the independent envelope check of both the
initial and the optimised path. :func:`write_tool_path` writes the CL file, the axis
surface, the error map (CSV, coloured PLY, PNG) and a JSON summary, each atomically.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from cam import atomic
from cam.cl import CutterLocations, cutter_locations, write_cl
from cam.envelope import EnvelopeCheck, envelope_check
from cam.errormap import draw_error_map, error_csv, error_mesh, png_bytes
from cam.memo import memoized
from cam.part import Part, dump_surface
from cam.ruled import RuledSurface
from cam.toolpath import (
    AxisFit,
    ToolPathError,
    ToolPathWarning,
    check_design,
    design_grid,
    fit_tool_axis_surface,
    initial_axis_surface,
    tip_and_top,
)

__all__ = ["ToolPath", "plan_tool_path", "write_tool_path"]


@dataclass(frozen=True, eq=False)
class ToolPath:
    """A planned path: the fit, its CL poses, and the envelope checks (mm, s)."""

    part: Part
    initial_axis: RuledSurface
    fit: AxisFit
    cl: CutterLocations
    check: EnvelopeCheck
    initial_check: EnvelopeCheck
    warnings: tuple[str, ...]
    seconds: dict

    def summary(self) -> dict:
        """JSON-ready figures (non-finite numbers become null)."""
        return _finite(self._summary())

    def _summary(self) -> dict:
        f, cl = self.fit, self.cl
        return {
            "part": self.part.name,
            "tool_radius_mm": self.part.tool.radius,
            "flute_length_mm": self.part.tool.flute_length,
            "milling": self.part.cutting.mode,
            "fit": {
                "status": f.status,
                "message": f.message,
                "iterations": len(f.history),
                "targets": int(f.residuals.size),
                "initial_max_abs_mm": f.initial_objective,
                "final_max_abs_mm": f.objective,
            },
            "envelope_check_initial": self.initial_check.summary(),
            "envelope_check": self.check.summary(),
            "cl": {
                "poses": len(cl),
                "cutting_poses": int(cl.cutting.sum()),
                "path_length_mm": float(cl.s[-1]),
                "cycle_time_s": float(cl.t[-1]),
            },
            "warnings": list(self.warnings),
            "seconds": self.seconds,
        }


def _finite(x):
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _direction_reversed(axis: RuledSurface, design: RuledSurface, mode: str) -> bool:
    """Whether to cut from u = 1 to u = 0 so the milling is ``mode`` ("down" = climb) for a
    right-hand cutter turning clockwise seen from the spindle (M3): climb milling has the
    material on the right of the feed direction f seen from the spindle, (f x k) . m > 0."""
    (u0, u1), _ = axis.domain
    um = np.array([(u0 + u1) / 2])
    f = axis.p.evaluate(um, 1)[0]
    k = axis.q.evaluate(um)[0] - axis.p.evaluate(um)[0]
    m = -design.normals(um, np.array([0.5]))[0]
    climb_forward = np.dot(np.cross(f, k), m) > 0
    return climb_forward != (mode == "down")


def plan_tool_path(
    part: Part,
    *,
    grid: tuple[int, int] = (20, 10),
    check_grid: tuple[int, int] = (200, 30),
    chord_tol: float = 1e-3,
    overrun: float = 0.1,
    tol: float = 1e-4,
    max_iter: int = 200,
    degree: int | None = None,
    knots: np.ndarray | None = None,
    targets: np.ndarray | None = None,
    initial_axis: RuledSurface | None = None,
    leads_of: CutterLocations | None = None,
) -> ToolPath:
    """Flank-milling path of ``part`` (see the module docstring): nominal by default, or
    fitted to ``targets`` (k, 3) part-frame points instead of the design grid (mirror
    points, for a compensated path). The envelope checks are always against the design
    surface, so a compensated path shows the offset it deliberately makes. ``initial_axis``
    starts the fit from a given axis surface (the path that was cut, for an incremental
    compensation) instead of the design's offset rulings, and ``leads_of`` keeps the entry
    and exit of those CL poses (see :func:`cam.cl.cutter_locations`). The
    result is memoised (:mod:`cam.memo`) on what the path depends on (the surface, the
    tool, the cutting data and the options, not the part's name, datums or file): an
    equal part gives the path planned first, as this part's, its warnings
    (:class:`cam.toolpath.ToolPathWarning`) issued again."""
    options = {k: v for k, v in locals().items() if k != "part"}  # the keywords, in order
    if not isinstance(part.surface, RuledSurface):
        raise ToolPathError("flank-milling paths need a ruled design surface")
    tp = _plan_tool_path(part.surface, part.tool, part.cutting, **options)
    for msg in tp.warnings:
        warnings.warn(msg, ToolPathWarning, stacklevel=2)
    return replace(tp, part=part)


@memoized()
def _plan_tool_path(design, tool, cutting, **options) -> ToolPath:
    """The work of :func:`plan_tool_path` (its ``part`` None), its warnings left to it;
    ``options`` its keyword arguments."""
    o = SimpleNamespace(**options)
    R, L = tool.radius, tool.flute_length
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    found = check_design(design, R, L)
    initial = (
        initial_axis_surface(design, R, cutting.tip_curve, o.degree, o.knots)
        if o.initial_axis is None
        else o.initial_axis
    )
    points = design_grid(design, *o.grid) if o.targets is None else np.asarray(o.targets, float)
    fit = fit_tool_axis_surface(points, R, initial, tol=o.tol, max_iter=o.max_iter)
    times["fit"] = time.perf_counter() - t0
    if fit.status != "converged":
        found.append(f"the tool-axis fit did not converge: {fit.message}")
    tip_edge, _, _ = tip_and_top(design, cutting.tip_curve)
    reverse = _direction_reversed(fit.axis, design, cutting.mode)

    def path(axis):
        return cutter_locations(
            axis,
            tip_edge,
            R,
            cutting.feed,
            chord_tol=o.chord_tol,
            overrun=o.overrun,
            reverse=reverse,
            leads_of=o.leads_of,
        )

    t0 = time.perf_counter()
    cl = path(fit.axis)
    times["cl"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    check = envelope_check(cl.tip, cl.axis, design, R, L, o.check_grid)
    times["check"] = time.perf_counter() - t0
    cl0 = path(initial)
    check0 = envelope_check(cl0.tip, cl0.axis, design, R, L, o.check_grid)
    times = {k: round(v, 3) for k, v in times.items()}
    return ToolPath(None, initial, fit, cl, check, check0, tuple(found), times)


def _plot(tp: ToolPath) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chk = tp.check
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.2), width_ratios=[2.2, 1])
    draw_error_map(
        fig,
        ax,
        chk.u,
        chk.v,
        chk.error,
        "envelope error",
        f"{tp.part.name}: max {chk.max * 1000:.2f} um, min {chk.min * 1000:.2f} um, "
        f"RMS {chk.rms * 1000:.2f} um",
    )
    objs = tp.fit.accepted_objectives * 1000
    bx.semilogy(np.arange(objs.size), objs, "o-", ms=3)
    bx.set_xlabel("accepted step")
    bx.set_ylabel("max |d - R| at the targets (um)")
    bx.set_title("minimax fit")
    bx.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return png_bytes(fig)


def write_tool_path(tp: ToolPath, out_dir: str | Path) -> list[Path]:
    """Write cl.csv, axis_surface.toml, envelope_error.{csv,ply,png} and summary.json."""
    out = Path(out_dir)
    t = tp.part.tool
    files = [
        write_cl(
            out / "cl.csv",
            tp.cl,
            {
                "part": tp.part.name,
                "tool": f"flat_end_mill diameter={t.diameter:g} flutes={t.flutes} "
                f"flute_length={t.flute_length:g}",
                "milling": tp.part.cutting.mode,
            },
        ),
        atomic.write_text(
            out / "axis_surface.toml",
            dump_surface(
                tp.fit.axis,
                f"{tp.part.name}-tool-axis",
                "tool-axis trajectory surface: p = tool-tip curve a(u), q = top curve b(u)",
            ),
        ),
    ]
    chk = tp.check
    files.append(
        atomic.write_text(
            out / "envelope_error.csv", error_csv(chk.u, chk.v, chk.points, chk.error)
        )
    )
    mesh = error_mesh(chk.u.size, chk.v.size, chk.points, chk.error)
    files.append(atomic.write_bytes(out / "envelope_error.ply", mesh.export(file_type="ply")))
    files.append(atomic.write_bytes(out / "envelope_error.png", _plot(tp)))
    summary = tp.summary()
    summary["files"] = [str(p) for p in files] + [str(out / "summary.json")]
    files.append(atomic.write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n"))
    return files
