"""tca's environment settings, read in one place, with one parse and one behaviour on bad values.

Every ``TCA_*`` variable that changes what the SDK, central or the command line does is read
here, when it is needed (not at import: tests and tools set them per process). An empty or unset
variable means the default. A value that does not parse raises :class:`BadSetting`, a
:class:`~tca.errors.TcaError` (and a ``ValueError``) naming the variable, its value and what is
allowed: never a silent fallback.

| variable | read by | allowed | default |
|---|---|---|---|
| ``TCA_CENTRAL`` | modules, ``tca`` | a zenoh endpoint | ``tcp/127.0.0.1:7447`` |
| ``TCA_CONNECT_TIMEOUT`` | modules, ``tca`` | seconds >= 0, or ``forever`` | modules: forever; ``tca``: 1 |
| ``TCA_TLS_CA`` | modules, ``tca`` | a CA certificate file | none |
| ``TCA_USER``, ``TCA_PASSWORD`` | modules, ``tca`` | text | the module's name; none |
| ``TCA_LOW_LATENCY`` | modules | a flag (1/true/yes/on, 0/false/no/off) | off |
| ``TCA_MAX_PAYLOAD`` | modules, central | an integer >= 1 (bytes) | 16 MiB |
| ``TCA_MAX_REQUEST``, ``TCA_MAX_QUEUE``, ``TCA_MAX_QUEUE_BYTES``, ``TCA_MAX_MODULES`` | central | an integer >= 1 | router/limits.py |
| ``TCA_NATIVE`` | central | a flag, or ``auto`` | auto: native when built |
| ``TCA_CENTRAL_WORKERS`` | central (native session) | an integer 1..64 | 2 |
| ``TCA_RESTORE_GRACE`` | central (task layer) | seconds >= 0 | 10 |
| ``TCA_DB``, ``TCA_CONFIG``, ``TCA_LISTEN`` | ``tca`` | a path; a path; a zenoh endpoint | ``tca.db``; none; ``tcp/127.0.0.1:7447`` |
| ``TCA_DEBUG`` | ``tca`` | set (any value) or not | not set |
| ``TCA_CARGO_TARGET``, ``TCA_CAPI_PREFIX``, ``TCA_IPC_DIR``, ``TCA_CHROMIUM``, ``TCA_CHROMEDRIVER``, ``TCA_BENCH_FORWARDER`` | tools, benches, tests | a folder; a folder; a folder; a program; a program; set or not | see tca.tools |

The development knobs of the last row are read with :func:`text` and :func:`raw` where they are used.

The defaults of the wire every part shares, :data:`DEFAULT_TIMEOUT` and
:data:`DEFAULT_MAX_PAYLOAD`, are defined here once (``tca.protocol`` and ``tca.router.limits``
re-export them). Standard library only.
"""
from __future__ import annotations

import math
import os

from .errors import TcaError

__all__ = [
    "BadSetting",
    "DEFAULT_TIMEOUT",
    "DEFAULT_MAX_PAYLOAD",
    "raw",
    "text",
    "flag",
    "positive_int",
    "seconds",
    "central",
    "tls_ca",
    "user",
    "password",
    "connect_timeout",
    "low_latency",
    "max_payload",
    "native",
    "db",
    "config",
    "listen",
    "debug",
]

DEFAULT_TIMEOUT = 10.0  # seconds a message waits for its handler when the sender gives no timeout
DEFAULT_MAX_PAYLOAD = 16 * 1024 * 1024  # bytes of one body or header (TCA_MAX_PAYLOAD), PROTOCOL.md §15

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_FOREVER = ("inf", "forever", "none")


class BadSetting(TcaError, ValueError):
    """An environment setting whose value does not parse: ``name``, ``value`` and ``allowed``
    (what it may be) say which and why."""

    def __init__(self, name: str, value: str, allowed: str) -> None:
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{name}={value!r} is not {allowed}; fix or unset it")


def raw(name: str) -> str | None:
    """``$name`` stripped of surrounding blanks; None when unset or empty."""
    value = os.environ.get(name, "").strip()
    return value or None


def text(name: str, default: str | None = None) -> str | None:
    """``$name`` as text (None or ``default`` when unset or empty)."""
    value = raw(name)
    return default if value is None else value


def flag(name: str, default: bool = False) -> bool:
    """``$name`` as a flag: 1/true/yes/on, 0/false/no/off (any case); ``default`` when unset."""
    value = raw(name)
    if value is None:
        return default
    if value.lower() in _TRUE:
        return True
    if value.lower() in _FALSE:
        return False
    raise BadSetting(name, value, "a flag (1, true, yes, on or 0, false, no, off)")


def positive_int(name: str, default: int, maximum: int | None = None) -> int:
    """``$name`` as an integer >= 1 (and <= ``maximum``); ``default`` when unset."""
    value = raw(name)
    if value is None:
        return default
    allowed = f"an integer 1..{maximum}" if maximum is not None else "an integer >= 1"
    try:
        n = int(value)
    except ValueError:
        raise BadSetting(name, value, allowed) from None
    if n < 1 or (maximum is not None and n > maximum):
        raise BadSetting(name, value, allowed)
    return n


def _seconds(name: str, value: str, forever: bool) -> float | None:
    allowed = "a number of seconds >= 0" + (" (or 'forever')" if forever else "")
    if forever and value.lower() in _FOREVER:
        return None
    try:
        v = float(value)
    except ValueError:
        raise BadSetting(name, value, allowed) from None
    if math.isnan(v) or v < 0 or (math.isinf(v) and not forever):
        raise BadSetting(name, value, allowed)
    return None if math.isinf(v) else v


def seconds(name: str, default: float) -> float:
    """``$name`` as a number of seconds >= 0; ``default`` when unset."""
    value = raw(name)
    if value is None:
        return default
    v = _seconds(name, value, forever=False)
    assert v is not None  # forever=False never answers None
    return v


# -- the settings by name -----------------------------------------------------------------

def central() -> str | None:
    """``$TCA_CENTRAL``: central's endpoint (None: the caller's default, tcp/127.0.0.1:7447)."""
    return text("TCA_CENTRAL")


def tls_ca() -> str | None:
    """``$TCA_TLS_CA``: the CA file that signed a ``tls/`` central's certificate (PROTOCOL.md §14)."""
    return text("TCA_TLS_CA")


def user() -> str | None:
    """``$TCA_USER``: the name a module logs in with (None: its own name)."""
    return text("TCA_USER")


def password() -> str | None:
    """``$TCA_PASSWORD``: the password a module logs in with (None: none)."""
    return text("TCA_PASSWORD")


def connect_timeout() -> float | None:
    """``$TCA_CONNECT_TIMEOUT``: seconds to wait for central; None when unset or ``forever``
    (also ``inf``, ``none``): the caller's default (modules wait forever, ``tca`` 1 s)."""
    value = raw("TCA_CONNECT_TIMEOUT")
    return None if value is None else _seconds("TCA_CONNECT_TIMEOUT", value, forever=True)


def low_latency() -> bool:
    """``$TCA_LOW_LATENCY``: a module's zenoh on the low-latency thread layout
    (``tca.protocol.MODULE_RUNTIME``); off by default."""
    return flag("TCA_LOW_LATENCY")


def max_payload() -> int:
    """``$TCA_MAX_PAYLOAD``: the largest body or header in bytes, for central and the SDK alike
    (default :data:`DEFAULT_MAX_PAYLOAD`)."""
    return positive_int("TCA_MAX_PAYLOAD", DEFAULT_MAX_PAYLOAD)


def native() -> bool | None:
    """``$TCA_NATIVE``: central's native session: True required, False zenoh-python, None
    (unset or ``auto``) native when it is built."""
    value = raw("TCA_NATIVE")
    if value is None or value.lower() == "auto":
        return None
    if value.lower() in _TRUE:
        return True
    if value.lower() in _FALSE:
        return False
    raise BadSetting("TCA_NATIVE", value, "a flag (1, true, yes, on or 0, false, no, off) or 'auto'")


def db() -> str | None:
    """``$TCA_DB``: the database file of ``tca central`` and the offline commands (None: the
    caller's default, ``tca.db``)."""
    return text("TCA_DB")


def config() -> str | None:
    """``$TCA_CONFIG``: the tca.toml ``tca central`` reads (None: none)."""
    return text("TCA_CONFIG")


def listen(default: str) -> str:
    """``$TCA_LISTEN``: where ``tca central`` listens (``default`` when unset)."""
    return text("TCA_LISTEN", default) or default


def debug() -> bool:
    """``$TCA_DEBUG``: set to anything, ``tca`` prints the traceback of an internal error."""
    return raw("TCA_DEBUG") is not None
