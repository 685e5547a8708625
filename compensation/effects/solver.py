"""Bounded generalised least squares: the one fitting of effect parameters (an effect's
``fit`` and the diagnosis's fits of models and candidates).

A model of observed errors y (n,) mm that is linear in some parameters beta and, optionally,
nonlinear in others theta: y ~ f(theta) + X beta, every parameter within its bounds, fitted
under a noise covariance Sigma (whitened residual Sigma^-1/2 (y - f(theta) - X beta)). The
covariance of the fitted parameters carries a weak prior: a uniform distribution over each
parameter's bounds (see ``docs/methods/diagnosis.md``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import least_squares, lsq_linear

__all__ = ["BoundedGLS", "parameter_covariance", "prior_precision"]


def prior_precision(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(k,) 12 / (hi - lo)^2: the inverse variance of a uniform prior over the bounds
    lo, hi (k,) (0 where a bound is open)."""
    width = np.asarray(hi, float) - np.asarray(lo, float)
    ok = np.isfinite(width) & (width > 0)
    return np.where(ok, 12.0 / np.where(ok, width, 1.0) ** 2, 0.0)


def parameter_covariance(Jw: np.ndarray, s2: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(k, k) covariance of k parameters fitted with whitened Jacobian Jw (n, k) and
    residual variance s2, each with the spread of a uniform prior over its bounds lo, hi
    (k,) (variance (hi - lo)^2 / 12) as a weak prior: (Jw^T Jw / s2 + Lambda)^-1. A
    direction the data do not determine keeps the prior's spread instead of none."""
    A = Jw.T @ Jw / max(s2, 1e-300) + np.diag(prior_precision(lo, hi))
    return np.linalg.pinv(0.5 * (A + A.T))


def _white(y: np.ndarray) -> np.ndarray:
    """Unit white noise: Sigma = I."""
    return y


class BoundedGLS:
    """Bounded generalised least squares, y ~ signature(theta) + J beta.

    Settings: ``lower``, ``upper`` (k,) bounds of all parameters, [theta, beta];
    ``noise``: an object whose ``whiten(a)`` applies Sigma^-1/2 along axis 0 (None: white
    unit noise); ``prior_center`` (k,): for a fit linear in all its parameters, the weak
    prior of :func:`parameter_covariance` centred there enters the solve too (a direction
    the data hardly see stays near it instead of running to a bound); ``starts``: the
    starting values (p,) of theta for a nonlinear fit (the best solution over them is
    kept); ``max_nfev``: evaluations per start (None: scipy's default).

    Learned by :meth:`fit`: ``coef_`` (k,) [theta, beta]; ``cov_`` (k, k) their covariance
    (weak uniform prior over the bounds); ``residual_`` (n,) y less the fitted model, in
    y's unit; ``jac_`` (n, k) the model's derivative at ``coef_``; ``rss_`` the whitened
    residual sum of squares; ``success_``, ``message_`` the solver's status.
    """

    def __init__(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        noise=None,
        *,
        prior_center: np.ndarray | None = None,
        starts: tuple[np.ndarray, ...] = (),
        max_nfev: int | None = None,
    ) -> None:
        self.lower = lower
        self.upper = upper
        self.noise = noise
        self.prior_center = prior_center
        self.starts = starts
        self.max_nfev = max_nfev

    def fit(
        self,
        J: np.ndarray,
        y: np.ndarray,
        signature: Callable[[np.ndarray], np.ndarray] | None = None,
        jacobian: Callable[[np.ndarray], np.ndarray] | np.ndarray | None = None,
    ) -> BoundedGLS:
        """Fit y (n,) with the linear columns J (n, q); with ``signature`` (theta (p,) ->
        (n,)) also theta, Gauss-Newton from every start, ``jacobian`` its derivative (n, p):
        a function of theta, or an array when it does not depend on theta (whitened once).
        Returns self."""
        whiten = _white if self.noise is None else self.noise.whiten
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        n = y.size
        if signature is None:
            beta, ok, msg, Jw = self._linear(J, y, lo, hi, whiten)
            theta, Jfull = np.zeros(0), J
        else:
            theta, beta, ok, msg, Jw = self._gauss_newton(J, y, signature, jacobian, whiten)
            jac_at = jacobian if not callable(jacobian) else jacobian(theta)
            Jfull = np.hstack([jac_at, J])
        resid = y - (0 if signature is None else signature(theta)) - J @ beta
        rw = whiten(resid)
        rss = float(rw @ rw)
        k = Jfull.shape[1]
        Jw = whiten(Jfull) if Jw is None else Jw
        s2 = rss / max(n - k, 1)
        self.coef_ = np.r_[theta, beta]
        self.cov_ = parameter_covariance(Jw, s2, lo, hi) if k else np.zeros((0, 0))
        self.residual_, self.jac_, self.rss_ = resid, Jfull, rss
        self.success_, self.message_ = ok, msg
        return self

    def _linear(self, J, y, lo, hi, whiten):
        """(beta, success, message, whitened J or None) of the bounded linear solve."""
        if not J.shape[1]:
            return np.zeros(0), True, "no parameters", None
        yw, Jw = whiten(y), whiten(J)
        if self.prior_center is not None:
            root = np.sqrt(prior_precision(lo, hi))
            A = np.vstack([Jw, np.diag(root)])
            res = lsq_linear(A, np.r_[yw, root * self.prior_center], bounds=(lo, hi))
        else:
            res = lsq_linear(Jw, yw, bounds=(lo, hi))
        return res.x, bool(res.success), str(res.message), Jw

    def _gauss_newton(self, J, y, signature, jacobian, whiten):
        """(theta, beta, success, message, whitened Jacobian at the solution or None) of
        the bounded Gauss-Newton fit from every start."""
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        q = J.shape[1]
        p = lo.size - q
        constant = not callable(jacobian)
        Jw0 = -whiten(np.hstack([jacobian, J])) if constant else None

        def fun(x):
            return whiten(y - signature(x[:p]) - J @ x[p:])

        def jf(x):
            return Jw0 if constant else -whiten(np.hstack([jacobian(x[:p]), J]))

        width = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
        best = None
        for s in self.starts:
            x0 = np.clip(np.r_[s, np.zeros(q)], lo, hi)
            # Strictly inside the bounds (a step of 1e-9 of the width; of 1e-9 where a
            # bound is infinite).
            x0 = np.where(x0 == lo, lo + 1e-9 * width, np.where(x0 == hi, hi - 1e-9 * width, x0))
            r = least_squares(
                fun, x0, jac=jf, bounds=(lo, hi), x_scale="jac", max_nfev=self.max_nfev
            )
            if best is None or r.cost < best.cost:
                best = r
        return (
            best.x[:p],
            best.x[p:],
            bool(best.status > 0),
            str(best.message),
            None if Jw0 is None else -Jw0,
        )
