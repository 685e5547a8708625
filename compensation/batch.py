"""Batch compensation of measured point files (what ``robomill compensate`` runs).

One input point file -> one output folder: the measurement report (aligned points, error
maps, alignment), the compensated tool path (CL file) and robot program (joint CSV, KRL,
RAPID, reachability report), and ``compensation.json``. Inputs run in parallel worker
processes; a failing input is reported with its reason and does not stop the others.
An input whose output folder holds a ``compensation.json`` made from the same bytes of
the input, part and cell files is skipped unless ``force``. Inputs are only read;
every output is written atomically.
"""

from __future__ import annotations

import csv
import glob
import hashlib
import io
import json
import os
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

__all__ = ["SUMMARY_COLUMNS", "BatchResult", "compensate_file", "expand_inputs", "run_batch"]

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


def expand_inputs(items: Iterable[str | Path]) -> list[Path]:
    """Files, folders (their point files, sorted) and glob patterns -> unique paths in the
    order given. ValueError for an item that names nothing."""
    out: list[Path] = []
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
        out += [f for f in found if f not in out]
    return out


def _digest(*paths: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    return h.hexdigest()


def _folder_name(path: Path, taken: set[str]) -> str:
    name = path.stem
    if name in taken:  # same stem in two folders: keep them apart
        name = f"{path.parent.name}_{path.stem}"
    taken.add(name)
    return name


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
    digest = _digest(points_file, part_file, cell_file)
    if not force and stamp.exists():
        try:
            old = json.loads(stamp.read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("inputs_sha256") == digest:
            return {**old["row"], "status": "up to date"}
    try:
        part = load_part(part_file)
        cell = load_cell(cell_file)
        points = load_points(points_file)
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


def _work(args):
    return compensate_file(*args)


@dataclass(frozen=True)
class BatchResult:
    """One summary row per input, in input order, and the summary CSV written."""

    rows: tuple[dict, ...]
    summary: Path

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)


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
    """Compensate every input (files, folders, globs) into ``out_dir/<name>/`` with
    ``jobs`` worker processes, then write ``out_dir/summary.csv``. ``progress`` gets each
    finished row. The same function the CLI calls."""
    from cam import atomic

    files = expand_inputs(inputs)
    out = Path(out_dir)
    taken: set[str] = set()
    tasks = [
        (f, Path(part_file), Path(cell_file), out / _folder_name(f, taken), force) for f in files
    ]
    rows: list[dict] = []
    if jobs <= 1 or len(tasks) <= 1:
        for t in tasks:
            rows.append(_work(t))
            if progress:
                progress(rows[-1])
    else:
        import multiprocessing

        workers = min(jobs, len(tasks), os.cpu_count() or 1)
        # Fresh interpreters: forking a process that holds BLAS and Pinocchio threads can
        # hang; spawn costs an import per worker instead.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            for row in pool.map(_work, tasks):
                rows.append(row)
                if progress:
                    progress(row)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    summary = atomic.write_text(out / "summary.csv", buf.getvalue())
    return BatchResult(tuple(rows), summary)
