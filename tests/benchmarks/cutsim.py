"""Benchmark: N-buffer cut simulation throughput.

Run on demand (``make bench`` or ``python -m tests.benchmarks.cutsim``). The xiong2020
blade's nominal path interpolated to about 1e4 poses; 1e4 to 1e6 dexels. robomill's window
search against the exact culled method (the peer, measured in the same run up to
``--peer-max`` dexels); peak memory from the process's resident set.
"""

from __future__ import annotations

import argparse
import platform
import resource
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", nargs="+", default=["200x50", "1000x100", "2000x500"])
    ap.add_argument("--peer-max", type=int, default=10_000)
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    from cam.cutsim import simulate_cut
    from cam.envelope import interpolate_poses
    from cam.part import load_part
    from cam.plan import plan_tool_path

    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    R, L = part.tool.radius, part.tool.flute_length
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    t, a = interpolate_poses(cl.tip, cl.axis, L, 0.0075)
    lines = [
        f"Measured by `make bench` on {platform.machine()}, Python "
        f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}; xiong2020-blade, "
        f"{len(t):,} tool poses.",
        "",
        "| dexels | window search (s) | exact culled (s) | largest difference (mm) "
        "| peak RSS (MB) |",
        "|---:|---:|---:|---:|---:|",
    ]
    for g in args.grids:
        nu, nv = (int(x) for x in g.split("x"))
        t0 = time.perf_counter()
        fast = simulate_cut(part.surface, t, a, R, L, grid=(nu, nv), method="window")
        t_fast = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if nu * nv <= args.peer_max:
            t0 = time.perf_counter()
            exact = simulate_cut(part.surface, t, a, R, L, grid=(nu, nv))
            peer = f"{time.perf_counter() - t0:.2f}"
            diff = f"{np.abs(exact.error - fast.error).max():.1e}"
        else:
            peer, diff = "not run", "-"
        lines.append(f"| {nu * nv:,} | {t_fast:.2f} | {peer} | {diff} | {peak:.0f} |")
        print(lines[-1], flush=True)
    table = "\n".join(lines)
    print(table)
    if args.update_docs:
        update_docs("cutsim", table)


if __name__ == "__main__":
    main()
