"""SQLite storage of the blackboard: facts, their history, constraints.

One file (or ``":memory:"``) in WAL mode with ``synchronous=NORMAL``: a commit is in
the write-ahead log before ``commit`` returns, so an acknowledged write survives the
process being killed (``kill -9``); only a power loss may lose the last commits.

Tables owned here (other parts of tca keep their own tables in the same file, e.g.
central's ``messages``; this module never creates, alters or drops those):

``facts(key PRIMARY KEY, value, type, format, version, ts, writer)``
    the current board; ``value`` is JSON text.
``history(seq INTEGER PRIMARY KEY, key, value, type, format, version, ts, writer, op)``
    every change, ``op`` ``'set'`` or ``'delete'`` (a delete has ``value`` NULL); set
    rows are written by triggers on ``facts``.
``constraints(id PRIMARY KEY, expr, kind, hard, weight, owner, created, expiry)``
    the constraints in force; ``kind`` ``'linear'|'temporal'|'member'``.
``constraint_history(seq INTEGER PRIMARY KEY, id, expr, kind, hard, weight, owner, created, expiry, op, ts, writer)``
    every add, retraction and expiry (``op`` ``'add'|'retract'|'expire'``).
``schema_version(component, version, name, applied)``
    the migrations applied, per component (this one is ``'blackboard'``).

Migrations are functions registered with :func:`migration`; :func:`migrate` runs the
missing ones in order, each in its own transaction, and records them.
"""
from __future__ import annotations

import contextlib
import marshal
import numbers
import os
import pathlib
import select
import sqlite3
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

from tca.blackboard import sqlworker
from tca.blackboard.errors import BlackboardError, InvalidArgument, LimitExceeded, NotFound
from tca.blackboard.facts import Fact, decode
from tca.blackboard.limits import (
    MAX_HISTORY_VERSIONS,
    READ_TIME_LIMIT,
    SQL_MAX_ANSWER_BYTES,
    SQL_MAX_LIKE_PATTERN,
    SQL_MAX_ROWS,
    SQL_TIME_LIMIT,
    short,
)
from tca.blackboard.sqlworker import Refused, read_only_authorizer

__all__ = ["Store", "migration", "migrate", "MIGRATIONS", "COMPONENT", "read_only_authorizer"]

COMPONENT = "blackboard"
BUSY_TIMEOUT_MS = 5000
#: Page size of a file this module creates (an existing file keeps its own).
NEW_FILE_PAGE_SIZE = 1024
#: Checkpoint the WAL (the only fsync under synchronous=NORMAL) every this many pages.
WAL_AUTOCHECKPOINT_PAGES = 10000
#: How long the board waits for a new sql() helper process to start (not part of a query's time).
SQL_HELPER_START_TIMEOUT = 10.0
#: The helper stops a query itself at SQL_TIME_LIMIT; the board kills it this much later.
SQL_KILL_GRACE = 0.1
_SQLWORKER = str(pathlib.Path(sqlworker.__file__).resolve())


@dataclass(frozen=True)
class Migration:
    """One schema step: ``apply(conn)`` runs inside a transaction."""

    version: int
    name: str
    apply: Callable[[sqlite3.Connection], None]


MIGRATIONS: dict[int, Migration] = {}


def migration(version: int, name: str) -> Callable[[Callable[[sqlite3.Connection], None]], Callable[[sqlite3.Connection], None]]:
    """Register ``fn(conn)`` as schema step ``version`` (versions are applied in order)."""

    def register(fn: Callable[[sqlite3.Connection], None]) -> Callable[[sqlite3.Connection], None]:
        if version in MIGRATIONS:
            raise ValueError(f"migration {version} is already registered ({MIGRATIONS[version].name})")
        MIGRATIONS[version] = Migration(version, name, fn)
        return fn

    return register


@migration(1, "facts, history, constraints, constraint_history")
def _initial(conn: sqlite3.Connection) -> None:
    conn.execute(
        "CREATE TABLE IF NOT EXISTS facts (key TEXT PRIMARY KEY, value TEXT NOT NULL, type TEXT NOT NULL,"
        " format TEXT, version INTEGER NOT NULL, ts REAL NOT NULL, writer TEXT NOT NULL)"
    )
    conn.execute(
        "CREATE TABLE IF NOT EXISTS history (seq INTEGER PRIMARY KEY, key TEXT NOT NULL, value TEXT,"
        " type TEXT, format TEXT, version INTEGER NOT NULL, ts REAL NOT NULL, writer TEXT NOT NULL,"
        " op TEXT NOT NULL CHECK (op IN ('set', 'delete')))"
    )
    conn.execute("CREATE INDEX IF NOT EXISTS history_key_ts ON history (key, ts)")
    # Writing a fact is one statement: these triggers log every insert/update of a
    # current row (the hot path's cost is then one statement in one implicit
    # transaction). Deletions are logged explicitly, with the deleter and time.
    for event in ("INSERT", "UPDATE"):
        conn.execute(
            f"CREATE TRIGGER IF NOT EXISTS facts_log_{event.lower()} AFTER {event} ON facts BEGIN"
            " INSERT INTO history (key, value, type, format, version, ts, writer, op) VALUES"
            " (new.key, new.value, new.type, new.format, new.version, new.ts, new.writer, 'set'); END"
        )
    conn.execute(
        "CREATE TABLE IF NOT EXISTS constraints (id TEXT PRIMARY KEY, expr TEXT NOT NULL,"
        " kind TEXT NOT NULL CHECK (kind IN ('linear', 'temporal', 'member')), hard INTEGER NOT NULL,"
        " weight REAL, owner TEXT NOT NULL, created REAL NOT NULL, expiry REAL)"
    )
    conn.execute(
        "CREATE TABLE IF NOT EXISTS constraint_history (seq INTEGER PRIMARY KEY, id TEXT NOT NULL,"
        " expr TEXT NOT NULL, kind TEXT NOT NULL, hard INTEGER NOT NULL, weight REAL, owner TEXT NOT NULL,"
        " created REAL NOT NULL, expiry REAL, op TEXT NOT NULL CHECK (op IN ('add', 'retract', 'expire')),"
        " ts REAL NOT NULL, writer TEXT NOT NULL)"
    )


def _ensure_version_table(conn: sqlite3.Connection) -> None:
    conn.execute(
        "CREATE TABLE IF NOT EXISTS schema_version (component TEXT NOT NULL, version INTEGER NOT NULL,"
        " name TEXT NOT NULL, applied REAL NOT NULL, PRIMARY KEY (component, version))"
    )


def applied_versions(conn: sqlite3.Connection) -> set[int]:
    """The blackboard migrations recorded in ``conn``'s file (empty if none)."""
    try:
        rows = conn.execute("SELECT version FROM schema_version WHERE component = ?", (COMPONENT,)).fetchall()
    except sqlite3.OperationalError:
        return set()
    return {r[0] for r in rows}


def migrate(conn: sqlite3.Connection) -> list[int]:
    """Apply the missing migrations in order; returns the versions applied now."""
    done: list[int] = []
    conn.execute("BEGIN IMMEDIATE")
    try:
        _ensure_version_table(conn)
        have = applied_versions(conn)
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    for version in sorted(MIGRATIONS):
        if version in have:
            continue
        m = MIGRATIONS[version]
        conn.execute("BEGIN IMMEDIATE")
        try:
            if version in applied_versions(conn):  # another process got there first
                conn.execute("COMMIT")
                continue
            m.apply(conn)
            conn.execute(
                "INSERT INTO schema_version (component, version, name, applied) VALUES (?, ?, ?, ?)",
                (COMPONENT, version, m.name, time.time()),
            )
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        done.append(version)
    return done


# -- statements ---------------------------------------------------------------------
#: The one statement that writes a fact (parameters: key, value, type, format,
#: version, ts, writer); exported for the board's hot path.
UPSERT_FACT = (
    "INSERT INTO facts (key, value, type, format, version, ts, writer) VALUES (?, ?, ?, ?, ?, ?, ?)"
    " ON CONFLICT (key) DO UPDATE SET value = excluded.value, type = excluded.type,"
    " format = excluded.format, version = excluded.version, ts = excluded.ts, writer = excluded.writer"
)
_HIST_DEL = (
    "INSERT INTO history (key, value, type, format, version, ts, writer, op)"
    " VALUES (?, NULL, NULL, NULL, ?, ?, ?, 'delete')"
)
_DEL = "DELETE FROM facts WHERE key = ?"
_CFIELDS = "id, expr, kind, hard, weight, owner, created, expiry"
_HIST_FIELDS = "key, value, format, version, ts, writer, op"


def _fact_of(row: tuple) -> Fact:
    key, value, fmt, version, ts, writer, op = row
    if op == "delete":
        return Fact(key, None, version, ts, writer, None, True)
    return Fact(key, decode(value), version, ts, writer, fmt)


class Store:
    """The blackboard's SQLite file.

    The connection runs in autocommit mode; :meth:`begin`/:meth:`commit` (and
    savepoints) delimit transactions explicitly. ``readonly`` opens the file through a
    ``file:PATH?mode=ro`` URI, so nothing can be written even by mistake; it works while
    another process (central) writes the file.
    """

    def __init__(self, path: str | pathlib.Path = ":memory:", readonly: bool = False) -> None:
        self.path = str(path)
        self.readonly = readonly
        self.memory = self.path == ":memory:" or self.path.startswith("file::memory:")
        self._helper: _SqlHelper | None = None
        self._purge_index = False  # the index purge() deletes constraint_history rows by
        if readonly:
            if self.memory:
                raise BlackboardError("a read-only board needs a file, not ':memory:'")
            if not pathlib.Path(self.path).exists():
                raise NotFound(f"no blackboard file at {self.path}")
        try:
            self.conn = self._connect(readonly)
        except sqlite3.Error as exc:
            raise BlackboardError(f"cannot open blackboard file {self.path}: {exc}") from exc
        if readonly:
            if 1 not in applied_versions(self.conn):
                self.conn.close()
                raise BlackboardError(f"{self.path} is not a blackboard file (no blackboard schema)")
        else:
            migrate(self.conn)

    # -- connections -------------------------------------------------------------
    def _uri(self, mode: str) -> str:
        return pathlib.Path(self.path).absolute().as_uri() + f"?mode={mode}"

    def _connect(self, readonly: bool) -> sqlite3.Connection:
        if readonly:
            conn = sqlite3.connect(self._uri("ro"), uri=True, isolation_level=None, check_same_thread=False)
        else:
            conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        if not readonly:
            if not self.memory and conn.execute("PRAGMA page_count").fetchone()[0] == 0:
                # a new file: small pages make the many small commits cheaper
                conn.execute(f"PRAGMA page_size = {NEW_FILE_PAGE_SIZE}")
            if not self.memory:
                mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    raise BlackboardError(f"cannot put {self.path} in WAL mode (got {mode})")
            conn.execute("PRAGMA synchronous = NORMAL")
            conn.execute(f"PRAGMA wal_autocheckpoint = {WAL_AUTOCHECKPOINT_PAGES}")
        return conn

    def sql(self, query: str, params: Any = ()) -> list[dict[str, Any]]:
        """Run one read-only statement; rows as dicts. Writes are refused; so is an answer
        over SQL_MAX_ROWS rows or SQL_MAX_ANSWER_BYTES, and a query past SQL_TIME_LIMIT
        (see :mod:`blackboard.sqlworker`: for a file it runs in a helper process killed at
        the limit, so even one long SQLite step cannot hold the board)."""
        params = _sql_params(params)
        limits = {"rows": SQL_MAX_ROWS, "bytes": SQL_MAX_ANSWER_BYTES, "time": SQL_TIME_LIMIT}
        try:
            if self.memory:
                names, rows = self._sql_here(query, params, limits)
            else:
                if self._helper is None:
                    self._helper = _SqlHelper(self._uri("ro"))
                names, rows = self._helper.query(query, params, limits)
        except Refused as exc:
            raise _sql_refusal(exc, query) from None
        return [dict(zip(names, row, strict=False)) for row in rows]

    def _sql_here(self, query: str, params: Any, limits: dict[str, Any]) -> tuple[list[str], list[tuple]]:
        """A ``":memory:"`` board's query, on its own connection: the progress handler and a
        timer's ``interrupt()`` stop it past the limit (between SQLite steps only)."""
        conn = self.conn
        deadline = time.monotonic() + SQL_TIME_LIMIT
        running = threading.Lock()  # the timer interrupts only while the query runs
        live = [True]

        def interrupt() -> None:
            with running:
                if live[0]:
                    conn.interrupt()

        timer = threading.Timer(SQL_TIME_LIMIT, interrupt)
        timer.daemon = True
        conn.set_authorizer(read_only_authorizer)
        old = sqlworker.configure(conn, SQL_MAX_ANSWER_BYTES, SQL_MAX_LIKE_PATTERN)
        timer.start()
        try:
            return sqlworker.run_query(conn, query, params, limits, lambda: time.monotonic() > deadline)
        finally:
            with running:
                live[0] = False
            timer.cancel()
            sqlworker.configure(conn, *old)
            conn.set_authorizer(None)

    def close(self) -> None:
        """Close the connection and end the sql() helper process (idempotent)."""
        if self._helper is not None:
            self._helper.close()
            self._helper = None
        conn = getattr(self, "conn", None)
        if conn is not None:
            try:
                conn.close()
            except sqlite3.Error:
                pass

    # -- transactions ------------------------------------------------------------
    @contextlib.contextmanager
    def consistent_read(self) -> Iterator[None]:
        """Several reads from one snapshot of the file (a read transaction)."""
        own = not self.conn.in_transaction
        if own:
            self.conn.execute("BEGIN")
        try:
            yield
        finally:
            if own and self.conn.in_transaction:
                self.conn.execute("COMMIT")

    def begin(self) -> None:
        self.conn.execute("BEGIN IMMEDIATE")

    def commit(self) -> None:
        self.conn.execute("COMMIT")

    def rollback(self) -> None:
        if self.conn.in_transaction:
            self.conn.execute("ROLLBACK")

    def savepoint(self, name: str) -> None:
        self.conn.execute(f"SAVEPOINT {name}")

    def release(self, name: str) -> None:
        self.conn.execute(f"RELEASE {name}")

    def rollback_to(self, name: str) -> None:
        self.conn.execute(f"ROLLBACK TO {name}")
        self.conn.execute(f"RELEASE {name}")

    # -- facts -------------------------------------------------------------------
    def put_fact(self, key: str, text: str, typ: str, fmt: str | None, version: int, ts: float, writer: str) -> None:
        """Write one fact version (current row; a trigger logs it in the history).

        Outside a transaction the statement commits by itself; inside one it joins it.
        """
        self.conn.execute(UPSERT_FACT, (key, text, typ, fmt, version, ts, writer))

    def delete_fact(self, key: str, version: int, ts: float, writer: str, commit: bool) -> None:
        """Remove the current row and record the deletion in the history."""
        ex = self.conn.execute
        if commit:
            ex("BEGIN")
            try:
                ex(_DEL, (key,))
                ex(_HIST_DEL, (key, version, ts, writer))
                ex("COMMIT")
            except BaseException:
                self.rollback()
                raise
        else:
            ex(_DEL, (key,))
            ex(_HIST_DEL, (key, version, ts, writer))

    def load_facts(self) -> dict[str, Fact]:
        """Every current fact, by key."""
        rows = self.conn.execute("SELECT key, value, format, version, ts, writer FROM facts").fetchall()
        return {r[0]: Fact(r[0], decode(r[1]), r[3], r[4], r[5], r[2]) for r in rows}

    def last_version(self, key: str) -> int:
        """The highest version ``key`` ever had (0 if never written)."""
        row = self.conn.execute("SELECT MAX(version) FROM history WHERE key = ?", (key,)).fetchone()
        return int(row[0] or 0)

    def history(self, key: str, limit: int = MAX_HISTORY_VERSIONS) -> list[Fact]:
        """The newest ``limit`` versions of ``key`` (by time, through the (key, ts) index),
        in the order they were written; deletions as tombstones. A key written at 10 Hz for
        a day has 864,000 versions: all of them took seconds."""
        with self._bounded(f"history({key!r})"):
            rows = self.conn.execute(
                f"SELECT seq, {_HIST_FIELDS} FROM history WHERE key = ? ORDER BY ts DESC, seq DESC LIMIT ?",
                (key, limit),
            ).fetchall()
        rows.sort()
        return [_fact_of(r[1:]) for r in rows]

    def fact_as_of(self, key: str, ts: float) -> Fact | None:
        """The version of ``key`` in force at time ``ts`` (``None`` if absent or deleted)."""
        row = self.conn.execute(
            f"SELECT {_HIST_FIELDS} FROM history WHERE key = ? AND ts <= ? ORDER BY ts DESC, seq DESC LIMIT 1",
            (key, ts),
        ).fetchone()
        if row is None or row[6] == "delete":
            return None
        return _fact_of(row)

    def snapshot(self, ts: float) -> dict[str, Fact]:
        """Every fact in force at time ``ts``, by key: per key ever written, its last
        version at ``ts`` through the (key, ts) index (a window over the whole history took
        20 times as long), within READ_TIME_LIMIT."""
        with self._bounded(f"snapshot(as_of={ts!r})"):
            rows = self.conn.execute(
                "SELECT h.key, h.value, h.format, h.version, h.ts, h.writer, h.op"
                " FROM (SELECT DISTINCT key FROM history) AS k JOIN history AS h ON h.seq ="
                " (SELECT seq FROM history WHERE key = k.key AND ts <= ? ORDER BY ts DESC, seq DESC LIMIT 1)"
                " WHERE h.op = 'set' ORDER BY h.key",
                (ts,),
            ).fetchall()
        return {r[0]: _fact_of(r) for r in rows}

    @contextlib.contextmanager
    def _bounded(self, what: str) -> Iterator[None]:
        """A read on the main connection stopped by a progress handler past READ_TIME_LIMIT
        (a read only: an interrupted SELECT leaves the transaction it is in as it was)."""
        deadline = time.monotonic() + READ_TIME_LIMIT
        self.conn.set_progress_handler(lambda: 1 if time.monotonic() > deadline else 0, 10000)
        try:
            yield
        except sqlite3.OperationalError as exc:
            if "interrupted" not in str(exc):
                raise
            raise LimitExceeded(f"{what} stopped after {READ_TIME_LIMIT:g} s (the limit READ_TIME_LIMIT); read "
                                "less at once (get(key, as_of=...) per key, or sql() with a LIMIT)",
                                limit="READ_TIME_LIMIT", maximum=READ_TIME_LIMIT) from None
        finally:
            self.conn.set_progress_handler(None, 0)

    def purge(self, keys: list[str], constraint_ids: list[str], commit: bool) -> None:
        """Delete ``keys``' current rows and every version in their history, and the log
        entries of ``constraint_ids`` (retention: see :meth:`Blackboard.purge`)."""
        statements: list[tuple[str, tuple]] = []
        if constraint_ids and not self._purge_index:
            statements.append(("CREATE INDEX IF NOT EXISTS constraint_history_id ON constraint_history (id)", ()))
        for what, col, values in (("facts", "key", keys), ("history", "key", keys),
                                  ("constraint_history", "id", constraint_ids)):
            for i in range(0, len(values), 500):
                part = tuple(values[i:i + 500])
                statements.append((f"DELETE FROM {what} WHERE {col} IN ({', '.join('?' * len(part))})", part))
        if statements:
            self._run(commit, *statements)
            self._purge_index = self._purge_index or bool(constraint_ids)

    # -- constraints -------------------------------------------------------------
    def put_constraint(self, c: dict[str, Any], ts: float, writer: str, commit: bool) -> None:
        """Store constraint ``c`` (the dict of :meth:`Blackboard.constraints`) and log it."""
        vals = (c["id"], c["expr"], c["kind"], int(c["hard"]), c["weight"], c["owner"], c["created"], c["expiry"])
        self._run(
            commit,
            (f"INSERT INTO constraints ({_CFIELDS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", vals),
            (f"INSERT INTO constraint_history ({_CFIELDS}, op, ts, writer) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'add', ?, ?)",
             vals + (ts, writer)),
        )

    def drop_constraint(self, c: dict[str, Any], op: str, ts: float, writer: str, commit: bool) -> None:
        """Remove constraint ``c`` and log why (``op`` ``'retract'`` or ``'expire'``)."""
        vals = (c["id"], c["expr"], c["kind"], int(c["hard"]), c["weight"], c["owner"], c["created"], c["expiry"])
        self._run(
            commit,
            ("DELETE FROM constraints WHERE id = ?", (c["id"],)),
            (f"INSERT INTO constraint_history ({_CFIELDS}, op, ts, writer) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
             vals + (op, ts, writer)),
        )

    def load_constraints(self) -> list[dict[str, Any]]:
        """The constraints in force, oldest first."""
        rows = self.conn.execute(f"SELECT {_CFIELDS} FROM constraints ORDER BY created, rowid").fetchall()
        names = _CFIELDS.split(", ")
        out = []
        for r in rows:
            d = dict(zip(names, r, strict=False))
            d["hard"] = bool(d["hard"])
            out.append(d)
        return out

    def constraint_log(self) -> list[dict[str, Any]]:
        """Every add, retraction and expiry, oldest first."""
        cur = self.conn.execute(f"SELECT seq, {_CFIELDS}, op, ts, writer FROM constraint_history ORDER BY seq")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=False)) for r in cur.fetchall()]

    def used_ids(self) -> Iterator[str]:
        """Every constraint id ever used (so generated ids are never reused)."""
        for (cid,) in self.conn.execute("SELECT DISTINCT id FROM constraint_history"):
            yield cid

    def change_marker(self) -> tuple[int, int]:
        """Changes whenever facts or constraints change (for read-only refreshes)."""
        a = self.conn.execute("SELECT MAX(seq) FROM history").fetchone()[0] or 0
        b = self.conn.execute("SELECT MAX(seq) FROM constraint_history").fetchone()[0] or 0
        return (a, b)

    def _run(self, commit: bool, *statements: tuple[str, tuple]) -> None:
        ex = self.conn.execute
        if not commit:
            for sql, params in statements:
                ex(sql, params)
            return
        ex("BEGIN")
        try:
            for sql, params in statements:
                ex(sql, params)
            ex("COMMIT")
        except BaseException:
            self.rollback()
            raise


# -- sql() --------------------------------------------------------------------------------
def _sql_params(params: Any) -> Any:
    """``params`` if sqlite3 can bind it (a list/tuple, or a dict by name, of None, int,
    float, str or bytes); else :class:`InvalidArgument`."""
    if isinstance(params, (list, tuple)):
        values = list(params)
    elif isinstance(params, dict):
        if not all(isinstance(k, str) for k in params):
            raise InvalidArgument("sql() parameters by name need string names")
        values = list(params.values())
    else:
        raise InvalidArgument(f"sql() parameters must be a list or a dict, not {type(params).__name__}")
    for v in values:
        if v is None or type(v) in (str, bytes, float):
            continue
        if isinstance(v, numbers.Integral) and not isinstance(v, bool) and -(2 ** 63) <= int(v) < 2 ** 63:
            continue
        raise InvalidArgument(f"a sql() parameter must be null, a number (64-bit if whole), a string or bytes, "
                              f"not {short(v)}")
    return tuple(params) if isinstance(params, list) else params


_REFUSALS = {
    "rows": ("SQL_MAX_ROWS", SQL_MAX_ROWS),
    "bytes": ("SQL_MAX_ANSWER_BYTES", SQL_MAX_ANSWER_BYTES),
    "value": ("SQL_MAX_ANSWER_BYTES", SQL_MAX_ANSWER_BYTES),
    "like": ("SQL_MAX_LIKE_PATTERN", SQL_MAX_LIKE_PATTERN),
    "time": ("SQL_TIME_LIMIT", SQL_TIME_LIMIT),
}


def _sql_refusal(exc: Refused, query: str) -> BlackboardError:
    """The typed error for a refused query; the message names the limit and what to do."""
    q = short(query)
    if exc.kind == "time":
        return LimitExceeded(f"sql() stopped {q} after {SQL_TIME_LIMIT:g} s (the limit SQL_TIME_LIMIT); "
                             "make it cheaper: add a WHERE on an indexed column or a LIMIT",
                             limit="SQL_TIME_LIMIT", maximum=SQL_TIME_LIMIT)
    if exc.kind == "value":
        return LimitExceeded(f"sql() refused {q}: a value would be longer than {SQL_MAX_ANSWER_BYTES:,} bytes "
                             "(the limit SQL_MAX_ANSWER_BYTES); select a part of it (substr)",
                             limit="SQL_MAX_ANSWER_BYTES", maximum=SQL_MAX_ANSWER_BYTES)
    if exc.kind == "like":
        return LimitExceeded(f"sql() refused {q}: a LIKE or GLOB pattern is longer than {SQL_MAX_LIKE_PATTERN:,} "
                             "bytes (the limit SQL_MAX_LIKE_PATTERN); use a shorter pattern",
                             limit="SQL_MAX_LIKE_PATTERN", maximum=SQL_MAX_LIKE_PATTERN)
    if exc.kind in _REFUSALS:
        limit, maximum = _REFUSALS[exc.kind]
        return LimitExceeded(f"sql() refused {q}: it would return {exc}", limit=limit, maximum=maximum)
    if exc.kind == "read_only":
        return BlackboardError(f"sql() is read-only; refused {q}: {exc}")
    return BlackboardError(f"sql() failed on {q}: {exc}")


class _SqlHelper:
    """The helper process that runs a file board's sql() queries (see
    :mod:`blackboard.sqlworker`); killed at a query's time limit and started again."""

    def __init__(self, uri: str) -> None:
        self.uri = uri
        self.proc: subprocess.Popen | None = None
        self.ready = False

    def query(self, query: str, params: Any, limits: dict[str, Any]) -> tuple[list[str], list[tuple]]:
        self._ensure()
        assert self.proc is not None and self.proc.stdin is not None
        body = marshal.dumps((query, params, limits))
        try:
            self.proc.stdin.write(struct.pack(">I", len(body)) + body)
        except OSError:
            self._kill()
            raise Refused("failed", "the sql() helper process exited; try again") from None
        answer = self._read(time.monotonic() + float(limits["time"]) + SQL_KILL_GRACE)
        if answer is None:
            self._kill(restart=True)
            raise Refused("time", "the time limit")
        if answer[0] == "ok":
            return answer[1], answer[2]
        raise Refused(answer[1], answer[2])

    def _ensure(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        if not self.ready:
            answer = self._read(time.monotonic() + SQL_HELPER_START_TIMEOUT)
            if answer is None or answer[0] != "ready":
                self._kill()
                why = answer[2] if answer is not None and len(answer) > 2 else "it did not start"
                raise Refused("failed", f"cannot start the sql() helper process: {why}")
            self.ready = True

    def _start(self) -> None:
        self.ready = False
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-I", "-S", _SQLWORKER, self.uri, str(SQL_MAX_ANSWER_BYTES),
                 str(SQL_MAX_LIKE_PATTERN), str(BUSY_TIMEOUT_MS)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, bufsize=0, close_fds=True,
            )
        except OSError as exc:
            self.proc = None
            raise Refused("failed", f"cannot start the sql() helper process ({sys.executable}): {exc}") from None

    def _read(self, deadline: float) -> Any | None:
        """One frame from the helper, or None at the deadline or if it exited."""
        assert self.proc is not None and self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        buf = bytearray()
        need = 4
        body_len: int | None = None
        while len(buf) < need:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, max(need - len(buf), 65536))
            if not chunk:
                return None
            buf += chunk
            if body_len is None and len(buf) >= 4:
                (body_len,) = struct.unpack(">I", bytes(buf[:4]))
                if body_len > 4 * SQL_MAX_ANSWER_BYTES + (1 << 20):
                    return None  # never sent by a sound helper
                need = 4 + body_len
        return marshal.loads(bytes(buf[4:need]))

    def _kill(self, restart: bool = False) -> None:
        proc, self.proc, self.ready = self.proc, None, False
        if proc is not None:
            with contextlib.suppress(OSError):
                proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(1.0)
            for f in (proc.stdin, proc.stdout):
                with contextlib.suppress(OSError):
                    if f is not None:
                        f.close()
        if restart:  # the next query finds it started (Python's start-up overlaps the wait)
            with contextlib.suppress(Refused):
                self._start()

    def close(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            if proc.stdin is not None:
                proc.stdin.close()  # the helper exits at the end of its input
        try:
            proc.wait(1.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(1.0)
        with contextlib.suppress(OSError):
            if proc.stdout is not None:
                proc.stdout.close()
