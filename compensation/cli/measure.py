"""``robomill measure-report`` and ``compensate``: a measured part's inspection report, and
measured point files turned into compensated robot programs in a batch."""

from __future__ import annotations

from pathlib import Path

import click

from cam.errors import InputFileError
from cam.part import load_part
from compensation.cli.base import UserError, shown
from compensation.cli.options import (
    Dofs,
    Quantity,
    cell_option,
    out_option,
    part_option,
    points_argument,
    setting,
)
from compensation.interrupts import interruptible

__all__ = ["compensate", "measure_report", "print_measurement"]


@click.command()
@click.argument("inputs", nargs=-1, required=True, metavar="POINTS...")
@part_option()
@cell_option()
@setting(
    "--jobs", type=Quantity("processes", 1, 64, integer=True), default=1, help="Worker processes."
)
@click.option("--force", is_flag=True, help="Redo inputs whose outputs are up to date.")
@out_option(Path("out/compensated"), "One folder per input, and summary.csv.")
@interruptible()
def compensate(inputs, part_file, cell_file, jobs, force, out_dir):
    """Batch compensation: measured point files (files, folders, globs) to compensated
    robot programs."""
    from compensation.batch import expand_inputs, run_batch

    load_part(part_file)  # a bad part or cell file stops here, before any work
    from robotprog.ik import load_cell_for_part

    load_cell_for_part(cell_file, load_part(part_file))
    try:
        n = len(expand_inputs(inputs))
    except ValueError as exc:
        raise UserError(str(exc)) from None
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
            click.echo(f"  failed  {shown(r['input'])}: {r['reason']}")
    click.echo(f"  wrote   {shown(res.summary)}")
    if res.failed:
        raise SystemExit(1)


def _column_map(columns: tuple[str, ...]) -> dict:
    """``--columns KEY=COLUMN`` items as {key: column name or 0-based index}."""
    mapping = {}
    for item in columns:
        key, sep, col = item.partition("=")
        if not sep or not key or not col:
            raise UserError(f"--columns {item!r}: write KEY=COLUMN, e.g. x='X [mm]'")
        mapping[key.strip()] = int(col) if col.strip().isdigit() else col.strip()
    return mapping


def _reject(ctx, param, value: float) -> float:
    if 0 < value < 1:  # would throw away most of a normal sample as outliers
        raise click.BadParameter(
            f"needs 0 (keep all) or a finite number in [1, 100] robust sigmas, got {value:g}"
        )
    return value


@click.command("measure-report")
@points_argument
@part_option()
@setting(
    "--frame",
    type=click.Choice(["datums", "fine"]),
    default="datums",
    help="Errors in the datum-plane frame (where the part was cut) or after a surface best fit.",
)
@click.option(
    "--columns",
    multiple=True,
    metavar="KEY=COLUMN",
    help="Column of a tracker export for x, y, z, label, feature or t (repeatable).",
)
@click.option("--units", type=click.Choice(["mm", "m", "in"]), help="Length unit of the file.")
@setting(
    "--probe-radius",
    type=Quantity("mm", 0.0, 100.0),
    help="Probe ball radius, mm (tracker exports).",
)
@click.option("--lock", type=Dofs(), default="", help="Fine alignment: fixed DOFs, e.g. tz,rz.")
@setting(
    "--reject",
    type=Quantity("robust sigmas", 0.0, 100.0),
    callback=_reject,
    default=4.0,
    help="Gross outliers: random residuals beyond this many robust sigmas (0 keeps all; "
    "else at least 1).",
)
@setting(
    "--tolerance",
    type=Quantity("mm", 0.0, 100.0, min_open=True),
    default=0.05,
    help="Tolerance band drawn on the plots, mm.",
)
@out_option(Path("out"), "Files go to OUT/<points file name>/.")
def measure_report(
    points_file, part_file, frame, columns, units, probe_radius, lock, reject, tolerance, out_dir
):
    """Align measured points to the part, split the error and write the inspection report."""
    from cam.outdir import claim, safe_name
    from metrology.importers import load_points
    from metrology.report import measure, write_measure_report

    # Refused before any work when the report would land on its own input.
    folder = claim(out_dir / safe_name(points_file.stem, "points"))
    mapping = _column_map(columns)
    part = load_part(part_file)
    points = load_points(
        points_file,
        columns=mapping or None,
        units=units,
        probe_radius=probe_radius,
        datums=[d.name for d in part.datums],
    )
    try:
        m = measure(part, points, frame=frame, reject=reject or None, lock=lock)
    except ValueError as exc:
        raise InputFileError(points_file, "", str(exc)) from None
    files = write_measure_report(part, m, folder, tolerance)
    click.echo(f"measured {part.name}: {len(m.labels)} surface points of {points_file.name}")
    print_measurement(m, frame)
    for f in files:
        click.echo(f"  wrote           {shown(f)}")
    _check_fine_alignment(m, frame, points_file)


class FailedResult(click.ClickException):
    """A result that was written but does not hold: one line on stderr, exit status 1."""

    exit_code = 1

    def show(self, file=None) -> None:
        click.echo(f"robomill: {self.message}", err=True)


def _check_fine_alignment(m, frame: str, points_file: Path) -> None:
    """A failed fine alignment: in the fine frame the errors were taken at a pose that is
    no fit (exit 1, the report kept for inspection); in the datum frame they stand and only
    the fine-fit figures do not (a warning)."""
    from metrology.align import Status

    a = m.alignment
    if a.status is not Status.FAILURE:
        return
    if frame == "fine":
        raise FailedResult(
            f"{points_file}: the fine alignment failed ({a.message}); the report's errors "
            "were taken at its start pose, not at a fit"
        )
    click.echo(
        f"robomill: warning: {points_file}: the fine alignment failed ({a.message}); the "
        "errors are in the datum frame and stand, the fine-fit figures do not",
        err=True,
    )


def print_measurement(m, frame: str) -> None:
    """The alignment, error and decomposition lines of measurement ``m`` (errors in
    ``frame``: "datums" or "fine")."""
    s = m.summary()
    a, d, e = s["alignment"], m.decomposition, s["error"]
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
