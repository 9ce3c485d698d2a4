"""The Hero's body: a kinematic differential-drive base with a gripper.

The base is a yellow cylinder (radius :data:`RADIUS`, :data:`CLEARANCE` above the
floor) with an orange heading mark,
moved kinematically (unicycle model: turn in place, drive forward with a bounded
speed and turn rate). After each motion step the base is tested against every solid
body with ``getClosestPoints``; a step that would touch something is undone (a
bumper stop) and counted in :attr:`Robot.collisions`.

The gripper grasps an object within :data:`REACH` by lifting it in front of the
base and fixing it there with a ``JOINT_FIXED`` constraint; :meth:`Robot.release`
removes the constraint and sets the object down.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import pybullet as p

from tca.errors import TcaError

from .world import GROUP_HELD, GROUP_SOLID, World

__all__ = ["Robot", "GraspError", "RADIUS", "HEIGHT", "CLEARANCE", "REACH", "wrap_angle"]

RADIUS = 0.2
HEIGHT = 0.4
CLEARANCE = 0.02
"""Ground clearance of the base: it passes over a sheet of paper, not over a cup."""
REACH = 0.6
"""Farthest centre-to-object horizontal distance the gripper can grasp or place at."""
HOLD_OFFSET = 0.32
"""Where a held object is carried: this far in front of the base centre ..."""
HOLD_Z = 0.55
"""... and with its centre at this height (above the sonar ring and the base)."""


class GraspError(TcaError):
    """A grasp or release could not be done (out of reach, hand full or empty)."""


def wrap_angle(a: float) -> float:
    """``a`` wrapped into ``(-pi, pi]``."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


class Robot:
    """The Hero 2000 in ``world`` at pose ``(x, y, theta)``.

    ``max_speed`` (m/s) and ``max_turn`` (rad/s) bound the base's motion; it drives
    forward only while facing within ``drive_cone`` rad of its target, otherwise it
    turns in place.
    """

    def __init__(self, world: World, x: float, y: float, theta: float = 0.0,
                 max_speed: float = 0.4, max_turn: float = 1.5, drive_cone: float = 0.3) -> None:
        self.world = world
        self.max_speed = float(max_speed)
        self.max_turn = float(max_turn)
        self.drive_cone = float(drive_cone)
        self.collisions = 0
        self.contacts: list[dict[str, Any]] = []
        """Every contact, in order: a step undone by the bumper (``collision`` True for the
        first of a blocked spell, the one counted in :attr:`collisions`), or something found
        on the base that it was let out of (``cause`` ``"appeared"``). Each: ``t`` (the
        world's time), ``body``, ``kind``, ``x``, ``y`` (the nearest point on the body),
        ``distance`` (negative: penetration), ``pose`` (where the base would have been) and
        ``from`` (where it was)."""
        self.odometer = 0.0
        self.arm_uses = 0
        self.holding: int | None = None
        self._constraint: int | None = None
        self._blocked = False
        self._pose = (float(x), float(y), wrap_angle(float(theta)))
        c = world.client
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=RADIUS, height=HEIGHT, physicsClientId=c)
        vis = p.createVisualShapeArray(
            [p.GEOM_CYLINDER, p.GEOM_BOX],
            radii=[RADIUS, 0.0], lengths=[HEIGHT, 0.0],
            halfExtents=[[0, 0, 0], [0.05, 0.04, 0.01]],
            visualFramePositions=[[0, 0, 0], [RADIUS - 0.07, 0.0, HEIGHT / 2 + 0.01]],
            rgbaColors=[[0.95, 0.85, 0.1, 1.0], [1.0, 0.5, 0.0, 1.0]],
            physicsClientId=c)
        self.body = p.createMultiBody(0.0, col, vis, [x, y, HEIGHT / 2 + CLEARANCE], physicsClientId=c)
        p.setCollisionFilterGroupMask(self.body, -1, GROUP_SOLID, -1, physicsClientId=c)
        world.register(self.body, "robot", (2 * RADIUS, 2 * RADIUS, HEIGHT))
        self._place(*self._pose)

    # -- pose ---------------------------------------------------------------------------

    @property
    def pose(self) -> tuple[float, float, float]:
        """``(x, y, theta)`` of the base (odometry; the kinematic base does not slip)."""
        return self._pose

    @property
    def xy(self) -> tuple[float, float]:
        """``(x, y)`` of the base centre."""
        return self._pose[0], self._pose[1]

    def _place(self, x: float, y: float, theta: float) -> None:
        c = self.world.client
        q = p.getQuaternionFromEuler([0.0, 0.0, theta])
        p.resetBasePositionAndOrientation(self.body, [x, y, HEIGHT / 2 + CLEARANCE], q, physicsClientId=c)
        if self.holding is not None:
            hx, hy = x + HOLD_OFFSET * math.cos(theta), y + HOLD_OFFSET * math.sin(theta)
            p.resetBasePositionAndOrientation(self.holding, [hx, hy, HOLD_Z], q, physicsClientId=c)
            p.resetBaseVelocity(self.holding, [0, 0, 0], [0, 0, 0], physicsClientId=c)

    def set_pose(self, x: float, y: float, theta: float) -> None:
        """Teleport the base (and anything held); no collision test, no odometry."""
        self._pose = (float(x), float(y), wrap_angle(float(theta)))
        self._place(*self._pose)

    def touching(self, margin: float = 0.0) -> list[int]:
        """Bodies within ``margin`` of the base (floor and held object excluded)."""
        return sorted(self._contacts(margin))

    def _contacts(self, margin: float = 0.0) -> dict[int, float]:
        """Body -> smallest signed distance (negative: penetration) within ``margin``."""
        c = self.world.client
        out: dict[int, float] = {}
        for body in self.world.solid_bodies():
            if body in (self.body, self.holding):
                continue
            pts = p.getClosestPoints(self.body, body, margin, physicsClientId=c)
            if pts:
                out[body] = min(q[8] for q in pts)
        return out

    def _contact_points(self, bodies: Iterable[int], margin: float = 0.0) -> dict[int, tuple[float, float, float]]:
        """Body -> (distance, x, y) of its point nearest the base, for ``bodies``."""
        c = self.world.client
        out: dict[int, tuple[float, float, float]] = {}
        for body in bodies:
            pts = p.getClosestPoints(self.body, body, margin, physicsClientId=c)
            if pts:
                q = min(pts, key=lambda r: r[8])
                out[body] = (float(q[8]), float(q[6][0]), float(q[6][1]))
        return out

    def _log_contacts(self, bodies: dict[int, float], pts: dict[int, tuple[float, float, float]],
                      new: tuple[float, float, float], old: tuple[float, float, float], collision: bool,
                      cause: str) -> None:
        first = collision
        for body, dist in sorted(bodies.items()):
            d, x, y = pts.get(body, (dist, math.nan, math.nan))
            try:
                kind = self.world.kind(body)
            except Exception:
                kind = "?"
            self.contacts.append({"t": round(self.world.time, 3), "body": int(body), "kind": kind,
                                  "x": round(x, 4), "y": round(y, 4), "distance": round(d, 5),
                                  "pose": [round(v, 4) for v in new], "from": [round(v, 4) for v in old],
                                  "collision": first, "cause": cause})
            first = False

    def in_collision(self) -> bool:
        """Whether the base touches anything now."""
        return bool(self.touching())

    # -- motion -------------------------------------------------------------------------

    def _try_move(self, x: float, y: float, theta: float) -> bool:
        """Move to the pose unless that touches something; count a new collision.

        A base already in contact (something appeared on it) may move so as to get
        out: a step that reduces every penetration is allowed.
        """
        old = self._pose
        new = (x, y, wrap_angle(theta))
        self._pose = new
        self._place(*new)
        if (x, y) != old[:2]:
            after = self._contacts()
            if after:
                pts = self._contact_points(after)  # where it touches, at the new pose
                self._pose = old
                self._place(*old)
                before = self._contacts()
                if all(b in before and d > before[b] + 1e-6 for b, d in after.items()):
                    self._pose = new  # getting out of a contact it did not make
                    self._place(*new)
                    self._log_contacts(after, pts, new, old, False, "appeared")
                else:
                    self._log_contacts(after, pts, new, old, not self._blocked, "bumper")
                    if not self._blocked:
                        self.collisions += 1
                    self._blocked = True
                    return False
        self._blocked = False
        return True

    @property
    def blocked(self) -> bool:
        """Whether the last motion step was stopped by a contact."""
        return self._blocked

    def turn_towards(self, heading: float, dt: float) -> bool:
        """Turn in place toward ``heading`` for ``dt``; True once facing it (< 1e-3 rad)."""
        x, y, th = self._pose
        err = wrap_angle(heading - th)
        step = max(-self.max_turn * dt, min(self.max_turn * dt, err))
        self._try_move(x, y, th + step)
        return abs(err - step) < 1e-3

    def step_towards(self, target: Sequence[float], dt: float, speed: float | None = None) -> float:
        """One motion step of ``dt`` toward ``target = (x, y)``; returns distance moved.

        Turns toward the target (bounded rate) and drives forward, at most ``speed``
        (default :attr:`max_speed`), when facing within :attr:`drive_cone`. Never
        overshoots the target. A step into contact is undone and returns 0.
        """
        x, y, th = self._pose
        tx, ty = float(target[0]), float(target[1])
        dist = math.hypot(tx - x, ty - y)
        if dist < 1e-6:
            return 0.0
        v = self.max_speed if speed is None else min(float(speed), self.max_speed)
        err = wrap_angle(math.atan2(ty - y, tx - x) - th)
        turn = max(-self.max_turn * dt, min(self.max_turn * dt, err))
        th2 = th + turn
        moved = 0.0
        if abs(err - turn) < self.drive_cone:
            moved = min(v * dt, dist) * max(0.0, math.cos(err - turn))
            if dist - moved < 1e-3:
                moved = dist
        nx, ny = x + moved * math.cos(th2), y + moved * math.sin(th2)
        if moved >= dist:  # land exactly on the target
            nx, ny = tx, ty
        if not self._try_move(nx, ny, th2):
            return 0.0
        self.odometer += moved
        return moved

    def step_heading(self, heading: float, distance: float, dt: float, speed: float | None = None) -> float:
        """One step driving along ``heading`` (turning first), at most ``distance``.

        Used by sonar-based navigation, which steers by heading rather than to a
        point. Returns distance moved (0 if blocked or still turning).
        """
        x, y, th = self._pose
        v = self.max_speed if speed is None else min(float(speed), self.max_speed)
        err = wrap_angle(heading - th)
        turn = max(-self.max_turn * dt, min(self.max_turn * dt, err))
        th2 = th + turn
        moved = 0.0
        if abs(err - turn) < self.drive_cone:
            moved = min(v * dt, max(0.0, distance)) * max(0.0, math.cos(err - turn))
        if not self._try_move(x + moved * math.cos(th2), y + moved * math.sin(th2), th2):
            return 0.0
        self.odometer += moved
        return moved

    def drive_to(self, x: float, y: float, dt: float = 0.1, tol: float = 0.02, max_time: float = 120.0,
                 step_world: bool = True, speed: float | None = None) -> bool:
        """Drive to ``(x, y)`` in steps of ``dt``; True when within ``tol``.

        Stops (False) after ``max_time`` simulated seconds or when a contact blocks
        it for 1 s. With ``step_world`` the world is stepped along.
        """
        t = 0.0
        stuck = 0.0
        while t < max_time:
            if math.hypot(x - self._pose[0], y - self._pose[1]) <= tol:
                return True
            self.step_towards((x, y), dt, speed)
            stuck = stuck + dt if self._blocked else 0.0
            if stuck >= 1.0:
                return False
            if step_world:
                self.world.step(dt)
            t += dt
        return math.hypot(x - self._pose[0], y - self._pose[1]) <= tol

    def follow(self, waypoints: Iterable[Sequence[float]], dt: float = 0.1, tol: float = 0.02,
               max_time: float = 300.0, step_world: bool = True) -> bool:
        """Drive through ``waypoints`` in order; True when the last is reached."""
        t0 = self.world.time if step_world else 0.0
        for wp in waypoints:
            left = max_time - ((self.world.time - t0) if step_world else 0.0)
            if left <= 0 or not self.drive_to(wp[0], wp[1], dt, tol, left, step_world):
                return False
        return True

    def face(self, x: float, y: float, dt: float = 0.1, max_time: float = 10.0, step_world: bool = True) -> bool:
        """Turn in place to face ``(x, y)``; True when facing it."""
        heading = math.atan2(y - self._pose[1], x - self._pose[0])
        t = 0.0
        while t < max_time:
            if self.turn_towards(heading, dt):
                return True
            if step_world:
                self.world.step(dt)
            t += dt
        return False

    # -- gripper ------------------------------------------------------------------------

    def distance_to(self, obj_id: int) -> float:
        """Horizontal distance from the base centre to a body's centre."""
        info = self.world.info(obj_id)
        return math.hypot(info.x - self._pose[0], info.y - self._pose[1])

    def grasp(self, obj_id: int) -> None:
        """Pick up ``obj_id`` (within :data:`REACH`): lift it in front, fix it there."""
        if self.holding is not None:
            raise GraspError(f"robot: already holding body {self.holding}, cannot grasp {obj_id}")
        kind = self.world.kind(obj_id)
        if kind not in ("cup", "paper", "distractor"):
            raise GraspError(f"robot: body {obj_id} is a {kind}, not something to pick up")
        d = self.distance_to(obj_id)
        if d > REACH:
            raise GraspError(f"robot: body {obj_id} is {d:.2f} m away, beyond reach {REACH} m")
        c = self.world.client
        p.setCollisionFilterGroupMask(obj_id, -1, GROUP_HELD, 0, physicsClientId=c)
        self.holding = obj_id
        self._place(*self._pose)
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        self._constraint = p.createConstraint(
            self.body, -1, obj_id, -1, p.JOINT_FIXED, [0, 0, 0],
            [HOLD_OFFSET, 0.0, HOLD_Z - pos[2]], [0, 0, 0], physicsClientId=c)
        p.changeConstraint(self._constraint, maxForce=1000.0, physicsClientId=c)
        self.arm_uses += 1

    def release(self, place_xy: Sequence[float] | None = None, z: float = 0.0) -> int:
        """Set the held object down with its bottom at height ``z``; returns its id.

        ``place_xy`` defaults to just in front of the base; it must be within
        :data:`REACH` of the base centre.
        """
        if self.holding is None or self._constraint is None:
            raise GraspError("robot: release with an empty gripper")
        x, y, th = self._pose
        if place_xy is None:
            px, py = x + (RADIUS + 0.15) * math.cos(th), y + (RADIUS + 0.15) * math.sin(th)
        else:
            px, py = float(place_xy[0]), float(place_xy[1])
        d = math.hypot(px - x, py - y)
        if d > REACH:
            raise GraspError(f"robot: place point is {d:.2f} m away, beyond reach {REACH} m")
        c = self.world.client
        obj = self.holding
        p.removeConstraint(self._constraint, physicsClientId=c)
        half_h = self.world.info(obj).size[2] / 2.0
        q = p.getQuaternionFromEuler([0.0, 0.0, th])
        p.resetBasePositionAndOrientation(obj, [px, py, z + half_h + 0.002], q, physicsClientId=c)
        p.resetBaseVelocity(obj, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        p.setCollisionFilterGroupMask(obj, -1, GROUP_SOLID, -1, physicsClientId=c)
        self.holding = None
        self._constraint = None
        self.arm_uses += 1
        return obj
