"""``module.bb``: the blackboard, as seen by a module, through central.

Every call is a zenoh query to ``tca/central/by/<module>/bb/<op>`` with a JSON body; central's
database thread answers after its commit. The client is a
:class:`tca.blackboard.api.BoardAPI`: the same methods, parameters and return types as the
in-process :class:`~tca.blackboard.board.Blackboard` (a fact is a
:class:`~tca.blackboard.facts.Fact`), and rejections raise the same errors the library raises
(``Inconsistent`` with ``.conflict``, ``ParseError``, ``NotFound``), so code reads the same
whether it holds the board or talks to it. Its one extra, ``set(..., wait=False)``, pipelines
a write: it returns a :class:`~tca.pending.Pending` whose result is the Fact.

The client knows its module only through :class:`BoardLink` (name, address, timeout, session,
token): the Module hands itself over, and the client imports nothing of the SDK's module.
"""
from __future__ import annotations

import json
import logging
import time
from typing import Any, Callable, Literal, Protocol, overload

import zenoh

from tca.blackboard.api import Bounds, Event
from tca.blackboard.errors import InvalidArgument
from tca.blackboard.facts import Fact

from .errors import NotConnected, TcaError, error_from_reply
from .pending import Pending
from .protocol import key_bb, parse_error_payload, pattern_to_keyexpr

__all__ = ["BlackboardClient", "BoardLink", "Watch", "raise_bb_error"]

_NONE = zenoh.ConsolidationMode.NONE
log = logging.getLogger("tca.module")


def raise_bb_error(err: dict[str, Any]) -> TcaError:
    """The exception for a blackboard error reply (:func:`tca.errors.error_from_reply`)."""
    return error_from_reply(err)


class BoardLink(Protocol):
    """What the client needs of its module (a :class:`tca.Module` is one)."""

    name: str
    address: str
    timeout: float

    @property
    def session(self) -> zenoh.Session:
        """The module's open zenoh session (``NotConnected`` before connect)."""
        ...

    @property
    def token(self) -> str | None:
        """Central's session token for the module (None on an open central)."""
        ...


class Watch:
    """A stream of blackboard changes matching a pattern (a :class:`~tca.blackboard.api.BoardWatch`).
    ``cancel()`` stops it."""

    def __init__(self, pattern: str, sub: Any) -> None:
        self.pattern = pattern
        self._sub = sub

    @property
    def active(self) -> bool:
        """Whether the callbacks still come."""
        return self._sub is not None

    def cancel(self) -> None:
        """Stop the callbacks (idempotent)."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    def __repr__(self) -> str:
        return f"Watch({self.pattern!r}, active={self.active})"


def _fact(d: dict[str, Any]) -> Fact:
    return Fact.from_json(d)


class BlackboardClient:
    """The blackboard through central, for one module (``module.bb``); see the module docs."""

    def __init__(self, link: BoardLink) -> None:
        self._m = link
        self._queriers: dict[str, Any] = {}  # op -> a zenoh querier on key_bb(op, module)

    def close(self) -> None:
        """Undeclare the client's queriers (the module does it as it closes)."""
        qs, self._queriers = list(self._queriers.values()), {}
        for q in qs:
            try:
                q.undeclare()
            except Exception:  # the session is already closed
                pass

    def _querier(self, op: str) -> Any:
        """A declared zenoh querier for ``op`` with the module's default timeout: the key
        is the same for every request of an op, and a querier's get costs a fraction of a
        session's (no key resolution per request; measured ~3x fewer µs per write)."""
        q = self._queriers.get(op)
        if q is None:
            q = self._m.session.declare_querier(key_bb(op, self._m.name), consolidation=_NONE,
                                                timeout=self._m.timeout)
            self._queriers[op] = q
        return q

    def _body(self, body: dict[str, Any]) -> bytes:
        body["_module"] = self._m.name
        token = self._m.token
        if token:
            body["_token"] = token
        return json.dumps(body).encode()

    def _req(self, op: str, body: dict[str, Any], timeout: float | None = None) -> Any:
        t = timeout if timeout is not None else self._m.timeout
        payload = self._body(body)
        t0 = time.monotonic()
        if timeout is None:
            replies = self._querier(op).get(payload=payload)
        else:
            replies = self._m.session.get(key_bb(op, self._m.name), payload=payload, timeout=t, consolidation=_NONE)
        for r in replies:
            return _answer(r)
        if timeout is None and time.monotonic() - t0 < t / 2:
            # no reply long before the timeout: the request found no route and never left (a
            # querier just declared may not know central's queryable yet); sent once more
            for r in self._m.session.get(key_bb(op, self._m.name), payload=payload, timeout=t, consolidation=_NONE):
                return _answer(r)
        raise NotConnected(f"blackboard {op}: central at {self._m.address} did not answer within {t:.3g} s")

    def _req_async(self, op: str, body: dict[str, Any], decode: Callable[[Any], Any]) -> Pending:
        payload = self._body(body)
        p = Pending()

        def on_reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                p.set_result(decode(json.loads(r.ok.payload.to_bytes())))
            else:
                p.set_error(error_from_reply(parse_error_payload(r.result.payload.to_bytes())))

        def on_done() -> None:
            p.set_error(NotConnected(f"blackboard {op}: central did not answer"))

        # Direct callbacks: they only decode and set an Event. (An indirect callback would
        # start a Python thread per request.)
        self._querier(op).get(zenoh.handlers.Callback(on_reply, on_done, indirect=False), payload=payload)
        return p

    # -- facts -------------------------------------------------------------------------------
    @overload
    def set(self, key: str, value: Any, *, format: str | None = None, wait: Literal[True] = True) -> Fact: ...

    @overload
    def set(self, key: str, value: Any, *, format: str | None = None, wait: Literal[False]) -> Pending: ...

    @overload
    def set(self, key: str, value: Any, *, format: str | None = None, wait: bool = True) -> Fact | Pending: ...

    def set(self, key: str, value: Any, *, format: str | None = None, wait: bool = True) -> Fact | Pending:
        """Write a fact; returns the :class:`Fact` (with ``wait=False`` at once a
        :class:`Pending` whose result is the Fact: writes pipelined)."""
        body = {"key": key, "value": value, "format": format}
        if wait:
            return _fact(self._req("set", body))
        return self._req_async("set", body, _fact)

    def get(self, key: str, *, as_of: float | None = None) -> Fact:
        """The fact at ``key`` (as it was at time ``as_of`` if given); ``NotFound``."""
        return _fact(self._req("get", {"key": key, "as_of": as_of}))

    def delete(self, key: str) -> None:
        """Remove fact ``key`` (``NotFound`` if absent)."""
        self._req("delete", {"key": key})

    def query(self, pattern: str = "**", where: str | None = None) -> list[Fact]:
        """Facts whose key matches ``pattern`` and whose value passes ``where``, by key."""
        return [_fact(d) for d in self._req("query", {"pattern": pattern, "where": where})]

    def history(self, key: str, limit: int | None = None) -> list[Fact]:
        """The versions of ``key``, oldest first; with ``limit`` the newest ``limit`` of
        them (central answers at most the board's MAX_HISTORY_VERSIONS)."""
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
            raise InvalidArgument(f"a history limit must be a positive whole number, not {limit!r}")
        facts = [_fact(d) for d in self._req("history", {"key": key})]
        return facts if limit is None else facts[-limit:]

    def snapshot(self, *, as_of: float | None = None) -> dict[str, Fact]:
        """Every fact by key, now or as it was at time ``as_of``."""
        return {k: _fact(d) for k, d in self._req("snapshot", {"as_of": as_of}).items()}

    # -- constraints ---------------------------------------------------------------------------
    def constrain(self, expr: str, *, soft: float | None = None, id: str | None = None,
                  expiry: float | None = None) -> str:
        """Add a constraint; returns its id. Raises Inconsistent when refused."""
        return str(self._req("constrain", {"expr": expr, "soft": soft, "id": id, "expiry": expiry})["id"])

    def retract(self, cid: str) -> None:
        """Remove constraint ``cid`` (``NotFound`` if there is none)."""
        self._req("retract", {"id": cid})

    def constraints(self) -> list[dict[str, Any]]:
        """Every constraint in force, as dicts."""
        out: list[dict[str, Any]] = self._req("constraints", {})
        return out

    # -- reasoning -----------------------------------------------------------------------------
    def bounds(self, key: str) -> Bounds:
        """The feasible range of a numeric key, or a time point's ``(earliest, latest)``."""
        r = self._req("bounds", {"key": key})
        return r["lo"], r["hi"]

    def windows(self) -> dict[str, Bounds]:
        """``(earliest, latest)`` of every time point."""
        return {k: (v[0], v[1]) for k, v in self._req("windows", {}).items()}

    def solve(self) -> dict[str, Any]:
        """Best values under the constraints (see ``Blackboard.solve``); waits up to a minute."""
        out: dict[str, Any] = self._req("solve", {}, timeout=60.0)
        return out

    # -- SQL, watching ---------------------------------------------------------------------------
    def sql(self, query: str) -> list[dict[str, Any]]:
        """One read-only SQL statement on central's database; rows as dicts."""
        out: list[dict[str, Any]] = self._req("sql", {"sql": query})
        return out

    def watch(self, pattern: str, callback: Callable[[Event], Any]) -> Watch:
        """Call ``callback(event)`` for every committed change of a key matching ``pattern``."""
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(json.loads(sample.payload.to_bytes()))
            except Exception:  # a watcher's bug must not reach zenoh's thread
                log.exception("watch callback failed")

        sub = self._m.session.declare_subscriber(pattern_to_keyexpr(pattern), on_sample)
        return Watch(pattern, sub)


def _answer(r: Any) -> Any:
    """A blackboard reply's document, or its typed error raised."""
    if r.ok is not None:
        return json.loads(r.ok.payload.to_bytes())
    raise error_from_reply(parse_error_payload(r.result.payload.to_bytes()))
