"""Central's tap (PROTOCOL.md §16): ctl/tap publishes a copy of each routed message whose
name matches on tca/tap/<module>/<id>, on both sessions (the native one's fast lane
too); nothing is published without a tap; a tapper's taps go with its registration;
limits; a secured central lets only operators tap."""
from __future__ import annotations

import json
import secrets
import threading
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from tca.errors import Denied, Refused
from tca.protocol import client_config
from tca.sdk import Module
from tca.tap import Tap, TapRecord, pack_record, unpack_record
from tca.router.limits import MAX_TAPS, MAX_TAPS_PER_MODULE
from tca.router.transport import native_available
from tca.tools import procs

SESSIONS = ["python"] + (["native"] if native_available() else [])


class Central:
    def __init__(self, tmp: Path, session: str, extra: tuple[str, ...] = ()) -> None:
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.proc = procs.start_central(self.port, self.db, log=tmp / "central.log",
                                        extra=["--session", session, *extra])
        self.modules: list[Module] = []

    def module(self, name: str, **kw: object) -> Module:
        m = Module(name, connect=self.address, timeout=10, **kw)  # type: ignore[arg-type]
        self.modules.append(m)
        return m

    def stop(self) -> None:
        for m in reversed(self.modules):
            m.close()
        procs.stop(self.proc)
        procs.close_probes()


@pytest.fixture(params=SESSIONS)
def central(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Central]:
    c = Central(tmp_path, request.param)
    try:
        yield c
    finally:
        c.stop()


def _serve(c: Central) -> Module:
    srv = c.module("tapsrv")

    @srv.handler("tp.echo", cls="query", format="{x: int, s: string}", reply_format="int")
    def echo(v: dict) -> int:
        return v["x"] + 1

    @srv.handler("tp.note", cls="inform", format="double")
    def note(v: float) -> None:
        return None

    @srv.handler("other.q", cls="query", format="int", reply_format="int")
    def other(v: int) -> int:
        return v

    srv.connect()
    procs.wait_for(lambda: procs.central_has(c.address, "other.q"), 20, "tapsrv to register")
    return srv


def _records(tap: Tap, n: int, timeout: float = 10.0) -> list[TapRecord]:
    out: list[TapRecord] = []
    procs.wait_for(lambda: (lambda r: r is not None and out.append(r) is None)(tap.get(0.05)) and len(out) >= n,
                   timeout, f"{n} tap records")
    return out


def test_record_codec_round_trips() -> None:
    payload, att = pack_record(b"\x02hdr", {"event": "done", "ts": 1.5, "name": "a"}, b"data", b"rep")
    header, meta, data, reply = unpack_record(payload, att)
    assert (header, data, reply) == (b"\x02hdr", b"data", b"rep")
    assert meta["size"] == 4 and meta["reply_size"] == 3
    payload, att = pack_record(b"", {"event": "sent"}, b"")
    assert unpack_record(payload, att)[3] is None
    with pytest.raises(ValueError, match="not a tap record"):
        unpack_record(b"", b"\x07")


def test_tap_sees_queries_and_informs_with_replies(central: Central) -> None:
    _serve(central)
    cli = central.module("tapcli").connect()
    watcher = central.module("tapwatch").connect()
    with Tap(watcher, "tp.*") as tap:
        assert tap.key == f"tca/tap/tapwatch/{tap.id}"
        assert cli.query("tp.echo", {"x": 41, "s": "hi"}) == 42
        cli.inform("tp.note", 2.5)
        assert cli.query("other.q", 7) == 7  # not matched
        recs = _records(tap, 2)
        by = {r.name: r for r in recs}
        q = by["tp.echo"]
        assert (q.cls, q.sender, q.handler, q.outcome, q.event) == ("query", "tapcli", "tapsrv", "ok", "done")
        assert q.decoded() == {"x": 41, "s": "hi"} and q.decoded_reply() == 42
        assert q.format == "{x: int, s: string}" and q.reply_format == "int"
        h = q.parsed_header()
        assert (h.sender, h.name, h.cls) == ("tapcli", "tp.echo", 1)
        assert q.latency_ms is not None and q.latency_ms >= 0 and q.ts > 0
        n = by["tp.note"]
        assert n.cls == "inform" and n.decoded() == 2.5 and n.reply is None and n.outcome == "ok"
        assert tap.get(0.5) is None  # other.q never came
        # many: all of them arrive (nothing lost on loopback at this rate), through the fast lane too
        for i in range(50):
            cli.query("tp.echo", {"x": i, "s": ""})
        got = _records(tap, 50)
        assert sorted(r.decoded()["x"] for r in got) == list(range(50))
    stats = cli.modules()
    assert stats["taps"] == []  # untapped on exit
    if central.proc.args and "native" in central.proc.args:
        assert stats["stats"]["lane"]["fast"] >= 50  # those went through the fast lane


def test_no_replies_tap_publishes_when_sent(central: Central) -> None:
    _serve(central)
    cli = central.module("tapcli").connect()
    watcher = central.module("tapwatch").connect()
    with Tap(watcher, "tp.**", replies=False) as tap:
        cli.query("tp.echo", {"x": 1, "s": "a"})
        (r,) = _records(tap, 1)
        assert r.event == "sent" and r.outcome is None and r.reply is None and r.decoded() == {"x": 1, "s": "a"}


def test_nothing_is_published_without_a_tap(central: Central) -> None:
    _serve(central)
    cli = central.module("tapcli").connect()
    watcher = central.module("tapwatch").connect()
    seen: list[tuple[str, str, int, bytes]] = []  # key, event, message id, data: a failure says which

    def on_sample(sample: zenoh.Sample) -> None:
        _, meta, data, _ = unpack_record(bytes(sample.payload), bytes(sample.attachment or b""))
        seen.append((str(sample.key_expr), meta["event"], meta["id"], data))

    s = zenoh.open(client_config(central.address))
    try:
        sub = s.declare_subscriber("tca/tap/**", on_sample)
        for i in range(20):
            cli.query("tp.echo", {"x": i, "s": ""})
        with Tap(watcher, "tp.echo") as tap:
            cli.query("tp.echo", {"x": 1, "s": ""})
            (tapped,) = _records(tap, 1)
        assert cli.modules()["taps"] == []  # the untap landed before the next messages
        procs.wait_for(lambda: len(seen) >= 1, 5, "the raw subscriber to see the one record")
        for i in range(20):  # untapped again
            cli.query("tp.echo", {"x": i, "s": ""})
        threading.Event().wait(0.5)
        # every record is the one tapped message (a transport may deliver one twice; no
        # message routed while nothing tapped may be published at all)
        assert {(k, ev, mid) for k, ev, mid, _ in seen} == {(tap.key, "done", tapped.id)}, seen
        sub.undeclare()
    finally:
        s.close()


def test_a_dead_tappers_taps_are_dropped(central: Central) -> None:
    _serve(central)
    cli = central.module("tapcli").connect()
    script = ("import sys, time; from tca.sdk import Module; from tca.tap import Tap\n"
              f"m = Module('deadtap', connect={central.address!r}).connect()\n"
              "t = Tap(m, '**').open(); print('tapping', flush=True); time.sleep(60)\n")
    proc = procs.start_python(["-c", script], address=central.address)
    try:
        procs.wait_for(lambda: len(cli.modules()["taps"]) == 1, 20, "the subprocess to tap")
        assert cli.modules()["taps"][0]["module"] == "deadtap"
        procs.stop(proc, sig=9)
        procs.wait_for(lambda: cli.modules()["taps"] == [], 10, "the dead tapper's tap to go")
    finally:
        procs.stop(proc, sig=9)
    # and one that unregisters (closes) takes its taps with it
    w = central.module("tapwatch").connect()
    Tap(w, "**").open()
    assert len(cli.modules()["taps"]) == 1
    w.close()
    procs.wait_for(lambda: cli.modules()["taps"] == [], 10, "the closed tapper's tap to go")


def test_tap_limits_and_errors(central: Central) -> None:
    w = central.module("tapwatch").connect()
    taps = [Tap(w, f"a{i}.**").open() for i in range(MAX_TAPS_PER_MODULE)]
    with pytest.raises(Refused, match="MAX_TAPS_PER_MODULE"):
        Tap(w, "b.**").open()
    taps.pop().close()
    Tap(w, "b.**").open()  # room again
    with pytest.raises(Refused, match="bad tap pattern"):
        Tap(w, "a..b").open()
    with pytest.raises(Refused, match="has no tap"):
        w.untap(10**6)
    # the tapper must be registered: a bare session's tap is refused
    s = zenoh.open(client_config(central.address))
    try:
        (r,) = list(s.get("tca/central/by/ghost/ctl/tap", payload=json.dumps({"pattern": "**"}).encode(),
                          timeout=5))
        assert r.err is not None and json.loads(r.err.payload.to_bytes())["kind"] == "refused"
    finally:
        s.close()
    # in all: MAX_TAPS
    others = [central.module(f"tapw{i}").connect() for i in range(MAX_TAPS // MAX_TAPS_PER_MODULE)]
    held = MAX_TAPS_PER_MODULE
    try:
        for m in others:
            for i in range(MAX_TAPS_PER_MODULE):
                if held >= MAX_TAPS:
                    break
                Tap(m, f"x{i}").open()
                held += 1
        with pytest.raises(Refused, match="MAX_TAPS ="):
            Tap(others[-1], "y").open()
    finally:
        for m in others:
            m.close()


def test_secured_central_lets_only_operators_tap(tmp_path: Path) -> None:
    import os

    pw = {u: secrets.token_hex(8) for u in ("operator", "battery")}
    conf = tmp_path / "tca.toml"
    conf.write_text(f"""
[access]
[access.modules.operator]
password = "{pw['operator']}"
names = ["operator", "tca-cli-*"]
bb_write = ["**"]
role = "operator"
[access.modules.battery]
password = "{pw['battery']}"
bb_write = ["hero.battery.*"]
""")
    old = {k: os.environ.get(k) for k in ("TCA_USER", "TCA_PASSWORD")}
    os.environ["TCA_USER"], os.environ["TCA_PASSWORD"] = "operator", pw["operator"]
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    try:
        proc = procs.start_central(port, tmp_path / "c.db", log=tmp_path / "c.log", extra=["--config", str(conf)])
    finally:
        procs.close_probes()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    mods: list[Module] = []
    try:
        bat = Module("battery", connect=address, user="battery", password=pw["battery"], timeout=5)
        mods.append(bat)

        @bat.handler("battery.level", cls="query", reply_format="double")
        def level(_: None) -> float:
            return 0.5

        bat.connect()
        with pytest.raises(Denied, match="operator"):
            Tap(bat, "**").open()
        op = Module("operator", connect=address, user="operator", password=pw["operator"], timeout=5)
        mods.append(op)
        op.connect()
        with Tap(op, "battery.*") as tap:
            assert op.query("battery.level") == 0.5
            (r,) = _records(tap, 1)
            assert r.sender == "operator" and r.decoded_reply() == 0.5
    finally:
        for m in mods:
            m.close()
        procs.stop(proc)


# -- formats stored with the message log (issue #16, router/msglog.py) -------------------------

def test_message_formats_keep_history_and_dedupe(tmp_path: Path) -> None:
    import sqlite3

    from tca.router.msglog import MessageLog, format_at, read_formats

    db = tmp_path / "log.db"
    conn = sqlite3.connect(db)
    log = MessageLog(conn)
    log.append_format((100.0, "p", "query", "Pt", "double", {"Pt": "{x: double}"}, "a"))
    log.append_format((101.0, "p", "query", "Pt", "double", {"Pt": "{x: double}"}, "b"))  # same: no row
    log.flush()
    conn.close()
    conn = sqlite3.connect(db)  # central restarted: the same definition again, then a new one
    log = MessageLog(conn)
    log.append_format((200.0, "p", "query", "Pt", "double", {"Pt": "{x: double}"}, "a"))
    log.append_format((300.0, "p", "query", "int", "", {}, "c"))
    log.flush()
    rows = read_formats(str(db))["p"]
    assert [(r["ts"], r["format"], r["defined_by"]) for r in rows] == [(100.0, "Pt", "a"), (300.0, "int", "c")]
    assert rows[0]["named"] == {"Pt": "{x: double}"}
    fm = read_formats(str(db))
    assert format_at(fm, "p", 50.0)["format"] == "Pt" and format_at(fm, "p", 299.0)["format"] == "Pt"
    assert format_at(fm, "p", 300.0)["format"] == "int" and format_at(fm, "q", 1.0) is None
    assert read_formats(str(tmp_path / "nothing.db")) == {} if (tmp_path / "nothing.db").touch() is None else False


def test_central_writes_definitions_to_the_log(tmp_path: Path) -> None:
    from tca.router.msglog import read_formats, read_log

    c = Central(tmp_path, "python", ("--log-data",))
    try:
        srv = c.module("fmtsrv")
        srv.define_format("Pt", "{x:double,y:double}")

        @srv.handler("fmt.range", cls="query", format="Pt", reply_format="double")
        def rng(p: dict) -> float:
            return p["x"]

        srv.connect()
        cli = c.module("fmtcli").connect()
        assert cli.query("fmt.range", {"x": 3.0, "y": 4.0}) == 3.0
        procs.wait_for(lambda: any(r["name"] == "fmt.range" for r in read_log(str(c.db))), 10, "the log row")
    finally:
        c.stop()
    (row,) = read_formats(str(c.db))["fmt.range"]
    assert (row["class"], row["format"], row["reply_format"], row["defined_by"]) == \
        ("query", "Pt", "double", "fmtsrv")
    assert row["named"] == {"Pt": "{x: double, y: double}"}
    (logged,) = [r for r in read_log(str(c.db)) if r["name"] == "fmt.range"]
    from tca.formats import FormatRegistry

    reg = FormatRegistry()
    for n, t in row["named"].items():
        reg.define(n, t)
    assert reg.compile(row["format"]).decode(bytes.fromhex(logged["data"])) == {"x": 3.0, "y": 4.0}
    assert row["ts"] <= logged["ts"]


def test_a_tap_is_made_again_after_central_restarts(tmp_path: Path) -> None:
    c = Central(tmp_path, "auto")
    try:
        _serve(c)
        cli = c.module("tapcli").connect()
        watcher = c.module("tapwatch").connect()
        with Tap(watcher, "tp.echo") as tap:
            cli.query("tp.echo", {"x": 1, "s": ""})
            _records(tap, 1)
            first = tap.id
            procs.stop(c.proc)
            c.proc = procs.start_central(c.port, c.db, log=tmp_path / "central2.log")
            procs.wait_for(lambda: tap.retaps == 1, 30, "the tap to be made again")
            procs.wait_for(lambda: procs.central_has(c.address, "tp.echo"), 20, "tapsrv to register again")
            procs.wait_for(lambda: cli.query("tp.echo", {"x": 2, "s": ""}) == 3, 20, "a query to pass")
            recs = _records(tap, 1)
            assert recs[0].decoded()["x"] == 2 and tap.key == f"tca/tap/tapwatch/{tap.id}"
            del first
    finally:
        c.stop()


def test_a_stalled_subscriber_never_holds_routing_up(central: Central) -> None:
    """The tapper's subscriber blocks in its callback; central's records to it are dropped
    (congestion control drop) while routing goes on at full speed."""
    import time

    srv = central.module("bigsrv")

    @srv.handler("big.echo", cls="query", format="string", reply_format="int")
    def echo(v: str) -> int:
        return len(v)

    srv.connect()
    procs.wait_for(lambda: procs.central_has(central.address, "big.echo"), 20, "bigsrv to register")
    cli = central.module("bigcli").connect()
    watcher = central.module("tapwatch").connect()
    release = threading.Event()
    out = watcher.tap("big.*", replies=True)
    got: list[int] = []
    sub = watcher.session.declare_subscriber(out["key"], lambda sample: (got.append(1), release.wait(60)))
    blob = "x" * 200_000
    try:
        t = time.monotonic()
        for _i in range(300):  # 60 MB through the tap, none of it read
            assert cli.query("big.echo", blob) == len(blob)
        took = time.monotonic() - t
        assert took < 60, f"300 queries took {took:.1f} s with a stalled tap subscriber"
        assert got, "no record reached the subscriber: the test stalled nothing"
    finally:
        release.set()
        sub.undeclare()
