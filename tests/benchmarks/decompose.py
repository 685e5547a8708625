"""Benchmark: systematic/random decomposition with the residual-corrected Moran test.

Run on demand (``python -m tests.benchmarks.decompose``; ``--update-docs`` writes the table
between docs/performance.md's ``bench:decompose`` markers). Points on the xiong2020 blade: the
paper's 25 x 7 tracker grid for 175 points, uniformly scattered foot points inside the same
inset region above; error = a smooth systematic field (tilt, bow, twist) + white noise of
0.02 mm, or with ``--field wavy`` three periods along u (several refinements). Weights over
the xyz points (mm), exact up to 2000 points and 32 nearest neighbours above.

Every size runs in a fresh worker process, so peak memory (RSS, ``resource.getrusage``) is
that run's own; the weights (KD-tree, k-nearest neighbours, symmetric part) and the
decomposition (every fit and both tests per step) are timed separately.
Peer: ``esda.Moran`` (plain test, randomisation) on the same row-standardised weights, from
a ``libpysal.graph.Graph`` built from our sparse matrix (the conversion timed apart), against
our plain :func:`metrology.moran.moran`; it runs in its own worker under a 10 GB address
space limit, so a size it cannot handle is reported, not fatal.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]
PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
SIGMA = 0.02  # mm
PEER_MEMORY = 10 * 2**30  # bytes of address space for the esda worker


def _field(name: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    if name == "wavy":
        return 0.1 * np.sin(2 * np.pi * 3 * u)
    return 0.15 * u * (1 - 0.5 * v) + 0.05 * np.sin(np.pi * u) * v - 0.04 * v**2


def _points(n: int, field: str):
    """u, v (n,), xyz (n, 3) mm and errors e (n,) mm, seeded by n."""
    from cam.part import load_part
    from metrology.tracker import sampling_grid

    s = load_part(PART).surface
    gu, gv = sampling_grid(s)  # the paper's plan fixes the inset region
    rng = np.random.default_rng(20260 + n)
    if n == gu.size:
        u, v = gu, gv
    else:
        u = rng.uniform(gu.min(), gu.max(), n)
        v = rng.uniform(gv.min(), gv.max(), n)
    e = _field(field, u, v) + rng.normal(0, SIGMA, n)
    return u, v, s.evaluate(u, v), e


def _worker(kind: str, n: int, field: str) -> dict:
    from metrology.decompose import decompose
    from metrology.moran import inverse_distance_weights, moran

    u, v, xyz, e = _points(n, field)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    W = inverse_distance_weights(xyz)
    W.local_symmetric  # noqa: B018 - part of building the weights
    t_weights = time.perf_counter() - t0
    if kind == "robomill":
        t0 = time.perf_counter()
        moran(e, W)
        t_moran = time.perf_counter() - t0
        t0 = time.perf_counter()
        d = decompose(u, v, e, weights=W)
        t_dec = time.perf_counter() - t0
        gu = np.linspace(u.min(), u.max(), 200)
        gv = np.linspace(v.min(), v.max(), 50)
        U, V = np.meshgrid(gu, gv)
        field_rms = float(np.sqrt(np.mean((d.field(U, V) - _field(field, U, V)) ** 2)))
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return {
            "weights_s": t_weights,
            "decompose_s": t_dec,
            "total_s": t_weights + t_dec,
            "moran_s": t_moran,
            "peak_rss_mb": peak / 1024,
            "rss_growth_mb": (peak - base) / 1024,
            "neighbours": W.neighbours,
            "exact": W.exact,
            "steps": len(d.history),
            "knots": list(d.interior_knots),
            "status": d.status,
            "z_corrected": d.final.corrected.z,
            "z_plain": d.final.plain.z,
            "sigma_mm": d.sigma,
            "field_rms_mm": field_rms,
        }
    # The peer: esda's plain Moran test on the same weights and the same values.
    t0 = time.perf_counter()
    ours = moran(e, W)
    t_ours = time.perf_counter() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # third-party import-time deprecations
        import esda
        from libpysal.graph import Graph
    t0 = time.perf_counter()
    g = Graph.from_sparse(W.matrix)
    t_convert = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = esda.Moran(e, g, transformation="r", permutations=0)
    t_esda = time.perf_counter() - t0
    return {
        "moran_s": t_ours,
        "esda_convert_s": t_convert,
        "esda_s": t_esda,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "d_statistic": abs(ours.statistic - ref.I),
        "d_z": abs(ours.z - ref.z_rand),
    }


def _run(kind: str, n: int, field: str) -> dict:
    cmd = [sys.executable, "-m", "tests.benchmarks.decompose", "--worker", kind, str(n), field]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
        return {"failed": tail[:120]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (PEER_MEMORY, PEER_MEMORY))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[175, 10_000, 1_000_000])
    ap.add_argument("--field", choices=["smooth", "wavy"], default="smooth")
    ap.add_argument("--peer-max", type=int, default=1_000_000)
    ap.add_argument("--update-docs", action="store_true")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        kind, n, field = args.worker
        if kind == "esda":
            _limit_memory()
        print(json.dumps(_worker(kind, int(n), field)))
        return

    rows = []
    for n in args.sizes:
        r = _run("robomill", n, args.field)
        p = _run("esda", n, args.field) if n <= args.peer_max else {"failed": "not run"}
        rows.append((n, r, p))
        print(n, json.dumps(r), json.dumps(p), flush=True)
    table = _table(rows, args.field)
    print(table)
    if args.update_docs:
        update_docs("decompose", table)


def _table(rows, field: str) -> str:
    cpu = platform.processor() or platform.machine()
    lines = [
        f"Measured on {cpu}, Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}; "
        f"xiong2020-blade, {field} systematic field + 0.02 mm white noise; weights over xyz "
        "(exact up to 2000 points, 32 nearest neighbours above); peak RSS of the worker "
        "process; esda.Moran (plain test) on the same weights as the peer.",
        "",
        "| points | weights (s) | decomposition (s) | steps | final (m, n) | status "
        "| Z corrected / plain | field RMS error (mm) | peak RSS (MB) "
        "| plain Moran: robomill / esda (s) | esda agreement (I, Z) |",
        "|---:|---:|---:|---:|---|---|---|---:|---:|---|---|",
    ]
    for n, r, p in rows:
        if "failed" in r:
            lines.append(f"| {n:,} | failed: {r['failed']} |||||||||")
            continue
        if "failed" in p:
            peer, agree = f"{r['moran_s']:.3f} / {p['failed']}", "-"
        else:
            peer = (
                f"{r['moran_s']:.3f} / {p['esda_s']:.3f} "
                f"(+ {p['esda_convert_s']:.2f} to build its Graph; {p['peak_rss_mb']:.0f} MB)"
            )
            agree = f"{p['d_statistic']:.0e}, {p['d_z']:.0e}"
        lines.append(
            f"| {n:,} | {r['weights_s']:.3f} | {r['decompose_s']:.3f} | {r['steps']} "
            f"| ({r['knots'][0]}, {r['knots'][1]}) | {r['status']} "
            f"| {r['z_corrected']:.2f} / {r['z_plain']:.2f} | {r['field_rms_mm']:.4f} "
            f"| {r['peak_rss_mb']:.0f} | {peer} | {agree} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
