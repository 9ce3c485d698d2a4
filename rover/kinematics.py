"""Kinematics of the orthogonal legs: shoulder angle, radial extension, vertical extension.

Each leg of the walker (and of the single-leg rig) is an Ambler-like *orthogonal* leg:

* a revolute **shoulder** about the body's vertical axis at the hip,
* a horizontal **radial** prismatic joint along the arm (distance hip -> leg axis),
* a **vertical** prismatic joint (the telescoping shank) with the foot at its bottom.

Horizontal and vertical motion are decoupled, so inverse kinematics is closed form::

    sole = hip + Rz(heading + q_shoulder) @ [r, 0, 0] + [0, 0, -(v + foot_radius)]

All positions here are in the **body frame** unless a name says ``world``; the *sole*
is the lowest point of the spherical foot.  Functions are vectorised where cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LegGeometry",
    "BodyPose",
    "WALKER_LEGS",
    "LEG_NAMES",
    "rotation_rpy",
    "leg_fk",
    "leg_ik",
    "joint_limits_ok",
    "foot_in_reach",
    "reach_margin",
    "neutral_foot_body",
]


@dataclass(frozen=True)
class LegGeometry:
    """Geometry and joint limits of one orthogonal leg (body frame, metres/radians)."""

    index: int
    name: str
    hip: tuple[float, float, float]
    #: Direction of the arm at shoulder angle 0, radians about +z from body +x.
    heading: float
    shoulder_limit: float = float(np.radians(45.0))
    radial_min: float = 0.45
    radial_max: float = 1.0
    vertical_min: float = 0.12
    vertical_max: float = 1.15
    foot_radius: float = 0.04
    #: Radial extension of the neutral stance.
    radial_neutral: float = 0.72

    @property
    def hip_xy(self) -> np.ndarray:
        """Hip position in the body x-y plane."""
        return np.array(self.hip[:2], dtype=float)


@dataclass(frozen=True)
class BodyPose:
    """World pose of the body: position and roll/pitch/yaw (pybullet's Euler convention)."""

    x: float
    y: float
    z: float
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    @property
    def position(self) -> np.ndarray:
        """Body origin in the world."""
        return np.array([self.x, self.y, self.z], dtype=float)

    def rotation(self) -> np.ndarray:
        """3x3 rotation body -> world."""
        return rotation_rpy(self.roll, self.pitch, self.yaw)

    def to_world(self, p_body: np.ndarray) -> np.ndarray:
        """Map body-frame point(s) ``(..., 3)`` into the world."""
        return np.asarray(p_body, dtype=float) @ self.rotation().T + self.position

    def to_body(self, p_world: np.ndarray) -> np.ndarray:
        """Map world point(s) ``(..., 3)`` into the body frame."""
        return (np.asarray(p_world, dtype=float) - self.position) @ self.rotation()

    def moved(self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, **angles: float) -> "BodyPose":
        """A copy translated by (dx, dy, dz) with any of roll/pitch/yaw replaced."""
        return BodyPose(
            self.x + dx,
            self.y + dy,
            self.z + dz,
            angles.get("roll", self.roll),
            angles.get("pitch", self.pitch),
            angles.get("yaw", self.yaw),
        )

    def tilt_deg(self) -> float:
        """Largest of |roll| and |pitch|, degrees."""
        return float(np.degrees(max(abs(self.roll), abs(self.pitch))))


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix Rz(yaw) @ Ry(pitch) @ Rx(roll) (pybullet's getQuaternionFromEuler)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _walker_legs() -> tuple[LegGeometry, ...]:
    """The six legs: 0 front-left, 1 middle-left, 2 rear-left, 3 front-right, 4 middle-right,
    5 rear-right.  Hips sit on the body's long sides; front/rear arms splay by 30 degrees."""
    legs = []
    specs = [
        ("front_left", (0.5, 0.3, 0.0), 60.0),
        ("middle_left", (0.0, 0.3, 0.0), 90.0),
        ("rear_left", (-0.5, 0.3, 0.0), 120.0),
        ("front_right", (0.5, -0.3, 0.0), -60.0),
        ("middle_right", (0.0, -0.3, 0.0), -90.0),
        ("rear_right", (-0.5, -0.3, 0.0), -120.0),
    ]
    for k, (name, hip, heading) in enumerate(specs):
        legs.append(LegGeometry(index=k, name=name, hip=hip, heading=float(np.radians(heading))))
    return tuple(legs)


#: The walker's six legs.
WALKER_LEGS: tuple[LegGeometry, ...] = _walker_legs()
#: Their names, by index.
LEG_NAMES: tuple[str, ...] = tuple(leg.name for leg in WALKER_LEGS)


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) to (-pi, pi]."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def leg_fk(leg: LegGeometry, q: np.ndarray) -> np.ndarray:
    """Sole position(s) in the body frame for joints ``q = (shoulder, radial, vertical)``."""
    q = np.asarray(q, dtype=float)
    a = leg.heading + q[..., 0]
    r = q[..., 1]
    out = np.empty(q.shape[:-1] + (3,))
    out[..., 0] = leg.hip[0] + r * np.cos(a)
    out[..., 1] = leg.hip[1] + r * np.sin(a)
    out[..., 2] = leg.hip[2] - q[..., 2] - leg.foot_radius
    return out


def leg_ik(leg: LegGeometry, sole_body: np.ndarray) -> np.ndarray:
    """Joints ``(shoulder, radial, vertical)`` placing the sole at ``sole_body`` (body frame).

    Closed form; limits are *not* enforced (see :func:`joint_limits_ok`).
    """
    p = np.asarray(sole_body, dtype=float)
    dx = p[..., 0] - leg.hip[0]
    dy = p[..., 1] - leg.hip[1]
    q = np.empty(p.shape[:-1] + (3,))
    q[..., 0] = _wrap(np.arctan2(dy, dx) - leg.heading)
    q[..., 1] = np.hypot(dx, dy)
    q[..., 2] = leg.hip[2] - p[..., 2] - leg.foot_radius
    return q


def joint_limits_ok(leg: LegGeometry, q: np.ndarray, tol: float = 1e-6) -> np.ndarray | bool:
    """Whether joints ``q`` lie within the leg's limits (vectorised)."""
    q = np.asarray(q, dtype=float)
    ok = (
        (np.abs(q[..., 0]) <= leg.shoulder_limit + tol)
        & (q[..., 1] >= leg.radial_min - tol)
        & (q[..., 1] <= leg.radial_max + tol)
        & (q[..., 2] >= leg.vertical_min - tol)
        & (q[..., 2] <= leg.vertical_max + tol)
    )
    return bool(ok) if ok.ndim == 0 else ok


def foot_in_reach(leg: LegGeometry, sole_world: np.ndarray, pose: BodyPose, tol: float = 1e-6) -> np.ndarray | bool:
    """Whether world sole point(s) can be reached by ``leg`` with the body at ``pose``."""
    return joint_limits_ok(leg, leg_ik(leg, pose.to_body(sole_world)), tol)


def reach_margin(leg: LegGeometry, q: np.ndarray) -> np.ndarray:
    """Horizontal margins (metres) to each horizontal limit for joints ``q``.

    Returns ``(..., 4)``: [shoulder towards -limit, shoulder towards +limit, radial to min,
    radial to max]; shoulder margins are arc lengths at the current radius.
    """
    q = np.asarray(q, dtype=float)
    r = q[..., 1]
    return np.stack(
        [
            (q[..., 0] + leg.shoulder_limit) * r,
            (leg.shoulder_limit - q[..., 0]) * r,
            r - leg.radial_min,
            leg.radial_max - r,
        ],
        axis=-1,
    )


def neutral_foot_body(leg: LegGeometry, height: float) -> np.ndarray:
    """Body-frame sole of the neutral stance with the body ``height`` above the sole."""
    return leg_fk(leg, np.array([0.0, leg.radial_neutral, height - leg.foot_radius + leg.hip[2]]))
