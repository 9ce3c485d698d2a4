"""``rover.planner`` for the walker: the traverse's task tree, planned step by step.

Goals ``rover.traverse`` / ``rover.survey`` / ``rover.step`` / ``rover.body`` and the
failure handler of ``rover.move_leg``.  Leg, footfall, swing and body choices are
:mod:`rover.gait`'s, made as :meth:`rover.gait.Gait.step` makes them (its public choice
methods); reach, clearance and stability limits are blackboard constraints every choice
is written against (a refused write rejects it).

Step k creates step k+1 with the constraint ``end(b_k.planning) <= start(s_k+1.planning)``:
it plans as soon as the body move of step k is planned, while that move executes, from
the pose it will reach.  A guarded stop, or a plan that does not fit the real pose,
fails ``rover.move_leg`` and :meth:`Planner.on_leg_failure` retries it with a new
footfall (or puts the foot back).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from typing import Any, cast

import numpy as np

from tca.host import Part
from tca.sdk import Context, Module
from tca.rover.footfall import Footfall
from tca.rover.gait import Gait, GaitParams, clip_body_target, plan_leg_swing, plan_support_shift
from tca.rover.kinematics import WALKER_LEGS, BodyPose, leg_ik
from tca.rover.modules.config import TILT_LIMIT_DEG, RunConfig
from tca.rover.modules.remote import RemotePerception, RoverState, StateView
from tca.rover.modules.wire import PLAN_SUMMARY, TRAVERSE, plan_summary, pose6
from tca.rover.stability import stability_margin

__all__ = ["Planner", "GUARDED"]

log = logging.getLogger("rover.modules")

#: The failures of ``rover.move_leg`` that the guarded-move reflex reports.
GUARDED = ("guarded_stop", "early_contact", "no_ground")


class Planner(Part):
    """``rover.planner``: see the module docstring."""

    name = "rover.planner"

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.params = GaitParams()
        self.view = StateView()
        self._perception: RemotePerception | None = None
        self._gait: Gait | None = None
        self.tag, self.root, self.goal, self.limit = "", 0, (0.0, 0.0), 0
        self.pred: RoverState | None = None
        self.x_before: dict[int, float] = {}
        self.plan_ms: dict[int, float] = {}
        self.no_progress = 0
        self.recoveries: Counter[str] = Counter()
        self.refusals: list[str] = []
        self.ended = ""

    @property
    def gait(self) -> Gait:
        """The gait state of the traverse being planned (hazards, stall, side-step, layers)."""
        if self._gait is None:
            raise RuntimeError("no traverse yet")
        return self._gait

    @property
    def perception(self) -> RemotePerception:
        if self._perception is None:
            raise RuntimeError("no traverse yet")
        return self._perception

    def constraints(self) -> dict[str, str]:
        """The rover's limits, as blackboard constraints (id -> expression)."""
        prm, c = self.params, {}
        for leg in WALKER_LEGS:
            k, lim = leg.index, leg.shoulder_limit
            c[f"rover_leg{k}_reach"] = f"{leg.radial_min} <= rover.leg.{k}.reach <= {leg.radial_max}"
            c[f"rover_leg{k}_shoulder"] = f"{-lim:.6f} <= rover.leg.{k}.shoulder <= {lim:.6f}"
        c["rover_swing_clearance"] = f"rover.swing.clearance >= {prm.swing_clearance - 1e-3:g}"
        c["rover_lift_margin"] = f"rover.lift.margin >= {0.5 * prm.margin_lift:g}"
        c["rover_step_margin"] = f"rover.step.margin >= {prm.margin_lift - 1e-3:g}"
        return c

    def install(self, module: Module) -> None:
        """The handlers but ``rover.traverse`` (before the module connects)."""
        self.m = m = module
        m.on_failure("rover.move_leg")(self.on_leg_failure)
        m.handler("rover.survey", cls="goal")(self.survey)
        m.handler("rover.step", cls="goal", format="int")(self.step)
        m.handler("rover.body", cls="goal", format="int")(self.body)
        m.handler("rover.plan_summary", reply_format=PLAN_SUMMARY)(self.summary)

    def start(self) -> None:
        """Post the constraints (once per central), then ``rover.traverse``: once it is
        handled the planner is ready."""
        have = {c["id"]: c["expr"] for c in self.m.bb.constraints()}
        for cid, expr in self.constraints().items():
            if have.get(cid) == expr:
                continue
            if cid in have:
                self.m.bb.retract(cid)
            self.m.bb.constrain(expr, id=cid)
        self.m.handler("rover.traverse", cls="goal", format=TRAVERSE)(self.traverse)

    # -- helpers ---------------------------------------------------------------------------
    def _check(self, facts: dict[str, float]) -> bool:
        """Write a choice's figures (pipelined); False if the blackboard refused one."""
        from tca.blackboard import Inconsistent

        vals = {k: float(v) if math.isfinite(float(v)) else -10.0 for k, v in facts.items()}  # NaN: refused
        pend = [self.m.bb.set(k, round(max(v, -10.0), 5), wait=False) for k, v in vals.items()]
        ok = True
        for p in pend:
            try:
                p.result(10.0)
            except Inconsistent as e:
                log.info("refused: %s", e)
                self.refusals.append(str(e))
                ok = False
        return ok

    def actual(self) -> RoverState:
        """The measured state, from the sim."""
        s = self.m.query("rover.state")
        return RoverState(BodyPose(*s["pose"]), np.array(s["soles"], dtype=float), np.array(s["com"], dtype=float))

    def _layers(self, state: RoverState) -> dict[str, np.ndarray]:
        self.view.s = state
        self.gait.layers = self.perception.refresh()
        return self.gait.layers

    def _add_ms(self, step: int, ms: float) -> None:
        self.plan_ms[step] = self.plan_ms.get(step, 0.0) + ms

    # -- goals -----------------------------------------------------------------------------
    def traverse(self, p: dict[str, float], ctx: Context) -> None:
        """Walk to (x, y): monitors, a survey, then step goals (each posts the next)."""
        self.root, self.tag, self.goal = ctx.node, f"t{ctx.node}", (p["x"], p["y"])
        state = self.actual()
        self._perception = RemotePerception(self.m, self.params)
        self.view.s = state
        self._gait = Gait(cast(Any, self.view), self._perception, self.params, y_ref=p["y"])  # the view walks like a Walker
        self.limit = int(max(p["x"] - state.pose.x, 0.0) / 0.02) + 60  # as rover.run.walk
        self.pred, self.no_progress, self.ended = None, 0, ""
        m, t = self.m, self.tag
        m.expr_monitor(f"rover.body.tilt_deg > {TILT_LIMIT_DEG:g}",
                       ("command", "rover.halt", f"body tilt over {TILT_LIMIT_DEG:g} deg"), label=f"{t}tilt")
        m.demon_monitor(("inform", "rover.contact"), setup=("rover.contact_watch", None),
                        cancel=("rover.contact_unwatch", None), label=f"{t}contact")
        m.expand_goal("rover.survey", label=f"{t}survey")
        m.expand_goal("rover.step", 1, label=f"{t}s1", delay_planning=True)

    def survey(self, _: Any) -> None:
        """Pan the scanner all round before the first step (Perception.survey's headings)."""
        for k in range(8):
            self.m.execute_command("rover.scan", {"yaw": k * math.pi / 4.0, "tilt": self.params.survey_tilt_deg})
            self.m.execute_command("rover.map", -1)

    def step(self, k: int) -> None:
        """Plan step k (leg, footfall, support shift, swing) and expand its commands; it runs
        while step k-1's body moves, from the pose that move will reach."""
        t, m = self.tag, self.m
        state = self.pred if (k > 1 and self.pred is not None) else self.actual()
        if state.predicted and state.pose.x >= self.goal[0]:
            m.wait(f"{t}s{k - 1}")  # arrived, unless the last body move fell short
            state = self.actual()
        if state.pose.x >= self.goal[0]:
            return
        for why, bad in (("step limit", k > self.limit), ("no progress", self.no_progress >= 30)):
            if bad:
                self.ended = why
                m.fail(why)
        self._layers(state)
        plan = self.plan_leg(state, k, first=True)
        if plan is None and state.predicted:  # try again once the body stands where it stops
            m.wait(f"{t}s{k - 1}")
            state = self.actual()
            self._layers(state)
            plan = self.plan_leg(state, k, first=False)
        if plan is None:
            self.ended = "stuck"
            m.fail("stuck: no leg has a footfall the limits allow")
        self.x_before[k] = state.pose.x
        m.execute_command("rover.scan", {"yaw": 0.0, "tilt": -1.0})
        m.execute_command("rover.map", -1)
        m.execute_command("rover.move_leg", plan)
        m.expand_goal("rover.body", k, label=f"{t}b{k}", delay_planning=True)
        m.expand_goal("rover.step", k + 1, label=f"{t}s{k + 1}", parent=self.root,
                      constraints=[f"end({t}b{k}.planning) <= start({t}s{k + 1}.planning)"])

    def body(self, k: int) -> None:
        """Plan the body move of step k on the measured state (the stability LP)."""
        g = self.gait
        state = self.actual()
        self._layers(state)
        t0 = time.perf_counter()
        planned = g.plan_body_target()
        self._add_ms(k, (time.perf_counter() - t0) * 1e3)
        if planned is not None and not self._check({"rover.step.margin": planned[1]}):
            planned = None
        target = self._reachable(state, planned[0]) if planned is not None else state.pose
        self.m.execute_command("rover.move_body", {"step": k, "move": planned is not None, "target": pose6(target)})
        dx = target.x - self.x_before.get(k, state.pose.x)
        g.record_advance(dx)  # as Gait.step, on the planned advance
        self.no_progress = self.no_progress + 1 if dx < 0.005 else 0
        d = np.array([target.x - state.pose.x, target.y - state.pose.y])
        self.pred = RoverState(target, state.soles, state.com + d, predicted=True)

    @staticmethod
    def _reachable(state: RoverState, target: BodyPose) -> BodyPose:
        """The part of a body move the stance legs allow, shortened as execute_body_move
        would (so the sim runs all of the command and the prediction holds)."""
        clipped = clip_body_target(WALKER_LEGS, state.pose, target, state.soles)
        return clipped if clipped is not None else state.pose

    # -- leg choice (Gait.step's choice, with the limits checked in the blackboard) ----------
    def plan_leg(self, state: RoverState, step: int, first: bool) -> dict[str, Any] | None:
        """The next leg move from ``state`` (leg, footfall, support shift, swing) as the
        ``rover.move_leg`` message; a leg whose plan the blackboard refuses is passed over."""
        g = self.gait
        self.view.s = state
        order = g.leg_order(state.pose, state.soles, state.com, update_sidestep=first)
        cache: dict[int, Footfall | None] = {}
        while order:
            choice, ms = g.choose_leg_and_footfall(order, state.pose, state.soles, cache)
            self._add_ms(step, ms)
            if choice is None:
                return None
            plan = self._finish(choice[0], choice[1], state, step)
            if plan is not None:
                return plan
            order.remove(choice[0])
        return None

    def _finish(self, k: int, ff: Footfall, state: RoverState, step: int) -> dict[str, Any] | None:
        """Support shift (as Gait._secure_support), swing QP, limit checks; None if refused."""
        g, prm = self.gait, self.params
        pose, soles, com = state.pose, state.soles, state.com
        others = [j for j in range(len(WALKER_LEGS)) if j != k]
        t0 = time.perf_counter()
        margin, mv = plan_support_shift(WALKER_LEGS, pose, com, soles, k, prm)
        shift = None
        if mv is not None:
            pose, com = pose.moved(dx=mv.dx, dy=mv.dy), com + mv.delta
            shift = pose6(pose)
            margin = stability_margin(soles[others, :2], com)
            if math.hypot(mv.dx, mv.dy) > 0.01:
                ff2, ms = g.find_footfall(k, pose, soles[k], soles)
                self._add_ms(step, ms)
                ff = ff2 if ff2 is not None else ff
        self._add_ms(step, (time.perf_counter() - t0) * 1e3)
        msg = self._swing_msg(step, k, ff, RoverState(pose, soles, com), soles[k] + [0.0, 0.0, prm.lift],
                              soles[k], {"rover.lift.margin": margin})
        if msg is not None:
            msg.update(shift=shift, margin=float(margin))
        return msg

    def _swing_msg(self, step: int, k: int, ff: Footfall, state: RoverState, here: np.ndarray,
                   sole0: np.ndarray, extra: dict[str, float] | None = None,
                   put_back: bool = False) -> dict[str, Any] | None:
        """Plan the swing from ``here`` to ``ff`` (clearance QP) and check the reach and the
        clearance in the blackboard; the ``rover.move_leg`` message, or None if refused."""
        g, leg = self.gait, WALKER_LEGS[k]
        t0 = time.perf_counter()
        swing = plan_leg_swing(g.layers, self.perception.map, leg, np.asarray(here, dtype=float), ff, g.hazards,
                               self.params)
        q = leg_ik(leg, state.pose.to_body(ff.xyz))
        self._add_ms(step, (time.perf_counter() - t0) * 1e3)
        facts = {f"rover.leg.{k}.reach": q[1], f"rover.leg.{k}.shoulder": q[0],
                 "rover.swing.clearance": swing.min_clearance, **(extra or {})}
        if not put_back and not self._check(facts):
            return None
        xyz = np.asarray(swing.xyz, dtype=float).reshape(-1, 3).tolist()
        return {"step": int(step), "leg": int(k), "target": [float(ff.x), float(ff.y), float(ff.z)],
                "score": float(ff.score), "put_back": bool(put_back), "margin": None, "shift": None,
                "plan_pose": pose6(state.pose), "sole0": [float(v) for v in sole0], "nswing": len(xyz), "swing": xyz}

    # -- failures --------------------------------------------------------------------------
    def on_leg_failure(self, f: dict[str, Any]) -> dict[str, Any]:
        """A leg move failed.  After a guarded stop: mark the hazard (as Gait._swing_leg) and
        retry with a new footfall chosen from where the foot stopped, or put the foot back;
        after a plan that did not fit the real pose: replan from the measured state."""
        d = f.get("data") or {}
        reason, step = d.get("reason", ""), int(d.get("step") or 0)
        g, prm = self.gait, self.params
        if reason in GUARDED:
            self.recoveries[reason] += 1
            g.add_stop_hazards(reason, d.get("contact") or None, d["sole"][2], d["target"])
            if d.get("put_back"):
                self.ended = "stuck_in_air"
                return {"action": "bypass", "reason": "the foot cannot go back either"}
            k, sole0 = int(d["leg"]), np.array(d["sole0"], dtype=float)
            state = self.actual()
            self._layers(state)
            here = state.soles[k]
            msg = None
            if f["retries"] + 1 <= prm.max_retries:
                target, ms = g.choose_footfall_for(k, state.pose, here, state.soles)
                self._add_ms(step, ms)
                if target is not None:
                    msg = self._swing_msg(step, k, target, state, here, sole0)
            if msg is None:  # nothing better: back to the lift-off spot, which held before
                back = Footfall(k, float(sole0[0]), float(sole0[1]), float(sole0[2]), 0.0, {"put_back": 1.0})
                msg = self._swing_msg(step, k, back, state, here, sole0, put_back=True)
                self.recoveries["put_back"] += 1
            assert msg is not None
            why = "foot put back" if msg["put_back"] else "new footfall after a guarded stop"
            return {"action": "retry", "data": msg, "reason": why}
        if reason in ("pose_changed", "out_of_reach", "unstable") and f["retries"] < 3:
            self.recoveries[reason] += 1
            state = self.actual()
            self._layers(state)
            plan = self.plan_leg(state, step, first=False)
            if plan is not None:
                return {"action": "retry", "data": plan, "reason": f"replanned after {reason}"}
        self.ended = self.ended or reason or "leg move failed"
        return {"action": "bypass"}

    def summary(self, _: Any) -> dict[str, Any]:
        ms = list(self.plan_ms.values())
        return plan_summary(round(float(np.mean(ms)), 3) if ms else 0.0, len(ms), dict(self.recoveries),
                            self.refusals, self.ended, len(self._gait.hazards) if self._gait else 0)
