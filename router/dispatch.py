"""The seam between central and the task layer: what the task layer may ask of central.

Central (router/central.py) hands the task layer (router/tasks.py) a :class:`Dispatcher`,
and the task layer uses nothing else of it: it never imports router/central.py nor
touches central's privates. Central, for its part, asks the task layer through
:class:`router.tasks.TaskLayer`'s public methods only (``new_message``, ``task_op``,
``note_decision``, ``decision_context``).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from .authority import Authority
    from .control import ControlThread
    from .job import Job
    from .registry import Registry

__all__ = ["Dispatcher"]


class Dispatcher(Protocol):
    """What central offers the task layer.

    ``control`` is central's control thread (router/control.py): the board, ``submit``
    (run a step), ``call_later`` (a timer), ``reply_later`` (answer a held query after the
    batch commits) and ``listeners`` (the board's changes). ``registry`` and
    ``authority`` are central's registry of modules and messages and its access rules."""

    registry: "Registry"
    authority: "Authority"
    db_path: str

    @property
    def control(self) -> "ControlThread":
        """Central's control thread (started)."""
        ...

    def dispatch(self, job: "Job") -> None:
        """Send a job to its handler module: queued at its resource, forwarded when the
        resource has room; its ``hook`` is told the outcome."""
        ...

    def repump(self, resource: str) -> None:
        """Look at a resource's queue again (after held jobs were released)."""
        ...

    def log_denied(self, what: str, who: str, text: str) -> None:
        """Write a refusal by the access policy to the message log."""
        ...

    def tell(self, module: str, doc: dict[str, Any]) -> None:
        """Put a control message (``{"op": "kill", "node": 12}``) to a module."""
        ...

    def handled_messages(self) -> set[str]:
        """The names of the messages some registered module handles now (a consistent view)."""
        ...
