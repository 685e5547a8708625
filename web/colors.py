"""Colours of signed surface errors as the page shows them: a diverging map centred on zero
(blue gouge, white zero, red undercut; matplotlib's RdBu_r), a symmetric colour limit that
never hides the tolerance band, and the colour bar as an RGB image with its units (µm) and
the tolerance band marked. Errors in mm; labels in µm.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = [
    "MISSING_RGB",
    "colour_bar_image",
    "colour_limit",
    "diverging_rgb",
]

MISSING_RGB = (150, 150, 150)  # where a value is not known (NaN): outside the probed region
_LUT_SIZE = 511  # odd, so that zero falls on a table entry of its own (white)


@functools.cache
def _lut() -> np.ndarray:
    """(511, 3) uint8: matplotlib's RdBu_r sampled evenly (made on first use)."""
    import matplotlib

    cmap = matplotlib.colormaps["RdBu_r"]
    return (cmap(np.linspace(0.0, 1.0, _LUT_SIZE))[:, :3] * 255).round().astype(np.uint8)


def colour_limit(values: np.ndarray, tolerance: float) -> float:
    """Symmetric colour limit (mm): the largest |value| (NaN ignored), at least the
    tolerance, so the band always fits on the bar and a tiny error never looks red."""
    v = np.asarray(values, float)
    finite = v[np.isfinite(v)]
    big = float(np.abs(finite).max()) if finite.size else 0.0
    return max(big, float(tolerance), 1e-6)


def diverging_rgb(values: np.ndarray, limit: float) -> np.ndarray:
    """RGB uint8 (n, 3) of signed errors values : (n,) mm on the diverging map, saturated at
    +-limit (mm); NaN gets :data:`MISSING_RGB`. Vectorised: a table lookup."""
    v = np.asarray(values, float)
    x = np.clip(np.nan_to_num(v, nan=0.0) / max(limit, 1e-12), -1.0, 1.0)
    idx = np.rint((x + 1.0) * 0.5 * (_LUT_SIZE - 1)).astype(np.intp)
    rgb = _lut()[idx]
    missing = ~np.isfinite(v)
    if missing.any():
        rgb = rgb.copy()
        rgb[missing] = MISSING_RGB
    return rgb


def colour_bar_image(
    limit: float, tolerance: float, title: str, width: int = 560, height: int = 150
) -> np.ndarray:
    """The colour bar of :func:`diverging_rgb` at ``limit`` (mm) as an RGB image
    (height, width, 3) uint8: ticks in µm, the tolerance band +-``tolerance`` (mm) drawn
    as dashed lines, and ``title`` above it."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import ListedColormap, Normalize
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.05, 0.42, 0.9, 0.25))
    lim = limit * 1000
    norm = Normalize(-lim, lim)
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=ListedColormap(_lut() / 255.0))
    bar = fig.colorbar(sm, cax=ax, orientation="horizontal")
    bar.set_label("signed error (µm): - gouge, + undercut", fontsize=9)
    bar.ax.tick_params(labelsize=8)
    tol = tolerance * 1000
    for t in (-tol, tol):
        if -lim <= t <= lim:
            bar.ax.axvline(t, color="k", lw=1.4, ls="--")
    fig.text(
        0.5,
        0.86,
        f"{title}; tolerance ±{tol:g} µm (dashed)",
        ha="center",
        va="center",
        fontsize=9,
    )
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
    return img
