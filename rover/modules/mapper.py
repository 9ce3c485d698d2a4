"""``rover.mapper``: the elevation map, fused from the sim's scans.

Command ``rover.map`` (and query ``rover.fuse``) pull a scan from the sim and fuse it;
``rover.map_since`` ships the cells changed since a version (the planner keeps a
replica); ``rover.map.*`` facts; inform ``rover.contact`` (the contact monitor's action)
records where a leg met what the laser did not show.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from tca.host import Part
from tca.sdk import Module
from tca.rover.elevation import ElevationMap
from tca.rover.gait import GaitParams, Perception
from tca.rover.modules.config import RunConfig
from tca.rover.modules.wire import MAP_SUMMARY, WINDOW, map_window, points_of
from tca.rover.course import map_extent, terrain_for

__all__ = ["Mapper"]


class Mapper(Part):
    """``rover.mapper``: the elevation map, fused from the sim's scans."""

    name = "rover.mapper"

    def __init__(self, cfg: RunConfig) -> None:
        ter = terrain_for(cfg.terrain, cfg.seed, cfg.distance, cfg.start_x)  # for the map's extent only
        self.map = ElevationMap(map_extent(ter, cfg.start_x, cfg.distance), resolution=ter.resolution)
        self.perception = Perception(cast(Any, None), self.map, GaitParams())  # no scanner: the sim has it
        self.version = 0
        self.changes: list[tuple[int, int, int, int, int]] = []  # (version, j0, j1, i0, i1)
        self.hazards: list[Any] = []

    def install(self, module: Module) -> None:
        """The handlers (before the module connects; once they are registered, the mapper is ready)."""
        self.m = m = module
        m.handler("rover.map", cls="command", format="int")(self.fuse)
        m.handler("rover.fuse", format="int", reply_format="int")(self.fuse)
        m.handler("rover.map_since", format="int", reply_format=WINDOW)(self.since)
        m.handler("rover.map_summary", reply_format=MAP_SUMMARY)(self.summary)
        m.handler("rover.contact", cls="inform")(self.contact)

    def fuse(self, sid: int) -> int:
        """Pull scan ``sid`` (<= 0: the latest) from the sim and fuse it; the new version."""
        d = self.m.query("rover.scan_points", sid, arrays="numpy")
        pts = points_of(d)
        self.perception.fuse(cast(Any, SimpleNamespace(points=pts, origin=np.asarray(d["origin"]))))
        j, i = cast("tuple[np.ndarray, np.ndarray]", self.map.cell_of(pts[:, 0], pts[:, 1]))
        ok = self.map.in_bounds(j, i)
        if np.any(ok):
            ny, nx = self.map.shape
            self.version += 1
            self.changes.append((self.version, max(int(j[ok].min()) - 1, 0), min(int(j[ok].max()) + 2, ny),
                                 max(int(i[ok].min()) - 1, 0), min(int(i[ok].max()) + 2, nx)))
        bb = self.m.bb
        bb.set("rover.map.version", self.version, wait=False)
        bb.set("rover.map.scans", self.map.scans_fused, wait=False)
        bb.set("rover.map.known_cells", int(np.count_nonzero(np.isfinite(self.map.height))), wait=False)
        return self.version

    def since(self, version: int) -> dict[str, Any]:
        """The cells changed after ``version`` (all of the map for 0)."""
        ny, nx = self.map.shape
        if version <= 0:
            return map_window(self.map, self.version, (0, ny, 0, nx))
        boxes = [c for c in self.changes if c[0] > version]
        if not boxes:
            return map_window(self.map, self.version, None)
        return map_window(self.map, self.version, (min(b[1] for b in boxes), max(b[2] for b in boxes),
                                                   min(b[3] for b in boxes), max(b[4] for b in boxes)))

    def contact(self, _: Any) -> None:
        """A leg met something the laser did not show: keep it as a map fact."""
        c = self.m.bb.get("rover.leg.contact").value
        self.hazards.append(c.get("contact") or c.get("target"))
        self.m.bb.set("rover.map.hazards", self.hazards)

    def summary(self, _: Any) -> dict[str, Any]:
        ms = self.perception.map_ms
        hazards = [[float(v) for v in h] for h in self.hazards]
        return {"ms_per_map": round(float(np.mean(ms)), 3) if ms else 0.0, "scans": len(ms),
                "version": int(self.version), "nhazards": len(hazards), "hazards": hazards}
