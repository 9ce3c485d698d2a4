"""Errors of the blackboard; all are :class:`modules.errors.TcaError`."""
from __future__ import annotations

from typing import Any

from modules.errors import TcaError

__all__ = ["BlackboardError", "ParseError", "Inconsistent", "NotFound"]


class BlackboardError(TcaError):
    """Base of the blackboard's errors."""


class ParseError(BlackboardError):
    """A constraint or filter expression does not parse. ``position`` is 0-based."""

    def __init__(self, message: str, text: str = "", position: int = -1) -> None:
        self.text = text
        self.position = position
        if position >= 0 and text:
            message = f"{message} at position {position} in {text!r}"
        super().__init__(message)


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
