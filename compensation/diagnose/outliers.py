"""The points a measurement rejected as gross outliers: listed with their errors, and a
rejection that clusters in space named as a region where the model fails.

A gross outlier (a knock of the ball, a lost tracker beam) falls anywhere on the surface
at a low rate, independently of where. An error the model lacks that is large and local (a
band of a periodic joint error near the start of the cut) is rejected too, by the same
robust threshold, but in one place. The test: the measured points are binned on a fine
grid of (u, v) over the probed region; every window of a family of bands along u, bands
along v and boxes is scored by the binomial tail of its count of rejections given the rate
over the whole surface; a window beyond ``ALPHA`` divided by the number of windows tried
(Bonferroni, so that random rejections give a region in at most ``ALPHA`` of measurements)
with at least ``MIN_CLUSTER`` rejections is significant, and overlapping significant
windows make one region (the union of their boxes).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import binom

__all__ = ["ALPHA", "MIN_CLUSTER", "clustered_rejections", "rejected_points"]

ALPHA = 0.01
MIN_CLUSTER = 3
_BINS = (40, 10)  # u (along the cut), v (up the flank)
# Window sizes in bins: bands along u (all v), bands along v (all u), boxes.
_WINDOWS = [(w, _BINS[1]) for w in (2, 4, 8)] + [(_BINS[0], h) for h in (2, 4)]
_WINDOWS += [(w, h) for w in (4, 8) for h in (3, 5)]
_MAX_REGIONS = 3


def rejected_points(m) -> tuple[dict, ...]:
    """The surface points measurement ``m`` (:class:`metrology.report.Measurement`) rejected
    as gross outliers, largest |error| first: label, u, v, x, y, z (aligned ball centre,
    part frame, mm) and error_mm (its distance to the design surface less the radius)."""
    bad = np.flatnonzero(~m.valid & np.isfinite(m.error))
    bad = bad[np.argsort(-np.abs(m.error[bad]), kind="stable")]
    return tuple(
        {
            "label": m.labels[i],
            "u": float(m.u[i]),
            "v": float(m.v[i]),
            "x": float(m.centres[i, 0]),
            "y": float(m.centres[i, 1]),
            "z": float(m.centres[i, 2]),
            "error_mm": float(m.error[i]),
        }
        for i in bad
    )


def _window_sums(C: np.ndarray, w: int, h: int) -> np.ndarray:
    """Sums of C (a, b) over every w x h window (a - w + 1, b - h + 1), by a summed-area
    table."""
    S = np.zeros((C.shape[0] + 1, C.shape[1] + 1))
    S[1:, 1:] = C.cumsum(0).cumsum(1)
    return S[w:, h:] - S[:-w, h:] - S[w:, :-h] + S[:-w, :-h]


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    """Whether two windows (u0, u1, v0, v1) in bins share a bin."""
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def clustered_rejections(
    u: np.ndarray, v: np.ndarray, rejected: np.ndarray, error: np.ndarray
) -> tuple[dict, ...]:
    """Regions where the rejections cluster (module docstring), most significant first.

    u, v : (n,) foot-point parameters of every measured surface point with an error;
    rejected : (n,) bool, those rejected as gross outliers; error : (n,) mm. A region is
    {"u": (lo, hi), "v": (lo, hi), "rejected": k, "points": n_w, "p_value": the binomial
    tail of the region's count (before the correction), "rate_ratio": its rejection rate
    over the rest's, "errors_mm": (min, max) of its rejected points}; the (u, v) spans are
    the bins'.
    """
    u, v = np.asarray(u, float), np.asarray(v, float)
    rejected = np.asarray(rejected, bool)
    n, k = rejected.size, int(rejected.sum())
    if k < MIN_CLUSTER or n <= k:
        return ()
    eu = np.linspace(u.min(), u.max(), _BINS[0] + 1)
    ev = np.linspace(v.min(), v.max(), _BINS[1] + 1)
    iu = np.clip(np.searchsorted(eu, u, side="right") - 1, 0, _BINS[0] - 1)
    iv = np.clip(np.searchsorted(ev, v, side="right") - 1, 0, _BINS[1] - 1)
    N = np.zeros(_BINS)
    K = np.zeros(_BINS)
    np.add.at(N, (iu, iv), 1.0)
    np.add.at(K, (iu, iv), rejected.astype(float))
    p = k / n
    found = []  # (tail, window box in bins, k_w, n_w)
    tried = 0
    for w, h in _WINDOWS:
        Nw, Kw = _window_sums(N, w, h), _window_sums(K, w, h)
        tried += Nw.size
        tail = binom.sf(Kw - 1, Nw, p)  # P(X >= k_w)
        for a, b in zip(*np.nonzero(Kw >= MIN_CLUSTER), strict=True):
            found.append((float(tail[a, b]), (a, a + w, b, b + h), int(Kw[a, b]), int(Nw[a, b])))
    limit = ALPHA / tried
    sig = sorted(f for f in found if f[0] < limit)
    # Significant windows that overlap make one region: the union of their boxes.
    groups: list[list] = []
    for f in sig:
        touching = [g for g in groups if any(_overlap(f[1], h[1]) for h in g)]
        merged = [f] + [x for g in touching for x in g]
        groups = [g for g in groups if g not in touching] + [merged]
    groups.sort(key=lambda g: min(x[0] for x in g))
    regions: list[dict] = []
    for g in groups[:_MAX_REGIONS]:
        a0, a1 = min(x[1][0] for x in g), max(x[1][1] for x in g)
        b0, b1 = min(x[1][2] for x in g), max(x[1][3] for x in g)
        inside = (iu >= a0) & (iu < a1) & (iv >= b0) & (iv < b1)
        kw, nw = int((inside & rejected).sum()), int(inside.sum())
        errs = error[inside & rejected]
        rest = (k - kw) / max(n - nw, 1)
        regions.append(
            {
                "u": (float(eu[a0]), float(eu[a1])),
                "v": (float(ev[b0]), float(ev[b1])),
                "rejected": kw,
                "points": nw,
                "p_value": float(binom.sf(kw - 1, nw, p)),
                "rate_ratio": float((kw / nw) / rest) if rest > 0 else float("inf"),
                "errors_mm": (float(errs.min()), float(errs.max())),
            }
        )
    return tuple(regions)
