"""Machining a part in a simulated world and measuring it: :func:`machine`,
:func:`simulate`, :class:`Simulation` and :func:`write_simulation`.

:func:`simulate` machines a fresh blank (tool path, IK, program, quasi-static execution,
N-buffer cut) and measures it with the world's tracker, giving what a real cell would give
(``points.csv``) and, separately, the truth. Units: mm, s; the points are in the tracker
frame. The method: docs/methods/worlds.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cam import atomic, se3
from cam.cutsim import CutResult, simulate_cut
from cam.errormap import draw_error_map, error_csv, error_mesh, png_bytes
from cam.part import Part
from compensation.sim.world import World, reseeded
from metrology.points import PointSet, write_points
from metrology.tracker import sampling_grid
from robotprog.cell import Cell
from robotprog.execution import Execution, History, execute
from robotprog.program import nominal_program

__all__ = ["Probing", "Simulation", "machine", "semi_finished", "simulate", "write_simulation"]


@dataclass(frozen=True, eq=False)
class Simulation:
    """Everything a simulated run produced: the execution, the machined error field, the
    measured points (tracker frame) and which of them are gross outliers."""

    execution: Execution
    cut: CutResult
    points: PointSet
    outlier: np.ndarray
    world: World
    part: Part

    @property
    def probed(self) -> np.ndarray:
        """(n,) dexels inside the probing plan's (u, v) range (the plan keeps 3 mm off the
        edges): where the error figures are taken, as the paper took them at its probed
        points. The edge rows see the cutter's corner, not its flank."""
        u, v = sampling_grid(self.part.surface, *self.world.plan)
        U, V = np.meshgrid(self.cut.u, self.cut.v, indexing="ij")
        U, V = U.ravel(), V.ravel()
        tol = 1e-9
        inside = (U >= u.min() - tol) & (U <= u.max() + tol)
        inside &= (V >= v.min() - tol) & (V <= v.max() + tol)
        return inside & self.cut.cut

    def error_stats(self) -> dict:
        """Machined error over the probed dexels, mm."""
        e = self.cut.error[self.probed]
        return {
            "mean_abs_mm": float(np.abs(e).mean()),
            "max_abs_mm": float(np.abs(e).max()),
            "mean_mm": float(e.mean()),
            "rms_mm": float(np.sqrt(np.mean(e**2))),
        }


def _datum_points(
    part: Part, n: int, phase: float = 0.0
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """n probing points per datum face, on an ellipse spread over the face (semi-axes 45 %
    of the stock box's extent across the face, about the face's centre), as an inspector
    probes a datum: far apart, so that the plane's orientation is well determined.
    ``phase``: where the ring starts, in steps of the ring (0.5: between the points of
    phase 0, for a second probing of the datums)."""
    feats, pts, nrm = [], [], []
    centre = (part.stock.min + part.stock.max) / 2
    half = (part.stock.max - part.stock.min) / 2
    for d in part.datums:
        a = np.cross(d.normal, [1.0, 0, 0] if abs(d.normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(d.normal, a)
        ha, hb = np.abs(a) @ half, np.abs(b) @ half  # the box's half-extent along a and b
        mid = centre + ((d.point - centre) @ d.normal) * d.normal  # the face's centre
        ang = 2 * np.pi * (np.arange(n) + phase) / n
        ring = mid + 0.45 * (ha * np.cos(ang)[:, None] * a + hb * np.sin(ang)[:, None] * b)
        feats += [f"datum_{d.name}"] * n
        pts.append(ring)
        nrm.append(np.tile(d.normal, (n, 1)))
    return feats, np.vstack(pts), np.vstack(nrm)


@dataclass(frozen=True)
class Probing:
    """What the tracker probes beyond the world's surface grid and datum rings:
    ``axis_lines`` lines of ``axis_points`` points each along the rulings (the tool axis)
    at evenly spread u, and the datums probed a second time at the end
    (``datums_again``, a ring between the first one's points)."""

    axis_lines: int = 0
    axis_points: int = 15
    datums_again: bool = False


def _axis_lines(part: Part, grid_u, grid_v, lines: int, points: int):
    """(u, v) (lines * points,) of lines along the rulings at ``lines`` evenly spread u
    inside the grid's u range, each over the grid's v range."""
    u = np.linspace(grid_u.min(), grid_u.max(), lines + 2)[1:-1]
    v = np.linspace(grid_v.min(), grid_v.max(), points)
    U, V = np.meshgrid(u, v, indexing="ij")
    return U.ravel(), V.ravel()


def machine(
    part: Part, program, effects, dexels, history: History | None = None, stock=None
) -> tuple[Execution, CutResult]:
    """Execute ``program`` under ``effects`` (after ``history``) and simulate the cut of a
    fresh blank on a ``dexels`` (n_u, n_v) grid, or with ``stock`` (an earlier cut on the
    same grid) the recut of the surface it left, in the same clamping: (execution, cut)."""
    if stock is not None and (stock.u.size, stock.v.size) != tuple(dexels):
        raise ValueError(
            f"a recut needs the earlier cut on the same dexel grid {tuple(dexels)}, "
            f"got {(stock.u.size, stock.v.size)}"
        )
    run = execute(program, part, effects, history=history, stock=stock)
    T = run.T_part_tool
    cut = simulate_cut(
        part.surface,
        T[:, :3, 3],
        -T[:, :3, 2],
        run.radius,
        part.tool.flute_length,
        grid=tuple(dexels),
        allowance=part.cutting.radial_depth if stock is None else stock.error,
    )
    return run, cut


def semi_finished(part: Part, cell: Cell, world: World, depth: float, seed: int | None = None):
    """The stock a finishing cut meets when the same arm semi-finished the blank (a
    :class:`cam.cutsim.CutResult` for ``simulate(..., stock=)``): a blank ``depth`` mm
    plus the part file's radial depth above the design, cut ``depth`` deep along the
    nominal path planned the radial depth out (for a cutter that much larger), under the
    world's effects (its noise from ``seed``, default the world's). What the arm's
    repeatable errors and its deflection leave in that pass, the finishing cut meets: its
    depth then is the part file's only where the semi-finishing pass cut true."""
    from cam.plan import plan_tool_path
    from robotprog.program import NOMINAL_CHECK_GRID, path_program

    a = part.cutting.radial_depth
    out = replace(part, tool=replace(part.tool, diameter=part.tool.diameter + 2 * a))
    program, _ = path_program(cell, plan_tool_path(out, check_grid=NOMINAL_CHECK_GRID).cl)
    blank = replace(part, cutting=replace(part.cutting, radial_depth=a + depth))
    w = world if seed is None else reseeded(world, seed)
    return machine(blank, program, [e.effect for e in w.effects], w.dexels)[1]


def simulate(
    part: Part,
    cell: Cell,
    world: World,
    program=None,
    seed: int | None = None,
    *,
    history: History | None = None,
    t0: float = 0.0,
    probing: Probing | None = None,
    stock: CutResult | None = None,
):
    """Machine a fresh blank of ``part`` in ``cell`` under ``world`` with ``program``
    (default: the nominal path's) and probe it. ``seed`` replaces the world's seed, so
    the same world machines another part: the repeatable effects stay, the noise changes.
    ``history``: what the cell did before (heat, the cutter's wear; default cold and new);
    ``t0``: the first probing's time stamp, s; ``probing``: lines along the rulings and a
    second probing of the datums beyond the world's plan; ``stock``: an earlier cut of
    this blank (its :attr:`Simulation.cut`), which this one recuts in the same clamping
    (the material that cut left is the allowance, per dexel and for the cutting force).
    Returns a :class:`Simulation`."""
    if seed is not None:
        world = reseeded(world, seed)
    if program is None:
        program = nominal_program(part, cell)
    probing = probing or Probing()
    effects = [w.effect for w in world.effects]
    run, cut = machine(part, program, effects, world.dexels, history, stock)
    # Contact points of the probing plan on the machined surface (the error field between
    # dexels is bilinear), and on the datum planes; world frame for the tracker.
    u, v = sampling_grid(part.surface, *world.plan)
    n_grid = len(u)
    if probing.axis_lines:
        lu, lv = _axis_lines(part, u, v, probing.axis_lines, probing.axis_points)
        u, v = np.concatenate([u, lu]), np.concatenate([v, lv])
    e = cut.error_at(np.column_stack([u, v]))
    n = part.surface.normals(u, v)
    contact = part.surface.evaluate(u, v) + e[:, None] * n
    feats_d, datum_pts, datum_n = _datum_points(part, world.datum_points)
    if probing.datums_again:
        f2, p2, n2 = _datum_points(part, world.datum_points, phase=0.5)
        feats_d, datum_pts, datum_n = (
            feats_d + f2,
            np.vstack([datum_pts, p2]),
            np.vstack([datum_n, n2]),
        )
    # A part machined on the robot is measured at the world origin, on a fixture.
    T_world_part = cell.T_part if cell.setup == "robot_holds_spindle" else np.eye(4)
    R = T_world_part[:3, :3]
    all_p = se3.apply(T_world_part, np.vstack([contact, datum_pts]))
    all_n = np.vstack([n, datum_n]) @ R.T
    rng = np.random.default_rng(world.seed)
    probe = world.tracker.probe(all_p, all_n, rng, t0)
    labels = [f"S{i + 1:03d}" for i in range(n_grid)]
    per_line = probing.axis_points
    labels += [f"L{i // per_line + 1:02d}{i % per_line + 1:03d}" for i in range(len(u) - n_grid)]
    counters: dict[str, int] = {}
    for f in feats_d:  # A001, A002, ..., B001, ...
        counters[f] = counters.get(f, 0) + 1
        labels.append(f"{f.removeprefix('datum_')}{counters[f]:03d}")
    points = PointSet(
        tuple(labels),
        ("surface",) * len(u) + tuple(feats_d),
        probe.measured,
        probe.t,
        "tracker",
        world.tracker.probe_radius,
    )
    return Simulation(run, cut, points, probe.outlier, world, part)


def _error_png(sim: Simulation) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = sim.cut
    fig, ax = plt.subplots(figsize=(9, 3.8))
    draw_error_map(
        fig,
        ax,
        c.u,
        c.v,
        c.error,
        "machined error",
        f"{sim.part.name} in world {sim.world.name}: mean |e| "
        f"{np.abs(c.error).mean() * 1000:.1f} um, max |e| "
        f"{np.abs(c.error).max() * 1000:.1f} um",
    )
    fig.tight_layout()
    return png_bytes(fig)


def write_simulation(sim: Simulation, out_dir: str | Path) -> list[Path]:
    """points.csv (what a tracker gives), machined_error.{csv,ply,png}, and truth.json."""
    out = Path(out_dir)
    c = sim.cut
    mesh = error_mesh(c.u.size, c.v.size, c.machined_points, c.error)
    truth = {
        "world": sim.world.name,
        "seed": sim.world.seed,
        "effects": [
            {
                "type": type(w.effect).__name__,
                "hidden": w.hidden,
                "parameters": dict(zip(w.effect.names, w.effect.theta.tolist(), strict=True)),
            }
            for w in sim.world.effects
        ],
        "T_world_tracker": sim.world.tracker.T_world_tracker.tolist(),
        "machined_error": {  # over the probed region (Simulation.probed)
            **sim.error_stats(),
            "cut_fraction": float(c.cut.mean()),
        },
        "outliers": [lab for lab, o in zip(sim.points.labels, sim.outlier, strict=True) if o],
        "execution": {"iterations": sim.execution.iterations, "converged": sim.execution.converged},
    }
    return [
        write_points(out / "points.csv", sim.points),
        atomic.write_text(out / "machined_error.csv", error_csv(c.u, c.v, c.points, c.error)),
        atomic.write_bytes(out / "machined_error.ply", mesh.export(file_type="ply")),
        atomic.write_bytes(out / "machined_error.png", _error_png(sim)),
        atomic.write_text(out / "truth.json", json.dumps(truth, indent=2) + "\n"),
    ]
