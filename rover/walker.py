"""The six-legged walker in pybullet (DIRECT mode) and its low-level position control.

The body is a box (1.2 m x 0.6 m x 0.25 m, 60 kg) with six Ambler-like orthogonal legs
(see :mod:`rover.kinematics`): a revolute shoulder about z, a horizontal radial prismatic
joint and a vertical prismatic shank carrying a spherical foot.  The robot is written as a
URDF string to a temporary file and loaded; the terrain is the exact triangle mesh of
:meth:`rover.terrain.Terrain.mesh` (cropped to the strip the walk needs), loaded as a
static concave triangle mesh, so laser, map truth and physics share one geometry.

Control is position control of all 18 joints; nothing holds the body but its feet:
gravity, contacts and friction are real, so a bad foothold can make the body tip or fall.
The body moves *quasi-statically*: the stance legs' joints are driven along inverse
kinematics of a body trajectory while their feet stay planted (see :mod:`rover.gait`).

:meth:`Walker.follow` is the one motion primitive: it plays a per-sim-step sequence of
joint targets and can stop a leg at the first contact (the guarded-move reflex).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pybullet as p

from tca.rover.kinematics import WALKER_LEGS, BodyPose, LegGeometry, leg_fk, leg_ik

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.terrain import Terrain

__all__ = [
    "WalkerConfig",
    "Contact",
    "FollowResult",
    "Walker",
    "FALL_TILT_DEG",
    "load_terrain_mesh",
    "robot_urdf",
]

#: A fall: body roll or pitch beyond this, or the body touching the terrain.
FALL_TILT_DEG = 20.0


@dataclass(frozen=True)
class WalkerConfig:
    """Physical and control parameters of the walker."""

    dt: float = 1.0 / 240.0
    body_size: tuple[float, float, float] = (1.2, 0.6, 0.25)
    body_mass: float = 60.0
    link_mass: float = 0.6
    foot_friction: float = 1.0
    terrain_friction: float = 1.0
    shoulder_torque: float = 4000.0
    radial_force: float = 4000.0
    vertical_force: float = 6000.0
    position_gain: float = 0.3
    velocity_gain: float = 1.0
    solver_iterations: int = 30
    #: Body height above the feet at start (sole to body origin).
    start_height: float = 0.62
    #: Steps to settle after the initial placement.
    settle_steps: int = 120
    #: x-margin of terrain kept around the walk (the mesh is cropped to the strip).
    crop_margin: float = 3.0
    #: Minimum normal force for a contact to count (N).
    contact_force: float = 1.0


@dataclass(frozen=True)
class Contact:
    """Summary of the contacts of one link with the world."""

    leg: int
    force: float
    point: tuple[float, float, float]
    other: int


@dataclass
class FollowResult:
    """Outcome of :meth:`Walker.follow`."""

    completed: bool
    steps: int
    #: Index of the last target row played.
    index: int
    #: The guarded contact that stopped the motion, if any.
    contact: Contact | None = None
    fell: bool = False
    body_contact: bool = False
    extra: dict[str, float] = field(default_factory=dict)


def robot_urdf(legs: Sequence[LegGeometry] = WALKER_LEGS, cfg: WalkerConfig = WalkerConfig()) -> str:
    """URDF text of the walker: a box body, three joints per leg, a sphere foot per leg."""
    bx, by, bz = cfg.body_size
    m = cfg.body_mass
    ixx = m * (by * by + bz * bz) / 12.0
    iyy = m * (bx * bx + bz * bz) / 12.0
    izz = m * (bx * bx + by * by) / 12.0
    lm = cfg.link_mass
    li = 0.01
    parts = [
        '<?xml version="1.0"?>',
        '<robot name="walker">',
        '  <link name="body">',
        f'    <inertial><origin xyz="0 0 0"/><mass value="{m}"/>'
        f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>',
        f'    <visual><geometry><box size="{bx} {by} {bz}"/></geometry></visual>',
        f'    <collision><geometry><box size="{bx} {by} {bz}"/></geometry></collision>',
        "  </link>",
    ]
    inertial = (
        f'<inertial><origin xyz="0 0 0"/><mass value="{lm}"/>'
        f'<inertia ixx="{li}" ixy="0" ixz="0" iyy="{li}" iyz="0" izz="{li}"/></inertial>'
    )
    for leg in legs:
        n = leg.name
        hx, hy, hz = leg.hip
        rho = leg.foot_radius
        parts += [
            f'  <link name="{n}_arm">{inertial}'
            f'<visual><origin xyz="0.4 0 0"/><geometry><box size="0.8 0.06 0.06"/></geometry></visual></link>',
            f'  <link name="{n}_slider">{inertial}'
            f'<visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>',
            f'  <link name="{n}_shank">{inertial}'
            f'<visual><geometry><sphere radius="{rho}"/></geometry></visual>'
            f'<visual><origin xyz="0 0 0.35"/><geometry><cylinder radius="0.02" length="0.6"/></geometry></visual>'
            f'<collision><geometry><sphere radius="{rho}"/></geometry></collision>'
            f'<collision><origin xyz="0 0 0.27"/><geometry><cylinder radius="0.018" length="0.36"/></geometry></collision>'
            "</link>",
            f'  <joint name="{n}_shoulder" type="revolute"><parent link="body"/><child link="{n}_arm"/>'
            f'<origin xyz="{hx} {hy} {hz}" rpy="0 0 {leg.heading}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{-leg.shoulder_limit}" upper="{leg.shoulder_limit}" effort="{cfg.shoulder_torque}" velocity="3"/>'
            "</joint>",
            f'  <joint name="{n}_radial" type="prismatic"><parent link="{n}_arm"/><child link="{n}_slider"/>'
            f'<origin xyz="0 0 0"/><axis xyz="1 0 0"/>'
            f'<limit lower="{leg.radial_min}" upper="{leg.radial_max}" effort="{cfg.radial_force}" velocity="2"/>'
            "</joint>",
            f'  <joint name="{n}_vertical" type="prismatic"><parent link="{n}_slider"/><child link="{n}_shank"/>'
            f'<origin xyz="0 0 0"/><axis xyz="0 0 -1"/>'
            f'<limit lower="{leg.vertical_min}" upper="{leg.vertical_max}" effort="{cfg.vertical_force}" velocity="2"/>'
            "</joint>",
        ]
    parts.append("</robot>")
    return "\n".join(parts)


def load_terrain_mesh(client: int, terrain: "Terrain", x_range: tuple[float, float] | None = None,
                      friction: float = 1.0, chunk_length: float = 6.0) -> list[int]:
    """Load the terrain mesh as static concave triangle meshes; returns their body ids.

    Only triangles with all vertices inside ``x_range`` are kept (None: all).  The mesh is
    split into chunks ``chunk_length`` long in x (pybullet limits the indices of one shape);
    each triangle goes to exactly one chunk, so the geometry is unchanged.
    """
    vertices, triangles = terrain.mesh()
    vx = vertices[:, 0]
    if x_range is not None:
        keep_v = (vx >= x_range[0] - 1e-6) & (vx <= x_range[1] + 1e-6)
        triangles = triangles[keep_v[triangles].all(axis=1)]
    tmin = vx[triangles].min(axis=1)
    x0 = float(tmin.min()) if tmin.size else 0.0
    chunk = np.floor((tmin - x0) / chunk_length).astype(np.int64)
    bodies: list[int] = []
    for k in np.unique(chunk):
        tri = triangles[chunk == k]
        used = np.unique(tri)
        remap = np.full(vertices.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        shape = p.createCollisionShape(
            p.GEOM_MESH,
            vertices=vertices[used].astype(np.float64).tolist(),
            indices=remap[tri].ravel().tolist(),
            flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=client,
        )
        if shape < 0:
            raise RuntimeError(f"pybullet refused a terrain chunk of {tri.shape[0]} triangles")
        body = p.createMultiBody(0.0, shape, physicsClientId=client)
        p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=client)
        bodies.append(body)
    return bodies


class Walker:
    """The simulated six-legged walker standing on a terrain (pybullet DIRECT).

    ``start``: body (x, y) at the start; the legs are placed in their neutral stance on the
    ground under them and the body settles on its feet.  Close with :meth:`close`.
    """

    def __init__(
        self,
        terrain: "Terrain",
        start: tuple[float, float] = (1.0, 0.0),
        config: WalkerConfig | None = None,
        x_range: tuple[float, float] | None = None,
        legs: Sequence[LegGeometry] = WALKER_LEGS,
    ) -> None:
        self.cfg = config or WalkerConfig()
        self.terrain = terrain
        self.legs = tuple(legs)
        self.client = p.connect(p.DIRECT)
        c = self.client
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.cfg.dt, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=self.cfg.solver_iterations, physicsClientId=c)
        xr = x_range
        if xr is None:
            xmin, xmax, _, _ = terrain.extent
            xr = (xmin, xmax)
        self.terrain_ids = load_terrain_mesh(c, terrain, xr, self.cfg.terrain_friction)
        self.obstacles: list[int] = []
        self.sim_steps = 0

        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="walker_")
        with os.fdopen(fd, "w") as f:
            f.write(robot_urdf(self.legs, self.cfg))
        try:
            self.robot = self._place(path, start)
        finally:
            os.unlink(path)

    # ------------------------------------------------------------------ set-up
    def _place(self, urdf_path: str, start: tuple[float, float]) -> int:
        """Load the robot, put every foot just above the ground of its neutral stance, settle."""
        c = self.client
        h = self.cfg.start_height
        soles_b = np.array([leg_fk(leg, np.array([0.0, leg.radial_neutral, h - leg.foot_radius])) for leg in self.legs])
        ground = np.asarray(self.terrain.height_at(start[0] + soles_b[:, 0], start[1] + soles_b[:, 1]))
        z0 = float(np.max(ground)) + h + 0.005
        robot = p.loadURDF(urdf_path, [start[0], start[1], z0], [0, 0, 0, 1],
                           flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        self.robot = robot
        n = p.getNumJoints(robot, physicsClientId=c)
        names = [p.getJointInfo(robot, k, physicsClientId=c)[1].decode() for k in range(n)]
        self.joint_ids = np.array(
            [[names.index(f"{leg.name}_{j}") for j in ("shoulder", "radial", "vertical")] for leg in self.legs]
        )
        self.foot_links = self.joint_ids[:, 2].copy()
        for k in range(n):
            p.changeDynamics(robot, k, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             physicsClientId=c)
        for fl in self.foot_links:
            p.changeDynamics(robot, int(fl), lateralFriction=self.cfg.foot_friction,
                             spinningFriction=0.001, rollingFriction=0.0, physicsClientId=c)
        pose = BodyPose(start[0], start[1], z0)
        q = np.zeros((len(self.legs), 3))
        for k, leg in enumerate(self.legs):
            sole_w = np.array([start[0] + soles_b[k, 0], start[1] + soles_b[k, 1], ground[k] + 0.005])
            q[k] = leg_ik(leg, pose.to_body(sole_w))
        for k in range(len(self.legs)):
            for a in range(3):
                p.resetJointState(robot, int(self.joint_ids[k, a]), float(q[k, a]), physicsClientId=c)
        self.targets = q.copy()
        self.command(q)
        self.step(self.cfg.settle_steps)
        self.targets = self.joint_positions()
        self.command(self.targets)
        return robot

    def close(self) -> None:
        """Disconnect the physics client."""
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def __enter__(self) -> "Walker":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_box(self, center: Sequence[float], half_extents: Sequence[float]) -> int:
        """Add a static box obstacle (not in any map); returns its body id."""
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=c)
        bid = p.createMultiBody(0.0, col, basePosition=list(center), physicsClientId=c)
        p.changeDynamics(bid, -1, lateralFriction=self.cfg.terrain_friction, physicsClientId=c)
        self.obstacles.append(bid)
        return bid

    # ------------------------------------------------------------------ state
    def body_pose(self) -> BodyPose:
        """Measured world pose of the body."""
        pos, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
        r, pi, y = p.getEulerFromQuaternion(orn)
        return BodyPose(pos[0], pos[1], pos[2], r, pi, y)

    def joint_positions(self) -> np.ndarray:
        """Measured joints ``(n_legs, 3)``: shoulder, radial, vertical."""
        ids = self.joint_ids.ravel().tolist()
        states = p.getJointStates(self.robot, ids, physicsClientId=self.client)
        return np.array([s[0] for s in states]).reshape(self.joint_ids.shape)

    def soles_world(self, q: np.ndarray | None = None, pose: BodyPose | None = None) -> np.ndarray:
        """World sole positions ``(n_legs, 3)`` from forward kinematics of measured joints."""
        q = self.joint_positions() if q is None else q
        pose = self.body_pose() if pose is None else pose
        body = np.array([leg_fk(leg, q[k]) for k, leg in enumerate(self.legs)])
        return pose.to_world(body)

    def com_xy(self) -> np.ndarray:
        """World x-y of the whole robot's centre of mass."""
        c = self.client
        m0 = self.cfg.body_mass
        pos, _ = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        total = m0 * np.array(pos[:2])
        mass = m0
        states = p.getLinkStates(self.robot, self.joint_ids.ravel().tolist(), physicsClientId=c)
        for s in states:
            total += self.cfg.link_mass * np.array(s[0][:2])
            mass += self.cfg.link_mass
        return total / mass

    def leg_contact(self, leg: int) -> Contact | None:
        """The contacts of a leg's shank/foot with anything but the robot, or None."""
        pts = p.getContactPoints(bodyA=self.robot, linkIndexA=int(self.foot_links[leg]),
                                 physicsClientId=self.client)
        force = 0.0
        best = None
        other = -1
        for cp in pts:
            if cp[2] == self.robot:
                continue
            force += cp[9]
            if best is None or cp[9] > best[9]:
                best = cp
                other = cp[2]
        if best is None or force < self.cfg.contact_force:
            return None
        return Contact(leg, float(force), tuple(best[5]), int(other))

    def contacts(self) -> list[Contact | None]:
        """:meth:`leg_contact` for every leg."""
        return [self.leg_contact(k) for k in range(len(self.legs))]

    def body_touching(self) -> bool:
        """Whether the body box touches the terrain or an obstacle."""
        pts = p.getContactPoints(bodyA=self.robot, linkIndexA=-1, physicsClientId=self.client)
        return any(cp[2] != self.robot for cp in pts)

    def fallen(self, pose: BodyPose | None = None) -> bool:
        """A fall: roll or pitch over :data:`FALL_TILT_DEG`, or the body touching the ground."""
        pose = self.body_pose() if pose is None else pose
        return pose.tilt_deg() > FALL_TILT_DEG or self.body_touching()

    # ------------------------------------------------------------------ control
    def command(self, q: np.ndarray, legs: Sequence[int] | None = None) -> None:
        """Position targets for the joints of ``legs`` (all legs if None); ``q`` is
        ``(len(legs), 3)`` or ``(n_legs, 3)``."""
        q = np.asarray(q, dtype=float)
        legs = list(range(len(self.legs))) if legs is None else list(legs)
        if q.shape[0] != len(legs):
            q = q[legs]
        ids: list[int] = []
        tg: list[float] = []
        forces: list[float] = []
        for row, k in enumerate(legs):
            self.targets[k] = q[row]
            ids += [int(j) for j in self.joint_ids[k]]
            tg += [float(v) for v in q[row]]
            forces += [self.cfg.shoulder_torque, self.cfg.radial_force, self.cfg.vertical_force]
        n = len(ids)
        p.setJointMotorControlArray(
            self.robot, ids, p.POSITION_CONTROL, targetPositions=tg, forces=forces,
            positionGains=[self.cfg.position_gain] * n, velocityGains=[self.cfg.velocity_gain] * n,
            physicsClientId=self.client,
        )

    def step(self, n: int = 1) -> None:
        """Advance the simulation ``n`` fixed steps."""
        for _ in range(int(n)):
            p.stepSimulation(physicsClientId=self.client)
        self.sim_steps += int(n)

    def follow(
        self,
        legs: Sequence[int],
        path: np.ndarray,
        guard: Sequence[int] = (),
        settle: int = 0,
        check_fall_every: int = 4,
    ) -> FollowResult:
        """Play joint targets ``path (T, len(legs), 3)``, one row per sim step.

        ``guard``: legs whose first contact stops the motion (guarded move); the stopped
        leg is held where it is and the contact is reported.  Stops too on a fall.
        ``settle`` extra steps hold the last targets at the end.
        """
        legs = list(legs)
        path = np.asarray(path, dtype=float)
        guard = list(guard)
        T = path.shape[0]
        for t in range(T + settle):
            row = path[min(t, T - 1)]
            if t < T:
                self.command(row, legs)
            self.step(1)
            if guard and t < T:
                for g in guard:
                    c = self.leg_contact(g)
                    if c is not None:
                        hold = self.joint_positions()
                        self.command(hold[[g]], [g])
                        return FollowResult(False, t + 1, t, contact=c)
            if check_fall_every and t % check_fall_every == 0:
                pose = self.body_pose()
                if pose.tilt_deg() > FALL_TILT_DEG:
                    return FollowResult(False, t + 1, min(t, T - 1), fell=True)
                if self.body_touching():
                    return FollowResult(False, t + 1, min(t, T - 1), fell=True, body_contact=True)
        return FollowResult(True, T + settle, T - 1)
