"""The candidate effects a model lacks: each fitted jointly with the model's "fit"
parameters through the contact map, ranked by BIC, the best checked by full simulation
(units mm, s, rad, N; part frame).

Every fit is :class:`compensation.effects.solver.BoundedGLS` under the diagnosis's noise
model: first the first-order (linear) bounded solve, then, for an effect not linear in its
parameters, bounded Gauss-Newton on the contact map's exact signature from that solution and
from seeded starts for the parameters the first order cannot see.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import numpy as np

from compensation.diagnose.evidence import bic, interval
from compensation.diagnose.profile import is_scale, scale_profile
from compensation.diagnose.words import explain
from compensation.effects.solver import BoundedGLS
from compensation.model import NON_REPEATABLE

__all__ = [
    "CHECK_BIC",
    "CHECK_FROM_FIT",
    "CHECK_TOP",
    "GN_MAX_NFEV",
    "VARIANT_ROUNDS",
    "Candidate",
    "candidate_names",
    "check_best",
    "checked",
    "fit_candidate",
    "rank_candidates",
]

CHECK_TOP = 3  # candidates refitted by full simulation at most
CHECK_BIC = 10.0  # ... when their linearised BIC is this close to the best one's
GN_MAX_NFEV = 30  # residual evaluations per Gauss-Newton start on the contact map
# The full-simulation check of a candidate not linear in its parameters also refits from
# the contact map's fit (docs/methods/diagnosis.md, "Where a refit starts").
CHECK_FROM_FIT = True
# Rounds of a variant scan (``Effect.variants``, then ``variants_near`` about the best):
# the grid, then finer about its best until whole orders are reached.
VARIANT_ROUNDS = 4


@dataclass(frozen=True, eq=False)
class Candidate:
    """One candidate effect fitted to the residual.

    name : the effect's class name; explanation : the fit in words; params : {name:
    (value, lo95, hi95)} in ``units`` {name: unit}, 95 % simultaneous over the effect's
    parameters; bic, delta_bic : BIC of the fit and its difference to the model's (< 0:
    better); whitened_rss, n_params : of the fit (with the model's free parameters);
    rms_after, rms_in_frame_after : residual RMS after it, mm (the second less the datum
    frame's estimated error); z_after, offset_z_after : Moran Z and the datum-frame offset
    z after it; share : the share of the residual's sum of squares it explains; converged :
    the solver's status; checked : refitted by full simulation; contact_fit : {name:
    value} of the fit on the contact map (before any such check): where a refit with the
    effect added starts; probability : its posterior probability among the model alone
    and the ranked candidates (:func:`compensation.diagnose.evidence.posterior`);
    settings : the constructor settings of the variant fitted (``Effect.variants``; empty
    for an effect without), which the model gets when it is added; covariance : (p, p)
    rows of the effect's parameters' covariance from the fit on the contact map (the
    model's free parameters marginalised, each parameter with the spread of a uniform
    prior over its bounds as a weak prior: ``parameter_covariance``), in the order of
    ``params``.
    """

    name: str
    explanation: str
    params: dict
    units: dict
    bic: float
    delta_bic: float
    whitened_rss: float
    n_params: int
    rms_after: float
    rms_in_frame_after: float
    z_after: float
    offset_z_after: float
    share: float
    converged: bool
    checked: bool
    contact_fit: dict
    probability: float = float("nan")
    settings: dict = field(default_factory=dict)
    covariance: tuple = ()

    def as_dict(self) -> dict:
        """The fields as a dict, in their order (the JSON record)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def start_values(self) -> dict[tuple[str, str], float]:
        """{(effect, param): value} of the fit on the contact map: where a refit with the
        effect added starts (``diagnose(..., start=)``), so that a time constant is refined
        from where that fit put it rather than from its default."""
        return {(self.name, k): float(v) for k, v in self.contact_fit.items()}


def candidate_names(model, candidates=None) -> list[str]:
    """The effects to try: ``candidates`` less the model's own (ValueError for a name the
    model's registry does not know), by default every repeatable effect it lacks that is a
    default candidate (``Effect.default_candidate``)."""
    names = [c.__name__ for c in model.registry]
    if candidates is None:
        pool = [c.__name__ for c in model.registry if getattr(c, "default_candidate", True)]
        return [c for c in pool if c not in model.effects and c not in NON_REPEATABLE]
    for c in candidates:
        if c not in names:
            raise ValueError(f"unknown candidate {c!r}; known: {', '.join(names)}")
    return [c for c in candidates if c not in model.effects]


def fit_candidate(cls, cmap, y, Xf, lo_f, hi_f, noise, rng, settings=None):
    """(effect at its defaults, fitted :class:`BoundedGLS`) of effect class ``cls`` (with
    constructor ``settings``) fitted to the residual y (n,) mm jointly with the model's
    free columns Xf (n, q) (increments within lo_f, hi_f (q,)): ``coef_`` = [the effect's
    parameters, the increments]."""
    eff = cls(**(settings or {}))
    ref = eff.theta
    lo_c, hi_c = eff.bounds
    lower, upper = np.r_[lo_c, lo_f], np.r_[hi_c, hi_f]
    X = cmap.columns(eff, ref)
    # First order: one bounded solve (the optimum for a linear effect, a start otherwise).
    th0 = BoundedGLS(lower, upper, noise).fit(np.hstack([X, Xf]), y + X @ ref).coef_[: ref.size]

    def first_order(th):
        return X @ (th - ref)

    def gls(starts):
        return BoundedGLS(lower, upper, noise, starts=starts, max_nfev=GN_MAX_NFEV)

    if cls.linear:
        return eff, gls((th0,)).fit(Xf, y, first_order, X)

    def sig(th):
        return cmap.signature(eff, th, ref)

    blind = ~np.any(np.abs(X) > 1e-12 * max(np.abs(X).max(), 1e-300), axis=0)
    s_lin = first_order(th0)
    if not blind.any() and np.linalg.norm(sig(th0) - s_lin) <= 0.05 * np.linalg.norm(s_lin):
        # First order is within 5 % at the fit: the linear solution stands.
        return eff, gls((th0,)).fit(Xf, y, first_order, X)
    starts = (th0, *_blind_starts(cls, th0, blind, rng))
    return eff, gls(starts).fit(Xf, y, sig, lambda th: cmap.columns(eff, th))


def _blind_starts(cls, th0, blind, rng) -> list[np.ndarray]:
    """Starts for the parameters the first-order fit cannot see (``blind``, e.g. a time
    constant when the drift is zero): 4 seeded draws over their bounds, log-uniform over
    decades; none when no parameter is blind."""
    starts = []
    for _ in range(4 if blind.any() else 0):
        s = th0.copy()
        for i, p in enumerate(cls.params):
            a, b = p.bounds
            if blind[i] and a > 0 and b / a > 100:
                s[i] = math.exp(rng.uniform(math.log(a), math.log(b)))
            elif blind[i]:
                s[i] = rng.uniform(a, b)
        starts.append(s)
    return starts


def best_variant(cls, cmap, y, free, noise, rng, ctx, rounds: int = VARIANT_ROUNDS):
    """(effect, fit, settings, variants tried) of the best fit (least whitened sum of
    squares) of effect class ``cls`` over its settings worth trying on the program of
    ``ctx`` (``cls.variants``; then up to ``rounds - 1`` finer scans about the best,
    ``cls.variants_near``), as :func:`fit_candidate`; None for the first three when no
    setting is worth trying. Without ``ctx``: the defaults alone."""
    Xf, lo_f, hi_f = free
    options = cls.variants(ctx) if ctx is not None else [{}]
    tried = []  # (whitened sum of squares, order tried, effect, fit, settings)
    while options and rounds > 0:
        for st in options:
            eff, fit = fit_candidate(cls, cmap, y, Xf, lo_f, hi_f, noise, rng, st)
            tried.append((fit.rss_, len(tried), eff, fit, st))
        tried.sort(key=lambda t: t[:2])
        rounds -= 1
        options = cls.variants_near(ctx, [t[4] for t in tried]) if rounds > 0 else []
    if not tried:
        return None, None, None, 0
    _, _, eff, fit, st = tried[0]
    return eff, fit, st, len(tried)


def _words(name, cls, params, settings) -> str:
    """The fitted candidate in words (:func:`explain`), its settings after it."""
    words = explain(name, cls, {k: v[0] for k, v in params.items()})
    if settings:
        words += " (" + ", ".join(f"{k} {v}" for k, v in settings.items()) + ")"
    return words


def rank_candidates(names, model, cmap, resid, free, noise, tests, say, ctx=None):
    """(candidates best BIC first, {name: (n, p) signature columns}, {name: (n,) fitted
    signature}) of the effects ``names`` fitted to the model's residual ``resid`` (n,) mm.
    ``free`` = (Xf (n, q), lo_f, hi_f (q,)): the model's free columns and their increments'
    bounds; ``tests`` = (the spatial test ``(resid, X) -> Moran Z``
    (:func:`compensation.diagnose.core.spatial_test`), the model's BIC, its residual sum
    of squares mm^2); ``ctx``: the first run's execution context, where an effect with
    settings (``Effect.variants``) finds those worth trying. Such an effect is its best
    variant, its BIC raised by 2 ln K for the K tried (the prior split over them; an
    effect none of whose settings is worth trying on the program is left out)."""
    Xf, lo_f, hi_f = free
    spatial, bic0, rss0 = tests
    n, q = resid.size, Xf.shape[1]
    ranked, sigs, fitted_sigs = [], {}, {}
    rng = np.random.default_rng(0)
    for name in names:
        say(f"candidate {name}")
        cls = model.effect_class(name)
        eff, fit, settings, tried = best_variant(cls, cmap, resid, free, noise, rng, ctx)
        if eff is None:
            continue
        pc = len(cls.params)
        theta = fit.coef_[:pc]
        dof = n - pc - q
        params = {
            p.name: interval(theta[i], math.sqrt(max(fit.cov_[i, i], 0)), dof, *p.bounds, pc)
            for i, p in enumerate(cls.params)
        }
        for i, p in enumerate(cls.params):
            if is_scale(p) and not cls.linear:
                others = [j for j in range(pc) if j != i]
                lo_c, hi_c = eff.bounds
                params[p.name] = scale_profile(
                    cmap,
                    eff,
                    i,
                    theta,
                    eff.theta,
                    others,
                    resid,
                    (lo_c[others] - theta[others], hi_c[others] - theta[others]),
                    (Xf, lo_f, hi_f),
                    noise,
                    (fit.rss_ / max(dof, 1), dof, pc),
                    float(theta[i]),
                )
        rss = float(fit.residual_ @ fit.residual_)
        sigs[name] = fit.jac_[:, :pc]
        fitted_sigs[name] = fit.jac_[:, :pc] @ (theta - eff.theta)
        b = bic(fit.rss_, n, pc + q) + 2 * math.log(tried)
        ranked.append(
            Candidate(
                name=name,
                explanation=_words(name, cls, params, settings),
                params=params,
                units={p.name: p.unit for p in cls.params},
                bic=b,
                delta_bic=b - bic0,
                whitened_rss=fit.rss_,
                n_params=pc + q,
                rms_after=float(np.sqrt(rss / n)),
                rms_in_frame_after=noise.rms_in_frame(fit.residual_),
                z_after=spatial(fit.residual_, fit.jac_),
                offset_z_after=noise.frame_z(fit.residual_),
                share=float(max(0.0, 1 - rss / rss0)) if rss0 > 0 else 0.0,
                converged=fit.success_,
                checked=False,
                contact_fit={p.name: float(theta[i]) for i, p in enumerate(cls.params)},
                settings=dict(settings),
                covariance=tuple(tuple(map(float, row)) for row in fit.cov_[:pc, :pc]),
            )
        )
    ranked.sort(key=lambda c: c.bic)
    return ranked, sigs, fitted_sigs


def check_best(ranked, rediagnose: Callable, model, noise, rss0, say) -> list[Candidate]:
    """The ranked candidates with the best (those within ``CHECK_BIC`` of the best, at most
    ``CHECK_TOP``) refitted through the full simulation (:func:`checked`), ranked again by
    BIC. ``rediagnose(model, start)`` diagnoses a model on the same measurement without
    candidates, its refit starting from ``start`` (None: the effects' defaults); ``rss0``
    is the model's residual sum of squares, mm^2. A candidate not linear in its
    parameters is refitted from its defaults and from its fit on the contact map
    (:meth:`Candidate.start_values`), the better kept (``CHECK_FROM_FIT``;
    docs/methods/diagnosis.md, "Where a refit starts")."""
    ranked = list(ranked)
    close = [c for c in ranked[:CHECK_TOP] if c.bic - ranked[0].bic < CHECK_BIC]
    for idx, top in enumerate(close):
        say(f"check {top.name} by full simulation")
        with_it = model.with_effect(top.name, settings=top.settings)
        inner = rediagnose(with_it, None)
        if CHECK_FROM_FIT and not model.effect_class(top.name).linear:
            # From the contact map's fit too: from its defaults a time constant has nothing
            # to act on. The better of the two refits by the full simulation's residual.
            other = rediagnose(with_it, top.start_values())
            w_in, w_other = noise.whiten(inner.residual), noise.whiten(other.residual)
            if float(w_other @ w_other) < float(w_in @ w_in):
                inner = other
        ranked[idx] = checked(top, inner, model.effect_class(top.name), noise, rss0)
    ranked.sort(key=lambda c: c.bic)
    return ranked


def checked(top: Candidate, inner, cls, noise, rss0) -> Candidate:
    """Candidate ``top`` as refitted with the full simulation: ``inner`` is the diagnosis
    of the model with it added, its parameters "fit" (Gauss-Newton on full
    re-simulations)."""
    pre = f"{top.name}."
    params = {k[len(pre) :]: v for k, v in inner.fitted.items() if k.startswith(pre)}
    rss = float(inner.residual @ inner.residual)
    rw = noise.whiten(inner.residual)
    n = rw.size
    b = bic(float(rw @ rw), n, len(inner.fitted))
    return replace(
        top,
        params=params,
        explanation=_words(top.name, cls, params, top.settings),
        bic=b,
        delta_bic=b - (top.bic - top.delta_bic),
        whitened_rss=float(rw @ rw),
        n_params=len(inner.fitted),
        rms_after=inner.rms,
        rms_in_frame_after=inner.rms_in_frame,
        z_after=inner.moran_z,
        offset_z_after=inner.offset_z,
        share=float(max(0.0, 1 - rss / rss0)) if rss0 > 0 else 0.0,
        checked=True,
    )
