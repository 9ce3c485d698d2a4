"""The deliberate step cycle of the walker: scan -> fuse -> footfall -> swing -> body move.

A package; every name is importable from ``rover.gait`` as before the split.  Each stage
is a pure function or a small class so that a tca module can wrap it as one message
handler:

* :mod:`rover.gait.params` -- :class:`GaitParams`;
* :mod:`rover.gait.hazards` -- :class:`Hazard`: where a guarded move met something the
  map did not show;
* :mod:`rover.gait.perception` -- :class:`Perception`: ``scan`` (laser), ``fuse``
  (elevation map), ``survey`` and ``look_at`` (point the scanner head at a place it has
  not seen);
* :mod:`rover.gait.leg_choice` -- :func:`choose_leg` (the stance leg whose reach limits
  the body's advance most) and :func:`choose_footfall` (best map cell in reach whose
  straight swing path stays in reach, :mod:`rover.footfall`);
* :mod:`rover.gait.swing` -- :func:`swing_profile` + :func:`plan_leg_swing` (the clearance
  QP, :mod:`rover.clearance`) and :func:`execute_swing` (lift, transfer and lower the leg in
  pybullet with the **guarded-move reflex**);
* :mod:`rover.gait.body` -- :func:`plan_body` + :func:`execute_body_move`: the stability LP
  (:mod:`rover.stability`) and a quasi-static body move with all feet planted;
* :mod:`rover.gait.cycle` -- :class:`Gait`, the step state machine that strings them together.

Leg choice is a free gait, one leg at a time: the leg whose planted foot limits the
body's advance most swings first, unless its best foothold would not let the body
advance (then the scanner looks at its region, and other legs are tried).  Every body
move keeps the centre of mass ``margin_lift`` inside the polygon of every five-foot
subset, so whichever leg lifts next the walker stays statically stable.  After a few
steps without progress the footfall limits are relaxed until the body moves again.
A guarded-move failure marks the contact as a hazard (kept clear of by later footfalls
and swings) and leads to a new footfall from where the foot stopped; if no new footfall
works the foot goes back where it was.
"""

from __future__ import annotations

from tca.rover.gait.body import (
    BodyOutcome,
    body_height_target,
    body_pitch_target,
    clip_body_target,
    execute_body_move,
    plan_body,
    plan_support_shift,
    stance_joints,
    within_limits,
)
from tca.rover.gait.cycle import Gait, StepReport
from tca.rover.gait.hazards import Hazard, avoid_points, stop_hazards
from tca.rover.gait.leg_choice import advance_limit, choose_footfall, choose_leg, nominal_foothold
from tca.rover.gait.params import GaitParams
from tca.rover.gait.perception import Perception
from tca.rover.gait.swing import SwingOutcome, execute_swing, lift_leg, plan_leg_swing, swing_profile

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
    "plan_support_shift",
    "stance_joints",
    "within_limits",
    "clip_body_target",
    "execute_body_move",
    "stop_hazards",
    "avoid_points",
    "Gait",
]
