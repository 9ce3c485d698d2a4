"""``rover.sim``: the world and the robot's body, the only rover process with pybullet.

The walker (or the single-leg rig) and the laser scanner.  Commands ``rover.scan``,
``rover.move_leg`` (lift, swing, touch-down with the **guarded-move reflex**),
``rover.move_body``, ``rover.halt`` (inline, on its own resource, so it stops a running
move at once), ``rover.rig_cycle`` (the rig's whole cycle); queries ``rover.state``,
``rover.look``, ``rover.scan_points``, ``rover.summary``.  It writes ``rover.body.pose``
and ``rover.body.tilt_deg`` while it moves, and ``rover.leg.contact`` when the reflex stops
a leg, then fires the contact monitor (whose id it learns from the monitor's set-up
message ``rover.contact_watch``).  The sim checks a plan against the real pose before it
lifts a leg; a mismatch fails ``rover.move_leg`` like a guarded stop does.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from contextlib import contextmanager
from types import SimpleNamespace
from typing import Any, Callable, Iterator, cast

import numpy as np

from tca.errors import TcaError
from tca.host import Part
from tca.sdk import Context, Module
from tca.rover.elevation import ElevationMap
from tca.rover.footfall import Footfall
from tca.rover.gait import GaitParams, Hazard, Perception, execute_body_move, execute_swing, lift_leg
from tca.rover.kinematics import BodyPose, foot_in_reach
from tca.rover.modules.config import RunConfig
from tca.rover.modules.wire import (BODY, LEG, POINTS, SCAN_REQ, SIM_SUMMARY, STATE, TRAP, WINDOW, map_window, points_msg,
                                pose6)
from tca.rover.course import map_extent, terrain_for
from tca.rover.stability import stability_margin
from tca.rover.walker import Walker

__all__ = ["Halted", "SimWalker", "Sim", "MIN_LIFT_MARGIN"]

log = logging.getLogger("rover.modules")

#: The sim refuses to lift a leg when the other feet hold the centre of mass closer than
#: this to their polygon's edge (the planner's blackboard limit is twice as strict).
MIN_LIFT_MARGIN = 0.02


class Halted(Exception):
    """Raised inside a motion when the sim is halted or the command is killed."""


class SimWalker(Walker):
    """The walker with a hook per ``tick_every`` sim steps (publishing) and an abort flag."""

    on_tick: Callable[["SimWalker"], None] | None = None
    abort: Callable[[], bool] | None = None
    tick_every: int = 60

    def step(self, n: int = 1) -> None:
        for _ in range(int(n)):
            if self.abort is not None and self.abort():
                raise Halted("motion stopped")
            super().step(1)
            if self.on_tick is not None and self.sim_steps % self.tick_every == 0:
                self.on_tick(self)


class Sim(Part):
    """``rover.sim``: see the module docstring. Built from its :class:`RunConfig` (the world,
    no I/O); :meth:`install` declares the handlers, :meth:`start` writes the start facts and
    only then declares ``rover.summary``, the message its readiness waits for."""

    name = "rover.sim"

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.halt = threading.Event()
        self.halted = ""
        self.scans: dict[int, Any] = {}
        self.next_id = 1
        self.last_cmd_scan = 0  # the scan of the last rover.scan command (what rover.map fuses)
        self.fell = False
        self.guarded_stops = self.collisions = self.steps = 0
        self.max_tilt = 0.0
        self.lifted: int | None = None
        self.sole0: np.ndarray | None = None
        self.trap: dict[str, Any] | None = None
        self.contact_monitor = 0  # the demon monitor the guarded-move reflex fires
        self.footfalls: list[tuple[float, float]] = []
        self.terrain = terrain_for(cfg.terrain, cfg.seed, cfg.distance, cfg.start_x)
        if cfg.testbed == "single-leg":
            self._make_rig()
        else:
            self._make_walker()
        pose = self.robot.body_pose()
        self.x0 = self._x(pose)
        self.path: list[tuple[float, float]] = [(self.x0, float(pose.y))]

    def install(self, module: Module) -> None:
        """The handlers but ``rover.summary`` (before the module connects)."""
        self.m = module
        self._register()

    def start(self) -> None:
        """Fresh facts first (a monitor must not see an old run's tilt), then ``rover.summary``:
        once it is handled the sim is ready."""
        self.publish_start()
        self.m.handler("rover.summary", reply_format=SIM_SUMMARY)(self.summary)

    def _x_range(self, behind: float) -> tuple[float, float]:
        xmin, xmax, _, _ = self.terrain.extent
        c = self.cfg
        return max(xmin, c.start_x - behind), min(xmax, c.start_x + c.distance + 3.0)

    def _make_walker(self) -> None:
        """The walker (as rover.run.walk sets it up) and a scanner without a map."""
        from tca.rover.laser import LaserScanner

        self.params = GaitParams()
        self.robot: Any = SimWalker(self.terrain, start=(self.cfg.start_x, 0.0), x_range=self._x_range(3.0))
        self.robot.on_tick = lambda w: self._publish(w.body_pose())
        self.perception = Perception(LaserScanner(self.terrain, seed=self.cfg.seed), cast(Any, None),  # no map here
                                     self.params)

    def _make_rig(self) -> None:
        """The single-leg rig with its own perception and map (as rover.single_leg.run_rig)."""
        from tca.rover.laser import LaserScanner
        from tca.rover.single_leg import SingleLegRig

        c = self.cfg
        self.params = GaitParams(scanner_mount=(0.3, 0.0, 0.35))
        self.robot = SingleLegRig(self.terrain, start_x=c.start_x, x_range=self._x_range(2.0))
        emap = ElevationMap(map_extent(self.terrain, c.start_x, c.distance), self.terrain.resolution)
        self.perception = Perception(LaserScanner(self.terrain, seed=c.seed), emap, self.params)
        self.perception.survey(self.robot.body_pose())
        self.hazards: list[Hazard] = []
        self.idle = 0
        self.plan_ms: list[float] = []

    def _x(self, pose: BodyPose) -> float:
        return float(self.robot.carriage_x()) if self.cfg.testbed == "single-leg" else float(pose.x)

    def _register(self) -> None:
        m = self.m
        m.resource("rover.sim.reflex", 1)
        m.handler("rover.state", reply_format=STATE)(self.state)
        m.handler("rover.scan", cls="command", format=SCAN_REQ)(self.scan_cmd)
        m.handler("rover.look", format=SCAN_REQ, reply_format="int")(self.look)
        m.handler("rover.scan_points", format="int", reply_format=POINTS)(self.scan_points)
        m.handler("rover.move_leg", cls="command", format=LEG)(self.move_leg)
        m.handler("rover.move_body", cls="command", format=BODY)(self.move_body)
        m.handler("rover.halt", cls="command", format="string", resource="rover.sim.reflex",
                  inline=True)(self.halt_cmd)
        m.handler("rover.obstacle_on_swing", format=TRAP, reply_format="boolean")(self.obstacle_on_swing)
        m.handler("rover.contact_watch", cls="inform", format="string")(self.contact_watch)
        m.handler("rover.contact_unwatch", cls="inform", format="string")(self.contact_watch)
        if self.cfg.testbed == "single-leg":
            ny, nx = self.perception.map.shape
            m.handler("rover.rig_cycle", cls="command", format="int")(self.rig_cycle)
            m.handler("rover.map_since", format="int", reply_format=WINDOW)(
                lambda v: map_window(self.perception.map, 1, (0, ny, 0, nx)))

    # -- facts ---------------------------------------------------------------------------
    def _publish(self, pose: BodyPose, wait: bool = False) -> None:
        """Pose and tilt to the blackboard (pipelined unless ``wait``: nothing waits for the answers)."""
        self.m.bb.set("rover.body.pose", [round(v, 4) for v in pose6(pose)], wait=wait)
        self.m.bb.set("rover.body.tilt_deg", round(pose.tilt_deg(), 3), wait=wait)

    def publish_start(self) -> None:
        """Fresh facts before anyone plans (a monitor must not see an old run's tilt)."""
        self._publish(self.robot.body_pose(), wait=True)

    # -- queries ---------------------------------------------------------------------------
    def state(self, _: Any) -> dict[str, Any]:
        r = self.robot
        soles = r.soles_world()
        com = r.com_xy() if hasattr(r, "com_xy") else r.body_pose().position[:2]
        return {"pose": pose6(r.body_pose()), "nlegs": len(soles), "soles": soles.tolist(),
                "com": [float(c) for c in com], "lifted": -1 if self.lifted is None else self.lifted,
                "steps": self.steps}

    def _scan(self, req: dict[str, Any]) -> int:
        tilt = req["tilt"] if req["tilt"] > 0 else None
        s = self.perception.scan(self.robot.body_pose(), req["yaw"], tilt)
        sid, self.next_id = self.next_id, self.next_id + 1
        self.scans[sid] = s
        self.scans.pop(sid - 4, None)
        return sid

    def scan_cmd(self, req: dict[str, Any]) -> None:
        self.last_cmd_scan = self._scan(req)

    def look(self, req: dict[str, Any]) -> int:
        return self._scan(req)

    def scan_points(self, sid: int) -> dict[str, Any]:
        """Scan ``sid``'s points (<= 0: the last rover.scan command's)."""
        sid = sid if sid > 0 else self.last_cmd_scan
        s = self.scans[sid]
        return points_msg(sid, s.origin, s.points)

    def summary(self, _: Any) -> dict[str, Any]:
        pose = self.robot.body_pose()
        ms = self.perception.scan_ms
        out = {"distance_m": round(self._x(pose) - self.x0, 4), "steps": self.steps, "falls": int(self.fell),
               "collisions": self.collisions, "guarded_stops": self.guarded_stops, "scans": len(ms),
               "ms_per_scan": round(float(np.mean(ms)), 3) if ms else 0.0, "sim_steps": int(self.robot.sim_steps),
               "sim_s": round(self.robot.sim_steps * self.robot.cfg.dt, 2), "max_tilt_deg": round(self.max_tilt, 3),
               "final_pose": [round(self._x(pose), 4), round(pose.y, 4), round(pose.z, 4)], "halted": self.halted or "",
               "x0": float(self.x0), "npath": len(self.path), "path_xy": [[float(a), float(b)] for a, b in self.path],
               "nfootfalls": len(self.footfalls), "footfalls": [[float(a), float(b)] for a, b in self.footfalls],
               "rig": None}
        if self.cfg.testbed == "single-leg":
            out["rig"] = {"ms_per_map": round(float(np.mean(self.perception.map_ms)), 3),
                          "ms_per_plan": round(float(np.mean(self.plan_ms)), 3) if self.plan_ms else 0.0,
                          "idle": int(self.idle)}
        return out

    def obstacle_on_swing(self, d: dict[str, Any]) -> bool:
        """Test hook: before the next swing of one of ``legs`` put a box (not in any map) on
        its footfall, as tests/test_rover_walk.py does with ``Gait.before_swing``."""
        self.trap = {"legs": list(d["legs"]), "half": list(d["half"])}
        return True

    def contact_watch(self, text: str, ctx: Context) -> None:
        """The contact monitor's set-up (and cancel) hook: which demon to fire on a stop."""
        doc = json.loads(text)
        self.contact_monitor = int(doc["monitor"]) if ctx.name == "rover.contact_watch" else 0

    # -- commands ------------------------------------------------------------------------
    @contextmanager
    def _motion(self, ctx: Context) -> Iterator[None]:
        """Run a motion that a halt or a kill stops; publish the pose at its end."""
        if self.halt.is_set():
            self.m.fail(f"halted: {self.halted}")
        if isinstance(self.robot, SimWalker):
            self.robot.abort = lambda: self.halt.is_set() or ctx.killed.is_set()
        try:
            yield
        except Halted:
            self.m.fail(f"halted: {self.halted or 'killed'}")
        finally:
            if isinstance(self.robot, SimWalker):
                self.robot.abort = None
            pose = self.robot.body_pose()
            self.max_tilt = max(self.max_tilt, pose.tilt_deg())
            self._publish(pose)

    def _fall(self, what: str) -> None:
        self.fell = True
        self.m.fail(f"fall during {what}", {"reason": "fall"})

    def halt_cmd(self, reason: str) -> None:
        """The tilt monitor's action: stop every motion at once and fail the tree."""
        self.halted = reason or "halt"
        self.halt.set()
        self.m.fail(f"halted: {self.halted}", {"reason": "halted"})

    def _check_plan(self, k: int, target: Footfall, d: dict[str, Any]) -> str:
        """Why a leg plan made for ``plan_pose`` must not run at the real pose ('' if it may)."""
        w = self.robot
        pose = w.body_pose()
        pp = BodyPose(*d["plan_pose"])
        if math.hypot(pose.x - pp.x, pose.y - pp.y) > 0.03 or abs(pose.yaw - pp.yaw) > 0.03:
            log.info("pose changed: planned %s, real %s", pose6(pp), pose6(pose))
            return "pose_changed"
        if not foot_in_reach(w.legs[k], target.xyz, pose):
            return "out_of_reach"
        soles = w.soles_world()
        others = [j for j in range(len(w.legs)) if j != k]
        if stability_margin(soles[others, :2], w.com_xy()) < MIN_LIFT_MARGIN:
            return "unstable"
        return ""

    def move_leg(self, d: dict[str, Any], ctx: Context) -> None:
        """Lift leg k (after an optional support shift), swing it along the planned path and
        lower it with the guarded-move reflex; a stop fails the command with the contact."""
        w, prm, k = self.robot, self.params, int(d["leg"])
        put_back = bool(d.get("put_back"))
        x, y, z = (float(v) for v in d["target"])
        target = Footfall(k, x, y, z, float(d.get("score", 0.0)), {"put_back": 1.0} if put_back else {})
        with self._motion(ctx):
            if self.lifted != k:
                if self.lifted is not None:
                    self.m.fail(f"leg {self.lifted} is still in the air", {"reason": "busy"})
                if d.get("shift") and not execute_body_move(w, BodyPose(*d["shift"]), prm).ok:
                    self._fall("the support shift")
                why = self._check_plan(k, target, d)
                if why:
                    self.m.fail(f"leg {k}: {why} before lift-off", {"reason": why, "leg": k, "step": d.get("step")})
                self.sole0 = w.soles_world()[k].copy()
                if not lift_leg(w, k, prm.lift, prm).ok:
                    self._fall("lift-off")
                self.lifted = k
            here = w.soles_world()[k]
            self._spring_trap(k, target, put_back)
            xyz = np.array(d["swing"], dtype=float)
            xyz[0] = here
            plan = SimpleNamespace(xyz=xyz)  # execute_swing reads only the waypoints
            out = execute_swing(w, k, cast(Any, plan), target, prm)
            log.info("step %s leg %d -> (%.3f, %.3f, %.3f)%s: %s, tilt %.1f", d.get("step"), k, target.x, target.y,
                     target.z, " (put back)" if put_back else "", out.reason, w.body_pose().tilt_deg())
            if out.reason == "fall":
                self._fall("the swing")
            if out.ok:
                self.lifted = None
                if not put_back:
                    self.footfalls.append((target.x, target.y))
                return
            self.guarded_stops += 1
            lift_leg(w, k, 0.06, prm)  # the reflex backs off upwards
            cp = [float(v) for v in out.contact] if out.contact is not None else None
            sole0 = self.sole0 if self.sole0 is not None else out.sole
            info = {"reason": out.reason, "leg": k, "step": d.get("step"), "contact": cp,
                    "sole": [float(v) for v in out.sole], "target": [target.x, target.y, target.z],
                    "put_back": put_back, "sole0": [float(v) for v in sole0]}
            self.m.bb.set("rover.leg.contact", info)
            self.m.bb.set("rover.guarded_stops", self.guarded_stops, wait=False)
            if self.contact_monitor:
                try:
                    self.m.fire(self.contact_monitor, info)
                except TcaError as e:  # the monitor ended: the failure still tells central
                    log.warning("could not fire the contact monitor: %s", e)
            self.m.fail(f"guarded move of leg {k} stopped: {out.reason}", info)

    def _spring_trap(self, k: int, target: Footfall, put_back: bool) -> None:
        t = self.trap
        if t is None or put_back or k not in t["legs"]:
            return
        hz = float(t["half"][2])
        ground = float(self.terrain.height_at(target.x, target.y))
        self.robot.add_box((target.x, target.y, ground + hz), t["half"])
        log.info("obstacle placed on leg %d's footfall (%.3f, %.3f)", k, target.x, target.y)
        self.m.bb.set("rover.sim.obstacle", [target.x, target.y, ground + 2 * hz], wait=False)
        self.trap = None

    def move_body(self, d: dict[str, Any], ctx: Context) -> None:
        """Move the body (all feet planted) to the target; count the step."""
        w = self.robot
        with self._motion(ctx):
            if d["move"] and not execute_body_move(w, BodyPose(*d["target"]), self.params).ok:
                self._fall("the body move")
            pose = w.body_pose()
            if w.body_touching():
                self.collisions += 1
            self.path.append((float(pose.x), float(pose.y)))
            self.steps += 1
            self.m.bb.set("rover.steps", self.steps, wait=False)

    def rig_cycle(self, k: int, ctx: Context) -> None:
        """The single-leg rig's whole cycle (rover.single_leg.rig_cycle) as one command."""
        from tca.rover.single_leg import rig_cycle

        if self.halt.is_set():
            self.m.fail(f"halted: {self.halted}")
        cyc = rig_cycle(self.robot, self.perception, self.hazards, self.params)
        self.steps += 1
        self.guarded_stops += cyc.guarded_stops
        self.plan_ms.append(cyc.plan_ms)
        if cyc.ok and cyc.footfall is not None:
            self.footfalls.append((cyc.footfall.x, cyc.footfall.y))
        self.path.append((self.robot.carriage_x(), 0.0))
        self.idle = self.idle + 1 if cyc.advance < 0.01 else 0
        self.m.bb.set("rover.body.pose", [round(self.robot.carriage_x(), 4)] + [0.0] * 5, wait=False)
        self.m.bb.set("rover.rig.idle", self.idle, wait=False)
        if self.idle >= 5:
            self.m.fail(f"the rig made no progress: {cyc.reason}",
                        {"reason": cyc.reason if not cyc.ok else "no progress"})
