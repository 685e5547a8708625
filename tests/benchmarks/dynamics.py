"""Benchmark: dynamic execution of the blade's program beside the quasi-static one.

Run on demand (``python -m tests.benchmarks.dynamics``). The xiong2020 blade's nominal
program in the kr210-flank cell (4 ms cycle), executed with the part file's cutting force:
quasi-statically (the joint compliance effect of the robot file's stiffness) and on the
dynamic model (1 kHz servo, flexible joints, the same stiffness), once without process force
and once with the deflection/engagement coupling; goal: a dynamic execution under 30 s.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]


def _deviation_um(T: np.ndarray, T_nominal: np.ndarray) -> str:
    d = np.linalg.norm(T[:, :3, 3] - T_nominal[:, :3, 3], axis=1) * 1000
    return f"{d.mean():.1f} / {d.max():.1f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    from cam.part import load_part
    from cam.plan import plan_tool_path
    from compensation.effects import CuttingForce, JointCompliance
    from robotprog.cell import load_cell
    from robotprog.dynamics import drive_params, execute_dynamic, modes, tcp_frame
    from robotprog.execution import execute
    from robotprog.ik import solve_path
    from robotprog.program import build_program

    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    cell = load_cell(ROOT / "samples" / "cells" / "kr210-flank.toml")
    cl = plan_tool_path(part, check_grid=(40, 8)).cl
    prog = build_program(cell, cl, solve_path(cell, cl.tip, cl.axis))
    T_nom = prog.tcp_path()
    force = CuttingForce.from_material(part.material)
    params = drive_params(cell.robot)

    t0 = time.perf_counter()
    quasi = execute(prog, part, [force, JointCompliance.from_robot(cell.robot)])
    t_quasi = time.perf_counter() - t0
    t0 = time.perf_counter()
    free = execute_dynamic(prog, params=params)
    t_free = time.perf_counter() - t0
    t0 = time.perf_counter()
    dyn = execute_dynamic(prog, part, [force], params=params)
    t_dyn = time.perf_counter() - t0

    path_modes = [modes(cell.robot, q, params, T_flange_tcp=tcp_frame(cell)) for q in prog.q[::200]]
    servo = [m.servo_hz for m in path_modes]
    elastic = [m.elastic_hz for m in path_modes]
    steps = len(dyn.run)
    d_arm = np.linalg.norm(dyn.run.T_tcp_arm[:, :3, 3] - dyn.run.T_tcp_resolver[:, :3, 3], axis=1)
    lines = [
        f"Measured on {platform.machine()} ({os.cpu_count()} cores), Python "
        f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}; xiong2020-blade in "
        f"kr210-flank: {len(prog):,} program samples ({prog.t[-1]:.2f} s at "
        f"{prog.cycle * 1000:g} ms), {steps:,} servo steps at "
        f"{1 / params.servo_dt:g} Hz; part file's cutting force.",
        "",
        "| execution | model runs | time (s) | TCP off the nominal path, mean / max (um) "
        "| coupling converged |",
        "|---|---:|---:|---:|---|",
        f"| quasi-static, joint compliance | {quasi.iterations} | {t_quasi:.2f} | "
        f"{_deviation_um(quasi.T_part_tool, T_nom)} | {quasi.converged} |",
        f"| dynamic, no process force | 1 | {t_free:.2f} | "
        f"{_deviation_um(free.T_part_tool, T_nom)} | - |",
        f"| dynamic, cutting force | {dyn.iterations} | {t_dyn:.2f} | "
        f"{_deviation_um(dyn.T_part_tool, T_nom)} | {dyn.converged} |",
        "",
        f"Linearised modes along the path: servo resonance {min(servo):.2f}-{max(servo):.2f} "
        f"Hz, first elastic mode {min(elastic):.2f}-{max(elastic):.2f} Hz. Arm side against "
        f"resolvers (y_n - y_r, gravity sag compensated on the resolvers): mean "
        f"{d_arm.mean():.3f} mm, max {d_arm.max():.3f} mm.",
    ]
    table = "\n".join(lines)
    print(table)
    if args.update_docs:
        update_docs("dynamics", table)


if __name__ == "__main__":
    main()
