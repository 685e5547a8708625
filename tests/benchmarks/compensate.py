"""Benchmark: compensation of measured point files, one file end to end and batch throughput.

Run on demand (``make bench``, or ``python -m tests.benchmarks.compensate``). Point files of
the xiong2020 blade (the paper's 25 x 7 = 175 surface points plus the datum points) are
machined and measured in the default world under different seeds (not timed). Timed:
:func:`compensation.batch.compensate_file` of one file in a fresh process, from import to
the program files (CSV, KRL, RAPID) and the reports, with and without the nominal path and
its IK, which a batch worker plans once and reuses; then :func:`compensation.batch.run_batch`
of all files with 2 worker processes beside the same batch run serially (the peer: one
process), as files per minute. Goal: under 10 s per file.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]
PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
WORLD = ROOT / "samples" / "worlds" / "default.toml"

_ONE = """
import sys, time, warnings
from pathlib import Path
warnings.simplefilter("ignore")
t0 = time.perf_counter()
from compensation.batch import compensate_file
t1 = time.perf_counter()
args = [Path(a) for a in sys.argv[1:5]]
row = compensate_file(*args, force=True)
t2 = time.perf_counter()
row = compensate_file(args[0], args[1], args[2], args[3].with_name("again"), force=True)
t3 = time.perf_counter()
print(row["status"], t1 - t0, t2 - t1, t3 - t2)
"""


def _point_files(n: int, out: Path) -> list[Path]:
    from cam.part import load_part
    from cam.plan import plan_tool_path
    from compensation.sim import load_world, simulate
    from metrology.points import write_points
    from robotprog.cell import load_cell
    from robotprog.ik import solve_path
    from robotprog.program import build_program

    part, cell = load_part(PART), load_cell(CELL)
    world = load_world(WORLD, part)
    cl = plan_tool_path(part, check_grid=(40, 8)).cl
    program = build_program(cell, cl, solve_path(cell, cl.tip, cl.axis))
    files = []
    for k in range(n):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = simulate(part, cell, world, program, seed=world.seed + 100 + k)
        files.append(write_points(out / f"blade-{k:03d}.csv", sim.points))
        print(f"  point file {k + 1}/{n}", flush=True)
    return files


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=8, help="point files in the batch")
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    from compensation.batch import run_batch

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        files = _point_files(args.files, tmp / "points")
        out = subprocess.run(
            [sys.executable, "-c", _ONE, str(files[0]), str(PART), str(CELL), str(tmp / "one")],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        status, t_import, t_first, t_again = out[0], *map(float, out[1:])
        print(
            f"one file: {status}; import {t_import:.2f} s, first {t_first:.2f} s, "
            f"again {t_again:.2f} s",
            flush=True,
        )
        runs = {}
        for jobs in (2, 1):
            t0 = time.perf_counter()
            res = run_batch(files, PART, CELL, tmp / f"batch-{jobs}", jobs=jobs, force=True)
            runs[jobs] = time.perf_counter() - t0
            failed = [r for r in res.rows if r["status"] != "ok"]
            print(f"batch --jobs {jobs}: {runs[jobs]:.1f} s, {len(failed)} failed", flush=True)
    from cam.part import load_part
    from compensation.sim import load_world

    datum = 3 * load_world(WORLD, load_part(PART)).datum_points  # three faces
    table = "\n".join(
        [
            f"Measured by `make bench` on {platform.machine()}, Python "
            f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}; xiong2020-blade, "
            f"175 surface points + {datum} datum points per file, kr210-flank cell; "
            "load average "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the end.",
            "",
            "| what | time | per file |",
            "|---|---:|---:|",
            f"| first file in a fresh process: imports, measure, nominal path + IK, "
            f"compensate, IK, program files, reports | {t_import + t_first:.2f} s "
            f"| {t_import + t_first:.2f} s |",
            f"| the next file in the same process (nominal path reused) | {t_again:.2f} s "
            f"| {t_again:.2f} s |",
            f"| batch of {args.files}, `--jobs 2` | {runs[2]:.1f} s "
            f"| {runs[2] / args.files:.2f} s ({60 * args.files / runs[2]:.0f} files/min) |",
            f"| batch of {args.files}, one process (peer) | {runs[1]:.1f} s "
            f"| {runs[1] / args.files:.2f} s ({60 * args.files / runs[1]:.0f} files/min) |",
        ]
    )
    print(table)
    if args.update_docs:
        update_docs("compensate", table)


if __name__ == "__main__":
    main()
