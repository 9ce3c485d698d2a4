"""Hosting Hero modules in a process: which module each name on the command line is
(:data:`MODULES`, plus ``sim``), and :func:`main`, the ``python -m tca.hero.modules`` entry
(the SDK's :func:`tca.host.host` hosts them: each is connected, then installed, in order)."""
from __future__ import annotations

import argparse
import logging

from tca.host import Part as HostedPart
from tca.host import host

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
    parts: list[HostedPart] = [Sim(args.scenario, args.seed) if n == "sim" else MODULES[n]() for n in args.names]
    return host(parts, args.connect, retry_for=20.0)
