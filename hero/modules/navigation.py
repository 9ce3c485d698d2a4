"""Module ``hero.navigation``: the goals ``hero.goto`` (plan a route, also ahead of
execution) and ``hero.segment`` (look, then drive, leg by leg), the command
``hero.nav.check`` before each leg, failure handlers that detour round a blocked segment or
replan the whole route, and tour-length estimates (``hero.nav.estimate``).

The planners themselves are :mod:`hero.planner`.
"""
from __future__ import annotations

import itertools
import math
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from tca.errors import TaskFailed, TcaError

from .part import STALE, Part, in_lab
from . import wire as w
from .wire import decode_grid, grid_request

if TYPE_CHECKING:
    from ..planner import Path, Segment
    from ..vision import OccupancyGrid

__all__ = ["Navigation", "GotoState", "split_legs", "plan_between", "LEG"]

LEG = 0.6               # m driven between two looks of the camera


@dataclass
class GotoState:
    """What navigation keeps about one ``hero.goto`` node."""

    node: int
    key: str
    root: str
    dest: tuple[float, float]
    name: str
    face: Any
    path: Any = None           # the Path planned (hero.planner.Path)
    legs: dict[int, list[dict[str, Any]]] = field(default_factory=dict)
    pending: Any = None        # a route found by a failure handler, for the next expansion
    replans: int = 0
    expanded: int = 0


def split_legs(seg: Segment) -> list[dict[str, Any]]:
    """A segment as legs: first a turn toward its first waypoint, then pieces of <= LEG m."""
    pts = [tuple(map(float, p)) for p in seg.waypoints]
    legs: list[dict[str, Any]] = []
    if len(pts) < 2:
        return legs
    legs.append({"pts": [pts[0]], "turn": pts[1]})
    cur, acc = [pts[0]], 0.0
    for a, b in zip(pts[:-1], pts[1:], strict=False):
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


def plan_between(grid: OccupancyGrid, start: Any, dest: Any, name: str) -> Path | None:
    """A path inside the lab (grid), out to the workstation, or back in from it."""
    from ..planner import plan_path, route_from_workstation, route_to_workstation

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
        self.felt: list[tuple[float, float, float]] = []   # obstacles found by the sonar reflex or the bumper
        m = self.m
        m.handler("hero.goto", cls="goal", format=w.GOTO)(self.goto)
        m.handler("hero.segment", cls="goal", format=w.SEGMENT)(self.segment)
        m.handler("hero.face", cls="goal", format=w.FACE)(self.face)
        m.handler("hero.nav.check", cls="command", format=w.NAV_CHECK)(self.check)
        m.handler("hero.nav.estimate", format=w.NAV_ESTIMATE, reply_format=w.NAV_ESTIMATE_REPLY)(self.estimate)
        m.on_failure("hero.segment")(self.segment_failed)
        m.on_failure("hero.goto")(self.goto_failed)

    def grid(self, ignore: list[Any] | None = None) -> tuple[OccupancyGrid, float]:
        """The occupancy grid from vision now, with what the base has felt (sonar echoes that
        stopped it, bumps), and the time of its image."""
        r = self.ask("hero.vision.grid", grid_request(ignore or []), arrays="numpy")
        g = decode_grid(r)
        with self.lock:
            felt = list(self.felt)
        for x, y, radius in felt:
            g = g.with_obstacle(x, y, radius)
        return g, r["t"]

    def feel(self, xy: Any, radius: float, why: str, t: Any = None) -> None:
        """Remember an obstacle the base found itself (the camera may not show it)."""
        with self.lock:
            self.felt.append((float(xy[0]), float(xy[1]), float(radius)))
        self.trace("perception", f"obstacle felt at ({xy[0]:.2f}, {xy[1]:.2f}): kept in the planning grid", why,
                   t=t, x=float(xy[0]), y=float(xy[1]), radius=radius)

    def pose(self) -> tuple[float, float]:
        p = self.state()["pose"]
        return float(p[0]), float(p[1])

    @staticmethod
    def approach(grid: OccupancyGrid, target: Any, start: Any, stand_off: float) -> tuple[float, float] | None:
        """Where to stand ``stand_off`` from ``target``: on the side facing ``start`` if free."""
        base = math.atan2(target[1] - start[1], target[0] - start[0])
        for k in (0, 1, -1, 2, -2, 3, -3, 4, -4, 5, -5, 6):
            a = base + k * math.pi / 6
            p = (target[0] - stand_off * math.cos(a), target[1] - stand_off * math.sin(a))
            if in_lab(p) and grid.is_free(*p):
                return p
        return None

    # -- goals ------------------------------------------------------------------------------
    def goto(self, d: dict[str, Any], ctx: Any) -> None:
        """Plan the way to ``to`` (from the end of goto ``after`` when planning ahead)."""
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
            self.m.expand_goal("hero.segment", {"goto": node, "seg": i})

    def _ahead(self, node: int) -> bool:
        """Whether the goto is planned ahead of execution: an earlier step of its parent
        (going somewhere, picking up) is not achieved yet."""
        try:
            parent = self.m.tree(node)[0].parent
            if not parent:
                return False
            kids = self.m.tree(parent)[0].children
        except (TcaError, IndexError):
            return False
        earlier = list(itertools.takewhile(lambda c: c.id != node, kids))
        return any(c.state not in ("achieved", "killed") and c.cls != "monitor" for c in earlier)

    def face(self, d: dict[str, Any]) -> None:
        """Turn the base toward a point (a root's first motion: it waits for the base)."""
        self.m.execute_command("hero.drive", w.drive(d["root"], turn=d["to"]))

    def _planned_end(self, key: str | None) -> tuple[float, float] | None:
        if not key:
            return None
        with self.lock:  # the earlier goto plans as soon as it may: a safety limit only
            end = time.monotonic() + 60.0
            while True:
                st = self.by_key.get(key)
                if st is not None and st.path is not None:
                    return st.path.segments[-1].goal if st.path.segments else st.dest
                if time.monotonic() > end:
                    return None
                self.planned.wait(0.2)

    def segment(self, d: dict[str, Any], ctx: Any) -> None:
        """A segment as commands: look, then drive, leg by leg."""
        with self.lock:
            st = self.gotos[d["goto"]]
            i = d["seg"]
            seg = st.path.segments[i]
            legs = split_legs(seg)
            st.legs[i] = legs
            self.seg_of[ctx.node] = (st.node, i)
        last = i == len(st.path.segments) - 1
        for k, leg in enumerate(legs):
            self.m.execute_command("hero.nav.check", {"goto": st.node, "seg": i, "leg": k})
            turn = leg["turn"]
            face = st.face if last and k == len(legs) - 1 else None
            self.m.execute_command("hero.drive", w.drive(st.root, start=leg["pts"][0], kind=seg.kind, wall=seg.wall,
                                                         turn=turn, face=face,
                                                         waypoints=leg["pts"] if turn is None else ()))

    # -- monitoring -------------------------------------------------------------------------
    def _remaining(self, st: GotoState, i: int, k: int) -> Path:
        from ..planner import Path, Segment

        seg = st.path.segments[i]
        legs = st.legs.get(i) or split_legs(seg)
        pts = [tuple(legs[k]["pts"][0])] + [tuple(p) for leg in legs[k:] for p in leg["pts"][1:]]
        if len(pts) < 2:
            pts = [pts[0], tuple(seg.goal)]
        first = Segment(seg.start, seg.end, tuple(pts), seg.kind, seg.wall, seg.revision)
        return Path((first,) + tuple(st.path.segments[i + 1:]))

    def check(self, d: dict[str, Any]) -> None:
        """Before a leg: is the robot where the leg starts, and is the rest of the way clear?"""
        from ..planner import Path, path_blocked, replan_segment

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

    def _sonar_clear(self, seg: Segment) -> None:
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
        from ..planner import replan_segment

        data = f.get("data") or {}
        if f["context_retries"] >= 4:
            return {"action": "bypass"}
        if data.get("detour"):
            self.trace("replan", f"detour on the blocked segment: {data['old']:.1f} m -> {data['new']:.1f} m",
                       "an obstacle is on this segment and A* finds a way round it",
                       beat="path_replanned", t=data.get("t"))
            return {"action": "replan", "reason": "detour round the obstacle"}
        if (data.get("sonar") or data.get("bumped")) and data.get("echo"):
            what = "the sonar" if data.get("sonar") else "the bumper"
            self.feel(data["echo"], 0.15 if data.get("sonar") else 0.1,
                      f"{what} stopped the base short of an obstacle the planning grid did not show")
            with self.lock:
                owner = self.seg_of.get(f["context"])
                st = self.gotos.get(owner[0]) if owner else None
            if st is not None and owner is not None:
                grid, t_img = self.grid()
                new = replan_segment(st.path, owner[1], grid, start=self.pose())
                if new is not None:
                    with self.lock:
                        st.path = new
                    self.trace("replan", f"detour round what {what} found", f"{what} stopped the base short "
                               "of an obstacle the camera had not shown", beat="path_replanned", t=t_img)
                    return {"action": "replan", "reason": f"detour round what {what} found"}
        return {"action": "bypass"}

    def goto_failed(self, f: dict[str, Any]) -> dict[str, Any]:
        """No detour on the segment: replan the whole route from where the robot is."""
        from ..planner import path_blocked

        data = f.get("data") or {}
        with self.lock:
            st = self.gotos.get(f["context"])
        if st is None or data.get("no_path") or data.get("no_place"):
            return {"action": "bypass"}
        if data.get("preempted"):  # a higher-priority goal took the base: not a failure of the route
            self.trace("replan", f"the way to {st.name} was cut short (its goal was suspended): planned again "
                       "from where the robot will be when it goes on", "preempted")
            return {"action": "replan"}
        if f["context_retries"] >= 6:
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

    def estimate(self, d: dict[str, Any]) -> dict[str, Any]:
        """Length (m) of a tour through ``points`` on the current grid (straight lines if no path)."""
        from ..planner import nearest_free

        pts = [tuple(p) for p in d["points"]]
        grid, _ = self.grid()
        total = 0.0
        for a, b in zip(pts[:-1], pts[1:], strict=False):
            a2 = nearest_free(grid, a, 0.7) if in_lab(a) else a
            b2 = nearest_free(grid, b, 0.7) if in_lab(b) else b
            p = plan_between(grid, a2 or a, b2 or b, "estimate") if a2 and b2 else None
            total += p.length if p is not None else 1.4 * math.dist(a, b)
        return {"length": float(total)}
