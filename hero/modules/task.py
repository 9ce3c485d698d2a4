"""Module ``hero.task``: the mission -- it forms the goals (collect each cup, deliver the
printout, park it, recharge), expands them, decides who gets the base (closer cup first, the
printer above cups) and handles failures that reach a top-level goal.

The scheduling itself (ranks, suspending and resuming, re-prioritizing) is the
:class:`hero.modules.agenda.Agenda` it is built on.
"""
from __future__ import annotations

import threading
from typing import Any

from .agenda import DOOR_CLOSED, GRIPPER_BUSY, Agenda, Root
from . import wire as w

__all__ = ["Task", "STAND_OFF"]

STAND_OFF = 0.45        # m from an object's centre to where the robot stands to handle it


class Task(Agenda):
    """``hero.task``: forms goals, orders them (closer cup first, the printer above cups) by
    decisions on ``hero.base`` and by suspending and resuming trees, re-prioritizes when the
    door is closed or the charge does not suffice."""

    name = "hero.task"
    capacity = 3

    def setup(self) -> None:
        self.setup_agenda()
        m = self.m
        m.handler("hero.task.start", cls="inform")(lambda _=None: self.q.put(("start", None)))
        m.handler("hero.task.stop", cls="inform")(lambda _=None: self.q.put(("stop", None)))
        m.handler("hero.task.status", format=w.TASK_STATUS, reply_format=w.TASK_STATUS_REPLY)(lambda _: self.status())
        m.handler("hero.task.printer_request", cls="inform", format=w.TASK_PRINTER_REQUEST)(
            lambda d: self.q.put(("printer", d)))
        m.handler("hero.task.door_event", cls="inform")(lambda _=None: self.q.put(("door", None)))
        m.handler("hero.task.battery", cls="inform", format=w.TASK_BATTERY)(lambda d: self.q.put(("battery", d)))
        m.handler("hero.collect_cup", cls="goal", format=w.COLLECT_CUP)(self.collect_cup)
        m.handler("hero.deliver_printout", cls="goal", format=w.DELIVER_PRINTOUT)(self.deliver_printout)
        m.handler("hero.park_printout", cls="goal", format=w.PARK_PRINTOUT)(self.park_printout)
        m.decision("hero.base")(self.decide)
        for name in ("hero.collect_cup", "hero.deliver_printout", "hero.park_printout", "hero.recharge"):
            m.on_failure(name)(self.root_failed)
        threading.Thread(target=self._loop, name="hero.task-loop", daemon=True).start()

    # -- goal expansions ------------------------------------------------------------------------
    def _root_of(self, node: int) -> Root:
        with self.lock:
            return self.roots[node]

    def _first_goto(self, r: Root, k: str, goto: dict[str, Any]) -> None:
        """Turn toward the target (the base's first command: when the root gets the base),
        then plan the way there (delay planning: from where the robot really is then)."""
        self.m.expand_goal("hero.face", {"to": goto["to"], "root": r.label}, label=f"{k}_face")
        self.m.expand_goal("hero.goto", goto, label=goto["key"], delay_planning=True)

    def _then_goto(self, goto: dict[str, Any], after: str, k: str) -> None:
        """A goto planned ahead, from the end of goto ``after``: once the root has the base
        (its first turn is done; a time point fixed once, so replanning ``after`` later
        cannot contradict it)."""
        self.m.expand_goal("hero.goto", {**goto, "after": after}, label=goto["key"],
                           constraints=[f"end({k}_face.achievement) <= start({goto['key']}.planning)"])

    def collect_cup(self, d: dict[str, Any], ctx: Any) -> None:
        """Go to the cup, verify it by sonar, pick it, take it to the bin (planned ahead)."""
        r = self._root_of(ctx.node)
        r.expansions += 1
        cup, k = self.cups[d["cup"]], f"{r.label}x{r.expansions}"
        xy = [float(cup["x"]), float(cup["y"])]
        self._first_goto(r, k, w.goto(f"{k}_cup", r.label, f"cup {d['cup']}", xy, stand_off=STAND_OFF, face=xy))
        self.m.execute_command("hero.verify", {"cup": d["cup"], "x": xy[0], "y": xy[1]})
        self.m.expand_goal("hero.pick", {"what": "cup", "cup": d["cup"], "x": xy[0], "y": xy[1], "root": r.label})
        self._then_goto(w.goto(f"{k}_bin", r.label, "bin", self.places["bin_approach"], face=self.places["bin"]),
                        f"{k}_cup", k)
        self.m.expand_goal("hero.place", {"what": "cup", "cup": d["cup"], "where": "bin", "root": r.label})

    def deliver_printout(self, d: dict[str, Any], ctx: Any) -> None:
        """Expanded from where the printout is now: on the tray (or still printing), on the
        floor where it was set down, or in the gripper."""
        r = self._root_of(ctx.node)
        r.expansions += 1
        k = f"{r.label}x{r.expansions}"
        where = self.fact("hero.printout.where", "tray")
        ws = w.goto(f"{k}_ws", r.label, "workstation", self.places["workstation_approach"],
                    face=self.places["workstation"])
        if where == "held":
            self._first_goto(r, k, ws)
        elif where == "floor":
            xy = [float(self.fact("hero.printout.x")), float(self.fact("hero.printout.y"))]
            self._first_goto(r, k, w.goto(f"{k}_paper", r.label, "printout", xy, stand_off=STAND_OFF, face=xy))
            self.m.expand_goal("hero.pick", {"what": "printout", "cup": None, "x": xy[0], "y": xy[1],
                                             "root": r.label})
            self._then_goto(ws, f"{k}_paper", k)
        else:
            self._first_goto(r, k, w.goto(f"{k}_printer", r.label, "printer", self.places["printer_approach"],
                                          face=self.places["printer_tray"]))
            self.m.expand_goal("hero.fetch_printout", {"root": r.label}, label=f"{k}_fetch", delay_planning=True)
            self.m.expand_goal("hero.goto", {**ws, "after": f"{k}_printer"}, label=ws["key"],
                               constraints=[f"end({k}_fetch.planning) <= start({ws['key']}.planning)"])
        self.m.expand_goal("hero.place", {"what": "printout", "cup": None, "where": "workstation", "root": r.label})

    def park_printout(self, d: dict[str, Any], ctx: Any) -> None:
        self.m.expand_goal("hero.place", {"what": "printout", "cup": None, "where": "floor", "root": None})

    # -- decisions ------------------------------------------------------------------------------
    def decide(self, req: dict[str, Any]) -> tuple[int, str]:
        """The base freed with several commands waiting: take the most urgent root's."""
        st = self.state()
        pose, holding = st["pose"], st["holding"]
        with self.lock:
            cands = req["candidates"]
            best = min(cands, key=lambda c: self.rank(self.roots.get(c.get("root")), pose, holding))
            roots = [self.roots.get(c.get("root")) for c in cands]
            chosen = self.roots.get(best.get("root"))
            for r in roots:
                if r is not None and r is not chosen and not r.final and not r.suspended:
                    self.m.suspend(r.id)
                    r.suspended = True
            if chosen is not None:
                self.current, chosen.started = chosen.id, True
            self.chosen.append(best.get("node"))
            ranks = {r.label: self.rank(r, pose, holding) for r in roots if r is not None}
            desc = [f"{lb} ({self.roots[self.labels_to_id(lb)].kind}" + (f", {rk[1]:.1f} m)" if rk[1] else ")")
                    for lb, rk in ranks.items()]
        data: dict[str, Any] = {"chosen": chosen.label if chosen else None, "ranks": ranks}
        if all(r is not None and r.kind == "cup" for r in roots):
            why = "closer cup first: " + ", ".join(desc)
            self.trace("decision", f"cup goals ordered: {data['chosen']} first; the others wait (suspended)", why,
                       beat="cup_goals_prioritized", **data)
        else:
            why = "priority: park > cup in hand > recharge > printer > cups (closer first): " + ", ".join(desc)
            self.trace("decision", f"{data['chosen']} takes the base", why, **data)
        self.decided.set()
        return best["id"], why

    def labels_to_id(self, label: str) -> int:
        return next(r.id for r in self.roots.values() if r.label == label)

    def root_failed(self, f: dict[str, Any]) -> dict[str, Any]:
        """A failure reached a top-level goal."""
        data, rid = f.get("data") or {}, f["context"]
        r = self.roots.get(rid)
        reason = f.get("reason") or ""
        if r is None:
            return {"action": "bypass"}
        if data.get("not_cup"):
            return {"action": "bypass"}
        if r.kind == "printer" and (data.get("door") == "closed" or data.get("kind") == "door"):
            self._block(r, DOOR_CLOSED, "blocked")
            return {"action": "replan", "reason": "door closed: re-expanded from the printout's state once it may run"}
        if data.get("reach") and f["context_retries"] < 6:  # the robot is not where the plan left it (it waited)
            self.trace("replan", f"{r.label} planned again from where the robot is", f"failure: {reason}")
            return {"action": "replan", "reason": "out of reach: planned again from where the robot is"}
        if "holding" in reason or data.get("grasp"):
            self._block(r, GRIPPER_BUSY, "gripper")
            return {"action": "replan", "reason": "the gripper is busy: wait, then plan again"}
        if f["context_retries"] < 3:
            self.trace("replan", f"{r.label} planned again", f"failure: {reason}")
            return {"action": "replan"}
        return {"action": "bypass"}

    def _block(self, r: Root, why: str, event: str) -> None:
        """Suspend a root that cannot go on now (``why``), and tell the agenda (``event``)."""
        self.m.suspend(r.id)
        with self.lock:
            r.suspended, r.blocked = True, why
        self.q.put((event, r.id))
