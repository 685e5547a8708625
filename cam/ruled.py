"""Ruled surfaces S(u, v) = (1 - v) p(u) + v q(u) on two B-spline curves.

The design surfaces of flank-milled parts and the tool-axis trajectory surfaces are of this
kind. p is the v = 0 curve, q the v = 1 curve; they share the u domain but may have their
own degree and knots. The control vector is ``vstack([p.control_points, q.control_points])``.
Units: mm; part frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from cam.bspline import BSplineCurve, BSplineSurface
from cam.surface import SurfaceDerivatives, surface_area, unit_normals

__all__ = ["RuledSurface", "RuledSurfaceFacts", "ruled_surface_facts"]


@dataclass(frozen=True, eq=False)
class RuledSurface:
    """S(u, v) = (1 - v) p(u) + v q(u), v in [0, 1].

    ``outward`` = +1 when the outward normal (pointing away from the material) is along
    S_u x S_v, -1 when it is opposite.
    """

    p: BSplineCurve
    q: BSplineCurve
    outward: int = 1

    def __post_init__(self) -> None:
        if self.p.control_points.shape[1] != 3 or self.q.control_points.shape[1] != 3:
            raise ValueError("ruled-surface curves must have 3-D control points")
        if self.p.domain != self.q.domain:
            raise ValueError(
                f"curves p and q have different domains {self.p.domain}, {self.q.domain}"
            )
        if self.outward not in (1, -1):
            raise ValueError("outward must be +1 or -1")

    @property
    def domain(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return self.p.domain, (0.0, 1.0)

    @property
    def n_ctrl(self) -> int:
        return self.p.n_ctrl + self.q.n_ctrl

    @property
    def control_points(self) -> np.ndarray:
        """(n_p + n_q, 3) stacked control points, mm."""
        return np.vstack([self.p.control_points, self.q.control_points])

    @cached_property
    def span_breaks_u(self) -> np.ndarray:
        return np.union1d(self.p.span_breaks, self.q.span_breaks)

    @property
    def span_breaks_v(self) -> np.ndarray:
        return np.array([0.0, 1.0])

    def _params(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        if np.any(~np.isfinite(v)) or np.any(v < 0) or np.any(v > 1):
            raise ValueError("ruled-surface parameter v must lie in [0, 1]")
        return u.ravel(), v.ravel()[:, None]

    def evaluate(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Points S(u, v) : (n, 3) for u, v : (n,) (or broadcastable)."""
        u, v = self._params(u, v)
        return (1 - v) * self.p.evaluate(u) + v * self.q.evaluate(u)

    def derivatives(self, u: np.ndarray, v: np.ndarray) -> SurfaceDerivatives:
        """S and its partials up to second order (S_vv = 0), each (n, 3)."""
        u, v = self._params(u, v)
        p, q = self.p.evaluate(u), self.q.evaluate(u)
        p1, q1 = self.p.evaluate(u, 1), self.q.evaluate(u, 1)
        p2, q2 = self.p.evaluate(u, 2), self.q.evaluate(u, 2)
        w = 1 - v
        return SurfaceDerivatives(
            S=w * p + v * q,
            Su=w * p1 + v * q1,
            Sv=q - p,
            Suu=w * p2 + v * q2,
            Suv=q1 - p1,
            Svv=np.zeros_like(p),
        )

    def normals(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Outward unit normals (n, 3)."""
        d = self.derivatives(u, v)
        return unit_normals(d.Su, d.Sv, self.outward)

    def position_matrix(self, u: np.ndarray, v: np.ndarray) -> sp.csr_array:
        """(n, n_p + n_q) sparse weights: S(u, v) = M @ control_points."""
        u, v = self._params(u, v)
        Bp = self.p.design_matrix(u).multiply(1 - v)
        Bq = self.q.design_matrix(u).multiply(v)
        return sp.csr_array(sp.hstack([Bp, Bq], format="csr"))

    def with_control_points(self, control_points: np.ndarray) -> RuledSurface:
        """Same knots and degrees with new stacked control points (n_p + n_q, 3)."""
        c = np.asarray(control_points, float).reshape(self.n_ctrl, 3)
        n = self.p.n_ctrl
        return RuledSurface(
            BSplineCurve(self.p.knots, c[:n], self.p.degree),
            BSplineCurve(self.q.knots, c[n:], self.q.degree),
            self.outward,
        )

    def ruling_samples(self, spacing: float) -> np.ndarray:
        """u values with neighbouring rulings about ``spacing`` apart (mm), at least 8.

        Also at least 4 per knot span plus every span break, but never more than 4 times the
        count the spacing asks for: the number of samples is bounded by the surface's size
        over ``spacing``, not by its number of control points.
        """
        b = self.span_breaks_u
        u_fine = np.linspace(b[0], b[-1], 64 * (b.size - 1) + 1)
        chord = np.maximum(
            np.linalg.norm(np.diff(self.p.evaluate(u_fine), axis=0), axis=1),
            np.linalg.norm(np.diff(self.q.evaluate(u_fine), axis=0), axis=1),
        )
        cum = np.concatenate([[0.0], np.cumsum(chord)])
        n_len = int(np.ceil(cum[-1] / spacing))
        n = max(n_len, min(4 * (b.size - 1), 4 * n_len), 8)
        u = np.interp(np.linspace(0, cum[-1], n + 1), cum, u_fine)
        # Breaks denser than the samples add nothing the spacing bound needs.
        return np.union1d(u, b) if b.size <= n + 1 else u

    def sample_grid(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        length = np.linalg.norm(self.q.control_points.mean(0) - self.p.control_points.mean(0))
        nv = max(int(np.ceil(length / spacing)) + 1, 5)
        return self.ruling_samples(spacing), np.linspace(0.0, 1.0, nv)

    def to_bspline_surface(self) -> BSplineSurface:
        """The same surface as a degree-(k, 1) tensor-product B-spline (curves must share
        degree and knots)."""
        if self.p.degree != self.q.degree or not np.array_equal(self.p.knots, self.q.knots):
            raise ValueError("p and q need the same degree and knots for a tensor-product form")
        c = np.stack([self.p.control_points, self.q.control_points], axis=1)
        return BSplineSurface(
            self.p.knots, np.array([0.0, 0.0, 1.0, 1.0]), c, self.p.degree, 1, self.outward
        )

    def ruling_lengths(self, u: np.ndarray) -> np.ndarray:
        """|q(u) - p(u)| : (n,), mm."""
        u = np.asarray(u, float)
        return np.linalg.norm(self.q.evaluate(u) - self.p.evaluate(u), axis=-1)

    def twist(self, u: np.ndarray) -> np.ndarray:
        """Signed angle (rad) between the normals at the two ends of each ruling, (n,).

        Zero along every ruling of a developable surface; the sign is that of the rotation
        about the ruling direction q - p.
        """
        u = np.asarray(u, float)
        e = self.q.evaluate(u) - self.p.evaluate(u)
        n0 = np.cross(self.p.evaluate(u, 1), e)
        n1 = np.cross(self.q.evaluate(u, 1), e)
        e_hat = e / np.linalg.norm(e, axis=-1, keepdims=True)
        sin = np.einsum("ij,ij->i", np.cross(n0, n1), e_hat)
        cos = np.einsum("ij,ij->i", n0, n1)
        return np.arctan2(sin, cos)


@dataclass(frozen=True)
class RuledSurfaceFacts:
    """Geometry facts of a ruled surface (mm, mm^2, degrees as labelled)."""

    area_mm2: float
    p_length_mm: float
    q_length_mm: float
    ruling_length_min_mm: float
    ruling_length_max_mm: float
    ruling_length_mean_mm: float
    twist_max_abs_deg: float
    twist_at_ends_deg: tuple[float, float]
    twist_rate_max_deg_per_mm: float
    developable: bool
    bbox_min_mm: tuple[float, float, float]
    bbox_max_mm: tuple[float, float, float]

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def ruled_surface_facts(surface: RuledSurface, n: int = 401) -> RuledSurfaceFacts:
    """Area, boundary-curve lengths, ruling lengths and the twist along the rulings.

    The twist rate is the twist angle per mm of mid-curve arc length; ``developable`` is
    true when no ruling turns the normal by more than 1e-6 degrees.
    """
    (u0, u1), _ = surface.domain
    u = np.linspace(u0, u1, n)
    lengths = surface.ruling_lengths(u)
    tw = np.degrees(surface.twist(u))
    mid = 0.5 * (surface.p.evaluate(u) + surface.q.evaluate(u))
    arc = np.linalg.norm(np.diff(mid, axis=0), axis=1)
    rate = np.abs(np.diff(tw)) / np.maximum(arc, 1e-12)
    pts = surface.evaluate(*[a.ravel() for a in np.meshgrid(u, np.linspace(0, 1, 21))])
    return RuledSurfaceFacts(
        area_mm2=surface_area(surface),
        p_length_mm=surface.p.length(),
        q_length_mm=surface.q.length(),
        ruling_length_min_mm=float(lengths.min()),
        ruling_length_max_mm=float(lengths.max()),
        ruling_length_mean_mm=float(lengths.mean()),
        twist_max_abs_deg=float(np.abs(tw).max()),
        twist_at_ends_deg=(float(tw[0]), float(tw[-1])),
        twist_rate_max_deg_per_mm=float(rate.max()),
        developable=bool(np.abs(tw).max() < 1e-6),
        bbox_min_mm=tuple(float(x) for x in pts.min(axis=0)),
        bbox_max_mm=tuple(float(x) for x in pts.max(axis=0)),
    )
