"""Small modules the demo starts as their own processes: `python -m tca.tools.demo_modules NAME`."""
from __future__ import annotations

import math
import sys
import time

from tca.sdk import Module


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


def robot() -> None:
    """Executes commands: moves and grasps take a little while."""
    m = Module("robot")

    @m.handler("move", cls="command", format="{x: double, y: double}")
    def move(p, ctx):
        t_end = time.monotonic() + 0.15
        while time.monotonic() < t_end and not ctx.killed.is_set():
            time.sleep(0.01)
        m.bb.set("demo.robot.x", p["x"])
        m.bb.set("demo.robot.y", p["y"])

    @m.handler("grasp", cls="command", format="string")
    def grasp(what):
        time.sleep(0.1)
        m.bb.set("demo.holding", what)

    m.run()


def planner() -> None:
    """Expands goals into sub-goals and commands (the planning runs ahead of execution)."""
    m = Module("planner")
    spots = {"cup1": (2.0, 1.0), "cup2": (3.5, -1.0)}

    @m.handler("collect_cups", cls="goal")
    def collect_cups(_):
        for cup in spots:
            m.expand_goal("fetch", cup)

    @m.handler("fetch", cls="goal", format="string")
    def fetch(cup):
        x, y = spots[cup]
        m.execute_command("move", {"x": x, "y": y})
        m.execute_command("grasp", cup)
        m.execute_command("move", {"x": 0.0, "y": 0.0})

    m.run()


if __name__ == "__main__":
    {"ranger": ranger, "battery": battery, "robot": robot, "planner": planner}[sys.argv[1]]()
    sys.exit(0)
