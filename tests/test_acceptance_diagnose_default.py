"""The diagnosis's acceptance cases on the default world's datum scan (48 points a datum
face), where the datum frame's error hides small joint offsets behind a spindle tilt: the
figures docs/methods/diagnosis.md reports, and the confusion reported rather than a wrong
effect named without a word (see tests/test_acceptance_diagnose.py)."""

from __future__ import annotations

import pytest

from tests.test_acceptance_diagnose import acceptance_cases, score


@pytest.mark.slow
def test_default_datum_scan_ranks_or_reports_the_confusion():
    s = score(acceptance_cases())
    n = s["n"]
    assert n >= 30
    # Measured: 26/30 first, 25/30 covered, 26/30 at the floor. The misranked are three
    # joint offsets at 2.1 to 3.3x the floor taken for a tilt and a tilt at 2.5x taken
    # for runout; 3 of the 4 are reported as confusable with or not excluded by the first.
    assert s["first"] >= 0.8 * n, s["rows"]
    assert s["covered"] >= 0.8 * n, s["rows"]
    assert s["fixed"] >= 0.8 * n, s["rows"]
    assert s["first"] + s["confused"] >= 0.9 * n, s["rows"]
    # What the report suggests for a joint offset taken for a tilt is what separated them
    # in the dense-scan acceptance (more surface rows did not).
    kinematic = [h for h in s["hints"] if "JointZeroOffsets" in h[:2]]
    assert kinematic and all("datum faces" in h[2] for h in kinematic), s["hints"]
