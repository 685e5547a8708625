"""Benchmark: ``robomill compensate`` of 53 point files, 3 of them broken, with 2 jobs.

Run on demand (``make bench``, or ``python -m tests.benchmarks.batch``). The inputs (not
timed): 50 measurements of the xiong2020 blade cut in the default world (its points with
the tracker noise of 50 other seeds on top) and the three broken files of
``tests/test_batch.py`` (a NaN, a duplicate label, too few points). Timed: the batch
through the CLI with ``--jobs 2``, and the rerun that finds every good input up to date.
Checked and reported (the suite checks the same on a handful of files): 53 summary rows, 50
ok, each broken file failed with its reason, every predicted mean |e| under a tenth of the
measured one, the first report and its images, a rerun that changes no output file and
inputs never modified. Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from click.testing import CliRunner

from tests.test_batch import (
    BROKEN,
    CELL,
    XIONG,
    compensate_args,
    file_hashes,
    summary_rows,
    write_batch_inputs,
)

WORLD = Path(__file__).resolve().parents[2] / "samples" / "worlds" / "default.toml"


def _checks(res, again, table, out, outputs, inputs_same, good) -> list[tuple[str, bool]]:
    """(what, passed) for each check of the old 53-file suite test."""
    status = {r["input"].split("/")[-1]: r for r in table}
    report = (out / "part00" / "report.md").read_text()
    after = file_hashes(out)
    return [
        ("exit status 1 (some inputs failed)", res.exit_code == 1),
        (f"{good + len(BROKEN)} summary rows", len(table) == good + len(BROKEN)),
        (f"{good} ok", sum(r["status"] == "ok" for r in table) == good),
        *(
            (
                f"{name} failed, its reason names it and says {needle!r}",
                status[name]["status"] == "failed"
                and name in status[name]["reason"]
                and needle in status[name]["reason"].lower(),
            )
            for name, needle in BROKEN.items()
        ),
        (
            "predicted mean |e| < 0.1 x measured, every ok row",
            all(
                float(r["predicted_mean_abs_after_mm"]) < 0.1 * float(r["mean_abs_before_mm"])
                for r in table
                if r["status"] == "ok"
            ),
        ),
        (
            "part00/report.md and its images",
            report.startswith("# Compensation report: xiong2020-blade")
            and all(
                f"]({im})" in report and (out / "part00" / im).stat().st_size > 0
                for im in ("deviation_map.png", "histogram.png", "compensation.png")
            ),
        ),
        (
            f"rerun: exit status 1, {good} up to date",
            again.exit_code == 1 and f"{good} up to date" in again.output,
        ),
        (
            "rerun: no output file changed (summary.csv aside)",
            {k: v for k, v in after.items() if k.name != "summary.csv"}
            == {k: v for k, v in outputs.items() if k.name != "summary.csv"},
        ),
        ("inputs never modified", inputs_same),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--good", type=int, default=50, help="good point files in the batch")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    args = ap.parse_args(argv)

    from cam.part import load_part
    from compensation.cli import main as cli
    from compensation.sim import load_world, simulate
    from robotprog.cell import load_cell

    part = load_part(XIONG)
    sim = simulate(part, load_cell(CELL), load_world(WORLD, part))
    n = args.good + len(BROKEN)
    with tempfile.TemporaryDirectory() as tmp:
        inp, out = Path(tmp) / "in", Path(tmp) / "out"
        write_batch_inputs(sim, inp, args.good)
        before = file_hashes(inp)
        run = [*compensate_args(inp, out), "--jobs", str(args.jobs)]
        t0 = time.perf_counter()
        res = CliRunner().invoke(cli, run)
        t_batch = time.perf_counter() - t0
        table, outputs = summary_rows(out), file_hashes(out)
        t0 = time.perf_counter()
        again = CliRunner().invoke(cli, run)
        t_again = time.perf_counter() - t0
        checks = _checks(res, again, table, out, outputs, file_hashes(inp) == before, args.good)
    print(
        f"Measured on {platform.machine()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}; xiong2020-blade, kr210-flank cell; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the end."
    )
    print(
        f"batch of {n} files ({len(BROKEN)} broken), --jobs {args.jobs}: {t_batch:.1f} s "
        f"({t_batch / n:.2f} s a file, {60 * n / t_batch:.0f} files/min)"
    )
    print(f"rerun, every good input up to date: {t_again:.1f} s")
    for what, ok in checks:
        print(f"  {'ok    ' if ok else 'FAILED'}  {what}")
    failed = sum(not ok for _, ok in checks)
    print(f"{len(checks) - failed}/{len(checks)} checks passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
