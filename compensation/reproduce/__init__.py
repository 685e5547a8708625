"""Reproductions of the source papers' experiments in their own set-ups
(``robomill reproduce``): each paper's method as published beside robomill's default
method, in the same simulated worlds, over many seeds.

Public names: the paper files (:mod:`.paper`: :class:`Paper`, :class:`Figure`,
:func:`load_paper`, :func:`find_paper`) and the runs (:mod:`.run`: :data:`METHODS`,
:func:`reproduce`, :func:`summarise`, :func:`interval`, :func:`write_reproduction`,
:class:`Reproduction`). The papers themselves are folders under ``samples/papers/``.
"""

from compensation.reproduce.paper import PAPER_SCHEMA, Figure, Paper, find_paper, load_paper
from compensation.reproduce.run import (
    METHODS,
    REPRODUCED_REL,
    Reproduction,
    check_paper,
    interval,
    markdown,
    reproduce,
    run_one,
    summarise,
    write_reproduction,
)

__all__ = [
    "METHODS",
    "PAPER_SCHEMA",
    "REPRODUCED_REL",
    "Figure",
    "Paper",
    "Reproduction",
    "check_paper",
    "find_paper",
    "interval",
    "load_paper",
    "markdown",
    "reproduce",
    "run_one",
    "summarise",
    "write_reproduction",
]
