"""Where the model fails and what the candidates mean, in the part's and the physics'
words: the failing regions of the residual's systematic field (tool tip / top of the flank
along v, start / end of the cut along u), a reading of each fitted candidate, and what
would separate two candidates the measurement cannot tell apart.

Regions are records {"u": (lo, hi), "v": (lo, hi), "mean_mm", "area" (share of the grid),
"text"}.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from compensation.diagnose.outliers import clustered_rejections
from metrology.decompose import decompose

__all__ = [
    "Orientation",
    "explain",
    "failing_regions",
    "first_sentence",
    "fmt",
    "orientation",
    "rejection_words",
    "suggestion",
]


@dataclass(frozen=True)
class Orientation:
    """Which end of v is the tool tip, and whether the cut runs towards larger u."""

    tip_at_v0: bool
    forward: bool


def orientation(part, T_nom, uv, j) -> Orientation:
    """The :class:`Orientation` of the cut: tool poses T_nom (N, 4, 4) part frame, the
    measured points' uv (k, 2) and their generating samples j (k,)."""
    mid = len(T_nom) // 2
    tip = T_nom[mid, :3, 3]
    (u0, u1), (v0, v1) = part.surface.domain
    um = np.array([(u0 + u1) / 2])
    d0 = np.linalg.norm(part.surface.evaluate(um, np.array([v0]))[0] - tip)
    d1 = np.linalg.norm(part.surface.evaluate(um, np.array([v1]))[0] - tip)
    forward = bool(np.corrcoef(uv[:, 0], j)[0, 1] >= 0) if np.ptp(uv[:, 0]) > 0 else True
    return Orientation(bool(d0 <= d1), forward)


def _v_words(lo: float, hi: float, o: Orientation, domain) -> str:
    """The span lo..hi of v (within ``domain`` (v0, v1)) in thirds of the flank's height."""
    (v0, v1) = domain
    a, b = (lo - v0) / (v1 - v0), (hi - v0) / (v1 - v0)
    if not o.tip_at_v0:
        a, b = 1 - b, 1 - a  # measure from the tool tip
    thirds = [k for k in range(3) if b > k / 3 + 0.05 and a < (k + 1) / 3 - 0.05]
    names = ["tool-tip", "middle", "top (spindle-side)"]
    if len(thirds) == 3 or not thirds:
        return "over the whole flank height"
    if len(thirds) == 2:
        return f"the {names[thirds[0]]} and {names[thirds[1]]} thirds of the flank"
    return f"the {names[thirds[0]]} third of the flank"


def _u_words(lo: float, hi: float, o: Orientation, span: tuple[float, float]) -> str:
    """The span lo..hi of u (within the measured ``span``) along the cut."""
    s0, s1 = span
    tol = 0.05 * (s1 - s0)
    start, end = ("start", "end") if o.forward else ("end", "start")
    if lo <= s0 + tol and hi >= s1 - tol:
        return "along the whole cut"
    if lo <= s0 + tol:
        return f"from the {start} of the cut to u = {hi:.2f}"
    if hi >= s1 - tol:
        return f"beyond u = {lo:.2f} to the {end} of the cut"
    return f"between u = {lo:.2f} and u = {hi:.2f}"


def rejection_words(part, m, orient: Orientation) -> tuple[dict, ...]:
    """The regions where measurement ``m``'s gross-outlier rejections cluster
    (:func:`compensation.diagnose.outliers.clustered_rejections` over its surface points
    with an error), each with a "text" in the part's words."""
    ok = np.isfinite(m.error)
    u, v = m.u[ok], m.v[ok]
    regions = clustered_rejections(u, v, ~m.valid[ok], m.error[ok])
    span = (float(u.min()), float(u.max())) if u.size else (0.0, 1.0)
    out = []
    for r in regions:
        where = (
            f"{_v_words(*r['v'], orient, part.surface.domain[1])} {_u_words(*r['u'], orient, span)}"
        )
        lo, hi = r["errors_mm"]
        text = (
            f"{r['rejected']} of the {r['points']} points {where} were rejected as gross "
            f"outliers ({r['rate_ratio']:.0f} times the rate elsewhere, p = {r['p_value']:.1e}; "
            f"errors {lo:+.3f} to {hi:+.3f} mm): an error the model lacks there, not outliers"
        )
        out.append({**r, "text": text})
    return tuple(out)


def fmt(x: float) -> str:
    """A figure to 3 significant digits."""
    return f"{x:.3g}"


def explain(name: str, cls, values: dict) -> str:
    """A physically worded reading of a fitted candidate: the effect's own
    ``explain(values)`` when it has one (``values``: parameter name -> fitted value, in the
    parameter's unit), else the library's wording, else the first sentence of the class
    docstring with the values."""
    if hasattr(cls, "explain"):
        return str(cls.explain(values))
    v = values
    if name == "ToolWear":
        return (
            "the residual grows with cut length: consistent with tool wear of "
            f"{v['rate']:.3f} mm of radius per metre of cut"
        )
    if name == "SpindleRunout":
        return (
            "the surface is cut deeper by the same amount everywhere: consistent with spindle "
            f"runout enlarging the effective cutter radius by {v['runout'] * 1000:.1f} um"
        )
    if name == "SpindleTilt":
        return (
            "the residual changes along the tool axis: consistent with the tool axis tilted on "
            f"the flange by {v['ax'] * 1e3:.2f} mrad (about x) and {v['ay'] * 1e3:.2f} mrad "
            "(about y)"
        )
    if name == "ThermalDrift":
        d = np.array([v["dx"], v["dy"], v["dz"]])
        return (
            "the residual drifts with machining time: consistent with thermal drift of the "
            f"tool centre point towards ({', '.join(f'{x:.3f}' for x in d)}) mm (tool frame) "
            f"with a time constant of {v['tau']:.0f} s"
        )
    if name == "JointZeroOffsets":
        big = _largest(v)
        return (
            "the residual follows the arm's pose along the path: consistent with joint zero "
            f"offsets (kinematic calibration), largest {big} = {v[big] * 1e3:.3f} mrad"
        )
    if name == "LinkLengthErrors":
        big = _largest(v)
        return (
            "the residual follows the arm's pose along the path: consistent with link length "
            f"errors (kinematic calibration), largest {big} = {v[big]:.3f} mm"
        )
    if name == "ToolFrameError":
        return (
            "the residual is a constant error of the tool on the spindle: consistent with the "
            f"tool frame's calibration off by {v['dl']:.3f} mm along the tool axis, "
            f"({v['dx']:.3f}, {v['dy']:.3f}) mm across it and {v['ax'] * 1e3:.2f}, "
            f"{v['ay'] * 1e3:.2f} mrad in direction"
        )
    if name == "GravityDeflection":
        big = _largest(v)
        return (
            "the residual follows the arm's own weight through its configuration: consistent "
            f"with joints yielding under gravity, largest compliance {big} = {v[big]:.3g} "
            "rad/(N m)"
        )
    if name == "JointBacklash":
        big = _largest(v)
        return (
            "the residual jumps where a joint reverses: consistent with lost motion "
            f"(backlash) at the joints' reversals, largest {big} = {v[big] * 1e3:.3f} mrad"
        )
    if name == "TransmissionError":
        amp = np.hypot([v["a1"], v["a2"]], [v["b1"], v["b2"]])
        return (
            "the residual repeats with a joint's angle: consistent with a periodic "
            f"transmission error, amplitudes {amp[0] * 1e3:.3f} and {amp[1] * 1e3:.3f} mrad "
            "(first and second harmonic)"
        )
    if name == "JointCompliance":
        return (
            "the residual follows the cutting force through the arm's configuration: "
            "consistent with joint compliances of "
            + ", ".join(f"{k} = {x:.3g}" for k, x in v.items())
            + " rad/(N m)"
        )
    if name == "ToolBending":
        return (
            "the residual grows towards the tool tip with the cutting force: consistent with "
            f"the cutter bending as a cantilever {v['scale']:.2f} times the beam formula"
        )
    if name == "CuttingForce":
        return (
            "the residual scales with the cutting force: consistent with edge-force "
            "coefficients " + ", ".join(f"{k} = {x:.4g}" for k, x in v.items())
        )
    doc = first_sentence(cls.__doc__) or name
    return f"consistent with {name} ({doc}): " + ", ".join(f"{k} = {fmt(x)}" for k, x in v.items())


def _largest(values: dict) -> str:
    """The name of the parameter of largest magnitude."""
    return max(values, key=lambda k: abs(values[k]))


def first_sentence(doc: str | None) -> str:
    """The first sentence of a docstring, its lines joined ("" for none): up to the first
    full stop that ends a word and is followed by a space or the end, or the first blank
    line, whichever comes first; without a full stop of its own, that paragraph."""
    paragraph = " ".join((doc or "").strip().split("\n\n", 1)[0].split())
    for m in re.finditer(r"(?<=[A-Za-z0-9)\]])\.(?=\s|$)", paragraph):
        if not re.search(r"\b(e\.g|i\.e|cf|vs|approx|eq|Fig|No)$", paragraph[: m.start()]):
            return paragraph[: m.start()]
    return paragraph


_SEPARATE = {
    frozenset({"ToolWear", "SpindleRunout"}): (
        "measure a longer cut or a second part cut with the same tool: wear grows with the "
        "length cut, runout stays constant"
    ),
    frozenset({"JointZeroOffsets", "LinkLengthErrors"}): (
        "measure the arm's pose error in other configurations (a calibration artefact or "
        "the part moved on the table): along one path the kinematic errors look alike"
    ),
}


def suggestion(a: str, b: str) -> str:
    """What would separate candidates ``a`` and ``b`` on another measurement."""
    pair = frozenset({a, b})
    if pair in _SEPARATE:
        return _SEPARATE[pair]
    if "ThermalDrift" in pair:
        return (
            "probe the datum planes again at the end of the cut, or cut again after a pause: "
            "thermal drift moves the tool relative to the part with time, the others do not"
        )
    arm = {"JointZeroOffsets", "LinkLengthErrors", "GravityDeflection", "JointBacklash"}
    if "ToolFrameError" in pair and pair & {"SpindleRunout", "ToolWear"}:
        return (
            "cut again with the arm turned about the tool axis: an offset of the tool across "
            "its axis turns with the arm, a larger effective radius does not"
        )
    if "ToolFrameError" in pair and pair & arm:
        return (
            "measure the arm with the tracker in other poses: calibration errors, gravity "
            "and backlash move the still arm, an error of the tool frame is a constant on "
            "the spindle that the reflector's placement takes up"
        )
    if len(pair & arm) == 2 and "JointBacklash" in pair:
        return (
            "measure the arm with the tracker in other poses, each approached from both "
            "sides: backlash follows the direction of approach, the other does not"
        )
    if len(pair & arm) == 2 and "GravityDeflection" in pair:
        return (
            "measure the arm with the tracker over a wider spread of poses: the deflection "
            "under the arm's own weight follows the gravity torques, a calibration error "
            "the joints' geometry"
        )
    forcy = {"JointCompliance", "ToolBending", "CuttingForce"}
    if pair & forcy and len(pair & forcy) == 1:
        return (
            "cut a second part with another feed or radial depth: force-driven deflection "
            "scales with the cutting force, the other effect does not"
        )
    if len(pair & {"JointZeroOffsets", "LinkLengthErrors"}) == 1:
        # What separated them in the diagnosis's acceptance cases (more surface rows did
        # not): docs/methods/diagnosis.md.
        return (
            "scan the datum faces more densely: along one path a calibration error moves "
            "the cut like a rigid motion and a little more, and the datum frame's error "
            "hides the rigid part"
        )
    if pair <= forcy:
        return (
            "add probe points along the tool axis (more rows in v): the cutter bends most "
            "at its tip, the arm moves the whole cutter"
        )
    if "SpindleTilt" in pair:
        return (
            "add probe points along the tool axis (more rows in v): a tilted axis changes "
            "the error linearly along the ruling"
        )
    return "probe more densely where the two signatures differ, or vary the process"


def failing_regions(part, uv, x_s, resid, noise, orient, zc) -> tuple[tuple[dict, ...], tuple]:
    """(regions, grid) where the model fails: connected regions of one sign of the
    residual's systematic field (``resid`` (n,) mm at uv (n, 2), foot points x_s (n, 3))
    beyond ``zc`` standard errors, largest |mean| x area first; grid = (u (61,), v (21,),
    field (61, 21) mm, significant (61, 21)). ``noise``: the noise model (the datum
    frame's error), ``orient``: :func:`orientation`."""
    # Weights over the foot points x_s (k, 3), as in the measurement.
    dec = decompose(uv[:, 0], uv[:, 1], resid, coords=x_s, domain=part.surface.domain)
    f = dec.field
    (u_lo, u_hi), (v_lo, v_hi) = (
        (uv[:, 0].min(), uv[:, 0].max()),
        (uv[:, 1].min(), uv[:, 1].max()),
    )
    gu, gv = np.linspace(u_lo, u_hi, 61), np.linspace(v_lo, v_hi, 21)
    U, V = np.meshgrid(gu, gv, indexing="ij")
    val = f(U.ravel(), V.ravel())
    B = f.design_matrix(uv[:, 0], uv[:, 1]).toarray()
    G = f.design_matrix(U.ravel(), V.ravel()).toarray()
    var = np.clip(np.einsum("ij,jk,ik->i", G, np.linalg.pinv(B.T @ B), G), 0, None) * dec.sigma**2
    # The datum frame's error is a rigid motion of the whole surface: a region fails when
    # the field exceeds the frame's error there too (its variance at the grid point), or
    # when it stands out after the frame's best prediction from the residual is removed.
    xg = part.surface.evaluate(U.ravel(), V.ravel())
    ng = part.surface.normals(U.ravel(), V.ravel())
    rows = np.hstack([ng, np.cross(xg, ng)])
    frame_var = np.sum((rows @ noise.L) ** 2, axis=1)
    frame_val = rows @ noise.frame_twist(resid)
    sig = (np.abs(val) >= zc * np.sqrt(var + frame_var)) | (
        np.abs(val - frame_val) >= zc * np.sqrt(var)
    )
    sig = sig.reshape(U.shape)
    F = val.reshape(U.shape)
    out = []
    for sign in (1, -1):
        lab, k = ndimage.label(sig & (np.sign(F) == sign))
        for i in range(1, k + 1):
            cells = lab == i
            if cells.mean() < 0.02:
                continue
            iu, iv = np.nonzero(cells)
            ur, vr = (
                (float(gu[iu.min()]), float(gu[iu.max()])),
                (float(gv[iv.min()]), float(gv[iv.max()])),
            )
            mean = float(F[cells].mean())
            kind = "undercut (material left)" if mean > 0 else "overcut (gouged)"
            text = (
                f"{_v_words(*vr, orient, part.surface.domain[1])} "
                f"{_u_words(*ur, orient, (u_lo, u_hi))} is {abs(mean):.3f} mm {kind}"
            )
            text = text[0].upper() + text[1:]
            out.append(
                {"u": ur, "v": vr, "mean_mm": mean, "area": float(cells.mean()), "text": text}
            )
    out.sort(key=lambda r: -abs(r["mean_mm"]) * r["area"])
    return tuple(out), (gu, gv, F, sig)
