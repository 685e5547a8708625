"""Cut simulation by N-buffer (normal-vector dexels).

A dexel is a segment along the design surface's outward normal at a grid point p:
x(s) = p + s n for s in [-depth, allowance]; the stock before finishing fills it up to the
allowance (the radial depth of the finishing cut; or, for a recut of a machined surface,
per dexel the error that cut left, so that only what stands above it is cut again). Each
tool pose, a solid finite cylinder
(tip, unit axis towards the spindle, radius, flute length), removes the interval of every
dexel it crosses. The machined surface along a dexel is the top of the material still
joined to the part below it: h = min(allowance, the lowest entry point of any cut), clipped
to -depth. h is the signed error field e(u, v): positive = material left (undercut),
negative = gouge. Poses are culled exactly (see :func:`simulate_cut`), so the cost grows
with poses times nearby dexels. Units mm; part frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from cam.memo import memoized

__all__ = ["CutResult", "dexel_cylinder_entry", "simulate_cut"]


def dexel_cylinder_entry(
    p: np.ndarray, n: np.ndarray, tip: np.ndarray, axis: np.ndarray, R: np.ndarray, L: float
) -> np.ndarray:
    """Entry parameter s of the lines p + s n into solid finite cylinders, and +inf where a
    line misses its cylinder; all arrays broadcast to (..., 3) / (...) -> (...).

    The interval inside the infinite cylinder |(w + s n) x axis| <= R (w = p - tip) is
    intersected with the slab 0 <= (w + s n) . axis <= L; the entry is its lower end.
    """
    w = p - tip
    wk = np.einsum("...k,...k->...", w, axis)
    nk = np.einsum("...k,...k->...", n, axis)
    w_perp = w - wk[..., None] * axis
    n_perp = n - nk[..., None] * axis
    a = np.einsum("...k,...k->...", n_perp, n_perp)
    b = np.einsum("...k,...k->...", w_perp, n_perp)
    c = np.einsum("...k,...k->...", w_perp, w_perp) - R**2
    disc = b * b - a * c
    hit = disc >= 0
    root = np.sqrt(np.where(hit, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        s_in = np.where(a > 1e-15, (-b - root) / a, np.where(c <= 0, -np.inf, np.inf))
        s_out = np.where(a > 1e-15, (-b + root) / a, np.where(c <= 0, np.inf, -np.inf))
        # Slab along the axis; a line parallel to the end faces is in or out for all s.
        t0 = np.where(
            np.abs(nk) > 1e-15, (0.0 - wk) / nk, np.where((wk >= 0) & (wk <= L), -np.inf, np.inf)
        )
        t1 = np.where(
            np.abs(nk) > 1e-15, (L - wk) / nk, np.where((wk >= 0) & (wk <= L), np.inf, -np.inf)
        )
    lo = np.maximum(s_in, np.minimum(t0, t1))
    hi = np.minimum(s_out, np.maximum(t0, t1))
    return np.where(hit & (lo <= hi), lo, np.inf)


@dataclass(frozen=True, eq=False)
class CutResult:
    """Machined surface on a dexel grid: u (n_u,), v (n_v,); points, normals (n, 3) of the
    design surface (u-major); error (n,) mm, + undercut / - gouge; cut (n,) whether any
    pose reached the dexel; allowance (a number, or (n,) per dexel for a recut) and depth
    of the dexels, mm."""

    u: np.ndarray
    v: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    error: np.ndarray
    cut: np.ndarray
    allowance: float | np.ndarray
    depth: float

    @property
    def machined_points(self) -> np.ndarray:
        """(n, 3) points of the machined surface, p + e n."""
        return self.points + self.error[:, None] * self.normals

    def error_at(self, uv: np.ndarray) -> np.ndarray:
        """The error field (mm) at parameters uv : (k, 2), bilinear between dexels."""
        from scipy.interpolate import RegularGridInterpolator

        grid = self.error.reshape(self.u.size, self.v.size)
        return RegularGridInterpolator((self.u, self.v), grid)(np.asarray(uv, float))

    def mesh(self) -> trimesh.Trimesh:
        """The machined surface as a triangle mesh on the dexel grid."""
        nu, nv = self.u.size, self.v.size
        i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
        a = (i * nv + j).ravel()
        faces = np.concatenate(
            [np.column_stack([a, a + nv, a + nv + 1]), np.column_stack([a, a + nv + 1, a + 1])]
        )
        return trimesh.Trimesh(self.machined_points, faces, process=False)


@memoized()
def simulate_cut(
    design,
    tips: np.ndarray,
    axes: np.ndarray,
    radius: float | np.ndarray,
    flute_length: float,
    *,
    grid: tuple[int, int] = (200, 30),
    allowance: float | np.ndarray = 0.3,
    depth: float = 1.0,
    cull: bool = True,
    chunk: int = 2000,
    method: str = "exact",
) -> CutResult:
    """Machine the stock (design surface + ``allowance``) with tool poses (tips, axes :
    (m, 3), part frame; radius scalar or (m,) for worn or running-out tools, mm).
    ``allowance`` (n_u * n_v,) instead of a number: the stock per dexel (u-major), the
    surface an earlier cut on the same grid left (its ``error``): a recut in the same
    clamping removes only what stands above it (``method="exact"`` only).

    Culling (exact): a dexel, within half its length H of its midpoint, can only meet a
    cylinder whose axis passes within R + H of that midpoint; with axis samples spaced h,
    one of them then lies within R + H + h / 2. Only those pose-dexel pairs are evaluated.
    ``method="window"`` instead searches the pose sequence from the pose nearest each
    dexel (much faster for densely sampled paths, see :func:`_window_entries`). Memoised
    (:mod:`cam.memo`).
    """
    tips, axes = np.asarray(tips, float), np.asarray(axes, float)
    m = len(tips)
    R = np.broadcast_to(np.asarray(radius, float), (m,))
    L = float(flute_length)
    (u0, u1), (v0, v1) = design.domain
    u, v = np.linspace(u0, u1, grid[0]), np.linspace(v0, v1, grid[1])
    U, V = np.meshgrid(u, v, indexing="ij")
    d = design.derivatives(U.ravel(), V.ravel())
    P = d.S
    N = np.cross(d.Su, d.Sv) * design.outward
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    entry = np.full(len(P), np.inf)
    stock = np.asarray(allowance, float)
    if stock.ndim and stock.shape != (len(P),):
        raise ValueError(f"allowance per dexel must have shape ({len(P)},), got {stock.shape}")
    if stock.ndim and method != "exact":
        raise ValueError("a per-dexel allowance (a recut) needs method='exact'")
    top = np.broadcast_to(stock, (len(P),))  # the stock's top per dexel
    if method == "window":
        entry = _window_entries(P, N, tips, axes, R, L, allowance, depth, grid=tuple(grid))
    elif method != "exact":
        raise ValueError(f"method must be 'exact' or 'window', got {method!r}")
    elif not cull:
        batch = max(1, 2_000_000 // max(m, 1))
        for lo in range(0, len(P), batch):
            s = dexel_cylinder_entry(
                P[lo : lo + batch, None],
                N[lo : lo + batch, None],
                tips[None],
                axes[None],
                R[None],
                L,
            )
            # entries above the stock cut nothing
            s = np.where(s <= top[lo : lo + batch, None], s, np.inf)
            entry[lo : lo + batch] = s.min(axis=1)
    else:
        half = (top + depth) / 2
        mid = P + (top - half)[:, None] * N
        h = min(R.min() / 2, L / 4)
        n_s = int(np.ceil(L / h)) + 1
        sl = np.linspace(0.0, L, n_s)
        step = sl[1] - sl[0]
        samples = (tips[:, None, :] + sl[None, :, None] * axes[:, None, :]).reshape(-1, 3)
        tree = cKDTree(samples)
        reach = R.max() + half.max() + step / 2 + 1e-9
        # About three axis samples of a pose lie within reach of a dexel, and the entry
        # depends on the pose only: a (rows, m) mask keeps one pair per (dexel, pose).
        rows = max(1, min(chunk, _MASK_CELLS // max(m, 1)))
        for lo in range(0, len(P), rows):
            pairs = cKDTree(mid[lo : lo + rows]).sparse_distance_matrix(
                tree, reach, output_type="ndarray"
            )
            near = np.zeros((min(rows, len(P) - lo), m), bool)
            near[pairs["i"], pairs["j"] // n_s] = True
            i, j = np.nonzero(near)  # sorted by dexel
            if i.size == 0:
                continue
            g = lo + i
            s = dexel_cylinder_entry(P[g], N[g], tips[j], axes[j], R[j], L)
            s = np.where(s <= top[g], s, np.inf)
            first = np.flatnonzero(np.r_[True, i[1:] != i[:-1]])
            entry[g[first]] = np.minimum.reduceat(s, first)
    error = np.clip(np.minimum(entry, top), -depth, np.maximum(top, -depth))
    kept = float(stock) if not stock.ndim else stock.copy()
    return CutResult(u, v, P, N, error, np.isfinite(entry), kept, float(depth))


def _window_entries(
    P, N, tips, axes, R, L, allowance, depth, grid, stride=16, every=16, chunk=10000
):
    """Deepest entry per dexel by searching the pose sequence.

    Every ``every``-th column of the (n_u, n_v) dexel grid gets the full search: from the
    pose nearest the dexel a coarse scan every ``stride`` poses over the poses within
    reach, then every pose around the best coarse one. The dexels between take the pose
    interpolated from their two searched neighbours (u-major order, the path runs along u)
    and run the same two stages over ``_NEAR`` strides each side of it only; where the best
    coarse pose lies on that window's edge, or none cuts, they fall back to the full
    search. Assumes a path that passes
    each dexel once (entries fall and rise once along it) and cutting windows wider than
    the stride; tested against the exact method.
    """
    m = len(tips)
    n_u, n_v = grid
    half = (allowance + depth) / 2
    mid = P + (allowance - half) * N
    spacing = np.median(np.linalg.norm(np.diff(tips, axis=0), axis=1)) if m > 1 else 1.0
    reach = int(np.ceil((R.max() + half) / max(spacing, 1e-9))) + stride
    M = int(np.ceil(reach / stride))
    tree = cKDTree(tips + 0.5 * L * axes)
    coarse = np.arange(-M, M + 1) * stride
    fine = np.arange(-stride, stride + 1)

    def entries(idx, J):
        s = dexel_cylinder_entry(P[idx, None], N[idx, None], tips[J], axes[J], R[J], L)
        return np.where(s <= allowance, s, np.inf)

    def best_of(idx, J):
        s = entries(idx, J)
        k = np.argmin(s, axis=1)
        rows = np.arange(len(idx))
        return s[rows, k], J[rows, k], k

    def full(idx):
        """(entry, pose index) of dexels idx by the full search."""
        s_out, j_out = np.full(len(idx), np.inf), np.zeros(len(idx), np.int64)
        for lo in range(0, len(idx), chunk):
            g = idx[lo : lo + chunk]
            _, j0 = tree.query(mid[g], k=1)
            s1, jb, _ = best_of(g, np.clip(j0[:, None] + coarse[None], 0, m - 1))
            s2, jf, _ = best_of(g, np.clip(jb[:, None] + fine[None], 0, m - 1))
            take = s2 <= s1
            s_out[lo : lo + chunk] = np.where(take, s2, s1)
            j_out[lo : lo + chunk] = np.where(take, jf, jb)
        return s_out, j_out

    cols = np.unique(np.r_[np.arange(0, n_u, max(1, every)), n_u - 1])
    idx_full = (cols[:, None] * n_v + np.arange(n_v)[None]).ravel()
    out = np.full(len(P), np.inf)
    pose = np.zeros(len(P))
    out[idx_full], pose[idx_full] = full(idx_full)
    rest_u = np.setdiff1d(np.arange(n_u), cols)
    if rest_u.size == 0:
        return out
    # Seed: the pose interpolated in u between the searched columns, per v row.
    right = np.searchsorted(cols, rest_u)
    lu, ru = cols[right - 1], cols[right]
    f = (rest_u - lu) / (ru - lu)
    PJ = pose.reshape(n_u, n_v)
    ok = np.isfinite(out.reshape(n_u, n_v))
    seed = np.rint((1 - f)[:, None] * PJ[lu] + f[:, None] * PJ[ru]).astype(np.int64)
    both = ok[lu] & ok[ru]
    idx_rest = (rest_u[:, None] * n_v + np.arange(n_v)[None]).ravel()
    seed, both = seed.ravel(), both.ravel()
    retry = [idx_rest[~both]]
    go, sd = idx_rest[both], seed[both]
    near = np.arange(-_NEAR, _NEAR + 1) * stride
    for lo in range(0, len(go), chunk):
        g = go[lo : lo + chunk]
        # The full search's two stages, over a few strides around the seed only.
        s1, jb, k = best_of(g, np.clip(sd[lo : lo + chunk, None] + near[None], 0, m - 1))
        s2, _, _ = best_of(g, np.clip(jb[:, None] + fine[None], 0, m - 1))
        out[g] = np.minimum(s1, s2)
        retry.append(g[(k == 0) | (k == near.size - 1) | ~np.isfinite(s1)])
    retry = np.concatenate(retry)
    if retry.size:
        out[retry], _ = full(retry)
    return out


_NEAR = 4  # coarse strides each side of an interpolated seed
_MASK_CELLS = 1 << 22  # (dexel, pose) cells of the culling mask per chunk: 4 MB
