"""Tracker measurements of the arm in the diagnosis: registered, their placements projected
out, predicted and linearised like a cut, and fitted jointly with the cuts. The references:
the simulated tracker's measurement of the arm (:func:`compensation.sim.plans.measure_arm`,
its own composition of the world's effects), finite differences, a known tracker pose and
injected gross outliers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cam import se3
from compensation.diagnose import RunPoints, add_and_refit, diagnose
from compensation.diagnose.arm import arm_map, arm_observation, arm_predict, register_arm
from compensation.effects import (
    JointZeroOffsets,
    LinkLengthErrors,
    SpindleRunout,
    SpindleTilt,
    ThermalDrift,
    ToolWear,
)
from compensation.experiments import Experiment, Plan, histories
from compensation.sim import WorldEffect
from compensation.sim.plans import arm_poses, measure_arm, run_plan
from metrology.poses import PoseSet
from robotprog.execution import History, program_cut_length
from tests.test_diagnose import DEXELS, setup, world_with

ARM = Experiment("arm", "arm", poses=30, dwell_s=5.0, reflector_mm=(0.0, 80.0, -150.0))
HOT = History(((-120.0, -20.0),), heating=False)  # a cut that ended 20 s before


def _arm(world, effects, seed=4, exp=ARM, history=HOT):
    """The still arm measured in ``world`` with only ``effects`` acting, noise-free."""
    part, cell, program, _, _ = setup()
    w = dataclasses.replace(world, effects=tuple(WorldEffect(e, True) for e in effects))
    rng = np.random.default_rng(seed)
    q = arm_poses(cell, program.q.mean(axis=0), exp, rng)
    return part, cell, measure_arm(cell, part.tool, w, exp, q, history, rng, 0.0)


@pytest.fixture(scope="module")
def quiet_world():
    """The default world's tracker without noise or gross outliers, nothing acting."""
    *_, base = setup()
    tracker = dataclasses.replace(base.tracker, mpe_const=0.0, mpe_per_m=0.0, outlier_rate=0.0)
    return dataclasses.replace(base, tracker=tracker, effects=())


@pytest.mark.parametrize(
    "effect",
    [
        JointZeroOffsets(d2=4e-4, d3=-3e-4, d5=6e-4),
        LinkLengthErrors(l2=0.4, l3=-0.3, l4=0.25),
        ThermalDrift(dx=0.08, dy=-0.05, dz=0.04, tau=30.0),
    ],
    ids=lambda e: type(e).__name__,
)
def test_the_arm_map_predicts_what_the_simulated_tracker_measures(quiet_world, effect):
    part, cell, res = _arm(quiet_world, [effect])
    # The true points through the registration: the tracker's frame is the world's own
    # pose of its tracker, which the registration has to find.
    poses = dataclasses.replace(res.poses, xyz=res.true_xyz)
    am = register_arm(cell, part.tool, poses, HOT, 0.0)
    obs = arm_observation(am)
    zero = type(effect)()
    exact = arm_predict(cell, am, [effect]).values
    # The measurement, predicted: to second order of the registration's rotation (measured
    # 1.4e-5 mm against 0.05 mm; the tracker's noise is 0.01 mm).
    assert np.abs(obs.y - exact).max() < 1e-3 * np.abs(exact).max()
    lin = arm_map(cell, am, arm_predict(cell, am, [zero])).signature(
        effect, effect.theta, zero.theta
    )
    assert np.sqrt(np.mean((lin - exact) ** 2)) < 0.02 * np.sqrt(np.mean(exact**2))
    # The derivative columns against central differences of the exact prediction.
    cmap = arm_map(cell, am, arm_predict(cell, am, [zero]))
    X = cmap.columns(zero, effect.theta * 0 + zero.theta)
    fds = {}
    for j, p in enumerate(type(effect).params):
        if p.name == "tau":
            continue
        h = 1e-3 * max(abs(p.bounds[0]), abs(p.bounds[1]))
        up, dn = (type(effect)(**{p.name: zero.theta[j] + s * h}) for s in (1, -1))
        fds[j] = (arm_predict(cell, am, [up]).values - arm_predict(cell, am, [dn]).values) / (2 * h)
    # A joint-1 offset or a base height is a placement of the tracker: projected out, its
    # column is zero up to rounding; so the tolerance is the largest column's.
    scale = max(np.abs(fd).max() for fd in fds.values())
    for j, fd in fds.items():
        assert np.abs(X[:, j] - fd).max() < 1e-5 * scale, type(effect).params[j].name


def test_a_tilted_spindle_is_a_placement_of_the_reflector_on_it(quiet_world):
    """A constant rotation of the spindle on the flange moves the reflector on it by a
    constant in the tool frame: what the reflector's unknown offset takes up."""
    tilt = SpindleTilt(ax=1e-3, ay=-8e-4)
    part, cell, res = _arm(quiet_world, [tilt])
    _, _, still = _arm(quiet_world, [])
    assert np.abs(res.true_xyz - still.true_xyz).max() > 0.1  # the points do move
    am = register_arm(cell, part.tool, dataclasses.replace(res.poses, xyz=res.true_xyz))
    assert np.abs(arm_observation(am).y).max() < 1e-5
    assert np.abs(arm_predict(cell, am, [tilt]).values).max() < 1e-9


def test_what_the_still_arm_does_not_see_leaves_its_points_alone(quiet_world):
    part, cell, still = _arm(quiet_world, [])
    _, _, worn = _arm(quiet_world, [ToolWear(rate=0.4), SpindleRunout(runout=0.08)])
    assert np.array_equal(still.true_xyz, worn.true_xyz)
    am = register_arm(cell, part.tool, still.poses, HOT, 0.0)
    cmap = arm_map(cell, am, arm_predict(cell, am, []))
    for e in (ToolWear(), SpindleRunout()):
        assert not cmap.columns(e, e.theta).any()


def test_the_placements_of_tracker_and_reflector_are_taken_out_exactly(quiet_world):
    part, cell, res = _arm(quiet_world, [])
    # The reflector 3 mm off where the file says it is, and the tracker somewhere else:
    # nothing of either may be left in the rows.
    said = dataclasses.replace(
        res.poses, reflector=tuple(np.add(res.poses.reflector, (3.0, -2.0, 1.5)))
    )
    T = se3.exp_se3_many(np.array([[40.0, -25.0, 10.0, 0.02, -0.01, 0.03]]))[0]
    moved = dataclasses.replace(said, xyz=se3.apply(T, res.true_xyz))
    am = register_arm(cell, part.tool, moved, HOT, 0.0)
    assert np.abs(arm_observation(am).y).max() < 1e-6
    assert am.basis.shape == (90, 81) and np.allclose(am.basis.T @ am.basis, np.eye(81))


def test_the_registration_finds_the_tracker_and_lists_gross_outliers(quiet_world):
    part, cell, res = _arm(quiet_world, [])
    xyz = res.true_xyz.copy()
    xyz[[4, 17]] += [[0.0, 2.0, 0.0], [-0.9, 0.0, 0.6]]  # two knocked nests, 2 and 1.1 mm
    said = (1.0, 78.0, -151.0)  # the file's reflector, 2.4 mm off the true (0, 80, -150)
    poses = dataclasses.replace(res.poses, xyz=xyz, reflector=said)
    am = register_arm(cell, part.tool, poses, HOT, 0.0)
    assert am.converged and [r["label"] for r in am.rejected] == ["P005", "P018"]
    assert [round(r["error_mm"], 2) for r in am.rejected] == [2.0, 1.08]
    assert np.allclose(am.reflector, ARM.reflector_mm, atol=1e-6)
    T_true = quiet_world.tracker.T_world_tracker  # the tracker's pose in the world
    assert np.abs(se3.apply(am.T_world_tracker, xyz) - se3.apply(T_true, xyz)).max() < 1e-6
    with pytest.raises(ValueError, match="at least 4 poses"):
        short = PoseSet(res.poses.labels[:3], res.poses.q[:3], xyz[:3], res.poses.t[:3])
        register_arm(cell, part.tool, short)


@pytest.fixture(scope="module")
def link_runs():
    """Link-length errors hidden on the blade: the cut, then the arm measured at 30 poses
    with a reflector on the spindle; the world's noise, outliers on."""
    part, cell, program, model, _ = setup()
    hidden = [LinkLengthErrors(l2=0.3, l3=-0.25, l4=0.3, l5=0.2)]
    world = dataclasses.replace(world_with("xiong2020-blade", model, hidden), seed=8)
    world = dataclasses.replace(
        world, tracker=dataclasses.replace(world.tracker, outlier_rate=0.02)
    )
    pr = run_plan(part, cell, world, Plan("cut-arm", (Experiment("cut", "cut"), ARM)))
    hs = histories(pr.measurement.runs, [program_cut_length(program, part), 0.0])
    arm_run = pr.measurement.runs[1]
    return [
        RunPoints(pr.results[0].points, cell, program, hs[0], "cut"),
        RunPoints(pr.results[1].poses, cell, None, hs[1], "arm", t0=arm_run.start_s),
    ]


def test_the_arm_beside_the_cut_tells_link_lengths_from_joint_offsets(link_runs):
    part, cell, _, model, _ = setup()
    one = diagnose(part, cell, link_runs[0].points, model, dexels=DEXELS, cache={})
    both = diagnose(part, cell, link_runs[::-1], model, dexels=DEXELS, cache={})
    names = [c.name for c in one.candidates]
    # One cut: the joint offsets fit about as well (measured: ranked first).
    assert names.index("JointZeroOffsets") <= 1 and names.index("LinkLengthErrors") <= 2, names
    top = both.candidates[0]
    assert top.name == "LinkLengthErrors" and top.probability >= 0.9, [
        (c.name, c.probability) for c in both.candidates
    ]
    for p, v in {"l2": 0.3, "l3": -0.25, "l4": 0.3}.items():
        _, lo, hi = top.params[p]
        assert lo <= v <= hi, (p, top.params[p])
    # The cut first whatever the order given; the arm's own figures.
    assert [r["label"] for r in both.runs] == ["cut", "arm"]
    arm = both.runs[1]
    assert arm["kind"] == "arm" and arm["registered"]
    assert arm["points"] == 3 * 30 - 9 - 3 * len(
        [r for r in both.rejected if r.get("run") == "arm"]
    )
    assert arm["misfit_z"] > 2.33  # the nominal model misses the arm's error
    assert both.on_surface.sum() == one.residual.size
    # With the link lengths added the arm's rows are at the noise its file states (u95, the
    # tracker's MPE; the cuts' datum faces, T-probe included, say a third more).
    res = add_and_refit(part, cell, link_runs, model, ["LinkLengthErrors"], dexels=DEXELS)
    after = res.steps[-1].runs[1]
    assert after["kind"] == "arm" and abs(after["misfit_z"]) < 2.33, after
    sigma = np.sqrt(np.mean(link_runs[1].points.u95 ** 2)) / 2.7955
    assert after["floor_mm"] == pytest.approx(np.hypot(sigma, model.path_noise[0]), rel=0.05)


def test_a_measurement_of_the_arm_alone_is_refused(link_runs):
    part, cell, _, model, _ = setup()
    with pytest.raises(ValueError, match="at least one cut"):
        diagnose(part, cell, [link_runs[1]], model, dexels=DEXELS)


@pytest.mark.slow
def test_at_the_floor_the_suggestion_looks_behind_the_model():
    """Joint offsets of 0.035 to 0.056 mrad hidden on the blade leave its cut at the floor
    (the datum frame takes most of them up). The suggestion then weighs "nothing more"
    against each candidate the cut cannot exclude, by the posterior stated there: the arm
    at 30 poses shows the joint offsets in every simulation and cannot show runout or
    wear (they do not move the still arm), and raises no false alarm; a cutter worn in on
    scrap shows wear. Each score is the hits weighted by that posterior (recomputed
    here). Run in the same world, the arm's poses let the selection over cut and arm add
    the joint offsets and reach the floor."""
    from compensation.diagnose import select_effects
    from compensation.diagnose.suggest import (
        NOTHING,
        catalogue,
        floor_weights,
        hypotheses,
        new_runs,
        suggest,
    )
    from compensation.sim import simulate

    part, cell, program, model, _ = setup()
    hidden = [JointZeroOffsets(d2=3.5e-5, d3=-3.5e-5, d5=5.6e-5)]
    world = dataclasses.replace(world_with("xiong2020-blade", model, hidden), seed=5)
    sim = simulate(part, cell, world, program, seed=3)
    runs = [RunPoints(sim.points, cell, program, None, "cut")]
    d = diagnose(part, cell, runs, model, dexels=DEXELS, cache={})
    assert not d.systematic, d.verdict
    names = ["JointZeroOffsets", "SpindleRunout", "ToolWear"]
    keys = ["again", "arm-poses", "worn-cutter"]
    ranked = {
        s.key: s for s in suggest(part, cell, runs, d, dexels=DEXELS, keys=keys, candidates=names)
    }
    assert set(ranked) == set(keys)
    arm, worn = ranked["arm-poses"].by_hypothesis, ranked["worn-cutter"].by_hypothesis
    assert set(arm) == {NOTHING, *names}
    assert arm[NOTHING] == 1.0 and arm["JointZeroOffsets"] == 1.0
    assert arm["SpindleRunout"] == 0.0 and arm["ToolWear"] == 0.0
    assert worn["ToolWear"] == 1.0 and worn[NOTHING] == 1.0
    floor, hyps = hypotheses(part, cell, runs, d, candidates=names, dexels=DEXELS, cache={})
    w = dict(zip([h for h, _ in hyps], floor_weights(floor, hyps), strict=True))
    assert sum(w.values()) == pytest.approx(1.0)
    for s in ranked.values():
        assert s.p_right == pytest.approx(sum(w[h] * hit for h, hit in s.by_hypothesis.items()))
    exps = {k: e for k, _, e, _ in catalogue()}["arm-poses"]
    runs += new_runs(part, cell, world, exps, session=1)
    sel = select_effects(part, cell, runs, model, dexels=DEXELS)
    assert sel.added == ("JointZeroOffsets",) and not sel.steps[-1].systematic


@pytest.mark.slow
def test_diagnose_takes_a_manifests_arm_run_and_refuses_a_short_one(tmp_path):
    import json

    from click.testing import CliRunner

    from compensation.cli import main
    from tests.conftest import CELL, ROOT

    part = ROOT / "samples" / "xiong2020-blade" / "part.toml"
    world = ROOT / "samples" / "worlds" / "one-hidden.toml"
    plan = ROOT / "samples" / "plans" / "three-runs.toml"
    sim = ["simulate", str(part), "--cell", str(CELL), "--world", str(world), "--plan"]
    res = CliRunner().invoke(main, [*sim, str(plan), "-o", str(tmp_path / "m")])
    assert res.exit_code == 0, res.output
    manifest = tmp_path / "m" / "xiong2020-blade" / "measurement.toml"
    args = ["diagnose", str(manifest), "--part", str(part), "--cell", str(CELL), "--model"]
    args += [str(ROOT / "samples" / "models" / "nominal.toml"), "--dexels", "100x15", "-o"]
    res = CliRunner().invoke(main, [*args, str(tmp_path / "d")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "d" / "diagnosis.json").read_text())
    runs = {r["label"]: r for r in summary["runs"]}
    assert list(runs) == ["cut1", "cut2", "arm"] and runs["arm"]["kind"] == "arm"
    assert runs["arm"]["registered"] and runs["arm"]["points"] == 3 * 12 - 9
    assert "coordinates of the arm" in (tmp_path / "d" / "diagnosis.txt").read_text()
    rows = (tmp_path / "d" / "diagnosis_points.csv").read_text().splitlines()[1:]
    assert {r.split(",", 1)[0] for r in rows} == {"cut1", "cut2"}  # no arm rows there
    assert len(rows) == runs["cut1"]["points"] + runs["cut2"]["points"]
    # An arm run of three poses: refused naming its file, nothing written.
    poses = manifest.parent / "arm" / "poses.csv"
    poses.write_text("\n".join(poses.read_text().splitlines()[:8]) + "\n")
    res = CliRunner().invoke(main, [*args, str(tmp_path / "e")])
    assert res.exit_code == 2 and "poses.csv: 3 poses: an arm run needs at least 4" in res.output
    written = [p for p in (tmp_path / "e").rglob("*") if not p.name.startswith(".robomill")]
    assert not written and "Traceback" not in res.output  # the folder's bookkeeping alone
