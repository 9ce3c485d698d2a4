"""Scheduling: making task nodes, and dispatching and finishing them as their constraints allow.

Sequencing and the temporal flags (router/tasks.py's docstring), the time points fixed on the
board as they happen, the walk over the nodes something happened near (``advance``), the jobs
that send goals and commands to their handlers, and the end of a node and of its tree.
"""
from __future__ import annotations

import functools
import time
from typing import Any

from tca.blackboard import Inconsistent
from tca.blackboard.errors import BlackboardError
from tca.blackboard.expr import is_key
from tca.blackboard.limits import short
from tca.errors import Refused
from tca.protocol import Header, header_tail, pack_fixed

from .job import Job
from .nodes import INTERVALS, Node, NodeState, tp, transition
from .task_tree import (DEFAULT_LABEL, DEFAULT_TASK_TIMEOUT, MAX_LABEL, POINT_REF, TASK_CLASSES, Answer, TaskTree,
                        log, step)

__all__ = ["Scheduling"]


class Scheduling(TaskTree):
    """Makes nodes and moves them: dispatch, handler outcomes, planning and achievement."""

    _advancing = False  # advance() runs (it is not re-entered)

    def create(self, name: str, cls: str, sender: str, parent_id: int, data: bytes, *,
               label: str | None = None, flags: dict[str, bool] | None = None,
               constraints: Any = (), timeout: float | None = None,
               monitor: dict[str, Any] | None = None) -> Node:
        if label is not None and label != "" and (not isinstance(label, str) or len(label) > MAX_LABEL
                                                  or not is_key(label)):
            size = f" ({len(label):,} characters)" if isinstance(label, str) else ""
            raise Refused(f"{cls} {name!r} from {sender!r}: label {short(label)}{size} is not a label: at most {MAX_LABEL} "
                          "characters, a letter or _ first, then letters, digits, _ and -, in chunks joined by "
                          "'.' (it names the node's time points, like start(<label>.achievement))")
        parent = self.nodes.get(parent_id) if parent_id else None
        if parent_id and parent is None:
            raise Refused(f"{cls} {name!r} from {sender!r}: parent node {parent_id} is unknown")
        if parent is not None and parent.final:
            raise Refused(f"{cls} {name!r} from {sender!r}: node {parent.label} is {parent.state} and takes "
                          "no new children")
        nid = next(self.ids)
        key = self.key_for(parent, label, nid)
        label = label or f"n{nid}"
        old = self.nodes.get(self.keys.get(key, -1))
        if (old is not None and not old.final and cls == "monitor" == old.cls and parent is None
                and old.parent == 0 and old.sender == sender):
            # the module made this top-level monitor before and makes it again: it started
            # again (a crash, a restart), and its old monitor must not hold the label forever
            self.end_monitor(old, f"replaced by monitor {old.label!r} made again by {sender!r} "
                                   f"(node {nid})", state=NodeState.KILLED)
        if old is not None and not old.final:
            raise Refused(f"{cls} {name!r}: label {label!r} is taken by a live node ({old.id}, {old.name}"
                          + (f", under {parent.label}" if parent is not None else ", top level") + ")")
        if parent is None and key != f"n{nid}" and DEFAULT_LABEL.match(key):
            raise Refused(f"{cls} {name!r}: label {label!r} has the form of a default label (n<id>); choose another")
        if cls == "monitor":
            module = "central"
        else:
            hs = self.dispatcher.registry.handlers.get(name)
            if not hs:
                raise Refused(f"{cls} {name!r} from {sender!r}: no module handles it now")
            module = hs[0]
        node = Node(nid, label, name, cls, sender, module, parent.id if parent else 0, data,
                    flags=dict(flags or {}), monitor=monitor, timeout=timeout or DEFAULT_TASK_TIMEOUT, key=key)
        board = self.board
        label = key  # the time points below are named by the key
        with board.atomic():  # all of the node's constraints, or none
            if old is not None:  # the name is reused (the earlier node ended): its points go
                self.retract_all(old)
            if old is not None or (parent is None and key != f"n{nid}"):
                self.clear_points(key)  # (a top-level label: an earlier tree may have used it)
            prev = self.prev_sibling(parent, node) if parent else None
            if parent is not None and prev is not None and cls != "monitor":
                if not parent.flags.get("parallel"):
                    self.constrain(node, f"{tp(prev.key, 'end', 'achievement')} <= "
                                          f"{tp(label, 'start', 'achievement')}", structural=True)
                if parent.flags.get("sequential_planning"):
                    self.constrain(node, f"{tp(prev.key, 'end', 'planning')} <= {tp(label, 'start', 'planning')}",
                                    structural=True)
                if node.flags.get("delay_planning"):
                    self.constrain(node, f"{tp(prev.key, 'end', 'achievement')} <= "
                                          f"{tp(label, 'start', 'planning')}", structural=True)
            if node.flags.get("plan_first"):
                self.constrain(node, f"{tp(label, 'end', 'planning')} <= {tp(label, 'start', 'achievement')}",
                                structural=True)
            for expr in constraints:
                self.constrain(node, str(expr))
        self.nodes[nid] = node
        self.live.add(nid)
        self.dirty.add(nid)
        node.changes = self.changed
        node.mark()
        self.index(node)
        if parent is not None:
            parent.children.append(nid)  # ids grow: children are in id order (the store relies on it)
        else:
            self.roots[nid] = None
        self.stats["goals" if cls == "goal" else "commands" if cls == "command" else "monitors"] += 1
        node.note(f"created by {sender}" + (f" under {parent.label}" if parent else " (top level)"))
        if cls == "command":  # a command needs no planning: its planning interval is its creation
            now = time.time()
            self.fix(node, "start", "planning", now)
            self.fix(node, "end", "planning", now)
        return node

    def fix(self, node: Node, which: str, interval: str, t: float) -> bool:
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
            self.dirty.update(n.id for n in self.subtree(node) if not n.final)  # plan_first may release them
        return True

    def blocked(self, node: Node, interval: str, now: float) -> str:
        """Why the start of ``interval`` of ``node`` may not happen now ('' if it may)."""
        p = node.point("start", interval)
        if p in node.times:
            return ""
        anc: Node | None = node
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
            tq = self.time_of(q)
            if tq is None:
                return f"constraint {cid}: waits for {q}"
            if now < tq + delay:
                self.control.call_later(tq + delay - now + 0.001, functools.partial(self._wake, node.id))
                return f"constraint {cid}: waits until {q} + {delay:g} s"
        if parent is not None and interval == "achievement" and parent.point("start", interval) not in parent.times:
            why = self.blocked(parent, interval, now)
            if why:
                return f"{why} (through {parent.label})"
        if node.restored and not self.dispatcher.registry.handlers.get(node.name):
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
                        try:
                            self._progress(node, now)
                        except Exception as e:  # a bug stays with its node: every other node moves on
                            log.exception("task node %s (%s %s) could not move on", node.id, node.cls, node.name)
                            self._fail_broken(node, e)
        finally:
            self._advancing = False

    def _fail_broken(self, node: Node, e: Exception) -> None:
        """Fail ``node``, which raised ``e`` while it moved on (a bug in central): it must not
        be tried again at every step, nor stop the nodes after it."""
        try:
            if not node.final:
                self.fail(node, f"central could not move node {node.id} on: {e!r}", kind="internal")
        except Exception:
            log.exception("task node %s could not be failed either; it is dropped from the live set", node.id)
            self.live.discard(node.id)

    @step
    def _wake(self, nid: int) -> None:
        self.dirty.add(nid)
        self.advance()

    def _progress(self, node: Node, now: float) -> None:
        if node.state == NodeState.PENDING and node.cls in TASK_CLASSES:
            interval = "planning" if node.cls == "goal" else "achievement"
            why = self.blocked(node, interval, now)
            node.waiting_on = why
            if not why:
                self._dispatch(node, now)
        elif node.state == NodeState.PLANNED:
            self.try_finish(node, now)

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
                d.update(n.id for n in self.subtree(c) if not n.final)
            else:
                d.add(cid)
            break

    def _dispatch(self, node: Node, now: float) -> None:
        if node.cls == "goal":
            if not (self.fix(node, "start", "planning", now) and self.fix(node, "start", "handling", now)):
                return
        else:
            anc: list[Node] = []
            p = self.nodes.get(node.parent)
            while p is not None and p.point("start", "achievement") not in p.times:
                anc.append(p)
                p = self.nodes.get(p.parent)
            for a in reversed(anc):
                if not self.fix(a, "start", "achievement", now):
                    return
            if not (self.fix(node, "start", "achievement", now) and self.fix(node, "start", "handling", now)):
                return
        transition(node, NodeState.ACTIVE, "dispatched")
        node.waiting_on = ""
        node.restored = False
        node.note(f"dispatched to {node.module}")
        self._send_to_handler(node)

    def _send_to_handler(self, node: Node) -> None:
        reg = self.dispatcher.registry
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
            self.control.submit(lambda: self.handler_done(nid, retries, outcome, body, error, data))

        job = Job(None, mdef, header, node.module, None, node.data, time.time(), t0,
                  t0 + timeout, att)
        job.hook = hook
        job.node = node.id
        node.job = job
        # Forwarded now, not after the batch commits (that would add the rest of the batch
        # and its commit, ~0.2 ms, to every dispatch): see "Durability" above for the window.
        self.dispatcher.dispatch(job)

    @step
    def handler_done(self, nid: int, retries: int, outcome: str, body: bytes, error: str | None,
                     data: Any) -> list[Answer] | None:
        node = self.nodes.get(nid)
        if node is None or node.final or node.retries != retries or node.state != NodeState.ACTIVE:
            return None  # a stale answer (killed, retried or failed meanwhile)
        now = time.time()
        if outcome == "ok":
            node.handled = True
            node.note("handler returned")
            if not self.fix(node, "end", "handling", now):
                return None
            transition(node, NodeState.PLANNED, "its handler returned")
            self.try_finish(node, now)
        else:
            self.fail(node, error or outcome, kind=outcome, data=data)  # data: the handler's, as sent
        self.advance()
        return None

    def try_finish(self, node: Node, now: float) -> bool:
        """Close the planning and achievement intervals of a handled node when its subtree allows."""
        if not node.handled or node.final or node.cls == "monitor":
            return False  # a monitor ends by _end_monitor only (its node ended, max fires, duration)
        moved = False
        kids = [c for c in self.children(node) if c.state != NodeState.KILLED and not c.patched]
        real = [c for c in kids if c.cls != "monitor"]
        if node.point("end", "planning") not in node.times:
            if all(c.point("end", "planning") in c.times for c in real):
                if not self.fix(node, "end", "planning", now):
                    return True
                moved = True
                parent = self.nodes.get(node.parent)
                if parent is not None:
                    self.try_finish(parent, now)
        busy_monitor_kids = any(not g.final for m in kids if m.cls == "monitor" for g in self.children(m))
        if all(c.state == NodeState.ACHIEVED for c in real) and not busy_monitor_kids:
            if node.point("start", "achievement") not in node.times:
                why = self.blocked(node, "achievement", now)
                node.waiting_on = why
                if why:
                    return moved
                p = self.nodes.get(node.parent)
                anc: list[Node] = []
                while p is not None and p.point("start", "achievement") not in p.times:
                    anc.append(p)
                    p = self.nodes.get(p.parent)
                for a in reversed(anc):
                    if not self.fix(a, "start", "achievement", now):
                        return True
                if not self.fix(node, "start", "achievement", now):
                    return True
            if not self.fix(node, "end", "achievement", now):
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
        for m in self.children(node):
            if m.cls == "monitor" and not m.final:
                self.end_monitor(m, "its node ended")
        parent = self.nodes.get(node.parent)
        if parent is not None and parent.cls == "monitor":  # an action a monitor fired: its
            mon = parent
            parent = self.nodes.get(parent.parent)          # node may be waiting for it
            if parent is not None:
                self.try_finish(parent, time.time())
            elif mon.final and all(n.final for n in self.subtree(mon)):
                self.tree_done(mon)  # the last action of an ended top-level monitor
        elif parent is not None:
            self.try_finish(parent, time.time())
        else:
            self.tree_done(node)
        self.notify_waiters(node)

    def _settle(self, node: Node) -> None:
        """An achieved node's constraints that can no longer matter leave the temporal
        network now, not when its tree ends (a long-lived tree's network then holds its live
        part only): the structural ones (its points and its earlier sibling's have all
        happened), and the sender's whose time points have all happened."""
        keep: list[str] = []
        for cid in node.constraints:
            expr = node.user_constraints.get(cid)
            if expr is not None and any(self.time_of(f"{m.group(1)}({m.group(2)})") is None
                                        for m in POINT_REF.finditer(expr)):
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

    def notify_waiters(self, node: Node) -> None:
        for q in self.waiters.pop(node.id, []):
            self.control.reply_later(q, node.to_json())

    def tree_done(self, root: Node) -> None:
        """A top-level tree ended: drop its constraints from the board, so its time points
        leave the temporal network (their facts stay, in the board's history too, until the
        tree is pruned); it is now among the ended trees retention counts."""
        for n in self.subtree(root):
            self.retract_all(n)
            for iv in INTERVALS:
                for which in ("start", "end"):
                    p = n.point(which, iv)
                    self.prec.pop(p, None)
                    self.dependents.pop(p, None)
        if root.final and root.parent == 0:
            self.ended.pop(root.id, None)
            self.ended[root.id] = time.time()
            self.prune_due = True
