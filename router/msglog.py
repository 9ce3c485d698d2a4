"""The message log: every message central routes, kept in the ``messages`` table of
the same SQLite file the blackboard uses.

Central appends records to an in-memory list from the routing path (no I/O there);
the database thread writes them in batches with :meth:`MessageLog.flush`, which also
trims the oldest records as :class:`LogRetention` says (``[log.retention]`` in
tca.toml), so that the file stops growing once the log is full. Readers (`tca log`)
open the file read-only, also when central is not running.

The ``message_formats`` table beside it holds every message definition central
accepted (name, class, format and reply format in canonical text, the named formats they
refer to, the defining module, the time): a definition that differs from the last row of
its name (central restarted and a module defined it anew) is a new row, so
:func:`read_formats` and :func:`format_at` give the format in force when a logged
message was sent, also for the ``data`` of ``--log-data`` rows. Written by the same
writer thread, never on the routing path; not trimmed by the retention (one row per
distinct definition).
"""
from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from typing import Any, Iterator

__all__ = ["MessageLog", "LogRecord", "FormatRecord", "LogRetention", "read_log", "read_formats", "format_at",
           "COLUMNS", "FORMAT_COLUMNS"]

TRIM_CHUNK = 5000  # rows one DELETE removes at most (the write lock is held for milliseconds)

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
CREATE TABLE IF NOT EXISTS message_formats (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    ts REAL NOT NULL,            -- wall-clock time central accepted the definition
    name TEXT NOT NULL,          -- the message name
    class TEXT NOT NULL,
    format TEXT NOT NULL,        -- canonical text ('' = no data)
    reply_format TEXT NOT NULL,  -- canonical text ('' = no reply data)
    named TEXT NOT NULL,         -- JSON object: the named formats the two refer to (transitively)
    defined_by TEXT NOT NULL     -- the module whose registration defined it
);
CREATE INDEX IF NOT EXISTS message_formats_name ON message_formats(name, ts);
"""

FORMAT_COLUMNS = ("seq", "ts", "name", "class", "format", "reply_format", "named", "defined_by")

# ts, class, name, sender, handler, outcome, latency_ms, size, reply_size, parent, error, data
LogRecord = tuple[float, str, str, str, str | None, str, float | None, int, int, int, str | None, bytes | None]
# ts, name, class, format, reply_format, named formats {name: canonical text}, defined_by
FormatRecord = tuple[float, str, str, str, str, dict[str, str], str]


@dataclass(frozen=True)
class LogRetention:
    """How much of the message log central keeps (``[log.retention]`` in tca.toml).

    After each batch it writes, central deletes the oldest records beyond the newest
    ``keep_rows`` and those older than ``max_age`` seconds (0: no age limit). SQLite reuses
    the freed pages, so the file stops growing once the log holds ``keep_rows`` records
    (about 150-400 bytes each without ``--log-data``)."""

    keep_rows: int = 1_000_000
    max_age: float = 7 * 86400.0
    source: str = "defaults"

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "LogRetention":
        """The ``[log.retention]`` table of a TOML file (defaults without one);
        :class:`router.access.ConfigError` if it is unreadable or wrong."""
        from .access import read_config

        return cls.from_dict(read_config(path), str(path))

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<dict>") -> "LogRetention":
        """From a parsed config document (its ``log.retention`` table)."""
        from .access import ConfigError

        section = doc.get("log", {})
        if not isinstance(section, dict) or set(section) - {"retention"}:
            raise ConfigError(f"{source}: [log] may have only a [log.retention] table")
        r = section.get("retention", {})
        if not isinstance(r, dict) or set(r) - {"keep_rows", "max_age"}:
            raise ConfigError(f"{source}: [log.retention] takes keep_rows and max_age, got {sorted(r)}")
        keep, age = r.get("keep_rows", cls.keep_rows), r.get("max_age", cls.max_age)
        if isinstance(keep, bool) or not isinstance(keep, int) or not 1 <= keep < 2**62:
            raise ConfigError(f"{source}: [log.retention] keep_rows must be a whole number >= 1, got {keep!r}")
        if isinstance(age, bool) or not isinstance(age, (int, float)) or not 0 <= age < 1e10:
            raise ConfigError(f"{source}: [log.retention] max_age must be seconds >= 0 (0: no limit), got {age!r}")
        return cls(int(keep), float(age), source if "retention" in section else "defaults")

    def describe(self) -> str:
        age = f"none older than {self.max_age:g} s" if self.max_age else "no age limit"
        return f"the newest {self.keep_rows} records, {age} ({self.source})"

    def to_json(self) -> dict[str, Any]:
        return {"keep_rows": self.keep_rows, "max_age": self.max_age, "source": self.source}


class MessageLog:
    """Buffered writer of message records. ``append`` is safe from any thread."""

    def __init__(self, conn: sqlite3.Connection, retention: LogRetention | None = None) -> None:
        self._conn = conn
        self._conn.executescript(SCHEMA)
        self._conn.commit()
        self._pending: list[LogRecord] = []
        self._pending_formats: list[FormatRecord] = []
        # name -> (class, format, reply_format, named JSON) of its newest row: a definition
        # central accepts again after a restart is written only if it differs
        self._last_formats: dict[str, tuple[str, str, str, str]] = {}
        for name, cls, fmt, rfmt, named in conn.execute(
                "SELECT name, class, format, reply_format, named FROM message_formats WHERE seq IN "
                "(SELECT max(seq) FROM message_formats GROUP BY name)"):
            self._last_formats[name] = (cls, fmt, rfmt, named)
        self._lock = threading.Lock()
        self.retention = retention or LogRetention()
        self.written = 0
        self.trimmed = 0  # records deleted by retention since central started

    def append(self, record: LogRecord) -> None:
        self._pending.append(record)  # list.append is atomic under the GIL

    def append_format(self, record: FormatRecord) -> None:
        """A message definition central accepted (written at the next flush, if it differs
        from the newest row of its name)."""
        self._pending_formats.append(record)

    def _flush_formats(self) -> None:
        if not self._pending_formats:
            return
        with self._lock:
            batch, self._pending_formats = self._pending_formats, []
        rows = []
        for ts, name, cls, fmt, rfmt, named, by in batch:
            named_json = json.dumps(named, sort_keys=True)
            key = (cls, fmt, rfmt, named_json)
            if self._last_formats.get(name) == key:
                continue
            self._last_formats[name] = key
            rows.append((ts, name, cls, fmt, rfmt, named_json, by))
        if rows:
            self._conn.executemany("INSERT INTO message_formats (ts, name, class, format, reply_format, named,"
                                   " defined_by) VALUES (?,?,?,?,?,?,?)", rows)
            self._conn.commit()

    def flush(self) -> int:
        """Write what is buffered, in one transaction; returns the number of message
        records written (definitions are written first, so a record's format is there)."""
        self._flush_formats()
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
        self.trim(budget=max(TRIM_CHUNK, 2 * len(batch)))
        return len(batch)

    def trim(self, *, budget: int = TRIM_CHUNK, now: float | None = None) -> int:
        """Delete the oldest records beyond the retention, at most ``budget`` of them (in
        chunks of :data:`TRIM_CHUNK`); returns how many. After a flush the budget is at
        least twice the batch, so trimming keeps pace with any write rate, and a log that
        was over its limit (a smaller ``keep_rows`` than last run) shrinks over a few flushes
        without one long lock."""
        r, conn, done = self.retention, self._conn, 0
        cutoff_ts = (time.time() if now is None else now) - r.max_age if r.max_age else None
        while done < budget:
            lo, hi = conn.execute("SELECT min(seq), max(seq) FROM messages").fetchone()
            if lo is None:
                break
            upto = min(hi - r.keep_rows, lo + min(TRIM_CHUNK, budget - done) - 1)  # by count
            if cutoff_ts is not None:  # by age: among the oldest chunk (seq follows receipt)
                old = conn.execute("SELECT max(seq) FROM (SELECT seq, ts FROM messages ORDER BY seq LIMIT ?) "
                                   "WHERE ts < ?", (min(TRIM_CHUNK, budget - done), cutoff_ts)).fetchone()[0]
                if old is not None:
                    upto = max(upto, old)
            if upto < lo:
                break
            n = conn.execute("DELETE FROM messages WHERE seq <= ?", (upto,)).rowcount
            conn.commit()
            if n <= 0:
                break
            done += n
        self.trimmed += done
        return done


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
        where: list[str] = ["seq > ?"]
        args: list[Any] = [after_seq]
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


def read_formats(path: str) -> dict[str, list[dict[str, Any]]]:
    """The message definitions in the file at ``path``: ``{name: [row, ...]}``, each
    name's rows oldest first; a row is a dict of :data:`FORMAT_COLUMNS` (``named`` as a
    dict). Read-only, central need not run; ``{}`` for a file without the table."""
    conn = _ro_connect(path)
    try:
        has = conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='message_formats'").fetchone()
        if not has:
            return {}
        out: dict[str, list[dict[str, Any]]] = {}
        for r in conn.execute("SELECT * FROM message_formats ORDER BY seq"):
            row = dict(r)
            try:
                row["named"] = json.loads(row["named"] or "{}")
            except ValueError:
                row["named"] = {}
            out.setdefault(row["name"], []).append(row)
    finally:
        conn.close()
    return out


def format_at(formats: dict[str, list[dict[str, Any]]], name: str, ts: float) -> dict[str, Any] | None:
    """The definition of message ``name`` in force at time ``ts`` (the newest row not
    after ``ts``; before the first row, the first), from :func:`read_formats`; None if
    the file has none for that name."""
    rows = formats.get(name)
    if not rows:
        return None
    best = rows[0]
    for r in rows:
        if r["ts"] <= ts:
            best = r
        else:
            break
    return best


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
