"""Read-only ad-hoc SQL for :meth:`blackboard.store.Store.sql`, with bounded answers.

SQLite checks an interrupt (``Connection.interrupt()``, or a progress handler) only between
steps of its virtual machine, and a single step can run for seconds or minutes: a ``LIKE``
or ``instr()`` over long texts, a big sort. So, for a board in a file, each query runs in a
**helper process** (this file, run as a script with nothing but the standard library) on
its own ``mode=ro`` connection; the board waits at most SQL_TIME_LIMIT for the answer and
kills the process past it, so the time limit holds whatever SQLite does, and the CPU is
given back at once. A ``":memory:"`` board cannot be read from another process; there the
query runs in-process on the board's connection, stopped by a progress handler and by a
timer's ``interrupt()``, which hold only between steps (``":memory:"`` boards are for tests
and scripts, not for central).

Either way the connection refuses everything but reading (:func:`read_only_authorizer`),
SQLite's own limits bound one value (SQL_MAX_ANSWER_BYTES) and a LIKE/GLOB pattern
(SQL_MAX_LIKE_PATTERN), and :func:`fetch_bounded` stops reading at SQL_MAX_ROWS rows or
SQL_MAX_ANSWER_BYTES of answer (its size as JSON, about).

Protocol with the helper (frames of a 4-byte big-endian length and a :mod:`marshal`
body): it sends ``("ready", sqlite_version)`` or ``("error", kind, text)`` once, then for
each ``(query, params, limits)`` it receives, ``("ok", names, rows)`` or
``("error", kind, text)``; it exits when its input closes. ``kind`` is one of
:data:`KINDS`.
"""
from __future__ import annotations

import marshal
import os
import sqlite3
import struct
import sys
import time
from typing import Any, Callable

__all__ = ["read_only_authorizer", "fetch_bounded", "configure", "Refused", "KINDS", "run_query", "main"]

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

#: kinds of refusal: over SQL_MAX_ROWS, over SQL_MAX_ANSWER_BYTES, a value over the length
#: limit, a LIKE/GLOB pattern over its limit, over SQL_TIME_LIMIT, a write, any other failure
KINDS = ("rows", "bytes", "value", "like", "time", "read_only", "failed")


def read_only_authorizer(action: int, arg1: str | None, arg2: str | None, db: str | None, trigger: str | None) -> int:
    """sqlite3 authorizer that allows reading only (SELECT, and argument-less read pragmas)."""
    if action in _ALLOWED:
        return sqlite3.SQLITE_OK
    if action == sqlite3.SQLITE_PRAGMA:
        name = (arg1 or "").lower()
        if name in _SCHEMA_PRAGMAS or (arg2 is None and name in _READ_PRAGMAS):
            return sqlite3.SQLITE_OK
    return sqlite3.SQLITE_DENY


class Refused(Exception):
    """A query refused or stopped; ``kind`` is one of :data:`KINDS`."""

    def __init__(self, kind: str, text: str) -> None:
        super().__init__(text)
        self.kind = kind


def _size(value: Any) -> int:
    """About the bytes of ``value`` in a JSON answer (``json.dumps``, ASCII escapes; a
    blob as its ``repr``)."""
    t = type(value)
    if t is str:
        return len(value) + 2 if value.isascii() else 6 * len(value) + 2
    if t is bytes:
        return 4 * len(value) + 3
    return 24


def fetch_bounded(cur: sqlite3.Cursor, max_rows: int, max_bytes: int) -> tuple[list[str], list[tuple]]:
    """The column names and rows of ``cur``, read in batches; :class:`Refused` as soon as
    there are more than ``max_rows`` rows or the answer passes ``max_bytes``."""
    names = [d[0] for d in cur.description or ()]
    per_row = 2 + sum(len(n) + 4 for n in names)
    rows: list[tuple] = []
    size = 2
    while True:
        batch = cur.fetchmany(1000)
        if not batch:
            return names, rows
        for row in batch:
            size += per_row + sum(map(_size, row))
        rows.extend(batch)
        if len(rows) > max_rows:
            raise Refused("rows", f"more than {max_rows:,} rows (SQL_MAX_ROWS); add a LIMIT")
        if size > max_bytes:
            raise Refused("bytes", f"an answer of more than {max_bytes:,} bytes (SQL_MAX_ANSWER_BYTES); "
                                   "select fewer rows or columns, or use LIMIT and OFFSET")


def configure(conn: sqlite3.Connection, max_value: int, max_like: int) -> tuple[int, int]:
    """Set SQLite's length limits on ``conn``; returns the previous ones (to restore)."""
    old_len = conn.setlimit(sqlite3.SQLITE_LIMIT_LENGTH, max_value)
    old_like = conn.setlimit(sqlite3.SQLITE_LIMIT_LIKE_PATTERN_LENGTH, max_like)
    return old_len, old_like


def _classify(exc: sqlite3.Error) -> Refused:
    text = str(exc)
    if "interrupted" in text:
        return Refused("time", text)
    if "too big" in text:
        return Refused("value", text)
    if "pattern too complex" in text:
        return Refused("like", text)
    if "not authorized" in text or "readonly" in text or "read-only" in text:
        return Refused("read_only", text)
    return Refused("failed", text)


def run_query(conn: sqlite3.Connection, query: str, params: Any, limits: dict[str, Any],
              stop: Callable[[], bool]) -> tuple[list[str], list[tuple]]:
    """Run one statement on ``conn`` within ``limits`` (``rows``, ``bytes``); ``stop()``
    is polled by the progress handler. :class:`Refused` on every failure."""
    conn.set_progress_handler(lambda: 1 if stop() else 0, 1000)
    cur = None
    try:
        cur = conn.execute(query, params)
        return fetch_bounded(cur, limits["rows"], limits["bytes"])
    except sqlite3.Error as exc:
        raise _classify(exc) from None
    except (OverflowError, ValueError, TypeError) as exc:  # a parameter sqlite3 cannot bind
        raise Refused("failed", str(exc)) from None
    finally:
        if cur is not None:
            cur.close()
        conn.set_progress_handler(None, 0)


# -- the helper process ------------------------------------------------------------------
def _send(out: Any, doc: Any) -> None:
    body = marshal.dumps(doc)
    out.write(struct.pack(">I", len(body)) + body)
    out.flush()


def _recv(inp: Any) -> Any:
    head = inp.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack(">I", head)
    body = inp.read(n)
    if len(body) < n:
        return None
    return marshal.loads(body)


def main(argv: list[str]) -> int:
    """The helper: ``python sqlworker.py URI MAX_VALUE MAX_LIKE BUSY_MS``."""
    uri, max_value, max_like, busy_ms = argv[0], int(argv[1]), int(argv[2]), int(argv[3])
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    try:
        conn = sqlite3.connect(uri, uri=True, isolation_level=None)
        conn.execute(f"PRAGMA busy_timeout = {busy_ms}")
        conn.execute("PRAGMA query_only = ON")
        conn.set_authorizer(read_only_authorizer)
        configure(conn, max_value, max_like)
    except sqlite3.Error as exc:
        _send(out, ("error", "failed", f"cannot open {uri}: {exc}"))
        return 1
    _send(out, ("ready", sqlite3.sqlite_version))
    while True:
        request = _recv(inp)
        if request is None:
            return 0
        query, params, limits = request
        deadline = time.monotonic() + float(limits["time"])

        def past(d: float = deadline) -> bool:
            return time.monotonic() > d

        try:
            names, rows = run_query(conn, query, params, limits, past)
        except Refused as exc:
            _send(out, ("error", exc.kind, str(exc)))
            continue
        try:
            _send(out, ("ok", names, rows))
        except ValueError as exc:  # marshal: a value it cannot carry
            _send(out, ("error", "failed", f"cannot return the answer: {exc}"))


if __name__ == "__main__":  # pragma: no cover - run by Store as a helper process
    os.environ.pop("PYTHONSTARTUP", None)
    sys.exit(main(sys.argv[1:]))
