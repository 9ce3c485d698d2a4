"""Wire formats of the rover's messages, and the map windows the mapper ships.

Bulk float arrays travel as typed arrays of ``float`` (float32): a scan's points as three
columns ``x``, ``y``, ``z`` of ``<float:n>``, a map window's layers as ``<float:nj,ni>``.
They are encoded straight from NumPy arrays and decoded into NumPy arrays
(``arrays="numpy"``; see :mod:`modules.formats`): in the modules they cost less than the
base64 strings they replace, and other languages read them as plain arrays. The wire
carries only finite numbers (unknown cells are masked, not NaN), which every binding can hold. The mapper ships the cells changed since a
version as a :func:`map_window`, which the planner writes into its replica with
:func:`apply_window`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tca.rover.elevation import ElevationMap
from tca.rover.kinematics import BodyPose

__all__ = ["SCAN_REQ", "STATE", "POINTS", "WINDOW", "BODY", "TRAVERSE", "LEG", "TRAP", "SIM_SUMMARY", "PLAN_SUMMARY",
           "MAP_SUMMARY", "pose6", "points_msg", "points_of", "map_window", "apply_window", "plan_summary",
           "recoveries_of"]

# rover.look / rover.scan: pan the scanner by yaw (rad) and tilt it (deg; <= 0: the default tilt)
SCAN_REQ = "{yaw: double, tilt: double}"
# rover.state: the body pose [x, y, z, roll, pitch, yaw], each sole's world position, the centre of
# mass (x, y), the leg in the air (-1: none) and the steps walked
STATE = "{pose: [double:6], nlegs: int, soles: <[double:3]:nlegs>, com: [double:2], lifted: int, steps: int}"
# rover.scan_points: scan `id`'s n points (world frame, m) as columns, seen from `origin`
POINTS = "{id: int, origin: [double:3], n: int, x: <float:n>, y: <float:n>, z: <float:n>}"
# rover.map_since: a window of the elevation map (ny x nx cells of res m, cell (0, 0) centred at
# (x0, y0)) at `version`: the nj x ni cells from row j0, column i0, each layer row-major. known:
# the cells with a height (and its variance, m^2), has_max: those with a highest point; elsewhere the
# layer is 0 on the wire (the map holds NaN, or an infinite variance, there: the wire carries only
# finite numbers, which every binding can hold)
WINDOW = ("{version: int, x0: double, y0: double, res: double, ny: int, nx: int, "
          "j0: int, i0: int, nj: int, ni: int, known: <boolean:nj,ni>, height: <float:nj,ni>, "
          "variance: <float:nj,ni>, has_max: <boolean:nj,ni>, max_height: <float:nj,ni>}")
# rover.move_body: step `step`'s body move to target [x, y, z, roll, pitch, yaw] (move: false = stay)
BODY = "{step: int, move: boolean, target: [double:6]}"
# rover.traverse: walk to (x, y)
TRAVERSE = "{x: double, y: double}"
# rover.move_leg: step `step` moves leg `leg` to footfall `target` (score: the footfall's; put_back:
# back to where it lifted off) along the swing's waypoints (world frame, m); first the body shifts
# to `shift` if given (support margin `margin`, m); planned for the body at plan_pose, from the
# lift-off point sole0 (the sim refuses the plan if the body is no longer there)
LEG = ("{step: int, leg: int, target: [double:3], score: double, put_back: boolean, margin: *double, "
       "shift: *[double:6], plan_pose: [double:6], sole0: [double:3], nswing: int, swing: <[double:3]:nswing>}")
# rover.obstacle_on_swing (a test hook): before the next swing of one of `legs`, a box of these
# half sizes (m) on its footfall
TRAP = "{nlegs: int, legs: <int:nlegs>, half: [double:3]}"
# rover.summary: the walk so far, as the sim measured it (halted: why a halt stopped it, "" if none;
# path_xy: the body after each move; footfalls: where the feet were put down); rig: the single-leg
# rig's own timings and idle cycles (None for the walker)
SIM_SUMMARY = ("{distance_m: double, steps: int, falls: int, collisions: int, guarded_stops: int, scans: int, "
               "ms_per_scan: double, sim_steps: long, sim_s: double, max_tilt_deg: double, final_pose: [double:3], "
               "halted: string, x0: double, npath: int, path_xy: <[double:2]:npath>, nfootfalls: int, "
               "footfalls: <[double:2]:nfootfalls>, rig: *{ms_per_map: double, ms_per_plan: double, idle: int}}")
# rover.plan_summary: the planner's figures: recoveries by reason, the constraint refusals (the
# last few as text), why the walk ended ("" if it did not end early), the hazards it knows
PLAN_SUMMARY = ("{ms_per_plan: double, steps_planned: int, nrecoveries: int, "
                "recoveries: <{reason: string, count: int}:nrecoveries>, refusals: int, nrefused: int, "
                "refused: <string:nrefused>, ended: string, hazards: int}")
# rover.map_summary: the mapper's fusion time, scans fused, map version, and the hazards (points
# where a foot met something) it keeps
MAP_SUMMARY = "{ms_per_map: double, scans: int, version: int, nhazards: int, hazards: <[double:3]:nhazards>}"


def plan_summary(ms_per_plan: float, steps_planned: int, recoveries: dict[str, int], refused: list[str],
                 ended: str, hazards: int) -> dict[str, Any]:
    """A :data:`PLAN_SUMMARY` value (``refused``: every refusal; the last five are sent)."""
    rec = [{"reason": str(k), "count": int(v)} for k, v in recoveries.items()]
    last = [str(r) for r in refused[-5:]]
    return {"ms_per_plan": float(ms_per_plan), "steps_planned": int(steps_planned), "nrecoveries": len(rec),
            "recoveries": rec, "refusals": len(refused), "nrefused": len(last), "refused": last,
            "ended": ended or "", "hazards": int(hazards)}


def recoveries_of(plan: dict[str, Any]) -> dict[str, int]:
    """The recoveries of a :data:`PLAN_SUMMARY` value as ``{reason: count}``."""
    return {r["reason"]: r["count"] for r in plan["recoveries"]}


def points_msg(sid: int, origin: Any, pts: np.ndarray) -> dict[str, Any]:
    """A :data:`POINTS` value: scan ``sid``'s (n, 3) points as float32 columns."""
    p = np.asarray(pts, dtype=np.float32).reshape(-1, 3)
    return {"id": int(sid), "origin": [float(v) for v in origin], "n": int(p.shape[0]),
            "x": p[:, 0], "y": p[:, 1], "z": p[:, 2]}


def points_of(d: dict[str, Any]) -> np.ndarray:
    """The (n, 3) float32 points of a :data:`POINTS` value (columns as arrays or lists)."""
    return np.column_stack([np.asarray(d[c], dtype=np.float32).reshape(-1) for c in ("x", "y", "z")])


def pose6(p: BodyPose) -> list[float]:
    """A pose as ``[x, y, z, roll, pitch, yaw]`` (plain floats)."""
    return [float(v) for v in (p.x, p.y, p.z, p.roll, p.pitch, p.yaw)]


def map_window(emap: ElevationMap, version: int, box: tuple[int, int, int, int] | None) -> dict[str, Any]:
    """The map's state (height, variance, max height) in cells ``box = (j0, j1, i0, i1)``."""
    ny, nx = emap.shape
    j0, j1, i0, i1 = box if box is not None else (0, 0, 0, 0)
    win = np.s_[j0:j1, i0:i1]
    h, v, mx = emap.height[win], emap.variance[win], emap.max_height[win]
    known, has_max = np.isfinite(h) & np.isfinite(v), np.isfinite(mx)
    return {"version": int(version), "x0": float(emap.origin[0]), "y0": float(emap.origin[1]),
            "res": float(emap.resolution), "ny": ny, "nx": nx, "j0": j0, "i0": i0, "nj": j1 - j0, "ni": i1 - i0,
            "known": known, "height": _f32(h, known), "variance": _f32(v, known), "has_max": has_max,
            "max_height": _f32(mx, has_max)}


def _f32(a: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """A layer's window as the float32 array the format carries (0 where not ``ok``)."""
    return np.where(ok, a, np.float32(0.0)).astype(np.float32, copy=False)


def apply_window(emap: ElevationMap | None, w: dict[str, Any]) -> ElevationMap:
    """Write a :func:`map_window` into a replica (made from the window's geometry if None)."""
    if emap is None:
        x0, y0, r = w["x0"], w["y0"], w["res"]
        emap = ElevationMap((x0, x0 + (w["nx"] - 1) * r, y0, y0 + (w["ny"] - 1) * r), resolution=r)
    nj, ni = w["nj"], w["ni"]
    if nj and ni:
        win = np.s_[w["j0"]:w["j0"] + nj, w["i0"]:w["i0"] + ni]
        known = np.asarray(w["known"], dtype=bool).reshape(nj, ni)
        has_max = np.asarray(w["has_max"], dtype=bool).reshape(nj, ni)
        emap.height[win] = np.where(known, np.asarray(w["height"], dtype=np.float32).reshape(nj, ni), np.nan)
        emap.variance[win] = np.where(known, np.asarray(w["variance"], dtype=np.float32).reshape(nj, ni), np.inf)
        emap.max_height[win] = np.where(has_max, np.asarray(w["max_height"], dtype=np.float32).reshape(nj, ni),
                                        np.nan)
        emap.fuse(np.zeros((0, 3)), np.zeros(3))  # an empty fusion drops the cached layers
    return emap
