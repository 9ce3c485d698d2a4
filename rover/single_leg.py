"""The seed's single-leg rig: one orthogonal leg and the scanner on a carriage on a rail.

A fixed overhead rail runs along +x; the carriage rolls on it (a passive prismatic joint
with rail friction) and carries the scanner head and one Ambler-like leg (shoulder about
z, radial and vertical prismatic joints) pointing sideways (+y).  One cycle:

1. point the scanner at the region ahead of the leg and fuse the scan into the map;
2. choose a footfall in reach (:func:`rover.gait.choose_footfall`);
3. brake the carriage, lift the leg and swing it there along the clearance QP's path with
   the guarded-move reflex (:func:`rover.gait.execute_swing`), re-choosing after a stop;
4. release the brake and **pull the carriage**: with the foot planted (pressed down by a
   force-limited vertical joint so friction holds it) the shoulder and radial joints
   follow the inverse kinematics of a carriage further along the rail -- the reaction
   at the foot drives the carriage forward.

The rig quacks like :class:`rover.walker.Walker` for the gait's leg functions
(``legs``, ``body_pose``, ``soles_world``, ``joint_positions``, ``follow``, ``cfg.dt``).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence, cast

import numpy as np
import pybullet as p

from tca.rover.gait.params import DEFAULT_PARAMS
from tca.rover.gait import (GaitParams, Hazard, Perception, advance_limit, avoid_points, choose_footfall, execute_swing,
                         lift_leg, nominal_foothold, plan_leg_swing)
from tca.rover.kinematics import BodyPose, LegGeometry, leg_fk, leg_ik
from tca.rover.walker import Contact, FollowResult, load_terrain_mesh

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.elevation import ElevationMap
    from tca.rover.terrain import Terrain

__all__ = ["RigConfig", "RIG_LEG", "SingleLegRig", "RigCycle", "rig_cycle", "run_rig"]

#: The rig's leg: hip at the carriage frame's origin, arm pointing to +y.
RIG_LEG = LegGeometry(index=0, name="rig_leg", hip=(0.0, 0.0, 0.0), heading=float(np.pi / 2),
                      shoulder_limit=float(np.radians(45.0)))


@dataclass(frozen=True)
class RigConfig:
    """Geometry and control of the rig."""

    dt: float = 1.0 / 240.0
    #: Hip height above the start ground; the rail is 0.3 m above it.
    hip_height: float = 0.62
    carriage_mass: float = 40.0
    link_mass: float = 0.6
    #: Rail friction resisting the carriage (N).
    rail_friction: float = 30.0
    #: Brake force holding the carriage during swings (N).
    brake_force: float = 5000.0
    #: The vertical joint's force limit: how hard the planted foot presses down (N).
    press_force: float = 500.0
    joint_force: float = 4000.0
    position_gain: float = 0.3
    velocity_gain: float = 1.0
    foot_friction: float = 1.0
    contact_force: float = 1.0
    #: Pull stroke per cycle (m) at most.
    stroke: float = 0.45
    pull_speed: float = 0.3
    #: Press depth beyond contact when pulling (m).
    press: float = 0.01


def rig_urdf(leg: LegGeometry = RIG_LEG, cfg: RigConfig = RigConfig(), length: float = 40.0) -> str:
    """URDF of the rail (fixed base), the carriage on it and the leg."""
    li = 0.01
    lm = cfg.link_mass
    inertial = (f'<inertial><origin xyz="0 0 0"/><mass value="{lm}"/>'
                f'<inertia ixx="{li}" ixy="0" ixz="0" iyy="{li}" iyz="0" izz="{li}"/></inertial>')
    cm = cfg.carriage_mass
    return "\n".join([
        '<?xml version="1.0"?>',
        '<robot name="single_leg_rig">',
        f'  <link name="rail"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial><visual><origin xyz="{length / 2} 0 0.3"/><geometry><box size="{length} 0.1 0.1"/>'
        "</geometry></visual></link>",
        f'  <link name="carriage"><inertial><origin xyz="0 0 0"/><mass value="{cm}"/>'
        f'<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>'
        '<visual><origin xyz="0 0 0.15"/><geometry><box size="0.4 0.3 0.3"/></geometry></visual></link>',
        f'  <link name="{leg.name}_arm">{inertial}</link>',
        f'  <link name="{leg.name}_slider">{inertial}</link>',
        f'  <link name="{leg.name}_shank">{inertial}'
        f'<collision><geometry><sphere radius="{leg.foot_radius}"/></geometry></collision>'
        '<collision><origin xyz="0 0 0.27"/><geometry><cylinder radius="0.018" length="0.36"/></geometry></collision>'
        "</link>",
        '  <joint name="carriage" type="prismatic"><parent link="rail"/><child link="carriage"/>'
        f'<origin xyz="0 0 0"/><axis xyz="1 0 0"/><limit lower="-1" upper="{length}" effort="1e5" velocity="2"/></joint>',
        f'  <joint name="{leg.name}_shoulder" type="revolute"><parent link="carriage"/><child link="{leg.name}_arm"/>'
        f'<origin xyz="{leg.hip[0]} {leg.hip[1]} {leg.hip[2]}" rpy="0 0 {leg.heading}"/><axis xyz="0 0 1"/>'
        f'<limit lower="{-leg.shoulder_limit}" upper="{leg.shoulder_limit}" effort="{cfg.joint_force}" velocity="3"/></joint>',
        f'  <joint name="{leg.name}_radial" type="prismatic"><parent link="{leg.name}_arm"/><child link="{leg.name}_slider"/>'
        f'<origin xyz="0 0 0"/><axis xyz="1 0 0"/>'
        f'<limit lower="{leg.radial_min}" upper="{leg.radial_max}" effort="{cfg.joint_force}" velocity="2"/></joint>',
        f'  <joint name="{leg.name}_vertical" type="prismatic"><parent link="{leg.name}_slider"/><child link="{leg.name}_shank"/>'
        f'<origin xyz="0 0 0"/><axis xyz="0 0 -1"/>'
        f'<limit lower="{leg.vertical_min}" upper="{leg.vertical_max}" effort="{cfg.joint_force}" velocity="2"/></joint>',
        "</robot>",
    ])


class SingleLegRig:
    """The rig in pybullet (DIRECT); the carriage starts at ``start_x``."""

    def __init__(self, terrain: "Terrain", start_x: float = 1.0, config: RigConfig | None = None,
                 x_range: tuple[float, float] | None = None) -> None:
        self.cfg = config or RigConfig()
        self.terrain = terrain
        self.legs = (RIG_LEG,)
        c = self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.cfg.dt, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=30, physicsClientId=c)
        xmin, xmax, _, _ = terrain.extent
        xr = x_range or (xmin, xmax)
        self.terrain_ids = load_terrain_mesh(c, terrain, xr)
        self.obstacles: list[int] = []
        self.sim_steps = 0
        self.hip_z = float(terrain.height_at(start_x, 0.0)) + self.cfg.hip_height
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="rig_")
        with os.fdopen(fd, "w") as f:
            f.write(rig_urdf(RIG_LEG, self.cfg, length=xmax + 2.0))
        try:
            self.robot = p.loadURDF(path, [0.0, 0.0, self.hip_z], useFixedBase=True, physicsClientId=c)
        finally:
            os.unlink(path)
        n = p.getNumJoints(self.robot, physicsClientId=c)
        names = [p.getJointInfo(self.robot, k, physicsClientId=c)[1].decode() for k in range(n)]
        self.carriage_joint = names.index("carriage")
        self.joint_ids = np.array([[names.index(f"{RIG_LEG.name}_{j}") for j in ("shoulder", "radial", "vertical")]])
        self.foot_links = self.joint_ids[:, 2].copy()
        p.changeDynamics(self.robot, int(self.foot_links[0]), lateralFriction=self.cfg.foot_friction,
                         physicsClientId=c)
        for k in range(n):
            p.changeDynamics(self.robot, k, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             physicsClientId=c)
        p.resetJointState(self.robot, self.carriage_joint, start_x, physicsClientId=c)
        # Foot in its neutral stance, just above the ground.
        pose = self.body_pose()
        sole_b = leg_fk(RIG_LEG, np.array([0.0, RIG_LEG.radial_neutral, 0.3]))
        sole_w = pose.to_world(sole_b)
        sole_w[2] = float(terrain.height_at(sole_w[0], sole_w[1])) + 0.005
        q = leg_ik(RIG_LEG, pose.to_body(sole_w))
        for a in range(3):
            p.resetJointState(self.robot, int(self.joint_ids[0, a]), float(q[a]), physicsClientId=c)
        self.targets = q[None, :].copy()
        self.brake(True)
        self.command(self.targets)
        self.step(60)

    # ------------------------------------------------------------------ state
    def body_pose(self) -> BodyPose:
        """Pose of the carriage frame (the leg's hip), level, heading +x."""
        s = p.getLinkState(self.robot, self.carriage_joint, physicsClientId=self.client)
        x, y, z = s[4]
        return BodyPose(x, y, z)

    def carriage_x(self) -> float:
        """Carriage position along the rail (world x)."""
        return float(p.getJointState(self.robot, self.carriage_joint, physicsClientId=self.client)[0])

    def joint_positions(self) -> np.ndarray:
        """Leg joints ``(1, 3)``."""
        st = p.getJointStates(self.robot, self.joint_ids.ravel().tolist(), physicsClientId=self.client)
        return np.array([[s[0] for s in st]])

    def soles_world(self) -> np.ndarray:
        """World sole ``(1, 3)``."""
        return self.body_pose().to_world(leg_fk(RIG_LEG, self.joint_positions()[0]))[None, :]

    def leg_contact(self, leg: int = 0) -> Contact | None:
        """Contact of the foot/shank with the terrain or an obstacle."""
        pts = p.getContactPoints(bodyA=self.robot, linkIndexA=int(self.foot_links[0]), physicsClientId=self.client)
        pts = [cp for cp in pts if cp[2] != self.robot]
        force = sum(cp[9] for cp in pts)
        if not pts or force < self.cfg.contact_force:
            return None
        best = max(pts, key=lambda cp: cp[9])
        return Contact(0, float(force), tuple(best[5]), int(best[2]))

    def add_box(self, center: Sequence[float], half_extents: Sequence[float]) -> int:
        """A static box obstacle."""
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=self.client)
        bid = p.createMultiBody(0.0, col, basePosition=list(center), physicsClientId=self.client)
        self.obstacles.append(bid)
        return bid

    def close(self) -> None:
        """Disconnect."""
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    # ------------------------------------------------------------------ control
    def brake(self, on: bool) -> None:
        """Hold the carriage (brake) or let it roll against rail friction."""
        force = self.cfg.brake_force if on else self.cfg.rail_friction
        p.setJointMotorControl2(self.robot, self.carriage_joint, p.VELOCITY_CONTROL, targetVelocity=0.0,
                                force=force, physicsClientId=self.client)

    def command(self, q: np.ndarray, legs: Sequence[int] | None = None, vertical_force: float | None = None) -> None:
        """Position targets for the leg's joints."""
        q = np.asarray(q, dtype=float).reshape(-1, 3)[0]
        self.targets[0] = q
        vf = self.cfg.joint_force if vertical_force is None else vertical_force
        p.setJointMotorControlArray(
            self.robot, self.joint_ids[0].tolist(), p.POSITION_CONTROL, targetPositions=q.tolist(),
            forces=[self.cfg.joint_force, self.cfg.joint_force, vf],
            positionGains=[self.cfg.position_gain] * 3, velocityGains=[self.cfg.velocity_gain] * 3,
            physicsClientId=self.client)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` sim steps."""
        for _ in range(int(n)):
            p.stepSimulation(physicsClientId=self.client)
        self.sim_steps += int(n)

    def follow(self, legs: Sequence[int], path: np.ndarray, guard: Sequence[int] = (), settle: int = 0,
               vertical_force: float | None = None) -> FollowResult:
        """Play joint targets ``(T, 1, 3)``; stop at the first contact if guarded."""
        path = np.asarray(path, dtype=float)
        T = path.shape[0]
        for t in range(T + settle):
            if t < T:
                self.command(path[t], vertical_force=vertical_force)
            self.step(1)
            if guard and t < T:
                c = self.leg_contact(0)
                if c is not None:
                    self.command(self.joint_positions(), vertical_force=vertical_force)
                    return FollowResult(False, t + 1, t, contact=c)
        return FollowResult(True, T + settle, T - 1)

    def pull(self, stroke: float) -> float:
        """Pull the carriage ``stroke`` metres along +x with the foot planted; returns how
        far it actually moved."""
        cfg = self.cfg
        x0 = self.carriage_x()
        pose0 = self.body_pose()
        sole = self.soles_world()[0]
        planted = sole - np.array([0.0, 0.0, cfg.press])  # press into the ground (force-limited)
        n = max(int(abs(stroke) / (cfg.pull_speed * cfg.dt)), 10)
        path = np.empty((n, 1, 3))
        for r, t in enumerate(np.linspace(0.0, 1.0, n + 1)[1:]):
            s = t * t * (3.0 - 2.0 * t)
            path[r, 0] = leg_ik(RIG_LEG, pose0.moved(dx=s * stroke).to_body(planted))
        self.brake(False)
        self.follow([0], path, settle=30, vertical_force=cfg.press_force)
        self.brake(True)
        # Stop pressing: hold the foot where it is.
        self.command(self.joint_positions())
        self.step(5)
        return self.carriage_x() - x0


@dataclass
class RigCycle:
    """One cycle of the rig."""

    ok: bool
    reason: str
    footfall: Any
    advance: float
    guarded_stops: int
    plan_ms: float


def rig_cycle(rig: SingleLegRig, perception: Perception, hazards: list[Hazard],
              params: GaitParams = DEFAULT_PARAMS) -> RigCycle:
    """Scan, choose a footfall, swing the leg there (guarded), pull the carriage."""
    leg = RIG_LEG
    pose = rig.body_pose()
    forward = 0.25
    layers = perception.look_at(pose, nominal_foothold(leg, pose, params, forward))
    t_plan = 0.0
    stops = 0
    sole = rig.soles_world()[0]
    t0 = time.perf_counter()
    ff = choose_footfall(layers, perception.map, leg, pose, sole, avoid_points(hazards, params.hazard_avoid_radius),
                         params, forward)
    t_plan += (time.perf_counter() - t0) * 1e3
    if ff is None:
        return RigCycle(False, "no_footfall", None, 0.0, 0, t_plan)
    rig.brake(True)
    lift_leg(cast(Any, rig), 0, params.lift, params)
    for _ in range(params.max_retries + 1):
        here = rig.soles_world()[0]
        t0 = time.perf_counter()
        plan = plan_leg_swing(layers, perception.map, leg, here, ff, hazards, params)
        t_plan += (time.perf_counter() - t0) * 1e3
        out = execute_swing(cast(Any, rig), 0, plan, ff, params)
        if out.ok:
            break
        stops += 1
        cp = out.contact if out.contact is not None else (ff.x, ff.y, ff.z)
        hazards.append(Hazard(float(cp[0]), float(cp[1]), float(max(cp[2], out.sole[2]) + params.hazard_height)))
        lift_leg(cast(Any, rig), 0, 0.06, params)
        t0 = time.perf_counter()
        ff = choose_footfall(layers, perception.map, leg, pose, rig.soles_world()[0],
                             avoid_points(hazards, params.hazard_avoid_radius), params, forward)
        t_plan += (time.perf_counter() - t0) * 1e3
        if ff is None:
            return RigCycle(False, "no_footfall", None, 0.0, stops, t_plan)
    else:
        return RigCycle(False, "swing_failed", ff, 0.0, stops, t_plan)
    lim = advance_limit(leg, rig.soles_world()[0][:2], rig.body_pose(), params.reach)
    stroke = float(np.clip(lim - 0.02, 0.0, rig.cfg.stroke))
    moved = rig.pull(stroke) if stroke > 0.01 else 0.0
    return RigCycle(True, "ok", ff, moved, stops, t_plan)


def run_rig(terrain: str = "flat", seed: int = 0, distance: float = 2.0, progress: bool = False,
            start_x: float = 1.0) -> tuple[dict[str, Any], "ElevationMap", list[tuple[float, float]], list[tuple[float, float]]]:
    """Drive the rig ``distance`` metres along its rail; returns (metrics, map, footfalls, path)."""
    from tca.rover.elevation import ElevationMap
    from tca.rover.laser import LaserScanner
    from tca.rover.course import map_extent, terrain_for

    t_start = time.perf_counter()
    ter = terrain_for(terrain, seed, distance, start_x)
    params = GaitParams(scanner_mount=(0.3, 0.0, 0.35))
    xmin, xmax, _, _ = ter.extent
    rig = SingleLegRig(ter, start_x=start_x, x_range=(max(xmin, start_x - 2.0), min(xmax, start_x + distance + 3.0)))
    try:
        emap = ElevationMap(map_extent(ter, start_x, distance), ter.resolution)
        perception = Perception(LaserScanner(ter, seed=seed), emap, params)
        perception.survey(rig.body_pose())
        hazards: list[Hazard] = []
        footfalls: list[tuple[float, float]] = []
        path: list[tuple[float, float]] = [(rig.carriage_x(), 0.0)]
        plan_ms: list[float] = []
        x0 = rig.carriage_x()
        cycles = 0
        stops = 0
        ended = "distance reached"
        bar = None
        if progress:
            from tca.rover.course import metre_bar

            bar = metre_bar(distance, f"single-leg {terrain}")
        idle = 0
        while rig.carriage_x() - x0 < distance:
            if cycles > int(distance / 0.05) + 20:
                ended = "cycle limit"
                break
            cyc = rig_cycle(rig, perception, hazards, params)
            cycles += 1
            stops += cyc.guarded_stops
            plan_ms.append(cyc.plan_ms)
            if cyc.footfall is not None and cyc.ok:
                footfalls.append((cyc.footfall.x, cyc.footfall.y))
            path.append((rig.carriage_x(), 0.0))
            if bar is not None:
                from tca.rover.course import bar_to

                bar_to(bar, rig.carriage_x() - x0)
            idle = idle + 1 if cyc.advance < 0.01 else 0
            if idle >= 5:
                ended = cyc.reason if not cyc.ok else "no progress"
                break
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - t_start
        dist = rig.carriage_x() - x0
        emap = perception.map
        metrics = {
            "testbed": "single-leg",
            "terrain": terrain,
            "seed": int(seed),
            "distance_goal_m": float(distance),
            "distance_m": round(float(dist), 4),
            "steps": cycles,
            "falls": 0,
            "collisions": 0,
            "guarded_stops": stops,
            "ended": ended,
            "map_rmse_m": round(emap.rmse_against(ter), 5),
            "ms_per_scan": round(float(np.mean(perception.scan_ms)), 3),
            "ms_per_map": round(float(np.mean(perception.map_ms)), 3),
            "ms_per_plan": round(float(np.mean(plan_ms)), 3) if plan_ms else 0.0,
            "sim_steps": rig.sim_steps,
            "wall_s": round(wall, 3),
            "wall_s_per_m": round(wall / dist, 3) if dist > 0.05 else None,
        }
        return metrics, emap, footfalls, path
    finally:
        rig.close()
