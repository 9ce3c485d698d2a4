"""The step state machine: :class:`Gait`, one deliberate one-leg-at-a-time step per call.

One step: scan and fuse, choose a leg and its footfall, shift the body if the other feet
hold it too close to their polygon's edge, swing the leg with the guarded move (a stop
marks a hazard and leads to a new footfall from where the foot stopped; if no new
footfall works the foot goes back where it was), then move the body.

The choices are public methods so that a planner that runs the cycle as separate
commands (:mod:`rover.modules.planner`) makes them exactly as :meth:`Gait.step` does:
:meth:`Gait.leg_order`, :meth:`Gait.choose_leg_and_footfall`, :meth:`Gait.find_footfall`,
:meth:`Gait.choose_footfall_for`, :meth:`Gait.plan_body_target`, :meth:`Gait.record_advance`
and :meth:`Gait.add_stop_hazards`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from tca.rover.footfall import Footfall
from tca.rover.gait.body import execute_body_move, plan_body, plan_support_shift
from tca.rover.gait.hazards import Hazard, avoid_points, stop_hazards
from tca.rover.gait.leg_choice import advance_limit, choose_footfall, choose_leg, nominal_foothold
from tca.rover.gait.params import DEFAULT_PARAMS, GaitParams
from tca.rover.gait.perception import Perception
from tca.rover.gait.swing import execute_swing, lift_leg, plan_leg_swing
from tca.rover.kinematics import BodyPose, LegGeometry
from tca.rover.stability import stability_margin

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.walker import Walker

__all__ = ["StepReport", "Gait"]


@dataclass
class StepReport:
    """What one step of the cycle did."""

    leg: int
    ok: bool
    reason: str
    footfall: Footfall | None
    attempts: int
    guarded_stops: int
    body_dx: float
    pose: BodyPose
    fell: bool = False
    plan_ms: float = 0.0
    sim_steps: int = 0
    min_clearance: float = float("nan")
    margin: float = float("nan")


class Gait:
    """The deliberate one-leg-at-a-time step cycle on a :class:`~rover.walker.Walker`.

    ``step()`` runs one cycle: scan, fuse, choose a leg and its footfall, swing it with the
    guarded move (re-choosing the footfall after a guarded stop), then move the body.
    """

    def __init__(self, walker: "Walker", perception: Perception, params: GaitParams = DEFAULT_PARAMS,
                 y_ref: float | None = 0.0) -> None:
        self.walker = walker
        self.perception = perception
        self.params = params
        self.y_ref = y_ref
        self.hazards: list[Hazard] = []
        self.footfalls: list[Footfall] = []
        self.path_xy: list[tuple[float, float]] = []
        self.plan_ms: list[float] = []
        self.guarded_stops = 0
        self.collisions = 0
        self.fell = False
        self.steps = 0
        self.failed_legs: set[int] = set()
        #: Consecutive steps without progress (relaxed footfall limits from stall_steps on).
        self.stalled = 0
        #: Side-step goal (y_ref, until_x) while walking round a blockage, or None.
        self.sidestep: tuple[float, float] | None = None
        self._sidestep_tries = 0
        pose = walker.body_pose()
        self.path_xy.append((pose.x, pose.y))
        self.layers = perception.survey(pose)
        #: Hook called as ``before_swing(gait, leg, footfall)`` (tests put obstacles there).
        self.before_swing: Callable[["Gait", int, Footfall], None] | None = None

    # -- the state the choices depend on -----------------------------------------------------
    def update_sidestep(self, pose: BodyPose, bottleneck: int) -> None:
        """Walk round a blockage: after ``2 * stall_steps`` steps without progress, steer
        the body ``sidestep`` sideways towards the blocked leg's side (which lets that leg
        reach past the obstacle), the other way on the next try; forget the side-step once
        the body has passed the place by ``sidestep_length``."""
        prm = self.params
        if self.sidestep is not None and pose.x >= self.sidestep[1]:
            self.sidestep = None
            self._sidestep_tries = 0
        if self.stalled >= 2 * prm.stall_steps:
            hip_y = self.walker.legs[bottleneck].hip[1]
            side = -1.0 if hip_y < 0 else 1.0
            if self._sidestep_tries % 2 == 1:
                side = -side
            base = self.y_ref if self.y_ref is not None else pose.y
            self.sidestep = (base + side * prm.sidestep, pose.x + prm.sidestep_length)
            self._sidestep_tries += 1
            self.stalled = prm.stall_steps  # stay relaxed; give the new side a few steps

    def record_advance(self, dx: float) -> None:
        """Count a step that advanced the body less than ``stall_dx`` as a stall (any
        other step ends the stall)."""
        self.stalled = self.stalled + 1 if dx < self.params.stall_dx else 0

    def current_params(self) -> GaitParams:
        """The gait parameters in force: relaxed footfall limits after a stall."""
        if self.stalled >= self.params.stall_steps:
            return replace(self.params, footfall=self.params.relaxed_footfall)
        return self.params

    def avoid_points(self, k: int, soles: np.ndarray) -> list[tuple[float, ...]]:
        """What leg k's footfall keeps clear of: the other feet and the hazards."""
        pts: list[tuple[float, ...]] = [(float(soles[j, 0]), float(soles[j, 1]))
                                        for j in range(len(self.walker.legs)) if j != k]
        return pts + avoid_points(self.hazards, self.params.hazard_avoid_radius)

    def add_stop_hazards(self, reason: str, contact: Sequence[float] | None, sole_z: float,
                         target: Sequence[float]) -> None:
        """Remember where a guarded move of a leg heading for ``target`` stopped."""
        self.hazards.extend(stop_hazards(reason, contact, sole_z, target, self.params.hazard_height))

    def body_y_ref(self) -> float | None:
        """The lateral line the body steers to: the side-step's while walking round a blockage."""
        return self.sidestep[0] if self.sidestep is not None else self.y_ref

    # -- choices -------------------------------------------------------------------------
    def footfall_gain(self, k: int, ff: Footfall, pose: BodyPose, soles: np.ndarray) -> float:
        """How much further the body could advance with leg k at ``ff`` instead of where it is."""
        leg = self.walker.legs[k]
        return (advance_limit(leg, np.array([ff.x, ff.y]), pose, self.params.reach)
                - advance_limit(leg, soles[k], pose, self.params.reach))

    def choose_footfall_for(self, k: int, pose: BodyPose, sole: np.ndarray, soles: np.ndarray,
                            forward: float | None = None) -> tuple[Footfall | None, float]:
        """:func:`~rover.gait.leg_choice.choose_footfall` for leg k (now at ``sole``) on this
        gait's map layers, keeping clear of :meth:`avoid_points`, with the limits in force;
        (footfall or None, milliseconds)."""
        t0 = time.perf_counter()
        ff = choose_footfall(self.layers, self.perception.map, self.walker.legs[k], pose, sole,
                             self.avoid_points(k, soles), self.current_params(), forward)
        return ff, (time.perf_counter() - t0) * 1e3

    def find_footfall(self, k: int, pose: BodyPose, sole: np.ndarray,
                      soles: np.ndarray) -> tuple[Footfall | None, float]:
        """Footfall for leg k, nearer the neutral stance and looking at the region if it is
        unmapped; (footfall or None, milliseconds)."""
        leg = self.walker.legs[k]
        ms = 0.0
        for forward in (self.params.step_forward, 0.5 * self.params.step_forward, 0.0):
            for look in (False, True):
                if look:
                    self.layers = self.perception.look_at(pose, nominal_foothold(leg, pose, self.params, forward))
                ff, dt = self.choose_footfall_for(k, pose, sole, soles, forward)
                ms += dt
                if ff is not None:
                    return ff, ms
        return None, ms

    def leg_order(self, pose: BodyPose, soles: np.ndarray, com_xy: np.ndarray,
                  update_sidestep: bool = True) -> list[int]:
        """The legs in the order to try them (:func:`~rover.gait.leg_choice.choose_leg`'s),
        a leg that just failed to find any foothold last; first the side-step is updated
        from the bottleneck leg (unless ``update_sidestep`` is false)."""
        order = choose_leg(self.walker.legs, soles, pose, com_xy, self.params, exclude=())
        if update_sidestep:
            self.update_sidestep(pose, order[0] if order else 0)
        return [k for k in order if k not in self.failed_legs] + [k for k in order if k in self.failed_legs]

    def choose_leg_and_footfall(self, order: Sequence[int], pose: BodyPose, soles: np.ndarray,
                                cache: dict[int, Footfall | None] | None = None,
                                ) -> tuple[tuple[int, Footfall] | None, float]:
        """The leg to swing and its footfall: the first leg of ``order`` whose new foothold
        lets the body advance at least ``min_gain`` further; if none does, the best of the
        rest (so a leg blocking another's way can move first).  ``cache`` keeps each leg's
        footfall across calls from the same state.  ((leg, footfall) or None, milliseconds)."""
        prm = self.params
        found: dict[int, Footfall | None] = {} if cache is None else cache
        ms = 0.0
        fallback: tuple[float, int, Footfall] | None = None
        for rank, k in enumerate(order):
            if k not in found:
                found[k], dt = self.find_footfall(k, pose, soles[k], soles)
                ms += dt
            ff = found[k]
            if ff is None:
                self.failed_legs.add(k)
                continue
            self.failed_legs.discard(k)
            gain = self.footfall_gain(k, ff, pose, soles)
            if gain < prm.min_gain and rank == 0:
                # The bottleneck leg cannot get ahead: look at its region (behind a rock the
                # map may have only a shadow) and try again.
                self.layers = self.perception.look_at(pose, nominal_foothold(self.walker.legs[k], pose, prm))
                ff2, dt = self.choose_footfall_for(k, pose, soles[k], soles)
                ms += dt
                if ff2 is not None and self.footfall_gain(k, ff2, pose, soles) > gain:
                    ff, gain = ff2, self.footfall_gain(k, ff2, pose, soles)
                    found[k] = ff
            if gain >= prm.min_gain:
                return (k, ff), ms
            if fallback is None or gain > fallback[0]:
                fallback = (gain, k, ff)
        return ((fallback[1], fallback[2]) if fallback is not None else None), ms

    def plan_body_target(self) -> tuple[BodyPose, float, float] | None:
        """:func:`~rover.gait.body.plan_body` from the walker's state towards :meth:`body_y_ref`."""
        return plan_body(self.walker, self.layers, self.perception.map, self.params, self.body_y_ref())

    # -- the cycle -----------------------------------------------------------------------
    def step(self) -> StepReport:
        """One cycle of the deliberate gait (see the class docstring)."""
        w = self.walker
        prm = self.params
        sim0 = w.sim_steps
        pose = w.body_pose()
        self.layers = self.perception.scan_and_fuse(pose)
        soles = w.soles_world()
        order = self.leg_order(pose, soles, w.com_xy())
        x_before = pose.x
        choice, t_plan = self.choose_leg_and_footfall(order, pose, soles)
        if choice is None:
            return StepReport(-1, False, "stuck", None, 0, 0, 0.0, w.body_pose(), plan_ms=t_plan,
                              sim_steps=w.sim_steps - sim0)
        k, ff = choice
        leg = w.legs[k]
        t0 = time.perf_counter()
        self._secure_support(k)
        t_plan += (time.perf_counter() - t0) * 1e3
        soles = w.soles_world()
        sole0 = soles[k].copy()
        moved = w.body_pose()
        if np.hypot(moved.x - pose.x, moved.y - pose.y) > 0.01:
            ff2, ms = self.find_footfall(k, moved, sole0, soles)
            t_plan += ms
            if ff2 is not None:
                ff = ff2
        report = self._swing_leg(k, leg, ff, sole0)
        t_plan += report.plan_ms
        if report.reason == "stuck_in_air":
            report.plan_ms = t_plan
            report.sim_steps = w.sim_steps - sim0
            return report
        if report.fell:
            self.fell = True
            report.sim_steps = w.sim_steps - sim0
            return report
        # Body move (after success, or after putting the foot back).
        t0 = time.perf_counter()
        planned = self.plan_body_target()
        t_plan += (time.perf_counter() - t0) * 1e3
        if planned is not None:
            target, margin, _ = planned
            bo = execute_body_move(w, target, prm)
            report.margin = margin
            if not bo.ok:
                self.fell = True
                report.fell = True
                report.ok = False
                report.reason = "fall"
        pose = w.body_pose()
        if w.body_touching():
            self.collisions += 1
        self.path_xy.append((pose.x, pose.y))
        report.body_dx = pose.x - x_before
        self.record_advance(report.body_dx)
        report.pose = pose
        report.plan_ms = t_plan
        report.sim_steps = w.sim_steps - sim0
        self.plan_ms.append(t_plan)
        self.steps += 1
        return report

    def _secure_support(self, k: int) -> float:
        """Before lifting leg k: if the other feet's support margin is below
        ``margin_lift``, shift the body (LP) to restore it.  Returns the margin."""
        w = self.walker
        pose = w.body_pose()
        margin, mv = plan_support_shift(w.legs, pose, w.com_xy(), w.soles_world(), k, self.params)
        if mv is None:
            return margin
        execute_body_move(w, pose.moved(dx=mv.dx, dy=mv.dy), self.params)
        others = [j for j in range(len(w.legs)) if j != k]
        return stability_margin(w.soles_world()[others, :2], w.com_xy())

    def _swing_leg(self, k: int, leg: LegGeometry, ff: Footfall, sole0: np.ndarray) -> StepReport:
        """Lift leg k, swing it to ``ff`` (re-choosing after guarded stops), or put it back."""
        w = self.walker
        prm = self.params
        t_plan = 0.0
        stops = 0
        attempts = 0
        min_clear = float("nan")
        lifted = lift_leg(w, k, prm.lift, prm)
        if not lifted.ok:
            return StepReport(k, False, "fall", ff, 0, 0, 0.0, w.body_pose(), fell=True)
        target: Footfall | None = ff
        put_back = False
        while True:
            attempts += 1
            here = w.soles_world()[k]
            if target is None:
                # Nothing better: return to the lift-off spot, which held before.
                target = Footfall(k, float(sole0[0]), float(sole0[1]), float(sole0[2]), 0.0, {"put_back": 1.0})
                put_back = True
            if self.before_swing is not None:
                self.before_swing(self, k, target)
            t0 = time.perf_counter()
            plan = plan_leg_swing(self.layers, self.perception.map, leg, here, target, self.hazards, prm)
            t_plan += (time.perf_counter() - t0) * 1e3
            min_clear = plan.min_clearance
            out = execute_swing(w, k, plan, target, prm)
            if out.reason == "fall":
                return StepReport(k, False, "fall", target, attempts, stops, 0.0, w.body_pose(),
                                  fell=True, plan_ms=t_plan)
            if out.ok:
                if not put_back:
                    self.footfalls.append(target)
                return StepReport(k, not put_back, "ok" if not put_back else "put_back", target,
                                  attempts, stops, 0.0, w.body_pose(), plan_ms=t_plan,
                                  min_clearance=min_clear)
            # Guarded-move failure: remember where, back off upwards, choose again.
            stops += 1
            self.guarded_stops += 1
            self.add_stop_hazards(out.reason, out.contact, out.sole[2], (target.x, target.y, target.z))
            lift_leg(w, k, 0.06, prm)
            if attempts > prm.max_retries or put_back:
                if put_back:
                    return StepReport(k, False, "stuck_in_air", target, attempts, stops, 0.0,
                                      w.body_pose(), plan_ms=t_plan)
                target = None
                continue
            soles = w.soles_world()
            target, ms = self.choose_footfall_for(k, w.body_pose(), soles[k], soles)
            t_plan += ms
