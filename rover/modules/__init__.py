"""The rover as tca modules, one process each: ``python -m tca.rover.modules sim|mapper|planner ...``.

A package; every name is importable from ``rover.modules`` as before the split.

* :mod:`rover.modules.sim` -- ``rover.sim``: the world and the robot's body (the only
  process with pybullet): the walker (or the single-leg rig) and the laser scanner, the
  motions with the **guarded-move reflex**, ``rover.halt``;
* :mod:`rover.modules.mapper` -- ``rover.mapper``: the elevation map, fused from the sim's
  scans and shipped to the planner as windows of changed cells;
* :mod:`rover.modules.planner` -- ``rover.planner`` for the walker: goals ``rover.traverse``
  / ``rover.survey`` / ``rover.step`` / ``rover.body`` and the failure handler of
  ``rover.move_leg``; :mod:`rover.modules.rig_planner` -- the same for the single-leg rig;
* shared: :mod:`rover.modules.config` (:class:`RunConfig`), :mod:`rover.modules.wire` (message
  formats, :func:`map_window` / :func:`apply_window`), :mod:`rover.modules.remote` (the
  planner's view of the sim's robot and the mapper's map), :mod:`rover.modules.entry`
  (:func:`main`).

Task tree of one traverse (labels ``t<root>...``)::

    rover.traverse (x, y)
      monitor expr  rover.body.tilt_deg > 15  -> command rover.halt
      monitor demon leg contact (fired by the sim's reflex) -> inform rover.contact
      rover.survey -> 8 x (rover.scan, rover.map)
      rover.step k  (planned while step k-1's body moves, from the pose it will reach)
        rover.scan, rover.map, rover.move_leg, rover.body k (delay planning) -> rover.move_body

Step k creates step k+1 with the constraint ``end(b_k.planning) <= start(s_k+1.planning)``:
it plans as soon as the body move of step k is planned, while that move executes.  The
sim checks a plan against the real pose before it lifts a leg; a mismatch, or a guarded
stop, fails ``rover.move_leg`` and the planner's failure handler retries it with a new
footfall (or puts the foot back).
"""

from __future__ import annotations

from tca.rover.modules.config import TILT_LIMIT_DEG, RunConfig
from tca.rover.modules.entry import main, parse
from tca.rover.modules.mapper import Mapper
from tca.rover.modules.planner import GUARDED, Planner
from tca.rover.modules.remote import RemotePerception, RoverState, StateView
from tca.rover.modules.rig_planner import RigPlanner
from tca.rover.modules.sim import MIN_LIFT_MARGIN, Halted, Sim, SimWalker
from tca.rover.modules.wire import (BODY, POINTS, SCAN_REQ, STATE, WINDOW, apply_window, map_window, points_msg,
                                points_of, pose6)

__all__ = ["RunConfig", "Sim", "Mapper", "Planner", "map_window", "apply_window", "main",
           "RigPlanner", "RoverState", "StateView", "RemotePerception", "SimWalker", "Halted", "parse",
           "SCAN_REQ", "STATE", "POINTS", "WINDOW", "BODY", "TILT_LIMIT_DEG", "GUARDED", "MIN_LIFT_MARGIN",
           "points_msg", "points_of", "pose6"]
