"""Benchmark: inverse kinematics of a flank path with the phi optimisation.

Run on demand (``make bench`` or ``python -m tests.benchmarks.ik``). 1e3 and 1e4 CL poses
along the twisted blade's tool-axis surface in the default KR 210 cell: robomill's
``solve_path`` (phi by dynamic programming at stations, then warm-started Newton) against
the peer measured in the same run, plain per-pose IK from one fixed start with phi = 0 (no
continuation, no phi choice).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    import warnings

    from cam.cl import tip_points
    from cam.part import load_part
    from cam.plan import plan_tool_path
    from robotprog.cell import load_cell, tool_poses
    from robotprog.ik import ik, solve_path

    cell = load_cell(ROOT / "samples" / "cells" / "kr210-flank.toml")
    part = load_part(ROOT / "samples" / "twisted-blade" / "part.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        axis = plan_tool_path(part, check_grid=(20, 5)).fit.axis
    lines = [
        f"Measured by `make bench` on {platform.machine()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}; twisted-blade path in the kr210-flank cell.",
        "",
        "| CL poses | robomill solve_path (s) | peer: cold per-pose IK, phi = 0 (s) "
        "| peer poses not converged | robomill FK error max (mm) |",
        "|---:|---:|---:|---:|---:|",
    ]
    for n in args.sizes:
        tips, axes = tip_points(axis, np.linspace(0, 1, n), part.surface.q, 0.1)
        t0 = time.perf_counter()
        res = solve_path(cell, tips, axes)
        t_ours = time.perf_counter() - t0
        targets = cell.flange_targets(tool_poses(tips, axes, np.zeros(n)))
        seed = res.q[0]
        t0 = time.perf_counter()
        failed = sum(not ik(cell.robot, T, seed)[1] for T in targets)
        t_peer = time.perf_counter() - t0
        lines.append(
            f"| {n:,} | {t_ours:.2f} | {t_peer:.2f} | {failed} | {res.pos_error.max():.1e} |"
        )
        print(lines[-1], flush=True)
    table = "\n".join(lines)
    print(table)
    if args.update_docs:
        update_docs("ik", table)


if __name__ == "__main__":
    main()
