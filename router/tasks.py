"""The task layer: task trees, temporal constraints, monitors, failures, tree control.

Central keeps, for every top-level goal, the tree of goal, command and monitor
messages its handlers issue: a message sent while handling node N becomes a child of
N. Everything here runs on central's control thread (the blackboard's database
thread), so the task layer reads and writes the blackboard directly and needs no lock
of its own; the dispatcher hands it handler outcomes through ``service.submit``.

Temporal semantics (after TCA):
- siblings achieve in sequence by default (a later sibling's commands wait until the
  earlier siblings are achieved), while planning (goal expansion) runs ahead;
- flags per message: ``sequential_planning`` (on a parent: its children are expanded
  one after another), ``plan_first`` (the node's subtree is planned fully before any
  of its commands run), ``delay_planning`` (not expanded until the previous siblings
  are achieved), ``parallel`` (on a parent: its children achieve concurrently);
- point constraints between any two nodes' interval ends, with bounds, in the
  blackboard's syntax (``end(g1.achievement) + 5 <= start(g2.planning)``).
All of them are constraints in the blackboard's temporal network, so inconsistent
ones are refused with the conflict; each time point that happens is fixed there as a
fact (``start(n3.handling) = 1765...``). A node is dispatched only when its
constraints allow it.

Labels are scoped to their parent node's instance: a labelled child's time points are
named by its key ``n<parent id>.<label>`` (see router/nodes.py), and the labels in a
sender's constraints are resolved to keys from the node's place (:meth:`TaskLayer._resolve`),
so one goal with the same labels runs any number of times, concurrently too, and its time
points never meet an earlier run's. An achieved node's settled constraints, and an ended
tree's remaining ones, are retracted, so the temporal network holds the live part of the
trees only. Ended trees are pruned (memory, task tables, their time points' facts and
history, their constraints' log; a tombstone stays for ``explain``) by count and by age as
:class:`Retention` says (``[tasks.retention]`` in central's config), or on request
(task op ``prune``, ``tca tree prune``).

Durability (the trees survive a kill -9 of central): every node that changed in a
control-thread step is written to the ``task_nodes`` table of central's database
(:mod:`router.task_store`) at the end of that step, inside the blackboard's batch
transaction, so whatever central answered (a node id, a state) is committed with the
batch, together with the node's time points and constraints. (A goal or command is
forwarded to its handler at once, in the step that dispatches it; if central dies in
the fraction of a millisecond before that batch commits, the file still shows the node
pending, and after the restart it is dispatched again.) When central starts on a
file that holds trees, the first step restores them; node ids continue after the largest
stored one, or after the largest ``n<id>`` the file's time points name (a file written
before trees were durable), so an id is never reused:

- pending nodes (waiting on sequencing or temporal constraints, on a suspended
  ancestor, or on their turn) keep their place, suspension included; each also waits
  until a module handling its message is registered again, then goes on as usual;
- active goals and commands (dispatched: queued at their handler's resource or
  running when central stopped) fail with kind ``central_restarted``; their failure
  handling (``tca.failure.<name>`` up the tree: retry, replan, patch, ignore, bypass)
  is the usual one, but it starts once the handlers of the failed node's message and of
  all its ancestors' messages are registered again (then RESTORE_SETTLE seconds more, so
  a module registering its handlers one by one is complete), or after $TCA_RESTORE_GRACE
  seconds (default 10), whichever comes first; just before, the node's module is told
  ``kill`` for it (a module that reconnected may still run the old handler). A failure
  whose handler was being asked when central stopped is handled again the same way;
- planned and final nodes (achieved, failed, killed) are kept as they were, for
  ``tree``, ``explain`` and ``wait``;
- monitors are re-armed: point and interval monitors poll again, expression monitors
  watch their keys again (the board did not change while central was down), a demon
  monitor's ``setup`` is sent again once a module handles it (same monitor id, so
  ``fire`` works), and a ``duration`` ends it on its original time;
- time points and constraints are not written again: they are blackboard facts and
  constraints, already in the file; restore only rebuilds the in-memory indexes.
Waiters (``wait`` requests) do not survive (their senders got an error when central
stopped), nor do a killed node's clean-up informs that could not be sent because their
module was not back yet.
"""
from __future__ import annotations

import functools
import itertools
import json
import logging
import re
import sqlite3
import time
from typing import TYPE_CHECKING, Any, Callable, TypeVar

from tca.blackboard import Blackboard, Inconsistent
from tca.blackboard.errors import BlackboardError
from tca.blackboard.expr import ORIGIN, Difference, Linear, Member, parse_constraint
from tca import settings
from tca.errors import BadRequest, Denied, Refused, TcaError
from tca.protocol import (TASK_FLAGS, Header, error_payload, header_tail, pack_fixed)

from .job import Job
from .retention import Retention
from .errors import NoSuchNode
from .nodes import INTERVALS, Node, NodeState, tp, transition
from .task_request import need, number, optional_number, table, whole
from .task_store import TaskStore

if TYPE_CHECKING:
    from .dispatch import Dispatcher
    from .registry import MessageDef

__all__ = ["TaskLayer", "TASK_CLASSES", "FAILURE_PREFIX", "Retention"]

log = logging.getLogger("tca.tasks")

TASK_CLASSES = frozenset({"goal", "command"})
FAILURE_PREFIX = "tca.failure."          # a failure handler for message M is message "tca.failure.M"
DEFAULT_TASK_TIMEOUT = 3600.0            # seconds a goal or command handler may run
RESTART_KIND = "central_restarted"       # the failure kind of nodes in flight when central stopped
RESTORE_SETTLE = 0.5                     # seconds after the modules are back before failure handling
RESTORE_WATCH_PERIOD = 0.1               # seconds between looks at the registry after a restore
Answer = tuple[Any, bytes | None, bytes | None]
F = TypeVar("F", bound=Callable[..., Any])
# a time point a constraint names: start(X.interval) / end(X.interval), X a label or key
_POINT_REF = re.compile(r"\b(start|end)\(\s*([A-Za-z_][A-Za-z0-9_-]*(?:\.[A-Za-z0-9_-]+)*)\s*\)")
_DEFAULT_LABEL = re.compile(r"n\d+\Z")


def _utc(t: float | None) -> str:
    return "?" if t is None else time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d} UTC"


def restore_grace() -> float:
    """Seconds the failure handling of restored in-flight nodes waits at most for their
    modules to register again ($TCA_RESTORE_GRACE, default 10)."""
    return settings.seconds("TCA_RESTORE_GRACE", 10.0)


def _step(fn: F) -> F:
    """A control-thread entry point of the task layer: restores the trees first if that has
    not happened yet, and writes the nodes that changed when it ends (in the batch's
    transaction, so before any answer of the batch goes out)."""
    @functools.wraps(fn)
    def step(self: "TaskLayer", *args: Any, **kw: Any) -> Any:
        if not self._restored:
            self._restore()
        self._depth += 1
        try:
            return fn(self, *args, **kw)
        finally:
            self._depth -= 1
            if not self._depth:
                if self._prune_due:
                    self._auto_prune()
                self._save()
    return step  # type: ignore[return-value]


def _ok(q: Any, doc: Any) -> list[Answer]:
    return [(q, json.dumps(doc, default=str).encode(), None)]


def _err(q: Any, kind: str, text: str, **ctx: Any) -> list[Answer]:
    return [(q, None, error_payload(kind, text, **ctx))]


class TaskLayer:
    def __init__(self, central: "Dispatcher", retention: Retention | None = None) -> None:
        self.c = central
        self.svc = central.control
        self.nodes: dict[int, Node] = {}
        self.keys: dict[str, int] = {}          # time point name (Node.key) -> the newest node with it
        self.labels: dict[str, set[int]] = {}   # label -> the nodes that have it (labels are scoped)
        self.roots: dict[int, None] = {}        # top-level node ids, in creation order
        self.ended: dict[int, float] = {}       # ended top-level trees, in the order they ended -> when
        self._ids = itertools.count(1)
        self.waiters: dict[int, list[Any]] = {}
        self.prec: dict[str, list[tuple[str, float, str]]] = {}  # point -> [(earlier point, delay, cid)]
        self.point_owner: dict[str, int] = {}                    # time point -> node id
        self.expr_watch: dict[str, set[int]] = {}                 # blackboard key -> monitor node ids
        self.stats = {"goals": 0, "commands": 0, "monitors": 0, "failures": 0}
        self._advancing = False
        self.live: set[int] = set()  # ids of nodes that are not final
        self.dirty: set[int] = set()  # nodes to look at in the next advance()
        self.dependents: dict[str, set[str]] = {}  # time point -> points whose constraints wait on it
        # durability (see the module docstring)
        self.changed: set[int] = set()      # nodes to write at the end of the step
        self.store: TaskStore | None = None
        self._restored = False
        self._awaiting: set[int] = set()     # restored pending nodes whose handler is not back yet
        self._deferred: dict[int, dict[str, Any]] = {}  # restored failures whose handling waits
        self._demon_setups: set[int] = set()  # restored demon monitors whose setup is to be resent
        self._watching = False
        self.restore_grace = restore_grace()
        # retention (see Retention): ended trees pruned by count at the end of a step, by age on a timer
        self.retention: Retention = retention or Retention()
        self._depth = 0
        self._prune_due = False
        self.pruned = {"trees": 0, "nodes": 0}
        self.svc.submit(self._restore_step)  # the first step on the control thread: before any other
        self.svc.listeners.append(self.on_changes)

    @property
    def board(self) -> Blackboard:
        return self.svc.board

    # ------------------------------------------------------------------------------------------
    # entry points (control thread)
    # ------------------------------------------------------------------------------------------
    @_step
    def new_message(self, query: Any, mdef: "MessageDef", header: Header, payload: bytes) -> list[Answer]:
        """A goal or command message arrived: make its node, answer the sender with its id."""
        ext: dict[str, Any] = {}
        if header.ext:
            try:
                ext = json.loads(header.ext)
            except (ValueError, RecursionError):
                return _err(query, "bad_request", f"message {mdef.name!r}: the header extension is not JSON")
            if not isinstance(ext, dict) or not isinstance(ext.get("label", ""), (str, type(None))) or \
                    not isinstance(ext.get("constraints", []), list):
                return _err(query, "bad_request", f"message {mdef.name!r}: the header extension must be an "
                                                  "object with a string label and a list of constraints")
        flags = {k: bool(header.flags & bit) for k, bit in TASK_FLAGS.items() if header.flags & bit}
        if isinstance(ext.get("cleanup"), dict):
            flags["cleanup"] = ext["cleanup"]  # type: ignore[assignment]
        try:
            # the sender (checked against its key by central) must own the parent and what it constrains
            auth = self.c.authority
            parent = self.nodes.get(header.parent) if header.parent else None
            if parent is not None:
                auth.check_node(header.sender, parent, self.nodes, f"add {mdef.cls} {mdef.name!r} under")
            label = ext.get("label")
            key = self._key_for(parent, label, 0) if label else ""
            for expr in ext.get("constraints") or ():  # as the node will hold it: labels resolved
                auth.check_constraint(header.sender, self._scoped(str(expr), parent, label, key), self,
                                      own_labels=[key] if label else [])
        except Denied as e:
            self.c.log_denied(f"{mdef.cls}.{mdef.name}", header.sender, str(e))
            return _err(query, "denied", str(e), msg=mdef.name)
        try:
            node = self.create(mdef.name, mdef.cls, header.sender, header.parent, payload,
                               label=ext.get("label"), flags=flags, constraints=ext.get("constraints") or (),
                               timeout=header.timeout_ms / 1000.0 if header.timeout_ms else None)
        except Inconsistent as e:
            return _err(query, "inconsistent", f"{mdef.cls} {mdef.name!r} refused: {e}", conflict=e.conflict,
                        msg=mdef.name)
        except TcaError as e:
            return _err(query, getattr(e, "kind", "refused"), str(e), msg=mdef.name)
        except Exception as e:  # a bug must still be answered, never leave the sender waiting
            log.exception("task layer failed on %s %s", mdef.cls, mdef.name)
            return _err(query, "internal", f"central: the task layer failed on {mdef.cls} {mdef.name!r}: {e!r}",
                        msg=mdef.name)
        answers = _ok(query, {"node": node.id, "label": node.label, "key": node.key})
        self.advance()
        return answers

    @_step
    def task_op(self, query: Any, op: str, req: dict[str, Any]) -> list[Answer]:
        fn: Callable[[dict[str, Any]], Any] | None = getattr(self, f"op_{op}", None)
        if fn is None:
            return _err(query, "bad_request", f"unknown task operation {op!r}")
        try:
            if op == "wait":
                return self.op_wait(req, query)
            out = fn(req)
        except Denied as e:  # logged once, under the key's module
            self.c.log_denied(f"task.{op}", str(req.get("_module")), str(e))
            return _err(query, "denied", str(e))
        except Inconsistent as e:
            return _err(query, "inconsistent", str(e), conflict=e.conflict)
        except TcaError as e:  # typed: NoSuchNode (not_found), Refused, BadRequest, the board's
            return _err(query, getattr(e, "kind", "refused"), str(e))
        except Exception as e:  # anything else is a bug in central: still answered, and logged
            log.exception("task operation %s failed", op)
            return _err(query, "internal", f"central: task operation {op!r} failed: {e!r}")
        answers = _ok(query, out)
        self.advance()
        return answers

    # ------------------------------------------------------------------------------------------
    # nodes
    # ------------------------------------------------------------------------------------------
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
            raise NoSuchNode(f"no task node {ref!r}" + self._gone(ref))
        return n

    # -- labels and keys: scoped to the parent node's instance -------------------------------------
    @staticmethod
    def _key_for(parent: Node | None, label: str | None, nid: int) -> str:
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
        if x in self.keys or parent is None or "." in x or _DEFAULT_LABEL.match(x):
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

    def _scoped(self, expr: str, parent: Node | None, label: str | None, key: str) -> str:
        """``expr`` with the labels of its time points ``start(L.interval)``/``end(L.interval)``
        replaced by the keys they mean (see _resolve)."""
        def sub(m: re.Match[str]) -> str:
            x, dot, iv = m.group(2).rpartition(".")
            if not dot or iv not in INTERVALS:
                return m.group(0)
            k = self._resolve(x, parent, label, key)
            return m.group(0) if k == x else f"{m.group(1)}({k}.{iv})"
        return _POINT_REF.sub(sub, expr)

    def _clear_points(self, key: str) -> None:
        """Delete the facts of an earlier node's time points under ``key`` (the board's
        history keeps them), so that a node reusing the name starts with free points."""
        for iv in INTERVALS:
            for which in ("start", "end"):
                try:
                    self.board.delete(tp(key, which, iv), writer="central")
                except BlackboardError:
                    pass

    def create(self, name: str, cls: str, sender: str, parent_id: int, data: bytes, *,
               label: str | None = None, flags: dict[str, bool] | None = None,
               constraints: Any = (), timeout: float | None = None,
               monitor: dict[str, Any] | None = None) -> Node:
        parent = self.nodes.get(parent_id) if parent_id else None
        if parent_id and parent is None:
            raise Refused(f"{cls} {name!r} from {sender!r}: parent node {parent_id} is unknown")
        if parent is not None and parent.final:
            raise Refused(f"{cls} {name!r} from {sender!r}: node {parent.label} is {parent.state} and takes "
                          "no new children")
        nid = next(self._ids)
        key = self._key_for(parent, label, nid)
        label = label or f"n{nid}"
        old = self.nodes.get(self.keys.get(key, -1))
        if (old is not None and not old.final and cls == "monitor" == old.cls and parent is None
                and old.parent == 0 and old.sender == sender):
            # the module made this top-level monitor before and makes it again: it started
            # again (a crash, a restart), and its old monitor must not hold the label forever
            self._end_monitor(old, f"replaced by monitor {old.label!r} made again by {sender!r} "
                                   f"(node {nid})", state=NodeState.KILLED)
        if old is not None and not old.final:
            raise Refused(f"{cls} {name!r}: label {label!r} is taken by a live node ({old.id}, {old.name}"
                          + (f", under {parent.label}" if parent is not None else ", top level") + ")")
        if parent is None and key != f"n{nid}" and _DEFAULT_LABEL.match(key):
            raise Refused(f"{cls} {name!r}: label {label!r} has the form of a default label (n<id>); choose another")
        if cls == "monitor":
            module = "central"
        else:
            hs = self.c.registry.handlers.get(name)
            if not hs:
                raise Refused(f"{cls} {name!r} from {sender!r}: no module handles it now")
            module = hs[0]
        node = Node(nid, label, name, cls, sender, module, parent.id if parent else 0, data,
                    flags=dict(flags or {}), monitor=monitor, timeout=timeout or DEFAULT_TASK_TIMEOUT, key=key)
        board = self.board
        label = key  # the time points below are named by the key
        with board.atomic():  # all of the node's constraints, or none
            if old is not None:  # the name is reused (the earlier node ended): its points go
                self._retract_all(old)
            if old is not None or (parent is None and key != f"n{nid}"):
                self._clear_points(key)  # (a top-level label: an earlier tree may have used it)
            prev = self._prev_sibling(parent, node) if parent else None
            if prev is not None and cls != "monitor":
                if not parent.flags.get("parallel"):
                    self._constrain(node, f"{tp(prev.key, 'end', 'achievement')} <= "
                                          f"{tp(label, 'start', 'achievement')}", structural=True)
                if parent.flags.get("sequential_planning"):
                    self._constrain(node, f"{tp(prev.key, 'end', 'planning')} <= {tp(label, 'start', 'planning')}",
                                    structural=True)
                if node.flags.get("delay_planning"):
                    self._constrain(node, f"{tp(prev.key, 'end', 'achievement')} <= "
                                          f"{tp(label, 'start', 'planning')}", structural=True)
            if node.flags.get("plan_first"):
                self._constrain(node, f"{tp(label, 'end', 'planning')} <= {tp(label, 'start', 'achievement')}",
                                structural=True)
            for expr in constraints:
                self._constrain(node, str(expr))
        self.nodes[nid] = node
        self.live.add(nid)
        self.dirty.add(nid)
        node.changes = self.changed
        node.mark()
        self._index(node)
        if parent is not None:
            parent.children.append(nid)  # ids grow: children are in id order (the store relies on it)
        else:
            self.roots[nid] = None
        self.stats["goals" if cls == "goal" else "commands" if cls == "command" else "monitors"] += 1
        node.note(f"created by {sender}" + (f" under {parent.label}" if parent else " (top level)"))
        if cls == "command":  # a command needs no planning: its planning interval is its creation
            now = time.time()
            self._fix(node, "start", "planning", now)
            self._fix(node, "end", "planning", now)
        return node

    def _index(self, node: Node) -> None:
        """Make ``node`` findable by key, label and time point."""
        nid = node.id
        self.keys[node.key] = nid
        self.labels.setdefault(node.label, set()).add(nid)
        for iv in INTERVALS:
            for which in ("start", "end"):
                self.point_owner[tp(node.key, which, iv)] = nid

    def _retract_all(self, node: Node) -> None:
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

    def _prev_sibling(self, parent: Node, node: Node) -> Node | None:
        for cid in reversed(parent.children):
            c = self.nodes[cid]
            if c.cls != "monitor" and c.state != NodeState.KILLED:
                return c
        return None

    def _constrain(self, node: Node, expr: str, structural: bool = False) -> str:
        if not structural:  # the sender's labels, resolved to keys from the node's place
            expr = self._scoped(expr, self.nodes.get(node.parent) if node.parent else None, node.label, node.key)
        cid = self.board.constrain(expr, writer=node.sender if not structural else "central")
        node.constraints.append(cid)
        node.mark()
        if not structural:  # structural ones are enforced by the tree walk itself
            node.user_constraints[cid] = expr
            self._index_constraint(cid, expr)
        return cid

    def _index_constraint(self, cid: str, expr: str) -> None:
        """Make the tree walk wait on the lower bounds of a sender's point constraint."""
        for row in parse_constraint(expr):
            if isinstance(row, Difference) and row.lo is not None and (row.lo >= 0 or row.a == ORIGIN):
                self.prec.setdefault(row.b, []).append((row.a, row.lo, cid))
                self.dependents.setdefault(row.a, set()).add(row.b)

    def _time_of(self, point: str) -> float | None:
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

    def _fix(self, node: Node, which: str, interval: str, t: float) -> bool:
        p = node.point(which, interval)
        if p in node.times:
            return True
        try:
            self.board.set(p, t, writer="central")
        except Inconsistent as e:
            node.times[p] = t
            self.fail(node, f"temporal constraint violated when {p} happened: {e} {[c.get('expr') or c.get('key') for c in e.conflict]}", kind="temporal",
                      data={"conflict": e.conflict})
            return False
        node.times[p] = t
        node.mark()
        self.touch(node, subtree_of_next=(which == "end" and interval == "achievement"))
        for q in self.dependents.get(p, ()):
            owner = self.point_owner.get(q)
            if owner is not None:
                self.dirty.add(owner)
        if which == "end" and interval == "planning":
            self.dirty.update(n.id for n in self._subtree(node) if not n.final)  # plan_first may release them
        return True

    # ------------------------------------------------------------------------------------------
    # when may a node move
    # ------------------------------------------------------------------------------------------
    def _blocked(self, node: Node, interval: str, now: float) -> str:
        """Why the start of ``interval`` of ``node`` may not happen now ('' if it may)."""
        p = node.point("start", interval)
        if p in node.times:
            return ""
        anc = node
        while anc is not None:
            if anc.suspended:
                return f"suspended (at {anc.label})"
            anc = self.nodes.get(anc.parent)
        parent = self.nodes.get(node.parent)
        if parent is not None and node.cls != "monitor":
            earlier = [self.nodes[c] for c in parent.children[:parent.children.index(node.id)]]
            earlier = [c for c in earlier if c.cls != "monitor" and c.state != NodeState.KILLED and not c.patched]
            if interval == "achievement" and not parent.flags.get("parallel"):
                for c in earlier:
                    if c.state != NodeState.ACHIEVED:
                        return f"sequential achievement: waits for {c.label} ({c.name}) to be achieved"
            if interval == "planning":
                if parent.flags.get("sequential_planning"):
                    for c in earlier:
                        if c.point("end", "planning") not in c.times:
                            return f"sequential planning: waits for {c.label} ({c.name}) to be planned"
                if node.flags.get("delay_planning"):
                    for c in earlier:
                        if c.state != NodeState.ACHIEVED:
                            return f"delay planning: waits for {c.label} ({c.name}) to be achieved"
        if interval == "achievement" and node.flags.get("plan_first") and \
                node.point("end", "planning") not in node.times:
            return "plan first: its subtree is not fully planned yet"
        for (q, delay, cid) in self.prec.get(p, ()):
            owner = self.point_owner.get(q)
            if owner is not None and self.nodes[owner].state == NodeState.KILLED:
                continue
            tq = self._time_of(q)
            if tq is None:
                return f"constraint {cid}: waits for {q}"
            if now < tq + delay:
                self.svc.call_later(tq + delay - now + 0.001, lambda nid=node.id: self._wake(nid))
                return f"constraint {cid}: waits until {q} + {delay:g} s"
        if parent is not None and interval == "achievement" and parent.point("start", interval) not in parent.times:
            why = self._blocked(parent, interval, now)
            if why:
                return f"{why} (through {parent.label})"
        if node.restored and not self.c.registry.handlers.get(node.name):
            return f"central restarted: waits for a module handling {node.name!r} to register again"
        return ""

    def advance(self) -> None:
        """Dispatch and finish whatever the constraints now allow, looking only at the
        nodes something happened near (the dirty set), until nothing moves."""
        if self._advancing:
            return
        self._advancing = True
        try:
            while self.dirty:
                batch = sorted(self.dirty)
                self.dirty.clear()
                now = time.time()
                for nid in batch:
                    node = self.nodes.get(nid)
                    if node is not None and not node.final:
                        self._progress(node, now)
        finally:
            self._advancing = False

    @_step
    def _wake(self, nid: int) -> None:
        self.dirty.add(nid)
        self.advance()

    def _progress(self, node: Node, now: float) -> None:
        if node.state == NodeState.PENDING and node.cls in TASK_CLASSES:
            interval = "planning" if node.cls == "goal" else "achievement"
            why = self._blocked(node, interval, now)
            node.waiting_on = why
            if not why:
                self._dispatch(node, now)
        elif node.state == NodeState.PLANNED:
            self._try_finish(node, now)

    def touch(self, node: Node, *, subtree_of_next: bool = False) -> None:
        """Something happened at ``node``: it, its parent and its next sibling may move now."""
        d = self.dirty
        d.add(node.id)
        parent = self.nodes.get(node.parent)
        if parent is None:
            return
        d.add(parent.id)
        kids = parent.children
        try:
            i = kids.index(node.id)
        except ValueError:
            return
        for cid in kids[i + 1:]:
            c = self.nodes[cid]
            if c.final or c.cls == "monitor":
                continue
            if subtree_of_next:
                d.update(n.id for n in self._subtree(c) if not n.final)
            else:
                d.add(cid)
            break

    def _dispatch(self, node: Node, now: float) -> None:
        if node.cls == "goal":
            if not (self._fix(node, "start", "planning", now) and self._fix(node, "start", "handling", now)):
                return
        else:
            anc: list[Node] = []
            p = self.nodes.get(node.parent)
            while p is not None and p.point("start", "achievement") not in p.times:
                anc.append(p)
                p = self.nodes.get(p.parent)
            for a in reversed(anc):
                if not self._fix(a, "start", "achievement", now):
                    return
            if not (self._fix(node, "start", "achievement", now) and self._fix(node, "start", "handling", now)):
                return
        transition(node, NodeState.ACTIVE, "dispatched")
        node.waiting_on = ""
        node.restored = False
        node.note(f"dispatched to {node.module}")
        self._send_to_handler(node)

    def _send_to_handler(self, node: Node) -> None:
        reg = self.c.registry
        mdef = reg.messages.get(node.name)
        hs = reg.handlers.get(node.name)
        if mdef is None or not hs:
            self.fail(node, f"no module handles {node.name!r} now", kind="no_handler")
            return
        node.module = hs[0]
        node.mark()
        timeout = node.timeout or DEFAULT_TASK_TIMEOUT
        header = Header(mdef.code, node.id, node.sender, node.name, node.id, int(min(timeout, 4e6) * 1000))
        att = pack_fixed(mdef.code, node.id, node.id, header.timeout_ms) + header_tail(
            node.sender.encode(), node.name.encode())
        t0 = time.perf_counter()
        nid, retries = node.id, node.retries

        def hook(outcome: str, body: bytes, error: str | None, data: Any) -> None:
            self.svc.submit(lambda: self.handler_done(nid, retries, outcome, body, error, data))

        job = Job(None, mdef, header, node.module, None, node.data, time.time(), t0,
                  t0 + timeout, att)
        job.hook = hook
        job.node = node.id
        node.job = job
        # Forwarded now, not after the batch commits (that would add the rest of the batch
        # and its commit, ~0.2 ms, to every dispatch): see "Durability" above for the window.
        self.c.dispatch(job)

    @_step
    def handler_done(self, nid: int, retries: int, outcome: str, body: bytes, error: str | None,
                     data: Any) -> list[Answer] | None:
        node = self.nodes.get(nid)
        if node is None or node.final or node.retries != retries or node.state != NodeState.ACTIVE:
            return None  # a stale answer (killed, retried or failed meanwhile)
        now = time.time()
        if outcome == "ok":
            node.handled = True
            node.note("handler returned")
            if not self._fix(node, "end", "handling", now):
                return None
            transition(node, NodeState.PLANNED, "its handler returned")
            self._try_finish(node, now)
        else:
            self.fail(node, error or outcome, kind=outcome, data=data)  # data: the handler's, as sent
        self.advance()
        return None

    def _children(self, node: Node) -> list[Node]:
        return [self.nodes[c] for c in node.children if c in self.nodes]

    def _try_finish(self, node: Node, now: float) -> bool:
        """Close the planning and achievement intervals of a handled node when its subtree allows."""
        if not node.handled or node.final or node.cls == "monitor":
            return False  # a monitor ends by _end_monitor only (its node ended, max fires, duration)
        moved = False
        kids = [c for c in self._children(node) if c.state != NodeState.KILLED and not c.patched]
        real = [c for c in kids if c.cls != "monitor"]
        if node.point("end", "planning") not in node.times:
            if all(c.point("end", "planning") in c.times for c in real):
                if not self._fix(node, "end", "planning", now):
                    return True
                moved = True
                parent = self.nodes.get(node.parent)
                if parent is not None:
                    self._try_finish(parent, now)
        busy_monitor_kids = any(not g.final for m in kids if m.cls == "monitor" for g in self._children(m))
        if all(c.state == NodeState.ACHIEVED for c in real) and not busy_monitor_kids:
            if node.point("start", "achievement") not in node.times:
                why = self._blocked(node, "achievement", now)
                node.waiting_on = why
                if why:
                    return moved
                p = self.nodes.get(node.parent)
                anc: list[Node] = []
                while p is not None and p.point("start", "achievement") not in p.times:
                    anc.append(p)
                    p = self.nodes.get(p.parent)
                for a in reversed(anc):
                    if not self._fix(a, "start", "achievement", now):
                        return True
                if not self._fix(node, "start", "achievement", now):
                    return True
            if not self._fix(node, "end", "achievement", now):
                return True
            self._finish(node, NodeState.ACHIEVED)
            return True
        return moved

    def _finish(self, node: Node, state: NodeState) -> None:
        transition(node, state)
        node.waiting_on = ""
        node.note(state)
        if state == NodeState.ACHIEVED:
            self._settle(node)
        self.touch(node, subtree_of_next=True)
        for m in self._children(node):
            if m.cls == "monitor" and not m.final:
                self._end_monitor(m, "its node ended")
        parent = self.nodes.get(node.parent)
        if parent is not None and parent.cls == "monitor":  # an action a monitor fired: its
            mon = parent
            parent = self.nodes.get(parent.parent)          # node may be waiting for it
            if parent is not None:
                self._try_finish(parent, time.time())
            elif mon.final and all(n.final for n in self._subtree(mon)):
                self._tree_done(mon)  # the last action of an ended top-level monitor
        elif parent is not None:
            self._try_finish(parent, time.time())
        else:
            self._tree_done(node)
        self._notify_waiters(node)

    def _settle(self, node: Node) -> None:
        """An achieved node's constraints that can no longer matter leave the temporal
        network now, not when its tree ends (a long-lived tree's network then holds its live
        part only): the structural ones (its points and its earlier sibling's have all
        happened), and the sender's whose time points have all happened."""
        keep: list[str] = []
        for cid in node.constraints:
            expr = node.user_constraints.get(cid)
            if expr is not None and any(self._time_of(f"{m.group(1)}({m.group(2)})") is None
                                        for m in _POINT_REF.finditer(expr)):
                keep.append(cid)
                continue
            try:
                self.board.retract(cid, writer="central")
            except BlackboardError:
                pass
            node.spent.append(cid)
        if len(keep) != len(node.constraints):
            node.constraints[:] = keep
            node.mark()

    def _notify_waiters(self, node: Node) -> None:
        for q in self.waiters.pop(node.id, []):
            self.svc.reply_later(q, node.to_json())

    def _tree_done(self, root: Node) -> None:
        """A top-level tree ended: drop its constraints from the board, so its time points
        leave the temporal network (their facts stay, in the board's history too, until the
        tree is pruned); it is now among the ended trees retention counts."""
        for n in self._subtree(root):
            self._retract_all(n)
            for iv in INTERVALS:
                for which in ("start", "end"):
                    p = n.point(which, iv)
                    self.prec.pop(p, None)
                    self.dependents.pop(p, None)
        if root.final and root.parent == 0:
            self.ended.pop(root.id, None)
            self.ended[root.id] = time.time()
            self._prune_due = True

    def _subtree(self, node: Node) -> list[Node]:
        out, stack = [], [node]
        while stack:
            n = stack.pop()
            out.append(n)
            stack.extend(self._children(n))
        return out

    # ------------------------------------------------------------------------------------------
    # failures
    # ------------------------------------------------------------------------------------------
    def fail(self, node: Node, reason: str, *, kind: str = "failure", data: Any = None,
             defer: bool = False) -> None:
        """Fail ``node`` and kill its subtree, then hand the failure to the failure handlers
        (``defer``: later, once the modules are back after a restart; see _defer_failure)."""
        if node.final:
            return
        self.stats["failures"] += 1
        if node.state == NodeState.ACTIVE:
            self._tell(node, "kill")  # its handler may still run (a reflex reported the failure)
        transition(node, NodeState.FAILED, reason)
        node.failure = {"reason": reason, "kind": kind, "data": data, "time": time.time()}
        node.note(f"failed: {reason}")
        for c in self._subtree(node)[1:]:
            if not c.final:
                self._kill_one(c, f"its ancestor {node.label} failed")
        if defer:
            self._defer_failure(node, node)
        else:
            self._handle_failure(node, node)

    def _failure_handler(self, name: str) -> str | None:
        hs = self.c.registry.handlers.get(FAILURE_PREFIX + name)
        return hs[0] if hs else None

    def _handle_failure(self, failed: Node, at: Node | None) -> None:
        """Look for a failure handler on ``at``, then its ancestors."""
        while at is not None:
            module = self._failure_handler(at.name)
            if module is not None:
                self._ask_failure_handler(failed, at, module)
                return
            at = self.nodes.get(at.parent)
        self._unhandled(failed)

    def _unhandled(self, failed: Node) -> None:
        if failed.failure is not None:
            failed.failure.pop("handling", None)
        failed.note("no failure handler took it: the failure reaches the top")
        n = failed
        while True:
            parent = self.nodes.get(n.parent)
            if parent is None:
                break
            if not parent.final:
                transition(parent, NodeState.FAILED, f"child {failed.label} failed")
                parent.failure = {"reason": f"child {failed.label} ({failed.name}) failed: "
                                            f"{failed.failure['reason'] if failed.failure else ''}",
                                  "kind": "child_failed", "data": None, "time": time.time()}
                parent.note(parent.failure["reason"])
                for c in self._subtree(parent)[1:]:
                    if not c.final:
                        self._kill_one(c, f"{parent.label} failed")
                self._notify_waiters(parent)
            n = parent
        self._notify_waiters(failed)
        root = n
        self._tree_done(root)
        self._notify_waiters(root)

    def _ask_failure_handler(self, failed: Node, at: Node, module: str) -> None:
        name = FAILURE_PREFIX + at.name
        mdef = self.c.registry.messages[name]
        doc = {"failed": failed.id, "failed_label": failed.label, "failed_name": failed.name,
               "reason": (failed.failure or {}).get("reason"), "kind": (failed.failure or {}).get("kind"),
               "data": (failed.failure or {}).get("data"), "context": at.id, "context_label": at.label,
               "context_name": at.name, "retries": failed.retries, "context_retries": at.retries}
        payload = mdef.format.encode(json.dumps(doc, default=str)) if mdef.format else b""
        header = Header(mdef.code, failed.id, "central", name, at.id, 30000)
        att = pack_fixed(mdef.code, failed.id, at.id, 30000) + header_tail(b"central", name.encode())
        t0 = time.perf_counter()
        if failed.failure is not None:  # under way: asked again if central restarts before the answer
            failed.failure["handling"] = {"context": at.label, "context_id": at.id, "module": module}
        failed.note(f"failure handed to {module} (handler for {at.name} at {at.label})")

        def hook(outcome: str, body: bytes, error: str | None, data: Any) -> None:
            self.svc.submit(lambda: self._failure_answer(failed.id, at.id, outcome, body, error, module))

        job = Job(None, mdef, header, module, None, payload, time.time(), t0, t0 + 30.0, att)
        job.hook = hook
        self.c.dispatch(job)

    @_step
    def _failure_answer(self, fid: int, at_id: int, outcome: str, body: bytes, error: str | None,
                        module: str = "central") -> None:
        failed, at = self.nodes[fid], self.nodes[at_id]
        action: dict[str, Any] = {"action": "bypass"}
        if outcome == "ok":
            mdef = self.c.registry.messages.get(FAILURE_PREFIX + at.name)
            try:
                text = mdef.reply_format.decode(body) if mdef and mdef.reply_format else "{}"
                action = json.loads(text) if text else {"action": "bypass"}
            except (TcaError, ValueError):
                action = {"action": "bypass"}
        else:
            failed.note(f"the failure handler itself failed ({error}); passing the failure up")
        if not isinstance(action, dict):
            action = {"action": "bypass"}
        act = action.get("action", "bypass")
        failed.note(f"failure handler chose {act}" + (f": {action.get('reason')}" if action.get("reason") else ""))
        if failed.failure is not None:
            failed.failure.pop("handling", None)
            failed.failure["handled_by"] = {"context": at.label, "action": act}
        try:
            if act == "retry":
                for expr in action.get("constraints") or ():  # the handler's bb_write and ownership
                    try:
                        self.c.authority.check_constraint(module, str(expr), self)
                    except Denied as e:
                        self.c.log_denied(f"{FAILURE_PREFIX}{at.name}", module, str(e))
                        raise
                self._retry(failed, action.get("data", None), action.get("constraints") or ())
            elif act == "replan":
                target = self.node(action["node"]) if action.get("node") is not None else at
                self._replan(target, f"replanned after {failed.label} failed")
            elif act == "patch":
                parent = self.nodes.get(failed.parent)
                failed.patched = True
                self.touch(failed, subtree_of_next=True)
                name = str(need(action, "name", "a failure handler's patch"))
                self.create(name, str(action.get("class", "goal")), at.sender, parent.id if parent else 0,
                            self._encode(name, action.get("data")), label=action.get("label"))
                if parent is not None:
                    self._try_finish(parent, time.time())
            elif act == "ignore":
                failed.patched = True
                self.touch(failed, subtree_of_next=True)
                parent = self.nodes.get(failed.parent)
                if parent is not None:
                    self._try_finish(parent, time.time())
            else:  # bypass: the failure passes to the parent of the context node
                self._handle_failure(failed, self.nodes.get(at.parent))
        except TcaError as e:
            failed.note(f"the failure handler's action {act!r} could not be done: {e}")
            self._handle_failure(failed, self.nodes.get(at.parent))
        if failed.parent == 0 and failed.final and failed.id not in self.ended:
            self._tree_done(failed)  # a top-level node's failure ignored or patched: its tree ended
        self.advance()

    def _encode(self, name: str, value: Any) -> bytes:
        mdef = self.c.registry.messages.get(name)
        if mdef is None:
            raise Refused(f"unknown message {name!r}")
        if mdef.format is None:
            return b""
        if isinstance(value, list) and "{" in mdef.format_text and ":" not in mdef.format_text:
            value = tuple(value)
        return mdef.format.encode(value)

    def _reset(self, node: Node, why: str) -> None:
        """Make a node pending again: its time points freed, its subtree killed."""
        for c in self._subtree(node)[1:]:
            if not c.final:
                self._kill_one(c, why)
            elif c.state == NodeState.FAILED:
                c.patched = True  # superseded: no longer holds its parent back
                c.mark()
        for p in list(node.times):
            try:
                self.board.delete(p, writer="central")
            except BlackboardError:
                pass
        node.times.clear()
        transition(node, NodeState.PENDING, why)
        node.handled = False
        node.failure = None
        node.retries += 1
        self.live.add(node.id)
        self.dirty.add(node.id)
        node.note(why)
        if node.cls == "command":
            now = time.time()
            self._fix(node, "start", "planning", now)
            self._fix(node, "end", "planning", now)

    def _retry(self, node: Node, data: Any, constraints: Any) -> None:
        if data is not None:
            node.data = self._encode(node.name, data)
        for expr in constraints:
            self._constrain(node, str(expr))
        self._reset(node, f"retry #{node.retries + 1}")

    def _replan(self, target: Node, why: str) -> None:
        self._reset(target, why)
        n = self.nodes.get(target.parent)
        while n is not None:  # ancestors that had failed because of it live again
            if n.state == NodeState.FAILED:
                transition(n, NodeState.PLANNED if n.handled else NodeState.PENDING, why)
                n.failure = None
                n.note(f"lives again: {why}")
                self.live.add(n.id)
                self.dirty.add(n.id)
            n = self.nodes.get(n.parent)

    # ------------------------------------------------------------------------------------------
    # tree control
    # ------------------------------------------------------------------------------------------
    def _tell(self, node: Node, op: str) -> None:
        if node.state == NodeState.ACTIVE:
            self._tell_module(node.module, op, node.id)

    def _tell_module(self, module: str, op: str, nid: int) -> None:
        if module == "central":
            return
        try:
            self.c.tell(module, {"op": op, "node": nid})
        except Exception as e:
            log.warning("could not tell %s to %s node %s: %s", module, op, nid, e)

    def _kill_one(self, node: Node, why: str) -> None:
        self._tell(node, "kill")
        cleanup = node.flags.get("cleanup") if isinstance(node.flags.get("cleanup"), dict) else None
        if cleanup:  # the clean-up message the sender attached to the node
            try:
                name = str(need(cleanup, "name", "a node's clean-up"))
                self._inform(name, self._encode(name, cleanup.get("data")), node)
                node.note(f"clean-up: sent {name}")
            except TcaError as e:
                node.note(f"clean-up {cleanup!r} failed: {e}")
        if node.cls == "monitor":
            self._end_monitor(node, why, state=NodeState.KILLED)
            return
        transition(node, NodeState.KILLED, why)
        node.waiting_on = ""
        node.note(f"killed: {why}")
        self.touch(node, subtree_of_next=True)
        self._retract_all(node)
        self._notify_waiters(node)

    def _owned(self, req: dict[str, Any], action: str, key: str = "node") -> Node:
        """The node a request names, if its module may ``action`` it (router/authority.py)."""
        node = self.node(need(req, key))
        self.c.authority.check_node(str(req.get("_module")), node, self.nodes, action)
        return node

    def op_suspend(self, req: dict[str, Any]) -> Any:
        node = self._owned(req, "suspend")
        for n in self._subtree(node):
            if not n.final:
                n.suspended = True
                n.note("suspended")
                job = n.job
                if job is not None and job.state == "queued":
                    job.held = True  # stays in its resource queue, not started
                self._tell(n, "suspend")
        return node.to_json()

    def op_resume(self, req: dict[str, Any]) -> Any:
        node = self._owned(req, "resume")
        resources: set[str] = set()
        for n in self._subtree(node):
            if n.suspended:
                n.suspended = False
                n.note("resumed")
                job = n.job
                if job is not None and job.held:
                    job.held = False
                    if job.resource is not None:
                        resources.add(job.resource.name)
                self._tell(n, "resume")
        for r in resources:
            self.c.repump(r)
        self.dirty.update(n.id for n in self._subtree(node))
        return node.to_json()

    def decision_context(self, nid: int) -> dict[str, Any]:
        """What a resource's decision handler is told of the node a queued job dispatches:
        its label and its tree's root ({} for an unknown node)."""
        n = self.nodes.get(nid)
        if n is None:
            return {}
        root = n
        while root.parent and root.parent in self.nodes:
            root = self.nodes[root.parent]
        return {"label": n.label, "root": root.id, "root_name": root.name, "root_label": root.label}

    @_step
    def note_decision(self, nid: int, reason: str) -> None:
        node = self.nodes.get(nid)
        if node is not None:
            node.decision = reason
            node.note(f"decision: {reason}")

    def op_kill(self, req: dict[str, Any]) -> Any:
        node = self._owned(req, "kill")
        for n in reversed(self._subtree(node)):
            if not n.final:
                self._kill_one(n, req.get("reason") or "killed on request")
        parent = self.nodes.get(node.parent)
        if parent is not None:
            self._try_finish(parent, time.time())
        else:
            self._tree_done(node)
        return node.to_json()

    def op_fail(self, req: dict[str, Any]) -> Any:
        """A module reports a failure of a node (a reflex acted alone, say)."""
        node = self._owned(req, "report a failure of")
        self.fail(node, str(req.get("reason") or "failure reported"), kind="reported", data=req.get("data"))
        return node.to_json()

    def op_constrain(self, req: dict[str, Any]) -> Any:
        """A point constraint between nodes added after they exist."""
        node = self._owned(req, "constrain")
        parent = self.nodes.get(node.parent) if node.parent else None
        self.c.authority.check_constraint(str(req.get("_module")),
                                          self._scoped(str(need(req, "expr")), parent, node.label, node.key), self)
        return {"id": self._constrain(node, str(need(req, "expr")))}

    def op_tree(self, req: dict[str, Any]) -> Any:
        if req.get("node") is not None:
            return [self.node(req["node"]).to_json(self.nodes, True)]
        roots = [self.nodes[r] for r in self.roots]
        if not req.get("all"):
            keep = [r for r in roots if not r.final or time.time() - max(r.times.values() or [r.created]) < 600]
            roots = keep
        return [r.to_json(self.nodes, True) for r in roots]

    def op_node(self, req: dict[str, Any]) -> Any:
        return self.node(need(req, "node")).to_json()

    def op_stats(self, req: dict[str, Any]) -> Any:
        counts = self.board.counts()
        return dict(self.stats, nodes=len(self.nodes), live=sum(1 for n in self.nodes.values() if not n.final),
                    trees=len(self.roots),
                    ended_trees=len(self.ended), pruned_trees=self.pruned["trees"],
                    pruned_nodes=self.pruned["nodes"], temporal_points=counts["temporal_points"],
                    facts=counts["facts"], retention=self.retention.to_json())

    def op_explain(self, req: dict[str, Any]) -> Any:
        try:
            node = self.node(need(req, "node"))
        except NoSuchNode:
            gone = self._tombstone(req["node"])
            if gone is None:
                raise
            return gone
        lines = [f"{node.label} ({node.cls} {node.name}, handled by {node.module}) is {node.shown_state}"]
        if node.state == NodeState.PENDING:
            interval = "planning" if node.cls == "goal" else "achievement"
            why = self._blocked(node, interval, time.time())
            job = node.job
            if why:
                lines.append(f"it waits: {why}")
            elif job is not None and job.state == "queued":
                res = job.resource
                pos = list(res.queue).index(job) + 1 if job in res.queue else 0
                lines.append(f"it waits in the queue of resource {res.name!r} (position {pos} of "
                             f"{len(res.queue)}, capacity {res.capacity}, in use {res.in_use}"
                             + (f", reserved by {res.reserved_by}" if getattr(res, 'reserved_by', None) else "") + ")")
            else:
                lines.append("its constraints allow it: it will be dispatched")
        elif node.state == NodeState.ACTIVE:
            job = node.job
            if job is not None and job.state == "queued":
                res = job.resource
                lines.append(f"it waits in the queue of resource {res.name!r} ({len(res.queue)} waiting, "
                             f"capacity {res.capacity}, in use {res.in_use}"
                             + (f", reserved by {res.reserved_by}" if getattr(res, 'reserved_by', None) else "") + ")")
            else:
                lines.append(f"its handler in {node.module} is running")
        elif node.state == NodeState.PLANNED:
            kids = [c for c in self._children(node) if not c.final]
            lines.append("its handler returned; it waits for its subtree: "
                         + ", ".join(f"{c.label} ({c.shown_state})" for c in kids) if kids else
                         f"its handler returned; {node.waiting_on or 'it is about to be achieved'}")
        if node.failure:
            f = node.failure
            lines.append(f"failure: {f.get('reason')}")
            if f.get("handled_by"):
                lines.append(f"handled by the failure handler at {f['handled_by']['context']}: "
                             f"{f['handled_by']['action']}")
        handling = (node.failure or {}).get("handling")
        if handling:
            lines.append(f"its failure handling is under way at {handling.get('context')}"
                         + (f": {handling['waits']}" if handling.get("waits") else
                            f" (asked {handling.get('module')})"))
        dec = node.decision
        if dec:
            lines.append(f"chosen by a decision: {dec}")
        return {"node": node.to_json(), "explanation": lines,
                "history": [{"time": t, "what": w} for t, w in node.history]}

    def op_wait(self, req: dict[str, Any], query: Any) -> list[Answer]:
        node = self.node(need(req, "node"))
        if node.final:
            return _ok(query, node.to_json())
        self.waiters.setdefault(node.id, []).append(query)
        return []

    # ------------------------------------------------------------------------------------------
    # monitors
    # ------------------------------------------------------------------------------------------
    def op_monitor(self, req: dict[str, Any]) -> Any:
        kind = req.get("kind", "point")
        if kind not in ("point", "interval", "demon", "expr"):
            raise Refused(f"unknown monitor kind {kind!r}: point, interval, demon or expr")
        action = table(req, "action", "monitor")
        if action.get("class", "goal") not in ("goal", "command", "inform"):
            raise Refused("a monitor's action is a goal, command or inform message")
        if action.get("name") not in self.c.registry.messages:
            raise Refused(f"monitor action {action.get('name')!r}: unknown message")
        cond = table(req, "condition", "monitor")
        hooks = {h: table(req, h, "monitor") or None for h in ("setup", "cancel")}
        for h, hook in hooks.items():
            if hook is not None:
                need(hook, "name", f"a monitor's {h}")
        spec = {"kind": kind, "condition": cond, "action": action, "fires": 0, "checks": 0,
                "setup": hooks["setup"], "cancel": hooks["cancel"],
                "period": number(req, "period", 1.0, "monitor"),
                "initial_wait": number(req, "initial_wait", 0.0, "monitor"),
                "max_fires": whole(req, "max_fires", "monitor"), "duration": optional_number(req, "duration", "monitor"),
                "started": time.time(), "last": None}
        if kind == "expr":
            expr = need(cond, "expr", "an expr monitor's condition")
            if not isinstance(expr, str):
                raise BadRequest(f"an expr monitor's condition: expr must be a string, got {expr!r}"[:300])
            rows = parse_constraint(expr)
            spec["keys"] = sorted({v for r in rows for v in (r.variables() if isinstance(r, Linear) else
                                                              ([r.key] if isinstance(r, Member) else []))})
        elif kind in ("point", "interval"):
            if cond.get("query") not in self.c.registry.messages:
                raise Refused(f"monitor condition {cond.get('query')!r}: unknown message")
        parent = self._owned(req, "add a monitor under", key="parent").id if req.get("parent") else 0
        node = self.create(str(req.get("name") or f"monitor.{kind}"), "monitor", req.get("_module", "?"),
                           parent, b"", label=req.get("label"), monitor=spec)
        transition(node, NodeState.ACTIVE, "a monitor watches at once")
        node.handled = True
        now = time.time()
        self._fix(node, "start", "planning", now)
        self._fix(node, "end", "planning", now)
        self._fix(node, "start", "achievement", now)
        if kind == "expr":
            for k in spec["keys"]:
                self.expr_watch.setdefault(k, set()).add(node.id)
            self._eval_expr(node)
        elif kind in ("point", "interval"):
            self.svc.call_later(spec["initial_wait"], lambda: self._poll(node.id))
        elif kind == "demon":
            self._demon_hook(node, "setup")
        if spec.get("duration") is not None:  # end it on time even if nothing else happens
            nid = node.id
            self.svc.call_later(float(spec["duration"]) + 0.001, lambda: self._expire_monitor(nid))
        return node.to_json()

    @_step
    def _expire_monitor(self, nid: int) -> None:
        node = self.nodes.get(nid)
        if node is not None and not node.final:
            self._monitor_live(node)
            self.advance()

    def op_fire(self, req: dict[str, Any]) -> Any:
        """A demon monitor's condition module says the condition holds."""
        node = self._owned(req, "fire", key="monitor")
        if node.cls != "monitor" or node.final:
            raise Refused(f"node {node.label} is not a live monitor")
        self._fire(node, req.get("data"))
        return node.to_json()

    def _monitor_live(self, node: Node) -> bool:
        if node.final:
            return False
        spec = node.monitor or {}
        if spec.get("duration") is not None and time.time() - spec["started"] > float(spec["duration"]):
            self._end_monitor(node, "its duration is over")
            return False
        if spec.get("max_fires") is not None and spec["fires"] >= int(spec["max_fires"]):
            self._end_monitor(node, "it fired as often as allowed")
            return False
        return True

    @_step
    def _poll(self, nid: int) -> None:
        node = self.nodes.get(nid)
        if node is None or not self._monitor_live(node):
            return
        spec = node.monitor
        if node.suspended:
            self.svc.call_later(spec["period"], lambda: self._poll(nid))
            return
        cond = spec["condition"]
        name = cond["query"]
        mdef = self.c.registry.messages.get(name)
        hs = self.c.registry.handlers.get(name)
        if mdef is None or not hs:
            node.waiting_on = f"condition {name!r} has no handler now"
            self.svc.call_later(spec["period"], lambda: self._poll(nid))
            return
        payload = self._encode(name, cond.get("data"))
        header = Header(mdef.code, nid, "central", name, nid, 10000)
        att = pack_fixed(mdef.code, nid, nid, 10000) + header_tail(b"central", name.encode())
        t0 = time.perf_counter()

        def hook(outcome: str, body: bytes, error: str | None, data: Any) -> None:
            self.svc.submit(lambda: self._polled(nid, outcome, body, error))

        job = Job(None, mdef, header, hs[0], None, payload, time.time(), t0, t0 + 10.0, att)
        job.hook = hook
        self.c.dispatch(job)

    @_step
    def _polled(self, nid: int, outcome: str, body: bytes, error: str | None) -> None:
        node = self.nodes.get(nid)
        if node is None or node.final:
            return
        spec = node.monitor
        spec["checks"] += 1
        node.mark()
        holds = False
        if outcome == "ok":
            mdef = self.c.registry.messages.get(spec["condition"]["query"])
            try:
                value = mdef.reply_format.decode(body) if mdef and mdef.reply_format else True
                holds = bool(value)
                spec["last"] = value
            except TcaError:
                holds = False
        else:
            node.note(f"condition check failed: {error}")
        if holds:
            self._fire(node, spec.get("last"))
        if spec["kind"] == "point":
            self._end_monitor(node, "a point monitor checks once")
        elif self._monitor_live(node):
            self.svc.call_later(spec["period"], lambda: self._poll(nid))
        self.advance()

    @_step
    def on_changes(self, events: list[dict[str, Any]]) -> None:
        """Blackboard changes: evaluate the expression monitors on the keys involved."""
        if not self.expr_watch:
            return
        hit: set[int] = set()
        for ev in events:
            k = ev.get("key")
            if k in self.expr_watch:
                hit |= self.expr_watch[k]
        for nid in sorted(hit):
            node = self.nodes.get(nid)
            if node is not None:
                self._eval_expr(node)
        if hit:
            self.advance()

    def _eval_expr(self, node: Node) -> None:
        if not self._monitor_live(node) or node.suspended:
            return
        spec = node.monitor
        values: dict[str, Any] = {}
        for k in spec["keys"]:
            try:
                values[k] = self.board.get(k).value
            except BlackboardError:
                return  # a key without a value: the condition cannot hold yet
        rows = parse_constraint(spec["condition"]["expr"])
        holds = True
        for r in rows:
            if isinstance(r, Linear):
                if not all(isinstance(values[v], (int, float)) and not isinstance(values[v], bool)
                           for v in r.variables()) or not r.satisfied(values):
                    holds = False
            elif isinstance(r, Member):
                holds &= str(values.get(r.key)) in r.values
        spec["checks"] += 1
        node.mark()
        was = spec.get("holding", False)
        spec["holding"] = holds
        if holds and not was:  # fires when the condition becomes true
            self._fire(node, values)

    def _fire(self, node: Node, value: Any) -> None:
        spec = node.monitor
        spec["fires"] += 1
        act = spec["action"]
        node.note(f"condition holds ({value!r}): fires {act.get('class', 'goal')} {act['name']}")
        data = self._encode(act["name"], act.get("data"))
        if act.get("class", "goal") == "inform":
            self._inform(act["name"], data, node)
        else:
            try:
                self.create(act["name"], act.get("class", "goal"), node.sender, node.id, data)
            except TcaError as e:
                node.note(f"could not fire: {e}")
        self._monitor_live(node)

    def _inform(self, name: str, data: bytes, node: Node) -> bool:
        """Send inform ``name`` on behalf of ``node`` (monitor actions, demon hooks, clean-ups)."""
        mdef = self.c.registry.messages.get(name)
        hs = self.c.registry.handlers.get(name)
        if mdef is None or not hs:
            node.note(f"could not send {name!r}: no module handles it now")
            return False
        header = Header(mdef.code, node.id, node.sender, name, node.id, 10000)
        att = pack_fixed(mdef.code, node.id, node.id, 10000) + header_tail(node.sender.encode(), name.encode())
        t0 = time.perf_counter()
        self.c.dispatch(Job(None, mdef, header, hs[0], None, data, time.time(), t0, t0 + 10.0, att))
        return True

    def _demon_hook(self, node: Node, which: str) -> None:
        """Tell a demon monitor's condition module to set up or cancel its watch. The hook
        message (format string) gets JSON {"monitor": id, "label", "data"}."""
        hook = (node.monitor or {}).get(which)
        if not hook:
            return
        doc = json.dumps({"monitor": node.id, "label": node.label, "data": hook.get("data")}, default=str)
        name = hook["name"]
        mdef = self.c.registry.messages.get(name)
        if mdef is not None and mdef.format is not None:
            self._inform(name, mdef.format.encode(doc), node)
            node.note(f"demon {which}: sent {name}")

    def _end_monitor(self, node: Node, why: str, state: NodeState = NodeState.ACHIEVED) -> None:
        if node.final:
            return
        if (node.monitor or {}).get("kind") == "demon":
            self._demon_hook(node, "cancel")
        for k in (node.monitor or {}).get("keys", []):
            self.expr_watch.get(k, set()).discard(node.id)
        for c in self._children(node):
            if not c.final and state == NodeState.KILLED:
                self._kill_one(c, why)
        now = time.time()
        try:
            self.board.set(node.point("end", "achievement"), now, writer="central")
            node.times[node.point("end", "achievement")] = now
        except BlackboardError:
            pass
        transition(node, state, why)
        node.note(f"monitor ended: {why}")
        parent = self.nodes.get(node.parent)
        if parent is not None and state != NodeState.KILLED:
            self._try_finish(parent, now)
        if node.parent == 0 and all(n.final for n in self._subtree(node)):
            self._tree_done(node)  # a top-level monitor is a tree of its own
        self._notify_waiters(node)


    # ------------------------------------------------------------------------------------------
    # retention: pruning ended trees (see Retention)
    # ------------------------------------------------------------------------------------------
    def _auto_prune(self) -> None:
        """At the end of a step: prune the ended trees beyond the configured count and age,
        and keep a timer for the age limit while ended trees are kept."""
        self._prune_due = False
        r = self.retention
        self._prune(self._due(r.keep_trees, r.max_age or None, time.time()))
        if r.max_age and self.ended and not self._age_timer:
            self._age_timer = True
            self.svc.call_later(min(60.0, max(0.25, r.max_age / 4)), self._age_tick)

    _age_timer = False

    @_step
    def _age_tick(self) -> None:
        self._age_timer = False
        self._prune_due = True  # the decorator prunes, and sets the timer again

    def _due(self, keep: int | None, older_than: float | None, now: float) -> list[int]:
        """Ended roots to prune: beyond the newest ``keep`` ended ones, or ended more than
        ``older_than`` seconds ago (oldest first)."""
        out: list[int] = []
        excess = len(self.ended) - keep if keep is not None else 0
        for rid, t in self.ended.items():
            if excess > 0:
                excess -= 1
            elif older_than is None or now - t <= older_than:
                break
            out.append(rid)
        return out

    def _prunable(self, root: Node) -> str:
        """Why the tree of ``root`` may not be pruned now ('' if it may)."""
        for n in self._subtree(root):
            if not n.final:
                return f"{n.label} ({n.name}) is {n.shown_state}"
            if (n.failure or {}).get("handling") or n.id in self._deferred:
                return f"the failure of {n.label} ({n.name}) is being handled"
            if n.id in self.waiters:
                return f"someone waits on {n.label}"
        return ""

    def _prune(self, roots: list[int]) -> tuple[int, int]:
        """Forget the trees of ``roots``: from memory, the task tables (a tombstone each
        node) and the blackboard (their time points' facts and history, and the log of
        their constraints). Returns (trees, nodes) pruned; a tree that cannot go yet
        (it lives again, or a failure in it is being handled) is skipped."""
        gone: list[Node] = []
        root_of: dict[int, int] = {}
        ended: dict[int, float] = {}
        points: list[str] = []
        cids: list[str] = []
        trees = 0
        for rid in roots:
            root = self.nodes.get(rid)
            if root is None:
                self.ended.pop(rid, None)
                continue
            why = self._prunable(root)
            if why:
                if not root.final:
                    self.ended.pop(rid, None)  # it lives again; counted when it ends again
                continue
            trees += 1
            ended[rid] = self.ended.pop(rid, time.time())
            sub = self._subtree(root)
            for n in sub:
                self._retract_all(n)
                root_of[n.id] = rid
                nid = n.id
                for iv in INTERVALS:
                    for which in ("start", "end"):
                        p = n.point(which, iv)
                        if self.point_owner.get(p) == nid:
                            del self.point_owner[p]
                            points.append(p)
                        self.prec.pop(p, None)
                        self.dependents.pop(p, None)
                cids.extend(n.spent)
                if self.keys.get(n.key) == nid:
                    del self.keys[n.key]
                ids = self.labels.get(n.label)
                if ids is not None:
                    ids.discard(nid)
                    if not ids:
                        del self.labels[n.label]
                for k in (n.monitor or {}).get("keys", []):
                    w = self.expr_watch.get(k)
                    if w is not None:
                        w.discard(nid)
                        if not w:
                            del self.expr_watch[k]
                del self.nodes[nid]
                self.live.discard(nid)
                self.dirty.discard(nid)
                self.changed.discard(nid)
                self._awaiting.discard(nid)
                self._demon_setups.discard(nid)
                n.changes = None
                gone.append(n)
            self.roots.pop(rid, None)
        if not gone:
            return 0, 0
        now = time.time()
        if self.store is not None:
            self.store.prune(gone, root_of, ended, now)
        self.board.purge(points, cids)
        self.pruned["trees"] += trees
        self.pruned["nodes"] += len(gone)
        log.debug("central: pruned %d ended task tree(s), %d node(s)", trees, len(gone))
        return trees, len(gone)

    def op_prune(self, req: dict[str, Any]) -> Any:
        """Prune ended trees now: ``node`` (its tree), or those ended more than
        ``older_than`` seconds ago and/or beyond the newest ``keep`` ended ones, or (with
        neither) as the retention says; ``dry_run`` only lists them."""
        who = str(req.get("_module"))
        keep, older = req.get("keep"), req.get("older_than")
        for name, v in (("keep", keep), ("older_than", older)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0):
                raise Refused(f"prune: {name} must be a number >= 0, got {v!r}")
        if req.get("node") is not None:
            node = self.node(req["node"])
            root = node
            while root.parent and root.parent in self.nodes:
                root = self.nodes[root.parent]
            self.c.authority.check_node(who, root, self.nodes, "prune")
            why = self._prunable(root) if root.final else f"its tree's root {root.label} is {root.shown_state}"
            if why:
                raise Refused(f"cannot prune the tree of {node.label} (root {root.label}): {why}")
            if root.id not in self.ended:
                self.ended[root.id] = time.time()
            due = [root.id]
        else:
            auth = self.c.authority
            if auth.enforced and not auth.is_operator(who):
                raise Denied(f"module {who!r} may not prune task trees: only operators may", module=who)
            if keep is None and older is None:
                keep, older = self.retention.keep_trees, self.retention.max_age or None
            due = self._due(int(keep) if keep is not None else None,
                            float(older) if older is not None else None, time.time())
        if req.get("dry_run"):
            due = [rid for rid in due if rid in self.nodes and not self._prunable(self.nodes[rid])]
            return {"dry_run": True, "trees": len(due), "nodes": sum(len(self._subtree(self.nodes[r])) for r in due),
                    "roots": [{"id": r, "label": self.nodes[r].label, "name": self.nodes[r].name,
                               "state": self.nodes[r].state, "ended": self.ended.get(r)} for r in due[:100]],
                    "ended_trees": len(self.ended), "retention": self.retention.to_json()}
        docs = [{"id": r, "label": self.nodes[r].label, "name": self.nodes[r].name, "state": self.nodes[r].state,
                 "ended": self.ended.get(r)} for r in due[:100] if r in self.nodes]
        trees, nodes = self._prune(due)
        return {"dry_run": False, "trees": trees, "nodes": nodes, "roots": docs[:trees],
                "ended_trees": len(self.ended), "retention": self.retention.to_json()}

    def _gone(self, ref: Any) -> str:
        """For a 'no task node' error: when it was pruned, if it was ('' otherwise)."""
        doc = self._tombstone(ref)
        return f": {doc['explanation'][0]}" if doc is not None else ""

    def _tombstone(self, ref: Any) -> dict[str, Any] | None:
        """An explain answer for a pruned node (its tombstone), or None if none is known."""
        if self.store is None:
            return None
        try:
            t = self.store.tombstone(ref)
            meta = self.store.meta() if t is None else {}
        except sqlite3.Error:
            return None
        if t is None:
            top = int(meta.get("pruned_max_id") or 0)
            if not (isinstance(ref, int) or (isinstance(ref, str) and ref.isdigit())) or not 0 < int(ref) <= top:
                return None
            line = (f"node {int(ref)} is no longer kept: ended trees were pruned, nodes up to id {top} among them "
                    f"(the last at {_utc(meta.get('pruned_last'))}); tombstones are kept for the newest pruned nodes only")
            return {"node": {"id": int(ref), "state": "pruned", "created": meta.get("pruned_last"), "children": []},
                    "explanation": [line], "history": [], "pruned": {"time": meta.get("pruned_last")}}
        line = (f"{t['label']} ({t['cls']} {t['name']}) was {t['state']}; its tree (root {t['root']}) ended at "
                f"{_utc(t['ended'])} and was pruned at {_utc(t['pruned'])}, as the retention says: "
                f"{self.retention.describe()}")
        return {"node": {"id": t["id"], "label": t["label"], "key": t["key"], "name": t["name"], "class": t["cls"],
                         "state": t["state"], "root": t["root"], "created": t["ended"], "children": []},
                "explanation": [line], "history": [],
                "pruned": {"time": t["pruned"], "ended": t["ended"], "root": t["root"]}}

    # ------------------------------------------------------------------------------------------
    # durability: writing the trees, restoring them after a restart (see the module docstring)
    # ------------------------------------------------------------------------------------------
    def _save(self) -> None:
        """Write the nodes that changed in this step (inside the batch's transaction)."""
        changed = self.changed
        if not changed or self.store is None:
            return
        nodes = [self.nodes[i] for i in sorted(changed) if i in self.nodes]
        try:
            self.store.save(nodes)
        except sqlite3.Error as e:  # kept in the set: written with the next step
            log.error("central: could not write %d task node(s) to %s: %s", len(nodes), self.c.db_path, e)
            return
        changed.clear()

    @_step
    def _restore_step(self) -> None:
        """The first step on the control thread (the decorator restores)."""

    def _restore(self) -> None:
        self._restored = True
        try:
            # The blackboard's own connection (Blackboard has no public accessor for it), so
            # the rows are written in, and commit with, the batch's transaction.
            self.store = TaskStore(self.board.connection)
            nodes = self.store.load()
            pruned = int(self.store.meta().get("pruned_max_id") or 0)
            first_id = max([n.id for n in nodes] + [self.store.largest_point_id(), pruned]) + 1
        except (sqlite3.Error, ValueError, TypeError, AttributeError) as e:
            self.store = None
            log.error("central: cannot restore the task trees from %s, and will not save them: %s",
                      self.c.db_path, e)
            return
        self._ids = itertools.count(first_id)  # never an id the file has seen
        if not nodes:
            return
        try:
            self._rebuild(nodes)
            self._resume_restored()
        except Exception:  # a bug, or rows this code cannot read: go on with what was restored
            log.exception("central: restoring the task trees from %s failed part way", self.c.db_path)

    def _rebuild(self, nodes: list[Node]) -> None:
        """The in-memory indexes of restored nodes (id order: parents before children)."""
        for n in nodes:
            n.changes = self.changed
            self.nodes[n.id] = n
            self._index(n)
            if n.parent not in self.nodes:
                self.roots[n.id] = None
            self.stats["goals" if n.cls == "goal" else "commands" if n.cls == "command" else "monitors"] += 1
            if n.failure is not None:
                self.stats["failures"] += 1
            if not n.final:
                self.live.add(n.id)
                self.dirty.add(n.id)
            for cid, expr in n.user_constraints.items():
                if cid in n.constraints:  # still in force (the board has it)
                    self._index_constraint(cid, expr)
        ended = []
        for rid in self.roots:  # ended trees, for retention: in the order they ended
            r = self.nodes[rid]
            if r.final:
                ended.append((r.history[-1][0] if r.history else max(r.times.values() or [r.created]), rid))
        for t, rid in sorted(ended):
            self.ended[rid] = t
        self._prune_due = bool(ended)

    def _resume_restored(self) -> None:
        """Apply the restart semantics to every restored node, then let the trees move."""
        counts = {"pending": 0, "in flight": 0, "monitors": 0, "failures": 0}
        for nid in sorted(self.nodes):
            n = self.nodes[nid]
            if n.final:  # possibly just now, as part of an ancestor's failure
                handling = (n.failure or {}).get("handling")
                if n.state == NodeState.FAILED and handling:
                    counts["failures"] += 1
                    self._defer_failure(n, self.nodes.get(handling.get("context_id", n.id)) or n)
            elif n.cls == "monitor":
                counts["monitors"] += 1
                self._rearm_monitor(n)
            elif n.state == NodeState.ACTIVE:
                counts["in flight"] += 1
                self.fail(n, f"{n.cls} {n.name!r} (node {n.label}) to module {n.module!r}: central restarted "
                             "while it was in flight (dispatched, its handler queued or running); whether "
                             "the handler finished is unknown", kind=RESTART_KIND, defer=True)
            elif n.state == NodeState.PENDING:
                counts["pending"] += 1
                n.restored = True
                self._awaiting.add(n.id)
                n.note("central restarted: restored in its place; it waits for its turn and for a module "
                       f"handling {n.name!r}")
            else:
                n.note("central restarted: restored")
        log.info("central: restored %d task node(s) from %s: %s; new node ids go on after %d",
                 len(self.nodes), self.c.db_path, ", ".join(f"{v} {k}" for k, v in counts.items()), max(self.nodes))
        self._watch()
        self.advance()

    def _rearm_monitor(self, node: Node) -> None:
        spec = node.monitor or {}
        kind, nid, now = spec.get("kind"), node.id, time.time()
        if kind == "expr":  # the board did not change while central was down: the next change tells
            for k in spec.get("keys", []):
                self.expr_watch.setdefault(k, set()).add(nid)
        elif kind in ("point", "interval"):
            delay = float(spec.get("period", 1.0)) if spec.get("checks") else \
                max(0.0, float(spec.get("started", now)) + float(spec.get("initial_wait", 0.0)) - now)
            self.svc.call_later(delay, lambda: self._poll(nid))
        elif kind == "demon" and spec.get("setup"):
            self._demon_setups.add(nid)  # sent again once a module handles it
        if spec.get("duration") is not None:
            left = float(spec.get("started", now)) + float(spec["duration"]) - now
            self.svc.call_later(max(0.0, left) + 0.001, lambda: self._expire_monitor(nid))
        node.note(f"central restarted: the {kind} monitor is re-armed")

    def _task_chain(self, node: Node) -> list[Node]:
        """``node`` and its goal and command ancestors (the nodes whose modules a failure needs)."""
        out: list[Node] = []
        n: Node | None = node
        while n is not None:
            if n.cls in TASK_CLASSES:
                out.append(n)
            n = self.nodes.get(n.parent)
        return out

    def _defer_failure(self, failed: Node, at: Node) -> None:
        """Hand a restored failure to the failure handlers once their modules are back."""
        names = sorted({n.name for n in self._task_chain(failed)})
        self._deferred[failed.id] = {"at": at.id, "since": time.monotonic(), "ready": None}
        if failed.failure is not None:
            failed.failure["handling"] = {
                "context": at.label, "context_id": at.id,
                "waits": f"central restarted: it starts once modules handling {', '.join(map(repr, names))} "
                         f"are registered again, or after {self.restore_grace:g} s"}
        failed.note(f"failure handling deferred until the modules handling {', '.join(names)} are back "
                    f"(at most {self.restore_grace:g} s)")
        self._watch()

    def _watch(self) -> None:
        """Look at the registry again soon, while restored nodes wait for their modules."""
        if not self._watching and (self._awaiting or self._deferred or self._demon_setups):
            self._watching = True
            self.svc.call_later(RESTORE_WATCH_PERIOD, self._watch_step)

    @_step
    def _watch_step(self) -> None:
        self._watching = False
        handlers = self.c.handled_messages()
        self._wake_awaiting(handlers)
        self._resend_demon_setups(handlers)
        self._start_deferred_failures(handlers, time.monotonic())
        self.advance()
        self._watch()

    def _wake_awaiting(self, handlers: set[str]) -> None:
        for nid in sorted(self._awaiting):
            node = self.nodes.get(nid)
            if node is None or node.final or not node.restored:
                self._awaiting.discard(nid)
            elif node.name in handlers:
                self._awaiting.discard(nid)
                node.restored = False  # an ordinary pending node from now on
                node.note(f"a module handles {node.name!r} again")
                self.dirty.add(nid)

    def _resend_demon_setups(self, handlers: set[str]) -> None:
        for nid in sorted(self._demon_setups):
            node = self.nodes.get(nid)
            if node is None or node.final:
                self._demon_setups.discard(nid)
            elif ((node.monitor or {}).get("setup") or {}).get("name") in handlers:
                self._demon_setups.discard(nid)
                self._demon_hook(node, "setup")

    def _start_deferred_failures(self, handlers: set[str], now: float) -> None:
        for fid in sorted(self._deferred):
            entry = self._deferred[fid]
            failed, at = self.nodes[fid], self.nodes.get(entry["at"])
            chain = self._task_chain(failed)
            if failed.state != NodeState.FAILED or at is None or any(a.final for a in chain[1:]):
                del self._deferred[fid]  # retried, replanned or ended meanwhile
                if failed.failure is not None:
                    failed.failure.pop("handling", None)
                failed.note("restored failure: no longer handled (its tree moved on meanwhile)")
                continue
            if entry["ready"] is None and all(n.name in handlers for n in chain):
                entry["ready"] = now
            settled = entry["ready"] is not None and now - entry["ready"] >= RESTORE_SETTLE
            if not settled and now - entry["since"] < self.restore_grace:
                continue
            del self._deferred[fid]
            if failed.failure is not None:
                failed.failure.pop("handling", None)
            failed.note("its modules are registered again: failure handling starts" if settled else
                        f"failure handling starts: {self.restore_grace:g} s passed without all its modules")
            if (failed.failure or {}).get("kind") == RESTART_KIND:  # a module that reconnected may still
                self._tell_module(failed.module, "kill", failed.id)  # run the old handler: stop it first
            self._handle_failure(failed, at)
