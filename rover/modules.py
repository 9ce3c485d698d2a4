"""The rover as tca modules, one process each: ``python -m rover.modules sim|mapper|planner ...``.

* ``rover.sim`` -- the world and the robot's body (the only process with pybullet): the
  walker (or the single-leg rig) and the laser scanner.  Commands ``rover.scan``,
  ``rover.move_leg`` (lift, swing, touch-down with the **guarded-move reflex**),
  ``rover.move_body``, ``rover.halt`` (inline, on its own resource, so it stops a running
  move at once); queries ``rover.state``, ``rover.look``, ``rover.scan_points``,
  ``rover.summary``.  It writes ``rover.body.pose`` and ``rover.body.tilt_deg`` while it
  moves, and ``rover.leg.contact`` when the reflex stops a leg, then fires the contact
  monitor (whose id it learns from the monitor's set-up message ``rover.contact_watch``).
* ``rover.mapper`` -- the elevation map: command ``rover.map`` (and query ``rover.fuse``)
  pull a scan from the sim and fuse it; ``rover.map_since`` ships the cells changed since
  a version (the planner keeps a replica); ``rover.map.*`` facts; inform ``rover.contact``
  (the contact monitor's action) records where a leg met what the laser did not show.
* ``rover.planner`` -- goals ``rover.traverse`` / ``rover.survey`` / ``rover.step`` /
  ``rover.body`` and the failure handler of ``rover.move_leg``.  Leg, footfall, swing and
  body choices are :mod:`rover.gait`'s functions; reach, clearance and stability limits
  are blackboard constraints every choice is written against (a refused write rejects it).

Task tree of one traverse (labels ``t<root>...``)::

    rover.traverse (x, y)
      monitor expr  rover.body.tilt_deg > 15  -> command rover.halt
      monitor demon leg contact (fired by the sim's reflex) -> inform rover.contact
      rover.survey -> 8 x (rover.scan, rover.map)
      rover.step k  (planned while step k-1's body moves, from the pose it will reach)
        rover.scan, rover.map, rover.move_leg, rover.body k (delay planning) -> rover.move_body

Step k creates step k+1 with the constraint ``end(b_k.planning) <= start(s_k+1.planning)``:
it plans as soon as the body move of step k is planned, while that move executes.  The
sim checks a plan against the real pose before it lifts a leg; a mismatch, or a guarded
stop, fails ``rover.move_leg`` and the planner's failure handler retries it with a new
footfall (or puts the foot back).
"""
from __future__ import annotations

import argparse
import base64
import json
import logging
import math
import sys
import threading
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Callable, Iterator

import numpy as np

from modules.errors import TcaError
from modules.sdk import Context, Module
from rover.elevation import ElevationMap
from rover.footfall import Footfall
from rover.gait import (Gait, GaitParams, Hazard, Perception, _stance_joints, _within_limits, choose_footfall,
                        choose_leg, execute_body_move, execute_swing, lift_leg, nominal_foothold, plan_body,
                        plan_leg_swing)
from rover.kinematics import WALKER_LEGS, BodyPose, foot_in_reach, leg_ik
from rover.run import map_extent, terrain_for
from rover.stability import plan_body_move, stability_margin
from rover.walker import Walker, WalkerConfig

__all__ = ["RunConfig", "Sim", "Mapper", "Planner", "map_window", "apply_window", "main"]

log = logging.getLogger("rover.modules")

# -- wire formats (bulk float arrays travel as base64 strings: 5x faster than <float:n>)
SCAN_REQ = "{yaw: double, tilt: double}"
STATE = "{pose: [double:6], nlegs: int, soles: <[double:3]:nlegs>, com: [double:2], lifted: int, steps: int}"
POINTS = "{id: int, origin: [double:3], n: int, pts: string}"
WINDOW = ("{version: int, x0: double, y0: double, res: double, ny: int, nx: int, "
          "j0: int, i0: int, nj: int, ni: int, h: string, v: string, m: string}")
BODY = "{step: int, move: boolean, target: [double:6]}"
TILT_LIMIT_DEG = 15.0
GUARDED = ("guarded_stop", "early_contact", "no_ground")
#: The sim refuses to lift a leg when the other feet hold the centre of mass closer than
#: this to their polygon's edge (the planner's blackboard limit is twice as strict).
MIN_LIFT_MARGIN = 0.02


@dataclass(frozen=True)
class RunConfig:
    """What every rover module of one run is started with."""

    terrain: str = "flat"
    seed: int = 0
    distance: float = 5.0
    testbed: str = "walker"
    token: str = ""
    start_x: float = 1.0


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.float32).tobytes()).decode("ascii")


def _unb64(s: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), dtype=np.float32)


def _pose6(p: BodyPose) -> list[float]:
    return [float(v) for v in (p.x, p.y, p.z, p.roll, p.pitch, p.yaw)]


def map_window(emap: ElevationMap, version: int, box: tuple[int, int, int, int] | None) -> dict[str, Any]:
    """The map's state (height, variance, max height) in cells ``box = (j0, j1, i0, i1)``."""
    ny, nx = emap.shape
    j0, j1, i0, i1 = box if box is not None else (0, 0, 0, 0)
    win = np.s_[j0:j1, i0:i1]
    return {"version": int(version), "x0": float(emap.origin[0]), "y0": float(emap.origin[1]),
            "res": float(emap.resolution), "ny": ny, "nx": nx, "j0": j0, "i0": i0, "nj": j1 - j0, "ni": i1 - i0,
            "h": _b64(emap.height[win]), "v": _b64(emap.variance[win]), "m": _b64(emap.max_height[win])}


def apply_window(emap: ElevationMap | None, w: dict[str, Any]) -> ElevationMap:
    """Write a :func:`map_window` into a replica (made from the window's geometry if None)."""
    if emap is None:
        x0, y0, r = w["x0"], w["y0"], w["res"]
        emap = ElevationMap((x0, x0 + (w["nx"] - 1) * r, y0, y0 + (w["ny"] - 1) * r), resolution=r)
    nj, ni = w["nj"], w["ni"]
    if nj and ni:
        win = np.s_[w["j0"]:w["j0"] + nj, w["i0"]:w["i0"] + ni]
        emap.height[win] = _unb64(w["h"]).reshape(nj, ni)
        emap.variance[win] = _unb64(w["v"]).reshape(nj, ni)
        emap.max_height[win] = _unb64(w["m"]).reshape(nj, ni)
        emap.fuse(np.zeros((0, 3)), np.zeros(3))  # an empty fusion drops the cached layers
    return emap


# ============================================================================ rover.sim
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


class Sim:
    """``rover.sim``: see the module docstring."""

    def __init__(self, m: Module, cfg: RunConfig) -> None:
        self.m, self.cfg = m, cfg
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
        self._register()

    def _x_range(self, behind: float) -> tuple[float, float]:
        xmin, xmax, _, _ = self.terrain.extent
        c = self.cfg
        return max(xmin, c.start_x - behind), min(xmax, c.start_x + c.distance + 3.0)

    def _make_walker(self) -> None:
        """The walker (as rover.run.walk sets it up) and a scanner without a map."""
        from rover.laser import LaserScanner

        self.params = GaitParams()
        self.robot: Any = SimWalker(self.terrain, start=(self.cfg.start_x, 0.0), x_range=self._x_range(3.0))
        self.robot.on_tick = lambda w: self._publish(w.body_pose())
        self.perception = Perception(LaserScanner(self.terrain, seed=self.cfg.seed), None,  # type: ignore[arg-type]
                                     self.params)

    def _make_rig(self) -> None:
        """The single-leg rig with its own perception and map (as rover.single_leg.run_rig)."""
        from rover.laser import LaserScanner
        from rover.single_leg import SingleLegRig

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
        m.handler("rover.move_leg", cls="command", format="string")(self.move_leg)
        m.handler("rover.move_body", cls="command", format=BODY)(self.move_body)
        m.handler("rover.halt", cls="command", format="string", resource="rover.sim.reflex",
                  inline=True)(self.halt_cmd)
        m.handler("rover.summary", reply_format="string")(self.summary)
        m.handler("rover.obstacle_on_swing", format="string", reply_format="boolean")(self.obstacle_on_swing)
        m.handler("rover.contact_watch", cls="inform", format="string")(self.contact_watch)
        m.handler("rover.contact_unwatch", cls="inform", format="string")(self.contact_watch)
        if self.cfg.testbed == "single-leg":
            ny, nx = self.perception.map.shape
            m.handler("rover.rig_cycle", cls="command", format="int")(self.rig_cycle)
            m.handler("rover.map_since", format="int", reply_format=WINDOW)(
                lambda v: map_window(self.perception.map, 1, (0, ny, 0, nx)))

    # -- facts ---------------------------------------------------------------------------
    def _publish(self, pose: BodyPose) -> None:
        """Pose and tilt to the blackboard (pipelined: nothing waits for the answers)."""
        self.m.bb.set("rover.body.pose", [round(v, 4) for v in _pose6(pose)], wait=False)
        self.m.bb.set("rover.body.tilt_deg", round(pose.tilt_deg(), 3), wait=False)

    def publish_start(self) -> None:
        """Fresh facts before anyone plans (a monitor must not see an old run's tilt)."""
        pose = self.robot.body_pose()
        self.m.bb.set("rover.body.pose", [round(v, 4) for v in _pose6(pose)])
        self.m.bb.set("rover.body.tilt_deg", round(pose.tilt_deg(), 3))
        self.m.bb.set("rover.sim.ready", self.cfg.token)

    # -- queries ---------------------------------------------------------------------------
    def state(self, _: Any) -> dict[str, Any]:
        r = self.robot
        soles = r.soles_world()
        com = r.com_xy() if hasattr(r, "com_xy") else r.body_pose().position[:2]
        return {"pose": _pose6(r.body_pose()), "nlegs": len(soles), "soles": soles.tolist(),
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
        pts = s.points.astype(np.float32).ravel()
        return {"id": sid, "origin": [float(v) for v in s.origin], "n": int(pts.size), "pts": _b64(pts)}

    def summary(self, _: Any) -> str:
        pose = self.robot.body_pose()
        ms = self.perception.scan_ms
        out = {"distance_m": round(self._x(pose) - self.x0, 4), "steps": self.steps, "falls": int(self.fell),
               "collisions": self.collisions, "guarded_stops": self.guarded_stops, "scans": len(ms),
               "ms_per_scan": round(float(np.mean(ms)), 3) if ms else 0.0, "sim_steps": int(self.robot.sim_steps),
               "sim_s": round(self.robot.sim_steps * self.robot.cfg.dt, 2), "max_tilt_deg": round(self.max_tilt, 3),
               "final_pose": [round(self._x(pose), 4), round(pose.y, 4), round(pose.z, 4)], "halted": self.halted,
               "path_xy": self.path, "footfalls": self.footfalls, "x0": self.x0}
        if self.cfg.testbed == "single-leg":
            out.update(ms_per_map=round(float(np.mean(self.perception.map_ms)), 3),
                       ms_per_plan=round(float(np.mean(self.plan_ms)), 3) if self.plan_ms else 0.0, idle=self.idle)
        return json.dumps(out)

    def obstacle_on_swing(self, text: str) -> bool:
        """Test hook: before the next swing of one of ``legs`` put a box (not in any map) on
        its footfall, as tests/test_rover_walk.py does with ``Gait.before_swing``."""
        d = json.loads(text or "{}")
        self.trap = {"legs": d.get("legs", [0, 3]), "half": d.get("half", [0.08, 0.08, 0.1])}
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
            log.info("pose changed: planned %s, real %s", _pose6(pp), _pose6(pose))
            return "pose_changed"
        if not foot_in_reach(w.legs[k], target.xyz, pose):
            return "out_of_reach"
        soles = w.soles_world()
        others = [j for j in range(len(w.legs)) if j != k]
        if stability_margin(soles[others, :2], w.com_xy()) < MIN_LIFT_MARGIN:
            return "unstable"
        return ""

    def move_leg(self, text: str, ctx: Context) -> None:
        """Lift leg k (after an optional support shift), swing it along the planned path and
        lower it with the guarded-move reflex; a stop fails the command with the contact."""
        d = json.loads(text)
        w, prm, k = self.robot, self.params, int(d["leg"])
        put_back = bool(d.get("put_back"))
        target = Footfall(k, *[float(v) for v in d["target"]], float(d.get("score", 0.0)),
                          {"put_back": 1.0} if put_back else {})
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
            out = execute_swing(w, k, plan, target, prm)  # type: ignore[arg-type]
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
        from rover.single_leg import rig_cycle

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


# ============================================================================ rover.mapper
class Mapper:
    """``rover.mapper``: the elevation map, fused from the sim's scans."""

    def __init__(self, m: Module, cfg: RunConfig) -> None:
        self.m = m
        ter = terrain_for(cfg.terrain, cfg.seed, cfg.distance, cfg.start_x)  # for the map's extent only
        self.map = ElevationMap(map_extent(ter, cfg.start_x, cfg.distance), resolution=ter.resolution)
        self.perception = Perception(None, self.map, GaitParams())  # type: ignore[arg-type]
        self.version = 0
        self.changes: list[tuple[int, int, int, int, int]] = []  # (version, j0, j1, i0, i1)
        self.hazards: list[Any] = []
        m.handler("rover.map", cls="command", format="int")(self.fuse)
        m.handler("rover.fuse", format="int", reply_format="int")(self.fuse)
        m.handler("rover.map_since", format="int", reply_format=WINDOW)(self.since)
        m.handler("rover.map_summary", reply_format="string")(self.summary)
        m.handler("rover.contact", cls="inform")(self.contact)

    def fuse(self, sid: int) -> int:
        """Pull scan ``sid`` (<= 0: the latest) from the sim and fuse it; the new version."""
        d = self.m.query("rover.scan_points", sid)
        pts = _unb64(d["pts"]).reshape(-1, 3)
        self.perception.fuse(SimpleNamespace(points=pts, origin=np.asarray(d["origin"])))
        j, i = self.map.cell_of(pts[:, 0], pts[:, 1])
        ok = self.map.in_bounds(j, i)
        if np.any(ok):
            ny, nx = self.map.shape
            self.version += 1
            self.changes.append((self.version, max(int(j[ok].min()) - 1, 0), min(int(j[ok].max()) + 2, ny),
                                 max(int(i[ok].min()) - 1, 0), min(int(i[ok].max()) + 2, nx)))
        bb = self.m.bb
        bb.set("rover.map.version", self.version, wait=False)
        bb.set("rover.map.scans", self.map.scans_fused, wait=False)
        bb.set("rover.map.known_cells", int(np.count_nonzero(np.isfinite(self.map.height))), wait=False)
        return self.version

    def since(self, version: int) -> dict[str, Any]:
        """The cells changed after ``version`` (all of the map for 0)."""
        ny, nx = self.map.shape
        if version <= 0:
            return map_window(self.map, self.version, (0, ny, 0, nx))
        boxes = [c for c in self.changes if c[0] > version]
        if not boxes:
            return map_window(self.map, self.version, None)
        return map_window(self.map, self.version, (min(b[1] for b in boxes), max(b[2] for b in boxes),
                                                   min(b[3] for b in boxes), max(b[4] for b in boxes)))

    def contact(self, _: Any) -> None:
        """A leg met something the laser did not show: keep it as a map fact."""
        c = self.m.bb.get("rover.leg.contact")["value"]
        self.hazards.append(c.get("contact") or c.get("target"))
        self.m.bb.set("rover.map.hazards", self.hazards)

    def summary(self, _: Any) -> str:
        ms = self.perception.map_ms
        return json.dumps({"ms_per_map": round(float(np.mean(ms)), 3) if ms else 0.0, "scans": len(ms),
                           "version": self.version, "hazards": self.hazards})


# ============================================================================ rover.planner
@dataclass
class RoverState:
    """The walker's pose, soles and centre of mass: measured, or predicted after a move."""

    pose: BodyPose
    soles: np.ndarray
    com: np.ndarray
    predicted: bool = False


class StateView:
    """Quacks like a :class:`~rover.walker.Walker` for rover.gait's planning functions."""

    def __init__(self) -> None:
        self.legs = WALKER_LEGS
        self.cfg = WalkerConfig()
        self.s: RoverState | None = None

    def body_pose(self) -> BodyPose:
        return self.s.pose  # type: ignore[union-attr]

    def soles_world(self) -> np.ndarray:
        return self.s.soles.copy()  # type: ignore[union-attr]

    def com_xy(self) -> np.ndarray:
        return self.s.com.copy()  # type: ignore[union-attr]


class RemotePerception(Perception):
    """Perception whose scans are the sim's (query ``rover.look``), fused by the mapper
    (query ``rover.fuse``) and read back into a local replica of the map (``rover.map_since``)."""

    def __init__(self, m: Module, params: GaitParams) -> None:
        self.m = m
        w = m.query("rover.map_since", 0)
        self.version = int(w["version"])
        super().__init__(None, apply_window(None, w), params)  # type: ignore[arg-type]

    def refresh(self) -> dict[str, np.ndarray]:
        """Bring the replica up to date; its layers."""
        w = self.m.query("rover.map_since", self.version)
        apply_window(self.map, w)
        self.version = int(w["version"])
        return self.map.layers()

    def scan_and_fuse(self, pose: BodyPose, yaw_offset: float = 0.0,
                      tilt_deg: float | None = None) -> dict[str, np.ndarray]:
        sid = self.m.query("rover.look", {"yaw": float(yaw_offset), "tilt": float(tilt_deg or -1.0)})
        self.m.query("rover.fuse", sid)
        return self.refresh()

    def survey(self, pose: BodyPose) -> dict[str, np.ndarray]:
        return self.refresh()  # the survey is a goal of the task tree


class Planner:
    """``rover.planner``: see the module docstring."""

    def __init__(self, m: Module, cfg: RunConfig) -> None:
        self.m, self.cfg = m, cfg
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
        m.handler("rover.traverse", cls="goal", format="{x: double, y: double}")(self.traverse)
        m.handler("rover.survey", cls="goal")(self.survey)
        m.handler("rover.step", cls="goal", format="int")(self.step)
        m.handler("rover.body", cls="goal", format="int")(self.body)
        m.handler("rover.plan_summary", reply_format="string")(self.summary)
        m.on_failure("rover.move_leg")(self.on_leg_failure)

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

    def install(self) -> None:
        """Post the constraints (once per central) and say the planner is ready."""
        have = {c["id"]: c["expr"] for c in self.m.bb.constraints()}
        for cid, expr in self.constraints().items():
            if have.get(cid) == expr:
                continue
            if cid in have:
                self.m.bb.retract(cid)
            self.m.bb.constrain(expr, id=cid)
        self.m.bb.set("rover.planner.ready", self.cfg.token)

    # -- helpers ---------------------------------------------------------------------------
    def _check(self, facts: dict[str, float]) -> bool:
        """Write a choice's figures (pipelined); False if the blackboard refused one."""
        from blackboard import Inconsistent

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
        self._gait = Gait(self.view, self._perception, self.params, y_ref=p["y"])  # type: ignore[arg-type]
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
        m.execute_command("rover.move_leg", json.dumps(plan))
        m.expand_goal("rover.body", k, label=f"{t}b{k}", delay_planning=True)
        m.expand_goal("rover.step", k + 1, label=f"{t}s{k + 1}", parent=self.root,
                      constraints=[f"end({t}b{k}.planning) <= start({t}s{k + 1}.planning)"])

    def body(self, k: int) -> None:
        """Plan the body move of step k on the measured state (the stability LP)."""
        g, prm = self.gait, self.params
        state = self.actual()
        layers = self._layers(state)
        y_ref = g.sidestep[0] if g.sidestep is not None else g.y_ref
        t0 = time.perf_counter()
        planned = plan_body(self.view, layers, self.perception.map, prm, y_ref)  # type: ignore[arg-type]
        self._add_ms(k, (time.perf_counter() - t0) * 1e3)
        if planned is not None and not self._check({"rover.step.margin": planned[1]}):
            planned = None
        target = self._reachable(state, planned[0]) if planned is not None else state.pose
        self.m.execute_command("rover.move_body", {"step": k, "move": planned is not None, "target": _pose6(target)})
        dx = target.x - self.x_before.get(k, state.pose.x)
        g.stalled = g.stalled + 1 if dx < prm.stall_dx else 0  # as Gait.step, on the planned advance
        self.no_progress = self.no_progress + 1 if dx < 0.005 else 0
        d = np.array([target.x - state.pose.x, target.y - state.pose.y])
        self.pred = RoverState(target, state.soles, state.com + d, predicted=True)

    @staticmethod
    def _reachable(state: RoverState, target: BodyPose) -> BodyPose:
        """The part of a body move the stance legs allow, shortened as execute_body_move
        would (so the sim runs all of the command and the prediction holds)."""
        a0, a1 = np.array(_pose6(state.pose)), np.array(_pose6(target))
        for frac in (1.0, 0.75, 0.5, 0.25):
            cand = BodyPose(*(a0 + frac * (a1 - a0)))
            if _within_limits(WALKER_LEGS, _stance_joints(WALKER_LEGS, cand, state.soles)):
                return cand
        return state.pose

    # -- leg choice (Gait.step's choice, with the limits checked in the blackboard) ----------
    def _choose(self, order: list[int], state: RoverState, cache: dict[int, Footfall | None],
                step: int) -> tuple[int, Footfall] | None:
        """Gait.step's rule: the first leg whose new foothold lets the body advance at least
        ``min_gain``, else the best of the rest."""
        g, prm, pose, soles = self.gait, self.params, state.pose, state.soles
        fallback: tuple[float, int, Footfall] | None = None
        for rank, k in enumerate(order):
            if k not in cache:
                cache[k], ms = g._find_footfall(k, pose, soles[k], soles)
                self._add_ms(step, ms)
            ff = cache[k]
            if ff is None:
                g.failed_legs.add(k)
                continue
            g.failed_legs.discard(k)
            gain = g._gain(k, ff, pose, soles)
            if gain < prm.min_gain and rank == 0:  # the bottleneck leg: look at its region
                leg = WALKER_LEGS[k]
                g.layers = self.perception.look_at(pose, nominal_foothold(leg, pose, prm))
                t0 = time.perf_counter()
                ff2 = choose_footfall(g.layers, self.perception.map, leg, pose, soles[k], g._avoid(k, soles),
                                      g._params_now())
                self._add_ms(step, (time.perf_counter() - t0) * 1e3)
                if ff2 is not None and g._gain(k, ff2, pose, soles) > gain:
                    ff, gain = ff2, g._gain(k, ff2, pose, soles)
                    cache[k] = ff
            if gain >= prm.min_gain:
                return k, ff
            if fallback is None or gain > fallback[0]:
                fallback = (gain, k, ff)
        return (fallback[1], fallback[2]) if fallback is not None else None

    def plan_leg(self, state: RoverState, step: int, first: bool) -> dict[str, Any] | None:
        """The next leg move from ``state`` (leg, footfall, support shift, swing) as the
        ``rover.move_leg`` message; a leg whose plan the blackboard refuses is passed over."""
        g = self.gait
        self.view.s = state
        order = choose_leg(WALKER_LEGS, state.soles, state.pose, state.com, self.params)
        if first:
            g._update_sidestep(state.pose, order[0] if order else 0)
        order = [k for k in order if k not in g.failed_legs] + [k for k in order if k in g.failed_legs]
        cache: dict[int, Footfall | None] = {}
        while order:
            choice = self._choose(order, state, cache, step)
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
        margin = stability_margin(soles[others, :2], com)
        shift = None
        if margin < prm.margin_lift:
            mv = plan_body_move(pose.position[:2], pose.yaw, com, dict(enumerate(soles)), WALKER_LEGS,
                                [(others, prm.margin_lift)], max_step=prm.max_body_step, y_ref=None,
                                limits=prm.reach)
            if mv is not None:
                pose, com = pose.moved(dx=mv.dx, dy=mv.dy), com + mv.delta
                shift = _pose6(pose)
                margin = stability_margin(soles[others, :2], com)
                if math.hypot(mv.dx, mv.dy) > 0.01:
                    ff2, ms = g._find_footfall(k, pose, soles[k], soles)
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
        return {"step": step, "leg": k, "target": [ff.x, ff.y, ff.z], "score": ff.score, "put_back": put_back,
                "swing": np.asarray(swing.xyz).tolist(), "shift": None, "plan_pose": _pose6(state.pose),
                "sole0": [float(v) for v in sole0]}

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
            cp = d.get("contact") or d["target"]
            g.hazards.append(Hazard(float(cp[0]), float(cp[1]), float(max(cp[2], d["sole"][2]) + prm.hazard_height)))
            if reason == "no_ground":
                g.hazards.append(Hazard(*[float(v) for v in d["target"]]))
            if d.get("put_back"):
                self.ended = "stuck_in_air"
                return {"action": "bypass", "reason": "the foot cannot go back either"}
            k, sole0 = int(d["leg"]), np.array(d["sole0"], dtype=float)
            state = self.actual()
            self._layers(state)
            here = state.soles[k]
            msg = None
            if f["retries"] + 1 <= prm.max_retries:
                t0 = time.perf_counter()
                target = choose_footfall(g.layers, self.perception.map, WALKER_LEGS[k], state.pose, here,
                                         g._avoid(k, state.soles), g._params_now())
                self._add_ms(step, (time.perf_counter() - t0) * 1e3)
                if target is not None:
                    msg = self._swing_msg(step, k, target, state, here, sole0)
            if msg is None:  # nothing better: back to the lift-off spot, which held before
                back = Footfall(k, *[float(v) for v in sole0], 0.0, {"put_back": 1.0})
                msg = self._swing_msg(step, k, back, state, here, sole0, put_back=True)
                self.recoveries["put_back"] += 1
            assert msg is not None
            why = "foot put back" if msg["put_back"] else "new footfall after a guarded stop"
            return {"action": "retry", "data": json.dumps(msg), "reason": why}
        if reason in ("pose_changed", "out_of_reach", "unstable") and f["retries"] < 3:
            self.recoveries[reason] += 1
            state = self.actual()
            self._layers(state)
            plan = self.plan_leg(state, step, first=False)
            if plan is not None:
                return {"action": "retry", "data": json.dumps(plan), "reason": f"replanned after {reason}"}
        self.ended = self.ended or reason or "leg move failed"
        return {"action": "bypass"}

    def summary(self, _: Any) -> str:
        ms = list(self.plan_ms.values())
        return json.dumps({"ms_per_plan": round(float(np.mean(ms)), 3) if ms else 0.0, "steps_planned": len(ms),
                           "recoveries": dict(self.recoveries), "refusals": len(self.refusals),
                           "refused": self.refusals[-5:], "ended": self.ended,
                           "hazards": len(self._gait.hazards) if self._gait else 0})


class RigPlanner:
    """``rover.planner`` for the single-leg rig: a step goal per rig cycle (the cycle is one
    command: rover.single_leg.rig_cycle does scan, footfall, guarded swing and pull at once)."""

    def __init__(self, m: Module, cfg: RunConfig) -> None:
        self.m, self.cfg = m, cfg
        self.root, self.goal, self.ended = 0, 0.0, ""
        m.handler("rover.traverse", cls="goal", format="{x: double, y: double}")(self.traverse)
        m.handler("rover.step", cls="goal", format="int")(self.step)
        m.handler("rover.plan_summary", reply_format="string")(
            lambda _: json.dumps({"ms_per_plan": 0.0, "ended": self.ended, "recoveries": {}, "refusals": 0}))

    def install(self) -> None:
        self.m.bb.set("rover.planner.ready", self.cfg.token)

    def traverse(self, p: dict[str, float], ctx: Context) -> None:
        self.root, self.goal = ctx.node, p["x"]
        self.m.expr_monitor(f"rover.body.tilt_deg > {TILT_LIMIT_DEG:g}", ("command", "rover.halt", "tilt"))
        self.m.expand_goal("rover.step", 1)

    def step(self, k: int) -> None:
        s = json.loads(self.m.query("rover.summary"))
        if s["final_pose"][0] >= self.goal:
            return
        if k > int(self.cfg.distance / 0.05) + 20:
            self.ended = "cycle limit"
            self.m.fail("cycle limit")
        self.m.execute_command("rover.rig_cycle", k)
        self.m.expand_goal("rover.step", k + 1, parent=self.root, delay_planning=True)


# ============================================================================ entry point
def parse(argv: list[str] | None = None) -> tuple[str, RunConfig]:
    """``NAME --terrain K --seed N --distance M --testbed T --token X``."""
    ap = argparse.ArgumentParser(prog="python -m rover.modules", description=__doc__.splitlines()[0])
    ap.add_argument("name", choices=("sim", "mapper", "planner"))
    ap.add_argument("--terrain", default="flat")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distance", type=float, default=5.0)
    ap.add_argument("--testbed", default="walker", choices=("walker", "single-leg"))
    ap.add_argument("--token", default="")
    ap.add_argument("--start-x", type=float, default=1.0)
    a = ap.parse_args(argv)
    return a.name, RunConfig(a.terrain, a.seed, a.distance, a.testbed, a.token, a.start_x)


def main(argv: list[str] | None = None) -> int:
    """Run one rover module until SIGTERM (central from $TCA_CENTRAL)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    name, cfg = parse(argv)
    m = Module(f"rover.{name}")
    if name == "sim":
        sim = Sim(m, cfg)
        m.connect()
        sim.publish_start()
    elif name == "mapper":
        Mapper(m, cfg)
        m.connect()
        m.bb.set("rover.mapper.ready", cfg.token)
    else:
        planner = RigPlanner(m, cfg) if cfg.testbed == "single-leg" else Planner(m, cfg)
        m.connect()
        planner.install()
    m.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
