"""robomill compensate: point files in parallel, failures reported, reruns skipped.

A handful of files (2 measurements of the machined part, 3 broken), run end to end (the
tests marked slow); the 53-file batch is a benchmark (``python -m tests.benchmarks.batch``)."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

from compensation.batch import SUMMARY_COLUMNS, expand_inputs, run_batch
from compensation.cli import main
from metrology.points import write_points
from tests.conftest import ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"
CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
GOOD = 2
BROKEN = {  # file: what its reason says
    "broken_nan.csv": "nan or infinity",
    "broken_duplicate.csv": "duplicate",
    "broken_short.csv": "",
}


def file_hashes(folder) -> dict:
    """{path relative to ``folder``: sha256} of every file under ``folder``."""
    return {
        p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def write_batch_inputs(sim, folder, good: int) -> None:
    """``good`` measurements of the machined part (the tracker noise of other seeds on
    top of ``sim``'s points) and the three broken files of :data:`BROKEN`, in ``folder``."""
    folder.mkdir(parents=True)
    for k in range(good):
        noise = np.random.default_rng(k).normal(0, 0.01, sim.points.xyz.shape)
        pts = dataclasses.replace(sim.points, xyz=sim.points.xyz + noise)
        write_points(folder / f"part{k:02d}.csv", pts)
    lines = (folder / "part00.csv").read_text().splitlines()
    header = [x for x in lines if x.startswith("#")] + [
        lines[len([x for x in lines if x.startswith("#")])]
    ]
    rows = lines[len(header) :]
    (folder / "broken_nan.csv").write_text(
        "\n".join([*header, rows[0].replace(rows[0].split(",")[2], "nan", 1), *rows[1:]]) + "\n"
    )
    (folder / "broken_duplicate.csv").write_text("\n".join(header + rows + [rows[3]]) + "\n")
    (folder / "broken_short.csv").write_text("\n".join(header + rows[:5]) + "\n")


def compensate_args(inp, out) -> list[str]:
    """``robomill compensate`` of ``inp`` on the xiong blade in the kr210-flank cell."""
    return ["compensate", str(inp), "--part", str(XIONG), "--cell", str(CELL), "-o", str(out)]


def summary_rows(out) -> list[dict]:
    """The rows of ``out/summary.csv``."""
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


@dataclasses.dataclass(frozen=True, eq=False)
class Batch:
    """The input folder and its files' hashes before the run, the output folder, the CLI's
    result with 2 jobs, and right after it the summary rows and the output files' hashes."""

    inp: Path
    before: dict
    out: Path
    res: Result
    table: list[dict]
    outputs: dict


@pytest.fixture(scope="module")
def batch(tmp_path_factory, default_cut) -> Batch:
    tmp = tmp_path_factory.mktemp("batch")
    inp, out = tmp / "in", tmp / "out"
    write_batch_inputs(default_cut("xiong2020-blade"), inp, GOOD)
    before = file_hashes(inp)
    res = CliRunner().invoke(main, [*compensate_args(inp, out), "--jobs", "2"])
    return Batch(inp, before, out, res, summary_rows(out), file_hashes(out))


@pytest.mark.slow
def test_failing_inputs_are_reported_and_the_others_run_on(batch):
    out, res, table = batch.out, batch.res, batch.table
    assert res.exit_code == 1, res.output  # some inputs failed
    assert len(table) == GOOD + len(BROKEN)
    assert tuple(table[0]) == SUMMARY_COLUMNS
    status = {r["input"].split("/")[-1]: r for r in table}
    assert sum(r["status"] == "ok" for r in table) == GOOD
    for name, needle in BROKEN.items():
        assert status[name]["status"] == "failed" and name in status[name]["reason"]
        assert needle in status[name]["reason"].lower()
        assert any(x.split()[:1] == ["failed"] and name in x for x in res.output.splitlines())
    assert all(
        float(r["predicted_mean_abs_after_mm"]) < 0.1 * float(r["mean_abs_before_mm"])
        for r in table
        if r["status"] == "ok"
    )
    report = (out / "part00" / "report.md").read_text()
    assert report.startswith("# Compensation report: xiong2020-blade")
    for image in ("deviation_map.png", "histogram.png", "compensation.png"):
        assert f"]({image})" in report and (out / "part00" / image).stat().st_size > 0


@pytest.mark.slow
def test_a_rerun_skips_the_inputs_that_are_up_to_date(batch):
    inp, out = batch.inp, batch.out
    # A rerun does nothing: every good input is up to date, no output file changes.
    again = CliRunner().invoke(main, compensate_args(inp, out))
    assert again.exit_code == 1
    assert f"{GOOD} up to date" in again.output
    after = file_hashes(out)
    rewritten = ("summary.csv", ".robomill-files")  # the summary, the folder's file list
    assert {k: v for k, v in after.items() if k.name not in rewritten} == {
        k: v for k, v in batch.outputs.items() if k.name not in rewritten
    }
    assert file_hashes(inp) == batch.before  # inputs never modified


@pytest.mark.slow
def test_force_redoes_an_input_that_is_up_to_date(batch, tmp_path):
    inp, mine = batch.inp, tmp_path / "out"
    shutil.copytree(batch.out, mine)
    stamp = mine / "part01" / "compensation.json"
    written = stamp.stat().st_mtime_ns
    skip = CliRunner().invoke(main, compensate_args(inp / "part01.csv", mine))
    assert skip.exit_code == 0 and "1 up to date" in skip.output, skip.output
    assert stamp.stat().st_mtime_ns == written
    res = CliRunner().invoke(main, [*compensate_args(inp / "part01.csv", mine), "--force"])
    assert res.exit_code == 0 and "1 ok" in res.output, res.output
    assert stamp.stat().st_mtime_ns != written
    first = {r["input"]: r for r in batch.table}[str(inp / "part01.csv")]
    assert summary_rows(mine) == [{**first, "output": str(mine / "part01")}]


@pytest.mark.slow
def test_parallel_jobs_give_the_same_rows_as_serial(batch, tmp_path):
    serial = run_batch([batch.inp], XIONG, CELL, tmp_path / "serial", jobs=1)
    parallel = batch.table
    assert [r["input"] for r in serial.rows] == [r["input"] for r in parallel]
    drop = ("output",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in serial.rows] == [
        {k: v for k, v in r.items() if k not in drop} for r in parallel
    ]


def test_expand_inputs_takes_files_folders_and_globs(tmp_path):
    for n in ("a.csv", "b.csv", "c.txt", "notes.md"):
        (tmp_path / n).write_text("x")
    got = expand_inputs([tmp_path / "a.csv", tmp_path, str(tmp_path / "*.txt")])
    assert [p.name for p in got] == ["a.csv", "b.csv", "c.txt"]
    with pytest.raises(ValueError, match="no such file"):
        expand_inputs([tmp_path / "missing.csv"])


def test_an_unexpected_error_fails_that_input_only(tmp_path, monkeypatch, default_cut):
    import compensation.mirror
    from compensation.batch import compensate_file

    sim = default_cut("xiong2020-blade")
    src = tmp_path / "p.csv"
    write_points(src, sim.points)

    def broken(*args, **kwargs):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(compensation.mirror, "compensate_path", broken)
    row = compensate_file(src, XIONG, CELL, tmp_path / "out")
    assert row["status"] == "failed" and "RuntimeError: solver crashed" in row["reason"]
    assert str(src) in row["reason"] and not (tmp_path / "out" / "compensation.json").exists()
