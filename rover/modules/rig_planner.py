"""``rover.planner`` for the single-leg rig: one step goal per rig cycle.

The cycle is one command, ``rover.rig_cycle`` (:func:`rover.single_leg.rig_cycle` does
scan, footfall, guarded swing and pull at once), so the planner only posts the goals
and watches the tilt and the distance.
"""

from __future__ import annotations


from tca.host import Part
from tca.sdk import Context, Module
from tca.rover.modules.config import TILT_LIMIT_DEG, RunConfig
from tca.rover.modules.wire import PLAN_SUMMARY, TRAVERSE, plan_summary

__all__ = ["RigPlanner"]


class RigPlanner(Part):
    """``rover.planner`` for the single-leg rig: a step goal per rig cycle (the cycle is one
    command: rover.single_leg.rig_cycle does scan, footfall, guarded swing and pull at once)."""

    name = "rover.planner"

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.root, self.goal, self.ended = 0, 0.0, ""

    def install(self, module: Module) -> None:
        """The handlers (before the module connects; once ``rover.traverse`` is handled the
        planner is ready)."""
        self.m = m = module
        m.handler("rover.step", cls="goal", format="int")(self.step)
        m.handler("rover.plan_summary", reply_format=PLAN_SUMMARY)(
            lambda _: plan_summary(0.0, 0, {}, [], self.ended, 0))
        m.handler("rover.traverse", cls="goal", format=TRAVERSE)(self.traverse)

    def traverse(self, p: dict[str, float], ctx: Context) -> None:
        self.root, self.goal = ctx.node, p["x"]
        self.m.expr_monitor(f"rover.body.tilt_deg > {TILT_LIMIT_DEG:g}", ("command", "rover.halt", "tilt"))
        self.m.expand_goal("rover.step", 1)

    def step(self, k: int) -> None:
        s = self.m.query("rover.summary")
        if s["final_pose"][0] >= self.goal:
            return
        if k > int(self.cfg.distance / 0.05) + 20:
            self.ended = "cycle limit"
            self.m.fail("cycle limit")
        self.m.execute_command("rover.rig_cycle", k)
        self.m.expand_goal("rover.step", k + 1, parent=self.root, delay_planning=True)
