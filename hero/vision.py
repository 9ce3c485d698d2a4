"""Vision on the overhead plan view: blobs, and an occupancy grid for planning.

Everything here reads a :class:`hero.camera.PlanImage` only, never the world's
ground truth. Pixels are classed by colour: *floor* (near the image's dominant
colour), *red* (cup-like things), *robot* (the Hero's yellow body and orange
heading mark) and *other* (walls, furniture, obstacles). Connected components
(``scipy.ndimage.label``) of red and of other pixels become :class:`Blob` s:

* ``"cup"``: a red blob of cup-like size seen from above (0.10 - 0.32 m across;
  a cup-sized red box also passes: the sonar's shape check is what rejects it);
* ``"obstacle"``: a free-standing non-floor blob (not touching the image border);
* ``"structure"``: non-floor connected to the border (walls and what stands
  against them: door, printer, bin, dock);
* ``"robot"``: the Hero itself.

:func:`occupancy_grid` turns the non-floor pixels (less the robot and anything
near it, which includes what it carries) into an :class:`OccupancyGrid` inflated
by the robot's radius for planning; :class:`SeenMap` keeps, image after image, what
the robot hides from the camera, and the footprints of what the sonar cannot see.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import ndimage

from .camera import PlanImage

__all__ = [
    "Blob",
    "OccupancyGrid",
    "SeenMap",
    "Footprint",
    "RobotSighting",
    "classify_pixels",
    "find_blobs",
    "find_cups",
    "find_obstacles",
    "find_robot",
    "occupancy_grid",
]

Zone = tuple[float, float, float]
"""A disc ``(x, y, radius)`` of floor that vision should ignore."""

CUP_DIAMETER_RANGE = (0.10, 0.32)
ROBOT_MARGIN = 0.3
"""How far beyond the robot's body pixels are ignored (its gripper and load)."""


@dataclass(frozen=True)
class Blob:
    """A connected region of the image: centroid in world metres, area in m^2.

    ``size`` is the diameter of the disc of the same area; ``extent`` the
    bounding box ``(width_x, width_y)`` in metres.
    """

    kind: str
    x: float
    y: float
    size: float
    area: float
    extent: tuple[float, float]
    pixels: int
    color: tuple[int, int, int]


@dataclass(frozen=True)
class RobotSighting:
    """Where the camera sees the Hero: centre and heading (from its orange mark)."""

    x: float
    y: float
    theta: float | None
    radius: float


def classify_pixels(image: PlanImage, floor_tol: int = 30) -> dict[str, np.ndarray]:
    """Boolean masks ``floor``, ``red``, ``robot``, ``other`` over the image's pixels."""
    rgb = image.rgb.astype(np.int16)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    # The floor is the dominant colour (most of the view is floor).
    flat = image.rgb.reshape(-1, 3)[:: 7].astype(np.int32)
    packed = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    vals, counts = np.unique(packed, return_counts=True)
    top = int(vals[int(np.argmax(counts))])
    floor_rgb = np.array([(top >> 16) & 255, (top >> 8) & 255, top & 255], dtype=np.int16)
    floor = np.all(np.abs(rgb - floor_rgb) <= floor_tol, axis=-1)
    red = (r >= 140) & (g <= 70) & (b <= 70) & (r - g >= 90)
    yellow = (r >= 150) & (g >= 140) & (b <= 80)
    orange = (r >= 200) & (g >= 90) & (g <= 160) & (b <= 60)
    robot = (yellow | orange) & ~red
    other = ~(floor | red | robot)
    return {"floor": floor, "red": red, "robot": robot, "orange": orange & ~red, "other": other}


def _zone_mask(image: PlanImage, zones: Sequence[Zone]) -> np.ndarray:
    """Pixels whose floor point lies in any of the discs ``zones``."""
    rows, cols = image.shape
    mask = np.zeros((rows, cols), dtype=bool)
    if not zones:
        return mask
    xs = np.asarray(image.pixel_to_world(np.arange(cols), np.zeros(cols))[0])
    ys = np.asarray(image.pixel_to_world(np.zeros(rows), np.arange(rows))[1])
    for zx, zy, zr in zones:
        cs = np.nonzero(np.abs(xs - zx) <= zr)[0]
        rs = np.nonzero(np.abs(ys - zy) <= zr)[0]
        if len(cs) == 0 or len(rs) == 0:
            continue
        win = (xs[cs][None, :] - zx) ** 2 + (ys[rs][:, None] - zy) ** 2 <= zr ** 2
        mask[rs[0]:rs[-1] + 1, cs[0]:cs[-1] + 1] |= win
    return mask


def find_robot(image: PlanImage, masks: dict[str, np.ndarray] | None = None) -> RobotSighting | None:
    """The Hero's largest yellow/orange blob, or None when it is not in view."""
    masks = masks if masks is not None else classify_pixels(image)
    lab, n = ndimage.label(masks["robot"])
    if n == 0:
        return None
    sizes = ndimage.sum(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    k = int(np.argmax(sizes)) + 1
    if sizes[k - 1] < 20:
        return None
    vs, us = np.nonzero(lab == k)
    x, y = image.pixel_to_world(us.mean(), vs.mean())
    radius = math.sqrt(len(us) / math.pi) * image.resolution
    theta = None
    ov, ou = np.nonzero((lab == k) & masks["orange"])
    if len(ou):
        mx, my = image.pixel_to_world(ou.mean(), ov.mean())
        theta = math.atan2(my - y, mx - x)
    return RobotSighting(float(x), float(y), theta, radius)


def _robot_mask(image: PlanImage, masks: dict[str, np.ndarray], margin: float) -> np.ndarray:
    """The robot's pixels and every pixel within ``margin`` of its round body."""
    robot = masks["robot"]
    if not robot.any():
        return robot
    lab, n = ndimage.label(robot)
    zones = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        vs, us = np.nonzero(lab[sl] == k)
        if len(vs) < 20:
            continue
        x, y = image.pixel_to_world(us.mean() + sl[1].start, vs.mean() + sl[0].start)
        r = 0.5 * max(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start) * image.resolution
        zones.append((float(x), float(y), r + margin))
    return robot | _zone_mask(image, zones)


def find_blobs(image: PlanImage, ignore: Sequence[Zone] = (), min_pixels: int = 6,
               robot_margin: float = ROBOT_MARGIN) -> list[Blob]:
    """Every red and non-floor blob in view, robot and ``ignore`` zones left out.

    Sorted by kind then position, so the order is deterministic.
    """
    masks = classify_pixels(image)
    skip = _zone_mask(image, ignore) | _robot_mask(image, masks, robot_margin)
    blobs: list[Blob] = []
    res2 = image.resolution ** 2
    for source in ("red", "other"):
        mask = masks[source] & ~skip
        lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
        if n == 0:
            continue
        objects = ndimage.find_objects(lab)
        for k, sl in enumerate(objects, start=1):
            region = lab[sl] == k
            npx = int(region.sum())
            if npx < min_pixels:
                continue
            vs, us = np.nonzero(region)
            vs = vs + sl[0].start
            us = us + sl[1].start
            x, y = image.pixel_to_world(us.mean(), vs.mean())
            area = npx * res2
            size = 2.0 * math.sqrt(area / math.pi)
            extent = ((sl[1].stop - sl[1].start) * image.resolution, (sl[0].stop - sl[0].start) * image.resolution)
            color = tuple(int(c) for c in np.median(image.rgb[vs, us], axis=0))
            rows, cols = image.shape
            touches = sl[0].start == 0 or sl[1].start == 0 or sl[0].stop == rows or sl[1].stop == cols
            if source == "red":
                lo, hi = CUP_DIAMETER_RANGE
                kind = "cup" if lo <= size <= hi else ("structure" if touches else "obstacle")
            else:
                kind = "structure" if touches else "obstacle"
            blobs.append(Blob(kind, float(x), float(y), size, area, extent, npx, color))  # type: ignore[arg-type]
    blobs.sort(key=lambda b: (b.kind, round(b.x, 3), round(b.y, 3)))
    return blobs


def find_cups(image: PlanImage, ignore: Sequence[Zone] = ()) -> list[Blob]:
    """The cup-like blobs in view (see :func:`find_blobs`)."""
    return [b for b in find_blobs(image, ignore) if b.kind == "cup"]


def find_obstacles(image: PlanImage, ignore: Sequence[Zone] = ()) -> list[Blob]:
    """The free-standing obstacle blobs in view."""
    return [b for b in find_blobs(image, ignore) if b.kind == "obstacle"]


@dataclass(eq=False)
class OccupancyGrid:
    """Occupied cells of the floor, row ``iy`` along +y from ``y0``, column ``ix`` from ``x0``.

    ``occupied`` is what the camera saw; ``collision`` is it dilated by the robot's
    radius (cells where the robot's centre would touch something); ``inflated``
    adds ``margin`` on top (what the planner avoids).
    """

    occupied: np.ndarray
    x0: float
    y0: float
    resolution: float
    robot_radius: float = 0.2
    margin: float = 0.08
    collision: np.ndarray = field(init=False, repr=False)
    inflated: np.ndarray = field(init=False, repr=False)
    _clearance: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.occupied = np.asarray(self.occupied, dtype=bool)
        if self.occupied.any():
            self._clearance = ndimage.distance_transform_edt(~self.occupied) * self.resolution
        else:
            self._clearance = np.full(self.occupied.shape, np.inf)
        self.collision = self.dilate(self.robot_radius)
        self.inflated = self.dilate(self.robot_radius + self.margin)

    def dilate(self, radius: float) -> np.ndarray:
        """``occupied`` grown by ``radius`` metres (cells whose centre is within
        ``radius`` of an occupied cell's centre)."""
        return self._clearance <= max(0.0, radius) + 1e-9

    @property
    def clearances(self) -> np.ndarray:
        """Distance (m) from each cell to the nearest occupied cell (inf if there is none)."""
        return self._clearance

    def clearance(self, x: float, y: float) -> float:
        """Distance (m) from the cell at ``(x, y)`` to the nearest occupied cell."""
        if not self.in_bounds(x, y):
            return math.inf
        return float(self._clearance[self.to_cell(x, y)])

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` = ``(ny, nx)``."""
        return int(self.occupied.shape[0]), int(self.occupied.shape[1])

    def to_cell(self, x: float, y: float) -> tuple[int, int]:
        """``(iy, ix)`` of the cell holding ``(x, y)`` (may be out of bounds)."""
        return int(math.floor((y - self.y0) / self.resolution)), int(math.floor((x - self.x0) / self.resolution))

    def to_world(self, iy: int, ix: int) -> tuple[float, float]:
        """Centre ``(x, y)`` of cell ``(iy, ix)``."""
        return self.x0 + (ix + 0.5) * self.resolution, self.y0 + (iy + 0.5) * self.resolution

    def in_bounds(self, x: float, y: float) -> bool:
        """Whether ``(x, y)`` lies on the grid."""
        iy, ix = self.to_cell(x, y)
        return 0 <= iy < self.shape[0] and 0 <= ix < self.shape[1]

    def is_free(self, x: float, y: float, layer: str = "inflated") -> bool:
        """Whether the cell at ``(x, y)`` is free in ``layer`` (off-grid counts as free)."""
        if not self.in_bounds(x, y):
            return True
        iy, ix = self.to_cell(x, y)
        return not bool(getattr(self, layer)[iy, ix])

    def with_obstacle(self, x: float, y: float, radius: float) -> "OccupancyGrid":
        """A copy with a disc of extra occupied floor (e.g. a sonar-detected object)."""
        ny, nx = self.shape
        yy, xx = np.mgrid[0:ny, 0:nx]
        cx = self.x0 + (xx + 0.5) * self.resolution
        cy = self.y0 + (yy + 0.5) * self.resolution
        occ = self.occupied | ((cx - x) ** 2 + (cy - y) ** 2 <= radius ** 2)
        return OccupancyGrid(occ, self.x0, self.y0, self.resolution, self.robot_radius, self.margin)


def _cell_masks(image: PlanImage, resolution: float, include_cups: bool, ignore: Sequence[Zone],
                robot_margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Per grid cell (row 0 = south edge): whether it shows something, whether the robot
    (plus ``robot_margin``) hides part of it, whether an ``ignore`` zone covers part of it;
    and the pixels per cell side."""
    factor = resolution / image.resolution
    k = int(round(factor))
    if k < 1 or abs(factor - k) > 1e-6:
        raise ValueError(f"grid resolution {resolution} is not a whole multiple of {image.resolution}")
    masks = classify_pixels(image)
    occ = masks["other"] | (masks["red"] if include_cups else np.zeros_like(masks["red"]))
    ignored = _zone_mask(image, ignore)
    hidden = _robot_mask(image, masks, robot_margin)
    rows, cols = occ.shape
    ny, nx = rows // k, cols // k

    def cells(m: np.ndarray) -> np.ndarray:
        return np.asarray(m[::-1][: ny * k, : nx * k].reshape(ny, k, nx, k).any(axis=(1, 3)))

    return cells(occ & ~(ignored | hidden)), cells(hidden), cells(ignored), k


def occupancy_grid(image: PlanImage, resolution: float = 0.05, robot_radius: float = 0.2,
                   margin: float = 0.08, include_cups: bool = True, ignore: Sequence[Zone] = (),
                   robot_margin: float = ROBOT_MARGIN) -> OccupancyGrid:
    """The occupancy grid of the view at ``resolution`` m per cell.

    A cell is occupied when any of its pixels is non-floor (red ones too, unless
    ``include_cups`` is False), leaving out the robot (plus ``robot_margin``) and the
    ``ignore`` zones. ``resolution`` must be a whole multiple of the image's. What the
    robot hides is simply not there in this one image: :class:`SeenMap` remembers it.
    """
    occ, _, _, _ = _cell_masks(image, resolution, include_cups, ignore, robot_margin)
    x_min, y_min, _, _ = image.bounds
    return OccupancyGrid(occ, x_min, y_min, resolution, robot_radius, margin)


@dataclass
class Footprint:
    """An object's floor footprint kept in the grid whatever the image shows: the box
    ``(x0, y0, x1, y1)`` grown by ``margin`` on every side."""

    x0: float
    y0: float
    x1: float
    y1: float
    margin: float
    why: str = ""


class SeenMap:
    """Everything the overhead camera has seen, as an occupancy grid for planning.

    Each image's grid leaves out the robot and a margin round it (:data:`ROBOT_MARGIN`:
    its gripper and what it carries), and with them whatever stands right next to it: a
    box the robot has just measured, the cup it faces. Cell by cell, this map keeps what
    the camera saw last where the robot hides the floor now, and takes the new image
    everywhere else (so a cup that was picked up is gone once the robot has left its
    spot). ``ignore`` zones are never occupied (the bin with its cups, a printout lying
    on the floor).

    :meth:`keep` adds a footprint that stays occupied, grown by a margin, whatever
    later images show there: an object the sonar ring cannot see (a low box the sonar
    rejected as a cup lies below its beams), which only planning can keep the robot
    clear of.
    """

    def __init__(self, resolution: float = 0.05, robot_radius: float = 0.2, margin: float = 0.08,
                 include_cups: bool = True, robot_margin: float = ROBOT_MARGIN) -> None:
        self.resolution = float(resolution)
        self.robot_radius = float(robot_radius)
        self.margin = float(margin)
        self.include_cups = include_cups
        self.robot_margin = float(robot_margin)
        self.seen: np.ndarray | None = None
        self.kept: dict[str, Footprint] = {}
        self._origin: tuple[float, float] | None = None

    def keep(self, key: str, box: tuple[float, float, float, float], margin: float, why: str = "") -> None:
        """Keep the footprint ``box = (x0, y0, x1, y1)`` plus ``margin`` occupied (under ``key``)."""
        x0, y0, x1, y1 = (float(v) for v in box)
        self.kept[key] = Footprint(min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1), float(margin), why)

    def forget(self, key: str) -> None:
        """Stop keeping the footprint ``key``."""
        self.kept.pop(key, None)

    def _kept_cells(self, shape: tuple[int, int]) -> np.ndarray:
        out = np.zeros(shape, dtype=bool)
        if not self.kept or self._origin is None:
            return out
        x0, y0 = self._origin
        res = self.resolution
        ny, nx = shape
        for f in self.kept.values():  # the cells the grown box overlaps
            ix0 = max(0, int(math.floor((f.x0 - f.margin - x0) / res)))
            ix1 = min(nx, int(math.ceil((f.x1 + f.margin - x0) / res)))
            iy0 = max(0, int(math.floor((f.y0 - f.margin - y0) / res)))
            iy1 = min(ny, int(math.ceil((f.y1 + f.margin - y0) / res)))
            if ix0 < ix1 and iy0 < iy1:
                out[iy0:iy1, ix0:ix1] = True
        return out

    def update(self, image: PlanImage, ignore: Sequence[Zone] = (), transient: Sequence[Zone] = ()) -> OccupancyGrid:
        """Take in ``image``; the grid of everything seen so far (see the class).
        ``transient`` zones are left out of this grid only (not forgotten)."""
        occ, hidden, ignored, _ = _cell_masks(image, self.resolution, self.include_cups, ignore,
                                              self.robot_margin)
        x_min, y_min, _, _ = image.bounds
        if self.seen is None or self.seen.shape != occ.shape or self._origin != (x_min, y_min):
            self.seen = np.zeros_like(occ)
            self._origin = (x_min, y_min)
        seen = np.where(hidden, self.seen | occ, occ) & ~ignored
        self.seen = seen
        out = seen | self._kept_cells(seen.shape)
        if transient:
            _, _, skip, _ = _cell_masks(image, self.resolution, self.include_cups, transient, self.robot_margin)
            out = out & ~skip
        return OccupancyGrid(out, x_min, y_min, self.resolution, self.robot_radius, self.margin)
