"""The Hero 2000 scenario as tca modules: the simulated world and the robot's software.

Every module is a :class:`modules.Module` talking only through central. Processes
(``python -m hero.modules NAME ...``, see :func:`main`); :mod:`hero.tca_run` starts three:

* ``sim`` — module ``hero.sim``, the one process that owns pybullet (World, Robot, sonar
  ring, overhead camera, Printer, Battery) and the scenario's Timeline. It answers the
  sensing queries (camera image, sonar ring, head-sonar measure, odometry and gripper
  state, the printer's status), executes the base's commands (drive a leg, grasp,
  release, dock, charge, dwell) on its resource ``hero.base`` (capacity 1), publishes
  the battery meter as the facts ``hero.battery`` / ``hero.battery.t`` and records the
  trace (inform ``hero.trace``, stamped with simulated time).
* ``vision navigation door`` — overhead vision (cups, obstacles, occupancy grid from the
  image), grid/route planning with replanning, door detection.
* ``task manipulation printer battery`` — goals and priorities, sonar verification and
  pick/place, the printer's polling monitor, the battery's monitor and estimate.

Simulated time runs in lockstep with the robot's work: it advances only while the base
executes a command (as fast as the computer can simulate while driving; paced at
``IDLE_PACE`` wall seconds per simulated second while dwelling or charging, so that
central's wall-clock monitors see the printer finish or the door open). Between two
commands the world waits for the robot's software: a drive is cut into legs of at most
``LEG`` metres, each preceded by a look of the camera (command ``hero.nav.check``).
"""
from __future__ import annotations

import argparse
import base64
import itertools
import json
import logging
import math
import queue
import signal
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from modules.errors import TaskFailed, TcaError
from modules.sdk import Module

__all__ = ["Sim", "Vision", "Navigation", "Door", "Manipulation", "PrinterModule", "BatteryModule", "Task",
           "MODULES", "main"]

log = logging.getLogger("tca.hero")

S = "string"            # every structured message carries JSON text
DT = 0.1                # simulated s per motion step
LEG = 0.6               # m driven between two looks of the camera
IDLE_STEP = 1.0         # simulated s per step while dwelling or charging
IDLE_PACE = 0.004       # wall s per idle step
LOW = 0.25              # battery fraction that counts as low
RESERVE = 0.1           # fraction of the charge a plan may never use
STAND_OFF = 0.45        # m from an object's centre to where the robot stands to handle it
STALE = 0.35            # m: a leg that starts farther than this from the robot is stale
REFLEX = 0.26           # m from the base centre: the sonar stops the base before a bump
DOOR_BOX = (8.03, 2.6, 8.12, 3.4)
DOOR_CLOSED = "the door is closed"
GRIPPER_BUSY = "the gripper holds a cup"
BIN_ZONE = (0.2, 4.5, 0.3)


def dumps(x: Any) -> str:
    """JSON text (numpy numbers as plain numbers)."""
    return json.dumps(x, default=lambda o: o.item() if hasattr(o, "item") else str(o))


def in_lab(xy: Any) -> bool:
    """Whether a point is on the lab's floor (where the camera sees)."""
    return 0.0 <= xy[0] <= 8.0 and 0.0 <= xy[1] <= 6.0


class Tracer:
    """Sends trace records (``hero.trace``) to the recorder in the sim process."""

    def __init__(self, m: Module) -> None:
        self.m = m

    def __call__(self, kind: str, what: str, why: str = "", beat: str | None = None,
                 t: float | None = None, **data: Any) -> None:
        rec: dict[str, Any] = {"module": self.m.name, "kind": kind, "what": what, "why": why,
                               "wall": time.time()}
        if beat:
            rec["beat"] = beat
        if t is not None:
            rec["t"] = t
        if data:
            rec["data"] = data
        try:
            self.m.inform("hero.trace", dumps(rec))
        except TcaError as e:
            log.warning("trace lost: %s (%s)", what, e)


class Part:
    """A robot-software module: a Module, a tracer, shared little helpers."""

    name = "hero.part"
    capacity = 2

    def __init__(self, connect: str | None = None) -> None:
        self.m = Module(self.name, connect, capacity=self.capacity, timeout=20.0)
        self.trace = Tracer(self.m)
        self.lock = threading.RLock()
        self.setup()

    def setup(self) -> None:
        """Declare the handlers (subclasses)."""

    def start(self) -> None:
        """Runs once the module is connected (subclasses)."""

    def ask(self, name: str, data: Any = None, timeout: float | None = None) -> Any:
        """A query with JSON text in and out."""
        out = self.m.query(name, dumps(data if data is not None else {}), timeout=timeout)
        return json.loads(out) if isinstance(out, str) and out else out

    def state(self) -> dict[str, Any]:
        """The robot's odometry, gripper and battery (the sim's ``hero.sim.state``)."""
        return self.ask("hero.sim.state")

    def fact(self, key: str, default: Any = None) -> Any:
        try:
            return self.m.bb.get(key)["value"]
        except (KeyError, TcaError):
            return default


# ============================================================================================
# the simulated world
# ============================================================================================
class Sim:
    """Module ``hero.sim``: the pybullet world, the robot's hardware and the scenario."""

    name = "hero.sim"

    def __init__(self, scenario: str = "paper", seed: int = 0, connect: str | None = None) -> None:
        from .battery import Battery
        from .camera import OverheadCamera
        from .printer import Printer
        from .robot import Robot
        from .scenario import Timeline, paper_events, random_events
        from .sonar import SonarRing
        from .world import PLACES, World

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
        from .scenario import apply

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
        rows, cols = img.shape
        return dumps({"t": img.time, "rows": rows, "cols": cols, "x_min": img.x_min, "y_max": img.y_max,
                      "resolution": img.resolution, "centre": list(img.centre), "camera_height": img.camera_height,
                      "rgb": base64.b64encode(zlib.compress(img.rgb.tobytes(), 1)).decode()})

    def sonar(self, text: str) -> str:
        with self.lock:
            r = self.ring.sweep(self.robot)
            return dumps({"t": self.world.time, "readings": [float(v) for v in r], "pose": list(self.robot.pose),
                          "max_range": self.ring.max_range})

    def measure(self, text: str) -> str:
        from .sonar import measure_object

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
        from .robot import wrap_angle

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
        from .planner import Segment, WallFollower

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
        from .robot import GraspError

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
        from .robot import GraspError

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
        from .world import DOCK_HEADING, PLACES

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
        from .world import DESK_Z, PLACES

        with self.lock:
            objs = [{"id": o.id, "kind": o.kind, "x": o.x, "y": o.y, "z": o.z, "size": list(o.size)}
                    for o in self.world.objects()]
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
            json.dump(doc, f, default=lambda o: o.item() if hasattr(o, "item") else str(o))
        return path

    def start(self) -> None:
        self.tick(0.0)  # the events at t = 0 (the cups)

    def close(self) -> None:
        self.m.close()
        self.world.close()


# ============================================================================================
# perception
# ============================================================================================
def decode_image(d: dict[str, Any]) -> Any:
    from .camera import PlanImage

    rgb = np.frombuffer(zlib.decompress(base64.b64decode(d["rgb"])), np.uint8).reshape(d["rows"], d["cols"], 3)
    return PlanImage(rgb, d["x_min"], d["y_max"], d["resolution"], tuple(d["centre"]), d["camera_height"], d["t"])


class Vision(Part):
    """``hero.vision``: cup-like blobs and obstacles as facts, the occupancy grid, regions."""

    name = "hero.vision"

    def setup(self) -> None:
        self.known: list[tuple[float, float, float]] = []   # obstacles seen so far
        self.cups: dict[int, tuple[float, float]] = {}
        self.looked = False
        m = self.m
        m.handler("hero.vision.look", format=S, reply_format=S)(self.look)
        m.handler("hero.vision.grid", format=S, reply_format=S)(self.grid)
        m.handler("hero.vision.region", format=S, reply_format=S)(self.region)

    def image(self) -> Any:
        return decode_image(self.ask("hero.sim.image"))

    def zones(self) -> list[tuple[float, float, float]]:
        """Floor vision leaves out: the bin (delivered cups) and a printout lying on the floor."""
        z = [BIN_ZONE]
        if self.fact("hero.printout.where") == "floor":
            z.append((self.fact("hero.printout.x", 0.0), self.fact("hero.printout.y", 0.0), 0.25))
        return z

    def _obstacles(self, img: Any, blobs: list[Any]) -> list[dict[str, Any]]:
        """Track free-standing obstacles: facts, and a trace when a new one appears."""
        out = []
        for b in blobs:
            if b.kind != "obstacle" or b.size < 0.12:
                continue
            near = [k for k, (x, y, s) in enumerate(self.known) if math.dist((x, y), (b.x, b.y)) < max(0.45, s)]
            if not near:
                self.known.append((b.x, b.y, b.size))
                k = len(self.known) - 1
                for key, v in (("x", b.x), ("y", b.y), ("size", b.size), ("t", img.time)):
                    self.m.bb.set(f"hero.obstacle.{k}.{key}", round(float(v), 3))
                if self.looked:
                    self.trace("perception", f"new obstacle {k} at ({b.x:.2f}, {b.y:.2f}), {b.size:.2f} m across",
                               "a free-standing blob in the overhead image that was not there before",
                               beat="obstacle_detected", t=img.time, x=b.x, y=b.y, size=b.size)
            out.append({"x": b.x, "y": b.y, "size": b.size})
        return out

    def look(self, text: str) -> str:
        from .vision import find_blobs

        with self.lock:
            img = self.image()
            blobs = find_blobs(img, ignore=self.zones())
            obstacles = self._obstacles(img, blobs)
            cups = []
            for b in (b for b in blobs if b.kind == "cup"):
                cid = next((k for k, (x, y) in self.cups.items() if math.dist((x, y), (b.x, b.y)) < 0.2), None)
                if cid is None:
                    cid = len(self.cups) + 1
                    self.cups[cid] = (b.x, b.y)
                    for key, v in (("x", b.x), ("y", b.y), ("size", b.size)):
                        self.m.bb.set(f"hero.cup.{cid}.{key}", round(float(v), 3))
                cups.append({"id": cid, "x": b.x, "y": b.y, "size": b.size})
            if not self.looked:
                self.trace("perception", f"{len(cups)} cup-like objects and {len(obstacles)} obstacles in view: "
                           + ", ".join(f"cup {c['id']} at ({c['x']:.2f}, {c['y']:.2f})" for c in cups),
                           "red blobs of cup size in the overhead image (the sonar will check their shape)",
                           beat="cups_spotted" if cups else None, t=img.time, cups=cups, obstacles=obstacles)
            self.looked = True
            return dumps({"t": img.time, "cups": cups, "obstacles": obstacles})

    def grid(self, text: str) -> str:
        from .vision import find_blobs, occupancy_grid

        req = json.loads(text or "{}")
        with self.lock:
            img = self.image()
            zones = self.zones() + [tuple(z) for z in req.get("ignore", [])]
            if self.looked:
                self._obstacles(img, find_blobs(img, ignore=zones))
            g = occupancy_grid(img, ignore=zones)
        ny, nx = g.occupied.shape
        return dumps({"t": img.time, "x0": g.x0, "y0": g.y0, "res": g.resolution, "ny": ny, "nx": nx,
                      "occ": base64.b64encode(np.packbits(g.occupied.ravel())).decode()})

    def region(self, text: str) -> str:
        """Fraction of ``box = [x0, y0, x1, y1]`` that shows something (not floor, cup, robot)."""
        from .vision import classify_pixels

        x0, y0, x1, y1 = json.loads(text)["box"]
        img = self.image()
        other = classify_pixels(img)["other"]
        u0, v0 = img.world_to_pixel(x0, y1)
        u1, v1 = img.world_to_pixel(x1, y0)
        sub = other[max(0, int(v0)):int(v1) + 1, max(0, int(u0)):int(u1) + 1]
        return dumps({"t": img.time, "fraction": float(sub.mean()) if sub.size else 0.0})


class Door(Part):
    """``hero.door``: whether the lab door is closed, from the overhead camera."""

    name = "hero.door"
    capacity = 1

    def setup(self) -> None:
        self.known: str | None = None
        self.polled: str | None = None
        self.m.handler("hero.door.check", format=S, reply_format=S)(lambda _: dumps(self.check()))
        self.m.handler("hero.door.changed", reply_format="boolean")(self.changed)

    def check(self) -> dict[str, Any]:
        r = self.ask("hero.vision.region", {"box": list(DOOR_BOX)})
        state = "closed" if r["fraction"] > 0.5 else "open"
        with self.lock:
            if state != self.known:
                first = self.known is None
                self.known = state
                self.m.bb.set("hero.door.t", round(r["t"], 3))
                self.m.bb.set("hero.door", state)
                if state == "closed":
                    self.trace("perception", "the lab door is closed", f"the doorway is {r['fraction']:.0%} covered "
                               "in the overhead image", beat="door_closed", t=r["t"])
                else:
                    self.trace("perception", "the lab door is open" if first else "the lab door is open again",
                               "the doorway shows floor in the overhead image", t=r["t"])
        return {"state": state, "t": r["t"]}

    def changed(self, _: Any = None) -> bool:
        state = self.check()["state"]
        with self.lock:
            was, self.polled = self.polled, state
        return was is not None and was != state


# ============================================================================================
# navigation
# ============================================================================================
@dataclass
class GotoState:
    """What navigation keeps about one ``hero.goto`` node."""

    node: int
    key: str
    root: str
    dest: tuple[float, float]
    name: str
    face: Any
    path: Any = None
    legs: dict[int, list[dict[str, Any]]] = field(default_factory=dict)
    pending: Any = None        # a route found by a failure handler, for the next expansion
    replans: int = 0
    expanded: int = 0


def split_legs(seg: Any) -> list[dict[str, Any]]:
    """A segment as legs: first a turn toward its first waypoint, then pieces of <= LEG m."""
    pts = [tuple(map(float, p)) for p in seg.waypoints]
    legs: list[dict[str, Any]] = []
    if len(pts) < 2:
        return legs
    legs.append({"pts": [pts[0]], "turn": pts[1]})
    cur, acc = [pts[0]], 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        d = math.dist(a, b)
        pos = 0.0
        while d - pos > 1e-9:
            step = min(LEG - acc, d - pos)
            pos += step
            acc += step
            p = (a[0] + (b[0] - a[0]) * pos / d, a[1] + (b[1] - a[1]) * pos / d)
            if acc >= LEG - 1e-9 or pos >= d - 1e-9:
                cur.append(p)
            if acc >= LEG - 1e-9:
                legs.append({"pts": cur, "turn": None})
                cur, acc = [p], 0.0
    if len(cur) > 1:
        legs.append({"pts": cur, "turn": None})
    return legs


def plan_between(grid: Any, start: Any, dest: Any, name: str) -> Any:
    """A path inside the lab (grid), out to the workstation, or back in from it."""
    from .planner import plan_path, route_from_workstation, route_to_workstation

    start, dest = (float(start[0]), float(start[1])), (float(dest[0]), float(dest[1]))
    if in_lab(start) and in_lab(dest):
        return plan_path(grid, start, dest, "robot", name)
    if in_lab(start):
        return route_to_workstation(grid, start, "robot")
    if in_lab(dest):
        return route_from_workstation(grid, dest, name)
    return None


class Navigation(Part):
    """``hero.navigation``: goals ``hero.goto`` / ``hero.segment``, command ``hero.nav.check``,
    failure handlers that detour a blocked segment or replan the whole route, estimates."""

    name = "hero.navigation"
    capacity = 2

    def setup(self) -> None:
        self.gotos: dict[int, GotoState] = {}
        self.by_key: dict[str, GotoState] = {}
        self.roots: dict[str, list[str]] = {}
        self.seg_of: dict[int, tuple[int, int]] = {}   # segment node -> (goto node, index)
        self.planned = threading.Condition(self.lock)
        m = self.m
        m.handler("hero.goto", cls="goal", format=S)(self.goto)
        m.handler("hero.segment", cls="goal", format=S)(self.segment)
        m.handler("hero.face", cls="goal", format=S)(self.face)
        m.handler("hero.nav.check", cls="command", format=S)(self.check)
        m.handler("hero.nav.estimate", format=S, reply_format=S)(self.estimate)
        m.on_failure("hero.segment")(self.segment_failed)
        m.on_failure("hero.goto")(self.goto_failed)

    def grid(self, ignore: list[Any] | None = None) -> tuple[Any, float]:
        from .vision import OccupancyGrid

        r = self.ask("hero.vision.grid", {"ignore": ignore or []})
        n = r["ny"] * r["nx"]
        occ = np.unpackbits(np.frombuffer(base64.b64decode(r["occ"]), np.uint8))[:n].reshape(r["ny"], r["nx"])
        return OccupancyGrid(occ.astype(bool), r["x0"], r["y0"], r["res"]), r["t"]

    def pose(self) -> tuple[float, float]:
        p = self.state()["pose"]
        return float(p[0]), float(p[1])

    @staticmethod
    def approach(grid: Any, target: Any, start: Any, stand_off: float) -> tuple[float, float] | None:
        """Where to stand ``stand_off`` from ``target``: on the side facing ``start`` if free."""
        base = math.atan2(target[1] - start[1], target[0] - start[0])
        for k in (0, 1, -1, 2, -2, 3, -3, 4, -4, 5, -5, 6):
            a = base + k * math.pi / 6
            p = (target[0] - stand_off * math.cos(a), target[1] - stand_off * math.sin(a))
            if in_lab(p) and grid.is_free(*p):
                return p
        return None

    # -- goals ------------------------------------------------------------------------------
    def goto(self, text: str, ctx: Any) -> None:
        """Plan the way to ``to`` (from the end of goto ``after`` when planning ahead)."""
        d = json.loads(text)
        node = ctx.node
        with self.lock:
            st = self.gotos.get(node)
        pose = self.pose()
        grid, t_img = self.grid()
        start = pose
        if st is None:
            prev = self._planned_end(d.get("after"))
            if prev is not None and math.dist(prev, pose) > STALE:
                start = prev
            to = tuple(d["to"])
            dest = self.approach(grid, to, start, float(d["stand_off"])) if d.get("stand_off") else to
            if dest is None:
                raise TaskFailed(f"no free place to stand near {d.get('name')} at {to}", {"no_place": True})
            st = GotoState(node, d["key"], d.get("root", ""), dest, d.get("name", "goal"), d.get("face"))
            with self.lock:
                self.gotos[node], self.by_key[st.key] = st, st
                keys = self.roots.setdefault(st.root, [])
                if st.key not in keys:
                    keys.append(st.key)
        path, st.pending = st.pending, None
        if path is None:
            if d.get("stand_off") and st.expanded:  # stand on the side the robot now comes from
                st.dest = self.approach(grid, tuple(d["to"]), start, float(d["stand_off"])) or st.dest
            path = plan_between(grid, start, st.dest, st.name)
        if path is None:
            raise TaskFailed(f"no path from ({start[0]:.2f}, {start[1]:.2f}) to {st.name}", {"no_path": True})
        with self.lock:
            st.path, st.expanded, st.legs = path, st.expanded + 1, {}
            self.planned.notify_all()
        self.m.bb.set(f"hero.plan.{st.key}.length", round(path.length, 3))
        if self._ahead(node):
            beat = {"bin": "receptacle_path_preplanned", "workstation": "workstation_path_preplanned"}.get(st.name)
            self.trace("plan", f"path to {st.name} planned ahead: {path.length:.1f} m over "
                       f"{' -> '.join(path.nodes)}", "planning runs ahead of execution: earlier steps still run, "
                       "and the path starts where they will leave the robot", beat=beat, t=t_img, root=st.root,
                       segments=[s.kind for s in path.segments])
        else:
            self.trace("plan", f"path to {st.name}: {path.length:.1f} m over {' -> '.join(path.nodes)}",
                       "A* on the camera's occupancy grid" + (", sonar legs outside the lab" if
                                                              any(s.kind == 'sonar' for s in path.segments) else ""),
                       t=t_img, root=st.root)
        for i in range(len(path.segments)):
            self.m.expand_goal("hero.segment", dumps({"goto": node, "seg": i}))

    def _ahead(self, node: int) -> bool:
        """Whether the goto is planned ahead of execution: an earlier step of its parent
        (going somewhere, picking up) is not achieved yet."""
        try:
            parent = self.m.tree(node)[0]["parent"]
            if not parent:
                return False
            kids = self.m.tree(parent)[0]["children"]
        except (TcaError, IndexError):
            return False
        earlier = list(itertools.takewhile(lambda c: c["id"] != node, kids))
        return any(c["state"] not in ("achieved", "killed") and c["class"] != "monitor" for c in earlier)

    def face(self, text: str) -> None:
        """Turn the base toward a point (a root's first motion: it waits for the base)."""
        d = json.loads(text)
        self.m.execute_command("hero.drive", dumps({"turn": d["to"], "root": d.get("root")}))

    def _planned_end(self, key: str | None) -> tuple[float, float] | None:
        if not key:
            return None
        with self.lock:
            end = time.monotonic() + 5.0
            while True:
                st = self.by_key.get(key)
                if st is not None and st.path is not None:
                    return st.path.segments[-1].goal if st.path.segments else st.dest
                if time.monotonic() > end:
                    return None
                self.planned.wait(0.2)

    def segment(self, text: str, ctx: Any) -> None:
        """A segment as commands: look, then drive, leg by leg."""
        d = json.loads(text)
        with self.lock:
            st = self.gotos[d["goto"]]
            i = d["seg"]
            seg = st.path.segments[i]
            legs = split_legs(seg)
            st.legs[i] = legs
            self.seg_of[ctx.node] = (st.node, i)
        last = i == len(st.path.segments) - 1
        for k, leg in enumerate(legs):
            self.m.execute_command("hero.nav.check", dumps({"goto": st.node, "seg": i, "leg": k}))
            cmd: dict[str, Any] = {"root": st.root, "from": leg["pts"][0], "kind": seg.kind, "wall": seg.wall}
            if leg["turn"] is not None:
                cmd["turn"] = leg["turn"]
            else:
                cmd["waypoints"] = leg["pts"]
            if last and k == len(legs) - 1 and st.face is not None:
                cmd["face"] = st.face
            self.m.execute_command("hero.drive", dumps(cmd))

    # -- monitoring -------------------------------------------------------------------------
    def _remaining(self, st: GotoState, i: int, k: int) -> Any:
        from .planner import Path, Segment

        seg = st.path.segments[i]
        legs = st.legs.get(i) or split_legs(seg)
        pts = [tuple(legs[k]["pts"][0])] + [tuple(p) for leg in legs[k:] for p in leg["pts"][1:]]
        if len(pts) < 2:
            pts = [pts[0], tuple(seg.goal)]
        first = Segment(seg.start, seg.end, tuple(pts), seg.kind, seg.wall, seg.revision)
        return Path((first,) + tuple(st.path.segments[i + 1:]))

    def check(self, text: str) -> None:
        """Before a leg: is the robot where the leg starts, and is the rest of the way clear?"""
        from .planner import Path, path_blocked, replan_segment

        d = json.loads(text)
        with self.lock:
            st = self.gotos[d["goto"]]
        i, k = d["seg"], d["leg"]
        pose = self.pose()
        with self.lock:
            rest = self._remaining(st, i, k)
        start = rest.segments[0].waypoints[0]
        if math.dist(pose, start) > STALE:
            raise TaskFailed(f"the robot is at ({pose[0]:.2f}, {pose[1]:.2f}), not where the plan expects it",
                             {"stale": True})
        if rest.segments[0].kind == "sonar":
            self._sonar_clear(rest.segments[0])
        grid, t_img = self.grid()
        self._write_length(st, rest.length)
        j = path_blocked(rest, grid)
        if j is None:
            return
        seg = rest.segments[j]
        info: dict[str, Any] = {"blocked": i + j, "kind": seg.kind, "t": t_img}
        if seg.kind == "door":
            info["door"] = self.ask("hero.door.check")["state"]
            raise TaskFailed(f"the doorway ({seg.start} -> {seg.end}) is blocked: door {info['door']}", info)
        if j == 0 and seg.kind == "grid":
            new = replan_segment(st.path, i, grid, start=pose)
            if new is not None and path_blocked(Path(tuple(new.segments[i:])), grid) is None:
                with self.lock:
                    old = st.path.segments[i].length
                    st.path = new
                info.update(detour=True, old=old, new=new.segments[i].length, t=t_img)
        raise TaskFailed(f"something blocks segment {seg.start} -> {seg.end}", info)

    def _sonar_clear(self, seg: Any) -> None:
        """Outside the camera's view: the sonar ring must show the leg's way clear."""
        r = self.ask("hero.sim.sonar")
        x, y, th = r["pose"]
        a, b = seg.waypoints[0], seg.waypoints[-1]
        bearing = math.atan2(b[1] - a[1], b[0] - a[0]) - th
        n = len(r["readings"])
        near = [v for k, v in enumerate(r["readings"])
                if abs((2 * math.pi * k / n - bearing + math.pi) % (2 * math.pi) - math.pi) <= math.radians(20)]
        ahead = min(near) if near else r["max_range"]
        length = math.dist((x, y), b)
        if ahead < min(length, 1.0) + 0.1:
            raise TaskFailed(f"the sonar shows something {ahead:.2f} m ahead in the corridor",
                             {"sonar_blocked": True, "t": r["t"]})

    def _write_length(self, st: GotoState, remaining: float) -> None:
        """``hero.plan.length``: what is left of the current root's planned driving."""
        with self.lock:
            keys = self.roots.get(st.root, [])
            later = keys[keys.index(st.key) + 1:] if st.key in keys else []
            extra = sum(self.by_key[k].path.length for k in later if self.by_key[k].path is not None)
        self.m.bb.set("hero.plan.length", round(remaining + extra, 3), wait=False)

    # -- failures ---------------------------------------------------------------------------
    def segment_failed(self, f: dict[str, Any]) -> dict[str, Any]:
        """A leg failed: detour round an obstacle on this segment, else pass it to the goto."""
        from .planner import replan_segment

        data = f.get("data") or {}
        if f["context_retries"] >= 4:
            return {"action": "bypass"}
        if data.get("detour"):
            self.trace("replan", f"detour on the blocked segment: {data['old']:.1f} m -> {data['new']:.1f} m",
                       "an obstacle is on this segment and A* finds a way round it",
                       beat="path_replanned", t=data.get("t"))
            return {"action": "replan", "reason": "detour round the obstacle"}
        if data.get("sonar") and data.get("echo"):
            with self.lock:
                owner = self.seg_of.get(f["context"])
                st = self.gotos.get(owner[0]) if owner else None
            if st is not None and owner is not None:
                grid, t_img = self.grid()
                grid = grid.with_obstacle(data["echo"][0], data["echo"][1], 0.15)
                new = replan_segment(st.path, owner[1], grid, start=self.pose())
                if new is not None:
                    with self.lock:
                        st.path = new
                    self.trace("replan", "detour round what the sonar found", "the sonar stopped the base short "
                               "of an obstacle the camera had not shown", beat="path_replanned", t=t_img)
                    return {"action": "replan", "reason": "detour round the sonar echo"}
        return {"action": "bypass"}

    def goto_failed(self, f: dict[str, Any]) -> dict[str, Any]:
        """No detour on the segment: replan the whole route from where the robot is."""
        from .planner import path_blocked

        data = f.get("data") or {}
        with self.lock:
            st = self.gotos.get(f["context"])
        if st is None or f["context_retries"] >= 6 or data.get("no_path") or data.get("no_place"):
            return {"action": "bypass"}
        pose = self.pose()
        if data.get("stale"):
            self.trace("replan", f"plan to {st.name} is stale: replanned from where the robot is",
                       "the goal waited (suspended) or planning ran ahead of a different outcome")
            return {"action": "replan"}
        grid, t_img = self.grid()
        new = plan_between(grid, pose, st.dest, st.name)
        if new is not None and path_blocked(new, grid) is None:
            st.pending = new
            self.trace("replan", f"route to {st.name} replanned at a higher level: {new.length:.1f} m",
                       f"segment {data.get('blocked')} has no detour", beat="path_replanned", t=t_img)
            return {"action": "replan"}
        why = f"door {data['door']}" if data.get("door") else "no way round"
        self.trace("replan", f"no route to {st.name} now ({why})", "neither a detour nor another route: "
                   "the failure goes to the task", t=t_img)
        return {"action": "bypass"}

    def estimate(self, text: str) -> str:
        """Length (m) of a tour through ``points`` on the current grid (straight lines if no path)."""
        from .planner import nearest_free

        pts = [tuple(p) for p in json.loads(text)["points"]]
        grid, _ = self.grid()
        total = 0.0
        for a, b in zip(pts[:-1], pts[1:]):
            a2 = nearest_free(grid, a, 0.7) if in_lab(a) else a
            b2 = nearest_free(grid, b, 0.7) if in_lab(b) else b
            p = plan_between(grid, a2 or a, b2 or b, "estimate") if a2 and b2 else None
            total += p.length if p is not None else 1.4 * math.dist(a, b)
        return dumps({"length": total})


# ============================================================================================
# manipulation, printer, battery
# ============================================================================================
class Manipulation(Part):
    """``hero.manipulation``: sonar verification of cups, pick and place planning."""

    name = "hero.manipulation"

    def setup(self) -> None:
        self.dropped = False
        m = self.m
        m.handler("hero.verify", cls="command", format=S)(self.verify)
        m.handler("hero.pick", cls="goal", format=S)(self.pick)
        m.handler("hero.place", cls="goal", format=S)(self.place)
        m.handler("hero.manip.done", cls="command", format=S)(self.done)

    def verify(self, text: str) -> None:
        """Measure the object's height and width with the head sonar; compare with the cup model."""
        from .sonar import CUP_MODEL, matches_cup_model

        d = json.loads(text)
        r = self.ask("hero.sim.measure", {"x": d["x"], "y": d["y"]})
        h, w = r["height"], r["width"]
        if not matches_cup_model(h, w):
            self.trace("perception", f"object {d['cup']} is not a cup: {h:.3f} m high, {w:.3f} m wide",
                       f"the cup model is {CUP_MODEL.height} x {CUP_MODEL.width} m", t=r["t"], cup=d["cup"])
            raise TaskFailed(f"object {d['cup']} is not a cup ({h:.3f} x {w:.3f} m)", {"not_cup": True})
        self.trace("perception", f"cup {d['cup']} verified: {h:.3f} m high, {w:.3f} m wide",
                   "the head sonar's measure matches the cup model", beat="cup_verified_by_sonar", t=r["t"],
                   cup=d["cup"])

    def pick(self, text: str) -> None:
        """Plan a grasp: the gripper closes on the object of the right kind at (x, y)."""
        d = json.loads(text)
        kinds = ["paper"] if d["what"] == "printout" else ["cup", "distractor"]
        self.m.execute_command("hero.arm.grasp", dumps({"x": d["x"], "y": d["y"], "kinds": kinds,
                                                        "root": d.get("root")}))
        self.m.execute_command("hero.manip.done", dumps({**d, "event": "picked"}))

    def place(self, text: str) -> None:
        """Plan a placement: into the bin, onto the desk, or a free spot of floor by the robot."""
        from .world import DESK_Z, PLACES

        d = json.loads(text)
        where = d["where"]
        if where == "bin":
            rel = {"xy": list(PLACES["bin"]), "z": 0.02}
        elif where == "workstation":
            rel = {"xy": list(PLACES["workstation"]), "z": DESK_Z}
        else:
            rel = {"xy": self._free_floor(), "z": 0.0}
        self.m.execute_command("hero.arm.release", dumps({**rel, "root": d.get("root")}))
        self.m.execute_command("hero.manip.done", dumps({**d, "event": "placed"}))

    def _free_floor(self) -> list[float] | None:
        """A spot 0.35 m from the base (ahead first) that the camera shows free."""
        st = self.state()
        x, y, th = st["pose"]
        try:
            from .vision import OccupancyGrid

            r = self.ask("hero.vision.grid", {})
            n = r["ny"] * r["nx"]
            occ = np.unpackbits(np.frombuffer(base64.b64decode(r["occ"]), np.uint8))[:n].reshape(r["ny"], r["nx"])
            grid = OccupancyGrid(occ.astype(bool), r["x0"], r["y0"], r["res"])
        except TcaError:
            return None
        for k in (0, 1, -1, 2, -2, 3, -3, 4):
            a = th + k * math.pi / 4
            p = (x + 0.35 * math.cos(a), y + 0.35 * math.sin(a))
            if in_lab(p) and grid.clearance(*p) > 0.15:
                return [p[0], p[1]]
        return None

    def done(self, text: str) -> None:
        """After the arm moved: check the gripper, record what happened, tell the timeline."""
        d = json.loads(text)
        st = self.state()
        what, ev = d["what"], d["event"]
        if ev == "picked":
            want = "paper" if what == "printout" else None
            if st["holding"] is None or (want and st["holding"] != want):
                raise TaskFailed(f"the gripper holds {st['holding']}, not the {what}", {"grasp": True})
            if what == "printout":
                self.m.bb.set("hero.printout.where", "held")
                self.trace("manipulation", "printout picked up", "the gripper holds it", beat="printout_picked")
                self.m.inform("hero.sim.milestone", "paper_picked")
            else:
                self.m.bb.set(f"hero.cup.{d['cup']}.status", "held")
                self.trace("manipulation", f"cup {d['cup']} picked up", "grasp planned at the measured position",
                           beat="cup_picked", cup=d["cup"])
            return
        if st["holding"] is not None:
            raise TaskFailed(f"the gripper still holds {st['holding']}", {"grasp": True})
        rel = st.get("last_release") or {}
        if what == "cup":
            self.m.bb.set(f"hero.cup.{d['cup']}.status", "delivered")
            self.trace("manipulation", f"cup {d['cup']} dropped into the bin", "", beat="cup_delivered", cup=d["cup"])
            if not self.dropped:
                self.dropped = True
                self.m.inform("hero.sim.milestone", "first_cup_dropped")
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


class PrinterModule(Part):
    """``hero.printer``: the printer's status, and waiting for a printout with a polling monitor."""

    name = "hero.printer"

    def setup(self) -> None:
        self.last: str | None = None
        m = self.m
        m.handler("hero.printer.status", format=S, reply_format=S)(lambda _: dumps(self.status()))
        m.handler("hero.printer.finished", reply_format="boolean")(lambda _: self.status()["status"] == "done")
        m.handler("hero.fetch_printout", cls="goal", format=S)(self.fetch)
        m.handler("hero.printer.ready", cls="inform", format=S)(self.ready)

    def status(self) -> dict[str, Any]:
        s = self.ask("hero.sim.printer")
        if s["status"] != self.last:
            self.last = s["status"]
            self.m.bb.set("hero.printer.status", s["status"])
        return s

    def fetch(self, text: str) -> None:
        """At the printer: wait (dwell) while a polling monitor watches for 'printing finished'."""
        from .world import PLACES

        d = json.loads(text)
        seen = self.status()
        dwell = self.m.execute_command("hero.dwell", dumps({"max_s": 900.0, "root": d.get("root")}))
        tx, ty = PLACES["printer_tray"]
        self.m.expand_goal("hero.pick", dumps({"what": "printout", "x": tx, "y": ty, "root": d.get("root")}))
        self.m.interval_monitor("hero.printer.finished", ("inform", "hero.printer.ready", dumps({"dwell": dwell})),
                                period=0.02, max_fires=1)
        self.trace("monitor", f"watching the printer (status {seen['status']})",
                   "an interval monitor polls 'printing finished'; the robot waits by the tray",
                   beat="printer_monitored", t=seen["t"])

    def ready(self, text: str) -> None:
        d = json.loads(text)
        self.trace("monitor", "printing finished: the printout is on the tray", "the polling monitor fired")
        try:
            self.m.kill(d["dwell"])
        except TcaError as e:
            log.info("dwell already over: %s", e)


class BatteryModule(Part):
    """``hero.battery``: a monitor on ``hero.battery``, the charge-suffices estimate as
    blackboard constraints, and the recharge goal."""

    name = "hero.battery"

    def setup(self) -> None:
        from .battery import Battery

        self.model = Battery()
        self.n = itertools.count()
        m = self.m
        m.handler("hero.battery.low", cls="inform")(self.low)
        m.handler("hero.battery.suffices", format=S, reply_format=S)(
            lambda text: dumps(self.suffices(**json.loads(text))))
        m.handler("hero.battery.required", format=S, reply_format=S)(self.required)
        m.handler("hero.recharge", cls="goal", format=S)(self.recharge)
        m.handler("hero.battery.docked", cls="command", format=S)(self.docked)

    def start(self) -> None:
        self.m.expr_monitor(f"hero.battery < {LOW}", ("inform", "hero.battery.low"), max_fires=None, parent=0,
                            label="battery_watch")

    def need(self, length: float, arm_uses: int = 2, dwell: float = 0.0) -> float:
        return self.model.estimate_needed(max(0.0, length), arm_uses=arm_uses, dwell=dwell) / self.model.capacity

    def suffices(self, length: float, arm_uses: int = 2, dwell: float = 0.0) -> dict[str, Any]:
        """Constrain ``hero.plan.energy + RESERVE <= hero.battery``, then write the plan's
        energy: a rejection means the charge does not suffice."""
        from blackboard import Inconsistent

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
        else:
            self.trace("battery", f"battery low ({r['charge']:.0%}): the charge does not suffice",
                       f"the blackboard refused hero.plan.energy = {r['need']:.3f}: {r['conflict']}",
                       beat="battery_low_recharge", t=t, **r)
            self.m.inform("hero.task.battery", dumps(r))

    def required(self, text: str) -> str:
        d = json.loads(text)
        return dumps({"fraction": min(1.0, self.need(d["length"], d.get("arm_uses", 2)) + RESERVE + 0.05)})

    def recharge(self, text: str) -> None:
        """Go to the charger, dock, charge until ``until``."""
        from .world import PLACES

        d = json.loads(text)
        k = f"{d.get('root', 'dock')}x{next(self.n)}_dock"
        self.m.expand_goal("hero.face", dumps({"to": list(PLACES["dock"]), "root": d.get("root")}))
        self.m.expand_goal("hero.goto", dumps({"key": k, "root": d.get("root", ""), "to": list(PLACES["dock"]),
                                               "name": "dock"}), label=k, delay_planning=True)
        self.m.execute_command("hero.dock", "{}")
        self.m.execute_command("hero.battery.docked", dumps(d))
        self.m.execute_command("hero.charge", dumps({"until": d["until"], "max_s": d.get("max_s", 3600.0),
                                                     "hold": bool(d.get("hold"))}))

    def docked(self, text: str) -> None:
        d = json.loads(text)
        st = self.state()
        if not st["docked"]:
            raise TaskFailed("not on the dock", {"dock": True})
        self.trace("battery", f"docked, charging from {st['battery']:.0%} to {d['until']:.0%}", d.get("reason", ""),
                   beat="docked_charging")
        self.m.inform("hero.sim.milestone", "docked")


# ============================================================================================
# the task module
# ============================================================================================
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


class Task(Part):
    """``hero.task``: forms goals, orders them (closer cup first, the printer above cups) by
    decisions on ``hero.base`` and by suspending and resuming trees, re-prioritizes when the
    door is closed or the charge does not suffice."""

    name = "hero.task"
    capacity = 3
    RANK = {"park": 0, "holding": 1, "recharge": 2, "printer": 3, "cup": 4, "idle": 9}

    def setup(self) -> None:
        from .world import PLACES

        self.places = PLACES
        self.q: queue.Queue = queue.Queue()
        self.roots: dict[int, Root] = {}
        self.cups: dict[int, dict[str, Any]] = {}
        self.current: int | None = None
        self.started = self.stopped = False
        self.printer_job: dict[str, Any] | None = None
        self.chosen: list[int] = []
        self.decided = threading.Event()
        self.labels = itertools.count(1)
        m = self.m
        m.handler("hero.task.start", cls="inform")(lambda _=None: self.q.put(("start", None)))
        m.handler("hero.task.stop", cls="inform")(lambda _=None: self.q.put(("stop", None)))
        m.handler("hero.task.status", format=S, reply_format=S)(lambda _: dumps(self.status()))
        m.handler("hero.task.printer_request", cls="inform", format=S)(
            lambda text: self.q.put(("printer", json.loads(text))))
        m.handler("hero.task.door_event", cls="inform")(lambda _=None: self.q.put(("door", None)))
        m.handler("hero.task.battery", cls="inform", format=S)(lambda text: self.q.put(("battery", json.loads(text))))
        m.handler("hero.collect_cup", cls="goal", format=S)(self.collect_cup)
        m.handler("hero.deliver_printout", cls="goal", format=S)(self.deliver_printout)
        m.handler("hero.park_printout", cls="goal", format=S)(self.park_printout)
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
        self.m.expand_goal("hero.face", dumps({"to": goto["to"], "root": r.label}), label=f"{k}_face")
        self.m.expand_goal("hero.goto", dumps(goto), label=goto["key"], delay_planning=True)

    def _then_goto(self, goto: dict[str, Any], after: str, k: str) -> None:
        """A goto planned ahead, from the end of goto ``after``: once the root has the base
        (its first turn is done; a time point fixed once, so replanning ``after`` later
        cannot contradict it)."""
        self.m.expand_goal("hero.goto", dumps({**goto, "after": after}), label=goto["key"],
                           constraints=[f"end({k}_face.achievement) <= start({goto['key']}.planning)"])

    def collect_cup(self, text: str, ctx: Any) -> None:
        """Go to the cup, verify it by sonar, pick it, take it to the bin (planned ahead)."""
        d = json.loads(text)
        r = self._root_of(ctx.node)
        r.expansions += 1
        cup, k = self.cups[d["cup"]], f"{r.label}x{r.expansions}"
        xy = [cup["x"], cup["y"]]
        self._first_goto(r, k, {"key": f"{k}_cup", "root": r.label, "to": xy, "name": f"cup {d['cup']}",
                                "stand_off": STAND_OFF, "face": xy})
        self.m.execute_command("hero.verify", dumps({"cup": d["cup"], "x": xy[0], "y": xy[1]}))
        self.m.expand_goal("hero.pick", dumps({"what": "cup", "cup": d["cup"], "x": xy[0], "y": xy[1],
                                               "root": r.label}))
        self._then_goto({"key": f"{k}_bin", "root": r.label, "name": "bin", "to": list(self.places["bin_approach"]),
                         "face": list(self.places["bin"])}, f"{k}_cup", k)
        self.m.expand_goal("hero.place", dumps({"what": "cup", "cup": d["cup"], "where": "bin", "root": r.label}))

    def deliver_printout(self, text: str, ctx: Any) -> None:
        """Expanded from where the printout is now: on the tray (or still printing), on the
        floor where it was set down, or in the gripper."""
        r = self._root_of(ctx.node)
        r.expansions += 1
        k = f"{r.label}x{r.expansions}"
        where = self.fact("hero.printout.where", "tray")
        ws = {"key": f"{k}_ws", "root": r.label, "name": "workstation",
              "to": list(self.places["workstation_approach"]), "face": list(self.places["workstation"])}
        if where == "held":
            self._first_goto(r, k, ws)
        elif where == "floor":
            xy = [self.fact("hero.printout.x"), self.fact("hero.printout.y")]
            self._first_goto(r, k, {"key": f"{k}_paper", "root": r.label, "to": xy, "name": "printout",
                                    "stand_off": STAND_OFF, "face": xy})
            self.m.expand_goal("hero.pick", dumps({"what": "printout", "x": xy[0], "y": xy[1], "root": r.label}))
            self._then_goto(ws, f"{k}_paper", k)
        else:
            self._first_goto(r, k, {"key": f"{k}_printer", "root": r.label, "name": "printer",
                                    "to": list(self.places["printer_approach"]),
                                    "face": list(self.places["printer_tray"])})
            self.m.expand_goal("hero.fetch_printout", dumps({"root": r.label}), label=f"{k}_fetch",
                               delay_planning=True)
            self.m.expand_goal("hero.goto", dumps({**ws, "after": f"{k}_printer"}), label=ws["key"],
                               constraints=[f"end({k}_fetch.planning) <= start({ws['key']}.planning)"])
        self.m.expand_goal("hero.place", dumps({"what": "printout", "where": "workstation", "root": r.label}))

    def park_printout(self, text: str, ctx: Any) -> None:
        self.m.expand_goal("hero.place", dumps({"what": "printout", "where": "floor"}))

    # -- decisions ------------------------------------------------------------------------------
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
        data = {"chosen": chosen.label if chosen else None, "ranks": ranks}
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
            self.m.suspend(rid)
            with self.lock:
                r.suspended, r.blocked = True, DOOR_CLOSED
            self.q.put(("blocked", rid))
            return {"action": "replan", "reason": "door closed: re-expanded from the printout's state once it may run"}
        if "holding" in reason or data.get("grasp"):
            self.m.suspend(rid)
            with self.lock:
                r.suspended, r.blocked = True, GRIPPER_BUSY
            self.q.put(("gripper", rid))
            return {"action": "replan", "reason": "the gripper is busy: wait, then plan again"}
        if f["context_retries"] < 3:
            self.trace("replan", f"{r.label} planned again", f"failure: {reason}")
            return {"action": "replan"}
        return {"action": "bypass"}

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

    def _make(self, kind: str, msg: str, data: dict[str, Any], cup: int | None = None) -> Root:
        label = f"{kind}{cup if cup is not None else next(self.labels)}"
        with self.lock:
            rid = self.m.expand_goal(msg, dumps({**data, "root": label}), label=label, parent=0)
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
            procs_wait(lambda: all(self._queued(rid) for rid in list(self.roots)), 15.0)
        finally:
            self.m.release("hero.base")
        if len(self.roots) > 1:
            self.decided.wait(10.0)

    def _queued(self, rid: int) -> bool:
        """Whether the root's first drive waits at the base (or the root is over)."""
        doc = self.m.tree(rid)[0]
        if doc["state"] in ("achieved", "failed", "killed"):
            return True
        stack = [doc]
        while stack:
            n = stack.pop()
            if n["name"] == "hero.drive" and n["state"] == "active":
                return True
            stack.extend(n.get("children", []))
        return False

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
        r = self._make("printer", "hero.deliver_printout", {"job": d.get("job")})
        self.trace("goal", f"printer request {d.get('job')!r}: goal {r.label} formed",
                   "a delivery to the workstation ranks above collecting cups", beat="printer_request")

    def _plan_points(self, start: Any) -> tuple[list[Any], int]:
        """The tour of what is left: the printout's way to the workstation, then the cups."""
        pts, arms = [list(start)], 0
        with self.lock:
            live = [r for r in self.roots.values() if not r.final]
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

    def _reprioritize(self, why: str) -> None:
        """The door closed (or the charge fell short): set the printout down if held, and
        recharge first unless the charge covers everything that is left."""
        st = self.state()
        pts, arms = self._plan_points(st["pose"][:2])
        length = self.ask("hero.nav.estimate", {"points": pts})["length"] if len(pts) > 1 else 0.0
        est = self.ask("hero.battery.suffices", {"length": length, "arm_uses": arms})
        steps = []
        with self.lock:
            live = {r.kind for r in self.roots.values() if not r.final}
        if st["holding"] == "paper" and "park" not in live:
            self._make("park", "hero.park_printout", {})
            steps.append("set the printout down")
        if not est["suffices"] and "recharge" not in live:
            dock_pts = [list(self.places["dock"])] + pts[1:]
            dl = self.ask("hero.nav.estimate", {"points": dock_pts})["length"] if len(dock_pts) > 1 else 0.0
            until = self.ask("hero.battery.required", {"length": dl, "arm_uses": arms})["fraction"]
            until = max(until, st["battery"] + 0.05)
            self._make("recharge", "hero.recharge", {"until": round(until, 3), "reason": why})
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
            live = [r for r in self.roots.values() if not r.final]
            blocked = [r for r in live if r.blocked]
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
            live = [r for r in self.roots.values() if not r.final]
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
        with self.lock:
            return {"started": self.started, "stopped": self.stopped, "complete": self._complete(),
                    "roots": {r.label: {"id": r.id, "kind": r.kind, "final": r.final, "blocked": r.blocked}
                              for r in self.roots.values()},
                    "printer_requested": self.printer_job is not None, "chosen": self.chosen}

    def _stop(self) -> None:
        with self.lock:
            self.stopped = True
            live = [r for r in self.roots.values() if not r.final]
        for r in live:
            try:
                self.m.kill(r.id)
            except TcaError:
                pass
        for label in ("door_watch",):
            try:
                self.m.kill(label)
            except TcaError:
                pass


def procs_wait(cond: Any, timeout: float) -> bool:
    """Poll ``cond`` until true or ``timeout`` s; whether it became true."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if cond():
                return True
        except TcaError:
            pass
        time.sleep(0.02)
    return False


# ============================================================================================
# processes
# ============================================================================================
MODULES: dict[str, type] = {"vision": Vision, "navigation": Navigation, "door": Door, "manipulation": Manipulation,
                            "printer": PrinterModule, "battery": BatteryModule, "task": Task}


def main(argv: list[str] | None = None) -> int:
    """``python -m hero.modules NAME... [--scenario S --seed N]``: host those modules here."""
    p = argparse.ArgumentParser(prog="python -m hero.modules", description=main.__doc__)
    p.add_argument("names", nargs="+", choices=["sim", *MODULES])
    p.add_argument("--scenario", default="paper", choices=["paper", "random"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--connect", default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    hosted: list[Any] = []
    for n in args.names:
        part = Sim(args.scenario, args.seed, args.connect) if n == "sim" else MODULES[n](args.connect)
        part.m.connect(retry_for=20.0)
        hosted.append(part)
    for part in hosted:
        part.start()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    for part in reversed(hosted):
        try:
            part.m.close()
        except Exception:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
