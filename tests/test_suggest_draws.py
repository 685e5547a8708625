"""The suggestion's hypotheses: a candidate's parameters drawn about its fit, jointly, with
a prior as large as the effect seen (closed forms on a synthetic fit)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from compensation.diagnose.suggest import draw_values
from compensation.effects import SpindleTilt
from compensation.effects.solver import parameter_covariance


def _candidate(theta, J, s2):
    """A fitted SpindleTilt as the ranking leaves it: its values, 95 % intervals and the
    covariance of the fit with the uniform bounds prior (``parameter_covariance``)."""
    lo, hi = SpindleTilt().bounds
    C = parameter_covariance(J, s2, lo, hi)
    sd = np.sqrt(np.diag(C))
    params = {
        n: (float(v), float(v - 1.96 * s), float(v + 1.96 * s))
        for n, v, s in zip(("ax", "ay"), theta, sd, strict=True)
    }
    return SimpleNamespace(params=params, covariance=tuple(map(tuple, C)), settings={})


def test_the_draws_keep_what_the_data_see_and_size_the_rest_like_the_effect():
    # The data see only ax + ay (a tilt seen along one direction): (ax + ay) / sqrt(2)
    # to 1e-6 rad (||J (1, 1) / sqrt(2)||^2 / s2 = 1e12), the difference not at all.
    n, s2 = 200, 1.0
    J = np.ones((n, 2)) / np.sqrt(2 * n) / 1e-6
    theta = np.array([0.6e-4, 0.4e-4])
    cand = _candidate(theta, J, s2)
    rng = np.random.default_rng(7)
    draws = np.array(
        [list(draw_values(cand, SpindleTilt, np.zeros(2), rng).values()) for _ in range(4000)]
    )
    # The closed form: information J^T J / s2 plus a prior of standard deviation
    # tau * width, tau the fitted RMS in units of the widths (0.02 rad).
    w = 0.02
    tau = np.sqrt(np.mean((theta / w) ** 2))
    P = J.T @ J / s2 + np.eye(2) / (tau * w) ** 2
    expect = np.linalg.inv(P)
    seen, unseen = np.array([1.0, 1.0]) / np.sqrt(2), np.array([1.0, -1.0]) / np.sqrt(2)
    for d in (seen, unseen):
        got = float(np.var(draws @ d))
        assert got == pytest.approx(float(d @ expect @ d), rel=0.08)
    assert np.mean(draws, axis=0) == pytest.approx(theta, abs=4 * np.sqrt(expect[0, 0] / 4000))
    # The unseen direction is drawn about as large as the effect (5e-5 rad), not across
    # the bounds' spread (0.02 / sqrt(12) = 5.8 mrad), and the seen one within its noise.
    assert np.std(draws @ unseen) < 2 * np.linalg.norm(theta)
    assert np.std(draws @ seen) < 2e-6


def test_a_candidate_fitted_at_its_defaults_is_drawn_within_its_intervals():
    n, s2 = 200, 1.0
    J = np.ones((n, 2)) / np.sqrt(2 * n) / 1e-6
    cand = _candidate(np.zeros(2), J, s2)
    rng = np.random.default_rng(3)
    draws = np.array(
        [list(draw_values(cand, SpindleTilt, np.zeros(2), rng).values()) for _ in range(2000)]
    )
    half = np.array([cand.params[k][2] - cand.params[k][1] for k in ("ax", "ay")]) / 2
    # Independent normals of the intervals' half-width / 1.96 (clipped to the bounds).
    sd = np.minimum(half / 1.96, 0.01)
    assert np.std(draws, axis=0) == pytest.approx(sd, rel=0.15)
    lo, hi = SpindleTilt().bounds
    assert np.all(draws >= lo) and np.all(draws <= hi)


def test_a_fit_far_sharper_than_its_prior_draws_finite_values():
    # Seen to 1e-14 rad along ax + ay (information 1e28) with an effect of 1e-4 rad (the
    # prior's precision 1e8): rounding the sum of the two put an eigenvalue below zero and
    # the draw at NaN (as in a pool case, where the whole pool stopped on it).
    n, s2 = 200, 1.0
    J = np.ones((n, 2)) / np.sqrt(2 * n) / 1e-14
    J[:, 1] *= 1.0 + 1e-3
    cand = _candidate(np.array([1e-4, 0.5e-4]), J, s2)
    rng = np.random.default_rng(5)
    draws = np.array(
        [list(draw_values(cand, SpindleTilt, np.zeros(2), rng).values()) for _ in range(50)]
    )
    assert np.isfinite(draws).all()
    assert np.abs(draws).max() < 1e-3  # about as large as the effect seen, not the bounds


def test_a_fit_inside_its_noise_is_drawn_as_large_as_the_data_cannot_exclude():
    # Wear behind a model at its floor: fitted at 1e-10 mm/m where the data see the rate
    # to a standard deviation of 0.17 (information 35). Drawn about the fit's own size it
    # would be no wear at all; the prior is the 95 % half-width the data leave, 1.96 *
    # 0.17, so the draw is normal of precision 35 + 35 / 1.96^2, reflected at the bound 0
    # (a hypothesis of wear present: clipped, half the draws would be no wear).
    from compensation.effects import ToolWear

    n, s2, info = 200, 1.0, 35.0
    J = np.full((n, 1), np.sqrt(info / n))
    lo, hi = ToolWear().bounds
    C = parameter_covariance(J, s2, lo, hi)
    sd = float(np.sqrt(C[0, 0]))
    cand = SimpleNamespace(
        params={"rate": (1e-10, 0.0, 1e-10 + 1.96 * sd)},
        covariance=tuple(map(tuple, C)),
        settings={},
    )
    rng = np.random.default_rng(11)
    draws = np.array([draw_values(cand, ToolWear, np.zeros(1), rng)["rate"] for _ in range(4000)])
    sigma = 1.0 / np.sqrt(info + info / 1.96**2)
    assert np.all(draws > 0.0)
    # The half-normal's mean sigma sqrt(2 / pi) = 0.120 mm/m and its spread.
    assert np.mean(draws) == pytest.approx(sigma * np.sqrt(2 / np.pi), rel=0.04)
    assert np.std(draws) == pytest.approx(sigma * np.sqrt(1 - 2 / np.pi), rel=0.05)
