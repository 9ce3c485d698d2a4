"""Module ``hero.vision``: overhead vision for the robot's software -- cup-like blobs and
free-standing obstacles as facts (``hero.cup.N.*``, ``hero.obstacle.N.*``), the occupancy
grid for planning, and how much of a floor region shows something.

The image processing itself is :mod:`hero.vision`; this module asks the sim for the image.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from .part import Part
from . import wire as w
from .wire import decode_image, encode_grid

if TYPE_CHECKING:
    from ..camera import PlanImage
    from ..vision import Blob

__all__ = ["Vision", "BIN_ZONE", "REJECT_MARGIN"]

BIN_ZONE = (0.2, 4.5, 0.3)
REJECT_MARGIN = 0.1
"""m added round the footprint of an object the sonar rejected as a cup: it is low (below
the sonar ring), so nothing but planning keeps the base off it."""


class Vision(Part):
    """``hero.vision``: cup-like blobs and obstacles as facts, the occupancy grid, regions."""

    name = "hero.vision"

    def setup(self) -> None:
        from ..vision import SeenMap

        self.known: list[tuple[float, float, float]] = []   # obstacles seen so far
        self.cups: dict[int, tuple[float, float]] = {}
        self.extents: dict[int, tuple[float, float]] = {}    # each cup-like blob's extent (m)
        self.map = SeenMap()                                 # what the camera has seen, for planning
        self.looked = False
        m = self.m
        m.handler("hero.vision.look", format=w.VISION_LOOK, reply_format=w.VISION_LOOK_REPLY)(self.look)
        m.handler("hero.vision.grid", format=w.VISION_GRID, reply_format=w.VISION_GRID_REPLY)(self.grid)
        m.handler("hero.vision.region", format=w.VISION_REGION, reply_format=w.VISION_REGION_REPLY)(self.region)
        m.handler("hero.vision.reject", format=w.VISION_REJECT, reply_format=w.VISION_REJECT_REPLY)(self.reject)

    def image(self) -> PlanImage:
        """The overhead camera's image now (from the sim)."""
        return decode_image(self.ask("hero.sim.image", arrays="numpy"))

    def _set_facts(self, prefix: str, values: dict[str, float]) -> None:
        """``prefix.key = value`` on the blackboard, each rounded to the millimetre."""
        for key, v in values.items():
            self.m.bb.set(f"{prefix}.{key}", round(float(v), 3))

    def zones(self) -> list[tuple[float, float, float]]:
        """Floor vision leaves out: the bin (delivered cups) and a printout lying on the floor."""
        z = [BIN_ZONE]
        if self.fact("hero.printout.where") == "floor":
            z.append((self.fact("hero.printout.x", 0.0), self.fact("hero.printout.y", 0.0), 0.25))
        return z

    def _obstacles(self, img: PlanImage, blobs: list[Blob]) -> list[dict[str, Any]]:
        """Track free-standing obstacles: facts, and a trace when a new one appears."""
        out = []
        for b in blobs:
            if b.kind != "obstacle" or b.size < 0.12:
                continue
            near = [k for k, (x, y, s) in enumerate(self.known) if math.dist((x, y), (b.x, b.y)) < max(0.45, s)]
            if not near:
                self.known.append((b.x, b.y, b.size))
                k = len(self.known) - 1
                self._set_facts(f"hero.obstacle.{k}", {"x": b.x, "y": b.y, "size": b.size, "t": img.time})
                if self.looked:
                    self.trace("perception", f"new obstacle {k} at ({b.x:.2f}, {b.y:.2f}), {b.size:.2f} m across",
                               "a free-standing blob in the overhead image that was not there before",
                               beat="obstacle_detected", t=img.time, x=b.x, y=b.y, size=b.size)
            out.append({"x": float(b.x), "y": float(b.y), "size": float(b.size)})
        return out

    def look(self, _: Any) -> dict[str, Any]:
        from ..vision import find_blobs

        with self.lock:
            img = self.image()
            blobs = find_blobs(img, ignore=self.zones())
            obstacles = self._obstacles(img, blobs)
            cups = []
            for b in (b for b in blobs if b.kind == "cup"):
                cid = next((k for k, (x, y) in self.cups.items() if math.dist((x, y), (b.x, b.y)) < 0.2), None)
                if cid is None:
                    cid = len(self.cups) + 1
                    self.cups[cid] = (b.x, b.y)
                    self.extents[cid] = b.extent
                    self._set_facts(f"hero.cup.{cid}", {"x": b.x, "y": b.y, "size": b.size})
                cups.append({"id": cid, "x": float(b.x), "y": float(b.y), "size": float(b.size)})
            if not self.looked:
                self.trace("perception", f"{len(cups)} cup-like objects and {len(obstacles)} obstacles in view: "
                           + ", ".join(f"cup {c['id']} at ({c['x']:.2f}, {c['y']:.2f})" for c in cups),
                           "red blobs of cup size in the overhead image (the sonar will check their shape)",
                           beat="cups_spotted" if cups else None, t=img.time, cups=cups, obstacles=obstacles)
            self.looked = True
            return {"t": float(img.time), "ncups": len(cups), "cups": cups, "nobstacles": len(obstacles),
                    "obstacles": obstacles}

    def grid(self, req: dict[str, Any]) -> dict[str, Any]:
        """The planning grid: everything the camera has seen (:class:`hero.vision.SeenMap`:
        what the robot hides now as it was last seen, the footprints the sonar cannot see)."""
        from ..vision import find_blobs

        with self.lock:
            img = self.image()
            zones = self.zones()
            if self.looked:
                self._obstacles(img, find_blobs(img, ignore=zones))
            g = self.map.update(img, ignore=zones, transient=[tuple(z) for z in req["ignore"]])
        return encode_grid(g, img.time)

    def reject(self, d: dict[str, Any]) -> dict[str, Any]:
        """The sonar says cup-like object ``cup`` is not a cup: from now on its footprint (as
        the camera saw it) plus :data:`REJECT_MARGIN` is an obstacle in every planning grid.
        It is below the sonar ring (``height``), so the base's sonar reflex would not stop
        it short of the object."""
        cid = int(d["cup"])
        with self.lock:
            x, y = self.cups.get(cid, (float(d["x"]), float(d["y"])))
            ex, ey = self.extents.get(cid, (float(d.get("width", 0.3)),) * 2)
            box = (x - ex / 2, y - ey / 2, x + ex / 2, y + ey / 2)
            self.map.keep(f"rejected{cid}", box, REJECT_MARGIN, "not a cup, below the sonar ring")
            self.known.append((x, y, max(ex, ey)))
            k = len(self.known) - 1
        self._set_facts(f"hero.obstacle.{k}", {"x": x, "y": y, "size": max(ex, ey), "t": float(d.get("t", 0.0))})
        self.trace("perception", f"object {cid} kept as obstacle {k} for planning: its footprint "
                   f"{ex:.2f} x {ey:.2f} m at ({x:.2f}, {y:.2f}) plus {REJECT_MARGIN:.2f} m",
                   f"the sonar rejected it as a cup ({float(d.get('height', 0.0)):.3f} m high): too low for the "
                   "sonar ring to see, so only the planning grid keeps the base clear of it", t=d.get("t"),
                   cup=cid, box=list(box), margin=REJECT_MARGIN)
        return {"obstacle": k, "box": [float(v) for v in box], "margin": REJECT_MARGIN}

    def region(self, d: dict[str, Any]) -> dict[str, Any]:
        """Fraction of ``box = [x0, y0, x1, y1]`` that shows something (not floor, cup, robot)."""
        from ..vision import classify_pixels

        x0, y0, x1, y1 = d["box"]
        img = self.image()
        other = classify_pixels(img)["other"]
        u0, v0 = img.world_to_pixel(x0, y1)
        u1, v1 = img.world_to_pixel(x1, y0)
        sub = other[max(0, int(v0)):int(v1) + 1, max(0, int(u0)):int(u1) + 1]
        return {"t": float(img.time), "fraction": float(sub.mean()) if sub.size else 0.0}
