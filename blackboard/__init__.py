"""The blackboard: tca's global database of facts under constraints.

``from tca.blackboard import Blackboard`` is the entry point (see :mod:`tca.blackboard.board`);
:class:`BoardAPI` (:mod:`tca.blackboard.api`) is the interface that the board, a module's
``m.bb`` and the CLI's offline reader all satisfy. The package imports nothing of the SDK.
The errors are imported eagerly; the board, :class:`Fact` and the interface on first use, so that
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
    from tca.blackboard.api import BoardAPI, BoardWatch
    from tca.blackboard.board import Blackboard
    from tca.blackboard.facts import Fact

__all__ = ["Blackboard", "Fact", "Inconsistent", "ParseError", "NotFound", "BlackboardError", "LimitExceeded",
           "ExpressionLimit", "InvalidArgument", "SolverFailed", "BoardAPI", "BoardWatch"]


def __getattr__(name: str) -> Any:
    if name == "Blackboard":
        from tca.blackboard.board import Blackboard

        return Blackboard
    if name in ("BoardAPI", "BoardWatch"):
        from tca.blackboard import api

        return getattr(api, name)
    if name == "Fact":
        from tca.blackboard.facts import Fact

        return Fact
    raise AttributeError(f"module 'blackboard' has no attribute {name!r}")
