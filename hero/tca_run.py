"""Run the Hero 2000 scenario on tca: central, the module processes, the outputs.

``run_on_tca("paper", out="out/hero")`` starts a central on a free loopback port (unless
``connect`` names one), three module processes (see :mod:`hero.modules`) as
``hero/system.toml`` says, through the testbed runner of :mod:`tca.router.testbed` (the
supervisor behind `tca up`: a process is ready once it handles the message its table names;
progress goes to stderr, a tqdm line with the beats above it), tells the task
module to start, waits until every goal is over and the scenario has nothing pending,
and writes into ``out``. The run gives up when nothing moves on -- no new trace record
and no simulated time passing -- for ``stall`` wall seconds, or past ``max_sim`` simulated
seconds (or, if given, after ``timeout`` wall seconds in all): limits from progress, so a
slow machine takes longer but comes to the same end. Starting up has no wall limit either:
it fails when a process exits, or when the processes use no CPU time for ``stall`` s (then
the run is a failure with its ``metrics.json``, not an exception). It writes:

* ``trace.jsonl`` -- one record a line, in simulated-time order: ``time`` (simulated s),
  ``wall`` (s since the world started), ``module``, ``kind``, ``what`` was decided or seen
  and ``why``, ``beat`` when it is one of the scenario's beats, ``data``. Besides the
  modules' decisions and perceptions it holds what a run is audited by
  (:func:`hero.audit.audit`): the lab's ``layout``, every scenario event (``world``), the
  robot's ``pose`` and charge at 10 Hz of simulated time, every ``contact`` of the base, each
  grasp and release (``arm``), the clock's ``hold`` s, the task nodes when the mission was
  over (``tasks``), the world at the end (``final``) and how the run ended (``end``);
* ``tree.json`` -- the task trees from central (``trees``), with the explanations and
  histories of the top-level goals and of the nodes chosen by decisions (``explain``);
* ``paths.png`` -- top-down picture: lab, door, corridor, cups, obstacles, the robot's paths;
* ``metrics.json`` -- cups_delivered, printout_delivered, collisions, battery_min, beats,
  and more (sim and wall time, distance, decisions, priority violations ...), and ``audit``:
  the invariants recomputed from ``trace.jsonl`` alone;
* ``logs/`` -- central's database (blackboard and message log) and each process's output.
"""
from __future__ import annotations

import heapq
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from tca.errors import Timeout
from tca.router.system import SystemSpec, wait_for
from tca.router.testbed import NotStarted, Snapshot, Testbed, fresh_logs, testbed_spec
from tca.sdk import Module
from tca.task_api import TreeNode, walk_trees

from .audit import beats_of, priority_violations
from .plots import draw_paths
from .modules.wire import decode_records

__all__ = ["run_on_tca", "write_outputs", "trace_records", "draw_paths", "beats_of", "priority_violations", "GROUPS",
           "STALL", "MAX_SIM", "SYSTEM", "system_spec", "NotStarted"]

SYSTEM = Path(__file__).with_name("system.toml")
"""Hero's system file: which processes a run starts (central, the sim, the two groups of GROUPS)."""

GROUPS: tuple[tuple[str, ...], ...] = (("vision", "navigation", "door"),
                                       ("task", "manipulation", "printer", "battery"))
"""How the robot's modules share processes (the sim has its own)."""

STALL = 120.0
"""Wall seconds without progress (no new trace record, no simulated time passing) before a run gives up."""
MAX_SIM = 7200.0
"""Simulated seconds after which a run gives up."""


def _say(progress: bool, text: str) -> None:
    """A progress line on stderr (above the progress bar, if one is drawn)."""
    if progress:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)


class _Bar:
    """The run's progress on stderr: simulated seconds so far and the last beat (tqdm), or
    nothing when ``progress`` is false."""

    def __init__(self, progress: bool, desc: str = "hero") -> None:
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=None, desc=desc, file=sys.stderr, unit="s",
                            bar_format="{desc}: t={n:.0f} s simulated [{elapsed} wall]{postfix}")

    def beat(self, r: dict[str, Any]) -> None:
        if self.bar is not None:
            self.bar.write(f"  t={r['t']:7.1f}  {r['beat']:<28} {r['what']}", file=sys.stderr)
            self.bar.set_postfix_str(f"last beat {r['beat']}", refresh=False)

    def at(self, t: float) -> None:
        if self.bar is not None and t > self.bar.n:
            self.bar.n = t
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_on_tca(scenario: str = "paper", seed: int = 0, out: str | Path = "out/hero", progress: bool = True,
               connect: str | None = None, timeout: float | None = None, snapshot: Snapshot | None = None,
               stall: float | None = None, max_sim: float | None = None) -> dict[str, Any]:
    """Run the scenario through central; returns the metrics (also in ``out/metrics.json``).
    ``stall`` defaults to :data:`STALL`, ``max_sim`` to :data:`MAX_SIM`; ``snapshot(address,
    path, db=...)`` (:data:`tca.router.testbed.Snapshot`) takes the viewer's picture at the end."""
    stall = STALL if stall is None else float(stall)
    max_sim = MAX_SIM if max_sim is None else float(max_sim)
    if scenario not in ("paper", "random"):
        raise ValueError(f"unknown scenario {scenario!r} (paper or random)")
    out = Path(out)
    logs = fresh_logs(out, clear=True)
    t0 = time.monotonic()

    def leftovers(address: str) -> None:
        if connect is not None:
            left = _kill_leftovers(address)
            if left:
                _say(progress, f"hero: killed {left} live task tree(s) an earlier Hero run left on central")
        _say(progress, f"hero: central at {address}; starting the modules")

    with Testbed(system_spec(scenario, seed, logs, connect), out, client="hero.run", client_timeout=60.0,
                 snapshot=snapshot) as tb:
        try:
            m = tb.start(stall, before_modules=leftovers)
        except NotStarted as e:
            _say(progress, f"hero: the run could not start: {e}")
            return _not_started(out, scenario, seed, str(e), time.monotonic() - t0)
        deadline = None if timeout is None else t0 + timeout
        done, reason = _drive(m, progress, deadline, stall, max_sim)
        extra = [_tasks_record(m)]
        trees, explain = _finish(m)
        _patient(lambda: m.query("hero.sim.report", str((logs / "sim.json").resolve()), timeout=60.0))
        view_png = tb.snapshot_view()  # what a person watching in `tca view` saw at the end
    sim = json.loads((logs / "sim.json").read_text())
    extra.append({"module": "hero.run", "kind": "end", "what": "the run " + ("finished" if done else
                                                                          f"gave up: {reason}"),
                  "why": reason, "data": {"done": done, "reason": reason,
                                           "wall_s": round(time.monotonic() - t0, 1)}})
    metrics = write_outputs(out, sim, trees, explain, done=done, wall_s=time.monotonic() - t0, extra=extra,
                            reason=reason)
    _write_report(out, metrics, view_png is not None)
    _say(progress, f"hero: outputs in {out}/ (trace.jsonl, tree.json, paths.png, metrics.json)")
    return metrics


def system_spec(scenario: str, seed: int, logs: Path, connect: str | None = None) -> SystemSpec:
    """Hero's system (:data:`SYSTEM`, ``hero/system.toml``) for one run: the scenario and
    seed set, logs and central's database in ``logs``, central on a free port (or ``connect``);
    no wall limit on starting (the runner's ``stall`` decides)."""
    return testbed_spec(SYSTEM, {"scenario": scenario, "seed": str(seed)}, logs, connect,
                        ready_timeout=float("inf"))


def _not_started(out: Path, scenario: str, seed: int, why: str, wall_s: float) -> dict[str, Any]:
    """The metrics of a run that could not start (also in ``out/metrics.json``): it failed."""
    metrics = {"scenario": scenario, "seed": seed, "done": False, "end": f"not started: {why}", "cups_total": 0,
               "cups_delivered": 0, "printer_requested": False, "printout_delivered": False, "collisions": 0,
               "contacts": 0, "min_clearance_m": None, "battery_min": 1.0, "battery_end": 1.0, "beats": [],
               "sim_time_s": 0.0, "wall_s": round(wall_s, 1), "distance_m": 0.0, "task_nodes": 0, "decisions": 0,
               "replans": 0, "priority_violations": [], "pending_events": None, "clock_held_wall_s": 0.0,
               "audit": {"ok": False, "failures": [f"finished: the run did not start: {why}"], "warnings": []}}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def _write_report(out: Path, metrics: dict[str, Any], with_view: bool) -> None:
    """report.md: the figures, the beats in order, the pictures."""
    keys = ("scenario", "seed", "done", "end", "cups_total", "cups_delivered", "printout_delivered", "collisions",
            "contacts", "min_clearance_m", "battery_min", "sim_time_s", "wall_s", "clock_held_wall_s", "distance_m",
            "task_nodes", "decisions", "replans")
    lines = [f"# Hero 2000 run: scenario {metrics.get('scenario')}", "", "| figure | value |", "|---|---|"]
    lines += [f"| {k} | {metrics.get(k)} |" for k in keys if k in metrics]
    a = metrics.get("audit") or {}
    lines += ["", "Audit of trace.jsonl (`tca hero audit`): " + ("every invariant holds" if a.get("ok") else
                                                               "FAILED: " + "; ".join(a.get("failures", [])))]
    lines += [f"- warning: {w}" for w in a.get("warnings", [])]
    lines += ["", "Beats, in the order they happened: " + ", ".join(metrics.get("beats", [])), "",
              "`trace.jsonl` has every event with what was decided and why, the robot's pose at 10 Hz and every contact; `tree.json` the task trees; "
              "`logs/` the modules' output and central's database (`tca log --db logs/central.db`).", "",
              "![paths](paths.png)", ""]
    if with_view:
        lines += ["The run in the viewer (`tca view`) at its end:", "", "![tca view](view.png)", ""]
    (out / "report.md").write_text("\n".join(lines))


def _drive(m: Module, progress: bool, deadline: float | None, stall: float = STALL,
           max_sim: float = MAX_SIM) -> tuple[bool, str]:
    """Start the mission; follow the trace until the task is complete and nothing is pending.
    Returns whether it was, and why the run ended: ``"complete"``, ``"stalled"`` (no new
    record and no simulated time for ``stall`` wall s), ``"simulated time limit"``, ``"timeout"``."""
    bar = _Bar(progress)
    try:
        return _follow(m, bar, deadline, stall, max_sim)
    finally:
        bar.close()


def _follow(m: Module, bar: _Bar, deadline: float | None, stall: float, max_sim: float) -> tuple[bool, str]:
    m.inform("hero.task.start")
    seen, last_t = 0, -1.0
    moved = time.monotonic()
    pending: dict[str, Any] = {"t": 0.0, "pending": -1}
    while True:
        time.sleep(0.25)
        recs: list[dict[str, Any]] = []
        try:  # a query that times out on a loaded machine is asked again: only progress ends a run
            recs = decode_records(m.query("hero.sim.records", {"since": seen}))
            seen += len(recs)
            for r in recs:
                if r.get("beat"):
                    bar.beat(r)
            status = m.query("hero.task.status")
            pending = m.query("hero.sim.pending")
            bar.at(float(pending["t"]))
            if status["complete"] and pending["pending"] == 0:
                return True, "complete"
        except Timeout:
            pass
        now = time.monotonic()
        if recs or pending["t"] != last_t:
            moved, last_t = now, pending["t"]
        reason = ("stalled" if now - moved > stall else "simulated time limit" if pending["t"] > max_sim
                  else "timeout" if deadline is not None and now > deadline else "")
        if reason:
            _say(bar.bar is not None, f"hero: the run did not finish ({reason}, at t={pending['t']:.1f} s)")
            return False, reason


def _patient(call: Any, tries: int = 10) -> Any:
    """``call()``, asked again when it times out (a loaded machine), ``tries`` times at most."""
    for k in range(tries):
        try:
            return call()
        except Timeout:
            if k == tries - 1:
                raise


def _tasks_record(m: Module) -> dict[str, Any]:
    """The task nodes as they are when the mission is over (before the run ends what still runs):
    a trace record, so that an audit finds a node left unfinished from the trace alone."""
    try:
        trees: list[TreeNode] = _patient(lambda: m.tree(all=True))
    except Exception as e:
        return {"module": "hero.run", "kind": "tasks", "what": f"task trees not read: {e}", "why": "",
                "data": {"error": str(e), "nodes": []}}
    parent_of = {c.id: n.id for n in walk_trees(trees) for c in n.children}
    rows: list[list[Any]] = [[n.id, parent_of.get(n.id, 0), n.get("label"), n.get("name"), n.get("class"),
                              n.get("state")] for n in walk_trees(trees)]
    rows.sort(key=lambda r: r[0])
    return {"module": "hero.run", "kind": "tasks", "what": f"{len(rows)} task nodes when the mission was over",
            "why": "each node: id, parent, label, message, class, state",
            "data": {"columns": ["id", "parent", "label", "name", "class", "state"], "nodes": rows}}


def _finish(m: Module) -> tuple[list[TreeNode], dict[str, Any]]:
    """Stop the task module, end what still runs, collect the trees and explanations."""
    chosen: list[int] = []
    try:
        m.inform("hero.task.stop")
        wait_for(lambda: m.query("hero.task.status")["stopped"], 10, "the task to stop")
        chosen = [c for c in m.query("hero.task.status")["chosen"] if c]
    except Exception as e:  # a hung task module: the outputs are still written
        print(f"hero: the task module did not stop cleanly: {e}", file=sys.stderr, flush=True)
    _kill_live(m)
    trees: list[TreeNode] = _patient(lambda: m.tree(all=True))
    explain: dict[str, Any] = {}
    for n in [t.id for t in trees] + chosen:
        try:
            explain[str(n)] = m.explain(n)
        except Exception as e:
            explain[str(n)] = {"error": str(e)}
    return trees, explain


def _kill_leftovers(address: str) -> int:
    """On a shared central: kill the live trees an earlier Hero run left (its modules were
    killed before it ended them), whose top-level labels this run's goals and monitors
    would meet. Returns how many."""
    n = 0
    with Module("hero.run", connect=address, timeout=60.0) as m:
        for t in _patient(lambda: m.tree(all=True)):
            if t.state not in ("achieved", "failed", "killed") and t.sender.startswith("hero."):
                try:
                    m.kill(t.id)
                    n += 1
                except Exception:  # ended meanwhile
                    pass
    return n


def _kill_live(m: Module) -> None:
    """End what still runs (the monitors) so the trees are final."""
    for t in _patient(lambda: m.tree(all=True)):
        if t.state not in ("achieved", "failed", "killed"):
            try:
                m.kill(t.id)
            except Exception:
                pass


def trace_records(sim: dict[str, Any], extra: Sequence[dict[str, Any]] = ()) -> list[dict[str, Any]]:
    """The run's trace: the sim's records and the robot's poses, in simulated-time order, then
    the world at the end and ``extra`` (the run's own records: task nodes, how it ended)."""
    recs = [{"time": r["t"], **{k: v for k, v in r.items() if k != "t"}} for r in sim["records"]]
    poses = [{"time": q[0], "module": "hero.sim", "kind": "pose", "what": "", "why": "",
              "data": {"x": q[1], "y": q[2], "theta": q[3], "battery": q[4], "holding": q[5]}}
             for q in sim.get("poses", [])]
    out = list(heapq.merge(recs, poses, key=lambda r: r["time"]))
    t_end = max([sim.get("sim_time_s", 0.0)] + [r["time"] for r in out])
    tail = []
    if sim.get("final") is not None:
        tail.append({"module": "hero.sim", "kind": "final", "what": "the world at the end",
                     "why": "ground truth, for the audit", "data": sim["final"]})
    tail += list(extra)
    for r in tail:
        r["time"] = round(t_end, 3)
    return out + tail


def write_outputs(out: Path, sim: dict[str, Any], trees: list[TreeNode], explain: dict[str, Any], *,
                  done: bool, wall_s: float, extra: Sequence[dict[str, Any]] = (), reason: str = "") -> dict[str, Any]:
    """trace.jsonl, tree.json, paths.png and metrics.json from the sim's report and central's trees."""
    from .audit import audit

    records = trace_records(sim, extra)
    with open(out / "trace.jsonl", "w") as f:
        for r in records:
            f.write(json.dumps(r, default=str) + "\n")
    (out / "tree.json").write_text(json.dumps({"trees": [t.to_dict() for t in trees], "explain": explain}, indent=1,
                                              default=str))
    draw_paths(sim, out / "paths.png")
    nodes = sum(t.count() for t in trees)
    report = audit(records)
    fig = report["figures"]
    metrics = {
        "scenario": sim["scenario"], "seed": sim["seed"], "done": done, "end": reason,
        "cups_total": sim["cups_total"], "cups_delivered": sim["cups_delivered"],
        "printer_requested": sim["printer_requested"], "printout_delivered": sim["printout_delivered"],
        "collisions": sim["collisions"], "contacts": len(sim.get("contacts", [])),
        "min_clearance_m": fig.get("min_clearance_m"), "battery_min": round(sim["battery_min"], 4),
        "battery_end": round(sim["battery_end"], 4), "beats": beats_of(records),
        "sim_time_s": round(sim["sim_time_s"], 1), "wall_s": round(wall_s, 1),
        "distance_m": round(sim["distance_m"], 2), "task_nodes": nodes,
        "decisions": sum(1 for r in records if r.get("kind") == "decision"),
        "replans": sum(1 for r in records if r.get("kind") == "replan"),
        "priority_violations": priority_violations(records), "pending_events": sim["pending_events"],
        "clock_held_wall_s": sim.get("held_s", 0.0),
        "audit": {"ok": report["ok"], "failures": report["failures"], "warnings": report["warnings"]},
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics
