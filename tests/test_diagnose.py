"""Model versus measurement diagnosis: model files, the linear contact map against the full
simulation, verdicts on worlds with known hidden effects, user effects, the CLI."""

from __future__ import annotations

import dataclasses
import functools
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cam.errors import InputFileError
from cam.part import load_part
from compensation.diagnose import (
    Z_CRIT,
    add_and_refit,
    contact_map,
    diagnose,
    generating_samples,
    predict,
    write_diagnosis,
)
from compensation.effects import (
    Effect,
    JointCompliance,
    JointZeroOffsets,
    LinkLengthErrors,
    Param,
    PathRepeatability,
    SpindleRunout,
    SpindleTilt,
    ThermalDrift,
    ToolBending,
    ToolWear,
    TransmissionError,
)
from compensation.model import build_effects, load_model
from compensation.sim import WorldEffect, load_world, simulate
from metrology.report import measure
from metrology.tracker import sampling_grid
from robotprog.cell import load_cell
from robotprog.program import nominal_program

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "samples" / "models"
DEXELS = (100, 15)


@functools.lru_cache(maxsize=8)
def setup(name: str = "xiong2020-blade", datum_points: int | None = None):
    """Part, cell (controller cycle 20 ms: a fifth of the samples, same path), the nominal
    program, the nominal model and a noise-only world (no gross outliers) for ``name``;
    ``datum_points`` per datum face instead of the default world's."""
    part = load_part(ROOT / "samples" / name / "part.toml")
    cell = dataclasses.replace(load_cell(ROOT / "samples/cells/kr210-flank.toml"), cycle=0.02)
    program = nominal_program(part, cell)
    model = load_model(MODELS / "nominal.toml")
    base = load_world(ROOT / "samples/worlds/default.toml", part)
    base = dataclasses.replace(
        base,
        tracker=dataclasses.replace(base.tracker, outlier_rate=0.0),
        dexels=DEXELS,
        datum_points=base.datum_points if datum_points is None else datum_points,
    )
    return part, cell, program, model, base


def world_with(name, model, hidden=(), drop=(), datum_points=None):
    """The model's effects (as a world believes them) plus ``hidden``, with path noise."""
    part, cell, _, _, base = setup(name, datum_points)
    eff = [e for e in build_effects(model, part, cell) if type(e).__name__ not in drop]
    ws = [WorldEffect(e, False) for e in eff] + [WorldEffect(h, True) for h in hidden]
    ws.append(WorldEffect(PathRepeatability(sigma=0.005, seed=7), False))
    return dataclasses.replace(base, effects=tuple(ws))


CACHE: dict = {}


def run(name, model, hidden=(), seed=1, drop=(), datum_points=None, **kw):
    part, cell, program, _, _ = setup(name, datum_points)
    world = world_with(name, model, hidden, drop, datum_points)
    sim = simulate(part, cell, world, program, seed=seed)
    d = diagnose(part, cell, sim.points, model, program=program, dexels=DEXELS, cache=CACHE, **kw)
    return sim, d


# --- model files --------------------------------------------------------------------------
def test_sample_models_load_and_edit():
    m = load_model(MODELS / "nominal.toml")
    assert m.effects == ("CuttingForce", "JointCompliance", "ToolBending")
    m2 = m.with_effect("ToolWear")
    assert m2.effects[-1] == "ToolWear" and m2.entries[-1].free == ("rate",)
    assert m2.without_effect("ToolWear").effects == m.effects
    with pytest.raises(ValueError):
        m.with_effect("ToolBending")
    c = load_model(MODELS / "complete.toml")
    assert len(c.effects) == 9 and "PathRepeatability" not in c.effects
    # Round trip through the file format.
    assert load_model_text(m2.to_toml()).entries == m2.entries
    # The stated path repeatability is noise: kept apart from the effects, written back.
    assert m2.path_noise == (0.005, 0.5) and "PathRepeatability" not in m2.effects
    assert load_model_text(m2.to_toml()).path_noise == m2.path_noise


def load_model_text(text: str, tmp=None):
    import tempfile

    d = Path(tmp or tempfile.mkdtemp())
    (d / "model.toml").write_text(text)
    return load_model(d / "model.toml")


@pytest.mark.parametrize(
    ("body", "field", "line"),
    [
        ('[[effect]]\ntype = "Nope"\n', "effect[0].type", 5),
        ('[[effect]]\ntype = "ToolWear"\nrate = 9.0\n', "effect[0].rate", 6),
        ('[[effect]]\ntype = "ToolWear"\nrate = "guess"\n', "effect[0].rate", 6),
        ('[[effect]]\ntype = "CuttingForce"\nscatter = 0.05\n', "effect[0].scatter", 6),
        ('[[effect]]\ntype = "PathRepeatability"\n', "effect[0].sigma", 5),
        ('[[effect]]\ntype = "PathRepeatability"\nsigma = "fit"\n', "effect[0].sigma", 6),
        ('[[effect]]\ntype = "PathRepeatability"\nsigma = 0.005\nseed = 3\n', "effect[0].seed", 7),
        (
            '[[effect]]\ntype = "PathRepeatability"\nsigma = 0.005\n'
            '[[effect]]\ntype = "PathRepeatability"\nsigma = 0.004\n',
            "effect[1].type",
            8,
        ),
        ('[[effect]]\ntype = "ToolWear"\nspeed = 1\n', "effect[0].speed", 6),
        ("seed = 3\n", "seed", 4),
    ],
)
def test_bad_model_files_name_file_line_field(tmp_path, body, field, line):
    text = 'format = "robomill-model"\nversion = 1\nname = "x"\n' + body
    with pytest.raises(InputFileError) as exc:
        load_model_text(text, tmp_path)
    assert exc.value.field == field and exc.value.line == line
    assert str(tmp_path / "model.toml") in str(exc.value)


# --- the linear contact map ---------------------------------------------------------------
def test_generating_samples_match_brute_force():
    part, cell, program, model, _ = setup()
    eff = build_effects(model, part, cell)
    pred = predict(part, program, eff, DEXELS)
    u, v = sampling_grid(part.surface, 9, 5)
    x, n = part.surface.evaluate(u, v), part.surface.normals(u, v)
    run_ = pred.execution
    j = generating_samples(part, run_.T_part_tool, run_.radius, x, n)
    # Brute force: the deepest entry over every sample of the program.
    from cam.cutsim import dexel_cylinder_entry

    T = run_.T_part_tool
    ent = dexel_cylinder_entry(
        x[:, None],
        n[:, None],
        T[None, :, :3, 3],
        -T[None, :, :3, 2],
        run_.radius[None],
        part.tool.flute_length,
    )
    np.testing.assert_array_equal(j, np.argmin(ent, axis=1))
    # With a hint (the answer for slightly other poses, here one that is off by up to 20
    # samples, beyond the 8-sample window), the search comes to the same samples.
    off = np.random.default_rng(2).integers(-20, 21, j.size)
    hinted = generating_samples(part, T, run_.radius, x, n, hint=j + off)
    np.testing.assert_array_equal(hinted, j)


@pytest.mark.parametrize(
    "case",
    ["runout", "wear", "tilt", "joint_offsets", "bending", "compliance", "force"],
)
@pytest.mark.slow
def test_contact_map_matches_full_simulation(case):
    """Small parameter changes: the map's signature against two full simulations (execution
    and N-buffer cut) at the plan's points, agreement within 4 %."""
    part, cell, program, model, _ = setup()
    eff = build_effects(model, part, cell)
    dex = (200, 30)
    u, v = sampling_grid(part.surface, 25, 7)
    uv = np.column_stack([u, v])
    p0 = predict(part, program, eff, dex)
    cm = contact_map(part, p0, part.surface.evaluate(u, v), part.surface.normals(u, v), eff)
    force, comp, bend = eff
    if case == "runout":
        new, cand, th, ref = [*eff, SpindleRunout(runout=0.02)], SpindleRunout(), [0.02], [0.0]
    elif case == "wear":
        new, cand, th, ref = [*eff, ToolWear(rate=0.3)], ToolWear(), [0.3], [0.0]
    elif case == "tilt":
        new, cand = [*eff, SpindleTilt(ax=3e-4, ay=-2e-4)], SpindleTilt()
        th, ref = [3e-4, -2e-4], [0.0, 0.0]
    elif case == "joint_offsets":
        th = np.array([0, 1e-4, -1e-4, 0, 1e-4, 0])
        new, cand, ref = (
            [*eff, JointZeroOffsets(**dict(zip(JointZeroOffsets().names, th, strict=True)))],
            (JointZeroOffsets()),
            np.zeros(6),
        )
    elif case == "bending":
        new, cand, th, ref = [force, comp, ToolBending(scale=1.5)], bend, [1.5], [1.0]
    elif case == "compliance":
        c = comp.theta
        new = [force, JointCompliance(**dict(zip(comp.names, 2 * c, strict=True))), bend]
        cand, th, ref = comp, 2 * c, c
    else:
        k = force.theta
        new = [type(force)(**dict(zip(force.names, 1.3 * k, strict=True))), comp, bend]
        cand, th, ref = force, 1.3 * k, k
    full = predict(part, program, new, dex).error_at(uv) - p0.error_at(uv)
    lin = cm.signature(cand, np.asarray(th, float), np.asarray(ref, float))
    assert np.sqrt(np.mean(full**2)) > 5e-4  # a change the cut simulation resolves
    assert np.linalg.norm(lin - full) <= 0.04 * np.linalg.norm(full)


# --- verdicts on worlds with known truth --------------------------------------------------
def test_path_factor_matches_the_exponential_kernel():
    from compensation.diagnose import path_factor

    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0, 8, 300))
    n = rng.standard_normal((300, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    P = path_factor(t, n, 0.005, 0.5)
    K = 0.005**2 * np.exp(-np.abs(t[:, None] - t[None, :]) / 0.5) * (n @ n.T)
    assert np.linalg.norm(P @ P.T - K) <= 0.03 * np.linalg.norm(K)
    # Low rank: its columns do not grow with the points, only with span / tau.
    assert P.shape[1] == path_factor(np.r_[t, t], np.r_[n, n], 0.005, 0.5).shape[1]
    assert path_factor(t, n, 0.0, 0.5).shape == (300, 0)
    # The scalar process under it: the same kernel without the normals.
    from compensation.diagnose import time_factor

    F = time_factor(t, 0.2)
    E = np.exp(-np.abs(t[:, None] - t[None, :]) / 0.2)
    assert np.linalg.norm(F @ F.T - E) <= 0.03 * np.linalg.norm(E)


def test_parameter_covariance_keeps_the_prior_spread_where_the_data_see_nothing():
    """Closed forms: a parameter whose column is zero keeps the variance of a uniform prior
    over its bounds, (hi - lo)^2 / 12 (the pseudo-inverse gave it none); a well-determined
    one has 1 / (J^T J / s2 + 12 / (hi - lo)^2), within 1 % of s2 (J^T J)^-1; and the
    prior-centred fit leaves the blind parameter at the prior's centre and fits the seen
    one as a ridge would."""
    from compensation.diagnose import noise_covariance
    from compensation.effects import BoundedGLS, parameter_covariance

    rng = np.random.default_rng(21)
    n = 200
    J = np.column_stack([rng.standard_normal(n), np.zeros(n)])
    lo, hi = np.array([-1.0, -0.01]), np.array([1.0, 0.01])
    cov = parameter_covariance(J, 0.25, lo, hi)
    assert cov[1, 1] == pytest.approx(0.02**2 / 12, rel=1e-9)
    assert cov[0, 0] == pytest.approx(1 / (J[:, 0] @ J[:, 0] / 0.25 + 12 / 2.0**2), rel=1e-9)
    assert cov[0, 0] == pytest.approx(0.25 / (J[:, 0] @ J[:, 0]), rel=0.01)
    # The fit, white noise of sigma 1 (no frame, no wander): y = 0.3 x0 + noise.
    noise = noise_covariance(1.0, np.zeros((n, 6)), np.zeros((6, 6)))
    y = 0.3 * J[:, 0] + rng.normal(0, 0.5, n)
    fit = BoundedGLS(lo, hi, noise, prior_center=np.array([0.0, 0.004])).fit(J, y)
    assert fit.coef_[1] == pytest.approx(0.004, abs=1e-9)
    # Ridge closed form (whitened by sigma 1; prior precision 12 / 2^2 about 0).
    x = J[:, 0]
    assert fit.coef_[0] == pytest.approx(x @ y / (x @ x + 3.0), rel=1e-6)


@pytest.mark.parametrize("rows", [20, 3000])  # the SVD, and the Gram matrix of a tall C
def test_low_rank_factor_reproduces_the_covariance(rows):
    from compensation.diagnose import low_rank

    rng = np.random.default_rng(6)
    C = rng.standard_normal((rows, 12)) * 0.004
    C[:, 11] = C[:, 0] + C[:, 1]  # rank 11
    U, s = low_rank(C, 0.01)
    assert s.size == 11 and np.all(np.diff(s) <= 0)
    np.testing.assert_allclose(U.T @ U, np.eye(11), atol=1e-9)
    np.testing.assert_allclose((U * s**2) @ U.T, C @ C.T, atol=1e-12)


def test_correct_model_finds_no_systematic_residual_and_proposes_nothing():
    model = setup()[3]
    _, d = run("xiong2020-blade", model, seed=8)
    assert not d.systematic and d.proposed is None and d.candidates == ()
    assert d.moran_z < Z_CRIT and d.regions == ()
    assert "no systematic residual" in d.verdict


@pytest.mark.parametrize("order", [600, 380, 190, 100])
def test_an_unmodelled_periodic_error_leaves_the_floor_where_it_was(order):
    """A transmission error of joint 1 the model lacks, 0.03 mrad, of 5 to 30 mm wavelength
    along the blade cut (orders 600 to 100 of a 3062 mm-per-revolution path): the floor
    stays within 10 % of the same world's without it (issue 22). It used to be the
    decomposition's random part, which takes up what its field cannot follow: 29.2 um
    against 17.3 at order 380."""
    part, cell, program, model, _ = setup()
    floors = []
    for hidden in ([], [TransmissionError(joint=1, order=order, a1=3e-5)]):
        world = dataclasses.replace(world_with("xiong2020-blade", model, hidden), seed=5)
        sim = simulate(part, cell, world, program)
        d = diagnose(part, cell, sim.points, model, program=program, dexels=DEXELS, check_top=False)
        floors.append(d.floor)
    assert d.systematic  # the periodic error is there to be seen
    assert floors[1] == pytest.approx(floors[0], rel=0.10), floors


def test_a_transmission_error_is_found_with_its_joint_and_order_and_added():
    """A transmission error of joint 1 at order 450 (7.7 mm along the blade's cut, between
    the grid's 400 and 512; joint 4 at order 108 fits the grid nearly as well) is ranked
    first with its joint, an order within half a period over the cut of the truth (what
    the cut can tell) and its amplitude; added by name, it takes its settings from the
    ranking and the residual to the floor."""
    from compensation.effects.transmission import _travel

    part, cell, program, model, _ = setup()
    hidden = TransmissionError(joint=1, order=450, a1=6e-5, b1=-3.6e-5)
    sim, d = run("xiong2020-blade", model, [hidden], seed=2)
    top = d.candidates[0]
    assert top.name == "TransmissionError" and top.probability >= 0.9
    assert top.settings["joint"] == 1, top.settings
    span = _travel(d.internals["prediction"].execution.context)[1][0]
    assert abs(top.settings["order"] - 450) * span < np.pi, (top.settings, span)
    amp = np.hypot(top.params["a1"][0], top.params["b1"][0])
    assert amp == pytest.approx(np.hypot(6e-5, 3.6e-5), rel=0.15)
    assert "joint 1, order" in top.explanation
    res = add_and_refit(
        part, cell, sim.points, model, ["TransmissionError"], program=program, dexels=DEXELS
    )
    assert dict(res.steps[-1].model.entries[-1].settings) == top.settings
    assert not res.steps[-1].systematic, res.steps[-1].verdict


def test_floor_is_what_a_correct_model_leaves():
    """Over parts (seeds), the mean square residual of the correct model against the
    reported floor (point noise and the datum frame's error), to 30 %."""
    _, _, _, model, _ = setup()
    ds = [run("xiong2020-blade", model, seed=s)[1] for s in (11, 12, 13)]
    rms = np.sqrt(np.mean([d.rms**2 for d in ds]))
    floor = np.sqrt(np.mean([d.floor**2 for d in ds]))
    assert 0.7 * floor <= rms <= 1.3 * floor


def test_runout_found_ranked_first_with_interval_and_explained():
    model = setup()[3]
    true = 0.08
    _, d = run("xiong2020-blade", model, [SpindleRunout(runout=true)], seed=3)
    assert d.systematic
    top = d.candidates[0].name
    if top != "SpindleRunout":
        # On this nearly flat flank a tilted spindle cuts like runout plus a frame rotation:
        # measured 0.4 apart in BIC. Then the pair must be reported, not a winner.
        pair = {"SpindleRunout", top}
        assert any(set(p["pair"]) == pair for p in d.confusable), d.confusable
        named = d.verdict.split("(confusable with ", 1)[1].split(")")[0].split(", ")
        assert "SpindleRunout" in named, d.verdict
    c = next(c for c in d.candidates if c.name == "SpindleRunout")
    _, lo, hi = c.params["runout"]
    assert lo <= true <= hi and hi - lo < 0.06
    assert d.explained and d.proposed in ("SpindleRunout", top)
    assert d.regions and d.regions[0]["mean_mm"] < 0  # cut deeper: overcut
    assert "runout" in c.explanation


def test_a_large_measurement_is_diagnosed_on_a_spread_subset_that_finds_the_effect(
    monkeypatch,
):
    """Above DIAGNOSE_POINTS valid points the models are compared on a spread subset (here
    60 of the cut's 175): the arrays hold the subset, the summary and the text count all,
    the subset covers the surface, and the hidden runout is still ranked first with its
    true value inside the interval."""
    import compensation.diagnose.runs as runs
    from compensation.diagnose import diagnosis_text

    monkeypatch.setattr(runs, "DIAGNOSE_POINTS", 60)
    true = 0.08
    sim, d = run("xiong2020-blade", setup()[3], [SpindleRunout(runout=true)], seed=3)
    n_valid = int(measure(setup()[0], sim.points).valid.sum())  # what the diagnosis measured
    assert d.residual.size == d.uv.shape[0] == 60 and d.subset
    assert d.valid_points == n_valid > 60
    assert d.summary()["valid_points"] == n_valid and d.summary()["points"] == 60
    assert f"60 (a spread subset of the {n_valid} valid points)" in diagnosis_text(d)
    u = d.uv[:, 0]
    assert u.min() < 0.1 and u.max() > 0.9  # spread along the cut, not its first points
    assert d.candidates[0].name == "SpindleRunout"
    _, lo, hi = d.candidates[0].params["runout"]
    assert lo <= true <= hi


@pytest.mark.slow
def test_joint_offsets_found_and_refit_falls_to_the_floor():
    part, cell, program, model, _ = setup()
    hidden = JointZeroOffsets(d2=4e-4, d3=-3e-4, d5=5e-4)
    sim, d = run("xiong2020-blade", model, [hidden], seed=4)
    # One 7.3 s cut: a thermal drift fits joint offsets about as well (docs/methods/
    # diagnosis.md, "Where a refit starts"); the truth is first or named beside it.
    top = d.candidates[0].name
    assert top == "JointZeroOffsets" or any(
        set(p["pair"]) == {top, "JointZeroOffsets"} for p in d.confusable
    ), d.verdict
    res = add_and_refit(
        part,
        cell,
        sim.points,
        model,
        ["JointZeroOffsets"],
        program=program,
        dexels=DEXELS,
        cache=CACHE,
    )
    before, after = res.steps
    assert after.rms < 0.5 * before.rms and after.rms <= 1.2 * before.floor
    assert after.moran_z < Z_CRIT and not after.systematic


@pytest.mark.slow
@pytest.mark.parametrize(
    ("drift", "seed"),
    [({"dx": 0.1, "tau": 20.0}, 11), ({"dx": 0.07, "dy": -0.07, "tau": 4.0}, 13)],
)
def test_an_added_thermal_drift_is_refit_from_its_first_order_fit(drift, seed):
    """--add ThermalDrift: from its defaults (no drift, tau 600 s) the time constant is not
    seen at all and the refit ended near the prior's middle (tau ~ 50,000 s) with the
    residual where it was; from the effect's fit on the contact map (the ranking's, or
    one made there when it was not ranked) it falls to the floor and tau stays on the
    scale of the cut."""
    part, cell, program, model, _ = setup()
    sim, _ = run("xiong2020-blade", model, [ThermalDrift(**drift)], seed=seed)
    res = add_and_refit(
        part, cell, sim.points, model, ["ThermalDrift"], program=program, dexels=DEXELS, cache=CACHE
    )
    before, after = res.steps
    assert before.systematic and not after.systematic
    # At the floor as the acceptance counts it: the floor is now the tracker's noise on
    # the datum faces with the stated path repeatability, none of it taken from the
    # residual (measured: 16.6 um against a floor of 16.3 for the 4 s drift).
    assert after.rms < 0.6 * before.rms and after.rms <= 1.2 * after.floor
    # The cut lasts 7.3 s: tau's profile interval holds the truth (its Wald interval did
    # not: 1 .. 7.7 s for 20 s, 1 .. 3.9 s for 4 s).
    tau, lo, hi = after.fitted["ThermalDrift.tau"]
    assert lo <= drift["tau"] <= hi and tau < 60.0


@pytest.mark.slow
def test_the_time_constants_profile_interval_covers_the_truth_over_seeds():
    """A drift of 0.08 mm with tau of 3, 8 and 20 s on the 7.3 s cut, 6 seeds each, added
    with --add ThermalDrift: tau's 95 % profile interval holds the true value in at least
    16 of the 18 cases (18 measured), and it reaches far above the cut's length, as it
    must: one cut hardly sees the time constant."""
    part, cell, program, model, _ = setup()
    covered, tops, ranked = 0, [], []
    for tau in (3.0, 8.0, 20.0):
        for seed in range(20, 26):
            sim, d = run("xiong2020-blade", model, [ThermalDrift(dx=0.08, tau=tau)], seed=seed)
            res = add_and_refit(
                part,
                cell,
                sim.points,
                model,
                ["ThermalDrift"],
                program=program,
                dexels=DEXELS,
                cache=CACHE,
            )
            _, lo, hi = res.steps[-1].fitted["ThermalDrift.tau"]
            covered += lo <= tau <= hi
            tops.append(hi)
            # The ranking's candidate, where it was ranked (13 of the 18 cases).
            c = next((c for c in d.candidates if c.name == "ThermalDrift"), None)
            if c is not None:
                ranked.append(c.params["tau"][1] <= tau <= c.params["tau"][2])
    assert covered >= 16
    assert min(tops) > 7.3 * 5
    assert len(ranked) >= 10 and sum(ranked) >= 0.9 * len(ranked)


@pytest.mark.slow
def two_step(model) -> list[str]:
    """The default candidates less the tool frame's error: a tilt and an offset across the
    tool's axis, it cuts like a tilt with runout on the blade's one-sided flank, so with it
    tried the selection adds it alone and stops at the floor (measured; what tells them
    apart is a cut with the arm turned about the tool axis). The tests of two steps name the
    candidates that need two."""
    from compensation.diagnose.candidates import candidate_names

    return [n for n in candidate_names(model) if n != "ToolFrameError"]


def test_two_hidden_effects_found_one_after_the_other():
    part, cell, program, model, _ = setup()
    truth = {"SpindleRunout", "SpindleTilt"}
    hidden = [SpindleRunout(runout=0.08), SpindleTilt(ax=4e-3, ay=-3e-3)]
    cands = two_step(model)
    sim, d1 = run("xiong2020-blade", model, hidden, seed=9, candidates=cands)
    first = d1.candidates[0].name
    assert first in truth and d1.proposed == first and not d1.explained  # partly
    kw = {"program": program, "dexels": DEXELS, "cache": CACHE, "candidates": cands}
    m2 = model.with_effect(first)
    d2 = diagnose(part, cell, sim.points, m2, **kw)
    assert d2.systematic and d2.candidates[0].name == (truth - {first}).pop()
    d3 = diagnose(part, cell, sim.points, m2.with_effect(d2.candidates[0].name), **kw)
    assert not d3.systematic and d3.rms < 0.5 * d1.rms


@pytest.mark.slow
def test_confusable_pair_is_reported():
    """Joint zero offsets and link length errors look alike along one path."""
    model = setup()[3]
    hidden = LinkLengthErrors(l2=-1.5, l3=1.0, l4=2.0, l6=-1.0)
    _, d = run("xiong2020-blade", model, [hidden], seed=10)
    pairs = [set(c["pair"]) for c in d.confusable]
    assert {"JointZeroOffsets", "LinkLengthErrors"} in pairs
    c = next(c for c in d.confusable if set(c["pair"]) == {"JointZeroOffsets", "LinkLengthErrors"})
    assert c["correlation"] >= 0.95 and "configurations" in c["suggestion"]


class LocalBump(Effect):
    """A local dent of the effective radius around one point of the cut (not in the
    library): dR = height exp(-((s - centre) / width)^2), s the length cut, mm."""

    stage = "tool_geometry"
    params = (Param("height", "mm", 0.0, (0.0, 0.5)),)
    linear = True

    def __init__(self, centre: float = 100.0, width: float = 8.0, **values: float) -> None:
        super().__init__(**values)
        self.centre, self.width = centre, width

    def _col(self, ctx):
        return np.exp(-(((ctx.cut_length - self.centre) / self.width) ** 2))[:, None]

    def deviation(self, ctx, theta):
        return self._col(ctx)[:, 0] * float(theta[0])

    def design_matrix(self, ctx, theta=None):
        return self._col(ctx)


def test_effect_outside_the_library_is_not_explained():
    part, cell, program, model, _ = setup()
    length = float(
        predict(
            part, program, build_effects(model, part, cell), DEXELS
        ).execution.context.cut_length.max()
    )
    bump = LocalBump(centre=0.55 * length, width=0.06 * length, height=0.12)
    _, d = run("xiong2020-blade", model, [bump], seed=5)
    assert d.systematic
    assert d.proposed is None and not d.explained
    assert "not explained by any candidate" in d.verdict
    assert d.regions  # the map of what is left


RADIUS_STEP = textwrap.dedent(
    '''
    import numpy as np
    from compensation.effects import Effect, Param


    class RadiusStep(Effect):
        """The cutter's radius changes by ``step`` half way along the cut."""

        stage = "tool_geometry"
        params = (Param("step", "mm", 0.0, (-0.2, 0.2)),)
        linear = True

        def design_matrix(self, ctx, theta=None):
            s = ctx.cut_length
            return (s > 0.5 * s.max()).astype(float)[:, None]

        def deviation(self, ctx, theta):
            return self.design_matrix(ctx)[:, 0] * float(theta[0])
    '''
)


def test_user_effect_from_a_plugin_file_becomes_a_candidate(tmp_path):
    src = RADIUS_STEP
    (tmp_path / "my_effects.py").write_text(src)
    text = (
        (MODELS / "nominal.toml")
        .read_text()
        .replace('name = "nominal"', 'name = "nominal"\n\n[plugins]\npaths = ["my_effects.py"]')
    )
    (tmp_path / "model.toml").write_text(text)
    model = load_model(tmp_path / "model.toml")
    assert "RadiusStep" in [c.__name__ for c in model.registry]
    step = model.effect_class("RadiusStep")(step=0.06)
    part, cell, program, _, _ = setup()
    sim = simulate(part, cell, world_with("xiong2020-blade", model, [step]), program, seed=6)
    d = diagnose(part, cell, sim.points, model, program=program, dexels=DEXELS, cache=CACHE)
    assert d.candidates[0].name == "RadiusStep"
    _, lo, hi = d.candidates[0].params["step"]
    assert lo <= 0.06 <= hi


def test_user_effect_from_an_entry_point_becomes_a_candidate(tmp_path, monkeypatch):
    """An installed package declaring ``[robomill.effects]`` entry points: here a
    distribution's metadata and module on sys.path, as pip would leave them."""
    import importlib

    (tmp_path / "robomill_fx_demo.py").write_text(RADIUS_STEP)
    info = tmp_path / "robomill_fx_demo-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: robomill-fx-demo\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[robomill.effects]\nRadiusStep = robomill_fx_demo:RadiusStep\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    model = load_model(MODELS / "nominal.toml")
    assert "RadiusStep" in [c.__name__ for c in model.registry]
    step = model.effect_class("RadiusStep")(step=-0.05)
    part, cell, program, _, _ = setup()
    sim = simulate(part, cell, world_with("xiong2020-blade", model, [step]), program, seed=8)
    d = diagnose(part, cell, sim.points, model, program=program, dexels=DEXELS, cache=CACHE)
    assert d.candidates[0].name == "RadiusStep" and d.proposed == "RadiusStep"
    _, lo, hi = d.candidates[0].params["step"]
    assert lo <= -0.05 <= hi


def test_bad_plugin_path_is_an_input_error(tmp_path):
    text = (
        (MODELS / "nominal.toml")
        .read_text()
        .replace('name = "nominal"', 'name = "nominal"\n\n[plugins]\npaths = ["missing.py"]')
    )
    (tmp_path / "model.toml").write_text(text)
    with pytest.raises(InputFileError, match=r"plugins\.paths"):
        load_model(tmp_path / "model.toml")


@pytest.mark.slow
def test_every_add_step_is_kept_in_the_files(tmp_path):
    """A refit's diagnosis.json keeps every step (its summary and the effect added, the
    first ranking with it) and diagnosis.txt every step's text in order; the top level
    stays the last step's."""
    from compensation.diagnose import Refit

    part, cell, program, model, _ = setup()
    sim, d0 = run("xiong2020-blade", model, [SpindleRunout(runout=0.08)], seed=3)
    added = model.with_effect("SpindleRunout")
    d1 = diagnose(part, cell, sim.points, added, program=program, dexels=DEXELS, cache=CACHE)
    write_diagnosis(Refit((d0, d1), ("SpindleRunout",)), tmp_path)
    got = json.loads((tmp_path / "diagnosis.json").read_text())
    assert [s["added"] for s in got["steps"]] == ["", "SpindleRunout"]
    first = [c["name"] for c in got["steps"][0]["candidates"]]
    assert first == [c.name for c in d0.candidates] and "SpindleRunout" in first[:2]
    assert got["steps"][1]["rms_mm"] == pytest.approx(d1.rms) == got["rms_mm"]
    assert got["steps"][0]["rms_mm"] == pytest.approx(d0.rms) and d0.rms > 2 * d1.rms
    text = (tmp_path / "diagnosis.txt").read_text()
    head0, head1 = "== step 0: the model\n", "== step 1: with SpindleRunout\n"
    assert text.index(head0) == 0 and text.index(head1) > 0
    step0 = text[: text.index(head1)]
    assert "candidates (best first):" in step0 and f"{d0.rms * 1000:.1f} um" in step0
    assert text.count("diagnosis of model") == 2


def test_write_diagnosis_and_cli(tmp_path):
    from click.testing import CliRunner

    from compensation.cli import main
    from metrology.points import write_points

    part, cell, program, model, _ = setup()
    sim = simulate(
        part,
        cell,
        world_with("xiong2020-blade", model, [SpindleRunout(runout=0.08)]),
        program,
        seed=3,
    )
    pts = write_points(tmp_path / "points.csv", sim.points)
    # The library call writes the same files the command does.
    d = diagnose(part, cell, sim.points, model, program=program, dexels=DEXELS, cache=CACHE)
    files = write_diagnosis(d, tmp_path / "lib")
    assert {f.name for f in files} >= {"diagnosis.json", "diagnosis.txt", "diagnosis_maps.png"}
    got = json.loads((tmp_path / "lib" / "diagnosis.json").read_text())
    assert [c["name"] for c in got["candidates"]] == [c.name for c in d.candidates]
    assert "SpindleRunout" in [c["name"] for c in got["candidates"][:2]]
    assert got["noise"]["path_sigma_mm"] == pytest.approx(d.noise["path_sigma_mm"])
    res = CliRunner().invoke(
        main,
        [
            "diagnose",
            str(pts),
            "--part",
            str(ROOT / "samples/xiong2020-blade/part.toml"),
            "--cell",
            str(ROOT / "samples/cells/kr210-flank.toml"),
            "--model",
            str(MODELS / "nominal.toml"),
            "--candidates",
            "SpindleRunout,ToolWear",
            "--dexels",
            "100x15",
            "-o",
            str(tmp_path / "cli"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "SpindleRunout" in res.output and (tmp_path / "cli" / "diagnosis.txt").exists()
    bad = CliRunner().invoke(
        main,
        [
            "diagnose",
            str(pts),
            "--part",
            str(ROOT / "samples/xiong2020-blade/part.toml"),
            "--cell",
            str(ROOT / "samples/cells/kr210-flank.toml"),
            "--model",
            str(MODELS / "nominal.toml"),
            "--add",
            "Nope",
            "-o",
            str(tmp_path / "cli"),
        ],
    )
    assert bad.exit_code == 2 and "unknown effect 'Nope'" in bad.output
    # --select: the runout is added and the path written; it excludes --add.
    head = ["diagnose", str(pts), "--part", str(ROOT / "samples/xiong2020-blade/part.toml")]
    head += ["--cell", str(ROOT / "samples/cells/kr210-flank.toml")]
    head += ["--model", str(MODELS / "nominal.toml"), "--dexels", "100x15"]
    sel = CliRunner().invoke(
        main,
        [*head, "--select", "--candidates", "SpindleRunout,ToolWear", "-o", str(tmp_path / "s")],
    )
    assert sel.exit_code == 0, sel.output
    steps = json.loads((tmp_path / "s" / "diagnosis.json").read_text())["steps"]
    assert [s["added"] for s in steps] == ["", "SpindleRunout"] and not steps[-1]["systematic"]
    both = CliRunner().invoke(
        main, [*head, "--select", "--add", "ToolWear", "-o", str(tmp_path / "b")]
    )
    assert both.exit_code == 2 and "'--select'" in both.output and "--add" in both.output


def test_rejections_that_cluster_are_named_a_failing_region_and_listed(default_cut, tmp_path):
    """An error the model lacks, local and short-waved (+-0.12 mm in steps of a few points
    near the start of the cut, where a periodic joint error would show), is rejected by the
    measurement as gross outliers. The diagnosis lists every rejected point with its error
    and names the band as a region where the model fails, in the verdict too; a cut with
    only the world's random gross outliers names none."""
    sim = default_cut("xiong2020-blade")
    part, cell = sim.part, load_cell(ROOT / "samples/cells/kr210-flank.toml")
    model = load_model(MODELS / "nominal.toml")
    pts = sim.points
    m0 = measure(part, pts)
    idx = pts.select("surface")
    n_tracker = part.surface.normals(m0.u, m0.v) @ m0.T_part_tracker[:3, :3]
    band = m0.u < 0.16
    bump = np.where(band, 0.12 * np.sign(np.sin(2 * np.pi * m0.u / 0.03)), 0.0)
    xyz = pts.xyz.copy()
    xyz[idx] += bump[:, None] * n_tracker
    bumped = dataclasses.replace(pts, xyz=xyz)
    m = measure(part, bumped)
    labels = np.array(m.labels)
    in_band = {lab for lab, b in zip(m.labels, band, strict=True) if b}
    assert len(in_band & set(m.rejected)) >= 15  # the measurement took them for outliers
    d = diagnose(part, cell, bumped, model, measurement=m, dexels=(60, 10), check_top=False)
    assert {r["label"] for r in d.rejected} == set(m.rejected)
    for r in d.rejected:
        i = int(np.flatnonzero(labels == r["label"])[0])
        assert r["error_mm"] == pytest.approx(m.error[i]) and r["u"] == pytest.approx(m.u[i])
    assert len(d.rejection_regions) == 1
    reg = d.rejection_regions[0]
    assert reg["u"][0] <= m.u[band].min() and m.u[band].max() <= reg["u"][1] < 0.35
    assert "start of the cut" in reg["text"] and "not outliers" in reg["text"]
    assert "rejections cluster" in d.verdict
    write_diagnosis(d, tmp_path)
    doc = json.loads((tmp_path / "diagnosis.json").read_text())
    assert len(doc["rejected"]) == len(m.rejected) and len(doc["rejection_regions"]) == 1
    assert "gross outliers" in (tmp_path / "diagnosis.txt").read_text()
    # The same cut as simulated: the world's random outliers (if any) cluster nowhere.
    plain = diagnose(part, cell, pts, model, measurement=m0, dexels=(60, 10), check_top=False)
    assert plain.rejection_regions == () and "cluster" not in plain.verdict


def test_posterior_probabilities_follow_the_evidence():
    """exp(-BIC / (2 T)) with equal priors: closed forms."""
    from compensation.diagnose import EVIDENCE_TEMPERATURE as T
    from compensation.diagnose import posterior

    p0, p = posterior([-2 * np.log(3.0)], temperature=1.0)  # 3 times as likely as the model
    assert p0 == pytest.approx(0.25) and p[0] == pytest.approx(0.75)
    p0, p = posterior([-2 * T * np.log(3.0)])  # the same odds at the default temperature
    assert p0 == pytest.approx(0.25) and p[0] == pytest.approx(0.75)
    p0, p = posterior([0.0, 0.0, 0.0])
    assert p0 == pytest.approx(0.25) and np.allclose(p, 0.25)
    p0, p = posterior([-2000.0, -1990.0])  # no overflow far from zero
    assert p0 < 1e-150 and p[0] == pytest.approx(1 / (1 + np.exp(-5 / T)))
    p0, p = posterior([])
    assert p0 == 1.0 and p.size == 0


@pytest.mark.slow
def test_selection_finds_two_hidden_effects_and_adds_nothing_to_a_control():
    """Forward selection: runout and tilt hidden together are added one after the other
    until the residual is at the floor; on a cut with nothing hidden nothing is added."""
    from compensation.diagnose import select_effects

    part, cell, program, model, _ = setup()
    kw = {"program": program, "dexels": DEXELS, "cache": CACHE}
    hidden = [SpindleRunout(runout=0.08), SpindleTilt(ax=4e-3, ay=-3e-3)]
    sim, _ = run("xiong2020-blade", model, hidden, seed=9)
    res = select_effects(part, cell, sim.points, model, candidates=two_step(model), **kw)
    assert set(res.added) == {"SpindleRunout", "SpindleTilt"} and len(res.steps) == 3
    assert not res.steps[-1].systematic and res.steps[-1].rms < 0.2 * res.steps[0].rms
    sim, _ = run("xiong2020-blade", model, [], seed=777)
    control = select_effects(part, cell, sim.points, model, **kw)
    assert control.added == () and not control.steps[0].systematic


def test_the_selection_adds_by_evidence_what_no_verdict_names():
    """What the selection adds after a diagnosis: nothing at the floor; the verdict's
    missing effect; with none named, the first candidate only when it lowers the BIC
    with a posterior of at least SELECT_EVIDENCE."""
    from types import SimpleNamespace as NS

    from compensation.diagnose import SELECT_EVIDENCE, proposal

    def d(systematic, proposed, *cands):
        ranked = tuple(NS(name=n, delta_bic=b, probability=p) for n, b, p in cands)
        return NS(systematic=systematic, proposed=proposed, candidates=ranked)

    top = ("GravityDeflection", -250.0, 1.0)
    assert proposal(d(False, None, top)) is None  # at the floor
    assert proposal(d(True, "JointBacklash", top)) == "JointBacklash"
    assert proposal(d(True, None, top, ("JointBacklash", -75.0, 0.0))) == "GravityDeflection"
    assert proposal(d(True, None, ("ToolWear", -30.0, SELECT_EVIDENCE - 0.01))) is None
    assert proposal(d(True, None, ("ToolWear", 1.0, 0.95))) is None  # raises the BIC
    assert proposal(d(True, None)) is None


def test_a_first_below_the_alone_bar_is_named_with_its_rivals():
    """A first candidate of posterior 0.44 is never named alone: its rivals by evidence
    stand beside it until the set holds 0.9 of the posterior (those named beside it
    already count), in the data and in the verdict's words; from 0.7 up, none."""
    from types import SimpleNamespace as NS

    from compensation.diagnose.evidence import ALONE_P, _beside, probable_pairs

    def ranked(*ps):
        names = [
            "SpindleRunout",
            "GravityDeflection",
            "ToolWear",
            "SpindleTilt",
            "LinkLengthErrors",
        ]
        return [
            NS(name=n, probability=p, bic=10.0 * i)
            for i, (n, p) in enumerate(zip(names, ps, strict=False))
        ]

    r = ranked(0.44, 0.3, 0.2, 0.05, 0.01)
    pairs = probable_pairs(r, [])
    assert [p["pair"][1] for p in pairs] == ["GravityDeflection", "ToolWear"]
    assert all(p["kind"] == "probable" and p["pair"][0] == "SpindleRunout" for p in pairs)
    assert pairs[1]["delta_bic"] == 20.0 and pairs[1]["probabilities"] == (0.44, 0.2)
    words = _beside(r[0], pairs)
    assert "not separated by the evidence from GravityDeflection, ToolWear" in words
    # Already named beside it (confusable): counted, not named twice.
    named = [{"pair": ("SpindleRunout", "GravityDeflection"), "kind": "correlated"}]
    assert [p["pair"][1] for p in probable_pairs(r, named)] == ["ToolWear"]
    assert probable_pairs(ranked(ALONE_P, 0.2, 0.1), []) == []
    assert probable_pairs([], []) == []


def test_selection_drops_an_effect_the_data_no_longer_need(monkeypatch):
    """The backward check, on a stand-in diagnosis whose outcome is set per model: A is
    proposed first, then B; with B in, the model without A has the lower BIC, so A goes;
    A proposed again is not re-added."""
    import compensation.diagnose.refit as refit

    base = setup()[3]
    A, B = "SpindleTilt", "SpindleRunout"
    table = {  # extra effects -> (systematic, proposed, BIC)
        frozenset(): (True, A, 100.0),
        frozenset({A}): (True, B, 60.0),
        frozenset({A, B}): (True, "ToolWear", 40.0),
        frozenset({B}): (True, A, 39.0),
    }

    @dataclasses.dataclass
    class Stand:
        model: object
        systematic: bool
        proposed: str | None
        bic: float
        fitted: dict = dataclasses.field(default_factory=dict)
        rms: float = 0.0
        moran_z: float = 0.0
        offset_z: float = 0.0
        candidates: tuple = ()
        confusable: tuple = ()

        def start_for(self, name):
            return {}

        def settings_for(self, name):
            return {}

    def fake(part, cell, points, model, **kw):
        extra = frozenset(model.effects) - frozenset(base.effects)
        systematic, proposed, b = table[extra]
        return Stand(model, systematic, proposed if kw.get("candidates") != [] else None, b)

    monkeypatch.setattr(refit, "diagnose", fake)
    res = refit.select_effects(None, None, None, base, program=object(), measurement=object())
    assert res.added == (A, B, f"drop {A}")
    assert set(res.steps[-1].model.effects) - set(base.effects) == {B}
    assert [r["added"] for r in res.table()] == ["", A, B, f"drop {A}"]

    # The swap: A reaches the floor, but C, its rival where A was proposed (within 10 in
    # BIC there), does better in its place: C is added and A dropped; C's own rival A,
    # swapped out, does not come back. A rival 10 or more behind is not tried.
    from types import SimpleNamespace as NS

    C = "ToolWear"
    table = {
        frozenset(): (True, A, 100.0),
        frozenset({A}): (False, None, 60.0),
        frozenset({C}): (False, None, 50.0),
        frozenset({A, C}): (False, None, 58.0),
    }
    for c_bic, swapped in ((55.0, True), (60.0, False)):
        ranked = (NS(name=A, bic=50.0), NS(name=C, bic=c_bic))

        def fake_ranked(part, cell, points, model, ranked=ranked, **kw):
            d = fake(part, cell, points, model, **kw)
            first = len(d.model.effects) == len(base.effects)  # where A is proposed
            return dataclasses.replace(d, candidates=ranked if first else ())

        monkeypatch.setattr(refit, "diagnose", fake_ranked)
        res = refit.select_effects(None, None, None, base, program=object(), measurement=object())
        assert res.added == ((A, C, f"drop {A}") if swapped else (A,))

    # A rival found only in the ranking of the model without the effect: A, proposed
    # first, takes up what C stands for, and C trails it by 35 there (not tried before);
    # with B added, the model without A ranks C first, C in A's place lowers the BIC
    # (40 -> 30), and B, still needed (45 without it), stays.
    table = {
        frozenset(): (True, A, 100.0),
        frozenset({A}): (True, B, 60.0),
        frozenset({A, B}): (False, None, 40.0),
        frozenset({B}): (True, A, 70.0),
        frozenset({A, B, C}): (False, None, 35.0),  # the swap's first step adds C
        frozenset({B, C}): (False, None, 30.0),
        frozenset({C}): (True, B, 45.0),
    }
    rankings = {
        frozenset(): (NS(name=A, bic=50.0), NS(name=C, bic=85.0)),
        frozenset({B}): (NS(name=C, bic=20.0), NS(name=A, bic=30.0)),
    }

    def fake_without(part, cell, points, model, **kw):
        d = fake(part, cell, points, model, **kw)
        extra = frozenset(model.effects) - frozenset(base.effects)
        return dataclasses.replace(d, candidates=rankings.get(extra, ()))

    monkeypatch.setattr(refit, "diagnose", fake_without)
    res = refit.select_effects(None, None, None, base, program=object(), measurement=object())
    assert res.added == (A, B, C, f"drop {A}")
    assert set(res.steps[-1].model.effects) - set(base.effects) == {B, C}

    # Two in the place of one: A, proposed first, reaches the floor; its rival C alone
    # does worse in its place (70 against 60), but the model with C in A's place ranks D
    # first, and C with D beside it does better (50): both are added and A dropped. With
    # C and D at 65, nothing is swapped.
    D = "ThermalDrift"
    for cd_bic, swapped in ((50.0, True), (65.0, False)):
        table = {
            frozenset(): (True, A, 100.0),
            frozenset({A}): (False, None, 60.0),
            frozenset({C}): (True, D, 70.0),
            frozenset({A, C}): (False, None, 62.0),
            frozenset({A, C, D}): (False, None, cd_bic + 2.0),
            frozenset({C, D}): (False, None, cd_bic),
            frozenset({D}): (True, C, 80.0),
        }
        rankings = {
            frozenset(): (
                NS(name=A, bic=50.0, delta_bic=-50.0),
                NS(name=C, bic=55.0, delta_bic=-45.0),
            ),
            frozenset({C}): (NS(name=D, bic=50.0, delta_bic=-20.0),),
        }
        monkeypatch.setattr(refit, "diagnose", fake_without)
        res = refit.select_effects(None, None, None, base, program=object(), measurement=object())
        assert res.added == ((A, C, D, f"drop {A}") if swapped else (A,))
