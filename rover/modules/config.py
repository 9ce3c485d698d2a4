"""What every rover module of one run is started with: :class:`RunConfig`, and the run's limits."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["RunConfig", "TILT_LIMIT_DEG"]

#: The planners' tilt monitor halts the sim when the body tilts more than this (degrees).
TILT_LIMIT_DEG = 15.0


@dataclass(frozen=True)
class RunConfig:
    """What every rover module of one run is started with."""

    terrain: str = "flat"
    seed: int = 0
    distance: float = 5.0
    testbed: str = "walker"
    start_x: float = 1.0
