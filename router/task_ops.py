"""The tree operations modules ask for (task ops ``suspend``, ``resume``, ``kill``, ``fail``,
``constrain``, ``tree``, ``node``, ``stats``, ``explain``, ``wait``) and the decision-handler
notes. Each ``op_<name>`` takes the request (a JSON object, ``_module`` set by central) and
returns the answer; router/tasks.py's ``task_op`` maps their typed errors to error kinds.
"""
from __future__ import annotations

import time
from typing import Any

from .errors import NoSuchNode
from .nodes import Node, NodeState
from .task_request import need
from .task_tree import (Answer, TaskTree, ok_answer, step)

__all__ = ["TreeOps"]


class TreeOps(TaskTree):
    """The ``op_*`` task operations on trees and nodes."""

    def owned(self, req: dict[str, Any], action: str, key: str = "node") -> Node:
        """The node a request names, if its module may ``action`` it (router/authority.py)."""
        node = self.node(need(req, key))
        self.dispatcher.authority.check_node(str(req.get("_module")), node, self.nodes, action)
        return node

    def op_suspend(self, req: dict[str, Any]) -> Any:
        node = self.owned(req, "suspend")
        for n in self.subtree(node):
            if not n.final:
                n.suspended = True
                n.note("suspended")
                job = n.job
                if job is not None and job.state == "queued":
                    job.held = True  # stays in its resource queue, not started
                self.tell(n, "suspend")
        return node.to_json()

    def op_resume(self, req: dict[str, Any]) -> Any:
        node = self.owned(req, "resume")
        resources: set[str] = set()
        for n in self.subtree(node):
            if n.suspended:
                n.suspended = False
                n.note("resumed")
                job = n.job
                if job is not None and job.held:
                    job.held = False
                    if job.resource is not None:
                        resources.add(job.resource.name)
                self.tell(n, "resume")
        for r in resources:
            self.dispatcher.repump(r)
        self.dirty.update(n.id for n in self.subtree(node))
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

    @step
    def note_decision(self, nid: int, reason: str) -> None:
        node = self.nodes.get(nid)
        if node is not None:
            node.decision = reason
            node.note(f"decision: {reason}")

    def op_kill(self, req: dict[str, Any]) -> Any:
        node = self.owned(req, "kill")
        for n in reversed(self.subtree(node)):
            if not n.final:
                self.kill_one(n, req.get("reason") or "killed on request")
        parent = self.nodes.get(node.parent)
        if parent is not None:
            self.try_finish(parent, time.time())
        else:
            self.tree_done(node)
        return node.to_json()

    def op_fail(self, req: dict[str, Any]) -> Any:
        """A module reports a failure of a node (a reflex acted alone, say)."""
        node = self.owned(req, "report a failure of")
        self.fail(node, str(req.get("reason") or "failure reported"), kind="reported", data=req.get("data"))
        return node.to_json()

    def op_constrain(self, req: dict[str, Any]) -> Any:
        """A point constraint between nodes added after they exist."""
        node = self.owned(req, "constrain")
        parent = self.nodes.get(node.parent) if node.parent else None
        self.dispatcher.authority.check_constraint(str(req.get("_module")),
                                          self.scoped(str(need(req, "expr")), parent, node.label, node.key), self)
        return {"id": self.constrain(node, str(need(req, "expr")))}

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
            gone = self.tombstone(req["node"])
            if gone is None:
                raise
            return gone
        lines = [f"{node.label} ({node.cls} {node.name}, handled by {node.module}) is {node.shown_state}"]
        if node.state == NodeState.PENDING:
            interval = "planning" if node.cls == "goal" else "achievement"
            why = self.blocked(node, interval, time.time())
            job = node.job
            if why:
                lines.append(f"it waits: {why}")
            elif job is not None and job.state == "queued" and job.resource is not None:
                res = job.resource
                pos = list(res.queue).index(job) + 1 if job in res.queue else 0
                lines.append(f"it waits in the queue of resource {res.name!r} (position {pos} of "
                             f"{len(res.queue)}, capacity {res.capacity}, in use {res.in_use}"
                             + (f", reserved by {res.reserved_by}" if getattr(res, 'reserved_by', None) else "") + ")")
            else:
                lines.append("its constraints allow it: it will be dispatched")
        elif node.state == NodeState.ACTIVE:
            job = node.job
            if job is not None and job.state == "queued" and job.resource is not None:
                res = job.resource
                lines.append(f"it waits in the queue of resource {res.name!r} ({len(res.queue)} waiting, "
                             f"capacity {res.capacity}, in use {res.in_use}"
                             + (f", reserved by {res.reserved_by}" if getattr(res, 'reserved_by', None) else "") + ")")
            else:
                lines.append(f"its handler in {node.module} is running")
        elif node.state == NodeState.PLANNED:
            kids = [c for c in self.children(node) if not c.final]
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
            return ok_answer(query, node.to_json())
        self.waiters.setdefault(node.id, []).append(query)
        return []
