"""What the Hero modules' messages carry: JSON text, and the camera image and the
occupancy grid packed into it (each format's encoder beside its decoder).

Every structured message has the format :data:`S` (a string holding JSON).
"""
from __future__ import annotations

import base64
import json
import zlib
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # hero.camera and hero.vision load pybullet: only where an image is really handled
    from ..camera import PlanImage
    from ..vision import OccupancyGrid

__all__ = ["S", "plain", "dumps", "encode_image", "decode_image", "encode_grid", "decode_grid"]

S = "string"            # every structured message carries JSON text


def plain(o: Any) -> Any:
    """``json``'s fallback: numpy numbers as plain numbers, anything else as its text."""
    return o.item() if hasattr(o, "item") else str(o)


def dumps(x: Any) -> str:
    """JSON text (numpy numbers as plain numbers)."""
    return json.dumps(x, default=plain)


def encode_image(img: PlanImage) -> dict[str, Any]:
    """The overhead image as the sim's ``hero.sim.image`` reply (RGB bytes zlib'd, base64)."""
    rows, cols = img.shape
    return {"t": img.time, "rows": rows, "cols": cols, "x_min": img.x_min, "y_max": img.y_max,
            "resolution": img.resolution, "centre": list(img.centre), "camera_height": img.camera_height,
            "rgb": base64.b64encode(zlib.compress(img.rgb.tobytes(), 1)).decode()}


def decode_image(d: dict[str, Any]) -> PlanImage:
    """The :class:`hero.camera.PlanImage` from a ``hero.sim.image`` reply."""
    from ..camera import PlanImage

    rgb = np.frombuffer(zlib.decompress(base64.b64decode(d["rgb"])), np.uint8).reshape(d["rows"], d["cols"], 3)
    return PlanImage(rgb, d["x_min"], d["y_max"], d["resolution"], tuple(d["centre"]), d["camera_height"], d["t"])


def encode_grid(g: OccupancyGrid, t: float) -> dict[str, Any]:
    """An occupancy grid seen at ``t`` as the ``hero.vision.grid`` reply (cells bit-packed, base64)."""
    ny, nx = g.occupied.shape
    return {"t": t, "x0": g.x0, "y0": g.y0, "res": g.resolution, "ny": ny, "nx": nx,
            "occ": base64.b64encode(np.packbits(g.occupied.ravel()).tobytes()).decode()}


def decode_grid(r: dict[str, Any]) -> OccupancyGrid:
    """The :class:`hero.vision.OccupancyGrid` from a ``hero.vision.grid`` reply."""
    from ..vision import OccupancyGrid

    n = r["ny"] * r["nx"]
    occ = np.unpackbits(np.frombuffer(base64.b64decode(r["occ"]), np.uint8))[:n].reshape(r["ny"], r["nx"])
    return OccupancyGrid(occ.astype(bool), r["x0"], r["y0"], r["res"])
