"""Signed point-to-surface distances with foot points, and their derivatives.

d(p, S) = (p - q) . n_q with q the closest point of S to p and n_q the outward unit normal
there: positive = undercut (material left), negative = overcut (gouge).

Method, for many points at once:
1. Global start. On a ruled surface the best v for a fixed u is the projection onto the
   ruling, clipped to [0, 1], so the squared distance to every sampled ruling of every point
   comes from two matrix products; every sampled local minimum within the sampling bound of
   the best one becomes a start. On a general B-spline surface a KD-tree over a sampled grid
   gives the nearest samples, from which up to three well-separated starts are taken.
2. Vectorised Newton on (u, v) in the parameter box (Gauss-Newton where the Hessian is not
   positive definite, active-set handling of the box, backtracking so the distance never
   grows), until the tangential residual is below ``gtol`` mm.
3. The best converged start wins. A foot point on the domain boundary at which the distance
   would still fall outside the box is flagged ``on_boundary``: its Euclidean distance is
   reported, its signed distance is NaN (the normal offset would be a wrong number there).

Units: mm; all points and surfaces in the same frame (the part frame in robomill).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from cam.ruled import RuledSurface
from cam.surface import Surface, unit_normals

__all__ = [
    "EDGE_U0",
    "EDGE_U1",
    "EDGE_V0",
    "EDGE_V1",
    "FootPoints",
    "control_point_jacobian",
    "rigid_motion_jacobian",
    "signed_distance",
]

EDGE_U0, EDGE_U1, EDGE_V0, EDGE_V1 = 1, 2, 4, 8


@dataclass(frozen=True, eq=False)
class FootPoints:
    """Closest points of a surface to n query points.

    points : (n, 3) the queries, mm; u, v : (n,) foot-point parameters; foot : (n, 3) mm;
    normal : (n, 3) outward unit normal at the foot point; distance : (n,) Euclidean
    |p - foot|, mm; signed : (n,) (p - foot) . normal, NaN where ``on_boundary``;
    edge : (n,) bit mask of the domain edges the foot point lies on (EDGE_U0 | ...);
    on_boundary : (n,) the foot point is held by an edge (the distance would shrink beyond
    it), so no signed distance is defined; converged : (n,) Newton met its tolerance;
    iterations : (n,) Newton iterations of the winning start.
    """

    points: np.ndarray
    u: np.ndarray
    v: np.ndarray
    foot: np.ndarray
    normal: np.ndarray
    distance: np.ndarray
    signed: np.ndarray
    edge: np.ndarray
    on_boundary: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray

    @property
    def side_distance(self) -> np.ndarray:
        """(n,) Euclidean distance with the sign of the side, (p - foot) . normal, defined
        also where an edge holds the foot point (there it is the distance to the edge, not
        a normal offset); equal to ``signed`` wherever that is defined."""
        side = np.where(np.einsum("ij,ij->i", self.points - self.foot, self.normal) < 0, -1.0, 1.0)
        return np.where(self.on_boundary, side * self.distance, self.signed)

    @property
    def valid(self) -> np.ndarray:
        """(n,) bool: converged with an interior foot point (signed distance defined)."""
        return self.converged & ~self.on_boundary

    def __len__(self) -> int:
        return self.u.size


def _ruled_starts(
    surface: RuledSurface, X: np.ndarray, us: np.ndarray, max_starts: int
) -> tuple[np.ndarray, np.ndarray]:
    """Starts (n, max_starts) of u and v from the sampled rulings at ``us``; unused = NaN."""
    A = surface.p.evaluate(us)
    E = surface.q.evaluate(us) - A
    ee = np.einsum("ij,ij->i", E, E)
    ae = np.einsum("ij,ij->i", A, E)
    aa = np.einsum("ij,ij->i", A, A)
    # Rows: points, columns: sampled rulings. Two GEMMs instead of (n, m, 3) temporaries.
    XE = X @ E.T - ae
    t = np.clip(XE / ee, 0.0, 1.0)
    D2 = np.einsum("ij,ij->i", X, X)[:, None] - 2 * (X @ A.T) + aa - 2 * t * XE + t * t * ee
    D = np.sqrt(np.maximum(D2, 0.0))
    # Any surface point lies within half the largest ruling-to-ruling step of a sampled
    # ruling, so a basin whose sampled minimum exceeds the best by more than a full step
    # cannot hold the global foot point.
    step = np.maximum(
        np.linalg.norm(np.diff(A, axis=0), axis=1), np.linalg.norm(np.diff(A + E, axis=0), axis=1)
    ).max()
    left = np.concatenate([np.full((D.shape[0], 1), np.inf), D[:, :-1]], axis=1)
    right = np.concatenate([D[:, 1:], np.full((D.shape[0], 1), np.inf)], axis=1)
    is_min = (D <= left) & (D <= right)
    best = D.min(axis=1, keepdims=True)
    score = np.where(is_min & (D <= best + step * 1.01 + 1e-9), D, np.inf)
    k = min(max_starts, score.shape[1])
    idx = (
        np.argpartition(score, k - 1, axis=1)[:, :k] if k < score.shape[1] else np.argsort(score, 1)
    )
    chosen = np.take_along_axis(score, idx, axis=1)
    u0 = np.where(np.isfinite(chosen), us[idx], np.nan)
    v0 = np.where(np.isfinite(chosen), np.take_along_axis(t, idx, axis=1), np.nan)
    return u0, v0


def _kdtree_starts(
    grid: tuple[np.ndarray, np.ndarray],
    tree: cKDTree,
    cell: float,
    X: np.ndarray,
    max_starts: int,
    k: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``max_starts`` nearest grid samples that are not grid neighbours of each other.

    Every surface point lies within half a cell diagonal (``cell``, mm) of a sample, so a
    sample farther than the nearest one plus a diagonal cannot start the global minimum.
    """
    gu, gv = grid
    nv = gv.size
    k = min(k, gu.size * nv)
    dist, idx = tree.query(X, k=k)
    dist, idx = np.atleast_2d(dist), np.atleast_2d(idx)
    iu, iv = idx // nv, idx % nv
    chosen = np.zeros_like(idx, dtype=bool)
    chosen[:, 0] = True
    reach = dist <= dist[:, :1] + cell * 1.01
    for j in range(1, k):
        far = reach[:, j].copy()
        for i in range(j):
            near = (np.abs(iu[:, j] - iu[:, i]) <= 1) & (np.abs(iv[:, j] - iv[:, i]) <= 1)
            far &= ~(chosen[:, i] & near)
        chosen[:, j] = far & (chosen.sum(axis=1) < max_starts)
    u0 = np.where(chosen, gu[iu], np.nan)
    v0 = np.where(chosen, gv[iv], np.nan)
    order = np.argsort(~chosen, axis=1, kind="stable")[:, :max_starts]
    return np.take_along_axis(u0, order, 1), np.take_along_axis(v0, order, 1)


def _newton(
    surface: Surface, P: np.ndarray, u: np.ndarray, v: np.ndarray, gtol: float, max_iter: int
) -> tuple[np.ndarray, ...]:
    """Minimise |S(u, v) - P|^2 over the parameter box from (u, v); all arrays (n,).

    Returns u, v, converged, iterations and S, S_u, S_v (n, 3) at the final (u, v): the
    derivatives of a point's last iteration, which its final (u, v) are (no step follows)."""
    (u_lo, u_hi), (v_lo, v_hi) = surface.domain
    u, v = u.copy(), v.copy()
    n = u.size
    converged = np.zeros(n, dtype=bool)
    iters = np.zeros(n, dtype=int)
    S_end, Su_end, Sv_end = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    active = np.arange(n)
    for it in range(max_iter + 1):
        if active.size == 0:
            break
        uu, vv, p = u[active], v[active], P[active]
        d = surface.derivatives(uu, vv)
        S_end[active], Su_end[active], Sv_end[active] = d.S, d.Su, d.Sv
        r = d.S - p
        gu = np.einsum("ij,ij->i", d.Su, r)
        gv = np.einsum("ij,ij->i", d.Sv, r)
        nu_ = np.linalg.norm(d.Su, axis=1)
        nv_ = np.linalg.norm(d.Sv, axis=1)
        # A coordinate at a bound whose gradient pushes outward is held (active set).
        hold_u = ((uu <= u_lo) & (gu > 0)) | ((uu >= u_hi) & (gu < 0))
        hold_v = ((vv <= v_lo) & (gv > 0)) | ((vv >= v_hi) & (gv < 0))
        tan_u = np.where(hold_u, 0.0, np.abs(gu) / nu_)
        tan_v = np.where(hold_v, 0.0, np.abs(gv) / nv_)
        done = (tan_u < gtol) & (tan_v < gtol)
        converged[active[done]] = True
        iters[active] = it
        keep = ~done
        if it == max_iter or not keep.any():
            break
        active, uu, vv, p, r = active[keep], uu[keep], vv[keep], p[keep], r[keep]
        gu, gv, hold_u, hold_v = gu[keep], gv[keep], hold_u[keep], hold_v[keep]
        Su, Sv = d.Su[keep], d.Sv[keep]
        Huu = np.einsum("ij,ij->i", Su, Su) + np.einsum("ij,ij->i", d.Suu[keep], r)
        Huv = np.einsum("ij,ij->i", Su, Sv) + np.einsum("ij,ij->i", d.Suv[keep], r)
        Hvv = np.einsum("ij,ij->i", Sv, Sv) + np.einsum("ij,ij->i", d.Svv[keep], r)
        Guu = np.einsum("ij,ij->i", Su, Su)
        Guv = np.einsum("ij,ij->i", Su, Sv)
        Gvv = np.einsum("ij,ij->i", Sv, Sv)
        free_u, free_v = ~hold_u, ~hold_v
        both = free_u & free_v
        only_u, only_v = free_u & ~free_v, free_v & ~free_u
        # Far from the surface the Hessian can be indefinite: use Gauss-Newton there
        # (for a single free coordinate only its own curvature matters).
        indef = (Huu <= 0) | (Hvv <= 0) | (Huu * Hvv - Huv**2 <= 0)
        Auu, Auv, Avv = (np.where(indef, G, H) for G, H in ((Guu, Huu), (Guv, Huv), (Gvv, Hvv)))
        det = np.where(both, Auu * Avv - Auv**2, 1.0)
        du = np.where(both, -(Avv * gu - Auv * gv) / det, 0.0)
        dv = np.where(both, -(Auu * gv - Auv * gu) / det, 0.0)
        du = np.where(only_u, -gu / np.where(Huu > 0, Huu, Guu), du)
        dv = np.where(only_v, -gv / np.where(Hvv > 0, Hvv, Gvv), dv)
        f0 = np.einsum("ij,ij->i", r, r)
        slack = 1e-13 * (f0 + np.sqrt(f0) * np.abs(p).max(axis=1))
        move = np.linalg.norm(du[:, None] * Su + dv[:, None] * Sv, axis=1)
        step = np.ones_like(du)
        pending = np.arange(du.size)
        for _ in range(40):
            un = np.clip(uu[pending] + step[pending] * du[pending], u_lo, u_hi)
            vn = np.clip(vv[pending] + step[pending] * dv[pending], v_lo, v_hi)
            rn = surface.evaluate(un, vn) - p[pending]
            # Near the minimum f is flat to rounding, so a tiny Newton step is taken as it
            # is and a rounding-sized rise of f is not counted against a step.
            ok = (np.einsum("ij,ij->i", rn, rn) <= f0[pending] + slack[pending]) | (
                move[pending] < 1e-6
            )
            u[active[pending[ok]]] = un[ok]
            v[active[pending[ok]]] = vn[ok]
            pending = pending[~ok]
            if pending.size == 0:
                break
            step[pending] *= 0.5
    return u, v, converged, iters, S_end, Su_end, Sv_end


def signed_distance(
    surface: Surface,
    points: np.ndarray,
    *,
    gtol: float = 1e-9,
    max_iter: int = 50,
    boundary_tol: float = 1e-7,
    spacing: float | None = None,
    chunk: int = 32768,
    progress: Callable[[int, int], None] | None = None,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> FootPoints:
    """Foot points and signed distances of ``points`` : (n, 3) mm to ``surface``.

    gtol : tangential residual (mm) at which Newton stops; boundary_tol : a foot point on an
    edge counts as held by it when the residual still has this much (mm) outward along the
    surface; spacing : start-sampling step in mm (default: a fiftieth of the surface size,
    at most 2 mm); chunk : points per vectorised batch (bounds memory); progress :
    called as ``progress(done, total)`` after each batch; start : (u, v) (n,) each point's
    foot point a moment ago (a fit that moved the points by micrometres): Newton starts
    there alone, and a point it does not converge for gets the sampled starts.
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be an (n, 3) array, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("points contain NaN or infinity")
    if spacing is None:
        (u0, u1), (v0, v1) = surface.domain
        corners = surface.evaluate(
            np.array([u0, u1, u0, u1, (u0 + u1) / 2]), np.array([v0, v0, v1, v1, (v0 + v1) / 2])
        )
        size = np.ptp(corners, axis=0).max()
        spacing = float(np.clip(size / 50, 0.05, 2.0))
    ruled = isinstance(surface, RuledSurface)
    if ruled:
        us = surface.ruling_samples(spacing)
    else:
        grid = surface.sample_grid(spacing)
        G = np.meshgrid(*grid, indexing="ij")
        samples = surface.evaluate(G[0].ravel(), G[1].ravel()).reshape(*G[0].shape, 3)
        cell = np.linalg.norm(samples[1:, 1:] - samples[:-1, :-1], axis=-1).max()
        cell = max(cell, np.linalg.norm(samples[1:, :-1] - samples[:-1, 1:], axis=-1).max())
        tree = cKDTree(samples.reshape(-1, 3))
    parts = []
    n = P.shape[0]

    def starts(X):
        if ruled:
            return _ruled_starts(surface, X, us, max_starts=4)
        return _kdtree_starts(grid, tree, cell, X, max_starts=4)

    for lo in range(0, n, chunk):
        X = P[lo : lo + chunk]
        if start is None:
            parts.append(_solve_chunk(surface, X, *starts(X), gtol, max_iter, boundary_tol))
        else:
            U0 = np.asarray(start[0], float)[lo : lo + chunk, None]
            V0 = np.asarray(start[1], float)[lo : lo + chunk, None]
            fp = _solve_chunk(surface, X, U0, V0, gtol, max_iter, boundary_tol)
            redo = np.flatnonzero(~fp.converged)
            if redo.size:
                again = _solve_chunk(
                    surface, X[redo], *starts(X[redo]), gtol, max_iter, boundary_tol
                )
                for f in FootPoints.__dataclass_fields__:
                    getattr(fp, f)[redo] = getattr(again, f)
            parts.append(fp)
        if progress is not None:
            progress(min(lo + chunk, n), n)
    if not parts:
        parts.append(_solve_chunk(surface, P, np.zeros((0, 1)), np.zeros((0, 1)), gtol, 1, 0.0))
    fields = FootPoints.__dataclass_fields__
    return FootPoints(**{f: np.concatenate([getattr(x, f) for x in parts]) for f in fields})


def _solve_chunk(surface, X, U0, V0, gtol, max_iter, boundary_tol) -> FootPoints:
    n, m = U0.shape
    used = np.isfinite(U0)
    rows, cols = np.nonzero(used)
    u, v, conv, iters, S, Su, Sv = _newton(
        surface, X[rows], U0[rows, cols], V0[rows, cols], gtol, max_iter
    )
    f = np.einsum("ij,ij->i", S - X[rows], S - X[rows])
    # Prefer converged starts, then the smallest distance.
    key = np.full((n, m), np.inf)
    key[rows, cols] = f + np.where(conv, 0.0, 1e300)
    best = np.argmin(key, axis=1)
    sel = np.full((n, m), -1)
    sel[rows, cols] = np.arange(rows.size)
    k = sel[np.arange(n), best]
    u, v, conv, iters, S, Su, Sv = u[k], v[k], conv[k], iters[k], S[k], Su[k], Sv[k]
    (u_lo, u_hi), (v_lo, v_hi) = surface.domain
    r = S - X
    edge = (
        (u <= u_lo) * EDGE_U0
        + (u >= u_hi) * EDGE_U1
        + (v <= v_lo) * EDGE_V0
        + (v >= v_hi) * EDGE_V1
    ).astype(np.int8)
    # Outward tangential residual at an edge: the distance would keep falling off the box.
    tu = np.einsum("ij,ij->i", Su, r) / np.linalg.norm(Su, axis=1)
    tv = np.einsum("ij,ij->i", Sv, r) / np.linalg.norm(Sv, axis=1)
    held = (
        ((edge & EDGE_U0) > 0) & (tu > boundary_tol)
        | ((edge & EDGE_U1) > 0) & (tu < -boundary_tol)
        | ((edge & EDGE_V0) > 0) & (tv > boundary_tol)
        | ((edge & EDGE_V1) > 0) & (tv < -boundary_tol)
    )
    normal = unit_normals(Su, Sv, surface.outward)
    diff = X - S
    signed = np.einsum("ij,ij->i", diff, normal)
    return FootPoints(
        points=X.copy(),
        u=u,
        v=v,
        foot=S,
        normal=normal,
        distance=np.linalg.norm(diff, axis=1),
        signed=np.where(held, np.nan, signed),
        edge=edge,
        on_boundary=held,
        converged=conv,
        iterations=iters,
    )


def control_point_jacobian(surface: Surface, fp: FootPoints, held: str = "nan") -> sp.csr_array:
    """d signed / d control points: (n, 3 * n_ctrl) sparse, column 3 j + k for coordinate k
    of control point j (in the surface's control-vector order).

    First order, d(p, S(w + dw)) = d(p, S(w)) - n . (dS/dw) dw at the fixed foot point (the
    foot point's own shift is second order because it is stationary). Rows of points whose
    foot point did not converge hold NaN. Where an edge holds the foot point, ``held="nan"``
    gives NaN rows (no signed distance is defined there) and ``held="side"`` the derivative
    of :attr:`FootPoints.side_distance`: the unit vector to the point replaces n, which is
    exact to first order while the foot point stays on that edge.
    """
    if held not in ("nan", "side"):
        raise ValueError(f"held must be 'nan' or 'side', got {held!r}")
    M = sp.csr_array(surface.position_matrix(fp.u, fp.v))
    n_pts, n_ctrl = M.shape
    M.sort_indices()
    row = np.repeat(np.arange(n_pts), np.diff(M.indptr))
    direction = fp.normal
    if held == "side":
        to_point = (fp.points - fp.foot) / np.maximum(fp.distance, 1e-300)[:, None]
        side = np.sign(np.einsum("ij,ij->i", to_point, fp.normal))[:, None]
        direction = np.where(fp.on_boundary[:, None], side * to_point, fp.normal)
    vals = -(M.data[:, None] * direction[row])  # (nnz, 3)
    ok = fp.converged if held == "side" else fp.valid
    vals[~ok[row]] = np.nan
    cols = 3 * M.indices[:, None] + np.arange(3)
    indptr = np.concatenate([[0], np.cumsum(3 * np.diff(M.indptr))])
    return sp.csr_array((vals.ravel(), cols.ravel(), indptr), shape=(n_pts, 3 * n_ctrl))


def rigid_motion_jacobian(fp: FootPoints) -> np.ndarray:
    """d signed / d twist: (n, 6) rows [n, q x n] for the points moved by a small twist
    xi = (v, w) (mm, rad) in their own frame, p -> p + v + w x p.

    NaN rows where the foot point is not ``valid``.
    """
    J = np.hstack([fp.normal, np.cross(fp.foot, fp.normal)])
    J[~fp.valid] = np.nan
    return J
