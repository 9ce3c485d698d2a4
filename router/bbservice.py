"""The blackboard at the hub: central owns the one Blackboard and serves it over zenoh.

Requests arrive on ``tca/central/bb/<op>`` with a JSON body. They are handled by one
database thread, in batches: each batch runs in one transaction (group commit), and
every request in it is answered only after that commit, so an acknowledged write
survives a kill -9 of central. Changes are published on ``tca/bb/change/<key path>``
after the commit, for watchers.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
from typing import TYPE_CHECKING, Any, Callable

import zenoh

from blackboard import Blackboard, BlackboardError, Inconsistent, NotFound, ParseError
from modules.errors import TcaError
from modules.protocol import error_payload, key_change

if TYPE_CHECKING:
    from .central import Central

__all__ = ["BlackboardService", "fact_json", "OPS"]

log = logging.getLogger("tca.central.bb")

MAX_BATCH = 512


def fact_json(fact: Any) -> dict[str, Any]:
    return fact.to_json() if hasattr(fact, "to_json") else dict(fact)


def _op_set(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return fact_json(bb.set(r["key"], r["value"], writer=r.get("writer") or who, format=r.get("format")))


def _op_get(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    return fact_json(bb.get(r["key"], as_of=r.get("as_of")) if r.get("as_of") is not None else bb.get(r["key"]))


def _op_delete(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    bb.delete(r["key"])
    return {"ok": True}


def _op_constrain(bb: Blackboard, r: dict[str, Any], who: str) -> Any:
    cid = bb.constrain(r["expr"], writer=r.get("writer") or who, soft=r.get("soft"), id=r.get("id"),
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
    return error_payload("error", f"blackboard operation failed: {e!r}")


class BlackboardService:
    """Serves the board from one database thread; see the module docstring."""

    def __init__(self, central: "Central", path: str) -> None:
        self.central = central
        self.path = path
        self.bb: Blackboard | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="central-blackboard", daemon=True)
        self._events: list[dict[str, Any]] = []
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

    def on_query(self, query: zenoh.Query) -> None:
        """zenoh callback: queue the request for the database thread (never blocks)."""
        self._q.put(query)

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
            first = self._q.get()
            if first is None:
                break
            batch = [first]
            while len(batch) < MAX_BATCH:
                try:
                    nxt = self._q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._q.put(None)
                    break
                batch.append(nxt)
            answers: list[tuple[zenoh.Query, bytes | None, bytes | None]] = []
            try:
                with bb.atomic():
                    for q in batch:
                        answers.append(self._handle(bb, q))
            except Exception as e:  # the commit itself failed: nobody may be told "ok"
                log.error("blackboard commit failed: %s", e)
                answers = [(q, None, error_payload("error", f"blackboard commit failed: {e}"))
                           for q in batch]
                self._events.clear()
            self.batches += 1
            for q, ok, err in answers:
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
                for ev in events:
                    key = ev.get("key") or ev.get("fact", {}).get("key")
                    if key:
                        try:
                            session.put(key_change(key), json.dumps(ev, default=str).encode())
                        except Exception as e:
                            log.warning("could not publish change of %s: %s", key, e)
        bb.close()

    def _handle(self, bb: Blackboard, q: zenoh.Query) -> tuple[zenoh.Query, bytes | None, bytes | None]:
        op = str(q.key_expr).rsplit("/", 1)[-1]
        fn = OPS.get(op)
        if fn is None:
            return q, None, error_payload("bad_request", f"unknown blackboard operation {op!r}; "
                                                         f"known: {', '.join(sorted(OPS))}")
        try:
            req = json.loads(q.payload.to_bytes()) if q.payload is not None else {}
            if not isinstance(req, dict):
                raise TypeError("the request body must be a JSON object")
            who = str(req.pop("_module", "?"))
            # A refused write changes nothing (the board checks before it writes), so the
            # rest of the batch is unaffected and no savepoint per request is needed.
            out = fn(bb, req, who)
            return q, json.dumps(out, default=str).encode(), None
        except Exception as e:
            return q, None, error_of(e)
