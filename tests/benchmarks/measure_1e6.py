"""Benchmark: ``robomill measure-report`` of a 1e6-point simulated measurement of a real cut.

Run on demand (``python -m tests.benchmarks.measure_1e6``; ``--update-docs`` writes the
table between docs/performance.md's ``bench:measure_1e6`` markers). The xiong2020 blade is
cut in the default world on the kr210-flank cell and probed on an N_U x N_V plan (default
2000 x 500, the world's ``[sampling]``), once, by ``robomill simulate`` into a temporary
folder. ``robomill measure-report`` then runs in a fresh worker process: the wall time of
the process (imports included), its stages (points file, alignment and split, report
files) and its peak RSS (``resource.getrusage``). Goal: under 60 s and 4 GB on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.benchmarks.readme import publish

ROOT = Path(__file__).resolve().parents[2]
PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
WORLD = ROOT / "samples" / "worlds" / "default.toml"


def _world(path: Path, n_u: int, n_v: int) -> Path:
    """The default world with an n_u x n_v probing plan, written to ``path``."""
    lines = []
    for line in WORLD.read_text().splitlines():
        if line.startswith("n_u ="):
            line = f"n_u = {n_u}"
        elif line.startswith("n_v ="):
            line = f"n_v = {n_v}"
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")
    return path


def _worker(points: str, out: str) -> dict:
    """measure-report's steps in this process, timed one by one."""
    t0 = time.perf_counter()
    from cam.part import load_part
    from metrology.importers import load_points
    from metrology.report import measure, write_measure_report

    t_import = time.perf_counter() - t0
    part = load_part(PART)
    t0 = time.perf_counter()
    pts = load_points(points)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = measure(part, pts)
    t_measure = time.perf_counter() - t0
    t0 = time.perf_counter()
    write_measure_report(part, m, out)
    t_write = time.perf_counter() - t0
    d = m.decomposition
    return {
        "import_s": t_import,
        "load_s": t_load,
        "measure_s": t_measure,
        "write_s": t_write,
        "points": len(m.labels),
        "rejected": len(m.rejected),
        "status": d.status,
        "knots": list(d.interior_knots),
        "steps": len(d.history),
        "z": d.final.corrected.z,
        "sigma_um": d.sigma * 1000,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", default="2000x500", help="probing plan N_UxN_V (default 2000x500)")
    ap.add_argument("--update-docs", action="store_true")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(*args.worker)))
        return
    n_u, n_v = (int(x) for x in args.plan.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        sim = subprocess.run(
            [
                *(sys.executable, "-m", "compensation.cli", "simulate", str(PART)),
                *("--cell", str(CELL), "--world", str(_world(tmp / "world.toml", n_u, n_v))),
                *("-o", str(tmp / "sim")),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        t_sim = time.perf_counter() - t0
        if sim.returncode != 0:
            raise SystemExit(f"simulate failed: {sim.stderr.strip()[-500:]}")
        points = tmp / "sim" / "xiong2020-blade" / "points.csv"
        worker_args = (str(points), str(tmp / "report"))
        t0 = time.perf_counter()
        res = subprocess.run(
            [sys.executable, "-m", "tests.benchmarks.measure_1e6", "--worker", *worker_args],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise SystemExit(f"measure-report failed: {res.stderr.strip()[-500:]}")
        r = json.loads(res.stdout.strip().splitlines()[-1])
    load = os.getloadavg()[0]
    print(json.dumps({"simulate_s": t_sim, "wall_s": wall, "load": load, **r}))
    publish("measure_1e6", _table(n_u, n_v, t_sim, wall, load, r), args.update_docs)


def _table(n_u: int, n_v: int, t_sim: float, wall: float, load: float, r: dict) -> str:
    cpu = platform.processor() or platform.machine()
    return "\n".join(
        [
            f"Measured on {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"{time.strftime('%Y-%m-%d')}, load average {load:.1f} at the end; xiong2020-blade "
            f"in the default world, a {n_u} x {n_v} plan (`robomill simulate`: {t_sim:.0f} s); "
            "measure-report's steps in one fresh process, peak RSS of that process.",
            "",
            "| surface points | wall (s) | imports / points file / align + split / report "
            "files (s) | split: status, (m, n), fits of the last, Z, sigma | gross outliers "
            "| peak RSS (MB) |",
            "|---:|---:|---|---|---:|---:|",
            f"| {r['points']:,} | {wall:.1f} | {r['import_s']:.1f} / {r['load_s']:.1f} / "
            f"{r['measure_s']:.1f} / {r['write_s']:.1f} | {r['status']}, "
            f"({r['knots'][0]}, {r['knots'][1]}), {r['steps']}, {r['z']:.1f}, "
            f"{r['sigma_um']:.1f} um | {r['rejected']:,} | {r['peak_rss_mb']:.0f} |",
        ]
    )


if __name__ == "__main__":
    main()
