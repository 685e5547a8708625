"""Measurement plans and measurements of several experiments.

A *plan* (``plan.toml``, schema ``robomill-plan`` v1) lists experiments in the order they
are run: cuts of the part (after a pause, in another arm configuration: another rotation
about the tool axis or another placement of the part, with their own probing plan, repeated
on fresh blanks) and tracker measurements of the arm itself (a reflector at N poses). A
*measurement* (``measurement.toml``, schema ``robomill-measurement`` v1) is what a plan
gave: per experiment the files and when it ran on the plan's clock, so that a diagnosis can
fit every experiment with the same effects (heat that built up in earlier cuts, the
cutter's wear so far). Units: mm, s; degrees in files only. The formats: docs/formats.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cam import atomic, se3
from cam.errors import (
    InputFileError,
    check_header,
    check_number,
    check_vector,
    line_of_key,
    read_toml,
)
from robotprog.execution import History

__all__ = [
    "EXPERIMENT_KINDS",
    "MEASUREMENT_SCHEMA",
    "PLAN_SCHEMA",
    "Experiment",
    "Measurement",
    "Plan",
    "Run",
    "configured",
    "diagnosis_runs",
    "histories",
    "load_measurement",
    "load_plan",
    "measurement_toml",
    "placement",
    "plan_toml",
    "write_measurement",
    "write_plan",
]

PLAN_SCHEMA = "robomill-plan"
MEASUREMENT_SCHEMA = "robomill-measurement"
EXPERIMENT_KINDS = ("cut", "arm")

_INF = math.inf
# key: (lower, upper, unit, lower open, upper open, whole), default (None: the world's).
_NUMBERS = {
    "pause_s": ((0.0, 1e6, "s", False, False, False), 0.0),
    "warm_s": ((0.0, 1e5, "s", False, False, False), 0.0),
    "repeats": ((1, 20, "cuts", False, False, True), 1),
    "phi_deg": ((-180.0, 180.0, "deg", False, False, False), 0.0),
    "rotate_deg": ((-180.0, 180.0, "deg", False, False, False), 0.0),
    "n_u": ((2, 2000, "points", False, False, True), None),
    "n_v": ((2, 2000, "points", False, False, True), None),
    "datum_points": ((3, 10_000, "points per datum plane", False, False, True), None),
    "axis_lines": ((0, 200, "lines", False, False, True), 0),
    "axis_points": ((3, 500, "points per line", False, False, True), 15),
    "poses": ((1, 10_000, "poses", False, False, True), 30),
    "dwell_s": ((0.1, 3600.0, "s", False, False, False), 10.0),
    "spread_deg": ((0.0, 180.0, "deg", True, False, False), 20.0),
}
_FLAGS = {"datums_again": False, "new_tool": False}
_VECTORS = {"shift_mm": (1e4, "mm"), "reflector_mm": (1e4, "mm")}
_KEYS = {
    "cut": (
        *("name", "kind", "pause_s", "warm_s", "repeats", "phi_deg", "shift_mm", "rotate_deg"),
        *("new_tool", "n_u", "n_v", "datum_points", "datums_again", "axis_lines"),
        "axis_points",
    ),
    "arm": ("name", "kind", "pause_s", "poses", "dwell_s", "spread_deg", "reflector_mm"),
}


@dataclass(frozen=True)
class Experiment:
    """One experiment of a plan.

    kind "cut": a fresh blank cut with the part's nominal tool path after ``pause_s`` s
    idle and ``warm_s`` s of the spindle and arm running in the air (a warm-up cycle: it
    heats, it does not cut) right before the cut, ``repeats`` times in a row (each blank
    probed before the next is cut), with the arm turned by ``phi_deg`` about the tool
    axis from the nominal solution and the part placed ``shift_mm`` (3,) mm and
    ``rotate_deg`` about z away from the cell file's placement (world frame when the robot
    holds the spindle, flange frame when it holds the part); ``new_tool`` a fresh cutter
    first. Probing: an ``n_u`` x ``n_v`` surface grid and ``datum_points`` per datum plane
    (None: the world's), the datums probed again after the surface when ``datums_again``,
    ``axis_lines`` lines of ``axis_points`` points along the rulings (the tool axis) at
    evenly spread u.

    kind "arm": the tracker measures a reflector at ``reflector_mm`` (3,) mm (tool frame
    when the robot holds the spindle, part frame when it holds the part) at ``poses``
    configurations spread ``spread_deg`` about the cut's mean configuration, ``dwell_s`` s
    each, the spindle off.
    """

    name: str
    kind: str
    pause_s: float = 0.0
    warm_s: float = 0.0
    repeats: int = 1
    phi_deg: float = 0.0
    shift_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate_deg: float = 0.0
    new_tool: bool = False
    n_u: int | None = None
    n_v: int | None = None
    datum_points: int | None = None
    datums_again: bool = False
    axis_lines: int = 0
    axis_points: int = 15
    poses: int = 30
    dwell_s: float = 10.0
    spread_deg: float = 20.0
    reflector_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def moved(self) -> bool:
        """Whether the part sits elsewhere than the cell file puts it."""
        return self.rotate_deg != 0.0 or any(v != 0.0 for v in self.shift_mm)

    def toml(self) -> str:
        """This experiment as a ``[[experiment]]`` table (only what differs from the
        defaults, and the keys of its kind)."""
        lines = [
            "[[experiment]]",
            f"name = {self.name!r}".replace("'", '"'),
            f'kind = "{self.kind}"',
        ]
        default = Experiment(self.name, self.kind)
        for key in _KEYS[self.kind][2:]:
            v = getattr(self, key)
            if v == getattr(default, key):
                continue
            if isinstance(v, bool):
                lines.append(f"{key} = {'true' if v else 'false'}")
            elif isinstance(v, tuple):
                lines.append(f"{key} = [{', '.join(f'{x:g}' for x in v)}]")
            else:
                lines.append(f"{key} = {v:g}" if isinstance(v, float) else f"{key} = {v}")
        return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Plan:
    """A plan's name, description and experiments (in the order they run); ``session``
    numbers the day it runs on (a simulated world draws its noise per session and run);
    ``tool_cut_mm`` the length (mm) the cutter of its first cut has cut before this plan,
    for a plan that goes on with a cutter used earlier (its first cut keeps the cutter:
    ``new_tool`` false)."""

    name: str
    experiments: tuple[Experiment, ...]
    description: str = ""
    path: Path | None = field(default=None, compare=False)
    session: int = 0
    tool_cut_mm: float = 0.0


def placement(exp: Experiment) -> np.ndarray:
    """(4, 4) the rigid motion of the part's placement: a rotation of ``rotate_deg`` about
    z, then the shift (mm); T_part' = placement @ T_part in the cell's placement frame."""
    a = math.radians(exp.rotate_deg)
    R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1.0]])
    return se3.from_rotation_translation(R, np.asarray(exp.shift_mm, float))


def _name(path, text, i: int, table: dict, seen: set) -> str:
    name = table.get("name")
    line = line_of_key(text, "experiment", "name", i)
    ok = isinstance(name, str) and name and all(c.isalnum() or c in "-_" for c in name)
    if not ok:
        raise InputFileError(
            path,
            f"experiment[{i}].name",
            f"needs a name of letters, digits, - and _ (it names the folder), got {name!r}",
            line or line_of_key(text, "experiment", None, i),
        )
    if name in seen:
        raise InputFileError(path, f"experiment[{i}].name", f"{name!r} is used twice", line)
    seen.add(name)
    return name


def _experiment(path, text, i: int, table, seen: set) -> Experiment:
    if not isinstance(table, dict):
        raise InputFileError(
            path,
            f"experiment[{i}]",
            "must be a table ([[experiment]])",
            line_of_key(text, "", "experiment"),
        )
    name = _name(path, text, i, table, seen)
    kind = table.get("kind")
    if kind not in EXPERIMENT_KINDS:
        raise InputFileError(
            path,
            f"experiment[{i}].kind",
            f"must be one of {', '.join(EXPERIMENT_KINDS)}; got {kind!r}",
            line_of_key(text, "experiment", "kind", i) or line_of_key(text, "experiment", None, i),
        )
    values: dict = {}
    for key, value in table.items():
        line = line_of_key(text, "experiment", key, i)
        if key not in _KEYS[kind]:
            raise InputFileError(
                path,
                f"experiment[{i}].{key}",
                f"unknown key for a {kind} experiment (allowed: {', '.join(_KEYS[kind])})",
                line,
            )
        if key in _NUMBERS:
            values[key] = check_number(path, text, "experiment", key, value, _NUMBERS[key][0], i)
        elif key in _FLAGS:
            if not isinstance(value, bool):
                raise InputFileError(
                    path, f"experiment[{i}].{key}", f"must be true or false, got {value!r}", line
                )
            values[key] = value
        elif key in _VECTORS:
            limit, unit = _VECTORS[key]
            values[key] = check_vector(path, text, "experiment", key, value, limit, unit, i)
    return Experiment(name=name, kind=kind, **values)


def load_plan(path: str | Path) -> Plan:
    """Read a plan file; InputFileError names the file, line and field of any problem."""
    path = Path(path)
    text, data = read_toml(path)
    check_header(
        path,
        text,
        data,
        PLAN_SCHEMA,
        {"format", "version", "name", "description", "session", "tool_cut_mm", "experiment"},
    )
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise InputFileError(path, key, "must be a string", line_of_key(text, "", key))
    tables = data.get("experiment")
    if not isinstance(tables, list) or not tables:
        raise InputFileError(
            path,
            "experiment",
            "needs at least one [[experiment]] table",
            line_of_key(text, "", "experiment"),
        )
    seen: set[str] = set()
    exps = tuple(_experiment(path, text, i, t, seen) for i, t in enumerate(tables))
    session = 0
    if "session" in data:
        spec = (0, 1e6, "(session)", False, False, True)
        session = check_number(path, text, "", "session", data["session"], spec)
    used = _tool_cut(path, text, data, exps)
    return Plan(
        str(data.get("name", path.stem)),
        exps,
        str(data.get("description", "")),
        path,
        session,
        used,
    )


def _tool_cut(path, text, data: dict, exps) -> float:
    """The file's ``tool_cut_mm`` (0 without it), checked: a length, and only where the
    first cut keeps its cutter (with a new one, a length cut before would be ignored)."""
    if "tool_cut_mm" not in data:
        return 0.0
    spec = (0.0, 1e8, "mm", False, False, False)
    used = check_number(path, text, "", "tool_cut_mm", data["tool_cut_mm"], spec)
    first = next((e for e in exps if e.kind == "cut"), None)
    if used and (first is None or first.new_tool):
        why = "no cut here" if first is None else f"experiment {first.name} has new_tool = true"
        raise InputFileError(
            path,
            "tool_cut_mm",
            f"the length the cutter cut before this plan needs a first cut that keeps it ({why})",
            line_of_key(text, "", "tool_cut_mm"),
        )
    return used


def plan_toml(plan: Plan, comment: str = "") -> str:
    """The text of a plan file for ``plan`` (``comment`` lines first, each with "# ")."""
    head = [f"# {c}" if c else "#" for c in comment.splitlines()]
    head += [f'format = "{PLAN_SCHEMA}"', "version = 1", f"name = {_q(plan.name)}"]
    if plan.description:
        head.append(f"description = {_q(plan.description)}")
    if plan.session:
        head.append(f"session = {plan.session}")
    if plan.tool_cut_mm:
        head.append(f"tool_cut_mm = {plan.tool_cut_mm:.3f}  # the cutter's length cut before")
    return "\n".join(head) + "\n\n" + "\n".join(e.toml() for e in plan.experiments)


def write_plan(path: str | Path, plan: Plan, comment: str = "") -> Path:
    """Write ``plan`` as a plan file atomically."""
    return atomic.write_text(path, plan_toml(plan, comment))


def _q(s: str) -> str:
    """A TOML basic string."""
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def configured(part, cell, exp: Experiment):
    """(cell, program) of cut experiment ``exp``: the part placed as it says, the arm
    turned by its ``phi_deg`` about the tool axis from the nominal solution. Raises
    :class:`robotprog.ik.IKError` where the cell cannot reach the path so."""
    from cam.plan import plan_tool_path
    from robotprog.program import NOMINAL_CHECK_GRID, path_program

    if exp.moved:
        cell = replace(cell, T_part=placement(exp) @ cell.T_part)
    cl = plan_tool_path(part, check_grid=NOMINAL_CHECK_GRID).cl
    program, ik = path_program(cell, cl)
    if exp.phi_deg:
        program, _ = path_program(cell, cl, phi=ik.phi + math.radians(exp.phi_deg), q0=ik.q[0])
    return cell, program


def diagnosis_runs(part, cell, m: Measurement, progress=None):
    """The runs of measurement ``m`` as the diagnosis takes them
    (:class:`compensation.diagnose.RunPoints`): each cut's points, its cell and program as
    its experiment configured them (:func:`configured`) and what the cell did before it
    (:func:`histories`, the cut lengths from the programs); each arm measurement's poses,
    the cell and its start on the plan's clock. InputFileError names a file that cannot be
    read or whose joints are not the cell's robot's, IKError a configuration the cell
    cannot reach."""
    from compensation.diagnose import RunPoints
    from metrology.importers import load_points
    from metrology.poses import read_poses
    from robotprog.execution import program_cut_length

    say = progress or (lambda _msg: None)
    setups, lengths = [], []
    for run in m.runs:
        if run.experiment.kind != "cut":
            setups.append(None)
            lengths.append(0.0)
            continue
        say(f"set up {run.label}")
        cell_k, program = configured(part, cell, run.experiment)
        setups.append((cell_k, program))
        lengths.append(program_cut_length(program, part))
    hist = histories(m.runs, lengths, m.tool_cut_mm)
    out = []
    for run, su, h in zip(m.runs, setups, hist, strict=True):
        if su is None:
            poses = read_poses(m.file(run))
            nq = cell.robot.nq
            if poses.q.shape[1] != nq:
                raise InputFileError(
                    m.file(run), "q", f"{poses.q.shape[1]} joints, but the cell's robot has {nq}"
                )
            if len(poses.q) < 4:  # the tracker's and the reflector's placements take 9
                raise InputFileError(
                    m.file(run), "", f"{len(poses.q)} poses: an arm run needs at least 4"
                )
            out.append(RunPoints(poses, cell, None, h, run.label, t0=run.start_s))
            continue
        points = load_points(m.file(run), datums=[d.name for d in part.datums])
        out.append(RunPoints(points, su[0], su[1], h, run.label))
    return out


# --- measurements -----------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One run of a measurement: its experiment, the file it gave (a points file for a cut,
    a poses file for an arm measurement; relative to the manifest), the interval (start,
    end) s on the plan's clock when it ran (the cut itself, or the arm's poses), and for a
    repeated cut which blank it was (1-based)."""

    experiment: Experiment
    file: Path
    start_s: float
    end_s: float
    blank: int = 1

    @property
    def label(self) -> str:
        """The run's name: the experiment's, with the blank for a repeated cut."""
        return (
            self.experiment.name
            if self.experiment.repeats == 1
            else f"{self.experiment.name}-{self.blank}"
        )


@dataclass(frozen=True)
class Measurement:
    """A measurement of several runs of one part in one cell: the part's and the cell's
    names, the plan's name, and the runs in the order they ran; ``path`` the manifest;
    ``tool_cut_mm`` the plan's (the length its first cutter had cut before it, mm)."""

    part: str
    cell: str
    plan: str
    runs: tuple[Run, ...]
    path: Path | None = None
    world: str = ""
    tool_cut_mm: float = 0.0

    def file(self, run: Run) -> Path:
        """The run's file as a path (relative to the manifest's folder)."""
        return run.file if self.path is None else self.path.parent / run.file


def histories(runs, cut_lengths, tool_cut_mm: float = 0.0) -> list[History]:
    """Per run, what the cell did before it (:class:`robotprog.execution.History`): the
    earlier cuts' intervals (their warm-ups included) and its own warm-up, in the run's own
    time, whether it heats (cuts do, arm
    measurements do not), and the cutter's cut length (mm) since the last new tool, from
    ``cut_lengths`` (per run, mm; 0 for arm runs) and ``tool_cut_mm``, what the first
    cutter had cut before these runs."""
    out, length = [], float(tool_cut_mm)
    for k, run in enumerate(runs):
        if run.experiment.kind == "cut" and run.experiment.new_tool and run.blank == 1:
            length = 0.0
        # Each cut heats from its warm-up's start (warm_s before it) to its end.
        earlier = tuple(
            (r.start_s - r.experiment.warm_s - run.start_s, r.end_s - run.start_s)
            for r in runs[:k]
            if r.experiment.kind == "cut"
        )
        if run.experiment.kind == "cut" and run.experiment.warm_s > 0:
            earlier += ((-run.experiment.warm_s, 0.0),)
        out.append(History(earlier, heating=run.experiment.kind == "cut", cut_length=length))
        length += cut_lengths[k]
    return out


_RUN_KEYS = ("file", "start_s", "end_s", "blank")


def measurement_toml(m: Measurement) -> str:
    """The text of the manifest of ``m``."""
    lines = [
        "# What a plan gave: each run's file and when it ran (seconds on the plan's clock).",
        f'format = "{MEASUREMENT_SCHEMA}"',
        "version = 1",
        f"part = {_q(m.part)}",
        f"cell = {_q(m.cell)}",
        f"plan = {_q(m.plan)}",
    ]
    if m.world:
        lines.append(f"world = {_q(m.world)}  # simulated: the world that ran it")
    if m.tool_cut_mm:
        lines.append(f"tool_cut_mm = {m.tool_cut_mm:.3f}  # the plan's: what its cutter cut before")
    for r in m.runs:
        lines.append("")
        lines += r.experiment.toml().rstrip("\n").splitlines()
        lines.append(f"file = {_q(r.file.as_posix())}")
        lines.append(f"start_s = {r.start_s:.3f}")
        lines.append(f"end_s = {r.end_s:.3f}")
        if r.experiment.repeats > 1:
            lines.append(f"blank = {r.blank}")
    return "\n".join(lines) + "\n"


def write_measurement(path: str | Path, m: Measurement) -> Path:
    """Write the manifest of ``m`` atomically."""
    return atomic.write_text(path, measurement_toml(m))


def load_measurement(path: str | Path) -> Measurement:
    """Read a manifest: every run's experiment (as in a plan), its file (which must exist,
    relative to the manifest), its interval and blank, in order of time. InputFileError
    names the file, line and field of any problem."""
    path = Path(path)
    text, data = read_toml(path)
    check_header(
        path,
        text,
        data,
        MEASUREMENT_SCHEMA,
        {"format", "version", "part", "cell", "plan", "world", "tool_cut_mm", "experiment"},
    )
    if "part" not in data:
        raise InputFileError(path, "part", "needs the part's name (the part file's name)")
    for key in ("part", "cell", "plan", "world"):
        if key in data and not isinstance(data[key], str):
            raise InputFileError(path, key, "must be a string", line_of_key(text, "", key))
    tables = data.get("experiment")
    if not isinstance(tables, list) or not tables:
        raise InputFileError(path, "experiment", "needs at least one [[experiment]] run")
    runs, seen, last_end = [], set(), -_INF
    for i, t in enumerate(tables):
        if not isinstance(t, dict):
            raise InputFileError(path, f"experiment[{i}]", "must be a table ([[experiment]])")
        plan_keys = {k: v for k, v in t.items() if k not in _RUN_KEYS}
        blank = t.get("blank", 1)
        exp = _experiment(path, text, i, plan_keys, set())
        label = exp.name if exp.repeats == 1 else f"{exp.name}-{blank}"
        if label in seen:
            raise InputFileError(
                path,
                f"experiment[{i}].name",
                f"run {label!r} is listed twice",
                line_of_key(text, "experiment", "name", i),
            )
        seen.add(label)
        blank = check_number(
            path, text, "experiment", "blank", blank, (1, exp.repeats, "", False, False, True), i
        )
        f = t.get("file")
        if not isinstance(f, str) or not f:
            raise InputFileError(
                path,
                f"experiment[{i}].file",
                "needs the run's file (relative to this manifest)",
                line_of_key(text, "experiment", "file", i)
                or line_of_key(text, "experiment", None, i),
            )
        if not (path.parent / f).is_file():
            raise InputFileError(
                path,
                f"experiment[{i}].file",
                f"{f}: no such file next to the manifest",
                line_of_key(text, "experiment", "file", i),
            )
        span = (-1e9, 1e9, "s", False, False, False)
        start = check_number(path, text, "experiment", "start_s", t.get("start_s"), span, i)
        end = check_number(path, text, "experiment", "end_s", t.get("end_s"), span, i)
        if not last_end <= start <= end:
            raise InputFileError(
                path,
                f"experiment[{i}].start_s",
                f"runs must not overlap and must be listed in order of time (start {start:g} s, "
                f"end {end:g} s, the previous run ended at {last_end:g} s)",
                line_of_key(text, "experiment", "start_s", i),
            )
        last_end = end
        runs.append(Run(exp, Path(f), start, end, blank))
    return Measurement(
        str(data["part"]),
        str(data.get("cell", "")),
        str(data.get("plan", "")),
        tuple(runs),
        path,
        str(data.get("world", "")),
        _tool_cut(path, text, data, [r.experiment for r in runs]),
    )
