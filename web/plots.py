"""The page's plotly figures, built from plain numbers (no viser): residual RMS against
the effects added to the model, error against compensation iteration, and the histogram
of the errors with the tolerance band. Inputs in mm; the plots in µm."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["histogram_figure", "iteration_figure", "rms_figure"]


def _layout(fig, title: str, x: str, y: str):
    fig.update_layout(
        title={"text": title, "font": {"size": 13}},
        xaxis_title=x,
        yaxis_title=y,
        margin={"l": 50, "r": 10, "t": 40, "b": 40},
        height=300,
        legend={"orientation": "h", "y": -0.25},
        template="plotly_white",
    )
    return fig


def rms_figure(history: Sequence[tuple[str, float]]):
    """Residual RMS (µm) after each change of the model: history = [(change, rms mm)],
    the first entry the model as loaded."""
    import plotly.graph_objects as go

    labels = [h[0] for h in history]
    y = [h[1] * 1000 for h in history]
    fig = go.Figure(
        go.Scatter(
            x=list(range(len(y))),
            y=y,
            mode="lines+markers+text",
            text=[f"{v:.1f}" for v in y],
            textposition="top center",
            name="residual RMS",
            hovertext=labels,
        )
    )
    fig.update_xaxes(tickvals=list(range(len(y))), ticktext=labels)
    return _layout(fig, "Residual RMS against the effects added", "model", "RMS (µm)")


def iteration_figure(iterations: Sequence) -> object:
    """Mean |e| (µm) per compensation iteration (0 = the cut measured first): measured,
    truth (simulated world only) and predicted before the cut; items with the attributes
    of :class:`web.pipeline.Iteration`."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for attr, name, dash in (
        ("measured_mean_abs", "measured mean |e|", "solid"),
        ("measured_max_abs", "measured max |e|", "dot"),
        ("truth_mean_abs", "truth mean |e| (simulation)", "dash"),
        ("predicted_mean_abs", "predicted mean |e|", "dashdot"),
    ):
        pts = [(it.index, getattr(it, attr)) for it in iterations if getattr(it, attr) is not None]
        if pts:
            fig.add_trace(
                go.Scatter(
                    x=[p[0] for p in pts],
                    y=[p[1] * 1000 for p in pts],
                    mode="lines+markers",
                    name=name,
                    line={"dash": dash},
                )
            )
    fig.update_xaxes(dtick=1)
    return _layout(fig, "Error against compensation iteration", "iteration", "error (µm)")


def histogram_figure(
    measured: np.ndarray | None, residual: np.ndarray | None, tolerance: float
) -> object:
    """Histograms (µm) of the measured errors and, with a diagnosis, of the residuals
    (measured - model); the tolerance band +-``tolerance`` mm as dashed lines."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for vals, name in ((measured, "measured error"), (residual, "residual (measured - model)")):
        if vals is not None and np.size(vals):
            fig.add_trace(go.Histogram(x=np.asarray(vals) * 1000, name=name, opacity=0.65))
    for t in (-tolerance * 1000, tolerance * 1000):
        fig.add_vline(x=t, line_dash="dash", line_color="black")
    fig.update_layout(barmode="overlay")
    return _layout(fig, f"Errors (tolerance ±{tolerance * 1000:g} µm)", "error (µm)", "points")
