"""Perception: the laser scanner on its pan/tilt head and the elevation map it feeds.

``scan`` (laser), ``fuse`` (elevation map), ``survey`` (all round before the first step)
and ``look_at`` (point the head at a place not seen yet).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Sequence

import numpy as np

from tca.rover.gait.params import DEFAULT_PARAMS, GaitParams
from tca.rover.kinematics import BodyPose, rotation_rpy

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.elevation import ElevationMap
    from tca.rover.laser import LaserScanner, Scan

__all__ = ["Perception"]


class Perception:
    """The laser scanner on its pan/tilt head and the elevation map it feeds."""

    def __init__(self, scanner: "LaserScanner", emap: "ElevationMap", params: GaitParams = DEFAULT_PARAMS) -> None:
        self.scanner = scanner
        self.map = emap
        self.params = params
        self.scan_ms: list[float] = []
        self.map_ms: list[float] = []

    def sensor_pose(self, pose: BodyPose, yaw_offset: float = 0.0, tilt_deg: float | None = None) -> np.ndarray:
        """World-from-sensor 4x4 for the scanner head panned by ``yaw_offset`` and tilted
        down by ``tilt_deg`` (the body's full attitude is used)."""
        tilt = np.radians(self.params.scanner_tilt_deg if tilt_deg is None else tilt_deg)
        R_body = pose.rotation()
        R_pan = rotation_rpy(0.0, 0.0, yaw_offset)
        R_tilt = rotation_rpy(0.0, float(tilt), 0.0)
        T = np.eye(4)
        T[:3, :3] = R_body @ R_pan @ R_tilt
        T[:3, 3] = pose.position + R_body @ R_pan @ np.asarray(self.params.scanner_mount, dtype=float)
        return T

    def scan(self, pose: BodyPose, yaw_offset: float = 0.0, tilt_deg: float | None = None) -> "Scan":
        """One range image from the body at ``pose``."""
        t0 = time.perf_counter()
        s = self.scanner.scan(self.sensor_pose(pose, yaw_offset, tilt_deg))
        self.scan_ms.append((time.perf_counter() - t0) * 1e3)
        return s

    def fuse(self, scan: "Scan") -> dict[str, np.ndarray]:
        """Fuse a scan and return the refreshed map layers."""
        t0 = time.perf_counter()
        self.map.fuse(scan.points, scan.origin)
        layers = self.map.layers()
        self.map_ms.append((time.perf_counter() - t0) * 1e3)
        return layers

    def scan_and_fuse(self, pose: BodyPose, yaw_offset: float = 0.0,
                      tilt_deg: float | None = None) -> dict[str, np.ndarray]:
        """:meth:`scan` then :meth:`fuse`."""
        return self.fuse(self.scan(pose, yaw_offset, tilt_deg))

    def survey(self, pose: BodyPose) -> dict[str, np.ndarray]:
        """Pan the head all round (8 headings) at a steep tilt: maps the ground under and
        around the body before the first step."""
        layers = self.map.layers()
        for k in range(8):
            layers = self.scan_and_fuse(pose, yaw_offset=k * np.pi / 4.0, tilt_deg=self.params.survey_tilt_deg)
        return layers

    def look_at(self, pose: BodyPose, xy: Sequence[float] | np.ndarray) -> dict[str, np.ndarray]:
        """Point the head at world ``xy`` and scan (to see a foothold region not yet mapped)."""
        mount = np.asarray(self.params.scanner_mount, dtype=float)
        d = np.asarray(xy, dtype=float)[:2] - pose.position[:2]
        yaw_world = float(np.arctan2(d[1], d[0]))
        yaw_off = yaw_world - pose.yaw
        sensor = pose.position + pose.rotation() @ rotation_rpy(0, 0, yaw_off) @ mount
        horiz = max(float(np.hypot(*(np.asarray(xy, float)[:2] - sensor[:2]))), 0.05)
        ground = pose.z - self.params.body_height
        tilt = float(np.degrees(np.arctan2(sensor[2] - ground, horiz)))
        return self.scan_and_fuse(pose, yaw_offset=yaw_off, tilt_deg=float(np.clip(tilt, 20.0, 75.0)))
