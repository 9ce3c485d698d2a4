"""The one error tree of tca.

Every error tca raises on purpose is a :class:`TcaError`. The tree::

    TcaError
    ├── FormatError          a format string is malformed (.position, .text)
    ├── DataError            a value or a byte stream does not fit its format
    ├── MessageError         a message could not be handled (.kind, .msg, .module)
    │   ├── UnknownMessage   nobody defined that message name
    │   ├── NoHandler        the message is defined but no module handles it now
    │   ├── BadData          central refused the data (does not fit the format)
    │   ├── BadRequest       a malformed header or JSON request, an unknown operation
    │   ├── HandlerFailed    the handler raised or replied with an error
    │   ├── ModuleDied       the handling module exited while the message was pending
    │   ├── Timeout          no reply within the deadline (also a TimeoutError)
    │   ├── Refused          central refused the request (registration clash, bad op)
    │   │   └── Denied       the access policy does not allow it (tca.toml)
    │   └── TaskFailed       a goal or command failed (.reason, .data)
    ├── NotConnected         central cannot be reached
    └── blackboard.BlackboardError (see blackboard/errors.py)
        ├── ParseError       a constraint expression is malformed (.position)
        ├── Inconsistent     a write would make the hard constraints unsatisfiable (.conflict)
        └── NotFound         no fact or constraint by that name

Messages say what failed, who was involved and why, so that a log line alone is
enough to act on.
"""
from __future__ import annotations

from typing import Any

# The root is defined where the blackboard (a library on its own, importing nothing of the SDK) needs it.
from tca.blackboard.errors import BlackboardError, Inconsistent, NotFound, ParseError, TcaError

__all__ = [
    "TcaError",
    "FormatError",
    "DataError",
    "MessageError",
    "UnknownMessage",
    "NoHandler",
    "BadData",
    "BadRequest",
    "HandlerFailed",
    "ModuleDied",
    "Timeout",
    "Refused",
    "Denied",
    "TaskFailed",
    "NotConnected",
    "error_from_kind",
    "error_from_reply",
]


class FormatError(TcaError):
    """A format string does not parse or refers to something undefined.

    ``position`` is the 0-based character offset where the problem was found.
    """

    def __init__(self, message: str, text: str = "", position: int = -1) -> None:
        self.text = text
        self.position = position
        if position >= 0 and text:
            message = f"{message} at position {position} in format {text!r}"
        super().__init__(message)


class DataError(TcaError):
    """A value does not fit a format, or bytes do not decode under it."""


class MessageError(TcaError):
    """A message could not be handled. ``kind`` is the wire error kind."""

    kind = "error"

    def __init__(self, message: str, *, msg: str = "", module: str = "", data: Any = None) -> None:
        super().__init__(message)
        self.msg = msg
        self.module = module
        self.data = data


class UnknownMessage(MessageError):
    kind = "unknown_message"


class NoHandler(MessageError):
    kind = "no_handler"


class BadData(MessageError):
    kind = "bad_data"


class BadRequest(MessageError):
    """A malformed header or JSON request, or an unknown operation (PROTOCOL.md §7)."""

    kind = "bad_request"


class HandlerFailed(MessageError):
    kind = "handler_failed"


class ModuleDied(MessageError):
    kind = "module_died"


class Timeout(MessageError, TimeoutError):
    kind = "timeout"


class Refused(MessageError):
    kind = "refused"


class Denied(Refused):
    """The access policy (central's tca.toml) does not let this module do that: connect
    as that name, write that blackboard key, or act for another module."""

    kind = "denied"


class TaskFailed(MessageError):
    """A goal or command handler reports failure (``.reason``, ``.data``); raise it from a
    handler, or get it from ``wait()`` when a top-level goal failed."""

    kind = "task_failed"

    def __init__(self, reason: str, data: Any = None, **context: Any) -> None:
        super().__init__(reason, data=data, **context)
        self.reason = reason


class NotConnected(TcaError):
    """Central could not be reached at the given address."""


_KINDS: dict[str, type[MessageError]] = {
    cls.kind: cls
    for cls in (UnknownMessage, NoHandler, BadData, BadRequest, HandlerFailed, ModuleDied, Timeout, Refused, Denied,
                TaskFailed)
}


def error_from_kind(kind: str, message: str, **context: Any) -> MessageError:
    """Build the MessageError subclass for a wire error ``kind``."""
    return _KINDS.get(kind, MessageError)(message, **context)


def error_from_reply(err: dict[str, Any]) -> TcaError:
    """The exception for an error reply of central (a parsed PROTOCOL.md error payload):
    a blackboard kind gives the blackboard's own error (``Inconsistent`` with
    ``.conflict``, ``ParseError`` with ``.position``, ``NotFound``, ``BlackboardError``),
    any other kind its :class:`MessageError` (see :func:`error_from_kind`)."""
    kind, text = err.get("kind", "error"), err.get("message", "")
    if kind == "inconsistent":
        return Inconsistent(text, err.get("conflict") or [])
    if kind == "parse_error":
        e = ParseError(text)
        e.position = int(err.get("position", -1))
        return e
    if kind == "not_found":
        return NotFound(text)
    if kind == "blackboard":
        return BlackboardError(text)
    return error_from_kind(kind, text, msg=err.get("msg", ""), module=err.get("module", ""),
                           data=err.get("data"))
