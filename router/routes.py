"""The fast lane's routing table, kept in step with central's registry.

The native lane (router/native/src/lane.rs) routes a query, inform or broadcast by
itself when it has a route for it: ``(name, class, format, reply_format, [(module,
key, cell)])``, one target per handler with the handler's ``tca/handle/<module>`` key
and the slot cell of the resource it handles the message on. :class:`RouteSync` builds
these tuples from the registry and gives the lane only those that changed
(``update_routes``), so a registration costs the same with ten thousand messages
defined as with ten (the full rebuild at each registration fell from 1,114 to 41
registrations a second at 10k).

Central calls it with its lock held (the registry is read here): :meth:`RouteSync.all`
once at start; :meth:`RouteSync.touch_module` after a registration, with the module and
the messages and resources its request named (also for one refused half-way: what it
registered before the refusal stays), and after a module left the registry, with the
module. :meth:`RouteSync.touch` recomputes named messages only. On the zenoh-python
backend (no lane) every call does nothing.

What a route depends on is indexed (its handlers, the resources they handle it on, and
those resources' owners), so that :meth:`~RouteSync.touch_module` finds every route a
module's arrival or departure changes: its own messages; another module's messages on
its resources (gone with it); another module's messages on a resource that had the
newcomer's name (the registry moves them to their owner's own resource), or on a
resource that was missing and is back. A route left out by mistake only costs speed
(Python routes the message); a stale one would route on a wrong resource, which is why
every change to handlers or resources goes through one of these calls.
"""
from __future__ import annotations

import logging
from typing import Any, Iterable

__all__ = ["RouteSync", "ROUTED"]

log = logging.getLogger("tca.central")

# The classes the lane routes; goals and commands belong to the task layer (Python).
ROUTED = frozenset(("query", "inform", "broadcast"))

Route = tuple  # (name, cls, format text, reply format text, [(module, key, cell)])


class RouteSync:
    """Pushes the registry's routes to the lane: all of them, or only the named ones."""

    def __init__(self, registry: Any, lane: Any) -> None:
        self.registry = registry
        self.lane = lane  # the native session (lane_start, set_routes, update_routes), or None
        self._formats = 0  # how many of the registry's named formats the lane was given
        self._routed: set[str] = set()  # the messages the lane was given a route for
        # What a message's route depends on, for every message whose route was computed
        # with a handler: ("m", module) for its handlers and their resources' owners,
        # ("r", resource) for the resources they handle it on (present or not); and the
        # reverse, for touch_module.
        self._deps: dict[str, frozenset[tuple[str, str]]] = {}
        self._users: dict[tuple[str, str], set[str]] = {}
        self.left: set[str] = set()  # routable messages whose formats the lane does not compile

    # -- building a route ----------------------------------------------------------------
    def route(self, name: str) -> tuple[Route | None, frozenset[tuple[str, str]]]:
        """The lane's route for message ``name`` (None: not the lane's, or not routable
        now: exactly what a full rebuild computes) and what it depends on."""
        reg = self.registry
        mdef = reg.messages.get(name) if isinstance(name, str) else None
        if mdef is None or mdef.cls not in ROUTED:
            return None, frozenset()
        targets = []
        deps = set()
        whole = True
        for module in reg.handlers.get(name, ()):
            deps.add(("m", module))
            info = reg.modules.get(module)
            rname = info.handles.get(name, module) if info is not None else module
            deps.add(("r", rname))
            res = reg.resources.get(rname) if info is not None else None
            if res is None:  # a handler without its resource: Python answers
                whole = False
                continue
            deps.add(("m", res.owner))
            targets.append((module, info.key, res.cell))
        if not (whole and targets):
            return None, frozenset(deps)
        return (name, mdef.cls, mdef.format.text if mdef.format else "",
                mdef.reply_format.text if mdef.reply_format else "", targets), frozenset(deps)

    # -- pushing -------------------------------------------------------------------------
    def all(self) -> list[str]:
        """Replace the lane's whole table (start-up); returns the names left to Python."""
        if self.lane is None:
            return []
        routes = []
        self._deps.clear()
        self._users.clear()
        self._routed.clear()
        for name in self.registry.messages:
            r, deps = self.route(name)
            self._note(name, deps)
            if r is not None:
                routes.append(r)
                self._routed.add(name)
        names = self.registry.formats.names()
        formats = [(n, self.registry.formats.text(n)) for n in names]
        self._formats = len(names)
        left = self.lane.set_routes(routes, formats)
        self.left = set(left)
        self._say(left)
        return left

    def touch(self, names: Iterable[str]) -> list[str]:
        """Recompute the routes of messages ``names`` (defined, bound, or unbound since
        the last push) and give the lane those that changed, with the named formats
        defined since; returns the names left to Python."""
        if self.lane is None:
            return []
        upserts: list[Route] = []
        removed: list[str] = []
        seen: set[str] = set()
        for name in names:
            if not isinstance(name, str) or name in seen:  # (names from a request: anything)
                continue
            seen.add(name)
            r, deps = self.route(name)
            self._note(name, deps)
            if r is not None:
                upserts.append(r)
                self._routed.add(name)
            elif name in self._routed:
                removed.append(name)
                self._routed.discard(name)
        formats = self._new_formats()
        if not (upserts or removed or formats):
            return []
        left = self.lane.update_routes(upserts, removed, formats)
        self.left.difference_update(seen)
        self.left.update(left)
        self._say(left)
        return left

    def touch_module(self, module: str, names: Iterable[str] = (), resources: Iterable[str] = ()) -> list[str]:
        """After module ``module`` registered or left: recompute every route that
        involves it (as a handler, as the owner of a handler's resource, or through a
        resource with its name), those of messages ``names`` and those handled on
        ``resources`` (for a registration: the messages and resources its request
        named); returns the names left to Python."""
        if self.lane is None:
            return []
        users = self._users
        todo = [*users.get(("m", module), ()), *users.get(("r", module), ()), *names]
        for r in resources:
            if isinstance(r, str):
                todo.extend(users.get(("r", r), ()))
        return self.touch(todo)

    # -- bookkeeping ---------------------------------------------------------------------
    def _note(self, name: str, deps: frozenset[tuple[str, str]]) -> None:
        old = self._deps.get(name)
        if old == deps:
            return
        if old is not None:
            self._forget(name)
        if not deps:
            return
        self._deps[name] = deps
        for d in deps:
            self._users.setdefault(d, set()).add(name)

    def _forget(self, name: str) -> None:
        for d in self._deps.pop(name, ()):
            users = self._users.get(d)
            if users is not None:
                users.discard(name)
                if not users:
                    del self._users[d]

    def _new_formats(self) -> list[tuple[str, str]]:
        """The named formats defined since the last push (names are kept in definition
        order and never removed)."""
        fr = self.registry.formats
        if len(fr) == self._formats:
            return []
        new = fr.names(self._formats)
        self._formats += len(new)
        return [(n, fr.text(n)) for n in new]

    @staticmethod
    def _say(left: list[str]) -> None:
        if left:
            log.debug("the fast lane leaves %s to Python (formats it does not compile)", ", ".join(left))
