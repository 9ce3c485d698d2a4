"""The task trees' state and the lookups every concern of the task layer shares.

:class:`TaskTree` holds the nodes and their indexes (by key, label and time point), the
sender's point constraints the tree walk waits on, the waiters and the statistics, and
answers the questions every part asks: a node by reference (:meth:`TaskTree.node`, a
:class:`router.errors.NoSuchNode` if there is none), its children, subtree and root, the
keys labels mean. The concerns are classes of their own files, each a part of
:class:`router.tasks.TaskLayer`: scheduling (router/task_sched.py), failures
(router/task_failure.py), monitors (router/task_monitors.py), tree operations
(router/task_ops.py), pruning (router/task_prune.py), restore and durability
(router/task_restore.py). What one of them offers the others is public and declared here.

:func:`step` marks a control-thread entry point (see router/tasks.py, "Durability").
"""
from __future__ import annotations

import functools
import itertools
import json
import logging
import re
from typing import TYPE_CHECKING, Any, Callable, TypeVar

from tca.blackboard import Blackboard
from tca.blackboard.errors import BlackboardError
from tca.blackboard.expr import ORIGIN, Difference, parse_constraint
from tca.errors import Refused
from tca.protocol import error_payload

from .errors import NoSuchNode
from .nodes import INTERVALS, Node, NodeState, tp
from .retention import Retention
from .task_store import TaskStore

if TYPE_CHECKING:
    from .dispatch import Dispatcher
    from .tasks import TaskLayer

__all__ = ["TaskTree", "step", "ok_answer", "err_answer", "Answer", "TASK_CLASSES", "FAILURE_PREFIX",
           "DEFAULT_TASK_TIMEOUT", "POINT_REF", "DEFAULT_LABEL", "MAX_LABEL"]

log = logging.getLogger("tca.tasks")

TASK_CLASSES = frozenset({"goal", "command"})
FAILURE_PREFIX = "tca.failure."          # a failure handler for message M is message "tca.failure.M"
DEFAULT_TASK_TIMEOUT = 3600.0            # seconds a goal or command handler may run
Answer = tuple[Any, bytes | None, bytes | None]
F = TypeVar("F", bound=Callable[..., Any])
# a time point a constraint names: start(X.interval) / end(X.interval), X a label or key
POINT_REF = re.compile(r"\b(start|end)\(\s*([A-Za-z_][A-Za-z0-9_-]*(?:\.[A-Za-z0-9_-]+)*)\s*\)")
DEFAULT_LABEL = re.compile(r"n\d+\Z")
# a node's label names its time points (start(<label>.achievement), ...): a fact key of
# the blackboard (is_key) of at most MAX_LABEL characters
MAX_LABEL = 128


def step(fn: F) -> F:
    """A control-thread entry point of the task layer: restores the trees first if that has
    not happened yet, and writes the nodes that changed when it ends (in the batch's
    transaction, so before any answer of the batch goes out)."""
    @functools.wraps(fn)
    def run(self: "TaskLayer", *args: Any, **kw: Any) -> Any:
        if not self.trees_restored:
            self.restore_trees()
        self.step_depth += 1
        try:
            return fn(self, *args, **kw)
        finally:
            self.step_depth -= 1
            if not self.step_depth:
                if self.prune_due:
                    self.auto_prune()
                self.save()
    return run  # type: ignore[return-value]


def ok_answer(q: Any, doc: Any) -> list[Answer]:
    """The answer to ``q``: ``doc`` as JSON."""
    return [(q, json.dumps(doc, default=str).encode(), None)]


def err_answer(q: Any, kind: str, text: str, **ctx: Any) -> list[Answer]:
    """The error answer to ``q`` (PROTOCOL.md's error payload)."""
    return [(q, None, error_payload(kind, text, **ctx))]


class TaskTree:
    """The task trees' state and shared lookups; see the module docstring."""

    def __init__(self, central: "Dispatcher", retention: Retention | None = None) -> None:
        self.dispatcher = central
        self.control = central.control
        self.nodes: dict[int, Node] = {}
        self.keys: dict[str, int] = {}          # time point name (Node.key) -> the newest node with it
        self.labels: dict[str, set[int]] = {}   # label -> the nodes that have it (labels are scoped)
        self.roots: dict[int, None] = {}        # top-level node ids, in creation order
        self.ended: dict[int, float] = {}       # ended top-level trees, in the order they ended -> when
        self.ids = itertools.count(1)
        self.waiters: dict[int, list[Any]] = {}
        self.prec: dict[str, list[tuple[str, float, str]]] = {}  # point -> [(earlier point, delay, cid)]
        self.point_owner: dict[str, int] = {}                    # time point -> node id
        self.expr_watch: dict[str, set[int]] = {}                 # blackboard key -> monitor node ids
        self.stats = {"goals": 0, "commands": 0, "monitors": 0, "failures": 0}
        self.live: set[int] = set()  # ids of nodes that are not final
        self.dirty: set[int] = set()  # nodes to look at in the next advance()
        self.dependents: dict[str, set[str]] = {}  # time point -> points whose constraints wait on it
        # durability (see the module docstring)
        self.changed: set[int] = set()      # nodes to write at the end of the step
        self.store: TaskStore | None = None
        self.trees_restored = False
        self.awaiting: set[int] = set()     # restored pending nodes whose handler is not back yet
        self.deferred: dict[int, dict[str, Any]] = {}  # restored failures whose handling waits
        self.demon_setups: set[int] = set()  # restored demon monitors whose setup is to be resent
        # retention (see Retention): ended trees pruned by count at the end of a step, by age on a timer
        self.retention: Retention = retention or Retention()
        self.step_depth = 0
        self.prune_due = False
        self.pruned = {"trees": 0, "nodes": 0}

    def node_of_point(self, point: str) -> Node | None:
        """The node whose time point ``point`` is (``start(n12.handling)``), if it is kept."""
        nid = self.point_owner.get(point)
        return self.nodes.get(nid) if nid is not None else None

    @property
    def board(self) -> Blackboard:
        return self.control.board

    def node(self, ref: Any) -> Node:
        """A node by id (int or digits), key (``n12.a``) or label. A label several live nodes
        have (labels are scoped to their parent) is refused as ambiguous; a label only ended
        nodes have names the newest of them."""
        n: Node | None
        if isinstance(ref, int) or (isinstance(ref, str) and ref.isdigit()):
            n = self.nodes.get(int(ref))
        else:
            ref = str(ref)
            n = self.nodes.get(self.keys.get(ref, -1))
            if n is None and ref in self.labels:
                ids = self.labels[ref]
                live = sorted(i for i in ids if not self.nodes[i].final)
                if len(live) > 1:
                    raise Refused(f"label {ref!r} names {len(live)} live nodes ("
                                  + ", ".join(f"{i} = {self.nodes[i].key}" for i in live[:10])
                                  + "): name one by id or by key")
                n = self.nodes[live[0] if live else max(ids)]
        if n is None:
            raise NoSuchNode(f"no task node {ref!r}" + self.gone(ref))
        return n

    @staticmethod
    def key_for(parent: Node | None, label: str | None, nid: int) -> str:
        """The name a new node's time points use: ``n<id>`` for a default label, the label
        for a top-level node, ``n<parent id>.<label>`` for a labelled child."""
        if not label:
            return f"n{nid}"
        return label if parent is None else f"n{parent.id}.{label}"

    def _resolve(self, x: str, parent: Node | None, label: str | None, key: str) -> str:
        """The key a label ``x`` in a constraint of a node (``label``/``key``, under
        ``parent``) means: the node itself; else, lexically, a labelled child of the parent
        (a sibling) or the parent itself, then the same one level up, and so on to the top;
        else a top-level label, a default label ``n<id>`` or a key as it is; else the newest
        node with that label elsewhere in the same tree; else, under a parent, a sibling
        still to come; else ``x`` itself."""
        if label and x == label:
            return key
        s = parent
        while s is not None:
            k = f"n{s.id}.{x}"
            if k in self.keys:
                return k
            if s.label == x:
                return s.key
            s = self.nodes.get(s.parent) if s.parent else None
        if x in self.keys or parent is None or "." in x or DEFAULT_LABEL.match(x):
            return x
        # elsewhere in the same tree (a nephew: step k+1 waiting for step k's body goal),
        # the newest node with that label
        root = self._root_of(parent)
        near = [n for i in self.labels.get(x, ()) if (n := self.nodes.get(i)) is not None
                and n.parent and self._root_of(n) is root]
        if near:
            return max(near, key=lambda n: n.id).key
        return f"n{parent.id}.{x}"

    def _root_of(self, node: Node) -> Node:
        """The top-level node of ``node``'s tree."""
        for _ in range(10_000):  # (trees are far shallower; a bound, not a loop for ever)
            up = self.nodes.get(node.parent) if node.parent else None
            if up is None:
                return node
            node = up
        return node

    def scoped(self, expr: str, parent: Node | None, label: str | None, key: str) -> str:
        """``expr`` with the labels of its time points ``start(L.interval)``/``end(L.interval)``
        replaced by the keys they mean (see _resolve)."""
        def sub(m: re.Match[str]) -> str:
            x, dot, iv = m.group(2).rpartition(".")
            if not dot or iv not in INTERVALS:
                return m.group(0)
            k = self._resolve(x, parent, label, key)
            return m.group(0) if k == x else f"{m.group(1)}({k}.{iv})"
        return POINT_REF.sub(sub, expr)

    def clear_points(self, key: str) -> None:
        """Delete the facts of an earlier node's time points under ``key`` (the board's
        history keeps them), so that a node reusing the name starts with free points."""
        for iv in INTERVALS:
            for which in ("start", "end"):
                try:
                    self.board.delete(tp(key, which, iv), writer="central")
                except BlackboardError:
                    pass

    def index(self, node: Node) -> None:
        """Make ``node`` findable by key, label and time point."""
        nid = node.id
        self.keys[node.key] = nid
        self.labels.setdefault(node.label, set()).add(nid)
        for iv in INTERVALS:
            for which in ("start", "end"):
                self.point_owner[tp(node.key, which, iv)] = nid

    def retract_all(self, node: Node) -> None:
        """Retract the constraints ``node`` still owns (they become ``spent``)."""
        for cid in node.constraints:
            try:
                self.board.retract(cid, writer="central")
            except BlackboardError:
                pass
        if node.constraints:
            node.spent.extend(node.constraints)
            node.constraints.clear()
            node.mark()

    def prev_sibling(self, parent: Node, node: Node) -> Node | None:
        for cid in reversed(parent.children):
            c = self.nodes[cid]
            if c.cls != "monitor" and c.state != NodeState.KILLED:
                return c
        return None

    def constrain(self, node: Node, expr: str, structural: bool = False) -> str:
        if not structural:  # the sender's labels, resolved to keys from the node's place
            expr = self.scoped(expr, self.nodes.get(node.parent) if node.parent else None, node.label, node.key)
        cid = self.board.constrain(expr, writer=node.sender if not structural else "central")
        node.constraints.append(cid)
        node.mark()
        if not structural:  # structural ones are enforced by the tree walk itself
            node.user_constraints[cid] = expr
            self.index_constraint(cid, expr)
        return cid

    def index_constraint(self, cid: str, expr: str) -> None:
        """Make the tree walk wait on the lower bounds of a sender's point constraint."""
        for row in parse_constraint(expr):
            if isinstance(row, Difference) and row.lo is not None and (row.lo >= 0 or row.a == ORIGIN):
                self.prec.setdefault(row.b, []).append((row.a, row.lo, cid))
                self.dependents.setdefault(row.a, set()).add(row.b)

    def time_of(self, point: str) -> float | None:
        if point == ORIGIN:
            return 0.0
        owner = self.point_owner.get(point)
        if owner is not None:
            return self.nodes[owner].times.get(point)
        try:
            v = self.board.get(point).value
            return float(v)
        except BlackboardError:
            return None
        except (TypeError, ValueError):  # a fact that is not a number: no time
            return None

    def children(self, node: Node) -> list[Node]:
        return [self.nodes[c] for c in node.children if c in self.nodes]

    def subtree(self, node: Node) -> list[Node]:
        out, stack = [], [node]
        while stack:
            n = stack.pop()
            out.append(n)
            stack.extend(self.children(n))
        return out

    def encode(self, name: str, value: Any) -> bytes:
        mdef = self.dispatcher.registry.messages.get(name)
        if mdef is None:
            raise Refused(f"unknown message {name!r}")
        if mdef.format is None:
            return b""
        if isinstance(value, list) and "{" in mdef.format_text and ":" not in mdef.format_text:
            value = tuple(value)
        return mdef.format.encode(value)

    if TYPE_CHECKING:  # offered by the concern classes (router/task_*.py) to one another

        def create(
            self,
            name: str,
            cls: str,
            sender: str,
            parent_id: int,
            data: bytes,
            *,
            label: str | None = None,
            flags: dict[str, bool] | None = None,
            constraints: Any = (),
            timeout: float | None = None,
            monitor: dict[str, Any] | None = None,
        ) -> Node:
            """(router/task_sched.py)"""
            ...

        def fix(self, node: Node, which: str, interval: str, t: float) -> bool:
            """(router/task_sched.py)"""
            ...

        def blocked(self, node: Node, interval: str, now: float) -> str:
            """Why the start of ``interval`` of ``node`` may not happen now (empty if it may). (router/task_sched.py)"""
            ...

        def advance(self) -> None:
            """Dispatch and finish whatever the constraints now allow, looking only at the nodes something happened near (the dirty set), until nothing moves. (router/task_sched.py)"""
            ...

        def touch(self, node: Node, *, subtree_of_next: bool = False) -> None:
            """Something happened at ``node``. (router/task_sched.py)"""
            ...

        def try_finish(self, node: Node, now: float) -> bool:
            """Close the planning and achievement intervals of a handled node when its subtree allows. (router/task_sched.py)"""
            ...

        def notify_waiters(self, node: Node) -> None:
            """(router/task_sched.py)"""
            ...

        def tree_done(self, root: Node) -> None:
            """A top-level tree ended. (router/task_sched.py)"""
            ...

        def fail(
            self, node: Node, reason: str, *, kind: str = "failure", data: Any = None, defer: bool = False
        ) -> None:
            """Fail ``node`` and kill its subtree, then hand the failure to the failure handlers (``defer``. (router/task_failure.py)"""
            ...

        def handle_failure(self, failed: Node, at: Node | None) -> None:
            """Look for a failure handler on ``at``, then its ancestors. (router/task_failure.py)"""
            ...

        def tell(self, node: Node, op: str) -> None:
            """(router/task_failure.py)"""
            ...

        def tell_module(self, module: str, op: str, nid: int) -> None:
            """(router/task_failure.py)"""
            ...

        def kill_one(self, node: Node, why: str) -> None:
            """(router/task_failure.py)"""
            ...

        def owned(self, req: dict[str, Any], action: str, key: str = "node") -> Node:
            """The node a request names, if its module may ``action`` it (router/authority.py). (router/task_ops.py)"""
            ...

        def expire_monitor(self, nid: int) -> None:
            """(router/task_monitors.py)"""
            ...

        def poll(self, nid: int) -> None:
            """(router/task_monitors.py)"""
            ...

        def on_changes(self, events: list[dict[str, Any]]) -> None:
            """Blackboard changes. (router/task_monitors.py)"""
            ...

        def inform(self, name: str, data: bytes, node: Node) -> bool:
            """Send inform ``name`` on behalf of ``node`` (monitor actions, demon hooks, clean-ups). (router/task_monitors.py)"""
            ...

        def demon_hook(self, node: Node, which: str) -> None:
            """Tell a demon monitor's condition module to set up or cancel its watch. (router/task_monitors.py)"""
            ...

        def end_monitor(self, node: Node, why: str, state: NodeState = NodeState.ACHIEVED) -> None:
            """(router/task_monitors.py)"""
            ...

        def auto_prune(self) -> None:
            """At the end of a step. (router/task_prune.py)"""
            ...

        def gone(self, ref: Any) -> str:
            """For a "no task node" error. (router/task_prune.py)"""
            ...

        def tombstone(self, ref: Any) -> dict[str, Any] | None:
            """An explain answer for a pruned node (its tombstone), or None if none is known. (router/task_prune.py)"""
            ...

        def save(self) -> None:
            """Write the nodes that changed in this step (inside the batch's transaction). (router/task_restore.py)"""
            ...

        def restore_step(self) -> None:
            """The first step on the control thread (the decorator restores). (router/task_restore.py)"""
            ...

        def restore_trees(self) -> None:
            """(router/task_restore.py)"""
            ...

        def defer_failure(self, failed: Node, at: Node) -> None:
            """Hand a restored failure to the failure handlers once their modules are back. (router/task_restore.py)"""
            ...
