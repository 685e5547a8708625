"""The evidence of a diagnosis: BIC, simultaneous intervals, which candidates the
measurement cannot tell apart, and the verdict in words (the reasoning behind each test is
in ``docs/methods/diagnosis.md``).

Candidates are read by attribute (:class:`compensation.diagnose.candidates.Candidate`);
confusable pairs are records {"pair", "kind", "correlation", "suggestion"[, "delta_bic"]},
kind one of "correlated", "close", "not excluded", "fits better".
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import f as f_dist
from scipy.stats import t as student_t

from compensation.diagnose.words import suggestion
from metrology.decompose import Z_CRIT  # the decomposition's one-sided threshold, alpha = 0.01

__all__ = [
    "ALONE_P",
    "CONFUSABLE",
    "EVIDENCE_BIC",
    "Z_CRIT",
    "bic",
    "confusable_pairs",
    "correlated_pairs",
    "evidence_pairs",
    "interval",
    "leaves_no_pattern",
    "posterior",
    "probable_pairs",
    "reproduce",
    "rivals",
    "verdict",
]

CONFUSABLE = 0.95  # first canonical correlation above which two candidates are confusable
_SHARE_PARTIAL = 0.5  # a candidate "partly explains" a residual it reduces this much
EVIDENCE_BIC = 2.0  # two candidates this close in BIC are not told apart by the data
# A first candidate below this posterior is named with its rivals, never alone: in the
# calibration benchmark's 90 diagnoses the top stating under 0.7 was right in 4 of 21,
# from 0.7 up in 40 of 41 (docs/performance.md, "Diagnosis calibration").
ALONE_P = 0.7
RIVALS_HOLD = 0.9  # ... the rivals named: the next by evidence until the set holds this
# The posterior's temperature: the likelihood raised to 1 / T, as if the points carried
# the information of n / T independent ones (the noise model leaves correlated error
# out). Fitted on one datum scan's acceptance pool and checked on the other's and the
# controls (tests/benchmarks/calibration.py: 2.72 and 2.93 either way, 2.64 and 2.79 with
# ten default candidates; docs/methods/diagnosis.md, "Probabilities").
EVIDENCE_TEMPERATURE = 2.8


def bic(rss_w: float, n: int, k: int) -> float:
    """BIC = n ln(RSS / n) + k ln n of a fit with whitened RSS ``rss_w`` of n points and k
    parameters."""
    return float(n * math.log(max(rss_w, 1e-300) / n) + k * math.log(n))


def interval(value, sd, dof, lo, hi, m=1):
    """(value, lo95, hi95): simultaneous over the m parameters of one effect (Bonferroni,
    t quantile 1 - 0.025 / m, ``dof`` degrees of freedom, standard deviation ``sd``),
    clipped to the bounds lo, hi: six joint offsets with 95 % each are all inside only 74 %
    of the time."""
    q = float(student_t.ppf(1 - 0.025 / max(m, 1), max(dof, 1)))
    return (float(value), float(max(value - q * sd, lo)), float(min(value + q * sd, hi)))


def posterior(delta_bics, temperature: float | None = None) -> tuple[float, np.ndarray]:
    """(the model alone's, each candidate's) posterior probability from the evidence: the
    hypotheses "nothing is missing" and "candidate k is missing" with equal priors, each's
    marginal likelihood by its BIC, tempered: exp(-BIC / (2 T)) (Schwarz for T = 1; T
    default ``EVIDENCE_TEMPERATURE``); ``delta_bics`` (K,) are the candidates' BIC less the
    model's. Over these hypotheses only: an effect outside the library takes no
    probability of its own (the verdict says "not explained" then)."""
    T = EVIDENCE_TEMPERATURE if temperature is None else float(temperature)
    d = np.r_[0.0, np.asarray(delta_bics, float)]
    w = np.exp(-0.5 * (d - d.min()) / T)
    p = w / w.sum()
    return float(p[0]), p[1:]


def reproduce(A: np.ndarray, s: np.ndarray) -> float:
    """Correlation (0..1) of the signature s (n,) with its best reproduction in the span of
    A (n, p): |P_A s| / |s|."""
    if not np.any(s) or not np.any(A):
        return 0.0
    q, r = np.linalg.qr(A)
    keep = np.abs(np.diag(r)) > 1e-9 * np.abs(np.diag(r)).max()
    q = q[:, keep]
    return float(np.linalg.norm(q.T @ s) / np.linalg.norm(s))


def leaves_no_pattern(c) -> bool:
    """Whether candidate ``c`` leaves neither a spatial pattern nor a datum-frame offset
    (both below ``Z_CRIT`` after its fit)."""
    return c.z_after < Z_CRIT and c.offset_z_after < Z_CRIT


def confusable_pairs(ranked, sigs, fitted_sigs, Xf, noise, n) -> list[dict]:
    """The pairs of the ranked candidates (best first) the measurement cannot tell apart:
    correlated signatures (:func:`correlated_pairs`), then pairs close by the evidence
    (:func:`evidence_pairs`). ``sigs`` {name: (n, p) signature columns}, ``fitted_sigs``
    {name: (n,) fitted signature}, Xf (n, q) the model's free columns, mm."""
    if not sigs:
        return []
    confusable = correlated_pairs(ranked, sigs, fitted_sigs, Xf, noise, n)
    return confusable + evidence_pairs(ranked, n, confusable)


def correlated_pairs(ranked, sigs, fitted_sigs, Xf, noise, n) -> list[dict]:
    """Pairs each of whose subspaces of signatures reproduces the other's fitted signature
    (whitened, the model's free parameters projected out) to ``CONFUSABLE``."""
    Wf = noise.whiten(Xf) if Xf.size else np.zeros((n, 0))
    Qf = np.linalg.qr(Wf)[0] if Wf.size else np.zeros((n, 0))

    def proj(A):
        A = noise.whiten(A)
        return A - Qf @ (Qf.T @ A)

    P = {k: proj(v) for k, v in sigs.items()}
    fits = {k: proj(v[:, None])[:, 0] for k, v in fitted_sigs.items()}
    keys = [c.name for c in ranked]
    out = []
    for a_i, a in enumerate(keys):
        for b in keys[a_i + 1 :]:
            rho = min(reproduce(P[b], fits[a]), reproduce(P[a], fits[b]))
            if rho >= CONFUSABLE:
                out.append(
                    {
                        "pair": (a, b),
                        "kind": "correlated",
                        "correlation": rho,
                        "suggestion": suggestion(a, b),
                    }
                )
    return out


def probable_pairs(ranked, confusable, most: int = 4) -> list[dict]:
    """Pairs of the first candidate, when its posterior is below ``ALONE_P``, and the next
    by evidence (kind "probable"), until with those already named beside it they hold
    ``RIVALS_HOLD`` of the posterior, at most ``most``; pairs in ``confusable`` are left
    out. The evidence does not separate them; a verdict must not name the first alone."""
    if not ranked or not ranked[0].probability < ALONE_P:
        return []
    best = ranked[0]
    named = {n for p in confusable if best.name in p["pair"] for n in p["pair"]} - {best.name}
    return [
        {
            "pair": (best.name, c.name),
            "kind": "probable",
            "correlation": None,
            "delta_bic": c.bic - best.bic,
            "probabilities": (best.probability, c.probability),
            "suggestion": suggestion(best.name, c.name),
        }
        for c in rivals(ranked, named, RIVALS_HOLD, most)
    ]


def rivals(ranked, named, hold: float, most: int) -> list:
    """The candidates after the first of ``ranked`` (best first), by evidence and not in
    ``named`` (names), taken until with the first and those named they hold ``hold`` of
    the posterior probability, at most ``most``."""
    held = ranked[0].probability + sum(c.probability for c in ranked if c.name in named)
    out = []
    for c in ranked[1:]:
        if held >= hold or len(out) >= most:
            break
        if c.name not in named:
            out.append(c)
            held += c.probability
    return out


def evidence_pairs(ranked, n, confusable) -> list[dict]:
    """Pairs of the best candidate and another, both leaving no pattern, whose BIC are
    within ``EVIDENCE_BIC`` (kind "close": not even positive evidence, Kass & Raftery) or
    where the other has more parameters and fits no better by the F test at 5 % (kind "not
    excluded") or significantly better (kind "fits better": BIC and the F test disagree);
    pairs already in ``confusable`` are left out."""
    best = ranked[0] if ranked else None
    out = []
    for c in ranked[1:] if best is not None and leaves_no_pattern(best) else ():
        pair = (best.name, c.name)
        extra = c.n_params - best.n_params
        dof_c = max(n - c.n_params, 1)
        f = (
            (best.whitened_rss - c.whitened_rss) / extra / (c.whitened_rss / dof_c)
            if extra > 0
            else math.inf
        )
        close = c.bic - best.bic < EVIDENCE_BIC
        crit = float(f_dist.ppf(0.95, extra, dof_c)) if extra > 0 else math.inf
        no_better = extra > 0 and f < crit
        # More parameters and a significantly better fit, though BIC prefers the first:
        # the two criteria disagree, and the data exclude neither.
        better = extra > 0 and math.isfinite(f) and f >= crit
        if (
            leaves_no_pattern(c)
            and (close or no_better or better)
            and not any(set(p["pair"]) == set(pair) for p in confusable)
        ):
            kind = "close" if close else "not excluded" if no_better else "fits better"
            out.append(
                {
                    "pair": pair,
                    "kind": kind,
                    "correlation": None,
                    "delta_bic": c.bic - best.bic,
                    "suggestion": suggestion(*pair),
                }
            )
    return out


def verdict(systematic, ranked, rss0, noise, n, confusable, z0, off0):
    """(verdict in words, proposed candidate name or None, explained) of a diagnosis:
    whether a systematic residual is left (``systematic``, Moran Z ``z0``, frame offset z
    ``off0``), and the first ranked candidate with negative delta BIC that leaves no
    pattern (explained) or takes at least ``_SHARE_PARTIAL`` of the residual's excess over
    the point noise with the pattern halfway down (partly explained). ``rss0``: the
    residual's sum of squares, mm^2."""
    if not systematic:
        return (
            "no systematic residual: the model explains the measurement down to its "
            f"non-repeatable floor (Moran Z {z0:.2f} < {Z_CRIT}, mean offset {off0:.2f} "
            "standard errors); nothing to add",
            None,
            False,
        )
    # What a correct model would leave: the floor's share of the residual's sum of squares.
    excess = max(rss0 - n * noise.point_sigma**2, 1e-300)
    for c in ranked:
        if c.delta_bic >= 0:
            break
        if leaves_no_pattern(c):
            return _explained(c, confusable), c.name, True
        gain = rss0 * c.share / excess
        halfway = c.z_after - Z_CRIT <= 0.5 * (z0 - Z_CRIT) or c.z_after < Z_CRIT
        if gain >= _SHARE_PARTIAL and halfway:
            return (
                f"partly explained by {c.name}{_beside(c, confusable)}: {c.explanation}; "
                "a systematic residual "
                f"remains (Moran Z {c.z_after:.2f} after it): add {c.name} and diagnose "
                "again",
                c.name,
                False,
            )
        break
    return (
        "systematic residual not explained by any candidate effect (Moran Z "
        f"{z0:.2f} >= {Z_CRIT} or mean offset {off0:.2f}); see the residual map",
        None,
        False,
    )


def _beside(c, confusable) -> str:
    """The words after candidate ``c``'s name in a verdict: the candidates named beside
    it, by how (confusable, not excluded, fitting better, not separated by the evidence)."""

    def named(kinds):
        pairs = [p["pair"] for p in confusable if c.name in p["pair"] and p["kind"] in kinds]
        return [b if a == c.name else a for a, b in pairs]

    alike, open_ = named(("correlated", "close")), named(("not excluded",))
    better, rivals = named(("fits better",)), named(("probable",))
    note = (" (confusable with " + ", ".join(alike) + ")") if alike else ""
    note += (
        f" (not excluded, fitting as well with more parameters: {', '.join(open_)})"
        if open_
        else ""
    )
    note += (
        f" (not excluded, fitting better with more parameters: {', '.join(better)})"
        if better
        else ""
    )
    if rivals:
        note += (
            f" (probability {c.probability:.2f}; not separated by the evidence from "
            + ", ".join(rivals)
            + ")"
        )
    return note


def _explained(c, confusable) -> str:
    """The verdict naming candidate ``c`` as the missing effect, with the candidates named
    beside it (:func:`_beside`)."""
    note = _beside(c, confusable)
    return (
        f"missing effect: {c.name}{note}: {c.explanation}; adding it leaves RMS "
        f"{c.rms_after * 1000:.1f} um and Moran Z {c.z_after:.2f} (< {Z_CRIT})"
    )
