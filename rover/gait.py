"""The deliberate step cycle of the walker: scan -> fuse -> footfall -> swing -> body move.

Each stage is a pure function or a small class so that a tca module can wrap it as one
message handler:

* :class:`Perception` -- ``scan`` (laser), ``fuse`` (elevation map), ``survey`` and
  ``look_at`` (point the scanner head at a place it has not seen);
* :func:`choose_leg` -- the stance leg whose reach limits the body's advance most
  (one leg at a time: a free gait that is always statically stable);
* :func:`choose_footfall` -- best map cell in reach whose straight swing path stays in
  reach (:mod:`rover.footfall`);
* :func:`swing_profile` + :func:`plan_leg_swing` -- terrain profile under the swing path
  and the clearance QP (:mod:`rover.clearance`);
* :func:`execute_swing` -- lift, transfer and lower the leg in pybullet with the
  **guarded-move reflex**: any contact before touch-down, or a touch-down well above the
  map's height, stops the leg and is reported as a failure (no ground where the map said
  there was ground is one too);
* :func:`plan_body` + :func:`execute_body_move` -- the stability LP
  (:mod:`rover.stability`) and a quasi-static body translation with all feet planted.

:class:`Gait` strings them together; a guarded-move failure marks the contact as a
hazard (kept clear of by later footfalls and swings) and leads to a new footfall from
where the foot stopped; if no new footfall works the foot goes back where it was.

Leg choice is a free gait, one leg at a time: the leg whose planted foot limits the
body's advance most swings first, unless its best foothold would not let the body
advance (then the scanner looks at its region, and other legs are tried).  Every body
move keeps the centre of mass ``margin_lift`` inside the polygon of every five-foot
subset, so whichever leg lifts next the walker stays statically stable.  After a few
steps without progress the footfall limits are relaxed until the body moves again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from rover.clearance import SwingPlan, path_stations, plan_swing
from rover.footfall import Footfall, FootfallParams, LegReach, score_cells
from rover.kinematics import (
    BodyPose,
    LegGeometry,
    joint_limits_ok,
    leg_ik,
    neutral_foot_body,
    rotation_rpy,
)
from rover.stability import ReachLimits, _reach_rows, plan_body_move, stability_margin

if TYPE_CHECKING:  # pragma: no cover
    from rover.elevation import ElevationMap
    from rover.laser import LaserScanner, Scan
    from rover.walker import Walker

__all__ = [
    "GaitParams",
    "Hazard",
    "Perception",
    "SwingOutcome",
    "BodyOutcome",
    "StepReport",
    "advance_limit",
    "choose_leg",
    "nominal_foothold",
    "choose_footfall",
    "swing_profile",
    "plan_leg_swing",
    "execute_swing",
    "lift_leg",
    "body_pitch_target",
    "body_height_target",
    "plan_body",
    "execute_body_move",
    "Gait",
]


@dataclass(frozen=True)
class GaitParams:
    """Parameters of the step cycle (metres, seconds, radians)."""

    body_height: float = 0.62
    #: Body bottom must stay this far above the highest terrain under it.
    body_clearance: float = 0.2
    #: Nominal foothold: this far ahead (body x) of the neutral stance.
    step_forward: float = 0.3
    swing_clearance: float = 0.06
    swing_samples: int = 20
    #: Unguarded vertical lift-off before the guarded transfer.
    lift: float = 0.03
    #: Height above the expected ground at the end of the transfer.
    hover: float = 0.04
    swing_speed: float = 1.5
    lift_speed: float = 0.8
    touchdown_speed: float = 0.3
    #: How far below the expected height the foot searches for ground.
    touchdown_depth: float = 0.08
    #: A touch-down higher than expected by more than this is an unexpected contact.
    touchdown_tolerance: float = 0.045
    preload: float = 0.006
    body_speed: float = 0.5
    body_vz: float = 0.2
    max_body_step: float = 0.16
    max_body_dz: float = 0.1
    #: The body pitches by this fraction of the ground's inclination, up to max_pitch.
    pitch_gain: float = 0.6
    max_pitch: float = float(np.radians(10.0))
    max_pitch_step: float = float(np.radians(3.0))
    margin_all: float = 0.12
    margin_lift: float = 0.08
    max_retries: int = 4
    #: A new foothold must let the body advance at least this much further (else another
    #: leg is tried first).
    min_gain: float = 0.05
    yaw_gain: float = 0.5
    max_yaw_step: float = float(np.radians(3.0))
    #: Unknown cells under a swing path count as this much above the known ground.
    unknown_height: float = 0.12
    hazard_radius: float = 0.12
    #: Footfalls keep this far from a guarded-move contact (its obstacle's size is unknown).
    hazard_avoid_radius: float = 0.3
    #: An obstacle met by a guarded move is assumed this much taller than the contact.
    hazard_height: float = 0.1
    scanner_mount: tuple[float, float, float] = (0.6, 0.0, 0.4)
    scanner_tilt_deg: float = 35.0
    survey_tilt_deg: float = 50.0
    footfall: FootfallParams = field(default_factory=FootfallParams)
    #: After ``stall_steps`` steps each advancing the body less than ``stall_dx``, footfalls
    #: are chosen with these looser limits until the body moves again.
    stall_steps: int = 4
    stall_dx: float = 0.01
    #: Side-step (m) to walk round a blockage, kept for sidestep_length of progress.
    sidestep: float = 0.3
    sidestep_length: float = 1.0
    relaxed_footfall: FootfallParams = field(default_factory=lambda: FootfallParams(
        max_slope=float(np.radians(33.0)), max_roughness=0.035, max_step=0.08, edge_step=0.08,
        min_edge_distance=0.1, avoid_radius=0.18))
    reach: ReachLimits = field(default_factory=ReachLimits)


@dataclass(frozen=True)
class Hazard:
    """A place where a guarded move met something the map did not show."""

    x: float
    y: float
    z: float


# ----------------------------------------------------------------------------- perception
class Perception:
    """The laser scanner on its pan/tilt head and the elevation map it feeds."""

    def __init__(self, scanner: "LaserScanner", emap: "ElevationMap", params: GaitParams = GaitParams()) -> None:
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

    def look_at(self, pose: BodyPose, xy: Sequence[float]) -> dict[str, np.ndarray]:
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


# ----------------------------------------------------------------------------- legs
def advance_limit(leg: LegGeometry, foot_xy: np.ndarray, pose: BodyPose, limits: ReachLimits,
                  direction: tuple[float, float] = (1.0, 0.0)) -> float:
    """How far the body can translate along ``direction`` before ``leg``'s planted foot
    leaves its reach (metres; may be negative if it already has)."""
    G, h = _reach_rows(leg, np.asarray(foot_xy, float)[:2], pose.position[:2], pose.yaw, limits)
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
    params: GaitParams = GaitParams(),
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


def nominal_foothold(leg: LegGeometry, pose: BodyPose, params: GaitParams = GaitParams(),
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
    params: GaitParams = GaitParams(),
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


def swing_profile(
    layers: dict[str, np.ndarray],
    emap: "ElevationMap",
    start: np.ndarray,
    end: np.ndarray,
    samples: int,
    foot_radius: float,
    hazards: Sequence[Hazard] = (),
    params: GaitParams = GaitParams(),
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
    params: GaitParams = GaitParams(),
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


# ----------------------------------------------------------------------------- execution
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


def lift_leg(walker: "Walker", k: int, height: float, params: GaitParams = GaitParams()) -> SwingOutcome:
    """Raise leg ``k``'s foot vertically by ``height`` (not guarded: it leaves the ground)."""
    leg = walker.legs[k]
    pose = walker.body_pose()
    sole = walker.soles_world()[k]
    top = sole + np.array([0.0, 0.0, height])
    path = _dense(np.array([sole, top]), params.lift_speed, walker.cfg.dt)
    res = walker.follow([k], _leg_path(leg, pose, path), settle=4)
    new = walker.soles_world()[k]
    return SwingOutcome(not res.fell, "fall" if res.fell else "ok", new, steps=res.steps)


def execute_swing(walker: "Walker", k: int, plan: SwingPlan, target: Footfall,
                  params: GaitParams = GaitParams()) -> SwingOutcome:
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


@dataclass
class BodyOutcome:
    """Result of :func:`execute_body_move`."""

    ok: bool
    reason: str
    pose: BodyPose
    steps: int = 0


def body_pitch_target(soles: np.ndarray, yaw: float, params: GaitParams = GaitParams()) -> float:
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
    params: GaitParams = GaitParams(),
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
    params: GaitParams = GaitParams(),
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


def _stance_joints(legs: Sequence[LegGeometry], pose: BodyPose, soles: np.ndarray) -> np.ndarray:
    """Joints of every leg holding its sole at ``soles`` with the body at ``pose``."""
    return np.array([leg_ik(leg, pose.to_body(soles[k])) for k, leg in enumerate(legs)])


def _within_limits(legs: Sequence[LegGeometry], q: np.ndarray) -> bool:
    return all(bool(joint_limits_ok(leg, q[k], tol=1e-3)) for k, leg in enumerate(legs))


def execute_body_move(walker: "Walker", target: BodyPose, params: GaitParams = GaitParams()) -> BodyOutcome:
    """Move the body to ``target`` with every foot planted (quasi-static: the stance legs'
    joints follow inverse kinematics of the interpolated body pose)."""
    start = walker.body_pose()
    soles = walker.soles_world()
    dt = walker.cfg.dt
    # Shorten the move if the target would take a stance leg past a joint limit.
    a0 = np.array([start.x, start.y, start.z, start.roll, start.pitch, start.yaw])
    a1 = np.array([target.x, target.y, target.z, target.roll, target.pitch, target.yaw])
    for frac in (1.0, 0.75, 0.5, 0.25, 0.0):
        cand = BodyPose(*(a0 + frac * (a1 - a0)))
        if _within_limits(walker.legs, _stance_joints(walker.legs, cand, soles)):
            target = cand
            break
    else:
        return BodyOutcome(True, "blocked", start, 0)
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


# ----------------------------------------------------------------------------- the cycle
@dataclass
class StepReport:
    """What one step of the cycle did."""

    leg: int
    ok: bool
    reason: str
    footfall: Footfall | None
    attempts: int
    guarded_stops: int
    body_dx: float
    pose: BodyPose
    fell: bool = False
    plan_ms: float = 0.0
    sim_steps: int = 0
    min_clearance: float = float("nan")
    margin: float = float("nan")


class Gait:
    """The deliberate one-leg-at-a-time step cycle on a :class:`~rover.walker.Walker`.

    ``step()`` runs one cycle: scan, fuse, choose a leg and its footfall, swing it with the
    guarded move (re-choosing the footfall after a guarded stop), then move the body.
    """

    def __init__(self, walker: "Walker", perception: Perception, params: GaitParams = GaitParams(),
                 y_ref: float | None = 0.0) -> None:
        self.walker = walker
        self.perception = perception
        self.params = params
        self.y_ref = y_ref
        self.hazards: list[Hazard] = []
        self.footfalls: list[Footfall] = []
        self.path_xy: list[tuple[float, float]] = []
        self.plan_ms: list[float] = []
        self.guarded_stops = 0
        self.collisions = 0
        self.fell = False
        self.steps = 0
        self.failed_legs: set[int] = set()
        #: Consecutive steps without progress (relaxed footfall limits from stall_steps on).
        self.stalled = 0
        #: Side-step goal (y_ref, until_x) while walking round a blockage, or None.
        self.sidestep: tuple[float, float] | None = None
        self._sidestep_tries = 0
        pose = walker.body_pose()
        self.path_xy.append((pose.x, pose.y))
        self.layers = perception.survey(pose)
        #: Hook called as ``before_swing(gait, leg, footfall)`` (tests put obstacles there).
        self.before_swing: Callable[["Gait", int, Footfall], None] | None = None

    def _update_sidestep(self, pose: BodyPose, bottleneck: int) -> None:
        """Walk round a blockage: after ``2 * stall_steps`` steps without progress, steer
        the body ``sidestep`` sideways towards the blocked leg's side (which lets that leg
        reach past the obstacle), the other way on the next try; forget the side-step once
        the body has passed the place by ``sidestep_length``."""
        prm = self.params
        if self.sidestep is not None and pose.x >= self.sidestep[1]:
            self.sidestep = None
            self._sidestep_tries = 0
        if self.stalled >= 2 * prm.stall_steps:
            hip_y = self.walker.legs[bottleneck].hip[1]
            side = -1.0 if hip_y < 0 else 1.0
            if self._sidestep_tries % 2 == 1:
                side = -side
            base = self.y_ref if self.y_ref is not None else pose.y
            self.sidestep = (base + side * prm.sidestep, pose.x + prm.sidestep_length)
            self._sidestep_tries += 1
            self.stalled = prm.stall_steps  # stay relaxed; give the new side a few steps

    def _gain(self, k: int, ff: Footfall, pose: BodyPose, soles: np.ndarray) -> float:
        """How much further the body could advance with leg k at ``ff`` instead of where it is."""
        leg = self.walker.legs[k]
        return (advance_limit(leg, np.array([ff.x, ff.y]), pose, self.params.reach)
                - advance_limit(leg, soles[k], pose, self.params.reach))

    def _params_now(self) -> GaitParams:
        """The gait parameters in force: relaxed footfall limits after a stall."""
        if self.stalled >= self.params.stall_steps:
            return replace(self.params, footfall=self.params.relaxed_footfall)
        return self.params

    def _avoid(self, k: int, soles: np.ndarray) -> list[tuple[float, float]]:
        pts = [(float(soles[j, 0]), float(soles[j, 1])) for j in range(len(self.walker.legs)) if j != k]
        return pts + [(h.x, h.y, self.params.hazard_avoid_radius) for h in self.hazards]

    def _find_footfall(self, k: int, pose: BodyPose, sole: np.ndarray, soles: np.ndarray) -> tuple[Footfall | None, float]:
        """Footfall for leg k, looking at the region if it is unmapped; (footfall, ms)."""
        leg = self.walker.legs[k]
        ms = 0.0
        for forward in (self.params.step_forward, 0.5 * self.params.step_forward, 0.0):
            for look in (False, True):
                if look:
                    self.layers = self.perception.look_at(pose, nominal_foothold(leg, pose, self.params, forward))
                t0 = time.perf_counter()
                ff = choose_footfall(self.layers, self.perception.map, leg, pose, sole,
                                     self._avoid(k, soles), self._params_now(), forward)
                ms += (time.perf_counter() - t0) * 1e3
                if ff is not None:
                    return ff, ms
        return None, ms

    def step(self) -> StepReport:
        """One cycle of the deliberate gait (see the class docstring)."""
        w = self.walker
        prm = self.params
        t_plan = 0.0
        sim0 = w.sim_steps
        pose = w.body_pose()
        self.layers = self.perception.scan_and_fuse(pose)
        soles = w.soles_world()
        order = choose_leg(w.legs, soles, pose, w.com_xy(), prm, exclude=())
        self._update_sidestep(pose, order[0] if order else 0)
        # A leg that just failed to find any foothold goes last.
        order = [k for k in order if k not in self.failed_legs] + [k for k in order if k in self.failed_legs]
        x_before = pose.x
        # The first leg whose new foothold lets the body advance further; if none does,
        # the best of the rest (so a leg blocking another's way can move first).
        choice: tuple[int, Footfall] | None = None
        fallback: tuple[float, int, Footfall] | None = None
        for rank, k in enumerate(order):
            leg = w.legs[k]
            ff, ms = self._find_footfall(k, pose, soles[k], soles)
            t_plan += ms
            if ff is None:
                self.failed_legs.add(k)
                continue
            self.failed_legs.discard(k)
            gain = self._gain(k, ff, pose, soles)
            if gain < prm.min_gain and rank == 0:
                # The bottleneck leg cannot get ahead: look at its region (behind a rock the
                # map may have only a shadow) and try again.
                self.layers = self.perception.look_at(pose, nominal_foothold(leg, pose, prm))
                t0 = time.perf_counter()
                ff2 = choose_footfall(self.layers, self.perception.map, leg, pose, soles[k],
                                      self._avoid(k, soles), self._params_now())
                t_plan += (time.perf_counter() - t0) * 1e3
                if ff2 is not None and self._gain(k, ff2, pose, soles) > gain:
                    ff, gain = ff2, self._gain(k, ff2, pose, soles)
            if gain >= prm.min_gain:
                choice = (k, ff)
                break
            if fallback is None or gain > fallback[0]:
                fallback = (gain, k, ff)
        if choice is None and fallback is not None:
            choice = (fallback[1], fallback[2])
        for k, ff in [choice] if choice is not None else []:
            leg = w.legs[k]
            t0 = time.perf_counter()
            self._secure_support(k)
            t_plan += (time.perf_counter() - t0) * 1e3
            soles = w.soles_world()
            sole0 = soles[k].copy()
            moved = w.body_pose()
            if np.hypot(moved.x - pose.x, moved.y - pose.y) > 0.01:
                ff2, ms = self._find_footfall(k, moved, sole0, soles)
                t_plan += ms
                if ff2 is not None:
                    ff = ff2
            report = self._swing_leg(k, leg, ff, sole0, soles)
            t_plan += report.plan_ms
            if report.reason == "stuck_in_air":
                report.plan_ms = t_plan
                report.sim_steps = w.sim_steps - sim0
                return report
            if report.fell:
                self.fell = True
                report.sim_steps = w.sim_steps - sim0
                return report
            # Body move (after success, or after putting the foot back).
            pose = w.body_pose()
            t0 = time.perf_counter()
            y_ref = self.sidestep[0] if self.sidestep is not None else self.y_ref
            planned = plan_body(w, self.layers, self.perception.map, prm, y_ref)
            t_plan += (time.perf_counter() - t0) * 1e3
            if planned is not None:
                target, margin, _ = planned
                bo = execute_body_move(w, target, prm)
                report.margin = margin
                if not bo.ok:
                    self.fell = True
                    report.fell = True
                    report.ok = False
                    report.reason = "fall"
            pose = w.body_pose()
            if w.body_touching():
                self.collisions += 1
            self.path_xy.append((pose.x, pose.y))
            report.body_dx = pose.x - x_before
            self.stalled = self.stalled + 1 if report.body_dx < prm.stall_dx else 0
            report.pose = pose
            report.plan_ms = t_plan
            report.sim_steps = w.sim_steps - sim0
            self.plan_ms.append(t_plan)
            self.steps += 1
            return report
        return StepReport(-1, False, "stuck", None, 0, 0, 0.0, w.body_pose(), plan_ms=t_plan,
                          sim_steps=w.sim_steps - sim0)

    def _secure_support(self, k: int) -> float:
        """Before lifting leg k: if the other feet's support margin is below
        ``margin_lift``, shift the body (LP) to restore it.  Returns the margin."""
        w = self.walker
        prm = self.params
        soles = w.soles_world()
        others = [j for j in range(len(w.legs)) if j != k]
        margin = stability_margin(soles[others, :2], w.com_xy())
        if margin >= prm.margin_lift:
            return margin
        pose = w.body_pose()
        stance = {j: soles[j] for j in range(len(w.legs))}
        mv = plan_body_move(pose.position[:2], pose.yaw, w.com_xy(), stance, w.legs,
                            [(others, prm.margin_lift)], max_step=prm.max_body_step,
                            y_ref=None, limits=prm.reach)
        if mv is None:
            return margin
        execute_body_move(w, pose.moved(dx=mv.dx, dy=mv.dy), prm)
        return stability_margin(w.soles_world()[others, :2], w.com_xy())

    def _swing_leg(self, k: int, leg: LegGeometry, ff: Footfall, sole0: np.ndarray,
                   soles: np.ndarray) -> StepReport:
        """Lift leg k, swing it to ``ff`` (re-choosing after guarded stops), or put it back."""
        w = self.walker
        prm = self.params
        t_plan = 0.0
        stops = 0
        attempts = 0
        min_clear = float("nan")
        lifted = lift_leg(w, k, prm.lift, prm)
        if not lifted.ok:
            return StepReport(k, False, "fall", ff, 0, 0, 0.0, w.body_pose(), fell=True)
        target: Footfall | None = ff
        put_back = False
        while True:
            attempts += 1
            pose = w.body_pose()
            here = w.soles_world()[k]
            if target is None:
                # Nothing better: return to the lift-off spot, which held before.
                target = Footfall(k, float(sole0[0]), float(sole0[1]), float(sole0[2]), 0.0, {"put_back": 1.0})
                put_back = True
            if self.before_swing is not None:
                self.before_swing(self, k, target)
            t0 = time.perf_counter()
            plan = plan_leg_swing(self.layers, self.perception.map, leg, here, target, self.hazards, prm)
            t_plan += (time.perf_counter() - t0) * 1e3
            min_clear = plan.min_clearance
            out = execute_swing(w, k, plan, target, prm)
            if out.reason == "fall":
                return StepReport(k, False, "fall", target, attempts, stops, 0.0, w.body_pose(),
                                  fell=True, plan_ms=t_plan)
            if out.ok:
                if not put_back:
                    self.footfalls.append(target)
                return StepReport(k, not put_back, "ok" if not put_back else "put_back", target,
                                  attempts, stops, 0.0, w.body_pose(), plan_ms=t_plan,
                                  min_clearance=min_clear)
            # Guarded-move failure: remember where, back off upwards, choose again.
            stops += 1
            self.guarded_stops += 1
            cp = out.contact if out.contact is not None else (float(target.x), float(target.y), float(target.z))
            self.hazards.append(Hazard(float(cp[0]), float(cp[1]),
                                       float(max(cp[2], out.sole[2]) + prm.hazard_height)))
            if out.reason == "no_ground":
                self.hazards.append(Hazard(target.x, target.y, target.z))
            lift_leg(w, k, 0.06, prm)
            if attempts > prm.max_retries or put_back:
                if put_back:
                    return StepReport(k, False, "stuck_in_air", target, attempts, stops, 0.0,
                                      w.body_pose(), plan_ms=t_plan)
                target = None
                continue
            pose = w.body_pose()
            t0 = time.perf_counter()
            target = choose_footfall(self.layers, self.perception.map, leg, pose, w.soles_world()[k],
                                     self._avoid(k, w.soles_world()), self._params_now())
            t_plan += (time.perf_counter() - t0) * 1e3
