"""Benchmark: norm-optimal ILC update cost along a long path.

Run on demand (``python -m tests.benchmarks.ilc``). Three Cartesian axes, each a linear
time-varying ARX model (N_m = 3 local models, N_a = 5, N_b = 3, delay 2, interpolated with
hat functions of the distance along the path, as in the elastic-robot paper), V = I,
W = 0.5 I, a 30 Hz zero-phase Q filter at 250 Hz. robomill's banded solve and its Riccati
recursion (the general state-space path) against the dense lifted solve (the peer,
measured in the same run up to ``--dense-max`` samples).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from tests.benchmarks.readme import update_docs

DT = 0.004


def _local(f_servo: float, f_elastic: float, zeta: float = 0.15):
    poles = []
    for f in (f_servo, f_elastic):
        r, th = np.exp(-zeta * 2 * np.pi * f * DT), 2 * np.pi * f * DT
        poles += [r * np.exp(1j * th), r * np.exp(-1j * th)]
    a = np.real(np.poly([*poles, 0.6]))
    b = np.r_[0.0, 0.0, 1.0, 0.5, 0.2, 0.1]
    return b * a.sum() / b.sum(), a


def _axes(N: int):
    from robotprog.ilc import hat_weights, interpolate_arx

    local = [_local(12.0, 31.0), _local(15.0, 30.0), _local(18.0, 32.0)]
    w = hat_weights(np.linspace(0.0, 1.0, N) ** 1.2, 3)  # uneven speed along the path
    return [interpolate_arx(local[k:] + local[:k], w) for k in range(3)]


def _timed(f, repeat: int = 1):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sizes = [500, 1000, 2000, 4000, 10_000, 30_000, 100_000, 300_000, 1_000_000]
    ap.add_argument("--sizes", nargs="+", type=int, default=sizes)
    ap.add_argument("--dense-max", type=int, default=4000)
    ap.add_argument("--riccati-max", type=int, default=100_000)
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    from robotprog.ilc import ZeroPhaseLowpass, convergence_factor, norm_optimal

    rng = np.random.default_rng(7)
    q = ZeroPhaseLowpass(30.0, DT, order=4)
    lines = [
        f"Measured by `python -m tests.benchmarks.ilc` on {platform.machine()}, Python "
        f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}; 3 axes, LTV ARX "
        "(3 local models, 5/3/2), V = I, W = 0.5 I; times in s (best of 3 for updates).",
        "",
        "| samples N (x 3 axes) | banded setup | banded update | banded µs / sample "
        "| Riccati setup | Riccati update | dense lifted solve | largest relative difference |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    per_sample = []
    for N in args.sizes:
        axes = _axes(N)
        e = rng.standard_normal((N, 3)) * 0.1  # mm
        u = np.zeros((N, 3))
        t_bs, ilc = _timed(lambda axes=axes: norm_optimal(axes, V=1.0, W=0.5))
        t_bu, du = _timed(lambda ilc=ilc, e=e, u=u: ilc.update(u, e, q), repeat=3)
        per_sample.append((N, t_bs + t_bu))
        diffs = []
        if N <= args.riccati_max:
            t_rs, ric = _timed(lambda axes=axes: norm_optimal(axes, V=1.0, W=0.5,
                                                              method="riccati"))  # fmt: skip
            t_ru, du_r = _timed(lambda ric=ric, e=e, u=u: ric.update(u, e, q))
            diffs.append(np.abs(du_r - du).max() / np.abs(du).max())
            ric_cols = f"{t_rs:.3f} | {t_ru:.3f}"
            del ric
        else:
            ric_cols = "not run | not run"
        if N <= args.dense_max:

            def dense(axes=axes, e=e):
                # the lifted model is block-diagonal over the axes: one N x N solve each
                out = []
                for k, blk in enumerate(axes):
                    G = blk.lifted()
                    H = G.T @ G + 0.5 * np.eye(len(e))
                    out.append(np.linalg.solve(H, G.T @ e[:, k]))
                return np.column_stack(out)

            t_d, du_d = _timed(dense)
            diffs.append(np.abs(q(u + du_d) - du).max() / np.abs(du).max())
            dense_col = f"{t_d:.2f}"
        else:
            dense_col = "not run"
        diff = f"{max(diffs):.1e}" if diffs else "-"
        us = (t_bs + t_bu) / N * 1e6
        lines.append(
            f"| {N:,} | {t_bs:.3f} | {t_bu:.3f} | {us:.2f} | {ric_cols} | {dense_col} | {diff} |"
        )
        print(lines[-1], flush=True)

    big = [(N, t) for N, t in per_sample if N >= 30_000]  # past the fixed overheads
    if len(big) >= 2:
        slope = np.polyfit(np.log([N for N, _ in big]), np.log([t for _, t in big]), 1)[0]
        lines += ["", f"Banded setup + update scales as N^{slope:.2f} from N = {big[0][0]:,} "
                  f"to {big[-1][0]:,}."]  # fmt: skip
    N = 20_000
    ilc = norm_optimal(_axes(N), V=1.0, W=0.5)
    for pad in ("even", "zero"):
        qp = ZeroPhaseLowpass(30.0, DT, order=4, pad=pad)
        t_s, check = _timed(lambda qp=qp: convergence_factor(ilc, q=qp, method="lanczos"))
        lines.append(
            f"sigma_max(Q(I - L G)) at N = {N:,} x 3 axes, Q padded {pad!r}, by Lanczos "
            f"through the banded solves: {check.sigma:.6f} in {t_s:.1f} s."
        )
    table = "\n".join(lines)
    print(table)
    if args.update_docs:
        update_docs("ilc", table)


if __name__ == "__main__":
    main()
