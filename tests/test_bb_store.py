"""SQLite storage: schema and migrations, modes, history, read-only access, durability."""
from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tca.blackboard import BlackboardError, NotFound
from tca.blackboard import store as store_mod
from tca.blackboard.facts import Fact, normalise, value_type
from tca.blackboard.store import MIGRATIONS, Store, migration

ROOT = Path(__file__).resolve().parents[1]


def put(s: Store, key: str, value: object, version: int, ts: float, writer: str = "w") -> None:
    v, typ, text = normalise(value)
    s.put_fact(key, text, typ, None, version, ts, writer)


def test_schema_modes_and_migrations_recorded(tmp_path: Path) -> None:
    path = tmp_path / "b.db"
    s = Store(path)
    assert s.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert s.conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
    assert s.conn.execute("PRAGMA busy_timeout").fetchone()[0] == store_mod.BUSY_TIMEOUT_MS
    tables = {r[0] for r in s.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"facts", "history", "constraints", "constraint_history", "schema_version"} <= tables
    rows = s.conn.execute("SELECT component, version FROM schema_version").fetchall()
    assert ("blackboard", 1) in rows
    s.close()
    s = Store(path)  # reopening applies nothing twice
    assert s.conn.execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == len(MIGRATIONS)
    s.close()


def test_a_new_migration_runs_once(tmp_path: Path) -> None:
    path = tmp_path / "m.db"
    Store(path).close()
    version = max(MIGRATIONS) + 1
    calls = []

    @migration(version, "test: add a column")
    def _add(conn: sqlite3.Connection) -> None:
        calls.append(1)
        conn.execute("ALTER TABLE facts ADD COLUMN note TEXT")

    try:
        with pytest.raises(ValueError):
            migration(version, "again")(_add)
        s = Store(path)
        cols = [r[1] for r in s.conn.execute("PRAGMA table_info(facts)")]
        assert "note" in cols
        s.close()
        Store(path).close()
        assert calls == [1]
    finally:
        del MIGRATIONS[version]


def test_leaves_other_tables_alone(tmp_path: Path) -> None:
    path = tmp_path / "shared.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE messages (id INTEGER PRIMARY KEY, body TEXT)")
    conn.execute("INSERT INTO messages (body) VALUES ('hello')")
    conn.commit()
    conn.close()
    s = Store(path)
    put(s, "a.b", 1, 1, 10.0)
    s.close()
    conn = sqlite3.connect(path)
    assert conn.execute("SELECT body FROM messages").fetchall() == [("hello",)]
    conn.close()


def test_history_as_of_and_snapshot() -> None:
    s = Store(":memory:")
    put(s, "a.x", 1, 1, 10.0)
    put(s, "a.x", 2, 2, 20.0)
    s.delete_fact("a.x", 3, 30.0, "w", commit=True)
    put(s, "a.y", "hi", 1, 15.0)
    hist = s.history("a.x")
    assert [(f.value, f.version, f.deleted) for f in hist] == [(1, 1, False), (2, 2, False), (None, 3, True)]
    assert s.fact_as_of("a.x", 5.0) is None
    assert s.fact_as_of("a.x", 10.0).value == 1
    assert s.fact_as_of("a.x", 25.0).value == 2
    assert s.fact_as_of("a.x", 35.0) is None  # deleted by then
    assert s.last_version("a.x") == 3
    assert {k: f.value for k, f in s.snapshot(16.0).items()} == {"a.x": 1, "a.y": "hi"}
    assert {k: f.value for k, f in s.snapshot(99.0).items()} == {"a.y": "hi"}
    assert set(s.load_facts()) == {"a.y"}


def test_readonly_open_while_a_writer_is_open(tmp_path: Path) -> None:
    path = tmp_path / "ro.db"
    w = Store(path)
    put(w, "a.x", 1, 1, 1.0)
    r = Store(path, readonly=True)
    assert r.load_facts()["a.x"].value == 1
    put(w, "a.x", 2, 2, 2.0)
    assert r.load_facts()["a.x"].value == 2  # sees committed writes
    with pytest.raises(sqlite3.OperationalError):
        r.conn.execute("INSERT INTO facts VALUES ('z', '1', 'number', NULL, 1, 1.0, 'x')")
    r.close()
    w.close()
    r = Store(path, readonly=True)  # and with no writer (WAL files gone)
    assert r.load_facts()["a.x"].value == 2
    r.close()
    with pytest.raises(NotFound):
        Store(tmp_path / "missing.db", readonly=True)
    with pytest.raises(BlackboardError):
        Store(":memory:", readonly=True)
    plain = tmp_path / "plain.db"
    sqlite3.connect(plain).execute("CREATE TABLE t (a)").connection.close()
    with pytest.raises(BlackboardError):
        Store(plain, readonly=True)


@pytest.mark.parametrize("memory", [False, True])
def test_sql_is_read_only(tmp_path: Path, memory: bool) -> None:
    s = Store(":memory:" if memory else tmp_path / "q.db")
    put(s, "a.x", 1, 1, 1.0)
    assert s.sql("SELECT key, value FROM facts") == [{"key": "a.x", "value": "1"}]
    assert s.sql("SELECT COUNT(*) AS n FROM history WHERE key = ?", ("a.x",)) == [{"n": 1}]
    assert any(r["name"] == "key" for r in s.sql("PRAGMA table_info(facts)"))
    for bad in [
        "INSERT INTO facts VALUES ('z', '1', 'number', NULL, 1, 1.0, 'x')",
        "UPDATE facts SET value = '2'",
        "DELETE FROM history",
        "DROP TABLE facts",
        "CREATE TABLE x (a)",
        f"ATTACH DATABASE '{tmp_path / 'other.db'}' AS other",
        "PRAGMA journal_mode = DELETE",
        "PRAGMA user_version = 7",
        "BEGIN",
    ]:
        with pytest.raises(BlackboardError):
            s.sql(bad)
    assert not (tmp_path / "other.db").exists()
    assert s.sql("SELECT value FROM facts") == [{"value": "1"}]
    put(s, "a.x", 2, 2, 2.0)  # the main connection still writes after sql()
    assert s.load_facts()["a.x"].value == 2
    s.close()


def test_value_types() -> None:
    assert value_type(1) == value_type(2.5) == "number"
    assert value_type(True) == "boolean"
    assert value_type("x") == "string"
    assert value_type({"a": [1]}) == value_type([1, 2]) == "structured"
    for bad in (None, float("nan"), float("inf"), object(), b"bytes"):
        with pytest.raises(BlackboardError):
            normalise(bad)
    with pytest.raises(BlackboardError):
        normalise({"a": object()})
    assert normalise((1, 2))[0] == [1, 2]
    f = Fact("a.b", {"x": 1}, 3, 1.5, "me", "pose")
    assert f.to_json() == {"key": "a.b", "value": {"x": 1}, "type": "structured", "format": "pose",
                           "version": 3, "ts": 1.5, "writer": "me", "deleted": False}


def test_acknowledged_writes_survive_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "crash.db"
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from tca.blackboard import Blackboard
        bb = Blackboard({str(path)!r})
        i = 0
        while True:
            bb.set(f"crash.k{{i % 50}}", i)
            print(i, flush=True)
            i += 1
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    last = -1
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            last = int(line)
            if last >= 3000:
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert last >= 3000
    s = Store(path)
    facts = s.load_facts()
    assert s.last_version(f"crash.k{last % 50}") >= last // 50 + 1
    assert facts[f"crash.k{last % 50}"].value >= last  # the last acknowledged write (or later) is there
    assert s.conn.execute("SELECT COUNT(*) FROM history").fetchone()[0] >= last + 1
    s.close()
