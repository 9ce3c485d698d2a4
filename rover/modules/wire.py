"""Wire formats of the rover's messages, and the map windows the mapper ships.

Bulk float arrays travel as base64 strings (:func:`floats_to_b64`: 5x faster than
``<float:n>``); the mapper ships the cells changed since a version as a
:func:`map_window`, which the planner writes into its replica with :func:`apply_window`.
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from rover.elevation import ElevationMap
from rover.kinematics import BodyPose

__all__ = ["SCAN_REQ", "STATE", "POINTS", "WINDOW", "BODY", "TRAVERSE", "floats_to_b64", "b64_to_floats", "pose6",
           "map_window", "apply_window"]

SCAN_REQ = "{yaw: double, tilt: double}"
STATE = "{pose: [double:6], nlegs: int, soles: <[double:3]:nlegs>, com: [double:2], lifted: int, steps: int}"
POINTS = "{id: int, origin: [double:3], n: int, pts: string}"
WINDOW = ("{version: int, x0: double, y0: double, res: double, ny: int, nx: int, "
          "j0: int, i0: int, nj: int, ni: int, h: string, v: string, m: string}")
BODY = "{step: int, move: boolean, target: [double:6]}"
TRAVERSE = "{x: double, y: double}"


def floats_to_b64(a: np.ndarray) -> str:
    """An array's values as float32, base64-encoded."""
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.float32).tobytes()).decode("ascii")


def b64_to_floats(s: str) -> np.ndarray:
    """The float32 array :func:`floats_to_b64` encoded (flat)."""
    return np.frombuffer(base64.b64decode(s), dtype=np.float32)


def pose6(p: BodyPose) -> list[float]:
    """A pose as ``[x, y, z, roll, pitch, yaw]`` (plain floats)."""
    return [float(v) for v in (p.x, p.y, p.z, p.roll, p.pitch, p.yaw)]


def map_window(emap: ElevationMap, version: int, box: tuple[int, int, int, int] | None) -> dict[str, Any]:
    """The map's state (height, variance, max height) in cells ``box = (j0, j1, i0, i1)``."""
    ny, nx = emap.shape
    j0, j1, i0, i1 = box if box is not None else (0, 0, 0, 0)
    win = np.s_[j0:j1, i0:i1]
    return {"version": int(version), "x0": float(emap.origin[0]), "y0": float(emap.origin[1]),
            "res": float(emap.resolution), "ny": ny, "nx": nx, "j0": j0, "i0": i0, "nj": j1 - j0, "ni": i1 - i0,
            "h": floats_to_b64(emap.height[win]), "v": floats_to_b64(emap.variance[win]),
            "m": floats_to_b64(emap.max_height[win])}


def apply_window(emap: ElevationMap | None, w: dict[str, Any]) -> ElevationMap:
    """Write a :func:`map_window` into a replica (made from the window's geometry if None)."""
    if emap is None:
        x0, y0, r = w["x0"], w["y0"], w["res"]
        emap = ElevationMap((x0, x0 + (w["nx"] - 1) * r, y0, y0 + (w["ny"] - 1) * r), resolution=r)
    nj, ni = w["nj"], w["ni"]
    if nj and ni:
        win = np.s_[w["j0"]:w["j0"] + nj, w["i0"]:w["i0"] + ni]
        emap.height[win] = b64_to_floats(w["h"]).reshape(nj, ni)
        emap.variance[win] = b64_to_floats(w["v"]).reshape(nj, ni)
        emap.max_height[win] = b64_to_floats(w["m"]).reshape(nj, ni)
        emap.fuse(np.zeros((0, 3)), np.zeros(3))  # an empty fusion drops the cached layers
    return emap
