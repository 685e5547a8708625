"""The diagnosis over several runs of one measurement: one likelihood, the effects'
parameters shared, each run with its own datum frame and noise; from a manifest on the
command line."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
from click.testing import CliRunner
from scipy.stats import t as student_t

from compensation.cli import main
from compensation.diagnose import RunPoints, add_and_refit, diagnose
from compensation.effects import SpindleRunout, ThermalDrift
from compensation.experiments import Experiment, Plan, histories
from compensation.sim.plans import run_plan
from robotprog.execution import program_cut_length
from tests.conftest import CELL, ROOT
from tests.test_diagnose import DEXELS, run, setup, world_with

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"
MODELS = ROOT / "samples" / "models"


def test_a_run_given_twice_fits_the_same_candidate_with_the_closed_form_interval():
    part, cell, program, model, _ = setup()
    sim, one = run("xiong2020-blade", model, [SpindleRunout(runout=0.05)], seed=3, check_top=False)
    twice = [RunPoints(sim.points, cell, program, None, f"copy {k}") for k in (1, 2)]
    two = diagnose(part, cell, twice, model, dexels=DEXELS, cache={}, check_top=False)
    c1, c2 = (next(c for c in d.candidates if c.name == "SpindleRunout") for d in (one, two))
    # The same data twice: the same least-squares estimate (the candidate's solve has no
    # prior), twice the whitened sum of squares.
    assert c2.contact_fit["runout"] == pytest.approx(c1.contact_fit["runout"], rel=1e-9)
    assert c2.whitened_rss == pytest.approx(2 * c1.whitened_rss, rel=1e-9)
    # Its interval: sd^2 = 1 / (A / s2 + 12 / width^2) (the weak uniform prior over the
    # bounds, 0 to 0.1 mm), A doubled and s2 = rss / (n - k) for n = 175 and 350, k = 1.
    n, k, prior = one.residual.size, c1.n_params, 12 / 0.1**2
    q1, q2 = (student_t.ppf(0.975, m - k) for m in (n, 2 * n))
    _, lo1, hi1 = c1.params["runout"]
    _, lo2, hi2 = c2.params["runout"]
    sd1 = (hi1 - lo1) / (2 * q1)
    s2_ratio = (2 * c1.whitened_rss / (2 * n - k)) / (c1.whitened_rss / (n - k))
    sd2 = 1 / math.sqrt(2 * (1 / sd1**2 - prior) / s2_ratio + prior)
    assert (hi2 - lo2) / (2 * q2) == pytest.approx(sd2, rel=1e-6)
    assert [r["label"] for r in two.runs] == ["copy 1", "copy 2"]
    assert two.runs[0]["rms_mm"] == pytest.approx(two.runs[1]["rms_mm"], rel=1e-9)
    assert two.residual.size == 2 * n and not one.runs


@pytest.fixture(scope="module")
def drift_runs():
    """A hidden drift (0.06, 0.06, 0) mm, tau 4 s, on the blade: a cut from cold, then one
    after a 60 s warm-up with a new cutter (heat, but no wear, carried over)."""
    part, cell, program, model, _ = setup()
    world = dataclasses.replace(
        world_with("xiong2020-blade", model, [ThermalDrift(dx=0.06, dy=0.06, tau=4.0)]), seed=1
    )
    plan = Plan(
        "cold-warm",
        (Experiment("cold", "cut"), Experiment("warm", "cut", warm_s=60.0, new_tool=True)),
    )
    pr = run_plan(part, cell, world, plan)
    hs = histories(pr.measurement.runs, [program_cut_length(program, part)] * 2)
    return [
        RunPoints(sim.points, cell, program, h, r.label)
        for r, sim, h in zip(pr.measurement.runs, pr.results, hs, strict=True)
    ]


def test_a_warm_cut_beside_a_cold_one_finds_the_drift_one_cut_takes_for_wear(drift_runs):
    part, cell, _, model, _ = setup()
    single = diagnose(part, cell, drift_runs[0].points, model, dexels=DEXELS, cache={})
    joint = diagnose(part, cell, drift_runs, model, dexels=DEXELS, cache={})
    # One cut: tool wear and a tilt fit the drift's first seconds as well (measured:
    # wear first, the drift third).
    assert single.candidates[0].name != "ThermalDrift"
    assert joint.candidates[0].name == "ThermalDrift", [c.name for c in joint.candidates]
    res = add_and_refit(part, cell, drift_runs, model, ["ThermalDrift"], dexels=DEXELS, cache={})
    after = res.steps[-1]
    assert not after.systematic and after.rms <= 1.2 * after.floor
    _, lo, hi = after.fitted["ThermalDrift.tau"]
    assert lo <= 4.0 <= hi and hi < 100.0  # measured: 3.1 s in [1, 12.1]
    for p in ("dx", "dy"):
        v = after.fitted[f"ThermalDrift.{p}"]
        assert v[1] <= 0.06 <= v[2], (p, v)


@pytest.mark.slow
def test_the_suggestion_scores_the_same_on_forked_processes(drift_runs, monkeypatch):
    """Scored here or on two forked processes, every experiment gets the same wins (each
    simulation has its own draws and seeds); the same cutter's plan carries what the
    first cut's cutter cut."""
    from compensation.diagnose.suggest import suggest

    part, cell, program, model, _ = setup()
    d = diagnose(part, cell, drift_runs[:1], model, dexels=DEXELS, cache={})
    keys = ("same-cutter", "other-arm")
    got = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("ROBOMILL_THREADS", threads)
        ranked = suggest(part, cell, drift_runs[:1], d, seeds=1, dexels=DEXELS, keys=keys)
        got[threads] = {r.key: (r.p_right, r.by_hypothesis, r.tool_cut_mm) for r in ranked}
    assert set(got["1"]) == set(keys)
    assert got["1"] == got["2"]
    L = program_cut_length(program, part)
    assert got["1"]["same-cutter"][2] == pytest.approx(L) and got["1"]["other-arm"][2] == 0.0


@pytest.mark.slow
def test_diagnose_reads_a_manifest_and_refuses_one_of_another_part(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(
        'format = "robomill-plan"\nversion = 1\nname = "two"\n\n'
        '[[experiment]]\nname = "first"\nkind = "cut"\n\n'
        '[[experiment]]\nname = "second"\nkind = "cut"\nphi_deg = 30\n'
    )
    sim = ["simulate", str(XIONG), "--cell", str(CELL), "--plan", str(plan), "-o"]
    world = ROOT / "samples" / "worlds" / "one-hidden.toml"
    res = CliRunner().invoke(main, [*sim, str(tmp_path / "m"), "--world", str(world)])
    assert res.exit_code == 0, res.output
    manifest = tmp_path / "m" / "xiong2020-blade" / "measurement.toml"
    args = ["diagnose", str(manifest), "--part", str(XIONG), "--cell", str(CELL)]
    args += ["--model", str(MODELS / "nominal.toml"), "--dexels", "100x15", "-o"]
    res = CliRunner().invoke(main, [*args, str(tmp_path / "d")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "d" / "diagnosis.json").read_text())
    assert [r["label"] for r in summary["runs"]] == ["first", "second"]
    assert summary["proposed"] == "SpindleRunout"  # the world's hidden 0.06 mm runout
    head = (tmp_path / "d" / "diagnosis_points.csv").read_text().splitlines()[:2]
    assert head[0].startswith("run,u,v") and head[1].startswith("first,")
    other = ROOT / "samples" / "cylinder-section" / "part.toml"
    bad = ["diagnose", str(manifest), "--part", str(other), "--cell", str(CELL)]
    bad += ["--model", str(MODELS / "nominal.toml"), "-o", str(tmp_path / "e")]
    res = CliRunner().invoke(main, bad)
    assert res.exit_code == 2 and "part: the measurement is of part 'xiong2020-blade'" in res.output
    assert "Traceback" not in res.output


@pytest.mark.slow
def test_the_suggested_experiment_closes_the_question_in_simulation(tmp_path):
    """One cut of a hidden drift is taken for wear; --suggest writes a plan; that plan run
    in the same world and diagnosed with the first cut finds the drift."""
    world = tmp_path / "drift.toml"
    text = (ROOT / "samples" / "worlds" / "one-hidden.toml").read_text()
    assert 'type = "SpindleRunout"' in text
    text = text.replace(
        'type = "SpindleRunout"       # hidden: the effective cutter radius 0.06 mm larger\n'
        "hidden = true\nrunout = 0.06",
        'type = "ThermalDrift"\nhidden = true\ndx = 0.06\ndy = 0.06\ntau = 4.0',
    )
    assert "ThermalDrift" in text and "SpindleRunout" not in text
    world.write_text(text.replace("outlier_rate = 0.005", "outlier_rate = 0.0"))
    common = ["--cell", str(CELL), "--world", str(world)]
    res = CliRunner().invoke(main, ["simulate", str(XIONG), *common, "-o", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    first = tmp_path / "a" / "xiong2020-blade" / "points.csv"
    model = ["--part", str(XIONG), "--cell", str(CELL), "--model", str(MODELS / "nominal.toml")]
    model += ["--dexels", "100x15"]
    res = CliRunner().invoke(
        main, ["diagnose", str(first), *model, "--suggest", "-o", str(tmp_path / "d1")]
    )
    assert res.exit_code == 0, res.output
    assert "next experiment (not separated:" in res.output
    plan = tmp_path / "d1" / "suggested_plan.toml"
    ranked = json.loads((tmp_path / "d1" / "suggestions.json").read_text())["ranked"]
    print([(r["key"], round(r["p_right"], 2), r["by_hypothesis"]) for r in ranked])
    res = CliRunner().invoke(
        main, ["simulate", str(XIONG), *common, "--plan", str(plan), "-o", str(tmp_path / "b")]
    )
    assert res.exit_code == 0, res.output
    manifest = tmp_path / "b" / "xiong2020-blade" / "measurement.toml"
    res = CliRunner().invoke(
        main, ["diagnose", str(first), str(manifest), *model, "-o", str(tmp_path / "d2")]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "d2" / "diagnosis.json").read_text())
    assert summary["candidates"][0]["name"] == "ThermalDrift", summary["verdict"]
    assert len(summary["runs"]) == 2
