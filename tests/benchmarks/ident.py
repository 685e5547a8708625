"""Benchmark: system identification on the two-mass plant (15 Hz resonance, 1 kHz).

Run on demand (``python -m tests.benchmarks.ident``; prints a Markdown table; with
``--update-docs`` it writes the table between docs/performance.md's ``bench:ident`` markers, which
docs/performance.md must carry). White input, 2 % white output noise, seeded by the record length.
For each length: our :func:`robotprog.ident.n4sid` against nfoursid's ``NFourSID`` (the
same horizon and order), both timed, with the error of the identified resonance (frequency
and damping ratio) against the true one; then ARX(3, 3, 1), the plain FIR and the TC-kernel
FIR timings. Times are the best of ``--repeat`` runs (wall clock, s). nfoursid runs up to
N = 10000 only: its full SVD allocates an N x N matrix.
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np
import scipy.signal as ssig

from robotprog import ident
from tests.test_ident import DT, two_mass_continuous

NOISE = 0.02  # output noise std relative to the noise-free output's
PEER_MAX = 10_000  # nfoursid's full SVD allocates an N x N matrix (27 GB at N = 60000)


def _plant():
    A, B, C, D, _ = ssig.cont2discrete(two_mass_continuous(), DT, method="zoh")
    return A, B[:, :1], C[:1], D[:1, :1]


def _data(n: int, plant):
    g = np.random.default_rng(n)
    u = g.standard_normal(n)
    _, y, _ = ssig.dlsim((*plant, DT), u[:, None])
    y = y[:, 0]
    return u, y + NOISE * y.std() * g.standard_normal(n)


def _best(fn, repeat: int):
    out, best = None, np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def _resonance_error(model, truth) -> tuple[float, float]:
    found = ident.resonances(model, DT)
    if not found:
        return np.nan, np.nan
    r = min(found, key=lambda x: abs(x.frequency - truth.frequency))
    return (
        100 * (r.frequency / truth.frequency - 1),
        100 * (r.damping / truth.damping - 1),
    )


def run(sizes: list[int], horizon: int, repeat: int, peer: bool) -> str:
    plant = _plant()
    (truth,) = ident.resonances(plant, DT)
    rows = [
        "| N | ours n4sid s | ours df % | ours dzeta % | nfoursid s | nfoursid df % "
        "| nfoursid dzeta % | arx s | fir(100) s | fir tc(100) s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in sizes:
        u, y = _data(n, plant)
        ours, t_ours = _best(lambda u=u, y=y: ident.n4sid(u, y, 3, horizon, dt=DT), repeat)
        df_o, dz_o = _resonance_error(ours, truth)
        if peer and n <= PEER_MAX:
            import pandas as pd

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                from nfoursid.nfoursid import NFourSID

            def nf(u=u, y=y):
                m = NFourSID(pd.DataFrame({"u": u, "y": y}), ["y"], ["u"], num_block_rows=horizon)
                m.subspace_identification()
                return m.system_identification(rank=3)[0]

            model, t_peer = _best(nf, repeat)
            df_p, dz_p = _resonance_error((model.a, model.b, model.c, model.d), truth)
        else:
            t_peer = df_p = dz_p = np.nan
        _, t_arx = _best(lambda u=u, y=y: ident.arx(u, y, 3, 3, 1), repeat)
        _, t_fir = _best(lambda u=u, y=y: ident.fir(u, y, 100), repeat)
        m = min(n, 2000)  # the kernel estimate is for short records
        _, t_tc = _best(lambda u=u, y=y, m=m: ident.fir(u[:m], y[:m], 100, kernel="tc"), 1)
        rows.append(
            f"| {n} | {t_ours:.3f} | {df_o:+.3f} | {dz_o:+.2f} | {t_peer:.3f} | {df_p:+.3f} "
            f"| {dz_p:+.2f} | {t_arx:.4f} | {t_fir:.4f} | {t_tc:.3f} |"
        )
    note = (
        f"\nTwo-mass plant, {truth.frequency:.2f} Hz / zeta {truth.damping:.4f}, white input, "
        f"{100 * NOISE:.0f} % output noise, horizon {horizon}, order 3; fir tc on the first "
        f"min(N, 2000) samples; nfoursid only up to N = {PEER_MAX} (an N x N SVD). "
        f"{platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}."
    )
    return "\n".join(rows) + "\n" + note


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000, 60000])
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-peer", action="store_true", help="skip nfoursid")
    p.add_argument("--update-docs", action="store_true")
    args = p.parse_args(argv)
    table = run(args.sizes, args.horizon, args.repeat, not args.no_peer)
    print(table)
    if args.update_docs:
        from tests.benchmarks.readme import update_docs

        update_docs("ident", table)


if __name__ == "__main__":
    main()
