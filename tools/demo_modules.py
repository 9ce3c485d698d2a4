"""Small modules the demo starts as their own processes: `python -m tools.demo_modules NAME`."""
from __future__ import annotations

import math
import sys
import time

from modules.sdk import Module


def ranger() -> None:
    m = Module("ranger")
    m.define_format("Point", "{x: double, y: double}")

    @m.handler("range", format="Point", reply_format="double")
    def range_to(p):
        return math.hypot(p["x"], p["y"])

    @m.subscribe("tick", format="int")
    def tick(n):
        m.bb.set("demo.ranger.ticks", n)

    m.run()


def battery() -> None:
    m = Module("battery")
    level = [0.95]

    @m.handler("battery.level", reply_format="double")
    def get_level(_):
        return level[0]

    @m.handler("battery.drain", cls="inform", format="double")
    def drain(amount):
        level[0] = max(0.0, level[0] - amount)
        m.bb.set("hero.battery", round(level[0], 4))

    @m.subscribe("tick", format="int")
    def tick(n):
        pass

    m.connect()
    m.bb.set("hero.battery", level[0])
    m.run()


if __name__ == "__main__":
    {"ranger": ranger, "battery": battery}[sys.argv[1]]()
    sys.exit(0)
