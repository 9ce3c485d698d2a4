"""Central's zenoh router session: the native one (router/_native, with the fast lane)
or zenoh-python's, behind the same few methods.

Central uses only these: ``declare_queryable(key, fn)``, ``get(key, on_reply, on_done,
payload=, attachment=, timeout=)``, ``put(key, payload)``, ``alive_subscriber(key,
fn(key, gone))``, ``token(key)``, ``reply_key(sender, name)`` (the key a routed message's
answer goes back on, ``tca/central/by/<sender>/msg/<name>``), ``new_cell(name, capacity)``
and ``close()``. Queries and replies have the zenoh-python attributes (``key_expr``,
``payload``, ``attachment``, ``reply``, ``reply_err``, ``drop``; ``reply.ok.payload``,
``reply.err.payload``); read a payload with ``bytes(...)``, which both backends accept.

The native session (a Rust extension built by ``tools/native.py``, on by default when
built) owns the router in Rust and routes the plain case of a message without Python:
see router/native/src/lane.rs. ``lane`` is None on the zenoh-python backend, where
every message goes through ``Central._on_message``; router/routes.py keeps the lane's
routing table in step with central's registry. ``$TCA_NATIVE=0`` picks
zenoh-python even when the extension is there; ``$TCA_NATIVE=1`` makes its absence an
error.
"""
from __future__ import annotations

import atexit
import logging
import queue
import sys
import threading
import time
import weakref
from collections import OrderedDict, deque
from typing import Any, Callable

import zenoh

from tca import settings

__all__ = ["open_router", "native_available", "ConfigPairs", "SlotCell", "NativeMissing"]

_NONE = zenoh.ConsolidationMode.NONE
log = logging.getLogger("tca.central")
# Two, not one: a dead link's close blocks its receiving task (the socket's linger, up to
# seconds); with one worker that stalls all of central (tests/test_netns.py long cut).
DEFAULT_WORKERS = 2
# zenoh-python: declared reply keys kept (one per sender and message), and how long one
# pushed out waits before it is undeclared (a reply may be using it that moment).
REPLY_KEYS = 4096
KEY_GRACE = 5.0


class NativeMissing(RuntimeError):
    """$TCA_NATIVE=1 but router/_native is not built."""


def _load_native() -> Any:
    try:
        from tca.router import _native  # type: ignore[attr-defined,unused-ignore]  # (absent until built)
    except ImportError:
        return None
    return _native


def native_available() -> bool:
    """Whether the native extension is built (``python -m tca.tools.native`` builds it)."""
    return _load_native() is not None


class ConfigPairs(list):
    """zenoh config settings as ``(path, json5)`` pairs; has ``insert_json5`` like
    ``zenoh.Config`` so that config builders can fill either."""

    def insert_json5(self, path: str, value: str) -> None:
        self.append((path, value))

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config()
        for path, value in self:
            conf.insert_json5(path, value)
        return conf


class SlotCell:
    """A resource's slots in pure Python (the zenoh-python backend): the same methods as
    the native ``ResourceCell``. Central calls them with its lock held."""

    __slots__ = ("name", "capacity", "in_use", "queued", "handled", "reserved")

    def __init__(self, name: str, capacity: int = 1) -> None:
        self.name, self.capacity = name, capacity
        self.in_use = self.queued = self.handled = 0
        self.reserved = False

    def take_if_free(self) -> bool:
        if self.queued == 0 and self.in_use < self.capacity:
            self.in_use += 1
            return True
        return False

    def try_acquire(self) -> bool:
        if self.in_use < self.capacity:
            self.in_use += 1
            return True
        return False

    def release(self, handled: bool = True) -> bool:
        self.in_use = max(0, self.in_use - 1)
        if handled:
            self.handled += 1
        return self.queued > 0

    def set_queued(self, n: int) -> None:
        self.queued = n

    def set_reserved(self, on: bool) -> None:
        self.reserved = on


class _PySession:
    """zenoh-python's router session."""

    lane = None
    backend = "python"

    def __init__(self, pairs: ConfigPairs) -> None:
        self._s = zenoh.open(pairs.to_zenoh())
        self._keys: OrderedDict[tuple[str, str], Any] = OrderedDict()  # (sender, name) -> declared reply key
        self._retired: deque[tuple[float, Any]] = deque()  # pushed out of _keys: (when, key), to undeclare
        self._keys_lock = threading.Lock()

    def declare_queryable(self, key: str, fn: Callable[[Any], None]) -> Any:
        return self._s.declare_queryable(key, zenoh.handlers.Callback(fn, None, indirect=False))

    def get(self, key: str, on_reply: Callable[[Any], None], on_done: Callable[[], None] | None = None, *,
            payload: bytes | None = None, attachment: bytes | None = None, timeout: float = 10.0) -> None:
        self._s.get(key, zenoh.handlers.Callback(on_reply, on_done, indirect=False), payload=payload,
                    attachment=attachment, timeout=timeout, consolidation=_NONE)

    def put(self, key: str, payload: bytes) -> None:
        self._s.put(key, payload)

    def tap_put(self, key: str, payload: bytes, attachment: bytes) -> None:
        """A put that never blocks (congestion control drop): a tap record, PROTOCOL.md §16."""
        self._s.put(key, payload, attachment=attachment, congestion_control=zenoh.CongestionControl.DROP)

    def alive_subscriber(self, key: str, fn: Callable[[str, bool], None]) -> Any:
        # Presence changes come with transport teardown: handled on a Python thread, not zenoh's.
        return self._s.liveliness().declare_subscriber(
            key, lambda s: fn(str(s.key_expr), s.kind == zenoh.SampleKind.DELETE), history=True)

    def token(self, key: str) -> Any:
        return self._s.liveliness().declare_token(key)

    def reply_key(self, sender: str, name: str) -> Any:
        """The declared key ``tca/central/by/<sender>/msg/<name>`` (a reply must be on the
        query's key): declared once and kept in an LRU of REPLY_KEYS, since senders are
        unbounded. One pushed out is undeclared only after KEY_GRACE s, so that a reply
        that took it just before still goes out on a declared key."""
        ck = (sender, name)
        with self._keys_lock:
            k = self._keys.get(ck)
            if k is not None:
                self._keys.move_to_end(ck)
                return k
        k = self._s.declare_keyexpr(f"tca/central/by/{sender}/msg/{name}")
        now = time.monotonic()
        with self._keys_lock:
            had = self._keys.get(ck)
            if had is not None:  # another thread declared it meanwhile
                self._retired.append((now, k))
                return had
            self._keys[ck] = k
            while len(self._keys) > REPLY_KEYS:
                self._retired.append((now, self._keys.popitem(last=False)[1]))
            done = []
            while self._retired and now - self._retired[0][0] >= KEY_GRACE:
                done.append(self._retired.popleft()[1])
        for old in done:
            try:
                self._s.undeclare(old)
            except Exception:  # the session is closing
                pass
        return k

    def new_cell(self, name: str, capacity: int) -> SlotCell:
        return SlotCell(name, capacity)

    def close(self) -> None:
        self._s.close()


def _workers() -> int:
    """$TCA_CENTRAL_WORKERS: the threads of the native session's zenoh runtime (default 2;
    $ZENOH_RUNTIME, when set, decides instead)."""
    return settings.positive_int("TCA_CENTRAL_WORKERS", DEFAULT_WORKERS, maximum=64)


class _NativeSession:
    """The native router session (router/_native) and its fast lane."""

    backend = "native"

    def __init__(self, native: Any, pairs: ConfigPairs) -> None:
        self._s = native.Session.open(list(pairs), _workers())
        self.lane = self._s  # lane_start, set_routes, module_gone, inflight, drain_log, lane_stats
        self._closed = False
        self._stoppers: list[Callable[[], None]] = []
        _open_native.add(self)

    def declare_queryable(self, key: str, fn: Callable[[Any], None]) -> Any:
        return self._s.declare_queryable(key, fn)

    def get(self, key: str, on_reply: Callable[[Any], None], on_done: Callable[[], None] | None = None, *,
            payload: bytes | None = None, attachment: bytes | None = None, timeout: float = 10.0) -> None:
        self._s.get(key, on_reply, on_done, payload, attachment, timeout)

    def put(self, key: str, payload: bytes) -> None:
        self._s.put(key, payload)

    def alive_subscriber(self, key: str, fn: Callable[[str, bool], None]) -> Any:
        # zenoh calls back on its thread while it tears a dead link down: hand over to a
        # Python thread (one, in order), which may then call zenoh (fail the pending,
        # answer senders).
        events: queue.SimpleQueue = queue.SimpleQueue()

        def drain() -> None:
            while True:
                ev = events.get()
                if ev is None:
                    return
                try:
                    fn(*ev)
                except Exception:  # a bug in the handler must not end presence tracking
                    log.exception("liveliness handler failed on %s", ev[0])

        threading.Thread(target=drain, daemon=True, name="central-alive").start()
        decl = self._s.liveliness_subscriber(key, lambda k, gone: events.put((k, gone)), True)
        self._stoppers.append(lambda: events.put(None))
        return decl

    def token(self, key: str) -> Any:
        return self._s.liveliness_token(key)

    def reply_key(self, sender: str, name: str) -> str:
        # A str: the native Query.reply takes the text (its router resolves a reply's key
        # to text anyway), and nothing is declared per sender. The lane replies on the
        # query's own key.
        return f"tca/central/by/{sender}/msg/{name}"

    def new_cell(self, name: str, capacity: int) -> Any:
        return self._s.new_cell(name, capacity)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._s.close()
            for stop in self._stoppers:
                stop()
            _open_native.discard(self)


_open_native: "weakref.WeakSet[_NativeSession]" = weakref.WeakSet()


@atexit.register
def _close_native() -> None:
    """A native session still open at exit is closed first, and the extension told: no
    zenoh callback may reach a finalizing interpreter."""
    for s in list(_open_native):
        try:
            s.close()
        except Exception:
            pass
    native = _load_native() if "tca.router._native" in sys.modules else None
    if native is not None:
        native.python_exiting()


def open_router(pairs: ConfigPairs, native: bool | None = None) -> _PySession | _NativeSession:
    """Open central's router session. ``native``: None for $TCA_NATIVE (default: native
    when built), True to require it, False for zenoh-python."""
    if native is None:
        native = settings.native()
    mod = _load_native() if native is not False else None
    if native is True and mod is None:
        raise NativeMissing("central's native session (router/_native) is not built: run "
                            "`python -m tca.tools.native` (needs cargo), or set TCA_NATIVE=0")
    if mod is not None:
        return _NativeSession(mod, pairs)
    return _PySession(pairs)
