"""The picture helpers both testbeds draw with (rover's map.png, Hero's paths.png).

matplotlib is imported inside the functions (Agg backend), so importing this module stays
fast and needs no extra; the drawing itself needs matplotlib (``tca[rover]``/``tca[hero]``).
Every picture has axes in metres, a scale bar of a round length (:func:`scale_bar`) and
labels placed so that they do not overlap (:func:`place_labels`).
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

__all__ = ["pyplot", "nice_length", "scale_bar", "place_labels"]


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def nice_length(span: float) -> float:
    """A round length (1, 2 or 5 times a power of ten) about a fifth of ``span``."""
    target = max(span, 1e-9) / 5.0
    power = 10.0 ** math.floor(math.log10(target))
    for m in (5.0, 2.0, 1.0):
        if m * power <= target:
            return float(m * power)
    return float(power)


def scale_bar(ax: Any, span_m: float, loc: str = "lower left", color: str = "black") -> None:
    """A labelled bar of a round length in metres (axes in metres, equal aspect)."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    length = nice_length(span_m)
    label = f"{length:g} m" if length >= 1 else f"{length * 100:g} cm"
    bar = AnchoredSizeBar(ax.transData, length, label, loc, pad=0.4, borderpad=0.6, sep=3,
                          color=color, frameon=True, size_vertical=span_m / 300.0)
    bar.patch.set_alpha(0.75)
    ax.add_artist(bar)


def _overlaps(box: Any, placed: list[Any]) -> bool:
    return any(box.overlaps(p) for p in placed)


def place_labels(ax: Any, labels: Sequence[tuple[float, float, str, Any]], fontsize: float = 8.0,
                 avoid: Iterable[Any] = ()) -> list[Any]:
    """Put each ``(x, y, text, colour)`` label near its point where it overlaps no other label.

    A greedy, adjustText-like placement: offsets in eight directions at growing
    distances are tried in display space and the first free one is used; a thin leader
    line joins a label moved far from its point.  ``avoid``: display-space boxes (e.g. the
    legend's) labels keep off.  Returns the text artists.
    """
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    placed = list(avoid)
    out = []
    dirs = [(1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1)]
    for x, y, text, colour in labels:
        t = ax.annotate(text, (x, y), xytext=(6, 6), textcoords="offset points", fontsize=fontsize,
                        color=colour, ha="left", va="bottom", zorder=6,
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7})
        chosen = None
        for radius in (6, 14, 24, 36, 50, 66):
            for dx, dy in dirs:
                t.set_position((dx * radius, dy * radius))
                t.set_ha("left" if dx > 0 else "right" if dx < 0 else "center")
                t.set_va("bottom" if dy > 0 else "top" if dy < 0 else "center")
                box = t.get_window_extent(renderer).expanded(1.05, 1.1)
                inside = frame.contains(box.x0, box.y0) and frame.contains(box.x1, box.y1)
                if inside and not _overlaps(box, placed):
                    chosen = (radius, box)
                    break
            if chosen:
                break
        if chosen is None:  # nowhere free: keep the first spot rather than lose the label
            t.set_position((6, 6))
            t.set_ha("left")
            t.set_va("bottom")
            chosen = (6, t.get_window_extent(renderer))
        if chosen[0] > 14:
            ax.annotate("", (x, y), xytext=t.get_position(), textcoords="offset points",
                        arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.8, "alpha": 0.9}, zorder=6)
        placed.append(chosen[1])
        out.append(t)
    return out
