"""Benchmark: signed distance with foot points, robomill against trimesh's mesh query.

Run on demand (``make bench``, or ``python -m tests.benchmarks.distance``). Every timing
runs in a fresh worker process so that peak memory (RSS) is that call's own; both methods
get the same points in the same run. Accuracy is measured against the brute-force sampling
reference of the test suite on a subset of the points.

Peer: ``trimesh.proximity.closest_point`` on a tessellation of the same surface whose
measured chord error is at most 0.01 mm (queries chunked by 20,000 points: one call with a
few 1e5 points exhausts trimesh's candidate search). Its sign comes from the face normal.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]
PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
BANDS = {"far": 20.0, "near": 0.5}  # largest |offset| from the surface, mm


def _points(n: int, band: str) -> np.ndarray:
    from cam.part import load_part
    from tests.reference import points_around

    s = load_part(PART).surface
    rng = np.random.default_rng(12345 + n)
    jitter = 2.0 if band == "far" else 0.0
    return points_around(s, rng, n, max_offset=BANDS[band], near_fraction=0.0, jitter=jitter)


def _worker(method: str, n: int, band: str, out: Path) -> None:
    from cam.part import load_part

    s = load_part(PART).surface
    X = _points(n, band)
    if method == "robomill":
        from cam.distance import signed_distance

        signed_distance(s, X[:100])  # warm-up (imports, caches)
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        fp = signed_distance(s, X)
        dt = time.perf_counter() - t0
        d, signed = fp.distance, fp.signed
        extra = {"tangential_residual_max_mm": _tangential(s, fp)}
    else:
        import trimesh

        from cam.surface import tessellate

        tess = tessellate(s, 0.01)
        mesh = tess.mesh
        trimesh.proximity.closest_point(mesh, X[:100])
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        d = np.empty(n)
        signed = np.empty(n)
        for lo in range(0, n, 20000):
            c, dist, tri = trimesh.proximity.closest_point(mesh, X[lo : lo + 20000])
            side = np.einsum("ij,ij->i", X[lo : lo + 20000] - c, mesh.face_normals[tri])
            d[lo : lo + 20000] = dist
            signed[lo : lo + 20000] = np.sign(side) * dist
        dt = time.perf_counter() - t0
        extra = {"faces": len(mesh.faces), "chord_error_mm": tess.chord_error}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    np.save(out, np.column_stack([d, signed]))
    print(
        json.dumps(
            {
                "seconds": dt,
                "peak_rss_mb": peak / 1024,
                "rss_growth_mb": (peak - base) / 1024,
                **extra,
            }
        )
    )


def _tangential(s, fp) -> float:
    d = s.derivatives(fp.u, fp.v)
    r = fp.points - d.S
    tu = np.abs(np.einsum("ij,ij->i", d.Su, r)) / np.linalg.norm(d.Su, axis=1)
    tv = np.abs(np.einsum("ij,ij->i", d.Sv, r)) / np.linalg.norm(d.Sv, axis=1)
    ok = fp.valid
    return float(max(tu[ok].max(initial=0.0), tv[ok].max(initial=0.0)))


def _run(method: str, n: int, band: str, tmp: Path) -> dict:
    out = tmp / f"{method}-{n}-{band}.npy"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "tests.benchmarks.distance",
            "--worker",
            method,
            str(n),
            band,
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    info = json.loads(res.stdout.strip().splitlines()[-1])
    info["values"] = np.load(out)
    return info


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000, 1000000])
    ap.add_argument("--peer-max", type=int, default=1000000, help="largest size for trimesh")
    ap.add_argument("--reference-points", type=int, default=1000)
    ap.add_argument("--update-docs", action="store_true")
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        method, n, band, out = args.worker
        _worker(method, int(n), band, Path(out))
        return

    from cam.part import load_part

    s = load_part(PART).surface
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for band in BANDS:
            for n in args.sizes:
                X = _points(n, band)
                k = min(n, args.reference_points)
                ref, ref_sign, interior = _reference(s, X[:k])
                for method in ("robomill", "trimesh"):
                    if method == "trimesh" and n > args.peer_max:
                        continue
                    info = _run(method, n, band, Path(tmp))
                    d, signed = info.pop("values").T
                    rows.append(
                        {
                            "band": band,
                            "n": n,
                            "method": method,
                            "us_per_point": 1e6 * info["seconds"] / n,
                            **info,
                            "max_err_mm": float(np.max(np.abs(d[:k] - ref))),
                            # Only where the true foot point is interior is a sign defined.
                            "wrong_sign": float(
                                np.mean(np.sign(signed[:k][interior]) != ref_sign[interior])
                            ),
                        }
                    )
                    r = rows[-1]
                    print(
                        f"{band:4s} {n:>8d} {method:9s} {r['seconds']:8.3f} s "
                        f"{r['us_per_point']:8.2f} us/pt  max err {r['max_err_mm']:.2e} mm  "
                        f"wrong sign {100 * r['wrong_sign']:.2f} %  "
                        f"RSS +{r['rss_growth_mb']:.0f} MB",
                        flush=True,
                    )
    table = _table(rows)
    print(table)
    if args.update_docs:
        update_docs("distance", table)


def _reference(s, X):
    """Brute-force distances, the sign from the brute-force foot point's normal, and whether
    that foot point is interior (independent of both methods)."""
    from tests.reference import brute_force_foot_points

    ref, u, v = brute_force_foot_points(s, X)
    d = s.derivatives(u, v)
    n = np.cross(d.Su, d.Sv) * s.outward
    (u0, u1), (v0, v1) = s.domain
    eps = 1e-9
    interior = (u > u0 + eps) & (u < u1 - eps) & (v > v0 + eps) & (v < v1 - eps)
    return ref, np.sign(np.einsum("ij,ij->i", X - d.S, n)), interior


def _table(rows: list[dict]) -> str:
    cpu = platform.processor() or platform.machine()
    lines = [
        f"Measured by `make bench` on {cpu}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}; xiong2020-blade, points up to 20 mm (far) or 0.5 mm "
        "(near) from the surface; errors against brute-force sampling on the first 1000 "
        "points; wrong sign counted where the true foot point is interior; RSS = peak "
        "resident memory added by the call.",
        "",
        "| points | band | time robomill / trimesh (s) | us per point | max error (mm) "
        "| wrong sign | RSS (MB) |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    by = {(r["band"], r["n"], r["method"]): r for r in rows}

    def pair(o, t, key, fmt):
        right = format(t[key], fmt) if t else "not run"
        return f"{format(o[key], fmt)} / {right}"

    for band in BANDS:
        for n in sorted({r["n"] for r in rows}):
            o, t = by.get((band, n, "robomill")), by.get((band, n, "trimesh"))
            if o is None:
                continue
            sign = {k: 100 * r["wrong_sign"] for k, r in (("o", o), ("t", t)) if r}
            lines.append(
                f"| {n:,} | {band} | {pair(o, t, 'seconds', '.3f')} "
                f"| {pair(o, t, 'us_per_point', '.1f')} | {pair(o, t, 'max_err_mm', '.1e')} "
                f"| {sign['o']:.2f} % / "
                + (f"{sign['t']:.2f} %" if t else "not run")
                + f" | {pair(o, t, 'rss_growth_mb', '.0f')} |"
            )
    lines.append("")
    peer = next((r for r in rows if r["method"] == "trimesh"), None)
    if peer:
        lines.append(
            f"trimesh mesh: {peer['faces']} triangles, measured chord error "
            f"{peer['chord_error_mm']:.4f} mm; its sign is that of the nearest face's normal."
        )
    tang = max(r["tangential_residual_max_mm"] for r in rows if r["method"] == "robomill")
    lines.append(
        f"robomill: largest tangential residual at its foot points {tang:.1e} mm "
        "(first-order optimality); no signed distance where an edge holds the foot point."
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
