"""The blackboard at the hub: central owns the one Blackboard and serves it over zenoh.

Requests arrive on ``tca/central/by/<module>/bb/<op>`` with a JSON body; the module of
the key is the writer of every fact and the owner of every constraint it writes. They are handled by one
database thread, in batches: each batch runs in one transaction (group commit), and
every request in it is answered only after that commit, so an acknowledged write
survives a kill -9 of central. Changes are published on ``tca/bb/change/<key path>``
after the commit, for watchers.
"""
from __future__ import annotations

import heapq
import itertools
import json
import logging
import queue
import threading
import time
from typing import TYPE_CHECKING, Any, Callable

from tca.blackboard import Blackboard, BlackboardError, Inconsistent, NotFound, ParseError
from tca.blackboard.expr import constraint_keys, is_timepoint
from tca.errors import Denied, TcaError
from tca.protocol import error_payload, key_change, module_of_key

if TYPE_CHECKING:
    from .central import Central

__all__ = ["BlackboardService", "fact_json", "OPS"]

log = logging.getLogger("tca.central.bb")

MAX_BATCH = 512
_WAKE = object()  # a no-op item that wakes the database thread (a timer was added)


def fact_json(fact: Any) -> dict[str, Any]:
    return fact.to_json() if hasattr(fact, "to_json") else dict(fact)


def _op_set(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return fact_json(bb.set(r["key"], r["value"], writer=who, format=r.get("format")))


def _op_get(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return fact_json(bb.get(r["key"], as_of=r.get("as_of")) if r.get("as_of") is not None else bb.get(r["key"]))


def _op_delete(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    bb.delete(r["key"])
    return {"ok": True}


def _op_constrain(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    cid = bb.constrain(r["expr"], writer=who, soft=r.get("soft"), id=r.get("id"),
                       expiry=r.get("expiry"))
    return {"id": cid}


def _op_retract(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    bb.retract(r["id"])
    return {"ok": True}


def _op_query(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return [fact_json(f) for f in bb.query(r.get("pattern", "**"), where=r.get("where"))]


def _op_bounds(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    lo, hi = bb.bounds(r["key"])
    return {"key": r["key"], "lo": lo, "hi": hi}


def _op_history(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return [fact_json(f) for f in bb.history(r["key"])]


def _op_constraints(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return bb.constraints()


def _op_solve(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return bb.solve()


def _op_snapshot(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return {k: fact_json(f) for k, f in bb.snapshot(as_of=r.get("as_of")).items()}


def _op_windows(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return {k: list(v) for k, v in bb.windows().items()}


def _op_sql(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return bb.sql(r["sql"])


OPS: dict[str, Callable[[Blackboard, dict[str, Any], str], Any]] = {
    "set": _op_set, "get": _op_get, "delete": _op_delete, "constrain": _op_constrain,
    "retract": _op_retract, "query": _op_query, "bounds": _op_bounds, "history": _op_history,
    "constraints": _op_constraints, "solve": _op_solve, "snapshot": _op_snapshot,
    "windows": _op_windows, "sql": _op_sql,
}


_WRITES = frozenset({"set", "delete", "constrain", "retract"})


def _written_keys(bb: Blackboard, op: str, req: dict[str, Any]) -> list[str]:
    """The fact keys a write request writes (for the access policy's bb_write)."""
    if op in ("set", "delete"):
        return [str(req["key"])]
    if op == "constrain":
        expr = req["expr"]
        if not isinstance(expr, str):
            return []  # the board refuses it with a clear error
        return sorted(k for k in constraint_keys(expr) if not is_timepoint(k))
    if op == "retract":
        for c in bb.constraints():
            if c.get("id") == req.get("id"):
                return sorted(k for k in constraint_keys(c["expr"]) if not is_timepoint(k))
    return []


def error_of(e: Exception) -> bytes:
    """The wire error for a blackboard failure."""
    if isinstance(e, Inconsistent):
        return error_payload("inconsistent", str(e), conflict=e.conflict)
    if isinstance(e, ParseError):
        return error_payload("parse_error", str(e), position=e.position)
    if isinstance(e, NotFound):
        return error_payload("not_found", str(e))
    if isinstance(e, BlackboardError):
        return error_payload("blackboard", str(e))
    if isinstance(e, TcaError):
        return error_payload(getattr(e, "kind", "error"), str(e))
    if isinstance(e, (KeyError, TypeError, ValueError)):
        return error_payload("bad_request", f"bad blackboard request: {e!r}")
    if isinstance(e, RecursionError):
        return error_payload("bad_request", "bad blackboard request: nested too deeply")
    return error_payload("internal", f"central: the blackboard operation failed: {e!r}")


class BlackboardService:
    """Serves the board from one database thread; see the module docstring."""

    def __init__(self, central: "Central", path: str) -> None:
        self.central = central
        self.path = path
        self.bb: Blackboard | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="central-blackboard", daemon=True)
        self._events: list[dict[str, Any]] = []
        self._late: list[tuple[Any, bytes | None, bytes | None]] = []
        self._timers: list[tuple[float, int, Callable[[], Any]]] = []
        self._timer_lock = threading.Lock()
        self._timer_seq = itertools.count()
        self.listeners: list[Callable[[list[dict[str, Any]]], Any]] = []  # run after each commit
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.batches = 0

    def start(self) -> None:
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(timeout=5)

    def on_query(self, query: Any) -> None:
        """zenoh callback: queue the request for the database thread (never blocks)."""
        self._q.put(query)

    def submit(self, fn: Callable[[], Any]) -> None:
        """Run ``fn()`` on the database thread, inside its next batch transaction. It may
        return a list of (query, ok_bytes, err_bytes) to answer after the commit."""
        self._q.put(fn)

    def reply_later(self, query: Any, doc: Any) -> None:
        """Answer a held query (JSON) after the current batch commits (database thread only)."""
        self._late.append((query, json.dumps(doc, default=str).encode(), None))

    def call_later(self, delay: float, fn: Callable[[], Any]) -> None:
        """Run ``fn`` on the database thread after ``delay`` seconds (for monitors, timers)."""
        with self._timer_lock:
            heapq.heappush(self._timers, (time.monotonic() + delay, next(self._timer_seq), fn))
        self._q.put(_WAKE)

    # -- the database thread --------------------------------------------------------------
    def _run(self) -> None:
        try:
            self.bb = Blackboard(self.path)
            self.bb.watch("**", self._events.append)
        except BaseException as e:  # reported by start()
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        bb = self.bb
        session = self.central.session
        while True:
            timeout = None
            with self._timer_lock:
                if self._timers:
                    timeout = max(0.0, self._timers[0][0] - time.monotonic())
            try:
                first = self._q.get(timeout=timeout) if timeout is None or timeout > 0 else _WAKE
            except queue.Empty:
                first = _WAKE
            if first is None:
                break
            batch = [first]
            now = time.monotonic()
            with self._timer_lock:
                while self._timers and self._timers[0][0] <= now:
                    batch.append(heapq.heappop(self._timers)[2])
            while len(batch) < MAX_BATCH:
                try:
                    nxt = self._q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._q.put(None)
                    break
                batch.append(nxt)
            answers: list[tuple[Any, bytes | None, bytes | None]] = []
            try:
                with bb.atomic():
                    for item in batch:
                        if item is _WAKE:
                            continue
                        if callable(item):
                            try:
                                more = item()
                            except Exception:
                                log.exception("task layer step failed")
                                more = None
                            if more:
                                answers.extend(more)
                        else:
                            answers.append(self._handle(bb, item))
            except Exception as e:  # the commit itself failed: nobody may be told "ok"
                log.error("blackboard commit failed: %s", e)
                answers = [(q, None, error_payload("error", f"blackboard commit failed: {e}"))
                           for q, _, _ in answers]
                self._events.clear()
            self.batches += 1
            if self._late:
                answers.extend(self._late)
                self._late.clear()
            for q, ok, err in answers:
                if q is None:
                    continue
                try:
                    if err is None:
                        q.reply(q.key_expr, ok or b"null")
                    else:
                        q.reply_err(err)
                    q.drop()
                except Exception:
                    pass
            if self._events:
                events, self._events[:] = list(self._events), []
                for listener in self.listeners:
                    self.submit(lambda listener=listener, events=events: listener(events))
                for ev in events:
                    key = ev.get("key") or ev.get("fact", {}).get("key")
                    if key:
                        try:
                            session.put(key_change(key), json.dumps(ev, default=str).encode())
                        except Exception as e:
                            log.warning("could not publish change of %s: %s", key, e)
        bb.close()

    def _check_write(self, bb: Blackboard, op: str, req: dict[str, Any], who: str) -> None:
        """Denied unless the access policy lets ``who`` write every key the request writes.
        Task time points (``start(..)``, ``end(..)``) in a constraint need ownership of their
        node (router/authority.py); a retract needs the constraint's owner (or an operator)."""
        auth = self.central.authority
        if op == "constrain" and isinstance(req.get("expr"), str):
            auth.check_constraint(who, req["expr"], self.central.tasks)
        if op == "retract" and not auth.is_operator(who):
            owner = next((c.get("owner") for c in bb.constraints() if c.get("id") == req.get("id")), None)
            if owner is not None and owner != who:
                raise Denied(f"module {who!r} may not retract constraint {req.get('id')!r} of {owner!r}: only "
                             "its owner or an operator may", module=who)
        keys = _written_keys(bb, op, req)
        user = self.central.user_of(who)
        for key in keys:
            if not self.central.access.may_write(user, key):
                text = (f"module {who!r} may not write blackboard key {key!r} ({op}): central's access "
                        f"policy ({self.central.access.source}) allows it "
                        f"{', '.join(self.central.access.modules[user].bb_write) or 'no keys'}"
                        if user in self.central.access.modules else
                        f"module {who!r} may not write blackboard key {key!r} ({op}): it has no entry in "
                        "central's access policy")
                raise Denied(text, module=who)

    def _handle(self, bb: Blackboard, q: Any) -> tuple[Any, bytes | None, bytes | None]:
        self.central.bb_done(q)  # its bytes leave the queue (router/limits.py)
        op = str(q.key_expr).rsplit("/", 1)[-1]
        fn = OPS.get(op)
        if fn is None:
            return q, None, error_payload("bad_request", f"unknown blackboard operation {op!r}; "
                                                         f"known: {', '.join(sorted(OPS))}")
        try:
            req = json.loads(bytes(q.payload)) if q.payload is not None else {}
            if not isinstance(req, dict):
                raise TypeError("the request body must be a JSON object")
            who = self.central.identify(str(q.key_expr), req)  # the key's module; Denied without its token
            req.pop("_module", None)
            req.pop("_token", None)
            if op in _WRITES and self.central.access.enabled:
                self._check_write(bb, op, req, who)
            # A refused write changes nothing (the board checks before it writes), so the
            # rest of the batch is unaffected and no savepoint per request is needed.
            out = fn(bb, req, who)
            return q, json.dumps(out, default=str).encode(), None
        except Denied as e:  # logged once, under the key's module
            self.central.log_denied(f"bb.{op}", module_of_key(str(q.key_expr)) or "unauthenticated", str(e))
            return q, None, error_of(e)
        except Exception as e:
            return q, None, error_of(e)
