"""A job: one delivery of a message to one handler module.

Central makes a job for every message it forwards (router/central.py); the task layer
makes jobs for goal and command dispatches, failure-handler questions, condition polls
and the informs of monitors (router/dispatch.py is how it hands them over). A job's
``state`` goes new -> queued -> running -> done (or new/queued -> done).

What the task layer attaches to a job is typed here, not a dict keyed by strings:
``hook`` (called with the outcome when the job is done), ``node`` (the task node a
dispatch is for, 0 for none) and ``held`` (a queued job of a suspended node stays in its
resource's queue until the node is resumed).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from tca.protocol import Header

if TYPE_CHECKING:
    from .registry import MessageDef, Resource

__all__ = ["Job", "JobHook"]

# hook(outcome, body, error, data): called once, from central, when the job is done
JobHook = Callable[[str, bytes, "str | None", Any], None]


@dataclass(eq=False, slots=True)
class Job:
    """One delivery of a message to one handler module."""

    query: Any                 # the sender's zenoh Query, None once answered (inform/broadcast: at once)
    mdef: "MessageDef"
    header: Header
    module: str
    resource: "Resource | None"
    payload: bytes
    received: float            # time.time() at central
    t0: float                  # perf_counter at central
    deadline: float            # perf_counter deadline
    attachment: bytes = b""    # the sender's header, forwarded as is
    id: int = 0
    state: str = "new"         # new -> queued -> running -> done (or new/queued -> done)
    reply_size: int = 0
    hook: JobHook | None = None  # told the outcome when the job is done (the task layer's jobs)
    node: int = 0              # the task node this job dispatches (0: none)
    held: bool = False         # queued but held back: its task node is suspended
