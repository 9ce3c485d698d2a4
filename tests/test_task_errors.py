"""Task operations answer typed errors only: a node that is not there is not_found, a request
without a field it needs is bad_request, and a bug inside an operation is internal (logged
with its traceback on central's side), never not_found. Also: Central.stop() and close()
together, and the node state machine."""
from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path
from typing import Iterator

import pytest

from tca.blackboard.errors import NotFound
from tca.errors import Refused, TaskFailed
from tca.protocol import key_task, parse_error_payload
from tca.router.central import Central
from tca.router.errors import BadTransition
from tca.router.nodes import Node, NodeState, may_become, transition
from tca.router.task_sched import Scheduling
from tca.router.tasks import TaskLayer
from tca.sdk import Module
from tca.tools import procs


def raw_task(m: Module, op: str, req: dict) -> dict:
    """A task request as sent on the wire; its answer: {"ok": doc} or {"err": error payload}."""
    for r in m.session.get(key_task(op, m.name), payload=json.dumps(req).encode(), timeout=5.0):
        if r.ok is not None:
            return {"ok": json.loads(r.ok.payload.to_bytes())}
        assert r.err is not None
        return {"err": parse_error_payload(r.err.payload.to_bytes())}
    return {}


@pytest.fixture
def inproc(tmp_path: Path) -> Iterator[tuple[Central, Module]]:
    """A central in this process (so a test can patch it) and a module connected to it."""
    port = procs.free_port()
    c = Central(f"tcp/127.0.0.1:{port}", os.path.join(tmp_path, "central.db")).start()
    m = Module("asker", connect=f"tcp/127.0.0.1:{port}")
    try:
        m.connect()
        yield c, m
    finally:
        m.close()
        c.close()


def test_unknown_node_is_not_found_and_missing_field_is_bad_request(inproc: tuple[Central, Module]) -> None:
    _, m = inproc
    with pytest.raises(NotFound) as e:  # (the SDK's error for the kind not_found)
        m.explain(4242)
    assert "no task node 4242" in str(e.value)
    err = raw_task(m, "node", {})["err"]
    assert err["kind"] == "bad_request" and "'node'" in err["message"], err


def test_a_bug_inside_an_op_is_internal_and_logged(inproc: tuple[Central, Module], monkeypatch: pytest.MonkeyPatch,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    _, m = inproc

    def broken(self: TaskLayer, req: dict) -> None:
        raise RuntimeError("a bug in the stats op")

    def looks_missing(self: TaskLayer, req: dict) -> None:
        raise KeyError("nodes")  # a genuine bug that once would have been answered not_found

    assert raw_task(m, "node", {"node": 4242})["err"]["kind"] == "not_found"
    monkeypatch.setattr(TaskLayer, "op_stats", broken)
    with caplog.at_level(logging.ERROR, logger="tca.tasks"):
        err = raw_task(m, "stats", {})["err"]
    assert err["kind"] == "internal" and "a bug in the stats op" in err["message"], err
    rec = [r for r in caplog.records if r.name == "tca.tasks" and "stats" in r.getMessage()]
    assert rec and rec[0].exc_info is not None and rec[0].exc_info[0] is RuntimeError
    monkeypatch.setattr(TaskLayer, "op_stats", looks_missing)
    err = raw_task(m, "stats", {})["err"]
    assert err["kind"] == "internal" and "KeyError" in err["message"], err


def test_stop_makes_wait_return_and_close_still_releases(tmp_path: Path) -> None:
    port = procs.free_port()
    c = Central(f"tcp/127.0.0.1:{port}", os.path.join(tmp_path, "central.db")).start()
    threading.Timer(0.2, c.stop).start()
    c.wait()  # returns once stop() is called
    c.stop()  # idempotent
    assert c.stopping
    c.close()
    c.close()
    again = Central(f"tcp/127.0.0.1:{port}", os.path.join(tmp_path, "central.db")).start()  # the file is free
    again.close()


def test_node_states_change_through_one_checked_transition() -> None:
    n = Node(1, "n1", "g", "goal", "s", "m", 0)
    assert n.state is NodeState.PENDING and n.state == "pending"
    transition(n, NodeState.ACTIVE)
    transition(n, NodeState.PLANNED)
    transition(n, NodeState.ACHIEVED)
    with pytest.raises(BadTransition):
        transition(n, NodeState.ACTIVE)  # an achieved node is not dispatched again
    transition(n, NodeState.PENDING)  # but it may be reset (a replan)
    assert may_become("failed", "planned") and not may_become("killed", "achieved")
    assert NodeState("failed") is NodeState.FAILED and f"{NodeState.FAILED}" == "failed"  # (stored, sent as is)


def _commander(c: Central, m: Module) -> Module:
    """A module handling the commands do.it and do.other (both finish at once)."""
    h = Module("doer", connect=m.address)

    @h.handler("do.it", cls="command", format="int")
    def it(v: int) -> None:
        return None

    @h.handler("do.other", cls="command", format="int")
    def other(v: int) -> None:
        return None

    h.connect()
    procs.wait_for(lambda: procs.central_has(m.address, "do.other"), 20, "the doer to register")
    return h


def test_a_bad_label_is_refused_alone(inproc: tuple[Central, Module]) -> None:
    """A label names the node's time points on the blackboard: one that cannot is refused
    before a node exists, and the next command (of anyone) is served as usual. (A command
    with label 'a b' used to leave a half-made node that broke the next request.)"""
    c, m = inproc
    h = _commander(c, m)
    try:
        for label in ("a b", "x.achievement) <= 0 + end(y", "L" * 129, "ä", "a\nb", ".a", "a..b"):
            with pytest.raises(Refused, match="is not a label") as e:
                m.execute_command("do.it", 1, label=label)
            assert len(str(e.value)) < 600
            assert m.wait(m.execute_command("do.other", 2), timeout=10)["state"] == "achieved", label
        for label in ("a.b", "leg-3", "_x", "L" * 128):
            assert m.wait(m.execute_command("do.it", 3, label=label), timeout=10)["state"] == "achieved", label
    finally:
        h.close()


def test_a_node_that_cannot_move_on_fails_alone(inproc: tuple[Central, Module], monkeypatch: pytest.MonkeyPatch,
                                                caplog: pytest.LogCaptureFixture) -> None:
    """A bug while one node moves on fails that node (kind internal, logged with its
    traceback); the other nodes, and the requests after it, go on."""
    c, m = inproc
    h = _commander(c, m)
    real = Scheduling._dispatch

    def dispatch(self: Scheduling, node: Node, now: float) -> None:
        if node.name == "do.it":
            raise RuntimeError("a bug in dispatch")
        real(self, node, now)

    monkeypatch.setattr(Scheduling, "_dispatch", dispatch)
    try:
        with caplog.at_level(logging.ERROR, logger="tca.tasks"):
            bad = m.execute_command("do.it", 1)
            with pytest.raises(TaskFailed, match="a bug in dispatch"):
                m.wait(bad, timeout=10)
        assert m.tree(bad)[0]["failure"]["kind"] == "internal"
        assert any(r.exc_info and r.exc_info[0] is RuntimeError for r in caplog.records if r.name == "tca.tasks")
        for i in range(3):
            assert m.wait(m.execute_command("do.other", i), timeout=10)["state"] == "achieved"
    finally:
        h.close()
