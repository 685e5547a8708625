"""``robomill part-info``, ``toolpath`` and ``program``: a part's geometry facts, its
flank-milling tool path and its robot program, and the reports they print."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import click
import numpy as np

from cam import atomic
from cam.errors import InputFileError
from cam.limits import BYTES_PER_CHECK_POINT, BYTES_PER_FIT_TARGET
from cam.part import Part, load_part
from cam.plan import ToolPath, plan_tool_path, write_tool_path
from cam.ruled import RuledSurface, ruled_surface_facts
from cam.surface import surface_area, tessellate
from cam.toolpath import ToolPathError, ToolPathWarning
from compensation.cli.base import shown
from compensation.cli.options import (
    FILE,
    Grid,
    Quantity,
    cell_option,
    out_option,
    part_argument,
    setting,
)
from robotprog.formats import PROGRAM_CHUNK, PROGRAM_FORMATS

__all__ = [
    "part_info",
    "part_report",
    "plan_quietly",
    "print_part_report",
    "program",
    "toolpath",
    "toolpath_report",
    "write_program",
]


def _surface_facts(s) -> dict:
    """The design surface's facts: type, degree, control points, area, bounding box (mm)."""
    if isinstance(s, RuledSurface):
        return {
            "type": "ruled",
            "degree": [s.p.degree, s.q.degree],
            "control_points": [s.p.n_ctrl, s.q.n_ctrl],
            "knot_spans": int(s.span_breaks_u.size - 1),
            **ruled_surface_facts(s).as_dict(),
        }
    (u0, u1), (v0, v1) = s.domain
    U, V = np.meshgrid(np.linspace(u0, u1, 101), np.linspace(v0, v1, 101))
    pts = s.evaluate(U.ravel(), V.ravel())
    return {
        "type": "bspline",
        "degree": [s.degree_u, s.degree_v],
        "control_points": list(s.control_points.shape[:2]),
        "area_mm2": surface_area(s),
        "bbox_min_mm": pts.min(axis=0).tolist(),
        "bbox_max_mm": pts.max(axis=0).tolist(),
    }


def part_report(part: Part, out_dir: Path | None, chord_tol: float = 0.01) -> dict:
    """Geometry facts of a part (and, with ``out_dir``, its tessellated design surface as
    PLY and STL plus ``facts.json``). Returns the facts as a JSON-ready dict."""
    s = part.surface
    facts: dict = {"part": part.name, "file": str(part.path) if part.path else None}
    facts["surface"] = _surface_facts(s)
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
        target = out_dir / part.file_name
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


def _print_surface(s: dict) -> None:
    echo = click.echo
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


def print_part_report(f: dict) -> None:
    """Print the facts of :func:`part_report`."""
    echo = click.echo
    echo(f"{f['part']}  ({shown(f['file'])})")
    _print_surface(f["surface"])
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


@click.command("part-info")
@part_argument
@out_option(None, "Write surface.ply, surface.stl and facts.json to OUT/<part name>/.")
@setting(
    "--chord-tol",
    type=Quantity("mm", 1e-5, 100.0),
    default=0.01,
    help="Largest distance (mm) of the mesh from the surface.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the facts as JSON.")
def part_info(part: Path, out_dir: Path | None, chord_tol: float, as_json: bool) -> None:
    """Check a part file and print its geometry facts (area, rulings, twist)."""
    facts = part_report(load_part(part), out_dir, chord_tol)
    if as_json:
        click.echo(json.dumps(facts, indent=2))
    else:
        print_part_report(facts)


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


def plan_quietly(part: Part, **kw) -> ToolPath:
    """Plan; warnings go into the report, a design no path can follow into one error line
    naming the part file."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ToolPathWarning)
        try:
            return plan_tool_path(part, **kw)
        except ToolPathError as exc:
            raise InputFileError(part.path or part.name, "surface", str(exc)) from None


@click.command()
@part_argument
@out_option(Path("out"), "Files go to OUT/<part name>/.")
@setting(
    "--grid",
    type=Grid(bytes_per_point=BYTES_PER_FIT_TARGET, what="grid of fit targets"),
    default="20x10",
    help="Fit targets: a N_U x N_V grid on the design surface.",
)
@setting(
    "--check-grid",
    type=Grid(example="200x30", bytes_per_point=BYTES_PER_CHECK_POINT, what="check grid"),
    default="200x30",
    help="Independent envelope check grid.",
)
@setting(
    "--chord-tol",
    type=Quantity("mm", 1e-6, 10.0),
    default=1e-3,
    help="Chordal tolerance of the cutter locations, mm.",
)
@setting(
    "--overrun",
    type=Quantity("mm", 0.0, 100.0),
    default=0.1,
    help="How far the cutter's end face passes below the design's tip edge, mm.",
)
@setting(
    "--tol",
    type=Quantity("mm", 0.0, 10.0),
    default=1e-4,
    help="Stop the fit once max |d - R| is below this, mm.",
)
@setting(
    "--max-iter",
    type=Quantity("LP steps", 1, 100_000, integer=True),
    default=200,
    help="Most LP steps of the fit.",
)
def toolpath(part: Path, out_dir: Path, grid, check_grid, chord_tol, overrun, tol, max_iter):
    """Plan the flank-milling tool path of a part and check its envelope independently."""
    p = load_part(part)
    tp = plan_quietly(
        p,
        grid=grid,
        check_grid=check_grid,
        chord_tol=chord_tol,
        overrun=overrun,
        tol=tol,
        max_iter=max_iter,
    )
    toolpath_report(tp, write_tool_path(tp, out_dir / p.file_name))


def _formats(ctx, param, value: str) -> tuple[str, ...]:
    out = tuple(x.strip().lower() for x in value.split(",") if x.strip())
    bad = [x for x in out if x not in PROGRAM_FORMATS]
    if bad or not out:
        raise click.BadParameter(f"choose from csv, krl, rapid (comma separated); got {value!r}")
    return out


@click.command()
@part_argument
@cell_option()
@click.option(
    "--toolpath",
    "cl_file",
    type=FILE,
    default=None,
    help="CL file to use (default: plan the nominal path now).",
)
@out_option(Path("out"), "Files go to OUT/<part name>/.")
@setting(
    "--format",
    "formats",
    callback=_formats,
    default=",".join(PROGRAM_FORMATS),
    help="Program formats, comma separated.",
)
@setting(
    "--objective",
    type=click.Choice(["clearance", "stiffness"]),
    default="clearance",
    help="How the free rotation about the tool axis is chosen.",
)
@setting(
    "--chunk",
    type=Quantity("points", 1, 10_000_000, integer=True),
    default=PROGRAM_CHUNK,
    help="Most points per KRL/RAPID subprogram (controller memory).",
)
def program(part, cell_file, cl_file, out_dir, formats, objective, chunk):
    """Turn a part's tool path into a robot program (IK, timing, exports, reachability)."""
    from cam.cl import check_cl_for_part, read_cl
    from robotprog.ik import load_cell_for_part
    from robotprog.program import NOMINAL_CHECK_GRID

    p = load_part(part)
    load_cell_for_part(cell_file, p)  # a bad cell, or a part out of reach: before the work
    if cl_file is not None:
        cl = read_cl(cl_file)
        check_cl_for_part(cl_file, cl, p)
    else:
        cl = plan_quietly(p, check_grid=NOMINAL_CHECK_GRID).cl
    write_program(p, cell_file, cl, out_dir / p.file_name, formats, objective, chunk)


def write_program(
    p: Part,
    cell_file: Path,
    cl,
    out: Path,
    formats: tuple[str, ...] = PROGRAM_FORMATS,
    objective: str = "clearance",
    chunk: int = PROGRAM_CHUNK,
) -> None:
    """IK, program, exports and report of CL path ``cl`` of part ``p`` in the cell of
    ``cell_file``, the files in folder ``out``; prints what it did."""
    from robotprog.cell import load_cell
    from robotprog.export import program_name, write_program_files
    from robotprog.ik import IKError
    from robotprog.program import path_program
    from robotprog.report import program_summary, write_program_report

    cell = load_cell(cell_file)
    normals = None
    if objective == "stiffness":
        from cam.distance import signed_distance

        normals = signed_distance(p.surface, cl.tip).normal
    try:
        prog, sol = path_program(cell, cl, normals=normals, objective=objective)
    except IKError as exc:
        raise InputFileError(cell_file, "", str(exc)) from None
    files = write_program_files(out, prog, program_name(p.name), formats, chunk)
    files += write_program_report(out, prog, sol)
    _print_program(p, program_summary(prog, sol), files)


def _print_program(p: Part, s: dict, files: list[Path]) -> None:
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
    shown_files = [
        f for f in files if f.suffix != ".dat" and not re.search(r"_\d{3}\.src$", f.name)
    ]
    for f in shown_files:
        echo(f"  wrote           {shown(f)}")
    if len(shown_files) < len(files):
        echo(f"  (and {len(files) - len(shown_files)} more KRL files: data lists and subprograms)")
