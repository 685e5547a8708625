"""``robomill diagnose``: compare a model with a measured part, say where it fails and which
effect is missing, optionally add effects and refit (see :mod:`compensation.diagnose`);
and the diagnosis at the end of ``robomill demo``."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from cam.errors import InputFileError
from cam.limits import BYTES_PER_DEXEL
from compensation.cli.base import shown
from compensation.cli.options import (
    FILE,
    SAMPLE_MODELS,
    Grid,
    cell_option,
    model_option,
    out_option,
    part_option,
    setting,
)

__all__ = ["demo_diagnosis", "diagnose", "print_diagnosis"]


def print_diagnosis(d, refit=None) -> None:
    """The comparison, the failing regions, the ranking and the verdict on the screen."""
    from compensation.diagnose import diagnosis_text

    click.echo(diagnosis_text(d, refit).rstrip("\n"))


def _check_effects(model, model_file, add, candidates: str) -> list[str] | None:
    """The effects of ``--add`` checked against ``model``, and those of ``--candidates``
    as a list (None: let the diagnosis choose)."""
    names = [c.__name__ for c in model.registry]
    for a in add:
        if a not in names:
            raise InputFileError(
                model_file, "--add", f"unknown effect {a!r}; known: {', '.join(names)}"
            )
        if a in model.effects:
            raise InputFileError(model_file, "--add", f"the model already has {a}")
    cand = [c.strip() for c in candidates.split(",") if c.strip()] or None
    for c in cand or ():
        if c not in names:
            raise InputFileError(
                model_file, "--candidates", f"unknown effect {c!r}; known: {', '.join(names)}"
            )
    return cand


@click.command("diagnose")
@click.argument("points_files", metavar="MEASUREMENT...", nargs=-1, required=True, type=FILE)
@part_option()
@cell_option()
@model_option("model.toml: the effects you believe in.", required=True)
@click.option(
    "--candidates",
    default="",
    metavar="LIST",
    help="Comma-separated effects to try (default: every repeatable effect not in the model).",
)
@click.option(
    "--add",
    "add",
    multiple=True,
    metavar="EFFECT",
    help="Add this effect (all parameters fitted) and refit; repeatable, in order.",
)
@click.option(
    "--select",
    is_flag=True,
    help="Add the proposed effects one by one (dropping one the data no longer need) until "
    "the residual is at the floor.",
)
@click.option(
    "--suggest",
    is_flag=True,
    help="When the best candidates are not separated: simulate the catalogued next "
    "experiments under each of them, rank them, write the best as suggested_plan.toml.",
)
@setting(
    "--dexels",
    type=Grid(example="200x30", bytes_per_point=BYTES_PER_DEXEL, what="dexel grid"),
    default="200x30",
    help="Dexel grid of the model's cut simulation.",
)
@out_option(Path("out/diagnosis"), "Output folder.")
def diagnose(
    points_files,
    part_file,
    cell_file,
    model_file,
    candidates,
    add,
    select,
    suggest,
    dexels,
    out_dir,
):
    """Compare a model with a measured part: residual map, where the model fails, which
    effect is missing (ranked by BIC), confusable effects; --add refits step by step,
    --select chooses the effects to add. MEASUREMENT: point files or manifests
    (measurement.toml) of several runs; several are fitted jointly."""
    from cam.part import load_part
    from compensation.diagnose import add_and_refit, select_effects, write_diagnosis
    from compensation.diagnose import diagnose as run
    from compensation.model import load_model
    from robotprog.ik import IKError, load_cell_for_part

    grid = dexels
    part = load_part(part_file)
    cell = load_cell_for_part(cell_file, part)
    model = load_model(model_file)
    points = _read_measurements(points_files, part, part_file, cell)
    points_file = points_files[0]
    if add and select:
        raise click.BadParameter("cannot be combined with --add", param_hint="'--select'")
    cand = _check_effects(model, model_file, add, candidates)
    with click.progressbar(length=1 + len(add), label="diagnosing") as bar:
        try:
            if add:
                res = add_and_refit(part, cell, points, model, add, candidates=cand, dexels=grid)
                last, refit = res.steps[-1], res
            elif select:
                res = select_effects(part, cell, points, model, candidates=cand, dexels=grid)
                last, refit = res.steps[-1], res
            else:
                last, refit = run(part, cell, points, model, candidates=cand, dexels=grid), None
        except IKError as exc:
            raise InputFileError(cell_file, "", str(exc)) from None
        except ValueError as exc:
            raise InputFileError(points_file, "", str(exc)) from None
        bar.update(1 + len(add))
    files = write_diagnosis(refit or last, out_dir)
    print_diagnosis(refit.steps[0] if refit else last, refit)
    if refit and len(refit.steps) > 1:
        click.echo("after the added effect(s):")
        print_diagnosis(last)
    if suggest:
        rivals = refit.rivals if refit else None
        files += _suggestions(part, cell, points, last, out_dir, grid, cand, rivals)
    elif last.candidates:
        from compensation.diagnose.suggest import competing, separated

        if not separated(last):
            names = ", ".join(c.name for c in competing(last))
            click.echo(
                f"not separated: {names}; --suggest ranks the experiments that would tell "
                "them apart"
            )
    for f in files:
        click.echo(f"  wrote           {shown(f)}")


def _suggestions(part, cell, points, d, out_dir, dexels, candidates, rivals=None) -> list[Path]:
    """Score the next experiments for diagnosis ``d`` (the competing candidates, or at
    the floor what could hide behind the model, and ``rivals`` in their effects' places),
    print them and write suggestions.json
    and the best as suggested_plan.toml (none when the first candidate stands alone)."""
    import json

    from cam import atomic
    from compensation.diagnose.suggest import (
        NOTHING,
        catalogue,
        competing,
        separated,
        suggest,
        suggested_plan,
    )

    if d.systematic and separated(d):
        click.echo(
            f"the first candidate stands alone: add it (--select, or --add {d.candidates[0].name}) "
            "and --suggest again to look for an effect hidden behind it"
            if d.candidates
            else "nothing is proposed: no experiment to suggest"
        )
        return []
    with click.progressbar(length=1 + len(catalogue()), label="scoring experiments") as bar:
        seen = set()

        def progress(msg):
            key = msg.split(":", 1)[0]
            if key not in seen:
                seen.add(key)
                bar.update(1)

        ranked = suggest(
            part,
            cell,
            points,
            d,
            dexels=dexels,
            candidates=candidates,
            rivals=rivals,
            progress=progress,
        )
    hyps = list(ranked[0].by_hypothesis) if ranked else [c.name for c in competing(d)]
    others = ", ".join(h for h in hyps if h != NOTHING)
    if NOTHING in hyps:
        click.echo(f"next experiment (at the floor; could hide behind the model: {others}):")
    else:
        click.echo(f"next experiment (not separated: {others}):")
    click.echo("  experiment     P(right first)  blanks  probing min  per cost")
    for sg in ranked:
        click.echo(
            f"  {sg.key:<14} {sg.p_right:14.2f}  {sg.blanks:6d}  {sg.probing_min:11.1f}  "
            f"{sg.score:8.2f}  {sg.words}"
        )
    out = Path(out_dir)
    record = {"hypotheses": hyps, "ranked": [s.as_dict() for s in ranked]}
    files = [atomic.write_text(out / "suggestions.json", json.dumps(record, indent=2) + "\n")]
    if ranked:
        files.append(atomic.write_text(out / "suggested_plan.toml", suggested_plan(ranked[0])))
    return files


def _read_measurements(paths, part, part_file, cell):
    """A PointSet for one point file; else the runs of every point file (one cut each, cold,
    a new cutter: a session of its own) and manifest, labelled by file when several are
    given."""
    from compensation.diagnose import RunPoints
    from metrology.importers import load_points

    datums = [d.name for d in part.datums]
    if len(paths) == 1 and Path(paths[0]).suffix.lower() != ".toml":
        return load_points(paths[0], datums=datums)
    runs = []
    for path in paths:
        if Path(path).suffix.lower() == ".toml":
            got = _measurement_runs(path, part, part_file, cell)
            if len(paths) > 1:
                got = [replace(r, label=f"{shown(path)}:{r.label}") for r in got]
            runs += got
        else:
            runs.append(RunPoints(load_points(path, datums=datums), label=shown(path)))
    if runs and all(r.arm for r in runs):
        raise InputFileError(
            paths[0],
            "runs",
            "only arm measurements: a diagnosis of the machined surface needs a cut's points "
            "beside them (give the cut's point file or manifest too)",
        )
    return runs


def _measurement_runs(path, part, part_file, cell):
    """The runs of the manifest ``path`` for the diagnosis, after checking that it is
    of ``part`` and ``cell`` (InputFileError naming the field otherwise)."""
    from compensation.experiments import diagnosis_runs, load_measurement
    from robotprog.ik import IKError

    m = load_measurement(path)
    if m.part != part.name:
        raise InputFileError(
            path, "part", f"the measurement is of part {m.part!r}, not {part.name!r} ({part_file})"
        )
    if m.cell and m.cell != cell.name:
        raise InputFileError(
            path, "cell", f"the measurement was made in cell {m.cell!r}, not {cell.name!r}"
        )
    try:
        return diagnosis_runs(part, cell, m)
    except IKError as exc:
        raise InputFileError(path, "", str(exc)) from None


def demo_diagnosis(part, cell_file, world_file, out_dir: Path, steps: int = 2) -> None:
    """The end of ``robomill demo``: machine ``part`` in the world, diagnose the sample
    nominal model against the measurement, add the effect each diagnosis proposes (up to
    ``steps``) and print the error falling step by step."""
    from compensation.diagnose import Refit, write_diagnosis
    from compensation.diagnose import diagnose as run
    from compensation.model import load_model
    from compensation.sim import load_world, simulate
    from metrology.report import measure
    from robotprog.cell import load_cell
    from robotprog.program import nominal_program

    cell = load_cell(cell_file)
    world = load_world(world_file, part)
    model = load_model(SAMPLE_MODELS / "nominal.toml")
    program = nominal_program(part, cell)
    sim = simulate(part, cell, world, program)
    m = measure(part, sim.points)
    kw = {"program": program, "measurement": m, "cache": {}}
    hidden = [type(w.effect).__name__ for w in world.effects if w.hidden]
    click.echo(f"diagnosis: model {model.name} against {part.name} cut in world {world.name}")
    click.echo(f"  (hidden in the world: {', '.join(hidden) or 'nothing'})")
    ds, added = [run(part, cell, sim.points, model, **kw)], []
    print_diagnosis(ds[0])
    while ds[-1].proposed and len(added) < steps:
        added.append(ds[-1].proposed)
        start = ds[-1].start_for(added[-1])
        model = model.with_effect(added[-1], settings=ds[-1].settings_for(added[-1]))
        ds.append(run(part, cell, sim.points, model, start=start, **kw))
    res = Refit(tuple(ds), tuple(added))
    if added:
        click.echo("add and refit:")
        for row in res.table():
            click.echo(
                f"  {row['added'] or '(model)':<18} residual RMS {row['rms_mm'] * 1000:6.1f} um, "
                f"Moran Z {row['moran_z']:6.2f}"
            )
        click.echo(f"  verdict now: {ds[-1].verdict}")
    for f in write_diagnosis(res, out_dir):
        click.echo(f"  wrote           {shown(f)}")
