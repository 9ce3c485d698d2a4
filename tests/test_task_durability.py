"""Task trees survive a kill -9 of central: restored from the db file on restart.

Real processes: `tca central` on a free loopback port (the same port and db file again
after the kill), module processes started from this file (``python -m
tests.test_task_durability ROLE MODE``; new ones after the restart, since modules do not
reconnect by themselves yet), and an in-process user module. Waits are on conditions
with deadlines; every process is stopped at the end, also on failure.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from tca.tools import procs

ROBOT, PLANNER = "drobot", "dplanner"
GRACE = "15"  # TCA_RESTORE_GRACE for the tests: longer than the tests take to start modules


# -- the module processes -------------------------------------------------------------------
def _robot(mode: str) -> None:
    """Commands and informs. mode "hang": ``block`` never returns (and the interval
    monitor's condition is false); mode "ok": it returns at once (the condition is true)."""
    from tca.sdk import Module

    m = Module(ROBOT)

    @m.handler("dur.step", cls="command", format="string")
    def step(name):
        m.bb.set(f"dur.done.{name}", os.getpid())

    @m.handler("dur.block", cls="command")
    def block(_):
        if mode == "hang":
            m.bb.set("dur.block.running", os.getpid())
            while True:  # in the middle of handling when central is killed
                time.sleep(0.05)
        m.bb.set("dur.block.ran", os.getpid())

    @m.handler("dur.note", cls="inform", format="string")
    def note(text):
        m.bb.set(f"dur.noted.{text}", os.getpid())

    @m.handler("dur.setup", cls="inform", format="string")
    def setup(doc):
        m.bb.set("dur.setup.by", os.getpid())

    @m.handler("dur.check", reply_format="boolean")
    def check(_):
        return mode == "ok"

    m.run()


def _planner(mode: str) -> None:
    """Goals and the failure handler of ``dur.trip`` (records the failure, retries)."""
    from tca.sdk import Module

    m = Module(PLANNER)

    @m.handler("dur.trip", cls="goal")
    def trip(_):
        m.execute_command("dur.step", "a")
        m.execute_command("dur.block")
        m.execute_command("dur.step", "c")

    @m.handler("dur.later", cls="goal", format="string")
    def later(name):
        m.execute_command("dur.step", name)

    @m.on_failure("dur.trip")
    def on_trip_failure(f):
        m.bb.set("dur.failure.kind", f["kind"])
        m.bb.set("dur.failure.reason", f["reason"])
        m.bb.set("dur.failure.failed", f["failed"])
        return {"action": "retry"}

    m.run()


# -- the harness ----------------------------------------------------------------------------
class Cluster:
    """One central port and db file, restartable; module processes; user modules."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.port = procs.free_port()  # kept across restarts
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.central: subprocess.Popen | None = None
        self.modules: list[subprocess.Popen] = []
        self.users: list[Any] = []

    def start_central(self) -> None:
        self.central = procs.start_central(self.port, self.db, log=self.tmp / "central.log",
                                           env={"TCA_RESTORE_GRACE": GRACE})

    def kill_central(self) -> None:
        """kill -9: no clean-up of any kind in central."""
        assert self.central is not None
        procs.stop(self.central, signal.SIGKILL)
        assert self.central.returncode == -signal.SIGKILL

    def spawn(self, role: str, mode: str, wait_for: tuple[str, ...]) -> subprocess.Popen:
        log = self.tmp / f"{role}-{mode}-{len(self.modules)}.log"
        p = procs.start_python(["-m", "tests.test_task_durability", role, mode], address=self.address, log=log)
        self.modules.append(p)
        for msg in wait_for:
            procs.wait_for(lambda: procs.central_has(self.address, msg), 15, f"{role} to handle {msg}")
        return p

    def kill_modules(self) -> None:
        for p in self.modules:
            procs.stop(p, signal.SIGKILL)

    def user(self, name: str) -> Any:
        from tca.sdk import Module

        u = Module(name, connect=self.address, timeout=10).connect()
        self.users.append(u)
        # central answers pings before its task queryable is declared: wait for that too
        procs.wait_for(lambda: isinstance(u.tree(), list), 10, "central's task layer to answer")
        return u

    def close(self) -> None:
        for u in self.users:
            try:
                u.close()
            except Exception:
                pass
        for p in self.modules:
            procs.stop(p)
        if self.central is not None:
            procs.stop(self.central)
        procs.close_probes()

    def log(self) -> str:
        p = self.tmp / "central.log"
        return p.read_text(errors="replace") if p.exists() else ""


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def _flat(trees: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    stack = list(trees)
    while stack:
        n = stack.pop()
        out[n["id"]] = n
        stack.extend(n["children"])
    return out


def _bb_value(user: Any, key: str) -> Any:
    try:
        return user.bb.get(key).value
    except Exception:
        return None


# -- the tests ----------------------------------------------------------------------------
def test_trees_survive_kill_9_of_central(cluster: Cluster) -> None:
    cluster.start_central()
    cluster.spawn("robot", "hang", ("dur.block",))
    cluster.spawn("planner", "before", ("dur.trip", "tca.failure.dur.trip"))
    user = cluster.user("user1")
    root = user.expand_goal("dur.trip", label="trip")
    procs.wait_for(lambda: _bb_value(user, "dur.block.running") is not None and
                   user.tree(root)[0]["state"] == "planned", 10, "the block command to run, trip expanded")
    kids = user.tree(root)[0]["children"]
    a_id, block_id, c_id = (k["id"] for k in kids)
    cons = [f"end(n{block_id}.achievement) <= start(later.planning)"]
    later = user.expand_goal("dur.later", "later", label="later", constraints=cons)
    parked = user.expand_goal("dur.later", "parked", label="parked",
                              constraints=[f"end(n{block_id}.achievement) <= start(parked.planning)"])
    user.suspend(parked)
    before = _flat(user.tree())
    assert {before[i]["state"] for i in (a_id, block_id, c_id)} == {"achieved", "active", "pending"}
    assert before[later]["state"] == "pending" and before[parked]["state"] == "suspended"
    user.close()

    cluster.kill_central()
    cluster.kill_modules()  # the handler of block dies with its module; new ones come below
    cluster.start_central()
    user = cluster.user("user2")

    after = _flat(user.tree())
    assert {i: (n["label"], n["name"], n["parent"]) for i, n in after.items()} == \
           {i: (n["label"], n["name"], n["parent"]) for i, n in before.items()}
    assert [c["id"] for c in after[root]["children"]] == [a_id, block_id, c_id]
    states = {i: after[i]["state"] for i in (root, a_id, block_id, c_id, later, parked)}
    assert states == {root: "planned", a_id: "achieved", block_id: "failed", c_id: "pending",
                      later: "pending", parked: "suspended"}
    failure = after[block_id]["failure"]
    assert failure["kind"] == "central_restarted"
    for part in (f"n{block_id}", "'dur.block'", f"'{ROBOT}'", "central restarted", "in flight"):
        assert part in failure["reason"]
    assert "handling" in failure  # deferred until the modules are back
    assert after[a_id]["intervals"] == before[a_id]["intervals"]
    # the time points and constraints were not written again
    assert len(user.bb.history(f"end(n{a_id}.achievement)")) == 1
    assert len(user.bb.history(f"start(n{block_id}.handling)")) == 1
    assert [c["expr"] for c in user.bb.constraints() if "later.planning" in c["expr"]] == cons
    why = user.explain(later)["explanation"]
    assert any(f"end(n{block_id}.achievement)" in line for line in why), why
    assert any("under way" in line for line in user.explain(block_id)["explanation"])

    # new modules register the handlers: the failure handler runs, block is retried, the rest goes on
    cluster.spawn("robot", "ok", ("dur.block",))
    cluster.spawn("planner", "after", ("dur.trip", "tca.failure.dur.trip"))
    # the handler writes kind, reason, failed one after another: wait for the last
    procs.wait_for(lambda: _bb_value(user, "dur.failure.failed") is not None, 10, "the failure handler to run")
    assert _bb_value(user, "dur.failure.kind") == "central_restarted"
    assert _bb_value(user, "dur.failure.failed") == block_id
    assert user.wait(root, timeout=10)["state"] == "achieved"
    assert _bb_value(user, "dur.block.ran") is not None and _bb_value(user, "dur.done.c") is not None
    assert user.wait(later, timeout=10)["state"] == "achieved"
    assert user.tree(parked)[0]["state"] == "suspended"
    user.resume(parked)
    assert user.wait(parked, timeout=10)["state"] == "achieved"
    history = [h["what"] for h in user.explain(block_id)["history"]]
    assert any("failure handler chose retry" in h for h in history), history
    fresh = user.expand_goal("dur.later", "fresh")
    assert fresh > max(before)  # the id sequence goes on: an id is never reused
    assert user.wait(fresh, timeout=10)["state"] == "achieved"
    assert "restored" in cluster.log()


def test_monitors_are_rearmed_after_a_restart(cluster: Cluster) -> None:
    cluster.start_central()
    cluster.spawn("robot", "hang", ("dur.note", "dur.check", "dur.setup"))
    user = cluster.user("user1")
    user.bb.set("dur.level", 0.9)
    expr = user.expr_monitor("dur.level < 0.2", ("inform", "dur.note", "expr"), label="low")
    poll = user.interval_monitor("dur.check", ("inform", "dur.note", "interval"), period=0.1, max_fires=1)
    demon = user.demon_monitor(("inform", "dur.note", "demon"), setup=("dur.setup",), max_fires=1)
    procs.wait_for(lambda: _bb_value(user, "dur.setup.by") is not None, 10, "the demon's set-up")
    old_pid = _bb_value(user, "dur.setup.by")
    procs.wait_for(lambda: user.tree(poll)[0]["monitor"]["checks"] >= 2, 10, "the interval monitor to poll")
    user.close()

    cluster.kill_central()
    cluster.kill_modules()
    cluster.start_central()
    user = cluster.user("user2")
    assert {user.tree(m)[0]["state"] for m in (expr, poll, demon)} == {"active"}
    cluster.spawn("robot", "ok", ("dur.note", "dur.check", "dur.setup"))
    # interval: polls again, and the new module's condition is true
    procs.wait_for(lambda: _bb_value(user, "dur.noted.interval") is not None, 10, "the interval monitor to fire")
    # demon: its set-up is sent again to the new module; fire works on the same id
    procs.wait_for(lambda: _bb_value(user, "dur.setup.by") not in (None, old_pid), 10, "the set-up again")
    user.fire(demon)
    procs.wait_for(lambda: _bb_value(user, "dur.noted.demon") is not None, 10, "the demon monitor to fire")
    # expression: watches its key again
    user.bb.set("dur.level", 0.1)
    procs.wait_for(lambda: _bb_value(user, "dur.noted.expr") is not None, 10, "the expression monitor to fire")
    procs.wait_for(lambda: {user.tree(m)[0]["state"] for m in (expr, poll, demon)} == {"achieved"}, 10,
                   "the monitors to end after their one fire")


def test_restart_without_trees_and_on_an_old_db(cluster: Cluster) -> None:
    from tca.blackboard import Blackboard

    old = Blackboard(str(cluster.db))  # a file from before durable trees: no task tables, but the
    old.set("old.fact", 7, writer="test")  # time points of that central's nodes 1..4
    old.set("end(n4.achievement)", 1000.0, writer="central")
    old.close()
    cluster.start_central()
    user = cluster.user("user1")
    assert user.tree() == [] and _bb_value(user, "old.fact") == 7
    user.close()
    cluster.kill_central()
    cluster.start_central()  # a restart with no tree at all
    user = cluster.user("user2")
    assert user.tree() == [] and _bb_value(user, "old.fact") == 7
    cluster.spawn("robot", "ok", ("dur.step",))
    first = user.execute_command("dur.step", "x")
    assert first == 5 and user.wait(first, timeout=10)["state"] == "achieved"
    user.close()
    cluster.kill_central()
    cluster.kill_modules()
    cluster.start_central()  # only final nodes: kept, and the ids go on
    user = cluster.user("user3")
    doc = user.tree(first)[0]
    assert doc["state"] == "achieved" and doc["intervals"]["achievement"][1] is not None
    assert any("dispatched" in h["what"] for h in user.explain(first)["history"])
    cluster.spawn("robot", "ok", ("dur.step",))
    second = user.execute_command("dur.step", "y")
    assert second == 6 and user.wait(second, timeout=10)["state"] == "achieved"


def test_task_store_round_trip(tmp_path: Path) -> None:
    """Every persisted field comes back; children are rebuilt in id order."""
    from tca.blackboard import Blackboard
    from tca.router.nodes import Node, NodeState
    from tca.router.task_store import TaskStore

    bb = Blackboard(str(tmp_path / "t.db"))
    store = TaskStore(bb.connection)
    root = Node(1, "trip", "dur.trip", "goal", "user", "planner", 0, b"", state=NodeState.PLANNED, handled=True,
                flags={"parallel": True, "cleanup": {"name": "tidy", "data": None}}, timeout=5.0)
    kid = Node(2, "n2", "dur.step", "command", "planner", "robot", 1, b"\x01\x02", state=NodeState.FAILED,
               retries=2, failure={"reason": "x", "kind": "central_restarted", "data": {"a": [1]}, "time": 1.0},
               constraints=["c1"], user_constraints={"c1": "end(trip.planning) <= start(n2.achievement)"},
               times={"start(n2.handling)": 3.5}, suspended=True, decision="closer", patched=True)
    mon = Node(3, "m", "monitor.expr", "monitor", "user", "central", 1, b"", state=NodeState.ACTIVE,
               monitor={"kind": "expr", "keys": ["a.b"], "fires": 1, "holding": True})
    for n in (root, kid, mon):
        n.note("created")
    with bb.atomic():
        store.save([root, kid, mon])
        kid.note("failed: x")
        store.save([kid])
    back = {n.id: n for n in TaskStore(bb.connection).load()}
    for n in (root, kid, mon):
        b = back[n.id]
        assert b.to_json() == dict(n.to_json(), children=b.children)
        assert (b.history, b.data, b.constraints, b.user_constraints, b.timeout, b.decision, b.handled,
                b.patched) == (n.history, n.data, n.constraints, n.user_constraints, n.timeout, n.decision,
                               n.handled, n.patched)
    assert back[1].children == [2, 3]
    bb.close()


if __name__ == "__main__":  # a module process of these tests: ROLE MODE
    role, mode = sys.argv[1], sys.argv[2]
    {"robot": _robot, "planner": _planner}[role](mode)
