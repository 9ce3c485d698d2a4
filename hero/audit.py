"""Audit a Hero run from its ``trace.jsonl`` alone: recompute the invariants.

A run's trace (see :mod:`hero.tca_run`) holds the lab's ``layout`` (every fixed body, the
robot's size, the named places), every scenario event with the body it made (``world``),
the robot's ``pose`` and charge at a fixed rate of simulated time, every ``contact`` of the
base, each grasp and release (``arm``), the task nodes when the mission was over
(``tasks``), the world at the end (``final``) and how the run ended (``end``).
:func:`audit` checks, from those records only:

* ``finished`` -- the run ended because the mission was complete (not stalled, not out of time);
* ``cups_delivered`` -- every cup the scenario put down lies in the bin at the end;
* ``printout_delivered`` -- if the printer was asked for a printout, it lies on the workstation's desk;
* ``no_collision`` -- no contact of the base with anything (the bumper never stopped it, nothing
  was found on it), and no recorded pose of the base overlaps a body it could hit (the layout,
  the obstacles, the door as it was then, cups where they stood);
* ``no_unfinished_nodes`` -- when the mission was over, every task node was achieved, failed or
  killed, but for the monitors and the goal that waits on the charger for work;
* ``battery_never_empty`` -- the charge stayed above zero;
* ``poses_complete`` -- the poses cover the run at the trace's rate without gaps;
* ``priorities`` -- the closer cup first, and no cup goal started or resumed while the printer
  goal could run (:func:`priority_violations`);
* ``events_applied`` -- every event of the scenario happened.

``tca hero audit TRACE`` prints the result; ``tca hero sweep`` audits every seed it runs.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

__all__ = ["audit", "audit_file", "load_trace", "beats_of", "priority_violations", "INVARIANTS", "NEAR"]

INVARIANTS = ("finished", "cups_delivered", "printout_delivered", "no_collision", "no_unfinished_nodes",
              "battery_never_empty", "poses_complete", "priorities", "events_applied")

NEAR = 0.03
"""m: a pose closer than this to something the sonar ring cannot see (lower than its beams)
is reported as a warning (a near miss only planning could have prevented)."""

_FINAL_STATES = ("achieved", "failed", "killed")
_SOLID = ("wall", "door", "bin", "printer", "tray", "dock", "desk", "obstacle", "distractor", "cup", "paper")


def load_trace(path: str | Path) -> list[dict[str, Any]]:
    """The records of a ``trace.jsonl``."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def beats_of(records: Iterable[dict[str, Any]]) -> list[str]:
    """The beats in the order they happened (the records are in simulated-time order)."""
    return [r["beat"] for r in records if r.get("beat")]


def priority_violations(records: Iterable[dict[str, Any]]) -> list[str]:
    """Times a cup goal started or resumed while the printer goal could have run, and
    decisions that chose a cup over a waiting printer goal."""
    bad = []
    for r in records:
        agenda = (r.get("data") or {}).get("agenda")
        if r.get("module") != "hero.task" or r.get("kind") != "decision" or not agenda:
            continue
        what = r.get("what", "")
        label = what.split(" ")[0]
        if not label.startswith("cup") or not any(w in what for w in (" starts", " resumed")):
            continue
        if any(v["kind"] == "printer" and not v["blocked"] for v in agenda.values()):
            bad.append(f"t={r['time']}: {what}")
    return bad


class _Shapes:
    """The bodies the base could hit, as they are at one moment: boxes and cylinders."""

    def __init__(self, robot: dict[str, Any]) -> None:
        self.robot = robot
        self.bodies: dict[int, dict[str, Any]] = {}
        self.held: set[int] = set()

    def put(self, o: dict[str, Any]) -> None:
        if o.get("kind") in _SOLID and o.get("id") != self.robot.get("body"):
            self.bodies[int(o["id"])] = dict(o)

    def active(self) -> list[dict[str, Any]]:
        """Bodies overlapping the base's height band, not held."""
        lo = float(self.robot.get("clearance", 0.02))
        hi = lo + float(self.robot.get("height", 0.4))
        out = []
        for bid, o in self.bodies.items():
            if bid in self.held:
                continue
            z, sz = float(o["z"]), float(o["size"][2])
            if z + sz / 2 <= lo + 1e-9 or z - sz / 2 >= hi - 1e-9:
                continue
            out.append(o)
        return out


def _distance(o: dict[str, Any], xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Signed horizontal distance from points to a body's footprint (negative inside)."""
    x, y = float(o["x"]), float(o["y"])
    sx, sy = float(o["size"][0]) / 2, float(o["size"][1]) / 2
    if o["kind"] == "cup":
        return np.hypot(xs - x, ys - y) - sx
    dx = np.maximum(np.abs(xs - x) - sx, 0.0)
    dy = np.maximum(np.abs(ys - y) - sy, 0.0)
    outside = np.hypot(dx, dy)
    inside = -np.minimum(sx - np.abs(xs - x), sy - np.abs(ys - y))
    return np.where((dx > 0) | (dy > 0), outside, inside)


def _clearances(records: list[dict[str, Any]], layout: dict[str, Any]) -> dict[str, Any]:
    """The smallest clearance between the base and anything it could hit, over the poses."""
    robot = layout.get("robot", {})
    radius = float(robot.get("radius", 0.2))
    shapes = _Shapes(robot)
    for o in layout.get("bodies", []):
        shapes.put(o)
    best: dict[str, Any] = {"clearance": math.inf}
    low_best: dict[str, Any] = {"clearance": math.inf}
    sonar_low = 0.1  # a body lower than this lies under the sonar ring's beams
    xs: list[float] = []
    ys: list[float] = []
    ts: list[float] = []

    def flush() -> None:
        if not xs:
            return
        ax, ay = np.asarray(xs), np.asarray(ys)
        for o in shapes.active():
            d = _distance(o, ax, ay) - radius
            k = int(np.argmin(d))
            rec = {"clearance": float(d[k]), "with": o["kind"], "body": int(o["id"]), "t": ts[k],
                   "x": float(ax[k]), "y": float(ay[k])}
            if rec["clearance"] < best["clearance"]:
                best.update(rec)
            top = float(o["z"]) + float(o["size"][2]) / 2
            if top < sonar_low and rec["clearance"] < low_best["clearance"]:
                low_best.update(rec)
        xs.clear()
        ys.clear()
        ts.clear()

    for r in records:
        kind, d = r.get("kind"), r.get("data") or {}
        if kind == "pose":
            xs.append(float(d["x"]))
            ys.append(float(d["y"]))
            ts.append(float(r["time"]))
            continue
        changes = (kind == "world" and d.get("object")) or kind == "arm"
        if not changes:
            continue
        flush()
        if kind == "world":
            shapes.put(d["object"])
        elif d.get("op") == "grasp":
            shapes.held.add(int(d["id"]))
        elif d.get("op") == "release":
            shapes.held.discard(int(d["id"]))
            shapes.put(d)
    flush()
    return {"min": best, "min_low": low_best}


def audit(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Recompute a run's invariants from its trace records (see the module doc).

    Returns ``{"ok", "invariants": {name: bool}, "failures": [text], "warnings": [text],
    "figures": {...}}``; ``ok`` when every invariant holds.
    """
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_kind.setdefault(r.get("kind", ""), []).append(r)

    def one(kind: str) -> dict[str, Any] | None:
        rs = by_kind.get(kind)
        return (rs[-1].get("data") or {}) if rs else None

    inv: dict[str, bool] = {}
    fail: list[str] = []
    warn: list[str] = []
    fig: dict[str, Any] = {}

    def check(name: str, ok: bool, why: str) -> None:
        inv[name] = bool(ok)
        if not ok:
            fail.append(f"{name}: {why}")

    layout, final, end, tasks = one("layout"), one("final"), one("end"), one("tasks")
    for name, rec in (("layout", layout), ("final", final), ("end", end), ("tasks", tasks)):
        if rec is None:
            fail.append(f"trace: no {name} record")
    layout, final, end, tasks = layout or {}, final or {}, end or {}, tasks or {}
    places = layout.get("places", {})
    events = [r.get("data") or {} for r in by_kind.get("world", []) if (r.get("data") or {}).get("args") is not None]

    # finished
    fig["end"] = end.get("reason")
    check("finished", bool(end.get("done")), f"the run ended: {end.get('reason', 'no end record')}")

    # cups in the bin, printout on the desk: ground truth at the end
    objs = final.get("objects", [])
    cups_total = sum(1 for e in events if e.get("kind") == "add_cup")
    bx, by = places.get("bin", (0.2, 4.5))
    in_bin = [o for o in objs if o["kind"] == "cup" and math.dist((o["x"], o["y"]), (bx, by)) < 0.25]
    fig.update(cups_total=cups_total, cups_delivered=len(in_bin))
    check("cups_delivered", cups_total > 0 and len(in_bin) == cups_total,
          f"{len(in_bin)} of {cups_total} cups in the bin at the end")
    requested = any(e.get("kind") == "printer_request" for e in events)
    wx, wy = places.get("workstation", (9.15, 9.6))
    desk_z = float(layout.get("desk_z", 0.75))
    on_desk = any(o["kind"] == "paper" and math.dist((o["x"], o["y"]), (wx, wy)) < 0.2 and o["z"] > desk_z
                  for o in objs)
    fig.update(printout_requested=requested, printout_delivered=on_desk)
    check("printout_delivered", on_desk or not requested, "the printout is not on the workstation's desk")

    # contacts and clearance
    contacts = [r.get("data") or {} for r in by_kind.get("contact", [])]
    collisions = sum(1 for c in contacts if c.get("collision"))
    fig.update(collisions=collisions, contacts=len(contacts))
    poses = by_kind.get("pose", [])
    clear = _clearances(records, layout) if poses else {"min": {"clearance": math.inf}, "min_low": {}}
    mc = clear["min"]
    fig["min_clearance_m"] = round(mc["clearance"], 4) if math.isfinite(mc["clearance"]) else None
    fig["min_clearance"] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in mc.items()}
    why = []
    if contacts:
        c = contacts[0]
        why.append(f"{len(contacts)} contacts ({collisions} collisions), the first with {c.get('kind')} "
                   f"{c.get('body')} at ({c.get('x')}, {c.get('y')}), t={c.get('t')}")
    if final.get("collisions"):
        why.append(f"the robot counted {final['collisions']} collisions")
    if math.isfinite(mc["clearance"]) and mc["clearance"] < -0.002:
        why.append(f"a pose overlaps {mc['with']} {mc['body']} by {-mc['clearance']:.3f} m at t={mc['t']} "
                   f"({mc['x']:.3f}, {mc['y']:.3f})")
    check("no_collision", not why, "; ".join(why))
    low = clear.get("min_low") or {}
    if math.isfinite(low.get("clearance", math.inf)):
        fig["min_clearance_below_sonar_m"] = round(low["clearance"], 4)
        if low["clearance"] < NEAR:
            warn.append(f"near miss: {low['clearance'] * 1000:.0f} mm from {low['with']} {low['body']} (below the "
                        f"sonar ring) at t={low['t']}")

    # task nodes
    rows = tasks.get("nodes", [])
    cols = tasks.get("columns", ["id", "parent", "label", "name", "class", "state"])
    nodes = {row[0]: dict(zip(cols, row, strict=False)) for row in rows}

    def root_of(n: dict[str, Any]) -> dict[str, Any]:
        while n.get("parent") and n["parent"] in nodes:
            n = nodes[n["parent"]]
        return n

    unfinished = [n for n in nodes.values() if n["state"] not in _FINAL_STATES and n["class"] != "monitor"
                  and not str(root_of(n).get("label") or "").startswith("idle")]
    fig["task_nodes"] = len(nodes)
    fig["unfinished_nodes"] = [f"{n['label']} ({n['name']}, {n['state']})" for n in unfinished]
    check("no_unfinished_nodes", bool(nodes) and not unfinished,
          ("no task nodes in the trace" if not nodes else
           f"{len(unfinished)} left unfinished: " + ", ".join(fig["unfinished_nodes"][:8])))

    # battery, poses
    charge = [float((r.get("data") or {}).get("battery", 1.0)) for r in poses]
    fig["battery_min"] = round(min(charge), 4) if charge else None
    check("battery_never_empty", bool(charge) and min(charge) > 0.0, "the battery ran empty")
    rate = float(layout.get("pose_rate", 10.0))
    ts = np.asarray([float(r["time"]) for r in poses])
    t_end = float(final.get("t", ts[-1] if len(ts) else 0.0))
    gap = float(np.max(np.diff(ts))) if len(ts) > 1 else math.inf
    fig.update(poses=len(poses), pose_gap_max_s=round(gap, 3) if math.isfinite(gap) else None,
               sim_time_s=round(t_end, 1))
    fig["distance_m"] = round(float(np.sum(np.hypot(
        np.diff([float(r["data"]["x"]) for r in poses]), np.diff([float(r["data"]["y"]) for r in poses])))), 2) \
        if len(poses) > 1 else 0.0
    check("poses_complete", len(ts) > 1 and ts[0] <= 1e-9 and gap <= 1.0 / rate + 1e-6
          and ts[-1] >= t_end - 1.0 / rate - 1e-6,
          f"poses from {ts[0] if len(ts) else None} to {ts[-1] if len(ts) else None} of {t_end:.1f} s, "
          f"largest gap {gap} s")

    # priorities
    bad = priority_violations(records)
    prio = [r for r in records if r.get("beat") == "cup_goals_prioritized"]
    if prio:
        d = prio[0].get("data") or {}
        ranks = d.get("ranks") or {}
        if ranks and d.get("chosen") != min(ranks, key=lambda k: tuple(ranks[k])):
            bad.append(f"t={prio[0]['time']}: {d.get('chosen')} chosen first, not the closest cup")
    fig["priority_violations"] = bad
    check("priorities", not bad, "; ".join(bad))

    # scenario events
    pending = final.get("pending_events")
    check("events_applied", pending == 0, f"{pending} scenario events never happened")

    holds = [r.get("data") or {} for r in by_kind.get("hold", [])]
    fig["holds"] = len(holds)
    fig["clock_held_wall_s"] = round(sum(float(h.get("wall_s", 0.0)) for h in holds), 2)
    for h in holds:
        if h.get("unacknowledged"):
            warn.append(f"clock hold for {', '.join(h['unacknowledged'])} was never acknowledged")
    fig["beats"] = beats_of(records)
    return {"ok": not fail, "invariants": inv, "failures": fail, "warnings": warn, "figures": fig}


def audit_file(path: str | Path) -> dict[str, Any]:
    """:func:`audit` of a ``trace.jsonl`` (a run's directory also does)."""
    p = Path(path)
    if p.is_dir():
        p = p / "trace.jsonl"
    return audit(load_trace(p))
