"""The running system from the shell (issue #16): `tca call`, `tca broadcast`, `tca describe`,
`tca echo`, `tca record` / `tca replay` (MCAP, read back with mcap's own reader) and the
decoded data of `tca log`, against real centrals on free loopback ports and a module in
this process."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from tca.sdk import Module
from tca.tools import procs
from tca.tools.cli import cli_module_name

REPO = procs.REPO
# central's session as `tca central` picks it (native when built; TCA_NATIVE=0 for zenoh-python)
CENTRAL_ENV: dict[str, str] = {}


class System:
    """A central with --log-data and module ``shell`` handling a query (named struct format,
    reply format), an inform, a broadcast and a failing query; it keeps what it received."""

    def __init__(self, tmp: Path, name: str = "central") -> None:
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / f"{name}.db"
        self.proc = procs.start_central(self.port, self.db, log=tmp / f"{name}.log", extra=["--log-data"],
                                        env=CENTRAL_ENV)
        self.got: list[tuple[str, Any]] = []
        self.lock = threading.Lock()
        m = self.module = Module("shell", connect=self.address)
        m.define_format("Point", "{x: double, y: double}")

        @m.handler("shell.range", format="Point", reply_format="double")
        def rng(p: dict[str, float]) -> float:
            self._got("shell.range", p)
            return (p["x"] ** 2 + p["y"] ** 2) ** 0.5

        @m.handler("shell.note", cls="inform", format="string")
        def note(s: str) -> None:
            self._got("shell.note", s)

        @m.handler("shell.tick", cls="broadcast", format="{int, <double:1>}")
        def tick(v: Any) -> None:
            self._got("shell.tick", v)

        @m.handler("shell.fail", format="int", reply_format="int")
        def fail(v: int) -> int:
            raise ValueError(f"no {v}")

        @m.handler("other.ping", cls="inform")
        def other(_: Any = None) -> None:
            self._got("other.ping", None)

        m.connect()

    def _got(self, name: str, value: Any) -> None:
        with self.lock:
            self.got.append((name, value))

    def received(self, name: str) -> list[Any]:
        with self.lock:
            return [v for n, v in self.got if n == name]

    def close(self) -> None:
        try:
            self.module.close()
        finally:
            procs.stop(self.proc)
            procs.close_probes()

    def taps(self) -> list[dict[str, Any]]:
        snap = self.module.modules()
        return list(snap.get("taps", []))


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[System]:
    s = System(tmp_path_factory.mktemp("shell"))
    try:
        yield s
    finally:
        s.close()


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("TCA_CENTRAL", None)
    return env


def tca(*args: str, system: System | None = None, check: int | None = None,
        timeout: float = 60, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    conn = ["--connect", system.address] if system is not None else []
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", *args, *conn], capture_output=True, text=True,
                       env=_env(), cwd=str(REPO), timeout=timeout, input=stdin)
    if check is not None:
        assert r.returncode == check, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    return r


def spawn(*args: str, system: System) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "tca.tools.cli", *args, "--connect", system.address],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=str(REPO),
                            start_new_session=True)


def wait_tapping(system: System, proc: subprocess.Popen[str], timeout: float = 20.0) -> None:
    me = cli_module_name(proc.pid)
    procs.wait_for(lambda: proc.poll() is not None or any(t["module"] == me for t in system.taps()), timeout,
                   f"{me} to tap central")
    assert proc.poll() is None, proc.communicate()


def finish(proc: subprocess.Popen[str], timeout: float = 30.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        procs.stop(proc)
        out, err = proc.communicate()
        raise AssertionError(f"the command did not end in {timeout} s: {out} {err}") from None
    return proc.returncode, out, err


def feed_until_done(system: System, proc: subprocess.Popen[str], timeout: float = 30.0) -> None:
    """Send matching and non-matching messages until ``proc`` (which stops after a count)
    has exited."""
    sender = Module(f"feeder-{os.getpid()}", connect=system.address).connect()
    try:
        deadline = time.monotonic() + timeout
        i = 0
        while proc.poll() is None and time.monotonic() < deadline:
            i += 1
            sender.inform("other.ping")                       # never matches 'shell.*'
            assert sender.query("shell.range", {"x": 3.0, "y": 4.0 * i}) == pytest.approx((9 + 16 * i * i) ** 0.5)
            sender.inform("shell.note", f"n{i}")
            sender.broadcast("shell.tick", (2, [1.5, float(i)]))
            time.sleep(0.02)  # pace the loop (the wait is on the process, above)
    finally:
        sender.close()


# -- call / broadcast / describe -------------------------------------------------------------------
def test_call_query_human_and_json(system: System) -> None:
    r = tca("call", "shell.range", '{"x": 3, "y": 4}', system=system, check=0)
    assert r.stdout.strip() == "5.0"
    assert tca("call", "shell.range", "-", system=system, check=0, stdin='{"x": 0, "y": 2}').stdout.strip() == "2.0"
    r = tca("call", "shell.range", '{"x": 6, "y": 8}', "--json", "--timeout", "5", system=system, check=0)
    doc = json.loads(r.stdout)
    assert doc["name"] == "shell.range" and doc["class"] == "query" and doc["reply"] == 10.0
    assert isinstance(doc["latency_ms"], float) and doc["latency_ms"] > 0
    assert {"x": 6.0, "y": 8.0} in system.received("shell.range")


def test_call_inform_and_broadcast(system: System) -> None:
    r = tca("call", "shell.note", "hello there", system=system, check=0)   # a string format takes bare text
    assert "accepted" in r.stdout
    procs.wait_for(lambda: "hello there" in system.received("shell.note"), 10, "the inform")
    doc = json.loads(tca("broadcast", "shell.tick", "[2, [1, 2.5]]", "--json", system=system, check=0).stdout)
    assert doc["class"] == "broadcast" and doc["reply"] is None
    procs.wait_for(lambda: (2, [1.0, 2.5]) in system.received("shell.tick"), 10, "the broadcast")
    # the class is central's: a broadcast is not `call`ed, a query not broadcast
    r = tca("call", "shell.tick", "[1, [1]]", system=system, check=2)
    assert "tca broadcast" in r.stderr
    r = tca("broadcast", "shell.range", '{"x": 1, "y": 1}', system=system, check=2)
    assert "query" in r.stderr and "tca call" in r.stderr


def test_bad_data_names_the_field(system: System) -> None:
    r = tca("call", "shell.range", '{"x": "a", "y": 4}', system=system, check=2)
    assert "field 'x'" in r.stderr and "expected a number" in r.stderr and len(r.stderr.splitlines()) == 1
    r = tca("call", "shell.range", '{"x": 3}', "--json", system=system, check=2)
    doc = json.loads(r.stdout)
    assert doc["ok"] is False and doc["error"] == "usage" and "'y'" in doc["message"]
    r = tca("call", "shell.range", "not json", system=system, check=2)
    assert "not JSON" in r.stderr
    r = tca("call", "shell.range", system=system, check=2)
    assert "takes DATA" in r.stderr and "Point" in r.stderr
    r = tca("broadcast", "shell.tick", "[3, [1.0]]", system=system, check=2)
    assert "expected 3 elements" in r.stderr
    r = tca("call", "other.ping", "5", system=system, check=2)
    assert "no data" in r.stderr
    assert all(v["x"] != "a" for v in system.received("shell.range"))


def test_unknown_message_is_not_found(system: System) -> None:
    for cmd in (("call", "shell.nope", "{}"), ("broadcast", "shell.nope"), ("describe", "shell.nope")):
        r = tca(*cmd, system=system, check=4)
        assert "shell.nope" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    doc = json.loads(tca("call", "shell.nope", "--json", system=system, check=4).stdout)
    assert doc["error"] == "unknown_message"


def test_failures_are_exit_1_with_kind(system: System) -> None:
    r = tca("call", "shell.fail", "7", system=system, check=1)
    assert "handler_failed" in r.stderr and "no 7" in r.stderr
    doc = json.loads(tca("call", "shell.fail", "7", "--json", system=system, check=1).stdout)
    assert doc["error"] == "handler_failed" and doc["class"] == "query"


def test_unreachable_central_is_exit_3(tmp_path: Path) -> None:
    port = procs.free_port()
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "call", "shell.range", "{}", "--json", "--connect",
                        f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, env=_env(), cwd=str(REPO),
                       timeout=60)
    assert r.returncode == 3, (r.stdout, r.stderr)
    assert json.loads(r.stdout)["error"] == "not_connected" and "Traceback" not in r.stderr


def test_describe(system: System) -> None:
    r = tca("describe", "shell.range", system=system, check=0)
    assert "query" in r.stdout and "Point" in r.stdout and "{x: double, y: double}" in r.stdout
    assert "handler:       shell" in r.stdout and "double" in r.stdout
    doc = json.loads(tca("describe", "shell.range", "--json", system=system, check=0).stdout)
    assert doc["class"] == "query" and doc["format"] == "Point" and doc["reply_format"] == "double"
    assert doc["handlers"] == ["shell"] and doc["formats"] == {"Point": "{x: double, y: double}"}
    assert doc["handler_resources"]["shell"][0]["name"] == "shell"
    doc = json.loads(tca("describe", "shell.tick", "--json", system=system, check=0).stdout)
    assert doc["class"] == "broadcast" and doc["formats"] == {}


# -- echo ------------------------------------------------------------------------------------------
def test_echo_count_json_lines(system: System) -> None:
    p = spawn("echo", "shell.*", "--jsonl", "--replies", "--count", "6", system=system)
    try:
        wait_tapping(system, p)
        feed_until_done(system, p)
        code, out, err = finish(p)
    finally:
        procs.stop(p)
    assert code == 0 and "Traceback" not in err, err
    docs = [json.loads(line) for line in out.splitlines()]
    assert len(docs) == 6
    assert all(d["name"].startswith("shell.") for d in docs)          # other.ping never matched
    q = next(d for d in docs if d["name"] == "shell.range")
    assert q["class"] == "query" and q["value"]["x"] == 3.0 and q["outcome"] == "ok"
    assert q["reply_value"] == pytest.approx((9 + q["value"]["y"] ** 2) ** 0.5) and q["latency_ms"] >= 0
    assert any(d["name"] == "shell.tick" and d["value"][0] == 2 for d in docs)
    assert any(d["name"] == "shell.note" and d["value"].startswith("n") for d in docs)


def test_echo_human_lines_and_ctrl_c(system: System) -> None:
    p = spawn("echo", "shell.**", system=system)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    try:
        wait_tapping(system, p)
        reader.start()
        with Module(f"poker-{os.getpid()}", connect=system.address) as m:
            def seen() -> bool:
                m.inform("shell.note", "ctrl-c test")
                return any("ctrl-c test" in line for line in list(lines))
            procs.wait_for(seen, 15, "tca echo to print the inform", interval=0.1)
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=30)
        reader.join(timeout=10)
        err = p.stderr.read()  # type: ignore[union-attr]
    finally:
        procs.stop(p)
    assert code == 0, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    line = next(x for x in lines if "ctrl-c test" in x)
    assert "inform" in line and "shell.note" in line and f"poker-{os.getpid()} -> shell" in line


def test_echo_without_tap_is_a_clean_error(tmp_path: Path) -> None:
    """An unknown control operation 'tap' (an older central) is said plainly (unit-level:
    the message of the error central gives then)."""
    from tca.errors import Refused
    from tca.tools import cli_shell

    class OldCentral:
        def tap(self, pattern: str, *, replies: bool = False, timeout: float = 5.0) -> Any:
            raise Refused("unknown control operation 'tap'; known: describe, modules, ping")

    with pytest.raises(cli_shell.Failed) as e:
        cli_shell._open_tap(OldCentral(), "**", True)
    assert "ctl/tap unknown" in str(e.value) and e.value.code == 1


# -- record / replay -----------------------------------------------------------------------------
def _read_mcap(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]], dict[str, dict[str, str]]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        header = r.get_header()
        msgs = list(r.iter_messages(log_time_order=True))
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return header, msgs, meta


def test_record_read_back_and_replay(system: System, tmp_path: Path) -> None:
    from tca.formats import FormatRegistry

    path = tmp_path / "run.mcap"
    t0 = time.time()
    p = spawn("record", str(path), "--msg", "shell.*", "--count", "8", "--json", system=system)
    try:
        wait_tapping(system, p)
        feed_until_done(system, p)
        code, out, err = finish(p)
    finally:
        procs.stop(p)
    assert code == 0 and "Traceback" not in err, err
    report = json.loads(out)
    assert report["messages"] == 8 and report["stopped"] == "the count was reached"

    header, msgs, meta = _read_mcap(path)
    assert header.profile == "tca"
    requests = [(s, c, m) for s, c, m in msgs if c.metadata.get("role") == "request"]
    assert len(requests) == 8
    assert {c.topic for _, c, _ in requests} <= {"shell.range", "shell.note", "shell.tick"}
    assert meta["tca.formats"]["Point"] == "{x: double, y: double}"
    reg = FormatRegistry()
    reg.define("Point", meta["tca.formats"]["Point"])
    for schema, channel, message in requests:
        assert channel.message_encoding == "tca" and channel.metadata["sender"].startswith("feeder-")
        assert schema.encoding == "tca-format" and schema.data.decode() == channel.metadata["format"]
        assert t0 - 1 <= message.log_time / 1e9 <= time.time() + 1
        value = reg.compile(schema.data.decode()).decode(message.data)
        if channel.topic == "shell.range":
            assert channel.metadata["class"] == "query" and value["x"] == 3.0
        elif channel.topic == "shell.tick":
            assert channel.metadata["class"] == "broadcast" and value[0] == 2
        else:
            assert channel.metadata["class"] == "inform" and value.startswith("n")
    replies = [(s, c, m) for s, c, m in msgs if c.metadata.get("role") == "reply"]
    assert replies and all(c.topic == "shell.range/reply" and s.data == b"double" for s, c, m in replies)
    # each broadcast once, though each handler's delivery is a tap record
    ticks = [m.data for _, c, m in requests if c.topic == "shell.tick"]
    assert len(ticks) == len(set(ticks))

    # replay into a fresh central whose module counts what arrives
    fresh = System(tmp_path, "fresh")
    try:
        want = {t: sum(1 for _, c, _ in requests if c.topic == t) for t in ("shell.range", "shell.note", "shell.tick")}
        r = tca("replay", str(path), "--rate", "0", "--json", system=fresh, check=0)
        doc = json.loads(r.stdout)
        assert doc["records"] == 8 and sum(doc["sent"].values()) == 8 and not doc["errors"], doc
        assert doc["sent"].get("query", 0) == want["shell.range"] == doc["ok"].get("query", 0)
        procs.wait_for(lambda: all(len(fresh.received(t)) == n for t, n in want.items()), 10,
                       f"the replayed messages to arrive ({want})")
        # at the recorded pace (scaled) and filtered by name
        r = tca("replay", str(path), "--rate", "50", "--msg", "shell.note", system=fresh, check=0)
        assert f"replayed {want['shell.note']} of {want['shell.note']} messages" in r.stdout
        procs.wait_for(lambda: len(fresh.received("shell.note")) == 2 * want["shell.note"], 10, "the notes again")
    finally:
        fresh.close()


def test_record_ctrl_c_leaves_a_readable_file(system: System, tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    p = spawn("record", str(path), "--json", system=system)
    progress: list[str] = []  # without a terminal: a line at the first message, then every 10 s
    reader = threading.Thread(target=lambda: progress.extend(iter(p.stderr.readline, "")), daemon=True)  # type: ignore[union-attr]
    try:
        wait_tapping(system, p)
        reader.start()
        with Module(f"noter-{os.getpid()}", connect=system.address) as m:
            def recording() -> bool:
                m.inform("shell.note", "cut")
                return any(line.startswith("recorded ") for line in list(progress))
            procs.wait_for(recording, 15, "tca record to record a message", interval=0.1)
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=30)
        reader.join(timeout=10)
        out = p.stdout.read()  # type: ignore[union-attr]
    finally:
        procs.stop(p)
    err = "".join(progress)
    assert code == 0 and "Traceback" not in err, (code, out, err)
    report = json.loads(out)
    assert report["stopped"] == "interrupted" and report["messages"] >= 1
    _, msgs, meta = _read_mcap(path)
    assert len([1 for _, c, _ in msgs if c.metadata["role"] == "request"]) == report["messages"]
    assert "tca.recording" in meta


def test_ctrl_c_at_once_is_clean(system: System, tmp_path: Path) -> None:
    """Ctrl-C while a command still connects or opens its tap: exit 0, no traceback, and a
    recording that was begun is a finished file."""
    for args in (("echo", "**"), ("record", str(tmp_path / "early.mcap"))):
        p = spawn(*args, system=system)
        try:
            procs.wait_for(lambda: p.poll() is not None or any(
                m["name"] == cli_module_name(p.pid) for m in system.module.modules()["modules"]), 20,
                "the command to connect")
            p.send_signal(signal.SIGINT)
            code, out, err = finish(p)
        finally:
            procs.stop(p)
        assert code == 0 and "Traceback" not in err, (args, code, out, err)
    if (tmp_path / "early.mcap").exists():
        _read_mcap(tmp_path / "early.mcap")


def test_replay_errors(system: System, tmp_path: Path) -> None:
    r = tca("replay", str(tmp_path / "none.mcap"), system=system, check=4)
    assert "no file" in r.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = tca("replay", str(bad), system=system, check=2)
    assert "MCAP" in r.stderr
    r = tca("replay", str(bad), "--rate", "-1", system=system, check=2)
    assert "--rate" in r.stderr
    r = tca("record", str(tmp_path / "x.bag"), system=system, check=2)
    assert ".mcap" in r.stderr
    from tca.tools.mcap_io import Recorder

    with Recorder(str(tmp_path / "empty.mcap")):
        pass
    r = tca("replay", str(tmp_path / "empty.mcap"), "--msg", "a..b", system=system, check=2)
    assert "bad pattern" in r.stderr
    r = tca("replay", str(tmp_path / "empty.mcap"), "--json", system=system, check=0)
    assert json.loads(r.stdout)["records"] == 0


def test_replay_skips_what_it_must(system: System, tmp_path: Path) -> None:
    """Goals are not replayed; messages unknown to the central, or known with another
    format, are skipped and counted (a file written by tools.mcap_io directly)."""
    from tca.tools.mcap_io import Recorder

    path = tmp_path / "mixed.mcap"
    now = time.time()
    with Recorder(str(path)) as rec:
        rec.add(ts=now, cls="goal", name="shell.goal", sender="x", handler="y", data=b"", format=None)
        rec.add(ts=now, cls="inform", name="shell.unknown", sender="x", handler="y", data=b"", format=None)
        rec.add(ts=now, cls="inform", name="shell.note", sender="x", handler="y", data=b"\x00\x00\x00\x00",
                format="int")
        rec.add(ts=now + 0.01, cls="inform", name="shell.note", sender="x", handler="y",
                data=b"\x02\x00\x00\x00ok", format="string")
    doc = json.loads(tca("replay", str(path), "--rate", "0", "--json", system=system, check=0).stdout)
    assert doc["sent"] == {"inform": 1} and doc["ok"] == {"inform": 1}
    assert doc["skipped"] == {"goal not replayed": 1, "unknown message": 1, "format changed": 1}
    procs.wait_for(lambda: "ok" in system.received("shell.note"), 10, "the one replayed inform")


# -- tca log: data decoded by the format in force at each row's time ---------------------------------
def test_log_decodes_data(system: System) -> None:
    pytest.importorskip("tca.router.msglog").read_formats  # noqa: B018 (the message_formats table)
    tca("call", "shell.range", '{"x": 5, "y": 12}', system=system, check=0)

    def rows() -> list[dict[str, Any]]:
        r = tca("log", "--db", str(system.db), "--msg", "shell.range", "--json", check=0)
        return [x for x in json.loads(r.stdout) if x.get("value") == {"x": 5.0, "y": 12.0}]

    procs.wait_for(lambda: bool(rows()), 15, "the logged query with its decoded data")
    row = rows()[-1]
    assert row["data"] == bytes.fromhex(row["data"]).hex() and len(row["data"]) == 32  # the raw hex stays
    human = tca("log", "--db", str(system.db), "--msg", "shell.range", check=0).stdout
    assert '{"x": 5.0, "y": 12.0}' in human


def test_log_uses_the_format_in_force(tmp_path: Path) -> None:
    """A message redefined with another format: each row decodes with the definition of
    its time; a row with no known format, or bytes that do not fit, keeps its hex only."""
    msglog = pytest.importorskip("tca.router.msglog")
    if not hasattr(msglog, "read_formats"):
        pytest.skip("router.msglog has no read_formats yet")
    db = tmp_path / "log.db"
    conn = sqlite3.connect(db)
    msglog.MessageLog(conn)  # creates the tables
    conn.executemany("INSERT INTO message_formats (ts, name, class, format, reply_format, named, defined_by) "
                     "VALUES (?,?,?,?,?,?,?)",
                     [(100.0, "m", "inform", "int", "", "{}", "a"),
                      (200.0, "m", "inform", "P", "", json.dumps({"P": "{x: short, y: short}"}), "a")])
    rec = "INSERT INTO messages (ts, class, name, sender, handler, outcome, latency_ms, size, reply_size, " \
          "parent, error, data) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)"
    conn.executemany(rec, [(150.0, "inform", "m", "s", "h", "ok", 0.1, 4, 0, 0, None, b"\x07\x00\x00\x00"),
                           (250.0, "inform", "m", "s", "h", "ok", 0.1, 4, 0, 0, None, b"\x01\x00\x02\x00"),
                           (260.0, "inform", "m", "s", "h", "ok", 0.1, 3, 0, 0, None, b"\x01\x00\x02"),
                           (270.0, "inform", "q", "s", "h", "ok", 0.1, 1, 0, 0, None, b"\x01")])
    conn.commit()
    conn.close()
    rows = json.loads(tca("log", "--db", str(db), "--json", check=0).stdout)
    assert [r.get("value") for r in rows] == [7, {"x": 1, "y": 2}, None, None]
    assert "value" not in rows[2] and "value" not in rows[3] and rows[3]["data"] == "01"
    human = tca("log", "--db", str(db), check=0).stdout.splitlines()
    assert human[0].endswith("  7") and '{"x": 1, "y": 2}' in human[1] and "0x010002" in human[2]


def test_bad_pattern_is_usage(system: System) -> None:
    r = tca("echo", "a..b", "--count", "1", system=system, check=2)   # an empty chunk
    assert "pattern" in r.stderr
    r = tca("echo", "--count", "0", system=system, check=2)
    assert "--count" in r.stderr


def test_duration_ends_quiet_streams(system: System, tmp_path: Path) -> None:
    r = tca("echo", "nothing.here", "--duration", "1", "--jsonl", system=system, check=0)
    assert r.stdout == ""
    path = tmp_path / "quiet.mcap"
    doc = json.loads(tca("record", str(path), "--msg", "nothing.**", "--duration", "1", "--json", system=system,
                         check=0).stdout)
    assert doc["messages"] == 0 and doc["stopped"] == "the duration passed"
    header, msgs, meta = _read_mcap(path)
    assert header.profile == "tca" and msgs == [] and meta["tca.formats"]["Point"] == "{x: double, y: double}"


def test_echo_outlives_a_central_restart(tmp_path: Path) -> None:
    """Central forgets its taps when it stops; `tca echo` taps again once its module has
    registered with the new central, and says so on stderr."""
    s = System(tmp_path, "restarting")
    p = spawn("echo", "shell.note", "--jsonl", system=s)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    try:
        wait_tapping(s, p)
        reader.start()
        with Module(f"before-{os.getpid()}", connect=s.address) as m:
            def seen() -> bool:
                m.inform("shell.note", "before")
                return bool(lines)
            procs.wait_for(seen, 15, "the first record", interval=0.1)
        procs.stop(s.proc)
        s.proc = procs.start_central(s.port, s.db, log=tmp_path / "restarting2.log", env=CENTRAL_ENV)
        procs.wait_for(lambda: p.poll() is not None or any(t["module"] == cli_module_name(p.pid) for t in s.taps()), 30,
                       "tca echo to tap the new central")
        with Module(f"after-{os.getpid()}", connect=s.address) as m:
            def after() -> bool:
                m.inform("shell.note", "after")
                return any('"after"' in line for line in list(lines))
            procs.wait_for(after, 15, "a record from the new central", interval=0.1)
        assert len([t for t in s.taps() if t["module"] == cli_module_name(p.pid)]) == 1  # tapped again once
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)
        reader.join(timeout=10)
        err = p.stderr.read()  # type: ignore[union-attr]
    finally:
        procs.stop(p)
        s.close()
    assert p.returncode == 0, err
    values = [json.loads(line)["value"] for line in lines]
    assert values[0] == "before" and "after" in values and set(values) == {"before", "after"}
    assert "central is back" in err and "Traceback" not in err
