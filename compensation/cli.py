"""The ``robomill`` command line.

Every command is a thin shell over library functions; bad input files end in one line
naming the file, line, field and problem, and exit status 2 (never a traceback).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import click
import numpy as np

from cam import atomic
from cam.errors import InputFileError
from cam.part import Part, load_part
from cam.plan import ToolPath, plan_tool_path, write_tool_path
from cam.ruled import RuledSurface, ruled_surface_facts
from cam.surface import surface_area, tessellate
from cam.toolpath import ToolPathError, ToolPathWarning
from compensation.cli_options import cell_option, out_option

__all__ = ["main", "part_report", "toolpath_report"]

SAMPLES = Path(__file__).resolve().parents[1] / "samples"
DEMO_PART = SAMPLES / "xiong2020-blade" / "part.toml"
DEMO_CELL = SAMPLES / "cells" / "kr210-flank.toml"
DEFAULT_WORLD = SAMPLES / "worlds" / "default.toml"
DEMO_MODEL = SAMPLES / "models" / "load-tested.toml"  # the demo loop's compensation model
# The demo's diagnosis: the nominal model's cell with one effect hidden from it.
DEMO_DIAGNOSIS_WORLD = DEFAULT_WORLD.with_name("one-hidden.toml")


def _version() -> str:
    try:
        return version("robomill")
    except PackageNotFoundError:  # running from a source tree without installing
        return "unknown"


def part_report(part: Part, out_dir: Path | None, chord_tol: float = 0.01) -> dict:
    """Geometry facts of a part (and, with ``out_dir``, its tessellated design surface as
    PLY and STL plus ``facts.json``). Returns the facts as a JSON-ready dict."""
    s = part.surface
    facts: dict = {"part": part.name, "file": str(part.path) if part.path else None}
    if isinstance(s, RuledSurface):
        facts["surface"] = {
            "type": "ruled",
            "degree": [s.p.degree, s.q.degree],
            "control_points": [s.p.n_ctrl, s.q.n_ctrl],
            "knot_spans": int(s.span_breaks_u.size - 1),
            **ruled_surface_facts(s).as_dict(),
        }
    else:
        (u0, u1), (v0, v1) = s.domain
        U, V = np.meshgrid(np.linspace(u0, u1, 101), np.linspace(v0, v1, 101))
        pts = s.evaluate(U.ravel(), V.ravel())
        facts["surface"] = {
            "type": "bspline",
            "degree": [s.degree_u, s.degree_v],
            "control_points": list(s.control_points.shape[:2]),
            "area_mm2": surface_area(s),
            "bbox_min_mm": pts.min(axis=0).tolist(),
            "bbox_max_mm": pts.max(axis=0).tolist(),
        }
    t, c = part.tool, part.cutting
    facts["tool"] = {
        "diameter_mm": t.diameter,
        "flutes": t.flutes,
        "flute_length_mm": t.flute_length,
        "stick_out_mm": t.stick_out,
    }
    facts["cutting"] = {
        "mode": c.mode,
        "radial_depth_mm": c.radial_depth,
        "spindle_speed_rpm": c.spindle_speed * 60 / (2 * np.pi),
        "feed_mm_per_min": c.feed * 60,
        "feed_per_tooth_mm": c.feed_per_tooth(t.flutes),
    }
    if out_dir is not None:
        tess = tessellate(s, chord_tol)
        target = out_dir / part.name
        ply = atomic.write_bytes(target / "surface.ply", tess.mesh.export(file_type="ply"))
        stl = atomic.write_bytes(target / "surface.stl", tess.mesh.export(file_type="stl"))
        facts["mesh"] = {
            "faces": len(tess.mesh.faces),
            "chord_tol_mm": chord_tol,
            "chord_error_mm": tess.chord_error,
            "area_mm2": float(tess.mesh.area),
            "files": [str(ply), str(stl)],
        }
        atomic.write_text(target / "facts.json", json.dumps(facts, indent=2) + "\n")
        facts["mesh"]["files"].append(str(target / "facts.json"))
    return facts


def _shown(path: str | None) -> str:
    """A path as the user would type it: relative to the working folder when inside it."""
    if path is None:
        return "-"
    rel = os.path.relpath(path)
    return path if rel.startswith("..") else rel


def _print_report(f: dict) -> None:
    s = f["surface"]
    echo = click.echo
    echo(f"{f['part']}  ({_shown(f['file'])})")
    if s["type"] == "ruled":
        echo(
            f"  surface         ruled, degree {s['degree'][0]}, "
            f"{s['control_points'][0]} + {s['control_points'][1]} control points, "
            f"{s['knot_spans']} knot span(s)"
        )
        echo(f"  area            {s['area_mm2']:.3f} mm^2")
        echo(f"  curve lengths   p {s['p_length_mm']:.3f} mm, q {s['q_length_mm']:.3f} mm")
        echo(
            f"  ruling length   {s['ruling_length_min_mm']:.3f} to "
            f"{s['ruling_length_max_mm']:.3f} mm (mean {s['ruling_length_mean_mm']:.3f})"
        )
        a, b = s["twist_at_ends_deg"]
        echo(
            f"  twist           max {s['twist_max_abs_deg']:.3f} deg along a ruling "
            f"(u = 0: {a:.3f}, u = 1: {b:.3f}); rate max "
            f"{s['twist_rate_max_deg_per_mm']:.4f} deg/mm; "
            f"{'developable' if s['developable'] else 'not developable'}"
        )
    else:
        echo(
            f"  surface         B-spline, degree {s['degree']}, "
            f"{s['control_points'][0]} x {s['control_points'][1]} control points"
        )
        echo(f"  area            {s['area_mm2']:.3f} mm^2")
    lo, hi = s["bbox_min_mm"], s["bbox_max_mm"]
    echo(
        "  bounding box    "
        + " to ".join("(" + ", ".join(f"{x:.3f}" for x in p) + ")" for p in (lo, hi))
        + " mm"
    )
    t, c = f["tool"], f["cutting"]
    echo(
        f"  tool            {t['diameter_mm']:g} mm flat-end mill, {t['flutes']} flutes, "
        f"flute length {t['flute_length_mm']:g} mm, stick-out {t['stick_out_mm']:g} mm"
    )
    echo(
        f"  cutting         {c['mode']} milling, radial depth {c['radial_depth_mm']:g} mm, "
        f"{c['spindle_speed_rpm']:g} rpm, {c['feed_mm_per_min']:g} mm/min, "
        f"{c['feed_per_tooth_mm']:.4f} mm/tooth"
    )
    if "mesh" in f:
        m = f["mesh"]
        echo(
            f"  mesh            {m['faces']} triangles, chord error {m['chord_error_mm']:.4f} mm "
            f"(tolerance {m['chord_tol_mm']:g}), area {m['area_mm2']:.3f} mm^2"
        )
        for path in m["files"]:
            echo(f"  wrote           {path}")


class _UserError(click.ClickException):
    """Bad input: one line on stderr, exit status 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"robomill: error: {self.message}", err=True)


class _Group(click.Group):
    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except InputFileError as exc:
            raise _UserError(str(exc)) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(_version(), "--version", prog_name="robomill")
def main() -> None:
    """robomill: robotic flank milling, CAM, metrology and error compensation in one loop."""


@main.command("part-info")
@click.argument("part", type=click.Path(dir_okay=False, path_type=Path))
@out_option(None, "Write surface.ply, surface.stl and facts.json to OUT/<part name>/.")
@click.option(
    "--chord-tol",
    type=click.FloatRange(min=1e-5, min_open=False),
    default=0.01,
    show_default=True,
    help="Largest distance (mm) of the mesh from the surface.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the facts as JSON.")
def part_info(part: Path, out_dir: Path | None, chord_tol: float, as_json: bool) -> None:
    """Check a part file and print its geometry facts (area, rulings, twist)."""
    facts = part_report(load_part(part), out_dir, chord_tol)
    if as_json:
        click.echo(json.dumps(facts, indent=2))
    else:
        _print_report(facts)


def _grid(ctx, param, value: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in value.lower().split("x"))
        if a < 2 or b < 2:
            raise ValueError
    except ValueError:
        raise click.BadParameter(
            f"expected N_UxN_V with both at least 2, e.g. 20x10; got {value!r}"
        ) from None
    return a, b


def _um(mm: float | None, digits: int) -> str:
    return "n/a" if mm is None else f"{mm * 1000:.{digits}f}"


def toolpath_report(tp: ToolPath, files: list[Path]) -> None:
    """Print what a planned tool path achieved."""
    s = tp.summary()
    f, c0, c, cl = s["fit"], s["envelope_check_initial"], s["envelope_check"], s["cl"]
    echo = click.echo
    echo(
        f"tool path of {tp.part.name}: {cl['cutting_poses']} cutting poses, "
        f"{cl['path_length_mm']:.1f} mm, {cl['cycle_time_s']:.1f} s at the feed "
        f"({s['milling']} milling)"
    )
    echo(
        f"  fit              {f['status']} after {f['iterations']} LP steps ({f['message']}); "
        f"max |d - R| at {f['targets']} targets {_um(f['initial_max_abs_mm'], 2)} -> "
        f"{_um(f['final_max_abs_mm'], 3)} um"
    )
    for label, chk in (("initial path", c0), ("optimised path", c)):
        echo(
            f"  {label:16s} envelope error on {chk['grid'][0]} x {chk['grid'][1]} check "
            f"points: max {chk['max_mm'] * 1000:+.2f} um, min {chk['min_mm'] * 1000:+.2f} um, "
            f"RMS {chk['rms_mm'] * 1000:.2f} um"
        )
    sec = s["seconds"]
    echo(
        f"  time             fit {sec['fit']:.2f} s, CL {sec['cl']:.2f} s, "
        f"check {sec['check']:.2f} s"
    )
    for w in tp.warnings:
        echo(f"  warning          {w}")
    for p in files:
        echo(f"  wrote            {p}")


def _plan_quietly(part: Part, **kw) -> ToolPath:
    """Plan; warnings go into the report, a design no path can follow into one error line
    naming the part file."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ToolPathWarning)
        try:
            return plan_tool_path(part, **kw)
        except ToolPathError as exc:
            raise InputFileError(part.path or part.name, "surface", str(exc)) from None


@main.command()
@click.argument("part", type=click.Path(dir_okay=False, path_type=Path))
@out_option(Path("out"), "Files go to OUT/<part name>/.")
@click.option(
    "--grid",
    callback=_grid,
    default="20x10",
    show_default=True,
    help="Fit targets: a N_U x N_V grid on the design surface.",
)
@click.option(
    "--check-grid",
    callback=_grid,
    default="200x30",
    show_default=True,
    help="Independent envelope check grid.",
)
@click.option(
    "--chord-tol",
    type=click.FloatRange(min=1e-6),
    default=1e-3,
    show_default=True,
    help="Chordal tolerance of the cutter locations, mm.",
)
@click.option(
    "--overrun",
    type=click.FloatRange(min=0.0),
    default=0.1,
    show_default=True,
    help="How far the cutter's end face passes below the design's tip edge, mm.",
)
@click.option(
    "--tol",
    type=click.FloatRange(min=0.0),
    default=1e-4,
    show_default=True,
    help="Stop the fit once max |d - R| is below this, mm.",
)
@click.option(
    "--max-iter",
    type=click.IntRange(min=1),
    default=200,
    show_default=True,
    help="Most LP steps of the fit.",
)
def toolpath(part: Path, out_dir: Path, grid, check_grid, chord_tol, overrun, tol, max_iter):
    """Plan the flank-milling tool path of a part and check its envelope independently."""
    p = load_part(part)
    tp = _plan_quietly(
        p,
        grid=grid,
        check_grid=check_grid,
        chord_tol=chord_tol,
        overrun=overrun,
        tol=tol,
        max_iter=max_iter,
    )
    toolpath_report(tp, write_tool_path(tp, out_dir / p.name))


def _formats(ctx, param, value: str) -> tuple[str, ...]:
    out = tuple(x.strip().lower() for x in value.split(",") if x.strip())
    bad = [x for x in out if x not in ("csv", "krl", "rapid")]
    if bad or not out:
        raise click.BadParameter(f"choose from csv, krl, rapid (comma separated); got {value!r}")
    return out


@main.command()
@click.argument("part", type=click.Path(dir_okay=False, path_type=Path))
@cell_option
@click.option(
    "--toolpath",
    "cl_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="CL file to use (default: plan the nominal path now).",
)
@out_option(Path("out"), "Files go to OUT/<part name>/.")
@click.option(
    "--format",
    "formats",
    callback=_formats,
    default="csv,krl,rapid",
    show_default=True,
    help="Program formats, comma separated.",
)
@click.option(
    "--objective",
    type=click.Choice(["clearance", "stiffness"]),
    default="clearance",
    show_default=True,
    help="How the free rotation about the tool axis is chosen.",
)
@click.option(
    "--chunk",
    type=click.IntRange(min=1),
    default=2000,
    show_default=True,
    help="Most points per KRL/RAPID subprogram (controller memory).",
)
def program(part, cell_file, cl_file, out_dir, formats, objective, chunk):
    """Turn a part's tool path into a robot program (IK, timing, exports, reachability)."""
    from cam.cl import read_cl

    p = load_part(part)
    cl = read_cl(cl_file) if cl_file is not None else _plan_quietly(p, check_grid=(40, 8)).cl
    _program(p, cell_file, cl, out_dir / p.name, formats, objective, chunk)


def _program(
    p: Part,
    cell_file: Path,
    cl,
    out: Path,
    formats=("csv", "krl", "rapid"),
    objective: str = "clearance",
    chunk: int = 2000,
) -> None:
    """IK, program, exports and report of a CL path; prints what it did."""
    from robotprog.cell import load_cell
    from robotprog.export import write_joint_csv, write_krl, write_rapid
    from robotprog.ik import IKError, solve_path
    from robotprog.program import build_program
    from robotprog.report import program_summary, write_program_report

    cell = load_cell(cell_file)
    normals = None
    if objective == "stiffness":
        from cam.distance import signed_distance

        normals = signed_distance(p.surface, cl.tip).normal
    try:
        sol = solve_path(cell, cl.tip, cl.axis, normals, objective=objective)
    except IKError as exc:
        raise InputFileError(cell_file, "", str(exc)) from None
    prog = build_program(cell, cl, sol)
    name = p.name.replace("-", "_")
    files = []
    if "csv" in formats:
        files.append(write_joint_csv(out / "joints.csv", prog))
    if "krl" in formats:
        files += write_krl(out / "krl", prog, name, chunk)
    if "rapid" in formats:
        files.append(write_rapid(out / "rapid" / f"{name}.mod", prog, name, chunk))
    files += write_program_report(out, prog, sol)
    s = program_summary(prog, sol)
    echo = click.echo
    echo(
        f"robot program of {p.name} on {s['robot']} ({s['cell']}): {s['samples']} "
        f"samples at {s['cycle_s'] * 1000:g} ms, {s['duration_s']:.2f} s"
    )
    echo(
        f"  IK              {s['cl_poses']} CL poses, FK error max "
        f"{s['ik_position_error_max_mm']:.1e} mm / {s['ik_rotation_error_max_rad']:.1e} rad, "
        f"joint-limit margin min {s['joint_limit_margin_min']:.2f}, condition max "
        f"{s['condition_number_max']:.1f}"
    )
    vr = max(s["limits"]["velocity_ratio"])
    echo(f"  joint speed     at most {100 * vr:.1f} % of a joint's limit")
    shown = [f for f in files if f.suffix != ".dat" and not re.search(r"_\d{3}\.src$", f.name)]
    for f in shown:
        echo(f"  wrote           {_shown(str(f))}")
    if len(shown) < len(files):
        echo(f"  (and {len(files) - len(shown)} more KRL files: data lists and subprograms)")


@main.command()
@click.argument("part", type=click.Path(dir_okay=False, path_type=Path))
@cell_option
@click.option(
    "--world",
    "world_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=DEFAULT_WORLD,
    show_default="samples/worlds/default.toml",
    help="World file (effects, seed, tracker, probing plan).",
)
@out_option(Path("out"), "Files go to OUT/<part name>/.")
def simulate(part, cell_file, world_file, out_dir):
    """Machine a part in a simulated world and measure it with the simulated tracker."""
    from compensation.world import load_world, write_simulation
    from compensation.world import simulate as run_world
    from robotprog.cell import load_cell
    from robotprog.ik import IKError

    p = load_part(part)
    cell = load_cell(cell_file)
    world = load_world(world_file, p)
    try:
        sim = run_world(p, cell, world)
    except IKError as exc:
        raise InputFileError(cell_file, "", str(exc)) from None
    except ValueError as exc:  # an effect that cannot act in this cell
        raise InputFileError(world_file, "", str(exc)) from None
    files = write_simulation(sim, out_dir / p.name)
    st = sim.error_stats()
    click.echo(
        f"simulated {p.name} in world {world.name} ({len(world.effects)} effects, "
        f"seed {world.seed}) on {cell.robot.name}"
    )
    click.echo(
        f"  machined error  mean |e| {st['mean_abs_mm'] * 1000:.1f} um, max |e| "
        f"{st['max_abs_mm'] * 1000:.1f} um, mean {st['mean_mm'] * 1000:+.1f} um "
        f"(+ undercut) over the probed region; {sim.cut.cut.mean():.1%} of the surface cut"
    )
    click.echo(
        f"  measured        {len(sim.points.labels)} points "
        f"({int(sim.outlier.sum())} gross outlier{'' if sim.outlier.sum() == 1 else 's'}), "
        "tracker frame"
    )
    for f in files:
        click.echo(f"  wrote           {_shown(str(f))}")


@main.command()
@click.argument("part", type=click.Path(dir_okay=False, path_type=Path))
@cell_option
@click.option(
    "--world",
    "world_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=DEFAULT_WORLD,
    show_default="samples/worlds/default.toml",
    help="World file of the simulated cell.",
)
@click.option("--iterations", type=click.IntRange(0, 10), default=3, show_default=True)
@click.option(
    "--floor-runs",
    type=click.IntRange(0, 20),
    default=4,
    show_default=True,
    help="Repeat cuts of the nominal program under other seeds: the non-repeatable floor "
    "and the cut's noise (0 or 1: neither).",
)
@click.option(
    "--ilc",
    type=click.Choice(["armside", "force", "norm-optimal", "els"]),
    default=None,
    help="Cut the nominal program's ILC-corrected version first (learned on the dynamic "
    "model, 3 iterations).",
)
@click.option(
    "--model",
    "model_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Model file (robomill-model): each compensation is divided by the model's gain, "
    "its change of error per change of the envelope (cutting deeper deflects more). "
    "Default: mirror the measured field as it is.",
)
@out_option(Path("out"), "Files go to OUT/<part name>/loop/.")
def loop(part, cell_file, world_file, iterations, floor_runs, ilc, model_file, out_dir):
    """Closed loop in simulation: cut, probe, align, decompose, compensate, cut again."""
    p = load_part(part)
    _run_loop(
        p,
        cell_file,
        world_file,
        iterations,
        floor_runs,
        out_dir / p.name / "loop",
        ilc=ilc,
        model_file=model_file,
    )


def _run_loop(
    p: Part, cell_file, world_file, iterations, floor_runs, out: Path, ilc=None, model_file=None
) -> None:
    """The closed loop of ``p``, its files in ``out`` and its table on the screen."""
    from compensation.loop import closed_loop, write_loop
    from compensation.model import load_model
    from compensation.world import load_world
    from robotprog.cell import load_cell
    from robotprog.ik import IKError

    cell = load_cell(cell_file)
    world = load_world(world_file, p)
    model = None if model_file is None else load_model(model_file)
    program_fn = None
    if ilc is not None:
        from compensation.ilc_run import corrected_program

        def program_fn(prog):
            return corrected_program(p, prog, world, ilc)

    with click.progressbar(length=iterations + 2, label="closed loop") as bar:

        def progress(msg):
            if "cut and probe" in msg or msg == "non-repeatable floor":
                bar.update(1)

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                res = closed_loop(
                    p,
                    cell,
                    world,
                    iterations,
                    floor_runs=floor_runs,
                    progress=progress,
                    program_fn=program_fn,
                    model=model,
                )
            except IKError as exc:
                raise InputFileError(cell_file, "", str(exc)) from None
            except ValueError as exc:  # an effect that cannot act, a model without a gain
                raise InputFileError(model_file or world_file, "", str(exc)) from None
    files = write_loop(res, out)
    how = "" if model is None else f", compensation scaled by model {model.name}"
    click.echo(f"closed loop on {p.name} in world {world.name} ({cell.robot.name}){how}")
    click.echo(
        "  it  mean|e| um  max|e| um  RMS um  measured mean um  Moran Z  frame out  rigid z  "
        "patches"
    )
    first = res.iterations[0]
    for it in res.iterations:
        click.echo(
            f"  {it.index:2d}  {it.mean_abs * 1000:10.1f}  {it.max_abs * 1000:9.1f}  "
            f"{it.rms * 1000:6.1f}  {it.measured_mean_abs * 1000:16.1f}  {it.moran_z:7.2f}  "
            f"{it.moran_z_frame:9.2f}  {it.rigid_z:7.2f}  {it.patches:7d}"
        )
    if model is not None:
        gains = ", ".join(f"{it.model_gain:.3f}" for it in res.iterations[:-1])
        click.echo(f"  model gain (error change per envelope change) by iteration: {gains}")
    last = res.iterations[-1]
    click.echo(
        f"  mean |e| {(1 - last.mean_abs / first.mean_abs):.1%} lower, max |e| "
        f"{(1 - last.max_abs / first.max_abs):.1%} lower; non-repeatable floor "
        f"{res.floor * 1000:.1f} um"
    )
    fp = res.floor_parts
    if fp.get("shared_sigma_mm") is not None:
        click.echo(
            "  noise shared along the rulings (cut at one instant) "
            f"{fp['shared_sigma_mm'] * 1000:.1f} um, correlation time "
            f"{fp['shared_corr_time_s']:.2f} s (the floor's repeat cuts)"
        )
        if not fp.get("shared_converged", True):
            click.echo(f"  note: that fit did not converge ({fp.get('shared_message')})")
    if fp.get("repeat_scale_dof"):
        click.echo(
            f"  noise of the frame-free tests and the filter x {fp['repeat_scale']:.2f} "
            f"(the floor's repeat cuts, {fp['repeat_scale_dof']} dof)"
        )
    for msg in sorted({str(w.message) for w in caught if "radial depth" in str(w.message)})[:1]:
        click.echo(f"  note: {msg}")
    if last.warnings and "loop stops" in last.warnings[-1]:
        click.echo(f"  note: after iteration {last.index} {last.warnings[-1]}")
    for f in files:
        click.echo(f"  wrote           {_shown(str(f))}")


@main.command()
@click.argument("inputs", nargs=-1, required=True, metavar="POINTS...")
@click.option(
    "--part",
    "part_file",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="Part file the points were measured on.",
)
@cell_option
@click.option(
    "--jobs", type=click.IntRange(1, 64), default=1, show_default=True, help="Worker processes."
)
@click.option("--force", is_flag=True, help="Redo inputs whose outputs are up to date.")
@out_option(Path("out/compensated"), "One folder per input, and summary.csv.")
def compensate(inputs, part_file, cell_file, jobs, force, out_dir):
    """Batch compensation: measured point files (files, folders, globs) to compensated
    robot programs."""
    from compensation.batch import expand_inputs, run_batch

    load_part(part_file)  # a bad part or cell file stops here, before any work
    from robotprog.cell import load_cell

    load_cell(cell_file)
    try:
        n = len(expand_inputs(inputs))
    except ValueError as exc:
        raise _UserError(str(exc)) from None
    with click.progressbar(length=n, label="compensating", show_pos=True) as bar:
        res = run_batch(
            inputs,
            part_file,
            cell_file,
            out_dir,
            jobs=jobs,
            force=force,
            progress=lambda row: bar.update(1),
        )
    counts: dict[str, int] = {}
    for r in res.rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    click.echo(
        f"compensated {n} input(s): " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
    )
    for r in res.rows:
        if r["status"] == "failed":
            click.echo(f"  failed  {_shown(r['input'])}: {r['reason']}")
    click.echo(f"  wrote   {_shown(str(res.summary))}")
    if res.failed:
        raise SystemExit(1)


@main.command("measure-report")
@click.argument("points_file", metavar="POINTS", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--part",
    "part_file",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="Part file the points were measured on.",
)
@click.option(
    "--frame",
    type=click.Choice(["datums", "fine"]),
    default="datums",
    show_default=True,
    help="Errors in the datum-plane frame (where the part was cut) or after a surface best fit.",
)
@click.option(
    "--columns",
    multiple=True,
    metavar="KEY=COLUMN",
    help="Column of a tracker export for x, y, z, label, feature or t (repeatable).",
)
@click.option("--units", type=click.Choice(["mm", "m", "in"]), help="Length unit of the file.")
@click.option("--probe-radius", type=float, help="Probe ball radius, mm (tracker exports).")
@click.option("--lock", default="", metavar="DOFS", help="Fine alignment: fixed DOFs, e.g. tz,rz.")
@click.option(
    "--reject",
    type=float,
    default=4.0,
    show_default=True,
    help="Gross outliers: random residuals beyond this many robust sigmas (0 keeps all).",
)
@click.option(
    "--tolerance",
    type=float,
    default=0.05,
    show_default=True,
    help="Tolerance band drawn on the plots, mm.",
)
@out_option(Path("out"), "Files go to OUT/<points file name>/.")
def measure_report(
    points_file, part_file, frame, columns, units, probe_radius, lock, reject, tolerance, out_dir
):
    """Align measured points to the part, split the error and write the inspection report."""
    from metrology.importers import load_points
    from metrology.report import measure, write_measure_report

    mapping = {}
    for item in columns:
        key, sep, col = item.partition("=")
        if not sep or not key or not col:
            raise _UserError(f"--columns {item!r}: write KEY=COLUMN, e.g. x='X [mm]'")
        mapping[key.strip()] = int(col) if col.strip().isdigit() else col.strip()
    part = load_part(part_file)
    points = load_points(
        points_file, columns=mapping or None, units=units, probe_radius=probe_radius
    )
    locks = tuple(x.strip() for x in lock.split(",") if x.strip())
    try:
        m = measure(part, points, frame=frame, reject=reject or None, lock=locks)
    except ValueError as exc:
        raise InputFileError(points_file, "", str(exc)) from None
    out = out_dir / points_file.stem
    files = write_measure_report(part, m, out, tolerance)
    s = m.summary()
    a, d, e = s["alignment"], m.decomposition, s["error"]
    click.echo(f"measured {part.name}: {len(m.labels)} surface points of {points_file.name}")
    if "coarse" in a:
        c = a["coarse"]
        click.echo(
            f"  datum planes    {c['status']}, plane RMS "
            + ", ".join(f"{p['name']} {p['rms_mm'] * 1000:.1f} um" for p in c["planes"])
        )
    click.echo(
        f"  fine alignment  {a['fine']['status']}, RMS {a['fine']['rms_mm'] * 1000:.1f} um"
        + (
            f", {a['fine_minus_datums']['translation_mm']:.3f} mm from the datum frame"
            if "fine_minus_datums" in a
            else ""
        )
    )
    click.echo(
        f"  error ({frame})  mean |e| {e['mean_abs_mm'] * 1000:.1f} um, max |e| "
        f"{e['max_abs_mm'] * 1000:.1f} um, mean {e['mean_mm'] * 1000:+.1f} um (+ undercut)"
    )
    last = d.history[-1]
    click.echo(
        f"  decomposition   {d.status}: {d.patches} patch(es) {d.interior_knots}, random "
        f"sigma {d.sigma * 1000:.1f} um, Moran Z corrected {last.corrected.z:+.2f} / plain "
        f"{last.plain.z:+.2f}"
    )
    if m.rejected:
        click.echo(f"  gross outliers  {', '.join(m.rejected)}")
    for f in files:
        click.echo(f"  wrote           {_shown(str(f))}")


@main.command()
@out_option(Path("out"), "Output folder.")
@click.option(
    "--part",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Part file (default: the bundled xiong2020-blade sample).",
)
def demo(out_dir: Path, part: Path | None) -> None:
    """Run robomill's main job on a bundled sample part: its geometry facts, its nominal
    flank-milling tool path with the independent envelope check, the robot program in the
    default cell, and the closed compensation loop in the default world."""
    part = part or DEMO_PART
    if not part.exists():
        raise InputFileError(
            part, "", "bundled sample not found (run from a source checkout or pass --part)"
        )
    p = load_part(part)
    _print_report(part_report(p, out_dir))
    click.echo("")
    tp = _plan_quietly(p)
    toolpath_report(tp, write_tool_path(tp, out_dir / p.name))
    click.echo("")
    _program(p, DEMO_CELL, tp.cl, out_dir / p.name)
    click.echo("")
    _run_loop(p, DEMO_CELL, DEFAULT_WORLD, 2, 4, out_dir / p.name / "loop", model_file=DEMO_MODEL)
    click.echo("")
    from compensation.diagnose_cli import demo_diagnosis

    demo_diagnosis(p, DEMO_CELL, DEMO_DIAGNOSIS_WORLD, out_dir / p.name / "diagnosis")


from web.cli import ui as _ui  # noqa: E402  (the browser UI lives in web/)

main.add_command(_ui)

from compensation.track_cli import track as _track  # noqa: E402

main.add_command(_track)


from compensation.ilc_cli import ilc as _ilc  # noqa: E402

main.add_command(_ilc)

from compensation.diagnose_cli import diagnose as _diagnose  # noqa: E402

main.add_command(_diagnose)
