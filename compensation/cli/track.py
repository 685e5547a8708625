"""``robomill track``: a part's program on the dynamic model with and without the laser
tracker's online correction (:mod:`robotprog.tracking`).

The world gives what the arm really does: its JointCompliance is the gears' compliance of
the dynamic model (stiffness 1 / c_i instead of the robot file's), its JointZeroOffsets
shift the joints the servos hold (the arm reaches q + d), its LinkLengthErrors lengthen
the real arm's links, its CuttingForce gives the process wrench along the path (from the
quasi-static execution with the world's compliance), and its tracker placement and seed
the tracker's noise. The controller's model, which the correction uses for its inverse
kinematics, is the nominal robot of the cell. The world's other effects (tool bending,
runout, wear, thermal drift, spindle tilt, path noise) act on the cut, not on the pose the
tracker follows, and are left out here. Errors are the real arm's TCP pose minus the
nominal one of the program, per servo sample.
"""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from cam import atomic
from cam.errors import InputFileError
from compensation.cli.base import shown
from compensation.cli.options import (
    DEFAULT_WORLD,
    Quantity,
    cell_option,
    out_option,
    part_argument,
    setting,
    world_option,
)

__all__ = ["track", "track_scenario"]

_AXES = ("x", "y", "z")


def _effect(world, name: str):
    return next((w.effect for w in world.effects if type(w.effect).__name__ == name), None)


def track_scenario(part, cell, world, program, mode: str, gain: float, settle: float):
    """Both runs of ``program`` in ``cell`` under ``world`` (see the module docstring):
    returns a dict with the runs' times, pose errors (K, 6) mm / rad against the nominal
    TCP path, their summaries, the correction's log and the corrected program."""
    from scipy.interpolate import CubicSpline

    from robotprog.dynamics import drive_params, part_wrench_to_tcp, simulate, tcp_frame
    from robotprog.execution import execute
    from robotprog.tracking import (
        PoseTracker,
        TrackerCorrection,
        corrected_program,
        error_summary,
        pose_errors,
    )

    robot = cell.robot
    p = drive_params(robot)
    compliance = _effect(world, "JointCompliance")
    if compliance is not None:
        p = p.replace(stiffness=1.0 / compliance.theta)
    zero = _effect(world, "JointZeroOffsets")
    d = np.zeros(robot.nq) if zero is None else zero.theta
    links = _effect(world, "LinkLengthErrors")
    arm = robot if links is None else robot.with_link_errors(links.theta)
    T_ft = tcp_frame(cell)
    force = [e for e in (_effect(world, "CuttingForce"), compliance) if e is not None]
    W = None
    if _effect(world, "CuttingForce") is not None:
        ex = execute(program, part, force)
        W = part_wrench_to_tcp(cell, program.q, ex.T_part_tool, ex.wrench)
    T_base_tracker = np.linalg.inv(cell.T_world_base) @ world.tracker.T_world_tracker
    tracker = PoseTracker(
        mode,
        T_base_tracker=T_base_tracker,
        mpe_const=world.tracker.mpe_const,
        mpe_per_m=world.tracker.mpe_per_m,
        seed=world.seed,
    )
    corr = TrackerCorrection(
        robot, T_ft, tracker, cell.cycle, gain, target=(program.t, program.q), arm=arm
    )
    q_servo = program.q + d
    runs = {}
    for name, c in (("uncorrected", None), ("corrected", corr)):
        runs[name] = simulate(arm, program.t, q_servo, p, wrench=W, T_flange_tcp=T_ft, correction=c)
    t = runs["corrected"].t
    q_nom = CubicSpline(program.t, program.q, axis=0)(np.clip(t, program.t[0], program.t[-1]))
    T_nom = robot.fk_many(q_nom) @ T_ft
    errors = {k: pose_errors(r.T_tcp_arm, T_nom) for k, r in runs.items()}
    return {
        "t": t,
        "errors": errors,
        "summary": {k: error_summary(t, e, settle) for k, e in errors.items()},
        "log": corr.log(),
        "program": corrected_program(program, corr.log()),
        "tracker": tracker,
        "stiffness": p.stiffness,
        "wrench_max_N": 0.0 if W is None else float(np.linalg.norm(W[:, :3], axis=1).max()),
    }


def _plot(t, errors, title: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for name, style in (("uncorrected", "C3"), ("corrected", "C0")):
        e = errors[name]
        for i in range(3):
            axes[i].plot(t, e[:, i] * 1000, style, lw=0.8, label=name)
        axes[3].plot(t, np.linalg.norm(e[:, :3], axis=1) * 1000, style, lw=0.8, label=name)
    for i, a in enumerate(_AXES):
        axes[i].set_ylabel(f"e_{a} (um)")
    axes[3].set_ylabel("|e| (um)")
    axes[3].set_xlabel("t (s)")
    axes[0].legend(loc="upper right")
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return png_bytes(fig)


def _csv(t, errors) -> str:
    cols = ["t_s"]
    for name in ("uncorrected", "corrected"):
        cols += [f"{name}_{a}_mm" for a in _AXES]
        cols += [f"{name}_r{a}_mrad" for a in _AXES] + [f"{name}_abs_mm"]
    rows = [t]
    for name in ("uncorrected", "corrected"):
        e = errors[name]
        rows += [e[:, i] for i in range(3)] + [e[:, 3 + i] * 1000 for i in range(3)]
        rows.append(np.linalg.norm(e[:, :3], axis=1))
    body = "\n".join(",".join(f"{v:.7g}" for v in r) for r in np.column_stack(rows))
    return "# robomill-track v1: TCP pose error, real arm minus nominal, base frame\n" + (
        ",".join(cols) + "\n" + body + "\n"
    )


def _write_track(res, out: Path, p, cell, world, mode: str, gain: float, settle: float):
    """track.json, track.csv, track.png and the corrected program in ``out``/program/:
    returns (the files but the KRL ones, the KRL files)."""
    from robotprog.export import program_name, write_program_files

    report = {
        "part": p.name,
        "cell": cell.name,
        "world": world.name,
        "mode": mode,
        "gain_per_s": gain,
        "tracker_rate_hz": res["tracker"].rate_hz,
        "cycle_s": cell.cycle,
        "settle_s": settle,
        "gear_stiffness_nm_per_rad": res["stiffness"].tolist(),
        "process_force_max_N": res["wrench_max_N"],
        "iterations": [
            {"iteration": i, "name": k, **res["summary"][k]}
            for i, k in enumerate(("uncorrected", "corrected"))
        ],
    }
    title = f"{p.name}: {mode} tracker correction, K_INT {gain:g}/s"
    files = [
        atomic.write_text(out / "track.json", json.dumps(report, indent=2) + "\n"),
        atomic.write_text(out / "track.csv", _csv(res["t"], res["errors"])),
        atomic.write_bytes(out / "track.png", _plot(res["t"], res["errors"], title)),
    ]
    programs = write_program_files(out / "program", res["program"], program_name(p.name) + "_track")
    krl = [f for f in programs if f.parent.name == "krl"]
    return files + [f for f in programs if f not in krl], krl


@click.command("track")
@part_argument
@cell_option("Cell file.")
@world_option("World file (default: default.toml).")
@setting("--mode", type=click.Choice(["3dof", "6dof"]), default="6dof")
@setting(
    "--gain",
    type=Quantity("1/s", 0.0, 20.0),
    default=4.0,
    help="Integral gain K_INT, 1/s (the paper: 1 to 6).",
)
@setting(
    "--settle",
    type=Quantity("s", 0.0, 1e5),
    default=1.0,
    help="Seconds left out at the start of the statistics (the loop's settling).",
)
@out_option(Path("out"), "Files go to OUT/<part name>/track/.")
def track(part, cell_file, world_file, mode, gain, settle, out_dir):
    """Run a part's program on the dynamic model with the laser tracker's online
    correction and without it; error tables, plots and the corrected program."""
    from cam.part import load_part
    from compensation.cli.parts import plan_quietly
    from compensation.sim import load_world
    from robotprog.ik import IKError, load_cell_for_part
    from robotprog.program import NOMINAL_CHECK_GRID, path_program

    world_file = world_file or DEFAULT_WORLD
    p = load_part(part)
    cell = load_cell_for_part(cell_file, p)
    world = load_world(world_file, p)
    cl = plan_quietly(p, check_grid=NOMINAL_CHECK_GRID).cl
    try:
        prog = path_program(cell, cl)[0]
    except IKError as exc:
        raise InputFileError(cell_file, "", str(exc)) from None
    if prog.t[-1] <= settle:
        raise click.BadParameter(f"the program lasts {prog.t[-1]:.2f} s, not more than it")
    try:
        res = track_scenario(p, cell, world, prog, mode, gain, settle)
    except ValueError as exc:  # an effect or a correction that cannot act in this cell
        raise InputFileError(world_file, "", str(exc)) from None
    out = out_dir / p.file_name / "track"
    files, krl = _write_track(res, out, p, cell, world, mode, gain, settle)
    _print_track(res, p, cell, world, mode, gain, settle, prog.t[-1])
    for f in files:
        click.echo(f"  wrote           {shown(f)}")
    click.echo(f"  (and {len(krl)} KRL files in {shown(out / 'program' / 'krl')})")


def _print_track(res, p, cell, world, mode: str, gain: float, settle: float, duration: float):
    echo = click.echo
    echo(
        f"tracker correction of {p.name} on {cell.robot.name} in world {world.name}: {mode} at "
        f"{res['tracker'].rate_hz:g} Hz, K_INT {gain:g}/s, cycle {cell.cycle * 1000:g} ms, "
        f"{duration:.2f} s (statistics from {settle:g} s)"
    )
    echo(
        f"  {'':13}{'mean |e|':>10}{'rms |e|':>10}{'max |e|':>10}"
        + "".join(f"{'rms ' + a:>9}{'max ' + a:>9}" for a in _AXES)
        + "   (um)"
    )
    for k in ("uncorrected", "corrected"):
        s = res["summary"][k]
        echo(
            f"  {k:13}{s['position_mean_mm'] * 1e3:10.1f}{s['position_rms_mm'] * 1e3:10.1f}"
            f"{s['position_max_mm'] * 1e3:10.1f}"
            + "".join(f"{s[a + '_rms_mm'] * 1e3:9.1f}{s[a + '_max_mm'] * 1e3:9.1f}" for a in _AXES)
        )
