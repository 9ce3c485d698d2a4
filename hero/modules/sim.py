"""Module ``hero.sim``: the one process that owns pybullet -- the world, the robot's
hardware (base, gripper, sonar ring and head sonar, overhead camera), the printer, the
battery -- and the scenario's timeline and the run's trace.

It answers the sensing queries (camera image, sonar ring, head-sonar measure, odometry and
gripper state, the printer's status), executes the base's commands (drive a leg, grasp,
release, dock, charge, dwell) on its resource ``hero.base`` (capacity 1), publishes the
battery meter as the facts ``hero.battery`` / ``hero.battery.t`` and records the trace
(inform ``hero.trace``, stamped with simulated time). Simulated time advances only while
the base executes a command (see :mod:`hero.modules`).

The trace is meant to audit a run from alone (:mod:`hero.audit`): the fixed layout at the
start (``layout``), every scenario event with the body it made (``world``), the robot's pose
and charge at :data:`POSE_RATE` Hz of simulated time (``pose``), every contact of the base
(``contact``: with what, where, when), every grasp and release (``arm``), and the world as it
is at the end (``final``).

The clock does not race the robot's software. An event the software must notice before the
world goes on -- a printer request, the door closing or opening, the charge falling below
the low mark -- holds simulated time until the module that reacts to it says it has
(``hero.sim.ack``); a dwell stops the clock once the printout is on the tray until its
monitor ends it. Neither has a wall-clock limit: so what happens does not depend on how fast
the machine is, only the wall time it takes. (A run whose software never answers stalls, and
the runner gives it up as failed: :mod:`hero.tca_run`.)
"""
from __future__ import annotations

import bisect
import itertools
import json
import math
import threading
import time
from typing import Any

import numpy as np

from tca.errors import TaskFailed, TcaError
from tca.host import Part
from tca.sdk import Module

from .part import STALE, log
from . import wire as w
from .wire import encode_image, encode_records, plain, record_from_trace

__all__ = ["Sim", "DT", "IDLE_STEP", "IDLE_PACE", "REFLEX", "POSE_RATE", "HOLD_WALL"]

DT = 0.1                # simulated s per motion step
IDLE_STEP = 1.0         # simulated s per step while dwelling or charging
IDLE_PACE = 0.004       # wall s per idle step
REFLEX = 0.26           # m from the base centre: the sonar stops the base before a bump
POSE_RATE = 10.0        # Hz of simulated time: the robot's pose in the trace
HOLD_WALL = 30.0        # wall s between two log lines while the clock waits for the robot's software


def _grasp_failure(robot: Any, e: Exception) -> dict[str, Any]:
    """What a failed grasp or release tells the failure handlers: ``reach`` when the object or
    the place point is beyond the gripper's reach (the robot is elsewhere: its goal waited,
    suspended, and the robot left; the goal must plan again from where the robot is), else
    ``grasp`` with whether the hand is full."""
    if "beyond reach" in str(e):
        return {"reach": True}
    return {"grasp": True, "holding": robot.holding is not None}


class Sim(Part):
    """Module ``hero.sim``: the pybullet world, the robot's hardware and the scenario
    (hosted by :func:`tca.host.host`; its handlers are installed on the connected module)."""

    name = "hero.sim"
    capacity = 4
    timeout = 20.0

    def __init__(self, scenario: str = "paper", seed: int = 0) -> None:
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
        self.poses: list[list[Any]] = []     # [t, x, y, theta, battery, holding] at POSE_RATE
        self._pose_k = 0
        self._contacts_seen = 0
        self._paper: int | None = None
        self._clock: tuple[list[float], list[float]] = ([], [])   # wall times and the sim time then
        self.holds: dict[str, Any] = {}
        self.held_s = 0.0
        self._hold_cv = threading.Condition()

    def install(self, module: Module) -> None:
        """The formats, the resources and the handlers, on ``module`` (before it connects)."""
        self.m = module
        w.define_formats(module)
        module.resource("hero.base", 1)
        module.resource("hero.trace", 1)
        self._setup()

    # -- time ------------------------------------------------------------------------------
    def record(self, rec: dict[str, Any]) -> None:
        """Add a trace record, stamped with simulated time unless it brings its own: the
        time the world had when the sender made it (its ``wall``), not when it arrived."""
        with self.lock:
            rec.setdefault("wall", time.time())
            rec["t"] = round(float(self._sim_time_at(rec["wall"]) if rec.get("t") is None else rec["t"]), 3)
            rec["wall"] = round(rec["wall"] - self.wall0, 4)
            rec["seq"] = next(self.seq)
            self.records.append(rec)

    def _sim_time_at(self, wall: float) -> float:
        """The simulated time at wall time ``wall`` (now's, for a time not seen yet)."""
        walls, sims = self._clock
        k = bisect.bisect_right(walls, wall)
        return sims[k - 1] if k > 0 else (sims[0] if sims else self.world.time)

    def _sample(self) -> None:
        """Pose records up to now, at POSE_RATE Hz of simulated time (under the lock)."""
        now = self.world.time
        x, y, th = self.robot.pose
        held = self.world.kind(self.robot.holding) if self.robot.holding is not None else None
        frac = round(self.battery.fraction, 5)
        while self._pose_k / POSE_RATE <= now + 1e-9:
            self.poses.append([round(self._pose_k / POSE_RATE, 3), round(x, 4), round(y, 4), round(th, 4),
                               frac, held])
            self._pose_k += 1
        walls, sims = self._clock
        if not sims or sims[-1] != now:
            walls.append(time.time())
            sims.append(now)

    def _contact_records(self, root: str | None) -> None:
        """A trace record for every contact of the base since the last look (under the lock)."""
        new = self.robot.contacts[self._contacts_seen:]
        self._contacts_seen = len(self.robot.contacts)
        for c in new:
            what = ("collision" if c["collision"] else "contact") + f" with {c['kind']} {c['body']} at " \
                   f"({c['x']:.3f}, {c['y']:.3f})"
            why = ("the bumper stopped the base: the step was undone" if c["cause"] == "bumper"
                   else "something appeared on the base; it moved out of it")
            self.record({"module": self.name, "kind": "contact", "what": what, "why": why, "t": c["t"],
                         "data": {**c, "root": root, "collisions": self.robot.collisions}})

    def layout(self) -> dict[str, Any]:
        """The fixed lab and what an auditor needs to know of the robot (the trace's first record)."""
        from ..robot import CLEARANCE, HEIGHT, RADIUS, REACH
        from ..world import DESK_Z, LAB_BOUNDS, PLACES

        return {"bodies": [self._body(o) for o in self.world.bodies()],
                "robot": {"radius": RADIUS, "height": HEIGHT, "clearance": CLEARANCE, "reach": REACH,
                          "body": self.robot.body},
                "places": {k: list(v) for k, v in PLACES.items()}, "lab": list(LAB_BOUNDS), "desk_z": DESK_Z,
                "pose_rate": POSE_RATE, "scenario": self.scenario, "seed": self.seed}

    @staticmethod
    def _body(o: Any) -> dict[str, Any]:
        return {"id": o.id, "kind": o.kind, "x": round(o.x, 4), "y": round(o.y, 4), "z": round(o.z, 4),
                "size": [round(v, 4) for v in o.size]}

    def tick(self, dt: float, root: str | None = None) -> None:
        """Advance the world ``dt`` s: physics, battery, scenario events, printer; then wait
        while an event the robot's software must see holds the clock (see the module doc)."""
        from ..scenario import apply

        informs: list[tuple[str, Any]] = []
        holds: dict[str, Any] = {}
        forced = False
        with self.lock:
            if dt > 0:
                self.world.step(dt)
            moved, self._odo = self.robot.odometer - self._odo, self.robot.odometer
            arm, self._arm = self.robot.arm_uses - self._arm, self.robot.arm_uses
            self.battery.update(dt, moved, arm, self.world.at_dock(*self.robot.xy))
            self._contact_records(root)
            for e in self.timeline.due(self.world.time):
                body = apply(self.world, e, printer=self.printer, battery=self.battery)
                self.version += 1
                ev = {"t": round(self.world.time, 3), "kind": e.kind, "args": dict(e.args), "note": e.note,
                      "body": body}
                if body is not None:
                    ev["object"] = self._body(self.world.info(body))
                elif e.kind == "door":
                    ev["object"] = self._body(self.world.info(self.world.door))
                self.applied.append(ev)
                self.record({"module": self.name, "kind": "world", "what": f"scenario: {e.kind} {e.args}",
                             "why": e.note or "the scenario's timeline", "data": ev})
                if e.kind == "printer_request":
                    holds["printer"] = str(e.args.get("job", "job"))
                    informs.append(("hero.task.printer_request",
                                    {"job": str(e.args.get("job", "job")),
                                     "duration": float(e.args.get("duration", 30.0)), "t": self.world.time}))
                if e.kind == "door":
                    holds["door"] = "open" if e.args.get("open") else "closed"
                if e.kind == "battery":
                    forced = True
            self.printer.update()
            if self.printer.paper_id is not None and self.printer.paper_id != self._paper:
                self._paper = self.printer.paper_id
                self.record({"module": self.name, "kind": "world", "what": "printout on the tray",
                             "why": "the printer finished its job",
                             "data": {"kind": "paper", "object": self._body(self.world.info(self._paper))}})
            self.battery_min = min(self.battery_min, self.battery.fraction)
            if moved > 0 or not self.path:
                x, y, _ = self.robot.pose
                self.path.append([round(self.world.time, 2), round(x, 3), round(y, 3), root])
            self._sample()
            if dt > 0:
                self.version += 1
            frac, now = self.battery.fraction, self.world.time
        if self._publish(frac, now, forced):
            holds["battery"] = None
        if holds:
            with self._hold_cv:
                self.holds.update(holds)
        for name, data in informs:
            try:
                self.m.inform(name, data)
            except TcaError as e:
                log.warning("could not tell %s: %s", name, e)
        if holds:
            self._wait_holds()

    def _publish(self, frac: float, now: float, forced: bool) -> bool:
        """The battery meter, as facts: on a change of 0.5 % or a sudden drop. True when the
        published charge fell below the low mark (the battery's monitor will fire)."""
        from .battery import LOW

        if not forced and abs(frac - self._published) < 0.005:
            return False
        try:
            self.m.bb.set("hero.battery.t", round(now, 3))
            self.m.bb.set("hero.battery", round(frac, 4))
            crossed = self._published >= LOW > round(frac, 4)
            self._published = frac
            return crossed
        except TcaError as e:  # a plan's constraint may hold it for a moment: next time
            log.info("battery fact not written now: %s", e)
            return False

    def ack(self, d: dict[str, Any]) -> None:
        """A module has seen an event that holds the clock (``{kind, value}``)."""
        with self._hold_cv:
            k = d.get("kind")
            if k in self.holds and (self.holds[k] is None or d.get("value") in (None, self.holds[k])):
                del self.holds[k]
                self._hold_cv.notify_all()

    def _wait_holds(self, ctx: Any = None) -> None:
        """Wait (the clock stands still) until every hold is acknowledged, however long that
        takes on a loaded machine (a line in the log every HOLD_WALL s); a kill of the
        command that drives the clock ends the wait (the run is being stopped)."""
        t0 = time.monotonic()
        said = t0
        with self._hold_cv:
            kinds = sorted(self.holds)
            while self.holds and not (ctx is not None and ctx.killed.is_set()):
                self._hold_cv.wait(0.05)
                if time.monotonic() - said > HOLD_WALL:
                    said = time.monotonic()
                    log.info("the clock still waits for %s (%.0f s)", ", ".join(sorted(self.holds)), said - t0)
            left = sorted(self.holds)
            self.holds.clear()
        waited = time.monotonic() - t0
        self.held_s += waited
        self.record({"module": self.name, "kind": "hold",
                     "what": f"clock held {waited:.2f} s (wall) for {', '.join(kinds)}",
                     "why": ("the command was killed while the clock waited" if left else
                             "the robot's software has seen the event"),
                     "data": {"kinds": kinds, "wall_s": round(waited, 3), "unacknowledged": left},
                     "t": round(self.world.time, 3)})

    # -- handlers ----------------------------------------------------------------------------
    def _setup(self) -> None:
        m = self.m
        m.handler("hero.sim.state", format=w.SIM_STATE, reply_format=w.SIM_STATE_REPLY)(lambda _: self.state())
        m.handler("hero.sim.image", format=w.SIM_IMAGE, reply_format=w.SIM_IMAGE_REPLY)(self.image)
        m.handler("hero.sim.sonar", format=w.SIM_SONAR, reply_format=w.SIM_SONAR_REPLY)(self.sonar)
        m.handler("hero.sim.measure", format=w.SIM_MEASURE, reply_format=w.SIM_MEASURE_REPLY)(self.measure)
        m.handler("hero.sim.printer", format=w.SIM_PRINTER, reply_format=w.SIM_PRINTER_REPLY)(self.printer_status)
        m.handler("hero.sim.pending", format=w.SIM_PENDING, reply_format=w.SIM_PENDING_REPLY)(
            lambda _: {"pending": len(self.timeline.pending), "t": self.world.time})
        m.handler("hero.sim.records", format=w.SIM_RECORDS, reply_format=w.SIM_RECORDS_REPLY)(self.records_since)
        m.handler("hero.sim.report", format=w.SIM_REPORT, reply_format=w.SIM_REPORT_REPLY)(self.report)
        m.handler("hero.sim.milestone", format=w.SIM_MILESTONE, reply_format=w.SIM_MILESTONE_REPLY)(self.milestone)
        m.handler("hero.sim.ack", cls="inform", format=w.SIM_ACK)(self.ack)
        m.handler("hero.trace", cls="inform", format=w.TRACE, resource="hero.trace")(
            lambda d: self.record(record_from_trace(d)))
        for name, fmt, fn in (("hero.drive", w.DRIVE, self.drive), ("hero.arm.grasp", w.ARM_GRASP, self.grasp),
                              ("hero.arm.release", w.ARM_RELEASE, self.release), ("hero.dock", w.DOCK, self.dock),
                              ("hero.charge", w.CHARGE, self.charge), ("hero.dwell", w.DWELL, self.dwell)):
            m.handler(name, cls="command", format=fmt, resource="hero.base")(fn)

    def state(self) -> dict[str, Any]:
        with self.lock:
            held = self.world.kind(self.robot.holding) if self.robot.holding is not None else None
            x, y, th = self.robot.pose
            return {"t": float(self.world.time), "pose": [float(x), float(y), float(th)], "holding": held,
                    "docked": bool(self.world.at_dock(x, y)), "battery": float(self.battery.fraction),
                    "collisions": int(self.robot.collisions), "odometer": float(self.robot.odometer),
                    "last_release": self.last_release}

    def image(self, _: Any) -> dict[str, Any]:
        with self.lock:
            img = self.camera.capture()
        return encode_image(img)

    def sonar(self, _: Any) -> dict[str, Any]:
        with self.lock:
            r = [float(v) for v in self.ring.sweep(self.robot)]
            return {"t": float(self.world.time), "pose": [float(v) for v in self.robot.pose],
                    "max_range": float(self.ring.max_range), "n": len(r), "readings": r}

    def measure(self, d: dict[str, Any]) -> dict[str, Any]:
        from ..sonar import measure_object

        with self.lock:
            h, wd = measure_object(self.robot, (d["x"], d["y"]), rng=self.rng)
        self.tick(2.0)  # the head's tilt and sweep take a while
        return {"height": float(h), "width": float(wd), "t": float(self.world.time)}

    def printer_status(self, _: Any) -> dict[str, Any]:
        with self.lock:
            self.printer.update()
            job = self.printer.job
            return {"status": self.printer.status, "job": job.name if job else None, "t": float(self.world.time)}

    def milestone(self, d: dict[str, Any]) -> dict[str, Any]:
        """The task layer reached a milestone (``{name, t}``): the time it gives (else now) is
        when the events tied to it count from. A query, so that the base does not move on
        before the milestone is down."""
        with self.lock:
            t = float(d["t"]) if d.get("t") is not None else self.world.time
            self.timeline.milestone(d["name"], t)
        self.record({"module": self.name, "kind": "milestone", "what": f"milestone {d['name']}",
                     "why": "reported by the task layer", "t": round(t, 3)})
        return {"t": float(t)}

    def records_since(self, d: dict[str, Any]) -> dict[str, Any]:
        n = int(d["since"])
        with self.lock:
            return encode_records(self.records[n:n + 200])

    # -- base commands ------------------------------------------------------------------------
    def drive(self, d: dict[str, Any], ctx: Any) -> None:
        """Drive one leg (:data:`hero.modules.wire.DRIVE`)."""
        root = d["root"]
        with self.lock:
            xy = self.robot.xy
        frm = d["start"]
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
        if status == "preempted":  # the leg is not done: its goal plans again when it may go on
            raise TaskFailed(f"leg preempted at ({self.robot.xy[0]:.2f}, {self.robot.xy[1]:.2f}): its goal was "
                             "suspended", {"preempted": True, "stale": True})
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
                    with self.lock:
                        c = self.robot.contacts[-1] if self.robot.contacts else None
                    info: dict[str, Any] = {"why": "the bumper stopped the base"}
                    if c is not None and math.isfinite(c["x"]):
                        info.update(echo=[c["x"], c["y"]], contact_with=c["kind"])
                    return "bumped", info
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

    def grasp(self, d: dict[str, Any]) -> None:
        """Grasp the nearest object of ``kinds`` near ``(x, y)``."""
        from ..robot import GraspError

        with self.lock:
            cands = [o for o in self.world.objects() if o.kind in d["kinds"]
                     and math.dist((o.x, o.y), (d["x"], d["y"])) < 0.3]
            if not cands:
                raise TaskFailed(f"nothing to grasp near ({d['x']:.2f}, {d['y']:.2f})", {"nothing": True})
            body = min(cands, key=lambda o: math.dist((o.x, o.y), (d["x"], d["y"])))
            try:
                self.robot.grasp(body.id)
            except GraspError as e:  # out of reach (the robot is not where its plan put it) or a full hand
                raise TaskFailed(str(e), _grasp_failure(self.robot, e)) from None
            if self.printer.paper_id == body.id:
                self.printer.collected()
            self.record({"module": self.name, "kind": "arm", "what": f"grasped {body.kind} {body.id}",
                         "why": "hero.arm.grasp", "data": {"op": "grasp", **self._body(body)}})
        self.tick(1.5, d.get("root"))

    def release(self, d: dict[str, Any]) -> None:
        """Set the held object down at ``xy`` (default: in front) with its bottom at ``z``."""
        from ..robot import GraspError

        with self.lock:
            try:
                obj = self.robot.release(d["xy"], float(d["z"]))
            except GraspError as e:
                raise TaskFailed(str(e), _grasp_failure(self.robot, e)) from None
        self.tick(1.5, d.get("root"))
        with self.lock:
            o = self.world.info(obj)
            self.last_release = {"id": int(obj), "kind": o.kind, "x": float(o.x), "y": float(o.y), "z": float(o.z),
                                 "t": float(self.world.time)}
            self.record({"module": self.name, "kind": "arm", "what": f"released {o.kind} {o.id}",
                         "why": "hero.arm.release", "data": {"op": "release", **self._body(o)}})

    def dock(self, _: Any, ctx: Any) -> None:
        """Settle onto the charger, facing the wall."""
        from ..world import DOCK_HEADING, PLACES

        dx, dy = PLACES["dock"]
        ok = False
        for _ in range(50):  # 5 s of simulated time at most
            if ctx.killed.is_set():
                return
            with self.lock:
                if math.hypot(dx - self.robot.xy[0], dy - self.robot.xy[1]) <= 0.03:
                    ok = True
                    break
                self.robot.step_towards((dx, dy), DT)
                blocked = self.robot.blocked
            self.tick(DT, "dock")
            if blocked:
                break
        self._face((dx + 10 * math.cos(DOCK_HEADING), dy + 10 * math.sin(DOCK_HEADING)), ctx, None)
        with self.lock:
            if not (ok and self.world.at_dock(*self.robot.xy)):
                raise TaskFailed(f"not on the dock at {self.robot.xy}", {"dock": True})

    def charge(self, d: dict[str, Any], ctx: Any) -> None:
        """Charge on the dock until ``until`` (fraction) or ``max_s`` simulated seconds; with
        ``hold`` stay on the dock after that until killed (waiting for work)."""
        until, t_end = float(d["until"]), self.world.time + float(d["max_s"])
        hold = bool(d["hold"])
        with self.lock:
            if not self.world.at_dock(*self.robot.xy):
                raise TaskFailed("charge: the robot is not on the dock", {"dock": True})
        while not ctx.killed.is_set() and (hold or self.battery.fraction < until - 1e-9) and self.world.time < t_end:
            self.tick(IDLE_STEP, "charge")
            time.sleep(IDLE_PACE)

    def dwell(self, d: dict[str, Any], ctx: Any) -> None:
        """Wait where the robot is (time passes) for ``max_s`` s or until killed."""
        t_end = self.world.time + float(d["max_s"])
        while not ctx.killed.is_set() and self.world.time < t_end:
            if self.printer.done and not ctx.suspended.is_set():
                # what it waits for: the clock stops until its monitor ends it (unless the goal
                # is suspended: its monitor may be too, and the world goes on)
                t0 = time.monotonic()
                while not ctx.killed.is_set() and not ctx.suspended.is_set():
                    ctx.killed.wait(0.02)
                self.held_s += time.monotonic() - t0
                if ctx.killed.is_set():
                    return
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
                   "distance_m": self.robot.odometer, "pending_events": len(self.timeline.pending),
                   "poses": self.poses, "contacts": self.robot.contacts, "held_s": round(self.held_s, 3),
                   "pose_rate": POSE_RATE}
            doc["final"] = {"objects": objs, "cups_total": doc["cups_total"], "cups_in_bin": cups_in_bin,
                            "printout_on_desk": printout, "collisions": self.robot.collisions,
                            "contacts": len(self.robot.contacts), "battery": self.battery.fraction,
                            "pending_events": doc["pending_events"], "t": self.world.time,
                            "pose": [round(v, 4) for v in self.robot.pose]}
        with open(path, "w") as f:
            json.dump(doc, f, default=plain)
        return path

    def start(self) -> None:
        with self.lock:
            self.record({"module": self.name, "kind": "layout", "what": "the lab, its fixed bodies and the robot",
                         "why": "what the trace's poses and events are measured against", "data": self.layout(),
                         "t": 0.0})
        self.tick(0.0)  # the events at t = 0 (the cups)

    def close(self) -> None:
        self.m.close()
        self.world.close()
