"""The overhead camera: a plan view of the lab.

TinyRenderer (the only renderer in pybullet DIRECT) does not draw with an
orthographic projection matrix, so the camera hangs :data:`CAMERA_HEIGHT` metres
above the lab's centre looking straight down with a narrow field of view: a plan
view in which a point ``z`` metres above the floor at ``r`` metres from the centre
is displaced outward by ``r * z / (H - z)`` (4 cm for the top of a 1 m wall at the
lab's edge, 5 mm for a cup). :class:`PlanImage` holds the pixels and the exact
pixel <-> world mapping, height correction included. Light comes from straight
above without shadows, so top faces show their own colour.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .world import LAB_BOUNDS, World

__all__ = ["OverheadCamera", "PlanImage", "CAMERA_HEIGHT", "VIEW_BOUNDS"]

CAMERA_HEIGHT = 100.0
VIEW_BOUNDS: tuple[float, float, float, float] = (LAB_BOUNDS[0] - 0.25, LAB_BOUNDS[1] - 0.25,
                                                  LAB_BOUNDS[2] + 0.25, LAB_BOUNDS[3] + 0.25)
"""The floor area the camera sees: the lab and 0.25 m round it (walls, doorway)."""


@dataclass(frozen=True)
class PlanImage:
    """An overhead image and its mapping to the floor.

    ``rgb`` is ``(rows, cols, 3)`` uint8, row 0 at the view's north edge, column 0
    at its west edge; one pixel is ``resolution`` metres of floor. TinyRenderer
    samples pixel ``(u, v)`` (column, row) at floor point
    ``(x_min + u * res, y_max - (v + 1) * res)`` (measured on box edges).
    ``centre`` and ``camera_height`` give the perspective correction for points
    above the floor.
    """

    rgb: np.ndarray
    x_min: float
    y_max: float
    resolution: float
    centre: tuple[float, float]
    camera_height: float
    time: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Floor area covered (pixel footprints), ``(x_min, y_min, x_max, y_max)``."""
        rows, cols = self.shape
        h = self.resolution / 2.0
        return (self.x_min - h, self.y_max - (rows + 0.5) * self.resolution,
                self.x_min + cols * self.resolution - h, self.y_max - h)

    def pixel_to_world(self, u: float | np.ndarray, v: float | np.ndarray,
                       z: float = 0.0) -> tuple[float | np.ndarray, float | np.ndarray]:
        """World ``(x, y)`` seen at pixel centre (column ``u``, row ``v``) at height ``z``."""
        fx = self.x_min + np.asarray(u) * self.resolution
        fy = self.y_max - (np.asarray(v) + 1.0) * self.resolution
        s = (self.camera_height - z) / self.camera_height
        cx, cy = self.centre
        x, y = cx + (fx - cx) * s, cy + (fy - cy) * s
        if np.ndim(x) == 0:
            return float(x), float(y)
        return x, y

    def world_to_pixel(self, x: float, y: float, z: float = 0.0) -> tuple[float, float]:
        """Fractional ``(u, v)`` (column, row) at which the point ``(x, y, z)`` appears."""
        s = self.camera_height / (self.camera_height - z)
        cx, cy = self.centre
        fx, fy = cx + (x - cx) * s, cy + (y - cy) * s
        return (fx - self.x_min) / self.resolution, (self.y_max - fy) / self.resolution - 1.0


class OverheadCamera:
    """The lab's ceiling camera over ``world``, covering ``bounds`` at ``resolution`` m/px."""

    def __init__(self, world: World, bounds: tuple[float, float, float, float] = VIEW_BOUNDS,
                 resolution: float = 0.025, height: float = CAMERA_HEIGHT) -> None:
        self.world = world
        self.resolution = float(resolution)
        self.height = float(height)
        x0, y0, x1, y1 = bounds
        self.cols = int(round((x1 - x0) / self.resolution))
        self.rows = int(round((y1 - y0) / self.resolution))
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        self.centre = (cx, cy)
        self.x_min = cx - self.cols * self.resolution / 2.0
        self.y_max = cy + self.rows * self.resolution / 2.0
        c = world.client
        self._view = p.computeViewMatrix([cx, cy, self.height], [cx, cy, 0.0], [0.0, 1.0, 0.0],
                                         physicsClientId=c)
        span_y = self.rows * self.resolution
        fov = 2.0 * math.degrees(math.atan(span_y / 2.0 / self.height))
        self._proj = p.computeProjectionMatrixFOV(fov, self.cols / self.rows, self.height - 3.0,
                                                  self.height + 1.0, physicsClientId=c)

    def capture(self) -> PlanImage:
        """Render the plan view now."""
        _, _, rgba, _, _ = p.getCameraImage(
            self.cols, self.rows, self._view, self._proj, shadow=0, lightDirection=[0.0, 0.0, 1.0],
            renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.world.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.rows, self.cols, 4)[:, :, :3].copy()
        return PlanImage(rgb, self.x_min, self.y_max, self.resolution, self.centre, self.height,
                         self.world.time)
