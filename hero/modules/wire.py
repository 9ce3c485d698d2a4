"""What the Hero modules' messages carry: one tca format per message (the modules'
documentation), the named formats they share, and an encoder beside each decoder where a
value needs more than a dict (the camera image, the occupancy grid, the trace records).

Every message's format is a constant here, named after the message (``hero.sim.state`` ->
:data:`SIM_STATE`, its reply :data:`SIM_STATE_REPLY`); ``""`` is "no data". The shared
types are named formats (:data:`FORMATS`, all prefixed ``Hero`` so that they never clash
with another system's names at central); :func:`define_formats` declares them on a module
before its handlers. Values are what :mod:`modules.formats` maps them to: a named struct is
a dict with exactly its fields, ``*T`` is None or a T, an enum is its label, an array a
list (the image and the grid: NumPy arrays both ways; their readers ask with
``arrays="numpy"``).

Only two things stay text: ``hero.sim.report`` (a file path) and the free-form details of a
trace record (``data``: JSON text of an object whose keys differ from record to record; the
auditor reads them, no module acts on them).
"""
from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:  # hero.camera and hero.vision load pybullet: only where an image is really handled
    from tca.sdk import Module

    from ..camera import PlanImage
    from ..vision import OccupancyGrid

__all__ = ["FORMATS", "define_formats", "plain", "dumps",
           "encode_image", "decode_image", "encode_grid", "decode_grid", "grid_request",
           "trace_event", "record_from_trace", "encode_records", "decode_records",
           "drive", "goto", "energy", "task_status", "xy"]

# -- named formats (shared by several messages) --------------------------------------------------
FORMATS: dict[str, str] = {
    # a point on the floor: [x, y] in metres, lab frame
    "HeroXY": "[double:2]",
    # the base's pose: [x, y, theta] (m, m, rad)
    "HeroPose": "[double:3]",
    # an axis-aligned floor box: [x0, y0, x1, y1] (m)
    "HeroBox": "[double:4]",
    # a round floor zone: [x, y, radius] (m)
    "HeroZone": "[double:3]",
    # what the arm handles, and where it sets things down
    "HeroItem": "{enum cup, printout}",
    "HeroWhere": "{enum bin, workstation, floor}",
    "HeroDoorState": "{enum open, closed}",
    # the printer's state machine (hero.printer)
    "HeroPrinterState": "{enum idle, printing, done}",
    # the top-level goals the task module forms
    "HeroGoalKind": "{enum cup, printer, park, recharge, idle}",
    # the object the gripper set down last, where it came to rest, and when
    "HeroRelease": "{id: int, kind: string, x: double, y: double, z: double, t: double}",
    # the sim's odometry, gripper and battery: holding is the kind of what the gripper holds
    "HeroState": ("{t: double, pose: HeroPose, holding: *string, docked: boolean, battery: double, "
                  "collisions: int, odometer: double, last_release: *HeroRelease}"),
    # the overhead camera's image: rgb[row][col] = [r, g, b], row 0 at y_max, column 0 at x_min,
    # resolution m per pixel; centre (x, y) and height of the camera above the floor
    "HeroImage": ("{t: double, x_min: double, y_max: double, resolution: double, centre: HeroXY, "
                  "camera_height: double, rows: int, cols: int, channels: int, "
                  "rgb: <ubyte:rows,cols,channels>}"),
    # the planning grid seen at t: occupied[iy][ix], row iy along +y from y0, column ix from x0
    "HeroGrid": "{t: double, x0: double, y0: double, res: double, ny: int, nx: int, occupied: <boolean:ny,nx>}",
    # a cup-like blob vision tracks (id stable across looks), and a free-standing obstacle; size in m
    "HeroCup": "{id: int, x: double, y: double, size: double}",
    "HeroBlob": "{x: double, y: double, size: double}",
    "HeroPrinter": "{status: HeroPrinterState, job: *string, t: double}",
    # a tour to cost: metres of driving and uses of the arm
    "HeroTour": "{length: double, arm_uses: int}",
    # whether the charge covers a tour (the blackboard's verdict on hero.plan.energy + RESERVE <=
    # hero.battery): need and may_use are fractions of the capacity (may_use None: no bound),
    # charge the battery fact (None: not known), conflict the constraints that refused it
    "HeroEnergy": ("{suffices: boolean, need: double, may_use: *double, length: double, charge: *double, "
                   "nconflict: int, conflict: <string:nconflict>}"),
    # a goto: plan the way to `to` (standing stand_off from it, if given; after: the key of the
    # goto whose end is the start when planning ahead), and face `face` at the end
    "HeroGoto": ("{key: string, root: string, name: string, to: HeroXY, stand_off: *double, face: *HeroXY, "
                 "after: *string}"),
    # a recharge goal (and its hero.battery.docked step): charge to `until` (fraction), at most
    # max_s simulated s; hold: stay on the dock after that until killed
    "HeroRecharge": "{until: double, hold: boolean, max_s: double, reason: string, root: string}",
    # a trace record as a module sends it (t: None = the sim time at `wall`); data: JSON text of an
    # object with the record's details, "" for none
    "HeroTrace": ("{module: string, kind: string, what: string, why: string, wall: double, t: *double, "
                  "beat: *string, data: string}"),
    # a trace record as the sim keeps it: numbered (seq), stamped with sim time t and wall s since the start
    "HeroRecord": ("{seq: int, t: double, wall: double, module: string, kind: string, what: string, why: string, "
                   "beat: *string, data: string}"),
    # a top-level goal of the task module, as its status shows it (final: its end state, "" while live)
    "HeroRootStatus": "{label: string, id: int, kind: HeroGoalKind, final: string, blocked: string}",
}

# -- hero.sim --------------------------------------------------------------------------------------
SIM_STATE, SIM_STATE_REPLY = "", "HeroState"                  # odometry, gripper, battery now
SIM_IMAGE, SIM_IMAGE_REPLY = "", "HeroImage"                  # the overhead camera's image now
# the sonar ring now: readings[k] (m) looks at bearing 2*pi*k/n from the heading
SIM_SONAR, SIM_SONAR_REPLY = "", "{t: double, pose: HeroPose, max_range: double, n: int, readings: <double:n>}"
# the head sonar's measure of the object at (x, y): height and width (m); takes 2 s of sim time
SIM_MEASURE, SIM_MEASURE_REPLY = "{x: double, y: double}", "{height: double, width: double, t: double}"
SIM_PRINTER, SIM_PRINTER_REPLY = "", "HeroPrinter"            # the printer's status
SIM_PENDING, SIM_PENDING_REPLY = "", "{pending: int, t: double}"   # scenario events still to come
# the trace records from number `since` on (at most 200 at a time)
SIM_RECORDS, SIM_RECORDS_REPLY = "{since: int}", "{n: int, records: <HeroRecord:n>}"
SIM_REPORT, SIM_REPORT_REPLY = "string", "string"            # write the run's outputs to this file path; the path
# the task layer reached milestone `name` at t (None: now); the time it counts from
SIM_MILESTONE, SIM_MILESTONE_REPLY = "{name: string, t: *double}", "{t: double}"
# inform: a module has seen an event that holds the clock (value: for door, the state it saw)
SIM_ACK = "{kind: {enum printer, door, battery}, value: *string}"
TRACE = "HeroTrace"                                           # inform: a trace record for the recorder
# command (hero.base): drive one leg -- a turn toward `turn`, or along waypoints (kind: how the
# leg is driven; wall: the side a sonar leg follows) -- then face `face`; start: where the leg
# starts (a robot farther than STALE from it fails the leg as stale)
DRIVE = ("{root: *string, start: *HeroXY, kind: {enum grid, door, sonar}, wall: *{enum left, right}, "
         "turn: *HeroXY, face: *HeroXY, n: int, waypoints: <HeroXY:n>}")
# command: grasp the nearest object of one of `kinds` within 0.3 m of (x, y)
ARM_GRASP = "{x: double, y: double, nkinds: int, kinds: <string:nkinds>, root: *string}"
# command: set the held object down at xy (None: in front of the robot) with its bottom at z
ARM_RELEASE = "{xy: *HeroXY, z: double, root: *string}"
DOCK = ""                                                     # command: settle onto the charger
CHARGE = "{until: double, max_s: double, hold: boolean}"      # command: charge on the dock
DWELL = "{max_s: double, root: *string}"                      # command: wait where the robot is

# -- hero.vision -----------------------------------------------------------------------------------
# look: the cup-like blobs and the obstacles in view (and their facts)
VISION_LOOK, VISION_LOOK_REPLY = "", ("{t: double, ncups: int, cups: <HeroCup:ncups>, nobstacles: int, "
                                      "obstacles: <HeroBlob:nobstacles>}")
# the planning grid, leaving out the `ignore` zones in this grid only
VISION_GRID, VISION_GRID_REPLY = "{n: int, ignore: <HeroZone:n>}", "HeroGrid"
# the fraction of `box` that shows something (not floor, cup or robot)
VISION_REGION, VISION_REGION_REPLY = "{box: HeroBox}", "{t: double, fraction: double}"
# the sonar says object `cup` is not a cup: keep its footprint as obstacle number `obstacle`
VISION_REJECT = "{cup: int, x: double, y: double, height: double, width: double, t: double}"
VISION_REJECT_REPLY = "{obstacle: int, box: HeroBox, margin: double}"

# -- hero.navigation -------------------------------------------------------------------------------
GOTO = "HeroGoto"                                             # goal: go to a place
SEGMENT = "{goto: int, seg: int}"                             # goal: drive segment `seg` of goto node `goto`
FACE = "{to: HeroXY, root: *string}"                          # goal: turn toward `to`
NAV_CHECK = "{goto: int, seg: int, leg: int}"                 # command: before leg `leg`: still on plan, way clear?
# the length (m) of a tour through `points` on the current grid
NAV_ESTIMATE, NAV_ESTIMATE_REPLY = "{n: int, points: <HeroXY:n>}", "{length: double}"

# -- hero.door -------------------------------------------------------------------------------------
DOOR_CHECK, DOOR_CHECK_REPLY = "", "{state: HeroDoorState, t: double}"
DOOR_CHANGED_REPLY = "boolean"                                # condition: changed since the last poll

# -- hero.manipulation -----------------------------------------------------------------------------
VERIFY = "{cup: int, x: double, y: double}"                   # command: the head sonar's check of a cup
# goal: pick the item at (x, y) (cup: which, for a cup)
PICK = "{what: HeroItem, cup: *int, x: double, y: double, root: *string}"
PLACE = "{what: HeroItem, cup: *int, where: HeroWhere, root: *string}"   # goal: set the held item down
# command: after the arm moved (picked or placed): check the gripper, record, tell the timeline
MANIP_DONE = "{event: {enum picked, placed}, what: HeroItem, cup: *int, where: *HeroWhere, root: *string}"

# -- hero.printer ----------------------------------------------------------------------------------
PRINTER_STATUS, PRINTER_STATUS_REPLY = "", "HeroPrinter"
PRINTER_FINISHED_REPLY = "boolean"                            # condition: the printout is on the tray
FETCH_PRINTOUT = "{root: *string}"                            # goal: wait by the tray, take the printout
PRINTER_READY = "{dwell: int}"                                # inform: printing finished; end dwell node `dwell`

# -- hero.battery ----------------------------------------------------------------------------------
BATTERY_SUFFICES, BATTERY_SUFFICES_REPLY = "HeroTour", "HeroEnergy"
# the charge to recharge to before the tour (fraction, with the reserve and a margin)
BATTERY_REQUIRED, BATTERY_REQUIRED_REPLY = "HeroTour", "{fraction: double}"
RECHARGE = "HeroRecharge"                                     # goal: dock and charge
BATTERY_DOCKED = "HeroRecharge"                               # command: on the dock? then a trace and a milestone

# -- hero.task -------------------------------------------------------------------------------------
TASK_STATUS = ""
TASK_STATUS_REPLY = ("{started: boolean, stopped: boolean, complete: boolean, printer_requested: boolean, "
                     "nroots: int, roots: <HeroRootStatus:nroots>, nchosen: int, chosen: <int:nchosen>}")
# inform: the scenario's printer request (job, how long it prints) at sim time t
TASK_PRINTER_REQUEST = "{job: string, duration: double, t: double}"
TASK_BATTERY = "HeroEnergy"                                   # inform: the charge does not cover the plan
COLLECT_CUP = "{cup: int, root: string}"                      # goal: take cup `cup` to the bin
DELIVER_PRINTOUT = "{job: *string, root: string}"             # goal: the printout to the workstation
PARK_PRINTOUT = "{root: string}"                              # goal: set the held printout down on the floor


def define_formats(m: Module) -> None:
    """Declare the named formats on module ``m`` (before its handlers refer to them)."""
    for name, text in FORMATS.items():
        m.define_format(name, text)


# -- helpers -----------------------------------------------------------------------------------------
def plain(o: Any) -> Any:
    """``json``'s fallback: numpy numbers as plain numbers, anything else as its text."""
    return o.item() if hasattr(o, "item") else str(o)


def dumps(x: Any) -> str:
    """JSON text (numpy numbers as plain numbers): the files a run writes, and trace details."""
    return json.dumps(x, default=plain)


def xy(p: Any) -> list[float] | None:
    """A point as a :data:`HeroXY` value (None stays None)."""
    return None if p is None else [float(p[0]), float(p[1])]


def drive(root: str | None, *, start: Any = None, kind: str = "grid", wall: str | None = None,
          turn: Any = None, face: Any = None, waypoints: Iterable[Any] = ()) -> dict[str, Any]:
    """A :data:`DRIVE` command's value."""
    wps = [xy(p) for p in waypoints]
    return {"root": root, "start": xy(start), "kind": kind, "wall": wall, "turn": xy(turn), "face": xy(face),
            "n": len(wps), "waypoints": wps}


def goto(key: str, root: str, name: str, to: Any, stand_off: float | None = None, face: Any = None,
         after: str | None = None) -> dict[str, Any]:
    """A ``hero.goto`` goal's value (:data:`HeroGoto`)."""
    return {"key": key, "root": root, "name": name, "to": xy(to),
            "stand_off": None if stand_off is None else float(stand_off), "face": xy(face), "after": after}


def energy(r: dict[str, Any]) -> dict[str, Any]:
    """A :data:`HeroEnergy` value from the battery module's verdict."""
    conflict = [c if isinstance(c, str) else str(c) for c in r["conflict"]]
    return {"suffices": bool(r["suffices"]), "need": float(r["need"]),
            "may_use": None if r["may_use"] is None else float(r["may_use"]), "length": float(r["length"]),
            "charge": None if r["charge"] is None else float(r["charge"]), "nconflict": len(conflict),
            "conflict": conflict}


def task_status(started: bool, stopped: bool, complete: bool, roots: Sequence[dict[str, Any]],
                printer_requested: bool, chosen: Sequence[Any]) -> dict[str, Any]:
    """A :data:`TASK_STATUS_REPLY` value (``chosen``: the nodes the decisions picked)."""
    picked = [int(c) for c in chosen if c is not None]
    return {"started": started, "stopped": stopped, "complete": complete, "printer_requested": printer_requested,
            "nroots": len(roots), "roots": list(roots), "nchosen": len(picked), "chosen": picked}


def encode_image(img: PlanImage) -> dict[str, Any]:
    """The overhead image as the sim's ``hero.sim.image`` reply (raw RGB, row-major)."""
    rows, cols = img.shape
    rgb = np.ascontiguousarray(img.rgb, dtype=np.uint8).reshape(rows, cols, -1)
    return {"t": float(img.time), "x_min": float(img.x_min), "y_max": float(img.y_max),
            "resolution": float(img.resolution), "centre": xy(img.centre), "camera_height": float(img.camera_height),
            "rows": rows, "cols": cols, "channels": int(rgb.shape[2]), "rgb": _array_value(rgb)}


def decode_image(d: dict[str, Any]) -> PlanImage:
    """The :class:`hero.camera.PlanImage` from a ``hero.sim.image`` reply."""
    from ..camera import PlanImage

    rgb = np.array(d["rgb"], dtype=np.uint8).reshape(d["rows"], d["cols"], d["channels"])  # a copy: writable
    return PlanImage(rgb, float(d["x_min"]), float(d["y_max"]), float(d["resolution"]),
                     (float(d["centre"][0]), float(d["centre"][1])), float(d["camera_height"]), float(d["t"]))


def grid_request(ignore: Iterable[Any] = ()) -> dict[str, Any]:
    """A ``hero.vision.grid`` request: the zones (x, y, radius) to leave out of this grid."""
    zones = [[float(v) for v in z] for z in ignore]
    return {"n": len(zones), "ignore": zones}


def encode_grid(g: OccupancyGrid, t: float) -> dict[str, Any]:
    """An occupancy grid seen at ``t`` as the ``hero.vision.grid`` reply."""
    ny, nx = g.occupied.shape
    return {"t": float(t), "x0": float(g.x0), "y0": float(g.y0), "res": float(g.resolution), "ny": ny, "nx": nx,
            "occupied": _array_value(np.asarray(g.occupied, dtype=bool))}


def decode_grid(r: dict[str, Any]) -> OccupancyGrid:
    """The :class:`hero.vision.OccupancyGrid` from a ``hero.vision.grid`` reply."""
    from ..vision import OccupancyGrid

    occ = np.array(r["occupied"], dtype=bool).reshape(r["ny"], r["nx"])  # a copy: writable
    return OccupancyGrid(occ, float(r["x0"]), float(r["y0"]), float(r["res"]))


def _array_value(a: np.ndarray) -> np.ndarray:
    """A NumPy array as the value of an array field (the codec copies it out whole)."""
    return np.ascontiguousarray(a)


# -- the trace ----------------------------------------------------------------------------------------
def trace_event(rec: dict[str, Any]) -> dict[str, Any]:
    """A :data:`HeroTrace` value from a record ``{module, kind, what, why, wall, beat?, t?, data?}``."""
    data = rec.get("data")
    return {"module": str(rec["module"]), "kind": str(rec["kind"]), "what": str(rec["what"]),
            "why": str(rec.get("why", "")), "wall": float(rec["wall"]),
            "t": None if rec.get("t") is None else float(rec["t"]), "beat": rec.get("beat") or None,
            "data": dumps(data) if data else ""}


def record_from_trace(d: dict[str, Any]) -> dict[str, Any]:
    """The record a :data:`HeroTrace` value stands for (as the sim keeps it: no beat, t or data
    keys when it has none)."""
    rec: dict[str, Any] = {"module": d["module"], "kind": d["kind"], "what": d["what"], "why": d["why"],
                           "wall": d["wall"]}
    if d["beat"]:
        rec["beat"] = d["beat"]
    if d["t"] is not None:
        rec["t"] = d["t"]
    if d["data"]:
        rec["data"] = json.loads(d["data"])
    return rec


def encode_records(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A ``hero.sim.records`` reply from the sim's records."""
    out = [{"seq": int(r["seq"]), "t": float(r["t"]), "wall": float(r["wall"]), "module": str(r["module"]),
            "kind": str(r["kind"]), "what": str(r["what"]), "why": str(r.get("why", "")),
            "beat": r.get("beat") or None, "data": dumps(r["data"]) if r.get("data") is not None else ""}
           for r in records]
    return {"n": len(out), "records": out}


def decode_records(reply: dict[str, Any]) -> list[dict[str, Any]]:
    """The records of a ``hero.sim.records`` reply, as the sim keeps them (the keys of
    :func:`record_from_trace`, and ``seq``)."""
    out = []
    for d in reply["records"]:
        rec = record_from_trace(d)
        rec["seq"] = d["seq"]
        out.append(rec)
    return out
