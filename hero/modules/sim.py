"""Module ``hero.sim``: the one process that owns pybullet -- the world, the robot's
hardware (base, gripper, sonar ring and head sonar, overhead camera), the printer, the
battery -- and the scenario's timeline and the run's trace.

It answers the sensing queries (camera image, sonar ring, head-sonar measure, odometry and
gripper state, the printer's status), executes the base's commands (drive a leg, grasp,
release, dock, charge, dwell) on its resource ``hero.base`` (capacity 1), publishes the
battery meter as the facts ``hero.battery`` / ``hero.battery.t`` and records the trace
(inform ``hero.trace``, stamped with simulated time). Simulated time advances only while
the base executes a command (see :mod:`hero.modules`).
"""
from __future__ import annotations

import itertools
import json
import math
import threading
import time
from typing import Any

import numpy as np

from modules.errors import TaskFailed, TcaError
from modules.sdk import Module

from .part import STALE, log
from .wire import S, dumps, encode_image, plain

__all__ = ["Sim", "DT", "IDLE_STEP", "IDLE_PACE", "REFLEX"]

DT = 0.1                # simulated s per motion step
IDLE_STEP = 1.0         # simulated s per step while dwelling or charging
IDLE_PACE = 0.004       # wall s per idle step
REFLEX = 0.26           # m from the base centre: the sonar stops the base before a bump


class Sim:
    """Module ``hero.sim``: the pybullet world, the robot's hardware and the scenario."""

    name = "hero.sim"

    def __init__(self, scenario: str = "paper", seed: int = 0, connect: str | None = None) -> None:
        from ..battery import Battery
        from ..camera import OverheadCamera
        from ..printer import Printer
        from ..robot import Robot
        from ..scenario import Timeline, paper_events, random_events
        from ..sonar import SonarRing
        from ..world import PLACES, World

        self.scenario, self.seed = scenario, seed
        self.world = World(seed=seed)
        self.robot = Robot(self.world, *PLACES["start"], 0.0)
        self.camera = OverheadCamera(self.world)
        self.ring = SonarRing(seed=seed)
        self.printer = Printer(self.world)
        self.battery = Battery()
        self.rng = np.random.default_rng(seed + 1)
        self.timeline = Timeline(paper_events() if scenario == "paper" else random_events(seed))
        self.lock = threading.RLock()
        self.records: list[dict[str, Any]] = []
        self.seq = itertools.count()
        self.path: list[list[Any]] = []
        self.applied: list[dict[str, Any]] = []
        self.battery_min = 1.0
        self.last_release: dict[str, Any] | None = None
        self.version = 0
        self._odo = 0.0
        self._arm = 0
        self._published = -1.0
        self.wall0 = time.time()
        self.m = Module(self.name, connect, capacity=4, timeout=20.0)
        self.m.resource("hero.base", 1)
        self.m.resource("hero.trace", 1)
        self._setup()

    # -- time ------------------------------------------------------------------------------
    def record(self, rec: dict[str, Any]) -> None:
        """Add a trace record, stamped with simulated time (unless it brings its own)."""
        with self.lock:
            rec.setdefault("t", round(self.world.time, 3))
            rec.setdefault("wall", time.time())
            rec["wall"] = round(rec["wall"] - self.wall0, 4)
            rec["seq"] = next(self.seq)
            self.records.append(rec)

    def tick(self, dt: float, root: str | None = None) -> None:
        """Advance the world ``dt`` s: physics, battery, scenario events, printer."""
        from ..scenario import apply

        informs: list[tuple[str, Any]] = []
        forced = False
        with self.lock:
            if dt > 0:
                self.world.step(dt)
            moved, self._odo = self.robot.odometer - self._odo, self.robot.odometer
            arm, self._arm = self.robot.arm_uses - self._arm, self.robot.arm_uses
            self.battery.update(dt, moved, arm, self.world.at_dock(*self.robot.xy))
            for e in self.timeline.due(self.world.time):
                body = apply(self.world, e, printer=self.printer, battery=self.battery)
                self.version += 1
                ev = {"t": round(self.world.time, 3), "kind": e.kind, "args": dict(e.args), "note": e.note,
                      "body": body}
                self.applied.append(ev)
                self.record({"module": self.name, "kind": "world", "what": f"scenario: {e.kind} {e.args}",
                             "why": e.note or "the scenario's timeline", "data": ev})
                if e.kind == "printer_request":
                    informs.append(("hero.task.printer_request", {**e.args, "t": self.world.time}))
                if e.kind == "battery":
                    forced = True
            self.printer.update()
            self.battery_min = min(self.battery_min, self.battery.fraction)
            if moved > 0 or not self.path:
                x, y, _ = self.robot.pose
                self.path.append([round(self.world.time, 2), round(x, 3), round(y, 3), root])
            if dt > 0:
                self.version += 1
            frac, now = self.battery.fraction, self.world.time
        self._publish(frac, now, forced)
        for name, data in informs:
            try:
                self.m.inform(name, dumps(data))
            except TcaError as e:
                log.warning("could not tell %s: %s", name, e)

    def _publish(self, frac: float, now: float, forced: bool) -> None:
        """The battery meter, as facts: on a change of 0.5 % or a sudden drop."""
        if not forced and abs(frac - self._published) < 0.005:
            return
        try:
            self.m.bb.set("hero.battery.t", round(now, 3))
            self.m.bb.set("hero.battery", round(frac, 4))
            self._published = frac
        except TcaError as e:  # a plan's constraint may hold it for a moment: next time
            log.info("battery fact not written now: %s", e)

    # -- handlers ----------------------------------------------------------------------------
    def _setup(self) -> None:
        m = self.m
        m.handler("hero.sim.state", format=S, reply_format=S)(lambda _: dumps(self.state()))
        m.handler("hero.sim.image", format=S, reply_format=S)(self.image)
        m.handler("hero.sim.sonar", format=S, reply_format=S)(self.sonar)
        m.handler("hero.sim.measure", format=S, reply_format=S)(self.measure)
        m.handler("hero.sim.printer", format=S, reply_format=S)(self.printer_status)
        m.handler("hero.sim.pending", format=S, reply_format=S)(
            lambda _: dumps({"pending": len(self.timeline.pending), "t": self.world.time}))
        m.handler("hero.sim.records", format=S, reply_format=S)(self.records_since)
        m.handler("hero.sim.report", format=S, reply_format=S)(self.report)
        m.handler("hero.sim.milestone", cls="inform", format=S)(self.milestone)
        m.handler("hero.trace", cls="inform", format=S, resource="hero.trace")(
            lambda text: self.record(json.loads(text)))
        for name, fn in (("hero.drive", self.drive), ("hero.arm.grasp", self.grasp),
                         ("hero.arm.release", self.release), ("hero.dock", self.dock),
                         ("hero.charge", self.charge), ("hero.dwell", self.dwell)):
            m.handler(name, cls="command", format=S, resource="hero.base")(fn)

    def state(self) -> dict[str, Any]:
        with self.lock:
            held = self.world.kind(self.robot.holding) if self.robot.holding is not None else None
            x, y, th = self.robot.pose
            return {"t": self.world.time, "pose": [x, y, th], "holding": held,
                    "docked": self.world.at_dock(x, y), "battery": self.battery.fraction,
                    "collisions": self.robot.collisions, "odometer": self.robot.odometer,
                    "last_release": self.last_release}

    def image(self, text: str) -> str:
        with self.lock:
            img = self.camera.capture()
        return dumps(encode_image(img))

    def sonar(self, text: str) -> str:
        with self.lock:
            r = self.ring.sweep(self.robot)
            return dumps({"t": self.world.time, "readings": [float(v) for v in r], "pose": list(self.robot.pose),
                          "max_range": self.ring.max_range})

    def measure(self, text: str) -> str:
        from ..sonar import measure_object

        d = json.loads(text)
        with self.lock:
            h, w = measure_object(self.robot, (d["x"], d["y"]), rng=self.rng)
        self.tick(2.0)  # the head's tilt and sweep take a while
        return dumps({"height": h, "width": w, "t": self.world.time})

    def printer_status(self, text: str) -> str:
        with self.lock:
            self.printer.update()
            job = self.printer.job
            return dumps({"status": self.printer.status, "job": job.name if job else None, "t": self.world.time})

    def milestone(self, name: str) -> None:
        with self.lock:
            self.timeline.milestone(name, self.world.time)
        self.record({"module": self.name, "kind": "milestone", "what": f"milestone {name}",
                     "why": "reported by the task layer"})

    def records_since(self, text: str) -> str:
        n = int(json.loads(text).get("since", 0))
        with self.lock:
            return dumps(self.records[n:n + 200])

    # -- base commands ------------------------------------------------------------------------
    def drive(self, text: str, ctx: Any) -> None:
        """Drive one leg: ``{waypoints, kind, wall?, from?, turn?, face?, root}``."""
        d = json.loads(text)
        root = d.get("root")
        with self.lock:
            xy = self.robot.xy
        frm = d.get("from")
        if frm is not None and math.dist(xy, frm) > STALE:
            raise TaskFailed(f"stale leg: the robot is at ({xy[0]:.2f}, {xy[1]:.2f}), the leg starts at "
                             f"({frm[0]:.2f}, {frm[1]:.2f})", {"stale": True})
        info: dict[str, Any]
        if d.get("turn") is not None:
            status, info = self._face(d["turn"], ctx, root), {}
        elif d.get("kind") == "sonar":
            status, info = self._sonar_leg(d, ctx, root)
        else:
            status, info = self._grid_leg(d, ctx, root)
        if status == "ok" and d.get("face") is not None:
            status = self._face(d["face"], ctx, root)
        if status in ("blocked", "bumped", "timeout"):
            raise TaskFailed(f"leg {status} at ({self.robot.xy[0]:.2f}, {self.robot.xy[1]:.2f}): "
                             f"{info.get('why', '')}", {status: True, **info})

    def _face(self, point: Any, ctx: Any, root: str | None) -> str:
        for _ in range(200):
            if ctx.killed.is_set():
                return "killed"
            with self.lock:
                x, y, _ = self.robot.pose
                done = self.robot.turn_towards(math.atan2(point[1] - y, point[0] - x), DT)
            self.tick(DT, root)
            if done:
                return "ok"
        return "timeout"

    def _grid_leg(self, d: dict[str, Any], ctx: Any, root: str | None) -> tuple[str, dict[str, Any]]:
        from ..robot import wrap_angle

        wps = [tuple(p) for p in d["waypoints"]]
        stuck, t_end = 0.0, self.world.time + 90.0
        for i in range(1, len(wps)):
            wp = wps[i]
            rest = sum(math.dist(wps[j], wps[j + 1]) for j in range(i, len(wps) - 1))
            while True:
                if ctx.killed.is_set():
                    return "killed", {}
                if ctx.suspended.is_set():
                    return "preempted", {}
                with self.lock:
                    x, y, th = self.robot.pose
                    dist = math.hypot(wp[0] - x, wp[1] - y)
                    if dist <= 0.02:
                        break
                    if abs(wrap_angle(math.atan2(wp[1] - y, wp[0] - x) - th)) < 0.3:
                        r = self.ring.sweep(self.robot)
                        front = self.ring.min_in_sector(r, 0.0, math.radians(25))
                        if front < REFLEX and front < dist + rest + 0.05:
                            echo = [x + front * math.cos(th), y + front * math.sin(th)]
                            return "blocked", {"sonar": True, "echo": echo,
                                               "why": f"the sonar saw something {front:.2f} m ahead"}
                    self.robot.step_towards(wp, DT)
                    blocked = self.robot.blocked
                self.tick(DT, root)
                stuck = stuck + DT if blocked else 0.0
                if stuck >= 0.3:
                    return "bumped", {"why": "the bumper stopped the base"}
                if self.world.time > t_end:
                    return "timeout", {"why": "the leg took too long"}
        return "ok", {}

    def _sonar_leg(self, d: dict[str, Any], ctx: Any, root: str | None) -> tuple[str, dict[str, Any]]:
        from ..planner import Segment, WallFollower

        a, b = tuple(d["waypoints"][0]), tuple(d["waypoints"][-1])
        seg = Segment("a", "b", (a, b), "sonar", d.get("wall"))
        axis_pt = (b[0] + 10 * (b[0] - a[0]), b[1] + 10 * (b[1] - a[1]))
        if self._face(axis_pt, ctx, root) != "ok":
            return "killed", {}
        wf = WallFollower(self.ring)
        with self.lock:
            wf.start(self.robot, seg)
        t_end = self.world.time + 90.0
        while self.world.time < t_end:
            if ctx.killed.is_set():
                return "killed", {}
            with self.lock:
                status = wf.step(self.robot, seg, self.ring.sweep(self.robot), DT)
            if status == "arrived":
                return "ok", {}
            if status == "blocked":
                return "blocked", {"sonar": True, "why": "the sonar found the corridor blocked"}
            self.tick(DT, root)
        return "timeout", {"why": "the sonar leg took too long"}

    def grasp(self, text: str) -> None:
        """Grasp the nearest object of ``kinds`` near ``(x, y)``."""
        from ..robot import GraspError

        d = json.loads(text)
        with self.lock:
            cands = [o for o in self.world.objects() if o.kind in d["kinds"]
                     and math.dist((o.x, o.y), (d["x"], d["y"])) < 0.3]
            if not cands:
                raise TaskFailed(f"nothing to grasp near ({d['x']:.2f}, {d['y']:.2f})", {"nothing": True})
            body = min(cands, key=lambda o: math.dist((o.x, o.y), (d["x"], d["y"])))
            try:
                self.robot.grasp(body.id)
            except GraspError as e:
                raise TaskFailed(str(e), {"grasp": True}) from None
            if self.printer.paper_id == body.id:
                self.printer.collected()
        self.tick(1.5, d.get("root"))

    def release(self, text: str) -> None:
        """Set the held object down at ``xy`` (default: in front) with its bottom at ``z``."""
        from ..robot import GraspError

        d = json.loads(text)
        with self.lock:
            try:
                obj = self.robot.release(d.get("xy"), float(d.get("z", 0.0)))
            except GraspError as e:
                raise TaskFailed(str(e), {"grasp": True}) from None
        self.tick(1.5, d.get("root"))
        with self.lock:
            o = self.world.info(obj)
            self.last_release = {"id": obj, "kind": o.kind, "x": o.x, "y": o.y, "z": o.z, "t": self.world.time}

    def dock(self, text: str, ctx: Any) -> None:
        """Settle onto the charger, facing the wall."""
        from ..world import DOCK_HEADING, PLACES

        dx, dy = PLACES["dock"]
        with self.lock:
            ok = self.robot.drive_to(dx, dy, dt=DT, tol=0.03, max_time=5.0, step_world=False)
        self._face((dx + 10 * math.cos(DOCK_HEADING), dy + 10 * math.sin(DOCK_HEADING)), ctx, None)
        with self.lock:
            if not (ok and self.world.at_dock(*self.robot.xy)):
                raise TaskFailed(f"not on the dock at {self.robot.xy}", {"dock": True})

    def charge(self, text: str, ctx: Any) -> None:
        """Charge on the dock until ``until`` (fraction) or ``max_s`` simulated seconds; with
        ``hold`` stay on the dock after that until killed (waiting for work)."""
        d = json.loads(text)
        until, t_end = float(d.get("until", 1.0)), self.world.time + float(d.get("max_s", 3600.0))
        hold = bool(d.get("hold"))
        with self.lock:
            if not self.world.at_dock(*self.robot.xy):
                raise TaskFailed("charge: the robot is not on the dock", {"dock": True})
        while not ctx.killed.is_set() and (hold or self.battery.fraction < until - 1e-9) and self.world.time < t_end:
            self.tick(IDLE_STEP, "charge")
            time.sleep(IDLE_PACE)

    def dwell(self, text: str, ctx: Any) -> None:
        """Wait where the robot is (time passes) for ``max_s`` s or until killed."""
        d = json.loads(text)
        t_end = self.world.time + float(d.get("max_s", 600.0))
        while not ctx.killed.is_set() and self.world.time < t_end:
            self.tick(IDLE_STEP, d.get("root"))
            time.sleep(IDLE_PACE)

    # -- the end ----------------------------------------------------------------------------
    def report(self, path: str) -> str:
        """Write everything the run's outputs need to ``path`` (JSON); returns the path."""
        from ..world import DESK_Z, PLACES

        with self.lock:
            objs: list[dict[str, Any]] = [{"id": o.id, "kind": o.kind, "x": o.x, "y": o.y, "z": o.z,
                                           "size": list(o.size)} for o in self.world.objects()]
            bx, by = PLACES["bin"]
            wx, wy = PLACES["workstation"]
            cups_in_bin = sum(1 for o in objs if o["kind"] == "cup" and math.dist((o["x"], o["y"]), (bx, by)) < 0.25)
            printout = any(o["kind"] == "paper" and math.dist((o["x"], o["y"]), (wx, wy)) < 0.2
                           and o["z"] > DESK_Z for o in objs)
            doc = {"scenario": self.scenario, "seed": self.seed, "records": sorted(
                       self.records, key=lambda r: (r["t"], r["seq"])),
                   "path": self.path, "objects": objs, "applied": self.applied,
                   "cups_total": sum(1 for e in self.applied if e["kind"] == "add_cup"),
                   "cups_delivered": cups_in_bin, "printout_delivered": printout,
                   "printer_requested": any(e["kind"] == "printer_request" for e in self.applied),
                   "collisions": self.robot.collisions, "battery_min": self.battery_min,
                   "battery_end": self.battery.fraction, "sim_time_s": self.world.time,
                   "distance_m": self.robot.odometer, "pending_events": len(self.timeline.pending)}
        with open(path, "w") as f:
            json.dump(doc, f, default=plain)
        return path

    def start(self) -> None:
        self.tick(0.0)  # the events at t = 0 (the cups)

    def close(self) -> None:
        self.m.close()
        self.world.close()
