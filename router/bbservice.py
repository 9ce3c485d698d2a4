"""The blackboard at the hub: central owns the one Blackboard and serves it over zenoh.

Requests arrive on ``tca/central/by/<module>/bb/<op>`` with a JSON body; the module of
the key is the writer of every fact and the owner of every constraint it writes. They are
handled on central's control thread (router/control.py), in batches: each batch runs in
one transaction (group commit), and every request in it is answered only after that
commit, so an acknowledged write survives a kill -9 of central. Changes are published on
``tca/bb/change/<key path>`` after the commit, for watchers.
"""
from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING, Any, Callable

from tca.blackboard import Blackboard, BlackboardError, Inconsistent, NotFound, ParseError
from tca.blackboard.expr import constraint_keys, is_timepoint
from tca.errors import Denied, TcaError
from tca.protocol import error_payload, module_of_key

if TYPE_CHECKING:
    from .central import Central

__all__ = ["BlackboardService", "fact_json", "OPS"]

log = logging.getLogger("tca.central.bb")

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
    """Answers blackboard requests for central (on its control thread, router/control.py):
    who asks (the key's module, its token), whether the access policy lets it write,
    then the operation; see the module docstring."""

    def __init__(self, central: "Central") -> None:
        self.central = central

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

    def handle(self, bb: Blackboard, q: Any) -> tuple[Any, bytes | None, bytes | None]:
        """Answer one request (a zenoh query on ``tca/central/by/<module>/bb/<op>``)."""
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
