"""Module ``hero.battery``: a monitor on the fact ``hero.battery``, whether the charge
suffices for a plan (as a blackboard constraint, ``hero.battery.suffices``), the charge a
tour requires, and the goal ``hero.recharge``. The battery model is :mod:`hero.battery`."""
from __future__ import annotations

import itertools
from typing import Any

from tca.errors import TaskFailed, TcaError

from .part import RESERVE, Part
from . import wire as w

__all__ = ["BatteryModule", "LOW"]

LOW = 0.25              # battery fraction that counts as low


class BatteryModule(Part):
    """``hero.battery``: a monitor on ``hero.battery``, the charge-suffices estimate as
    blackboard constraints, and the recharge goal."""

    name = "hero.battery"

    def setup(self) -> None:
        from ..battery import Battery

        self.model = Battery()
        self.n = itertools.count()
        m = self.m
        m.handler("hero.battery.low", cls="inform")(self.low)
        m.handler("hero.battery.suffices", format=w.BATTERY_SUFFICES, reply_format=w.BATTERY_SUFFICES_REPLY)(
            lambda d: w.energy(self.suffices(d["length"], d["arm_uses"])))
        m.handler("hero.battery.required", format=w.BATTERY_REQUIRED, reply_format=w.BATTERY_REQUIRED_REPLY)(
            self.required)
        m.handler("hero.recharge", cls="goal", format=w.RECHARGE)(self.recharge)
        m.handler("hero.battery.docked", cls="command", format=w.BATTERY_DOCKED)(self.docked)

    def start(self) -> None:
        self.m.expr_monitor(f"hero.battery < {LOW}", ("inform", "hero.battery.low"), max_fires=None, parent=0,
                            label="battery_watch")

    def need(self, length: float, arm_uses: int = 2, dwell: float = 0.0) -> float:
        return self.model.estimate_needed(max(0.0, length), arm_uses=arm_uses, dwell=dwell) / self.model.capacity

    def suffices(self, length: float, arm_uses: int = 2, dwell: float = 0.0) -> dict[str, Any]:
        """Constrain ``hero.plan.energy + RESERVE <= hero.battery``, then write the plan's
        energy: a rejection means the charge does not suffice."""
        from tca.blackboard import Inconsistent

        need = round(self.need(length, arm_uses, dwell), 4)
        with self.lock:
            try:
                self.m.bb.delete("hero.plan.energy")
            except (KeyError, TcaError):
                pass
            cid = self.m.bb.constrain(f"hero.plan.energy + {RESERVE} <= hero.battery", id=f"plan_energy_{next(self.n)}")
            try:
                hi = self.m.bb.bounds("hero.plan.energy")[1]
                try:
                    self.m.bb.set("hero.plan.energy", need)
                    ok, conflict = True, []
                except Inconsistent as e:
                    ok, conflict = False, [c.get("expr") or c.get("key") for c in e.conflict]
            finally:
                self.m.bb.retract(cid)
        return {"suffices": ok, "need": need, "may_use": hi, "length": length, "conflict": conflict,
                "charge": self.fact("hero.battery")}

    def low(self, _: Any = None) -> None:
        """The battery monitor fired: does the charge still cover the current plan?"""
        length = float(self.fact("hero.plan.length", 0.0) or 0.0)
        t = self.fact("hero.battery.t")
        r = self.suffices(length)
        if r["suffices"]:
            self.trace("battery", f"battery low ({r['charge']:.0%}): the charge suffices, continue",
                       f"hero.plan.energy = {r['need']:.3f} for the {length:.1f} m left is accepted under "
                       f"hero.plan.energy + {RESERVE} <= hero.battery", beat="battery_low_continue", t=t, **r)
            self.m.inform("hero.sim.ack", {"kind": "battery", "value": None})  # the clock may go on
        else:
            self.trace("battery", f"battery low ({r['charge']:.0%}): the charge does not suffice",
                       f"the blackboard refused hero.plan.energy = {r['need']:.3f}: {r['conflict']}",
                       beat="battery_low_recharge", t=t, **r)
            self.m.inform("hero.task.battery", w.energy(r))  # the task acknowledges once it re-prioritized

    def required(self, d: dict[str, Any]) -> dict[str, Any]:
        return {"fraction": float(min(1.0, self.need(d["length"], d["arm_uses"]) + RESERVE + 0.05))}

    def recharge(self, d: dict[str, Any]) -> None:
        """Go to the charger, dock, charge until ``until``."""
        from ..world import PLACES

        k = f"{d['root']}x{next(self.n)}_dock"
        self.m.expand_goal("hero.face", {"to": w.xy(PLACES["dock"]), "root": d["root"]})
        self.m.expand_goal("hero.goto", w.goto(k, d["root"], "dock", PLACES["dock"]), label=k, delay_planning=True)
        self.m.execute_command("hero.dock")
        self.m.execute_command("hero.battery.docked", d)
        self.m.execute_command("hero.charge", {"until": d["until"], "max_s": d["max_s"], "hold": d["hold"]})

    def docked(self, d: dict[str, Any]) -> None:
        st = self.state()
        if not st["docked"]:
            raise TaskFailed("not on the dock", {"dock": True})
        self.trace("battery", f"docked, charging from {st['battery']:.0%} to {d['until']:.0%}", d.get("reason", ""),
                   beat="docked_charging")
        self.ask("hero.sim.milestone", {"name": "docked", "t": st["t"]})
