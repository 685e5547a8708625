"""Benchmark: model versus measurement diagnosis (``compensation.diagnose``).

Run on demand (``python -m tests.benchmarks.diagnose [--points 175 100000]``). The xiong2020
blade is cut in the default cell (KR 210, 4 ms controller cycle) in a world made of the
nominal model's effects plus a hidden spindle runout of 0.06 mm and path noise, probed on a
regular plan of the asked number of surface points (the paper's 25 x 7 for 175), and
diagnosed against ``samples/models/nominal.toml`` with the whole library as candidates.
Timed: the simulation (not part of the goal), the diagnosis as a whole and its stages (the
diagnosis's own ``timings``). Goals: 175 points under 10 s, 1e5 points under 60 s (2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
    from compensation.diagnose import predict

    t0 = time.perf_counter()
    predict(part, program, build_effects(model, part, cell))
    t_full = time.perf_counter() - t0
    return {
        "points": int(d.residual.size),
        "program_s": round(t_prog, 2),
        "simulate_s": round(t_sim, 2),
        "diagnose_s": round(t_diag, 2),
        "full_simulation_s": round(t_full, 2),
        "stages_s": d.timings,
        "top": d.candidates[0].name if d.candidates else None,
        "verdict": d.verdict[:80],
        "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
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
        lines.append(
            f"| {r['points']} | {r['diagnose_s']:.1f} | {goal} | {st.get('measure', 0):.1f} / "
            f"{st.get('predict', 0):.1f} / {st.get('candidates', 0):.1f} | "
            f"{r['full_simulation_s']:.1f} | {r['top']} | {r['verdict'][:60]}... |"
        )
    lines.append("")
    lines.append(f"Measured on {rows[0]['machine']} (`python -m tests.benchmarks.diagnose`).")
    from tests.benchmarks.readme import publish

    publish("diagnose", "\n".join(lines), args.update_docs)


if __name__ == "__main__":
    main()
