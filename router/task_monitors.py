"""Monitors: point, interval, expression and demon monitors and what they fire.

Point and interval monitors poll a query; expression monitors watch the board's keys (its
changes come through ``on_changes``); a demon monitor's module says when it holds (``fire``).
A monitor ends when its node ends, when it fired as often as allowed, or on its duration.
"""
from __future__ import annotations

import json
import time
from typing import Any

from tca.blackboard.errors import BlackboardError
from tca.blackboard.expr import Linear, Member, parse_constraint
from tca.errors import BadRequest, Refused, TcaError
from tca.protocol import Header, header_tail, pack_fixed

from .job import Job
from .nodes import Node, NodeState, transition
from .task_request import need, number, optional_number, table, whole
from .task_tree import (TaskTree, step)

__all__ = ["Monitors"]


def _spec(node: Node) -> dict[str, Any]:
    """A monitor node's spec (its kind, condition, action and counters)."""
    if node.monitor is None:
        raise RuntimeError(f"task node {node.id} ({node.label}) is not a monitor")
    return node.monitor


class Monitors(TaskTree):
    """Arms, checks, fires and ends monitors."""

    def op_monitor(self, req: dict[str, Any]) -> Any:
        kind = req.get("kind", "point")
        if kind not in ("point", "interval", "demon", "expr"):
            raise Refused(f"unknown monitor kind {kind!r}: point, interval, demon or expr")
        action = table(req, "action", "monitor")
        if action.get("class", "goal") not in ("goal", "command", "inform"):
            raise Refused("a monitor's action is a goal, command or inform message")
        if action.get("name") not in self.dispatcher.registry.messages:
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
            if cond.get("query") not in self.dispatcher.registry.messages:
                raise Refused(f"monitor condition {cond.get('query')!r}: unknown message")
        parent = self.owned(req, "add a monitor under", key="parent").id if req.get("parent") else 0
        node = self.create(str(req.get("name") or f"monitor.{kind}"), "monitor", req.get("_module", "?"),
                           parent, b"", label=req.get("label"), monitor=spec)
        transition(node, NodeState.ACTIVE, "a monitor watches at once")
        node.handled = True
        now = time.time()
        self.fix(node, "start", "planning", now)
        self.fix(node, "end", "planning", now)
        self.fix(node, "start", "achievement", now)
        if kind == "expr":
            for k in spec["keys"]:
                self.expr_watch.setdefault(k, set()).add(node.id)
            self._eval_expr(node)
        elif kind in ("point", "interval"):
            self.control.call_later(spec["initial_wait"], lambda: self.poll(node.id))
        elif kind == "demon":
            self.demon_hook(node, "setup")
        if spec.get("duration") is not None:  # end it on time even if nothing else happens
            nid = node.id
            self.control.call_later(float(spec["duration"]) + 0.001, lambda: self.expire_monitor(nid))
        return node.to_json()

    @step
    def expire_monitor(self, nid: int) -> None:
        node = self.nodes.get(nid)
        if node is not None and not node.final:
            self._monitor_live(node)
            self.advance()

    def op_fire(self, req: dict[str, Any]) -> Any:
        """A demon monitor's condition module says the condition holds."""
        node = self.owned(req, "fire", key="monitor")
        if node.cls != "monitor" or node.final:
            raise Refused(f"node {node.label} is not a live monitor")
        self._fire(node, req.get("data"))
        return node.to_json()

    def _monitor_live(self, node: Node) -> bool:
        if node.final:
            return False
        spec = node.monitor or {}
        if spec.get("duration") is not None and time.time() - spec["started"] > float(spec["duration"]):
            self.end_monitor(node, "its duration is over")
            return False
        if spec.get("max_fires") is not None and spec["fires"] >= int(spec["max_fires"]):
            self.end_monitor(node, "it fired as often as allowed")
            return False
        return True

    @step
    def poll(self, nid: int) -> None:
        node = self.nodes.get(nid)
        if node is None or not self._monitor_live(node):
            return
        spec = _spec(node)
        if node.suspended:
            self.control.call_later(spec["period"], lambda: self.poll(nid))
            return
        cond = spec["condition"]
        name = cond["query"]
        mdef = self.dispatcher.registry.messages.get(name)
        hs = self.dispatcher.registry.handlers.get(name)
        if mdef is None or not hs:
            node.waiting_on = f"condition {name!r} has no handler now"
            self.control.call_later(spec["period"], lambda: self.poll(nid))
            return
        payload = self.encode(name, cond.get("data"))
        header = Header(mdef.code, nid, "central", name, nid, 10000)
        att = pack_fixed(mdef.code, nid, nid, 10000) + header_tail(b"central", name.encode())
        t0 = time.perf_counter()

        def hook(outcome: str, body: bytes, error: str | None, data: Any) -> None:
            self.control.submit(lambda: self._polled(nid, outcome, body, error))

        job = Job(None, mdef, header, hs[0], None, payload, time.time(), t0, t0 + 10.0, att)
        job.hook = hook
        self.dispatcher.dispatch(job)

    @step
    def _polled(self, nid: int, outcome: str, body: bytes, error: str | None) -> None:
        node = self.nodes.get(nid)
        if node is None or node.final:
            return
        spec = _spec(node)
        spec["checks"] += 1
        node.mark()
        holds = False
        if outcome == "ok":
            mdef = self.dispatcher.registry.messages.get(spec["condition"]["query"])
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
            self.end_monitor(node, "a point monitor checks once")
        elif self._monitor_live(node):
            self.control.call_later(spec["period"], lambda: self.poll(nid))
        self.advance()

    @step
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
        spec = _spec(node)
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
        spec = _spec(node)
        spec["fires"] += 1
        act = spec["action"]
        node.note(f"condition holds ({value!r}): fires {act.get('class', 'goal')} {act['name']}")
        data = self.encode(act["name"], act.get("data"))
        if act.get("class", "goal") == "inform":
            self.inform(act["name"], data, node)
        else:
            try:
                self.create(act["name"], act.get("class", "goal"), node.sender, node.id, data)
            except TcaError as e:
                node.note(f"could not fire: {e}")
        self._monitor_live(node)

    def inform(self, name: str, data: bytes, node: Node) -> bool:
        """Send inform ``name`` on behalf of ``node`` (monitor actions, demon hooks, clean-ups)."""
        mdef = self.dispatcher.registry.messages.get(name)
        hs = self.dispatcher.registry.handlers.get(name)
        if mdef is None or not hs:
            node.note(f"could not send {name!r}: no module handles it now")
            return False
        header = Header(mdef.code, node.id, node.sender, name, node.id, 10000)
        att = pack_fixed(mdef.code, node.id, node.id, 10000) + header_tail(node.sender.encode(), name.encode())
        t0 = time.perf_counter()
        self.dispatcher.dispatch(Job(None, mdef, header, hs[0], None, data, time.time(), t0, t0 + 10.0, att))
        return True

    def demon_hook(self, node: Node, which: str) -> None:
        """Tell a demon monitor's condition module to set up or cancel its watch. The hook
        message (format string) gets JSON {"monitor": id, "label", "data"}."""
        hook = (node.monitor or {}).get(which)
        if not hook:
            return
        doc = json.dumps({"monitor": node.id, "label": node.label, "data": hook.get("data")}, default=str)
        name = hook["name"]
        mdef = self.dispatcher.registry.messages.get(name)
        if mdef is not None and mdef.format is not None:
            self.inform(name, mdef.format.encode(doc), node)
            node.note(f"demon {which}: sent {name}")

    def end_monitor(self, node: Node, why: str, state: NodeState = NodeState.ACHIEVED) -> None:
        if node.final:
            return
        if (node.monitor or {}).get("kind") == "demon":
            self.demon_hook(node, "cancel")
        for k in (node.monitor or {}).get("keys", []):
            self.expr_watch.get(k, set()).discard(node.id)
        for c in self.children(node):
            if not c.final and state == NodeState.KILLED:
                self.kill_one(c, why)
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
            self.try_finish(parent, now)
        if node.parent == 0 and all(n.final for n in self.subtree(node)):
            self.tree_done(node)  # a top-level monitor is a tree of its own
        self.notify_waiters(node)
