"""`tca bench tree`: the task layer's throughput and the latency it adds.

Two trees of about 1,000 nodes each, in one run:
- goals_per_s: a root goal expands 10 sub-goals, each expands 99 leaf goals; goal nodes
  created, expanded and achieved per second (wall time from posting the root to its end)
- commands_per_s: a root goal expands 10 sub-goals, each expands 99 commands (the TCA
  default: siblings achieve in sequence, planning runs ahead); commands achieved per
  second over the root's achievement interval
- dispatch_overhead_p50_us: per command in that sequential chain, the time beyond a
  plain routed query to the same handler module (median of per-command gaps minus the
  routed query's p50)
"""
from __future__ import annotations

import statistics
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from tca.sdk import Module
from tca.tools import procs

__all__ = ["run"]


def run(subgoals: int = 10, commands: int = 99, rounds: int = 3) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="tca-bench-tree-"))
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp / "bench.db", log=tmp / "central.log")
    try:
        worker = Module("bench-worker", connect=address, capacity=4)
        stamps: list[float] = []

        @worker.handler("bench.root", cls="goal", format="int")
        def root(n):
            for i in range(n):
                worker.expand_goal("bench.sub", i)

        @worker.handler("bench.sub", cls="goal", format="int")
        def sub(i):
            for _ in range(commands):
                worker.execute_command("bench.cmd")

        @worker.handler("bench.groot", cls="goal", format="int")
        def groot(n):
            for i in range(n):
                worker.expand_goal("bench.gsub", i)

        @worker.handler("bench.gsub", cls="goal", format="int")
        def gsub(i):
            for _ in range(commands):
                worker.expand_goal("bench.leaf")

        @worker.handler("bench.leaf", cls="goal", inline=True)
        def leaf(_):
            return None

        @worker.handler("bench.cmd", cls="command", inline=True)
        def cmd(_):
            stamps.append(time.perf_counter())

        @worker.handler("bench.q", inline=True)
        def q(_):
            return None

        worker.connect()
        results = []
        with Module("bench-user", connect=address, timeout=120) as user:
            for _ in range(300):
                user.query("bench.q")
            lat = []
            for _ in range(1000):
                t = time.perf_counter()
                user.query("bench.q")
                lat.append(time.perf_counter() - t)
            q_p50 = statistics.median(lat)
            for _round in range(rounds):
                stamps.clear()
                t0 = time.perf_counter()
                nid = user.expand_goal("bench.root", subgoals)
                doc = user.wait(nid, timeout=600)
                wall = time.perf_counter() - t0
                tree = user.tree(nid)[0]
                n_nodes = tree.count()
                pl, ach = doc["intervals"]["planning"], doc["intervals"]["achievement"]
                gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
                t0 = time.perf_counter()
                gid = user.expand_goal("bench.groot", subgoals)
                user.wait(gid, timeout=600)
                gwall = time.perf_counter() - t0
                g_nodes = user.tree(gid)[0].count()
                results.append({"wall": wall, "nodes": n_nodes, "planning_s": pl[1] - pl[0],
                                "achievement_s": ach[1] - ach[0], "gap_p50": statistics.median(gaps),
                                "goal_wall": gwall, "goal_nodes": g_nodes})
        worker.close()
        cmds = subgoals * commands
        best = sorted(results, key=lambda r: r["wall"])[len(results) // 2]
        return {
            "nodes": best["nodes"],
            "commands": cmds,
            "goal_tree_nodes": best["goal_nodes"],
            "goals_per_s": round(best["goal_nodes"] / best["goal_wall"], 1),
            "commands_per_s": round(cmds / best["achievement_s"], 1),
            "tree_wall_s": round(best["wall"], 3),
            "command_gap_p50_us": round(best["gap_p50"] * 1e6, 1),
            "routed_query_p50_us": round(q_p50 * 1e6, 1),
            "dispatch_overhead_p50_us": round((best["gap_p50"] - q_p50) * 1e6, 1),
            "rounds": rounds,
        }
    finally:
        procs.stop(central)
        procs.close_probes()
        shutil.rmtree(tmp, ignore_errors=True)

