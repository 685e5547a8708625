"""Split aligned surface errors into a systematic B-spline field and random residuals.

After alignment every measured point has foot-point parameters (u, v) on the design surface
and a signed error e (mm, positive = undercut). The flank-milling paper's decomposition:
1. Fit a bicubic B-spline field e(u, v) with (m + 4) x (n + 4) coefficients (m, n uniform
   interior knots in u and v) to the errors by least squares, starting from m = n = 0 (one
   bicubic Bezier patch, 16 coefficients).
2. Test the residuals for spatial autocorrelation with Moran's I (:mod:`metrology.moran`).
   While |Z| >= z_crit (2.33 in the paper, its alpha = 0.01; as a two-sided test its size is
   about 0.02) the field is refined and refitted.
3. Remove the bias: the residuals' mean goes into the field (a B-spline basis sums to one,
   so adding a constant to every coefficient adds it to the field), and the random part has
   zero mean. (Least squares on that basis already leaves a zero mean up to rounding; the
   step states the paper's rule and guards it.)

The test that decides is the residual-corrected one by default: the plain test
(randomisation, E[I] = -1/(n-1)) ignores the fitted coefficients, its Z sits about 1.2 too
low after one patch, and on white noise over the paper's 175 points it rejects 11.8 % of
the time against the corrected test's 2.4 % (nominal 2 %). Both are recorded at every step.

Knots: the interior knots are spaced uniformly over the measured parameter range
[min u, max u] (likewise v), not over the whole domain: a tracker keeps a ball radius from
the edges, so the data never reach them, and domain-wide knots would leave the outer spans
empty after a few refinements. The end spans reach out to the domain's edges, so the field
is defined on the whole domain (the end patches' polynomials continued beyond the data).
With m = n = 0 both choices are the same single Bezier patch.

Refinement rule (``growth``): "both" (default) adds one knot in u and one in v per step,
(m, n) -> (m + 1, n + 1), keeping the paper's symmetric (m + 4) x (n + 4) net; "alternate"
adds one knot per step, u first, then v, then u, ... A direction stops growing (is frozen)
when one more knot would leave its one-dimensional basis at the data's parameters rank
deficient (the Schoenberg-Whitney condition fails: too few distinct parameter values, e.g.
7 rows of points in v carry at most 7 coefficients); the other direction goes on. The field
never takes more than half the points' worth of coefficients ((m + 4)(n + 4) <= N / 2) so
that the residuals keep as many degrees of freedom. Stops: "converged" (the test passes),
"negative_autocorrelation" (the two-sided test rejects with Z <= -z_crit: residuals that
alternate in sign are not a smooth field a finer net could absorb, and refining would only
fit noise; ``alternative="greater"`` tests the positive side only), "resolved" (the test
rejects, but Moran's I - E[I], about the share of the residual variance that neighbours
share, is below ``min_moran`` = 0.05: the structure is detectable but small, and a finer
field would chase it down to the scale of the neighbours), "max_patches" (the next field
would have more than ``max_patches`` = (m + 1)(n + 1) patches), "data_limit" (no direction
can grow). "resolved" is what bounds the field on a dense scan of a real cut: Z grows with
sqrt(N) at a fixed I, so at 1e5 points 4 um of fine structure under 16 um of noise
rejects (Z 21 to 3.5) from one patch to 33 x 33, each refinement removing under 1 % of the
variance (docs/methods/decomposition.md). A significant rejection at the paper's 175 points
needs I above about 0.12, so there the rule never acts.

Memory: about ``BYTES_PER_POINT`` a point plus the (p, p) products of p coefficients,
checked with :func:`cam.limits.check_size` before every fit.

Least squares uses the orthonormal factor of the design (:func:`metrology.moran.design_factor`);
when the tensor-product design is rank deficient although both directions are not (scattered
points leaving a patch empty), the minimum-norm solution is taken (the limit of a vanishing
ridge, so no ridge parameter to choose and M stays an exact projector), and the step's
``rank`` and the result's message say so.

Units: errors and fields in mm; (u, v) the design surface's parameters; point coordinates
for the weights in mm in one frame (or (u, v) themselves when none are given).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp

from cam.arrays import set_readonly
from cam.bspline import basis_matrix, check_tensor_knots, knot_domain, rowwise_kron
from cam.limits import check_size
from metrology.moran import (
    RCOND,
    MoranResult,
    SpatialWeights,
    design_factor,
    inverse_distance_weights,
    moran,
    moran_residuals,
)

__all__ = [
    "BYTES_PER_POINT",
    "DEGREE",
    "MIN_MORAN",
    "Z_CRIT",
    "Decomposition",
    "DecompositionStep",
    "ErrorField",
    "check_memory",
    "decompose",
    "field_design",
    "refit",
    "uniform_knots",
]

DEGREE = 3  # bicubic
Z_CRIT = 2.33  # the paper's |Z| threshold (one-sided normal quantile at alpha = 0.01)
_ORDER = DEGREE + 1
MIN_MORAN = 0.05  # least I - E[I] of the residuals worth refining for
# Per point during a fit: the csr design (16 entries), its blocks times the weights, the
# residuals and the reordered copies (1.7 GB peak RSS for the 32-neighbour weights and five
# fits of a 1e6-point cut, rounded up).
BYTES_PER_POINT = 2048


def uniform_knots(
    interior: int, lo: float = 0.0, hi: float = 1.0, inner: tuple[float, float] | None = None
) -> np.ndarray:
    """Clamped cubic knot vector on [lo, hi] with ``interior`` knots spaced uniformly over
    ``inner`` = (a, b) (default (lo, hi)), at a + k (b - a) / (interior + 1), k = 1..interior:
    (interior + 8,), for interior + 4 coefficients and interior + 1 spans."""
    a, b = (lo, hi) if inner is None else inner
    inside = np.linspace(a, b, interior + 2)[1:-1]
    return np.concatenate([np.full(_ORDER, lo), inside, np.full(_ORDER, hi)])


def field_design(
    u: np.ndarray, v: np.ndarray, knots_u: np.ndarray, knots_v: np.ndarray
) -> sp.csr_array:
    """Bicubic tensor-product design matrix (N, (m + 4)(n + 4)), csr with 16 entries a row.

    u, v : (N,) parameters inside the knot ranges; column i (n + 4) + j is N_i(u) M_j(v).
    """
    Bu = basis_matrix(u, knots_u, DEGREE)
    Bv = basis_matrix(v, knots_v, DEGREE)
    return rowwise_kron(Bu, Bv, _ORDER, _ORDER)


@dataclass(frozen=True, eq=False)
class ErrorField:
    """Bicubic B-spline scalar field e(u, v) = sum_ij N_i(u) M_j(v) c_ij, mm.

    knots_u : (m + 8,) clamped cubic knots; knots_v : (n + 8,);
    coefficients : (m + 4, n + 4) mm, index [i, j] for N_i(u) M_j(v).
    """

    knots_u: np.ndarray
    knots_v: np.ndarray
    coefficients: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=float)
        if c.ndim != 2:
            raise ValueError(f"coefficients must be an (m + 4, n + 4) grid, got {c.shape}")
        check_tensor_knots(self.knots_u, self.knots_v, DEGREE, DEGREE, c.shape)
        if not np.all(np.isfinite(c)):
            raise ValueError("coefficients contain NaN or infinity")
        set_readonly(self, knots_u=self.knots_u, knots_v=self.knots_v, coefficients=c)

    @property
    def domain(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return knot_domain(self.knots_u, self.knots_v)

    @property
    def interior_knots(self) -> tuple[int, int]:
        """(m, n): interior knots in u and v."""
        return self.coefficients.shape[0] - _ORDER, self.coefficients.shape[1] - _ORDER

    @property
    def patches(self) -> int:
        """Bicubic patches (m + 1)(n + 1)."""
        m, n = self.interior_knots
        return (m + 1) * (n + 1)

    def design_matrix(self, u: np.ndarray, v: np.ndarray) -> sp.csr_array:
        """(N, (m + 4)(n + 4)) basis at u, v : (N,) inside the domain."""
        u, v = _params(u, v, self.domain)
        return field_design(u, v, self.knots_u, self.knots_v)

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Field values (mm) at u, v (broadcast together) -> their broadcast shape."""
        shape = np.broadcast_shapes(np.shape(u), np.shape(v))
        return (self.design_matrix(u, v) @ self.coefficients.ravel()).reshape(shape)

    def shifted(self, offset: float) -> ErrorField:
        """The field plus a constant offset (mm)."""
        return ErrorField(self.knots_u, self.knots_v, self.coefficients + offset)


@dataclass(frozen=True)
class DecompositionStep:
    """One fit of the refinement sequence.

    interior_knots : (m, n); coefficients : (m + 4)(n + 4); rank : of the design (less than
    coefficients: minimum-norm fit); rms : residual RMS, mm; corrected : residual-corrected
    Moran test; plain : plain (randomisation) test; rejected : the deciding test's |Z| >= z_crit.
    """

    interior_knots: tuple[int, int]
    coefficients: int
    rank: int
    rms: float
    corrected: MoranResult
    plain: MoranResult
    rejected: bool


@dataclass(frozen=True, eq=False)
class Decomposition:
    """Systematic/random split of N surface errors.

    field : the systematic field (bias included), evaluable at any (u, v) of its domain;
    systematic : (N,) the field at the points, mm; random : (N,) errors minus systematic,
    zero mean, mm; interior_knots : (m, n) of the field; bias : the residual mean moved into
    the field, mm; sigma : sqrt(sum random^2 / (N - rank)), mm; history : every fit, first
    (m = n = 0, or the ``start`` of :func:`decompose`) to last; test : "residual" or
    "randomisation", the one that decided; z_crit, alternative : its threshold and side;
    growth : the refinement rule; status : "converged", "negative_autocorrelation",
    "resolved", "max_patches" or "data_limit"; message : why;
    leverage : (N,) the final fit's hat diagonal (near 1 where a point alone sets the field,
    e.g. one point in an end span).
    """

    field: ErrorField
    systematic: np.ndarray
    random: np.ndarray
    interior_knots: tuple[int, int]
    bias: float
    sigma: float
    history: tuple[DecompositionStep, ...]
    test: str
    z_crit: float
    alternative: str
    growth: str
    status: str
    message: str
    leverage: np.ndarray | None = None

    @property
    def patches(self) -> int:
        m, n = self.interior_knots
        return (m + 1) * (n + 1)

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    @property
    def final(self) -> DecompositionStep:
        return self.history[-1]

    def summary(self) -> dict:
        """JSON-ready figures (no arrays): knots, patches, status, sigma, bias, Z history."""
        return {
            "interior_knots": list(self.interior_knots),
            "patches": self.patches,
            "status": self.status,
            "message": self.message,
            "test": self.test,
            "z_crit": self.z_crit,
            "alternative": self.alternative,
            "growth": self.growth,
            "sigma_mm": self.sigma,
            "bias_mm": self.bias,
            "history": [
                {
                    "interior_knots": list(s.interior_knots),
                    "coefficients": s.coefficients,
                    "rank": s.rank,
                    "rms_mm": s.rms,
                    "rejected": s.rejected,
                    "corrected": asdict(s.corrected),
                    "plain": asdict(s.plain),
                }
                for s in self.history
            ],
        }


def _params(u, v, domain) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
    (u0, u1), (v0, v1) = domain
    bad = ~np.isfinite(u) | ~np.isfinite(v) | (u < u0) | (u > u1) | (v < v0) | (v > v1)
    if np.any(bad):
        raise ValueError(f"parameters must be finite and lie in [{u0}, {u1}] x [{v0}, {v1}]")
    return u.ravel(), v.ravel()


_RANK_SAMPLE = 4096


def _full_rank_1d(x: np.ndarray, knots: np.ndarray) -> bool:
    """Whether the cubic basis on ``knots`` has full column rank at the parameters x : (N,).

    On many points a strided sample decides first: rows only add to B^T B, and its largest
    eigenvalue is at most its trace, at most N (a basis row sums to 1), so a sample whose
    smallest eigenvalue exceeds RCOND N passes the test on all points too."""
    if x.size > 2 * _RANK_SAMPLE:
        B = basis_matrix(x[:: x.size // _RANK_SAMPLE], knots, DEGREE)
        if np.linalg.eigvalsh((B.T @ B).toarray())[0] > RCOND * x.size:
            return True
    B = basis_matrix(x, knots, DEGREE)
    lam = np.linalg.eigvalsh((B.T @ B).toarray())
    return bool(lam[0] > RCOND * lam[-1])


def _rejects(z: float, z_crit: float, alternative: str) -> bool:
    return bool(z >= z_crit if alternative == "greater" else abs(z) >= z_crit)


def _fit(u, v, e, knots_u, knots_v, weights, test, z_crit, alternative):
    """Least-squares field on the given knots and both tests on its residuals; u, v, e (N,)
    in the order of ``weights``."""
    f = design_factor(field_design(u, v, knots_u, knots_v))
    c = f.coefficients(e)
    r = e - f.design @ c
    corrected = moran_residuals(r, weights, f)
    plain = moran(r, weights)
    decide = corrected if test == "residual" else plain
    field = ErrorField(knots_u, knots_v, c.reshape(knots_u.size - _ORDER, knots_v.size - _ORDER))
    step = DecompositionStep(
        field.interior_knots,
        f.design.shape[1],
        f.rank,
        float(np.sqrt(np.mean(r**2))),
        corrected,
        plain,
        _rejects(decide.z, z_crit, alternative),
    )
    return step, field, r, f


def _grow(m, n, refinements, growth, can_u, can_v) -> tuple[int, int] | None:
    """The next (m, n) by the refinement rule, or None when no direction can grow."""
    if growth == "both":
        nxt = (m + can_u, n + can_v)
    else:
        first_u = refinements % 2 == 0
        if (first_u and can_u) or not can_v:
            nxt = (m + can_u, n)
        else:
            nxt = (m, n + 1)
    return None if nxt == (m, n) else nxt


def _next_field(u, v, m, n, knots, frozen, refinements, growth, max_patches):
    """Where to refine after a rejection: ((m', n'), None, "") or (None, status, why).

    ``frozen`` maps "u"/"v" to why that direction no longer grows (updated here)."""
    for d, x, t in (("u", u, knots(m + 1, 0)[0]), ("v", v, knots(0, n + 1)[1])):
        if frozen[d] is None and not _full_rank_1d(x, t):
            frozen[d] = (
                f"{t.size - 2 * _ORDER} interior knots in {d} outrun the distinct {d} values"
            )
    nxt = _grow(m, n, refinements, growth, frozen["u"] is None, frozen["v"] is None)
    budget = None
    if nxt is not None and (nxt[0] + _ORDER) * (nxt[1] + _ORDER) > u.size // 2:
        nxt, budget = None, f"more than N/2 = {u.size // 2} coefficients"
    if nxt is None:
        return None, "data_limit", "; ".join(filter(None, [frozen["u"], frozen["v"], budget]))
    if (nxt[0] + 1) * (nxt[1] + 1) > max_patches:
        return None, "max_patches", f"the next field {nxt} would exceed max_patches = {max_patches}"
    return nxt, None, ""


def _message(status: str, step: DecompositionStep, z: float, z_crit: float, why: str) -> str:
    m, n = step.interior_knots
    count = (m + 1) * (n + 1)
    where = f"m = {m}, n = {n} interior knots ({count} patch{'es' if count > 1 else ''})"
    if status == "converged":
        text = f"|Z| = {abs(z):.3f} < {z_crit:g} with {where}"
    elif status == "negative_autocorrelation":
        text = (
            f"residuals negatively autocorrelated (Z = {z:.3f} <= -{z_crit:g}) with {where}; "
            "a finer field cannot remove that, so none was fitted"
        )
    elif status in ("max_patches", "resolved"):
        text = f"residuals still autocorrelated (|Z| = {abs(z):.3f}) with {where}; {why}"
    else:
        text = (
            f"residuals still autocorrelated (|Z| = {abs(z):.3f}) with {where}; "
            f"the data support no finer field: {why}"
        )
    if step.rank < step.coefficients:
        text += (
            f"; the design has rank {step.rank} < {step.coefficients} coefficients "
            "(minimum-norm least squares)"
        )
    return text


def _check_options(test, alternative, growth, z_crit, max_patches) -> None:
    if test not in ("residual", "randomisation"):
        raise ValueError(f'test must be "residual" or "randomisation", got {test!r}')
    if alternative not in ("two-sided", "greater"):
        raise ValueError(f'alternative must be "two-sided" or "greater", got {alternative!r}')
    if growth not in ("both", "alternate"):
        raise ValueError(f'growth must be "both" or "alternate", got {growth!r}')
    if not z_crit > 0:
        raise ValueError(f"z_crit must be positive, got {z_crit}")
    if max_patches < 1:
        raise ValueError(f"max_patches must be at least 1, got {max_patches}")


def check_memory(n_points: int, p: int = _ORDER**2) -> None:
    """Refuse (ResourceLimitError) a fit of ``p`` coefficients to ``n_points`` points that
    would need more than the memory limit: the points' arrays and six (p, p) products."""
    check_size(
        n_points * BYTES_PER_POINT + 6 * 8 * p * p, f"a {p}-coefficient field on {n_points} points"
    )


def refit(
    u: np.ndarray, v: np.ndarray, e: np.ndarray, field: ErrorField
) -> tuple[np.ndarray, np.ndarray]:
    """(residuals (N,), leverage (N,)) of the least-squares field on ``field``'s knots
    fitted to errors e at (u, v) inside them: a decomposition's last fit redone on fewer
    points, without the refinement's tests (what gross-outlier rejection needs)."""
    f = design_factor(field_design(*_params(u, v, field.domain), field.knots_u, field.knots_v))
    e = np.asarray(e, float)
    return e - f.design @ f.coefficients(e), f.leverages()


def decompose(
    u: np.ndarray,
    v: np.ndarray,
    e: np.ndarray,
    *,
    coords: np.ndarray | None = None,
    weights: SpatialWeights | None = None,
    domain: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 1.0), (0.0, 1.0)),
    test: Literal["residual", "randomisation"] = "residual",
    z_crit: float = Z_CRIT,
    alternative: Literal["two-sided", "greater"] = "two-sided",
    growth: Literal["both", "alternate"] = "both",
    max_patches: int = 256,
    min_moran: float = MIN_MORAN,
    start: tuple[int, int] = (0, 0),
) -> Decomposition:
    """Systematic bicubic B-spline field plus random residuals of surface errors.

    u, v : (N,) foot-point parameters on the design surface, inside ``domain`` (the
    surface's, ((0, 1), (0, 1)) for robomill parts); e : (N,) signed errors, mm.
    coords : (N, d) point coordinates for Moran's weights (mm, one frame: the foot points
    on the design surface; measured points carry their errors along the normal, which
    biases the test up on dense scans); default (u, v). weights : prebuilt
    :class:`~metrology.moran.SpatialWeights` over the same N points (overrides coords; reuse
    it across calls on one point set). test : the test that decides ("residual", corrected
    for the fitted coefficients, default; "randomisation", plain); z_crit, alternative :
    reject while |Z| >= z_crit ("two-sided", the paper's) or Z >= z_crit ("greater": only
    positive autocorrelation, the kind a finer field can absorb); growth : "both" or
    "alternate" (module docstring); max_patches : cap on (m + 1)(n + 1); min_moran : refine
    only while the residuals' I - E[I] is at least this (else "resolved"; 0 turns it off);
    start : (m, n) interior knots of the first fit (default one patch; a split redone on
    fewer points starts from the knots the last one ended with, its history from there).
    Needs N >= 32 (16 coefficients and as many residual degrees of freedom). Raises
    :class:`cam.limits.ResourceLimitError` before a fit larger than the memory limit.
    """
    e = np.asarray(e, dtype=float)
    N = e.shape[0] if e.ndim == 1 else -1
    if N < 0 or np.shape(u) != (N,) or np.shape(v) != (N,):
        raise ValueError(
            f"u, v and e must be flat arrays of one length, got shapes "
            f"{np.shape(u)}, {np.shape(v)}, {e.shape}"
        )
    u, v = _params(u, v, domain)
    if not np.all(np.isfinite(e)):
        raise ValueError("errors contain NaN or infinity")
    if N < 2 * _ORDER**2:
        raise ValueError(f"the decomposition needs at least {2 * _ORDER**2} points, got {N}")
    _check_options(test, alternative, growth, z_crit, max_patches)
    if not 0 <= min_moran < 1:
        raise ValueError(f"min_moran must lie in [0, 1), got {min_moran}")
    if len(start) != 2 or any(int(k) != k or k < 0 for k in start):
        raise ValueError(f"start must be two whole numbers >= 0 of interior knots, got {start}")
    check_memory(N, _ORDER**2)  # before the weights: they are most of it
    if weights is None:
        weights = inverse_distance_weights(np.column_stack([u, v]) if coords is None else coords)
    if weights.n != N:
        raise ValueError(f"the weights are over {weights.n} points, the errors {N}")
    # Work in the weights' locality order (fast sparse products); undo it at the end.
    order = weights.order
    if not weights.in_order:
        weights, u, v, e = weights.reordered(), u[order], v[order], e[order]
    (u0, u1), (v0, v1) = domain
    span_u, span_v = (float(u.min()), float(u.max())), (float(v.min()), float(v.max()))

    def knots(m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        return uniform_knots(m, u0, u1, span_u), uniform_knots(n, v0, v1, span_v)

    m, n = int(start[0]), int(start[1])
    frozen: dict[str, str | None] = {"u": None, "v": None}
    history: list[DecompositionStep] = []
    while True:
        check_memory(N, (m + _ORDER) * (n + _ORDER))
        step, field, r, factor = _fit(u, v, e, *knots(m, n), weights, test, z_crit, alternative)
        history.append(step)
        decide = step.corrected if test == "residual" else step.plain
        z = decide.z
        if not step.rejected:
            status, why = "converged", ""
            break
        if z < 0:
            status, why = "negative_autocorrelation", ""
            break
        share = decide.statistic - decide.expected
        if share < min_moran:
            status = "resolved"
            why = f"Moran's I - E[I] = {share:.3f} < min_moran = {min_moran:g}: real but small"
            break
        nxt, status, why = _next_field(
            u, v, m, n, knots, frozen, len(history) - 1, growth, max_patches
        )
        if nxt is None:
            break
        m, n = nxt

    bias = float(np.mean(r))
    random, systematic, leverage = np.empty(N), np.empty(N), np.empty(N)
    random[order] = r - bias
    systematic[order] = e - (r - bias)
    leverage[order] = factor.leverages()
    return Decomposition(
        field=field.shifted(bias),
        systematic=systematic,
        random=random,
        interior_knots=(m, n),
        bias=bias,
        sigma=float(np.sqrt(np.sum(random**2) / (N - step.rank))),
        history=tuple(history),
        test=test,
        z_crit=float(z_crit),
        alternative=alternative,
        growth=growth,
        status=status,
        message=_message(status, step, z, z_crit, why),
        leverage=leverage,
    )
