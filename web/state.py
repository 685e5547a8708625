"""The state and the actions of robomill's browser UI, with no viser in them.

:class:`Workspace` holds what the page shows (part, cell, world, measured points, their
measurement, the user's model and its diagnosis, the compensation iterations) and offers
the actions a user takes: load files chosen from the data folders, measure, diagnose,
add or remove an effect of the model or let the diagnosis select them, run a compensation
iteration, export. Every action catches bad input and failures into a readable
:attr:`Workspace.error` instead of raising, so the page shows the file, line and problem
and goes on. Long actions run one at a time on a worker thread (:meth:`Workspace.submit`);
listeners get the names of the parts of the state that changed, so the viser layer
re-renders only those. Several browser tabs share one workspace.

Files are only ever chosen from the lists of :meth:`Workspace.choices` (:mod:`web.files`);
a name that is not listed is refused, never opened. The steps themselves (planning,
simulating, measuring, compensating, exporting) are the functions of :mod:`web.pipeline`.
Units: mm, s, rad, part frame.
"""

from __future__ import annotations

import queue
import threading
import traceback
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from cam.errors import InputFileError
from web import pipeline
from web.files import KINDS, DataFiles, Sources
from web.pipeline import Iteration, Selection, StepFailed

__all__ = ["Workspace"]

# What has to be redone when a source changes (:meth:`Workspace._update` keeps the order).
_DOWNSTREAM = {
    "part": {"part", "cell", "world", "program", "points", "measurement", "diagnosis"},
    "cell": {"cell", "program", "points", "measurement", "diagnosis"},
    "world": {"world", "points", "measurement", "diagnosis"},
    "points": {"points", "measurement", "diagnosis"},
    "model": {"model", "diagnosis"},
}


@dataclass
class _Status:
    text: str = "idle"
    progress: float = 1.0
    busy: bool = False
    error: str | None = None
    notes: list[str] = field(default_factory=list)


class Workspace:
    """Application state and actions of the UI (see the module docstring).

    data_dirs : folders whose files can be chosen; out_dir : where simulated points and
    exports go (also listed); tolerance : mm, the band on the colour bar; diagnosis : the
    diagnosis backend (an object with ``load_model``, ``diagnose`` and, for
    :meth:`select_effects`, ``select_effects`` as in ``compensation.diagnose``); None
    imports that module lazily when first needed;
    background : run :meth:`submit` on a worker thread (False: at once, for tests).
    """

    def __init__(
        self,
        data_dirs: Sequence[str | Path],
        out_dir: str | Path,
        *,
        tolerance: float = 0.05,
        diagnosis=None,
        background: bool = True,
    ) -> None:
        self.out_dir = Path(out_dir).resolve()
        self.data_dirs = tuple(dict.fromkeys(Path(d).resolve() for d in (*data_dirs, out_dir)))
        self.tolerance = float(tolerance)
        self._backend = diagnosis
        self._backend_reason: str | None = None
        self._lock = threading.RLock()
        self._listeners: list[Callable[[frozenset[str]], None]] = []
        self._jobs: queue.SimpleQueue | None = None
        if background:
            # A daemon thread, not an executor: stopping the UI must not wait for a
            # simulation half done (outputs are written atomically, nothing is left torn).
            self._jobs = queue.SimpleQueue()
            self._worker = threading.Thread(target=self._work, name="robomill-ui", daemon=True)
            self._worker.start()
        self._catalog = DataFiles(self.data_dirs)
        self._status = _Status()
        self.sources = Sources()
        self.part = None
        self.cell = None
        self.world = None
        self.nominal = None  # ToolPath of the nominal program
        self.nominal_ik = None  # its PathIK
        self.program = None  # RobotProgram that cut the measured part
        self.points = None  # PointSet (tracker frame)
        self.points_file: Path | None = None  # where the measured points are
        self.simulation = None  # Simulation, when the points came from the world
        self.measurement = None  # metrology.report.Measurement
        self.model = None
        self.diagnosis = None
        self.effect_history: list[tuple[str, float]] = []  # (change, residual RMS mm)
        self.selection: Selection | None = None  # when the model's last change was one
        self.iterations: list[Iteration] = []
        self.pending = None  # (CompensatedPath, RobotProgram, PathIK) for the measured part
        self.exported: list[Path] = []
        self._fields: list = []  # systematic fields compensated so far (simulated loop)
        self._nominal_cache: dict = {}
        self.refresh_files()

    # --- status and listeners --------------------------------------------------------

    def subscribe(self, listener: Callable[[frozenset[str]], None]) -> None:
        """Call ``listener(topics)`` after every change; topics name what changed: files,
        part, cell, world, program, points, measurement, model, diagnosis, iterations,
        export, status."""
        self._listeners.append(listener)

    def _notify(self, *topics: str) -> None:
        t = frozenset(topics)
        for fn in list(self._listeners):
            try:
                fn(t)
            except Exception:  # a broken view must not break the state
                traceback.print_exc()

    @property
    def status(self) -> str:
        return self._status.text

    @property
    def progress(self) -> float:
        """Fraction done of the running action (1 when idle)."""
        return self._status.progress

    @property
    def busy(self) -> bool:
        return self._status.busy

    @property
    def error(self) -> str | None:
        """The last problem, readable (file, line and field for bad files), or None."""
        return self._status.error

    @property
    def notes(self) -> tuple[str, ...]:
        """Warnings of the last action (e.g. a compensated radial depth out of range)."""
        return tuple(self._status.notes)

    def say(self, text: str) -> None:
        """Show ``text`` as the status (from outside an action)."""
        self._say(text)

    def _say(self, text: str, progress: float | None = None) -> None:
        self._status.text = text
        if progress is not None:
            self._status.progress = float(np.clip(progress, 0.0, 1.0))
        self._notify("status")

    @staticmethod
    def _fail(message: str) -> None:
        raise StepFailed(message)

    @contextmanager
    def _action(self, name: str):
        """Run one action: busy while it runs, warnings into the notes, every failure into
        :attr:`error` (never raised)."""
        with self._lock:
            self._status.busy, self._status.error = True, None
            self._status.notes = []
            self._say(name, 0.0)
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    yield
                found = {str(w.message) for w in caught} | set(self._status.notes)
                self._status.notes = sorted(found)
                self._say("ready", 1.0)
            except (StepFailed, InputFileError) as exc:
                self._status.error = str(exc)
                self._say(f"stopped: {exc}")
            except Exception as exc:  # the page must show what happened, not die
                self._status.error = f"{name}: {type(exc).__name__}: {exc}"
                self._say(f"stopped: {self._status.error}")
            finally:
                self._status.busy = False
                self._status.progress = 1.0
                self._notify("status")

    def submit(self, action: str, *args, **kwargs) -> Future:
        """Run the action named ``action`` (a method of this class) on the worker thread,
        after the ones already queued; returns its future (its result: the action's)."""
        fn = getattr(self, action)
        f: Future = Future()
        if self._jobs is None:
            f.set_result(fn(*args, **kwargs))
            return f
        self._status.busy = True
        self._notify("status")
        self._jobs.put((f, fn, args, kwargs))
        return f

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            f, fn, args, kwargs = job
            if not f.set_running_or_notify_cancel():
                continue
            try:
                f.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # the actions catch their own; this is a bug
                f.set_exception(exc)

    def close(self, timeout: float | None = 5.0) -> None:
        """Stop the worker thread after the running action, waiting at most ``timeout`` s
        (None: as long as it takes); actions still queued are dropped."""
        if self._jobs is None:
            return
        while True:  # cancel what has not started
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                break
            if job is not None:
                job[0].cancel()
        self._jobs.put(None)
        self._worker.join(timeout)

    # --- files (web.files.DataFiles over the data folders) ----------------------------

    def refresh_files(self) -> None:
        """List the data folders again (new exports and simulated points appear)."""
        self._catalog.refresh()
        self._notify("files")

    def label(self, path: Path | None) -> str:
        """How a file is named in the page: relative to the data folder holding it (with
        that folder's name in front), else its full path."""
        return self._catalog.label(path)

    def choices(self, kind: str) -> list[str]:
        """Names of the files of ``kind`` the page offers (:data:`web.files.NONE` first for
        the optional kinds)."""
        return self._catalog.choices(kind)

    def resolve(self, kind: str, name: str | Path | None) -> Path | None:
        """The listed file called ``name`` (a name from :meth:`choices`, or a path that is in
        the lists); InputFileError for anything else, so no typed path is ever opened."""
        return self._catalog.resolve(kind, name)

    def allow(self, kind: str, path: str | Path) -> Path:
        """Add a file named on the command line to the ``kind`` list (it may lie outside the
        data folders) and return its resolved path."""
        p = self._catalog.allow(kind, path)
        self._notify("files")
        return p

    # --- actions ---------------------------------------------------------------------

    def load(self, **names) -> bool:
        """Choose files by kind (``part=``, ``cell=``, ``points=``, ``model=``,
        ``world=``: names from :meth:`choices`, listed paths, or :data:`web.files.NONE`)
        and work out what follows from them: the nominal path and robot program, the
        simulated cut when no points are given but a world is, the measurement, the
        diagnosis. Only what depends on a changed file is redone. Returns False (with
        :attr:`error` set) on a problem."""
        with self._action("loading"):
            bad = set(names) - set(KINDS)
            if bad:
                self._fail(f"unknown file kind(s): {', '.join(sorted(bad))}")
            new = {k: self.resolve(k, v) for k, v in names.items()}
            changed = {k for k, p in new.items() if getattr(self.sources, k) != p}
            self.sources = replace(self.sources, **new)
            todo: set[str] = set()
            for k in changed:
                todo |= _DOWNSTREAM[k]
            if "part" in todo or "cell" in todo or "world" in todo or "points" in todo:
                self._reset_loop()
            self._clear(todo)
            try:
                self._update(todo)
            finally:  # on a problem too: what was cleared is no longer shown
                self._notify(*todo, "iterations", "files")
            return True
        return False

    def _clear(self, todo: set[str]) -> None:
        """Forget what is to be redone, so that a failure leaves nothing stale behind."""
        if "part" in todo:
            self.part = None
        if "cell" in todo:
            self.cell = None
        if "program" in todo:
            self.nominal = self.nominal_ik = self.program = None
        if "world" in todo:
            self.world = None
        if "points" in todo:
            self.points = self.points_file = self.simulation = None
        if "measurement" in todo:
            self.measurement = None
        if "model" in todo:
            self.model = None
        if "diagnosis" in todo:
            self.diagnosis = self.selection = None
            self.effect_history = []

    def _reset_loop(self) -> None:
        self._fields, self.iterations, self.pending = [], [], None

    def _update(self, todo: set[str]) -> None:
        from cam.part import load_part

        s = self.sources
        if "part" in todo:
            if s.part is None:
                self._fail("choose a part file")
            self._say("reading the part", 0.02)
            self.part = load_part(s.part)
            self._notify("part")
        if "cell" in todo or "part" in todo:
            self._load_cell()
        if "world" in todo:
            from compensation.sim.world import load_world

            self.world = None if s.world is None else load_world(s.world, self.part)
            self._notify("world")
        if "points" in todo:
            self._get_points()
        if "measurement" in todo:
            self._measure()
        if "model" in todo:
            self._load_model()
        if "diagnosis" in todo:
            self._diagnose(restart=True)

    def _load_cell(self) -> None:
        from robotprog.cell import load_cell

        if self.sources.cell is None:
            self._fail("choose a cell file")
        self._say("reading the cell", 0.05)
        self.cell = load_cell(self.sources.cell)
        self._notify("cell")
        # The same files (same bytes on disk) give the same path: reselecting a part after
        # a problem, or another point file, does not plan again.
        key = tuple((str(p), p.stat().st_mtime_ns) for p in (self.sources.part, self.sources.cell))
        if key not in self._nominal_cache:
            self._nominal_cache.clear()  # one pair is enough to keep
            self._nominal_cache[key] = pipeline.plan_nominal(
                self.part, self.cell, self.sources, self._say
            )
        self.nominal, self.nominal_ik, self.program = self._nominal_cache[key]
        self._notify("program")

    def _get_points(self) -> None:
        from metrology.importers import load_points

        if self.sources.points is not None:
            self._say("reading the measured points", 0.3)
            datums = None if self.part is None else [d.name for d in self.part.datums]
            self.points = load_points(self.sources.points, datums=datums)
            self.points_file = self.sources.points
        elif self.world is not None:
            self._simulate(self.program, 0)
        self._notify("points")

    def _writing(self):
        """The output-folder guard of one writing action (:class:`cam.outdir.OutputFolder`
        on :attr:`out_dir`, the chosen files its inputs): inside ``robomill ui``'s own guard
        it only protects them; a workspace used as a library gets the lock, the refusal of
        foreign files and the checked writes that every command has."""
        from cam.outdir import OutputFolder

        inputs = [p for p in vars(self.sources).values() if p is not None]
        return OutputFolder(self.out_dir, inputs=inputs, command="ui")

    def _simulate(self, program, k: int) -> None:
        """Cut and probe a fresh blank with ``program`` in the world (cut k), its points
        in the output folder (:func:`web.pipeline.simulate_cut`)."""
        with self._writing():
            sim, self.points_file = pipeline.simulate_cut(
                self.part, self.cell, self.world, program, k, self.out_dir, self.sources, self._say
            )
        self.simulation, self.points = sim, sim.points
        self.refresh_files()

    def _measure(self) -> None:
        self.measurement = None
        if self.points is None:
            self._notify("measurement")
            return
        self.measurement = pipeline.measure_points(
            self.part, self.points, self.points_file, self._say
        )
        if not self.iterations:
            self.iterations = [self._iteration(0)]
        self._notify("measurement", "iterations")

    def _iteration(self, k: int, predicted: float | None = None) -> Iteration:
        return pipeline.iteration_of(
            k, self.measurement, self.simulation, self.points_file, predicted
        )

    def _get_backend(self):
        if self._backend is None and self._backend_reason is None:
            self._backend, self._backend_reason = pipeline.diagnosis_backend()
        return self._backend

    @property
    def diagnosis_available(self) -> tuple[bool, str | None]:
        """(whether a diagnosis backend is there, why not)."""
        return self._get_backend() is not None, self._backend_reason

    def _load_model(self) -> None:
        self.model = None
        if self.sources.model is not None:
            backend = self._get_backend()
            if backend is None:
                self._fail(self._backend_reason or "no diagnosis module")
            self._say("reading the model", 0.8)
            self.model = backend.load_model(self.sources.model)
        self._notify("model")

    def _progress(self, *args, doing: str = "diagnosing") -> None:
        """Progress callback for the diagnosis: messages (str) and fractions (0..1)."""
        for a in args:
            if isinstance(a, str):
                self._status.text = f"{doing}: {a}"
            elif isinstance(a, int | float) and 0 <= a <= 1:
                self._status.progress = 0.85 + 0.15 * float(a)
        self._notify("status")

    def _diagnose(self, restart: bool, change: str | None = None, start=None) -> None:
        self.diagnosis = self.selection = None
        if self.model is None or self.points is None or self.measurement is None:
            if restart:
                self.effect_history = []
            self._notify("diagnosis")
            return
        self._say("diagnosing the model against the measurement", 0.85)
        backend = self._get_backend()
        d = backend.diagnose(
            self.part,
            self.cell,
            self.points,
            self.model,
            progress=self._progress,
            **pipeline.diagnosis_extras(backend, self.program, self.measurement, start),
        )
        self.diagnosis = d
        label = pipeline.model_label(self.model)
        if restart or not self.effect_history:
            self.effect_history = [(label, float(d.rms))]
        else:
            self.effect_history = [*self.effect_history, (change or label, float(d.rms))]
        self._notify("model", "diagnosis")

    def diagnose(self) -> bool:
        """Diagnose the current model against the measurement again."""
        with self._action("diagnosing"):
            self._diagnose(restart=True)
            return True
        return False

    def add_effect(self, name: str) -> bool:
        """Add the candidate effect ``name`` to the model, refit and update the maps; the
        residual RMS gets a new point."""
        with self._action(f"adding {name}"):
            if self.model is None:
                self._fail("load a model first")
            if name in self.model.effects:
                self._fail(f"{name} is already in the model")
            # The refit starts from the effect's fit in the diagnosis before (start_for).
            before = self.diagnosis
            start_for = getattr(before, "start_for", None)
            start = start_for(name) if start_for is not None else None
            # A variant's settings (a transmission error's joint and order), when it has any.
            settings_for = getattr(before, "settings_for", None)
            settings = settings_for(name) if settings_for is not None else None
            extra = {"settings": settings} if settings else {}
            self.model = self.model.with_effect(name, **extra)
            self._diagnose(restart=False, change=f"+ {name}", start=start)
            return True
        return False

    def remove_effect(self, name: str) -> bool:
        """Remove the effect ``name`` from the model, refit and update the maps."""
        with self._action(f"removing {name}"):
            if self.model is None or name not in self.model.effects:
                self._fail(f"{name} is not in the model")
            self.model = self.model.without_effect(name)
            self._diagnose(restart=False, change=f"- {name}")
            return True
        return False

    def select_effects(self) -> bool:
        """Let the diagnosis choose the effects (the backend's ``select_effects``, as
        ``robomill diagnose --select``): forward selection with a backward check from the
        current model, each step refitted through full re-simulation. The model and the
        diagnosis become the last step's, the residual RMS gets a point per step ("+ NAME",
        "- NAME"), :attr:`selection` holds the path; a selection that adds nothing says
        why in the notes."""
        with self._action("selecting effects"):
            if self.model is None:
                self._fail("load a model first")
            if self.points is None or self.measurement is None:
                self._fail("measure a part first")
            backend = self._get_backend()
            select = getattr(backend, "select_effects", None)
            if select is None:
                self._fail("the diagnosis module has no effect selection (select_effects)")
            self.selection = None
            self._say("selecting effects: forward, with a backward check", 0.85)
            refit = select(
                self.part,
                self.cell,
                self.points,
                self.model,
                progress=partial(self._progress, doing="selecting effects"),
                **pipeline.diagnosis_extras(backend, self.program, self.measurement),
            )
            sel = pipeline.selection_of(refit, getattr(backend, "SELECT_STEPS", None))
            last = refit.steps[-1]
            self.model, self.diagnosis, self.selection = last.model, last, sel
            self.effect_history = [*(self.effect_history or sel.path[:1]), *sel.path[1:]]
            if sel.added_nothing:
                self._status.notes.append(f"selection added nothing: {sel.stopped}")
            self._notify("model", "diagnosis")
            return True
        return False

    def _plan_compensation(self):
        """(CompensatedPath, RobotProgram, PathIK) for the measured part, planned once per
        measurement (:func:`web.pipeline.plan_compensation`)."""
        if self.pending is not None:
            return self.pending
        if self.measurement is None:
            self._fail("measure a part first")
        self.pending = pipeline.plan_compensation(
            self.part,
            self.cell,
            self.nominal,
            self.nominal_ik,
            self._fields,
            self.measurement,
            self.sources.cell,
            self._say,
        )
        return self.pending

    def compensate(self) -> bool:
        """One compensation iteration. In a simulated world: compensate, cut a fresh blank
        with the compensated program, measure it and diagnose again (the loop of
        ``robomill loop``, one step at a time). With measured points only: the compensated
        program and its predicted error (export it, cut, and load the new points)."""
        with self._action("compensating"):
            if self.measurement is None:
                self._fail("measure a part first")
            # Recut in the world only when the world cut the measured part too.
            simulated = self.simulation is not None and self.world is not None
            if not simulated and self.iterations and self.iterations[-1].measured_mean_abs is None:
                self._fail(
                    "a further iteration needs a measurement of the recut part: export the "
                    "program, cut and probe, and load the new point file"
                )
            comp, program, _ = self._plan_compensation()
            predicted = float(np.nanmean(np.abs(comp.predicted)))
            k = len(self.iterations)
            if not simulated:
                self.iterations = [
                    *self.iterations,
                    Iteration(k, None, None, None, None, predicted),
                ]
                self._notify("iterations")
                return True
            self._fields = [*self._fields, self.measurement.decomposition.field]
            self.program, self.pending = program, None
            self._notify("program")
            self._simulate(program, k)
            self._notify("points")
            self._measure()
            self.iterations = [*self.iterations, self._iteration(k, predicted)]
            prev = self.iterations[-2].measured_mean_abs
            if prev is not None and self.iterations[-1].measured_mean_abs > prev:
                self._status.notes.append(
                    "the measured error rose: a further iteration would mirror mostly what does "
                    "not repeat"
                )
            self._notify("iterations")
            self._diagnose(restart=True)
            return True
        return False

    def export(self) -> list[Path]:
        """Write the compensated program (CL, joints CSV, KRL, RAPID, reachability report),
        the reports (measurement, compensation) and the iterations into
        OUT/<part>/ui-export/ (:func:`web.pipeline.write_export`); returns the files
        (empty on a problem)."""
        with self._action("exporting"):
            if self.measurement is None:
                self._fail("measure a part first")
            planned = self._plan_compensation()
            self._say("writing the program and the reports", 0.7)
            out = self.out_dir / self.part.file_name / "ui-export"
            source = self.label(self.points_file) if self.points_file else "simulated"
            m, tol, iterations = self.measurement, self.tolerance, self.iterations
            with self._writing():
                files = pipeline.write_export(out, self.part, m, planned, source, tol, iterations)
            self.exported = files
            self.refresh_files()
            self._notify("export")
            return files
        return []

    def set_tolerance(self, tolerance: float) -> None:
        """The tolerance band (mm) of the colour bar and the exported plots."""
        if not (np.isfinite(tolerance) and tolerance > 0):
            self._status.error = f"the tolerance must be a positive length, got {tolerance}"
            self._notify("status")
            return
        self.tolerance = float(tolerance)
        self._notify("tolerance")

    # --- what the maps show ----------------------------------------------------------

    def maps(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The signed error maps at the measured points: name -> (uv (n, 2), values (n,)
        mm). "measured" and "systematic" from the measurement; "predicted" and
        "residual" from the diagnosis when there is one."""
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        m = self.measurement
        if m is not None:
            ok = m.valid
            uv = np.column_stack([m.u[ok], m.v[ok]])
            out["measured"] = (uv, m.error[ok])
            out["systematic"] = (uv, m.decomposition.systematic)
        d = self.diagnosis
        if d is not None:
            uv = np.asarray(d.uv, float)
            out["predicted"] = (uv, np.asarray(d.predicted, float))
            out["residual"] = (uv, np.asarray(d.residual, float))
        return out
