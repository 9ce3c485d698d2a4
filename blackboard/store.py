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
import pathlib
import sqlite3
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

from blackboard.errors import BlackboardError, NotFound
from blackboard.facts import Fact, decode

__all__ = ["Store", "migration", "migrate", "MIGRATIONS", "COMPONENT", "read_only_authorizer"]

COMPONENT = "blackboard"
BUSY_TIMEOUT_MS = 5000
#: Page size of a file this module creates (an existing file keeps its own).
NEW_FILE_PAGE_SIZE = 1024
#: Checkpoint the WAL (the only fsync under synchronous=NORMAL) every this many pages.
WAL_AUTOCHECKPOINT_PAGES = 10000


SQL_TIME_LIMIT = 0.5     # seconds a read-only sql() query may run (it holds the database thread)
SQL_MAX_ROWS = 100_000   # rows a sql() query may return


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


# -- the read-only guard ------------------------------------------------------------
#: pragmas that only describe the schema, whatever their argument (a table name)
_SCHEMA_PRAGMAS = frozenset(
    {"table_info", "table_xinfo", "table_list", "index_list", "index_info", "index_xinfo", "foreign_key_list"}
)
#: pragmas that are reads when called without an argument (with one, they set)
_READ_PRAGMAS = _SCHEMA_PRAGMAS | frozenset(
    {
        "database_list", "collation_list", "function_list", "pragma_list", "user_version",
        "schema_version", "data_version", "page_count", "page_size", "freelist_count",
        "journal_mode", "encoding", "compile_options",
    }
)
_ALLOWED = {
    sqlite3.SQLITE_SELECT,
    sqlite3.SQLITE_READ,
    sqlite3.SQLITE_FUNCTION,
    getattr(sqlite3, "SQLITE_RECURSIVE", 33),
}


def read_only_authorizer(action: int, arg1: str | None, arg2: str | None, db: str | None, trigger: str | None) -> int:
    """sqlite3 authorizer that allows reading only (SELECT, and argument-less read pragmas)."""
    if action in _ALLOWED:
        return sqlite3.SQLITE_OK
    if action == sqlite3.SQLITE_PRAGMA:
        name = (arg1 or "").lower()
        if name in _SCHEMA_PRAGMAS or (arg2 is None and name in _READ_PRAGMAS):
            return sqlite3.SQLITE_OK
    return sqlite3.SQLITE_DENY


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
        self._reader: sqlite3.Connection | None = None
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

    def reader(self) -> sqlite3.Connection:
        """The connection for ad-hoc SQL: a separate ``mode=ro`` connection for a file
        (for ``":memory:"`` the main one; callers add :func:`read_only_authorizer`)."""
        if self.memory:
            return self.conn
        if self._reader is None:
            conn = sqlite3.connect(self._uri("ro"), uri=True, isolation_level=None, check_same_thread=False)
            conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            conn.execute("PRAGMA query_only = ON")
            conn.set_authorizer(read_only_authorizer)
            self._reader = conn
        return self._reader

    def sql(self, query: str, params: Any = ()) -> list[dict[str, Any]]:
        """Run one read-only statement; rows as dicts. Writes are refused."""
        conn = self.reader()
        own = conn is self.conn
        if own:
            conn.set_authorizer(read_only_authorizer)
        deadline = time.monotonic() + SQL_TIME_LIMIT
        # A runaway query (a recursive CTE, a huge join) must not hold the board: interrupt it.
        conn.set_progress_handler(lambda: 1 if time.monotonic() > deadline else 0, 10000)
        try:
            cur = conn.execute(query, params)
            names = [d[0] for d in cur.description or ()]
            rows = cur.fetchmany(SQL_MAX_ROWS + 1)
            if len(rows) > SQL_MAX_ROWS:
                raise BlackboardError(f"sql() returned more than {SQL_MAX_ROWS} rows for {query!r}; add a LIMIT")
            return [dict(zip(names, row)) for row in rows]
        except sqlite3.OperationalError as exc:
            if "interrupted" in str(exc):
                raise BlackboardError(f"sql() stopped {query!r} after {SQL_TIME_LIMIT:g} s (the limit)") from None
            if "not authorized" in str(exc) or "readonly" in str(exc) or "read-only" in str(exc):
                raise BlackboardError(f"sql() is read-only; refused {query!r}: {exc}") from None
            raise BlackboardError(f"sql() failed on {query!r}: {exc}") from None
        except sqlite3.DatabaseError as exc:
            if "not authorized" in str(exc) or "readonly" in str(exc) or "read-only" in str(exc):
                raise BlackboardError(f"sql() is read-only; refused {query!r}: {exc}") from None
            raise BlackboardError(f"sql() failed on {query!r}: {exc}") from None
        finally:
            conn.set_progress_handler(None, 0)
            if own:
                conn.set_authorizer(None)

    def close(self) -> None:
        """Close the connections (idempotent)."""
        for conn in (self._reader, getattr(self, "conn", None)):
            if conn is not None:
                try:
                    conn.close()
                except sqlite3.Error:
                    pass
        self._reader = None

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

    def history(self, key: str) -> list[Fact]:
        """Every version of ``key``, oldest first; deletions as tombstones."""
        rows = self.conn.execute(
            f"SELECT {_HIST_FIELDS} FROM history WHERE key = ? ORDER BY seq", (key,)
        ).fetchall()
        return [_fact_of(r) for r in rows]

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
        """Every fact in force at time ``ts``, by key."""
        rows = self.conn.execute(
            f"SELECT {_HIST_FIELDS} FROM (SELECT {_HIST_FIELDS}, ROW_NUMBER() OVER"
            " (PARTITION BY key ORDER BY ts DESC, seq DESC) AS rn FROM history WHERE ts <= ?)"
            " WHERE rn = 1 AND op = 'set' ORDER BY key",
            (ts,),
        ).fetchall()
        return {r[0]: _fact_of(r) for r in rows}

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
            d = dict(zip(names, r))
            d["hard"] = bool(d["hard"])
            out.append(d)
        return out

    def constraint_log(self) -> list[dict[str, Any]]:
        """Every add, retraction and expiry, oldest first."""
        cur = self.conn.execute(f"SELECT seq, {_CFIELDS}, op, ts, writer FROM constraint_history ORDER BY seq")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]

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
