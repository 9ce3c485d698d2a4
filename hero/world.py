"""The Hero's world: a lab, a door to a corridor, and the things in them.

Layout (metres, z up). The lab's free floor is ``x in [0, 8], y in [0, 6]``,
walled all round (walls 0.15 thick, 1 m high). Its east wall has a 1 m doorway at
``y in [2.5, 3.5]`` closed by a sliding door (:meth:`World.set_door`). Beyond it a
corridor runs north, ``x in [8.15, 10.15], y in [0, 10]``, to the workstation desk
at its north end. In the lab: the cup receptacle (a bin) on the west wall, the
charger dock on the west wall, the printer with its paper tray on the north wall.

Every pybullet call passes ``physicsClientId``: several worlds can live in one
process. The fixed layout is public as :data:`PLACES` (map knowledge the robot may
use); what was added later (cups, obstacles, paper) is ground truth, available
through :meth:`World.objects` for tests and scoring only: perception reads the
camera and the sonars instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import TracebackType
from typing import Sequence

import numpy as np
import pybullet as p

from tca.errors import DataError

__all__ = [
    "World",
    "ObjectInfo",
    "PLACES",
    "LAB_BOUNDS",
    "CUP_RADIUS",
    "CUP_HEIGHT",
    "GROUP_SOLID",
    "GROUP_FLOOR",
    "GROUP_HELD",
    "COLORS",
]

LAB_BOUNDS: tuple[float, float, float, float] = (0.0, 0.0, 8.0, 6.0)
"""The lab's free floor, ``(x_min, y_min, x_max, y_max)``."""

WALL_T = 0.15
WALL_H = 1.0
DOOR_Y = (2.5, 3.5)
CUP_RADIUS = 0.08
CUP_HEIGHT = 0.12

# Collision filter groups: sonar rays test SOLID only, so the floor gives no echo
# and a carried object does not shadow the sonars.
GROUP_SOLID = 1
GROUP_FLOOR = 2
GROUP_HELD = 4

COLORS: dict[str, tuple[float, float, float, float]] = {
    "floor": (0.8, 0.8, 0.8, 1.0),
    "wall": (0.3, 0.3, 0.3, 1.0),
    "door": (0.45, 0.3, 0.2, 1.0),
    "cup": (0.9, 0.1, 0.1, 1.0),
    "distractor": (0.9, 0.1, 0.1, 1.0),
    "obstacle": (0.2, 0.35, 0.75, 1.0),
    "bin": (0.1, 0.55, 0.2, 1.0),
    "printer": (0.25, 0.25, 0.35, 1.0),
    "tray": (0.35, 0.35, 0.45, 1.0),
    "paper": (1.0, 1.0, 1.0, 1.0),
    "dock": (0.1, 0.1, 0.1, 1.0),
    "desk": (0.55, 0.4, 0.25, 1.0),
}
"""Colours by kind; cups (and the cup-like distractor) are the only red things."""

OBSTACLE_PALETTE: tuple[tuple[float, float, float, float], ...] = (
    (0.2, 0.35, 0.75, 1.0),
    (0.15, 0.5, 0.5, 1.0),
    (0.45, 0.25, 0.6, 1.0),
    (0.35, 0.55, 0.15, 1.0),
)

PLACES: dict[str, tuple[float, float]] = {
    "start": (1.0, 2.5),
    "dock": (0.5, 1.2),
    "bin": (0.2, 4.5),
    "bin_approach": (0.7, 4.5),
    "printer": (6.5, 5.8),
    "printer_tray": (6.5, 5.5),
    "printer_approach": (6.5, 5.0),
    "door": (8.075, 3.0),
    "door_in": (7.55, 3.0),
    "door_out": (8.65, 3.0),
    "corridor": (9.15, 3.0),
    "workstation_approach": (9.15, 9.05),
    "workstation": (9.15, 9.6),
}
"""Named places of the fixed layout (approach points face their object)."""

DOCK_HEADING = math.pi
"""Heading of the robot when docked (facing the west wall)."""

TRAY_Z = 0.31
"""Height of the printer tray's top face (paper lies on it)."""

DESK_Z = 0.75
"""Height of the workstation desk's top face."""


@dataclass(frozen=True)
class ObjectInfo:
    """Ground truth about one body: ``size`` is its full extent (sx, sy, sz)."""

    id: int
    kind: str
    x: float
    y: float
    z: float
    size: tuple[float, float, float]


class World:
    """The lab, the corridor and the workstation in one pybullet DIRECT client.

    ``seed`` seeds :attr:`rng` (for callers that want world-tied randomness);
    the physics itself is deterministic. ``timestep`` is the internal physics step;
    :meth:`step` advances by whole steps.
    """

    def __init__(self, seed: int = 0, timestep: float = 1.0 / 120.0, door_open: bool = True) -> None:
        self.client: int = p.connect(p.DIRECT)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.timestep = float(timestep)
        self.time: float = 0.0
        self._steps = 0
        self._info: dict[int, ObjectInfo] = {}
        self._fixed: set[int] = set()
        self._n_obstacles = 0
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        p.setTimeStep(self.timestep, physicsClientId=c)
        self.floor = self._box((-1.0, -1.0, -0.1), (11.5, 11.5, 0.0), COLORS["floor"], "floor")
        p.setCollisionFilterGroupMask(self.floor, -1, GROUP_FLOOR, -1, physicsClientId=c)
        self.walls: list[int] = self._build_walls()
        self.door = self._box((8.0 + 0.025, DOOR_Y[0], 0.0), (8.15 - 0.025, DOOR_Y[1], WALL_H - 0.02),
                              COLORS["door"], "door")
        self._door_open = True
        self.bin = self._build_bin(PLACES["bin"])
        self.printer = self._box((6.25, 5.6, 0.0), (6.75, 6.0, 0.4), COLORS["printer"], "printer")
        self.tray = self._box((6.35, 5.4, TRAY_Z - 0.02), (6.65, 5.6, TRAY_Z), COLORS["tray"], "tray")
        self.dock = self._box((0.0, 1.0, 0.0), (0.2, 1.4, 0.3), COLORS["dock"], "dock")
        self.desk = self._box((8.75, 9.5, 0.0), (9.55, 10.0, DESK_Z), COLORS["desk"], "desk")
        self.set_door(door_open)

    # -- construction -----------------------------------------------------------------

    def _box(self, lo: Sequence[float], hi: Sequence[float], rgba: Sequence[float], kind: str,
             mass: float = 0.0) -> int:
        """A box body spanning ``lo``..``hi`` (world axis-aligned)."""
        half = [(b - a) / 2.0 for a, b in zip(lo, hi, strict=False)]
        centre = [(a + b) / 2.0 for a, b in zip(lo, hi, strict=False)]
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=c)
        body = p.createMultiBody(mass, col, vis, centre, physicsClientId=c)
        if kind != "floor":
            p.setCollisionFilterGroupMask(body, -1, GROUP_SOLID, -1, physicsClientId=c)
        self._info[body] = ObjectInfo(body, kind, centre[0], centre[1], centre[2],
                                      (2 * half[0], 2 * half[1], 2 * half[2]))
        if mass == 0.0:
            self._fixed.add(body)
        return body

    def _build_walls(self) -> list[int]:
        t, h, color = WALL_T, WALL_H, COLORS["wall"]
        spans = [
            ((-t, -t, 0.0), (10.15 + t, 0.0, h)),          # south: lab and corridor end
            ((-t, 6.0, 0.0), (8.0, 6.0 + t, h)),            # lab north
            ((-t, 0.0, 0.0), (0.0, 6.0, h)),                # lab west
            ((8.0, 0.0, 0.0), (8.0 + t, DOOR_Y[0], h)),     # lab east, south of the door
            ((8.0, DOOR_Y[1], 0.0), (8.0 + t, 10.0, h)),    # lab east north of door, corridor west
            ((10.15, 0.0, 0.0), (10.15 + t, 10.0, h)),      # corridor east
            ((8.0, 10.0, 0.0), (10.15 + t, 10.0 + t, h)),   # corridor north end
        ]
        return [self._box(lo, hi, color, "wall") for lo, hi in spans]

    def _build_bin(self, xy: tuple[float, float]) -> int:
        """An open-topped receptacle 0.4 x 0.4 x 0.25 m (floor plate and four walls)."""
        c = self.client
        s, w, h = 0.2, 0.02, 0.25
        parts = [  # (half extents, centre offset)
            ([s, s, w / 2], [0.0, 0.0, w / 2]),
            ([w / 2, s, h / 2], [-s + w / 2, 0.0, h / 2]),
            ([w / 2, s, h / 2], [s - w / 2, 0.0, h / 2]),
            ([s, w / 2, h / 2], [0.0, -s + w / 2, h / 2]),
            ([s, w / 2, h / 2], [0.0, s - w / 2, h / 2]),
        ]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * 5, halfExtents=[q[0] for q in parts],
                                          collisionFramePositions=[q[1] for q in parts], physicsClientId=c)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * 5, halfExtents=[q[0] for q in parts],
                                       visualFramePositions=[q[1] for q in parts],
                                       rgbaColors=[list(COLORS["bin"])] * 5, physicsClientId=c)
        body = p.createMultiBody(0.0, col, vis, [xy[0], xy[1], 0.0], physicsClientId=c)
        p.setCollisionFilterGroupMask(body, -1, GROUP_SOLID, -1, physicsClientId=c)
        self._info[body] = ObjectInfo(body, "bin", xy[0], xy[1], h / 2, (2 * s, 2 * s, h))
        self._fixed.add(body)
        return body

    # -- the door ---------------------------------------------------------------------

    @property
    def door_open(self) -> bool:
        """Whether the door is open (slid into the wall north of the doorway)."""
        return self._door_open

    def set_door(self, open: bool) -> None:  # noqa: A002 - the brief's name
        """Open (slide into the wall) or close (across the doorway) the door."""
        dy = (DOOR_Y[1] - DOOR_Y[0] + 0.05) if open else 0.0
        info = self._info[self.door]
        y = (DOOR_Y[0] + DOOR_Y[1]) / 2.0 + dy
        p.resetBasePositionAndOrientation(self.door, [info.x, y, info.z], [0, 0, 0, 1],
                                          physicsClientId=self.client)
        self._info[self.door] = ObjectInfo(self.door, "door", info.x, y, info.z, info.size)
        self._door_open = bool(open)

    # -- adding and removing things ------------------------------------------------------

    def add_cup(self, x: float, y: float, radius: float = CUP_RADIUS, height: float = CUP_HEIGHT) -> int:
        """A red cylinder standing on the floor at ``(x, y)``; returns its body id."""
        c = self.client
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height,
                                  rgbaColor=list(COLORS["cup"]), physicsClientId=c)
        body = p.createMultiBody(0.1, col, vis, [x, y, height / 2.0], physicsClientId=c)
        p.setCollisionFilterGroupMask(body, -1, GROUP_SOLID, -1, physicsClientId=c)
        self._info[body] = ObjectInfo(body, "cup", x, y, height / 2.0, (2 * radius, 2 * radius, height))
        return body

    def add_obstacle(self, x: float, y: float, size: float | tuple[float, float] = 0.4,
                     height: float | None = None, color: Sequence[float] | None = None,
                     kind: str = "obstacle") -> int:
        """A fixed box centred at ``(x, y)``: ``size`` is its side (or ``(sx, sy)``).

        ``height`` defaults to 0.5 m; ``color`` to the next non-red palette colour.
        """
        sx, sy = (size, size) if isinstance(size, (int, float)) else (float(size[0]), float(size[1]))
        if sx <= 0 or sy <= 0:
            raise DataError(f"obstacle size must be positive, got {size!r}")
        h = 0.5 if height is None else float(height)
        if color is None:
            color = OBSTACLE_PALETTE[self._n_obstacles % len(OBSTACLE_PALETTE)]
            self._n_obstacles += 1
        return self._box((x - sx / 2, y - sy / 2, 0.0), (x + sx / 2, y + sy / 2, h), color, kind)

    def add_distractor(self, x: float, y: float, size: float = 0.24, height: float = 0.05) -> int:
        """A low, wide, red box: cup-like to the camera, wrong shape to the sonar."""
        return self.add_obstacle(x, y, size, height, COLORS["distractor"], "distractor")

    def add_paper(self, x: float, y: float, z: float = TRAY_Z) -> int:
        """A printout (a thin light sheet) lying with its bottom at height ``z``."""
        half = [0.105, 0.075, 0.005]
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(COLORS["paper"]),
                                  physicsClientId=c)
        body = p.createMultiBody(0.05, col, vis, [x, y, z + half[2]], physicsClientId=c)
        p.setCollisionFilterGroupMask(body, -1, GROUP_SOLID, -1, physicsClientId=c)
        self._info[body] = ObjectInfo(body, "paper", x, y, z + half[2], (0.21, 0.15, 0.01))
        return body

    def remove(self, obj_id: int) -> None:
        """Take a cup, obstacle, distractor or paper out of the world."""
        info = self._info.get(obj_id)
        if info is None or info.kind not in ("cup", "obstacle", "distractor", "paper"):
            raise DataError(f"world: body {obj_id} is not a removable object")
        p.removeBody(obj_id, physicsClientId=self.client)
        del self._info[obj_id]
        self._fixed.discard(obj_id)

    def register(self, body: int, kind: str, size: tuple[float, float, float]) -> None:
        """Record a body made elsewhere (the robot) so :meth:`objects` lists it."""
        pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        self._info[body] = ObjectInfo(body, kind, pos[0], pos[1], pos[2], size)

    # -- time ---------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """Advance physics and :attr:`time` by ``dt`` seconds (whole internal steps)."""
        if dt < 0:
            raise DataError(f"world.step: dt must be >= 0, got {dt}")
        n = int(round(dt / self.timestep))
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self._steps += n
        self.time = self._steps * self.timestep

    # -- ground truth (tests and scoring only) --------------------------------------------

    def objects(self) -> list[ObjectInfo]:
        """Ground truth of every body but floor and walls, positions as they are now."""
        out = []
        for body, info in sorted(self._info.items()):
            if info.kind in ("floor", "wall"):
                continue
            pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out.append(ObjectInfo(body, info.kind, pos[0], pos[1], pos[2], info.size))
        return out

    def bodies(self) -> list[ObjectInfo]:
        """Ground truth of every body but the floor, walls included, as they are now."""
        out = []
        for body, info in sorted(self._info.items()):
            if info.kind == "floor":
                continue
            pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out.append(ObjectInfo(body, info.kind, pos[0], pos[1], pos[2], info.size))
        return out

    def info(self, obj_id: int) -> ObjectInfo:
        """Ground truth of one body (its current position)."""
        info = self._info.get(obj_id)
        if info is None:
            raise DataError(f"world: no body {obj_id}")
        pos, _ = p.getBasePositionAndOrientation(obj_id, physicsClientId=self.client)
        return ObjectInfo(obj_id, info.kind, pos[0], pos[1], pos[2], info.size)

    def kind(self, obj_id: int) -> str:
        """The kind of a body (``"cup"``, ``"wall"``, ...)."""
        return self.info(obj_id).kind

    def solid_bodies(self) -> list[int]:
        """Every body a robot can bump into (all but the floor)."""
        return [b for b, i in sorted(self._info.items()) if i.kind != "floor"]

    def at_dock(self, x: float, y: float, tol: float = 0.1) -> bool:
        """Whether a robot centred at ``(x, y)`` is on the charger."""
        dx, dy = PLACES["dock"]
        return math.hypot(x - dx, y - dy) <= tol

    def in_lab(self, x: float, y: float) -> bool:
        """Whether ``(x, y)`` is on the lab's floor (inside its walls)."""
        x0, y0, x1, y1 = LAB_BOUNDS
        return x0 <= x <= x1 and y0 <= y <= y1

    # -- lifetime -----------------------------------------------------------------------

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            finally:
                self.client = -1

    def __enter__(self) -> "World":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:  # best effort; close() is the real way
        try:
            if getattr(self, "client", -1) >= 0 and p.isConnected(physicsClientId=self.client):
                p.disconnect(physicsClientId=self.client)
        except Exception:
            pass
