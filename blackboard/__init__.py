"""The blackboard: tca's global database of facts under constraints.

``from blackboard import Blackboard`` is the entry point (see :mod:`blackboard.board`).
The errors are imported eagerly; the board and :class:`Fact` on first use, so that
importing the package (or one of its engines) stays cheap. The limits every request
is held to are in :mod:`blackboard.limits`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tca.blackboard.errors import (
    BlackboardError,
    ExpressionLimit,
    Inconsistent,
    InvalidArgument,
    LimitExceeded,
    NotFound,
    ParseError,
    SolverFailed,
)

if TYPE_CHECKING:  # pragma: no cover
    from tca.blackboard.board import Blackboard
    from tca.blackboard.facts import Fact

__all__ = ["Blackboard", "Fact", "Inconsistent", "ParseError", "NotFound", "BlackboardError", "LimitExceeded",
           "ExpressionLimit", "InvalidArgument", "SolverFailed"]


def __getattr__(name: str) -> Any:
    if name == "Blackboard":
        from tca.blackboard.board import Blackboard

        return Blackboard
    if name == "Fact":
        from tca.blackboard.facts import Fact

        return Fact
    raise AttributeError(f"module 'blackboard' has no attribute {name!r}")
