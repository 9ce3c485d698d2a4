"""``Pending``: the answer to a request sent without waiting (``query_async``, ``bb.set(wait=False)``).

Its own module so that the SDK's parts (the module, the blackboard client) share it
without importing one another. The sender resolves it with :meth:`Pending.set_result`
or :meth:`Pending.set_error` (from zenoh's callback thread); the caller waits with
:meth:`Pending.result`.
"""
from __future__ import annotations

import _thread
from typing import Any

from .errors import Timeout

__all__ = ["Pending"]


class Pending:
    """A message sent without waiting; ``result()`` waits for the answer.

    A bare lock (held until the answer is set) instead of a threading.Event: setting and
    waiting are one release and one acquire, which matters with many in flight."""

    __slots__ = ("_lock", "_done", "_value", "_error")

    def __init__(self) -> None:
        self._lock = _thread.allocate_lock()
        self._lock.acquire()
        self._done = False
        self._value: Any = None
        self._error: BaseException | None = None

    def set_result(self, value: Any = None) -> None:
        """Resolve with ``value`` (the first answer wins; later ones are ignored)."""
        if self._done:
            return
        self._value, self._done = value, True
        try:
            self._lock.release()
        except RuntimeError:  # set twice at once (reply and end of query): the first won
            pass

    def set_error(self, error: BaseException) -> None:
        """Resolve with ``error``, which :meth:`result` raises (the first answer wins)."""
        if self._done:
            return
        self._error, self._done = error, True
        try:
            self._lock.release()
        except RuntimeError:  # as in set_result
            pass

    def done(self) -> bool:
        """Whether the answer (or the error) is in."""
        return self._done

    def result(self, timeout: float | None = None) -> Any:
        """The answer; raises the error it was resolved with, or :class:`Timeout` when
        none came within ``timeout`` seconds (None: wait as long as it takes)."""
        if not self._done:
            if not self._lock.acquire(timeout=-1 if timeout is None else max(0.0, timeout)):
                raise Timeout("no answer yet")
            self._lock.release()  # others may wait too
        if self._error is not None:
            raise self._error
        return self._value
