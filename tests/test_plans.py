"""Measurement plans: the plan and manifest files, `simulate --plan`, and one consistent
world over several runs (heat across cuts and pauses, wear across cuts, the arm measured
with the tracker)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from cam import se3
from cam.errors import InputFileError
from cam.part import load_part
from compensation.cli import main
from compensation.effects import JointZeroOffsets, ThermalDrift, ToolWear
from compensation.experiments import (
    Experiment,
    Plan,
    histories,
    load_measurement,
    load_plan,
    plan_toml,
)
from compensation.sim import load_world, simulate
from compensation.sim.plans import run_plan, write_plan_run
from compensation.sim.world import WorldEffect
from metrology.points import read_points
from metrology.poses import PoseSet, read_poses, write_poses
from metrology.tracker import Tracker
from robotprog.cell import load_cell
from robotprog.execution import History, thermal_state
from tests.conftest import CELL, ROOT, WORLD

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


@pytest.fixture(scope="module")
def setup():
    part = load_part(XIONG)
    return part, load_cell(CELL), load_world(WORLD, part)


def _world(world, *effects, exact=False):
    """``world`` with only ``effects`` (hidden), a coarse dexel grid, and a noise-free
    tracker when ``exact``."""
    w = replace(world, effects=tuple(WorldEffect(e, True) for e in effects), dexels=(60, 12))
    if exact:
        w = replace(w, tracker=Tracker(world.tracker.T_world_tracker, 0.0, 0.0, 0.0))
    return w


def test_a_plan_of_one_cut_is_the_single_cut(setup):
    part, cell, world = setup
    w = replace(world, dexels=(60, 12))
    pr = run_plan(part, cell, w, Plan("one", (Experiment("cut1", "cut"),)))
    one = simulate(part, cell, w)
    (sim,) = pr.results
    np.testing.assert_array_equal(sim.points.xyz, one.points.xyz)
    # On the plan's clock the probing starts when the cut ends.
    np.testing.assert_allclose(sim.points.t, one.points.t + pr.measurement.runs[0].end_s)
    assert sim.points.labels == one.points.labels


def test_heat_builds_over_cuts_and_decays_in_pauses(setup):
    part, cell, world = setup
    d, tau = np.array([0.0, 0.0, 0.08]), 20.0
    w = _world(world, ThermalDrift(dx=d[0], dy=d[1], dz=d[2], tau=tau))
    plan = Plan(
        "heat",
        (
            Experiment("a", "cut", n_u=3, n_v=2, datum_points=3),
            Experiment("b", "cut", n_u=3, n_v=2, datum_points=3),
            Experiment("c", "cut", pause_s=300.0, n_u=3, n_v=2, datum_points=3),
        ),
    )
    pr = run_plan(part, cell, w, plan)
    runs = pr.measurement.runs
    # The clock: each cut after the previous one's probing (and the pause).
    assert runs[1].start_s > runs[0].end_s and runs[2].start_s - runs[1].end_s > 300.0
    for k, sim in enumerate(pr.results):
        ex = sim.execution
        # The tip's motion along the tool's z, against the closed-form thermal state of
        # every earlier cut's heat decayed to this cut's start.
        T_nom = ex.context.T_part_tool
        dp = ex.T_part_tool[:, :3, 3] - T_nom[:, :3, 3]
        along = np.einsum("ni,ni->n", dp, T_nom[:, :3, 2])
        earlier = tuple((r.start_s - runs[k].start_s, r.end_s - runs[k].start_s) for r in runs[:k])
        x, _ = thermal_state(ex.context.t, tau, History(earlier))
        np.testing.assert_allclose(along, d[2] * x, atol=1e-9)
        if k == 0:
            assert abs(along[0]) < 1e-9  # a cold start
    start = [
        sim.execution.T_part_tool[0, :3, 3] - sim.execution.context.T_part_tool[0, :3, 3]
        for sim in pr.results
    ]
    # The second cut starts warm (its 7.3 s predecessor's heat, 32 s of probing later:
    # 0.08 mm x 0.31 x exp(-32 / 20) = 5 um); after 300 s more the third starts cold.
    assert np.linalg.norm(start[1]) > 0.05 * d[2] > 1e4 * np.linalg.norm(start[2])


def test_wear_accumulates_across_cuts_until_a_new_tool(setup):
    part, cell, world = setup
    w = _world(world, ToolWear(rate=0.05))
    small = {"n_u": 3, "n_v": 2, "datum_points": 3}
    plan = Plan(
        "wear",
        (
            Experiment("a", "cut", repeats=2, **small),
            Experiment("b", "cut", new_tool=True, **small),
        ),
    )
    pr = run_plan(part, cell, w, plan)
    r = [sim.execution.radius for sim in pr.results]
    length = [sim.execution.context.cut_length for sim in pr.results]
    L = length[0][-1]  # one cut's length, mm
    assert L > 50
    np.testing.assert_allclose(length[1], length[0] + L)  # the same cutter, further on
    np.testing.assert_allclose(r[0] - r[1], 0.05 * L / 1000, atol=1e-12)
    np.testing.assert_array_equal(r[2], r[0])  # a new tool
    assert [run.label for run in pr.measurement.runs] == ["a-1", "a-2", "b"]


def test_a_plan_goes_on_with_a_cutter_used_before(setup, tmp_path):
    """``tool_cut_mm``: the first cut of a plan keeps a cutter that has cut that far in an
    earlier session; its radius is the fresh one less rate x that length, and the manifest
    and the diagnosis's histories carry the length."""
    part, cell, world = setup
    rate, before = 0.05, 250.0
    w = _world(world, ToolWear(rate=rate))
    small = {"n_u": 3, "n_v": 2, "datum_points": 3}
    fresh = run_plan(part, cell, w, Plan("fresh", (Experiment("a", "cut", **small),)))
    plan = Plan("kept", (Experiment("a", "cut", **small),), session=1, tool_cut_mm=before)
    kept = run_plan(part, cell, w, plan)
    np.testing.assert_allclose(
        fresh.results[0].execution.radius - kept.results[0].execution.radius,
        rate * before / 1000,
        atol=1e-12,
    )
    write_plan_run(kept, tmp_path)
    m = load_measurement(tmp_path / "measurement.toml")
    assert m.tool_cut_mm == pytest.approx(before)
    assert histories(m.runs, [100.0], m.tool_cut_mm)[0].cut_length == pytest.approx(before)
    q = tmp_path / "q.toml"
    q.write_text(plan_toml(plan))
    assert load_plan(q).tool_cut_mm == pytest.approx(before)
    # A length cut before, with a first cut on a new cutter: refused, by line and field.
    q.write_text(plan_toml(plan).replace('kind = "cut"', 'kind = "cut"\nnew_tool = true'))
    with pytest.raises(InputFileError) as exc:
        load_plan(q)
    assert "q.toml:5: tool_cut_mm: " in str(exc.value) and "new_tool = true" in str(exc.value)


def test_the_suggested_same_cutter_plan_reads_back_with_the_length_cut(tmp_path):
    from compensation.diagnose.suggest import Suggestion, catalogue, suggested_plan

    words, exps = next((w, e) for k, w, e, _ in catalogue() if k == "same-cutter")
    best = Suggestion("same-cutter", words, exps, 1, 10.0, 0.8, {"ToolWear": 1.0}, 0.7, 0, 123.4)
    p = tmp_path / "suggested_plan.toml"
    p.write_text(suggested_plan(best))
    plan = load_plan(p)
    assert plan.tool_cut_mm == pytest.approx(123.4) and not plan.experiments[0].new_tool
    assert plan.session == 1 and plan.experiments[0].name == "same-cutter"


def test_the_arm_measured_with_the_tracker_is_forward_kinematics_of_the_true_arm(setup):
    part, cell, world = setup
    d = np.array([2e-4, -3e-4, 1e-4, 5e-4, -2e-4, 4e-4])
    w = _world(world, JointZeroOffsets(**{f"d{i + 1}": v for i, v in enumerate(d)}), exact=True)
    exp = Experiment("arm", "arm", poses=7, reflector_mm=(10.0, -20.0, -150.0))
    pr = run_plan(
        part, cell, w, Plan("p", (Experiment("c", "cut", n_u=3, n_v=2, datum_points=3), exp))
    )
    arm = pr.results[1]
    q = arm.poses.q
    # Independent: the flange of FK(q + d), the tool on it, the reflector in the tool frame,
    # into the tracker frame.
    T = cell.T_world_base @ cell.robot.fk_many(q + d) @ cell.T_tool
    p_world = np.einsum("nij,j->ni", T, np.append(exp.reflector_mm, 1.0))[:, :3]
    want = se3.apply(se3.invert(w.tracker.T_world_tracker), p_world)
    np.testing.assert_allclose(arm.poses.xyz, want, atol=1e-6)
    # The poses spread about the cut's configuration, inside the limits.
    assert np.all(q >= cell.robot.lower) and np.all(q <= cell.robot.upper)
    assert np.ptp(q, axis=0).min() > np.radians(5)
    run = pr.measurement.runs[1]
    np.testing.assert_allclose(arm.poses.t - run.start_s, exp.dwell_s * np.arange(1, 8))
    # The stated accuracy: the tracker's MPE at each point's distance from it; a noise-free
    # simulated tracker states none.
    dist = np.linalg.norm(want, axis=1) / 1000.0
    tr = world.tracker
    np.testing.assert_allclose(tr.mpe_at(p_world), tr.mpe_const + tr.mpe_per_m * dist)
    assert arm.poses.u95 is None


def test_histories_follow_the_runs_on_the_clock():
    from compensation.experiments import Run

    e = Experiment("c", "cut")
    runs = [
        Run(e, None, 0.0, 10.0),
        Run(Experiment("arm", "arm"), None, 20.0, 50.0),
        Run(replace(e, name="d", new_tool=True), None, 60.0, 70.0),
        Run(replace(e, name="e"), None, 100.0, 110.0),
    ]
    h = histories(runs, [500.0, 0.0, 400.0, 400.0])
    assert h[0].running == () and h[0].heating and h[0].cut_length == 0
    assert h[1].running == ((-20.0, -10.0),) and not h[1].heating
    assert h[2].running == ((-60.0, -50.0),) and h[2].cut_length == 0  # a new tool
    assert h[3].running == ((-100.0, -90.0), (-40.0, -30.0)) and h[3].cut_length == 400.0


PLAN = """format = "robomill-plan"
version = 1
name = "p"

[[experiment]]
name = "cut1"
kind = "cut"

[[experiment]]
name = "again"
kind = "cut"
pause_s = 60
phi_deg = 30
"""


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        (
            'kind = "cut"\n\n',
            'kind = "probe"\n\n',
            "p.toml:7: experiment[0].kind: must be one of cut, arm",
        ),
        (
            "pause_s = 60",
            "pause_s = -1",
            "p.toml:12: experiment[1].pause_s: needs a finite number in [0, 1e+06] s",
        ),
        (
            "phi_deg = 30",
            "phi_deg = 30\ncolour = 1",
            "p.toml:14: experiment[1].colour: unknown key for a cut",
        ),
        ('name = "again"', 'name = "cut1"', "experiment[1].name: 'cut1' is used twice"),
        ('name = "again"', 'name = "a b"', "experiment[1].name: needs a name of letters"),
        ("phi_deg = 30", "poses = 3", "experiment[1].poses: unknown key for a cut experiment"),
        ("phi_deg = 30", "shift_mm = [1, 2]", "experiment[1].shift_mm: needs three numbers"),
        ("version = 1", "version = 2", "format: must be 'robomill-plan' version 1"),
    ],
)
def test_bad_plan_files_name_the_line_and_field(tmp_path, old, new, needle):
    p = tmp_path / "p.toml"
    assert old in PLAN
    p.write_text(PLAN.replace(old, new, 1))
    with pytest.raises(InputFileError) as exc:
        load_plan(p)
    assert needle in str(exc.value)


def test_a_plan_reads_back_from_its_own_text(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text(PLAN)
    plan = load_plan(p)
    assert plan.experiments[1] == Experiment("again", "cut", pause_s=60.0, phi_deg=30.0)
    q = tmp_path / "q.toml"
    q.write_text(plan_toml(plan, "written back"))
    assert load_plan(q).experiments == plan.experiments
    arm_only = tmp_path / "arm.toml"
    arm_only.write_text(
        PLAN.split("[[experiment]]")[0] + '[[experiment]]\nname = "a"\nkind = "arm"\n'
    )
    # The arm measured alone is a plan (the one --suggest may write after a cut); what
    # needs a cut is the diagnosis over every measurement (tests/test_diagnose_arm.py).
    assert [e.kind for e in load_plan(arm_only).experiments] == ["arm"]


@pytest.fixture(scope="module")
def plan_folder(tmp_path_factory, setup):
    part, cell, world = setup
    w = _world(world, ThermalDrift(dz=0.05, tau=10.0))
    plan = Plan(
        "two",
        (
            Experiment("cut1", "cut", n_u=4, n_v=3, datum_points=4),
            Experiment(
                "cut2",
                "cut",
                n_u=4,
                n_v=3,
                datum_points=4,
                axis_lines=2,
                axis_points=5,
                datums_again=True,
            ),
            Experiment("arm", "arm", poses=4),
        ),
    )
    out = tmp_path_factory.mktemp("plan")
    write_plan_run(run_plan(part, cell, w, plan), out)
    return out


def test_the_manifest_names_every_run_and_reads_back(plan_folder):
    m = load_measurement(plan_folder / "measurement.toml")
    assert [r.label for r in m.runs] == ["cut1", "cut2", "arm"]
    assert m.part == "xiong2020-blade" and m.cell == "kr210-flank" and m.world == "default"
    p2 = read_points(m.file(m.runs[1]))
    feats = p2.features
    # 12 grid points, 2 lines of 5 along the rulings, then the datums twice.
    assert sum(f == "surface" for f in feats) == 12 + 10
    assert sum(lab.startswith("L") for lab in p2.labels) == 10
    assert sum(f == "datum_A" for f in feats) == 8
    assert read_poses(m.file(m.runs[2])).q.shape == (4, 6)
    t1, t2 = read_points(m.file(m.runs[0])).t, p2.t
    assert t1[0] >= m.runs[0].end_s and t2[0] >= m.runs[1].end_s > t1[-1]


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        (
            'file = "cut2/points.csv"',
            'file = "cut9/points.csv"',
            "cut9/points.csv: no such file next to the manifest",
        ),
        ('kind = "arm"', 'kind = "probe"', "kind: must be one of cut, arm"),
        ('part = "xiong2020-blade"\n', "", "part: needs the part's name"),
    ],
)
def test_bad_manifests_are_refused_with_the_reason(plan_folder, tmp_path, old, new, needle):
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(plan_folder, folder)
    text = (folder / "measurement.toml").read_text()
    assert old in text
    (folder / "measurement.toml").write_text(text.replace(old, new, 1))
    with pytest.raises(InputFileError) as exc:
        load_measurement(folder / "measurement.toml")
    assert needle in str(exc.value)


def test_runs_out_of_order_in_a_manifest_are_refused(plan_folder, tmp_path):
    import re
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(plan_folder, folder)
    text = (folder / "measurement.toml").read_text()
    # The second cut moved to before the first one ended.
    text = re.sub(r"(file = \"cut2/points.csv\"\nstart_s = )[0-9.]+", r"\g<1>1.000", text)
    (folder / "measurement.toml").write_text(text)
    with pytest.raises(InputFileError, match="must not overlap"):
        load_measurement(folder / "measurement.toml")


def test_poses_files_round_trip_and_refuse_bad_rows(tmp_path):
    rng = np.random.default_rng(4)
    ps = PoseSet(
        ("P1", "P2"),
        rng.normal(0, 1, (2, 6)),
        rng.normal(0, 900, (2, 3)),
        np.array([1.5, np.nan]),
        reflector=(1.0, 2.0, 3.0),
    )
    f = write_poses(tmp_path / "poses.csv", ps)
    back = read_poses(f)
    np.testing.assert_allclose(back.q, ps.q, atol=1e-8)
    np.testing.assert_allclose(back.xyz, ps.xyz, atol=1e-6)
    assert back.labels == ps.labels and back.reflector == (1.0, 2.0, 3.0) and np.isnan(back.t[1])
    lines = f.read_text().splitlines()
    (tmp_path / "bad.csv").write_text("\n".join([*lines[:-1], "P2,1,2,3"]) + "\n")
    with pytest.raises(InputFileError, match=r"bad.csv:7: 4 columns where the header has 11"):
        read_poses(tmp_path / "bad.csv")
    (tmp_path / "dup.csv").write_text("\n".join([*lines, lines[-1]]) + "\n")
    with pytest.raises(InputFileError, match="label 'P2' is used twice"):
        read_poses(tmp_path / "dup.csv")
    # The instrument's stated accuracy per point, when it gives one.
    stated = replace(ps, u95=np.array([0.031, 0.027]))
    f = write_poses(tmp_path / "u95.csv", stated)
    assert f.read_text().splitlines()[4].endswith(",t,u95")
    np.testing.assert_allclose(read_poses(f).u95, [0.031, 0.027], atol=1e-9)
    assert read_poses(tmp_path / "poses.csv").u95 is None
    rows = f.read_text().splitlines()
    (tmp_path / "u0.csv").write_text("\n".join([*rows[:-1], rows[-1].rsplit(",", 1)[0] + ",0"]))
    with pytest.raises(InputFileError, match=r"u0.csv:7: u95: must be a number of mm above 0"):
        read_poses(tmp_path / "u0.csv")


def test_simulate_with_a_plan_writes_the_manifest_and_refuses_a_bad_plan(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(
        PLAN.replace("phi_deg = 30\n", "n_u = 4\nn_v = 3\ndatum_points = 4\n").replace(
            'kind = "cut"\n\n', 'kind = "cut"\nn_u = 4\nn_v = 3\ndatum_points = 4\n\n', 1
        )
    )
    args = ["simulate", str(XIONG), "--cell", str(CELL), "--plan", str(plan), "-o"]
    res = CliRunner().invoke(main, [*args, str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "cut1" in res.output and "again" in res.output
    m = load_measurement(tmp_path / "out" / "xiong2020-blade" / "measurement.toml")
    assert [r.label for r in m.runs] == ["cut1", "again"]
    bad = tmp_path / "bad.toml"
    bad.write_text(PLAN.replace("pause_s = 60", "pause_s = -5"))
    bad_args = ["simulate", str(XIONG), "--cell", str(CELL), "--plan", str(bad), "-o"]
    res = CliRunner().invoke(main, [*bad_args, str(tmp_path / "none")])
    assert res.exit_code == 2 and "experiment[1].pause_s" in res.output
    written = [p for p in (tmp_path / "none").rglob("*") if not p.name.startswith(".robomill")]
    assert "Traceback" not in res.output and not written


def test_a_warm_up_heats_before_the_cut(setup):
    part, cell, world = setup
    tau = 5.0
    w = _world(world, ThermalDrift(dz=0.08, tau=tau))
    small = {"n_u": 3, "n_v": 2, "datum_points": 3}
    plan = Plan(
        "warm",
        (Experiment("cold", "cut", **small), Experiment("warm", "cut", warm_s=30.0, **small)),
    )
    pr = run_plan(part, cell, w, plan)
    cold, warm = pr.measurement.runs
    assert warm.start_s - cold.end_s > 30.0
    h = histories(pr.measurement.runs, [0.0, 0.0])[1]
    assert h.running[-1] == (-30.0, 0.0)
    # 30 s of warm-up at tau 5 s: the second cut starts at 1 - exp(-6) of the steady drift.
    ex = pr.results[1].execution
    dz0 = (ex.T_part_tool[0, :3, 3] - ex.context.T_part_tool[0, :3, 3]) @ ex.context.T_part_tool[
        0, :3, 2
    ]
    assert dz0 == pytest.approx(0.08 * (1 - np.exp(-6.0)), rel=1e-3)


def test_the_arm_measured_alone_simulates_and_is_diagnosed_only_beside_a_cut(tmp_path):
    """A plan of an arm measurement alone (what --suggest may write after a cut) runs and
    writes its manifest; diagnosed alone it is refused in one line, nothing written."""
    plan = tmp_path / "arm.toml"
    plan.write_text(
        PLAN.split("[[experiment]]")[0]
        + '[[experiment]]\nname = "arm"\nkind = "arm"\nposes = 12\nspread_deg = 30\n'
    )
    args = ["simulate", str(XIONG), "--cell", str(CELL), "--plan", str(plan), "-o"]
    res = CliRunner().invoke(main, [*args, str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    manifest = tmp_path / "out" / "xiong2020-blade" / "measurement.toml"
    m = load_measurement(manifest)
    assert [(r.label, r.experiment.kind, r.file.name) for r in m.runs] == [
        ("arm", "arm", "poses.csv")
    ]
    model = ROOT / "samples" / "models" / "nominal.toml"
    diag = ["diagnose", str(manifest), "--part", str(XIONG), "--cell", str(CELL)]
    res = CliRunner().invoke(main, [*diag, "--model", str(model), "-o", str(tmp_path / "d")])
    assert res.exit_code == 2 and "runs: only arm measurements" in res.output, res.output
    written = [p for p in (tmp_path / "d").rglob("*") if not p.name.startswith(".robomill")]
    assert "Traceback" not in res.output and not written
