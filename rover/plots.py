"""Pictures people can read: the rover's elevation map and the helpers it is drawn with.

matplotlib is imported inside the drawing functions (Agg backend), so importing this
module -- and starting ``tca`` -- stays fast.  Every picture has axes in metres, a scale
bar, a legend and a title; labels are placed so they do not overlap (:func:`place_labels`).
"""

from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from tca.router.pictures import nice_length, place_labels, scale_bar
from tca.router.pictures import pyplot as _pyplot

__all__ = ["elevation_png", "scale_bar", "place_labels", "nice_length", "UNKNOWN_GREY"]

UNKNOWN_GREY = (128, 128, 128)
"""The colour of cells the map has not seen (exactly this RGB, so tests can find it)."""




def _height_rgb(height: np.ndarray, lo: float, hi: float, cmap: Any) -> np.ndarray:
    """uint8 RGB of the heights (row 0 = lowest y), unknown cells exactly :data:`UNKNOWN_GREY`."""
    known = np.isfinite(height)
    t = np.clip((np.where(known, height, lo) - lo) / (hi - lo), 0.0, 1.0)
    rgb = (cmap(t)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~known] = UNKNOWN_GREY
    return rgb


def elevation_png(
    path: str,
    height: np.ndarray,
    origin: tuple[float, float],
    resolution: float,
    footfalls: Iterable[Any] | None = None,
    path_xy: Iterable[Any] | None = None,
    scale: int = 3,
    hmin: float | None = None,
    hmax: float | None = None,
    title: str | None = None,
) -> None:
    """Write the elevation map (+x right, +y up) with a height colour bar, scale bar, legend.

    ``height``: (ny, nx) cell heights, NaN where unknown (drawn grey); ``origin``: the
    centre of cell (0, 0) in metres; ``footfalls``: (x, y[, ...]) points (red dots);
    ``path_xy``: the body path (white line).  ``scale``: at least this many pixels per cell.
    """
    plt = _pyplot()
    from matplotlib import colors
    from matplotlib import patheffects as pe

    ny, nx = height.shape
    known = np.isfinite(height)
    lo = float(np.nanmin(height)) if hmin is None and known.any() else (hmin if hmin is not None else 0.0)
    hi = float(np.nanmax(height)) if hmax is None and known.any() else (hmax if hmax is not None else 1.0)
    if hi <= lo:
        hi = lo + 1e-3
    cmap = plt.get_cmap("viridis")
    rgb = _height_rgb(height, lo, hi, cmap)
    r = float(resolution)
    x0, y0 = origin[0] - r / 2, origin[1] - r / 2
    x1, y1 = x0 + nx * r, y0 + ny * r

    dpi = 100
    map_w = max(nx * scale, 900) / dpi
    map_h = max(map_w * ny / nx, 1.6)
    fig, ax = plt.subplots(figsize=(map_w + 2.0, map_h + 1.7), dpi=dpi)
    ax.imshow(rgb, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest", aspect="equal")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    stroke = [pe.Stroke(linewidth=3.2, foreground="black"), pe.Normal()]
    pts = np.asarray([(float(q[0]), float(q[1])) for q in path_xy or []], dtype=float).reshape(-1, 2)
    if len(pts) >= 2:
        ax.plot(pts[:, 0], pts[:, 1], color="white", lw=1.8, path_effects=stroke, label="body path", zorder=3)
    feet = np.asarray([(float(q[0]), float(q[1])) for q in footfalls or []], dtype=float).reshape(-1, 2)
    if len(feet):
        ax.scatter(feet[:, 0], feet[:, 1], s=max(12, 4 * scale * scale), c=[(230 / 255, 30 / 255, 30 / 255)],
                   edgecolors="black", linewidths=0.6, label=f"footfalls ({len(feet)})", zorder=4)
    ax.plot([], [], ls="none", marker="s", ms=8, color=tuple(c / 255 for c in UNKNOWN_GREY),
            label="not mapped")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.55 / map_h), ncol=3, fontsize=8,  # below the x label
              frameon=False)
    scale_bar(ax, x1 - x0, loc="lower right")
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    sm = plt.cm.ScalarMappable(norm=colors.Normalize(lo, hi), cmap=cmap)
    cax = make_axes_locatable(ax).append_axes("right", size=0.18, pad=0.12)
    bar = fig.colorbar(sm, cax=cax)
    bar.set_label("height (m)")
    ax.set_title(title or "elevation map", loc="left", fontsize=11)
    fig.savefig(path, dpi=dpi, bbox_inches="tight", pad_inches=0.15)
    plt.close(fig)
