"""The task module's agenda: the top-level goals it formed (:class:`Root`), how urgent each
is, and the one thread that starts them, lets the most urgent run, suspends and resumes the
others, and re-prioritizes when the door closes or the charge falls short.

:class:`hero.modules.task.Task` (module ``hero.task``) is built on :class:`Agenda`: it adds
the goals' expansions, the decision on ``hero.base`` and the top-level failure handler.
"""
from __future__ import annotations

import itertools
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from tca.errors import TaskFailed, TcaError

from .part import RESERVE, Part, log
from . import wire as w

__all__ = ["Root", "Agenda", "procs_wait", "DOOR_CLOSED", "GRIPPER_BUSY"]

DOOR_CLOSED = "the door is closed"
GRIPPER_BUSY = "the gripper holds a cup"


@dataclass
class Root:
    """A top-level goal the task module formed."""

    id: int
    kind: str              # cup | printer | park | recharge | idle
    label: str
    cup: int | None = None
    started: bool = False
    suspended: bool = False
    preempted: bool = False
    blocked: str = ""
    final: str = ""
    expansions: int = 0


def procs_wait(cond: Callable[[], Any], timeout: float | None) -> bool:
    """Poll ``cond`` until true or ``timeout`` s (None: no limit); whether it became true."""
    end = math.inf if timeout is None else time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if cond():
                return True
        except TcaError:
            pass
        time.sleep(0.02)
    return False


class Agenda(Part):
    """The agenda of ``hero.task``: its roots, their ranks, and the thread that schedules them
    (events come in on :attr:`q`, and :meth:`_loop` handles them one at a time)."""

    RANK = {"park": 0, "holding": 1, "recharge": 2, "printer": 3, "cup": 4, "idle": 9}

    def setup_agenda(self) -> None:
        """The agenda's state (the thread that runs :meth:`_loop` is started by the module)."""
        from ..world import PLACES

        self.places = PLACES
        self.q: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.roots: dict[int, Root] = {}
        self.cups: dict[int, dict[str, Any]] = {}
        self.current: int | None = None
        self.started = self.stopped = False
        self.printer_job: dict[str, Any] | None = None
        self.chosen: list[int] = []
        self.decided = threading.Event()
        self.labels = itertools.count(1)

    def rank(self, r: Root | None, pose: Any, holding: str | None) -> tuple[float, float]:
        """Smaller is more urgent: park, cup in hand, recharge, printer, cups by distance, idle."""
        if r is None:
            return (5, 0.0)
        if r.kind == "cup":
            c = self.cups[r.cup or 0]
            if holding == "cup" and r.id == self.current:
                return (self.RANK["holding"], 0.0)
            return (self.RANK["cup"], math.dist(pose[:2], (c["x"], c["y"])))
        return (self.RANK[r.kind], 0.0)

    def _live(self) -> list[Root]:
        """The roots not over yet."""
        with self.lock:
            return [r for r in self.roots.values() if not r.final]

    # -- the agenda (one thread) -----------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            kind, arg = self.q.get()
            try:
                if kind == "start":
                    self._start()
                elif kind == "stop":
                    self._stop()
                    continue
                elif kind == "ended":
                    self._ended(*arg)
                elif kind == "printer":
                    self._printer_request(arg)
                elif kind == "blocked":
                    self._reprioritize("the door is closed: the printout cannot reach the workstation now")
                elif kind == "battery":
                    self._reprioritize("the charge does not cover the current plan")
                if self.started and not self.stopped:
                    self._reschedule()
            except Exception:
                log.exception("task loop: %s failed", kind)
            self._ack(kind)

    def _ack(self, kind: str) -> None:
        """Tell the sim an event that holds its clock has been dealt with (see hero.modules.sim)."""
        ack: dict[str, Any] | None = None
        if kind == "printer":
            ack = {"kind": "printer", "value": None}
        elif kind == "battery":
            ack = {"kind": "battery", "value": None}
        elif kind == "door":
            try:
                ack = {"kind": "door", "value": self.ask("hero.door.check")["state"]}
            except TcaError:
                ack = {"kind": "door", "value": None}
        if ack is not None:
            try:
                self.m.inform("hero.sim.ack", ack)
            except TcaError as e:
                log.warning("could not acknowledge %s: %s", kind, e)

    def _make(self, kind: str, msg: str, data: dict[str, Any], cup: int | None = None) -> Root:
        label = f"{kind}{cup if cup is not None else next(self.labels)}"
        with self.lock:
            rid = self.m.expand_goal(msg, {**data, "root": label}, label=label, parent=0)
            r = self.roots[rid] = Root(rid, kind, label, cup)
        threading.Thread(target=self._wait_root, args=(rid,), daemon=True).start()
        return r

    def _wait_root(self, rid: int) -> None:
        try:
            doc = self.m.wait(rid, timeout=7200.0)
            self.q.put(("ended", (rid, doc["state"], "")))
        except TaskFailed as e:
            self.q.put(("ended", (rid, "failed", str(e))))
        except TcaError as e:
            self.q.put(("ended", (rid, "lost", str(e))))

    def _start(self) -> None:
        self.started = True
        self.ask("hero.door.check")
        self.m.interval_monitor("hero.door.changed", ("inform", "hero.task.door_event"), period=0.2, parent=0,
                                label="door_watch")
        look = self.ask("hero.vision.look")
        self.m.reserve("hero.base")
        try:
            for c in look["cups"]:
                self.cups[c["id"]] = c
                self._make("cup", "hero.collect_cup", {"cup": c["id"]}, cup=c["id"])
            # the first drives of all cup goals wait at the base before it is released, so that
            # central asks for a decision among them: a matter of messages, however slow the
            # machine (no wall limit; each root gets there or ends)
            procs_wait(lambda: self.stopped or all(self._queued(rid) for rid in list(self.roots)), None)
        finally:
            self.m.release("hero.base")
        if len(self.roots) > 1:
            self.decided.wait(120.0)

    def _queued(self, rid: int) -> bool:
        """Whether the root's first drive waits at the base (or the root is over)."""
        doc = self.m.tree(rid)[0]
        if doc.state in ("achieved", "failed", "killed"):
            return True
        return doc.find(lambda n: n.name == "hero.drive" and n.state == "active") is not None

    def _ended(self, rid: int, state: str, reason: str) -> None:
        with self.lock:
            r = self.roots.get(rid)
            if r is None or r.final:
                return
            r.final = state
            if self.current == rid:
                self.current = None
            for other in self.roots.values():
                if other.blocked == GRIPPER_BUSY and r.kind == "cup":
                    other.blocked = ""
        if r.kind == "cup":
            status = "delivered" if state == "achieved" else "rejected" if "not a cup" in reason else state
            self.cups[r.cup or 0]["status"] = status
            self.m.bb.set(f"hero.cup.{r.cup}.status", status)
            self.trace("goal", f"{r.label} {state}" + (f": {reason}" if reason else ""),
                       "the sonar says it is not a cup: dropped" if status == "rejected" else "")
        else:
            self.trace("goal", f"{r.label} {state}" + (f": {reason}" if reason else ""), "")

    def _printer_request(self, d: dict[str, Any]) -> None:
        self.printer_job = d
        self.m.bb.set("hero.printout.where", "tray")
        r = self._make("printer", "hero.deliver_printout", {"job": d["job"]})
        self.trace("goal", f"printer request {d.get('job')!r}: goal {r.label} formed",
                   "a delivery to the workstation ranks above collecting cups", beat="printer_request")

    def _plan_points(self, start: Any) -> tuple[list[Any], int]:
        """The tour of what is left: the printout's way to the workstation, then the cups."""
        pts, arms = [list(start)], 0
        live = self._live()
        if any(r.kind == "printer" for r in live):
            where = self.fact("hero.printout.where", "tray")
            if where == "floor":
                pts.append([self.fact("hero.printout.x"), self.fact("hero.printout.y")])
            elif where == "tray":
                pts.append(list(self.places["printer_approach"]))
            pts.append(list(self.places["workstation_approach"]))
            arms += 2
        for r in live:
            if r.kind == "cup":
                c = self.cups[r.cup or 0]
                pts += [[c["x"], c["y"]], list(self.places["bin_approach"])]
                arms += 2
        return pts, arms

    def _tour_length(self, pts: list[Any]) -> float:
        """Navigation's estimate of the tour through ``pts`` (m; 0 for a single point)."""
        if len(pts) < 2:
            return 0.0
        return self.ask("hero.nav.estimate", {"n": len(pts), "points": [w.xy(p) for p in pts]})["length"]

    def _reprioritize(self, why: str) -> None:
        """The door closed (or the charge fell short): set the printout down if held, and
        recharge first unless the charge covers everything that is left."""
        st = self.state()
        pts, arms = self._plan_points(st["pose"][:2])
        length = self._tour_length(pts)
        est = self.ask("hero.battery.suffices", {"length": length, "arm_uses": arms})
        steps = []
        live = {r.kind for r in self._live()}
        if st["holding"] == "paper" and "park" not in live:
            self._make("park", "hero.park_printout", {})
            steps.append("set the printout down")
        if not est["suffices"] and "recharge" not in live:
            dock_pts = [list(self.places["dock"])] + pts[1:]
            dl = self._tour_length(dock_pts)
            until = self.ask("hero.battery.required", {"length": dl, "arm_uses": arms})["fraction"]
            until = max(until, st["battery"] + 0.05)
            self._make("recharge", "hero.recharge", {"until": round(until, 3), "hold": False, "max_s": 3600.0,
                                                     "reason": why})
            steps.append(f"recharge to {until:.0%}")
        blocked = any(r.blocked for r in self.roots.values() if not r.final)
        steps.append("then the printer goal" + (" once the door opens" if blocked else "") + ", and the cups")
        self.trace("decision", "goals re-prioritized: " + "; ".join(steps),
                   f"{why}; the remaining plan ({length:.1f} m) needs {est['need']:.0%} of the charge "
                   f"(+{RESERVE:.0%} reserve), {est['charge']:.0%} is left: "
                   f"{'enough' if est['suffices'] else 'not enough'}", beat="goals_reprioritized",
                   suffices=est["suffices"], length=length)

    def _reschedule(self) -> None:
        """Let the most urgent runnable root run; suspend the one it preempts."""
        with self.lock:
            blocked = [r for r in self._live() if r.blocked]
        if any(r.blocked == DOOR_CLOSED for r in blocked):
            door = self.ask("hero.door.check")["state"]
            if door == "open":
                for r in blocked:
                    if r.blocked == DOOR_CLOSED:
                        r.blocked = ""
                        self.trace("goal", f"{r.label} may run again", "the door is open")
        st = self.state()
        pose, holding = st["pose"], st["holding"]
        with self.lock:
            live = self._live()
            elig = [r for r in live if not r.blocked and r.kind != "idle"]
            cur = self.roots.get(self.current) if self.current else None
        if not elig:
            if not any(r.kind == "idle" for r in live):
                self._make("idle", "hero.recharge", {"until": 1.0, "hold": True, "max_s": 7200.0,
                                                     "reason": "nothing can run now: wait on the charger"})
                return self._reschedule()
            elig = [r for r in live if r.kind == "idle"]
            if not elig:
                return
        best = min(elig, key=lambda r: self.rank(r, pose, holding))
        if holding == "paper" and best.kind not in ("printer", "park"):
            park = self._make("park", "hero.park_printout", {})
            best = park
        if cur is not None and not cur.final and not cur.blocked and cur is not best:
            if self.rank(cur, pose, holding)[0] <= self.rank(best, pose, holding)[0]:
                best = cur  # no preemption within a class: the cup in progress goes on
        if cur is best:
            self._suspend_others(best)
            return
        if cur is not None and not cur.final:
            if cur.kind == "idle":
                self.m.kill(cur.id)
                self.trace("goal", f"{cur.label} ended", f"{best.label} can run")
            elif not cur.suspended:
                self.m.suspend(cur.id)
                with self.lock:
                    cur.suspended, cur.preempted = True, cur.started
                beat = "cup_goal_suspended" if cur.kind == "cup" and cur.started else None
                self.trace("decision", f"{cur.label} suspended for {best.label}",
                           f"{best.kind} ranks above {cur.kind}", beat=beat, agenda=self._agenda())
        self._run(best)

    def _run(self, best: Root) -> None:
        if best.suspended:
            self.m.resume(best.id)
            beat = "cup_goal_resumed" if best.kind == "cup" and best.preempted else None
            self.trace("decision", f"{best.label} " + ("resumed" if best.preempted else "starts"),
                       "the most urgent goal that can run now", beat=beat, agenda=self._agenda())
            with self.lock:
                best.suspended = best.preempted = False
        elif not best.started:
            self.trace("decision", f"{best.label} starts", "the most urgent goal that can run now",
                       agenda=self._agenda())
        with self.lock:
            best.started, self.current = True, best.id
        self._suspend_others(best)

    def _suspend_others(self, best: Root) -> None:
        for r in list(self.roots.values()):
            if r is not best and not r.final and not r.suspended and r.kind != "idle":
                self.m.suspend(r.id)
                with self.lock:
                    r.suspended = True
                self.trace("decision", f"{r.label} waits", f"{best.label} runs first", agenda=self._agenda())

    def _agenda(self) -> dict[str, Any]:
        """A snapshot: each live root's kind and whether it is blocked (for the invariants)."""
        with self.lock:
            return {r.label: {"kind": r.kind, "blocked": r.blocked, "suspended": r.suspended}
                    for r in self.roots.values() if not r.final}

    def _complete(self) -> bool:
        with self.lock:
            return self.started and not any(not r.final and r.kind != "idle" for r in self.roots.values())

    def status(self) -> dict[str, Any]:
        """The ``hero.task.status`` reply (:data:`hero.modules.wire.TASK_STATUS_REPLY`)."""
        with self.lock:
            roots = [{"label": r.label, "id": r.id, "kind": r.kind, "final": r.final, "blocked": r.blocked}
                     for r in self.roots.values()]
            return w.task_status(self.started, self.stopped, self._complete(), roots,
                                 self.printer_job is not None, self.chosen)

    def _stop(self) -> None:
        with self.lock:
            self.stopped = True
            live = self._live()
        for target in [r.id for r in live] + ["door_watch"]:
            try:
                self.m.kill(target)
            except TcaError:
                pass
