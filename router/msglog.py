"""The message log: every message central routes, kept in the ``messages`` table of
the same SQLite file the blackboard uses.

Central appends records to an in-memory list from the routing path (no I/O there);
the database thread writes them in batches with :meth:`MessageLog.flush`. Readers
(`tca log`) open the file read-only, also when central is not running.
"""
from __future__ import annotations

import sqlite3
import threading
import time
from typing import Any, Iterator

__all__ = ["MessageLog", "LogRecord", "read_log", "COLUMNS"]

COLUMNS = ("seq", "ts", "class", "name", "sender", "handler", "outcome", "latency_ms",
           "size", "reply_size", "parent", "error", "data")

SCHEMA = """
CREATE TABLE IF NOT EXISTS messages (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    ts REAL NOT NULL,            -- wall-clock time central received the message
    class TEXT NOT NULL,
    name TEXT NOT NULL,
    sender TEXT NOT NULL,
    handler TEXT,                -- module that handled it (NULL if none)
    outcome TEXT NOT NULL,       -- ok, or an error kind (timeout, no_handler, module_died, ...)
    latency_ms REAL,             -- from receipt at central to the handler's answer
    size INTEGER,                -- body bytes
    reply_size INTEGER,
    parent INTEGER,              -- task-tree node (0 = none)
    error TEXT,                  -- the error text when outcome is not ok
    data BLOB                    -- the body, when logging of data was asked for
);
CREATE INDEX IF NOT EXISTS messages_name ON messages(name);
CREATE INDEX IF NOT EXISTS messages_sender ON messages(sender);
CREATE INDEX IF NOT EXISTS messages_handler ON messages(handler);
"""

# ts, class, name, sender, handler, outcome, latency_ms, size, reply_size, parent, error, data
LogRecord = tuple[float, str, str, str, str | None, str, float | None, int, int, int, str | None, bytes | None]


class MessageLog:
    """Buffered writer of message records. ``append`` is safe from any thread."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self._conn = conn
        self._conn.executescript(SCHEMA)
        self._conn.commit()
        self._pending: list[LogRecord] = []
        self._lock = threading.Lock()
        self.written = 0

    def append(self, record: LogRecord) -> None:
        self._pending.append(record)  # list.append is atomic under the GIL

    def flush(self) -> int:
        """Write what is buffered, in one transaction; returns the number written."""
        if not self._pending:
            return 0
        with self._lock:
            batch, self._pending = self._pending, []
        sql = ("INSERT INTO messages (ts, class, name, sender, handler, outcome, latency_ms, size,"
               " reply_size, parent, error, data) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)")
        try:
            self._conn.executemany(sql, batch)
            self._conn.commit()
        except (sqlite3.Error, OverflowError, ValueError):
            # one odd record (e.g. a u64 parent >= 2**63) must not lose the rest nor leave the
            # transaction open: retry one by one, the odd ones with their values as text
            self._conn.rollback()
            for rec in batch:
                try:
                    self._conn.execute(sql, rec)
                except (sqlite3.Error, OverflowError, ValueError):
                    self._conn.execute(sql, tuple(v if isinstance(v, (float, str, bytes)) or v is None
                                                  else str(v) for v in rec))
            self._conn.commit()
        self.written += len(batch)
        return len(batch)


def _ro_connect(path: str) -> sqlite3.Connection:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
    conn.row_factory = sqlite3.Row
    return conn


def read_log(path: str, *, module: str | None = None, msg: str | None = None,
             after_seq: int = 0, limit: int | None = None) -> list[dict[str, Any]]:
    """Records from the log at ``path``, oldest first; read-only, central need not run.

    ``module`` matches the sender or the handler; ``limit`` keeps the newest N.
    """
    conn = _ro_connect(path)
    try:
        has = conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='messages'").fetchone()
        if not has:
            return []
        where, args = ["seq > ?"], [after_seq]
        if module:
            where.append("(sender = ? OR handler = ?)")
            args += [module, module]
        if msg:
            where.append("name = ?")
            args.append(msg)
        sql = f"SELECT * FROM messages WHERE {' AND '.join(where)} ORDER BY seq DESC"
        if limit:
            sql += f" LIMIT {int(limit)}"
        rows = [dict(r) for r in conn.execute(sql, args)]
    finally:
        conn.close()
    rows.reverse()
    for r in rows:
        if r.get("data") is not None:
            r["data"] = bytes(r["data"]).hex()
    return rows


def follow_log(path: str, *, module: str | None = None, msg: str | None = None,
               poll: float = 0.25, start_last: int = 20) -> Iterator[dict[str, Any]]:
    """Yield records as they are written (the last ``start_last`` first)."""
    rows = read_log(path, module=module, msg=msg, limit=start_last)
    seq = rows[-1]["seq"] if rows else 0
    yield from rows
    if not rows:
        try:
            conn = _ro_connect(path)
            r = conn.execute("SELECT max(seq) FROM messages").fetchone()
            seq = r[0] or 0
            conn.close()
        except sqlite3.Error:
            seq = 0
    while True:
        time.sleep(poll)
        try:
            rows = read_log(path, module=module, msg=msg, after_seq=seq)
        except sqlite3.Error:
            continue
        for r in rows:
            seq = r["seq"]
            yield r
