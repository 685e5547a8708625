"""Issue 8's acceptance of the diagnosis: worlds made from the sample parts with one hidden
effect of the library at a random magnitude (a third at 2-3x the noise floor), 30 seeded
cases; the true effect ranked first, its parameters inside the reported 95 % intervals and
the residual at the floor once it is added, each in >= 90 % of the cases.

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


def score(cases, datum_points=None) -> dict:
    """Diagnose every case; counts of: true effect first, its parameters inside the 95 %
    intervals, at the floor after adding it, the plain RMS within 1.2x the floor, and
    misranked but reported confusable with (or not excluded by) the first; with a row per
    case and, for those misranked and reported, (true, first, suggestion)."""
    n = dict(first=0, covered=0, fixed=0, plain=0, confused=0)
    rows, hints = [], []
    for name, cls, th, k, seed in cases:
        model = setup(name)[3]
        hidden = cls(**dict(zip(cls().names, th, strict=True)))
        _, d = run(name, model, [hidden], seed=seed, datum_points=datum_points)
        top = d.candidates[0] if d.candidates else None
        ok = top is not None and top.name == cls.__name__
        inside = ok and all(
            top.params[p][1] <= v <= top.params[p][2] for p, v in zip(cls().names, th, strict=True)
        )
        # At the floor: the residual less the datum frame's estimated error within 1.2x the
        # point noise, the frame's part consistent with the frame's covariance, and no
        # spatial pattern left. (The plain RMS against the expected floor is counted too: a
        # correct model misses it when the frame's one draw of 6 numbers is large.)
        done = (
            ok
            and top.rms_in_frame_after <= 1.2 * d.noise["random_sigma_mm"]
            and top.offset_z_after < Z_CRIT
            and top.z_after < Z_CRIT
        )
        plain = ok and top.rms_after <= 1.2 * d.floor and top.z_after < Z_CRIT
        pair = [p for p in d.confusable if top and {top.name, cls.__name__} == set(p["pair"])]
        confused = bool(pair)
        if not ok and pair:
            hints.append((cls.__name__, top.name, pair[0]["suggestion"]))
        for key, hit in zip(n, (ok, inside, done, plain, not ok and confused), strict=True):
            n[key] += bool(hit)
        rows.append((name, cls.__name__, round(k, 2), top and top.name, inside, done, plain))
    print("\n".join(map(str, rows)))
    total = len(cases)
    print(
        f"first {n['first']}/{total}, covered {n['covered']}/{total}, at the floor "
        f"{n['fixed']}/{total} (plain RMS {n['plain']}/{total}); misranked but reported "
        f"confusable with the first: {n['confused']}"
    )
    return {**n, "n": total, "rows": rows, "hints": hints}


@pytest.mark.slow
def test_hidden_effect_ranked_first_covered_and_refit_to_the_floor():
    s = score(acceptance_cases(datum_points=DENSE_DATUM), DENSE_DATUM)
    assert s["n"] >= 30
    # Measured: 28/30 first, 27/30 covered, 28/30 at the floor (200 points a face: 27, 27,
    # 27). The misses are two joint offsets at 2.7x the floor taken for a tilt and one
    # tilt at 7.7x ranked first, 0.06 mrad outside its interval.
    for key in ("first", "covered", "fixed"):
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
