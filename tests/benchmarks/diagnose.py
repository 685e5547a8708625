"""Benchmark: model versus measurement diagnosis (``compensation.diagnose``).

Run on demand (``python -m tests.benchmarks.diagnose [--points 175 100000]``). The xiong2020
blade is cut in the default cell (KR 210, 4 ms controller cycle) in a world made of the
nominal model's effects plus a hidden spindle runout of 0.06 mm and path noise, probed on a
regular plan of the asked number of surface points (the paper's 25 x 7 for 175), and
diagnosed against ``samples/models/nominal.toml`` with the whole library as candidates.
Timed: the simulation (not part of the goal), the diagnosis as a whole and its stages (the
diagnosis's own ``timings``). Goals: 175 points under 10 s, 1e5 points under 60 s (2 cores).
Then the same world measured by a plan of three 175-point runs (a cut, a cut after a 60 s
warm-up, a cut with the arm turned 30 degrees) diagnosed jointly (goal 30 s), and the
suggestion of the next experiment for the single cut with a hidden drift instead of the
runout (``--suggest``'s scoring, 100 x 15 dexels; goal 60 s). The load average is stated.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _plan(n: int) -> tuple[int, int]:
    if n == 175:
        return 25, 7
    nv = max(7, round((n / 10) ** 0.5))
    return max(2, round(n / nv)), nv


def run(n: int) -> dict:
    from cam.part import load_part
    from compensation.diagnose import diagnose
    from compensation.effects import PathRepeatability, SpindleRunout
    from compensation.model import build_effects, load_model
    from compensation.sim import WorldEffect, load_world, simulate
    from robotprog.cell import load_cell
    from robotprog.program import nominal_program

    part = load_part(ROOT / "samples/xiong2020-blade/part.toml")
    cell = load_cell(ROOT / "samples/cells/kr210-flank.toml")
    model = load_model(ROOT / "samples/models/nominal.toml")
    t0 = time.perf_counter()
    program = nominal_program(part, cell)
    t_prog = time.perf_counter() - t0
    world = load_world(ROOT / "samples/worlds/default.toml", part)
    effects = [WorldEffect(e, False) for e in build_effects(model, part, cell)]
    effects += [
        WorldEffect(SpindleRunout(runout=0.06), True),
        WorldEffect(PathRepeatability(sigma=0.005, seed=7), False),
    ]
    world = dataclasses.replace(world, effects=tuple(effects), plan=_plan(n))
    t0 = time.perf_counter()
    sim = simulate(part, cell, world, program, seed=1)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    d = diagnose(part, cell, sim.points, model, program=program)
    t_diag = time.perf_counter() - t0
    # The peer: one full simulation of the model (execution and cut), what every function
    # evaluation of a brute-force candidate fit would cost instead of the contact map.
    from cam.cutsim import simulate_cut
    from compensation.diagnose import predict

    simulate_cut.cache_clear()  # the diagnosis's own cut of this model is memoised
    t0 = time.perf_counter()
    predict(part, program, build_effects(model, part, cell))
    t_full = time.perf_counter() - t0
    return {
        "points": int(max(d.valid_points, d.residual.size)),
        "diagnosed": int(d.residual.size),
        "program_s": round(t_prog, 2),
        "simulate_s": round(t_sim, 2),
        "diagnose_s": round(t_diag, 2),
        "full_simulation_s": round(t_full, 2),
        "stages_s": d.timings,
        "top": d.candidates[0].name if d.candidates else None,
        "verdict": d.verdict[:80],
        "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
    }


def _world(part, cell, model, hidden):
    from compensation.effects import PathRepeatability
    from compensation.model import build_effects
    from compensation.sim import WorldEffect, load_world

    world = load_world(ROOT / "samples/worlds/default.toml", part)
    effects = [WorldEffect(e, False) for e in build_effects(model, part, cell)]
    effects += [
        WorldEffect(hidden, True),
        WorldEffect(PathRepeatability(sigma=0.005, seed=7), False),
    ]
    return dataclasses.replace(world, effects=tuple(effects), plan=(25, 7))


def run_joint() -> dict:
    """Three runs of a plan diagnosed jointly, and the suggestion for one cut of a drift."""
    from cam.part import load_part
    from compensation.diagnose import RunPoints, diagnose
    from compensation.diagnose.suggest import catalogue, competing, suggest
    from compensation.effects import SpindleRunout, ThermalDrift
    from compensation.experiments import Experiment, Plan, configured, histories
    from compensation.model import load_model
    from compensation.sim import simulate
    from compensation.sim.plans import run_plan
    from robotprog.cell import load_cell
    from robotprog.execution import program_cut_length
    from robotprog.program import nominal_program

    part = load_part(ROOT / "samples/xiong2020-blade/part.toml")
    cell = load_cell(ROOT / "samples/cells/kr210-flank.toml")
    model = load_model(ROOT / "samples/models/nominal.toml")
    world = _world(part, cell, model, SpindleRunout(runout=0.06))
    plan = Plan(
        "three",
        (
            Experiment("cut", "cut"),
            Experiment("warm", "cut", warm_s=60.0),
            Experiment("arm30", "cut", phi_deg=30.0),
        ),
    )
    pr = run_plan(part, cell, world, plan)
    setups = [configured(part, cell, r.experiment) for r in pr.measurement.runs]
    hs = histories(pr.measurement.runs, [program_cut_length(p, part) for _, p in setups])
    runs = [
        RunPoints(sim.points, c, p, h, r.label)
        for r, sim, (c, p), h in zip(pr.measurement.runs, pr.results, setups, hs, strict=True)
    ]
    t0 = time.perf_counter()
    d = diagnose(part, cell, runs, model)
    t_joint = time.perf_counter() - t0
    drift = _world(part, cell, model, ThermalDrift(dx=0.06, dy=0.06, tau=4.0))
    program = nominal_program(part, cell)
    sim = simulate(part, cell, drift, program, seed=1)
    d1 = diagnose(part, cell, sim.points, model, program=program, dexels=(100, 15))
    t0 = time.perf_counter()
    ranked = suggest(part, cell, sim.points, d1)
    t_suggest = time.perf_counter() - t0
    return {
        "experiments": len(catalogue()),
        "hypotheses": len(competing(d1)),
        "joint_points": int(d.residual.size),
        "joint_s": round(t_joint, 2),
        "joint_top": d.candidates[0].name if d.candidates else None,
        "suggest_s": round(t_suggest, 2),
        "suggested": ranked[0].key if ranked else None,
        "load": os.getloadavg()[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[175, 100_000])
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args()
    rows = []
    for n in args.points:
        r = run(n)
        rows.append(r)
        print(json.dumps(r))
    lines = [
        "| points | diagnosis (s) | goal (s) | measure / predict / candidates (s) | one full "
        "simulation (s) | ranked first | verdict |",
        "|---:|---:|---:|---|---:|---|---|",
    ]
    for r in rows:
        st = r["stages_s"]
        goal = 10 if r["points"] <= 1000 else 60
        shown = str(r["points"])
        if r["diagnosed"] != r["points"]:
            shown += f" ({r['diagnosed']} diagnosed)"
        lines.append(
            f"| {shown} | {r['diagnose_s']:.1f} | {goal} | {st.get('measure', 0):.1f} / "
            f"{st.get('predict', 0):.1f} / {st.get('candidates', 0):.1f} | "
            f"{r['full_simulation_s']:.1f} | {r['top']} | {r['verdict'][:60]}... |"
        )
    j = run_joint()
    print(json.dumps(j))
    lines.append(
        f"| 3 runs x 175 (joint) | {j['joint_s']:.1f} | 30 | | | {j['joint_top']} | a cut, a "
        "cut after a warm-up, a cut with the arm turned 30 degrees |"
    )
    lines.append(
        f"| suggestion (175) | {j['suggest_s']:.1f} | 60 | | | {j['suggested']} | "
        f"{j['experiments']} experiments x {j['hypotheses']} hypotheses x 2 simulations, "
        "100 x 15 dexels |"
    )
    lines.append("")
    lines.append(
        f"Measured on {rows[0]['machine']} (`python -m tests.benchmarks.diagnose`), "
        f"{time.strftime('%Y-%m-%d')}, load average {j['load']:.1f} at the end."
    )
    from tests.benchmarks.readme import publish

    publish("diagnose", "\n".join(lines), args.update_docs)


if __name__ == "__main__":
    main()
