"""A measurement plan run in one simulated world: :func:`run_plan` and
:func:`write_plan_run`.

Every experiment of the plan runs in the same world, one after another on one clock: the
repeatable effects are the same in every run, the noise (tracker, path, material scatter)
is drawn anew per run, heat builds up while cuts run and decays in pauses and while
probing, and the cutter wears across the cuts until a new tool. The first run uses the
world's own seed, so a plan of one cut gives what ``robomill simulate`` gives. Units: mm, s.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cam import atomic
from compensation.experiments import (
    Experiment,
    Measurement,
    Plan,
    Run,
    configured,
    histories,
    plan_toml,
    write_measurement,
)
from compensation.sim.cut import Probing, Simulation, simulate, write_simulation
from compensation.sim.world import World, reseeded
from metrology.poses import PoseSet, write_poses
from robotprog.execution import History, compose_poses, program_cut_length, still_context
from robotprog.ik import IKError

__all__ = [
    "ArmRun",
    "PlanRun",
    "arm_poses",
    "configured",
    "measure_arm",
    "run_plan",
    "write_plan_run",
]


@dataclass(frozen=True, eq=False)
class ArmRun:
    """A tracker measurement of the arm: the poses file's content, the reflector's true
    positions (n, 3) mm in the tracker frame and which probings were gross outliers."""

    poses: PoseSet
    true_xyz: np.ndarray
    outlier: np.ndarray


@dataclass(frozen=True, eq=False)
class PlanRun:
    """What a plan gave: the measurement (runs with their files, relative to the output
    folder) and per run its result (:class:`~compensation.sim.cut.Simulation` or
    :class:`ArmRun`), the world and the plan."""

    measurement: Measurement
    results: tuple
    world: World
    plan: Plan


def run_seed(world: World, k: int, session: int = 0) -> int:
    """The master seed of run k of a plan's ``session``: the world's own for the first run
    of session 0, else one drawn from (world seed, k) or (world seed, session, k), so that
    runs and sessions differ and a plan's runs are the same on every call."""
    if session == 0 and k == 0:
        return world.seed
    key = (world.seed, k) if session == 0 else (world.seed, session, k)
    return int(np.random.SeedSequence(key).generate_state(1)[0] % (2**31))


def arm_poses(cell, q_centre: np.ndarray, exp: Experiment, rng: np.random.Generator) -> np.ndarray:
    """(poses, nq) joint configurations spread uniformly ``spread_deg`` about
    ``q_centre`` (nq,), rad, kept 2 degrees inside the joint limits; seeded by ``rng``."""
    robot = cell.robot
    lo = robot.lower + math.radians(2.0)
    hi = robot.upper - math.radians(2.0)
    s = math.radians(exp.spread_deg)
    q = q_centre + rng.uniform(-s, s, (exp.poses, robot.nq))
    return np.clip(q, lo, hi)


def measure_arm(
    cell, tool, world: World, exp: Experiment, q: np.ndarray, history: History, rng, t0: float
) -> ArmRun:
    """The tracker's measurement of the reflector of ``exp`` at joint values q (n, nq),
    one pose every ``dwell_s`` s from the run's start (time stamps from ``t0``), the
    spindle off: only the world's tool-pose effects act (no cutting wrench); ``tool`` the
    part file's cutter."""
    n = len(q)
    t = exp.dwell_s * (np.arange(n) + 1.0)  # measured at the end of each dwell
    ctx = still_context(cell, tool, q, t, history)
    twists = [w.effect.apply(ctx) for w in world.effects if w.effect.moves_still_arm]
    T_act = compose_poses(ctx.T_part_tool, twists)
    p_world = cell.reflector_in_world(T_act, exp.reflector_mm)
    probe = world.tracker.reflector(p_world, rng)
    labels = tuple(f"P{i + 1:03d}" for i in range(n))
    u95 = world.tracker.mpe_at(p_world)  # as the tracker's software states it
    u95 = u95 if np.all(u95 > 0) else None  # a noise-free simulated tracker states nothing
    poses = PoseSet(labels, q, probe.measured, t0 + t, "tracker", tuple(exp.reflector_mm), u95)
    return ArmRun(poses, probe.true_centre, probe.outlier)


def run_plan(part, cell, world: World, plan: Plan, progress=None) -> PlanRun:
    """Run every experiment of ``plan`` in ``world`` for ``part`` in ``cell``, in order on
    one clock (see the module docstring). ``progress`` takes a message per run."""
    say = progress or (lambda _msg: None)
    clock, k = 0.0, 0
    runs, results, lengths = [], [], []
    base_q = None
    for exp in plan.experiments:
        clock += exp.pause_s
        if exp.kind == "cut":
            try:
                cell_k, program = configured(part, cell, exp)
            except IKError as exc:
                how = f"phi_deg = {exp.phi_deg:g}, shift_mm = {list(exp.shift_mm)}, "
                how += f"rotate_deg = {exp.rotate_deg:g}"
                raise IKError(f"experiment {exp.name} ({how}): {exc}") from None
            if base_q is None:
                base_q = program.q.mean(axis=0)
            n_u = exp.n_u or world.plan[0]
            n_v = exp.n_v or world.plan[1]
            w = replace(world, plan=(n_u, n_v), datum_points=exp.datum_points or world.datum_points)
            probing = Probing(exp.axis_lines, exp.axis_points, exp.datums_again)
            duration = float(program.t[-1] - program.t[0])
            for b in range(exp.repeats):
                label = exp.name if exp.repeats == 1 else f"{exp.name}-{b + 1}"
                say(f"cut {label}")
                clock += exp.warm_s  # every blank's cut after its warm-up
                run = Run(exp, Path(label) / "points.csv", clock, clock + duration, b + 1)
                lengths.append(program_cut_length(program, part))
                hist = histories([*runs, run], [*lengths], plan.tool_cut_mm)[-1]
                sim = simulate(
                    part,
                    cell_k,
                    w,
                    program,
                    seed=run_seed(world, k, plan.session),
                    history=hist,
                    t0=clock + duration,
                    probing=probing,
                )
                runs.append(run)
                results.append(sim)
                # The part is probed after the cut, the spindle off: that time cools.
                clock = float(sim.points.t[-1]) + world.tracker.dt
                k += 1
        else:
            say(f"measure the arm ({exp.name})")
            rng = np.random.default_rng(run_seed(world, k, plan.session))
            if base_q is None:  # before any cut: about the first cut's arm (or the part's)
                first = next(
                    (e for e in plan.experiments if e.kind == "cut"), Experiment("part", "cut")
                )
                base_q = configured(part, cell, first)[1].q.mean(axis=0)
            q = arm_poses(cell, base_q, exp, rng)
            run = Run(exp, Path(exp.name) / "poses.csv", clock, clock + exp.dwell_s * exp.poses)
            lengths.append(0.0)
            hist = histories([*runs, run], lengths, plan.tool_cut_mm)[-1]
            results.append(
                measure_arm(
                    cell,
                    part.tool,
                    reseeded(world, run_seed(world, k, plan.session)),
                    exp,
                    q,
                    hist,
                    rng,
                    clock,
                )
            )
            runs.append(run)
            clock = run.end_s
            k += 1
    m = Measurement(
        part.name, cell.name, plan.name, tuple(runs), None, world.name, plan.tool_cut_mm
    )
    return PlanRun(m, tuple(results), world, plan)


def _arm_truth(res: ArmRun, world: World) -> dict:
    return {
        "world": world.name,
        "true_xyz_mm": res.true_xyz.round(6).tolist(),
        "outliers": [lab for lab, o in zip(res.poses.labels, res.outlier, strict=True) if o],
    }


def write_plan_run(pr: PlanRun, out_dir: str | Path) -> list[Path]:
    """One folder per run (a cut's ``points.csv``, machined error and truth; an arm
    measurement's ``poses.csv`` and truth), the plan as run (``plan.toml``) and the
    manifest (``measurement.toml``) naming every file, last."""
    out = Path(out_dir)
    files = []
    for run, res in zip(pr.measurement.runs, pr.results, strict=True):
        folder = out / run.file.parent
        folder.mkdir(parents=True, exist_ok=True)
        if isinstance(res, Simulation):
            files += write_simulation(res, folder)
        else:
            files.append(write_poses(folder / "poses.csv", res.poses))
            files.append(
                atomic.write_text(
                    folder / "truth.json", json.dumps(_arm_truth(res, pr.world), indent=2) + "\n"
                )
            )
    files.append(
        atomic.write_text(
            out / "plan.toml", plan_toml(pr.plan, "The plan that gave measurement.toml")
        )
    )
    m = replace(pr.measurement, plan="plan.toml")
    files.append(write_measurement(out / "measurement.toml", m))
    return files
