"""The closed loop's acceptance on every sample part (truth from the simulated world)."""

from __future__ import annotations

import warnings

import pytest

from compensation.diagnose import Z_CRIT
from compensation.model import load_model
from compensation.sim import closed_loop, load_world
from robotprog.cell import load_cell
from tests.conftest import ROOT

CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
WORLD = ROOT / "samples" / "worlds" / "default.toml"
MODEL = ROOT / "samples" / "models" / "load-tested.toml"


@pytest.mark.slow
def test_model_based_loop_meets_its_goals(sample_part):
    """In the default world with every non-repeatable effect, the model-based loop (the
    demo's load-tested model) removes >= 85 % of the mean and >= 75 % of the max |e| in
    one compensation, and within three it stops with neither frame-free test finding
    anything systematic and the mean |e| within 1.5 times the non-repeatable floor."""
    world = load_world(WORLD, sample_part)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = closed_loop(
            sample_part, load_cell(CELL), world, iterations=3, model=load_model(MODEL)
        )
    nominal, first, last = res.iterations[0], res.iterations[1], res.iterations[-1]
    assert first.mean_abs <= 0.15 * nominal.mean_abs
    assert first.max_abs <= 0.25 * nominal.max_abs
    assert max(last.moran_z_frame, last.rigid_z) < Z_CRIT
    assert last.mean_abs <= 1.5 * res.floor
    assert "no systematic error left: the loop stops" in last.warnings
    # The repeat cuts' noise was found and counted: the shared error along the rulings,
    # and a noise scale near 1 once it is (2.08 on the twisted blade without it).
    assert res.floor_parts["shared_sigma_mm"] > 0
    assert res.floor_parts["repeat_scale"] < 1.5
