"""The task layer's side of the module SDK: goals, commands, monitors, failures, tree control.

:class:`TaskAPI` is a base of :class:`modules.sdk.Module`; its methods talk to central's
task layer (PROTOCOL.md §12). :meth:`TaskAPI.tree` answers :class:`TreeNode` objects: typed
task trees with :meth:`~TreeNode.walk`, :meth:`~TreeNode.find` and
:meth:`~TreeNode.to_dict` (exactly the wire form, for JSON).
"""
from __future__ import annotations

import json
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Callable

from .errors import DataError, Refused, TaskFailed
from .protocol import FLAG_EXT, TASK_FLAGS, key_task, pack_ext, pack_fixed

__all__ = ["TaskAPI", "TreeNode", "walk_trees", "current_node", "set_current_node"]

_current = threading.local()  # the task node whose handler runs on this thread


def current_node() -> int:
    """The task node whose handler is running on this thread (0 outside handlers)."""
    return getattr(_current, "node", 0)


def set_current_node(node: int) -> None:
    _current.node = node


@dataclass(frozen=True, eq=False)
class TreeNode(Mapping[str, Any]):
    """One task node and its subtree, as central's task layer reports it (PROTOCOL.md §12).

    The typed fields are the ones code reads most; every key of the wire form is kept (in
    its order) in ``fields``, so :meth:`to_dict` gives exactly the dict central sent. It is
    also a read-only mapping over that form (``node["state"]``, ``node.get("failure")``,
    ``node["children"]`` a list of TreeNode), for code written against the dicts.
    """

    id: int
    name: str
    state: str
    label: str | None = None
    cls: str = ""
    """The node's class (the wire form's ``"class"``): goal, command, monitor ..."""
    parent: int = 0
    sender: str = ""
    children: tuple["TreeNode", ...] = ()
    fields: Mapping[str, Any] = field(default_factory=dict, repr=False)
    """Every key of the wire form but ``children``, in its order."""

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> "TreeNode":
        """The node (and its subtree) of one wire-form dict. Children given as ids (a
        shallow answer) stay ids in ``fields["children"]``."""
        kids = doc.get("children") or []
        nodes = tuple(cls.from_dict(c) for c in kids if isinstance(c, Mapping))
        fields = {k: v for k, v in doc.items() if k != "children" or not nodes and kids}
        return cls(id=int(doc.get("id") or 0), name=str(doc.get("name") or ""), state=str(doc.get("state") or ""),
                   label=doc.get("label"), cls=str(doc.get("class") or ""), parent=int(doc.get("parent") or 0),
                   sender=str(doc.get("sender") or ""), children=nodes, fields=fields)

    def to_dict(self) -> dict[str, Any]:
        """The wire form: the dict central sent for this node, children included."""
        out = dict(self.fields)
        if self.children or "children" not in out:
            out["children"] = [c.to_dict() for c in self.children]
        return out

    def walk(self) -> Iterator["TreeNode"]:
        """This node and every node below it, depth first, parents before children."""
        stack = [self]
        while stack:
            n = stack.pop()
            yield n
            stack.extend(reversed(n.children))

    def find(self, match: int | str | Callable[["TreeNode"], bool]) -> "TreeNode | None":
        """The first node of :meth:`walk` with this id, this label, or for which ``match(node)``
        is true; None if there is none."""
        if callable(match):
            pred = match
        elif isinstance(match, int):
            pred = lambda n: n.id == match  # noqa: E731
        else:
            pred = lambda n: n.label == match  # noqa: E731
        return next((n for n in self.walk() if pred(n)), None)

    def count(self) -> int:
        """How many nodes the subtree has (this one included)."""
        return sum(1 for _ in self.walk())

    # -- the read-only mapping over the wire form ------------------------------------------
    def __getitem__(self, key: str) -> Any:
        if key == "children" and (self.children or "children" not in self.fields):
            return list(self.children)
        return self.fields[key]

    def __iter__(self) -> Iterator[str]:
        yield from self.fields
        if "children" not in self.fields:
            yield "children"

    def __len__(self) -> int:
        return len(self.fields) + (0 if "children" in self.fields else 1)


def walk_trees(trees: "list[TreeNode]") -> Iterator[TreeNode]:
    """Every node of ``trees`` (as :meth:`TaskAPI.tree` answers them), each tree in turn."""
    for t in trees:
        yield from t.walk()


class TaskAPI:
    """Goals, commands, monitors and tree control (mixed into Module)."""

    name: str
    timeout: float
    _token: str | None
    _ids: Iterator[int]
    _call: Callable[..., bytes]
    _msginfo: Callable[[str], Any]
    handler: Callable[..., Callable[[Callable], Callable]]

    def _task(self, op: str, req: dict[str, Any], timeout: float | None = None) -> Any:
        req["_module"] = self.name
        if self._token:
            req["_token"] = self._token
        return json.loads(self._call(key_task(op, self.name), json.dumps(req, default=str).encode(),
                                     timeout if timeout is not None else self.timeout))

    def _send_task(self, cls: str, name: str, data: Any, label: str | None, constraints: Any,
                   parent: int | None, flags: dict[str, bool], timeout: float | None,
                   cleanup: tuple | None = None) -> int:
        info = self._msginfo(name)
        if info.cls != cls:
            raise Refused(f"message {name!r} is a {info.cls} message, not a {cls}", msg=name)
        try:
            body = info.fmt.encode(data) if info.fmt is not None else b""
        except DataError as e:
            raise DataError(f"{cls} {name!r}: {e}") from e
        bits = 0
        for k, v in flags.items():
            if v:
                bits |= TASK_FLAGS[k]
        ext: dict[str, Any] = {}
        if label:
            ext["label"] = label
        if constraints:
            ext["constraints"] = list(constraints)
        if cleanup:
            ext["cleanup"] = {"name": cleanup[0], "data": cleanup[1] if len(cleanup) > 1 else None}
        if ext:
            bits |= FLAG_EXT
        par = current_node() if parent is None else parent
        t_ms = int((timeout or 0) * 1000)
        att = pack_fixed(info.code, next(self._ids), par, t_ms, bits) + info.tail + (pack_ext(ext) if ext else b"")
        raw = self._call(info.key, body, 10.0, attachment=att)
        return int(json.loads(raw)["node"])

    def expand_goal(self, name: str, data: Any = None, *, label: str | None = None,
                    constraints: Any = (), parent: int | None = None, plan_first: bool = False,
                    delay_planning: bool = False, sequential_planning: bool = False,
                    parallel: bool = False, timeout: float | None = None,
                    cleanup: tuple | None = None) -> int:
        """Post goal ``name`` (non-blocking); returns its task node id. Inside a handler the
        goal becomes a child of the node being handled, else a new top-level tree.
        ``cleanup`` = (inform message, data) is sent if the node is killed."""
        return self._send_task("goal", name, data, label, constraints, parent,
                               {"plan_first": plan_first, "delay_planning": delay_planning,
                                "sequential_planning": sequential_planning, "parallel": parallel}, timeout,
                               cleanup)

    def execute_command(self, name: str, data: Any = None, *, label: str | None = None,
                        constraints: Any = (), parent: int | None = None, parallel: bool = False,
                        timeout: float | None = None, cleanup: tuple | None = None) -> int:
        """Post command ``name`` (non-blocking); central runs it when the tree allows.
        ``cleanup`` = (inform message, data) is sent if the node is killed."""
        return self._send_task("command", name, data, label, constraints, parent, {"parallel": parallel},
                               timeout, cleanup)

    def _monitor(self, kind: str, condition: dict[str, Any], action: tuple, parent: int | None,
                 label: str | None, **opts: Any) -> int:
        acls, aname, adata = (action + (None,))[:3] if len(action) < 3 else action
        req = {"kind": kind, "condition": condition, "parent": current_node() if parent is None else parent,
               "label": label, "action": {"class": acls, "name": aname, "data": adata},
               **{k: v for k, v in opts.items() if v is not None}}
        return int(self._task("monitor", req)["id"])

    def point_monitor(self, condition: str, action: tuple, *, data: Any = None,
                      parent: int | None = None, label: str | None = None, initial_wait: float = 0.0) -> int:
        """Check query ``condition`` once; if its reply is true, send ``action``
        = (class, message, data) with class goal, command or inform."""
        return self._monitor("point", {"query": condition, "data": data}, action, parent, label,
                        initial_wait=initial_wait)

    def interval_monitor(self, condition: str, action: tuple, *, data: Any = None,
                         period: float = 1.0, initial_wait: float = 0.0, max_fires: int | None = None,
                         duration: float | None = None, parent: int | None = None,
                         label: str | None = None) -> int:
        """Poll query ``condition`` every ``period`` s; send ``action`` whenever it is true."""
        return self._monitor("interval", {"query": condition, "data": data}, action, parent, label,
                        period=period, initial_wait=initial_wait, max_fires=max_fires, duration=duration)

    def expr_monitor(self, expr: str, action: tuple, *, max_fires: int | None = 1,
                     duration: float | None = None, parent: int | None = None, label: str | None = None) -> int:
        """Fire ``action`` when the blackboard expression (``hero.battery < 0.2``) becomes
        true; central evaluates it on each change of the keys involved (no polling)."""
        return self._monitor("expr", {"expr": expr}, action, parent, label, max_fires=max_fires,
                        duration=duration)

    def demon_monitor(self, action: tuple, *, setup: tuple | None = None, cancel: tuple | None = None,
                      max_fires: int | None = None, duration: float | None = None,
                      parent: int | None = None, label: str | None = None) -> int:
        """A monitor whose condition module fires it with ``fire(monitor_id)``. ``setup`` and
        ``cancel`` = (inform message, data): central sends them (format string, JSON
        {"monitor", "label", "data"}) when the monitor starts and when it ends."""
        hooks = {k: {"name": v[0], "data": v[1] if len(v) > 1 else None}
                 for k, v in (("setup", setup), ("cancel", cancel)) if v}
        return self._monitor("demon", {}, action, parent, label, max_fires=max_fires, duration=duration,
                             **hooks)

    def fire(self, monitor: int | str, data: Any = None) -> None:
        self._task("fire", {"monitor": monitor, "data": data})

    def fail(self, reason: str, data: Any = None) -> None:
        """Inside a goal or command handler: report failure (raises TaskFailed)."""
        raise TaskFailed(reason, data)

    def fail_node(self, node: int | str, reason: str, data: Any = None) -> None:
        """Report that ``node`` failed (e.g. after a reflex acted alone)."""
        self._task("fail", {"node": node, "reason": reason, "data": data})

    def on_failure(self, name: str) -> Callable[[Callable], Callable]:
        """Decorator: handle failures of nodes of message ``name`` (and of their
        descendants, unless a closer handler takes them). The function gets a dict
        (failed, failed_label, failed_name, reason, data, context, context_label, retries, context_retries) and returns an
        action: {"action": "retry", "data"?, "constraints"?} | {"action": "replan", "node"?}
        | {"action": "patch", "name", "class"?, "data"?} | {"action": "bypass"} | {"action": "ignore"}."""
        def deco(fn: Callable[[dict[str, Any]], dict[str, Any]]) -> Callable:
            def wrapper(text: str) -> str:
                out = fn(json.loads(text))
                return json.dumps(out if isinstance(out, dict) else {"action": str(out)})
            self.handler(f"tca.failure.{name}", cls="failure", format="string", reply_format="string")(wrapper)
            return fn
        return deco

    def decision(self, resource: str) -> Callable[[Callable], Callable]:
        """Decorator: choose which waiting message the freed ``resource`` takes next. The
        function gets {"resource", "candidates": [{"id", "msg", "sender", "data", "node",
        "label", "root", "root_name", "waited_s"}, ...]} and returns (id, reason) or
        {"choice": id, "reason": ...}. The choice and its reason are logged."""
        def deco(fn: Callable[[dict[str, Any]], Any]) -> Callable:
            def wrapper(text: str) -> str:
                out = fn(json.loads(text))
                if isinstance(out, tuple):
                    out = {"choice": out[0], "reason": out[1] if len(out) > 1 else ""}
                return json.dumps(out)
            self.handler(f"tca.decide.{resource}", cls="decision", format="string",
                         reply_format="string")(wrapper)
            return fn
        return deco

    def wait(self, node: int | str, timeout: float | None = None) -> dict[str, Any]:
        """Block until ``node`` ends; returns it, or raises TaskFailed if it failed."""
        t = timeout if timeout is not None else 3600.0
        doc = self._task("wait", {"node": node}, timeout=t)
        if doc.get("state") == "failed":
            f = doc.get("failure") or {}
            raise TaskFailed(f.get("reason", "failed"), f.get("data"), msg=doc.get("name", ""))
        return doc

    def suspend(self, node: int | str) -> dict[str, Any]:
        return self._task("suspend", {"node": node})

    def resume(self, node: int | str) -> dict[str, Any]:
        return self._task("resume", {"node": node})

    def kill(self, node: int | str) -> dict[str, Any]:
        return self._task("kill", {"node": node})

    def constrain_nodes(self, node: int | str, expr: str) -> str:
        """Add a point constraint between nodes' intervals after they exist."""
        return self._task("constrain", {"node": node, "expr": expr})["id"]

    def tree(self, node: int | str | None = None, all: bool = False) -> list[TreeNode]:
        """The task trees: of ``node`` (an id or a label), else the live top-level trees (with
        ``all``, the ended ones too). ``[t.to_dict() for t in ...]`` is the wire form."""
        return [TreeNode.from_dict(t) for t in self._task("tree", {"node": node, "all": all})]

    def prune(self, node: int | str | None = None, *, keep: int | None = None, older_than: float | None = None,
              dry_run: bool = False) -> dict[str, Any]:
        """Remove ended trees from central's task layer: ``node``'s, or those past ``keep``
        ended trees / older than ``older_than`` s (else central's retention). ``dry_run``:
        only say what would go. Returns central's answer (trees, nodes, roots, retention ...)."""
        req: dict[str, Any] = {"dry_run": dry_run}
        for k, v in (("node", node), ("keep", keep), ("older_than", older_than)):
            if v is not None:
                req[k] = v
        return self._task("prune", req)

    def explain(self, node: int | str) -> dict[str, Any]:
        return self._task("explain", {"node": node})

    def task_stats(self, timeout: float | None = None) -> dict[str, Any]:
        """Central's ``task/stats``: the task layer's counters with ``nodes``, ``live``, the
        board's ``facts``, ... (what ``tca bench lifecycle`` samples)."""
        out: dict[str, Any] = self._task("stats", {}, timeout)
        return out

    def reserve(self, resource: str) -> None:
        """Reserve a resource: others' messages for it wait until release()."""
        self._task("reserve", {"resource": resource})

    def release(self, resource: str) -> None:
        self._task("release", {"resource": resource})
