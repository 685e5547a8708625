"""Interrupts: SIGINT / SIGTERM during ``compensate`` (1 and 2 jobs), ``loop`` and
``simulate`` stop every process at once, leave only whole files and a summary of what was
finished, exit 130 / 143 with one line; a rerun finishes the rest. Per-input output
folders that cannot collide; two runs kept out of one output folder.

The real-process tests run ``python -m compensation.cli`` in a session of its own and
watch the output folder (the completion records, ``compensation.json``) or the process's
signal mask, never a fixed sleep. Processes are read from /proc (Linux)."""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import hashlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from compensation.batch import INTERRUPTED, folder_names, run_batch
from compensation.cli import main
from compensation.interrupts import Interrupted, interruptible
from metrology.points import write_points
from tests.conftest import CELL, ROOT

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"
# Four inputs: with 2 jobs and the signal after the second record, both workers are
# mid-input when it comes, and the rerun has inputs of both kinds to skip and finish.
N = 4
LINE = (
    "robomill: interrupted after {k} of {n} inputs; run the same command again to finish the rest"
)

linux = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")


# --- helpers ---------------------------------------------------------------------------


def processes() -> dict[int, tuple[int, int, str]]:
    """{pid: (ppid, process group, state)} of every process now (/proc)."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            state, ppid, pgrp = stat[stat.rindex(")") + 2 :].split()[:3]
            out[int(d)] = (int(ppid), int(pgrp), state)
    return out


def descendants(pid: int) -> set[int]:
    """The processes below ``pid`` now."""
    table, found, todo = processes(), set(), [pid]
    while todo:
        parent = todo.pop()
        kids = {p for p, (pp, _g, _s) in table.items() if pp == parent} - found
        found |= kids
        todo += kids
    return found


def running(pids=(), group: int | None = None) -> set[int]:
    """Of ``pids`` and the members of process ``group``, those not ended (a zombie has
    ended: only its exit status is left for a parent that may never ask)."""
    return {
        p
        for p, (_pp, g, state) in processes().items()
        if (p in pids or g == group) and state not in ("Z", "X")
    }


def wait_for(condition, run: Run, timeout: float = 300.0) -> None:
    """Poll ``condition()`` until true; fail if ``run`` ends first or on ``timeout``."""
    end = time.monotonic() + timeout
    while not condition():
        if not running([run.pid]):
            pytest.fail(f"ended first: {run.stderr()}")
        if time.monotonic() > end:
            run.close()
            pytest.fail("timed out")
        time.sleep(0.02)


def handlers_installed(pid: int) -> bool:
    """Whether ``pid`` catches SIGTERM (Python does not by default: the command's
    interrupt handlers are in place)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(next(x for x in status.splitlines() if x.startswith("SigCgt:")).split()[1], 16)
    return bool(caught >> (signal.SIGTERM - 1) & 1)


# A parent for the run that adopts its orphans (a child subreaper), so that an orphan stays
# visible here instead of going to pid 1 (which may or may not end it).
HARNESS = r"""
import ctypes, subprocess, sys
ctypes.CDLL(None).prctl(36, 1)  # PR_SET_CHILD_SUBREAPER
with open(sys.argv[1], "w") as out, open(sys.argv[2], "w") as err:
    run = subprocess.Popen(sys.argv[3:], stdout=out, stderr=err)
print(run.pid, flush=True)
print(run.wait(), flush=True)
sys.stdin.read()  # stay, the orphans' parent, until the test is done
"""


class Run:
    """``argv`` as a real process below :data:`HARNESS`, in a session of its own:
    ``pid``, :meth:`wait` for its exit status, :meth:`stderr`, :meth:`close` (kills what
    is left of the session)."""

    def __init__(self, argv: list[str], folder: Path):
        folder.mkdir(parents=True, exist_ok=True)
        self._err = folder / "stderr.txt"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        self.harness = subprocess.Popen(
            [sys.executable, "-c", HARNESS, str(folder / "stdout.txt"), str(self._err), *argv],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
            start_new_session=True,
        )
        self.pid = int(self.harness.stdout.readline())

    def wait(self, timeout: float = 60.0) -> int:
        ready, _w, _x = select.select([self.harness.stdout], [], [], timeout)
        if not ready:
            self.close()
            pytest.fail(f"still running after {timeout} s")
        return int(self.harness.stdout.readline())

    def stderr(self) -> str:
        return self._err.read_text()

    def others(self) -> set[int]:
        """Processes of the session still running, but for the harness."""
        return running(group=self.harness.pid) - {self.harness.pid}

    def close(self) -> None:
        for pid in self.others():
            os.kill(pid, signal.SIGKILL)
        self.harness.communicate("")


def robomill(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "compensation.cli", *args]


def compensate_args(inputs, out, jobs: int) -> list[str]:
    return [
        "compensate",
        *map(str, inputs),
        "--part",
        str(XIONG),
        "--cell",
        str(CELL),
        "-o",
        str(out),
        "--jobs",
        str(jobs),
    ]


def records(out: Path) -> int:
    return len(list(out.glob("*/compensation.json")))


def summary(out: Path) -> list[dict]:
    """``out/summary.csv``'s rows, the output folder written relative to ``out``."""
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [{**r, "output": os.path.relpath(r["output"], out)} for r in rows]


def leftovers(folder: Path) -> list[Path]:
    """cam.atomic's temporary files under ``folder``: a write cut short."""
    return [p for p in folder.rglob("*") if p.name.startswith(".") and p.name.endswith(".tmp")]


def file_hashes(folder: Path) -> dict:
    """{path relative to ``folder``: sha256} of robomill's result files under it (of
    ``compensation.json`` without the output folder it names)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.name.startswith(".") and p.name != "summary.csv":
            data = p.read_bytes()
            if p.name == "compensation.json":
                doc = json.loads(data)
                doc["row"].pop("output")
                data = json.dumps(doc, sort_keys=True).encode()
            out[p.relative_to(folder)] = hashlib.sha256(data).hexdigest()
    return out


@dataclasses.dataclass(frozen=True)
class Inputs:
    """``N`` measurements of the machined xiong blade, and an uninterrupted run of them
    (``reference``: its output folder; ``rows``: its summary)."""

    files: tuple[Path, ...]
    reference: Path
    rows: list[dict]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, default_cut) -> Inputs:
    tmp = tmp_path_factory.mktemp("interrupts")
    sim = default_cut("xiong2020-blade")
    files = []
    for k in range(N):  # the tracker noise of other seeds on the one cut
        noise = np.random.default_rng(100 + k).normal(0, 0.01, sim.points.xyz.shape)
        files.append(write_points(tmp / "in" / f"m{k:02d}.csv", _moved(sim.points, noise)))
    ref = tmp / "reference"
    run_batch(files, XIONG, CELL, ref, jobs=1)  # in this process: no workers to start
    return Inputs(tuple(files), ref, summary(ref))


def _moved(points, noise):
    return dataclasses.replace(points, xyz=points.xyz + noise)


def _interrupt(inputs: Inputs, out: Path, jobs: int, sig: int, after: int, files=None):
    """Run compensate, send ``sig`` once ``after`` inputs have their completion record:
    the :class:`Run`, its exit status and stderr, and the processes below it just before
    the signal."""
    files = inputs.files if files is None else files
    run = Run(robomill(compensate_args(files, out, jobs)), out.parent / "run")
    wait_for(lambda: records(out) >= after, run)
    below = descendants(run.pid)
    os.kill(run.pid, sig)
    return run, run.wait(), run.stderr(), below


def _check_interrupted(inputs: Inputs, out: Path, stderr: str, after: int) -> set[str]:
    """The interrupted run's summary: the inputs finished so far as in the uninterrupted
    run (their folders whole), the others marked interrupted; one line on stderr naming
    how many. Returns the finished inputs."""
    rows = summary(out)
    ref = {r["input"]: r for r in inputs.rows}
    done = {r["input"] for r in rows if r["status"] != INTERRUPTED}
    assert len(rows) == len(ref) and len(done) >= after
    assert stderr.strip().splitlines() == [LINE.format(k=len(done), n=len(ref))]
    for r in rows:
        if r["input"] in done:
            assert r == ref[r["input"]]
            assert (out / r["output"] / "compensation.json").exists()
        else:
            assert set(r.values()) == {r["input"], INTERRUPTED, r["output"], ""}
    assert not leftovers(out)
    return done


def _check_resumed(inputs: Inputs, out: Path, done: set[str], files=None) -> None:
    """The rerun: the finished inputs skipped, all listed once, as the uninterrupted
    run's summary says; every result file as the uninterrupted run wrote it."""
    files = inputs.files if files is None else files
    res = CliRunner().invoke(main, compensate_args(files, out, 1))
    assert res.exit_code == 0, res.output
    assert f"{len(done)} up to date" in res.output
    names = {str(f) for f in files}
    expect = [
        {**r, "status": "up to date" if r["input"] in done else r["status"]}
        for r in inputs.rows
        if r["input"] in names
    ]
    assert summary(out) == expect
    ref = {
        k: v for k, v in file_hashes(inputs.reference).items() if str(k.parts[0]) in _folders(files)
    }
    assert file_hashes(out) == ref
    assert not leftovers(out)


def _folders(files) -> set[str]:
    return set(folder_names(files))


# --- a batch interrupted and finished ----------------------------------------------------


@linux
@pytest.mark.slow
def test_sigterm_stops_every_worker_and_a_rerun_finishes_the_rest(inputs, tmp_path):
    out = tmp_path / "out"
    run, status, stderr, below = _interrupt(inputs, out, 2, signal.SIGTERM, after=2)
    assert status == 143, stderr
    assert len(below) >= 2  # the workers (and multiprocessing's resource tracker)
    end = time.monotonic() + 5.0
    while (running(below) or run.others()) and time.monotonic() < end:
        time.sleep(0.05)
    left = running(below) | run.others()
    run.close()
    assert not left
    done = _check_interrupted(inputs, out, stderr, after=2)
    assert len(done) < N  # the workers were mid-input: the rerun has some to finish
    _check_resumed(inputs, out, done)


@linux
@pytest.mark.slow
def test_sigint_stops_a_serial_batch_and_a_rerun_finishes_the_rest(inputs, tmp_path):
    out, files = tmp_path / "out", inputs.files[:2]
    run, status, stderr, _below = _interrupt(inputs, out, 1, signal.SIGINT, 1, files)
    assert status == 130, stderr
    run.close()
    rows = summary(out)
    assert len(rows) == 2 and rows[-1]["status"] == INTERRUPTED  # the signal came before it
    done = {r["input"] for r in rows if r["status"] != INTERRUPTED}
    assert stderr.strip().splitlines() == [LINE.format(k=len(done), n=2)]
    ref = {r["input"]: r for r in inputs.rows}
    assert all(r == ref[r["input"]] for r in rows if r["input"] in done)
    assert not leftovers(out)
    _check_resumed(inputs, out, done, files)


# --- loop and simulate --------------------------------------------------------------------


@linux
@pytest.mark.parametrize(
    ("command", "sig"),
    [
        (["simulate", str(XIONG), "--cell", str(CELL)], signal.SIGINT),
        (["loop", str(XIONG), "--cell", str(CELL), "--iterations", "1"], signal.SIGTERM),
    ],
    ids=["simulate-int", "loop-term"],
)
def test_a_signal_stops_loop_and_simulate_with_one_line(command, sig, tmp_path):
    out = tmp_path / "out"
    run = Run(robomill([*command, "-o", str(out)]), tmp_path / "run")
    wait_for(lambda: handlers_installed(run.pid), run, timeout=120)
    os.kill(run.pid, sig)
    status, stderr = run.wait(), run.stderr()
    left = run.others()
    run.close()
    assert status == 128 + sig, stderr
    assert stderr.strip().splitlines() == [
        "robomill: interrupted; the files written are whole, run the same command again"
    ]
    assert not left
    assert not leftovers(tmp_path)


@linux
def test_a_worker_dies_with_its_parent(tmp_path):
    worker = (
        "import os, time; from compensation.interrupts import init_worker; "
        "init_worker(os.getppid()); print('ready', flush=True); time.sleep(60)"
    )
    parent = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {worker!r}])"
    run = Run([sys.executable, "-c", parent], tmp_path)
    out = tmp_path / "stdout.txt"
    wait_for(lambda: out.exists() and out.read_text() == "ready\n", run, timeout=60)
    below = descendants(run.pid)
    assert len(below) == 1
    os.kill(run.pid, signal.SIGKILL)  # no handler of the parent's can stop its worker
    run.wait()
    end = time.monotonic() + 5.0
    while running(below) and time.monotonic() < end:
        time.sleep(0.02)
    left = running(below)
    run.close()
    assert not left


def test_an_interrupted_write_leaves_no_partial_file(tmp_path, monkeypatch):
    from cam import atomic

    def fsync(fd):  # the signal arrives in the middle of the write
        os.kill(os.getpid(), signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(Interrupted) as caught, interruptible():
        atomic.write_text(tmp_path / "a.csv", "x" * 100_000)
    assert caught.value.exit_status == 143
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is before  # the old handler is back


# --- output folders ----------------------------------------------------------------------


def test_inputs_of_one_name_in_other_folders_get_their_own_output_folder(tmp_path):
    runs = [tmp_path / f"cut{k}" / "run" / "points.csv" for k in (1, 2, 3)]
    assert folder_names(runs) == [f"cut{k}__run__points" for k in (1, 2, 3)]
    assert folder_names(runs) == folder_names(runs)  # stable
    assert folder_names([runs[1]]) == ["points"]  # inputs in one folder keep their stem
    assert folder_names([tmp_path / "a.csv", tmp_path / "b.csv"]) == ["a", "b"]
    same_stem = folder_names([tmp_path / "a.csv", tmp_path / "a.ply", tmp_path / "b.csv"])
    assert len(set(same_stem)) == 3 and same_stem[2] == "b"
    assert all(n.startswith("a-") and len(n) == 10 for n in same_stem[:2])
    odd = folder_names([tmp_path / "x" / "..." / "p.csv", tmp_path / "y" / "summary.csv.csv"])
    assert len(set(odd)) == 2 and "summary.csv" not in odd
    assert all("/" not in n and not n.startswith(".") and ".." not in n for n in odd)


def test_a_batch_of_same_named_inputs_lists_each_in_its_own_folder(tmp_path):
    # Broken inputs fail at once: the summary still names each one's folder.
    files = []
    for k in (1, 2, 3):
        f = tmp_path / "in" / f"cut{k}" / "run" / "points.csv"
        f.parent.mkdir(parents=True)
        f.write_text("# robomill-points v1\nlabel,feature,x,y,z\n")
        files.append(f)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, compensate_args([tmp_path / "in" / "*" / "run" / "*"], out, 1))
    assert res.exit_code == 1, res.output
    rows = summary(out)
    assert [r["input"] for r in rows] == [str(f) for f in files]
    assert [r["output"] for r in rows] == [f"cut{k}__run__points" for k in (1, 2, 3)]
    assert all(r["status"] == "failed" for r in rows)


def test_a_batch_into_a_folder_another_run_holds_is_refused(tmp_path):
    inp, out = tmp_path / "in.csv", tmp_path / "out"
    inp.write_text("# robomill-points v1\nlabel,feature,x,y,z\n")  # refused before it is read
    out.mkdir()
    with open(out / ".robomill.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        res = CliRunner().invoke(main, compensate_args([inp], out, 2))
    assert res.exit_code == 2, res.output
    assert "in use by another robomill run" in res.output
    assert sorted(p.name for p in out.iterdir()) == [".robomill.lock"]
