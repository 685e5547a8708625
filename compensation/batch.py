"""Batch compensation of measured point files (what ``robomill compensate`` runs).

One input point file -> one output folder (:func:`folder_names`: its path relative to the
inputs' common folder): the measurement report (aligned points, error maps, alignment),
the compensated tool path (CL file) and robot program (joint CSV, KRL, RAPID,
reachability report), and ``compensation.json``, written last: the input's completion
record. Inputs run in parallel worker processes; a failing input is reported with its
reason and does not stop the others. An input whose output folder holds a
``compensation.json`` made from the same bytes of the input, part and cell files is
skipped unless ``force``, so a rerun after an interrupt finishes the rest. Inputs are
only read; every output is written atomically. SIGINT / SIGTERM stop every worker at
once and write the summary of the inputs finished so far (:class:`BatchInterrupted`).
"""

from __future__ import annotations

import contextlib
import csv
import glob
import hashlib
import io
import json
import os
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from cam.outdir import safe_name
from cam.threads import ENV_VAR as THREADS_VAR
from cam.threads import thread_count
from compensation.interrupts import (
    Interrupted,
    init_worker,
    interruptible,
    run_in_worker,
    stop_processes,
)

__all__ = [
    "INTERRUPTED",
    "SUMMARY_COLUMNS",
    "BatchInterrupted",
    "BatchResult",
    "compensate_file",
    "expand_inputs",
    "folder_names",
    "run_batch",
    "run_pool",
]

SUMMARY_COLUMNS = (
    "input",
    "status",
    "reason",
    "output",
    "alignment_status",
    "alignment_rms_mm",
    "mean_abs_before_mm",
    "max_abs_before_mm",
    "predicted_mean_abs_after_mm",
    "predicted_max_abs_after_mm",
    "patches",
    "moran_z",
)
_SUFFIXES = (".csv", ".txt", ".ply", ".pcd", ".xyz")
INTERRUPTED = "interrupted"
"""The status of an input that had not finished when the batch was interrupted."""
_SEP = "__"  # joins the folders of an input's relative path in its output folder's name
_RESERVED = {"summary.csv"}  # beside the input folders in the output folder


def expand_inputs(items: Iterable[str | Path]) -> list[Path]:
    """Files, folders (their point files, sorted) and glob patterns -> unique paths (one
    per file, however it is spelled) in the order given. ValueError for an item that
    names nothing."""
    out: list[Path] = []
    seen: set[str] = set()
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in _SUFFIXES)
        elif p.exists():
            found = [p]
        else:
            found = [Path(x) for x in sorted(glob.glob(str(item)))]
        if not found:
            raise ValueError(f"{item}: no such file, folder or matching files")
        for f in found:
            key = os.path.realpath(f)
            if key not in seen:
                seen.add(key)
                out.append(f)
    return out


def folder_names(files: Sequence[str | Path]) -> list[str]:
    """One output folder name per input file, the same for the same inputs: its path
    relative to the inputs' common folder without the suffix, each part made safe
    (:func:`cam.outdir.safe_name`) and joined by ``__`` (``cut1/run/points.csv`` ->
    ``cut1__run__points``; inputs in one folder keep their stem). Names that would still
    coincide (``a.csv`` and ``a.ply``) get ``-`` and 8 hex digits of the SHA-256 of the
    relative path."""
    paths = [Path(os.path.abspath(f)) for f in files]
    if not paths:
        return []
    root = Path(os.path.commonpath([p.parent for p in paths]))
    rels = [p.relative_to(root) for p in paths]
    names = [_SEP.join(safe_name(x) for x in (*r.parent.parts, r.stem)) for r in rels]
    count = Counter(names)
    names = [
        f"{n}-{hashlib.sha256(r.as_posix().encode()).hexdigest()[:8]}"
        if count[n] > 1 or n in _RESERVED
        else n
        for n, r in zip(names, rels, strict=True)
    ]
    # A tagged name may meet an input's own name: the later ones get their index too.
    taken: set[str] = set()
    for i, n in enumerate(names):
        if n in taken:
            names[i] = n = f"{n}-{i}"
        taken.add(n)
    return names


def _digest(*paths: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    return h.hexdigest()


def _finished_row(points_file: Path, part_file: Path, cell_file: Path, out_dir: Path):
    """The summary row of the completion record ``out_dir/compensation.json`` if it was
    made from the same bytes of the input, part and cell files, else None."""
    stamp = out_dir / "compensation.json"
    if not stamp.exists():
        return None
    try:
        old = json.loads(stamp.read_text())
        digest = _digest(points_file, part_file, cell_file)
    except (OSError, ValueError):
        return None
    if not isinstance(old, dict) or old.get("inputs_sha256") != digest:
        return None
    return old.get("row") if isinstance(old.get("row"), dict) else None


def compensate_file(
    points_file: Path, part_file: Path, cell_file: Path, out_dir: Path, force: bool = False
) -> dict:
    """Measure one point file, compensate and write its folder; a summary row (see
    :data:`SUMMARY_COLUMNS`). Bad input gives status "failed" with the reason."""
    from cam.errors import InputFileError
    from cam.part import load_part
    from compensation.mirror import COMPENSATION_PATCHES, compensate_path
    from compensation.report import write_compensation
    from metrology.importers import load_points
    from metrology.report import measure
    from robotprog.cell import load_cell
    from robotprog.ik import IKError
    from robotprog.program import program_like

    row = dict.fromkeys(SUMMARY_COLUMNS, "")
    row.update(input=str(points_file), output=str(out_dir))
    stamp = out_dir / "compensation.json"
    old = None if force else _finished_row(points_file, part_file, cell_file, out_dir)
    if old is not None:
        return {**old, "status": "up to date"}
    digest = _digest(points_file, part_file, cell_file)
    try:
        part = load_part(part_file)
        cell = load_cell(cell_file)
        points = load_points(points_file, datums=[d.name for d in part.datums])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            m = measure(part, points, max_patches=COMPENSATION_PATCHES)
            ok = m.valid
            region = ((m.u[ok].min(), m.u[ok].max()), (m.v[ok].min(), m.v[ok].max()))
            nominal, nominal_ik = _nominal(part, cell)
            comp = compensate_path(part, m.decomposition.field, nominal, region=region)
        # The arm as on the nominal path, where the measured part was cut (outside the
        # capture, which records what the measurement and the path fit warn of).
        prog, sol = program_like(cell, comp.path.cl, nominal.cl, nominal_ik)
    except (InputFileError, IKError, ValueError) as exc:
        msg = str(exc).replace("\n", " ")
        row.update(
            status="failed", reason=msg if str(points_file) in msg else f"{points_file}: {msg}"
        )
        return row
    except Exception as exc:  # one input must not stop the batch; say what happened
        row.update(status="failed", reason=f"{points_file}: {type(exc).__name__}: {exc}")
        return row
    write_compensation(out_dir, part, m, comp, prog, sol, points_file.name)
    s, last = comp.summary(), m.decomposition.history[-1]
    e = m.error[m.valid]
    row.update(
        status="ok",
        reason="; ".join(sorted({str(w.message) for w in caught})),
        alignment_status=str(m.alignment.status),
        alignment_rms_mm=f"{m.alignment.rms:.6f}",
        mean_abs_before_mm=f"{abs(e).mean():.6f}",
        max_abs_before_mm=f"{abs(e).max():.6f}",
        predicted_mean_abs_after_mm=f"{s['predicted_after']['mean_abs_mm']:.6f}",
        predicted_max_abs_after_mm=f"{s['predicted_after']['max_abs_mm']:.6f}",
        patches=str(m.decomposition.patches),
        moran_z=f"{last.corrected.z:.3f}",
    )
    from cam import atomic

    record = {"inputs_sha256": digest, "row": row, "compensation": s, **m.summary()}
    atomic.write_text(stamp, json.dumps(record, indent=2) + "\n")  # last: marks it done
    return row


_NOMINAL: dict = {}


def _nominal(part, cell):
    """The nominal path of a part and its IK in the cell, once per worker process."""
    from cam.plan import plan_tool_path
    from robotprog.ik import solve_path
    from robotprog.program import NOMINAL_CHECK_GRID

    key = (part.name, cell.name)
    if key not in _NOMINAL:
        # The IK only: the compensated program is solved in its configuration, the
        # nominal program itself is never needed here.
        tp = plan_tool_path(part, check_grid=NOMINAL_CHECK_GRID)
        _NOMINAL[key] = tp, solve_path(cell, tp.cl.tip, tp.cl.axis)
    return _NOMINAL[key]


def _init_pool_worker(parent_pid: int, threads: int) -> None:
    """A batch worker: :func:`init_worker`, and its share of the cores for the threads of
    the array work (``ROBOMILL_THREADS``)."""
    os.environ[THREADS_VAR] = str(threads)
    init_worker(parent_pid)


def _work_in_worker(fn, args, rule):
    """``fn(*args)`` in a worker process, under the parent's output-folder rule if it had
    one."""
    with rule if rule is not None else contextlib.nullcontext():
        return run_in_worker(fn, *args)


@dataclass(frozen=True)
class BatchResult:
    """One summary row per input, in input order, and the summary CSV written."""

    rows: tuple[dict, ...]
    summary: Path

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)


class BatchInterrupted(Interrupted):
    """SIGINT / SIGTERM during :func:`run_batch`, after its workers were stopped and the
    summary was written: ``result`` (the unfinished inputs' status :data:`INTERRUPTED`),
    ``done`` and ``total`` inputs; ``str()`` is the line the CLI prints."""

    def __init__(self, signum: int, result: BatchResult):
        self.result = result
        self.total = len(result.rows)
        self.done = sum(r["status"] != INTERRUPTED for r in result.rows)
        super().__init__(
            signum,
            f"interrupted after {self.done} of {self.total} inputs; run the same command "
            "again to finish the rest",
        )


def run_batch(
    inputs: Iterable[str | Path],
    part_file: str | Path,
    cell_file: str | Path,
    out_dir: str | Path,
    *,
    jobs: int = 1,
    force: bool = False,
    progress: Callable[[dict], None] | None = None,
) -> BatchResult:
    """Compensate every input (files, folders, globs) into ``out_dir/<name>/``
    (:func:`folder_names`) with ``jobs`` worker processes, then write
    ``out_dir/summary.csv``, one row per input in input order. ``progress`` gets each
    finished row. The same function the CLI calls.

    Inside an output-folder guard (:class:`cam.outdir.OutputFolder`) the inputs are
    protected and the workers obey its rule. SIGINT / SIGTERM (main thread): the workers
    are stopped at once, the summary lists the inputs finished so far (those whose
    completion record was written count) and the others as :data:`INTERRUPTED`, and
    :class:`BatchInterrupted` is raised; a rerun skips what was finished."""
    from cam import outdir

    files = expand_inputs(inputs)
    outdir.protect(*files)
    out = Path(out_dir)
    tasks = [
        (f, Path(part_file), Path(cell_file), out / name, force)
        for f, name in zip(files, folder_names(files), strict=True)
    ]
    rows: list[dict | None] = [None] * len(tasks)
    started = time.time_ns()

    def finished(i: int, row: dict) -> None:
        rows[i] = row
        if progress:
            progress(row)

    with interruptible():
        try:
            if jobs <= 1 or len(tasks) <= 1:
                for i, t in enumerate(tasks):
                    finished(i, compensate_file(*t))
            else:
                run_pool(compensate_file, tasks, jobs, finished)
        except Interrupted as exc:
            for i, t in enumerate(tasks):  # a record written just before the stop counts
                if rows[i] is None:
                    done = _finished_row(*t[:4])
                    if done and (t[3] / "compensation.json").stat().st_mtime_ns < started:
                        done = {**done, "status": "up to date"}  # not reached this time
                    rows[i] = done or {
                        **dict.fromkeys(SUMMARY_COLUMNS, ""),
                        "input": str(t[0]),
                        "status": INTERRUPTED,
                        "output": str(t[3]),
                    }
            raise BatchInterrupted(exc.signum, _write_summary(out, rows)) from None
    return _write_summary(out, rows)


def run_pool(fn: Callable, tasks: list, jobs: int, finished: Callable[[int, object], None]) -> None:
    """``fn(*task)`` for each of ``tasks`` (tuples) in at most ``jobs`` worker processes
    (fresh interpreters, each with its share of the cores' threads; ``fn`` a module-level
    function), ``finished(index, result)`` in the parent as each ends. On any exception
    (an interrupt, a task's own) the workers are stopped before it propagates. The batch's
    pool, also for other many-job work (``robomill reproduce``)."""
    import multiprocessing

    from cam import outdir

    workers = max(1, min(jobs, len(tasks), os.cpu_count() or 1))

    # Fresh interpreters: forking a process that holds BLAS and Pinocchio threads can
    # hang; spawn costs an import per worker instead.
    ctx = multiprocessing.get_context("spawn")
    threads = max(1, thread_count() // workers)  # the cores shared out, not multiplied
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_init_pool_worker,
        initargs=(os.getpid(), threads),
    )
    rule = outdir.active()
    futures: dict = {}
    try:
        futures = {pool.submit(_work_in_worker, fn, t, rule): i for i, t in enumerate(tasks)}
        for fut in as_completed(futures):
            finished(futures[fut], fut.result())
    except BaseException:
        # The pool's own shutdown waits for running tasks: stop the workers first (the
        # executor's process table; Python 3.14 has terminate_workers() for it).
        stop_processes(list((getattr(pool, "_processes", None) or {}).values()))
        for fut, i in futures.items():  # results that arrived meanwhile
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                finished(i, fut.result())
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _write_summary(out: Path, rows: Sequence[dict]) -> BatchResult:
    from cam import atomic

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return BatchResult(tuple(rows), atomic.write_text(out / "summary.csv", buf.getvalue()))
