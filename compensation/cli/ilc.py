"""``robomill ilc``: offline ILC of a part's robot program on the dynamic robot model."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from cam.errors import InputFileError
from compensation.cli.options import (
    DEFAULT_WORLD,
    Quantity,
    cell_option,
    out_option,
    part_argument,
    setting,
    world_option,
)

__all__ = ["ilc", "program_head"]

_MIN_SAMPLES = 50  # the shortest program an ILC learns on: its filters need a few periods


def program_head(program, duration: float | None):
    """The program's first ``duration`` s (all of it for None)."""
    from robotprog.program import RobotProgram

    if duration is None or duration >= program.t[-1]:
        return program
    k = int(np.searchsorted(program.t, duration)) + 1
    p = program
    return RobotProgram(p.t[:k], p.q[:k], p.feed[:k], p.cl_index[:k], p.cell, p.cl)


def _print_ilc(run, method: str) -> None:
    """The ILC run's table: measured and true error per iteration, the kept iteration."""
    unit = "rad" if method == "els" else "mm"
    click.echo(f"  it  measured RMS {unit}  max {unit}  per axis RMS  |  true RMS mm  max mm")
    for row, hrec in zip(run.table(), run.result.history, strict=True):
        axes = " ".join(f"{v:.3g}" for v in hrec.rms_axis)
        click.echo(
            f"  {hrec.iteration:2d}  {hrec.rms:.4g}  {hrec.max:.4g}  [{axes}]  |  "
            f"{row['true_rms_mm']:.4f}  {row['true_max_mm']:.4f}"
        )
    click.echo(f"  {run.result.status}: {run.result.message}; kept iteration {run.result.best}")
    conv = run.models.get("convergence_factor")
    if conv:
        click.echo(
            f"  sigma_max(Q (I - L G)) on the identified model: {conv['sigma_max']:.4f} "
            f"({'monotone' if conv['monotone'] else 'not shown monotone'})"
        )


@click.command()
@part_argument
@cell_option()
@world_option("World file (default: samples/worlds/default.toml).")
@setting(
    "--method",
    type=click.Choice(["armside", "force", "norm-optimal", "els"]),
    default="armside",
    help="ILC law (see compensation.sim.ilc.run_method).",
)
@setting("--iterations", type=Quantity("iterations", 1, 30, integer=True), default=3)
@setting(
    "--q-cutoff",
    type=Quantity("Hz", 0.0, 1e6, min_open=True),
    default=None,
    help="Q filter cut-off, Hz (below the controller's Nyquist frequency).",
)
@setting(
    "--els-h",
    "h",
    type=Quantity("(dimensionless)", 0.0, 1e12, min_open=True),
    default=1000.0,
    help="ELS regularisation h.",
)
@setting(
    "--duration",
    type=Quantity("s", 0.0, 1e5, min_open=True),
    default=None,
    help="Learn on the program's first seconds only.",
)
@out_option(Path("out"), "Files go to OUT/<part name>/ilc-<method>/.")
def ilc(part, cell_file, world_file, method, iterations, q_cutoff, h, duration, out_dir):
    """Offline ILC of the part's program on the dynamic robot model in a simulated world:
    error per iteration, plots, and the corrected program files."""
    from cam.part import load_part
    from compensation.sim import ilc_setup, load_world, run_method, write_ilc
    from robotprog.export import program_name
    from robotprog.ik import IKError, load_cell_for_part
    from robotprog.program import nominal_program

    p = load_part(part)
    cell = load_cell_for_part(cell_file, p)
    nyquist = 0.5 / cell.cycle
    if q_cutoff is not None and q_cutoff >= nyquist:
        raise click.BadParameter(
            f"needs a finite number in (0, {nyquist:g}) Hz (the Nyquist frequency of the "
            f"cell's {cell.cycle:g} s cycle), got {q_cutoff:g}",
            param_hint="'--q-cutoff'",
        )
    if duration is not None and duration < _MIN_SAMPLES * cell.cycle:
        raise click.BadParameter(
            f"needs at least {_MIN_SAMPLES} controller cycles ({_MIN_SAMPLES * cell.cycle:g} s), "
            f"got {duration:g} s",
            param_hint="'--duration'",
        )
    world = load_world(world_file or DEFAULT_WORLD, p)
    try:
        prog = nominal_program(p, cell)
    except IKError as exc:
        raise InputFileError(cell_file, "", str(exc)) from None
    prog = program_head(prog, duration)
    setup = ilc_setup(prog, p, world)
    stages = iterations + (3 if method in ("armside", "force") else 2)  # models, runs
    with click.progressbar(length=stages, label=f"{method} ILC") as bar:
        run = run_method(
            setup,
            method,
            iterations,
            q_cutoff_hz=q_cutoff,
            h=h,
            progress=lambda msg: bar.update(1),
        )
    out = out_dir / p.file_name / f"ilc-{method}"
    files = write_ilc(run, out, program_name(p.name))
    click.echo(
        f"{method} ILC of {p.name} on {cell.robot.name} in world {world.name}: "
        f"{len(prog)} samples, {prog.t[-1]:.2f} s"
    )
    _print_ilc(run, method)
    for f in files:
        if f.suffix != ".dat":
            click.echo(f"  wrote           {f}")
