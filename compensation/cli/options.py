"""Click options and arguments shared by the robomill commands (also by ``robomill ui`` in
:mod:`web.cli`), and the bundled samples they default to. Each option is defined once here;
a command passes its own help text and default."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = [
    "DEFAULT_WORLD",
    "DEMO_CELL",
    "DEMO_DIAGNOSIS_WORLD",
    "DEMO_MODEL",
    "DEMO_PART",
    "FILE",
    "SAMPLES",
    "SAMPLE_MODELS",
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
    """An option whose default ``--help`` shows (``kw`` as :func:`click.option`)."""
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
