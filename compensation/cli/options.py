"""Click options and arguments shared by the robomill commands (also by ``robomill ui`` in
:mod:`web.cli`), and the bundled samples they default to. Each option is defined once here;
a command passes its own help text and default."""

from __future__ import annotations

import math
from pathlib import Path

import click

__all__ = [
    "DEFAULT_WORLD",
    "DEMO_CELL",
    "DEMO_DIAGNOSIS_WORLD",
    "DEMO_MODEL",
    "DEMO_PART",
    "DOFS",
    "FILE",
    "SAMPLES",
    "SAMPLE_MODELS",
    "Dofs",
    "Grid",
    "Quantity",
    "cell_option",
    "file_option",
    "model_option",
    "out_option",
    "part_argument",
    "part_option",
    "points_argument",
    "setting",
    "world_option",
]

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
SAMPLE_MODELS = SAMPLES / "models"
DEMO_PART = SAMPLES / "xiong2020-blade" / "part.toml"
DEMO_CELL = SAMPLES / "cells" / "kr210-flank.toml"
DEFAULT_WORLD = SAMPLES / "worlds" / "default.toml"
DEMO_MODEL = SAMPLE_MODELS / "load-tested.toml"  # the demo loop's compensation model
# The demo's diagnosis: the nominal model's cell with one effect hidden from it.
DEMO_DIAGNOSIS_WORLD = DEFAULT_WORLD.with_name("one-hidden.toml")

FILE = click.Path(dir_okay=False, path_type=Path)
"""An input file's parameter type: a path, not a folder."""

part_argument = click.argument("part", type=FILE)
"""PART: the part file (as ``part``)."""

points_argument = click.argument("points_file", metavar="POINTS", type=FILE)
"""POINTS: a measured point file (as ``points_file``)."""


def file_option(*param_decls: str, help: str, **kw):
    """An option naming an input file (``kw`` as :func:`click.option`)."""
    return click.option(*param_decls, type=FILE, help=help, **kw)


def setting(*param_decls: str, **kw):
    """An option whose default ``--help`` shows (``kw`` as :func:`click.option`), and the
    range and unit of a :class:`Quantity`."""
    kind = kw.get("type")
    if isinstance(kind, Quantity):
        kw["help"] = f"{kw.get('help') or ''} Range: {kind.interval()}.".lstrip()
    return click.option(*param_decls, show_default=True, **kw)


def part_option(
    help: str = "Part file the points were measured on.", dest: str = "part_file", **kw
):
    """--part: the part file, required unless ``kw`` gives a default."""
    kw.setdefault("required", "default" not in kw)
    return file_option("--part", dest, help=help, **kw)


def cell_option(help: str = "Cell file (robot, placements, tool).", dest: str = "cell_file", **kw):
    """--cell: the cell file, required unless ``kw`` gives a default."""
    kw.setdefault("required", "default" not in kw)
    return file_option("--cell", dest, help=help, **kw)


def world_option(help: str, dest: str = "world_file", default: Path | None = None, **kw):
    """--world: the world file of a simulation."""
    return file_option("--world", dest, help=help, default=default, **kw)


def model_option(help: str, dest: str = "model_file", **kw):
    """--model: a model file (robomill-model, the effects the user believes in)."""
    return file_option("--model", dest, help=help, **kw)


def out_option(default: Path | None, help: str):
    """-o / --out: the output folder, as ``out_dir``."""
    return click.option(
        "-o",
        "--out",
        "out_dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=default,
        show_default=default is not None,
        help=help,
    )


class Quantity(click.ParamType):
    """A finite number with a unit, within [min, max] (either end open or absent); ints
    too (``integer=True``). A bad value is a :class:`click.BadParameter` (exit status 2)
    whose message names the value, the allowed range and the unit (click adds the option).

    >>> Quantity("mm", min=0, min_open=True).convert("0.5", None, None)
    0.5
    """

    def __init__(
        self,
        unit: str,
        min: float | None = None,
        max: float | None = None,
        *,
        min_open: bool = False,
        max_open: bool = False,
        integer: bool = False,
    ) -> None:
        self.unit, self.min, self.max = unit, min, max
        self.min_open, self.max_open, self.integer = min_open, max_open, integer
        self.name = "integer" if integer else "float"

    def interval(self) -> str:
        """The allowed values as an interval with the unit, e.g. ``(0, 10] mm``."""
        lo = "-inf" if self.min is None else f"{self.min:g}"
        hi = "inf" if self.max is None else f"{self.max:g}"
        left = "(" if self.min is None or self.min_open else "["
        right = ")" if self.max is None or self.max_open else "]"
        return f"{left}{lo}, {hi}{right} {self.unit}".rstrip()

    def range_text(self) -> str:
        """What a value must be, e.g. ``a finite number in (0, 10] mm``."""
        return f"{'a whole number' if self.integer else 'a finite number'} in {self.interval()}"

    def get_metavar(self, param, ctx=None) -> str:
        return "INTEGER" if self.integer else "FLOAT"

    def convert(self, value, param, ctx):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            x = value
        else:
            try:
                x = float(str(value).strip())
            except ValueError:
                x = None
        ok = x is not None and math.isfinite(x) and (not self.integer or x == int(x))
        if ok and self.min is not None:
            ok = x > self.min if self.min_open else x >= self.min
        if ok and self.max is not None:
            ok = x < self.max if self.max_open else x <= self.max
        if not ok:
            self.fail(f"needs {self.range_text()}, got {value!r}", param, ctx)
        return int(x) if self.integer else float(x)

    def __repr__(self) -> str:
        return f"Quantity({self.range_text()!r})"


class Grid(click.ParamType):
    """``N_UxN_V``: two whole numbers, each in [lo, hi] (points per direction); returns
    (n_u, n_v). With ``bytes_per_point`` the grid's memory is checked against
    :func:`cam.limits.memory_limit` too, before any work."""

    name = "grid"

    def __init__(
        self,
        lo: int = 2,
        hi: int = 100_000,
        example: str = "20x10",
        bytes_per_point: int | None = None,
        what: str = "grid",
    ) -> None:
        self.lo, self.hi, self.example = lo, hi, example
        self.bytes_per_point, self.what = bytes_per_point, what

    def get_metavar(self, param, ctx=None) -> str:
        return "N_UxN_V"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            a, b = (int(x) for x in str(value).lower().split("x"))
            if not (self.lo <= a <= self.hi and self.lo <= b <= self.hi):
                raise ValueError
        except ValueError:
            self.fail(
                f"{value!r}: expected N_UxN_V, each a whole number of points in "
                f"[{self.lo}, {self.hi}], e.g. {self.example}",
                param,
                ctx,
            )
        if self.bytes_per_point:
            from cam.limits import ResourceLimitError, check_size  # only when a command runs

            try:
                check_size(a * b * self.bytes_per_point, f"a {a} x {b} {self.what}")
            except ResourceLimitError as exc:
                self.fail(str(exc), param, ctx)
        return a, b


DOFS = ("tx", "ty", "tz", "rx", "ry", "rz")
"""The twist coordinates of a rigid motion (as :data:`metrology.align.fine.DOF_NAMES`)."""


class Dofs(click.ParamType):
    """A comma-separated set of held degrees of freedom (``tx`` ... ``rz``), at least one
    left free; returns the names as a tuple (empty for "")."""

    name = "dofs"

    def get_metavar(self, param, ctx=None) -> str:
        return "DOFS"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        names = tuple(x.strip().lower() for x in str(value).split(",") if x.strip())
        bad = [x for x in names if x not in DOFS]
        if bad:
            self.fail(
                f"{value!r}: unknown {', '.join(bad)}; choose from {', '.join(DOFS)}", param, ctx
            )
        if set(names) == set(DOFS):
            self.fail(
                f"{value!r}: all six degrees of freedom held leaves nothing to fit; "
                "leave at least one free (or use --frame datums)",
                param,
                ctx,
            )
        return tuple(dict.fromkeys(names))
