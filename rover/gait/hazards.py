"""Hazards: places where a guarded move met something the map did not show.

Later footfalls keep clear of them (:func:`avoid_points`) and swings pass over them
(:func:`rover.gait.swing.swing_profile`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

__all__ = ["Hazard", "stop_hazards", "avoid_points"]


@dataclass(frozen=True)
class Hazard:
    """A place where a guarded move met something the map did not show."""

    x: float
    y: float
    z: float


def stop_hazards(reason: str, contact: Sequence[float] | None, sole_z: float, target: Sequence[float],
                 height: float) -> list[Hazard]:
    """The hazards a guarded stop marks: the contact (or, without one, the target), assumed
    ``height`` taller than the higher of the contact and the stopped sole; after
    ``no_ground`` the target itself too."""
    cp = contact if contact is not None else target
    out = [Hazard(float(cp[0]), float(cp[1]), float(max(cp[2], sole_z) + height))]
    if reason == "no_ground":
        out.append(Hazard(float(target[0]), float(target[1]), float(target[2])))
    return out


def avoid_points(hazards: Sequence[Hazard], radius: float) -> list[tuple[float, float, float]]:
    """The hazards as footfall avoid points ``(x, y, radius)`` (see :func:`rover.footfall.score_cells`)."""
    return [(h.x, h.y, radius) for h in hazards]
