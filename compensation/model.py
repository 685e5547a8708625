"""The user's model of a cell (``model.toml``, schema ``robomill-model`` v1).

A model is the list of physical effects a user believes in, each parameter given a value
or the string ``"fit"`` (to be fitted to a measurement). It has the shape of a world file
without what only a simulation knows (no seed, tracker, sampling, hidden flags or noise):

    format = "robomill-model"
    version = 1
    name = "nominal"

    [plugins]                       # optional: user effects (subclasses of Effect)
    paths = ["my_effects.py"]       # relative to the model file

    [[effect]]
    type = "CuttingForce"           # no coefficients: the part file's material
    [[effect]]
    type = "JointCompliance"        # no compliances: 1/K of the robot file's stiffness
    [[effect]]
    type = "ToolBending"
    scale = "fit"                   # fitted to the measurement (starts at 1, the beam)

Defaults a model takes from the part and cell: a ``CuttingForce`` without coefficients
takes the part file's material, a ``JointCompliance`` without compliances the robot
file's 1/K; a ``"fit"`` parameter starts from those values (else from the parameter's
default). Material scatter and seeds are noise, not model, so a model refuses them. A
``PathRepeatability`` entry (``sigma`` mm per axis, optional ``corr_time`` s, both numbers)
states the robot's path-to-path wander as the user knows it (a repeat test of the path, ISO
9283): it is not predicted, it enters the diagnosis's noise covariance
(:func:`compensation.diagnose.path_factor`).

User effects: a Python file named in ``[plugins] paths`` (every ``Effect`` subclass it
defines is registered under its class name), or a package declaring entry points in the
group ``robomill.effects`` (each naming an ``Effect`` subclass). They then appear as
candidates of a diagnosis like the library's. Why the model is as it is:
``docs/methods/model.md``.
"""

from __future__ import annotations

import importlib.util
import inspect
import math
import sys
from dataclasses import dataclass, field, replace
from importlib.metadata import entry_points
from pathlib import Path

from cam.errors import InputFileError, check_header, line_of_key, read_toml
from cam.paths import resolve_file_path
from compensation.effects import EFFECTS, Effect

__all__ = [
    "ENTRY_POINT_GROUP",
    "FIT",
    "MODEL_SCHEMA",
    "NON_REPEATABLE",
    "Model",
    "ModelEffect",
    "PluginError",
    "build_effects",
    "effect_registry",
    "load_model",
    "load_plugin_file",
    "plugin_error",
    "read_plugins",
]

MODEL_SCHEMA = "robomill-model"
ENTRY_POINT_GROUP = "robomill.effects"
FIT = "fit"
NON_REPEATABLE = ("PathRepeatability",)  # noise: the diagnosis's floor, never a candidate
_NOISE_SETTINGS = ("scatter", "seed", "hidden", "corr_time")


@dataclass(frozen=True)
class ModelEffect:
    """One effect of a model: its type (class name), parameter values (float or "fit"),
    and other constructor settings (e.g. SpindleTilt's pivot)."""

    type: str
    values: tuple[tuple[str, float | str], ...] = ()
    settings: tuple[tuple[str, object], ...] = ()

    @property
    def free(self) -> tuple[str, ...]:
        return tuple(k for k, v in self.values if v == FIT)


@dataclass(frozen=True)
class Model:
    """A user's model: name, effects (in order), the effect classes it can name (library,
    entry points and plugin files) and the file it came from."""

    name: str
    entries: tuple[ModelEffect, ...]
    registry: tuple[type, ...] = field(default=tuple(EFFECTS), repr=False)
    path: Path | None = None
    path_noise: tuple[float, float] | None = None  # (sigma mm, corr_time s) or None

    @property
    def effects(self) -> tuple[str, ...]:
        return tuple(e.type for e in self.entries)

    def effect_class(self, name: str) -> type:
        for cls in self.registry:
            if cls.__name__ == name:
                return cls
        raise KeyError(
            f"unknown effect {name!r}; known: {', '.join(c.__name__ for c in self.registry)}"
        )

    def with_effect(self, name: str, settings: dict | None = None, **values: float | str) -> Model:
        """The model plus effect ``name`` with every parameter "fit" (or ``values``) and
        constructor ``settings`` (e.g. a transmission error's joint and order)."""
        cls = self.effect_class(name)
        if name in self.effects:
            raise ValueError(f"the model already has {name}")
        vals = {p.name: values.get(p.name, FIT) for p in cls.params}
        entry = ModelEffect(name, tuple(vals.items()), tuple((settings or {}).items()))
        return replace(self, entries=(*self.entries, entry), name=f"{self.name}+{name}")

    def without_effect(self, name: str) -> Model:
        if name not in self.effects:
            raise ValueError(f"the model has no {name}")
        return replace(self, entries=tuple(e for e in self.entries if e.type != name))

    def with_values(self, fitted: dict[tuple[str, str], float]) -> Model:
        """The model with the "fit" parameters in ``fitted`` ({(type, param): value})
        fixed at those values."""
        entries = []
        for e in self.entries:
            vals = tuple((k, fitted.get((e.type, k), v)) for k, v in e.values)
            entries.append(replace(e, values=vals))
        return replace(self, entries=tuple(entries))

    def to_toml(self) -> str:
        """The model as a ``model.toml`` text (plugin paths not included)."""
        lines = [f'format = "{MODEL_SCHEMA}"', "version = 1", f'name = "{self.name}"']
        for e in self.entries:
            lines += ["", "[[effect]]", f'type = "{e.type}"']
            for k, v in e.settings + e.values:
                lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}")
        if self.path_noise is not None:
            sigma, tau = self.path_noise
            lines += ["", "[[effect]]", 'type = "PathRepeatability"', f"sigma = {sigma!r}"]
            lines.append(f"corr_time = {tau!r}")
        return "\n".join(lines) + "\n"


# Plugin files imported by this process: module file (resolved) -> the path as named.
_PLUGIN_FILES: dict[str, str] = {}


class PluginError(ValueError):
    """A plugin file or an entry point that cannot be used: one line naming it."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def load_plugin_file(path: Path) -> tuple[type, ...]:
    """The Effect subclasses defined in the Python file ``path`` (imported as a module of
    its own name). A plugin is Python code that runs with the user's rights, like any
    script. PluginError (one line naming the file, the exception and its line) for a file
    that is missing, does not import or raises while it is imported."""
    path = Path(path)
    name = f"robomill_plugin_{path.stem}_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PluginError(f"{path}: cannot import (not a Python file)")
    if not path.is_file():
        raise PluginError(f"{path}: cannot import (file not found)")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    _PLUGIN_FILES[str(path.resolve())] = str(path)
    try:
        spec.loader.exec_module(module)
    except (Exception, SystemExit) as exc:  # the plugin's own code: any failure is its
        del sys.modules[name]
        line = _plugin_line(exc)
        at = f" (line {line})" if line else ""
        raise PluginError(f"{path}: importing it raised {_one_line(exc)}{at}") from None
    return tuple(
        obj
        for obj in vars(module).values()
        if inspect.isclass(obj)
        and issubclass(obj, Effect)
        and obj.__module__ == name
        and not inspect.isabstract(obj)
    )


def _plugin_frames(exc: BaseException):
    """(plugin path as named, function name (``Class.method``), line, the exception) of
    the innermost traceback frame of ``exc``, or of the exceptions it was raised from
    (``__cause__``/``__context__``), that lies in a plugin file; None when none does, or
    when a PluginError (already one line) comes first."""
    import traceback

    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, PluginError):  # already said in one line
            return None
        seen.add(id(exc))
        hits = [
            (frame.f_code, line)
            for frame, line in traceback.walk_tb(exc.__traceback__)
            if str(Path(frame.f_code.co_filename).resolve()) in _PLUGIN_FILES
        ]
        if hits:
            code, line = hits[-1]
            file = _PLUGIN_FILES[str(Path(code.co_filename).resolve())]
            return file, getattr(code, "co_qualname", code.co_name), line, exc
        exc = exc.__cause__ or exc.__context__
    return None


def _plugin_line(exc: BaseException) -> int | None:
    hit = _plugin_frames(exc)
    if hit is not None:
        return hit[2]
    if isinstance(exc, SyntaxError):
        return exc.lineno
    return None


def plugin_error(exc: BaseException) -> str | None:
    """One line for an exception raised inside a plugin file's code (``exc`` itself or an
    exception it was raised from): the file, the function or method (``Class.method``),
    its line and the exception; None when no plugin code is in its traceback. The CLI
    prints it instead of a traceback."""
    hit = _plugin_frames(exc)
    if hit is None:
        return None
    file, name, line, inner = hit
    return f"plugin {file}: {name} raised {_one_line(inner)} (line {line})"


def effect_registry(plugins: tuple[type, ...] = ()) -> tuple[type, ...]:
    """The library's effects, those of installed entry points (group ``robomill.effects``)
    and ``plugins``. PluginError when an entry point does not load or is not an Effect
    subclass, or when a user effect has the name of a library effect or of another user
    effect: a plugin may not replace an effect silently, so it is refused (rename it)."""
    found = [(cls, "the library") for cls in EFFECTS]
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        origin = f"entry point {ep.name} = {ep.value} (group {ENTRY_POINT_GROUP})"
        try:
            obj = ep.load()
        except (Exception, SystemExit) as exc:
            raise PluginError(f"{origin}: importing it raised {_one_line(exc)}") from None
        found += [(c, origin) for c in (obj if isinstance(obj, (list, tuple)) else [obj])]
    for cls in plugins:
        file = _PLUGIN_FILES.get(str(Path(inspect.getfile(cls)).resolve()), "a plugin file")
        found.append((cls, file))
    by_name: dict[str, tuple[type, str]] = {}
    for cls, origin in found:
        if not (inspect.isclass(cls) and issubclass(cls, Effect)):
            raise PluginError(f"{origin}: {cls!r} is not an Effect subclass")
        name = cls.__name__
        if name in by_name and by_name[name][0] is not cls:
            raise PluginError(
                f"{origin}: class {name} has the name of an effect of {by_name[name][1]}; a "
                "user effect may not replace another: rename it"
            )
        by_name[name] = (cls, origin)
    return tuple(cls for cls, _ in by_name.values())


def _entry(
    path: Path, text: str, i: int, table: dict, registry: tuple[type, ...]
) -> ModelEffect | tuple[float, float]:
    """One [[effect]] table: a ModelEffect, or (sigma, corr_time) for a stated path
    repeatability."""
    kind = table.get("type")
    names = {c.__name__: c for c in registry}
    where = line_of_key(text, "effect", "type", i)
    if kind not in names:
        raise InputFileError(
            path, f"effect[{i}].type", f"must be one of {', '.join(sorted(names))}", where
        )
    if kind in NON_REPEATABLE:
        return _path_noise(path, text, i, table)
    cls = names[kind]
    params = {p.name: p for p in cls.params}
    values, settings = [], []
    for key, val in table.items():
        line = line_of_key(text, "effect", key, i)
        if key == "type":
            continue
        if key in _NOISE_SETTINGS:
            raise InputFileError(
                path, f"effect[{i}].{key}", "noise and truth belong in a world, not a model", line
            )
        if key in params:
            p = params[key]
            if val == FIT:
                values.append((key, FIT))
                continue
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise InputFileError(
                    path, f"effect[{i}].{key}", f'needs a number ({p.unit}) or "fit"', line
                )
            if not p.bounds[0] <= val <= p.bounds[1]:
                raise InputFileError(
                    path,
                    f"effect[{i}].{key}",
                    f"{val} {p.unit} is outside [{p.bounds[0]}, {p.bounds[1]}]",
                    line,
                )
            values.append((key, float(val)))
            continue
        sig = inspect.signature(cls.__init__).parameters
        if key not in sig or key in ("self", "values"):
            raise InputFileError(
                path,
                f"effect[{i}].{key}",
                f"{kind} has no parameter or setting {key!r} (parameters: {', '.join(params)})",
                line,
            )
        settings.append((key, val))
    return ModelEffect(kind, tuple(values), tuple(settings))


def _path_noise(path: Path, text: str, i: int, table: dict) -> tuple[float, float]:
    """(sigma mm, corr_time s) of a PathRepeatability entry: numbers, never "fit"."""
    out = {"sigma": None, "corr_time": 0.5}
    for key, val in table.items():
        if key == "type":
            continue
        line = line_of_key(text, "effect", key, i)
        if key not in out:
            raise InputFileError(
                path,
                f"effect[{i}].{key}",
                "PathRepeatability in a model states the robot's path repeatability: sigma "
                "(mm) and corr_time (s) only (seeds belong in a world)",
                line,
            )
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not val >= 0:
            raise InputFileError(
                path,
                f"effect[{i}].{key}",
                "needs a number >= 0 (noise is stated, not fitted)",
                line,
            )
        out[key] = float(val)
    if out["sigma"] is None:
        raise InputFileError(
            path,
            f"effect[{i}].sigma",
            "PathRepeatability needs sigma (mm)",
            line_of_key(text, "effect", "type", i),
        )
    if out["corr_time"] <= 0:
        raise InputFileError(
            path,
            f"effect[{i}].corr_time",
            "needs a time > 0 (s)",
            line_of_key(text, "effect", "corr_time", i),
        )
    return (out["sigma"], out["corr_time"])


def read_plugins(path: Path, text: str, data: dict) -> tuple[type, ...]:
    """The effect registry of a model or world file: the library's and its ``[plugins]``
    paths' effects (each file relative to ``path``). InputFileError with the line for a
    malformed table, a plugin file that does not import, or one that shadows a library
    effect."""
    plugins: list[type] = []
    table = data.get("plugins", {})
    if not isinstance(table, dict):
        raise InputFileError(
            path,
            "plugins",
            'needs a table: [plugins] with paths = ["my_effects.py", ...]',
            line_of_key(text, "", "plugins") or line_of_key(text, "plugins", None),
        )
    for key in table:
        if key != "paths":
            raise InputFileError(
                path,
                f"plugins.{key}",
                "unknown key (allowed: paths)",
                line_of_key(text, "plugins", key),
            )
    paths = table.get("paths", [])
    line = line_of_key(text, "plugins", "paths")
    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
        raise InputFileError(
            path,
            "plugins.paths",
            "needs a list of file names (strings, relative to this file)",
            line,
        )
    for p in paths:
        try:
            plugins += load_plugin_file(resolve_file_path(path, p, "plugins.paths", line))
        except PluginError as exc:
            raise InputFileError(path, "plugins.paths", str(exc), line) from None
    try:
        return effect_registry(tuple(plugins))
    except PluginError as exc:
        raise InputFileError(path, "plugins.paths" if paths else "", str(exc), line) from None


def load_model(path: str | Path) -> Model:
    """Read a ``model.toml``. InputFileError names the file, line and field of any
    problem (unknown effect or parameter, a value outside its bounds, noise settings, a
    plugin file that does not import)."""
    path = Path(path)
    text, data = read_toml(path)
    check_header(
        path,
        text,
        data,
        MODEL_SCHEMA,
        {"format", "version", "name", "description", "effect", "plugins"},
    )
    registry = read_plugins(path, text, data)
    tables = data.get("effect", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise InputFileError(
            path,
            "effect",
            f"effects must be written as [[effect]] tables (with type = ...), got {tables!r:.60}",
            line_of_key(text, "", "effect") or line_of_key(text, "effect", None),
        )
    parsed = [_entry(path, text, i, t, registry) for i, t in enumerate(tables)]
    entries = tuple(e for e in parsed if isinstance(e, ModelEffect))
    noise = [e for e in parsed if not isinstance(e, ModelEffect)]
    if len(noise) > 1:
        second = [i for i, t in enumerate(tables) if t.get("type") in NON_REPEATABLE][1]
        raise InputFileError(
            path,
            f"effect[{second}].type",
            "PathRepeatability appears twice",
            line_of_key(text, "effect", "type", second),
        )
    seen = [t.get("type") for t in tables]  # table indices, noise entries included
    for i, name in enumerate(seen):
        if name in seen[:i] and name not in NON_REPEATABLE:
            raise InputFileError(
                path,
                f"effect[{i}].type",
                f"{name} appears twice",
                line_of_key(text, "effect", "type", i),
            )
    return Model(
        str(data.get("name", path.stem)), entries, registry, path, noise[0] if noise else None
    )


def build_effects(model: Model, part, cell) -> list[Effect]:
    """Effect objects of ``model`` for ``part`` in ``cell``: given values set, "fit"
    parameters at their starting values (see the module docstring)."""
    out = []
    for e in model.entries:
        cls = model.effect_class(e.type)
        given = {k: v for k, v in e.values if v != FIT}
        start: dict[str, float] = {}
        if e.type == "CuttingForce":
            m = part.material
            start = {"k_tc": m.k_tc, "k_rc": m.k_rc, "k_te": m.k_te, "k_re": m.k_re}
        elif e.type == "JointCompliance":
            k = cell.robot.stiffness
            start = {f"c{i + 1}": 1.0 / float(ki) for i, ki in enumerate(k)}
        elif e.type == "ToolBending":
            start = {"scale": 1.0}
        vals = {p.name: start.get(p.name, p.default) for p in cls.params}
        vals.update(given)
        for p in cls.params:  # starting values inside the bounds
            vals[p.name] = min(max(vals[p.name], p.bounds[0]), p.bounds[1])
        out.append(cls(**dict(e.settings), **vals))
    return out
