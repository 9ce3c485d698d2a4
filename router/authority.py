"""Who may act on what, once central knows who is asking (PROTOCOL.md §14, items 6–7).

Identity is settled before anything here runs: the acting module is the ``<module>`` of
the request's key ``tca/central/by/<module>/...`` (and, on a secured central, zenoh's
ACL lets a login use only the names its policy entry grants). This file decides what
that module may do:

- **task nodes**: suspend, resume, kill, fail, constrain a node's time points, add a
  child under it — the module that sent any node on its path to the root, a module
  that handles one of them, or an ``operator``;
- **blackboard writes that come through the task layer** (a goal's header-extension
  constraints, ``task/constrain``, a failure handler's retry constraints): the same
  ``bb_write`` check as a blackboard request, plus node ownership for time points;
- **resources**: reserve what the module owns or its entry's ``reserve`` patterns
  grant; release its own reservation (an operator releases any);
- **names** at registration: messages and resources in the module's namespace (its
  name, or ``<name>.<anything>``) or granted by ``messages``/``resources`` patterns;
  ``tca.failure.<msg>`` for the handler of ``<msg>``; ``tca.decide.<res>`` for the
  owner of ``<res>``.

An open central has no logins, so none of these mean anything there and :attr:`enforced`
is False: every check passes. Every refusal raises :class:`Denied` with a sentence that
names the module, what it tried and why not; the caller logs it once.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Iterable

from tca.blackboard.expr import constraint_keys, is_timepoint
from tca.errors import Denied

if TYPE_CHECKING:
    from .access import ModuleAccess
    from .central import Central
    from .nodes import Node
    from .task_tree import TaskTree

__all__ = ["Authority", "FAILURE_PREFIX", "DECIDE_PREFIX"]

FAILURE_PREFIX = "tca.failure."
DECIDE_PREFIX = "tca.decide."


def _in_namespace(module: str, name: str) -> bool:
    return name == module or name.startswith(module + ".")


class Authority:
    """The permission checks of one central (see the module docstring)."""

    def __init__(self, central: "Central") -> None:
        self.c = central

    @property
    def enforced(self) -> bool:
        return self.c.access.enabled

    def entry(self, who: str) -> "ModuleAccess | None":
        user = self.c.user_of(who)
        return self.c.access.modules.get(user) if user else None

    def is_operator(self, who: str) -> bool:
        e = self.entry(who)
        return e is not None and e.role == "operator"

    # -- task nodes ---------------------------------------------------------------------
    def check_node(self, who: str, node: "Node", nodes: dict[int, "Node"], action: str) -> None:
        """Denied unless ``who`` may ``action`` (suspend, kill, add a child under, ...) ``node``."""
        if not self.enforced or who == "central" or self.is_operator(who):
            return
        n: Node | None = node
        seen = 0
        while n is not None and seen < 100_000:
            if who in (n.sender, n.module):
                return
            n = nodes.get(n.parent) if n.parent else None
            seen += 1
        raise Denied(f"module {who!r} may not {action} task node {node.label!r} ({node.name}, sent by "
                     f"{_root(node, nodes).sender!r}): only the modules on its tree's path, the handlers of it "
                     "and its ancestors, and operators may", module=who)

    def check_constraint(self, who: str, expr: str, tasks: "TaskTree | None",
                         own_labels: Iterable[str] = ()) -> None:
        """Denied unless ``who`` may write every fact key ``expr`` mentions (its ``bb_write``)
        and owns every node whose time points it mentions (``own_labels``: nodes it is
        creating right now). A malformed ``expr`` passes here: the board refuses it."""
        if not self.enforced or who == "central":
            return
        try:
            keys = constraint_keys(expr)
        except Exception:
            return
        user = self.c.user_of(who)
        mine = set(own_labels)
        for key in sorted(keys):
            if is_timepoint(key):
                label = key[key.index("(") + 1:-1].rsplit(".", 1)[0]
                if label in mine or self.is_operator(who):
                    continue
                node = tasks.node_of_point(key) if tasks is not None else None
                if node is None or tasks is None:
                    raise Denied(f"module {who!r} may not constrain time point {key!r}: no live task node "
                                 "owns it (constrain the time points of your own nodes)", module=who)
                self.check_node(who, node, tasks.nodes, f"constrain time point {key!r} of")
            elif not self.c.access.may_write(user, key):
                e = self.entry(who)
                allowed = ", ".join(e.bb_write) if e is not None and e.bb_write else "no keys"
                raise Denied(f"module {who!r} may not write blackboard key {key!r} (constraint {expr!r}): "
                             f"central's access policy ({self.c.access.source}) allows it {allowed}", module=who)

    # -- resources ------------------------------------------------------------------------
    def check_reserve(self, who: str, resource: Any, reserve: bool) -> None:
        """Denied unless ``who`` may reserve (or release) ``resource``."""
        if not self.enforced or self.is_operator(who):
            return
        if not reserve:
            return  # releasing is limited to the reserver by the caller
        if resource.owner == who:
            return
        e = self.entry(who)
        if e is not None and any(_pattern_match(p, resource.name) for p in e.reserve):
            return
        raise Denied(f"module {who!r} may not reserve resource {resource.name!r} of {resource.owner!r}: its "
                     "policy entry grants no such reserve pattern", module=who)

    # -- names --------------------------------------------------------------------------
    def check_names(self, who: str, user: str, req: dict[str, Any], registry: Any) -> None:
        """Denied unless every message and resource a register request of ``who`` (logged in
        as ``user``) names is its own."""
        if not self.enforced:
            return
        e = self.c.access.modules.get(user)
        operator = e is not None and e.role == "operator"
        specs = [s for s in (req.get("messages") or []) if isinstance(s, dict)]
        mine = {str(s.get("name")) for s in specs if s.get("handle", True)}
        new_res = {str(r.get("name")) for r in (req.get("resources") or []) if isinstance(r, dict)}
        for name in sorted(new_res):
            if _in_namespace(who, name) or operator or (e is not None and any(_pattern_match(p, name)
                                                                             for p in e.resources)):
                continue
            raise Denied(f"module {who!r} may not create resource {name!r}: a module's resources are named "
                         f"{who!r} or {who + '.<anything>'!r}, unless its policy entry's resources grant more",
                         module=who)
        for s in specs:
            name = str(s.get("name"))
            if _in_namespace(who, name) or operator or (e is not None and any(_pattern_match(p, name)
                                                                             for p in e.messages)):
                continue
            if name.startswith(FAILURE_PREFIX):
                target = name[len(FAILURE_PREFIX):]
                if target in mine or who in registry.handlers.get(target, ()):
                    continue
                raise Denied(f"module {who!r} may not handle failures of {target!r} ({name}): only its handler "
                             "may", module=who)
            if name.startswith(DECIDE_PREFIX):
                rname = name[len(DECIDE_PREFIX):]
                res = registry.resources.get(rname)
                if rname in new_res or rname == who or (res is not None and res.owner == who):
                    continue
                raise Denied(f"module {who!r} may not decide for resource {rname!r} ({name}): only its owner "
                             "may", module=who)
            raise Denied(f"module {who!r} may not register message {name!r}: a module's messages are named "
                         f"{who!r} or {who + '.<anything>'!r}, unless its policy entry's messages grant more",
                         module=who)


def _pattern_match(pattern: str, name: str) -> bool:
    return name.startswith(pattern[:-1]) if pattern.endswith("*") else name == pattern


def _root(node: "Node", nodes: dict[int, "Node"]) -> "Node":
    n, seen = node, 0
    while n.parent and n.parent in nodes and seen < 100_000:
        n, seen = nodes[n.parent], seen + 1
    return n
