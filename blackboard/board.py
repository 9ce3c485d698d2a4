"""The blackboard: a global database of facts under constraints.

:class:`Blackboard` is the public face of the package. Facts are dotted keys with
typed values (see :mod:`blackboard.facts`); constraints are expressions over keys
and time points (see :mod:`blackboard.expr`). A numeric key with no fact is a free
variable; with a fact it is fixed to the fact's value. ``start(X)``/``end(X)`` are
time points (seconds since the Unix epoch, the origin ``@0`` being time 0) and can be
facts too, which fixes them.

Writing a fact or adding a *hard* constraint is accepted only if all hard
constraints stay satisfiable together; otherwise :class:`Inconsistent` is raised and
nothing changes (engines, file, watchers). *Soft* constraints (a ``soft=`` weight)
never refuse anything; :meth:`Blackboard.solve` trades them off.

The engines: :class:`blackboard.linear.LinearSystem` (linear arithmetic),
:class:`blackboard.temporal.TemporalNetwork` (difference constraints between time
points), and set intersection here for membership. Everything is stored in one
SQLite file (:mod:`blackboard.store`) and rebuilt from it on open.

Bounded work: every request is held to the limits of :mod:`blackboard.limits` (sizes of
keys, patterns, expressions and answers, how many constraints, which magnitudes the
solvers can take exactly) and refused over them with a typed error that names the limit
(:class:`LimitExceeded`, :class:`ExpressionLimit`); arguments of the wrong type are
:class:`InvalidArgument`, and a solver that raises is :class:`SolverFailed` for that
request only. Every refusal comes before anything changes.

Thread safety: every public method holds one re-entrant lock; :meth:`atomic` holds
it for the whole block. Watch callbacks run in the writer's thread after the commit
and may write to the board.
"""
from __future__ import annotations

import contextlib
import functools
import heapq
import itertools
import logging
import numbers
import re
import sqlite3
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from tca.blackboard.api import Bounds
from tca.blackboard.conflict import Conflict
from tca.blackboard.errors import (
    BlackboardError,
    ExpressionLimit,
    Inconsistent,
    InvalidArgument,
    NotFound,
    ParseError,
    SolverFailed,
)
from tca.blackboard.expr import (
    ORIGIN,
    Difference,
    Linear,
    Member,
    difference_to_linear,
    is_key,
    is_timepoint,
    parse_constraint,
    parse_filter,
)
from tca.blackboard.facts import NUMBER, STRING, Fact, normalise
from tca.blackboard.limits import (
    MAX_CONSTRAINTS,
    MAX_CONSTRAINTS_PER_OWNER,
    MAX_EXPIRIES_PER_REQUEST,
    MAX_HISTORY_VERSIONS,
    MAX_KEY_LENGTH,
    MAX_MAGNITUDE,
    MAX_NAME_LENGTH,
    MAX_PATTERN_CHUNKS,
    MAX_PATTERN_LENGTH,
    MAX_SOFT_WEIGHT,
    MAX_SOLVE_TERMS,
    MIN_SOFT_WEIGHT,
    check_magnitude,
    check_text,
    finite_number,
    over,
    short,
)
from tca.blackboard.store import UPSERT_FACT, Store
from tca.blackboard.temporal import TemporalNetwork

__all__ = ["Blackboard", "Watch", "compile_pattern", "value_filter"]

log = logging.getLogger("blackboard")
_time = time.time
_LISTED = 20  # items of a conflict a refusal's message names
_ID_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:-]*\Z")
_GENERATED_ID = re.compile(r"c(\d+)\Z")

Event = dict[str, Any]


# -- key patterns ---------------------------------------------------------------------
ChunkTest = Callable[[str], bool]


def compile_pattern(pattern: str) -> Callable[[str], bool]:
    """A predicate over keys for a dotted pattern.

    Chunks are separated by dots; ``*`` is exactly one chunk, ``**`` any number of
    chunks (zero included: ``rover.**`` matches ``rover`` too); a ``*`` inside a chunk
    matches any characters but a dot (``leg*``, ``start(*)``). A pattern without
    wildcards matches only itself. :class:`ParseError` on an empty chunk,
    :class:`ExpressionLimit` over MAX_PATTERN_LENGTH characters or MAX_PATTERN_CHUNKS
    chunks, :class:`InvalidArgument` if ``pattern`` is not a string.

    The predicate does no backtracking: a chunk is matched by ``str.find`` of its pieces
    in order, ``**`` by placing each run of chunks between two ``**`` at its leftmost
    fit, so a key costs O(chunks of key x chunks of pattern) chunk tests at worst. A
    wildcard pattern never matches a key longer than MAX_KEY_LENGTH (none can be written).
    """
    if not isinstance(pattern, str):
        raise InvalidArgument(f"a key pattern must be a string, not {type(pattern).__name__}")
    return _compile_pattern(pattern)


@functools.lru_cache(maxsize=1024)
def _compile_pattern(pattern: str) -> Callable[[str], bool]:
    if not pattern:
        raise ParseError("empty key pattern", pattern, 0)
    if len(pattern) > MAX_PATTERN_LENGTH:
        raise ExpressionLimit(f"the key pattern is {len(pattern):,} characters, over the limit "
                              f"MAX_PATTERN_LENGTH = {MAX_PATTERN_LENGTH}; use a shorter pattern",
                              pattern, MAX_PATTERN_LENGTH, limit="MAX_PATTERN_LENGTH",
                              maximum=MAX_PATTERN_LENGTH, value=len(pattern))
    chunks = pattern.split(".")
    if len(chunks) > MAX_PATTERN_CHUNKS:
        raise ExpressionLimit(f"the key pattern has {len(chunks)} chunks, over the limit MAX_PATTERN_CHUNKS = "
                              f"{MAX_PATTERN_CHUNKS}; use fewer chunks (one '**' stands for any number)",
                              pattern, 0, limit="MAX_PATTERN_CHUNKS", maximum=MAX_PATTERN_CHUNKS,
                              value=len(chunks))
    # None stands for '**'; consecutive ones are one
    parts: list[ChunkTest | None] = []
    pos = 0
    for chunk in chunks:
        if not chunk:
            raise ParseError("empty chunk in key pattern", pattern, pos)
        if "**" in chunk and chunk != "**":
            raise ParseError("'**' must be a whole chunk", pattern, pos + chunk.index("**"))
        if chunk != "**":
            parts.append(_chunk_test(chunk))
        elif not parts or parts[-1] is not None:
            parts.append(None)
        pos += len(chunk) + 1
    if "*" not in pattern:
        return pattern.__eq__
    return _key_matcher(parts)


def _any_chunk(chunk: str) -> bool:
    return True  # key chunks are never empty (keys with an empty chunk are refused first)


def _chunk_test(chunk: str) -> ChunkTest:
    """The test of one key chunk against a pattern chunk without '**'."""
    if "*" not in chunk:
        return chunk.__eq__
    if chunk == "*":
        return _any_chunk
    pieces = chunk.split("*")
    first, middles, last = pieces[0], [p for p in pieces[1:-1] if p], pieces[-1]
    least = len(first) + len(last) + sum(map(len, middles))

    def test(c: str) -> bool:
        if len(c) < least or not c.startswith(first) or not c.endswith(last):
            return False
        at, end = len(first), len(c) - len(last)
        for piece in middles:  # leftmost occurrence of each piece in order: greedy is exact here
            at = c.find(piece, at, end)
            if at < 0:
                return False
            at += len(piece)
        return True

    return test


def _key_matcher(parts: list[ChunkTest | None]) -> Callable[[str], bool]:
    """The predicate of a pattern's chunk tests, ``None`` standing for ``**``."""
    if None not in parts:
        tests = tuple(t for t in parts if t is not None)

        def fixed(key: str) -> bool:
            if len(key) > MAX_KEY_LENGTH:
                return False
            cs = key.split(".")
            return len(cs) == len(tests) and "" not in cs and all(t(c) for t, c in zip(tests, cs, strict=False))

        return fixed
    runs: list[tuple[ChunkTest, ...]] = [()]
    for t in parts:
        if t is None:
            runs.append(())
        else:
            runs[-1] = runs[-1] + (t,)
    head, middle, tail = runs[0], runs[1:-1], runs[-1]
    least = sum(map(len, runs))

    def spread(key: str) -> bool:
        if len(key) > MAX_KEY_LENGTH:
            return False
        cs = key.split(".")
        n = len(cs)
        if n < least or "" in cs or not _run_at(head, cs, 0):
            return False
        end = n - len(tail)
        if not _run_at(tail, cs, end):
            return False
        at = len(head)
        for run in middle:  # each run between two '**' at its leftmost fit: greedy is exact
            while at + len(run) <= end and not _run_at(run, cs, at):
                at += 1
            if at + len(run) > end:
                return False
            at += len(run)
        return True

    return spread


def _run_at(run: tuple[ChunkTest, ...], cs: list[str], at: int) -> bool:
    """Whether the chunk tests of ``run`` hold for ``cs[at:]`` one by one."""
    for i, t in enumerate(run):
        if not t(cs[at + i]):
            return False
    return True


@functools.lru_cache(maxsize=256)
def _filter(where: str) -> Callable[[Any], bool]:
    return parse_filter(where)


def value_filter(where: Any) -> Callable[[Any], bool] | None:
    """The compiled value filter of ``query(..., where=...)`` (None for none): a test of a
    fact's value. The type is checked before the cache sees it."""
    if where is None:
        return None
    if not isinstance(where, str):
        raise InvalidArgument(f"a filter (where) must be a string, not {type(where).__name__} {short(where)}")
    return _filter(where)


@contextlib.contextmanager
def _solver_guard(what: str) -> Iterator[None]:
    """Contain a solver's unexpected exception: the request that needed the solver gets
    :class:`SolverFailed`; the engines undo their own partial work, so the board stays as
    it was for everyone else. Conflicts and the board's own errors pass through."""
    try:
        yield
    except (Conflict, BlackboardError):
        raise
    except Exception as exc:
        log.warning("blackboard: a solver failed on %s", what, exc_info=True)
        raise SolverFailed(f"{what}: a solver failed ({type(exc).__name__}: {str(exc)[:200]}); the request is "
                           "refused and the board is unchanged") from exc


def _str_arg(name: str, value: Any) -> str:
    """``value`` if it is a string, else :class:`InvalidArgument` (a dict as a key must
    not reach a dict lookup or SQLite as an 'internal' error)."""
    if not isinstance(value, str):
        raise InvalidArgument(f"{name} must be a string, not {type(value).__name__} {short(value)}")
    return value


def _time_arg(name: str, value: Any) -> float:
    """A time argument (``ts``, ``expiry``, ``as_of``): a finite number within MAX_MAGNITUDE."""
    return check_magnitude(name, value)


def _weight_arg(soft: Any) -> float:
    """A soft constraint's weight, within MIN_SOFT_WEIGHT .. MAX_SOFT_WEIGHT (OSQP's
    solutions degrade with weights far apart; 1e308 overflowed the objective)."""
    if isinstance(soft, bool) or not isinstance(soft, numbers.Real):
        raise InvalidArgument(f"a soft weight must be a positive number, not {short(soft)}")
    if isinstance(soft, numbers.Integral) and abs(int(soft)) > MAX_SOFT_WEIGHT:
        raise over(f"the soft weight {short(soft)} is too large", soft, "MAX_SOFT_WEIGHT",
                   "scale the weights of your soft constraints down together")
    w = finite_number("a soft weight", soft)
    if not w > 0:
        raise InvalidArgument(f"a soft weight must be a positive number, not {short(soft)}")
    if w > MAX_SOFT_WEIGHT:
        raise over(f"the soft weight {w:g} is too large", w, "MAX_SOFT_WEIGHT",
                   "scale the weights of your soft constraints down together")
    if w < MIN_SOFT_WEIGHT:
        raise over(f"the soft weight {w:g} is too small", w, "MIN_SOFT_WEIGHT",
                   "scale the weights of your soft constraints up together")
    return w


# -- records --------------------------------------------------------------------------
class _Refusal(Conflict):
    """A conflict the board finds itself (types, membership); its reason is for people."""


@dataclass(slots=True)
class _Constraint:
    """A constraint as the board holds it (``rows`` parsed from ``expr``)."""

    id: str
    expr: str
    kind: str
    hard: bool
    weight: float | None
    owner: str
    created: float
    expiry: float | None
    rows: tuple
    vars: frozenset[str]
    active: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "expr": self.expr,
            "kind": self.kind,
            "hard": self.hard,
            "weight": self.weight,
            "owner": self.owner,
            "created": self.created,
            "expiry": self.expiry,
            "active": self.active,
        }


def _classify(expr: str, rows: Sequence) -> tuple[str, frozenset[str]]:
    """The kind of a parsed constraint and the keys/time points it mentions."""
    kinds = {type(r) for r in rows}
    if len(kinds) != 1:
        raise ParseError("a constraint must be all linear, all temporal or one membership", expr, 0)
    kind = kinds.pop()
    if kind is Linear:
        return "linear", frozenset(v for r in rows for v in r.variables())
    if kind is Difference:
        return "temporal", frozenset(v for r in rows for v in (r.a, r.b) if v != ORIGIN)
    if kind is Member:
        return "member", frozenset(r.key for r in rows)
    raise ParseError(f"unknown constraint row {kind.__name__}", expr, 0)


class Watch:
    """A subscription made by :meth:`Blackboard.watch` (a :class:`~tca.blackboard.api.BoardWatch`);
    :meth:`cancel` ends it. It holds the board's table of watchers, in which it is listed
    under ``id`` while active."""

    __slots__ = ("pattern", "callback", "match", "id", "everything", "_table")

    def __init__(self, table: dict[int, "Watch"], wid: int, pattern: str, callback: Callable[[Event], Any]) -> None:
        self.pattern = pattern
        self.callback = callback
        self.match = compile_pattern(pattern)
        self.everything = pattern == "**"
        self.id = wid
        self._table = table

    @property
    def active(self) -> bool:
        """Whether the callbacks still come."""
        return self.id in self._table

    def cancel(self) -> None:
        """Stop the callbacks (idempotent)."""
        self._table.pop(self.id, None)

    def wants(self, names: frozenset[str] | tuple[str, ...]) -> bool:
        """Whether a change of ``names`` concerns this watch."""
        return self.everything or any(self.match(n) for n in names)

    def __repr__(self) -> str:
        return f"Watch({self.pattern!r}, active={self.active})"


#: a set of keys (named outside the class, whose method ``set`` would shadow the builtin in annotations)
_Keys = set[str]


# -- the board ------------------------------------------------------------------------
class Blackboard:
    """Facts and constraints in one SQLite file (or ``":memory:"``).

    ``Blackboard(path, readonly=True)`` opens an existing file read-only (offline reads
    while central writes it); it refreshes itself when the file changes and refuses
    writes with :class:`BlackboardError`.
    """

    def __init__(self, path: str = ":memory:", readonly: bool = False) -> None:
        self.path = str(path)
        self.readonly = readonly
        self._lock = threading.RLock()
        self._store = Store(self.path, readonly=readonly)
        self._blocked = readonly  # writes refused (read-only or closed)
        self._closed = False
        self._watchers: dict[int, Watch] = {}
        self._watch_ids = itertools.count(1)
        self._depth = 0
        self._undo: list[Callable[[], None]] = []
        self._pending: list[tuple[Event, list[Watch]]] = []
        try:
            self._load()
        except BaseException:
            self._store.close()
            raise

    # -- lifecycle ---------------------------------------------------------------
    def _reset(self) -> None:
        self._facts: dict[str, Fact] = {}
        self._cons: dict[str, _Constraint] = {}
        self._hard_refs: dict[str, set[str]] = {}  # key -> hard constraint ids
        self._lin_refs: dict[str, set[str]] = {}
        self._tmp_refs: dict[str, set[str]] = {}
        self._soft_refs: dict[str, set[str]] = {}  # key -> soft linear/temporal constraint ids
        self._owned: Counter[str] = Counter()  # owner -> constraints in force (a limit)
        self._mem: dict[str, dict[str, frozenset[str]]] = {}
        self._lin: Any = None
        self._tmp = TemporalNetwork()
        self._exp_heap: list[tuple[float, str]] = []
        self._used_ids: set[str] = set()
        self._next_cid = 1

    def _load(self) -> None:
        """(Re)build the in-memory board and the engines from the file."""
        self._reset()
        store = self._store
        with store.consistent_read():  # one snapshot, even while a writer commits
            self._marker = store.change_marker()
            self._facts = store.load_facts()
            self._used_ids = set(store.used_ids())
            stored = store.load_constraints()
        nums = [int(m.group(1)) for m in map(_GENERATED_ID.match, self._used_ids) if m]
        self._next_cid = max(nums, default=0) + 1
        for c in stored:
            try:
                rows = tuple(parse_constraint(c["expr"]))
                kind, names = _classify(c["expr"], rows)
            except ParseError as exc:
                log.error("constraint %s %r in %s no longer parses (%s); ignored", c["id"], c["expr"], self.path, exc)
                continue
            rec = _Constraint(c["id"], c["expr"], kind, c["hard"], c["weight"], c["owner"], c["created"],
                              c["expiry"], rows, names)
            try:
                with _solver_guard(f"loading constraint {rec.id}"):
                    self._activate(rec)
            except (Conflict, BlackboardError) as exc:
                rec.active = False
                log.error("constraint %s %r in %s conflicts with the board on load (%s); kept inactive",
                          rec.id, rec.expr, self.path, exc)
            self._keep(rec)
            if rec.expiry is not None:
                heapq.heappush(self._exp_heap, (rec.expiry, rec.id))
        self._tick()

    @property
    def connection(self) -> "sqlite3.Connection":
        """The board's SQLite connection, for components that keep their own tables in the
        same file and must write inside the board's transactions (central's task store)."""
        return self._store.conn

    def close(self) -> None:
        """Close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            if self._depth:
                raise BlackboardError("cannot close the board inside atomic()")
            self._closed = True
            self._blocked = True
            self._store.close()

    def __enter__(self) -> "Blackboard":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        mode = "closed" if self._closed else "read-only" if self.readonly else "open"
        return f"Blackboard({self.path!r}, {mode}, {len(self._facts)} facts, {len(self._cons)} constraints)"

    # -- guards ------------------------------------------------------------------
    def _refuse_write(self) -> None:
        if self._closed:
            raise BlackboardError(f"the blackboard {self.path} is closed")
        raise BlackboardError(f"the blackboard {self.path} is open read-only; writes are refused")

    def _check_open(self) -> None:
        if self._closed:
            raise BlackboardError(f"the blackboard {self.path} is closed")

    def _tick(self) -> None:
        """Before each operation: drop expired constraints; refresh a read-only board."""
        if self._closed:
            raise BlackboardError(f"the blackboard {self.path} is closed")
        if self.readonly:
            marker = self._store.change_marker()
            if marker != self._marker:
                self._load()
                return
        heap = self._exp_heap
        if heap and heap[0][0] <= _time():
            self._expire(_time())

    def _expire(self, now: float) -> None:
        """Drop the constraints whose expiry has passed, earliest first, at most
        MAX_EXPIRIES_PER_REQUEST of them (5,000 expiring at once took 0.5 s; the rest go at
        the next requests), in one transaction; on a read-only board they are only hidden."""
        if not self.readonly and not self._depth:
            with self.atomic():
                self._expire_due(now)
        else:
            self._expire_due(now)

    def _expire_due(self, now: float) -> None:
        heap = self._exp_heap
        budget = MAX_EXPIRIES_PER_REQUEST
        while heap and heap[0][0] <= now and budget > 0:
            budget -= 1
            expiry, cid = heapq.heappop(heap)
            rec = self._cons.get(cid)
            if rec is None or rec.expiry != expiry:
                continue
            self._drop(rec, "expire", now, rec.owner, reason="expired")

    # -- facts -------------------------------------------------------------------
    def set(self, key: str, value: Any, *, format: str | None = None, writer: str = "api",
            ts: float | None = None) -> Fact:
        """Write fact ``key = value``; returns the new :class:`Fact`.

        Raises :class:`Inconsistent` (and changes nothing) if a hard constraint would
        be violated, :class:`BlackboardError` for a bad key or value.
        """
        with self._lock:
            if self._blocked:
                self._refuse_write()
            heap = self._exp_heap
            now = _time()
            if heap and heap[0][0] <= now:
                self._expire(now)
            if type(key) is not str:
                self._check_key(key)
            prev = self._facts.get(key)
            if prev is None:
                self._check_key(key)
            if type(writer) is not str or (format is not None and type(format) is not str):
                raise InvalidArgument(f"writer and format must be strings, not {short(writer)} and {short(format)}")
            if len(writer) > MAX_NAME_LENGTH or (format is not None and len(format) > MAX_NAME_LENGTH):
                check_text("writer", writer, "MAX_NAME_LENGTH")
                check_text("format", format, "MAX_NAME_LENGTH", optional=True)
            t = now if ts is None else _time_arg("ts", ts)
            value, typ, text = normalise(value)
            if typ is not NUMBER and key[-1] == ")":
                raise InvalidArgument(f"time point {key} must be a number of seconds, not {short(value)}")
            undo = None
            if key in self._hard_refs or key in self._soft_refs:
                if typ is NUMBER:
                    self._check_engine_value(key, value)
                if key in self._hard_refs:
                    with _solver_guard(f"setting {key}"):
                        undo = self._admit_fact(key, prev, value, typ, writer)
            version = prev.version + 1 if prev is not None else self._store.last_version(key) + 1
            fact = Fact(key, value, version, t, writer, format)
            try:  # one statement (a trigger writes the history): its own commit, or part of atomic()
                self._store.conn.execute(UPSERT_FACT, (key, text, typ, format, version, t, writer))
            except sqlite3.Error as exc:
                if undo is not None:
                    undo()
                raise BlackboardError(f"cannot store {key}: {exc}") from exc
            self._facts[key] = fact
            if self._depth:
                self._undo.append(functools.partial(self._restore_fact, key, prev, undo))
            if self._watchers:
                self._notify(("set", key, fact), (key,))
            return fact

    def get(self, key: str, *, as_of: float | None = None) -> Fact:
        """The fact at ``key`` (as it was at time ``as_of`` if given); :class:`NotFound`."""
        _str_arg("a fact key", key)
        when_ts = None if as_of is None else _time_arg("as_of", as_of)
        with self._lock:
            self._tick()
            if when_ts is None:
                fact = self._facts.get(key)
            else:
                fact = self._store.fact_as_of(key, when_ts)
            if fact is None:
                when = "" if as_of is None else f" as of {as_of}"
                raise NotFound(f"no fact {key!r}{when}")
            return fact

    def delete(self, key: str, *, writer: str = "api", ts: float | None = None) -> None:
        """Remove fact ``key`` (:class:`NotFound` if absent); the history keeps it and a
        numeric key becomes a free variable again."""
        with self._lock:
            if self._blocked:
                self._refuse_write()
            self._tick()
            _str_arg("a fact key", key)
            _str_arg("writer", writer)
            t = _time() if ts is None else _time_arg("ts", ts)
            prev = self._facts.get(key)
            if prev is None:
                raise NotFound(f"no fact {key!r} to delete")
            undo = self._release_fact(key, prev) if key in self._hard_refs else None
            version = prev.version + 1
            try:
                self._store.delete_fact(key, version, t, writer, commit=not self._depth)
            except sqlite3.Error as exc:
                if undo is not None:
                    undo()
                raise BlackboardError(f"cannot delete {key}: {exc}") from exc
            del self._facts[key]
            if self._depth:
                self._undo.append(functools.partial(self._restore_fact, key, prev, undo))
            if self._watchers:
                self._notify(("delete", key, Fact(key, None, version, t, writer, None, True)), (key,))

    def purge(self, keys: Any = (), constraint_ids: Any = ()) -> int:
        """Forget entirely (retention, e.g. central pruning ended task trees): the facts at
        ``keys`` with every version in their history, and the log entries of
        ``constraint_ids``. Keys some constraint in force mentions, and constraints still in
        force, are kept. Not a change of the board: watchers are not told. Returns how many
        keys went; inside :meth:`atomic` it is undone with the block."""
        with self._lock:
            if self._blocked:
                self._refuse_write()
            refs = (self._hard_refs, self._soft_refs)
            gone = sorted({k for k in keys if isinstance(k, str) and not any(k in r for r in refs)})
            cids = sorted({c for c in constraint_ids if isinstance(c, str) and c not in self._cons})
            if not gone and not cids:
                return 0
            try:
                self._store.purge(gone, cids, commit=not self._depth)
            except sqlite3.Error as exc:
                raise BlackboardError(f"cannot purge {len(gone)} key(s): {exc}") from exc
            removed = {k: self._facts.pop(k) for k in gone if k in self._facts}
            used = self._used_ids.intersection(cids)
            self._used_ids.difference_update(used)
            if self._depth:
                def undo() -> None:
                    self._facts.update(removed)
                    self._used_ids.update(used)
                self._undo.append(undo)
            return len(gone)

    def query(self, pattern: str = "**", where: str | None = None) -> list[Fact]:
        """Facts whose key matches ``pattern`` (see :func:`compile_pattern`) and whose
        value passes the filter ``where`` (e.g. ``"value < 0.2 and value > 0"``),
        sorted by key."""
        match = compile_pattern(pattern)
        keep = value_filter(where)
        with self._lock:
            self._tick()
            if "*" not in pattern:
                f = self._facts.get(pattern)
                found = [f] if f is not None else []
            else:
                found = [f for k, f in self._facts.items() if match(k)]
        if keep is not None:
            found = [f for f in found if keep(f.value)]
        found.sort(key=lambda f: f.key)
        return found

    def history(self, key: str, limit: int | None = None) -> list[Fact]:
        """The versions of ``key``, oldest first: all of them, or the newest ``limit`` (at
        most MAX_HISTORY_VERSIONS, also the default); a deletion appears as a tombstone
        :class:`Fact` with ``deleted=True`` and ``value=None``. Empty if never written."""
        _str_arg("a fact key", key)
        if limit is None:
            limit = MAX_HISTORY_VERSIONS
        elif isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise InvalidArgument(f"a history limit must be a positive whole number, not {short(limit)}")
        elif limit > MAX_HISTORY_VERSIONS:
            raise over(f"history({key!r}, limit={limit:,})", limit, "MAX_HISTORY_VERSIONS",
                       "read older versions with get(key, as_of=...) or sql() with a LIMIT")
        with self._lock:
            self._tick()
            return self._store.history(key, limit)

    def snapshot(self, *, as_of: float | None = None) -> dict[str, Fact]:
        """Every fact by key, now or as it was at time ``as_of``."""
        when_ts = None if as_of is None else _time_arg("as_of", as_of)
        with self._lock:
            self._tick()
            if when_ts is None:
                return dict(sorted(self._facts.items()))
            return self._store.snapshot(when_ts)

    # -- constraints -------------------------------------------------------------
    def constrain(self, expr: str, *, soft: float | None = None, id: str | None = None,
                  expiry: float | None = None, writer: str = "api", ts: float | None = None) -> str:
        """Add a constraint; returns its id (``c1``, ``c2``, ... unless ``id`` given).

        ``soft`` (a positive weight) makes it soft: it never refuses anything and is
        traded off by :meth:`solve`. ``expiry`` is an absolute time after which the
        constraint is dropped. Raises :class:`ParseError` (with the position) for bad
        text, :class:`Inconsistent` if a hard constraint cannot hold with the rest, and
        :class:`LimitExceeded` / :class:`ExpressionLimit` over a limit of
        :mod:`blackboard.limits` (size, count, magnitudes).
        """
        with self._lock:
            if self._blocked:
                self._refuse_write()
            self._tick()
            if not isinstance(expr, str):
                raise ParseError(f"a constraint must be a string, not {type(expr).__name__}")
            check_text("writer", writer, "MAX_NAME_LENGTH")
            weight = None if soft is None else _weight_arg(soft)
            if expiry is not None:
                expiry = _time_arg("expiry", expiry)
            t = _time() if ts is None else _time_arg("ts", ts)
            cid = self._new_id(id)
            self._check_room(writer)
            rows = tuple(parse_constraint(expr))
            kind, names = _classify(expr, rows)
            if kind != "member":
                self._check_fact_values(cid, names)
            rec = _Constraint(cid, expr, kind, weight is None, weight, writer, t, expiry, rows, names)
            try:
                with _solver_guard(f"checking constraint {cid} '{short(expr)}'"):
                    self._activate(rec)
            except Conflict as exc:
                raise self._inconsistent(exc, constraint=rec) from None
            try:
                self._store.put_constraint(rec.to_dict(), t, writer, commit=not self._depth)
            except sqlite3.Error as exc:
                self._deactivate(rec)
                raise BlackboardError(f"cannot store constraint {cid}: {exc}") from exc
            self._keep(rec)
            self._used_ids.add(cid)
            if expiry is not None:
                heapq.heappush(self._exp_heap, (expiry, cid))
            if self._depth:
                self._undo.append(functools.partial(self._unconstrain_undo, rec))
            if self._watchers:
                self._notify(("constrain", rec, None), names)
            return cid

    def retract(self, cid: str, *, writer: str = "api", ts: float | None = None) -> None:
        """Remove constraint ``cid``; :class:`NotFound` if there is none."""
        with self._lock:
            if self._blocked:
                self._refuse_write()
            self._tick()
            _str_arg("a constraint id", cid)
            _str_arg("writer", writer)
            t = _time() if ts is None else _time_arg("ts", ts)
            rec = self._cons.get(cid)
            if rec is None:
                raise NotFound(f"no constraint {cid!r}")
            self._drop(rec, "retract", t, writer, reason="retracted")

    def constraints(self) -> list[dict[str, Any]]:
        """Every constraint in force: ``id, expr, kind, hard, weight, owner, created,
        expiry`` (and ``active``, False only for one that no longer fit on load)."""
        with self._lock:
            self._tick()
            return [rec.to_dict() for rec in self._cons.values()]

    def constraint_log(self) -> list[dict[str, Any]]:
        """Every constraint added, retracted or expired, oldest first (``op``, ``ts``, ...)."""
        with self._lock:
            self._tick()
            return self._store.constraint_log()

    # -- reasoning ---------------------------------------------------------------
    def bounds(self, key: str) -> Bounds:
        """The feasible range of a numeric key under the hard constraints (``(v, v)`` if
        it has a fact), or a time point's ``(earliest, latest)``; ``None`` for an
        unbounded side. :class:`BlackboardError` if the key holds a non-number."""
        _str_arg("a fact key", key)
        with self._lock:
            self._tick()
            fact = self._facts.get(key)
            if is_timepoint(key):
                if key in self._tmp_refs:
                    return self._tmp.window(key)
                return (fact.value, fact.value) if fact is not None else (None, None)
            if not is_key(key):
                raise BlackboardError(f"{key!r} is neither a fact key nor a time point")
            if fact is not None and fact.type != NUMBER:
                raise BlackboardError(f"{key} holds a {fact.type}, not a number; it has no numeric bounds")
            if key in self._lin_refs:
                with _solver_guard(f"bounding {key}"):
                    lo, hi = self._linear().bounds(key)
                return (lo, hi)
            if fact is not None:
                return (fact.value, fact.value)
            return (None, None)

    def counts(self) -> dict[str, int]:
        """How much the board holds now: ``facts`` and ``temporal_points`` (central's task stats)."""
        with self._lock:
            return {"facts": len(self._facts), "temporal_points": len(self._tmp)}

    def windows(self) -> dict[str, Bounds]:
        """``(earliest, latest)`` of every time point (constrained or a fact)."""
        with self._lock:
            self._tick()
            out = self._tmp.windows()
            for key, fact in self._facts.items():
                if key not in out and key[-1] == ")" and is_timepoint(key):
                    out[key] = (fact.value, fact.value)
            return dict(sorted(out.items()))

    def solve(self) -> dict[str, Any]:
        """Best values under all numeric and temporal constraints: hard ones hold, the
        weighted violation of soft ones is least.

        Returns ``{"status", "values": {var: value}, "violations": [{"id", "expr",
        "weight", "amount"}], "objective"}`` (see :func:`blackboard.soft.solve`: the
        objective is the weighted sum of squared violations; ``values`` includes the
        keys fixed by facts). Facts are fixed. A soft constraint over a
        key holding a non-number cannot be evaluated and is listed under ``"skipped"``;
        a soft membership constraint counts as violated (amount 1) when its key's fact
        is not in the set. :class:`LimitExceeded` if the rows together have more than
        MAX_SOLVE_TERMS terms (the QP's cost grows with them), :class:`SolverFailed` if
        the solvers raise.
        """
        with self._lock:
            self._tick()
            self._check_solve_size()
            hard: dict[str, tuple[Linear, ...]] = {}
            soft: dict[str, tuple[tuple[Linear, ...], float]] = {}
            names: set[str] = set()
            skipped: list[str] = []
            violations: list[dict[str, Any]] = []
            for rec in self._cons.values():
                if not rec.active:
                    continue
                if rec.kind == "member":
                    if not rec.hard:
                        for row in rec.rows:
                            f = self._facts.get(row.key)
                            if f is not None and not (f.type == STRING and f.value in row.values):
                                violations.append({"id": rec.id, "expr": rec.expr, "weight": rec.weight, "amount": 1.0})
                                break
                    continue
                if any((f := self._facts.get(v)) is not None and not _solvable(f) for v in rec.vars):
                    skipped.append(rec.id)
                    continue
                rows = rec.rows if rec.kind == "linear" else tuple(
                    lin for d in rec.rows for lin in difference_to_linear(d))
                names.update(v for lin in rows for v in lin.variables())
                if rec.hard:
                    hard[rec.id] = rows
                else:
                    soft[rec.id] = (rows, float(rec.weight or 1.0))
            fixed: dict[str, float] = {}
            for v in names:
                f = self._facts.get(v)
                if f is not None:
                    fixed[v] = float(f.value)
            if ORIGIN in names:
                fixed[ORIGIN] = 0.0
            exprs = {cid: self._cons[cid] for cid in soft}
        if not hard and not soft:
            result = {"status": "optimal", "values": {}, "violations": violations,
                      "objective": sum(v["weight"] * v["amount"] for v in violations)}
            if skipped:
                result["skipped"] = skipped
            return result
        from tca.blackboard.soft import solve as soft_solve  # cvxpy is slow to import

        member_cost = sum(v["weight"] * v["amount"] for v in violations)  # squared amount 1

        with _solver_guard("solve()"):
            sol = soft_solve(hard, soft, fixed)
        for cid, amount in sorted(sol.violations.items()):
            if amount is not None and amount > 1e-9:
                soft_rec = exprs.get(cid)
                violations.append({"id": cid, "expr": soft_rec.expr if soft_rec else "",
                                   "weight": soft_rec.weight if soft_rec else None,
                                   "amount": float(amount)})
        values = {v: x for v, x in fixed.items() if v != ORIGIN}
        values.update((v, float(x)) for v, x in sol.values.items() if v != ORIGIN)
        result = {
            "status": sol.status,
            "values": dict(sorted(values.items())),
            "violations": violations,
            "objective": sol.objective + member_cost,
        }
        if skipped:
            result["skipped"] = skipped
        return result

    def _check_solve_size(self) -> None:
        """Refuse a solve() over more than MAX_SOLVE_TERMS terms, counted from the parsed
        rows before any is converted (converting 10,000 constraints alone took 0.3 s)."""
        terms = n = 0
        for rec in self._cons.values():
            if rec.active and rec.kind != "member":
                n += 1
                terms += _terms_of(rec)
        if terms > MAX_SOLVE_TERMS:
            raise over(f"solve() would take {n:,} numeric and temporal constraints of {terms:,} terms in all",
                       terms, "MAX_SOLVE_TERMS", "retract constraints that are no longer needed (bounds() and "
                       "windows() answer single keys and time points without solve())")

    # -- watching, SQL, transactions -----------------------------------------------
    def watch(self, pattern: str, callback: Callable[[Event], Any]) -> Watch:
        """Call ``callback(event)`` after each committed change to a key matching
        ``pattern`` (constraint events: when the constraint mentions such a key).

        Events: ``{"op": "set"|"delete", "key", "fact": Fact.to_json()}`` and
        ``{"op": "constrain"|"retract", "id", "constraint": {...}}`` (a retraction also
        has ``"reason"``: ``"retracted"`` or ``"expired"``). No event for a refused
        write; inside :meth:`atomic` events wait for the commit and vanish on rollback.
        """
        if not callable(callback):
            raise InvalidArgument("watch() needs a callable")
        compile_pattern(pattern)  # a typed refusal of a bad pattern, before anything is registered
        with self._lock:
            self._check_open()
            w = Watch(self._watchers, next(self._watch_ids), pattern, callback)
            self._watchers[w.id] = w
            return w

    def sql(self, query: str, params: Sequence[Any] | dict[str, Any] = ()) -> list[dict[str, Any]]:
        """Run one read-only SQL statement on the file; rows as dicts.

        Read-only by construction: a separate ``mode=ro`` connection (for
        ``":memory:"`` the main connection) with an authorizer that denies everything
        but reading. Sees committed data only (except on ``":memory:"``).
        """
        check_text("a sql() query", query, "SQL_MAX_LENGTH")
        with self._lock:
            self._check_open()
            return self._store.sql(query, params)

    @contextlib.contextmanager
    def atomic(self) -> Iterator["Blackboard"]:
        """Group writes into one transaction: all commit together, or (if the block
        raises) none does and the in-memory board is restored. Nests with savepoints;
        an inner block that raises undoes only itself."""
        with self._lock:
            if self._blocked:
                self._refuse_write()
            depth = self._depth
            name = f"bb_atomic_{depth}"
            try:
                self._store.begin() if depth == 0 else self._store.savepoint(name)
            except sqlite3.Error as exc:
                raise BlackboardError(f"cannot start a transaction: {exc}") from exc
            undo_mark, event_mark = len(self._undo), len(self._pending)
            self._depth = depth + 1
            try:
                yield self
            except BaseException:
                self._depth = depth
                self._undo_to(undo_mark, event_mark)
                if depth == 0:
                    self._store.rollback()
                else:
                    self._store.rollback_to(name)
                raise
            self._depth = depth
            if depth:
                self._store.release(name)
                return
            try:
                self._store.commit()
            except sqlite3.Error as exc:
                self._undo_to(0, 0)
                self._store.rollback()
                raise BlackboardError(f"cannot commit: {exc}") from exc
            self._undo.clear()
            pending, self._pending = self._pending, []
            for event, watchers in pending:
                self._deliver(event, watchers)

    def _undo_to(self, undo_mark: int, event_mark: int) -> None:
        while len(self._undo) > undo_mark:
            step = self._undo.pop()
            try:
                step()
            except Exception:  # pragma: no cover - restoring a state that held before
                log.exception("blackboard: could not undo a step of a rolled-back transaction")
        del self._pending[event_mark:]

    # -- internals: ids and keys -------------------------------------------------
    def _check_key(self, key: Any) -> None:
        """A key a fact may be written at: a string of at most MAX_KEY_LENGTH characters,
        dotted (``rover.leg.3.z``) or a time point (``start(X)``/``end(X)``)."""
        if not isinstance(key, str):
            raise InvalidArgument(f"a fact key must be a string, not {type(key).__name__} {short(key)}")
        if len(key) > MAX_KEY_LENGTH:
            raise over(f"the key {key[:40]!r}... is {len(key):,} characters", len(key), "MAX_KEY_LENGTH",
                       "use a shorter key")
        if not (is_key(key) or is_timepoint(key)):
            raise InvalidArgument(
                f"{key!r} is not a fact key (dotted names like rover.leg.3.z, or start(X)/end(X))"
            )

    def _check_room(self, owner: str) -> None:
        """Room for one more constraint on the board and for ``owner`` (the limits keep
        every check, expiry sweep and solve() over a bounded number of constraints)."""
        if len(self._cons) >= MAX_CONSTRAINTS:
            raise over(f"the board holds {len(self._cons):,} constraints", len(self._cons), "MAX_CONSTRAINTS",
                       "retract constraints that are no longer needed, or give them an expiry")
        if self._owned[owner] >= MAX_CONSTRAINTS_PER_OWNER:
            raise over(f"{owner} owns {self._owned[owner]:,} constraints", self._owned[owner],
                       "MAX_CONSTRAINTS_PER_OWNER", "retract constraints that are no longer needed, or give "
                       "them an expiry")

    def _check_fact_values(self, cid: str, names: frozenset[str]) -> None:
        """Facts on the keys of a new numeric constraint within MAX_MAGNITUDE."""
        for v in sorted(names):
            f = self._facts.get(v)
            if f is not None and f.type == NUMBER and not abs(f.value) <= MAX_MAGNITUDE:
                raise over(f"constraint {cid}: fact {v} = {short(f.value)} is too large for the solvers",
                           f.value, "MAX_MAGNITUDE", f"set {v} to a smaller number (or use other units) first")

    def _check_engine_value(self, key: str, value: float | int) -> None:
        """A number on a key in a numeric constraint within MAX_MAGNITUDE (HiGHS takes
        1e20 as infinity; 10**400 does not even convert to a float)."""
        if not abs(value) <= MAX_MAGNITUDE:
            raise over(f"{key} = {short(value)} is too large for the solvers ({key} is in a numeric constraint)",
                       value, "MAX_MAGNITUDE", "use a smaller number (or other units)")

    def _keep(self, rec: _Constraint) -> None:
        self._cons[rec.id] = rec
        self._owned[rec.owner] += 1

    def _forget(self, cid: str) -> None:
        rec = self._cons.pop(cid, None)
        if rec is not None:
            self._owned[rec.owner] -= 1
            if self._owned[rec.owner] <= 0:
                del self._owned[rec.owner]

    def _new_id(self, wanted: str | None) -> str:
        if wanted is not None:
            check_text("a constraint id", wanted, "MAX_NAME_LENGTH")
            if not _ID_RE.match(wanted):
                raise InvalidArgument(f"{wanted!r} is not a valid constraint id")
            if wanted in self._cons:
                raise BlackboardError(f"constraint {wanted!r} exists already")
            return wanted
        # not advanced here: a refused proposal does not use up its id
        while f"c{self._next_cid}" in self._cons or f"c{self._next_cid}" in self._used_ids:
            self._next_cid += 1
        return f"c{self._next_cid}"

    def _linear(self) -> Any:
        if self._lin is None:
            from tca.blackboard.linear import LinearSystem  # imports HiGHS; only when needed

            self._lin = LinearSystem()
        return self._lin

    # -- internals: facts against the engines --------------------------------------
    def _admit_fact(self, key: str, prev: Fact | None, value: Any, typ: str, writer: str) -> Callable[[], None] | None:
        """Check a new value of a constrained key and fix it in its engine; returns the
        undo. Raises :class:`Inconsistent` (nothing changed) if it does not fit."""
        proposed = (key, value, writer)
        mem = self._mem.get(key)
        if mem:
            for cid, allowed in mem.items():
                if not (typ == STRING and value in allowed):
                    why = f"{key} must be one of {_set_text(allowed)}"
                    raise self._inconsistent(Conflict([cid], [key]), fact=proposed, why=why)
        old = float(prev.value) if prev is not None and prev.type == NUMBER else None
        if key in self._lin_refs:
            if typ != NUMBER:
                cid = min(self._lin_refs[key])
                why = f"{key} is in a linear constraint and needs a number"
                raise self._inconsistent(Conflict([cid], [key]), fact=proposed, why=why)
            lin = self._linear()
            try:
                lin.fix(key, float(value))
            except Conflict as exc:
                raise self._inconsistent(exc, fact=proposed) from None
            return functools.partial(lin.fix, key, old)
        if key in self._tmp_refs:
            try:
                self._tmp.fix(key, float(value))
            except Conflict as exc:
                raise self._inconsistent(exc, fact=proposed) from None
            return functools.partial(self._tmp.fix, key, old)
        return None

    def _release_fact(self, key: str, prev: Fact) -> Callable[[], None] | None:
        """Unfix a deleted fact's key in its engine; returns the undo."""
        if prev.type != NUMBER:
            return None
        old = float(prev.value)
        if key in self._lin_refs:
            lin = self._linear()
            lin.fix(key, None)
            return functools.partial(lin.fix, key, old)
        if key in self._tmp_refs:
            self._tmp.fix(key, None)
            return functools.partial(self._tmp.fix, key, old)
        return None

    def _restore_fact(self, key: str, prev: Fact | None, engine_undo: Callable[[], None] | None) -> None:
        if engine_undo is not None:
            engine_undo()
        if prev is None:
            self._facts.pop(key, None)
        else:
            self._facts[key] = prev

    # -- internals: constraints in the engines -------------------------------------
    def _activate(self, rec: _Constraint) -> None:
        """Put ``rec`` into its engine and the indexes; raises :class:`Conflict` (with
        nothing changed) if a hard constraint does not fit."""
        if rec.hard:
            if rec.kind == "linear":
                self._activate_linear(rec)
            elif rec.kind == "temporal":
                self._activate_temporal(rec)
            else:
                self._activate_member(rec)
            for v in rec.vars:
                self._hard_refs.setdefault(v, set()).add(rec.id)
        elif rec.kind != "member":
            for v in rec.vars:
                self._soft_refs.setdefault(v, set()).add(rec.id)
        rec.active = True

    def _deactivate(self, rec: _Constraint) -> None:
        """Take ``rec`` out of its engine and the indexes (never conflicts)."""
        if not rec.active:
            return
        rec.active = False
        if not rec.hard:
            if rec.kind != "member":
                for v in rec.vars:
                    _unref(self._soft_refs, v, rec.id)
            return
        for v in rec.vars:
            _unref(self._hard_refs, v, rec.id)
        if rec.kind == "linear":
            lin = self._linear()
            lin.remove(rec.id)
            for v in rec.vars:
                if _unref(self._lin_refs, v, rec.id):
                    lin.fix(v, None)
        elif rec.kind == "temporal":
            self._tmp.remove(rec.id)
            for v in rec.vars:
                if _unref(self._tmp_refs, v, rec.id):
                    self._tmp.fix(v, None)
        else:
            for v in rec.vars:
                allowed = self._mem.get(v)
                if allowed is not None:
                    allowed.pop(rec.id, None)
                    if not allowed:
                        del self._mem[v]

    def _numeric_facts(self, rec: _Constraint, refs: dict[str, _Keys]) -> list[tuple[str, float]]:
        """Facts on ``rec``'s keys that its engine does not hold yet; type-checked."""
        out: list[tuple[str, float]] = []
        for v in sorted(rec.vars):
            f = self._facts.get(v)
            if f is not None and f.type != NUMBER:
                raise _Refusal([rec.id], [v], reason=f"{v} holds a {f.type} ({f.value!r}), not a number")
            if rec.kind == "linear" and v in self._mem:
                other = min(self._mem[v])
                raise _Refusal([rec.id, other], [], reason=f"{v} cannot be a number and one of a set of names")
            if f is not None and not abs(f.value) <= MAX_MAGNITUDE:
                self._check_fact_values(rec.id, frozenset([v]))
            if f is not None and v not in refs:
                out.append((v, float(f.value)))
        return out

    def _activate_linear(self, rec: _Constraint) -> None:
        lin = self._linear()
        newly = self._numeric_facts(rec, self._lin_refs)
        for v, x in newly:
            lin.fix(v, x)  # a variable in no constraint yet: never a conflict
        try:
            lin.add(rec.id, rec.rows)
        except BaseException:  # a conflict, a limit or a solver failure: nothing stays fixed
            for v, _ in newly:
                lin.fix(v, None)
            raise
        for v in rec.vars:
            self._lin_refs.setdefault(v, set()).add(rec.id)

    def _activate_temporal(self, rec: _Constraint) -> None:
        newly = self._numeric_facts(rec, self._tmp_refs)
        for v, x in newly:
            self._tmp.fix(v, x)  # a time point in no constraint yet: never a conflict
        try:
            self._tmp.add(rec.id, rec.rows)
        except BaseException:
            for v, _ in newly:
                self._tmp.fix(v, None)
            raise
        for v in rec.vars:
            self._tmp_refs.setdefault(v, set()).add(rec.id)

    def _activate_member(self, rec: _Constraint) -> None:
        per_key: dict[str, frozenset[str]] = {}
        for row in rec.rows:
            per_key[row.key] = per_key.get(row.key, row.values) & row.values
        for key, allowed in per_key.items():
            if key in self._lin_refs:
                raise _Refusal([rec.id, min(self._lin_refs[key])], [],
                               reason=f"{key} cannot be a number and one of a set of names")
            f = self._facts.get(key)
            if f is not None and not (f.type == STRING and f.value in allowed):
                raise _Refusal([rec.id], [key], reason=f"{key} = {f.value!r} is not one of {_set_text(allowed)}")
            others = self._mem.get(key, {})
            common = allowed.intersection(*others.values()) if others else allowed
            if not common:
                raise _Refusal(_minimal_disjoint(rec.id, allowed, others), [],
                               reason=f"no value of {key} is allowed by all of them")
        for key, allowed in per_key.items():
            self._mem.setdefault(key, {})[rec.id] = allowed

    def _drop(self, rec: _Constraint, op: str, ts: float, writer: str, reason: str) -> None:
        """Retract or expire ``rec`` (file, engines, events)."""
        was_active = rec.active
        self._deactivate(rec)
        if self.readonly:  # only an expiry gets here: hide it, the writer records it
            self._forget(rec.id)
            return
        try:
            self._store.drop_constraint(rec.to_dict(), op, ts, writer, commit=not self._depth)
        except sqlite3.Error as exc:
            if was_active:
                self._activate(rec)
            raise BlackboardError(f"cannot remove constraint {rec.id}: {exc}") from exc
        self._forget(rec.id)
        if self._depth:
            self._undo.append(functools.partial(self._reconstrain_undo, rec, was_active))
        if self._watchers:
            self._notify(("retract", rec, reason), rec.vars)

    def _unconstrain_undo(self, rec: _Constraint) -> None:
        self._deactivate(rec)
        self._forget(rec.id)
        self._used_ids.discard(rec.id)

    def _reconstrain_undo(self, rec: _Constraint, was_active: bool) -> None:
        if was_active:
            self._activate(rec)
        self._keep(rec)
        if rec.expiry is not None:
            heapq.heappush(self._exp_heap, (rec.expiry, rec.id))

    # -- internals: refusals -----------------------------------------------------
    def _inconsistent(self, conflict: Conflict, *, fact: tuple[str, Any, str] | None = None,
                      constraint: _Constraint | None = None, why: str = "") -> Inconsistent:
        """Turn an engine's :class:`Conflict` into a readable :class:`Inconsistent`."""
        items: list[dict[str, Any]] = []
        others: list[str] = []
        if constraint is not None:
            items.append({"type": "constraint", "id": constraint.id, "expr": constraint.expr,
                          "owner": constraint.owner, "proposed": True})
        if fact is not None:
            key, value, writer = fact
            items.append({"type": "fact", "key": key, "value": value, "writer": writer, "proposed": True})
        for cid in conflict.constraints:
            if constraint is not None and cid == constraint.id:
                continue
            rec = self._cons.get(cid)
            if rec is None:
                continue
            items.append({"type": "constraint", "id": cid, "expr": rec.expr, "owner": rec.owner})
            others.append(f"{cid} '{rec.expr}' (owner {rec.owner})")
        for key in conflict.facts:
            if fact is not None and key == fact[0]:
                continue
            f = self._facts.get(key)
            if f is None:
                continue
            items.append({"type": "fact", "key": key, "value": f.value, "writer": f.writer})
            others.append(f"fact {key} = {f.value!r} (writer {f.writer})")
        if fact is not None:
            head = f"refused: setting {fact[0]} = {fact[1]!r}"
        else:
            assert constraint is not None
            head = f"refused: constraint {constraint.id} '{constraint.expr}' (owner {constraint.owner})"
        if len(others) > _LISTED:  # the conflict keeps every item; the sentence names the first ones
            others = others[:_LISTED] + [f"{len(others) - _LISTED:,} more (see the conflict list)"]
        if others:
            message = f"{head} conflicts with {_join(others)}"
        else:
            message = f"{head} cannot hold"
        reason = why or (conflict.reason if isinstance(conflict, _Refusal) else "")
        if reason:
            message += f": {reason}"
        if not conflict.minimal:
            message += (" (the search for a minimal conflicting set stopped at its budget, "
                        "CONFLICT_WORK_BUDGET: some of these may not be needed)")
        return Inconsistent(message, items)

    # -- internals: events -------------------------------------------------------
    def _notify(self, change: tuple[str, Any, Any], names: frozenset[str] | tuple[str, ...]) -> None:
        watchers = [w for w in self._watchers.values() if w.wants(names)]
        if not watchers:
            return
        op, subject, extra = change
        if op in ("set", "delete"):
            event: Event = {"op": op, "key": subject, "fact": extra.to_json()}
        else:
            event = {"op": op, "id": subject.id, "constraint": subject.to_dict()}
            if op == "retract":
                event["reason"] = extra
        if self._depth:
            self._pending.append((event, watchers))
        else:
            self._deliver(event, watchers)

    def _deliver(self, event: Event, watchers: list[Watch]) -> None:
        for w in watchers:
            if not w.active:
                continue
            try:
                w.callback(dict(event))
            except Exception:
                log.exception("blackboard: watch callback for %r failed on %s", w.pattern, event.get("op"))


# -- helpers --------------------------------------------------------------------------
def _terms_of(rec: _Constraint) -> int:
    """The terms ``rec`` gives solve(): its coefficients, or two per temporal row."""
    if rec.kind == "linear":
        return sum(len(r.coeffs) for r in rec.rows)
    return sum(2 if d.lo is not None and d.lo == d.hi else 2 * ((d.lo is not None) + (d.hi is not None))
               for d in rec.rows)


def _solvable(f: Fact) -> bool:
    """Whether the solvers can take ``f``'s value as a fixed number."""
    return f.type == NUMBER and abs(f.value) <= MAX_MAGNITUDE


def _unref(refs: dict[str, set[str]], key: str, cid: str) -> bool:
    """Remove ``cid`` from ``refs[key]``; True if ``key`` is now in no constraint."""
    ids = refs.get(key)
    if ids is None:
        return False
    ids.discard(cid)
    if ids:
        return False
    del refs[key]
    return True


def _minimal_disjoint(cid: str, allowed: frozenset[str], others: dict[str, frozenset[str]]) -> list[str]:
    """A minimal set of membership constraints (``cid`` among them) with no common value."""
    keep = dict(others)
    for other in sorted(others):
        trial = {k: v for k, v in keep.items() if k != other}
        if not allowed.intersection(*trial.values()):
            keep = trial  # still disjoint without ``other``: it is not needed
    return [cid] + sorted(keep)


def _set_text(values: frozenset[str]) -> str:
    return "{" + ", ".join(sorted(values)) + "}"


def _join(parts: list[str]) -> str:
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
