"""Clamped B-spline curves and tensor-product B-spline surfaces.

Evaluation and derivatives use :class:`scipy.interpolate.BSpline`; the sparse basis (design)
matrices use :meth:`scipy.interpolate.BSpline.design_matrix`, with derivative matrices built
from the exact knot-difference relation (the derivative of a degree-k spline is a degree-(k-1)
spline on the inner knots), so no Cox-de Boor recursion is written here.

Conventions: parameters are dimensionless; control points and evaluated points carry the
units of the caller (mm in robomill). Arrays handed to the objects are copied and made
read-only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import BSpline

from cam.arrays import set_readonly

__all__ = [
    "BSplineCurve",
    "BSplineSurface",
    "basis_matrix",
    "check_knots",
    "check_tensor_knots",
    "gauss_nodes",
    "knot_domain",
    "local_basis",
    "rowwise_kron",
]


def gauss_nodes(breaks: np.ndarray, per_span: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights, ``per_span`` on every interval between the sorted
    ``breaks`` (exact for polynomials of degree 2 per_span - 1 on each): (u, w), both
    (n_spans * per_span,)."""
    x, w = np.polynomial.legendre.leggauss(per_span)
    a, b = breaks[:-1, None], breaks[1:, None]
    return ((a + b) / 2 + (b - a) / 2 * x).ravel(), ((b - a) / 2 * w).ravel()


def check_knots(knots: np.ndarray, degree: int, n_ctrl: int | None = None) -> str | None:
    """Return why ``knots`` is not a clamped knot vector of ``degree``, or None if it is.

    knots : (m,) float. A clamped vector repeats its first and last value degree+1 times, is
    non-decreasing, and has no interior knot of multiplicity above ``degree`` (the curve
    would break apart there). With ``n_ctrl`` the count m = n_ctrl + degree + 1 is checked too.
    """
    t = np.asarray(knots, dtype=float)
    if degree < 1 or int(degree) != degree:
        return f"degree must be a whole number >= 1, got {degree}"
    if t.ndim != 1:
        return f"knots must be a flat list, got shape {t.shape}"
    if not np.all(np.isfinite(t)):
        return "knots contain NaN or infinity"
    if t.size < 2 * (degree + 1):
        return (
            f"a degree-{degree} knot vector needs at least {2 * (degree + 1)} knots, got {t.size}"
        )
    if np.any(np.diff(t) < 0):
        i = int(np.argmax(np.diff(t) < 0))
        return (
            f"knots must be non-decreasing: entry {i + 2} ({t[i + 1]:g}) is less than "
            f"entry {i + 1} ({t[i]:g})"
        )
    if np.any(t[: degree + 1] != t[0]) or np.any(t[-degree - 1 :] != t[-1]):
        return f"knots must be clamped: the first and the last value repeated {degree + 1} times"
    if t[-1] <= t[0]:
        return "knots span an empty interval"
    inner = t[degree + 1 : -degree - 1]
    if inner.size:
        _, counts = np.unique(inner, return_counts=True)
        if counts.max() > degree:
            return f"an interior knot repeats {counts.max()} times, more than the degree {degree}"
    if n_ctrl is not None and t.size != n_ctrl + degree + 1:
        return (
            f"{n_ctrl} control points of degree {degree} need {n_ctrl + degree + 1} knots, "
            f"got {t.size}"
        )
    return None


def check_tensor_knots(
    knots_u: np.ndarray, knots_v: np.ndarray, degree_u: int, degree_v: int, shape: tuple[int, ...]
) -> None:
    """Raise ValueError naming ``knots_u`` or ``knots_v`` when either is not a clamped knot
    vector of its degree (:func:`check_knots`) for ``shape[0]`` coefficients along u and
    ``shape[1]`` along v (a tensor-product net's first two dimensions)."""
    for name, t, k, n in (
        ("knots_u", knots_u, degree_u, shape[0]),
        ("knots_v", knots_v, degree_v, shape[1]),
    ):
        problem = check_knots(t, int(k), n)
        if problem:
            raise ValueError(f"{name}: {problem}")


def knot_domain(
    knots_u: np.ndarray, knots_v: np.ndarray
) -> tuple[tuple[float, float], tuple[float, float]]:
    """((u0, u1), (v0, v1)): the parameter domain of a tensor product on clamped knots."""
    return (
        (float(knots_u[0]), float(knots_u[-1])),
        (float(knots_v[0]), float(knots_v[-1])),
    )


def local_basis(
    x: np.ndarray, knots: np.ndarray, degree: int, nu: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Non-zero basis values of the nu-th derivative at x: columns and values, both
    (n_pts, degree + 1); row r of the basis matrix holds ``vals[r]`` at ``cols[r]``.

    The degree-(k - nu) basis comes from ``BSpline.design_matrix`` on the inner knots; the
    knot-difference operator (bidiagonal) then maps it back onto the original control
    points, so every row keeps exactly degree + 1 entries whatever nu is.
    """
    t = np.asarray(knots, dtype=float)
    x = np.asarray(x, dtype=float).ravel()
    n_pts = x.size
    if nu > degree:
        return np.zeros((n_pts, degree + 1), dtype=np.int64), np.zeros((n_pts, degree + 1))
    tt = t[nu : t.size - nu]
    B = sp.csr_array(BSpline.design_matrix(x, tt, degree - nu))
    width = degree - nu + 1
    if B.nnz != n_pts * width or np.any(np.diff(B.indptr) != width):
        raise RuntimeError("unexpected storage of scipy's B-spline design matrix")
    first, vals = B.indices.reshape(n_pts, width)[:, :1], B.data.reshape(n_pts, width)
    for level in range(nu, 0, -1):
        # Basis of degree k' - 1 on t[level:-level] -> degree k' on t[level-1:-(level-1)]:
        # a derivative spline's control point i is k' (c[i+1] - c[i]) / (t[i+k'+1] - t[i+1]).
        kk = degree - level + 1
        t_up = t[level - 1 : t.size - level + 1]
        i = first + np.arange(vals.shape[1])
        span = t_up[i + kk + 1] - t_up[i + 1]
        s = np.divide(kk, span, out=np.zeros_like(span), where=span > 0)
        out = np.zeros((n_pts, vals.shape[1] + 1))
        out[:, :-1] -= vals * s
        out[:, 1:] += vals * s
        vals = out
    return first + np.arange(degree + 1), vals


def basis_matrix(x: np.ndarray, knots: np.ndarray, degree: int, nu: int = 0) -> sp.csr_array:
    """Sparse matrix of the ``nu``-th derivatives of the B-spline basis at ``x``.

    x : (n_pts,) parameters inside the knot range; returns (n_pts, n_ctrl) so that
    ``basis_matrix(x, t, k, nu) @ c`` is the nu-th derivative of the spline with control
    points c. Every row stores degree + 1 entries (all zero above the degree).
    """
    t = np.asarray(knots, dtype=float)
    n = t.size - degree - 1
    cols, vals = local_basis(x, t, degree, nu)
    index = _index_dtype(cols.size, n)
    indptr = np.arange(cols.shape[0] + 1, dtype=index) * (degree + 1)
    return sp.csr_array(
        (vals.ravel(), cols.astype(index, copy=False).ravel(), indptr), shape=(cols.shape[0], n)
    )


def _index_dtype(nnz: int, columns: int) -> type:
    """32-bit sparse indices where they fit (half the memory, faster products)."""
    return np.int32 if max(nnz, columns) < 2**31 - 1 else np.int64


def rowwise_kron(A: sp.csr_array, B: sp.csr_array, width_a: int, width_b: int) -> sp.csr_array:
    """Row-wise Kronecker (face-splitting) product of two basis matrices.

    A : (n, na), B : (n, nb) with ``width_a``/``width_b`` stored entries per row; returns
    (n, na*nb) with entry [r, i*nb + j] = A[r, i] * B[r, j], the tensor-product basis.
    """
    n, nb = A.shape[0], B.shape[1]
    index = _index_dtype(n * width_a * width_b, A.shape[1] * nb)
    ca = A.indices.astype(index, copy=False).reshape(n, width_a)
    cb = B.indices.astype(index, copy=False).reshape(n, width_b)
    va, vb = A.data.reshape(n, width_a), B.data.reshape(n, width_b)
    cols = (ca[:, :, None] * index(nb) + cb[:, None, :]).reshape(n, -1)
    vals = np.einsum("ri,rj->rij", va, vb).reshape(n, -1)  # twice the broadcast's speed
    indptr = np.arange(n + 1, dtype=index) * cols.shape[1]
    return sp.csr_array((vals.ravel(), cols.ravel(), indptr), shape=(n, A.shape[1] * nb))


@dataclass(frozen=True, eq=False)
class BSplineCurve:
    """Clamped B-spline curve C(u) = sum_i N_i,k(u) c_i.

    knots : (m,) clamped knot vector; control_points : (n, d) with n = m - degree - 1.
    """

    knots: np.ndarray
    control_points: np.ndarray
    degree: int

    def __post_init__(self) -> None:
        c = np.asarray(self.control_points, dtype=float)
        if c.ndim != 2:
            raise ValueError(f"control points must be an (n, d) array, got shape {c.shape}")
        problem = check_knots(self.knots, int(self.degree), c.shape[0])
        if problem:
            raise ValueError(problem)
        if not np.all(np.isfinite(c)):
            raise ValueError("control points contain NaN or infinity")
        set_readonly(self, knots=self.knots, control_points=c)
        object.__setattr__(self, "degree", int(self.degree))

    @property
    def domain(self) -> tuple[float, float]:
        return float(self.knots[0]), float(self.knots[-1])

    @property
    def n_ctrl(self) -> int:
        return self.control_points.shape[0]

    @cached_property
    def _splines(self) -> tuple[BSpline | None, ...]:
        base = BSpline(self.knots, self.control_points, self.degree, extrapolate=False)
        out: list[BSpline | None] = [base]
        for nu in range(1, self.degree + 1):
            try:
                out.append(base.derivative(nu))
            except ValueError:
                # scipy refuses derivatives that jump at a repeated knot; the basis-matrix
                # path below evaluates them piecewise (from the right at the knot).
                out.append(None)
        return tuple(out)

    def _check(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        lo, hi = self.domain
        if np.any(~np.isfinite(u)) or np.any(u < lo) or np.any(u > hi):
            raise ValueError(f"curve parameters must lie in [{lo}, {hi}]")
        return u

    def evaluate(self, u: np.ndarray, nu: int = 0) -> np.ndarray:
        """Point (nu = 0) or nu-th derivative at parameters u : (...,) -> (..., d)."""
        u = self._check(u)
        if nu > self.degree:
            return np.zeros((*u.shape, self.control_points.shape[1]))
        spline = self._splines[nu]
        if spline is not None:
            return spline(u)
        cols, vals = local_basis(u.ravel(), self.knots, self.degree, nu)
        out = np.einsum("na,nak->nk", vals, self.control_points[cols])
        return out.reshape(*u.shape, -1)

    def design_matrix(self, u: np.ndarray, nu: int = 0) -> sp.csr_array:
        """(n_pts, n_ctrl) sparse basis of the nu-th derivative at u : (n_pts,)."""
        return basis_matrix(self._check(u).ravel(), self.knots, self.degree, nu)

    @cached_property
    def span_breaks(self) -> np.ndarray:
        """Distinct knot values (the polynomial pieces' limits), (n_spans + 1,)."""
        return np.unique(self.knots)

    def length(self) -> float:
        """Arc length (units of the control points), by Gauss-Legendre per knot span."""
        u, w = gauss_nodes(self.span_breaks, 16)
        return float(np.sum(w * np.linalg.norm(self.evaluate(u, 1), axis=-1)))


@dataclass(frozen=True, eq=False)
class BSplineSurface:
    """Tensor-product B-spline surface S(u, v) = sum_ij N_i(u) M_j(v) P_ij.

    control_points : (nu, nv, 3); knots_u : (nu + degree_u + 1,); knots_v likewise.
    The flattened control vector is ``control_points.reshape(-1, 3)`` (u-major).
    ``outward`` = +1 when the outward normal is along S_u x S_v, -1 when opposite.
    """

    knots_u: np.ndarray
    knots_v: np.ndarray
    control_points: np.ndarray
    degree_u: int
    degree_v: int
    outward: int = 1

    def __post_init__(self) -> None:
        c = np.asarray(self.control_points, dtype=float)
        if c.ndim != 3 or c.shape[2] != 3:
            raise ValueError(f"control points must be an (nu, nv, 3) array, got shape {c.shape}")
        check_tensor_knots(self.knots_u, self.knots_v, self.degree_u, self.degree_v, c.shape)
        if self.outward not in (1, -1):
            raise ValueError("outward must be +1 or -1")
        set_readonly(self, knots_u=self.knots_u, knots_v=self.knots_v, control_points=c)

    @property
    def domain(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return knot_domain(self.knots_u, self.knots_v)

    @property
    def n_ctrl(self) -> int:
        return self.control_points.shape[0] * self.control_points.shape[1]

    @cached_property
    def span_breaks_u(self) -> np.ndarray:
        return np.unique(self.knots_u)

    @cached_property
    def span_breaks_v(self) -> np.ndarray:
        return np.unique(self.knots_v)

    def _params(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        (u0, u1), (v0, v1) = self.domain
        if np.any(~np.isfinite(u) | ~np.isfinite(v)) or (
            np.any(u < u0) or np.any(u > u1) or np.any(v < v0) or np.any(v > v1)
        ):
            raise ValueError(f"surface parameters must lie in [{u0}, {u1}] x [{v0}, {v1}]")
        return u.ravel(), v.ravel()

    def design_matrix(self, u: np.ndarray, v: np.ndarray, nu: int = 0, nv: int = 0) -> sp.csr_array:
        """(n_pts, n_ctrl) sparse basis of d^(nu+nv) S / du^nu dv^nv at (u, v)."""
        u, v = self._params(u, v)
        Bu = basis_matrix(u, self.knots_u, self.degree_u, nu)
        Bv = basis_matrix(v, self.knots_v, self.degree_v, nv)
        return rowwise_kron(Bu, Bv, self.degree_u + 1, self.degree_v + 1)

    def _local(self, u: np.ndarray, v: np.ndarray, orders: tuple[tuple[int, int], ...]):
        """Partial derivatives of the given orders at (u, v), each (n, 3), from the local
        (degree + 1)^2 control net of every point: no sparse matrix on the hot path."""
        u, v = self._params(u, v)
        bu = {a: local_basis(u, self.knots_u, self.degree_u, a) for a in {o[0] for o in orders}}
        bv = {b: local_basis(v, self.knots_v, self.degree_v, b) for b in {o[1] for o in orders}}
        cu, cv = bu[orders[0][0]][0], bv[orders[0][1]][0]
        net = self.control_points[cu[:, :, None], cv[:, None, :]]  # (n, ku+1, kv+1, 3)
        along_v = {b: np.einsum("nb,nabk->nak", bv[b][1], net) for b in bv}
        return [np.einsum("na,nak->nk", bu[a][1], along_v[b]) for a, b in orders]

    def evaluate(self, u: np.ndarray, v: np.ndarray, nu: int = 0, nv: int = 0) -> np.ndarray:
        """Point or partial derivative at (u, v), both (n,) -> (n, 3)."""
        return self._local(u, v, ((nu, nv),))[0]

    def derivatives(self, u: np.ndarray, v: np.ndarray):
        """S, S_u, S_v, S_uu, S_uv, S_vv at (u, v) as a :class:`SurfaceDerivatives`."""
        from cam.surface import SurfaceDerivatives

        return SurfaceDerivatives(*self._local(u, v, _ORDERS))

    def position_matrix(self, u: np.ndarray, v: np.ndarray) -> sp.csr_array:
        """(n_pts, n_ctrl) sparse weights of the control points in S(u, v)."""
        return self.design_matrix(u, v)

    def with_control_points(self, control_points: np.ndarray) -> BSplineSurface:
        """Same knots and degrees with new control points (flat (n_ctrl, 3) or (nu, nv, 3))."""
        c = np.asarray(control_points, float).reshape(self.control_points.shape)
        return BSplineSurface(
            self.knots_u, self.knots_v, c, self.degree_u, self.degree_v, self.outward
        )

    def sample_grid(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Parameter grid whose neighbouring samples are about ``spacing`` apart (mm)."""
        c = self.control_points
        lu = np.linalg.norm(np.diff(c, axis=0), axis=2).sum(axis=0).max()
        lv = np.linalg.norm(np.diff(c, axis=1), axis=2).sum(axis=1).max()
        (u0, u1), (v0, v1) = self.domain
        spans_u = self.span_breaks_u.size - 1
        spans_v = self.span_breaks_v.size - 1
        # At least 4 samples per knot span, capped at 4 times the spacing's count so that the
        # grid grows with the surface's size over the spacing, not with its control points.
        n_u, n_v = int(np.ceil(lu / spacing)), int(np.ceil(lv / spacing))
        nu_s = max(n_u + 1, min(4 * spans_u, 4 * n_u) + 1, 9)
        nv_s = max(n_v + 1, min(4 * spans_v, 4 * n_v) + 1, 9)
        return np.linspace(u0, u1, nu_s), np.linspace(v0, v1, nv_s)


_ORDERS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
