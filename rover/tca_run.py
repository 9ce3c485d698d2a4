"""A rover run through tca central: the rover's modules as processes, one traverse goal.

``run_on_tca("rocky", seed=1, distance=5, testbed="walker", out="out/rover", progress=True)``
starts central on a free loopback port (unless ``connect`` names one), starts
``rover.sim``, ``rover.mapper`` and ``rover.planner`` as separate processes
(``python -m tca.rover.modules NAME``) as ``rover/system.toml`` says, through the testbed
runner of :mod:`tca.router.testbed` (the supervisor behind `tca up`; a module is ready once it
handles its last message), posts ``rover.traverse`` to (x0 + distance, 0) and waits for it.
It writes what :func:`rover.run.run` writes (metrics.json, map.png, report.md, with
:func:`rover.run.write_outputs`) plus ``tree.json``, the task tree, and keeps central's
database and the modules' logs in ``DIR/logs``. ``snapshot`` (the CLI hands in the
viewer's, ``tca.tools.view.report.snapshot_view``) adds ``view.png``.
"""
from __future__ import annotations

import os
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from tca.errors import TaskFailed, TcaError
from tca.router.system import SystemSpec
from tca.router.testbed import NotStarted, Snapshot, Testbed, fresh_logs, testbed_spec, write_json
from tca.sdk import Module
from tca.rover.modules import apply_window
from tca.rover.modules.wire import recoveries_of
from tca.rover.run import terrain_for, write_outputs
from tca.rover.terrain import KINDS
from tca.task_api import TreeNode

__all__ = ["run_on_tca", "planning_overlap", "demo", "system_spec", "SYSTEM"]

NAMES = ("sim", "mapper", "planner")
SYSTEM = Path(__file__).with_name("system.toml")
"""The rover's system file: which processes a run starts, with which arguments."""


def planning_overlap(tree: TreeNode) -> dict[str, float]:
    """How much step planning ran while the body moved: seconds of overlap between the
    handling intervals of ``rover.step`` goals (their handlers choosing leg and footfall)
    and the achievement intervals of ``rover.move_body`` commands; and how many steps
    started planning before the previous step was achieved."""
    nodes = list(tree.walk())
    plans = [n["intervals"]["handling"] for n in nodes if n["name"] == "rover.step"]
    moves = [n["intervals"]["achievement"] for n in nodes if n["name"] == "rover.move_body"]
    total = 0.0
    for a0, a1 in plans:
        for b0, b1 in moves:
            if None not in (a0, a1, b0, b1):
                total += max(0.0, min(a1, b1) - max(a0, b0))
    steps = sorted((n for n in tree.children if n.name == "rover.step"), key=lambda n: n.id)
    ahead = sum(1 for p, n in zip(steps, steps[1:], strict=False) if n["intervals"]["planning"][0] is not None
                and p["intervals"]["achievement"][1] is not None
                and n["intervals"]["planning"][0] < p["intervals"]["achievement"][1])
    return {"plan_overlap_s": round(total, 3), "steps_planned_ahead": ahead}


def system_spec(terrain: str, seed: int, distance: float, testbed: str, logs: Path,
                connect: str | None = None) -> SystemSpec:
    """The rover's system (:data:`SYSTEM`, ``rover/system.toml``) for one run: its variables
    set, logs and central's database in ``logs``, central on a free port (or ``connect``);
    without the mapper on the single-leg testbed."""
    return testbed_spec(SYSTEM, {"terrain": terrain, "seed": str(seed), "distance": str(distance),
                                 "testbed": testbed}, logs, connect,
                        without=("mapper",) if testbed != "walker" else ())


def _follow(m: Module, root: int, x0: float, distance: float, progress: bool, label: str) -> dict[str, Any]:
    """Wait for the traverse, drawing a progress bar from the ``rover.body.pose`` fact."""
    done: dict[str, Any] = {}

    def waiter() -> None:
        try:
            done["doc"] = m.wait(root, timeout=24 * 3600.0)
        except TaskFailed as e:
            done["error"] = e
        except Exception as e:  # central gone, say: reported by the caller
            done["error"] = e

    th = threading.Thread(target=waiter, name="traverse-wait", daemon=True)
    th.start()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=round(distance, 2), unit="m", desc=label, file=sys.stderr,
                   bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} m [{elapsed}<{remaining}]")
    while th.is_alive():
        th.join(0.25)
        if bar is not None:
            try:
                here = m.bb.get("rover.body.pose").value[0] - x0
            except Exception:
                continue
            here = min(max(round(here, 2), 0.0), bar.total)  # never past the total (tqdm would clamp and warn)
            if here > bar.n:
                bar.n = here
                bar.refresh()
    if bar is not None:
        bar.close()
    return done


def _ended(state: str, sim: dict[str, Any], plan: dict[str, Any], err: Exception | None) -> str:
    if state == "achieved":
        return "distance reached"
    if sim.get("falls"):
        return "fall"
    if sim.get("halted"):
        return f"halted ({sim['halted']})"
    return plan.get("ended") or (str(err) if err else state)


def run_on_tca(terrain: str = "flat", seed: int = 0, distance: float = 5.0, testbed: str = "walker",
               out: str | Path = "out/rover", progress: bool = True, connect: str | None = None, *,
               setup: Callable[[Module], None] | None = None, snapshot: Snapshot | None = None) -> dict[str, Any]:
    """Walk through central and write the run's outputs to ``out``; returns the metrics.

    ``setup(module)`` is called once the rover's modules are ready, before the goal is
    posted (tests use it to put an obstacle under a swing). ``snapshot(address, path, db=...)``
    (:data:`tca.router.testbed.Snapshot`) takes the viewer's picture at the end.
    """
    if terrain not in KINDS:
        raise ValueError(f"unknown terrain {terrain!r}; expected one of {KINDS}")
    if testbed not in ("walker", "single-leg"):
        raise ValueError(f"unknown testbed {testbed!r}; expected 'walker' or 'single-leg'")
    t_start = time.perf_counter()
    out = Path(out)
    logs = fresh_logs(out, clear=False) if connect is None else (out / "logs")
    logs.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex[:12]
    with Testbed(system_spec(terrain, seed, distance, testbed, logs, connect), out,
                 client=f"rover.run-{os.getpid()}", snapshot=snapshot) as tb:
        try:
            m = tb.start(stall=90.0, timeout=90.0)
        except NotStarted as e:
            raise RuntimeError(f"rover: {e}") from None
        if setup is not None:
            setup(m)
        x0 = float(m.query("rover.summary")["x0"])
        t_goal = time.perf_counter()
        root = m.expand_goal("rover.traverse", {"x": x0 + distance, "y": 0.0}, label=f"traverse_{token}")
        done = _follow(m, root, x0, distance, progress, f"{terrain} seed {seed} via tca")
        wall = time.perf_counter() - t_goal
        tree = m.tree(root)[0]
        view_png = tb.snapshot_view()  # the viewer, as a person watching the run would have seen it at the end
        try:
            sim = m.query("rover.summary")
            sim.update(sim.pop("rig") or {})  # the single-leg rig's own figures, beside the rest
            plan = m.query("rover.plan_summary")
            plan["recoveries"] = recoveries_of(plan)
            mapper = m.query("rover.map_summary") if testbed == "walker" else {}
            emap = apply_window(None, m.query("rover.map_since", 0, arrays="numpy"))
        except TcaError as e:  # a module died: the tree says which node it took down
            write_json(out / "tree.json", tree.to_dict())
            raise RuntimeError(f"the rover's modules did not answer after the traverse ({e}); "
                               f"see {out / 'tree.json'} and the logs in {logs}") from e
    write_json(out / "tree.json", tree.to_dict())
    dist = float(sim["distance_m"])
    ter = terrain_for(terrain, seed, distance)
    metrics: dict[str, Any] = {
        "testbed": testbed, "terrain": terrain, "seed": int(seed), "distance_goal_m": float(distance),
        "distance_m": dist, "steps": sim["steps"], "falls": sim["falls"], "collisions": sim["collisions"],
        "guarded_stops": sim["guarded_stops"],
        "ended": _ended(tree.state, sim, plan, done.get("error")),
        "map_rmse_m": round(emap.rmse_against(ter), 5),
        "ms_per_scan": sim["ms_per_scan"], "ms_per_map": mapper.get("ms_per_map", sim.get("ms_per_map", 0.0)),
        "ms_per_plan": plan["ms_per_plan"] if testbed == "walker" else sim.get("ms_per_plan", 0.0),
        "scans": sim["scans"], "sim_steps": sim["sim_steps"], "sim_s": sim["sim_s"],
        "wall_s": round(wall, 3), "wall_s_per_m": round(wall / dist, 3) if dist > 0.05 else None,
        "max_tilt_deg": sim["max_tilt_deg"], "final_pose": sim["final_pose"],
        "via": "tca central", "startup_s": round(t_goal - t_start, 3), "task_nodes": tree.count(),
        "recoveries": plan.get("recoveries", {}), "constraint_refusals": plan.get("refusals", 0),
        **planning_overlap(tree),
    }
    write_outputs(out, metrics, emap, [tuple(f) for f in sim["footfalls"]], [tuple(p) for p in sim["path_xy"]],
                  f"{'Walker' if testbed == 'walker' else 'Single-leg rig'} run through tca central")
    where = "`logs/central.db` (`tca log --db logs/central.db`)" if connect is None else f"central's at {connect}"
    with (out / "report.md").open("a") as f:
        f.write("\nThe run went through tca central: `rover.sim`, `rover.mapper` and `rover.planner` ran as "
                "separate processes; `tree.json` is the task tree (traverse -> step goals -> commands); the "
                f"message log is in {where}; `logs/` holds the modules' output.\n")
        if view_png is not None:
            f.write("\nThe run in the viewer (`tca view`) at its end:\n\n![tca view](view.png)\n")
    return metrics


def demo(address: str | None, out: str | Path, distance: float = 1.0, terrain: str = "rocky",
         snapshot: Snapshot | None = None) -> dict[str, Any]:
    """A short run for `make demo`: prints a few figures and where the report is."""
    m = run_on_tca(terrain, 0, distance, "walker", out, progress=False, connect=address, snapshot=snapshot)
    print(f"rover: {m['distance_m']} m on {terrain} in {m['steps']} steps, {m['falls']} falls, "
          f"{m['guarded_stops']} guarded stops, map RMSE {m['map_rmse_m']} m, {m['wall_s']} s "
          f"({m['task_nodes']} task nodes, {m['steps_planned_ahead']} steps planned ahead)")
    print(f"rover report: {Path(out) / 'report.md'} (map {Path(out) / 'map.png'}, tree {Path(out) / 'tree.json'})")
    return m
