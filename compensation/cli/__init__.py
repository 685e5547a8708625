"""The ``robomill`` command line.

Every command is a thin shell over library functions; bad input files end in one line
naming the file, line, field and problem, and exit status 2 (never a traceback).

One module per command family: :mod:`~compensation.cli.parts` (part-info, toolpath,
program), :mod:`~compensation.cli.simulate` (simulate, loop, demo),
:mod:`~compensation.cli.measure` (measure-report, compensate),
:mod:`~compensation.cli.diagnose`, :mod:`~compensation.cli.ilc`,
:mod:`~compensation.cli.track`, :mod:`~compensation.cli.reproduce`, and ``ui`` in
:mod:`web.cli`; the shared options in
:mod:`~compensation.cli.options`. :data:`COMMANDS` names them, so a command's module (and
numpy, scipy, pinocchio ...) is imported only when that command runs, and
``robomill --help`` starts at once. The commands' helpers are importable from here too,
loaded on first use.
"""

from __future__ import annotations

import importlib

import click

from compensation.cli.base import LazyGroup, UserError, shown
from compensation.cli.options import (
    DEFAULT_WORLD,
    DEMO_CELL,
    DEMO_DIAGNOSIS_WORLD,
    DEMO_MODEL,
    DEMO_PART,
    SAMPLE_MODELS,
    SAMPLES,
)

# command name -> ("module:attribute", the first paragraph of its help, which --help lists)
COMMANDS: dict[str, tuple[str, str]] = {
    "compensate": (
        "compensation.cli.measure:compensate",
        "Batch compensation: measured point files (files, folders, globs) to compensated "
        "robot programs.",
    ),
    "demo": (
        "compensation.cli.simulate:demo",
        "Run robomill's main job on a bundled sample part: its geometry facts, its nominal "
        "flank-milling tool path with the independent envelope check, the robot program in "
        "the default cell, and the closed compensation loop in the default world.",
    ),
    "diagnose": (
        "compensation.cli.diagnose:diagnose",
        "Compare a model with a measured part: residual map, where the model fails, which "
        "effect is missing (ranked by BIC), confusable effects; --add refits step by step, "
        "--select chooses the effects to add.",
    ),
    "ilc": (
        "compensation.cli.ilc:ilc",
        "Offline ILC of the part's program on the dynamic robot model in a simulated world: "
        "error per iteration, plots, and the corrected program files.",
    ),
    "loop": (
        "compensation.cli.simulate:loop",
        "Closed loop in simulation: cut, probe, align, decompose, compensate, cut again.",
    ),
    "measure-report": (
        "compensation.cli.measure:measure_report",
        "Align measured points to the part, split the error and write the inspection report.",
    ),
    "part-info": (
        "compensation.cli.parts:part_info",
        "Check a part file and print its geometry facts (area, rulings, twist).",
    ),
    "program": (
        "compensation.cli.parts:program",
        "Turn a part's tool path into a robot program (IK, timing, exports, reachability).",
    ),
    "reproduce": (
        "compensation.cli.reproduce:reproduce",
        "Reproduce a source paper's experiment in its own set-up: the paper's method beside "
        "robomill's in the same seeded worlds, against the paper's figures.",
    ),
    "simulate": (
        "compensation.cli.simulate:simulate",
        "Machine a part in a simulated world and measure it with the simulated tracker.",
    ),
    "toolpath": (
        "compensation.cli.parts:toolpath",
        "Plan the flank-milling tool path of a part and check its envelope independently.",
    ),
    "track": (
        "compensation.cli.track:track",
        "Run a part's program on the dynamic model with the laser tracker's online "
        "correction and without it; error tables, plots and the corrected program.",
    ),
    # by name: the browser UI lives in web/, above compensation
    "ui": (
        "web.cli:ui",
        "Open the browser UI: the part, its measured errors, the model's diagnosis and the "
        "compensation loop, in a page served on HOST:PORT.",
    ),
}

# public name -> the module that defines it (imported on first access, PEP 562)
_LAZY = {
    **dict.fromkeys(
        ["part_report", "plan_quietly", "print_part_report", "toolpath_report", "write_program"],
        "compensation.cli.parts",
    ),
    **dict.fromkeys(["print_loop", "run_loop"], "compensation.cli.simulate"),
    "print_measurement": "compensation.cli.measure",
    **dict.fromkeys(["demo_diagnosis", "print_diagnosis"], "compensation.cli.diagnose"),
    "program_head": "compensation.cli.ilc",
    "track_scenario": "compensation.cli.track",
}

__all__ = [
    "COMMANDS",
    "DEFAULT_WORLD",
    "DEMO_CELL",
    "DEMO_DIAGNOSIS_WORLD",
    "DEMO_MODEL",
    "DEMO_PART",
    "SAMPLES",
    "SAMPLE_MODELS",
    "LazyGroup",
    "UserError",
    "main",
    "shown",
    *sorted(_LAZY),
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("robomill")
    except PackageNotFoundError:  # running from a source tree without installing
        return "unknown"


@click.group(
    cls=LazyGroup,
    lazy_commands=COMMANDS,
    context_settings={"help_option_names": ["-h", "--help"]},
)
@click.version_option(_version(), "--version", prog_name="robomill")
def main() -> None:
    """robomill: robotic flank milling, CAM, metrology and error compensation in one loop."""
