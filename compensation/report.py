"""Inspection reports as Markdown with PNG figures beside them (readable in any viewer,
rendered by code hosts): one per compensated part, one per closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cam import atomic
from cam.errormap import draw_error_map, png_bytes

__all__ = ["write_compensation", "write_loop_report", "write_part_report"]


def _compensation_png(comp) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = comp.path.check
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.6))
    draw_error_map(
        fig, a1, c.u, c.v, c.error, "envelope offset", "Compensated path against the design"
    )
    pred = np.nan_to_num(comp.predicted)
    draw_error_map(
        fig, a2, c.u, c.v, pred, "predicted error", "Predicted after the recut (probed region)"
    )
    fig.tight_layout()
    return png_bytes(fig)


def write_part_report(out_dir: str | Path, part, m, comp, source: str) -> list[Path]:
    """``report.md`` and ``compensation.png`` for one compensated measurement ``m`` (a
    :class:`metrology.report.Measurement`, whose files are already in ``out_dir``) and its
    :class:`compensation.mirror.CompensatedPath`."""
    out = Path(out_dir)
    s, cs = m.summary(), comp.summary()
    a = s["alignment"]
    e, sy = s["error"], s["systematic"]
    lines = [
        f"# Compensation report: {part.name}",
        "",
        f"Measured points: `{source}`; {s['surface_points']} surface points, "
        f"{s['evaluated_points']} evaluated, gross outliers: {', '.join(s['rejected']) or 'none'}.",
        "",
        "## Alignment",
        "",
        "| item | value |",
        "|---|---|",
        f"| frame of the errors | {s['frame']} |",
    ]
    if "coarse" in a:
        for p in a["coarse"]["planes"]:
            lines.append(
                f"| datum {p['name']} ({p['role']}) | {p['points']} points, RMS "
                f"{p['rms_mm'] * 1000:.1f} um, flatness {p['flatness_mm'] * 1000:.1f} um |"
            )
        lines.append(
            f"| surface best fit from the datum frame | "
            f"{a['fine_minus_datums']['translation_mm']:.3f} mm, "
            f"{a['fine_minus_datums']['rotation_rad'] * 1000:.3f} mrad |"
        )
    lines += [
        f"| fine alignment | {a['fine']['status']}, RMS {a['fine']['rms_mm'] * 1000:.1f} um |",
        "",
        "## Before",
        "",
        f"Mean |e| {e['mean_abs_mm'] * 1000:.1f} um, max |e| {e['max_abs_mm'] * 1000:.1f} um, "
        f"mean {e['mean_mm'] * 1000:+.1f} um (+ undercut, - gouge).",
        "",
        "![deviation map](deviation_map.png)",
        "",
        "## Systematic and random error",
        "",
        f"Systematic field: {m.decomposition.patches} patch(es) {m.decomposition.interior_knots}, "
        f"status {m.decomposition.status}; mean |e_s| {sy['mean_abs_mm'] * 1000:.1f} um. "
        f"Random sigma {s['random_sigma_mm'] * 1000:.1f} um. Moran Z (corrected / plain) of "
        f"the last fit: {m.decomposition.history[-1].corrected.z:+.2f} / "
        f"{m.decomposition.history[-1].plain.z:+.2f}.",
        "",
        "![histogram](histogram.png)",
        "",
        "## Compensation",
        "",
        f"Tool-axis fit {cs['fit_status']}, minimax residual {cs['fit_max_abs_mm'] * 1000:.1f} um. "
        f"Envelope moved {cs['envelope_offset_mm']['min']:+.3f} to "
        f"{cs['envelope_offset_mm']['max']:+.3f} mm; radial depth on a fresh blank "
        f"{cs['radial_depth_mm']['min']:.3f} to {cs['radial_depth_mm']['max']:.3f} mm. "
        f"Predicted after the recut: mean |e| {cs['predicted_after']['mean_abs_mm'] * 1000:.1f} "
        f"um, max |e| {cs['predicted_after']['max_abs_mm'] * 1000:.1f} um.",
        "",
        "![compensation](compensation.png)",
        "",
    ]
    if cs["warnings"]:
        lines += ["Warnings:", ""] + [f"- {w}" for w in cs["warnings"]] + [""]
    return [
        atomic.write_bytes(out / "compensation.png", _compensation_png(comp)),
        atomic.write_text(out / "report.md", "\n".join(lines)),
    ]


def write_loop_report(out_dir: str | Path, res) -> Path:
    """``loop.md`` beside the loop's ``loop.png``: the per-iteration table, the floor and
    the paper's 15 feature points (first and last cut)."""
    from compensation.sim.loop import FEATURE_POINTS

    its = res.iterations
    lines = [
        f"# Closed loop: {res.part.name}",
        "",
        "| iteration | mean \\|e\\| (um) | max \\|e\\| (um) | RMS (um) "
        "| measured mean \\|e\\| (um) | Moran Z | Moran Z, frame out | rigid z | patches |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for it in its:
        lines.append(
            f"| {it.index} | {it.mean_abs * 1000:.1f} | {it.max_abs * 1000:.1f} | "
            f"{it.rms * 1000:.1f} | {it.measured_mean_abs * 1000:.1f} | {it.moran_z:.2f} | "
            f"{it.moran_z_frame:.2f} | {it.rigid_z:.2f} | {it.patches} |"
        )
    floor = f"{res.floor * 1000:.1f} um" if np.isfinite(res.floor) else "not computed"
    lines += [
        "",
        f"Non-repeatable floor (mean |e|): {floor}. Truth over the probed region; measured "
        "in the datum frame. Moran Z: the corrected test of the measured errors about their "
        "mean; frame out: the same with the datum frame's six rigid-motion signatures "
        "projected out; rigid z: the errors' part along a constant and the six signatures "
        "against what the noise explains (one-sided; critical value 2.33 for all three).",
    ]
    fp = res.floor_parts
    if fp.get("shared_sigma_mm") is not None:
        lines.append(
            f"The cut's noise moves the points it generates at one instant together (a "
            f"ruling): {fp['shared_sigma_mm'] * 1000:.1f} um with a correlation time of "
            f"{fp['shared_corr_time_s']:.2f} s, by maximum likelihood from the floor's repeat "
            "cuts; both frame-free tests and the filter count it as noise."
        )
    if fp.get("repeat_scale_dof"):
        lines.append(
            f"The noise of the two frame-free tests and of the rigid filter is scaled by "
            f"{fp['repeat_scale']:.2f}: how much more the floor's repeat cuts spread than the "
            "frame, the probing, the shared noise and the stated wander say "
            f"({fp['repeat_scale_dof']} degrees of freedom)."
        )
    gains = [f"{it.model_gain:.3f}" for it in its if np.isfinite(it.model_gain)]
    if gains:
        lines += [
            "",
            "Each compensation was divided by the model's gain (its change of error per "
            f"change of the envelope), by iteration: {', '.join(gains)}.",
        ]
    lines += [
        "",
        "![loop](loop.png)",
        "",
        "## Feature points (the paper's Table 2)",
        "",
        "| u | v | before (um) | after (um) | improvement |",
        "|---:|---:|---:|---:|---:|",
    ]
    for (u, v), b, a in zip(FEATURE_POINTS, its[0].features, its[-1].features, strict=True):
        lines.append(
            f"| {u:g} | {v:g} | {b * 1000:+.1f} | {a * 1000:+.1f} | "
            f"{100 * (1 - abs(a) / max(abs(b), 1e-12)):.0f} % |"
        )
    return atomic.write_text(Path(out_dir) / "loop.md", "\n".join(lines) + "\n")


def write_compensation(
    out_dir: str | Path,
    part,
    m,
    comp,
    program,
    path_ik,
    source: str,
    tolerance: float = 0.05,
) -> list[Path]:
    """Every file of one compensated measurement in ``out_dir``: the measurement report of
    ``m`` (tolerance band +-``tolerance`` mm), ``compensated_cl.csv`` of ``comp``, the
    compensated ``program`` (joints CSV, KRL, RAPID) with its reachability report from
    ``path_ik``, and ``report.md``; ``source`` names the measured file. Returns the files."""
    from cam.cl import write_cl
    from metrology.report import write_measure_report
    from robotprog.export import program_name, write_program_files
    from robotprog.report import write_program_report

    out = Path(out_dir)
    files = write_measure_report(part, m, out, tolerance)
    files.append(write_cl(out / "compensated_cl.csv", comp.path.cl, {"compensated": source}))
    files += write_program_files(out, program, program_name(part.name))
    files += write_program_report(out, program, path_ik)
    files += write_part_report(out, part, m, comp, source)
    return files
