"""Central control with real zenoh: routing, errors, resources, module death, the log."""
from __future__ import annotations

import json
import signal
import threading
import time

import pytest

from tca.errors import (DataError, HandlerFailed, ModuleDied, NoHandler, Refused,
                            Timeout, UnknownMessage)
from tca.router.msglog import read_log
from tca.tools import procs


@pytest.fixture
def central(central_each):
    """Every test here runs against both session backends: the native fast lane, and
    zenoh-python, where every message goes through Central._on_message."""
    return central_each


def start_adder(central, name="adder", capacity=1):
    p = central.spawn(["-m", "tests.modules_for_tests.adder", name, str(capacity)], name=name)
    procs.wait_for(lambda: procs.central_has(central.address, "add"), 20, f"{name} to register")
    return p


def test_query_routed_through_central(central, module_factory):
    start_adder(central)
    with module_factory("asker") as m:
        assert m.query("add", {"a": 2, "b": 40}) == 42
        assert [m.query("add", {"a": i, "b": i}) for i in range(20)] == [2 * i for i in range(20)]


def test_errors_are_typed_replies(central, module_factory):
    start_adder(central)
    with module_factory("asker") as m:
        with pytest.raises(UnknownMessage, match="nosuch"):
            m.query("nosuch", None)
        with pytest.raises(HandlerFailed, match="cannot handle 'x'") as e:
            m.query("boom", "x")
        assert e.value.module == "adder"
        with pytest.raises(Timeout, match="slow"):
            m.query("slow", 2.0, timeout=0.3)
        with pytest.raises(DataError):  # caught before sending: does not fit the format
            m.query("add", {"a": "two", "b": 1})
        with pytest.raises(HandlerFailed, match="adder"):
            m.query("bad_reply")
        # central still routes after all of that
        assert m.query("add", {"a": 1, "b": 1}) == 2


def test_central_refuses_bad_bytes(central, module_factory):
    """A sender that bypasses the SDK's checks gets bad_data from central, which lives on."""
    from tca.protocol import CLASSES, key_msg, pack_header

    start_adder(central)
    with module_factory("raw") as m:
        for body in (b"\x01\x02", b"", b"\x00" * 9):
            att = pack_header(CLASSES["query"], 1, b"raw", b"add", timeout_ms=2000)
            replies = list(m.session.get(key_msg("raw", "add"), payload=body, attachment=att, timeout=3))
            assert len(replies) == 1 and replies[0].err is not None
            err = json.loads(replies[0].err.payload.to_bytes())
            assert err["kind"] == "bad_data" and "add" in err["message"]
        # a garbage header
        replies = list(m.session.get(key_msg("raw", "add"), payload=b"", attachment=b"\xff\x00", timeout=3))
        assert json.loads(replies[0].err.payload.to_bytes())["kind"] == "bad_request"
        replies = list(m.session.get(key_msg("raw", "add"), payload=b""))
        assert json.loads(replies[0].err.payload.to_bytes())["kind"] == "bad_request"
        assert m.query("add", {"a": 3, "b": 4}) == 7


def test_no_handler_and_module_leaving(central, module_factory):
    p = start_adder(central)
    with module_factory("asker") as m:
        assert m.query("add", {"a": 1, "b": 2}) == 3
        procs.stop(p)
        procs.wait_for(lambda: not procs.central_has(central.address, "add"), 10, "adder to be gone")
        with pytest.raises(NoHandler, match="add"):
            m.query("add", {"a": 1, "b": 2})
        start_adder(central)  # a module may come back while the system runs
        assert m.query("add", {"a": 5, "b": 5}) == 10


def test_sigkill_mid_query_fails_pending(central, module_factory):
    p = start_adder(central, capacity=1)
    with module_factory("asker") as m:
        results: list[BaseException] = []

        def ask():
            try:
                m.query("slow", 30.0, timeout=20)
            except BaseException as e:  # noqa: BLE001
                results.append(e)

        threads = [threading.Thread(target=ask) for _ in range(3)]  # one running, two queued
        for t in threads:
            t.start()
        procs.wait_for(lambda: _in_flight(m, "adder") >= 1 and _queued(m, "adder") >= 2, 10,
                       "one slow query at adder and two queued behind it")
        t0 = time.monotonic()
        p.send_signal(signal.SIGKILL)
        for t in threads:
            t.join(15)
        elapsed = time.monotonic() - t0
        assert len(results) == 3 and all(isinstance(e, ModuleDied) for e in results), results
        assert all("adder" in str(e) for e in results)
        assert elapsed < 5, elapsed


def _in_flight(m, name):
    snap = m.modules()
    return sum(x["in_flight"] for x in snap["modules"] if x["name"] == name)


def _queued(m, name):
    snap = m.modules()
    return sum(r["queued"] for r in snap["resources"] if r["owner"] == name)


def test_resource_capacity_one_serialises_fifo(central, module_factory):
    start_adder(central, capacity=1)
    with module_factory("asker") as m:
        t0 = time.monotonic()
        pend = [m.query_async("slow", 0.3, timeout=10) for _ in range(3)]
        assert [p.result(10) for p in pend] == [0.3] * 3
        assert time.monotonic() - t0 >= 0.85  # one at a time


def test_resource_capacity_raised_runs_concurrently(central, module_factory):
    start_adder(central, capacity=4)
    with module_factory("asker") as m:
        t0 = time.monotonic()
        pend = [m.query_async("slow", 0.5, timeout=10) for _ in range(4)]
        assert [p.result(10) for p in pend] == [0.5] * 4
        assert time.monotonic() - t0 < 1.5


def test_queued_message_times_out_in_queue(central, module_factory):
    start_adder(central, capacity=1)
    with module_factory("asker") as m:
        first = m.query_async("slow", 1.0, timeout=5)
        with pytest.raises(Timeout, match="queue"):
            m.query("slow", 0.1, timeout=0.3)
        assert first.result(5) == 1.0


def test_inform_and_broadcast(central, module_factory):
    start_adder(central)
    for n in ("l1", "l2"):
        central.spawn(["-m", "tests.modules_for_tests.listener", n], name=n)
    procs.wait_for(lambda: procs.central_has(central.address, "l1.heard")
                   and procs.central_has(central.address, "l2.heard"), 20, "listeners")
    with module_factory("talker") as m:
        m.define("tick", cls="broadcast", format="int")
        for i in range(5):
            m.broadcast("tick", i)
        m.inform("note", "hello")
        m.inform("note", "world")
        procs.wait_for(lambda: m.query("notes") == (2, ["hello", "world"]), 5, "informs to arrive")
        procs.wait_for(lambda: m.query("l1.heard") == 5 and m.query("l2.heard") == 5, 5, "broadcasts")
        with pytest.raises(Refused):
            m.inform("add", {"a": 1, "b": 2})  # a query is not an inform


def test_registration_conflicts_are_refused(central, module_factory):
    start_adder(central)
    m = module_factory("clash")

    @m.handler("add", format="{int, int}", reply_format="int")
    def add(x):
        return 0

    with pytest.raises(Refused, match="already defined"):
        m.connect()
    m2 = module_factory("adder")  # the name is taken
    with pytest.raises(Refused, match="already connected"):
        m2.connect()


def test_modules_listing_and_log(central, module_factory):
    start_adder(central)
    with module_factory("asker") as m:
        m.query("add", {"a": 1, "b": 2})
        with pytest.raises(HandlerFailed):
            m.query("boom", "y")
        snap = m.modules()
        adder = next(x for x in snap["modules"] if x["name"] == "adder")
        assert "add" in adder["handles"] and adder["resources"][0]["capacity"] == 1

    def logged():
        rows = read_log(str(central.db), module="adder")
        return {"add", "boom"} <= {r["name"] for r in rows}

    procs.wait_for(logged, 5, "the log to be written")
    rows = read_log(str(central.db), module="adder")
    names = {r["name"]: r for r in rows}
    assert names["add"]["sender"] == "asker" and names["add"]["handler"] == "adder"
    assert names["add"]["latency_ms"] > 0 and names["add"]["size"] == 8
    assert names["boom"]["outcome"] == "handler_failed"


def test_many_in_flight_do_not_block_central(central, module_factory):
    start_adder(central, capacity=8)
    with module_factory("asker") as m:
        pend = [m.query_async("add", {"a": i, "b": 1}, timeout=10) for i in range(500)]
        assert [p.result(10) for p in pend] == [i + 1 for i in range(500)]
