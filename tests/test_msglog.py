"""The message log's retention ([log.retention]): the oldest records beyond ``keep_rows``
and those older than ``max_age`` are deleted after each batch, in bounded chunks, so the
database file stops growing once the log is full; checked on a real SQLite file and
through a real central."""
from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from tca.router.access import ConfigError
from tca.router.msglog import TRIM_CHUNK, LogRetention, MessageLog, read_log
from tca.tools import procs


def _record(i: int, ts: float) -> tuple:
    return (ts, "inform", f"m{i % 7}", "sender", "handler", "ok", 0.1, 8, 0, 0, None, None)


def _log(tmp: Path, **kw: object) -> tuple[MessageLog, sqlite3.Connection, Path]:
    db = tmp / "log.db"
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA journal_mode=WAL")
    return MessageLog(conn, LogRetention(**kw)), conn, db  # type: ignore[arg-type]


def test_keeps_the_newest_rows(tmp_path: Path) -> None:
    log, conn, db = _log(tmp_path, keep_rows=100, max_age=0)
    now = time.time()
    for i in range(1000):
        log.append(_record(i, now))
        if i % 50 == 49:
            log.flush()
    rows = read_log(str(db))
    assert len(rows) == 100
    assert [r["seq"] for r in rows] == list(range(901, 1001))  # the newest, in order
    assert log.written == 1000 and log.trimmed == 900


def test_drops_rows_older_than_max_age(tmp_path: Path) -> None:
    log, conn, db = _log(tmp_path, keep_rows=10**6, max_age=60)
    now = time.time()
    for i in range(30):
        log.append(_record(i, now - 3600))  # an hour old
    for i in range(20):
        log.append(_record(i, now - 1))
    log.flush()
    rows = read_log(str(db))
    assert len(rows) == 20 and all(r["ts"] > now - 60 for r in rows)


def test_a_big_backlog_shrinks_in_chunks(tmp_path: Path) -> None:
    """A log far over a smaller keep_rows (central restarted with a new config) is cut a
    bounded chunk per flush, never in one long write, and reaches the limit."""
    log, conn, db = _log(tmp_path, keep_rows=10**6, max_age=0)
    now = time.time()
    conn.executemany("INSERT INTO messages (ts, class, name, sender, handler, outcome, latency_ms, size,"
                     " reply_size, parent, error, data) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                     [_record(i, now) for i in range(3 * TRIM_CHUNK + 10)])
    conn.commit()
    small = MessageLog(conn, LogRetention(keep_rows=10, max_age=0))
    small.append(_record(0, now))
    assert small.flush() == 1
    left = conn.execute("SELECT count(*) FROM messages").fetchone()[0]
    assert left == 3 * TRIM_CHUNK + 11 - TRIM_CHUNK  # one chunk per flush
    for _ in range(5):
        small.append(_record(0, now))
        small.flush()
    assert conn.execute("SELECT count(*) FROM messages").fetchone()[0] == 10


def test_file_stays_flat_once_full(tmp_path: Path) -> None:
    log, conn, db = _log(tmp_path, keep_rows=2000, max_age=0)
    now = time.time()
    sizes = []
    for _batch in range(40):
        for i in range(500):
            log.append(_record(i, now))
        log.flush()
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        sizes.append(db.stat().st_size)
    assert sizes[-1] <= sizes[9] * 1.1, sizes  # full after 4 batches; flat from the first tenth on


@pytest.mark.parametrize("table, why", [
    ({"log": {"retention": {"keep_rows": 0}}}, "keep_rows must be a whole number >= 1"),
    ({"log": {"retention": {"keep_rows": 1.5}}}, "keep_rows must be a whole number >= 1"),
    ({"log": {"retention": {"max_age": -1}}}, "max_age must be seconds >= 0"),
    ({"log": {"retention": {"rows": 5}}}, "takes keep_rows and max_age"),
    ({"log": {"level": "debug"}}, "may have only a [log.retention] table"),
])
def test_config_errors_name_the_setting(table: dict, why: str) -> None:
    with pytest.raises(ConfigError, match=__import__("re").escape(why)):
        LogRetention.from_dict(table, "tca.toml")


def test_config_defaults_and_example() -> None:
    assert LogRetention.from_dict({}) == LogRetention()
    ex = LogRetention.load(procs.REPO / "tca.example.toml")
    assert (ex.keep_rows, ex.max_age) == (LogRetention.keep_rows, LogRetention.max_age)
    assert ex.source.endswith("tca.example.toml")


def test_central_trims_its_log(tmp_path: Path) -> None:
    """A real central with keep_rows = 50: after 300 routed messages the log holds the
    newest 50, and ctl/modules reports what was written and trimmed."""
    from tca.sdk import Module

    conf = tmp_path / "tca.toml"
    conf.write_text("[log.retention]\nkeep_rows = 50\nmax_age = 0\n")
    port = procs.free_port()
    db = tmp_path / "central.db"
    central = procs.start_central(port, db, log=tmp_path / "central.log", extra=["--config", str(conf)])
    address = f"tcp/127.0.0.1:{port}"
    try:
        srv = Module("echoer", connect=address, timeout=10)
        cli = Module("caller", connect=address, timeout=10)

        @srv.handler("echo", cls="query", format="int", reply_format="int")
        def echo(x: int) -> int:
            return x + 1

        with srv.connect(), cli.connect():
            procs.wait_for(lambda: procs.central_has(address, "echo"), 20, "echoer to register")
            for i in range(300):
                assert cli.query("echo", i) == i + 1

            def stats() -> dict:
                return cli.modules()["stats"]["log"]

            procs.wait_for(lambda: stats()["written"] >= 300 and len(read_log(str(db))) <= 50, 20,
                           "central to write and trim its log")
            s = stats()
            assert s["retention"]["keep_rows"] == 50 and s["retention"]["source"] == str(conf)
            assert s["trimmed"] >= s["written"] - 50 - 5
            rows = read_log(str(db))
            assert 0 < len(rows) <= 50 and rows[-1]["seq"] >= 300  # the newest records
    finally:
        procs.stop(central)
        procs.close_probes()
