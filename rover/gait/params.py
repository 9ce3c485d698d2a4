"""The step cycle's parameters: :class:`GaitParams` (metres, seconds, radians)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tca.rover.footfall import FootfallParams
from tca.rover.stability import ReachLimits

__all__ = ["GaitParams", "DEFAULT_PARAMS"]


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
    #: A stance foot that lost its contact is lowered at most this far to find the ground
    #: again (:func:`rover.gait.swing.seat_feet`), and preloaded by seat_preload.
    seat_depth: float = 0.1
    seat_preload: float = 0.003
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


DEFAULT_PARAMS = GaitParams()
"""The default parameters (frozen, so one instance serves every default argument)."""
