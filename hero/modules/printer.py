"""Module ``hero.printer``: the printer's status (fact ``hero.printer.status``) and fetching
a printout: the robot waits by the tray while a polling monitor watches for 'printing
finished' (``hero.fetch_printout``). The printer itself is :mod:`hero.printer`."""
from __future__ import annotations

from typing import Any

from tca.errors import TcaError

from .part import Part, log
from . import wire as w

__all__ = ["PrinterModule"]


class PrinterModule(Part):
    """``hero.printer``: the printer's status, and waiting for a printout with a polling monitor."""

    name = "hero.printer"

    def setup(self) -> None:
        self.last: str | None = None
        m = self.m
        m.handler("hero.printer.status", format=w.PRINTER_STATUS, reply_format=w.PRINTER_STATUS_REPLY)(
            lambda _: self.status())
        m.handler("hero.printer.finished", reply_format=w.PRINTER_FINISHED_REPLY)(
            lambda _: self.status()["status"] == "done")
        m.handler("hero.fetch_printout", cls="goal", format=w.FETCH_PRINTOUT)(self.fetch)
        m.handler("hero.printer.ready", cls="inform", format=w.PRINTER_READY)(self.ready)

    def status(self) -> dict[str, Any]:
        s = self.ask("hero.sim.printer")
        if s["status"] != self.last:
            self.last = s["status"]
            self.m.bb.set("hero.printer.status", s["status"])
        return s

    def fetch(self, d: dict[str, Any]) -> None:
        """At the printer: wait (dwell) while a polling monitor watches for 'printing finished'."""
        from ..world import PLACES

        seen = self.status()
        dwell = self.m.execute_command("hero.dwell", {"max_s": 900.0, "root": d["root"]})
        tx, ty = PLACES["printer_tray"]
        self.m.expand_goal("hero.pick", {"what": "printout", "cup": None, "x": float(tx), "y": float(ty),
                                         "root": d["root"]})
        self.m.interval_monitor("hero.printer.finished",
                                ("inform", "hero.printer.ready", {"dwell": dwell}),
                                period=0.02, max_fires=1)
        self.trace("monitor", f"watching the printer (status {seen['status']})",
                   "an interval monitor polls 'printing finished'; the robot waits by the tray",
                   beat="printer_monitored", t=seen["t"])

    def ready(self, d: dict[str, Any]) -> None:
        self.trace("monitor", "printing finished: the printout is on the tray", "the polling monitor fired")
        try:
            self.m.kill(d["dwell"])
        except TcaError as e:
            log.info("dwell already over: %s", e)
