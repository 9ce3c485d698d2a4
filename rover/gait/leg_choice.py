"""Leg choice and footfall selection: which leg swings next, and where it lands.

* :func:`choose_leg` -- the stance legs in swing order: the one whose reach limits the
  body's advance most first (one leg at a time: a free gait that is always statically
  stable), legs whose lifting would leave too little support margin last;
* :func:`choose_footfall` -- the best map cell in reach (:mod:`rover.footfall`) whose
  straight swing path also stays in reach.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from tca.rover.clearance import path_stations
from tca.rover.footfall import Footfall, LegReach, score_cells
from tca.rover.gait.params import DEFAULT_PARAMS, GaitParams
from tca.rover.kinematics import BodyPose, LegGeometry, joint_limits_ok, leg_ik, neutral_foot_body
from tca.rover.stability import ReachLimits, reach_rows, stability_margin

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.elevation import ElevationMap

__all__ = ["advance_limit", "choose_leg", "nominal_foothold", "choose_footfall"]


def advance_limit(leg: LegGeometry, foot_xy: np.ndarray, pose: BodyPose, limits: ReachLimits,
                  direction: tuple[float, float] = (1.0, 0.0)) -> float:
    """How far the body can translate along ``direction`` before ``leg``'s planted foot
    leaves its reach (metres; may be negative if it already has)."""
    G, h = reach_rows(leg, np.asarray(foot_xy, float)[:2], pose.position[:2], pose.yaw, limits)
    g = G @ np.asarray(direction, dtype=float)
    pos = g > 1e-9
    if not np.any(pos):
        return float("inf")
    return float(np.min(h[pos] / g[pos]))


def choose_leg(
    legs: Sequence[LegGeometry],
    soles: np.ndarray,
    pose: BodyPose,
    com_xy: np.ndarray,
    params: GaitParams = DEFAULT_PARAMS,
    exclude: Sequence[int] = (),
) -> list[int]:
    """Legs in the order they should swing: the one whose reach limits the advance most
    first; legs whose lifting would leave the centre of mass closer than
    ``margin_lift`` to the support polygon's edge go last."""
    limits = [advance_limit(leg, soles[k], pose, params.reach) for k, leg in enumerate(legs)]
    order = []
    for k in range(len(legs)):
        if k in exclude:
            continue
        others = [j for j in range(len(legs)) if j != k]
        m = stability_margin(soles[others, :2], com_xy)
        order.append((m < params.margin_lift, limits[k], k))
    order.sort()
    return [k for _, _, k in order]


def nominal_foothold(leg: LegGeometry, pose: BodyPose, params: GaitParams = DEFAULT_PARAMS,
                     forward: float | None = None) -> np.ndarray:
    """World x-y of the leg's nominal foothold: its neutral stance moved ``forward``."""
    f = params.step_forward if forward is None else forward
    b = neutral_foot_body(leg, params.body_height) + np.array([f, 0.0, 0.0])
    return pose.to_world(b)[:2]


def _path_in_reach(leg: LegGeometry, pose: BodyPose, start: np.ndarray, end: np.ndarray, n: int = 12) -> bool:
    """Whether the straight horizontal path between two soles stays within the joint limits."""
    xy = path_stations(start, end, n)
    pts = np.column_stack([xy, np.full(n, 0.5 * (start[2] + end[2]))])
    q = leg_ik(leg, pose.to_body(pts))
    q[:, 2] = 0.5 * (leg.vertical_min + leg.vertical_max)  # heights are checked separately
    return bool(np.all(joint_limits_ok(leg, q)))


def choose_footfall(
    layers: dict[str, np.ndarray],
    emap: "ElevationMap",
    leg: LegGeometry,
    pose: BodyPose,
    sole_now: np.ndarray,
    avoid_xy: Sequence[Sequence[float]],
    params: GaitParams = DEFAULT_PARAMS,
    forward: float | None = None,
    max_checked: int = 40,
) -> Footfall | None:
    """Best foothold for ``leg`` in reach of the body at ``pose`` whose straight swing path
    from ``sole_now`` also stays in reach; None if there is none."""
    nominal = nominal_foothold(leg, pose, params, forward)
    reach = LegReach.of_leg(leg, pose)
    cs = score_cells(layers, emap, nominal, reach, params.footfall, avoid_xy)
    if cs is None:
        return None
    flat = cs.score.ravel()
    finite = np.flatnonzero(np.isfinite(flat))
    if finite.size == 0:
        return None
    order = finite[np.argsort(-flat[finite], kind="stable")][:max_checked]
    counts = cs.counts()
    for k in order:
        end = np.array([cs.x.flat[k], cs.y.flat[k], cs.z.flat[k]])
        if not _path_in_reach(leg, pose, np.asarray(sole_now, float), end):
            continue
        q_end = leg_ik(leg, pose.to_body(end))
        if not (leg.vertical_min + 0.04 <= q_end[2] <= leg.vertical_max - 0.04 - params.touchdown_depth):
            continue
        reasons = {name: float(v.flat[k]) for name, v in cs.terms.items()}
        reasons.update({f"refused_{n}": float(c) for n, c in counts.items() if n != "ok"})
        reasons["candidates"] = float(counts["ok"])
        return Footfall(leg=leg.index, x=float(end[0]), y=float(end[1]), z=float(end[2]),
                        score=float(flat[k]), reasons=reasons)
    return None
