"""``module.bb``: the blackboard, as seen by a module, through central.

Every call is a zenoh query to ``tca/central/bb/<op>`` with a JSON body; central's
database thread answers after its commit. Rejections raise the same errors the
library raises (``blackboard.Inconsistent`` with ``.conflict``, ``ParseError``,
``NotFound``), so code reads the same whether it holds the board or talks to it.
"""
from __future__ import annotations

import json
import threading
from typing import TYPE_CHECKING, Any, Callable

import zenoh

from .errors import MessageError, NotConnected, TcaError, error_from_kind
from .protocol import key_bb, parse_error_payload, pattern_to_keyexpr

if TYPE_CHECKING:
    from .sdk import Module, Pending

__all__ = ["BlackboardClient", "Watch", "raise_bb_error"]

_NONE = zenoh.ConsolidationMode.NONE


def raise_bb_error(err: dict[str, Any]) -> TcaError:
    """The exception for a blackboard error reply."""
    from tca.blackboard.errors import BlackboardError, Inconsistent, NotFound, ParseError

    kind, text = err.get("kind", "error"), err.get("message", "")
    if kind == "inconsistent":
        return Inconsistent(text, err.get("conflict") or [])
    if kind == "parse_error":
        e = ParseError(text)
        e.position = int(err.get("position", -1))
        return e
    if kind == "not_found":
        return NotFound(text)
    if kind == "blackboard":
        return BlackboardError(text)
    return error_from_kind(kind, text, msg=err.get("msg", ""), module=err.get("module", ""),
                           data=err.get("data"))


class Watch:
    """A stream of blackboard changes matching a pattern. ``cancel()`` stops it."""

    def __init__(self, sub: Any) -> None:
        self._sub = sub

    def cancel(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class BlackboardClient:
    def __init__(self, module: "Module") -> None:
        self._m = module
        self._queriers: dict[str, Any] = {}  # op -> a zenoh querier on key_bb(op, module)

    def _querier(self, op: str) -> Any:
        """A declared zenoh querier for ``op`` with the module's default timeout: the key
        is the same for every request of an op, and a querier's get costs a fraction of a
        session's (no key resolution per request; measured ~3x fewer µs per write)."""
        q = self._queriers.get(op)
        if q is None:
            q = self._m.session.declare_querier(key_bb(op, self._m.name), consolidation=_NONE,
                                                timeout=self._m.timeout)
            self._m._decls.append(q)  # undeclared when the module closes
            self._queriers[op] = q
        return q

    def _req(self, op: str, body: dict[str, Any], timeout: float | None = None) -> Any:
        body["_module"] = self._m.name
        if self._m._token:
            body["_token"] = self._m._token
        t = timeout if timeout is not None else self._m.timeout
        payload = json.dumps(body).encode()
        if timeout is None:
            replies = self._querier(op).get(payload=payload)
        else:
            replies = self._m.session.get(key_bb(op, self._m.name), payload=payload, timeout=t, consolidation=_NONE)
        for r in replies:
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
            raise raise_bb_error(parse_error_payload(r.err.payload.to_bytes()))
        raise NotConnected(f"blackboard {op}: central at {self._m.address} did not answer within {t:.3g} s")

    def _req_async(self, op: str, body: dict[str, Any]) -> "Pending":
        from .sdk import Pending

        body["_module"] = self._m.name
        if self._m._token:
            body["_token"] = self._m._token
        p = Pending()

        def on_reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                p._set(json.loads(r.ok.payload.to_bytes()))
            else:
                p._set(error=raise_bb_error(parse_error_payload(r.err.payload.to_bytes())))

        def on_done() -> None:
            p._set(error=NotConnected(f"blackboard {op}: central did not answer"))

        # Direct callbacks: they only decode and set an Event. (An indirect callback would
        # start a Python thread per request.)
        self._querier(op).get(zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                              payload=json.dumps(body).encode())
        return p

    # -- writes ----------------------------------------------------------------------------
    def set(self, key: str, value: Any, *, format: str | None = None, wait: bool = True) -> Any:
        """Write a fact; returns the Fact as a dict (or a Pending with wait=False)."""
        body = {"key": key, "value": value, "format": format}
        return self._req("set", body) if wait else self._req_async("set", body)

    def delete(self, key: str) -> None:
        self._req("delete", {"key": key})

    def constrain(self, expr: str, *, soft: float | None = None, id: str | None = None,
                  expiry: float | None = None) -> str:
        """Add a constraint; returns its id. Raises Inconsistent when refused."""
        return self._req("constrain", {"expr": expr, "soft": soft, "id": id, "expiry": expiry})["id"]

    def retract(self, cid: str) -> None:
        self._req("retract", {"id": cid})

    # -- reads --------------------------------------------------------------------------------
    def get(self, key: str, *, as_of: float | None = None) -> dict[str, Any]:
        return self._req("get", {"key": key, "as_of": as_of})

    def query(self, pattern: str, where: str | None = None) -> list[dict[str, Any]]:
        return self._req("query", {"pattern": pattern, "where": where})

    def bounds(self, key: str) -> tuple[float | None, float | None]:
        r = self._req("bounds", {"key": key})
        return r["lo"], r["hi"]

    def history(self, key: str) -> list[dict[str, Any]]:
        return self._req("history", {"key": key})

    def constraints(self) -> list[dict[str, Any]]:
        return self._req("constraints", {})

    def solve(self) -> dict[str, Any]:
        return self._req("solve", {}, timeout=60.0)

    def snapshot(self, as_of: float | None = None) -> dict[str, Any]:
        return self._req("snapshot", {"as_of": as_of})

    def windows(self) -> dict[str, Any]:
        return self._req("windows", {})

    def sql(self, sql: str) -> list[dict[str, Any]]:
        return self._req("sql", {"sql": sql})

    def watch(self, pattern: str, callback: Callable[[dict[str, Any]], None]) -> Watch:
        """Call ``callback(event)`` for every committed change of a key matching ``pattern``."""
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(json.loads(sample.payload.to_bytes()))
            except Exception:  # a watcher's bug must not reach zenoh's thread
                import logging
                logging.getLogger("tca.module").exception("watch callback failed")

        sub = self._m.session.declare_subscriber(pattern_to_keyexpr(pattern), on_sample)
        return Watch(sub)
