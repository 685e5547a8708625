"""Benchmark: flank-milling tool paths (fit, cutter locations, envelope check).

Run on demand (``make bench`` or ``python -m tests.benchmarks.toolpath``). For every sample
part: the whole plan (fit + CL + envelope check of the optimised and of the initial path)
with Clarabel and, as the peer, HiGHS solving the same LPs; then the envelope check at
1e4 to 1e6 check points on the xiong2020 blade's path, culled against the uncut
all-poses-times-all-points evaluation (the peer, up to 1e5 points). Times are the best of
``--repeat`` runs, in one process, on the same inputs.
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import publish

ROOT = Path(__file__).resolve().parents[2]


def _best(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--peer-max", type=int, default=100_000)
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    import cam.toolpath as tp_mod
    from cam.envelope import interpolate_poses, swept_distance
    from cam.part import load_part
    from cam.plan import _plan_tool_path, plan_tool_path

    def planned(part):
        _plan_tool_path.cache_clear()  # time the planning, not the memo (cam.memo)
        tp_mod.fit_tool_axis_surface.cache_clear()
        return plan_tool_path(part)

    lines = [
        f"Measured by `make bench` on {platform.machine()}, Python "
        f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}; best of {args.repeat}.",
        "",
        "| part | plan, Clarabel (s) | plan, HiGHS (s) | fit / CL / check (s) | LP steps "
        "| max abs envelope error (um) |",
        "|---|---:|---:|---|---:|---:|",
    ]
    xiong = None
    for path in sorted((ROOT / "samples").glob("*/part.toml")):
        part = load_part(path)
        times = {}
        for solver in ("CLARABEL", "HIGHS"):
            orig = tp_mod._pick_solver
            tp_mod._pick_solver = lambda s, _solver=solver: _solver
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    times[solver], plan = _best(lambda p=part: planned(p), args.repeat)
            finally:
                tp_mod._pick_solver = orig
            if solver == "CLARABEL":
                ref = plan
        sec = ref.seconds
        lines.append(
            f"| {part.name} | {times['CLARABEL']:.2f} | {times['HIGHS']:.2f} "
            f"| {sec['fit']:.2f} / {sec['cl']:.2f} / {sec['check']:.2f} "
            f"| {len(ref.fit.history)} | {ref.check.max_abs * 1000:.2f} |"
        )
        print(lines[-1], flush=True)
        if part.name == "xiong2020-blade":
            xiong = ref
    lines += [
        "",
        "Plan = design checks, initial path, fit, CL poses, and the envelope check of both the "
        "optimised and the initial path.",
        "",
        "| check points | culled (s) | all poses x all points (s) | largest difference (mm) |",
        "|---:|---:|---:|---:|",
    ]
    part = xiong.part
    R, L = part.tool.radius, part.tool.flute_length
    t, a = interpolate_poses(xiong.cl.tip, xiong.cl.axis, L, float(np.sqrt(8 * R * 1e-4)))
    (u0, u1), _ = part.surface.domain
    rng = np.random.default_rng(5)
    for n in args.sizes:
        X = part.surface.evaluate(rng.uniform(u0, u1, n), rng.uniform(0, 1, n))
        reps = args.repeat if n < 1_000_000 else 1
        t_c, d_c = _best(lambda X=X: swept_distance(X, t, a, R, L), reps)
        if n <= args.peer_max:
            t_b, d_b = _best(lambda X=X: swept_distance(X, t, a, R, L, cull=False), 1)
            peer, diff = f"{t_b:.2f}", f"{np.abs(d_c - d_b).max():.1e}"
        else:
            peer, diff = "not run", "-"
        lines.append(f"| {n:,} | {t_c:.2f} | {peer} | {diff} |")
        print(lines[-1], flush=True)
    lines.append("")
    lines.append(f"Envelope check of the xiong2020-blade path: {len(t)} interpolated poses.")
    publish("toolpath", "\n".join(lines), args.update_docs)


if __name__ == "__main__":
    main()
