"""`tca bench lifecycle`: a task-layer soak — many goals with labelled children, one after
another and several at once, for a long run; central's memory, its database and the
dispatch time per command must stay flat from the first tenth of the run to the last.

One run starts its own central on a free loopback port (a fresh database in a temporary
folder; retention ``[tasks.retention] keep_trees`` / ``max_age`` and the message log's
``[log.retention] keep_rows`` from the options) and one
module that handles goal ``life.pair`` — it runs command ``life.step`` labelled ``a``,
then ``life.step`` labelled ``b`` with the constraint ``end(a.achievement) <=
start(b.achievement)`` (every goal uses the same labels) — and ``life.step`` (inline). ``window``
threads post goals and wait for each to be achieved until ``goals`` are done. Every goal
must be achieved (``failed`` counts the others).

Figures, for the first and the last tenth of the goals (``*_first``, ``*_last``, and
``*_ratio`` = last / first: flat is near 1):

* ``dispatch_us``: per goal, the time from command ``a``'s handler returning to command
  ``b``'s handler starting (central: a's answer, its end time point fixed, b's start
  checked against the temporal network and b dispatched), median over the tenth;
* ``goal_ms``: from posting the goal to its ``wait`` answering, median over the tenth;
* ``rss_mb``: central's resident memory at the end of the tenth (psutil);
* ``db_mb``: the database file at the end of the tenth (``wal_mb``: its write-ahead log,
  which SQLite reuses and does not shrink, beside it), ``task_db_mb`` the pages of the
  task and blackboard tables in it (SQLite's dbstat), and ``log_db_mb`` central's message
  log (``messages``, ``log_rows`` records), which ``[log.retention] keep_rows`` bounds;
* ``nodes``, ``facts``, ``temporal_points``: what central holds then (task ``stats``);
* ``by_tenth``: all of these for every tenth, with its dispatch and goal medians and the
  machine's load average, so that a rise on a machine that got busy is told from growth.

Every request, goal and command carries a ``timeout`` (default 10 s: each takes
milliseconds). zenoh keeps a get's state until its timeout, and a goal's or command's
delivery to its handler waits as long as the handler's deadline (3600 s unless the sender
says), so with the defaults central's RSS rises for an hour of load, by about 1 KB per
message, before it is flat; measured in one process, 1,500 goals: 2.6 KB per goal with
the defaults, 0.09 KB per goal with 3 s timeouts. The run shows the task layer, not that.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from tca.sdk import Module
from tca.tools import procs

__all__ = ["run", "add_bench", "cmd_lifecycle"]

_TASK_TABLES = ("task_nodes", "task_history", "task_pruned", "task_meta", "facts", "history", "constraints",
                "constraint_history")


def _db_sizes(db: Path) -> tuple[float, float, float, float, int]:
    """(file, WAL, task and blackboard tables, message log) in MB, and the log's records."""
    wal = Path(f"{db}-wal")
    total = db.stat().st_size
    wal_size = wal.stat().st_size if wal.exists() else 0
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        rows = dict(con.execute("SELECT name, SUM(pgsize) FROM dbstat GROUP BY name").fetchall())
        idx = con.execute("SELECT name, tbl_name FROM sqlite_schema WHERE type = 'index'").fetchall()
        log_rows = con.execute("SELECT count(*) FROM messages").fetchone()[0]
    finally:
        con.close()
    table_of = {name: tbl for name, tbl in idx}
    task = sum(v for k, v in rows.items() if table_of.get(k, k) in _TASK_TABLES)
    logb = sum(v for k, v in rows.items() if table_of.get(k, k) == "messages" or k == "sqlite_autoindex_messages_1")
    return total / 2**20, wal_size / 2**20, task / 2**20, logb / 2**20, log_rows


def run(goals: int = 5000, window: int = 4, keep_trees: int = 200, max_age: float = 0.0,
        timeout: float = 10.0, progress: bool = False, log_keep_rows: int = 20_000) -> dict[str, Any]:
    """Run the soak (see the module docstring); returns the figures."""
    import psutil

    if goals < 10:
        raise ValueError("the lifecycle bench needs at least 10 goals (it compares tenths)")
    if threading.current_thread() is threading.main_thread():  # SIGTERM: stop central too (finally below)
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    tmp = Path(tempfile.mkdtemp(prefix="tca-bench-lifecycle-"))
    conf = tmp / "tca.toml"
    conf.write_text(f"[tasks.retention]\nkeep_trees = {int(keep_trees)}\nmax_age = {float(max_age)}\n"
                    f"[log.retention]\nkeep_rows = {int(log_keep_rows)}\nmax_age = 0\n")
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    db = tmp / "bench.db"
    central = procs.start_central(port, db, log=tmp / "central.log", extra=["--config", str(conf)])
    worker = user = None
    try:
        cproc = psutil.Process(central.pid)
        worker = Module("life-worker", connect=address, capacity=max(4, window * 2), timeout=timeout)
        a_end: dict[int, float] = {}
        gaps: dict[int, float] = {}

        @worker.handler("life.pair", cls="goal", format="int")
        def pair(i: int) -> None:
            worker.execute_command("life.step", 2 * i, label="a", timeout=timeout)
            worker.execute_command("life.step", 2 * i + 1, label="b", timeout=timeout,
                                   constraints=["end(a.achievement) <= start(b.achievement)"])

        @worker.handler("life.step", cls="command", format="int", inline=True)
        def step(k: int) -> None:
            t = time.perf_counter()
            if k % 2:
                a = a_end.pop(k // 2, None)
                if a is not None:
                    gaps[k // 2] = t - a
            else:
                a_end[k // 2] = time.perf_counter()

        worker.connect()
        procs.wait_for(lambda: procs.central_has(address, "life.step"), 20, "the bench module to register")
        user = Module("life-user", connect=address, timeout=timeout).connect()
        tenth = goals // 10
        lock = threading.Lock()
        nxt = [0]
        done = [0]
        failed: list[str] = []
        goal_s: dict[int, float] = {}
        samples: list[dict[str, Any]] = []
        s_load: list[float] = []  # the machine's 1-minute load average at each sample
        marks = threading.Condition(lock)

        def sample(k: int) -> None:
            st = user.task_stats()
            total, wal_mb, task_mb, log_mb, log_rows = _db_sizes(db)
            s_load.append(os.getloadavg()[0])
            samples.append({"tenth": k, "goals_done": done[0], "t": time.perf_counter(),
                            "rss_mb": cproc.memory_info().rss / 2**20, "db_mb": total, "wal_mb": wal_mb,
                            "task_db_mb": task_mb,
                            "log_db_mb": log_mb, "log_rows": log_rows, "nodes": st["nodes"], "facts": st["facts"],
                            "temporal_points": st["temporal_points"], "pruned_trees": st["pruned_trees"]})

        def poster() -> None:
            while True:
                with lock:
                    i = nxt[0]
                    if i >= goals:
                        return
                    nxt[0] += 1
                t0 = time.perf_counter()
                try:
                    nid = user.expand_goal("life.pair", i, timeout=timeout)
                    state = user.wait(nid, timeout=timeout)["state"]
                except Exception as e:  # counted, the run goes on
                    state = f"{type(e).__name__}: {e}"
                with lock:
                    goal_s[i] = time.perf_counter() - t0
                    if state != "achieved":
                        failed.append(f"goal {i}: {state}"[:300])
                    done[0] += 1
                    marks.notify_all()

        t_start = time.perf_counter()
        threads = [threading.Thread(target=poster, daemon=True) for _ in range(max(1, window))]
        for t in threads:
            t.start()
        for k in range(1, 11):  # a sample as each tenth completes (the posters wait meanwhile)
            with lock:
                while done[0] < (k * tenth if k < 10 else goals):
                    if not marks.wait(timeout=120):
                        raise TimeoutError(f"the lifecycle bench made no progress for 120 s at {done[0]} goals")
                sample(k)
            if progress:
                s = samples[-1]
                print(f"  {s['goals_done']} goals: central {s['rss_mb']:.1f} MB, db {s['db_mb']:.2f} MB "
                      f"+ WAL {s['wal_mb']:.2f} MB "
                      f"(tasks+board {s['task_db_mb']:.2f}, message log {s['log_db_mb']:.2f}), "
                      f"{s['nodes']} nodes, {s['facts']} facts", file=sys.stderr, flush=True)
        for t in threads:
            t.join(60)
        wall = time.perf_counter() - t_start
        first, last = range(0, tenth), range(goals - tenth, goals)

        def med(d: dict[int, float], r: range, scale: float) -> float | None:
            xs = [d[i] for i in r if i in d]
            return round(statistics.median(xs) * scale, 1) if xs else None

        def ratio(a: float | None, b: float | None) -> float | None:
            return round(b / a, 3) if a and b is not None else None

        out: dict[str, Any] = {"goals": goals, "window": window, "commands": 2 * goals, "timeout_s": timeout,
                               "retention": {"keep_trees": keep_trees, "max_age": max_age},
                               "log_retention": {"keep_rows": log_keep_rows, "max_age": 0},
                               "achieved": goals - len(failed), "failed": len(failed), "failures": failed[:5],
                               "wall_s": round(wall, 1), "goals_per_s": round(goals / wall, 1)}
        for name, d, scale in (("dispatch_us", gaps, 1e6), ("goal_ms", goal_s, 1e3)):
            a, b = med(d, first, scale), med(d, last, scale)
            out.update({f"{name}_first": a, f"{name}_last": b, f"{name}_ratio": ratio(a, b)})
        s1, s10 = samples[0], samples[-1]
        for name in ("rss_mb", "db_mb", "wal_mb", "task_db_mb", "log_db_mb"):
            out.update({f"{name}_first": round(s1[name], 2), f"{name}_last": round(s10[name], 2),
                        f"{name}_ratio": ratio(s1[name], s10[name])})
        for name in ("nodes", "facts", "temporal_points", "log_rows"):
            out.update({f"{name}_first": s1[name], f"{name}_last": s10[name]})
        out["pruned_trees"] = s10["pruned_trees"]
        out["by_tenth"] = [{k: (round(v, 2) if isinstance(v, float) else v) for k, v in s.items() if k != "t"}
                           for s in samples]
        for k, row in enumerate(out["by_tenth"]):  # the medians of every tenth: growth or a noisy machine?
            r = range(k * tenth, (k + 1) * tenth if k < 9 else goals)
            row.update(dispatch_us=med(gaps, r, 1e6), goal_ms=med(goal_s, r, 1e3),
                       load_1min=round(s_load[k], 2) if k < len(s_load) else None)
        return out
    finally:
        for m in (user, worker):
            if m is not None:
                try:
                    m.close()
                except Exception:  # noqa: BLE001 - closing after the figures
                    pass
        procs.stop(central)
        procs.close_probes()
        shutil.rmtree(tmp, ignore_errors=True)


# -- the CLI ----------------------------------------------------------------------------------
def cmd_lifecycle(args: argparse.Namespace) -> int:
    from .exit_codes import EXIT_USAGE

    if (args.goals < 10 or args.window < 1 or args.keep_trees < 0 or args.max_age < 0 or not args.timeout > 0
            or args.log_keep_rows < 1):
        print("tca bench lifecycle: --goals >= 10, --window >= 1, --keep-trees >= 0, --max-age >= 0, "
              "--log-keep-rows >= 1 and --timeout > 0", file=sys.stderr)
        return EXIT_USAGE
    r = run(goals=args.goals, window=args.window, keep_trees=args.keep_trees, max_age=args.max_age,
            timeout=args.timeout, progress=not args.json, log_keep_rows=args.log_keep_rows)
    if args.json:
        print(json.dumps(r))
    else:
        for k, v in r.items():
            if k != "by_tenth":
                print(f"{k}: {v}")
    return 1 if r["failed"] else 0


def add_bench(b: Any) -> None:
    """Register ``lifecycle`` on the subparsers of ``tca bench`` (see tools/cli_bench.py)."""
    q = b.add_parser("lifecycle", help="task-layer soak: many goals with labelled children; memory, db and "
                                       "dispatch time flat from the first tenth to the last",
                     description="Task-layer soak: GOALS goals (WINDOW at once), each running two commands "
                                 "labelled a and b (the same labels every time, a before b), on a central whose "
                                 "retention keeps KEEP ended trees. Reports central's RSS, the database size and "
                                 "the per-command dispatch time for the first tenth and the last tenth of the "
                                 "goals (ratio near 1: flat). Exit 1 if a goal was not achieved. The default run "
                                 "takes a minute or two; --goals 100000 is the long soak.")
    q.add_argument("--goals", type=int, default=5000, help="goals in all (default 5000)")
    q.add_argument("--window", type=int, default=4, help="goals in flight at once (default 4)")
    q.add_argument("--keep-trees", type=int, default=200, metavar="N",
                   help="central's [tasks.retention] keep_trees for the run (default 200)")
    q.add_argument("--max-age", type=float, default=0.0, metavar="S",
                   help="central's [tasks.retention] max_age for the run (default 0: count only)")
    q.add_argument("--log-keep-rows", type=int, default=20_000, metavar="N",
                   help="central's [log.retention] keep_rows for the run (default 20000: the log is full "
                        "within the first tenth of a long soak)")
    q.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="each request's, goal's and command's timeout (default 10 s; zenoh keeps a get's state "
                        "this long, so central's memory rises for that long first)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_lifecycle)
