"""Central's native session and its fast lane (router/native, router/transport.py).

The lane routes the plain case in Rust and hands everything else to Python; these tests
check that the split is invisible from outside: the same answers, errors, queue order,
log rows and resource counts as the zenoh-python backend (tests/test_central.py runs its
whole suite on both)."""
from __future__ import annotations

import signal
import threading
import time

import pytest

from modules.errors import HandlerFailed, ModuleDied, Timeout
from router.msglog import read_log
from tests.conftest import CentralProc, backend_env
from tools import procs


@pytest.fixture
def central(tmp_path):
    c = CentralProc(tmp_path, backend_env("native")).start()
    try:
        yield c
    finally:
        c.stop()


def start_adder(central, name="adder", capacity=1):
    p = central.spawn(["-m", "tests.modules_for_tests.adder", name, str(capacity)], name=name)
    procs.wait_for(lambda: procs.central_has(central.address, "add"), 20, f"{name} to register")
    return p


def stats(m):
    return m._ctl("modules", {})["stats"]


def resource(m, name):
    return next(r for r in m._ctl("modules", {})["resources"] if r["name"] == name)


def test_plain_queries_take_the_fast_lane(central, module_factory):
    start_adder(central)
    with module_factory("asker") as m:
        before = stats(m)
        assert before["backend"] == "native"
        assert [m.query("add", {"a": i, "b": 1}) for i in range(50)] == [i + 1 for i in range(50)]
        after = stats(m)
        assert after["fast"] - before["fast"] == 50
        assert after["lane"]["slow"] == before["lane"]["slow"]  # the ctl queries are not messages
        r = resource(m, "adder")
        assert r["in_use"] == 0 and r["queued"] == 0 and r["handled"] >= 50


def test_busy_resource_queues_in_python_in_order(central, module_factory):
    """Capacity 1: while one message runs, the next ones wait in central's FIFO queue
    (the Python side) and start in the order they came, whichever side freed the slot."""
    start_adder(central, capacity=1)
    with module_factory("asker") as m:
        first = m.query_async("slow", 0.3)
        procs.wait_for(lambda: resource(m, "adder")["in_use"] == 1, 5, "the slow message to run")
        order: list[int] = []
        lock = threading.Lock()

        def send(i: int) -> None:
            assert m.query("add", {"a": i, "b": 0}, timeout=10) == i
            with lock:
                order.append(i)

        threads = []
        for i in range(5):  # one at a time, so that their arrival order is known
            t = threading.Thread(target=send, args=(i,))
            t.start()
            threads.append(t)
            procs.wait_for(lambda: resource(m, "adder")["queued"] == i + 1, 5, f"message {i} to queue")
        assert first.result(10) == 0.3
        for t in threads:
            t.join(10)
        assert order == list(range(5))
        s = stats(m)
        assert s["lane"]["slow"] >= 5  # the queued ones went through Python
        r = resource(m, "adder")
        assert r["in_use"] == 0 and r["queued"] == 0
        assert m.query("add", {"a": 1, "b": 1}) == 2  # and the lane takes over again
        assert stats(m)["fast"] == s["fast"] + 1


def test_fast_errors_read_like_central(central, module_factory):
    p = start_adder(central, capacity=4)
    with module_factory("asker") as m:
        fast0 = stats(m)["fast"]
        with pytest.raises(Timeout, match=r"message 'slow' to 'adder': no answer within 0.3 s"):
            m.query("slow", 2.0, timeout=0.3)
        with pytest.raises(HandlerFailed, match="cannot handle 'x'") as e:
            m.query("boom", "x")
        assert e.value.module == "adder"
        assert stats(m)["fast"] - fast0 == 2
        # killed in the middle of a fast message
        pending = m.query_async("slow", 5.0, timeout=10)
        procs.wait_for(lambda: resource(m, "adder")["in_use"] >= 1, 5, "the slow message to run")
        p.send_signal(signal.SIGKILL)
        with pytest.raises(ModuleDied, match="adder"):
            pending.result(10)


def test_reply_that_does_not_fit_is_refused(central, module_factory):
    """A handler that answers bytes its reply format does not allow (one not using the
    SDK's encoder): the lane checks the reply as central does."""
    liar = module_factory("liar")

    @liar.handler("count", format="int", reply_format="int", inline=True)
    def count(n):  # noqa: ANN001
        return n

    liar.connect()
    real = liar._dispatch
    liar._dispatch = lambda q, h, handler: (q.reply(liar._handle_key, b"\x01\x02"), q.drop())
    with module_factory("asker") as m:
        with pytest.raises(HandlerFailed, match=r"the reply of 'liar' does not fit reply format 'int'"):
            m.query("count", 3)
        liar._dispatch = real
        assert m.query("count", 3) == 3


def test_lane_writes_the_message_log(central, module_factory):
    start_adder(central)
    with module_factory("asker") as m:
        for i in range(3):
            m.query("add", {"a": i, "b": i})
        with pytest.raises(HandlerFailed):
            m.query("boom", "y")

    def rows():
        return [r for r in read_log(str(central.db)) if r["sender"] == "asker"]
    procs.wait_for(lambda: len(rows()) >= 4, 10, "the log rows to be written")
    got = rows()
    adds = [r for r in got if r["name"] == "add"]
    assert len(adds) == 3
    assert all(r["class"] == "query" and r["handler"] == "adder" and r["outcome"] == "ok" for r in adds)
    assert all(r["latency_ms"] > 0 and r["size"] == 8 and r["reply_size"] == 4 for r in adds)
    boom = next(r for r in got if r["name"] == "boom")
    assert boom["outcome"] == "handler_failed" and "cannot handle 'y'" in boom["error"]


def test_lane_stays_off_a_reserved_resource(central, module_factory):
    start_adder(central, capacity=2)
    with module_factory("owner") as own, module_factory("other") as other:
        own.reserve("adder")
        fast0 = stats(own)["fast"]
        assert own.query("add", {"a": 1, "b": 1}) == 2  # the owner's messages still run
        waiting = other.query_async("add", {"a": 2, "b": 2}, timeout=10)
        time.sleep(0.3)  # it must not start while reserved; give it the chance to
        assert not waiting.done()
        own.release("adder")
        assert waiting.result(10) == 4
        assert stats(own)["fast"] == fast0  # both went through Python's rules


def test_cells_count_slots():
    from router import transport

    if not transport.native_available():
        pytest.skip("router/_native is not built")
    from modules.protocol import router_config

    port = procs.free_port()
    s = transport.open_router(router_config(f"tcp/127.0.0.1:{port}", transport.ConfigPairs()), native=True)
    try:
        for cell in (s.new_cell("r", 2), transport.SlotCell("r", 2)):
            assert cell.take_if_free() and cell.take_if_free() and not cell.take_if_free()
            assert cell.in_use == 2 and not cell.release(True) and cell.handled == 1
            cell.set_queued(1)
            assert not cell.take_if_free() and cell.try_acquire()  # queued: only the queue's own take
            assert cell.release(False) and cell.handled == 1  # someone waits
            cell.capacity = 5
            assert cell.capacity == 5
    finally:
        s.close()


def test_session_flag_picks_the_backend(tmp_path):
    from modules.sdk import Module

    port = procs.free_port()
    p = procs.start_central(port, tmp_path / "c.db", extra=["--session", "python"], log=tmp_path / "c.log",
                            env={"TCA_NATIVE": ""})
    try:
        with Module("asker", connect=f"tcp/127.0.0.1:{port}") as m:
            assert stats(m)["backend"] == "python" and "fast" not in stats(m)
        assert "python session" in (tmp_path / "c.log").read_text()
    finally:
        procs.stop(p)
        procs.close_probes()
