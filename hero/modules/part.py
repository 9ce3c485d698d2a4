"""The base of the robot's software modules (:class:`Part`: a tca Module, a :class:`Tracer`
and little helpers), and the few facts of the lab that several modules share."""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

from tca.errors import TcaError
from tca.formats import Arrays
from tca.host import Part as HostedPart
from tca.sdk import Module

from .wire import define_formats, trace_event

__all__ = ["log", "RESERVE", "STALE", "in_lab", "Tracer", "Part"]

log = logging.getLogger("tca.hero")

RESERVE = 0.1           # fraction of the charge a plan may never use
STALE = 0.35            # m: a leg that starts farther than this from the robot is stale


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
            self.m.inform("hero.trace", trace_event(rec))
        except TcaError as e:
            log.warning("trace lost: %s (%s)", what, e)


class Part(HostedPart):
    """A robot-software module, hosted by :func:`tca.host.host`: its Module, a tracer,
    shared little helpers. Subclasses declare their handlers in :meth:`setup`."""

    name = "hero.part"
    capacity = 2
    timeout = 20.0

    def __init__(self) -> None:
        self.lock = threading.RLock()

    def install(self, module: Module) -> None:
        """The Hero formats, the tracer, then :meth:`setup` on ``module`` (before it connects)."""
        self.m = module
        define_formats(module)
        self.trace = Tracer(module)
        self.setup()

    def setup(self) -> None:
        """Declare the handlers (subclasses)."""

    def start(self) -> None:
        """Runs once the module is connected (subclasses)."""

    def ask(self, name: str, data: Any = None, timeout: float | None = None, arrays: Arrays = "list") -> Any:
        """A query: ``data`` in the message's format (None for a message without data), the reply
        decoded (``arrays="numpy"``: its arrays of numbers as read-only NumPy arrays)."""
        return self.m.query(name, data, timeout=timeout, arrays=arrays)

    def state(self) -> dict[str, Any]:
        """The robot's odometry, gripper and battery (the sim's ``hero.sim.state``)."""
        return self.ask("hero.sim.state")

    def fact(self, key: str, default: Any = None) -> Any:
        """The blackboard's value of ``key`` (``default`` if it has none or cannot be read)."""
        try:
            return self.m.bb.get(key).value
        except (KeyError, TcaError):
            return default
