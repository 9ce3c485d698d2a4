"""The Hero run's top-down picture, ``paths.png``, drawn with matplotlib (Agg, imported lazily).

Lab, corridor, walls, door, fixtures, cups, obstacles and the robot's paths coloured by
what it was doing; axes in metres, a scale bar, a legend, a title with scenario and
seed, and labels placed so they do not overlap (tca.router.pictures, shared with the rover).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from tca.router.pictures import place_labels, scale_bar
from tca.router.pictures import pyplot as _pyplot

__all__ = ["draw_paths", "PATH_COLOURS"]

PATH_COLOURS: dict[str, str] = {"cup": "#e67800", "printer": "#8228aa", "park": "#8228aa", "recharge": "#148c3c",
                                "idle": "#148c3c", "charge": "#148c3c"}
"""The colour of a path segment by the robot's task (its kind without digits)."""

_WALLS = ((-0.15, -0.15, 10.3, 0.0), (-0.15, 6.0, 8.0, 6.15), (-0.15, 0.0, 0.0, 6.0), (8.0, 0.0, 8.15, 2.5),
          (8.0, 3.5, 8.15, 10.0), (10.15, 0.0, 10.3, 10.0), (8.0, 10.0, 10.3, 10.15))
_FIXTURES = {"bin": "#1e8c32", "printer": "#3c3c5a", "tray": "#5a5a6e", "dock": "#141414", "desk": "#8c643c"}
_OBSTACLE = "#3c5abe"
_CUP = "#dc1e1e"
_LABEL = "#282828"


def _rect(ax: Any, xa: float, ya: float, xb: float, yb: float, **kw: Any) -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((xa, ya), xb - xa, yb - ya, **kw))


def _rooms(ax: Any, sim: dict[str, Any], labels: list[tuple[float, float, str, str]]) -> None:
    """Floor, walls and the door (red if it was closed during the run)."""
    from .world import LAB_BOUNDS

    _rect(ax, *LAB_BOUNDS, fc="#e1e1e1", ec="none", zorder=0)
    _rect(ax, 8.15, 0.0, 10.15, 10.0, fc="#e8e8e8", ec="none", zorder=0)
    for w in _WALLS:
        _rect(ax, *w, fc="#464646", ec="none", zorder=1)
    doors = [e for e in sim.get("applied", []) if e["kind"] == "door"]
    closed = [e["t"] for e in doors if not e["args"].get("open")]
    opened = [e["t"] for e in doors if e["args"].get("open")]
    _rect(ax, 8.03, 2.5, 8.12, 3.5, fc="#aa3c28" if closed else "#966e46", ec="none", zorder=2)
    text = "door"
    if closed:
        text += f" closed t={closed[0]:.0f}s" + (f", open t={opened[0]:.0f}s" if opened else "")
    labels.append((8.12, 3.0, text, "#782814"))
    ax.text(4.0, 5.75, "lab", ha="center", va="top", fontsize=9, color="#777777", zorder=1)
    ax.text(9.15, 9.75, "corridor", ha="center", va="top", fontsize=9, color="#777777", zorder=1)


def _things(ax: Any, sim: dict[str, Any], labels: list[tuple[float, float, str, str]]) -> None:
    """Fixtures, obstacles, distractors and the cups (ring where it began, dot where it ended)."""
    from matplotlib.patches import Circle

    for o in sim.get("objects", []):
        if o["kind"] in _FIXTURES:
            sx, sy = o["size"][0] / 2, o["size"][1] / 2
            _rect(ax, o["x"] - sx, o["y"] - sy, o["x"] + sx, o["y"] + sy, fc=_FIXTURES[o["kind"]], ec="none", zorder=2)
            labels.append((o["x"], o["y"] - sy, o["kind"], _LABEL))
    for e in sim.get("applied", []):
        a = e["args"]
        if e["kind"] == "add_obstacle":
            s = float(a.get("size", 0.4)) / 2
            _rect(ax, a["x"] - s, a["y"] - s, a["x"] + s, a["y"] + s, fc=_OBSTACLE, ec="none", zorder=2)
            if e["t"] > 0:
                labels.append((a["x"] + s, a["y"], f"obstacle appears t={e['t']:.0f}s", _OBSTACLE))
        elif e["kind"] == "add_distractor":
            _rect(ax, a["x"] - 0.12, a["y"] - 0.12, a["x"] + 0.12, a["y"] + 0.12, fc="none", ec=_CUP, lw=1.2, zorder=3)
            labels.append((a["x"] + 0.12, a["y"], "not a cup", _CUP))
        elif e["kind"] == "add_cup":
            ax.add_patch(Circle((a["x"], a["y"]), 0.08, fc="none", ec=_CUP, lw=1.5, zorder=3))
    for o in sim.get("objects", []):
        if o["kind"] in ("cup", "paper"):
            ax.add_patch(Circle((o["x"], o["y"]), 0.06, fc=_CUP if o["kind"] == "cup" else "white", ec="black",
                                lw=0.8, zorder=4))
    for r in sim.get("records", []):
        data = r.get("data") or {}
        if r.get("beat") == "printout_set_down" and data.get("x") is not None:
            _rect(ax, data["x"] - 0.12, data["y"] - 0.09, data["x"] + 0.12, data["y"] + 0.09, fc="none",
                  ec=PATH_COLOURS["printer"], lw=1.5, zorder=4)
            labels.append((data["x"], data["y"], f"printout set down t={r['t']:.0f}s", PATH_COLOURS["printer"]))
        elif r.get("beat") == "cups_spotted":
            for c in data.get("cups", []):
                labels.append((c["x"], c["y"], f"cup {c['id']}", _CUP))


def _paths(ax: Any, sim: dict[str, Any]) -> None:
    """The robot's path, one colour per task; jumps (teleports, gaps > 0.5 m) are not joined."""
    from matplotlib.collections import LineCollection

    pts = sim.get("path", [])
    segs, cols = [], []
    for a, b in zip(pts[:-1], pts[1:], strict=False):
        if math.dist(a[1:3], b[1:3]) > 0.5:
            continue
        kind = "".join(ch for ch in (b[3] or "") if ch.isalpha())
        segs.append([(a[1], a[2]), (b[1], b[2])])
        cols.append(PATH_COLOURS.get(kind, "#5a5a5a"))
    if segs:
        ax.add_collection(LineCollection(segs, colors=cols, linewidths=1.8, zorder=5, capstyle="round"))


def _legend(ax: Any) -> Any:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=PATH_COLOURS["cup"], lw=2, label="path: cups"),
               Line2D([], [], color=PATH_COLOURS["printer"], lw=2, label="path: printout"),
               Line2D([], [], color=PATH_COLOURS["recharge"], lw=2, label="path: charging"),
               Line2D([], [], color="#5a5a5a", lw=2, label="path: other"),
               Patch(fc=_OBSTACLE, label="obstacle"),
               Line2D([], [], ls="none", marker="o", mfc="none", mec=_CUP, ms=8, label="cup at start"),
               Line2D([], [], ls="none", marker="o", mfc=_CUP, mec="black", ms=6, label="cup at end"),
               Line2D([], [], ls="none", marker="s", mfc="black", mec="black", ms=5, label="start")]
    return ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)




def draw_paths(sim: dict[str, Any], path: Path, scale: float = 60.0) -> None:
    """Write the top-down picture of a run to ``path``; ``scale``: pixels per metre (about)."""
    from .world import PLACES

    plt = _pyplot()
    x0, y0, x1, y1 = -0.6, -0.6, 11.0, 10.6
    dpi = 120
    fig, ax = plt.subplots(figsize=((x1 - x0) * scale / 100 + 2.4, (y1 - y0) * scale / 100 + 1.0), dpi=dpi)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_facecolor("#fafafa")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    labels: list[tuple[float, float, str, str]] = []
    _rooms(ax, sim, labels)
    _things(ax, sim, labels)
    _paths(ax, sim)
    sx, sy = PLACES["start"]
    ax.plot([sx], [sy], ls="none", marker="s", color="black", ms=5, zorder=6)
    labels.append((sx, sy, "start", "black"))
    legend = _legend(ax)
    scale_bar(ax, x1 - x0, loc="lower right")
    ax.set_title(f"Hero 2000, scenario {sim.get('scenario')}, seed {sim.get('seed')}: "
                 f"{sim.get('cups_delivered')}/{sim.get('cups_total')} cups, printout "
                 f"{'delivered' if sim.get('printout_delivered') else 'not delivered'}, "
                 f"{sim.get('collisions')} collisions, battery min {float(sim.get('battery_min', 0)):.0%}, "
                 f"{float(sim.get('sim_time_s', 0)):.0f} s simulated", loc="left", fontsize=10)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    place_labels(ax, labels, fontsize=8, avoid=[legend.get_window_extent(renderer)])
    fig.savefig(path, dpi=dpi, bbox_inches="tight", pad_inches=0.15)
    plt.close(fig)
