"""The diagnosis from one cut: worlds made from the sample parts with one hidden effect of
the library at a random magnitude (a third at 2-3x the noise floor), 30 seeded cases; the
true effect first or named beside the first (issue 22: >= 95 %), a verdict naming one
effect alone wrong in <= 3 %, the true effect's parameters inside its reported 95 %
intervals and its fit leaving the residual at the floor in >= 90 % of the cases.

The datum frame's error is the largest non-repeatable term of the default world (48
points a datum face: 6.9 to 10.4 um RMS at the surface over the 30 cases), and it is what
hides a small joint-offset error behind a spindle tilt: both move the cut like a rigid
motion plus a little more along a short path, and the rigid part is what the frame's error
covers. The acceptance is held
on a tracker scan of the datum faces (``DENSE_DATUM`` points a face);
``tests/test_acceptance_diagnose_default.py`` measures the default world's 48, where the
confusion is reported instead."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import t as student_t

from compensation.diagnose import Z_CRIT
from compensation.effects import JointZeroOffsets, SpindleRunout, SpindleTilt, ToolWear
from tests.test_diagnose import run, setup

POOL = (SpindleRunout, SpindleTilt, ToolWear, JointZeroOffsets)
PARTS = ("xiong2020-blade", "cylinder-section", "twisted-blade")
DENSE_DATUM = 400  # points a datum face: a tracker scan, the frame's error about 3 um RMS


def _draw(rng, cls, cm, floor, k):
    """Parameters of ``cls`` in a random direction whose signature at the measured points
    (the contact map) has RMS k * floor; None when that needs more than 80 % of a bound."""
    e0 = cls()
    lo, hi = e0.bounds
    d = np.where(lo < 0, rng.uniform(-1, 1, lo.size), rng.uniform(0.3, 1, lo.size)) * hi
    r = np.sqrt(np.mean(cm.signature(e0, d, e0.theta) ** 2))
    th = d * k * floor / r
    return None if np.any(np.abs(th) > 0.8 * np.maximum(np.abs(lo), hi)) else th


def acceptance_cases(n_cases=30, seed=2026, datum_points=None):
    """Every (part, effect) pair of POOL in turn, at a random magnitude: a third of the
    cases at 2-3x the noise floor (that world's, with ``datum_points`` a datum face), the
    rest at 3-8x. A draw that needs more than 80 % of a bound is drawn again (another
    direction and magnitude), at most 20 times."""
    rng = np.random.default_rng(seed)
    out, refs = [], {}
    for name in PARTS:
        _, d0 = run(name, setup(name)[3], seed=999, datum_points=datum_points)
        refs[name] = d0
    c = 0
    while len(out) < n_cases and c < 4 * n_cases:
        name, cls = PARTS[c % 3], POOL[(c // 3) % len(POOL)]
        c += 1
        d0 = refs[name]
        for _ in range(20):
            k = rng.uniform(2, 3) if len(out) % 3 == 0 else rng.uniform(3, 8)
            th = _draw(rng, cls, d0.internals["contact_map"], d0.floor, k)
            if th is not None:
                out.append((name, cls, th, k, 100 + len(out)))
                break
    return out


def _named_beside(d, top: str, truth: str) -> bool:
    """Whether the diagnosis names ``truth`` beside its first candidate ``top`` (a pair
    reported confusable or not excluded)."""
    return any(set(p["pair"]) == {top, truth} for p in d.confusable)


def score(cases, datum_points=None) -> dict:
    """Diagnose every case; counts of: true effect first; first or named beside the first
    (reported confusable with it, or not excluded by it); a verdict naming the first alone
    (no pair beside it) that is wrong; the true effect's parameters inside its candidate's
    95 % intervals (wherever it ranks); its candidate leaving the residual at the floor
    (idem); with a row per case and, for those misranked and reported, (true, first,
    suggestion)."""
    n = dict(first=0, named=0, alone_wrong=0, covered=0, fixed=0)
    rows, hints = [], []
    for name, cls, th, k, seed in cases:
        model = setup(name)[3]
        hidden = cls(**dict(zip(cls().names, th, strict=True)))
        _, d = run(name, model, [hidden], seed=seed, datum_points=datum_points)
        top = d.candidates[0] if d.candidates else None
        truth = next((c for c in d.candidates if c.name == cls.__name__), None)
        ok = top is not None and top.name == cls.__name__
        beside = top is not None and not ok and _named_beside(d, top.name, cls.__name__)
        alone = top is not None and not any(top.name in p["pair"] for p in d.confusable)
        inside = truth is not None and all(
            truth.params[p][1] <= v <= truth.params[p][2]
            for p, v in zip(cls().names, th, strict=True)
        )
        # At the floor: the residual less the datum frame's estimated error within 1.2x the
        # point noise, the frame's part consistent with the frame's covariance, and no
        # spatial pattern left.
        done = (
            truth is not None
            and truth.rms_in_frame_after <= 1.2 * d.noise["random_sigma_mm"]
            and truth.offset_z_after < Z_CRIT
            and truth.z_after < Z_CRIT
        )
        if beside:
            pair = next(p for p in d.confusable if set(p["pair"]) == {top.name, cls.__name__})
            hints.append((cls.__name__, top.name, pair.get("suggestion")))
        hits = (ok, ok or beside, alone and not ok, inside, done)
        for key, hit in zip(n, hits, strict=True):
            n[key] += bool(hit)
        rows.append((name, cls.__name__, round(k, 2), top and top.name, beside, inside, done))
    print("\n".join(map(str, rows)))
    total = len(cases)
    print(
        f"first {n['first']}/{total}, first or named beside it {n['named']}/{total}, named "
        f"alone and wrong {n['alone_wrong']}/{total}, covered {n['covered']}/{total}, at the "
        f"floor {n['fixed']}/{total}"
    )
    return {**n, "n": total, "rows": rows, "hints": hints}


@pytest.mark.slow
def test_hidden_effect_named_covered_and_explained_to_the_floor():
    s = score(acceptance_cases(datum_points=DENSE_DATUM), DENSE_DATUM)
    assert s["n"] >= 30
    # Issue 22's acceptance from one cut: the truth first or named beside it in >= 95 %,
    # a verdict naming one effect alone wrong in <= 3 %; the truth's intervals and its fit
    # to the floor in >= 90 %. Measured (the full-simulation check refitting a thermal
    # drift from its first-order fit too): first 24/30 (the six misses joint offsets taken
    # for a drift (5) or a tilt, each named beside the first), named 30/30, alone and
    # wrong 0/30, covered 29/30, at the floor 30/30. Before, from the effects' defaults
    # only: first 28/30, covered 27/30, at the floor 28/30. With the tool frame, gravity
    # and backlash tried by default: first 21/30 (joint offsets taken for the tool frame,
    # a drift or a tilt, each named beside it), named 30/30, alone and wrong 0/30,
    # covered 29/30, at the floor 30/30. Ranked first from one cut in >= 90 % is what a
    # second experiment is for.
    assert s["named"] >= 0.95 * s["n"], s["rows"]
    assert s["alone_wrong"] <= 0.03 * s["n"], s["rows"]
    for key in ("covered", "fixed"):
        assert s[key] >= 0.9 * s["n"], (key, s["rows"])


@pytest.mark.slow
def test_tilt_intervals_are_calibrated_over_seeds():
    """The 95 % intervals are what they claim: over 20 cuts of one twisted-blade tilt
    (default datum scan) the errors of the fitted angles in units of their standard
    deviation (from the interval's half-width) spread with a standard deviation near 1,
    and both angles are inside their simultaneous interval in at least 17 of 20 (19
    expected)."""
    name, truth = "twisted-blade", {"ax": -0.00083, "ay": -0.00075}
    model = setup(name)[3]
    z, inside = [], 0
    for s in range(20):
        _, d = run(name, model, [SpindleTilt(**truth)], seed=500 + s, candidates=["SpindleTilt"])
        top = d.candidates[0]
        q = float(student_t.ppf(1 - 0.025 / 2, d.uv.shape[0] - 2))
        ok = True
        for p, v in truth.items():
            val, lo, hi = top.params[p]
            z.append((val - v) / ((hi - lo) / (2 * q)))
            ok &= lo <= v <= hi
        inside += ok
    # Measured: standard deviations 1.02 (ax) and 1.01 (ay), means -0.33 and 0.18; 20/20.
    assert 0.7 <= np.std(z) <= 1.35 and abs(np.mean(z)) < 0.5, np.round(z, 2)
    assert inside >= 17, np.round(z, 2)
