"""The planner's view of a robot and a map that live in other processes.

:class:`RoverState` is the walker's pose, soles and centre of mass (measured by the sim,
or predicted after a planned move); :class:`StateView` lets :mod:`rover.gait`'s planning
functions read one as if it were a walker; :class:`RemotePerception` scans through the
sim, fuses through the mapper and keeps a local replica of the map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from tca.sdk import Module
from tca.rover.gait import GaitParams, Perception
from tca.rover.kinematics import WALKER_LEGS, BodyPose
from tca.rover.modules.wire import apply_window
from tca.rover.walker import WalkerConfig

__all__ = ["RoverState", "StateView", "RemotePerception"]


@dataclass
class RoverState:
    """The walker's pose, soles and centre of mass: measured, or predicted after a move."""

    pose: BodyPose
    soles: np.ndarray
    com: np.ndarray
    predicted: bool = False


class StateView:
    """Quacks like a :class:`~rover.walker.Walker` for rover.gait's planning functions."""

    def __init__(self) -> None:
        self.legs = WALKER_LEGS
        self.cfg = WalkerConfig()
        self.s: RoverState | None = None

    def body_pose(self) -> BodyPose:
        return self.s.pose  # type: ignore[union-attr]

    def soles_world(self) -> np.ndarray:
        return self.s.soles.copy()  # type: ignore[union-attr]

    def com_xy(self) -> np.ndarray:
        return self.s.com.copy()  # type: ignore[union-attr]


class RemotePerception(Perception):
    """Perception whose scans are the sim's (query ``rover.look``), fused by the mapper
    (query ``rover.fuse``) and read back into a local replica of the map (``rover.map_since``)."""

    def __init__(self, m: Module, params: GaitParams) -> None:
        self.m = m
        w = m.query("rover.map_since", 0, arrays="numpy")
        self.version = int(w["version"])
        super().__init__(cast(Any, None), apply_window(None, w), params)  # no scanner: the sim has it

    def refresh(self) -> dict[str, np.ndarray]:
        """Bring the replica up to date; its layers."""
        w = self.m.query("rover.map_since", self.version, arrays="numpy")
        apply_window(self.map, w)
        self.version = int(w["version"])
        return self.map.layers()

    def scan_and_fuse(self, pose: BodyPose, yaw_offset: float = 0.0,
                      tilt_deg: float | None = None) -> dict[str, np.ndarray]:
        sid = self.m.query("rover.look", {"yaw": float(yaw_offset), "tilt": float(tilt_deg or -1.0)})
        self.m.query("rover.fuse", sid)
        return self.refresh()

    def survey(self, pose: BodyPose) -> dict[str, np.ndarray]:
        return self.refresh()  # the survey is a goal of the task tree
