"""Task-tree nodes: what central keeps for every goal, command and monitor message.

Each node has three intervals — handling (its handler runs), planning (its whole
subtree is expanded) and achievement (all commands of its subtree are executed) —
whose start and end are time points in the blackboard's temporal network, named
``start(<key>.<interval>)`` and ``end(<key>.<interval>)``. ``label`` is ``n<id>``
unless the sender named the node; ``key`` is the label for a top-level node and for a
default label, and ``n<parent id>.<label>`` for a child the sender labelled: labels are
scoped to their parent node's instance, so the same goal with the same labels runs any
number of times, concurrently too, and its time points never meet an earlier run's.

Durability: :mod:`router.task_store` writes a node to central's database whenever it
changed in a control-thread step. A node reports its changes to ``changes`` (the task
layer's set of changed node ids): :meth:`Node.note` does so itself, and the task layer
calls ``mark()`` for a change it does not note. Every change of a persisted field must
go with one of the two in the same step.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

from .errors import BadTransition

if TYPE_CHECKING:
    from .job import Job

__all__ = ["Node", "NodeState", "STATES", "FINAL", "INTERVALS", "tp", "transition", "may_become"]


class NodeState(StrEnum):
    """A node's state; the values are the strings stored and sent (``"pending"``, ...).

    pending: waiting to be dispatched; active: its handler runs (or, for a monitor, it
    watches); planned: its handler returned while its subtree still executes; achieved,
    failed, killed: final. Suspension is a flag (shown as state "suspended"), not a state.
    Every change goes through :func:`transition`."""

    PENDING = "pending"
    ACTIVE = "active"
    PLANNED = "planned"
    ACHIEVED = "achieved"
    FAILED = "failed"
    KILLED = "killed"


STATES = ("pending", "active", "planned", "achieved", "failed", "suspended", "killed")  # as shown
FINAL = frozenset({NodeState.ACHIEVED, NodeState.FAILED, NodeState.KILLED})
INTERVALS = ("handling", "planning", "achievement")

_P, _A, _PL = NodeState.PENDING, NodeState.ACTIVE, NodeState.PLANNED
# The state machine. A live node may end in any final state (achieved, failed, killed);
# besides: dispatched (pending -> active), its handler returned (active -> planned); any node
# may be reset to pending (a retry, a replan), and a failed ancestor of a replanned node
# lives again (failed -> planned when its handler had returned).
_MOVES: dict[NodeState, frozenset[NodeState]] = {
    _P: frozenset({_P, _A, *FINAL}),
    _A: frozenset({_P, _PL, *FINAL}),
    _PL: frozenset({_P, *FINAL}),
    NodeState.ACHIEVED: frozenset({_P}),
    NodeState.FAILED: frozenset({_P, _PL}),
    NodeState.KILLED: frozenset({_P}),
}


def may_become(old: str, new: str) -> bool:
    """Whether a node in state ``old`` may change to ``new``."""
    return NodeState(new) in _MOVES[NodeState(old)]


def transition(node: "Node", new: NodeState, why: str = "") -> None:
    """The one way a node's state changes: checks the change is allowed (a
    :class:`router.errors.BadTransition` if not, a bug in central) and reports the
    change for durability (:meth:`Node.mark`)."""
    if new not in _MOVES[NodeState(node.state)]:
        raise BadTransition(f"task node {node.id} ({node.label}): {node.state} -> {new} is not a state "
                            "change the task layer allows" + (f" ({why})" if why else ""))
    node.state = new
    node.mark()


def tp(label: str, which: str, interval: str) -> str:
    """The blackboard time point name, e.g. tp("n3", "end", "achievement")."""
    return f"{which}({label}.{interval})"


@dataclass(eq=False)
class Node:
    id: int
    label: str
    name: str                      # the message name
    cls: str                       # goal, command, monitor
    sender: str
    module: str                    # the handler module ("central" for monitors)
    parent: int                    # 0 for a top-level node
    data: bytes = b""
    children: list[int] = field(default_factory=list)
    state: NodeState = NodeState.PENDING  # changed by transition() only
    handled: bool = False          # its handler returned successfully
    suspended: bool = False
    flags: dict[str, Any] = field(default_factory=dict)  # plan_first, ...; "cleanup": {name, data}
    constraints: list[str] = field(default_factory=list)  # blackboard constraint ids it owns
    times: dict[str, float] = field(default_factory=dict)  # time point -> time it happened
    created: float = field(default_factory=time.time)
    retries: int = 0
    failure: dict[str, Any] | None = None
    waiting_on: str = ""           # why it is not moving, for `tca explain`
    history: list[tuple[float, str]] = field(default_factory=list)  # (time, what happened)
    monitor: dict[str, Any] | None = None
    patched: bool = False          # a failure handler added a patch: counts as done for the parent
    timeout: float | None = None   # the handler's run deadline, seconds
    decision: str | None = None    # why a decision handler chose it, for `tca explain`
    user_constraints: dict[str, str] = field(default_factory=dict)  # id -> expr of the sender's own
    key: str = ""                  # the name its time points use (see the module docstring); "" = label
    spent: list[str] = field(default_factory=list)  # constraint ids it owned, retracted (purged on pruning)
    # not persisted:
    restored: bool = False         # restored pending after a restart: waits until its handler is back
    changes: set[int] | None = field(default=None, repr=False)  # where to report a change
    job: "Job | None" = field(default=None, repr=False)  # its latest dispatch (goal, command)

    def __post_init__(self) -> None:
        self.state = NodeState(self.state)  # (a stored row gives the string)
        if not self.key:
            self.key = self.label

    @property
    def shown_state(self) -> str:
        return "suspended" if self.suspended and self.state not in FINAL else self.state

    @property
    def final(self) -> bool:
        return self.state in FINAL

    def point(self, which: str, interval: str) -> str:
        return tp(self.key, which, interval)

    def note(self, what: str) -> None:
        self.history.append((time.time(), what))
        if self.changes is not None:
            self.changes.add(self.id)

    def mark(self) -> None:
        """Report a change of a persisted field that :meth:`note` does not report."""
        if self.changes is not None:
            self.changes.add(self.id)

    def to_json(self, nodes: dict[int, "Node"] | None = None, deep: bool = False) -> dict[str, Any]:
        d: dict[str, Any] = {
            "id": self.id, "label": self.label, "key": self.key, "name": self.name, "class": self.cls,
            "state": self.shown_state, "sender": self.sender, "module": self.module, "parent": self.parent,
            "created": self.created, "retries": self.retries, "flags": dict(self.flags),
            "intervals": {iv: [self.times.get(tp(self.key, "start", iv)), self.times.get(tp(self.key, "end", iv))]
                          for iv in INTERVALS},
            "waiting_on": self.waiting_on if not self.final else "",
        }
        if self.failure:
            d["failure"] = self.failure
        if self.monitor:
            d["monitor"] = {k: v for k, v in self.monitor.items() if k not in ("_timer",)}
        if deep and nodes is not None:
            d["children"] = [nodes[c].to_json(nodes, True) for c in self.children if c in nodes]
        else:
            d["children"] = list(self.children)
        return d
