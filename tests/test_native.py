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

from tca.errors import HandlerFailed, ModuleDied, Timeout
from tca.router.msglog import read_log
from tests.conftest import CentralProc, backend_env
from tca.tools import procs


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
    return m.modules()["stats"]


def resource(m, name):
    return next(r for r in m.modules()["resources"] if r["name"] == name)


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
        def send(i: int) -> None:
            assert m.query("add", {"a": i, "b": 0}, timeout=10) == i

        threads = []
        for i in range(5):  # one at a time, so that their arrival order is known
            t = threading.Thread(target=send, args=(i,))
            t.start()
            threads.append(t)
            procs.wait_for(lambda: resource(m, "adder")["queued"] == i + 1, 5, f"message {i} to queue")
        assert first.result(10) == 0.3
        for t in threads:
            t.join(10)
        # The order they ran in: central's log rows (written as each finished, all five by
        # Python here) against the times they came (not the order the asking threads woke
        # up in, which a loaded machine shuffles).
        def adds():
            return [r for r in read_log(str(central.db), msg="add") if r["sender"] == "asker"]
        procs.wait_for(lambda: len(adds()) >= 5, 10, "the log rows to be written")
        came = [r["ts"] for r in adds()]
        assert came == sorted(came) and all(r["outcome"] == "ok" for r in adds())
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
    from tca.router import transport

    if not transport.native_available():
        pytest.skip("router/_native is not built")
    from tca.protocol import router_config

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


def raw_query(address, key, header, payload):
    """One query on ``key`` from a bare zenoh session (no SDK): ``(ok, body)``."""
    import zenoh

    from tca.protocol import client_config, parse_error_payload

    with zenoh.open(client_config(address)) as s:
        replies = list(s.get(key, payload=payload, attachment=header, timeout=10))
    assert len(replies) == 1, replies
    r = replies[0]
    if r.ok is not None:
        assert str(r.ok.key_expr) == key  # the answer comes back on the query's key
        return True, bytes(r.ok.payload)
    return False, parse_error_payload(bytes(r.err.payload))


def test_sender_other_than_the_key_goes_to_python(central, module_factory):
    """Identity is the key: a header whose sender is not the key's module is not the
    lane's (it hands the query over untouched; Python denies it)."""
    import struct

    from tca.protocol import CLASSES, key_msg, pack_header

    start_adder(central)
    body = struct.pack("<ii", 2, 3)
    with module_factory("asker") as m:
        s0 = stats(m)
        ok, out = raw_query(central.address, key_msg("asker", "add"),
                            pack_header(CLASSES["query"], 1, b"asker", b"add"), body)
        assert ok and struct.unpack("<i", out) == (5,)
        s1 = stats(m)
        assert s1["fast"] - s0["fast"] == 1 and s1["lane"]["slow"] == s0["lane"]["slow"]
        for key, sender in ((key_msg("asker", "add"), b"mallory"), (key_msg("mallory", "add"), b"asker")):
            ok, err = raw_query(central.address, key, pack_header(CLASSES["query"], 2, sender, b"add"), body)
            assert not ok and err["kind"] == "denied", err
        s2 = stats(m)
        assert s2["fast"] == s1["fast"] and s2["lane"]["slow"] - s1["lane"]["slow"] == 2
        assert resource(m, "adder")["handled"] == 1  # neither reached the handler


def test_routes_follow_registrations(central, module_factory):
    """The lane's table changes at each registration and departure (incrementally)."""
    with module_factory("asker") as m:
        assert stats(m)["lane"]["routes"] == 0
        p = start_adder(central)
        routed = stats(m)["lane"]["routes"]
        assert routed >= 5  # add, slow, boom, note, notes, ... (no goals or commands)
        assert m.query("add", {"a": 1, "b": 2}) == 3
        p.send_signal(signal.SIGKILL)
        procs.wait_for(lambda: stats(m)["lane"]["routes"] == 0, 20, "the adder's routes to go")
        start_adder(central, name="adder")
        procs.wait_for(lambda: stats(m)["lane"]["routes"] == routed, 20, "the routes to come back")
        fast0 = stats(m)["fast"]
        assert m.query("add", {"a": 2, "b": 2}) == 4
        assert stats(m)["fast"] == fast0 + 1


def test_route_sync_touch_matches_a_full_rebuild():
    """RouteSync.touch_module after each registration and departure leaves the lane with
    the table a full rebuild (RouteSync.all) makes: broadcasts with several handlers, a
    message handled on another module's resource (gone with it, back with it), one whose
    resource is taken by a newcomer of that name, a registration refused half-way."""
    from tca.errors import Refused
    from tca.router import transport
    from tca.router.registry import Registry
    from tca.router.routes import RouteSync

    if not transport.native_available():
        pytest.skip("router/_native is not built")
    from tca.protocol import router_config

    port = procs.free_port()
    s = transport.open_router(router_config(f"tcp/127.0.0.1:{port}", transport.ConfigPairs()), native=True)
    try:
        reg = Registry(s.new_cell)
        sync = RouteSync(reg, s.lane)
        assert sync.all() == []
        n = iter(range(1000))

        def register(module, specs, formats=(), resources=()):
            try:
                reg.add_module(module, f"i{next(n)}")
                for name, text in formats:
                    reg.define_format(name, text, module)
                for r in resources:
                    reg.set_resource(module, r, 1)
                for spec in specs:
                    mdef = reg.define(spec, module)
                    if spec.get("handle", True):
                        reg.bind(module, mdef, spec.get("resource"))
            finally:  # as central does: what registered before a refusal stays
                sync.touch_module(module, [sp.get("name") for sp in specs], resources)

        def gone(module):
            reg.remove_module(module)
            sync.touch_module(module)

        def table():
            """The lane's table, checked against a full rebuild's."""
            got = s.lane.lane_routes()
            RouteSync(reg, s.lane).all()
            assert s.lane.lane_routes() == got
            return got

        register("a", [{"name": "a.add", "format": "P", "reply_format": "int"}, {"name": "a.go", "class": "goal"}],
                 formats=[("P", "{x: int, y: int}")])
        register("b", [{"name": "tick", "class": "broadcast", "format": "P"},
                       {"name": "b.ask", "resource": "a"},  # on a's resource
                       {"name": "b.slow", "resource": "e"}], resources=["e"])
        register("c", [{"name": "tick", "class": "broadcast", "format": "P"}])
        register("d", [{"name": "d.ref", "format": "P", "handle": False}])  # defined, not handled
        t = table()
        assert set(t) == {"a.add", "tick", "b.ask", "b.slow"}
        assert t["tick"][0] == "broadcast" and t["tick"][3] == [("b", "b"), ("c", "c")]
        assert t["b.ask"][3] == [("b", "a")] and t["b.slow"][3] == [("b", "e")]
        assert t["a.add"][:3] == ("query", reg.messages["a.add"].format.text, "int")
        gone("a")  # b.ask loses its resource: Python answers it
        assert set(table()) == {"tick", "b.slow"}
        register("a", [{"name": "a.add", "format": "P", "reply_format": "int"}])  # and back
        assert set(table()) == {"a.add", "tick", "b.ask", "b.slow"}
        register("e", [])  # takes its name back: b.slow moves to b's own resource
        assert table()["b.slow"][3] == [("b", "b")]
        with pytest.raises(Refused):  # refused half-way: the first message stays registered
            register("f", [{"name": "f.one"}, {"name": "tick", "class": "query"}])
        assert set(table()) == {"a.add", "tick", "b.ask", "b.slow", "f.one"}
        gone("b")
        t = table()
        assert set(t) == {"a.add", "tick", "f.one"} and t["tick"][3] == [("c", "c")]
        gone("c")
        assert set(table()) == {"a.add", "f.one"} and s.lane.lane_stats()["routes"] == 2
    finally:
        s.close()


def test_reply_keys_are_the_senders_and_bounded(monkeypatch):
    """reply_key(sender, name) is tca/central/by/<sender>/msg/<name> on both backends; the
    zenoh-python one keeps its declared keys in a bounded LRU and undeclares those
    pushed out once their grace has passed."""
    from tca.protocol import router_config
    from tca.router import transport

    monkeypatch.setattr(transport, "REPLY_KEYS", 2)
    monkeypatch.setattr(transport, "KEY_GRACE", 0.0)
    s = transport.open_router(router_config(f"tcp/127.0.0.1:{procs.free_port()}", transport.ConfigPairs()),
                              native=False)
    try:
        k = s.reply_key("asker", "add")
        assert str(k) == "tca/central/by/asker/msg/add" and s.reply_key("asker", "add") is k
        s.reply_key("b", "add")
        s.reply_key("asker", "add")  # used again: the newest
        s.reply_key("c", "add")  # pushes out b's
        assert list(s._keys) == [("asker", "add"), ("c", "add")]
        s.reply_key("d", "add")  # pushes out asker's (with no grace, each is undeclared at once)
        assert list(s._keys) == [("c", "add"), ("d", "add")] and len(s._retired) == 0
    finally:
        s.close()
    if transport.native_available():
        n = transport.open_router(router_config(f"tcp/127.0.0.1:{procs.free_port()}", transport.ConfigPairs()),
                                  native=True)
        try:
            assert n.reply_key("asker", "add") == "tca/central/by/asker/msg/add"
        finally:
            n.close()


def test_session_flag_picks_the_backend(tmp_path):
    from tca.sdk import Module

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


def test_lane_checks_arrays_of_numbers_without_values(central, module_factory):
    """The lane checks a body's shape only (Format::validate): arrays of numbers with NaN
    cells, as the rover's map windows have, stay in the fast lane both ways (before, the
    lane built a JSON value per element, and JSON has no NaN: such bodies went to Python)."""
    import numpy as np

    from tca.errors import DataError

    fmt = "{n: int, a: <float:n>}"
    srv = module_factory("arrays")

    @srv.handler("arrays.echo", format=fmt, reply_format=fmt, arrays="numpy")
    def echo(x):
        return {"n": x["n"], "a": x["a"]}

    srv.connect()
    procs.wait_for(lambda: procs.central_has(central.address, "arrays.echo"), 20, "arrays to register")
    with module_factory("asker") as m:
        before = stats(m)
        a = np.arange(100_000, dtype=np.float32)
        a[::7] = np.nan
        back = m.query("arrays.echo", {"n": a.size, "a": a}, arrays="numpy")
        assert np.array_equal(back["a"], a, equal_nan=True)
        after = stats(m)
        assert after["fast"] - before["fast"] == 1 and after["lane"]["slow"] == before["lane"]["slow"]
        with pytest.raises(DataError):
            m.query("arrays.echo", {"n": 3, "a": [1.0, 2.0]})  # the SDK refuses to send it
