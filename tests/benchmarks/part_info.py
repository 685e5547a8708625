"""Benchmark: ``robomill part-info`` on parts of many control points per curve.

Run on demand (``python -m tests.benchmarks.part_info``; ``--update-docs`` writes the
table between docs/performance.md's ``bench:part_info`` markers). The xiong2020 blade's
two curves are refitted (least squares) as cubic B-splines of N control points each
(``tests.test_scale._refit_part``) and ``robomill part-info --json`` runs on each part in
a fresh process: its wall time, its CPU time and its peak RSS. The row "sample" is the
bundled part itself, the reference. Goal: 2000 control points
per curve under 10 s.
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
from tests.test_scale import XIONG, _refit_part

ROOT = Path(__file__).resolve().parents[2]


def _worker(part: str, out: str) -> dict:
    """part-info in this process: wall and CPU seconds from before the import."""
    t0, c0 = time.perf_counter(), time.process_time()
    from click.testing import CliRunner

    from compensation.cli import main

    res = CliRunner().invoke(main, ["part-info", part, "-o", out, "--json"])
    if res.exit_code != 0:
        raise SystemExit(f"part-info failed: {res.output[-500:]}")
    facts = json.loads(res.output)
    return {
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
        "control_points": facts["surface"]["control_points"][0],
        "triangles": facts["mesh"]["faces"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--update-docs", action="store_true")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(*args.worker)))
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        parts = [("sample", XIONG)]
        for n in args.sizes:
            _refit_part(XIONG, n, tmp / f"part{n}.toml")
            parts.append((str(n), tmp / f"part{n}.toml"))
        for name, part in parts:
            res = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "tests.benchmarks.part_info",
                    "--worker",
                    str(part),
                    str(tmp / f"out-{name}"),
                ],
                cwd=ROOT,
                capture_output=True,
                text=True,
            )
            if res.returncode != 0:
                raise SystemExit(f"part-info on {name} failed: {res.stderr.strip()[-500:]}")
            rows.append((name, json.loads(res.stdout.strip().splitlines()[-1])))
    print(json.dumps(rows))
    publish("part_info", _table(rows), args.update_docs)


def _table(rows) -> str:
    cpu = platform.processor() or platform.machine()
    lines = [
        f"Measured on {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}, load average {os.getloadavg()[0]:.1f} at the end; "
        "`robomill part-info --json` in a fresh process each, imports included.",
        "",
        "| part | control points per curve | triangles | wall (s) | CPU (s) | peak RSS (MB) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, r in rows:
        label = "xiong2020-blade (sample)" if name == "sample" else f"refitted, {name}"
        lines.append(
            f"| {label} | {r['control_points']:,} | {r['triangles']:,} | {r['wall_s']:.2f} "
            f"| {r['cpu_s']:.2f} | {r['peak_rss_mb']:.0f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
