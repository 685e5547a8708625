"""Alignment of measured points to the part: probe-radius compensation, coarse alignment
(datum planes or labelled reference points) and fine alignment (point to surface).

Frames and units. Measured points are ball centres in the tracker frame, mm. Every
alignment returns ``T_part_tracker`` (4, 4): it maps tracker coordinates to part (design)
coordinates, ``y = R x + t``.

Probe radius. The tracker reports the centre c of the probe's ball (radius r), which
touches the surface on its outward side: c = p + r n. So a centre's distance to the design
surface is d(c, S) = e + r for a surface error e, and fitting uses the residual
d(c, S) - r; :func:`compensate_probe` gives the contact points c - r n. Datum points are
ball centres too: the plane through them is the datum face moved by r along its outward
normal.

Twist coordinates. A pose near the estimate T is written exp(xi) @ T with
xi = (v, w) = (tx, ty, tz, rx, ry, rz) in mm and rad: a left perturbation in the part
frame that moves a part-frame point y to about y + v + w x y (rotation about the part
frame's origin). Locked degrees of freedom, the Jacobian and the 6x6 covariance all refer
to these coordinates: the true pose is exp(xi) @ T_part_tracker with xi ~ N(0, covariance).

How well a point set fixes the pose. For a twist xi, the points' displacements are
G_i xi = v + w x q_i and the distances change by n_i . G_i xi, so the ratio
lambda = sum (n_i . G_i xi)^2 / sum |G_i xi|^2 (in [0, 1]) is the fraction of a motion that
the measurement sees. Its smallest value over the free twists (a generalised eigenvalue
problem) measures the weakest direction without mixing mm and rad: 0 for a surface that
slides onto itself (a cylinder turning about or moving along its axis).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
import scipy.linalg
from scipy.stats import norm
from scipy.stats import t as student_t

from cam import se3
from cam.distance import FootPoints, rigid_motion_jacobian, signed_distance
from cam.part import DatumPlane, Part
from cam.surface import Surface
from metrology.importers import FEATURE_SURFACE
from metrology.points import PointSet

__all__ = [
    "DOF_NAMES",
    "ROLES",
    "AlignmentResult",
    "CoarseAlignment",
    "DatumFit",
    "PlaneFit",
    "Status",
    "align",
    "coarse_align_datums",
    "coarse_align_references",
    "compensate_probe",
    "fine_align",
    "fit_plane",
    "free_dofs",
    "rigid_fit",
    "robust_sigma",
    "surface_residuals",
]

DOF_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
ROLES = ("primary", "secondary", "tertiary")
_FTOL = 1e-10  # relative cost decrease below which a solve has converged
_MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4): MAD of a normal distribution -> sigma


class Status(StrEnum):
    """Outcome of an alignment: SUCCESS; PARTIAL (a result, with a reason to check it);
    FAILURE (no usable result; the transform is the start)."""

    SUCCESS = "SUCCESS"
    PARTIAL = "PARTIAL"
    FAILURE = "FAILURE"


def _ro(a, dtype=float) -> np.ndarray:
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


# --- planes and frames ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PlaneFit:
    """Least-squares plane through k points.

    point : (3,) centroid, mm; normal : (3,) unit normal; residuals : (k,) signed
    distances of the points to the plane, mm; rms : RMS residual, mm; flatness : max - min
    residual (the form error of the fitted points), mm; count : k.
    """

    point: np.ndarray
    normal: np.ndarray
    residuals: np.ndarray
    rms: float
    flatness: float
    count: int


def fit_plane(points: np.ndarray, *, towards: np.ndarray | None = None) -> PlaneFit:
    """Total-least-squares plane (SVD) through ``points`` : (k, 3) mm, k >= 3.

    The normal is the right singular vector of the smallest singular value; ``towards``
    : (3,) flips it to the side of that vector (n . towards > 0). ValueError for fewer
    than 3 points or collinear ones.
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3:
        raise ValueError(f"a plane needs at least 3 points of shape (k, 3), got {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("plane points contain NaN or infinity")
    c = P.mean(axis=0)
    _, s, Vt = np.linalg.svd(P - c, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise ValueError(f"the {len(P)} plane points are collinear: they do not fix a plane")
    n = Vt[2]
    if towards is not None and n @ np.asarray(towards, float) < 0:
        n = -n
    r = (P - c) @ n
    return PlaneFit(_ro(c), _ro(n), _ro(r), float(np.sqrt(np.mean(r**2))), float(np.ptp(r)), len(P))


def _least_median_residuals(P: np.ndarray) -> np.ndarray:
    """Residuals (k,) mm of the points P : (k, 3) to whichever of their plane and its k
    leave-one-out planes has the smallest median absolute residual. One gross outlier tilts
    the least-squares plane so that every residual grows and the robust sigma with them
    (masking: a 1.3 mm outlier on a 12-point face stood at 3.8 sigmas); the plane fitted
    without it does not."""
    k = len(P)
    planes = [fit_plane(P)] + [fit_plane(np.delete(P, i, axis=0)) for i in range(k)]
    res = np.array([(P - pl.point) @ pl.normal for pl in planes])  # (k + 1, k)
    return res[np.argmin(np.median(np.abs(res), axis=1))]


def _deleted_t(P: np.ndarray, i: int) -> float:
    """Studentised deleted residual of point i of P : (k, 3) against the plane of the
    others: its distance over the others' residual sigma (k - 4 degrees of freedom) times
    sqrt(1 + x' (X'X)^-1 x), the spread of a new point's residual at its place in the
    plane (X: 1 and the two in-plane coordinates of the others)."""
    Q = np.delete(P, i, axis=0)
    c = Q.mean(axis=0)
    _, _, Vt = np.linalg.svd(Q - c, full_matrices=False)
    X = np.column_stack([np.ones(len(Q)), (Q - c) @ Vt[:2].T])
    x = np.r_[1.0, (P[i] - c) @ Vt[:2].T]
    r = (Q - c) @ Vt[2]
    sigma = np.sqrt(r @ r / max(len(Q) - 3, 1))
    lev = x @ np.linalg.solve(X.T @ X, x)
    return float(((P[i] - c) @ Vt[2]) / max(sigma * np.sqrt(1.0 + lev), 1e-12))


def _gram_schmidt(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(3, 3) with orthonormal columns from a, b, c in this order of priority (columns may
    form a left-handed frame if a, b, c do)."""
    e1 = a / np.linalg.norm(a)
    e2 = b - (b @ e1) * e1
    e2 /= np.linalg.norm(e2)
    e3 = c - (c @ e1) * e1 - (c @ e2) * e2
    e3 /= np.linalg.norm(e3)
    return np.column_stack([e1, e2, e3])


def _intersection(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(3,) common point of three planes n_i . x = n_i . p_i."""
    return np.linalg.solve(normals, np.einsum("ij,ij->i", normals, points))


@dataclass(frozen=True, eq=False)
class DatumFit:
    """One measured datum plane, tracker frame.

    name, role : as in the part file; centres : the plane through the ball centres (its
    normal oriented outward, away from the part); face_point : (3,) a point of the datum
    face itself, the centres' centroid moved back by the probe radius, mm; normal : (3,)
    outward unit normal.
    """

    name: str
    role: str
    centres: PlaneFit
    face_point: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True, eq=False)
class CoarseAlignment:
    """A coarse alignment: T_part_tracker (4, 4); method ``datum_planes`` or
    ``reference_points``; residuals (k,) mm (plane residuals of the datum points in datum
    order, or distances of the aligned reference points to their nominal positions);
    rms, max_abs : mm; labels (k,) of the points used; planes : the fitted datums (empty
    for reference points); angle_errors : (3,) rad, measured minus CAD angle between the
    primary-secondary, primary-tertiary and secondary-tertiary normals (empty for
    reference points); status and message; rejected : labels of datum points dropped as
    gross outliers."""

    T_part_tracker: np.ndarray
    method: str
    residuals: np.ndarray
    rms: float
    max_abs: float
    labels: tuple[str, ...]
    planes: tuple[DatumFit, ...]
    angle_errors: np.ndarray
    status: Status
    message: str
    rejected: tuple[str, ...] = ()


def _pair_angles(N: np.ndarray) -> np.ndarray:
    """(3,) angles (rad) between rows 0-1, 0-2, 1-2 of unit vectors N (3, 3)."""
    pairs = ((0, 1), (0, 2), (1, 2))
    return np.array([np.arccos(np.clip(N[i] @ N[j], -1.0, 1.0)) for i, j in pairs])


def coarse_align_datums(
    points: PointSet,
    datums: Sequence[DatumPlane],
    *,
    angle_tolerance: float = np.radians(1.0),
    reject: float | None = 4.0,
) -> CoarseAlignment:
    """T_part_tracker from the points on the three datum faces (features ``datum_<name>``).

    Gross outliers among a face's points are dropped and the plane refitted, while at
    least four points remain. With 8 points or more, one at a time: the point farthest
    from the least-median plane (see :func:`_least_median_residuals`) goes when its
    studentised distance to the plane of the others (:func:`_deleted_t`) is beyond the
    t quantile of a normal tail of ``reject`` sigmas; with fewer, points beyond ``reject``
    robust sigmas (median absolute residual) of the plane. Their labels are listed in
    ``rejected`` (None keeps every point).

    Each face: a least-squares plane through its ball centres (tracker frame, mm), oriented
    outward (away from all the other measured points, which lie on the workblank behind
    the face) and moved back by the probe radius to the face. The frame: primary normal,
    then the secondary and tertiary normals made orthogonal to it (Gram-Schmidt in the
    order of the part's datum roles), origin at the intersection of the three faces; the
    same construction on the part file's datum planes gives the CAD frame, and
    T_part_tracker maps one onto the other. PARTIAL when the measured angles between the
    normals differ from the CAD angles by more than ``angle_tolerance`` rad (mislabelled
    points or a workblank other than the part file's). ValueError when a plane has fewer
    than 3 points, the side cannot be told, or the measured frame is the CAD frame's
    mirror image (features swapped).
    """
    by_role = {d.role: d for d in datums}
    if sorted(by_role) != sorted(ROLES):
        raise ValueError(f"need one primary, secondary and tertiary datum, got {sorted(by_role)}")
    r = points.probe_radius
    feats = np.array(points.features)
    fits, used, res, dropped = [], [], [], []
    for role in ROLES:
        d = by_role[role]
        mask = feats == f"datum_{d.name}"
        if mask.sum() < 3:
            raise ValueError(
                f"datum plane {d.name} ({role}) has {int(mask.sum())} points; at least 3 needed"
            )
        if (~mask).sum() == 0:
            raise ValueError(f"no points besides datum plane {d.name}: cannot tell its outside")
        inside = points.xyz[~mask].mean(axis=0)
        keep = np.flatnonzero(mask)
        plane = fit_plane(points.xyz[keep])
        while reject is not None and keep.size >= 8:
            # The worst point by the least-median plane, then tested by its studentised
            # deleted residual at the t quantile of the normal tail beyond ``reject``.
            worst = int(np.argmax(np.abs(_least_median_residuals(points.xyz[keep]))))
            t_max = student_t.isf(norm.sf(reject), keep.size - 4)
            if abs(_deleted_t(points.xyz[keep], worst)) <= t_max:
                break
            dropped.append(points.labels[keep[worst]])
            keep = np.delete(keep, worst)
            plane = fit_plane(points.xyz[keep])
        while reject is not None and 4 < keep.size < 8:
            # Too few points for the others' spread to mean much: the median rule.
            res_k = plane.residuals
            sigma = 1.4826 * np.median(np.abs(res_k - np.median(res_k)))
            bad = np.abs(res_k) > reject * max(sigma, 1e-9)
            if not bad.any() or keep.size - bad.sum() < 4:
                break
            dropped += [points.labels[i] for i in keep[bad]]
            keep = keep[~bad]
            plane = fit_plane(points.xyz[keep])
        mask = np.zeros_like(mask)
        mask[keep] = True
        side = (inside - plane.point) @ plane.normal
        if abs(side) <= 1e-9:
            raise ValueError(f"cannot tell the outside of datum plane {d.name}")
        if side > 0:  # the normal must point away from the part's other points
            plane = fit_plane(points.xyz[mask], towards=-plane.normal)
        face = plane.point - r * plane.normal
        fits.append(DatumFit(d.name, role, plane, _ro(face), plane.normal))
        used += [points.labels[i] for i in np.flatnonzero(mask)]
        res.append(plane.residuals)
    N_meas = np.array([f.normal for f in fits])
    N_cad = np.array([by_role[role].normal for role in ROLES])
    F_meas, F_cad = _gram_schmidt(*N_meas), _gram_schmidt(*N_cad)
    if np.linalg.det(F_meas) * np.linalg.det(F_cad) < 0:
        raise ValueError(
            "the measured datum planes form the mirror image of the part file's frame: "
            "check which points belong to which datum"
        )
    R = F_cad @ F_meas.T
    o_meas = _intersection(N_meas, np.array([f.face_point for f in fits]))
    o_cad = _intersection(N_cad, np.array([by_role[role].point for role in ROLES]))
    T = se3.from_rotation_translation(R, o_cad - R @ o_meas)
    angle_err = _pair_angles(N_meas) - _pair_angles(N_cad)
    residuals = np.concatenate(res)
    worst = float(np.abs(angle_err).max())
    status = Status.SUCCESS if worst <= angle_tolerance else Status.PARTIAL
    flat = ", ".join(f"{f.name} {f.centres.flatness * 1000:.1f} um" for f in fits)
    message = (
        f"datum planes fitted (flatness {flat}); largest angle error {np.degrees(worst):.3f} deg"
    )
    if status is Status.PARTIAL:
        message += (
            f" exceeds {np.degrees(angle_tolerance):.3g} deg: check the datum features and "
            "the workblank"
        )
    return CoarseAlignment(
        _ro(T),
        "datum_planes",
        _ro(residuals),
        float(np.sqrt(np.mean(residuals**2))),
        float(np.abs(residuals).max()),
        tuple(used),
        tuple(fits),
        _ro(angle_err),
        status,
        message,
        tuple(dropped),
    )


def rigid_fit(source: np.ndarray, target: np.ndarray, *, collinear_tol: float = 1e-3) -> np.ndarray:
    """T_target_source (4, 4): the rotation and translation (no scale, no reflection) that
    best maps ``source`` : (n, 3) onto ``target`` : (n, 3) in least squares (Kabsch /
    Umeyama). ValueError for n < 3 or points that are (nearly) collinear: the second
    singular value of the centred points below ``collinear_tol`` times the first.
    """
    P, Q = np.asarray(source, float), np.asarray(target, float)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"source and target must both be (n, 3), got {P.shape} and {Q.shape}")
    if len(P) < 3:
        raise ValueError(f"a rigid fit needs at least 3 points, got {len(P)}")
    mp, mq = P.mean(axis=0), Q.mean(axis=0)
    for name, X in (("source", P - mp), ("target", Q - mq)):
        s = np.linalg.svd(X, compute_uv=False)
        if s[0] == 0 or s[1] < collinear_tol * s[0]:
            raise ValueError(
                f"the {name} points are collinear (singular values {s[0]:.3g}, {s[1]:.3g}): "
                "the rotation about their line is not fixed"
            )
    U, _, Vt = np.linalg.svd((P - mp).T @ (Q - mq))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return se3.from_rotation_translation(R, mq - R @ mp)


def coarse_align_references(
    points: PointSet, references: Mapping[str, Sequence[float]], *, collinear_tol: float = 1e-3
) -> CoarseAlignment:
    """T_part_tracker from labelled reference points: ``references`` maps a label of
    ``points`` to the nominal part-frame position (3,) mm of what was measured (e.g. a
    tooling-ball or nest centre: no probe compensation applies). At least 3, not collinear
    (see :func:`rigid_fit`); ValueError for a label that is not in the points."""
    index = {lab: i for i, lab in enumerate(points.labels)}
    missing = [lab for lab in references if lab not in index]
    if missing:
        raise ValueError(f"reference label(s) not among the measured points: {missing}")
    labels = tuple(references)
    src = points.xyz[[index[lab] for lab in labels]]
    dst = np.array([references[lab] for lab in labels], dtype=float).reshape(-1, 3)
    T = rigid_fit(src, dst, collinear_tol=collinear_tol)
    dist = np.linalg.norm(se3.apply(T, src) - dst, axis=1)
    return CoarseAlignment(
        _ro(T),
        "reference_points",
        _ro(dist),
        float(np.sqrt(np.mean(dist**2))),
        float(dist.max()),
        labels,
        (),
        _ro([]),
        Status.SUCCESS,
        f"{len(labels)} reference points, RMS distance {np.sqrt(np.mean(dist**2)):.4f} mm",
    )


# --- probe compensation -----------------------------------------------------------------


def surface_residuals(
    surface: Surface, centres: np.ndarray, probe_radius: float, fp: FootPoints | None = None
) -> np.ndarray:
    """(n,) d(c, S) - r, mm: the surface error seen by each ball centre ``centres`` : (n, 3)
    (part frame, mm); NaN where no signed distance is defined (foot point held by an edge
    or not converged). ``fp``: the centres' foot points, if already computed."""
    fp = signed_distance(surface, centres) if fp is None else fp
    return np.where(fp.valid, fp.signed - probe_radius, np.nan)


def compensate_probe(
    surface: Surface, centres: np.ndarray, probe_radius: float, fp: FootPoints | None = None
) -> np.ndarray:
    """(n, 3) contact points c - r n, mm, part frame: each ball centre ``centres`` : (n, 3)
    moved back by the probe radius along the outward normal at its foot point; NaN rows
    where the foot point is not valid. The contact point lies at distance d(c, S) - r from
    the surface, along the same normal."""
    fp = signed_distance(surface, centres) if fp is None else fp
    contact = fp.points - probe_radius * fp.normal
    return np.where(fp.valid[:, None], contact, np.nan)


# --- fine alignment ----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """Fine alignment of ball centres to a surface.

    T_part_tracker : (4, 4) the estimate; T_initial : (4, 4) the start; labels : (n,) the
    surface points; residuals : (n,) d(c, S) - r at the estimate, mm, NaN where excluded
    (foot point on the surface boundary or not converged); used : (n,) the points in the
    final fit; rejected : labels rejected as outliers; excluded : labels of the other
    points left out: without a signed distance at the estimate (foot point held by the
    surface's edge, or not converged) or going on and off an edge during the solve;
    n_excluded : their number; rms, max_abs : of the used residuals, mm;
    sigma : estimated standard deviation of one residual, mm; covariance : (6, 6) of the
    twist xi = (tx, ty, tz, rx, ry, rz) (mm, rad; see the module docstring), zero for
    locked degrees of freedom, inf on the diagonal (NaN beside it) for unconstrained
    ones; free : names of the free degrees of freedom; weakest : (6,) the least
    constrained free twist, scaled to move the points by 1 mm RMS; weakest_fraction : the
    fraction of that motion the distances see (in [0, 1]); weakest_std : 1-sigma RMS
    displacement along it, mm; iterations : Levenberg-Marquardt iterations (all rounds);
    rounds : solves (outlier rejection / Huber scale updates); history : (iterations + 1,)
    RMS of the used residuals after each accepted step, mm; status, message; coarse : the
    coarse alignment it started from, if any.
    """

    T_part_tracker: np.ndarray
    T_initial: np.ndarray
    labels: tuple[str, ...]
    residuals: np.ndarray
    used: np.ndarray
    rejected: tuple[str, ...]
    excluded: tuple[str, ...]
    n_excluded: int
    rms: float
    max_abs: float
    sigma: float
    covariance: np.ndarray
    free: tuple[str, ...]
    weakest: np.ndarray
    weakest_fraction: float
    weakest_std: float
    iterations: int
    rounds: int
    history: np.ndarray
    status: Status
    message: str
    coarse: CoarseAlignment | None = None


def free_dofs(lock: Sequence[str | int] = ()) -> np.ndarray:
    """(k,) indices of the free twist coordinates when the names (``tx`` ... ``rz``) or
    indices (0-5) in ``lock`` are held."""
    held = set()
    for item in lock:
        if isinstance(item, str) and item in DOF_NAMES:
            held.add(DOF_NAMES.index(item))
        elif isinstance(item, (int, np.integer)) and not isinstance(item, bool) and 0 <= item < 6:
            held.add(int(item))
        else:
            raise ValueError(f"cannot lock {item!r}: use {', '.join(DOF_NAMES)} or 0-5")
    return np.array([i for i in range(6) if i not in held], dtype=int)


def robust_sigma(residuals: np.ndarray) -> float:
    """1.4826 x the median absolute deviation from the median: the standard deviation of
    normal data, unmoved by up to half the values being outliers; NaNs ignored."""
    r = np.asarray(residuals, float)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return float("nan")
    return float(_MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


def _evaluate(surface, X, T, radius, near=None) -> tuple[FootPoints, np.ndarray]:
    """Foot points of the centres X (n, 3, tracker) mapped by T, and d - r (NaN invalid).
    ``near`` (T0, fp0): the foot points at a transform T0 close by; where T moves no point
    by more than 0.1 mm from it, Newton starts from them (the sampled starts took a third
    of a 1e5-point alignment)."""
    P = se3.apply(T, X)
    start = None
    if near is not None and np.abs(P - se3.apply(near[0], X)).max() < 0.1:
        start = (near[1].u, near[1].v)
    fp = signed_distance(surface, P, start=start)
    return fp, np.where(fp.valid, fp.signed - radius, np.nan)


def _rho(r: np.ndarray, delta: float | None) -> float:
    """Sum of the loss: r^2 / 2, or Huber's (quadratic inside delta, linear outside)."""
    if delta is None:
        return float(0.5 * r @ r)
    a = np.abs(r)
    return float(np.sum(np.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))))


def _weights(r: np.ndarray, delta: float | None) -> np.ndarray:
    """IRLS weights psi(r) / r: 1, or min(1, delta / |r|) for Huber."""
    if delta is None:
        return np.ones_like(r)
    return np.minimum(1.0, delta / np.maximum(np.abs(r), 1e-300))


@dataclass(frozen=True, eq=False)
class _Solve:
    T: np.ndarray
    fp: FootPoints
    res: np.ndarray
    iterations: int
    converged: bool
    last_step: float
    history: list[float]
    failure: str
    left: bool = False  # points of the set lost their signed distance on the last step


def _side_jacobian(fp: FootPoints) -> np.ndarray:
    """(n, 6) d side_distance / d twist: the rigid-motion rows [n, q x n] where a signed
    distance is defined, and [u, p x u] (u the unit vector from the foot point to the
    point, signed by the side) where an edge holds the foot point: there the distance is
    the Euclidean distance to the edge point, which to first order moves with u."""
    J = rigid_motion_jacobian(fp)
    held = ~fp.valid
    if held.any():
        d = fp.points[held] - fp.foot[held]
        dist = np.linalg.norm(d, axis=1)
        side = np.where(np.einsum("ij,ij->i", d, fp.normal[held]) < 0, -1.0, 1.0)
        u = np.where(
            (dist > 1e-12)[:, None],
            side[:, None] * d / np.maximum(dist, 1e-300)[:, None],
            fp.normal[held],
        )
        J[held] = np.hstack([u, np.cross(fp.points[held], u)])
    return J


def _lm(surface, X, T, radius, E, use, delta, max_iter, xtol, start=None) -> _Solve:
    """Levenberg-Marquardt on the free twist coordinates E (6, k) from T over the fixed
    set of points ``use`` (n,); ``start``: (fp, res) already evaluated at T. Stops when a
    step moves no point by ``xtol`` mm, lowers the cost by less than a fraction 1e-10 of
    it, or leaves a point of the set without a signed distance (``left``).

    The cost is sum rho(side_distance - r) over the set: the signed distance where one is
    defined, and for a point that a step pushes off the surface's edge its distance to
    the edge (:attr:`FootPoints.side_distance`, continuous), so no step can lower the cost
    by losing points, and the set does not change during a solve (which would make the
    steps cycle). A step is taken when it does not raise the cost. The damping is
    Marquardt's diag(J^T W J) plus 1e-6 of the displacement metric's diagonal (directions
    the points cannot see stay damped).
    """
    fp, res = _evaluate(surface, X, T, radius) if start is None else start
    lam, it, step_size, history = 1e-4, 0, np.inf, []
    k = E.shape[1]
    if use.sum() < max(k, 1):
        return _Solve(T, fp, res, it, False, step_size, [np.nan], "too few valid points")
    r = fp.side_distance[use] - radius
    while True:
        history.append(float(np.sqrt(np.mean(r**2))))
        if it >= max_iter:
            return _Solve(T, fp, res, it, False, step_size, history, "")
        J = _side_jacobian(fp)[use] @ E  # (m, k)
        w = _weights(r, delta)
        Jw = J * w[:, None]
        H, g = Jw.T @ J, Jw.T @ r
        Y = fp.points[use]
        D = np.diag(H) + 1e-6 * np.diag(E.T @ _displacement_metric(Y) @ E)
        old = _rho(r, delta)
        while True:
            try:
                dz = -np.linalg.solve(H + lam * np.diag(D), g)
            except np.linalg.LinAlgError:
                dz = np.full(k, np.nan)
            if not np.isfinite(dz).all():
                return _Solve(T, fp, res, it, False, step_size, history, "singular step")
            xi = E @ dz
            step_size = float(np.linalg.norm(xi[:3] + np.cross(xi[3:], Y), axis=1).max())
            if step_size < xtol:
                return _Solve(T, fp, res, it, True, step_size, history, "")
            T_new = se3.exp_se3(xi) @ T
            fp_new, res_new = _evaluate(surface, X, T_new, radius, near=(T, fp))
            r_new = fp_new.side_distance[use] - radius
            new = _rho(r_new, delta)
            if new <= old * (1 + 1e-12):
                T, fp, res, r = T_new, fp_new, res_new, r_new
                lam = max(lam / 5, 1e-12)
                it += 1
                if not fp.valid[use].all():  # the set changes: the caller decides
                    history.append(float(np.sqrt(np.mean(r**2))))
                    return _Solve(T, fp, res, it, False, step_size, history, "", left=True)
                if old - new <= _FTOL * old:  # the cost is stationary
                    history.append(float(np.sqrt(np.mean(r**2))))
                    return _Solve(T, fp, res, it, True, step_size, history, "")
                break
            lam *= 10
            if lam > 1e12:  # no step lowers the cost: a minimum to rounding
                return _Solve(T, fp, res, it, True, step_size, history, "")


def _displacement_metric(Q: np.ndarray) -> np.ndarray:
    """(6, 6) M = sum_i G_i^T G_i, G_i = [I, -hat(q_i)]: sum of squared displacements of
    the points Q (m, 3) under a twist xi is xi^T M xi."""
    m = len(Q)
    s = Q.sum(axis=0)
    M = np.zeros((6, 6))
    M[:3, :3] = m * np.eye(3)
    M[:3, 3:] = -se3.hat(s)
    M[3:, :3] = se3.hat(s)
    M[3:, 3:] = np.sum(Q * Q) * np.eye(3) - Q.T @ Q
    return M


def _describe(xi: np.ndarray, centroid: np.ndarray, rms_radius: float) -> str:
    """Words for a twist: a translation, or a rotation/screw about an axis."""
    v, w = xi[:3], xi[3:]
    v_c = v + np.cross(w, centroid)  # velocity at the centroid
    turn = np.linalg.norm(w) * rms_radius / max(np.linalg.norm(v_c), 1e-300)
    u = v_c / max(np.linalg.norm(v_c), 1e-300)
    shift = f"translation along ({u[0]:.3f}, {u[1]:.3f}, {u[2]:.3f})"
    if turn < 0.1:
        return shift
    a = w / np.linalg.norm(w)
    p = np.cross(w, v) / (w @ w)  # the screw axis' point nearest the origin
    axis = (
        f"rotation about the axis through ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm along "
        f"({a[0]:.3f}, {a[1]:.3f}, {a[2]:.3f})"
    )
    return f"mostly a {shift}, as a {axis}" if turn < 0.5 else axis


def fine_align(
    surface: Surface,
    centres: np.ndarray,
    T_part_tracker: np.ndarray,
    *,
    probe_radius: float = 0.0,
    labels: Sequence[str] | None = None,
    lock: Sequence[str | int] = (),
    loss: str = "l2",
    huber_delta: float | None = None,
    huber_k: float = 1.345,
    reject: float | None = None,
    max_iter: int = 50,
    max_rounds: int = 10,
    xtol: float = 1e-8,
    min_points: int = 6,
    min_fraction: float = 1e-7,
) -> AlignmentResult:
    """Minimise sum_i rho(d(T c_i, S) - r) over T in SE(3), from ``T_part_tracker``.

    surface : the design surface (part frame); centres : (n, 3) ball centres, tracker
    frame, mm; T_part_tracker : (4, 4) the start (a coarse alignment); probe_radius : r,
    mm; labels : (n,) names for the points (default ``S001``...); lock : twist coordinates
    held at the start (``tx`` ... ``rz`` or 0-5, part frame about its origin);
    loss : ``l2`` or ``huber`` (iteratively reweighted, threshold ``huber_delta`` mm or
    ``huber_k`` robust sigmas of the residuals, re-estimated each round); reject : k, drop
    points whose residual is more than k robust sigmas (:func:`robust_sigma`) from the
    median and solve again, until the set settles (points may come back), at most
    ``max_rounds`` solves (meant for gross outliers: on a part with a large systematic
    error a small k rejects the error itself); max_iter : Levenberg-Marquardt iterations
    per solve; xtol : stop when a step moves no point by more than this, mm; min_points :
    fewest usable points (at least the number of free coordinates + 1); min_fraction :
    a free direction whose motion the distances see less than this fraction of (see the
    module docstring) makes the result PARTIAL.

    Linearised with the rigid-motion derivative of the signed distance, rows
    [n_q, q x n_q] (first order: d moves by n_q . v + (q x n_q) . w), solved by damped
    Gauss-Newton steps (Marquardt scaling) that never raise the cost. Points whose foot
    point lies on the surface boundary have no signed distance: they are excluded and
    counted (``excluded``, ``n_excluded``). Covariance: c (J^T J)^-1 at the estimate over the used
    points, c = sum r^2 / (m - k) for l2 and Huber's [sum psi^2 / (m - k)] / mean(psi')^2.
    """
    X = np.asarray(centres, dtype=float)
    T0 = np.asarray(T_part_tracker, dtype=float)
    n = len(X)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"centres must be an (n, 3) array, got shape {X.shape}")
    if T0.shape != (4, 4):
        raise ValueError(f"T_part_tracker must be (4, 4), got {T0.shape}")
    if loss not in ("l2", "huber"):
        raise ValueError(f"loss must be 'l2' or 'huber', got {loss!r}")
    labels = tuple(labels) if labels is not None else tuple(f"S{i + 1:03d}" for i in range(n))
    if len(labels) != n:
        raise ValueError(f"{len(labels)} labels for {n} points")
    free = free_dofs(lock)
    E = np.eye(6)[:, free]
    k = free.size
    need = max(min_points, k + 1)

    def result(T, fp, res, used, rejected, status, message, **extra) -> AlignmentResult:
        r = res[used]
        base = dict(
            T_part_tracker=_ro(T),
            T_initial=_ro(T0),
            labels=labels,
            residuals=_ro(res),
            used=_ro(used, bool),
            rejected=tuple(lab for lab, x in zip(labels, rejected, strict=True) if x),
            excluded=tuple(lab for lab, x in zip(labels, ~used & ~rejected, strict=True) if x),
            n_excluded=int((~used & ~rejected).sum()),
            rms=float(np.sqrt(np.mean(r**2))) if r.size else float("nan"),
            max_abs=float(np.abs(r).max()) if r.size else float("nan"),
            sigma=float("nan"),
            covariance=_ro(np.full((6, 6), np.nan)),
            free=tuple(DOF_NAMES[i] for i in free),
            weakest=_ro(np.full(6, np.nan)),
            weakest_fraction=float("nan"),
            weakest_std=float("nan"),
            iterations=0,
            rounds=0,
            history=_ro([]),
            status=status,
            message=message,
        )
        base.update(extra)
        return AlignmentResult(**base)

    if n == 0 or not np.isfinite(X).all():
        raise ValueError("centres must be a non-empty array of finite coordinates")
    fp0, res0 = _evaluate(surface, X, T0, probe_radius)
    fp, res = fp0, res0
    valid = np.isfinite(res)
    if valid.sum() < need:
        return result(
            T0,
            fp,
            res,
            valid,
            np.zeros(n, bool),
            Status.FAILURE,
            f"too few points: {int(valid.sum())} of {n} have a signed distance "
            f"({int((~valid).sum())} with the foot point on the surface boundary); "
            f"{need} are needed for {k} free coordinates",
        )

    T, rejected, banned = T0, np.zeros(n, bool), np.zeros(n, bool)
    use = valid.copy()
    iterations, history, rounds, settled, delta = 0, [], 0, False, huber_delta
    seen: set[bytes] = set()
    solve = None
    # Solve, then update the point set (foot points that reached or left an edge, outliers)
    # and the Huber scale, until they settle. Points that make the set cycle (on and off an
    # edge) are left out for good.
    while rounds < max_rounds:
        rounds += 1
        if loss == "huber" and huber_delta is None:
            delta = huber_k * max(robust_sigma(res[use]), 1e-9)
        solve = _lm(surface, X, T, probe_radius, E, use, delta, max_iter, xtol, start=(fp, res))
        T, fp, res = solve.T, solve.fp, solve.res
        iterations += solve.iterations
        history += solve.history if not history else solve.history[1:]
        if solve.failure:
            break
        valid = np.isfinite(res)
        if reject is not None:
            s = max(robust_sigma(res), 1e-6)
            rejected = valid & (np.abs(res - np.nanmedian(res)) > reject * s)
        new_use = valid & ~rejected & ~banned
        seen.add(use.tobytes())
        if not np.array_equal(new_use, use) and new_use.tobytes() in seen:
            banned |= new_use ^ use
            new_use &= ~banned
        settled = bool(np.array_equal(new_use, use)) and not solve.left
        if loss == "huber" and huber_delta is None:
            new_delta = huber_k * max(robust_sigma(res[new_use]), 1e-9)
            settled = settled and abs(new_delta - delta) <= 0.05 * delta
        use = new_use
        if settled:
            break

    used = use if settled else np.isfinite(res) & ~rejected & ~banned
    m = int(used.sum())
    extra = dict(iterations=iterations, rounds=rounds, history=_ro(history))
    if solve.failure or m < need:
        why = solve.failure or "too few points left"
        return result(
            T0,
            fp0,
            res0,
            np.isfinite(res0) & ~rejected,
            rejected,
            Status.FAILURE,
            f"{why}: {m} usable of {n} points ({int((~fp.valid).sum())} with the foot "
            f"point on the surface boundary, {int(rejected.sum())} rejected) at the last "
            f"pose; {need} are needed for {k} free coordinates",
            **extra,
        )

    # Covariance and the weakest direction, over the used points at the estimate.
    J = rigid_motion_jacobian(fp)[used] @ E
    r = res[used]
    if loss == "huber":
        psi = np.clip(r, -delta, delta)
        c = (psi @ psi / (m - k)) / max(np.mean(np.abs(r) <= delta), 1e-12) ** 2
    else:
        c = r @ r / (m - k)
    Q = fp.foot[used]
    Mf = E.T @ _displacement_metric(Q) @ E
    lam, Z = scipy.linalg.eigh(J.T @ J, Mf)  # Z^T Mf Z = I, Z^T H Z = diag(lam)
    lam = np.clip(lam, 0.0, None)
    null = lam <= 1e-12
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, lam))
    cov_f = c * (Z * inv) @ Z.T
    if null.any():
        touched = (np.abs(Z[:, null]) > 1e-6 * np.abs(Z).max()).any(axis=1)
        cov_f[touched, :] = np.nan
        cov_f[:, touched] = np.nan
        cov_f[touched, touched] = np.inf
    cov = np.zeros((6, 6))
    cov[np.ix_(free, free)] = cov_f
    weakest = E @ Z[:, 0] * np.sqrt(m)  # RMS displacement of 1 mm
    weakest_std = float(np.sqrt(c / (lam[0] * m))) if lam[0] > 0 else float("inf")
    centroid = Q.mean(axis=0)
    rms_radius = float(np.sqrt(np.mean(np.sum((Q - centroid) ** 2, axis=1))))
    words = _describe(weakest, centroid, rms_radius)

    reasons = []
    if not solve.converged and not solve.left:
        reasons.append(
            f"not converged in {max_iter} iterations (last step moved points by up to "
            f"{solve.last_step:.2e} mm)"
        )
    if not settled:
        reasons.append(
            f"the point set (edge points, outliers) or the Huber scale did not settle in "
            f"{max_rounds} solves"
        )
    weak = int((lam < min_fraction).sum())
    if weak:
        reasons.append(
            f"poorly constrained: {weak} direction(s) the distances barely see, e.g. "
            f"{words} (seen fraction {lam[0]:.1e} < {min_fraction:g}); lock them "
            "(lock=...) or measure features that fix them"
        )
    if m < 0.5 * n:
        reasons.append(f"only {m} of {n} points used")
    summary = (
        f"{iterations} iterations in {rounds} solve(s); RMS {np.sqrt(np.mean(r**2)):.4f} mm "
        f"over {m} of {n} points ({int((~used & ~rejected).sum())} excluded: foot point on "
        f"the surface boundary; {int(rejected.sum())} rejected); weakest direction: {words}, "
        "1 sigma "
        f"{weakest_std:.3g} mm"
    )
    status = Status.PARTIAL if reasons else Status.SUCCESS
    return result(
        T,
        fp,
        res,
        used,
        rejected,
        status,
        "; ".join([*reasons, summary]),
        sigma=float(np.sqrt(c)),
        covariance=_ro(cov),
        weakest=_ro(weakest),
        weakest_fraction=float(lam[0]),
        weakest_std=weakest_std,
        **extra,
    )


def align(
    part: Part,
    points: PointSet,
    *,
    T_part_tracker: np.ndarray | None = None,
    references: Mapping[str, Sequence[float]] | None = None,
    **fine: object,
) -> AlignmentResult:
    """Coarse then fine alignment of measured ``points`` (tracker frame) to ``part``.

    The start: ``T_part_tracker`` if given, else :func:`coarse_align_references` with
    ``references`` if given, else :func:`coarse_align_datums` on the part's datum planes.
    Then :func:`fine_align` of the ``surface`` points with the file's probe radius;
    ``fine`` passes its options (lock, loss, reject, ...). The coarse result is attached
    (its message is added to the result's when it is not a SUCCESS).
    """
    if T_part_tracker is not None:
        coarse, T0 = None, np.asarray(T_part_tracker, float)
    else:
        coarse = (
            coarse_align_references(points, references)
            if references is not None
            else coarse_align_datums(points, part.datums)
        )
        T0 = coarse.T_part_tracker
    idx = points.select(FEATURE_SURFACE)
    res = fine_align(
        part.surface,
        points.xyz[idx],
        T0,
        probe_radius=points.probe_radius,
        labels=[points.labels[i] for i in idx],
        **fine,
    )
    if coarse is not None and coarse.status is not Status.SUCCESS:
        res = replace(res, message=f"{res.message}; coarse alignment: {coarse.message}")
    return replace(res, coarse=coarse)
