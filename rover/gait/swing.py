"""The leg swing: plan it over the mapped terrain, then run it with the guarded-move reflex.

* :func:`swing_profile` + :func:`plan_leg_swing` -- the terrain profile under the swing
  path and the clearance QP (:mod:`rover.clearance`);
* :func:`seat_feet` -- lower every stance foot that has lost its contact back onto the
  ground (guarded), so the body never stands on fewer feet than the planner counts;
* :func:`lift_leg` -- the unguarded vertical lift-off (after seating the other feet);
* :func:`execute_swing` -- transfer and lower the leg in pybullet with the **guarded-move
  reflex**: any contact before touch-down, or a touch-down well above the map's height,
  stops the leg and is reported as a failure (no ground where the map said there was
  ground is one too).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from tca.rover.clearance import SwingPlan, path_stations, plan_swing
from tca.rover.footfall import Footfall
from tca.rover.gait.hazards import Hazard
from tca.rover.gait.params import DEFAULT_PARAMS, GaitParams
from tca.rover.kinematics import BodyPose, LegGeometry, leg_ik

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.elevation import ElevationMap
    from tca.rover.walker import Walker

__all__ = ["swing_profile", "plan_leg_swing", "SwingOutcome", "seat_feet", "lift_leg", "execute_swing"]


def swing_profile(
    layers: dict[str, np.ndarray],
    emap: "ElevationMap",
    start: np.ndarray,
    end: np.ndarray,
    samples: int,
    foot_radius: float,
    hazards: Sequence[Hazard] = (),
    params: GaitParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """Highest terrain around each of ``samples`` stations of the straight path.

    Each station covers a disc of radius foot radius + half a station spacing + one cell,
    so the profile bounds the ground under the chords to both neighbours.  Heights are the
    max-height layer plus two standard deviations; unknown cells count as
    ``unknown_height`` above the highest known ground in the disc.
    """
    xy = path_stations(start, end, samples)
    seg = float(np.linalg.norm(np.asarray(end, float)[:2] - np.asarray(start, float)[:2])) / max(samples - 1, 1)
    rad = foot_radius + 0.5 * seg + emap.resolution
    res = emap.resolution
    ny, nx = emap.shape
    lo = xy.min(axis=0) - rad
    hi = xy.max(axis=0) + rad
    i0 = max(int(np.floor((lo[0] - emap.origin[0]) / res)), 0)
    i1 = min(int(np.ceil((hi[0] - emap.origin[0]) / res)) + 1, nx)
    j0 = max(int(np.floor((lo[1] - emap.origin[1]) / res)), 0)
    j1 = min(int(np.ceil((hi[1] - emap.origin[1]) / res)) + 1, ny)
    ref = max(float(start[2]), float(end[2]))
    prof = np.full(samples, ref)
    if i0 < i1 and j0 < j1:
        win = np.s_[j0:j1, i0:i1]
        mh = layers["max_height"][win]
        sig = np.sqrt(np.where(np.isfinite(layers["variance"][win]), layers["variance"][win], 0.0))
        known = layers["known"][win]
        top = np.where(known, np.where(np.isfinite(mh), mh, layers["height"][win]) + 2.0 * sig, np.nan)
        jj, ii = np.mgrid[j0:j1, i0:i1]
        cx = (emap.origin[0] + ii * res).ravel()
        cy = (emap.origin[1] + jj * res).ravel()
        d = np.hypot(cx[None, :] - xy[:, 0:1], cy[None, :] - xy[:, 1:2])  # (samples, cells)
        near = d <= rad
        t = top.ravel()[None, :]
        with np.errstate(invalid="ignore"):
            kn = np.where(near & np.isfinite(t), t, -np.inf).max(axis=1)
        unknown_near = (near & ~np.isfinite(t)).any(axis=1)
        has_known = np.isfinite(kn)
        prof = np.where(has_known, kn, ref)
        fill = np.maximum(prof, ref) + params.unknown_height
        prof = np.where(unknown_near, np.maximum(prof, fill), prof)
    for hz in hazards:
        dist = np.hypot(xy[:, 0] - hz.x, xy[:, 1] - hz.y)
        prof = np.where(dist <= rad + params.hazard_radius, np.maximum(prof, hz.z + 0.02), prof)
    return prof


def plan_leg_swing(
    layers: dict[str, np.ndarray],
    emap: "ElevationMap",
    leg: LegGeometry,
    start: np.ndarray,
    target: Footfall,
    hazards: Sequence[Hazard] = (),
    params: GaitParams = DEFAULT_PARAMS,
) -> SwingPlan:
    """Clearance QP from ``start`` (sole, already lifted) to hover above ``target``."""
    end = np.array([target.x, target.y, target.z + params.hover])
    prof = swing_profile(layers, emap, start, end, params.swing_samples, leg.foot_radius, hazards, params)
    return plan_swing(start, end, prof, clearance=params.swing_clearance, samples=params.swing_samples)


def _dense(points: np.ndarray, speed: float, dt: float) -> np.ndarray:
    """Resample a polyline at constant ``speed`` into one point per sim step."""
    pts = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / (speed * dt))), 2)
    u = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(u, s, pts[:, k]) for k in range(3)])


@dataclass
class SwingOutcome:
    """Result of :func:`execute_swing`."""

    ok: bool
    #: "ok", "guarded_stop", "early_contact", "no_ground", "fall", "unreachable".
    reason: str
    sole: np.ndarray
    contact: tuple[float, float, float] | None = None
    steps: int = 0


def _leg_path(leg: LegGeometry, pose: BodyPose, soles_world: np.ndarray) -> np.ndarray:
    """Joint targets (T, 1, 3) for a world sole path with the body held at ``pose``."""
    q = leg_ik(leg, pose.to_body(soles_world))
    q[:, 0] = np.clip(q[:, 0], -leg.shoulder_limit, leg.shoulder_limit)
    q[:, 1] = np.clip(q[:, 1], leg.radial_min, leg.radial_max)
    q[:, 2] = np.clip(q[:, 2], leg.vertical_min, leg.vertical_max)
    return q[:, None, :]


def seat_feet(walker: "Walker", legs: Sequence[int], params: GaitParams = DEFAULT_PARAMS) -> list[int]:
    """Lower each of ``legs`` whose foot has no contact onto the ground; the legs seated.

    Every plan (support polygons, body moves) counts the stance feet as planted where
    forward kinematics puts them.  But with position control the load among six rigid
    legs is indeterminate: a small body tilt (a leg's swing, a body move) lifts a far
    foot a few centimetres off the ground, the body then stands on three or four feet,
    and lifting the next leg can tip it (the body pitches, the swinging foot meets the
    ground, the walker falls).  So a foot without contact is lowered vertically, guarded,
    at touch-down speed, by at most ``seat_depth`` below where it is, and preloaded by
    ``seat_preload`` on contact; the other legs hold.  Feet with contact are left alone,
    so on a well-seated stance this costs one contact query per leg.
    """
    seated: list[int] = []
    dt = walker.cfg.dt
    for k in legs:
        if walker.leg_contact(k) is not None:
            continue
        leg = walker.legs[k]
        pose = walker.body_pose()
        here = walker.soles_world()[k]
        bottom = here - np.array([0.0, 0.0, params.seat_depth])
        down = _dense(np.array([here, bottom]), params.touchdown_speed, dt)
        res = walker.follow([k], _leg_path(leg, pose, down), guard=[k])
        if res.fell or res.contact is None:
            continue
        q = walker.joint_positions()[k].copy()
        pre = np.linspace(q, q + np.array([0.0, 0.0, params.seat_preload]), 6)[:, None, :]
        walker.follow([k], pre, settle=4)
        seated.append(k)
    return seated


def lift_leg(walker: "Walker", k: int, height: float, params: GaitParams = DEFAULT_PARAMS) -> SwingOutcome:
    """Raise leg ``k``'s foot vertically by ``height`` (not guarded: it leaves the ground),
    after :func:`seat_feet` of the other legs (lifting a leg must not leave the body on
    fewer feet than its support polygon counts)."""
    leg = walker.legs[k]
    seat_feet(walker, [j for j in range(len(walker.legs)) if j != k], params)
    pose = walker.body_pose()
    sole = walker.soles_world()[k]
    top = sole + np.array([0.0, 0.0, height])
    path = _dense(np.array([sole, top]), params.lift_speed, walker.cfg.dt)
    res = walker.follow([k], _leg_path(leg, pose, path), settle=4)
    new = walker.soles_world()[k]
    return SwingOutcome(not res.fell, "fall" if res.fell else "ok", new, steps=res.steps)


def execute_swing(walker: "Walker", k: int, plan: SwingPlan, target: Footfall,
                  params: GaitParams = DEFAULT_PARAMS) -> SwingOutcome:
    """Transfer leg ``k`` along ``plan`` and lower it onto ``target`` with the guarded-move
    reflex (see the module docstring).  The foot must already be lifted off the ground."""
    leg = walker.legs[k]
    pose = walker.body_pose()
    dt = walker.cfg.dt
    steps = 0
    path = _dense(plan.xyz, params.swing_speed, dt)
    res = walker.follow([k], _leg_path(leg, pose, path), guard=[k])
    steps += res.steps
    if res.fell:
        return SwingOutcome(False, "fall", walker.soles_world()[k], steps=steps)
    if res.contact is not None:
        return SwingOutcome(False, "guarded_stop", walker.soles_world()[k], res.contact.point, steps)
    # Touch-down: lower slowly until contact, expected near target.z.
    here = walker.soles_world()[k]
    bottom = np.array([target.x, target.y, target.z - params.touchdown_depth])
    down = _dense(np.array([here, bottom]), params.touchdown_speed, dt)
    res = walker.follow([k], _leg_path(leg, pose, down), guard=[k])
    steps += res.steps
    if res.fell:
        return SwingOutcome(False, "fall", walker.soles_world()[k], steps=steps)
    if res.contact is None:
        return SwingOutcome(False, "no_ground", walker.soles_world()[k], steps=steps)
    sole = walker.soles_world()[k]
    if sole[2] > target.z + params.touchdown_tolerance:
        return SwingOutcome(False, "early_contact", sole, res.contact.point, steps)
    # Preload: press a few millimetres, then hold.
    q = walker.joint_positions()[k].copy()
    pre = np.linspace(q, q + np.array([0.0, 0.0, params.preload]), 8)[:, None, :]
    res = walker.follow([k], pre, settle=8)
    steps += res.steps
    if res.fell:
        return SwingOutcome(False, "fall", walker.soles_world()[k], steps=steps)
    return SwingOutcome(True, "ok", walker.soles_world()[k], res.contact.point if res.contact else None, steps)
