"""Benchmark: import and alignment of measured points, robomill against Open3D's ICP.

Run on demand (``make bench``, or ``python -m tests.benchmarks.alignment``). The xiong2020
blade measured by the simulated tracker (the paper's noise, a seeded pose about 2 m from
the tracker) on a u x v plan of 175, 1e4 and 1e6 surface points plus six points on each
datum face, written as ``points.csv``. Timed: :func:`metrology.importers.load_points` of
that file, the coarse alignment on the datum planes, and the fine point-to-surface
alignment from it. Peer, measured in the same run on the same ball centres from the same
coarse start: Open3D's point-to-plane ICP against a tessellation of the surface (chord
error 0.01 mm, split to 1 mm edges, moved out by the probe radius along its vertex
normals; building that target is not timed). Accuracy: the largest displacement of the
design surface's points under the error of the estimate (mm), and the Mahalanobis distance
of that error under robomill's covariance.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs
from tests.reference import icp_target, point_to_plane_icp

ROOT = Path(__file__).resolve().parents[2]
PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
PLANS = {175: (25, 7), 10_000: (250, 40), 1_000_000: (2500, 400)}
R_PROBE = 3.0


def _measurement(part, n: int, rng):
    """(PointSet in the tracker frame, T_part_tracker, design points (n, 3) part frame)."""
    from cam import se3
    from metrology.points import PointSet
    from metrology.tracker import Tracker, sampling_grid

    s = part.surface
    u, v = sampling_grid(s, *PLANS[n])
    p, nrm = s.evaluate(u, v), s.normals(u, v)
    feats, dp, dn = [], [], []
    for d in part.datums:
        a = np.cross(d.normal, [1.0, 0, 0] if abs(d.normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(d.normal, a)
        ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
        dp.append(d.point + 8.0 * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
        dn.append(np.tile(d.normal, (6, 1)))
        feats += [f"datum_{d.name}"] * 6
    R = se3.exp_se3(np.r_[0, 0, 0, 0.1, -0.25, 0.2])[:3, :3]
    T_tracker_part = se3.from_rotation_translation(R, [1500.0, -900.0, 1000.0])
    probe = Tracker(se3.invert(T_tracker_part), probe_radius=R_PROBE).probe(
        np.vstack([p, *dp]), np.vstack([nrm, *dn]), rng
    )
    width = max(3, len(str(len(u))))
    labels = [f"S{i + 1:0{width}d}" for i in range(len(u))]
    labels += [f"{f.removeprefix('datum_')}{i % 6 + 1:03d}" for i, f in enumerate(feats)]
    pts = PointSet(
        tuple(labels),
        ("surface",) * len(u) + tuple(feats),
        probe.measured,
        probe.t,
        "tracker",
        R_PROBE,
    )
    return pts, se3.invert(T_tracker_part), p


def _errors(T_est, T_true, Q, cov):
    """(largest displacement of Q (mm), Mahalanobis distance under cov) of T_est."""
    from cam import se3

    D = T_est @ se3.invert(T_true)
    disp = float(np.linalg.norm(se3.apply(D, Q) - Q, axis=1).max())
    e = se3.log_se3(T_true @ se3.invert(T_est))
    return disp, float(np.sqrt(e @ np.linalg.solve(cov, e)))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=list(PLANS), choices=list(PLANS))
    ap.add_argument("--peer-max", type=int, default=1_000_000, help="largest size for ICP")
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    from cam.part import load_part
    from metrology.align import coarse_align_datums, fine_align
    from metrology.importers import load_points
    from metrology.points import write_points

    part = load_part(PART)
    target, chord = icp_target(part.surface, R_PROBE)
    datums = [d.name for d in part.datums]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            truth, T_true, Q = _measurement(part, n, np.random.default_rng(2026 + n))
            path = write_points(Path(tmp) / f"points-{n}.csv", truth)
            t0 = time.perf_counter()
            pts = load_points(path, datums=datums, min_surface=6, min_datum=3)
            t_load = time.perf_counter() - t0
            t0 = time.perf_counter()
            coarse = coarse_align_datums(pts, part.datums)
            t_coarse = time.perf_counter() - t0
            idx = pts.select("surface")
            centres = pts.xyz[idx]
            t0 = time.perf_counter()
            fine = fine_align(
                part.surface, centres, coarse.T_part_tracker, probe_radius=pts.probe_radius
            )
            t_fine = time.perf_counter() - t0
            ours = _errors(fine.T_part_tracker, T_true, Q, fine.covariance)
            start = _errors(coarse.T_part_tracker, T_true, Q, fine.covariance)
            row = {
                "n": n,
                "load": t_load,
                "coarse": t_coarse,
                "fine": t_fine,
                "iterations": fine.iterations,
                "status": str(fine.status),
                "ours": ours,
                "start": start,
                "weakest_std": fine.weakest_std,
                "sigma": fine.sigma,
            }
            if n <= args.peer_max:
                t0 = time.perf_counter()
                T_icp, fitness = point_to_plane_icp(target, centres, coarse.T_part_tracker)
                row["icp_time"] = time.perf_counter() - t0
                row["icp"] = _errors(T_icp, T_true, Q, fine.covariance)
                row["icp_fitness"] = fitness
            rows.append(row)
            icp = (
                f"ICP {row['icp_time']:.3f} s, {row['icp'][0]:.2e} mm (M {row['icp'][1]:.2f})"
                if "icp" in row
                else "ICP not run"
            )
            print(
                f"{n:>9,d} points: load {t_load:.3f} s, coarse {t_coarse * 1000:.1f} ms, fine "
                f"{t_fine:.3f} s ({fine.iterations} it., {fine.status}), error "
                f"{ours[0]:.2e} mm (M {ours[1]:.2f}); {icp}",
                flush=True,
            )
    table = _table(rows, len(target.points), chord)
    print(table)
    if args.update_docs:
        update_docs("alignment", table)


def _table(rows: list[dict], target_points: int, chord: float) -> str:
    lines = [
        f"Measured by `make bench` on {platform.machine()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}; xiong2020-blade, the paper's tracker noise, 18 datum "
        "points; error = largest displacement of the design surface under the error of the "
        "pose (mm), M = its Mahalanobis distance under robomill's covariance (6 "
        "coordinates: about 2.4 on average).",
        "",
        "| surface points | load_points (s) | coarse (ms) | fine robomill (s) | iterations "
        "| ICP (s) | error coarse / robomill / ICP (mm) | M robomill / ICP |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        icp_t = f"{r['icp_time']:.3f}" if "icp" in r else "not run"
        icp_e = f"{r['icp'][0]:.3f}" if "icp" in r else "-"
        icp_m = f"{r['icp'][1]:.1f}" if "icp" in r else "-"
        lines.append(
            f"| {r['n']:,} | {r['load']:.3f} | {r['coarse'] * 1000:.1f} | {r['fine']:.3f} "
            f"| {r['iterations']} | {icp_t} | {r['start'][0]:.3f} / {r['ours'][0]:.3f} / "
            f"{icp_e} | {r['ours'][1]:.1f} / {icp_m} |"
        )
    lines.append("")
    lines.append(
        f"ICP target: {target_points:,} points on the tessellation (chord error "
        f"{chord:.4f} mm) moved out by the probe radius. robomill's weakest direction on the "
        f"175-point plan: 1 sigma {rows[0]['weakest_std']:.3f} mm of RMS displacement."
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
