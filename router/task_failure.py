"""Failures: failing a node, asking the failure handlers up the tree, and what they choose.

A failed node's subtree is killed; ``tca.failure.<name>`` handlers are asked from the node up
(retry, replan, patch, ignore, bypass); an unhandled failure reaches the top. Killing a node
(and telling its module) lives here too.
"""
from __future__ import annotations

import json
import time
from typing import Any

from tca.blackboard.errors import BlackboardError
from tca.errors import Denied, TcaError
from tca.protocol import Header, header_tail, pack_fixed

from .job import Job
from .nodes import Node, NodeState, transition
from .task_request import need
from .task_tree import (FAILURE_PREFIX, TaskTree, log, step)

__all__ = ["FailureHandling"]


class FailureHandling(TaskTree):
    """Fails and kills nodes, and carries out the failure handlers' choices."""

    def fail(self, node: Node, reason: str, *, kind: str = "failure", data: Any = None,
             defer: bool = False) -> None:
        """Fail ``node`` and kill its subtree, then hand the failure to the failure handlers
        (``defer``: later, once the modules are back after a restart; see _defer_failure)."""
        if node.final:
            return
        self.stats["failures"] += 1
        if node.state == NodeState.ACTIVE:
            self.tell(node, "kill")  # its handler may still run (a reflex reported the failure)
        transition(node, NodeState.FAILED, reason)
        node.failure = {"reason": reason, "kind": kind, "data": data, "time": time.time()}
        node.note(f"failed: {reason}")
        for c in self.subtree(node)[1:]:
            if not c.final:
                self.kill_one(c, f"its ancestor {node.label} failed")
        if defer:
            self.defer_failure(node, node)
        else:
            self.handle_failure(node, node)

    def _failure_handler(self, name: str) -> str | None:
        hs = self.dispatcher.registry.handlers.get(FAILURE_PREFIX + name)
        return hs[0] if hs else None

    def handle_failure(self, failed: Node, at: Node | None) -> None:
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
                for c in self.subtree(parent)[1:]:
                    if not c.final:
                        self.kill_one(c, f"{parent.label} failed")
                self.notify_waiters(parent)
            n = parent
        self.notify_waiters(failed)
        root = n
        self.tree_done(root)
        self.notify_waiters(root)

    def _ask_failure_handler(self, failed: Node, at: Node, module: str) -> None:
        name = FAILURE_PREFIX + at.name
        mdef = self.dispatcher.registry.messages[name]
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
            self.control.submit(lambda: self._failure_answer(failed.id, at.id, outcome, body, error, module))

        job = Job(None, mdef, header, module, None, payload, time.time(), t0, t0 + 30.0, att)
        job.hook = hook
        self.dispatcher.dispatch(job)

    @step
    def _failure_answer(self, fid: int, at_id: int, outcome: str, body: bytes, error: str | None,
                        module: str = "central") -> None:
        failed, at = self.nodes[fid], self.nodes[at_id]
        action: dict[str, Any] = {"action": "bypass"}
        if outcome == "ok":
            mdef = self.dispatcher.registry.messages.get(FAILURE_PREFIX + at.name)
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
                        self.dispatcher.authority.check_constraint(module, str(expr), self)
                    except Denied as e:
                        self.dispatcher.log_denied(f"{FAILURE_PREFIX}{at.name}", module, str(e))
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
                            self.encode(name, action.get("data")), label=action.get("label"))
                if parent is not None:
                    self.try_finish(parent, time.time())
            elif act == "ignore":
                failed.patched = True
                self.touch(failed, subtree_of_next=True)
                parent = self.nodes.get(failed.parent)
                if parent is not None:
                    self.try_finish(parent, time.time())
            else:  # bypass: the failure passes to the parent of the context node
                self.handle_failure(failed, self.nodes.get(at.parent))
        except TcaError as e:
            failed.note(f"the failure handler's action {act!r} could not be done: {e}")
            self.handle_failure(failed, self.nodes.get(at.parent))
        if failed.parent == 0 and failed.final and failed.id not in self.ended:
            self.tree_done(failed)  # a top-level node's failure ignored or patched: its tree ended
        self.advance()

    def _reset(self, node: Node, why: str) -> None:
        """Make a node pending again: its time points freed, its subtree killed."""
        for c in self.subtree(node)[1:]:
            if not c.final:
                self.kill_one(c, why)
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
            self.fix(node, "start", "planning", now)
            self.fix(node, "end", "planning", now)

    def _retry(self, node: Node, data: Any, constraints: Any) -> None:
        if data is not None:
            node.data = self.encode(node.name, data)
        for expr in constraints:
            self.constrain(node, str(expr))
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

    def tell(self, node: Node, op: str) -> None:
        if node.state == NodeState.ACTIVE:
            self.tell_module(node.module, op, node.id)

    def tell_module(self, module: str, op: str, nid: int) -> None:
        if module == "central":
            return
        try:
            self.dispatcher.tell(module, {"op": op, "node": nid})
        except Exception as e:
            log.warning("could not tell %s to %s node %s: %s", module, op, nid, e)

    def kill_one(self, node: Node, why: str) -> None:
        self.tell(node, "kill")
        cleanup = node.flags.get("cleanup") if isinstance(node.flags.get("cleanup"), dict) else None
        if cleanup:  # the clean-up message the sender attached to the node
            try:
                name = str(need(cleanup, "name", "a node's clean-up"))
                self.inform(name, self.encode(name, cleanup.get("data")), node)
                node.note(f"clean-up: sent {name}")
            except TcaError as e:
                node.note(f"clean-up {cleanup!r} failed: {e}")
        if node.cls == "monitor":
            self.end_monitor(node, why, state=NodeState.KILLED)
            return
        transition(node, NodeState.KILLED, why)
        node.waiting_on = ""
        node.note(f"killed: {why}")
        self.touch(node, subtree_of_next=True)
        self.retract_all(node)
        self.notify_waiters(node)
