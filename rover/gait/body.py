"""Body motion: where the body goes next (the stability LP) and the move with all feet planted.

* :func:`plan_body` -- the next body target: the stability LP (:mod:`rover.stability`)
  keeps the centre of mass inside every support polygon, the body pitches with the
  ground (:func:`body_pitch_target`) at a height that clears it (:func:`body_height_target`);
* :func:`plan_support_shift` -- the small shift that restores the support margin before
  a leg lifts;
* :func:`clip_body_target` -- the part of a move the stance legs' joint limits allow;
* :func:`execute_body_move` -- a quasi-static body move in pybullet with every foot planted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from tca.rover.gait.params import DEFAULT_PARAMS, GaitParams
from tca.rover.gait.swing import seat_feet
from tca.rover.kinematics import BodyPose, LegGeometry, joint_limits_ok, leg_ik, rotation_rpy
from tca.rover.stability import BodyMove, plan_body_move, stability_margin

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.elevation import ElevationMap
    from tca.rover.walker import Walker

__all__ = [
    "BodyOutcome",
    "body_pitch_target",
    "body_height_target",
    "plan_body",
    "plan_support_shift",
    "stance_joints",
    "within_limits",
    "clip_body_target",
    "execute_body_move",
]

#: The fractions of a body move tried, longest first, by :func:`clip_body_target`.
CLIP_FRACTIONS: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)


@dataclass
class BodyOutcome:
    """Result of :func:`execute_body_move`."""

    ok: bool
    reason: str
    pose: BodyPose
    steps: int = 0


def body_pitch_target(soles: np.ndarray, yaw: float, params: GaitParams = DEFAULT_PARAMS) -> float:
    """Body pitch that follows the ground's inclination along the heading (a fraction
    ``pitch_gain`` of it, at most ``max_pitch``), from a plane fitted to the feet.

    Positive pitch is nose down (pybullet's convention), so an uphill gives a negative pitch.
    """
    if soles.shape[0] < 3:
        return 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    u = c * soles[:, 0] + s * soles[:, 1]
    v = -s * soles[:, 0] + c * soles[:, 1]
    A = np.column_stack([np.ones_like(u), u - u.mean(), v - v.mean()])
    coef, *_ = np.linalg.lstsq(A, soles[:, 2], rcond=None)
    incline = float(np.arctan(coef[1]))
    return float(np.clip(-params.pitch_gain * incline, -params.max_pitch, params.max_pitch))


def body_height_target(
    layers: dict[str, np.ndarray],
    emap: "ElevationMap",
    pose_xy: np.ndarray,
    yaw: float,
    soles: np.ndarray,
    legs: Sequence[LegGeometry],
    body_size: tuple[float, float, float],
    params: GaitParams = DEFAULT_PARAMS,
    pitch: float = 0.0,
) -> tuple[float, float, float]:
    """(desired, lowest, highest) body height for the body at ``pose_xy`` with ``pitch``:
    nominal height over the feet, raised so the body's underside clears the highest mapped
    ground under it, within the vertical reach of every stance leg (exact IK)."""
    bx, by, bz = body_size
    R = rotation_rpy(0.0, pitch, yaw)
    u = np.linspace(-bx / 2 - 0.05, bx / 2 + 0.05, 9)
    v = np.linspace(-by / 2 - 0.05, by / 2 + 0.05, 5)
    U, V = np.meshgrid(u, v)
    under = np.column_stack([U.ravel(), V.ravel(), np.full(U.size, -bz / 2)]) @ R.T  # relative to centre
    X = pose_xy[0] + under[:, 0]
    Y = pose_xy[1] + under[:, 1]
    j, i = emap.cell_of(X, Y)
    ny, nx = emap.shape
    ok = (j >= 0) & (j < ny) & (i >= 0) & (i < nx)
    mh = layers["max_height"][np.clip(j, 0, ny - 1), np.clip(i, 0, nx - 1)]
    good = ok & np.isfinite(mh)
    mean_feet = float(np.mean(soles[:, 2]))
    if np.any(good):
        need = float(np.max(mh[good] - under[good, 2]))  # centre height putting the underside on the ground
    else:
        need = mean_feet + bz / 2
    desired = max(mean_feet + params.body_height, need + params.body_clearance)
    lo, hi = need + 0.08, np.inf
    # Vertical joint of each leg as a function of the centre height z (linear in z).
    z0 = mean_feet + params.body_height
    for k, leg in enumerate(legs):
        p0 = BodyPose(float(pose_xy[0]), float(pose_xy[1]), z0, 0.0, pitch, yaw)
        v0 = leg_ik(leg, p0.to_body(soles[k]))[2]
        dv = R[2, 2]  # d(vertical joint)/dz
        a = (leg.vertical_min + 0.05 - v0) / dv + z0
        b = (leg.vertical_max - 0.05 - v0) / dv + z0
        lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    return desired, lo, hi


def plan_body(
    walker: "Walker",
    layers: dict[str, np.ndarray],
    emap: "ElevationMap",
    params: GaitParams = DEFAULT_PARAMS,
    y_ref: float | None = 0.0,
) -> tuple[BodyPose, float, float] | None:
    """Target pose of the next body move, its stability margin and the LP's milliseconds.

    The LP keeps the centre of mass inside the support polygon of all feet (margin
    ``margin_all``) and of every five-foot subset (``margin_lift``), so any leg can lift
    next; None when no move satisfies the constraints.  The body pitches with the ground
    (:func:`body_pitch_target`) and its height comes from :func:`body_height_target`.
    """
    pose = walker.body_pose()
    soles = walker.soles_world()
    com = walker.com_xy()
    n = len(walker.legs)
    stance = {k: soles[k] for k in range(n)}
    polygons = [(list(range(n)), params.margin_all)]
    polygons += [([j for j in range(n) if j != k], params.margin_lift) for k in range(n)]
    mv = plan_body_move(pose.position[:2], pose.yaw, com, stance, walker.legs, polygons,
                        max_step=params.max_body_step, y_ref=y_ref, limits=params.reach)
    if mv is None:
        return None
    new_xy = pose.position[:2] + mv.delta
    dyaw = float(np.clip(-params.yaw_gain * pose.yaw, -params.max_yaw_step, params.max_yaw_step))
    yaw = pose.yaw + dyaw
    pitch = body_pitch_target(soles, yaw, params)
    pitch = float(np.clip(pitch, pose.pitch - params.max_pitch_step, pose.pitch + params.max_pitch_step))
    desired, lo, hi = body_height_target(layers, emap, new_xy, yaw, soles, walker.legs,
                                         walker.cfg.body_size, params, pitch)
    z = float(np.clip(desired, lo, hi)) if lo <= hi else float(pose.z)
    z = float(np.clip(z, pose.z - params.max_body_dz, pose.z + params.max_body_dz))
    target = BodyPose(float(new_xy[0]), float(new_xy[1]), z, 0.0, pitch, yaw)
    return target, mv.margin, mv.ms


def plan_support_shift(legs: Sequence[LegGeometry], pose: BodyPose, com_xy: np.ndarray, soles: np.ndarray,
                       k: int, params: GaitParams = DEFAULT_PARAMS) -> tuple[float, BodyMove | None]:
    """Before lifting leg ``k``: the other feet's support margin and, when it is below
    ``margin_lift``, the body shift (LP) that restores it (None if none is needed or found)."""
    others = [j for j in range(len(legs)) if j != k]
    margin = stability_margin(soles[others, :2], com_xy)
    if margin >= params.margin_lift:
        return margin, None
    stance = {j: soles[j] for j in range(len(legs))}
    mv = plan_body_move(pose.position[:2], pose.yaw, com_xy, stance, legs, [(others, params.margin_lift)],
                        max_step=params.max_body_step, y_ref=None, limits=params.reach)
    return margin, mv


def stance_joints(legs: Sequence[LegGeometry], pose: BodyPose, soles: np.ndarray) -> np.ndarray:
    """Joints of every leg holding its sole at ``soles`` with the body at ``pose``."""
    return np.array([leg_ik(leg, pose.to_body(soles[k])) for k, leg in enumerate(legs)])


def within_limits(legs: Sequence[LegGeometry], q: np.ndarray) -> bool:
    """Whether every leg's joints ``q[k]`` are within its limits (1 mm / 1 mrad tolerance)."""
    return all(bool(joint_limits_ok(leg, q[k], tol=1e-3)) for k, leg in enumerate(legs))


def clip_body_target(legs: Sequence[LegGeometry], start: BodyPose, target: BodyPose, soles: np.ndarray,
                     fractions: Sequence[float] = CLIP_FRACTIONS) -> BodyPose | None:
    """The longest of the ``fractions`` of the move ``start`` -> ``target`` that keeps every
    stance leg (soles planted at ``soles``) within its joint limits; None if none does."""
    a0 = np.array([start.x, start.y, start.z, start.roll, start.pitch, start.yaw])
    a1 = np.array([target.x, target.y, target.z, target.roll, target.pitch, target.yaw])
    for frac in fractions:
        cand = BodyPose(*(a0 + frac * (a1 - a0)))
        if within_limits(legs, stance_joints(legs, cand, soles)):
            return cand
    return None


def execute_body_move(walker: "Walker", target: BodyPose, params: GaitParams = DEFAULT_PARAMS) -> BodyOutcome:
    """Move the body to ``target`` with every foot planted (quasi-static: the stance legs'
    joints follow inverse kinematics of the interpolated body pose).  Feet that lost their
    contact are seated first (:func:`~rover.gait.swing.seat_feet`): a foot held in the air
    by the move would not carry the body the plan puts over it."""
    seat_feet(walker, range(len(walker.legs)), params)
    start = walker.body_pose()
    soles = walker.soles_world()
    dt = walker.cfg.dt
    # Shorten the move if the target would take a stance leg past a joint limit (at worst
    # to no move at all).
    clipped = clip_body_target(walker.legs, start, target, soles, CLIP_FRACTIONS + (0.0,))
    if clipped is None:
        return BodyOutcome(True, "blocked", start, 0)
    target = clipped
    a0 = np.array([start.x, start.y, start.z, start.roll, start.pitch, start.yaw])
    dist = float(np.hypot(target.x - start.x, target.y - start.y))
    n = int(max(dist / (params.body_speed * dt), abs(target.z - start.z) / (params.body_vz * dt), 12))
    t = np.linspace(0.0, 1.0, n + 1)[1:]
    path = np.empty((n, len(walker.legs), 3))
    a1 = np.array([target.x, target.y, target.z, target.roll, target.pitch, target.yaw])
    for r, tt in enumerate(t):
        s = tt * tt * (3.0 - 2.0 * tt)  # smooth start and stop
        v = a0 + s * (a1 - a0)
        pose = BodyPose(*v)
        for k, leg in enumerate(walker.legs):
            path[r, k] = leg_ik(leg, pose.to_body(soles[k]))
    res = walker.follow(range(len(walker.legs)), path, settle=10)
    pose = walker.body_pose()
    if res.fell:
        return BodyOutcome(False, "fall", pose, res.steps)
    return BodyOutcome(True, "ok", pose, res.steps)
