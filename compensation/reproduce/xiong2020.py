"""The closed-loop flank-milling paper's experiment (``samples/papers/xiong2020``): one
plain mirror compensation of the blade on a Motoman MH80, beside robomill's closed loop
in the same worlds.

Per seed: the world of the paper folder with the seed's noise and the seed's draw of the
arm's kinematic calibration error (joint zero offsets and link lengths, normal with the
settings' standard deviations: robots of the class in the calibration state the settings
state, one robot per seed), and the blank semi-finished by that arm
(:func:`compensation.sim.cut.semi_finished`, the settings' depth): every finishing cut
starts from it. Then

- the paper's method as published: the nominal path fitted to the design's 20 x 10
  targets, the cut, 175 probed points in the datum frame, the deterministic surface split
  off with the plain (randomisation) Moran test, mirrored about the design surface, and
  the compensated path recutting the same part in its clamping (what the first cut left
  is the stock: the paper's 0 to 0.5 mm compensation depth);
- robomill's default method: ``robomill loop`` (its default three compensations, the
  floor's repeat cuts) with the paper folder's model, whose arm compliance comes from a
  load test in the simulated cell (:mod:`compensation.sim.loadtest`), as a user gets it;
  its compensated paths cut fresh blanks (the loop learns for the next parts).

Both start from the same first cut (the same seed) and their first compensated cuts draw
the same noise. The figures are the paper's: mean and max |e| at the probed points,
measured, before and after one compensation, their reductions, and the improvement at the
15 feature points (its Table 2); robomill's "after" is its first compensated cut (one
compensation, as the paper) and, besides, its last.
"""

from __future__ import annotations

import numpy as np

from cam.errors import InputFileError, line_of_key

__all__ = ["SETTINGS", "run_seed", "seeded_world"]

# settings key: (lower, upper, unit); the paper's values are in its paper.toml
SETTINGS = {
    "calibration_offsets_mrad": (0.0, 5.0, "mrad"),
    "calibration_lengths_mm": (0.0, 5.0, "mm"),
    "semi_finish_depth_mm": (0.0, 4.0, "mm"),
    "compensations": (1, 1, "(cuts)"),
    "loop_iterations": (1, 10, "(cuts)"),
    "floor_runs": (0, 20, "(cuts)"),
    "load_test_poses": (3, 200, "(poses)"),
    "load_test_spread_deg": (0.0, 90.0, "deg"),
}


def _settings(paper) -> dict:
    text = paper.path.read_text(encoding="utf-8")
    out = {}
    for key, (lo, hi, unit) in SETTINGS.items():
        if key not in paper.settings:
            raise InputFileError(
                paper.path, f"settings.{key}", "missing", line_of_key(text, "settings", None)
            )
        v = paper.settings[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise InputFileError(
                paper.path,
                f"settings.{key}",
                f"must be a number in [{lo}, {hi}] {unit}, got {v!r}",
                line_of_key(text, "settings", key),
            )
        out[key] = v
    extra = set(paper.settings) - set(SETTINGS)
    if extra:
        key = sorted(extra)[0]
        raise InputFileError(
            paper.path,
            f"settings.{key}",
            f"unknown key (allowed: {', '.join(SETTINGS)})",
            line_of_key(text, "settings", key),
        )
    return out


def seeded_world(world, seed: int, offsets_mrad: float, lengths_mm: float):
    """``world`` with master seed ``seed`` and, added as hidden effects, the seed's draw of
    joint zero offsets N(0, ``offsets_mrad``) and link-length errors N(0, ``lengths_mm``)
    (numpy default_rng([seed, 2020]))."""
    from dataclasses import replace

    from compensation.effects.library import JointZeroOffsets, LinkLengthErrors
    from compensation.sim.world import WorldEffect, reseeded

    rng = np.random.default_rng([seed, 2020])
    d = rng.normal(0.0, offsets_mrad * 1e-3, 6)
    L = rng.normal(0.0, lengths_mm, 6)
    w = reseeded(world, seed)
    kin = (
        WorldEffect(JointZeroOffsets(**{f"d{i + 1}": float(x) for i, x in enumerate(d)}), True),
        WorldEffect(LinkLengthErrors(**{f"l{i + 1}": float(x) for i, x in enumerate(L)}), True),
    )
    return replace(w, effects=(*w.effects, *kin))


def _load_tested(model, cell, world, program, s: dict, seed: int):
    """``model`` with its JointCompliance from a load test of the arm in ``world`` at poses
    about the middle of ``program``, and the test."""
    from dataclasses import replace

    from compensation.sim.loadtest import load_test, load_test_poses

    rng = np.random.default_rng([seed, 77])
    q0 = program.q[len(program.q) // 2]
    poses = load_test_poses(q0, int(s["load_test_poses"]), s["load_test_spread_deg"], rng)
    lt = load_test(cell, world, poses, seed=seed)
    entries = tuple(
        replace(e, values=tuple(lt.values().items())) if e.type == "JointCompliance" else e
        for e in model.entries
    )
    return replace(model, entries=entries, name=f"{model.name}+load-test"), lt


def _stats(m) -> tuple[float, float]:
    e = np.abs(m.error[m.valid])
    return float(e.mean()), float(e.max())


def _paper_method(part, cell, world, nominal, program, ik0, stock):
    """(measurement before, after, the truth at the feature points before, after, the true
    mean |e| after) of the paper's method: the plain Moran test's deterministic surface
    mirrored once."""
    from compensation.mirror import compensated_program
    from compensation.sim.cut import simulate
    from compensation.sim.loop import FEATURE_POINTS
    from metrology.decompose import decompose
    from metrology.moran import inverse_distance_weights
    from metrology.report import measure

    sim0 = simulate(part, cell, world, program, seed=world.seed, stock=stock)
    m0 = measure(part, sim0.points)
    ok = m0.valid
    dec = decompose(
        m0.u[ok],
        m0.v[ok],
        m0.error[ok],
        weights=inverse_distance_weights(m0.feet[ok]),
        test="randomisation",
    )
    region = ((m0.u[ok].min(), m0.u[ok].max()), (m0.v[ok].min(), m0.v[ok].max()))
    _, program1, _ = compensated_program(part, cell, dec.field, nominal, ik0, region=region)
    # The compensation cut recuts the part just measured, in the same clamping (its Table
    # 1: 0 to 0.5 mm of depth, what the first cut left).
    sim1 = simulate(part, cell, world, program1, seed=world.seed + 1, stock=sim0.cut)
    m1 = measure(part, sim1.points)
    f0, f1 = sim0.cut.error_at(FEATURE_POINTS), sim1.cut.error_at(FEATURE_POINTS)
    return m0, m1, f0, f1, sim1.error_stats()["mean_abs_mm"]


def _improvement(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """(least, most) improvement in % of |e| at the feature points."""
    imp = 100.0 * (1.0 - np.abs(after) / np.abs(before))
    return float(imp.min()), float(imp.max())


def run_seed(paper, seed: int) -> dict:
    """{figure key: (the paper's method, robomill's)} of one seed (see the module
    docstring); keys ``*_loop`` are robomill's after its last compensation."""
    from cam.part import load_part
    from cam.plan import plan_tool_path
    from compensation.model import load_model
    from compensation.sim.loop import closed_loop
    from compensation.sim.world import load_world
    from robotprog.ik import load_cell_for_part
    from robotprog.program import NOMINAL_CHECK_GRID, path_program

    s = _settings(paper)
    part = load_part(paper.files["part"])
    cell = load_cell_for_part(paper.files["cell"], part)
    world = seeded_world(
        load_world(paper.files["world"], part),
        seed,
        s["calibration_offsets_mrad"],
        s["calibration_lengths_mm"],
    )
    nominal = plan_tool_path(part, grid=(20, 10), check_grid=NOMINAL_CHECK_GRID)
    program, ik0 = path_program(cell, nominal.cl)
    from compensation.sim.cut import semi_finished

    # The blank semi-finished by the same arm (its seed's noise apart from the cuts').
    semi = semi_finished(part, cell, world, s["semi_finish_depth_mm"], seed=world.seed + 500)
    m0, m1, f0, f1, true_after = _paper_method(part, cell, world, nominal, program, ik0, semi)
    model, lt = _load_tested(load_model(paper.files["model"]), cell, world, program, s, seed)
    loop = closed_loop(
        part,
        cell,
        world,
        int(s["loop_iterations"]),
        floor_runs=int(s["floor_runs"]),
        model=model,
        stock=semi,
    )
    its = loop.iterations
    first, one, last = its[0], its[min(1, len(its) - 1)], its[-1]
    b_mean, b_max = _stats(m0)
    a_mean, a_max = _stats(m1)
    r_b_mean, r_b_max = first.measured_mean_abs, first.measured_max_abs
    r_a_mean, r_a_max = one.measured_mean_abs, one.measured_max_abs
    lo, hi = _improvement(f0, f1)
    r_lo, r_hi = _improvement(first.features, one.features)
    return {
        "before_mean_mm": (b_mean, r_b_mean),
        "before_max_mm": (b_max, r_b_max),
        "after_mean_mm": (a_mean, r_a_mean),
        "after_max_mm": (a_max, r_a_max),
        "mean_reduction_pct": (100 * (1 - a_mean / b_mean), 100 * (1 - r_a_mean / r_b_mean)),
        "max_reduction_pct": (100 * (1 - a_max / b_max), 100 * (1 - r_a_max / r_b_max)),
        "feature_least_pct": (lo, r_lo),
        "feature_most_pct": (hi, r_hi),
        "after_mean_mm_loop": (None, last.measured_mean_abs),
        "true_after_mean_mm": (true_after, one.mean_abs),
        "true_after_mean_mm_loop": (None, last.mean_abs),
        "load_test_c2": (None, float(lt.c[1])),
    }
