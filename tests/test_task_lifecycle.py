"""Task-tree lifecycle (issue #15): labels scoped to their parent node's instance, so one
goal with the same labels runs any number of times, concurrently too and across a
restart of central; ended trees leave the temporal network and are pruned by count and
by age ([tasks.retention]) or with `tca tree prune`; `tca explain` says when."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Iterator

import pytest

from tca.tools import procs

REPO = procs.REPO
GAP = 0.05  # the "a before b" constraint's delay, seconds


class Central:
    """One central on a fixed free port and db file, restartable, with an optional config."""

    def __init__(self, tmp: Path, config: str | None = None) -> None:
        self.tmp = tmp
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.extra: list[str] = []
        if config is not None:
            path = tmp / "tca.toml"
            path.write_text(config)
            self.extra = ["--config", str(path)]
        self.proc: subprocess.Popen | None = None
        self.modules: list[Any] = []

    def start(self) -> "Central":
        self.proc = procs.start_central(self.port, self.db, log=self.tmp / "central.log", extra=self.extra)
        return self

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is not None:
            procs.stop(self.proc, sig)

    def module(self, name: str, **kw: Any) -> Any:
        from tca.sdk import Module

        m = Module(name, connect=self.address, timeout=10, **kw)
        self.modules.append(m)
        return m

    def close(self) -> None:
        for m in self.modules:
            try:
                m.close()
            except Exception:
                pass
        self.stop()
        procs.close_probes()


def make_planner(c: Central, stamps: dict[str, list[tuple[str, float, float]]] | None = None) -> Any:
    """A module whose goal `pair` runs command `step` labelled a, then b, a before b."""
    import time

    m = c.module("planner", capacity=8)

    @m.handler("pair", cls="goal", format="string")
    def pair(tag: str) -> None:
        m.execute_command("step", f"{tag}/a", label="a")
        m.execute_command("step", f"{tag}/b", label="b",
                          constraints=[f"end(a.achievement) + {GAP} <= start(b.achievement)"])

    @m.handler("step", cls="command", format="string")
    def step(what: str) -> None:
        t0 = time.time()
        time.sleep(0.01)
        if stamps is not None:
            tag, which = what.split("/")
            stamps.setdefault(tag, []).append((which, t0, time.time()))

    m.connect()
    procs.wait_for(lambda: procs.central_has(c.address, "step"), 10, "the planner to register")
    return m


def tca(c: Central, *args: str, check: int | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), TCA_CENTRAL=c.address)
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], capture_output=True, text=True, env=env,
                       cwd=str(REPO), timeout=60)
    if check is not None:
        assert r.returncode == check, (args, r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    return r


def run_pair(user: Any, tag: str) -> dict[str, Any]:
    root = user.expand_goal("pair", tag)
    done = user.wait(root, timeout=20)
    assert done["state"] == "achieved", done
    return user.tree(root)[0]


def check_order(user: Any, tree: dict[str, Any]) -> None:
    """Both children achieved, a then b with the gap, their time points named by their keys."""
    a, b = tree["children"]
    assert (a["label"], b["label"]) == ("a", "b")
    assert a["key"] == f"n{tree['id']}.a" and b["key"] == f"n{tree['id']}.b"
    assert a["state"] == b["state"] == "achieved"
    end_a = user.bb.get(f"end({a['key']}.achievement)").value
    start_b = user.bb.get(f"start({b['key']}.achievement)").value
    assert start_b >= end_a + GAP - 1e-6
    assert a["intervals"]["achievement"][1] == end_a


@pytest.fixture
def central(tmp_path: Path) -> Iterator[Central]:
    c = Central(tmp_path).start()
    try:
        yield c
    finally:
        c.close()


def _stats(user: Any) -> dict[str, Any]:
    return user._task("stats", {})


# -- labels ---------------------------------------------------------------------------------------
def test_labelled_goal_runs_again_and_twice_at_once(central: Central) -> None:
    stamps: dict[str, list[tuple[str, float, float]]] = {}
    make_planner(central, stamps)
    user = central.module("user").connect()
    for tag in ("first", "second", "third"):
        check_order(user, run_pair(user, tag))
    # two instances of the goal at once, from two threads
    roots: dict[str, int] = {}
    errors: list[BaseException] = []

    def post(tag: str) -> None:
        try:
            roots[tag] = user.expand_goal("pair", tag)
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=post, args=(t,)) for t in ("x", "y")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert not errors and len(roots) == 2
    for rid in roots.values():
        assert user.wait(rid, timeout=20)["state"] == "achieved"
        check_order(user, user.tree(rid)[0])
    # they did overlap: both a's ran before either b (each b waits GAP after its a)
    a_end = {t: next(e for w, _, e in stamps[t] if w == "a") for t in roots}
    b_start = {t: next(s for w, s, _ in stamps[t] if w == "b") for t in roots}
    assert all(b_start[t] >= a_end[t] + GAP - 0.01 for t in roots)
    # a bare label several live nodes share is ambiguous, one only ended nodes have names the newest
    assert user.explain("a")["node"]["key"] == f"n{roots['y'] if roots['y'] > roots['x'] else roots['x']}.a"
    # ended trees left the temporal network: nothing in it while nothing runs
    st = _stats(user)
    assert st["temporal_points"] == 0 and st["live"] == 0, st


def test_label_taken_among_siblings_only(central: Central) -> None:
    m = central.module("planner")
    seen: list[str] = []

    @m.handler("twice", cls="goal")
    def twice(_: Any) -> None:
        m.execute_command("noop", label="same")
        try:
            m.execute_command("noop", label="same")
        except Exception as e:  # refused: a live sibling has the label
            seen.append(type(e).__name__ + ": " + str(e))

    @m.handler("noop", cls="command")
    def noop(_: Any) -> None:
        return None

    m.connect()
    user = central.module("user").connect()
    assert user.wait(user.expand_goal("twice"), timeout=20)["state"] == "achieved"
    assert len(seen) == 1 and "taken by a live node" in seen[0], seen
    assert user.wait(user.expand_goal("twice"), timeout=20)["state"] == "achieved"


def test_labelled_goal_across_restart(tmp_path: Path) -> None:
    c = Central(tmp_path).start()
    try:
        make_planner(c)
        user = c.module("user").connect()
        first = run_pair(user, "before")
        check_order(user, first)
        r = tca(c, "goal", "pair", '"cli"', "--wait", "10", check=0)
        assert r.stdout.strip().endswith("achieved"), r.stdout
        c.stop(signal.SIGKILL)
        c.start()
        # the modules reconnect and register again by themselves
        procs.wait_for(lambda: procs.central_has(c.address, "step"), 20, "the planner to register again")
        procs.wait_for(lambda: isinstance(user.tree(), list), 10, "central's task layer to answer")
        again = run_pair(user, "after")
        check_order(user, again)
        assert again["id"] > first["id"]
        r = tca(c, "goal", "pair", '"cli2"', "--wait", "10", check=0)
        assert r.stdout.strip().endswith("achieved"), r.stdout
        # the first run's tree is still there, unchanged
        assert user.tree(first["id"])[0]["children"][0]["intervals"] == first["children"][0]["intervals"]
    finally:
        c.close()


# -- retention ------------------------------------------------------------------------------------
def _rows(db: Path, sql: str, *params: Any) -> list[tuple]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def test_pruned_by_count(tmp_path: Path) -> None:
    from tca.blackboard.errors import NotFound

    c = Central(tmp_path, "[tasks.retention]\nkeep_trees = 2\nmax_age = 0\n").start()
    try:
        make_planner(c)
        user = c.module("user").connect()
        trees = [run_pair(user, f"t{i}") for i in range(5)]
        procs.wait_for(lambda: _stats(user)["ended_trees"] == 2, 10, "retention to keep 2 ended trees")
        st = _stats(user)
        assert st["nodes"] == 6 and st["pruned_trees"] == 3 and st["pruned_nodes"] == 9, st
        old, kept = trees[0], trees[-1]
        # gone from memory: tree, node, explain (which says when), and from the db
        with pytest.raises(KeyError):
            user.tree(old["id"])
        doc = user.explain(old["id"])
        assert "pruned at" in doc["explanation"][0] and doc["node"]["state"] == "achieved", doc
        child = old["children"][1]
        assert "pruned at" in user.explain(child["id"])["explanation"][0]
        with pytest.raises(NotFound):
            user.bb.get(f"start({child['key']}.achievement)")
        assert user.bb.history(f"start({child['key']}.achievement)") == []
        assert [r[0] for r in _rows(c.db, "SELECT id FROM task_nodes ORDER BY id")] == \
            sorted(n["id"] for t in trees[-2:] for n in [t, *t["children"]])
        assert _rows(c.db, "SELECT COUNT(*) FROM task_history WHERE node = ?", old["id"]) == [(0,)]
        assert _rows(c.db, "SELECT state FROM task_pruned WHERE id = ?", old["id"]) == [("achieved",)]
        check_order(user, user.tree(kept["id"])[0])
        r = tca(c, "explain", str(old["id"]), check=0)
        assert "pruned at" in r.stdout
        r = tca(c, "tree", str(old["id"]), check=4)
        assert "pruned at" in r.stderr
        # after a restart the retention goes on, node ids never come back
        c.stop()
        c.start()
        procs.wait_for(lambda: procs.central_has(c.address, "step"), 20, "the planner to register again")
        procs.wait_for(lambda: isinstance(user.tree(), list), 10, "central's task layer to answer")
        t = run_pair(user, "after")
        assert t["id"] > max(n["id"] for x in trees for n in [x, *x["children"]])
        procs.wait_for(lambda: _stats(user)["ended_trees"] == 2, 10, "retention after the restart")
        assert "pruned at" in user.explain(trees[2]["id"])["explanation"][0]
    finally:
        c.close()


def test_pruned_by_age(tmp_path: Path) -> None:
    c = Central(tmp_path, "[tasks.retention]\nkeep_trees = 1000\nmax_age = 0.5\n").start()
    try:
        make_planner(c)
        user = c.module("user").connect()
        trees = [run_pair(user, f"t{i}") for i in range(3)]
        procs.wait_for(lambda: _stats(user)["ended_trees"] == 0, 10, "ended trees to age out")
        st = _stats(user)
        assert st["nodes"] == 0 and st["pruned_trees"] == 3 and st["facts"] == 0, st
        assert _rows(c.db, "SELECT COUNT(*) FROM task_nodes") == [(0,)]
        assert _rows(c.db, "SELECT COUNT(*) FROM facts") == [(0,)]
        assert _rows(c.db, "SELECT COUNT(*) FROM history") == [(0,)]
        assert _rows(c.db, "SELECT COUNT(*) FROM constraint_history") == [(0,)]
        assert all("pruned at" in user.explain(t["id"])["explanation"][0] for t in trees)
    finally:
        c.close()


def test_a_live_tree_is_not_pruned(tmp_path: Path) -> None:
    import time

    c = Central(tmp_path, "[tasks.retention]\nkeep_trees = 0\nmax_age = 0.2\n").start()
    try:
        m = c.module("planner")
        gate = threading.Event()

        @m.handler("hold", cls="goal")
        def hold(_: Any) -> None:
            m.execute_command("slow", label="s")

        @m.handler("slow", cls="command")
        def slow(_: Any) -> None:
            gate.wait(20)

        m.connect()
        user = c.module("user").connect()
        root = user.expand_goal("hold")
        procs.wait_for(lambda: user.tree(root)[0]["children"][0]["state"] == "active", 10, "slow to run")
        r = tca(c, "tree", "prune", str(root), check=1)
        assert "cannot prune" in r.stderr

        time.sleep(0.5)  # longer than max_age: the live tree stays regardless
        assert user.tree(root)[0]["state"] == "planned"
        gate.set()
        try:  # with keep_trees = 0 the tree may be gone already: then it says how it ended
            state = user.wait(root, timeout=20)["state"]
        except KeyError as e:
            state = "achieved" if "was achieved" in str(e) and "pruned at" in str(e) else str(e)
        assert state == "achieved"
        procs.wait_for(lambda: _stats(user)["nodes"] == 0, 10, "the ended tree to be pruned")
    finally:
        c.close()


def test_tree_prune_command(central: Central) -> None:
    make_planner(central)
    user = central.module("user").connect()
    trees = [run_pair(user, f"t{i}") for i in range(4)]
    tca(central, "tree", "prune", "--help", check=0)
    r = tca(central, "tree", "prune", "--dry-run", "--json", check=0)
    doc = json.loads(r.stdout)
    assert doc["dry_run"] and doc["trees"] == 0 and doc["ended_trees"] == 4  # the defaults keep them
    r = tca(central, "tree", "prune", "--keep", "3", "--dry-run", "--json", check=0)
    assert [x["id"] for x in json.loads(r.stdout)["roots"]] == [trees[0]["id"]]
    assert _stats(user)["ended_trees"] == 4
    r = tca(central, "tree", "prune", "--keep", "2", "--json", check=0)
    doc = json.loads(r.stdout)
    assert (doc["trees"], doc["nodes"], doc["ended_trees"]) == (2, 6, 2), doc
    assert [x["id"] for x in doc["roots"]] == [trees[0]["id"], trees[1]["id"]]
    r = tca(central, "tree", "prune", str(trees[2]["children"][0]["id"]), check=0)
    assert r.stdout.startswith("pruned 1 ended tree(s), 3 node(s)")
    r = tca(central, "tree", "prune", "--older-than", "0", "--json", check=0)
    assert json.loads(r.stdout)["trees"] == 1
    assert _stats(user)["nodes"] == 0
    tca(central, "tree", "prune", "999999", check=4)
    tca(central, "tree", "prune", "--keep", "-1", check=2)
    tca(central, "tree", "prune", "1", "--keep", "1", check=2)
    r = tca(central, "explain", str(trees[0]["id"]), "--history", check=0)
    assert "pruned at" in r.stdout
    r = tca(central, "explain", str(trees[0]["id"]), "--json", check=0)
    assert json.loads(r.stdout)["pruned"]["root"] == trees[0]["id"]


def test_board_purge_forgets_facts_and_constraint_log() -> None:
    """Blackboard.purge (retention): facts and their history go, a constrained key and a
    constraint in force stay; inside atomic() it is undone with the block."""
    from tca.blackboard import Blackboard
    from tca.blackboard.errors import NotFound

    bb = Blackboard(":memory:")
    bb.set("start(x.handling)", 10.0)
    bb.set("start(x.handling)", 11.0)
    bb.set("end(y.handling)", 12.0)
    kept = bb.constrain("end(y.handling) >= 5", writer="t")
    gone = bb.constrain("start(x.handling) <= 100", writer="t")
    bb.retract(gone, writer="t")
    try:
        with bb.atomic():
            assert bb.purge(["start(x.handling)"], [gone]) == 1
            raise RuntimeError("roll back")
    except RuntimeError:
        pass
    assert bb.get("start(x.handling)").value == 11.0 and len(bb.history("start(x.handling)")) == 2
    assert bb.purge(["start(x.handling)", "end(y.handling)"], [gone, kept]) == 1
    with pytest.raises(NotFound):
        bb.get("start(x.handling)")
    assert bb.history("start(x.handling)") == []
    assert bb.get("end(y.handling)").value == 12.0  # a constraint in force mentions it
    assert {c["id"] for c in bb.constraint_log()} == {kept}
    bb.close()


def test_prune_on_a_secured_central(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With tca.example.toml: an operator (the CLI) may prune every ended tree, another
    module may not (Denied); the retention block of the example is read."""
    import tomllib

    from tca.errors import Denied
    from tca.sdk import Module

    doc = tomllib.loads((REPO / "tca.example.toml").read_text())
    pw = {u: e["password"] for u, e in doc["access"]["modules"].items()}
    assert doc["tasks"]["retention"] == {"keep_trees": 1000, "max_age": 86400}
    monkeypatch.setenv("TCA_USER", "operator")  # central's readiness probe logs in as the operator
    monkeypatch.setenv("TCA_PASSWORD", pw["operator"])
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp_path / "c.db", log=tmp_path / "c.log",
                                  extra=["--config", str(REPO / "tca.example.toml")])
    try:
        with Module("planner", connect=address, user="planner", password=pw["planner"]) as planner:
            with pytest.raises(Denied):
                planner._task("prune", {"keep": 0})
            assert planner._task("stats", {})["retention"]["source"].endswith("tca.example.toml")
        env = dict(os.environ, PYTHONPATH=str(REPO), TCA_CENTRAL=address, TCA_USER="operator",
                   TCA_PASSWORD=pw["operator"])
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "tree", "prune", "--keep", "0", "--json"],
                           cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert json.loads(r.stdout)["trees"] == 0
    finally:
        procs.stop(central)
        procs.close_probes()


def test_top_level_label_reused(central: Central) -> None:
    """A top-level label may name a new tree once the earlier one ended; the new tree's
    time points do not meet the earlier one's (their facts were deleted, the history keeps
    them), and a live top-level label is refused."""
    make_planner(central)
    user = central.module("user").connect()
    firsts = []
    for tag in ("one", "two"):
        root = user.expand_goal("pair", tag, label="job", plan_first=True)
        assert user.wait(root, timeout=20)["state"] == "achieved"
        firsts.append(root)
        check_order(user, user.tree(root)[0])
    assert firsts[0] != firsts[1] and user.explain("job")["node"]["id"] == firsts[1]
    assert len(user.bb.history("end(job.planning)")) >= 3  # set, deleted, set again
    r = tca(central, "goal", "pair", '"cli"', "--label", "job", "--wait", "10", check=0)
    assert r.stdout.strip().endswith("achieved"), r.stdout


def test_a_restarted_module_makes_its_monitor_again(central: Central) -> None:
    """A module that made a top-level monitor and was killed makes it again when it starts
    again, with the same label: its old monitor is killed, the new one watches; another
    module's live label is still refused."""
    from tca.errors import Refused

    alarm = central.module("alarm")

    @alarm.handler("room.hot", cls="inform")
    def hot() -> None:
        pass

    alarm.connect()
    procs.wait_for(lambda: procs.central_has(central.address, "room.hot"), 20, "alarm to register")
    first = central.module("watcher").connect()
    old = first.expr_monitor("room.temp > 30", ("inform", "room.hot"), max_fires=None, parent=0, label="temp_watch")
    first.close()  # killed: its monitor stays (it is central's to run)
    again = central.module("watcher").connect()
    new = again.expr_monitor("room.temp > 30", ("inform", "room.hot"), max_fires=None, parent=0, label="temp_watch")
    assert new != old
    was = again.explain(old)["node"]
    assert was["state"] == "killed", was
    assert again.explain("temp_watch")["node"]["id"] == new
    other = central.module("stranger").connect()
    with pytest.raises(Refused, match="taken by a live node"):
        other.expr_monitor("room.temp > 40", ("inform", "room.hot"), parent=0, label="temp_watch")
