"""Durable task trees: the task layer's nodes in central's SQLite file.

The task layer (:mod:`router.tasks`) runs on central's control thread, inside the
blackboard's batch transaction; at the end of every step it hands the nodes that
changed in that step to :meth:`TaskStore.save`, which writes them with the same
connection, so they commit together with the blackboard writes of the batch (the
node's time points and constraints) and before any answer of the batch is sent.
:meth:`TaskStore.load` reads them back when central starts on an existing file.

Tables (in the blackboard's file, next to the blackboard's own and central's
``messages``; this module never touches those):

``task_nodes(id PRIMARY KEY, parent, label, name, cls, state, module, sender, created, updated,
handling_start, handling_end, planning_start, planning_end, achievement_start, achievement_end, data, doc)``
    one row per node, upserted whenever the node changed. ``state`` is the node's own
    state (``pending``, ``active``, ``planned``, ``achieved``, ``failed``, ``killed``;
    suspension is ``doc.suspended``); the ``<interval>_<start|end>`` columns are the
    times its time points happened (NULL: not yet); ``data`` the message body as the
    handler gets it; ``doc`` JSON with the rest (flags, owned constraint ids, the
    sender's constraint expressions, retries, failure, monitor, handled, suspended,
    patched, timeout, decision), omitting fields that have a new node's value.
    A node's children are the rows with its id as ``parent``, in id order (the order they
    were created in, which is their order).
``task_history(node, seq, time, what)``
    a node's history (``tca explain --history``), appended to, never rewritten.
``task_pruned(id PRIMARY KEY, root, label, key, name, cls, state, ended, pruned)``
    a tombstone for each pruned node (retention: :meth:`TaskStore.prune`), so that
    ``tca explain`` can say when it went; only the newest PRUNED_KEEP are kept, and
    ``task_meta`` (``pruned_max_id``, ``pruned_last``, ``pruned_nodes``, ``pruned_trees``)
    says what went before them.

The doc of version 2 has ``key`` (the time points' name, when it is not the label) and
``spent`` (constraint ids the node owned and that were retracted). Version 1 rows have
neither: their key is their label, as it was then.

The schema is recorded in ``schema_version`` as component ``'tasks'``, version 2.
"""
from __future__ import annotations

import json
import re
import sqlite3
import time
from typing import Any, Iterable

from .nodes import INTERVALS, Node, NodeState, tp

__all__ = ["TaskStore", "COMPONENT", "SCHEMA_VERSION"]

COMPONENT = "tasks"
SCHEMA_VERSION = 2
#: Tombstones of pruned nodes kept (newest first); older ones are summed up in task_meta.
PRUNED_KEEP = 10000
#: Ids per DELETE statement (SQLite's default limit of host parameters is 32766).
_CHUNK = 500

_POINTS = tuple((which, iv) for iv in INTERVALS for which in ("start", "end"))
_POINT_COLUMNS = tuple(f"{iv}_{which}" for which, iv in _POINTS)  # handling_start, handling_end, ...

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS task_nodes (id INTEGER PRIMARY KEY, parent INTEGER NOT NULL,"
    " label TEXT NOT NULL, name TEXT NOT NULL, cls TEXT NOT NULL, state TEXT NOT NULL, module TEXT NOT NULL,"
    " sender TEXT NOT NULL, created REAL NOT NULL, updated REAL NOT NULL, "
    + ", ".join(f"{c} REAL" for c in _POINT_COLUMNS) + ", data BLOB, doc TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS task_history (node INTEGER NOT NULL, seq INTEGER NOT NULL, time REAL NOT NULL,"
    " what TEXT NOT NULL, PRIMARY KEY (node, seq)) WITHOUT ROWID",
    "CREATE TABLE IF NOT EXISTS task_pruned (id INTEGER PRIMARY KEY, root INTEGER NOT NULL, label TEXT NOT NULL,"
    " key TEXT NOT NULL, name TEXT NOT NULL, cls TEXT NOT NULL, state TEXT NOT NULL, ended REAL, pruned REAL NOT NULL)",
    "CREATE INDEX IF NOT EXISTS task_pruned_label ON task_pruned (label)",
    "CREATE INDEX IF NOT EXISTS task_pruned_key ON task_pruned (key)",
    "CREATE TABLE IF NOT EXISTS task_meta (name TEXT PRIMARY KEY, value) WITHOUT ROWID",
)
_COLUMNS = ("id", "parent", "label", "name", "cls", "state", "module", "sender", "created", "updated",
            *_POINT_COLUMNS, "data", "doc")
# data is NULL in an update that does not change it (it is written when it changes: a retry's new data)
_UPSERT = (
    f"INSERT INTO task_nodes ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' * len(_COLUMNS))})"
    " ON CONFLICT (id) DO UPDATE SET state = excluded.state, module = excluded.module, updated = excluded.updated, "
    + ", ".join(f"{c} = excluded.{c}" for c in _POINT_COLUMNS)
    + ", data = COALESCE(excluded.data, task_nodes.data), doc = excluded.doc"
)
_HISTORY = "INSERT OR REPLACE INTO task_history (node, seq, time, what) VALUES (?, ?, ?, ?)"
_POINT_ID = re.compile(r"(?:start|end)\(n(\d+)\.")

# The Node fields kept in ``doc`` (the rest have columns; children are derived; history
# has its table; waiting_on is worked out again on restore; restored and changes are not
# persisted). Only those that differ from a new node's are written (the defaults are falsy).
_DOC_FIELDS = ("flags", "constraints", "user_constraints", "retries", "failure", "monitor", "patched",
               "handled", "suspended", "timeout", "decision", "spent")
_ENCODE = json.JSONEncoder(default=str, separators=(",", ":")).encode


def _doc(node: Node) -> str:
    d = node.__dict__
    doc = {f: d[f] for f in _DOC_FIELDS if d[f]}
    if node.key != node.label:
        doc["key"] = node.key
    return _ENCODE(doc)


class TaskStore:
    """Reads and writes task nodes with ``conn``, the blackboard's own connection (so the
    writes belong to the transaction the caller is in)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn
        self._saved: dict[int, int] = {}  # node id -> history entries written
        self._data: dict[int, bytes] = {}  # node id -> the data object written (unchanged if the same)
        self._tombs: int | None = None  # rows in task_pruned (counted once, then kept up to date)
        for stmt in _SCHEMA:
            conn.execute(stmt)
        try:
            conn.execute("INSERT OR IGNORE INTO schema_version (component, version, name, applied)"
                         " VALUES (?, ?, ?, ?)", (COMPONENT, 1, "task_nodes, task_history", time.time()))
            conn.execute("INSERT OR IGNORE INTO schema_version (component, version, name, applied)"
                         " VALUES (?, ?, ?, ?)", (COMPONENT, SCHEMA_VERSION,
                                                  "scoped keys, spent constraints, task_pruned, task_meta",
                                                  time.time()))
        except sqlite3.OperationalError:  # a file without the blackboard's version table
            pass

    def save(self, nodes: Iterable[Node]) -> int:
        """Upsert ``nodes`` and append their new history entries; returns the count. On a
        database error nothing is counted as written: the same nodes may be saved again."""
        now = time.time()
        rows: list[tuple[Any, ...]] = []
        hist: list[tuple[int, int, float, str]] = []
        written: list[tuple[int, int, bytes]] = []
        saved, data_of = self._saved, self._data
        for n in nodes:
            nid, times, key, data = n.id, n.times, n.key, n.data
            done = saved.get(nid, 0)
            if len(n.history) > done:
                hist.extend((nid, done + i, t, what) for i, (t, what) in enumerate(n.history[done:]))
            written.append((nid, len(n.history), data))
            rows.append((nid, n.parent, n.label, n.name, n.cls, n.state, n.module, n.sender, n.created, now,
                         *[times.get(f"{which}({key}.{iv})") for which, iv in _POINTS],
                         None if data_of.get(nid) is data else data, _doc(n)))  # None: unchanged, kept
        self.conn.executemany(_UPSERT, rows)
        if hist:
            self.conn.executemany(_HISTORY, hist)
        for nid, count, data in written:
            saved[nid] = count
            data_of[nid] = data
        return len(rows)

    def largest_point_id(self) -> int:
        """The largest N of a default-labelled time point ``start(nN.*)``/``end(nN.*)`` among
        the blackboard's facts: a file written before trees were durable has no rows, but
        its time points name the ids its trees used."""
        best = 0
        try:
            for which in ("start", "end"):
                for (key,) in self.conn.execute("SELECT key FROM facts WHERE key GLOB ?", (f"{which}(n[0-9]*",)):
                    m = _POINT_ID.match(key)
                    if m:
                        best = max(best, int(m.group(1)))
        except sqlite3.OperationalError:  # no facts table: not a blackboard file
            return 0
        return best

    def load(self) -> list[Node]:
        """Every stored node, in id order, with its history and its children's ids."""
        nodes: dict[int, Node] = {}
        cur = self.conn.execute(f"SELECT {', '.join(_COLUMNS)} FROM task_nodes ORDER BY id")
        for row in cur:
            nid, parent, label, name, cls, state, module, sender, created, _updated = row[:10]
            data, doc = row[-2:]
            fields = json.loads(doc)
            node = Node(nid, label, name, cls, sender, module, parent, bytes(data or b""), state=NodeState(state),
                        created=created, key=str(fields.get("key") or label))
            for (which, iv), t in zip(_POINTS, row[10:-2], strict=True):
                if t is not None:
                    node.times[tp(node.key, which, iv)] = t
            for k, v in fields.items():
                if k in _DOC_FIELDS:
                    setattr(node, k, v)
            nodes[nid] = node
            self._data[nid] = node.data
        for nid, t, what in self.conn.execute("SELECT node, time, what FROM task_history ORDER BY node, seq"):
            n = nodes.get(nid)
            if n is not None:
                n.history.append((t, what))
        for n in nodes.values():
            self._saved[n.id] = len(n.history)
            p = nodes.get(n.parent)
            if p is not None:
                p.children.append(n.id)
        return list(nodes.values())

    # -- retention ------------------------------------------------------------------------------
    def prune(self, nodes: list[Node], roots: dict[int, int], ended: dict[int, float], now: float) -> None:
        """Delete ``nodes`` (whole ended trees: ``roots`` maps each node id to its root's
        id, ``ended`` each root to the time its tree ended) and their history, leaving a
        tombstone each (the newest PRUNED_KEEP are kept) and the totals in ``task_meta``."""
        if not nodes:
            return
        ex = self.conn.execute
        ids = [n.id for n in nodes]
        for i in range(0, len(ids), _CHUNK):
            part = ids[i:i + _CHUNK]
            marks = ", ".join("?" * len(part))
            ex(f"DELETE FROM task_nodes WHERE id IN ({marks})", part)
            ex(f"DELETE FROM task_history WHERE node IN ({marks})", part)
        self.conn.executemany(
            "INSERT OR REPLACE INTO task_pruned (id, root, label, key, name, cls, state, ended, pruned)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [(n.id, roots[n.id], n.label, n.key, n.name, n.cls, n.state, ended.get(roots[n.id]), now) for n in nodes])
        if self._tombs is None:
            self._tombs = int(ex("SELECT COUNT(*) FROM task_pruned").fetchone()[0])
        else:
            self._tombs += len(nodes)
        if self._tombs > PRUNED_KEEP + PRUNED_KEEP // 10:  # trimmed now and then, not on every prune
            row = ex("SELECT id FROM task_pruned ORDER BY id DESC LIMIT 1 OFFSET ?", (PRUNED_KEEP,)).fetchone()
            if row is not None:
                ex("DELETE FROM task_pruned WHERE id <= ?", (row[0],))
            self._tombs = PRUNED_KEEP
        meta = self.meta()
        new = {"pruned_max_id": max(int(meta.get("pruned_max_id") or 0), max(ids)), "pruned_last": now,
               "pruned_nodes": int(meta.get("pruned_nodes") or 0) + len(ids),
               "pruned_trees": int(meta.get("pruned_trees") or 0) + len(set(roots[i] for i in ids))}
        self.conn.executemany("INSERT OR REPLACE INTO task_meta (name, value) VALUES (?, ?)", list(new.items()))
        for nid in ids:
            self._saved.pop(nid, None)
            self._data.pop(nid, None)

    def meta(self) -> dict[str, Any]:
        """The retention totals: ``pruned_max_id``, ``pruned_last``, ``pruned_nodes``, ``pruned_trees``."""
        return dict(self.conn.execute("SELECT name, value FROM task_meta").fetchall())

    def tombstone(self, ref: Any) -> dict[str, Any] | None:
        """The tombstone of a pruned node, by id or by label or key (the newest), or None."""
        cols = ("id", "root", "label", "key", "name", "cls", "state", "ended", "pruned")
        q = f"SELECT {', '.join(cols)} FROM task_pruned"
        if isinstance(ref, int) or (isinstance(ref, str) and ref.isdigit()):
            row = self.conn.execute(q + " WHERE id = ?", (int(ref),)).fetchone()
        else:
            row = self.conn.execute(q + " WHERE key = ? ORDER BY id DESC LIMIT 1", (str(ref),)).fetchone() or \
                self.conn.execute(q + " WHERE label = ? ORDER BY id DESC LIMIT 1", (str(ref),)).fetchone()
        return dict(zip(cols, row, strict=True)) if row is not None else None
