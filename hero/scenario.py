"""The paper's timeline of events, generated variants, and applying an event.

An :class:`Event` happens at simulated time ``t`` (s) or, when it names a
milestone in ``after``, ``t`` seconds after the task layer reports that milestone
to a :class:`Timeline` (the paper's events are tied to what the robot is doing:
the obstacle appears while it leaves the printer, the door closes before it gets
there). Milestones: :data:`MILESTONES`. Kinds and their ``args``:

* ``"add_cup"`` ``{x, y}``; ``"add_distractor"`` ``{x, y}``;
* ``"add_obstacle"`` ``{x, y, size}`` (``height`` optional);
* ``"printer_request"`` ``{job, duration}``: a higher-priority delivery task
  (print, fetch, take the printout to the workstation);
* ``"door"`` ``{open}``: the lab door closes or opens;
* ``"battery"`` ``{fraction}``: the charge drops to ``fraction`` (battery low).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tca.errors import DataError

from .battery import Battery
from .printer import Printer
from .world import PLACES, World

__all__ = ["Event", "Timeline", "paper_events", "random_events", "apply", "PAPER_CUPS", "PAPER_OBSTACLE",
           "MILESTONES"]

PAPER_CUPS: tuple[tuple[float, float], tuple[float, float]] = ((3.0, 1.6), (5.2, 4.2))
"""The two cups of the paper's layout (the first is nearer the start)."""

PAPER_OBSTACLE: tuple[float, float, float] = (7.05, 3.95, 0.4)
"""The obstacle that appears on the way from the printer to the door: x, y, size."""

KINDS = ("add_cup", "add_distractor", "add_obstacle", "printer_request", "door", "battery")

MILESTONES = ("first_cup_dropped", "paper_picked", "docked")
"""What a task layer reports to a :class:`Timeline`: the first cup is in the bin;
the printout has been picked up at the printer; the robot is on the charger."""


@dataclass(frozen=True)
class Event:
    """Something that happens at time ``t``, or ``t`` s after milestone ``after``."""

    t: float
    kind: str
    args: dict[str, Any] = field(default_factory=dict)
    note: str = ""
    after: str | None = None


class Timeline:
    """Releases events when they are due: absolute ones by time, the others ``t`` s
    after their milestone was reported with :meth:`milestone`. Each event once."""

    def __init__(self, events: list[Event]) -> None:
        for e in events:
            if e.after is not None and e.after not in MILESTONES:
                raise DataError(f"scenario: event {e.kind} waits for unknown milestone {e.after!r}")
        self.events = list(events)
        self.reached: dict[str, float] = {}
        self._fired: set[int] = set()

    def milestone(self, name: str, now: float) -> None:
        """The task layer reached milestone ``name`` at time ``now`` (first report counts)."""
        if name not in MILESTONES:
            raise DataError(f"scenario: unknown milestone {name!r} (known: {', '.join(MILESTONES)})")
        self.reached.setdefault(name, float(now))

    def when(self, event: Event) -> float | None:
        """The absolute time ``event`` is due, or None while its milestone is pending."""
        if event.after is None:
            return event.t
        base = self.reached.get(event.after)
        return None if base is None else base + event.t

    def due(self, now: float) -> list[Event]:
        """Events due by ``now`` not released before, in time order."""
        out = []
        for i, e in enumerate(self.events):
            t = self.when(e)
            if i not in self._fired and t is not None and t <= now + 1e-9:
                self._fired.add(i)
                out.append((t, i, e))
        return [e for _, _, e in sorted(out, key=lambda q: (q[0], q[1]))]

    @property
    def pending(self) -> list[Event]:
        """Events not released yet."""
        return [e for i, e in enumerate(self.events) if i not in self._fired]


def paper_events() -> list[Event]:
    """The 1990 paper's scenario, in the order it unfolds."""
    (c1x, c1y), (c2x, c2y) = PAPER_CUPS
    ox, oy, os_ = PAPER_OBSTACLE
    return [
        Event(0.0, "add_cup", {"x": c1x, "y": c1y}, "first cup, nearer the robot"),
        Event(0.0, "add_cup", {"x": c2x, "y": c2y}, "second cup"),
        Event(3.0, "printer_request", {"job": "report", "duration": 30.0},
              "higher priority, while the robot heads for the second cup", "first_cup_dropped"),
        Event(1.0, "add_obstacle", {"x": ox, "y": oy, "size": os_},
              "on the path from the printer to the door, seen by the camera", "paper_picked"),
        Event(3.0, "battery", {"fraction": 0.22}, "battery low: is the charge enough?", "paper_picked"),
        Event(4.0, "door", {"open": False}, "door closed before the robot reaches it", "paper_picked"),
        Event(90.0, "door", {"open": True}, "door reopens while the robot charges", "docked"),
    ]


def _free_spot(rng: np.random.Generator, taken: list[tuple[float, float, float]], r: float,
               area: tuple[float, float, float, float] = (0.8, 0.8, 7.2, 5.2)) -> tuple[float, float]:
    for _ in range(1000):
        x = float(rng.uniform(area[0], area[2]))
        y = float(rng.uniform(area[1], area[3]))
        if all(math.hypot(x - tx, y - ty) >= r + tr for tx, ty, tr in taken):
            taken.append((x, y, r))
            return round(x, 3), round(y, 3)
    raise DataError("scenario: no free spot left for a random object")


def random_events(seed: int) -> list[Event]:
    """A generated variant of the paper's scenario, the same for the same ``seed``.

    Two cups (and maybe a distractor and static obstacles) at free spots from the
    start; then, tied to the same milestones as :func:`paper_events`, a printer
    request, an obstacle on the printer -> door line, maybe a battery drop, the door
    closing and, once the robot is docked, reopening.
    """
    rng = np.random.default_rng(seed)
    taken: list[tuple[float, float, float]] = [
        (*PLACES["start"], 0.6), (*PLACES["dock"], 0.6), (*PLACES["bin_approach"], 0.7),
        (*PLACES["printer_approach"], 0.8), (*PLACES["door_in"], 0.8), (6.5, 5.6, 0.7),
    ]
    events: list[Event] = []
    for k in range(2):
        x, y = _free_spot(rng, taken, 0.55)
        events.append(Event(0.0, "add_cup", {"x": x, "y": y}, f"cup {k + 1}"))
    if rng.random() < 0.5:
        x, y = _free_spot(rng, taken, 0.55)
        events.append(Event(0.0, "add_distractor", {"x": x, "y": y}, "low wide red box"))
    for _ in range(int(rng.integers(0, 3))):
        x, y = _free_spot(rng, taken, 0.7)
        events.append(Event(0.0, "add_obstacle", {"x": x, "y": y, "size": round(float(rng.uniform(0.3, 0.5)), 3)}))
    events.append(Event(round(float(rng.uniform(0.0, 10.0)), 1), "printer_request",
                        {"job": f"job-{seed}", "duration": round(float(rng.uniform(15.0, 45.0)), 1)},
                        "", "first_cup_dropped"))
    (ax, ay), (bx, by) = PLACES["printer_approach"], PLACES["door_in"]
    f = float(rng.uniform(0.45, 0.7))
    side = float(rng.uniform(-0.1, 0.1))
    L = math.hypot(bx - ax, by - ay)
    ox = ax + f * (bx - ax) - side * (by - ay) / L
    oy = ay + f * (by - ay) + side * (bx - ax) / L
    events.append(Event(round(float(rng.uniform(0.5, 1.5)), 1), "add_obstacle",
                        {"x": round(ox, 3), "y": round(oy, 3), "size": round(float(rng.uniform(0.3, 0.45)), 3)},
                        "on the path from the printer to the door", "paper_picked"))
    if rng.random() < 0.7:
        events.append(Event(2.0, "battery", {"fraction": round(float(rng.uniform(0.15, 0.3)), 3)}, "",
                            "paper_picked"))
    events.append(Event(round(float(rng.uniform(2.0, 5.0)), 1), "door", {"open": False}, "", "paper_picked"))
    events.append(Event(round(float(rng.uniform(30.0, 300.0)), 1), "door", {"open": True}, "", "docked"))
    return events


def apply(world: World, event: Event, printer: Printer | None = None,
          battery: Battery | None = None) -> int | None:
    """Make ``event`` happen now (``world.time``); returns the new body's id for ``add_*``
    events. A printer request needs ``printer``, a battery event ``battery``."""
    a = event.args
    try:
        if event.kind == "add_cup":
            return world.add_cup(float(a["x"]), float(a["y"]))
        if event.kind == "add_distractor":
            return world.add_distractor(float(a["x"]), float(a["y"]))
        if event.kind == "add_obstacle":
            return world.add_obstacle(float(a["x"]), float(a["y"]), float(a.get("size", 0.4)),
                                      a.get("height"))
        if event.kind == "door":
            world.set_door(bool(a["open"]))
            return None
        if event.kind == "printer_request":
            if printer is None:
                raise DataError(f"scenario: event {event.kind} at t={event.t} needs a printer")
            printer.submit(str(a.get("job", "job")), float(a.get("duration", 30.0)))
            return None
        if event.kind == "battery":
            if battery is None:
                raise DataError(f"scenario: event {event.kind} at t={event.t} needs a battery")
            battery.set_fraction(float(a["fraction"]))
            return None
    except KeyError as e:
        raise DataError(f"scenario: event {event.kind} at t={event.t} lacks argument {e}") from None
    raise DataError(f"scenario: unknown event kind {event.kind!r} (known: {', '.join(KINDS)})")
