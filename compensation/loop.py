"""The closed loop in simulation: cut, probe, align, decompose, compensate, cut again.

Every iteration machines a fresh blank of the part in the same world (same repeatable
effects, new noise: the world's seed plus the iteration), measures it with the world's
tracker, and moves the envelope of the path it cut by minus the systematic field it
measured (:func:`compensation.mirror.compensate_path`). Figures are reported from both sides: the
machined truth (the world's error field over the cut dexels) and the measurement.

The non-repeatable floor is what no compensation from one measured part can remove:

- the machining noise: the nominal program cut under ``floor_runs`` different seeds; the
  spread of every dexel about its mean, scaled by sqrt(K / (K - 1)), gives its RMS;
- the measured frame's error: the datum planes are probed with noise, so every measured
  part sits in a slightly wrong frame; the rigid-motion part of measured minus true error
  over the same ``floor_runs`` parts, less what the probing noise alone puts into six
  fitted coordinates, gives its RMS at the surface (rms_frame; over the default world's
  four floor parts 10.7 um RMS on the blade, 11.2 um on the cylinder section, with 48
  points a datum face; 23 um with 12). It is smooth, so the compensation
  mirrors it, and it changes with every part;
- the measurement noise carried into the compensation: a field of p coefficients fitted to
  n points with random sigma s has an RMS error of about s sqrt(p / n).

floor (mean |e|) = sqrt(2 / pi) sqrt(rms_machining^2 + rms_frame^2 + s^2 p / n), the mean
absolute value of a normal error of that RMS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cam.part import Part
from cam.plan import plan_tool_path
from compensation.mirror import compensate_path
from compensation.world import World, simulate
from metrology.moran import inverse_distance_weights, moran_residuals
from metrology.report import Measurement, measure
from robotprog.cell import Cell
from robotprog.ik import solve_path
from robotprog.program import build_program

__all__ = [
    "COMPENSATION_PATCHES",
    "FEATURE_POINTS",
    "Iteration",
    "LoopResult",
    "closed_loop",
    "frame_error_field",
    "non_repeatable_floor",
    "same_configuration",
    "write_loop",
]

# The compensation mirrors at most a 2 x 2-patch field. From 175 probed points a finer one
# mostly fits what does not repeat (probing noise, the datum frame's error, path noise):
# on the default world's first compensated xiong blade the test kept rejecting up to
# 6 x 6 patches, and mirroring that field made the next cut diverge.
COMPENSATION_PATCHES = 4

# The paper's 15 feature points (its Table 2): u in {0.2, ..., 1.0} x v in {0.2, 0.5, 0.8}.
FEATURE_POINTS = np.array([(u, v) for u in (0.2, 0.4, 0.6, 0.8, 1.0) for v in (0.2, 0.5, 0.8)])


@dataclass(frozen=True, eq=False)
class Iteration:
    """One cut of the loop: truth figures (mm) over the probed dexels, the measured ones, the
    corrected Moran Z of the measured errors about their mean (is anything systematic
    left?), the decomposition's patches, and the profile error at the feature points."""

    index: int
    mean_abs: float
    max_abs: float
    rms: float
    measured_mean_abs: float
    measured_max_abs: float
    moran_z: float
    patches: int
    features: np.ndarray
    measurement: Measurement
    warnings: tuple[str, ...]
    moran_z_frame: float = float("nan")  # the same test with the frame's signatures out
    rigid_z: float = float("nan")  # the rigid-motion part against the frame's covariance

    def row(self) -> dict:
        return {
            "iteration": self.index,
            "mean_abs_mm": self.mean_abs,
            "max_abs_mm": self.max_abs,
            "rms_mm": self.rms,
            "measured_mean_abs_mm": self.measured_mean_abs,
            "measured_max_abs_mm": self.measured_max_abs,
            "moran_z": self.moran_z,
            "moran_z_frame_out": self.moran_z_frame,
            "rigid_z": self.rigid_z,
            "patches": self.patches,
        }


@dataclass(frozen=True, eq=False)
class LoopResult:
    part: Part
    iterations: tuple[Iteration, ...]
    floor: float
    floor_parts: dict

    def table(self) -> list[dict]:
        return [it.row() for it in self.iterations]


def _systematic_z(m: Measurement) -> float:
    """Corrected Moran Z of the measured errors about their mean (design: a constant)."""
    e = m.error[m.valid]
    w = inverse_distance_weights(m.centres[m.valid])
    return float(moran_residuals(e - e.mean(), w, np.ones((e.size, 1))).z)


def frame_free_tests(part: Part, m: Measurement) -> tuple[float, float]:
    """(Moran Z, rigid z) of the measured errors with the datum frame's error taken out of
    the test, as the diagnosis takes it (:mod:`compensation.diagnose`): the residual-
    corrected Moran Z with the constant and the six rigid-motion signatures of the frame
    projected out, and the errors' part along those signatures against what the frame's
    covariance (from the datum points' noise) explains, as a one-sided z. The frame's error
    is a smooth rigid motion of about 10 um at the surface, so the plain test finds it as
    "structure" however well the part was cut; a rigid error of the part itself larger than
    the frame's error still shows in the rigid z."""
    from compensation.diagnose import _moran, _noise, datum_frame_covariance

    ok = m.valid
    c = m.centres[ok]
    n = part.surface.normals(m.u[ok], m.v[ok])
    rows = np.column_stack([n, np.cross(c, n)])
    e = m.error[ok]
    noise = _noise(
        float(m.decomposition.sigma), rows, datum_frame_covariance(part, m.points, m.T_part_tracker)
    )
    z = _moran(e - e.mean(), inverse_distance_weights(c), np.zeros((e.size, 0)), rows, noise)
    return float(z), float(noise.frame_z(e - e.mean()))


def frame_error_field(part: Part, m: Measurement, truth: np.ndarray) -> np.ndarray:
    """(k,) mm at the k valid points: the part of the measurement error (measured minus
    true error, ``truth`` (n,) at all points) that a rigid error of the measured frame
    explains, its least-squares projection on the six rigid-motion signatures
    n . (v + w x c) = n . v + (c x n) . w of the ball centres c (part frame)."""
    ok = m.valid
    c = m.centres[ok]
    n = part.surface.normals(m.u[ok], m.v[ok])
    X = np.column_stack([n, np.cross(c, n)])
    coef, *_ = np.linalg.lstsq(X, m.error[ok] - truth[ok], rcond=None)
    return X @ coef


def non_repeatable_floor(
    part: Part, cell: Cell, world: World, program, runs: int = 4, seed: int = 10_000
) -> tuple[float, float]:
    """(machining RMS, frame RMS), mm, from ``program`` cut and measured under ``runs``
    seeds, over the probed dexels and points:

    - the machining noise: the spread of each dexel about its mean (scaled to an unbiased
      estimate);
    - the measured frame's error: the rigid-motion part of measured minus true error at
      the measured points (:func:`frame_error_field`), less what the probing noise alone
      puts into six fitted coordinates (sigma^2 6 / k). A compensation mirrors it with the
      field, since it is smooth, but it changes with every measured part.
    """
    errs, cut, frame = [], None, []
    for k in range(runs):
        sim = simulate(part, cell, world, program, seed=seed + k)
        errs.append(sim.cut.error)
        cut = sim.probed if cut is None else cut & sim.probed
        m = measure(part, sim.points, max_patches=COMPENSATION_PATCHES)
        truth = sim.cut.error_at(np.column_stack([m.u, m.v]))
        f = frame_error_field(part, m, truth)
        noise = m.decomposition.sigma**2 * 6 / f.size
        frame.append(max(float(np.mean(f**2)) - noise, 0.0))
    E = np.array(errs)[:, cut]
    d = (E - E.mean(axis=0)) * np.sqrt(runs / (runs - 1))
    return float(np.sqrt(np.mean(d**2))), float(np.sqrt(np.mean(frame)))


def closed_loop(
    part: Part,
    cell: Cell,
    world: World,
    iterations: int = 3,
    *,
    floor_runs: int = 4,
    max_patches: int = COMPENSATION_PATCHES,
    progress=None,
    program_fn=None,
) -> LoopResult:
    """Run the loop: the nominal cut, then up to ``iterations`` compensated ones; it stops
    early when a compensated cut measures worse than the one before (``floor_runs``
    below 2 skip the floor, which is then NaN). The systematic
    field that is mirrored has at most ``max_patches`` patches (see
    :data:`COMPENSATION_PATCHES`). ``progress`` (callable taking a message) reports each
    stage. ``program_fn`` (RobotProgram -> RobotProgram) replaces the nominal program
    before the first cut, e.g. by its ILC-corrected one
    (:func:`compensation.ilc_run.corrected_program`); the compensated programs are built
    from their paths as before, so it acts on the first cut and the floor only."""
    say = progress or (lambda _msg: None)
    nominal = plan_tool_path(part, check_grid=(40, 8))
    ik0 = solve_path(cell, nominal.cl.tip, nominal.cl.axis)
    program = build_program(cell, nominal.cl, ik0)
    if program_fn is not None:
        say("corrected program")
        program = program_fn(program)
    rms_machining = rms_frame = np.nan
    if floor_runs >= 2:
        say("non-repeatable floor")
        rms_machining, rms_frame = non_repeatable_floor(part, cell, world, program, floor_runs)
    path, its = nominal, []
    for k in range(iterations + 1):
        say(f"iteration {k}: cut and probe")
        sim = simulate(part, cell, world, program, seed=world.seed + k)
        m = measure(part, sim.points, max_patches=max_patches)
        st = sim.error_stats()
        its.append(
            Iteration(
                k,
                st["mean_abs_mm"],
                st["max_abs_mm"],
                st["rms_mm"],
                float(np.abs(m.error[m.valid]).mean()),
                float(np.abs(m.error[m.valid]).max()),
                _systematic_z(m),
                m.decomposition.patches,
                sim.cut.error_at(FEATURE_POINTS),
                m,
                (),
                *frame_free_tests(part, m),
            )
        )
        if k == iterations:
            break
        if k >= 1 and its[-1].measured_mean_abs > its[-2].measured_mean_abs:
            # Compensating again would add a field fitted mostly to what does not repeat.
            say(f"iteration {k}: the measured error rose, the loop stops")
            its[-1] = _with_warnings(its[-1], ("the measured error rose: the loop stops",))
            break
        say(f"iteration {k}: compensate")
        ok = m.valid
        region = ((m.u[ok].min(), m.u[ok].max()), (m.v[ok].min(), m.v[ok].max()))
        # Each cut's field moves the envelope of the path that was cut (see compensate_path).
        comp = compensate_path(part, m.decomposition.field, path, region=region)
        its[-1] = _with_warnings(its[-1], comp.warnings)
        path = comp.path
        cl = path.cl
        phi, q0 = same_configuration(nominal.cl, ik0, cl)
        program = build_program(cell, cl, solve_path(cell, cl.tip, cl.axis, phi=phi, q0=q0))
    last = its[-1].measurement
    s, n = last.decomposition.sigma, int(last.valid.sum())
    p = last.decomposition.history[-1].rank
    rms = float(np.sqrt(rms_machining**2 + rms_frame**2 + s**2 * p / n))
    floor = float(np.sqrt(2 / np.pi) * rms)
    parts = {
        "machining_rms_mm": rms_machining,
        "frame_rms_mm": rms_frame,
        "estimation_rms_mm": float(s * np.sqrt(p / n)),
        "random_sigma_mm": s,
        "coefficients": p,
        "points": n,
    }
    return LoopResult(part, tuple(its), floor, parts)


def same_configuration(ref_cl, ref_ik, cl) -> tuple[np.ndarray, np.ndarray]:
    """(phi (k,), q0 (n,)) for the CL poses ``cl`` that keep the arm as it was on the
    reference path: its rotation about the tool axis at the same fraction of the path
    length, and its first joint angles as the start. A compensated path moves the tool by
    tenths of a millimetre; cut in another configuration, the robot's repeatable errors
    would change and the compensation would no longer fit them."""

    def frac(c):
        return c.s / max(float(c.s[-1]), 1e-12)

    phi = np.interp(frac(cl), frac(ref_cl), np.unwrap(ref_ik.phi))
    return phi, ref_ik.q[0]


def _with_warnings(it: Iteration, found: tuple[str, ...]) -> Iteration:
    from dataclasses import replace

    return replace(it, warnings=found)


def _loop_png(res: LoopResult) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    k = [it.index for it in res.iterations]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(k, [it.mean_abs * 1000 for it in res.iterations], "o-", label="mean |e| (truth)")
    ax.plot(k, [it.max_abs * 1000 for it in res.iterations], "s-", label="max |e| (truth)")
    ax.plot(
        k,
        [it.measured_mean_abs * 1000 for it in res.iterations],
        "x--",
        label="mean |e| (measured)",
    )
    if np.isfinite(res.floor):
        ax.axhline(res.floor * 1000, color="k", ls=":", label="non-repeatable floor")
    ax.set_yscale("log")
    ax.set_xlabel("iteration (0 = nominal path)")
    ax.set_ylabel("error (um)")
    ax.set_xticks(k)
    ax.legend()
    ax.set_title(f"Closed loop on {res.part.name}")
    fig.tight_layout()
    return png_bytes(fig)


def write_loop(res: LoopResult, out_dir) -> list:
    """loop.md (the report), loop.csv (one row per iteration), feature_points.csv (the
    paper's 15 points, first and last cut, change in %), loop.json and loop.png, each
    atomically."""
    import json
    from pathlib import Path

    from cam import atomic

    out = Path(out_dir)
    rows = res.table()
    keys = list(rows[0])
    csv = "\n".join([",".join(keys)] + [",".join(f"{r[k]}" for k in keys) for r in rows])
    first, last = res.iterations[0].features, res.iterations[-1].features
    feat = ["u,v,before_mm,after_mm,improvement_pct"] + [
        f"{u:g},{v:g},{b:.6f},{a:.6f},{100 * (1 - abs(a) / max(abs(b), 1e-12)):.1f}"
        for (u, v), b, a in zip(FEATURE_POINTS, first, last, strict=True)
    ]
    summary = {
        "part": res.part.name,
        "iterations": rows,
        "floor_mm": res.floor if np.isfinite(res.floor) else None,
        "floor_parts": {k: (v if np.isfinite(v) else None) for k, v in res.floor_parts.items()},
        "warnings": {it.index: list(it.warnings) for it in res.iterations if it.warnings},
    }
    from compensation.report import write_loop_report

    return [
        write_loop_report(out, res),
        atomic.write_text(out / "loop.csv", csv + "\n"),
        atomic.write_text(out / "feature_points.csv", "\n".join(feat) + "\n"),
        atomic.write_text(out / "loop.json", json.dumps(summary, indent=2) + "\n"),
        atomic.write_bytes(out / "loop.png", _loop_png(res)),
    ]
