"""The internal signal the reasoning engines raise when a change cannot be accepted.

Engines (linear, temporal) know constraint ids and variable names only; the board
turns a :class:`Conflict` into :class:`blackboard.errors.Inconsistent` with the
expressions, owners and fact values a person needs to read it.
"""
from __future__ import annotations

from typing import Iterable

__all__ = ["Conflict"]


class Conflict(Exception):
    """A minimal set of constraint ids and fixed variables that cannot hold together.

    ``constraints``: ids of hard constraints (the proposed one included, if part of it).
    ``facts``: names of variables whose fixed value (a fact) is part of the conflict.
    ``minimal`` is False when the search for a minimal set ran out of its time budget
    (the set still cannot hold together, but some member may be unneeded).
    """

    def __init__(self, constraints: Iterable[str] = (), facts: Iterable[str] = (), reason: str = "",
                 minimal: bool = True) -> None:
        self.constraints: list[str] = list(dict.fromkeys(constraints))
        self.facts: list[str] = list(dict.fromkeys(facts))
        self.reason = reason
        self.minimal = minimal
        super().__init__(reason or f"conflict among constraints {self.constraints} and facts {self.facts}")
