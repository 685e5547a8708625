"""The diagnosis's outputs: its text, JSON summary, per-point CSV and PNG plots
(:func:`write_diagnosis`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from cam import atomic
from compensation.diagnose.core import Diagnosis
from compensation.diagnose.evidence import EVIDENCE_TEMPERATURE
from compensation.diagnose.refit import Refit
from compensation.diagnose.words import fmt

__all__ = ["diagnosis_text", "maps_png", "ranking_png", "refit_png", "write_diagnosis"]


def diagnosis_text(d: Diagnosis, refit: Refit | None = None) -> str:
    """The diagnosis in words (``diagnosis.txt`` and the command's output): the comparison,
    the fitted parameters, the verdict, where it fails, the ranked candidates (the best
    three with their parameters), the confusable pairs and, for a ``refit``, its table."""
    um = 1000
    lines = [
        f"diagnosis of model {d.model.name} ({', '.join(d.model.effects) or 'no effects'})",
        f"  points          {d.residual.size}"
        + (f" (a spread subset of the {d.valid_points} valid points)" if d.subset else ""),
        f"  residual        RMS {d.rms * um:.1f} um, max |r| {d.max_abs * um:.1f} um, fit "
        f"{d.fit_percent:.1f} %, floor {d.floor * um:.1f} um",
        f"  in the frame    RMS {d.rms_in_frame * um:.1f} um less the datum frame's "
        f"estimated error (point noise {d.noise.get('random_sigma_mm', float('nan')) * um:.1f} um)",
        f"  Moran Z         {d.moran_z:.2f} (critical {d.z_critical}); mean offset "
        f"{d.residual.mean() * um:+.1f} um ({d.offset_z:.2f} standard errors)",
    ]
    if d.runs:
        lines.append(
            "  runs            (fitted jointly: the effects shared, each its own datum frame)"
        )
        for r in d.runs:
            if r.get("kind") == "arm":  # its rows: coordinates less the placements' part
                lines.append(
                    f"    {r['label']:<14}{r['points']:5d} coordinates of the arm, RMS "
                    f"{r['rms_mm'] * um:6.1f} um, noise {r['floor_mm'] * um:5.1f} um, lack of "
                    f"fit {r['misfit_z']:5.2f} standard errors"
                    + ("" if r.get("registered", True) else " (its registration did not converge)")
                )
                continue
            lines.append(
                f"    {r['label']:<14}{r['points']:5d} points, RMS {r['rms_mm'] * um:6.1f} um, "
                f"floor {r['floor_mm'] * um:5.1f} um, offset {r['offset_z']:5.2f} standard errors"
            )
    for k, (v, lo, hi) in d.fitted.items():
        lines.append(f"  fitted          {k} = {fmt(v)} [{fmt(lo)}, {fmt(hi)}]")
    lines.append(f"  verdict         {d.verdict}")
    if d.regions or d.rejection_regions:
        lines.append("where it fails:")
        lines += [f"  - {r['text']}" for r in (*d.regions, *d.rejection_regions)]
    if d.rejected:
        shown = ", ".join(f"{r['label']} {r['error_mm']:+.3f} mm" for r in d.rejected[:5])
        more = f" and {len(d.rejected) - 5} more" if len(d.rejected) > 5 else ""
        lines.append(
            f"  gross outliers  {len(d.rejected)} point(s) left out of the fit, largest "
            f"first: {shown}{more} (all in diagnosis.json)"
        )
    if d.candidates:
        lines.append("candidates (best first):")
        lines.append("  effect              dBIC   RMS um  Z after  share  probability")
        for c in d.candidates:
            lines.append(
                f"  {c.name:<18} {c.delta_bic:7.1f}  {c.rms_after * um:6.1f}  "
                f"{c.z_after:7.2f}  {c.share:5.1%}  {c.probability:11.3f}"
            )
        lines.append(
            f"  (nothing missing: {d.probability_model:.3f}; probabilities among the model "
            f"and these candidates, equal priors, from BIC tempered by {EVIDENCE_TEMPERATURE:g})"
        )
        for c in d.candidates[:3]:
            lines.append(f"  {c.name}: {c.explanation}")
            for p, (v, lo, hi) in c.params.items():
                lines.append(
                    f"      {p} = {fmt(v)} {c.units[p]} (95 % simultaneous: {fmt(lo)} .. {fmt(hi)})"
                )
    if d.confusable:
        lines.append("confusable on this measurement plan:")
        for c in d.confusable:
            a, b = c["pair"]
            how = {
                "correlated": f"correlation {c['correlation'] or 0:.3f}",
                "close": f"BIC {c.get('delta_bic', 0):.1f} apart",
                "not excluded": f"the second fits as well with more parameters, BIC "
                f"{c.get('delta_bic', 0):.1f} worse: not excluded",
                "fits better": f"the second fits significantly better (F test, 5 %) with "
                f"more parameters, BIC {c.get('delta_bic', 0):.1f} worse: not excluded",
                "probable": "posterior probabilities {:.2f} and {:.2f}: the evidence does not "
                "separate them".format(*c.get("probabilities", (0.0, 0.0))),
            }[c.get("kind", "correlated")]
            lines.append(f"  - {a} / {b} ({how}): {c['suggestion']}")
    if refit is not None:
        lines.append("add and refit:")
        for row in refit.table():
            lines.append(
                f"  {row['added'] or '(model)':<18} RMS {row['rms_mm'] * um:6.1f} um  Moran Z "
                f"{row['moran_z']:6.2f}  {'systematic' if row['systematic'] else 'at the floor'}"
            )
    return "\n".join(lines) + "\n"


def maps_png(d: Diagnosis) -> bytes:
    """PNG of the measured, predicted and residual errors over (u, v), the failing regions
    outlined on the residual."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4))
    on = d.on_surface
    uv, vals = d.uv[on], [d.measured[on], d.predicted[on], d.residual[on]]
    lim = max(np.abs(np.r_[vals[0], vals[1]]).max(), 1e-6) * 1000
    for ax, val, title in zip(axes, vals, ["measured", "predicted", "residual"], strict=True):
        lm = lim if title != "residual" else max(np.abs(vals[2]).max() * 1000, 1e-3)
        sc = ax.scatter(uv[:, 0], uv[:, 1], c=val * 1000, cmap="RdBu_r", vmin=-lm, vmax=lm, s=30)
        fig.colorbar(sc, ax=ax, label="error (um): + undercut, - gouge")
        ax.set_xlabel("u (along the path)")
        ax.set_ylabel("v (along the ruling)")
        ax.set_title(title)
    for r in d.regions:
        (a, b), (c, e) = r["u"], r["v"]
        axes[2].plot([a, b, b, a, a], [c, c, e, e, c], "k-", lw=1.5)
    fig.suptitle(
        f"model {d.model.name}: residual RMS {d.rms * 1000:.1f} um, Moran Z {d.moran_z:.2f}"
    )
    fig.tight_layout()
    return png_bytes(fig)


def ranking_png(d: Diagnosis) -> bytes:
    """PNG of the residual RMS after each candidate (best BIC at the top), the model's and
    the floor marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    fig, ax = plt.subplots(figsize=(8, 4))
    names = [c.name for c in d.candidates] or ["(none)"]
    rms = [c.rms_after * 1000 for c in d.candidates] or [0]
    ax.barh(names[::-1], rms[::-1])
    ax.axvline(d.rms * 1000, color="k", ls="--", label="model")
    ax.axvline(d.floor * 1000, color="k", ls=":", label="floor")
    ax.set_xlabel("residual RMS after the candidate (um)")
    ax.legend()
    ax.set_title("candidates, best BIC at the top")
    fig.tight_layout()
    return png_bytes(fig)


def refit_png(r: Refit) -> bytes:
    """PNG of the residual RMS after each added effect."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    rows = r.table()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(range(len(rows)), [x["rms_mm"] * 1000 for x in rows], "o-", label="residual RMS")
    ax.axhline(r.steps[0].floor * 1000, color="k", ls=":", label="floor")
    ax.set_xticks(range(len(rows)), ["model"] + [f"+{a}" for a in r.added])
    ax.set_ylabel("residual RMS (um)")
    ax.legend()
    ax.set_title("error after each added effect")
    fig.tight_layout()
    return png_bytes(fig)


def write_diagnosis(d: Diagnosis | Refit, out_dir) -> list[Path]:
    """diagnosis.json, diagnosis.txt, diagnosis_points.csv, diagnosis_maps.png and
    candidates.png in ``out_dir``, each written atomically; returns the paths. For a Refit:
    the files of its last step, with every step kept (``steps`` in diagnosis.json: each
    step's summary and the effect it added; diagnosis.txt: each step's text in order), the
    refit's table, the candidates of its first step, refit.png and before_maps.png."""
    out = Path(out_dir)
    refit = d if isinstance(d, Refit) else None
    last = refit.steps[-1] if refit else d
    first = refit.steps[0] if refit else d
    summary = last.summary()
    text = diagnosis_text(last, refit)
    if refit:
        summary["refit"] = refit.table()
        added = ("", *refit.added)
        summary["steps"] = [
            {"added": a, **s.summary()} for s, a in zip(refit.steps, added, strict=True)
        ]
        base = set(first.model.effects)

        def head(k: int, step) -> str:
            if k == 0:
                return "step 0: the model"
            extra = [e for e in step.model.effects if e not in base]
            dropped = f"{added[k]}, " if added[k].startswith("drop ") else ""
            return f"step {k}: {dropped}{'with ' + ', '.join(extra) if extra else 'the model'}"

        heads = [head(k, st) for k, st in enumerate(refit.steps)]
        parts = [diagnosis_text(s) for s in refit.steps[:-1]] + [text]
        text = "\n".join(f"== {h}\n{t}" for h, t in zip(heads, parts, strict=True))
    on = last.on_surface  # the surface points (an arm run's rows are no points)
    rows = ["u,v,x,y,z,measured_mm,predicted_mm,residual_mm"] + [
        f"{a:.6f},{b:.6f},{x:.6f},{yy:.6f},{z:.6f},{mm:.6f},{p:.6f},{r:.6f}"
        for (a, b), (x, yy, z), mm, p, r in zip(
            last.uv[on],
            last.xyz[on],
            last.measured[on],
            last.predicted[on],
            last.residual[on],
            strict=True,
        )
    ]
    if last.runs:  # which run each point is of, first
        labels = [
            r["label"] for r in last.runs if r.get("kind") != "arm" for _ in range(r["points"])
        ]
        rows = ["run," + rows[0]] + [
            f"{lab},{row}" for lab, row in zip(labels, rows[1:], strict=True)
        ]
    files = [
        atomic.write_text(out / "diagnosis.json", json.dumps(_jsonable(summary), indent=2) + "\n"),
        atomic.write_text(out / "diagnosis.txt", text),
        atomic.write_text(out / "diagnosis_points.csv", "\n".join(rows) + "\n"),
        atomic.write_bytes(out / "diagnosis_maps.png", maps_png(last)),
        atomic.write_bytes(out / "candidates.png", ranking_png(first)),
    ]
    if refit:
        files.append(atomic.write_bytes(out / "refit.png", refit_png(refit)))
        files.append(atomic.write_bytes(out / "before_maps.png", maps_png(first)))
    return files


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
