"""Central's limits: how much one request, one module and everyone together may ask of it.

Central is the one process every module depends on, so every request does bounded work
and central's memory stays bounded, whatever modules send (PROTOCOL.md §15). Each limit
is refused with a typed error before the work or the allocation it guards:

| limit | default | setting | refused as |
|---|---|---|---|
| body or header of one message | 16 MiB | `TCA_MAX_PAYLOAD` | `bad_data`, unread |
| one JSON request (`ctl`, `bb`, `task`) | 1 MiB | `TCA_MAX_REQUEST` | `bad_data`, unread |
| messages waiting for one resource | 10,000 | `TCA_MAX_QUEUE` | `refused` |
| bytes waiting in all resource queues | 64 MiB | `TCA_MAX_QUEUE_BYTES` | `refused` |
| blackboard/task requests waiting | 10,000 | `TCA_MAX_QUEUE` | `refused` |
| bytes of blackboard/task requests waiting | 64 MiB | `TCA_MAX_QUEUE_BYTES` | `refused` |
| connected modules | 10,000 | `TCA_MAX_MODULES` | `refused` |
| messages one module defines | 1,000 | — | `refused` |
| named formats one module defines | 1,000 | — | `refused` |
| resources one module creates | 100 | — | `refused` |
| one resource's capacity | 100,000 | — | `refused` |
| a message's, resource's or named format's name | 128 characters | — | `refused` |
| messages, named formats defined in all | 100,000 | — | `refused` |
| a registration's liveliness token seen | 5 s | — | the registration is dropped |
| taps of one module (`ctl/tap`) | 8 | — | `refused` |
| taps in all | 64 | — | `refused` |
| a registration's `instance` / `lang` | 64 / 32 characters | — | `refused` |

Formats (modules/format_limits.py) and the blackboard (blackboard/limits.py) have their
own limits on what one format or one constraint may cost.
"""
from __future__ import annotations

import threading

from tca import settings
from tca.settings import DEFAULT_MAX_PAYLOAD  # defined once, for central and the SDK

__all__ = ["DEFAULT_MAX_PAYLOAD", "DEFAULT_MAX_REQUEST", "DEFAULT_MAX_QUEUE", "DEFAULT_MAX_QUEUE_BYTES",
           "DEFAULT_MAX_MODULES", "MAX_MESSAGES_PER_MODULE", "MAX_FORMATS_PER_MODULE",
           "MAX_RESOURCES_PER_MODULE", "MAX_CAPACITY", "MAX_NAME_CHARS",
           "MAX_DEFINITIONS", "ALIVE_DEADLINE", "MAX_TAPS_PER_MODULE", "MAX_TAPS",
           "MAX_INSTANCE_CHARS", "MAX_LANG_CHARS", "env_limit", "ByteBudget"]

DEFAULT_MAX_REQUEST = 1024 * 1024
DEFAULT_MAX_QUEUE = 10_000
DEFAULT_MAX_QUEUE_BYTES = 64 * 1024 * 1024
DEFAULT_MAX_MODULES = 10_000
MAX_MESSAGES_PER_MODULE = 1_000
MAX_FORMATS_PER_MODULE = 1_000
MAX_RESOURCES_PER_MODULE = 100
MAX_NAME_CHARS = 128      # a module's, message's, resource's or named format's name
MAX_CAPACITY = 100_000    # messages one resource handles at once (a module runs that many handlers)
MAX_DEFINITIONS = 100_000
ALIVE_DEADLINE = 5.0
MAX_TAPS_PER_MODULE = 8   # ctl/tap: taps one module holds (PROTOCOL.md §16)
MAX_INSTANCE_CHARS = 64   # ctl/register's instance: a key chunk of tca/alive/<module>/<instance>
MAX_LANG_CHARS = 32       # ctl/register's lang: a label shown by ctl/modules
MAX_TAPS = 64             # taps in all: each tapped message costs one put per matching tap


def env_limit(value: int | None, env: str, default: int) -> int:
    """``value``, else ``$env``, else ``default``: :class:`tca.settings.BadSetting` (a
    ValueError) naming the variable if it is not an integer >= 1; ValueError for a ``value``
    below 1."""
    if value is None:
        return settings.positive_int(env, default)
    if value < 1:
        raise ValueError(f"{env.lower().removeprefix('tca_')} must be >= 1, got {value}")
    return value


class ByteBudget:
    """Bytes held by queued work, against a limit. ``take`` before queueing (False: over
    the limit, refuse); ``give`` back when the work leaves the queue. Thread-safe."""

    __slots__ = ("limit", "used", "_lock")

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0
        self._lock = threading.Lock()

    def take(self, n: int) -> bool:
        with self._lock:
            if self.used + n > self.limit and self.used > 0:  # one item alone always fits
                return False
            self.used += n
            return True

    def give(self, n: int) -> None:
        with self._lock:
            self.used = max(0, self.used - n)
