"""``BoardAPI``: the one blackboard interface, whoever holds the board.

Three objects read and write a blackboard: the library's own :class:`~tca.blackboard.board.Blackboard`
(in process, e.g. central's), a module's ``m.bb`` (:class:`tca.bbclient.BlackboardClient`, every call
a request to central) and the CLI's offline reader of a database file
(:class:`tca.tools.cli_bb.OfflineBoard`, read-only). All three satisfy :class:`BoardAPI`: the same
methods with the same parameters (names, kinds, defaults) and the same return types -- a fact is a
:class:`~tca.blackboard.facts.Fact` from each of them -- so code written against one runs against
the others. Each may take more, always optional and keyword-only (the board's ``writer=`` and ``ts=``,
the client's ``wait=``; the board's ``sql(query, params)`` also takes parameters), and each raises
the errors of :mod:`tca.blackboard.errors`.

A watch (:meth:`BoardAPI.watch`) is a :class:`BoardWatch`: ``pattern``, ``active`` and
``cancel()``. Its callback gets one event dict per committed change (see
:meth:`Blackboard.watch <tca.blackboard.board.Blackboard.watch>` for the events).

This module imports nothing but the facts (no engine, no SDK): type against it freely.
"""
from __future__ import annotations

from typing import Any, Callable, Protocol, runtime_checkable

from tca.blackboard.facts import Fact

__all__ = ["BoardAPI", "BoardWatch", "Event", "Bounds"]

#: a change the board reports to a watcher: ``{"op": "set"|"delete", "key", "fact": {...}}``
#: or ``{"op": "constrain"|"retract", "id", "constraint": {...}}``
Event = dict[str, Any]
#: a feasible range: ``(lo, hi)``, ``None`` for an unbounded side
Bounds = tuple[float | None, float | None]


@runtime_checkable
class BoardWatch(Protocol):
    """A subscription made by :meth:`BoardAPI.watch`; :meth:`cancel` ends it."""

    pattern: str

    @property
    def active(self) -> bool:
        """Whether the callbacks still come."""
        ...

    def cancel(self) -> None:
        """Stop the callbacks (idempotent)."""
        ...


@runtime_checkable
class BoardAPI(Protocol):
    """The operations every holder of a blackboard offers (see the module docs)."""

    # -- facts -------------------------------------------------------------------
    def set(self, key: str, value: Any, *, format: str | None = None) -> Fact:
        """Write fact ``key = value``; the new :class:`Fact`. ``Inconsistent`` when refused."""
        ...

    def get(self, key: str, *, as_of: float | None = None) -> Fact:
        """The fact at ``key`` (as it was at time ``as_of`` if given); ``NotFound``."""
        ...

    def delete(self, key: str) -> None:
        """Remove fact ``key`` (``NotFound`` if absent)."""
        ...

    def query(self, pattern: str = "**", where: str | None = None) -> list[Fact]:
        """Facts whose key matches ``pattern`` and whose value passes ``where``, by key."""
        ...

    def history(self, key: str, limit: int | None = None) -> list[Fact]:
        """The versions of ``key``, oldest first (the newest ``limit``); tombstones for deletions."""
        ...

    def snapshot(self, *, as_of: float | None = None) -> dict[str, Fact]:
        """Every fact by key, now or as it was at time ``as_of``."""
        ...

    # -- constraints -------------------------------------------------------------
    def constrain(self, expr: str, *, soft: float | None = None, id: str | None = None,
                  expiry: float | None = None) -> str:
        """Add a constraint; its id. ``ParseError``, ``Inconsistent`` when refused."""
        ...

    def retract(self, cid: str) -> None:
        """Remove constraint ``cid`` (``NotFound`` if there is none)."""
        ...

    def constraints(self) -> list[dict[str, Any]]:
        """Every constraint in force, as dicts (``id, expr, kind, hard, weight, owner, ...``)."""
        ...

    # -- reasoning ---------------------------------------------------------------
    def bounds(self, key: str) -> Bounds:
        """The feasible range of a numeric key, or a time point's ``(earliest, latest)``."""
        ...

    def windows(self) -> dict[str, Bounds]:
        """``(earliest, latest)`` of every time point."""
        ...

    def solve(self) -> dict[str, Any]:
        """Best values under the constraints: ``{"status", "values", "violations", "objective"}``."""
        ...

    # -- SQL, watching -------------------------------------------------------------
    def sql(self, query: str) -> list[dict[str, Any]]:
        """One read-only SQL statement on the board's database; rows as dicts."""
        ...

    def watch(self, pattern: str, callback: Callable[[Event], Any]) -> BoardWatch:
        """Call ``callback(event)`` after each committed change to a key matching ``pattern``."""
        ...
