"""Path planning: A* on the occupancy grid in the lab, topological routes outside.

A :class:`Path` is a list of :class:`Segment` s between named way-nodes (robot ->
door_in -> door_out -> corridor -> workstation_approach). Each segment says how it
is travelled:

* ``"grid"``: inside the lab, planned by A* (8-connected, no corner cutting)
  over the camera's inflated occupancy grid and smoothed by line-of-sight
  shortcuts;
* ``"door"``: the straight run through the doorway (no alternative: if it is
  blocked, e.g. the door is closed, only a higher-level replan helps);
* ``"sonar"``: outside the lab, where the overhead camera does not see: a straight
  leg of the corridor's topological route, driven by :class:`WallFollower` with
  the sonar ring.

Monitoring: :func:`path_blocked` finds the first segment crossed by something the
grid now shows; :func:`replan_segment` looks for a detour of just that segment
(first round the blocked stretch, then the whole segment) and returns None when
there is none, so the caller replans at a higher level (another route, another
goal).
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from .robot import Robot, wrap_angle
from .sonar import SonarRing
from .vision import OccupancyGrid
from .world import PLACES

__all__ = [
    "Node",
    "Segment",
    "Path",
    "astar",
    "line_free",
    "smooth",
    "plan_path",
    "plan_route",
    "path_blocked",
    "replan_segment",
    "remaining_nodes",
    "nearest_free",
    "escape_cells",
    "route_to_workstation",
    "route_from_workstation",
    "WallFollower",
]

XY = tuple[float, float]

_SQRT2 = math.sqrt(2.0)
_NEIGHBOURS = ((0, 1, 1.0), (1, 0, 1.0), (0, -1, 1.0), (-1, 0, 1.0),
               (1, 1, _SQRT2), (1, -1, _SQRT2), (-1, 1, _SQRT2), (-1, -1, _SQRT2))


@dataclass(frozen=True)
class Node:
    """A way-node of a route and how the leg *to* it is travelled.

    ``kind`` is ``"grid"``, ``"door"`` or ``"sonar"``; for sonar legs ``wall``
    says which side's wall to follow (``"left"``, ``"right"`` or None for plain
    dead reckoning with a front check).
    """

    name: str
    xy: XY
    kind: str = "grid"
    wall: str | None = None


@dataclass(frozen=True)
class Segment:
    """One leg of a path from node ``start`` to node ``end`` through ``waypoints``."""

    start: str
    end: str
    waypoints: tuple[XY, ...]
    kind: str = "grid"
    wall: str | None = None
    revision: int = 0

    @property
    def length(self) -> float:
        """Length of the polyline (m)."""
        w = self.waypoints
        return float(sum(math.dist(w[i], w[i + 1]) for i in range(len(w) - 1)))

    @property
    def goal(self) -> XY:
        """The segment's last waypoint."""
        return self.waypoints[-1]


@dataclass(frozen=True)
class Path:
    """A route: segments in order, each starting where the previous ended."""

    segments: tuple[Segment, ...] = field(default_factory=tuple)

    @property
    def length(self) -> float:
        """Total length (m)."""
        return float(sum(s.length for s in self.segments))

    @property
    def waypoints(self) -> list[XY]:
        """All waypoints in order, shared segment ends listed once."""
        out: list[XY] = []
        for s in self.segments:
            for w in s.waypoints:
                if not out or math.dist(out[-1], w) > 1e-9:
                    out.append(w)
        return out

    @property
    def nodes(self) -> list[str]:
        """Names of the way-nodes, start first."""
        return ([self.segments[0].start] if self.segments else []) + [s.end for s in self.segments]

    def segment_index(self, end: str) -> int:
        """Index of the segment ending at node ``end``."""
        for i, s in enumerate(self.segments):
            if s.end == end:
                return i
        raise KeyError(end)


# -- grid search ---------------------------------------------------------------------------


def escape_cells(grid: OccupancyGrid, start: XY | None, layer: str = "inflated") -> np.ndarray:
    """Cells a robot standing at ``start`` inside ``layer`` may use to get out of it.

    A robot can stand where the grid's layer is not free: next to what it has just
    handled (a cup, a rejected box kept with a margin) or after something appeared.
    It may then move only so as not to get nearer anything: the cells within
    ``robot_radius + margin`` of ``start`` whose clearance is at least ``start``'s
    (less half a cell for the grid's rounding), never an occupied one. Empty when
    ``start`` is free or off the grid.
    """
    out = np.zeros(grid.shape, dtype=bool)
    if start is None or not grid.in_bounds(*start):
        return out
    iy, ix = grid.to_cell(*start)
    if not getattr(grid, layer)[iy, ix]:
        return out
    c0 = grid.clearance(*start)
    r = (grid.robot_radius + grid.margin) / grid.resolution
    ny, nx = grid.shape
    y0, y1 = max(0, int(iy - r) - 1), min(ny, int(iy + r) + 2)
    x0, x1 = max(0, int(ix - r) - 1), min(nx, int(ix + r) + 2)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    disc = (yy - iy) ** 2 + (xx - ix) ** 2 <= r * r
    ok = disc & (grid.clearances[y0:y1, x0:x1] >= c0 - grid.resolution / 2.0) & ~grid.occupied[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = ok
    out[iy, ix] = not grid.occupied[iy, ix]
    return out


def _allowed(grid: OccupancyGrid, start: XY | None, layer: str = "inflated") -> np.ndarray:
    """Free cells of ``layer``; if ``start`` is not free, the cells by which the robot may
    leave without getting nearer anything are added (:func:`escape_cells`)."""
    return ~getattr(grid, layer) | escape_cells(grid, start, layer)


def line_free(grid: OccupancyGrid, a: XY, b: XY, free: np.ndarray) -> bool:
    """Whether the straight line ``a -> b`` crosses only ``free`` cells (off-grid = free)."""
    d = math.dist(a, b)
    n = max(2, int(math.ceil(d / (grid.resolution / 3.0))) + 1)
    t = np.linspace(0.0, 1.0, n)
    xs = a[0] + (b[0] - a[0]) * t
    ys = a[1] + (b[1] - a[1]) * t
    ix = np.floor((xs - grid.x0) / grid.resolution).astype(int)
    iy = np.floor((ys - grid.y0) / grid.resolution).astype(int)
    ny, nx = grid.shape
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    return bool(free[iy[inside], ix[inside]].all())


def _search(free: np.ndarray, s: tuple[int, int], g: tuple[int, int]) -> list[tuple[int, int]] | None:
    ny, nx = free.shape
    ok = free.ravel().tolist()
    si, gi = s[0] * nx + s[1], g[0] * nx + g[1]
    gy, gx = g

    def h(iy: int, ix: int) -> float:
        dy, dx = abs(iy - gy), abs(ix - gx)
        return (dx + dy) + (_SQRT2 - 2.0) * min(dx, dy)

    cost = {si: 0.0}
    parent = {si: -1}
    heap = [(h(*s), 0.0, si)]
    closed = set()
    while heap:
        _, c, i = heapq.heappop(heap)
        if i in closed:
            continue
        if i == gi:
            out = []
            while i >= 0:
                out.append(divmod(i, nx))
                i = parent[i]
            return out[::-1]
        closed.add(i)
        iy, ix = divmod(i, nx)
        for dy, dx, w in _NEIGHBOURS:
            jy, jx = iy + dy, ix + dx
            if not (0 <= jy < ny and 0 <= jx < nx):
                continue
            j = jy * nx + jx
            if not ok[j] or j in closed:
                continue
            if dy and dx and not (ok[iy * nx + jx] and ok[jy * nx + ix]):
                continue  # no corner cutting
            nc = c + w
            if nc < cost.get(j, math.inf):
                cost[j] = nc
                parent[j] = i
                heapq.heappush(heap, (nc + h(jy, jx), nc, j))
    return None


def smooth(grid: OccupancyGrid, points: Sequence[XY], free: np.ndarray) -> list[XY]:
    """Greedy line-of-sight shortcutting: from each kept point, jump to the farthest visible."""
    pts = list(points)
    if len(pts) <= 2:
        return pts
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not line_free(grid, pts[i], pts[j], free):
            j -= 1
        out.append(pts[j])
        i = j
    return out


def astar(grid: OccupancyGrid, start: XY, goal: XY, layer: str = "inflated") -> list[XY] | None:
    """A smoothed collision-free polyline ``start -> goal``, or None if there is none.

    Searches the ``layer`` of the grid (default: inflated by radius and margin).
    The goal must be free; a non-free start is escaped (see module doc).
    """
    if not (grid.in_bounds(*start) and grid.in_bounds(*goal)):
        return None
    free = _allowed(grid, start, layer)
    s, g = grid.to_cell(*start), grid.to_cell(*goal)
    if not free[g]:
        return None
    cells = _search(free, s, g)
    if cells is None:
        return None
    pts: list[XY] = [(float(start[0]), float(start[1]))]
    pts += [grid.to_world(iy, ix) for iy, ix in cells[1:-1]]
    pts.append((float(goal[0]), float(goal[1])))
    return smooth(grid, pts, free)


def nearest_free(grid: OccupancyGrid, xy: XY, max_dist: float = 1.0, layer: str = "inflated") -> XY | None:
    """The free cell centre nearest ``xy`` within ``max_dist`` (``xy`` itself if free)."""
    if grid.is_free(*xy, layer=layer):
        return xy
    free = ~getattr(grid, layer)
    iy, ix = grid.to_cell(*xy)
    r = int(math.ceil(max_dist / grid.resolution))
    best: tuple[float, XY] | None = None
    ny, nx = grid.shape
    for jy in range(max(0, iy - r), min(ny, iy + r + 1)):
        for jx in range(max(0, ix - r), min(nx, ix + r + 1)):
            if free[jy, jx]:
                c = grid.to_world(jy, jx)
                d = math.dist(c, xy)
                if d <= max_dist and (best is None or d < best[0]):
                    best = (d, c)
    return best[1] if best else None


# -- routes ----------------------------------------------------------------------------------


def plan_path(grid: OccupancyGrid, start: XY, goal: XY, start_name: str = "robot",
              goal_name: str = "goal") -> Path | None:
    """A one-segment grid path, or None."""
    return plan_route(grid, start, [Node(goal_name, goal, "grid")], start_name)


def plan_route(grid: OccupancyGrid, start: XY, nodes: Sequence[Node], start_name: str = "robot") -> Path | None:
    """A path from ``start`` through ``nodes``; None if any grid leg has no path."""
    segs: list[Segment] = []
    prev_name, prev = start_name, (float(start[0]), float(start[1]))
    for node in nodes:
        if node.kind == "grid":
            pts = astar(grid, prev, node.xy)
            if pts is None:
                return None
        elif node.kind in ("door", "sonar"):
            pts = [prev, (float(node.xy[0]), float(node.xy[1]))]
        else:
            raise ValueError(f"planner: node {node.name!r} has unknown kind {node.kind!r}")
        segs.append(Segment(prev_name, node.name, tuple(pts), node.kind, node.wall))
        prev_name, prev = node.name, pts[-1]
    return Path(tuple(segs))


def remaining_nodes(path: Path, seg_index: int) -> list[Node]:
    """The nodes from segment ``seg_index`` on, for a higher-level :func:`plan_route`."""
    return [Node(s.end, s.goal, s.kind, s.wall) for s in path.segments[seg_index:]]


def _place(name: str) -> XY:
    return PLACES[name]


def route_to_workstation(grid: OccupancyGrid, start: XY, start_name: str = "robot") -> Path | None:
    """Lab (grid) -> door_in, doorway -> door_out, corridor legs (sonar) -> workstation."""
    return plan_route(grid, start, [
        Node("door_in", _place("door_in"), "grid"),
        Node("door_out", _place("door_out"), "door"),
        Node("corridor", _place("corridor"), "sonar", None),
        Node("workstation_approach", _place("workstation_approach"), "sonar", "right"),
    ], start_name)


def route_from_workstation(grid: OccupancyGrid, goal: XY, goal_name: str = "goal") -> Path | None:
    """Back from the workstation: corridor (sonar), doorway, then the lab grid to ``goal``."""
    return plan_route(grid, _place("workstation_approach"), [
        Node("corridor", _place("corridor"), "sonar", "left"),
        Node("door_out", _place("door_out"), "sonar", None),
        Node("door_in", _place("door_in"), "door"),
        Node(goal_name, goal, "grid"),
    ], "workstation_approach")


# -- monitoring and replanning ------------------------------------------------------------------


def path_blocked(path: Path, grid: OccupancyGrid, start_segment: int = 0,
                 layer: str = "collision") -> int | None:
    """Index of the first segment (from ``start_segment``) crossing occupied ``layer``
    cells; None if the path is clear where the grid sees it. The first segment starts
    where the robot is: its way out of a tight spot (:func:`escape_cells`) is allowed."""
    free = ~getattr(grid, layer)
    for i in range(start_segment, len(path.segments)):
        w = path.segments[i].waypoints
        ok = free | escape_cells(grid, w[0], layer) if i == start_segment and w else free
        for a, b in zip(w[:-1], w[1:], strict=False):
            if not line_free(grid, a, b, ok):
                return i
    return None


def replan_segment(path: Path, seg_index: int, grid: OccupancyGrid, start: XY | None = None) -> Path | None:
    """``path`` with segment ``seg_index`` replaced by a detour, or None if there is none.

    Only grid segments can be replanned here. Without ``start`` the blocked stretch
    is bypassed first (A* between the free waypoints either side of it), then the
    whole segment is replanned; with ``start`` (the robot's position on that
    segment) the segment is replanned from there. None: the segment's end cannot be
    reached (e.g. the doorway is blocked) - replan at a higher level.
    """
    seg = path.segments[seg_index]
    if seg.kind != "grid":
        return None
    new_pts: list[XY] | None = None
    if start is None:
        new_pts = _local_detour(seg, grid)
    if new_pts is None:
        new_pts = astar(grid, start if start is not None else seg.waypoints[0], seg.goal)
    if new_pts is None:
        return None
    segs = list(path.segments)
    segs[seg_index] = replace(seg, waypoints=tuple(new_pts), revision=seg.revision + 1)
    return Path(tuple(segs))


def _local_detour(seg: Segment, grid: OccupancyGrid) -> list[XY] | None:
    """Bypass only the blocked legs of ``seg``: A* between the nearest free waypoints."""
    w = list(seg.waypoints)
    coll = ~grid.collision
    blocked = [k for k in range(len(w) - 1) if not line_free(grid, w[k], w[k + 1], coll)]
    if not blocked:
        return w
    a = blocked[0]
    while a > 0 and not grid.is_free(*w[a]):
        a -= 1
    b = blocked[-1] + 1
    while b < len(w) and not grid.is_free(*w[b]):
        b += 1
    if b >= len(w) or (a == 0 and b == len(w) - 1):
        return None  # end blocked, or the detour would be the whole segment anyway
    mid = astar(grid, w[a], w[b])
    if mid is None:
        return None
    return w[:a] + mid + w[b + 1:]


# -- sonar-based navigation outside the lab -------------------------------------------------------


@dataclass
class WallFollower:
    """Drives a sonar segment: along its axis, holding the distance to a side wall.

    The heading is the segment's axis corrected by ``gain`` rad per metre of
    lateral error, measured by the side sonar (``segment.wall``) against the
    distance it read at the start; without a wall (or an echo) the odometry's
    cross-track error is used. Progress along the axis comes from odometry; an echo
    ahead nearer than ``stop_distance`` (from the centre) before the end means
    ``"blocked"``.
    """

    ring: SonarRing
    speed: float = 0.3
    gain: float = 1.2
    max_correction: float = 0.25
    stop_distance: float = 0.35
    tol: float = 0.03
    wall_distance: float | None = field(default=None, init=False)

    def start(self, robot: Robot, segment: Segment) -> None:
        """Note the wall distance at the segment's start (after facing along it)."""
        self.wall_distance = None
        if segment.wall is not None:
            r = self.ring.sweep(robot)
            d = self.ring.min_in_sector(r, self._side(segment), math.radians(12))
            self.wall_distance = d if d < self.ring.max_range else None

    @staticmethod
    def _side(segment: Segment) -> float:
        return -math.pi / 2 if segment.wall == "right" else math.pi / 2

    def step(self, robot: Robot, segment: Segment, readings: np.ndarray, dt: float) -> str:
        """One step; ``"moving"``, ``"arrived"`` or ``"blocked"``."""
        a, b = segment.waypoints[0], segment.waypoints[-1]
        axis = math.atan2(b[1] - a[1], b[0] - a[0])
        length = math.dist(a, b)
        x, y, th = robot.pose
        along = (x - a[0]) * math.cos(axis) + (y - a[1]) * math.sin(axis)
        cross = -(x - a[0]) * math.sin(axis) + (y - a[1]) * math.cos(axis)  # + = left of axis
        remaining = length - along
        if remaining <= self.tol:
            return "arrived"
        front = self.ring.min_in_sector(readings, 0.0, math.radians(25))
        if abs(wrap_angle(th - axis)) < 0.3 and front < self.stop_distance and front < remaining + 0.3:
            return "blocked"
        correction = 0.0
        side_ok = False
        if segment.wall is not None and self.wall_distance is not None:
            d = self.ring.min_in_sector(readings, self._side(segment), math.radians(12))
            if d < self.ring.max_range and abs(d - self.wall_distance) < 0.5:
                err = d - self.wall_distance  # > 0: too far from the wall
                correction = -self.gain * err if segment.wall == "right" else self.gain * err
                side_ok = True
        if not side_ok:
            correction = -self.gain * cross
        correction = max(-self.max_correction, min(self.max_correction, correction))
        heading = axis + correction
        robot.step_heading(heading, remaining, dt, self.speed)
        return "moving"

    def run(self, robot: Robot, segment: Segment, dt: float = 0.1, max_time: float = 120.0,
            step_world: bool = True) -> str:
        """Drive the whole segment: ``"arrived"``, ``"blocked"`` or ``"timeout"``."""
        a, b = segment.waypoints[0], segment.waypoints[-1]
        axis = math.atan2(b[1] - a[1], b[0] - a[0])
        t = 0.0
        while not robot.turn_towards(axis, dt) and t < max_time:
            if step_world:
                robot.world.step(dt)
            t += dt
        self.start(robot, segment)
        while t < max_time:
            status = self.step(robot, segment, self.ring.sweep(robot), dt)
            if status != "moving":
                return status
            if step_world:
                robot.world.step(dt)
            t += dt
        return "timeout"
