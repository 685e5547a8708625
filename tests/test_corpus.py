"""The bad-input corpus (tests/corpus/, made by ``python -m tests.corpus.make_corpus``): every
command over bad and odd inputs, in-process, each case in a fresh folder holding copies of
its inputs.

Per case: the exit status of its class (``refused`` 2, ``ok`` 0, ``failure`` 1 with a
FAILURE status or a refusal, ``batch-failed`` 1 with the input listed as failed or a
refusal, ``safe`` 0 or a refusal; tests/corpus/make_corpus.py describes them), a refusal
is one message line that names the file (or option) and the field, never a traceback,
nothing written outside the output folder (the whole temporary tree, the working folder
and the inputs' folder are compared before and after), no input changed, and never exit 0
on an invalid input. A
refusal must come before the work: invalid cases get a few seconds, and a memory cap
turns a request for tens of GB into a failure of the case instead of the machine's.
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import re
import resource
import shutil
import signal
import traceback
from contextlib import contextmanager
from pathlib import Path

import pytest
from click.testing import CliRunner

from compensation.cli import COMMANDS, main

CORPUS = Path(__file__).resolve().parent / "corpus"
CASES = json.loads((CORPUS / "cases.json").read_text())

# Cases that fail today, with the engineer whose part of issue 21 fixes them: strict xfails,
# so a fixed case turns red here until its line is removed. The lead empties this list.
KNOWN_FAILING: dict[str, str] = {}

# CPU seconds a case may take: a refusal comes before the work (the libraries are imported
# up front); a valid case does real work on a tiny input.
INVALID_SECONDS = 4.0
VALID_SECONDS = 60.0
WALL_FACTOR = 8  # the wall-clock limit, for commands that wait instead of working
MEMORY_HEADROOM = 3 << 30  # address space a case may add: a refusal needs none of it
ESCAPE_TARGET = Path("/tmp/robomill-escape")  # where the deepest ../ part name climbs to


# What the commands import when they run: imported once here, so that a case's time limit
# measures the case, not the first import of pinocchio, open3d or matplotlib.
COMMAND_IMPORTS = (
    "cam.cl",
    "cam.part",
    "cam.plan",
    "cam.toolpath",
    "cam.errormap",
    "compensation.batch",
    "compensation.diagnose",
    "compensation.model",
    "compensation.sim",
    "metrology.importers",
    "metrology.report",
    "robotprog.cell",
    "robotprog.dynamics",
    "robotprog.execution",
    "robotprog.export",
    "robotprog.ik",
    "robotprog.program",
    "robotprog.report",
    "robotprog.tracking",
    "matplotlib.pyplot",
    "web.app",
)


@pytest.fixture(scope="module", autouse=True)
def _commands_imported():
    import importlib

    for name in [*COMMAND_IMPORTS, *(m.split(":")[0] for m, _help in COMMANDS.values())]:
        importlib.import_module(name)


class CaseTimeout(BaseException):
    """The case ran past its time: the work was started instead of refusing the input."""


@contextmanager
def time_limit(cpu_seconds: float, wall_seconds: float):
    """Stop the case after ``cpu_seconds`` of this process's CPU time (the measure of work
    done, whatever the machine's load) or ``wall_seconds`` (a command that waits, e.g. a
    server that started)."""

    def ring(signum, frame):
        kind = "CPU" if signum == signal.SIGPROF else "wall-clock"
        limit = cpu_seconds if signum == signal.SIGPROF else wall_seconds
        raise CaseTimeout(f"still running after {limit:g} s of {kind} time")

    old = {sig: signal.signal(sig, ring) for sig in (signal.SIGPROF, signal.SIGALRM)}
    signal.setitimer(signal.ITIMER_PROF, cpu_seconds)
    signal.setitimer(signal.ITIMER_REAL, wall_seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.setitimer(signal.ITIMER_REAL, 0)
        for sig, handler in old.items():
            signal.signal(sig, handler)


@contextmanager
def memory_cap(extra: int):
    """Cap the address space at the current size + ``extra`` bytes (restored after)."""
    vm = next(
        int(line.split()[1]) * 1024
        for line in Path("/proc/self/status").read_text().splitlines()
        if line.startswith("VmSize:")
    )
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = vm + extra if hard == resource.RLIM_INFINITY else min(vm + extra, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def tree(folder: Path) -> dict[str, str]:
    """relative path -> sha1 of every file (and "dir" for every folder) under ``folder``."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), folder)] = "dir"
        for f in filenames:
            p = os.path.join(dirpath, f)
            try:
                out[os.path.relpath(p, folder)] = hashlib.sha1(Path(p).read_bytes()).hexdigest()
            except OSError:
                out[os.path.relpath(p, folder)] = "unreadable"
    return out


def copy_inputs(case: dict, inp: Path, escape: Path) -> dict[str, Path]:
    """Copy the case's files and support files into ``inp`` (layout kept, ``.in`` dropped,
    ``@ESCAPE@`` replaced); the placeholder -> path map of its files."""
    for rel in sorted({*case["files"].values(), *case["support"]}):
        src, dst = CORPUS / "files" / rel, inp / rel.removesuffix(".in")
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
        elif src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            data = src.read_bytes()
            dst.write_bytes(data.replace(b"@ESCAPE@", str(escape).encode()))
    return {k: inp / rel.removesuffix(".in") for k, rel in case["files"].items()}


def output_folder(kind: str, root: Path, inp: Path) -> Path:
    if kind == "fresh":
        return root / "out"
    if kind == "in":
        return inp
    if kind == "foreign":  # a user's own file where robomill is asked to write
        (root / "out").mkdir()
        (root / "out" / "summary.csv").write_text("part,my measurement\nblade,0.12\n")
        return root / "out"
    (root / "blocker").write_text("a file in the way\n")
    return root / "blocker" if kind == "blocker" else root / "blocker" / "sub"


def expand(argv: list[str], files: dict[str, Path], out: Path, inp: Path) -> list[str]:
    values = {**{k: str(v) for k, v in files.items()}, "out": str(out), "in": str(inp)}
    return [re.sub(r"\{(\w+)\}", lambda m: values[m.group(1)], a) for a in argv]


def message_line(stderr: str) -> tuple[str | None, str]:
    """The refusal's one line (``robomill: error: ...`` or click's ``Error: ...``), or None
    with the reason it is not one line."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    ours = [ln for ln in lines if ln.startswith("robomill: error:")]
    clicks = [ln for ln in lines if ln.startswith("Error:")]
    if len(ours) + len(clicks) != 1:
        return None, f"{len(ours) + len(clicks)} error lines in stderr {stderr[-300:]!r}"
    if ours:
        other = [ln for ln in lines if not ln.startswith(("robomill: error:", "robomill: note:"))]
        if other:
            return None, f"more than the message on stderr: {other[:3]!r}"
    return (ours or clicks)[0], ""


def check_refusal(result, names: list[str], hide: str = "") -> str:
    """'' when ``result`` is a clean refusal naming ``names``, else the problem. ``hide``
    (the temporary folder, whose name holds the case's id) is left out of the search."""
    if result.exit_code != 2:
        return f"exit {result.exit_code}, not 2 (refused); output {result.output[-300:]!r}"
    line, why = message_line(result.stderr)
    if line is None:
        return why
    missing = [n for n in names if n not in (line.replace(hide, "TMP") if hide else line)]
    if missing:
        return f"message lacks {missing}: {line[:300]!r}"
    return ""


def batch_failed(result, names: list[str], hide: str = "") -> str:
    """'' when a batch ended with exit 1 and lists its bad input as failed, naming ``names``
    (each input's reason is one line of the batch's output)."""
    if result.exit_code != 1:
        return f"exit {result.exit_code}, not 1; output {result.output[-300:]!r}"
    failed = [
        ln.replace(hide, "TMP") if hide else ln
        for ln in result.output.splitlines()
        if ln.strip().startswith("failed")
    ]
    if not failed:
        return f"no input listed as failed: {result.output[-300:]!r}"
    if not any(all(n in ln for n in names) for ln in failed):
        return f"no failed line names {names}: {failed[:2]!r}"
    return ""


def run_case(case: dict, tmp_path: Path, monkeypatch) -> list[str]:
    """Run one case; the problems found (empty: the case passes)."""
    root = tmp_path / "a" / "b" / "c"  # ../ names climb inside tmp_path
    inp, cwd = root / "in", root / "cwd"
    inp.mkdir(parents=True)
    cwd.mkdir()
    escape = tmp_path / "escape"
    files = copy_inputs(case, inp, escape)
    out = output_folder(case["out"], root, inp)
    argv = expand(case["argv"], files, out, inp)
    inputs = {p: p.read_bytes() for p in inp.rglob("*") if p.is_file()}
    for p in (root / "out" / "summary.csv", root / "blocker"):
        if p.is_file():
            inputs[p] = p.read_bytes()
    before = tree(tmp_path)
    escaped_before = ESCAPE_TARGET.exists()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", "2G")
    valid = case["expect"] in ("ok", "safe")
    hide = str(tmp_path)
    problems = []
    result = None
    try:
        seconds = VALID_SECONDS if valid or case["slow"] else INVALID_SECONDS
        with memory_cap(MEMORY_HEADROOM), time_limit(seconds, WALL_FACTOR * seconds):
            result = CliRunner().invoke(main, argv, catch_exceptions=True)
    except CaseTimeout as exc:
        problems.append(f"timeout: {exc} (the work started instead of a refusal)")
    except MemoryError:
        problems.append("MemoryError escaped the command")
    if result is not None:
        exc = result.exception
        if exc is not None and not isinstance(exc, SystemExit):
            tb = "".join(traceback.format_exception(exc)[-3:]).strip().replace("\n", " | ")
            problems.append(f"traceback: {type(exc).__name__}: {tb[-400:]}")
        elif case["expect"] == "refused":
            if why := check_refusal(result, case["names"], hide):
                problems.append(why)
        elif case["expect"] == "ok":
            if result.exit_code != 0:
                problems.append(f"exit {result.exit_code}, not 0 (ok): {result.output[-300:]!r}")
        elif case["expect"] == "failure":
            fail_ok = result.exit_code == 1 and (
                "FAILURE" in result.output or batch_failed(result, []) == ""
            )
            if not fail_ok and check_refusal(result, []):
                problems.append(
                    f"exit {result.exit_code}, neither FAILURE (1) nor a refusal (2): "
                    f"{result.output[-300:]!r}"
                )
        elif case["expect"] == "batch-failed":
            if batch_failed(result, case["names"], hide) and check_refusal(
                result, case["names"], hide
            ):
                problems.append(
                    "not a failed input nor a refusal: " + batch_failed(result, case["names"], hide)
                )
        elif result.exit_code != 0 and (why := check_refusal(result, [])):
            problems.append(f"neither ok nor a refusal: {why}")
    # nothing written outside the output folder, no input changed
    after = tree(tmp_path)
    out_rel = os.path.relpath(out, tmp_path)
    inside = lambda rel: rel == out_rel or rel.startswith(out_rel + os.sep)  # noqa: E731
    outside = sorted(
        rel
        for rel in set(before) | set(after)
        if before.get(rel) != after.get(rel) and not inside(rel)
    )
    if outside:
        problems.append(f"wrote outside the output folder: {outside[:5]}")
    changed = sorted(
        os.path.relpath(p, tmp_path)
        for p, data in inputs.items()
        if not p.is_file() or p.read_bytes() != data
    )
    if changed:
        problems.append(f"inputs changed: {changed[:5]}")
    if ESCAPE_TARGET.exists() and not escaped_before:
        shutil.rmtree(ESCAPE_TARGET, ignore_errors=True)
        problems.append(f"wrote {ESCAPE_TARGET}")
    if escape.exists():
        problems.append("wrote through an absolute path in a file")
    return problems


def _params():
    for case in CASES:
        marks = [pytest.mark.slow] if case["slow"] else []
        if case["id"] in KNOWN_FAILING:
            marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_FAILING[case["id"]]))
        yield pytest.param(case, id=case["id"], marks=marks)


@pytest.mark.parametrize("case", list(_params()))
def test_corpus_case(case, tmp_path, monkeypatch):
    problems = run_case(case, tmp_path, monkeypatch)
    record = os.environ.get("ROBOMILL_CORPUS_RECORD")
    if record:  # one JSON line per case, for tests/corpus/report.py
        with open(record, "a") as f:
            f.write(json.dumps({"id": case["id"], "problems": problems}) + "\n")
    assert not problems, "; ".join(problems)


def test_corpus_covers_every_command():
    """At least 400 cases, every command of ``robomill --help`` among them, ids unique."""
    commands = {c["argv"][0] for c in CASES}
    assert commands == set(main.list_commands(None))
    assert len(CASES) >= 400
    assert len({c["id"] for c in CASES}) == len(CASES)
    assert set(KNOWN_FAILING) <= {c["id"] for c in CASES}


# The harness itself: each check turns a misbehaving command into a failing case.
def _fake(behaviour: str):
    import click

    @click.command()
    @click.argument("part", type=click.Path(path_type=Path))
    @click.option("-o", "out", type=click.Path(path_type=Path))
    def fake(part, out):
        if behaviour == "writes-cwd":
            Path("stray.txt").write_text("x")
        elif behaviour == "writes-beside-input":
            part.with_name("stray.toml").write_text("x")
        elif behaviour == "changes-input":
            part.write_text(part.read_text() + "# touched\n")
        elif behaviour == "raises":
            raise ValueError("boom")
        elif behaviour == "two-lines":
            click.echo(f"robomill: error: {part}: name: bad", err=True)
            click.echo(f"robomill: error: {part}: name: worse", err=True)
            raise SystemExit(2)
        elif behaviour == "works":  # the work instead of a refusal
            while True:
                sum(range(10000))
        elif behaviour == "refuses":
            click.echo(f"robomill: error: {part}:7: name: bad", err=True)
            raise SystemExit(2)
        out.mkdir(parents=True)
        (out / "inside.txt").write_text("x")

    return fake


@pytest.mark.parametrize(
    "behaviour, expect, found",
    [
        ("writes-cwd", "ok", "wrote outside the output folder"),
        ("writes-beside-input", "ok", "wrote outside the output folder"),
        ("changes-input", "ok", "inputs changed"),
        ("raises", "refused", "traceback: ValueError"),
        ("two-lines", "refused", "2 error lines"),
        ("writes-inside", "refused", "exit 0, not 2"),
        ("refuses", "ok", "exit 2, not 0"),
        ("works", "refused", "timeout: still running after 0.2 s of CPU time"),
        ("writes-inside", "ok", None),
        ("refuses", "refused", None),
    ],
)
def test_harness_finds_each_kind_of_failure(behaviour, expect, found, tmp_path, monkeypatch):
    monkeypatch.setitem(globals(), "main", _fake(behaviour))
    monkeypatch.setitem(globals(), "INVALID_SECONDS", 0.2)
    case = {
        "id": "harness",
        "argv": ["{part}", "-o", "{out}"],
        "files": {"part": "parts/good.toml"},
        "support": [],
        "out": "fresh",
        "expect": expect,
        "names": ["good.toml", "name"],
        "slow": False,
    }
    # No collection of the worker's heap inside the 0.2 s: one took 0.14 s here and once
    # put a case that refuses at once past its limit.
    gc.collect()
    gc.disable()
    try:
        problems = run_case(case, tmp_path, monkeypatch)
    finally:
        gc.enable()
    if found is None:
        assert problems == []
    else:
        assert any(found in p for p in problems), problems
