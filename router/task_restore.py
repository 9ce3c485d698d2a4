"""Durability: writing the changed nodes at the end of each step, and restoring the trees when
central starts on a file that holds them (the restart semantics are in router/tasks.py's
docstring).
"""
from __future__ import annotations

import itertools
import sqlite3
import time

from tca import settings

from .nodes import Node, NodeState
from .task_store import TaskStore
from .task_tree import (TASK_CLASSES, TaskTree, log, step)

__all__ = ["Restoring", "restore_grace", "RESTART_KIND", "RESTORE_SETTLE", "RESTORE_WATCH_PERIOD"]

RESTART_KIND = "central_restarted"       # the failure kind of nodes in flight when central stopped
RESTORE_SETTLE = 0.5                     # seconds after the modules are back before failure handling
RESTORE_WATCH_PERIOD = 0.1               # seconds between looks at the registry after a restore


def restore_grace() -> float:
    """Seconds the failure handling of restored in-flight nodes waits at most for their
    modules to register again ($TCA_RESTORE_GRACE, default 10)."""
    return settings.seconds("TCA_RESTORE_GRACE", 10.0)


class Restoring(TaskTree):
    """Saves the trees every step and restores them after a restart."""

    _watching = False  # a look at the registry is due (restored nodes wait for their modules)
    restore_grace: float = 10.0  # set by TaskLayer: restore_grace()

    def save(self) -> None:
        """Write the nodes that changed in this step (inside the batch's transaction)."""
        changed = self.changed
        if not changed or self.store is None:
            return
        nodes = [self.nodes[i] for i in sorted(changed) if i in self.nodes]
        try:
            self.store.save(nodes)
        except sqlite3.Error as e:  # kept in the set: written with the next step
            log.error("central: could not write %d task node(s) to %s: %s", len(nodes), self.dispatcher.db_path, e)
            return
        changed.clear()

    @step
    def restore_step(self) -> None:
        """The first step on the control thread (the decorator restores)."""

    def restore_trees(self) -> None:
        self.trees_restored = True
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
                      self.dispatcher.db_path, e)
            return
        self.ids = itertools.count(first_id)  # never an id the file has seen
        if not nodes:
            return
        try:
            self._rebuild(nodes)
            self._resume_restored()
        except Exception:  # a bug, or rows this code cannot read: go on with what was restored
            log.exception("central: restoring the task trees from %s failed part way", self.dispatcher.db_path)

    def _rebuild(self, nodes: list[Node]) -> None:
        """The in-memory indexes of restored nodes (id order: parents before children)."""
        for n in nodes:
            n.changes = self.changed
            self.nodes[n.id] = n
            self.index(n)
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
                    self.index_constraint(cid, expr)
        ended = []
        for rid in self.roots:  # ended trees, for retention: in the order they ended
            r = self.nodes[rid]
            if r.final:
                ended.append((r.history[-1][0] if r.history else max(r.times.values() or [r.created]), rid))
        for t, rid in sorted(ended):
            self.ended[rid] = t
        self.prune_due = bool(ended)

    def _resume_restored(self) -> None:
        """Apply the restart semantics to every restored node, then let the trees move."""
        counts = {"pending": 0, "in flight": 0, "monitors": 0, "failures": 0}
        for nid in sorted(self.nodes):
            n = self.nodes[nid]
            if n.final:  # possibly just now, as part of an ancestor's failure
                handling = (n.failure or {}).get("handling")
                if n.state == NodeState.FAILED and handling:
                    counts["failures"] += 1
                    self.defer_failure(n, self.nodes.get(handling.get("context_id", n.id)) or n)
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
                self.awaiting.add(n.id)
                n.note("central restarted: restored in its place; it waits for its turn and for a module "
                       f"handling {n.name!r}")
            else:
                n.note("central restarted: restored")
        log.info("central: restored %d task node(s) from %s: %s; new node ids go on after %d",
                 len(self.nodes), self.dispatcher.db_path, ", ".join(f"{v} {k}" for k, v in counts.items()), max(self.nodes))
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
            self.control.call_later(delay, lambda: self.poll(nid))
        elif kind == "demon" and spec.get("setup"):
            self.demon_setups.add(nid)  # sent again once a module handles it
        if spec.get("duration") is not None:
            left = float(spec.get("started", now)) + float(spec["duration"]) - now
            self.control.call_later(max(0.0, left) + 0.001, lambda: self.expire_monitor(nid))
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

    def defer_failure(self, failed: Node, at: Node) -> None:
        """Hand a restored failure to the failure handlers once their modules are back."""
        names = sorted({n.name for n in self._task_chain(failed)})
        self.deferred[failed.id] = {"at": at.id, "since": time.monotonic(), "ready": None}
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
        if not self._watching and (self.awaiting or self.deferred or self.demon_setups):
            self._watching = True
            self.control.call_later(RESTORE_WATCH_PERIOD, self._watch_step)

    @step
    def _watch_step(self) -> None:
        self._watching = False
        handlers = self.dispatcher.handled_messages()
        self._wake_awaiting(handlers)
        self._resend_demon_setups(handlers)
        self._start_deferred_failures(handlers, time.monotonic())
        self.advance()
        self._watch()

    def _wake_awaiting(self, handlers: set[str]) -> None:
        for nid in sorted(self.awaiting):
            node = self.nodes.get(nid)
            if node is None or node.final or not node.restored:
                self.awaiting.discard(nid)
            elif node.name in handlers:
                self.awaiting.discard(nid)
                node.restored = False  # an ordinary pending node from now on
                node.note(f"a module handles {node.name!r} again")
                self.dirty.add(nid)

    def _resend_demon_setups(self, handlers: set[str]) -> None:
        for nid in sorted(self.demon_setups):
            node = self.nodes.get(nid)
            if node is None or node.final:
                self.demon_setups.discard(nid)
            elif ((node.monitor or {}).get("setup") or {}).get("name") in handlers:
                self.demon_setups.discard(nid)
                self.demon_hook(node, "setup")

    def _start_deferred_failures(self, handlers: set[str], now: float) -> None:
        for fid in sorted(self.deferred):
            entry = self.deferred[fid]
            failed, at = self.nodes[fid], self.nodes.get(entry["at"])
            chain = self._task_chain(failed)
            if failed.state != NodeState.FAILED or at is None or any(a.final for a in chain[1:]):
                del self.deferred[fid]  # retried, replanned or ended meanwhile
                if failed.failure is not None:
                    failed.failure.pop("handling", None)
                failed.note("restored failure: no longer handled (its tree moved on meanwhile)")
                continue
            if entry["ready"] is None and all(n.name in handlers for n in chain):
                entry["ready"] = now
            settled = entry["ready"] is not None and now - entry["ready"] >= RESTORE_SETTLE
            if not settled and now - entry["since"] < self.restore_grace:
                continue
            del self.deferred[fid]
            if failed.failure is not None:
                failed.failure.pop("handling", None)
            failed.note("its modules are registered again: failure handling starts" if settled else
                        f"failure handling starts: {self.restore_grace:g} s passed without all its modules")
            if (failed.failure or {}).get("kind") == RESTART_KIND:  # a module that reconnected may still
                self.tell_module(failed.module, "kill", failed.id)  # run the old handler: stop it first
            self.handle_failure(failed, at)
