"""Hosting Hero modules in a process: which module each name on the command line is
(:data:`MODULES`, plus ``sim``), and :func:`main`, the ``python -m tca.hero.modules`` entry."""
from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Any

from .battery import BatteryModule
from .door import Door
from .manipulation import Manipulation
from .navigation import Navigation
from .part import Part
from .printer import PrinterModule
from .sim import Sim
from .task import Task
from .vision import Vision

__all__ = ["MODULES", "main"]

MODULES: dict[str, type[Part]] = {"vision": Vision, "navigation": Navigation, "door": Door,
                                  "manipulation": Manipulation, "printer": PrinterModule, "battery": BatteryModule,
                                  "task": Task}


def main(argv: list[str] | None = None) -> int:
    """``python -m tca.hero.modules NAME... [--scenario S --seed N]``: host those modules here."""
    p = argparse.ArgumentParser(prog="python -m tca.hero.modules", description=main.__doc__)
    p.add_argument("names", nargs="+", choices=["sim", *MODULES])
    p.add_argument("--scenario", default="paper", choices=["paper", "random"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--connect", default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    hosted: list[Any] = []
    for n in args.names:
        part = Sim(args.scenario, args.seed, args.connect) if n == "sim" else MODULES[n](args.connect)
        part.m.connect(retry_for=20.0)
        hosted.append(part)
    for part in hosted:
        part.start()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    for part in reversed(hosted):
        try:
            part.m.close()
        except Exception:
            pass
    return 0
