"""Flank-milling tool paths: the tool-axis trajectory surface and its minimax fit.

The tool-axis surface Psi_a(u, w) = (1 - w) a(u) + w b(u) carries the cutter axis: a(u) is
the tip (the centre of the cutter's end face), b(u) a point further up the axis. The cutter
envelope is the offset of Psi_a by the tool radius R, so the envelope error at a target
point is e = d(p, Psi_a) - R with d signed towards the material (+ undercut, - gouge).

:func:`fit_tool_axis_surface` minimises max_i |e_i| over the control points of Psi_a by
sequential linear programming: each step solves the LP

    min t + MU |C dw|_1   s.t.  |e + J dw| <= t,  |dw| <= rho

(J the derivative of e with respect to the control points; C dw the motion of every control
point along its own ruling, which the envelope hardly sees and is therefore priced), built
once with cvxpy parameters and re-solved; rho is a trust region grown and shrunk like
Levenberg-Marquardt, and a step is accepted only if the true objective falls. Units mm;
part frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from cam.bspline import BSplineCurve, basis_matrix
from cam.distance import (
    EDGE_V0,
    EDGE_V1,
    FootPoints,
    control_point_jacobian,
    signed_distance,
)
from cam.memo import memoized
from cam.ruled import RuledSurface

__all__ = [
    "AxisFit",
    "FitStep",
    "ToolPathError",
    "ToolPathWarning",
    "build_minimax_lp",
    "check_design",
    "design_grid",
    "extended",
    "fit_tool_axis_surface",
    "initial_axis_surface",
    "min_concave_radius",
    "tip_and_top",
]


class ToolPathWarning(UserWarning):
    """A tool path can be planned but will not be exact (e.g. unavoidable local gouging)."""


class ToolPathError(ValueError):
    """No flank-milling path can follow this design with this tool."""


def tip_and_top(design: RuledSurface, tip_curve: str) -> tuple[BSplineCurve, BSplineCurve, float]:
    """(curve along the tool tip, curve at the other end, v of the tip curve)."""
    if tip_curve == "q":
        return design.q, design.p, 1.0
    if tip_curve == "p":
        return design.p, design.q, 0.0
    raise ValueError(f"tip_curve must be 'p' or 'q', got {tip_curve!r}")


def design_grid(surface, n_u: int = 20, n_v: int = 10) -> np.ndarray:
    """(n_u * n_v, 3) points of a uniform parameter grid, ends included (u-major), mm."""
    (u0, u1), (v0, v1) = surface.domain
    U, V = np.meshgrid(np.linspace(u0, u1, n_u), np.linspace(v0, v1, n_v), indexing="ij")
    return surface.evaluate(U.ravel(), V.ravel())


def min_concave_radius(design: RuledSurface, n_u: int = 401, n_v: int = 11) -> float:
    """Smallest radius of curvature, across the rulings, of the side the tool is on (mm;
    inf where the surface is nowhere concave seen from outside).

    The normal curvature in the tangent direction perpendicular to the ruling is
    II(t) / I(t); positive (bending towards the outward normal) is concave for the cutter.
    """
    (u0, u1), _ = design.domain
    U, V = np.meshgrid(np.linspace(u0, u1, n_u), np.linspace(0, 1, n_v), indexing="ij")
    d = design.derivatives(U.ravel(), V.ravel())
    n = np.cross(d.Su, d.Sv) * design.outward
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = d.Sv / np.linalg.norm(d.Sv, axis=1, keepdims=True)
    t = np.cross(n, e)
    # t = alpha S_u + beta S_v (t is in the tangent plane).
    G = np.stack(
        [
            np.einsum("ij,ij->i", d.Su, d.Su),
            np.einsum("ij,ij->i", d.Su, d.Sv),
            np.einsum("ij,ij->i", d.Sv, d.Sv),
        ],
        axis=1,
    )
    bu, bv = np.einsum("ij,ij->i", t, d.Su), np.einsum("ij,ij->i", t, d.Sv)
    det = G[:, 0] * G[:, 2] - G[:, 1] ** 2
    alpha = (G[:, 2] * bu - G[:, 1] * bv) / det
    beta = (G[:, 0] * bv - G[:, 1] * bu) / det
    II = (
        alpha**2 * np.einsum("ij,ij->i", d.Suu, n)
        + 2 * alpha * beta * np.einsum("ij,ij->i", d.Suv, n)
        + beta**2 * np.einsum("ij,ij->i", d.Svv, n)
    )
    k = II.max()
    return float(1.0 / k) if k > 1e-12 else float("inf")


def check_design(design: RuledSurface, R: float, L: float) -> list[str]:
    """Raise ToolPathError for surfaces no flank path can follow; return the warnings for
    paths that will gouge locally (callers issue them as :class:`ToolPathWarning`)."""
    (u0, u1), _ = design.domain
    u = np.linspace(u0, u1, 401)
    lengths = design.ruling_lengths(u)
    if lengths.min() < 1e-6:
        raise ToolPathError(
            f"degenerate ruling: length {lengths.min():.3g} mm at u = {u[np.argmin(lengths)]:.4g}"
        )
    for name, c in (("p", design.p), ("q", design.q)):
        if c.length() < 1e-6:
            raise ToolPathError(f"curve {name} has zero length")
    if lengths.max() > L:
        raise ToolPathError(
            f"the flute length {L} mm is shorter than the longest ruling ({lengths.max():.3f} mm)"
        )
    out = []
    rho = min_concave_radius(design)
    if R > rho:
        out.append(
            f"the tool radius {R} mm exceeds the smallest concave radius of curvature "
            f"across the rulings ({rho:.3f} mm): local gouging is unavoidable"
        )
    return out


def _fit_curve(points: np.ndarray, u: np.ndarray, knots: np.ndarray, degree: int) -> BSplineCurve:
    """Least-squares B-spline with the given knots through points (n, 3) at parameters u."""
    B = basis_matrix(u, knots, degree).toarray()
    c, *_ = np.linalg.lstsq(B, points, rcond=None)
    return BSplineCurve(knots, c, degree)


def initial_axis_surface(
    design: RuledSurface,
    R: float,
    tip_curve: str = "q",
    degree: int | None = None,
    knots: np.ndarray | None = None,
) -> RuledSurface:
    """The design rulings offset by R along the surface normal at both ends, fitted by B-spline
    curves a (tip) and b (top) of the tip curve's degree and knots unless given. The result
    is oriented so that its normal points towards the material (design points at +R)."""
    tip, _, v_tip = tip_and_top(design, tip_curve)
    degree = tip.degree if degree is None else int(degree)
    knots = tip.knots if knots is None else np.asarray(knots, float)
    (u0, u1), _ = design.domain
    n_ctrl = len(knots) - degree - 1
    u = np.linspace(u0, u1, max(40 * n_ctrl, 200))
    ends = []
    for v in (v_tip, 1.0 - v_tip):
        vv = np.full_like(u, v)
        ends.append(
            _fit_curve(design.evaluate(u, vv) + R * design.normals(u, vv), u, knots, degree)
        )
    axis = RuledSurface(ends[0], ends[1], 1)
    mid = np.array([(u0 + u1) / 2]), np.array([0.5])
    if np.dot(axis.normals(*mid)[0], design.normals(*mid)[0]) > 0:
        axis = RuledSurface(ends[0], ends[1], -1)
    return axis


def extended(axis: RuledSurface, e: float) -> RuledSurface:
    """The same rulings lengthened by the fraction e beyond both ends (w in [-e, 1 + e]); its
    control points are (1 + e) a - e b and (1 + e) b - e a, linear in those of a and b."""
    A, B = axis.p.control_points, axis.q.control_points
    return RuledSurface(
        BSplineCurve(axis.p.knots, (1 + e) * A - e * B, axis.p.degree),
        BSplineCurve(axis.q.knots, (1 + e) * B - e * A, axis.q.degree),
        axis.outward,
    )


@dataclass(frozen=True)
class FitStep:
    """One sequential-LP step: objective before the step (mm), LP-predicted and actual
    objective after it, trust radius used (mm), ratio actual/predicted decrease, whether the
    step was accepted, and the LP solver's status."""

    iteration: int
    objective: float
    predicted: float
    trial: float
    rho: float
    ratio: float
    accepted: bool
    lp_status: str


@dataclass(frozen=True, eq=False)
class AxisFit:
    """Result of :func:`fit_tool_axis_surface`.

    axis : the fitted tool-axis surface; residuals : (m,) envelope errors d - R at the
    targets, mm; objective : max |residuals|; initial_objective likewise for the start;
    history : every step; status : "converged" or "failed"; message : why it stopped.
    """

    axis: RuledSurface
    residuals: np.ndarray
    objective: float
    initial_objective: float
    history: tuple[FitStep, ...]
    status: str
    message: str
    foot_points: FootPoints = field(repr=False)

    @property
    def accepted_objectives(self) -> np.ndarray:
        """Objective after every accepted step, starting with the initial one."""
        vals = [self.initial_objective] + [s.trial for s in self.history if s.accepted]
        return np.array(vals)


# Price (mm of objective per mm) of sliding a ruling end along its own line: small enough
# not to hold the fit back, large enough to stop the LP wandering in that null space.
MU = 1e-3


def build_minimax_lp(m: int, n: int, n_priced: int = 0) -> tuple[cp.Problem, dict]:
    """The LP min t + MU |C dw|_1 s.t. |r + J dw| <= t, |dw| <= rho, with r, J, rho and C
    as parameters (C : (n_priced, n) directions the envelope hardly depends on)."""
    J = cp.Parameter((m, n), name="J")
    r = cp.Parameter(m, name="r")
    rho = cp.Parameter(nonneg=True, name="rho")
    dw = cp.Variable(n, name="dw")
    t = cp.Variable(name="t")
    cons = [cp.abs(r + J @ dw) <= t, cp.abs(dw) <= rho]
    par = {"J": J, "r": r, "rho": rho, "dw": dw, "t": t}
    objective = t
    if n_priced:
        par["C"] = cp.Parameter((n_priced, n), name="C")
        objective = t + MU * cp.norm1(par["C"] @ dw)
    return cp.Problem(cp.Minimize(objective), cons), par


def _sliding_rows(axis: RuledSurface) -> np.ndarray:
    """(n, 6 n) rows giving the motion of every control point of a and b along its own
    ruling direction b_i - a_i. Sliding a ruling end along its line hardly changes the
    envelope at the targets, so an unpriced LP wanders in that null space and bends the
    surface between the targets; the LP objective prices these motions at MU."""
    A, B = axis.p.control_points, axis.q.control_points
    e = B - A
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    n = A.shape[0]
    C = np.zeros((2 * n, 6 * n))
    for i in range(n):
        C[i, 3 * i : 3 * i + 3] = e[i]
        C[n + i, 3 * (n + i) : 3 * (n + i) + 3] = e[i]
    return C


def _pick_solver(solver: str | None) -> str:
    if solver:
        return solver
    installed = cp.installed_solvers()
    for s in ("HIGHS", "CLARABEL"):
        if s in installed:
            return s
    raise RuntimeError("neither HiGHS nor Clarabel is installed for cvxpy")


# HiGHS's interior-point method without crossover: like Clarabel's, its step lies inside
# the optimal face of the LP (the targets leave the step free in some directions, where a
# simplex vertex would push control points to the trust region's bounds), at a tenth of
# Clarabel's time on these dense LPs (docs/methods/toolpath.md). output_flag: quiet.
_OPTIONS = {
    "HIGHS": {"highs_options": {"solver": "ipm", "run_crossover": "off", "output_flag": False}},
}


def _solve(prob: cp.Problem, solver: str) -> None:
    """Solve quietly; if the chosen solver breaks down, try the other LP solver once."""
    try:
        prob.solve(solver=solver, **_OPTIONS.get(solver, {}))
    except cp.error.SolverError:
        other = "CLARABEL" if solver == "HIGHS" else "HIGHS"
        try:
            prob.solve(solver=other, **_OPTIONS.get(other, {}))
        except cp.error.SolverError:
            pass  # prob.status tells the caller


@memoized()
def fit_tool_axis_surface(
    targets: np.ndarray,
    R: float,
    initial: RuledSurface,
    *,
    tol: float = 1e-4,
    max_iter: int = 200,
    stall: tuple[int, float] = (10, 2e-5),
    rho0: float | None = None,
    extension: float = 0.1,
    solver: str | None = None,
) -> AxisFit:
    """Minimax fit of the cutter envelope (offset R of the axis surface) to ``targets``.

    targets : (m, 3) points the envelope should pass through (a design grid for the nominal
    path, mirror points for a compensation path), mm. initial : the starting axis surface
    (its degree, knots and orientation are kept). tol : stop once max |d - R| is below it;
    the fit also stops when the LP predicts no decrease above 1e-7 mm, when the objective
    fell by less than stall[1] mm over the last stall[0] iterations, or when the trust
    region falls below 1e-9 mm. extension : the rulings are lengthened by this fraction at both
    ends for the distance evaluation, so targets at the ends of the rulings keep interior
    foot points. Memoised (:mod:`cam.memo`): paths planned with other CL or check settings
    share the fit.
    """
    X = np.asarray(targets, float)
    if X.ndim != 2 or X.shape[1] != 3 or X.shape[0] == 0:
        raise ValueError(f"targets must be an (m, 3) array, got shape {X.shape}")
    if initial.p.degree != initial.q.degree or not np.array_equal(initial.p.knots, initial.q.knots):
        raise ValueError("the axis curves a and b need the same degree and knots")
    solver = _pick_solver(solver)
    n = initial.n_ctrl
    E = sp.kron(
        sp.csr_array([[1 + extension, -extension], [-extension, 1 + extension]]),
        sp.identity(3 * initial.p.n_ctrl),
        format="csr",
    )

    def evaluate(w):
        axis = initial.with_control_points(w.reshape(n, 3))
        fp = signed_distance(extended(axis, extension), X)
        # Targets beyond the first or last ruling are nearest to the first or last pose's
        # axis: their distance to that edge ruling is the envelope distance there.
        ok = fp.converged & (~fp.on_boundary | ((fp.edge & (EDGE_V0 | EDGE_V1)) == 0))
        return axis, fp, fp.side_distance - R, ok.all()

    w = initial.control_points.ravel().copy()
    axis, fp, r, ok = evaluate(w)
    if not ok:
        return AxisFit(
            axis,
            r,
            float("nan"),
            float("nan"),
            (),
            "failed",
            "some targets lie beyond the ends of the tool-axis rulings (or their "
            "foot points did not converge): increase the extension or check the "
            "targets",
            fp,
        )
    f0 = f = float(np.abs(r).max())
    prob, par = build_minimax_lp(X.shape[0], 3 * n, n)
    rho = 0.1 * R if rho0 is None else float(rho0)
    history: list[FitStep] = []
    status, message = "failed", f"no convergence in {max_iter} iterations"
    for it in range(max_iter):
        if f <= tol:
            status, message = "converged", f"objective {f:.3g} mm below tolerance {tol:g} mm"
            break
        J = (control_point_jacobian(extended(axis, extension), fp, held="side") @ E).toarray()
        par["J"].value, par["r"].value, par["rho"].value = J, r, rho
        par["C"].value = _sliding_rows(axis)
        _solve(prob, solver)
        if prob.status not in ("optimal", "optimal_inaccurate"):
            history.append(
                FitStep(it, f, float("nan"), float("nan"), rho, 0.0, False, str(prob.status))
            )
            rho *= 0.25
            if rho < 1e-9:
                message = f"the LP failed ({prob.status}) down to a trust radius of {rho:.1e} mm"
                break
            continue
        pred = float(par["t"].value)
        dw = np.asarray(par["dw"].value)
        if f - pred < 1e-7:
            history.append(FitStep(it, f, pred, f, rho, 0.0, False, str(prob.status)))
            status, message = (
                "converged",
                (f"stationary: the LP predicts at most {max(f - pred, 0):.1e} mm of decrease"),
            )
            break
        axis_new, fp_new, r_new, ok_new = evaluate(w + dw)
        f_new = float(np.abs(r_new).max()) if ok_new else float("inf")
        ratio = (f - f_new) / (f - pred)
        accepted = f_new < f
        history.append(FitStep(it, f, pred, f_new, rho, ratio, accepted, str(prob.status)))
        if accepted:
            w, axis, fp, r, f = w + dw, axis_new, fp_new, r_new, f_new
        if ratio > 0.5 and np.abs(dw).max() > 0.9 * rho:
            rho *= 2.0
        elif ratio < 0.25:
            rho *= 0.25
        if rho < 1e-9:
            status, message = "converged", "the trust region collapsed: no further decrease"
            break
        n_s, drop = stall
        if len(history) > n_s and history[-n_s - 1].objective - f < drop:
            status, message = (
                "converged",
                (f"the objective fell by less than {drop:g} mm over the last {n_s} iterations"),
            )
            break
    return AxisFit(axis, r, f, f0, tuple(history), status, message, fp)
