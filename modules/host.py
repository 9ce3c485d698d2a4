"""Hosting modules: a :class:`Part` is one module's code, :func:`host` runs several in one process.

A part has a ``name`` (its module's name), a ``capacity`` and a ``timeout`` for its
:class:`~tca.sdk.Module`, and two steps::

    class Ranger(Part):
        name = "demo.ranger"

        def install(self, module: Module) -> None:       # before connect: declare, no I/O
            self.m = module
            module.handler("demo.range", reply_format="float")(lambda _: 1.5)

        def start(self) -> None:                         # connected: I/O
            self.m.bb.set("demo.ranger.max_m", 4.0)      # what must be there before anyone asks ...
            self.m.handler("demo.ready")(lambda _: True)  # ... then the message readiness waits for

    host([Ranger()])                                     # until SIGTERM / Ctrl-C

The order: for each part in the order given, its module is made, :meth:`Part.install`
declares its formats, resources and handlers on it, and the module connects (so they are
registered at central at once). Once every part is connected, :meth:`Part.start` runs for
each, in order: what needs central or the other parts; a handler declared there is
registered as it is declared. At SIGTERM/SIGINT the modules are closed in reverse order.

Readiness is the supervisor's (``ready = "handles:MSG"`` in a system file,
:mod:`tca.router.system`) and follows from that order: name a message of the process's last
part, or, when a part must do I/O before anyone may use it, the message its ``start``
declares last.
"""
from __future__ import annotations

import signal
import threading
from typing import Sequence

from .sdk import Module

__all__ = ["Part", "host", "connect_part"]


class Part:
    """One module's code, hosted by :func:`host`: a name and what it installs on its module."""

    name: str = "part"
    """The module's name at central."""
    capacity: int = 1
    """How many requests its module handles at once."""
    timeout: float | None = None
    """Its module's default request timeout (None: the SDK's)."""

    def install(self, module: Module) -> None:
        """Declare formats, resources and handlers on ``module``, before it connects (no
        I/O). Subclasses; the default keeps the module as ``self.m``."""
        self.m = module

    def start(self) -> None:
        """Runs once every part of the process is connected: I/O, handlers that must come
        after it (subclasses; default nothing)."""


def connect_part(part: Part, connect: str | None = None, retry_for: float | None = None) -> Module:
    """Make ``part``'s module, install the part on it and connect it to central
    (``connect``, else $TCA_CENTRAL); returns the module."""
    m = (Module(part.name, connect, capacity=part.capacity) if part.timeout is None else
         Module(part.name, connect, capacity=part.capacity, timeout=part.timeout))
    part.install(m)
    m.connect(retry_for=retry_for)
    return m


def host(parts: Sequence[Part], connect: str | None = None, *, retry_for: float | None = None,
         stop: threading.Event | None = None) -> int:
    """Host ``parts`` in this process (see the module docstring) until SIGTERM/SIGINT or
    ``stop`` is set; then close their modules in reverse order. Returns 0 (an exit code)."""
    stop = stop or threading.Event()
    modules: list[Module] = []
    try:
        for part in parts:
            modules.append(connect_part(part, connect, retry_for))
        for part in parts:
            part.start()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
        stop.wait()
    finally:
        for m in reversed(modules):
            try:
                m.close()
            except Exception:  # closing the rest matters more
                pass
    return 0
