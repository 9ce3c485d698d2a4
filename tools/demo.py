"""`make demo`: the whole system as far as it goes, on embedded defaults.

A local central (on a free loopback port) with its SQLite file in .tca/demo.db, a few
modules in their own processes talking through it, the blackboard refusing and
explaining an inconsistent write, the CLI reading the board and the log, central killed
and restarted under the modules, a locked-down central refusing what its policy does not
allow, a task tree, a C battery and a C++ range sensor, a rover walk and the Hero scenario.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from tca.blackboard import Inconsistent
from tca.sdk import Module
from tca.tools import procs

REPO = procs.REPO


def say(title: str) -> None:
    print(f"\n=== {title} ===", flush=True)


def tca(address: str, *args: str) -> None:
    cmd = ["tca", *args]
    print("$ " + " ".join(a if " " not in a else repr(a) for a in cmd), flush=True)
    env = dict(os.environ, TCA_CENTRAL=address, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], env=env, cwd=str(REPO), text=True,
                       capture_output=True)
    sys.stdout.write(r.stdout)
    sys.stdout.write(r.stderr)
    print(f"(exit {r.returncode})", flush=True)


def main() -> int:
    out = REPO / ".tca"
    out.mkdir(exist_ok=True)
    db = out / "demo.db"
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    started: list[subprocess.Popen] = []
    try:
        say(f"central: a zenoh router on {address}, blackboard and message log in {db.relative_to(REPO)}")
        started.append(procs.start_central(port, db, log=out / "central.log"))
        for name in ("ranger", "battery", "robot", "planner"):
            started.append(procs.start_python(["-m", "tca.tools.demo_modules", name], address=address,
                                              log=out / f"{name}.log"))
        procs.wait_for(lambda: all(procs.central_has(address, n) for n in ("range", "battery.level", "move", "fetch")),
                       30, "the demo modules to register")
        print("modules ranger, battery, robot and planner joined (separate processes)")

        with Module("operator", connect=address) as m:
            say("communication layer: query, inform, broadcast, all routed through central")
            d = m.query("range", {"x": 3.0, "y": 4.0})
            print(f"operator -> central -> ranger: range to (3, 4) = {d}")
            print(f"operator -> central -> battery: battery.level = {m.query('battery.level')}")
            m.inform("battery.drain", 0.2)
            print("operator informs battery.drain 0.2 (one-way)")
            m.define("tick", cls="broadcast", format="int")
            m.broadcast("tick", 1)
            print("operator broadcasts tick 1 to every subscriber")
            try:
                m.query("grasp", None)
            except Exception as e:
                print(f"an unknown message is a typed error: {type(e).__name__}: {e}")
            procs.wait_for(lambda: m.bb.get("hero.battery").value < 0.9, 5, "the drain to land")
            st = m.modules()["stats"]
            if st.get("backend") == "native":
                print(f"central's native session routed {st['fast']} of these {st['received']} messages in its "
                      "fast lane (Rust); the rest went through its Python rules")
            else:
                print("central runs on zenoh-python (router/_native is not built): every message through Python")

            say("blackboard: facts and constraints, consistency-checked at the hub")
            m.bb.set("rover.speed", 0.3)
            print("set rover.speed = 0.3")
            cid = m.bb.constrain("rover.speed <= 0.5", id="speed_limit")
            print(f"constrain rover.speed <= 0.5 (id {cid})")
            m.bb.constrain("0 <= hero.battery <= 1", id="battery_range")
            m.bb.constrain("end(goto_cup) + 5 <= start(goto_printer)", id="cup_before_printer")
            m.bb.constrain("start(goto_printer) - end(goto_cup) in [5, 60]", id="printer_window")
            print("constrain 0 <= hero.battery <= 1; end(goto_cup) + 5 <= start(goto_printer); "
                  "start(goto_printer) - end(goto_cup) in [5, 60]")
            try:
                m.bb.set("rover.speed", 0.9)
            except Inconsistent as e:
                print(f"set rover.speed = 0.9 -> REFUSED: {e}")
                for c in e.conflict:
                    print(f"   in the conflict: {c}")
            m.bb.constrain("rover.speed + rover.turn_rate <= 0.8", id="motion_budget")
            print(f"bounds of the free variable rover.turn_rate: {m.bb.bounds('rover.turn_rate')}")

        say("the CLI reads the board")
        tca(address, "bb", "get", "hero.battery")
        tca(address, "bb", "query", "rover.**")
        tca(address, "bb", "constraints")
        tca(address, "bb", "bounds", "start(goto_printer)")
        tca(address, "bb", "set", "rover.speed", "0.7")
        tca(address, "modules")

        say("the system from the shell: describe, call, echo, record to MCAP, replay")
        from tca.tools.demo_shell import shell

        shell(address, out)

        from tca.tools.demo_reliability import access, restart_central

        say("reliability: central killed with SIGKILL and restarted; the modules come back by themselves")
        started[0] = restart_central(address, port, db, out / "central.log", started[0])
        say("access: a second central, locked down by tca.example.toml")
        access(out)

        say("task layer: a goal expands into sub-goals and commands; planning runs ahead of execution")
        tca(address, "goal", "collect_cups", "--label", "cups", "--wait", "30")
        tca(address, "tree", "cups")
        tca(address, "explain", "cups", "--history")
        tca(address, "bb", "query", "demo.**")

        say("task-tree lifecycle: the same goal with the same labels again; ended trees pruned")
        tca(address, "goal", "collect_cups", "--label", "cups", "--wait", "30")
        tca(address, "tree", "prune", "--keep", "1", "--dry-run")
        tca(address, "tree", "prune", "--keep", "1")

        say("a whole system from one file: tca up starts central and its modules in order, restarts, tca down")
        from tca.tools.demo_up import up_down

        up_down(out / "up")
        print("the testbeds start the same way: rover/system.toml, hero/system.toml (try `tca up rover/system.toml`)")

        say("modules in C and C++: the C API over the Rust crate, examples built with CMake as a user would")
        from tca.tools.demo_native import native_modules

        native_modules(out / "native")

        say("rover: a short walk through central (rover.sim, rover.mapper, rover.planner as processes)")
        from tca.rover.tca_run import demo as rover_demo

        from tca.tools.view.report import snapshot_view

        rover_demo(address, out / "rover", snapshot=snapshot_view)

        say("Hero 2000: the 1990 paper's scenario through central (task trees, decisions, monitors, blackboard)")
        from tca.hero.tca_run import run_on_tca as hero_run

        hero_out = out / "hero"
        hm = hero_run("paper", out=hero_out, progress=True, snapshot=snapshot_view)  # its own central: a clean board
        print(f"hero: {hm['cups_delivered']}/{hm['cups_total']} cups delivered, printout delivered: "
              f"{hm['printout_delivered']}, {hm['collisions']} collisions, battery min {hm['battery_min']:.0%}")
        print("hero beats: " + ", ".join(hm["beats"]))
        print(f"hero outputs: {hero_out.relative_to(REPO)}/trace.jsonl, tree.json, paths.png, metrics.json")
        time.sleep(0.4)  # the log is written in batches every 0.2 s
        say("the message log (tca log, read from the SQLite file)")
        tca(address, "log", "--db", str(db), "--limit", "12")
        say("done")
        print(f"central's output: {(out / 'central.log').relative_to(REPO)}; the database: {db.relative_to(REPO)}")
        print(f"try: .venv/bin/tca bb query '**' --db {db.relative_to(REPO)}")
        return 0
    finally:
        for p in reversed(started):
            procs.stop(p)
        procs.close_probes()


if __name__ == "__main__":
    sys.exit(main())
