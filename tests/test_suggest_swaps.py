"""At the floor, a wrong effect selected in a rival's place: the selection keeps each added
effect's rivals, and the suggestion weighs each rival in that place as a hypothesis. The
references: the posterior's closed form for the weights, and the known physics of link
lengths against joint offsets (one more cut cannot tell them apart, the arm measured at
other poses can; tests/test_diagnose_arm.py)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from compensation.diagnose import RunPoints, add_and_refit
from compensation.diagnose.suggest import NOTHING, Swap, floor_weights
from compensation.effects import LinkLengthErrors
from tests.test_diagnose import DEXELS, setup, world_with


def test_a_swaps_weight_is_its_ratio_against_all_the_model_as_it_stands_holds():
    floor = SimpleNamespace(probability_model=0.3)
    cands = [SimpleNamespace(name=n, probability=p) for n, p in [("A", 0.2), ("B", 0.1)]]
    rival = SimpleNamespace(name="C")
    hyps = [(NOTHING, None), *((c.name, c) for c in cands)]
    hyps += [("C in place of A", Swap("A", rival, None, 0.5)), ("x", Swap("B", rival, None, 1.5))]
    w = floor_weights(floor, hyps)
    # The plain hypotheses share 1 (0.3 : 0.2 : 0.1), each swap its ratio; then normalised.
    plain = np.array([0.3, 0.2, 0.1]) / 0.6
    assert w == pytest.approx(np.r_[plain, 0.5, 1.5] / 3.0)
    # Without swaps: the posterior normalised, as before.
    assert floor_weights(floor, hyps[:3]) == pytest.approx(plain)


@pytest.mark.slow
def test_at_the_floor_the_suggestion_weighs_the_rival_of_an_effect_selected_in_its_place():
    """Link lengths hidden on the blade, the joint offsets added instead: one cut reaches
    the floor with either (tests/test_diagnose_arm.py). The refit keeps the link lengths
    as the joint offsets' rival; the suggestion weighs them in the offsets' place: the
    arm at 30 poses tells the two apart in every simulation, the same cut again in none,
    and the arm's poses rank first."""
    from compensation.diagnose.suggest import hypotheses, suggest
    from compensation.sim import simulate

    part, cell, program, model, _ = setup()
    hidden = [LinkLengthErrors(l2=0.3, l3=-0.25, l4=0.3, l5=0.2)]
    world = dataclasses.replace(world_with("xiong2020-blade", model, hidden), seed=8)
    runs = [RunPoints(simulate(part, cell, world, program).points, cell, program, None, "cut")]
    res = add_and_refit(part, cell, runs, model, ["JointZeroOffsets"], dexels=DEXELS)
    d = res.steps[-1]
    assert not d.systematic, d.verdict
    assert "LinkLengthErrors" in res.rivals["JointZeroOffsets"], res.rivals
    names = ["LinkLengthErrors", "SpindleRunout"]
    rivals = {"JointZeroOffsets": ("LinkLengthErrors",)}
    floor, hyps = hypotheses(
        part, cell, runs, d, candidates=names, dexels=DEXELS, cache={}, rivals=rivals
    )
    swap = dict(hyps)["LinkLengthErrors in place of JointZeroOffsets"]
    assert isinstance(swap, Swap) and "JointZeroOffsets" not in swap.base.model.effects
    p = {c.name: c.probability for c in swap.base.candidates}
    assert swap.ratio == pytest.approx(p["LinkLengthErrors"] / p["JointZeroOffsets"])
    ranked = suggest(
        part,
        cell,
        runs,
        d,
        dexels=DEXELS,
        keys=["again", "arm-poses"],
        candidates=names,
        rivals=rivals,
    )
    by = {s.key: s for s in ranked}
    assert ranked[0].key == "arm-poses", [(s.key, s.p_right) for s in ranked]
    assert by["arm-poses"].by_hypothesis[swap.name] == 1.0
    assert by["again"].by_hypothesis[swap.name] == 0.0
    w = dict(zip([h for h, _ in hyps], floor_weights(floor, hyps), strict=True))
    for s in ranked:
        assert s.p_right == pytest.approx(sum(w[h] * hit for h, hit in s.by_hypothesis.items()))
