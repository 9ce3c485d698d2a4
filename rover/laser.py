"""Simulated laser rangefinder (Perceptron-like) ray cast with open3d.

The scanner samples a regular grid of ``rows x cols`` directions in its own spherical
coordinates: azimuth spans ``fov_h_deg`` (column 0 on the sensor's left, +y) and
elevation spans ``fov_v_deg`` (row 0 at the top), around the boresight +x.  The rays are
cast against the terrain mesh (:meth:`rover.terrain.Terrain.mesh`) in an
``open3d.t.geometry.RaycastingScene`` built once.  Range noise is Gaussian along the
ray with ``sigma(r) = noise_sigma0 + noise_k * r^2``.

Frames: the scan pose is world-from-sensor with the sensor's +x the boresight, i.e. the
downward tilt is part of the pose; :func:`sensor_pose` builds it for a scanner on the
body front, and :meth:`LaserScanner.pose_on_body` uses the configured ``tilt_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d

from tca.rover.terrain import Terrain


def _tensor(a: np.ndarray) -> Any:
    """An open3d tensor holding a copy of ``a`` (its stubs know only Tensor(np_array, dtype, device))."""
    return o3d.core.Tensor(a)  # type: ignore[call-overload]


@dataclass
class ScannerConfig:
    """Scanner geometry and noise model."""

    rows: int = 256
    cols: int = 256
    fov_h_deg: float = 60.0
    fov_v_deg: float = 45.0
    tilt_deg: float = 35.0           # downward tilt of the boresight (used by pose_on_body)
    max_range: float = 12.0
    noise_sigma0: float = 0.005      # range noise sigma = noise_sigma0 + noise_k * range^2
    noise_k: float = 0.0008

    def sigma(self, ranges: np.ndarray) -> np.ndarray:
        """Range-noise standard deviation at ``ranges`` metres."""
        return self.noise_sigma0 + self.noise_k * np.square(ranges)


@dataclass(eq=False)  # holds arrays: compare by identity
class Scan:
    """One range image and its world-frame hit points."""

    points: np.ndarray    # (N, 3) float64 world-frame hit points (misses removed), noisy
    ranges: np.ndarray    # (rows, cols) float32 noisy range, inf on miss
    origin: np.ndarray    # (3,) sensor position in world
    pose: np.ndarray      # (4, 4) world-from-sensor
    #: (N,) flat pixel index (row * cols + col) of every point in ``points``
    pixels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def sensor_pose(
    body_x: float,
    body_y: float,
    body_z: float,
    yaw: float = 0.0,
    mount: tuple[float, float, float] = (0.6, 0.0, 0.4),
    tilt_deg: float = 35.0,
) -> np.ndarray:
    """World-from-sensor 4x4 pose of a scanner mounted on the body.

    The body frame is at (body_x, body_y, body_z) with heading ``yaw`` (radians, about
    +z).  The scanner sits at ``mount`` in the body frame and its boresight is pitched
    down by ``tilt_deg``.
    """
    r_body = _rot_z(yaw)
    pose = np.eye(4)
    pose[:3, :3] = r_body @ _rot_y(np.radians(tilt_deg))
    pose[:3, 3] = np.array([body_x, body_y, body_z]) + r_body @ np.asarray(mount, dtype=np.float64)
    return pose


def ray_directions(config: ScannerConfig) -> np.ndarray:
    """Unit ray directions (rows*cols, 3) in the sensor frame, row-major."""
    az = np.radians(np.linspace(config.fov_h_deg / 2.0, -config.fov_h_deg / 2.0, config.cols))
    el = np.radians(np.linspace(config.fov_v_deg / 2.0, -config.fov_v_deg / 2.0, config.rows))
    a, e = np.meshgrid(az, el)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    return d.reshape(-1, 3)


def _rotate_columns(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``rot @ v`` for a 3x3 ``rot`` and (3, N) ``v`` with plain ufuncs (no BLAS threads)."""
    out = np.empty_like(v)
    tmp = np.empty_like(v[0])
    for k in range(3):
        np.multiply(v[0], rot[k, 0], out=out[k])
        np.multiply(v[1], rot[k, 1], out=tmp)
        out[k] += tmp
        np.multiply(v[2], rot[k, 2], out=tmp)
        out[k] += tmp
    return out


class LaserScanner:
    """Ray-casting range scanner over a terrain (see the module docstring)."""

    def __init__(self, terrain: Terrain, config: ScannerConfig | None = None, seed: int = 0) -> None:
        self.terrain = terrain
        self.config = config or ScannerConfig()
        self.rng = np.random.default_rng(seed)
        self.scene = o3d.t.geometry.RaycastingScene()
        vertices, triangles = terrain.mesh()
        self.scene.add_triangles(_tensor(vertices), _tensor(triangles))
        # Sensor-frame directions stored (3, N) so rotating them needs no BLAS call: a
        # multi-threaded OpenBLAS matmul leaves its threads spinning, which halves the
        # speed of open3d's ray casting right after it on a 2-core machine.
        self._dirs_t = np.ascontiguousarray(ray_directions(self.config).T)
        self._rays = np.empty((self._dirs_t.shape[1], 6), dtype=np.float32)

    def add_obstacle_mesh(self, vertices: np.ndarray, triangles: np.ndarray) -> None:
        """Add more static geometry (world frame) that later scans will see."""
        v = _tensor(np.ascontiguousarray(vertices, dtype=np.float32))
        t = _tensor(np.ascontiguousarray(triangles, dtype=np.uint32))
        self.scene.add_triangles(v, t)

    def pose_on_body(self, body_x: float, body_y: float, body_z: float, yaw: float = 0.0,
                     mount: tuple[float, float, float] = (0.6, 0.0, 0.4)) -> np.ndarray:
        """:func:`sensor_pose` with this scanner's configured tilt."""
        return sensor_pose(body_x, body_y, body_z, yaw, mount, self.config.tilt_deg)

    @property
    def last_rays(self) -> np.ndarray:
        """The rays ``(N, 6)`` float32 origin+direction of the last scan (a buffer the next scan reuses)."""
        return self._rays

    def cast(self, rays: np.ndarray) -> np.ndarray:
        """Raw open3d cast: ``rays`` (N, 6) float32 origin+direction -> t_hit (N,) float32."""
        out = self.scene.cast_rays(_tensor(rays))
        return out["t_hit"].numpy()

    def scan(self, pose: np.ndarray) -> Scan:
        """Take one noisy range image from ``pose`` (world-from-sensor, +x boresight)."""
        pose = np.asarray(pose, dtype=np.float64)
        cfg = self.config
        origin = pose[:3, 3].copy()
        dirs_t = _rotate_columns(pose[:3, :3], self._dirs_t)
        rays = self._rays
        rays[:, :3] = origin
        rays[:, 3:] = dirs_t.T
        t = self.cast(rays)
        valid = t <= cfg.max_range                      # False for inf (miss)
        if valid.all():
            hit = np.arange(t.size)
            r = t.astype(np.float64)
            d = dirs_t
        else:
            hit = np.flatnonzero(valid)
            r = t[hit].astype(np.float64)
            d = dirs_t[:, hit]
        r_noisy = r + cfg.sigma(r) * self.rng.standard_normal(r.size)
        np.maximum(r_noisy, 0.0, out=r_noisy)
        ranges = np.full(t.size, np.inf, dtype=np.float32)
        ranges[hit] = r_noisy
        d *= r_noisy
        d += origin[:, None]
        points = np.ascontiguousarray(d.T)
        return Scan(points=points, ranges=ranges.reshape(cfg.rows, cfg.cols), origin=origin,
                    pose=pose.copy(), pixels=hit)
