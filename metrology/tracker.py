"""Simulated laser tracker with a T-probe: what a measuring arm reports for a surface.

The probe's ruby ball (radius r, 3 mm in the flank-milling paper) touches the surface; the
tracker reports the ball centre c = p + r n (p the contact point, n the outward normal) in
its own frame, with random error and occasional gross outliers.

Noise. Both accuracy figures are read as 95 % bounds on the length of the 3-D error:
- tracker: MPE = 15 um + 6 um/m of distance (the laser-tracker pose-control paper, Leica
  AT960);
- T-probe: 0.035 mm (the flank-milling paper).
For an isotropic Gaussian error with standard deviation sigma per axis, the 3-D length is
chi-distributed with 3 degrees of freedom and its 95 % quantile is 2.7955 sigma, so each
bound B gives sigma = B / 2.7955 per axis; the two add in quadrature. At 2 m that is
sigma = sqrt((0.027 / 2.7955)^2 + (0.035 / 2.7955)^2) = 0.0158 mm per axis.
Gross outliers (chips hitting the reflector, as the milling-ILC paper saw) displace a
point by 0.5 to 5 mm in a random direction at a configurable rate.
Units: mm, s; frames as named (world, tracker).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cam import se3
from cam.stats import CHI3_95

__all__ = ["CHI3_95", "ProbeResult", "Tracker", "sampling_grid"]


@dataclass(frozen=True, eq=False)
class Tracker:
    """A laser tracker with a T-probe.

    T_world_tracker : (4, 4) mm, the tracker's pose (unknown to the processing side);
    mpe_const, mpe_per_m : tracker MPE = mpe_const + mpe_per_m * distance / 1000 (mm);
    probe_accuracy : T-probe 95 % bound (mm); probe_radius : ruby ball radius (mm);
    outlier_rate : fraction of gross outliers; outlier_range : their size (mm);
    dt : seconds between two probings.
    """

    T_world_tracker: np.ndarray
    mpe_const: float = 0.015
    mpe_per_m: float = 0.006
    probe_accuracy: float = 0.035
    probe_radius: float = 3.0
    outlier_rate: float = 0.0
    outlier_range: tuple[float, float] = (0.5, 5.0)
    dt: float = 2.0

    def __post_init__(self) -> None:
        # The world file's reader names the file and line; this guards other callers.
        for name in ("mpe_const", "mpe_per_m", "probe_accuracy", "probe_radius"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"Tracker {name} must be a finite number >= 0 mm, got {v}")
        if not 0 <= self.outlier_rate < 1:
            raise ValueError(f"Tracker outlier_rate must lie in [0, 1), got {self.outlier_rate}")
        lo, hi = self.outlier_range
        if not (np.isfinite(hi) and 0 <= lo <= hi):
            raise ValueError(f"Tracker outlier_range must be 0 <= lo <= hi mm, got {lo}, {hi}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"Tracker dt must be a finite number > 0 s, got {self.dt}")

    def sigma(self, distance: np.ndarray) -> np.ndarray:
        """Standard deviation per axis (mm) of a probed point at ``distance`` mm."""
        mpe = self.mpe_const + self.mpe_per_m * np.asarray(distance, float) / 1000.0
        return np.hypot(mpe, self.probe_accuracy) / CHI3_95

    def probe(
        self,
        contact_world: np.ndarray,
        normal_world: np.ndarray,
        rng: np.random.Generator,
        t0: float = 0.0,
    ) -> ProbeResult:
        """Probe contact points (n, 3) with outward unit normals (n, 3), world frame."""
        p = np.asarray(contact_world, float)
        n = np.asarray(normal_world, float)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        centre_world = p + self.probe_radius * n
        T_tracker_world = se3.invert(self.T_world_tracker)
        centre = se3.apply(T_tracker_world, centre_world)
        sig = self.sigma(np.linalg.norm(centre, axis=1))
        noise = rng.standard_normal(centre.shape) * sig[:, None]
        outlier = rng.random(len(p)) < self.outlier_rate
        direction = rng.standard_normal(centre.shape)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        size = rng.uniform(*self.outlier_range, len(p))
        gross = np.where(outlier[:, None], direction * size[:, None], 0.0)
        return ProbeResult(
            measured=centre + noise + gross,
            true_centre=centre,
            outlier=outlier,
            t=t0 + self.dt * np.arange(len(p)),
        )

    def mpe_at(self, points_world: np.ndarray) -> np.ndarray:
        """(n,) mm: the stated accuracy (MPE, a 95 % bound of the 3-D error) of a reflector
        measured at points (n, 3), world frame: what the tracker's software exports as U95."""
        centre = se3.apply(se3.invert(self.T_world_tracker), np.asarray(points_world, float))
        return self.mpe_const + self.mpe_per_m * np.linalg.norm(centre, axis=1) / 1000.0

    def reflector(self, points_world: np.ndarray, rng: np.random.Generator) -> ProbeResult:
        """Measure reflectors (SMRs) at points (n, 3), world frame: the tracker's own
        error only (no T-probe, no ball radius), gross outliers at ``outlier_rate``
        (a broken beam, a knocked nest). Times: ``dt`` apart from 0; callers set theirs."""
        T_tracker_world = se3.invert(self.T_world_tracker)
        centre = se3.apply(T_tracker_world, np.asarray(points_world, float))
        mpe = self.mpe_at(points_world)
        noise = rng.standard_normal(centre.shape) * (mpe / CHI3_95)[:, None]
        outlier = rng.random(len(centre)) < self.outlier_rate
        direction = rng.standard_normal(centre.shape)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        size = rng.uniform(*self.outlier_range, len(centre))
        gross = np.where(outlier[:, None], direction * size[:, None], 0.0)
        return ProbeResult(
            centre + noise + gross, centre, outlier, self.dt * np.arange(len(centre))
        )


@dataclass(frozen=True, eq=False)
class ProbeResult:
    """Probed ball centres in the tracker frame: measured (n, 3) mm, the noise-free
    true_centre (n, 3), the outlier mask (n,) and time stamps t (n,) s."""

    measured: np.ndarray
    true_centre: np.ndarray
    outlier: np.ndarray
    t: np.ndarray


def sampling_grid(
    surface, n_u: int = 25, n_v: int = 7, inset: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """Uniform (u, v) sampling plan (u-major), kept ``inset`` mm (about a ball radius)
    inside the edges so that the ball touches the face, not its edge. Returns u, v (n,)."""
    (u0, u1), (v0, v1) = surface.domain
    # Parameter speeds along the middle of the surface turn the inset into parameters.
    um, vm = np.array([(u0 + u1) / 2]), np.array([(v0 + v1) / 2])
    d = surface.derivatives(um, vm)
    du = min(inset / np.linalg.norm(d.Su[0]), 0.25 * (u1 - u0))
    dv = min(inset / np.linalg.norm(d.Sv[0]), 0.25 * (v1 - v0))
    U, V = np.meshgrid(
        np.linspace(u0 + du, u1 - du, n_u), np.linspace(v0 + dv, v1 - dv, n_v), indexing="ij"
    )
    return U.ravel(), V.ravel()
