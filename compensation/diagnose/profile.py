"""Profile-likelihood intervals of scale parameters (time constants and the like).

The Wald interval (estimate plus or minus t standard deviations of the linearised fit)
assumes the errors depend on the parameter almost linearly over the interval. A time
constant is far from that: a drift with tau of 20 s and one with tau of 200 s differ on a
7.3 s cut only in how fast its first seconds rise. So a scale parameter is held at
``PROFILE_POINTS`` values spaced logarithmically over its bounds (and at the estimate), the
other parameters refitted each time through the contact map (bounded GLS, the same
effect's columns taken at the held value), and its interval is the values whose whitened
residual sum of squares exceeds the least by at most s^2 t^2 (s^2 the fit's residual
variance, t the simultaneous quantile of :func:`compensation.diagnose.evidence.interval`),
the crossings interpolated between values, a bound where the data do not bound it
(docs/methods/diagnosis.md, "Intervals of time constants").
"""

from __future__ import annotations

import numpy as np
from scipy.stats import t as student_t

from compensation.effects.solver import BoundedGLS

__all__ = ["PROFILE_POINTS", "is_scale", "scale_profile"]

PROFILE_POINTS = 41


def is_scale(p) -> bool:
    """Whether parameter ``p`` is a scale (a time constant and the like): positive bounds
    spanning more than a factor of 20, where the errors depend on it far from linearly."""
    lo, hi = p.bounds
    return lo > 0 and hi > 20 * lo


def scale_profile(cmap, eff, k, theta_b, theta_r, same, r, same_bounds, rest, noise, fit, value):
    """(value, lo95, hi95) of parameter k of effect ``eff`` by its profile likelihood.

    cmap : the contact map; theta_b (p,) : the effect's parameters about which the others
    are refitted (each held value replaces entry k); theta_r (p,) : the parameters the
    residual ``r`` (n,) mm was taken at (the signature is the change from them); same :
    indices of the effect's other fitted parameters, same_bounds = (lo, hi) of their
    increments; rest = (X (n, q) columns, lo, hi) of the other fitted parameters; noise :
    the noise model; fit = (s2, dof, m) the residual variance (whitened), its degrees of
    freedom and the effect's fitted parameters (the simultaneous quantile); value : the
    estimate.
    """
    X_rest, lo_rest, hi_rest = rest
    s2, dof, m = fit
    lo_p, hi_p = eff.params[k].bounds
    grid = np.unique(np.r_[np.geomspace(lo_p, hi_p, PROFILE_POINTS), np.clip(value, lo_p, hi_p)])
    lo = np.r_[same_bounds[0], lo_rest]
    hi = np.r_[same_bounds[1], hi_rest]
    rss = np.empty(grid.size)
    for g, t in enumerate(grid):  # a few dozen small solves, not a loop over points
        theta = np.array(theta_b, float)
        theta[k] = t
        s = cmap.signature(eff, theta, theta_r)
        X = np.hstack([cmap.columns(eff, theta)[:, same], X_rest])
        if X.shape[1]:
            rss[g] = BoundedGLS(lo, hi, noise).fit(X, r - s).rss_
        else:
            w = noise.whiten(r - s)
            rss[g] = float(w @ w)
    tq = float(student_t.ppf(1 - 0.025 / max(m, 1), max(dof, 1)))
    excess = (rss - rss.min()) / max(s2, 1e-300) - tq**2  # <= 0 inside
    inside = np.flatnonzero(excess <= 0)
    a, b = inside[0], inside[-1]
    lg = np.log(grid)

    def crossing(i_in: int, i_out: int) -> float:
        return float(np.exp(np.interp(0.0, [excess[i_in], excess[i_out]], [lg[i_in], lg[i_out]])))

    low = float(grid[0]) if a == 0 else crossing(a, a - 1)
    high = float(grid[-1]) if b == grid.size - 1 else crossing(b, b + 1)
    return (float(value), min(low, float(value)), max(high, float(value)))
