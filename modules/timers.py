"""Timers and rates for modules, as a ROS 2 user expects them.

    from tca import Module, Rate

    with Module("heartbeat") as m:
        t = m.every(0.5, lambda: m.broadcast("beat"))   # 2 Hz on a thread of the module
        ...
        t.cancel()

    rate = Rate(10)                                      # a loop at 10 Hz (like rospy.Rate)
    while running:
        step()
        rate.sleep()

Both keep to a fixed schedule (``start + k * period``), so lateness does not add up
(no drift), and neither bursts to catch up: ticks that could not run on time are
skipped and counted (``missed``).
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

__all__ = ["Timer", "Rate"]

log = logging.getLogger("tca.module")


def _check_period(period_s: float) -> float:
    try:
        p = float(period_s)
    except (TypeError, ValueError):
        raise ValueError(f"a period is a number of seconds, not {period_s!r}") from None
    if not p > 0 or p != p or p == float("inf"):
        raise ValueError(f"a period must be a positive, finite number of seconds, not {period_s!r}")
    return p


class Timer:
    """Calls ``fn()`` every ``period_s`` seconds on a thread of its own (daemon, named
    ``name``), until :meth:`cancel` (or the owning module's ``close()``). The first call
    is one period after the start.

    The schedule is fixed (tick k at ``start + k * period``): a late tick does not push
    the later ones back. When ``fn`` (or the machine) overruns one or more ticks, those
    are skipped, not run in a burst, and counted in :attr:`missed`. An exception from
    ``fn`` is logged (logger ``tca.module``) and the timer goes on. Use
    :meth:`modules.Module.every` rather than building one directly."""

    def __init__(self, period_s: float, fn: Callable[[], object], *, name: str = "tca-timer",
                 on_end: Callable[["Timer"], None] | None = None) -> None:
        self.period = _check_period(period_s)
        self.name = name
        self.ticks = 0       # calls of fn so far
        self.missed = 0      # ticks skipped because the previous one ran late
        self.errors = 0      # calls of fn that raised
        self._fn = fn
        self._on_end = on_end
        self._cancelled = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def cancel(self, wait: float | None = 1.0) -> None:
        """Stop the timer: no tick starts after this. Waits up to ``wait`` seconds for a
        tick running now to end (not when called from the tick itself). Safe to call twice."""
        self._cancelled.set()
        if wait and self._thread is not threading.current_thread() and self._thread.is_alive():
            self._thread.join(wait)

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        period = self.period
        nxt = time.monotonic() + period
        try:
            while not self._cancelled.wait(max(0.0, nxt - time.monotonic())):
                try:
                    self._fn()
                except Exception:
                    self.errors += 1
                    log.exception("timer %s failed; it goes on", self.name)
                self.ticks += 1
                nxt += period
                now = time.monotonic()
                if now >= nxt:  # overran: skip to the next tick still ahead
                    behind = int((now - nxt) // period) + 1
                    self.missed += behind
                    nxt += behind * period
        finally:
            if self._on_end is not None:
                self._on_end(self)

    def __repr__(self) -> str:
        state = "cancelled" if self.cancelled else "running"
        return f"<Timer {self.name} every {self.period:g} s, {state}, {self.ticks} ticks, {self.missed} missed>"


class Rate:
    """Keeps a loop at ``hz`` iterations a second: call :meth:`sleep` once per iteration
    (like ``rospy.Rate`` / ``rclpy`` ``Rate``). Runs on the calling thread.

    Sleeps until the next tick of a fixed schedule, so the loop's own work does not
    slow it down. An iteration that took longer than a period does not make the next
    ones short: the schedule moves on from now, and the skipped ticks are counted in
    :attr:`missed`."""

    def __init__(self, hz: float) -> None:
        try:
            h = float(hz)
        except (TypeError, ValueError):
            raise ValueError(f"a rate is a number of Hz, not {hz!r}") from None
        self.hz = h
        self.period = _check_period(1.0 / h if h > 0 else 0.0)
        self.missed = 0
        self._next = time.monotonic() + self.period

    def reset(self) -> None:
        """Start the schedule again from now (after a pause in the loop)."""
        self._next = time.monotonic() + self.period

    def remaining(self) -> float:
        """Seconds until the next tick (negative when late)."""
        return self._next - time.monotonic()

    def sleep(self) -> None:
        """Sleep until the next tick (at once if late). Ctrl-C raises KeyboardInterrupt."""
        now = time.monotonic()
        if now < self._next:
            time.sleep(self._next - now)
            self._next += self.period
            return
        behind = int((now - self._next) // self.period)
        self.missed += behind
        self._next += (behind + 1) * self.period

    def __repr__(self) -> str:
        return f"<Rate {self.hz:g} Hz, {self.missed} missed>"
