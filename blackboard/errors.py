"""Errors of the blackboard, and the root of tca's one error tree, :class:`TcaError`.

``TcaError`` is defined here, in a module that imports nothing, so that the blackboard
stays a library on its own (it imports nothing from the SDK); ``tca.errors`` re-exports
it, and ``tca.errors.TcaError is tca.blackboard.errors.TcaError``. ::

    TcaError                 base of every error tca raises on purpose (see tca.errors)
    BlackboardError          a refusal of the board (wire kind ``blackboard``)
    ├── ParseError           a malformed expression or pattern (``parse_error``, .position)
    │   └── ExpressionLimit  an expression over a limit (also a LimitExceeded)
    ├── Inconsistent         the hard constraints would not hold (``inconsistent``)
    ├── NotFound             no such fact or constraint (``not_found``)
    ├── LimitExceeded        a request over a limit of blackboard.limits (.limit, .maximum)
    ├── InvalidArgument      an argument of the wrong type or a non-finite number
    └── SolverFailed         a solver raised; the request is refused, the board unchanged
"""
from __future__ import annotations

from typing import Any

__all__ = ["TcaError", "BlackboardError", "ParseError", "Inconsistent", "NotFound", "LimitExceeded", "InvalidArgument",
           "ExpressionLimit", "SolverFailed"]


class TcaError(Exception):
    """Base of every error tca raises on purpose (the SDK's tree is in :mod:`tca.errors`)."""

    __module__ = "tca.errors"  # where users meet it (and how tracebacks have always named it)


class BlackboardError(TcaError):
    """Base of the blackboard's errors."""


class ParseError(BlackboardError):
    """A constraint or filter expression does not parse. ``position`` is 0-based."""

    def __init__(self, message: str, text: str = "", position: int = -1) -> None:
        self.text = text
        self.position = position
        if position >= 0 and text:
            message = f"{message} at position {position} in {_excerpt(text, position)}"
        super().__init__(message)


_EXCERPT = 120  # a message quotes at most this many characters of the text


def _excerpt(text: str, position: int) -> str:
    """``text`` quoted, or for a long one the part around ``position`` (a refusal of a
    16 MiB expression must not be a 16 MiB message)."""
    if len(text) <= _EXCERPT:
        return repr(text)
    start = max(0, min(position - _EXCERPT // 2, len(text) - _EXCERPT))
    part = text[start:start + _EXCERPT]
    head = "..." if start > 0 else ""
    tail = "..." if start + _EXCERPT < len(text) else ""
    return f"{head}{part!r}{tail} ({len(text):,} characters)"


class Inconsistent(BlackboardError):
    """A write was refused: the hard constraints would become unsatisfiable.

    ``conflict`` is a minimal conflicting set: a list of dicts, each either a
    constraint ``{"type": "constraint", "id", "expr", "owner"}`` or a fact
    ``{"type": "fact", "key", "value", "writer"}``; the refused item itself is among
    them (a proposed constraint has ``id`` of the proposal, a proposed fact is marked
    ``"proposed": True``). Nothing on the board changed.
    """

    def __init__(self, message: str, conflict: list[dict[str, Any]] | None = None) -> None:
        super().__init__(message)
        self.conflict: list[dict[str, Any]] = conflict or []


class NotFound(BlackboardError, KeyError):
    """No fact or constraint has that key or id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class LimitExceeded(BlackboardError):
    """A request is over one of the limits of :mod:`blackboard.limits`; nothing changed.

    ``limit`` is the name of the constant, ``maximum`` its value and ``value`` what the
    request had (when it is a number).
    """

    def __init__(self, message: str, *, limit: str = "", maximum: Any = None, value: Any = None) -> None:
        super().__init__(message)
        self.limit = limit
        self.maximum = maximum
        self.value = value


class ExpressionLimit(ParseError, LimitExceeded):
    """An expression (constraint, filter, key pattern) over a limit; a :class:`ParseError`
    with the position where the limit was crossed, so the wire kind is ``parse_error``."""

    def __init__(self, message: str, text: str = "", position: int = -1, *, limit: str = "",
                 maximum: Any = None, value: Any = None) -> None:
        ParseError.__init__(self, message, text, position)
        self.limit = limit
        self.maximum = maximum
        self.value = value


class InvalidArgument(BlackboardError):
    """An argument of a board method has the wrong type (a dict as a key, a string as a
    weight) or is not a finite number; caught at the API boundary, nothing changed."""


class SolverFailed(BlackboardError):
    """A solver (HiGHS, OSQP through cvxpy) raised or could not decide within its time
    limit. The request that needed it is refused; the board is unchanged and usable."""
