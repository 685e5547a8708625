"""The worn cutter: wear grows with the length cut, so a cut with a new cutter worn in on
scrap first shows a rate that one cut leaves inside its noise (the catalogue's entry, its
plan, and a simulated cell with wear hidden: known truth)."""

from __future__ import annotations

import pytest

from compensation.diagnose import RunPoints, diagnose
from compensation.diagnose.suggest import (
    WEAR_IN_PASSES,
    Suggestion,
    catalogue,
    new_runs,
    suggested_plan,
)
from compensation.effects import ToolWear
from compensation.experiments import load_plan
from compensation.sim import simulate
from robotprog.execution import program_cut_length
from tests.test_diagnose import DEXELS, setup, world_with


def test_the_catalogue_wears_a_new_cutter_in_and_the_plan_says_how_far(tmp_path):
    entries = {k: (w, e, mm) for k, w, e, mm in catalogue(used_mm=70.0, pass_mm=58.4)}
    words, exps, mm = entries["worn-cutter"]
    assert mm == pytest.approx(WEAR_IN_PASSES * 58.4) and not exps[0].new_tool
    assert f"{WEAR_IN_PASSES} passes" in words and "584 mm" in words
    assert entries["same-cutter"][2] == 70.0 and not entries["same-cutter"][1][0].new_tool
    assert entries["again"][2] == 0.0 and entries["again"][1][0].new_tool
    best = Suggestion("worn-cutter", words, exps, 2, 10.0, 0.8, {"ToolWear": 1.0}, 0.3, 0, mm)
    path = tmp_path / "suggested_plan.toml"
    path.write_text(suggested_plan(best))
    plan = load_plan(path)
    assert plan.tool_cut_mm == pytest.approx(mm) and not plan.experiments[0].new_tool
    assert "2 blanks" in " ".join(path.read_text().replace("#", " ").split())


@pytest.mark.slow
def test_a_worn_in_cutter_shows_the_wear_one_cut_leaves_in_its_noise():
    # 0.3 mm of radius per metre on the blade's 58 mm cut: 0.018 mm over the cut, about
    # the floor. After ten passes on scrap the next cut starts 0.18 mm worn.
    part, cell, program, model, _ = setup()
    world = world_with("xiong2020-blade", model, [ToolWear(rate=0.3)])
    sim = simulate(part, cell, world, program, seed=4)
    runs = [RunPoints(sim.points, cell, program, None, "cut")]
    one = dict(candidates=["ToolWear"], rank_all=True, check_top=False, dexels=DEXELS)
    c1 = diagnose(part, cell, runs, model, cache={}, **one).candidates[0]
    L = program_cut_length(program, part)
    exps = {k: e for k, _, e, _ in catalogue(pass_mm=L)}["worn-cutter"]
    runs += new_runs(part, cell, world, exps, session=1, tool_cut_mm=WEAR_IN_PASSES * L)
    c2 = diagnose(part, cell, runs, model, cache={}, **one).candidates[0]
    _, lo1, hi1 = c1.params["rate"]
    _, lo2, hi2 = c2.params["rate"]
    assert lo2 <= 0.3 <= hi2, c2.params
    # The lever is ten cuts' length. Measured: one cut [0.29, 0.5] (cut off by the bound),
    # with the worn cutter 0.292 [0.269, 0.314]: at least three times narrower.
    assert hi2 - lo2 < (hi1 - lo1) / 3, (c1.params, c2.params)
    assert c2.delta_bic < -10.0 and c2.delta_bic < c1.delta_bic - 10.0
