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
sender's constraints are resolved to keys from the node's place (router/task_tree.py),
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

Where it lives: :class:`TaskLayer` (here) is the entry central uses; it is made of one
class per concern: router/task_tree.py (the trees' state and lookups), task_sched.py
(making nodes, dispatch, sequencing, finishing), task_failure.py (failures, failure
handlers, kills), task_monitors.py, task_ops.py (the task operations), task_prune.py
(retention), task_restore.py (durability). Central hands it a
:class:`router.dispatch.Dispatcher` and nothing else; node states change through
:func:`router.nodes.transition` only; a task operation answers only typed errors
(:class:`router.errors.NoSuchNode` is ``not_found``), anything else ``internal``, logged.
"""
from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Callable

from tca.blackboard import Inconsistent
from tca.errors import Denied, TcaError
from tca.protocol import TASK_FLAGS, Header

from .retention import Retention
from .task_failure import FailureHandling
from .task_monitors import Monitors
from .task_ops import TreeOps
from .task_prune import Pruning
from .task_restore import Restoring, restore_grace
from .task_sched import Scheduling
from .task_tree import (FAILURE_PREFIX, TASK_CLASSES, Answer, err_answer, log, ok_answer, step)

if TYPE_CHECKING:
    from .dispatch import Dispatcher
    from .registry import MessageDef

__all__ = ["TaskLayer", "TASK_CLASSES", "FAILURE_PREFIX", "Retention"]


class TaskLayer(TreeOps, Monitors, FailureHandling, Scheduling, Pruning, Restoring):
    """The task layer central runs (router/central.py hands it a :class:`router.dispatch.Dispatcher`):
    ``new_message`` for a goal or command, ``task_op`` for a task request, ``note_decision``
    and ``decision_context`` for resource decisions. Its concerns are the classes it is made of."""

    def __init__(self, central: "Dispatcher", retention: Retention | None = None) -> None:
        super().__init__(central, retention)
        self.restore_grace = restore_grace()
        self.control.submit(self.restore_step)  # the first step on the control thread: before any other
        self.control.listeners.append(self.on_changes)

    @step
    def new_message(self, query: Any, mdef: "MessageDef", header: Header, payload: bytes) -> list[Answer]:
        """A goal or command message arrived: make its node, answer the sender with its id."""
        ext: dict[str, Any] = {}
        if header.ext:
            try:
                ext = json.loads(header.ext)
            except (ValueError, RecursionError):
                return err_answer(query, "bad_request", f"message {mdef.name!r}: the header extension is not JSON")
            if not isinstance(ext, dict) or not isinstance(ext.get("label", ""), (str, type(None))) or \
                    not isinstance(ext.get("constraints", []), list):
                return err_answer(query, "bad_request", f"message {mdef.name!r}: the header extension must be "
                                                        "an object with a string label and a list of constraints")
        flags: dict[str, Any] = {k: bool(header.flags & bit) for k, bit in TASK_FLAGS.items() if header.flags & bit}
        if isinstance(ext.get("cleanup"), dict):
            flags["cleanup"] = ext["cleanup"]
        try:
            # the sender (checked against its key by central) must own the parent and what it constrains
            auth = self.dispatcher.authority
            parent = self.nodes.get(header.parent) if header.parent else None
            if parent is not None:
                auth.check_node(header.sender, parent, self.nodes, f"add {mdef.cls} {mdef.name!r} under")
            label = ext.get("label")
            key = self.key_for(parent, label, 0) if label else ""
            for expr in ext.get("constraints") or ():  # as the node will hold it: labels resolved
                auth.check_constraint(header.sender, self.scoped(str(expr), parent, label, key), self,
                                      own_labels=[key] if label else [])
        except Denied as e:
            self.dispatcher.log_denied(f"{mdef.cls}.{mdef.name}", header.sender, str(e))
            return err_answer(query, "denied", str(e), msg=mdef.name)
        try:
            node = self.create(mdef.name, mdef.cls, header.sender, header.parent, payload,
                               label=ext.get("label"), flags=flags, constraints=ext.get("constraints") or (),
                               timeout=header.timeout_ms / 1000.0 if header.timeout_ms else None)
        except Inconsistent as e:
            return err_answer(query, "inconsistent", f"{mdef.cls} {mdef.name!r} refused: {e}", conflict=e.conflict,
                              msg=mdef.name)
        except TcaError as e:
            return err_answer(query, getattr(e, "kind", "refused"), str(e), msg=mdef.name)
        except Exception as e:  # a bug must still be answered, never leave the sender waiting
            log.exception("task layer failed on %s %s", mdef.cls, mdef.name)
            return err_answer(query, "internal", f"central: the task layer failed on {mdef.cls} {mdef.name!r}: {e!r}",
                              msg=mdef.name)
        answers = ok_answer(query, {"node": node.id, "label": node.label, "key": node.key})
        self._advance_then(answers)
        return answers

    @step
    def task_op(self, query: Any, op: str, req: dict[str, Any]) -> list[Answer]:
        fn: Callable[[dict[str, Any]], Any] | None = getattr(self, f"op_{op}", None)
        if fn is None:
            return err_answer(query, "bad_request", f"unknown task operation {op!r}")
        try:
            if op == "wait":
                return self.op_wait(req, query)
            out = fn(req)
        except Denied as e:  # logged once, under the key's module
            self.dispatcher.log_denied(f"task.{op}", str(req.get("_module")), str(e))
            return err_answer(query, "denied", str(e))
        except Inconsistent as e:
            return err_answer(query, "inconsistent", str(e), conflict=e.conflict)
        except TcaError as e:  # typed: NoSuchNode (not_found), Refused, BadRequest, the board's
            return err_answer(query, getattr(e, "kind", "refused"), str(e))
        except Exception as e:  # anything else is a bug in central: still answered, and logged
            log.exception("task operation %s failed", op)
            return err_answer(query, "internal", f"central: task operation {op!r} failed: {e!r}")
        answers = ok_answer(query, out)
        self._advance_then(answers)
        return answers

    def _advance_then(self, answers: list[Answer]) -> None:
        """advance() after a request was handled: its answer goes out even if moving the
        other nodes on fails (each node's own failure is its own: Scheduling.advance)."""
        try:
            self.advance()
        except Exception:
            log.exception("the task layer could not move on after a request; its answer still goes out")
