"""Module ``hero.manipulation``: the head sonar's check that an object is a cup
(``hero.verify``), and pick and place (``hero.pick``, ``hero.place``) with the gripper
checked after each move (``hero.manip.done``, which records the beats and the facts)."""
from __future__ import annotations

import math
from typing import Any

from tca.errors import TaskFailed, TcaError

from .part import Part, in_lab
from . import wire as w
from .wire import decode_grid, grid_request

__all__ = ["Manipulation", "MEASURE_RANGE"]

MEASURE_RANGE = 1.0
"""m from the base centre: farther than this the head sonar's check of a cup is not made
(the robot stands :data:`hero.modules.task.STAND_OFF` from it to measure)."""


class Manipulation(Part):
    """``hero.manipulation``: sonar verification of cups, pick and place planning."""

    name = "hero.manipulation"

    def setup(self) -> None:
        self.dropped = False
        m = self.m
        m.handler("hero.verify", cls="command", format=w.VERIFY)(self.verify)
        m.handler("hero.pick", cls="goal", format=w.PICK)(self.pick)
        m.handler("hero.place", cls="goal", format=w.PLACE)(self.place)
        m.handler("hero.manip.done", cls="command", format=w.MANIP_DONE)(self.done)

    def verify(self, d: dict[str, Any]) -> None:
        """Measure the object's height and width with the head sonar; compare with the cup model."""
        from ..sonar import CUP_MODEL, matches_cup_model

        x, y, _ = self.state()["pose"]
        far = math.dist((x, y), (d["x"], d["y"]))
        if far > MEASURE_RANGE:  # the goal waited (suspended) and the robot left: not a measure of the cup
            raise TaskFailed(f"object {d['cup']} is {far:.2f} m away, beyond the head sonar's {MEASURE_RANGE} m: "
                             "the robot is not where the plan left it", {"reach": True})
        r = self.ask("hero.sim.measure", {"x": d["x"], "y": d["y"]})
        h, wd = r["height"], r["width"]
        if not matches_cup_model(h, wd):
            self.trace("perception", f"object {d['cup']} is not a cup: {h:.3f} m high, {wd:.3f} m wide",
                       f"the cup model is {CUP_MODEL.height} x {CUP_MODEL.width} m", t=r["t"], cup=d["cup"])
            try:  # what the sonar rejects stays an obstacle for planning (before the next goal plans)
                self.ask("hero.vision.reject", {"cup": d["cup"], "x": d["x"], "y": d["y"], "height": h,
                                                "width": wd, "t": r["t"]})
            except TcaError as e:
                self.trace("perception", f"object {d['cup']} could not be kept as an obstacle: {e}", "")
            raise TaskFailed(f"object {d['cup']} is not a cup ({h:.3f} x {wd:.3f} m)", {"not_cup": True})
        self.trace("perception", f"cup {d['cup']} verified: {h:.3f} m high, {wd:.3f} m wide",
                   "the head sonar's measure matches the cup model", beat="cup_verified_by_sonar", t=r["t"],
                   cup=d["cup"])

    def pick(self, d: dict[str, Any]) -> None:
        """Plan a grasp: the gripper closes on the object of the right kind at (x, y)."""
        kinds = ["paper"] if d["what"] == "printout" else ["cup", "distractor"]
        self.m.execute_command("hero.arm.grasp", {"x": d["x"], "y": d["y"], "nkinds": len(kinds), "kinds": kinds,
                                                  "root": d["root"]})
        self.m.execute_command("hero.manip.done", {"event": "picked", "what": d["what"], "cup": d["cup"],
                                                   "where": None, "root": d["root"]})

    def place(self, d: dict[str, Any]) -> None:
        """Plan a placement: into the bin, onto the desk, or a free spot of floor by the robot."""
        from ..world import DESK_Z, PLACES

        where = d["where"]
        if where == "bin":
            rel = {"xy": w.xy(PLACES["bin"]), "z": 0.02}
        elif where == "workstation":
            rel = {"xy": w.xy(PLACES["workstation"]), "z": float(DESK_Z)}
        else:
            rel = {"xy": self._free_floor(), "z": 0.0}
        self.m.execute_command("hero.arm.release", {**rel, "root": d["root"]})
        self.m.execute_command("hero.manip.done", {"event": "placed", "what": d["what"], "cup": d["cup"],
                                                   "where": where, "root": d["root"]})

    def _free_floor(self) -> list[float] | None:
        """A spot 0.35 m from the base (ahead first) that the camera shows free."""
        st = self.state()
        x, y, th = st["pose"]
        try:
            grid = decode_grid(self.ask("hero.vision.grid", grid_request(), arrays="numpy"))
        except TcaError:
            return None
        for k in (0, 1, -1, 2, -2, 3, -3, 4):
            a = th + k * math.pi / 4
            p = (x + 0.35 * math.cos(a), y + 0.35 * math.sin(a))
            if in_lab(p) and grid.clearance(*p) > 0.15:
                return [float(p[0]), float(p[1])]
        return None

    def done(self, d: dict[str, Any]) -> None:
        """After the arm moved: check the gripper, record what happened, tell the timeline."""
        st = self.state()
        what, ev = d["what"], d["event"]
        if ev == "picked":
            want = "paper" if what == "printout" else None
            if st["holding"] is None or (want and st["holding"] != want):
                raise TaskFailed(f"the gripper holds {st['holding']}, not the {what}", {"grasp": True})
            if what == "printout":
                self.m.bb.set("hero.printout.where", "held")
                self.trace("manipulation", "printout picked up", "the gripper holds it", beat="printout_picked")
                self.ask("hero.sim.milestone", {"name": "paper_picked", "t": st["t"]})
            else:
                self.m.bb.set(f"hero.cup.{d['cup']}.status", "held")
                self.trace("manipulation", f"cup {d['cup']} picked up", "grasp planned at the measured position",
                           beat="cup_picked", cup=d["cup"])
            return
        if st["holding"] is not None:
            raise TaskFailed(f"the gripper still holds {st['holding']}", {"grasp": True})
        rel = st["last_release"] or {}
        if what == "cup":
            self.m.bb.set(f"hero.cup.{d['cup']}.status", "delivered")
            self.trace("manipulation", f"cup {d['cup']} dropped into the bin", "", beat="cup_delivered", cup=d["cup"])
            if not self.dropped:
                self.dropped = True
                self.ask("hero.sim.milestone", {"name": "first_cup_dropped", "t": st["t"]})
        elif d["where"] == "workstation":
            self.m.bb.set("hero.printout.where", "delivered")
            self.trace("manipulation", "printout put on the workstation's desk", "", beat="printout_delivered")
        else:
            self.m.bb.set("hero.printout.x", round(rel.get("x", 0.0), 3))
            self.m.bb.set("hero.printout.y", round(rel.get("y", 0.0), 3))
            self.m.bb.set("hero.printout.where", "floor")
            self.trace("manipulation", f"printout set down at ({rel.get('x', 0):.2f}, {rel.get('y', 0):.2f})",
                       "the gripper is needed free while the delivery waits", beat="printout_set_down",
                       x=rel.get("x"), y=rel.get("y"))
