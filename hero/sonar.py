"""The Hero's sonars: a ring of wide beams on the base, and a tilting fine-scan sonar.

:class:`SonarRing` models each transducer as a cone of rays (one ray on the axis,
an inner and an outer ring of rays in the cone) cast together with
``rayTestBatch``; a beam's reading is the nearest echo of its rays plus Gaussian
noise, measured from the base centre. Rays see solid bodies only (the floor and a
carried object give no echo); a ray that would go below the floor is cut there.

:func:`measure_object` is the head's narrow-beam sonar tilted up and down, then
swept sideways at the object's mid-height, to estimate an object's height and
width; :func:`matches_cup_model` compares the result with a cup model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .robot import HEIGHT, RADIUS, Robot
from .world import GROUP_SOLID

__all__ = ["SonarRing", "CupModel", "CUP_MODEL", "measure_object", "matches_cup_model", "cast_rays"]


def cast_rays(client: int, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast rays ``starts[i] -> ends[i]`` (n x 3) against solid bodies.

    Returns ``(hit, fraction, points)``: a bool mask, the hit fraction along each
    ray (1.0 where nothing was hit) and the hit points (n x 3, the end on a miss).
    """
    n = len(starts)
    hit = np.zeros(n, dtype=bool)
    frac = np.ones(n)
    pts = np.array(ends, dtype=float, copy=True)
    for k in range(0, n, 16000):  # pybullet caps a batch
        res = p.rayTestBatch(starts[k:k + 16000].tolist(), ends[k:k + 16000].tolist(),
                             collisionFilterMask=GROUP_SOLID, physicsClientId=client)
        for i, r in enumerate(res):
            if r[0] >= 0:
                hit[k + i] = True
                frac[k + i] = r[2]
                pts[k + i] = r[3]
    return hit, frac, pts


def _cone_offsets(half_angle: float) -> np.ndarray:
    """(azimuth, elevation) offsets of the rays of one beam: axis, 6 inner, 8 outer."""
    offs = [(0.0, 0.0)]
    for k in range(6):
        a = 2 * math.pi * k / 6
        offs.append((0.5 * half_angle * math.cos(a), 0.5 * half_angle * math.sin(a)))
    for k in range(8):
        a = 2 * math.pi * k / 8 + math.pi / 8
        offs.append((half_angle * math.cos(a), half_angle * math.sin(a)))
    return np.array(offs)


class SonarRing:
    """``n`` sonars evenly spaced round the base at height ``height``.

    Beam ``k`` points at ``2*pi*k/n`` from the robot's heading (counter-clockwise:
    beam 0 ahead, beam ``n/4`` to the left). Readings are ranges from the base
    centre, capped at ``max_range`` (no echo).
    """

    def __init__(self, n: int = 16, height: float = 0.2, half_angle: float = math.radians(12.5),
                 max_range: float = 5.0, noise: float = 0.01, noise_per_m: float = 0.01,
                 seed: int = 0) -> None:
        self.n = int(n)
        self.height = float(height)
        self.half_angle = float(half_angle)
        self.max_range = float(max_range)
        self.noise = float(noise)
        self.noise_per_m = float(noise_per_m)
        self.rng = np.random.default_rng(seed)
        self.angles = 2.0 * math.pi * np.arange(self.n) / self.n
        self._offsets = _cone_offsets(self.half_angle)

    @property
    def rays_per_beam(self) -> int:
        """How many rays make up one beam."""
        return len(self._offsets)

    def beam_index(self, relative_angle: float) -> int:
        """The beam nearest ``relative_angle`` (rad, from the heading, CCW)."""
        return int(round(relative_angle / (2 * math.pi) * self.n)) % self.n

    def _rays(self, pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, th = pose
        az = (th + self.angles)[:, None] + self._offsets[None, :, 0]   # n x m
        el = np.broadcast_to(self._offsets[None, :, 1], az.shape)
        start_r = RADIUS + 0.01
        base_az = np.broadcast_to((th + self.angles)[:, None], az.shape)
        sx = x + start_r * np.cos(base_az)
        sy = y + start_r * np.sin(base_az)
        sz = np.full(az.shape, self.height)
        length = np.full(az.shape, self.max_range - start_r)
        down = el < 0
        length[down] = np.minimum(length[down], self.height / np.sin(-el[down]))
        dx = np.cos(el) * np.cos(az)
        dy = np.cos(el) * np.sin(az)
        dz = np.sin(el)
        starts = np.stack([sx, sy, sz], axis=-1).reshape(-1, 3)
        ends = (np.stack([sx + length * dx, sy + length * dy, sz + length * dz], axis=-1)).reshape(-1, 3)
        return starts, ends, length.reshape(-1)

    def sweep(self, robot: Robot) -> np.ndarray:
        """One reading per beam (metres from the base centre; ``max_range`` = no echo)."""
        starts, ends, length = self._rays(robot.pose)
        hit, frac, _ = cast_rays(robot.world.client, starts, ends)
        rng = np.where(hit, frac * length + RADIUS + 0.01, np.inf).reshape(self.n, -1)
        reading = rng.min(axis=1)
        echo = np.isfinite(reading)
        sigma = self.noise + self.noise_per_m * np.where(echo, reading, 0.0)
        noisy = reading + self.rng.normal(0.0, 1.0, self.n) * sigma
        return np.where(echo, np.clip(noisy, RADIUS, self.max_range), self.max_range)

    def points(self, robot: Robot, readings: np.ndarray) -> np.ndarray:
        """World ``(x, y)`` of each echo along its beam axis (k x 2; no-echo beams left out)."""
        x, y, th = robot.pose
        keep = readings < self.max_range
        a = th + self.angles[keep]
        r = readings[keep]
        return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=-1)

    def min_in_sector(self, readings: np.ndarray, relative_angle: float, half_width: float) -> float:
        """Nearest reading among beams within ``half_width`` of ``relative_angle``."""
        d = np.abs((self.angles - relative_angle + math.pi) % (2 * math.pi) - math.pi)
        sel = readings[d <= half_width + 1e-9]
        return float(sel.min()) if len(sel) else self.max_range

    def clear_ahead(self, readings: np.ndarray, distance: float, half_width: float = math.radians(25)) -> bool:
        """Whether nothing echoes within ``distance`` (from the centre) ahead."""
        return self.min_in_sector(readings, 0.0, half_width) > distance


@dataclass(frozen=True)
class CupModel:
    """A cup as the sonar sees it: height and width (m) with tolerances."""

    height: float = 0.12
    width: float = 0.16
    height_tol: float = 0.03
    width_tol: float = 0.04


CUP_MODEL = CupModel()

HEAD_HEIGHT = HEIGHT - 0.05
"""Height of the tilting head sonar (on the front of the base's top)."""


def measure_object(robot: Robot, target_xy: tuple[float, float], gate: float = 0.3,
                   step_deg: float = 0.25, noise: float = 0.002,
                   rng: np.random.Generator | None = None) -> tuple[float, float]:
    """Estimate ``(height, width)`` of the object near ``target_xy`` with the head sonar.

    A narrow beam at the front of the base (height :data:`HEAD_HEIGHT`) is tilted
    from the floor to 35 degrees up toward the target: the highest echo within
    ``gate`` of the target gives the height. The arm then lowers the sonar to the
    object's mid-height and sweeps it sideways, level: the lateral spread of the
    echoes within the gate and their nearest range give the width (exact for a
    cylinder; a box comes out somewhat wider than its face). ``(0, 0)`` if nothing
    echoes there. The target should be 0.3 - 1.5 m from the base.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    client = robot.world.client
    x, y, _ = robot.pose
    tx, ty = float(target_xy[0]), float(target_xy[1])
    bearing = math.atan2(ty - y, tx - x)
    ox, oy, oz = x + RADIUS * math.cos(bearing), y + RADIUS * math.sin(bearing), HEAD_HEIGHT
    d = math.hypot(tx - ox, ty - oy)
    max_len = d + gate + 0.5
    step = math.radians(step_deg)

    def pings(az: np.ndarray, el: np.ndarray, z0: float) -> np.ndarray:
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        length = np.full(len(az), max_len)
        down = el < 0
        length[down] = np.minimum(length[down], z0 / np.sin(-el[down]))
        starts = np.tile([ox, oy, z0], (len(az), 1))
        hit, frac, _ = cast_rays(client, starts, starts + dirs * length[:, None])
        r = frac * length + rng.normal(0.0, noise, len(az))
        pts = starts + dirs * r[:, None]
        near = hit & (np.hypot(pts[:, 0] - tx, pts[:, 1] - ty) <= gate)
        return pts[near]

    # Vertical scan: from the floor just short of the gate up to 35 degrees.
    el_lo = -math.atan2(oz, max(0.05, d - gate))
    el_hi = math.radians(35.0)
    el = np.arange(el_lo, el_hi, step)
    vpts = pings(np.full(len(el), bearing), el, oz)
    if len(vpts) == 0:
        return 0.0, 0.0
    height = float(max(0.0, vpts[:, 2].max()))

    # Horizontal sweep across the gate, the arm holding the sonar at mid-height.
    half = math.atan2(gate, max(d, 0.05))
    az = bearing + np.arange(-half, half + step / 2, step)
    hpts = pings(az, np.zeros(len(az)), max(0.005, height / 2.0))
    if len(hpts) == 0:
        return height, 0.0
    # Angular span 2a of the echoes and nearest range r0: a convex round object of
    # width w seen from its centre's distance r0 + w/2 spans sin(a) = (w/2)/(r0 + w/2).
    ang = np.arctan2(hpts[:, 1] - oy, hpts[:, 0] - ox) - bearing
    ang = (ang + math.pi) % (2 * math.pi) - math.pi
    s = min(0.95, math.sin((ang.max() - ang.min() + step) / 2.0))
    r0 = float(np.hypot(hpts[:, 0] - ox, hpts[:, 1] - oy).min())
    width = 2.0 * r0 * s / (1.0 - s)
    return height, width


def matches_cup_model(height: float, width: float, model: CupModel = CUP_MODEL) -> bool:
    """Whether a measured ``(height, width)`` fits ``model`` within its tolerances."""
    return abs(height - model.height) <= model.height_tol and abs(width - model.width) <= model.width_tol
