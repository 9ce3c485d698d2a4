"""The task layer's own errors, in tca's one error tree (tca.errors).

A task operation (router/task_ops.py) answers only these typed errors, and the SDK's
own (``Refused``, ``Denied``, ``BadRequest``, the blackboard's), with their wire kind;
anything else is a bug in central, answered ``internal`` and logged with its traceback.
"""
from __future__ import annotations

from typing import Any

from tca.errors import BadRequest, MessageError

__all__ = ["NoSuchNode", "BadTransition", "need"]


class NoSuchNode(MessageError):
    """No task node has that id, key or label (a pruned one: the text says when it went)."""

    kind = "not_found"


class BadTransition(RuntimeError):
    """A node state change the task state machine does not allow (router/nodes.py,
    :func:`router.nodes.transition`): a bug in central, never the sender's fault."""


def need(req: dict[str, Any], name: str, what: str = "task request") -> Any:
    """``req[name]``, or :class:`BadRequest` naming the missing field."""
    if name not in req or req[name] is None:
        raise BadRequest(f"{what}: the field {name!r} is missing")
    return req[name]
