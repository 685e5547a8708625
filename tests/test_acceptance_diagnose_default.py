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
    # Measured before the check refitted a drift from its first-order fit: 26/30 first,
    # 25/30 covered, 26/30 at the floor, 29/30 first or confusable with the first.
    # Then: 26/30 first, 30/30 first or named beside it, 0/30 named alone and wrong, 29/30
    # covered, 30/30 at the floor. With the tool frame, gravity and backlash tried by
    # default: 22/30 first, 30/30 named, 0/30 alone and wrong, 29/30 covered, 30/30 at the
    # floor.
    assert s["named"] >= 0.95 * n, s["rows"]
    assert s["alone_wrong"] <= 0.03 * n, s["rows"]
    assert s["covered"] >= 0.8 * n, s["rows"]
    assert s["fixed"] >= 0.8 * n, s["rows"]
    # What the report suggests for a joint offset taken for a tilt is what separated them
    # in the dense-scan acceptance (more surface rows did not); for one taken for the tool
    # frame, the arm measured with the tracker (which sees the offsets, not the frame).
    tilt = [h for h in s["hints"] if set(h[:2]) == {"JointZeroOffsets", "SpindleTilt"}]
    assert tilt and all("datum faces" in h[2] for h in tilt), s["hints"]
    frame = [h for h in s["hints"] if set(h[:2]) == {"JointZeroOffsets", "ToolFrameError"}]
    assert all("tracker" in h[2] for h in frame), s["hints"]
