"""A rover run's course: the terrain of a run, the part of it the map covers, the metre bar.

Shared by the standalone runs (:mod:`rover.run`, :mod:`rover.single_leg`) and the modules
(:mod:`rover.modules`); :mod:`rover.run` re-exports these names.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tca.rover.terrain import Terrain, make_terrain

__all__ = ["terrain_for", "map_extent", "metre_bar", "bar_to"]


def metre_bar(total_m: float, desc: str) -> Any:
    """A tqdm bar on stderr counting metres up to ``total_m``; move it with :func:`bar_to`."""
    import sys

    from tqdm import tqdm

    return tqdm(total=float(total_m), unit="m", desc=desc, file=sys.stderr,
                bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} m [{elapsed}<{remaining}]")


def bar_to(bar: Any, value: float) -> None:
    """Move ``bar`` forward to ``value``, never past its total (tqdm warns "clamping frac"
    when n > total, which sums of rounded increments reach) and never backwards."""
    if bar is None:
        return
    value = min(float(value), float(bar.total))
    if value > bar.n:
        bar.n = value
        bar.refresh()


def terrain_for(kind: str, seed: int, distance: float, start_x: float = 1.0) -> Terrain:
    """The standard terrain of a run: the default 30 m strip, longer if the walk needs it."""
    length = max(30.0, float(np.ceil(start_x + distance + 5.0)))
    return make_terrain(kind, seed=seed, length=length)


def map_extent(terrain: Terrain, start_x: float, distance: float,
               half_width: float = 3.0) -> tuple[float, float, float, float]:
    """The part of the terrain a walk maps: from behind the start to well past the goal,
    ``half_width`` either side of the path (cells stay on the terrain grid points)."""
    xmin, xmax, ymin, ymax = terrain.extent
    r = terrain.resolution
    x0 = max(xmin, np.floor((start_x - 2.0 - xmin) / r) * r + xmin)
    x1 = min(xmax, np.ceil((start_x + distance + 6.0 - xmin) / r) * r + xmin)
    y0 = max(ymin, np.floor((-half_width - ymin) / r) * r + ymin)
    y1 = min(ymax, np.ceil((half_width - ymin) / r) * r + ymin)
    return (float(x0), float(x1), float(y0), float(y1))
