"""Retention: pruning ended task trees by count and age (router/retention.py), or on request
(task op ``prune``), with a tombstone left for ``explain``.
"""
from __future__ import annotations

import sqlite3
import time
from typing import Any

from tca.errors import Denied, Refused

from .nodes import INTERVALS, Node
from .task_tree import (TaskTree, log, step)

__all__ = ["Pruning"]


def _utc(t: float | None) -> str:
    return "?" if t is None else time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d} UTC"


class Pruning(TaskTree):
    """Prunes ended trees and answers for pruned nodes (tombstones)."""

    _age_timer = False  # a timer for the age limit is set

    def auto_prune(self) -> None:
        """At the end of a step: prune the ended trees beyond the configured count and age,
        and keep a timer for the age limit while ended trees are kept."""
        self.prune_due = False
        r = self.retention
        self._prune(self._due(r.keep_trees, r.max_age or None, time.time()))
        if r.max_age and self.ended and not self._age_timer:
            self._age_timer = True
            self.control.call_later(min(60.0, max(0.25, r.max_age / 4)), self._age_tick)

    @step
    def _age_tick(self) -> None:
        self._age_timer = False
        self.prune_due = True  # the decorator prunes, and sets the timer again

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
        for n in self.subtree(root):
            if not n.final:
                return f"{n.label} ({n.name}) is {n.shown_state}"
            if (n.failure or {}).get("handling") or n.id in self.deferred:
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
            sub = self.subtree(root)
            for n in sub:
                self.retract_all(n)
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
                self.awaiting.discard(nid)
                self.demon_setups.discard(nid)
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
            self.dispatcher.authority.check_node(who, root, self.nodes, "prune")
            why = self._prunable(root) if root.final else f"its tree's root {root.label} is {root.shown_state}"
            if why:
                raise Refused(f"cannot prune the tree of {node.label} (root {root.label}): {why}")
            if root.id not in self.ended:
                self.ended[root.id] = time.time()
            due = [root.id]
        else:
            auth = self.dispatcher.authority
            if auth.enforced and not auth.is_operator(who):
                raise Denied(f"module {who!r} may not prune task trees: only operators may", module=who)
            if keep is None and older is None:
                keep, older = self.retention.keep_trees, self.retention.max_age or None
            due = self._due(int(keep) if keep is not None else None,
                            float(older) if older is not None else None, time.time())
        if req.get("dry_run"):
            due = [rid for rid in due if rid in self.nodes and not self._prunable(self.nodes[rid])]
            return {"dry_run": True, "trees": len(due), "nodes": sum(len(self.subtree(self.nodes[r])) for r in due),
                    "roots": [{"id": r, "label": self.nodes[r].label, "name": self.nodes[r].name,
                               "state": self.nodes[r].state, "ended": self.ended.get(r)} for r in due[:100]],
                    "ended_trees": len(self.ended), "retention": self.retention.to_json()}
        docs = [{"id": r, "label": self.nodes[r].label, "name": self.nodes[r].name, "state": self.nodes[r].state,
                 "ended": self.ended.get(r)} for r in due[:100] if r in self.nodes]
        trees, nodes = self._prune(due)
        return {"dry_run": False, "trees": trees, "nodes": nodes, "roots": docs[:trees],
                "ended_trees": len(self.ended), "retention": self.retention.to_json()}

    def gone(self, ref: Any) -> str:
        """For a 'no task node' error: when it was pruned, if it was ('' otherwise)."""
        doc = self.tombstone(ref)
        return f": {doc['explanation'][0]}" if doc is not None else ""

    def tombstone(self, ref: Any) -> dict[str, Any] | None:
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
