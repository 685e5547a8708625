"""Click options shared by the robomill commands (``compensation.cli`` and the commands
that live beside their code: ``track``, ``ilc``, ``diagnose``, ``ui``)."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["cell_option", "out_option"]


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


cell_option = click.option(
    "--cell",
    "cell_file",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="Cell file (robot, placements, tool).",
)
