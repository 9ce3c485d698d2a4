"""PROTOCOL.md matches central's behaviour (issue #16, item 3), checked on a real central
on both sessions (zenoh-python, and the native one with its fast lane): the kinds a
handler may answer with (§7, §12), a handler's own timeout text, a delivery that ends
without a reply (§8), version errors (§3, §11), canonical formats in describe (§5), the
shape of a ctl/modules entry, senders that never registered (§2), unregister failing
what is pending (§5), unknown operations (§5, §9), set's format label and bounds (§9),
a broadcast nobody handles (§4)."""
from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any, Iterator

import pytest
import zenoh

from tca.errors import HandlerFailed, ModuleDied, NoHandler, TcaError, Timeout, UnknownMessage
from tca.protocol import (HANDLER_KINDS, client_config, error_payload, key_alive, key_ctl, key_handle,
                              key_msg, pack_header)
from tca.sdk import Module
from tca.router.transport import native_available
from tca.tools import procs

SESSIONS = ["python"] + (["native"] if native_available() else [])


def _s(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _unstr(raw: bytes) -> str:
    (n,) = struct.unpack_from("<I", raw)
    return raw[4:4 + n].decode()


class Raw:
    """A module written on bare zenoh: its handler answers whatever the test asks for
    (the data names it): an error of that kind, no reply at all, or nothing yet."""

    def __init__(self, address: str, name: str = "rawmod") -> None:
        self.name = name
        self.s = zenoh.open(client_config(address))
        self.token = self.s.liveliness().declare_token(key_alive(name, "i1"))
        self.held: list[Any] = []
        self.q = self.s.declare_queryable(key_handle(name), zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, q: Any) -> None:
        what = _unstr(q.payload.to_bytes())
        if what == "drop":  # end the delivery without a reply
            q.drop()
            return
        if what == "hold":  # never answer while the test runs
            self.held.append(q)
            return
        if what == "bare":
            q.reply_err(b"something broke")
        elif what == "ok":
            q.reply(q.key_expr, _s("fine"))
        else:
            kind = what.removeprefix("kind:")
            q.reply_err(error_payload(kind, f"raw says {kind or 'nothing'}", module=self.name))
        q.drop()

    def ctl(self, op: str, req: dict[str, Any]) -> dict[str, Any]:
        for r in self.s.get(key_ctl(op, self.name), payload=json.dumps(req).encode(), timeout=5):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
            return {"error": json.loads(r.err.payload.to_bytes())}
        raise AssertionError(f"no answer to ctl/{op}")

    def register(self) -> None:
        out = self.ctl("register", {"protocol": 2, "module": self.name, "instance": "i1", "messages": [
            {"name": "raw.q", "class": "query", "format": "string", "reply_format": "string"}]})
        assert out.get("ok"), out

    def close(self) -> None:
        self.held.clear()
        self.s.close()


class Central:
    def __init__(self, tmp: Path, session: str) -> None:
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.session = session
        self.proc = procs.start_central(self.port, self.db, log=tmp / "central.log", extra=["--session", session])
        self.closers: list[Any] = []

    def module(self, name: str) -> Module:
        m = Module(name, connect=self.address, timeout=10)
        self.closers.append(m)
        return m

    def raw(self) -> Raw:
        r = Raw(self.address)
        self.closers.append(r)
        r.register()
        procs.wait_for(lambda: procs.central_has(self.address, "raw.q"), 20, "the raw module to register")
        return r

    def get(self, key: str, body: bytes, attachment: bytes | None = None) -> tuple[bool, Any]:
        s = zenoh.open(client_config(self.address))
        try:
            for r in s.get(key, payload=body, attachment=attachment, timeout=5):
                if r.ok is not None:
                    return True, r.ok.payload.to_bytes()
                return False, json.loads(r.err.payload.to_bytes())
        finally:
            s.close()
        raise AssertionError(f"no answer on {key}")

    def stop(self) -> None:
        for c in reversed(self.closers):
            c.close()
        procs.stop(self.proc)
        procs.close_probes()


@pytest.fixture(params=SESSIONS)
def central(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Central]:
    c = Central(tmp_path, request.param)
    try:
        yield c
    finally:
        c.stop()


# -- §7, §12: the kinds a handler may answer with -------------------------------------------------

def test_handler_kinds_pass_on_and_others_become_handler_failed(central: Central) -> None:
    central.raw()
    cli = central.module("asker").connect()
    for kind in sorted(HANDLER_KINDS - {"timeout"}):
        with pytest.raises(TcaError) as ei:
            cli.query("raw.q", f"kind:{kind}")
        assert getattr(ei.value, "kind", None) == kind, (kind, ei.value)
        assert f"raw says {kind}" in str(ei.value)
    for kind in ("not_found", "no_such_kind", "", "internal", "inconsistent"):
        with pytest.raises(HandlerFailed) as ei:
            cli.query("raw.q", f"kind:{kind}")
        text = str(ei.value)
        assert f"raw says {kind or 'nothing'}" in text and f"kind {kind!r}" in text, text
    with pytest.raises(HandlerFailed, match="something broke"):
        cli.query("raw.q", "bare")
    assert cli.query("raw.q", "ok") == "fine"
    if central.session == "native":
        assert cli.modules()["stats"]["lane"]["fast"] >= 10  # these went through the fast lane


def test_a_handlers_timeout_keeps_its_text(central: Central) -> None:
    central.raw()
    cli = central.module("asker").connect()
    with pytest.raises(Timeout) as ei:
        cli.query("raw.q", "kind:timeout", timeout=5)
    assert "answered timeout: raw says timeout" in str(ei.value), str(ei.value)
    assert "no answer within" not in str(ei.value)


# -- §8: a delivery that ends without a reply ------------------------------------------------------

def test_a_delivery_ended_without_a_reply_is_handler_failed_and_the_module_stays(central: Central) -> None:
    central.raw()
    cli = central.module("asker").connect()
    t = time.monotonic()
    with pytest.raises(HandlerFailed, match="ended the delivery without a reply"):
        cli.query("raw.q", "drop", timeout=8)
    assert time.monotonic() - t < 5
    mods = {m["name"] for m in cli.modules()["modules"]}
    assert "rawmod" in mods
    assert cli.query("raw.q", "ok") == "fine"  # and it still handles


def test_unregister_fails_pending_with_module_died(central: Central) -> None:
    raw = central.raw()
    cli = central.module("asker").connect()
    pending = cli.query_async("raw.q", "hold", timeout=8)
    procs.wait_for(lambda: bool(raw.held), 10, "the delivery to reach the raw module")
    assert raw.ctl("unregister", {"module": "rawmod", "instance": "i1"}) == {"ok": True}
    with pytest.raises(ModuleDied, match="it closed"):
        pending.result(5)


# -- §3, §11: versions -----------------------------------------------------------------------------

def test_unsupported_versions(central: Central) -> None:
    central.raw()
    hdr = bytearray(pack_header(1, 1, b"bare", b"raw.q"))
    hdr[0] = 3
    ok, err = central.get(key_msg("bare", "raw.q"), _s("ok"), bytes(hdr))
    assert not ok and err["kind"] == "bad_request" and "central speaks 2" in err["message"]
    ok, err = central.get(key_ctl("register", "old"), json.dumps(
        {"protocol": 1, "module": "old", "instance": "x"}).encode())
    assert not ok and err["kind"] == "refused" and "speaks 2" in err["message"]


# -- §5: what a registration's instance, lang and pid may be ---------------------------------------

BAD_REGISTRATION_FIELDS: list[tuple[str, Any, str]] = [
    ("instance", "a/b", "instance 'a/b' must be"), ("instance", "*", "key chunk"), ("instance", "x" * 65, "at most 64"),
    ("instance", 7, "must be a string"), ("lang", "l" * 10_000, "characters)"), ("lang", "c c", "lang 'c c'"),
    ("lang", ["python"], "lang ['python']"), ("pid", -1, "pid -1"), ("pid", 2**40, "2^31"), ("pid", "42", "pid '42'"),
    ("pid", True, "pid True")]


def test_a_registrations_instance_lang_and_pid_are_checked(central: Central) -> None:
    for field, value, said in BAD_REGISTRATION_FIELDS:
        body = {"protocol": 2, "module": "boundmod", "instance": "i1", field: value}
        ok, err = central.get(key_ctl("register", "boundmod"), json.dumps(body).encode())
        assert not ok and err["kind"] == "refused" and said in err["message"], (field, value, err)
        assert len(err["message"]) < 400, err  # a huge value is named, never echoed whole
    asker = central.module("asker").connect()
    assert "boundmod" not in {m["name"] for m in asker.modules()["modules"]}
    # what it defines: resource names and capacities, names without a newline at the end
    for field, value, said in [("resources", [{"name": "a b", "capacity": 1}], "bad resource name 'a b'"),
                               ("resources", [{"name": "x" * 200}], "bad resource name 'xxx"),
                               ("resources", [{"name": "boundres", "capacity": 100_001}], "from 1 to 100000"),
                               ("messages", [{"name": "bound.q\n", "class": "query"}], "bad message name"),
                               ("formats", {"F" * 129: "int"}, "over central's limit of 128")]:
        body = {"protocol": 2, "module": "boundmod", "instance": "i1", field: value}
        ok, err = central.get(key_ctl("register", "boundmod"), json.dumps(body).encode())
        assert not ok and err["kind"] == "refused" and said in err["message"], (field, value, err)
        assert len(err["message"]) < 400, err
    # the good ones are kept as sent
    raw = zenoh.open(client_config(central.address))
    try:
        token = raw.liveliness().declare_token(key_alive("dotmod", "run.7-a_b"))
        ok, _ = central.get(key_ctl("register", "dotmod"), json.dumps(
            {"protocol": 2, "module": "dotmod", "instance": "run.7-a_b", "lang": "c++", "pid": 4242}).encode())
        assert ok
        (entry,) = [m for m in asker.modules()["modules"] if m["name"] == "dotmod"]
        assert (entry["instance"], entry["lang"], entry["pid"]) == ("run.7-a_b", "c++", 4242)
        token.undeclare()
    finally:
        raw.close()


# -- §2: a sender needs no registration ------------------------------------------------------------

def test_an_unregistered_sender_without_a_token_may_send(central: Central) -> None:
    central.raw()
    ok, body = central.get(key_msg("bare", "raw.q"), _s("ok"), pack_header(1, 1, b"bare", b"raw.q"))
    assert ok and _unstr(body) == "fine"


# -- §5: describe and modules ----------------------------------------------------------------------

def test_describe_and_modules_show_canonical_formats_and_the_entry_shape(central: Central) -> None:
    srv = central.module("shaper")
    srv.define_format("Pt", "{x:double,y:double}")

    @srv.handler("shape.q", cls="query", format="{p:Pt,n:[int:2,3]}", reply_format="Pt")
    def q(v: dict) -> dict:
        return v["p"]

    srv.connect()
    cli = central.module("asker").connect()
    d = cli.describe("shape.q")
    assert d["format"] == "{p: Pt, n: [int:2,3]}" and d["reply_format"] == "Pt"
    assert d["formats"]["Pt"] == "{x: double, y: double}"
    mods = cli.modules()
    (msg,) = [m for m in mods["messages"] if m["name"] == "shape.q"]
    assert msg["format"] == "{p: Pt, n: [int:2,3]}"
    assert set(msg) == {"name", "class", "format", "reply_format", "defined_by", "handlers"}
    (entry,) = [m for m in mods["modules"] if m["name"] == "shaper"]
    assert set(entry) == {"name", "instance", "pid", "lang", "connected_at", "handles", "in_flight", "resources"}
    assert entry["handles"] == ["shape.q"] and entry["lang"] == "python"
    assert set(entry["resources"][0]) == {"name", "owner", "capacity", "in_use", "queued", "handled",
                                          "reserved_by", "refused"}
    assert "taps" in mods and set(mods) >= {"modules", "messages", "formats", "resources", "stats"}
    assert cli.query("shape.q", {"p": {"x": 1.0, "y": 2.0}, "n": [[1, 2, 3], [4, 5, 6]]}) == {"x": 1.0, "y": 2.0}
    ok, err = central.get(key_msg("bare", "shape.q"), b"\x00", pack_header(1, 1, b"bare", b"shape.q"))
    assert not ok and err["kind"] == "bad_data" and "{p: Pt, n: [int:2,3]}" in err["message"]


# -- §5, §9: unknown operations --------------------------------------------------------------------

def test_unknown_operations_are_bad_request_everywhere(central: Central) -> None:
    cli = central.module("asker").connect()
    for key in (key_ctl("nosuch", "asker"), key_ctl("nosuch"), "tca/central/by/asker/bb/nosuch",
                "tca/central/by/asker/task/nosuch"):
        ok, err = central.get(key, b"{}")
        assert not ok and err["kind"] == "bad_request" and "nosuch" in err["message"], (key, err)
    ok, err = central.get(key_ctl("register"), b"{}")  # known, but needs a module
    assert not ok and err["kind"] == "refused"
    del cli


# -- §9: set's format, bounds ----------------------------------------------------------------------

def test_set_format_is_a_label_and_a_fact_pins_bounds(central: Central) -> None:
    cli = central.module("asker").connect()
    fact = cli.bb.set("conf.label", "not a number", format="double")
    assert fact.format == "double" and fact.value == "not a number"
    cli.bb.set("conf.speed", 0.3)
    cli.bb.constrain("conf.speed <= 0.5")
    b = cli.bb.bounds("conf.speed")
    lo, hi = (b["lo"], b["hi"]) if isinstance(b, dict) else b
    assert lo == hi == 0.3
    cli.bb.constrain("conf.free <= 2")
    b = cli.bb.bounds("conf.free")
    lo, hi = (b["lo"], b["hi"]) if isinstance(b, dict) else b
    assert lo is None and hi == 2


# -- §4: a broadcast nobody handles ----------------------------------------------------------------

def test_a_broadcast_nobody_handles_is_no_handler(central: Central) -> None:
    cli = central.module("asker")
    cli.define("nobody.tick", cls="broadcast", format="int")
    cli.connect()
    with pytest.raises(NoHandler):
        cli.broadcast("nobody.tick", 1)
    with pytest.raises(UnknownMessage):
        cli.broadcast("never.defined", 1)
