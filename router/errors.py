"""The task layer's own errors, in tca's one error tree (tca.errors).

A task operation (router/task_ops.py) answers only these typed errors, and the SDK's
own (``Refused``, ``Denied``, ``BadRequest`` (router/task_request.py), the blackboard's), with their wire kind;
anything else is a bug in central, answered ``internal`` and logged with its traceback.
"""
from __future__ import annotations

from tca.errors import MessageError

__all__ = ["NoSuchNode", "BadTransition"]


class NoSuchNode(MessageError):
    """No task node has that id, key or label (a pruned one: the text says when it went)."""

    kind = "not_found"


class BadTransition(RuntimeError):
    """A node state change the task state machine does not allow (router/nodes.py,
    :func:`router.nodes.transition`): a bug in central, never the sender's fault."""
