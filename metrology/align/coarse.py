"""Coarse alignment: planes through measured points, the datum-plane frame and the rigid fit
of labelled reference points.

Frames and units: measured points are ball centres in the tracker frame, mm; an alignment
returns ``T_part_tracker`` (4, 4), mapping tracker to part coordinates. Datum points are
ball centres: the plane through them is the datum face moved by the probe radius r along
its outward normal.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm
from scipy.stats import t as student_t

from cam import se3
from cam.arrays import readonly
from cam.part import DatumPlane
from metrology.align.status import Status
from metrology.points import PointSet

__all__ = [
    "ROLES",
    "CoarseAlignment",
    "DatumFit",
    "PlaneFit",
    "coarse_align_datums",
    "coarse_align_references",
    "fit_plane",
    "rigid_fit",
]

ROLES = ("primary", "secondary", "tertiary")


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
    rms, flatness = float(np.sqrt(np.mean(r**2))), float(np.ptp(r))
    return PlaneFit(readonly(c), readonly(n), readonly(r), rms, flatness, len(P))


def _least_median_residuals(P: np.ndarray) -> np.ndarray:
    """Residuals (k,) mm of the points P : (k, 3) to whichever of their plane and its k
    leave-one-out planes has the smallest median absolute residual. One gross outlier tilts
    the least-squares plane so that every residual grows and the robust sigma with them
    (masking: a 1.3 mm outlier on a 12-point face stood at 3.8 sigmas); the plane fitted
    without it does not."""
    P = np.asarray(P, dtype=float)
    k = len(P)
    full = fit_plane(P)
    # The k leave-one-out planes as fit_plane fits them, in one batched SVD (this ran for
    # every face of every coarse alignment, 20 of them per datum frame covariance).
    Q = np.broadcast_to(P, (k, k, 3))[~np.eye(k, dtype=bool)].reshape(k, k - 1, 3)
    c = Q.mean(axis=1)  # Q[i]: P without point i
    _, s, Vt = np.linalg.svd(Q - c[:, None], full_matrices=False)
    flat = s[:, 1] <= 1e-9 * np.maximum(s[:, 0], 1e-300)
    if flat.any():  # collinear without that point: fit_plane says so
        fit_plane(Q[int(np.argmax(flat))])
    res = np.array([(P - full.point) @ full.normal] + [(P - c[i]) @ Vt[i, 2] for i in range(k)])
    return res[np.argmin(np.median(np.abs(res), axis=1))]  # (k + 1, k) residuals: the best row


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


def _reject_gross(
    xyz: np.ndarray, keep: np.ndarray, labels: Sequence[str], reject: float | None
) -> tuple[np.ndarray, PlaneFit, list[str]]:
    """Gross outliers out of one datum face (the rule of :func:`coarse_align_datums`):
    xyz : (N, 3) all ball centres, mm; keep : (k,) indices of the face's points; labels :
    (N,). Returns the indices kept, the plane through them and the labels dropped."""
    dropped = []
    plane = fit_plane(xyz[keep])
    while reject is not None and keep.size >= 8:
        # The worst point by the least-median plane, then tested by its studentised
        # deleted residual at the t quantile of the normal tail beyond ``reject``.
        worst = int(np.argmax(np.abs(_least_median_residuals(xyz[keep]))))
        t_max = student_t.isf(norm.sf(reject), keep.size - 4)
        if abs(_deleted_t(xyz[keep], worst)) <= t_max:
            break
        dropped.append(labels[keep[worst]])
        keep = np.delete(keep, worst)
        plane = fit_plane(xyz[keep])
    while reject is not None and 4 < keep.size < 8:
        # Too few points for the others' spread to mean much: the median rule.
        res_k = plane.residuals
        sigma = 1.4826 * np.median(np.abs(res_k - np.median(res_k)))
        bad = np.abs(res_k) > reject * max(sigma, 1e-9)
        if not bad.any() or keep.size - bad.sum() < 4:
            break
        dropped += [labels[i] for i in keep[bad]]
        keep = keep[~bad]
        plane = fit_plane(xyz[keep])
    return keep, plane, dropped


def _fit_datum(
    points: PointSet, feats: np.ndarray, d: DatumPlane, role: str, reject: float | None
) -> tuple[DatumFit, np.ndarray, list[str]]:
    """One datum face fitted to its points (features ``feats`` (N,) equal to
    ``datum_<name>``), oriented outward: the fit, the mask (N,) of the points kept and the
    labels of those dropped."""
    mask = feats == f"datum_{d.name}"
    if mask.sum() < 3:
        raise ValueError(
            f"datum plane {d.name} ({role}) has {int(mask.sum())} points; at least 3 needed"
        )
    if (~mask).sum() == 0:
        raise ValueError(f"no points besides datum plane {d.name}: cannot tell its outside")
    inside = points.xyz[~mask].mean(axis=0)
    keep, plane, dropped = _reject_gross(points.xyz, np.flatnonzero(mask), points.labels, reject)
    mask = np.zeros_like(mask)
    mask[keep] = True
    side = (inside - plane.point) @ plane.normal
    if abs(side) <= 1e-9:
        raise ValueError(f"cannot tell the outside of datum plane {d.name}")
    if side > 0:  # the normal must point away from the part's other points
        plane = fit_plane(points.xyz[mask], towards=-plane.normal)
    face = plane.point - points.probe_radius * plane.normal
    return DatumFit(d.name, role, plane, readonly(face), plane.normal), mask, dropped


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
    feats = np.array(points.features)
    fits, used, res, dropped = [], [], [], []
    for role in ROLES:
        fit, mask, gone = _fit_datum(points, feats, by_role[role], role, reject)
        fits.append(fit)
        dropped += gone
        used += [points.labels[i] for i in np.flatnonzero(mask)]
        res.append(fit.centres.residuals)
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
        readonly(T),
        "datum_planes",
        readonly(residuals),
        float(np.sqrt(np.mean(residuals**2))),
        float(np.abs(residuals).max()),
        tuple(used),
        tuple(fits),
        readonly(angle_err),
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
        readonly(T),
        "reference_points",
        readonly(dist),
        float(np.sqrt(np.mean(dist**2))),
        float(dist.max()),
        labels,
        (),
        readonly([]),
        Status.SUCCESS,
        f"{len(labels)} reference points, RMS distance {np.sqrt(np.mean(dist**2)):.4f} mm",
    )
