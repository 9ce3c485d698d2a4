"""The Python module SDK: a tca module connects to central and sends and handles messages.

    from tca import Module

    with Module("ranger") as m:               # connects on enter, closes on exit
        @m.handler("range", format="{x: double, y: double}", reply_format="double")
        def range_to(p):
            return (p["x"] ** 2 + p["y"] ** 2) ** 0.5
        m.run()                               # serve until Ctrl-C or close()

    with Module("asker").connect() as m:
        print(m.query("range", {"x": 3.0, "y": 4.0}, timeout=2.0))   # 5.0

Lifecycle: the constructor does no I/O; ``connect()`` opens the zenoh client session,
declares the module's liveliness token and queryable and registers its messages;
``close()`` withdraws all of it. Handlers registered after connect() are registered
with central at once. ``connect()`` waits for central (start order does not matter):
it retries with backoff until central answers, unless ``retry_for`` or
$TCA_CONNECT_TIMEOUT bounds the wait; a central that refuses the login fails at once.

Reconnection: zenoh reconnects a client session by itself when central restarts or a
link comes back, and re-declares the module's token and queryable. The module watches
central's liveliness token (``tca/central/alive/<epoch>``); when central comes back
(a new epoch, or the same one after it was lost) it registers everything again, in a
background thread that retries with backoff. A query in flight when the connection
drops is not resent: it fails at once with :class:`NotConnected` saying so.

Access: a central with an access policy (tca.toml) needs credentials: ``user`` and
``password`` (else $TCA_USER, default the module name, and $TCA_PASSWORD).

Central's control operations are methods: ``ping()`` (central is there, and what it is),
``modules()`` (the system's snapshot), ``describe(name)`` (a message), ``tap()``/``untap()``
(see :mod:`tca.tap`). ``m.bb`` is the blackboard through central, a
:class:`tca.blackboard.api.BoardAPI` like the library's own board.

Handlers run on worker threads of the module (as many as the module's largest
resource capacity), never on zenoh's own threads, so a handler may itself send
queries. A handler declared ``inline=True`` runs directly in zenoh's callback: the
lowest latency, for short handlers that never block or send messages.
"""
from __future__ import annotations

import atexit
import inspect
import itertools
import json
import logging
import os
import queue
import random
import re
import signal
import socket
import threading
import time
import uuid
import weakref
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import zenoh

from .errors import (DataError, Denied, MessageError, NotConnected, Refused, TcaError, Timeout,
                     error_from_kind, error_from_reply)
from .formats import Arrays, Format, FormatRegistry
from .bbclient import BlackboardClient
from .pending import Pending
from . import settings
from .settings import DEFAULT_TIMEOUT
from .task_api import TaskAPI, set_current_node
from .protocol import (CLASSES, PROTOCOL_VERSION, central_address, client_config, error_payload,
                       header_tail, open_client, key_alive, key_central_alive, key_control, key_ctl, key_handle,
                       key_msg, pack_fixed, parse_error_payload, register_proof, unpack_header)

if TYPE_CHECKING:
    from .timers import Timer

__all__ = ["Module", "Context", "Pending", "MessageInfo", "DEFAULT_TIMEOUT"]

log = logging.getLogger("tca.module")

_NONE = zenoh.ConsolidationMode.NONE
_TASK_CODES = frozenset({CLASSES["goal"], CLASSES["command"]})
_GRACE = 1.0  # seconds the zenoh query outlives central's deadline, so central's typed error wins
# Oversized payloads (reliability limits): central refuses bodies over its limit (bad_data);
# the SDK refuses to send them at all (DataError). Same default and env var as central's
# (tca.settings.DEFAULT_MAX_PAYLOAD, $TCA_MAX_PAYLOAD).

# connect(): waiting for central (see Module.connect)
_BACKOFF_START = 0.1   # seconds before the second try; doubles up to the cap
_BACKOFF_CAP = 2.0
_LOG_EVERY = 10.0      # seconds between "waiting for central" lines
_LOG_FIRST = 2.0       # ... the first after this long: a short wait (a CLI command's 1 s bound,
                       # central coming up a moment later) says nothing
_REFUSALS = 3          # refusals in a row (something listens, zenoh fails) before giving up
CONNECT_TIMEOUT_ENV = "TCA_CONNECT_TIMEOUT"
_ZENOH_SOURCE = re.compile(r"\s+at /\S+?\.rs:\d+\.?(?=\s|$)")


def _zenoh_reason(e: BaseException) -> str:
    """A zenoh error's text without the Rust source path zenoh appends
    (`` at /root/.cargo/git/checkouts/zenoh-…/orchestrator.rs:447.``)."""
    return _ZENOH_SOURCE.sub("", str(e)).strip() or type(e).__name__


class _Backoff:
    """connect()'s wait for central: exponential backoff with jitter up to a deadline,
    and the "waiting" log line at most every _LOG_EVERY seconds. Used on connect()'s thread."""

    def __init__(self, deadline: float | None) -> None:
        self.start = time.monotonic()
        self.deadline = deadline
        self.delay = _BACKOFF_START
        self.next_log = self.start + _LOG_FIRST
        self.logged = False

    def waited(self) -> float:
        return time.monotonic() - self.start

    def expired(self) -> bool:
        return self.deadline is not None and time.monotonic() >= self.deadline

    def log(self, name: str, address: str, reason: str) -> None:
        now = time.monotonic()
        if now >= self.next_log:
            log.warning("module %r: waiting for central at %s: %s", name, address, reason)
            self.next_log, self.logged = now + _LOG_EVERY, True

    def pause(self, cancel: threading.Event) -> None:
        """Sleep the next backoff step (cut at the deadline, or when ``cancel`` is set)."""
        pause = self.delay * random.uniform(0.9, 1.1)
        if self.deadline is not None:
            pause = min(pause, max(0.0, self.deadline - time.monotonic()))
        cancel.wait(pause)
        self.delay = min(self.delay * 2, _BACKOFF_CAP)


def _connect_bound(retry_for: float | None) -> float | None:
    """How long connect() waits for central: ``retry_for``, else $TCA_CONNECT_TIMEOUT
    (seconds; empty, "inf" or "forever": no bound), else None (forever); a bad value:
    :class:`tca.settings.BadSetting`."""
    if retry_for is not None:
        return max(0.0, float(retry_for))
    return settings.connect_timeout()


def _something_listens(address: str) -> bool:
    """True if a TCP connection to a ``tcp/`` or ``tls/`` address is accepted: zenoh then
    refused the session itself (credentials, TLS) rather than finding nothing there.
    False for other schemes, which cannot be told apart."""
    scheme, _, rest = address.strip().partition("/")
    if scheme.lower() not in ("tcp", "tls") or not rest:
        return False
    rest = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except (OSError, ValueError):
        return False


# Modules still connected when the interpreter exits are closed first (atexit): a zenoh
# callback into Python that arrives after finalization began aborts the whole process.
_connected: "weakref.WeakSet[Module]" = weakref.WeakSet()


@atexit.register
def _close_connected() -> None:
    for m in list(_connected):
        try:
            m.close()
        except Exception:  # exiting anyway
            pass


def _max_payload() -> int:
    """$TCA_MAX_PAYLOAD, the same setting central reads (BadSetting if it is not an integer >= 1)."""
    return settings.max_payload()


@dataclass
class Context:
    """What a handler may want to know about the message it handles.

    For goals and commands ``node`` is the task node being handled; ``suspended`` and
    ``killed`` are set when central suspends or kills it (long handlers should look)."""

    name: str
    sender: str
    id: int
    parent: int
    deadline: float  # time.monotonic() by which the answer is due
    module: "Module"
    node: int = 0
    suspended: threading.Event = field(default_factory=threading.Event)
    killed: threading.Event = field(default_factory=threading.Event)

    def wait_while_suspended(self, timeout: float | None = None) -> bool:
        """Block while the node is suspended; False if it was killed meanwhile."""
        end = None if timeout is None else time.monotonic() + timeout
        while self.suspended.is_set() and not self.killed.is_set():
            if end is not None and time.monotonic() > end:
                break
            time.sleep(0.02)
        return not self.killed.is_set()


@dataclass
class _Handler:
    name: str
    cls: str
    format: str
    reply_format: str
    fn: Callable[..., Any]
    resource: str | None
    inline: bool
    wants_ctx: bool
    fmt: Format | None = None
    rfmt: Format | None = None
    arrays: Arrays = "list"  # how the data's arrays of numbers are decoded (Format.decode)


@dataclass
class MessageInfo:
    """What a module knows of a message it sends, from central's ``ctl/describe``: its
    class, formats, key, the constant tail of its header and its class code."""

    cls: str
    fmt: Format | None
    rfmt: Format | None
    key: str
    tail: bytes            # the header's sender+name part, constant for this module and message
    code: int
    querier: Any = None    # a declared zenoh querier for sends with the module's default timeout


class Module(TaskAPI):
    """A tca module: see the module docstring. Context manager (connects on enter)."""

    def __init__(self, name: str, connect: str | None = None, *, capacity: int = 1,
                 timeout: float = DEFAULT_TIMEOUT, lang: str = "python",
                 max_payload: int | None = None, user: str | None = None,
                 password: str | None = None, tls_ca: str | None = None) -> None:
        self.name = name
        self.tls_ca = tls_ca  # a CA file for a tls/ endpoint (else $TCA_TLS_CA), PROTOCOL.md §14
        self.user = user or settings.user() or name       # access (see the module docstring)
        self._password = password if password is not None else settings.password()
        self._token: str | None = None       # central's session token for this module (secured central)
        self._central_epoch: str | None = None
        self._central_lost = False
        self.reconnects = 0                  # times this module registered again after central came back
        self._rereg = threading.Event()
        self.max_payload = max_payload if max_payload is not None else _max_payload()  # reliability limits
        self.address = central_address(connect)
        self.capacity = capacity
        self.timeout = timeout
        self.lang = lang
        self.instance = uuid.uuid4().hex[:12]
        self.formats = FormatRegistry()
        self._named_formats: dict[str, str] = {}
        self._handlers: dict[str, _Handler] = {}
        self._defines: dict[str, dict[str, Any]] = {}
        self._resources: dict[str, int] = {name: capacity}
        self._info: dict[str, MessageInfo] = {}
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._work: queue.SimpleQueue = queue.SimpleQueue()
        self._workers: list[threading.Thread] = []
        self._ids = itertools.count(1)
        self._closed = threading.Event()
        self._stop = threading.Event()   # run() returns when set (close() or a signal)
        self._name_b = name.encode()
        self._lock = threading.Lock()
        self._active: dict[int, Context] = {}  # task node -> context of its running handler
        self._timers: set[Timer] = set()        # running timers (every()); close() cancels them
        self._timer_ids = itertools.count()
        self.bb = BlackboardClient(self)  # the module is the client's BoardLink

    # -- declaring --------------------------------------------------------------------
    def define_format(self, name: str, text: str) -> None:
        """A named format that this module's messages may refer to."""
        self.formats.define(name, text)
        self._named_formats[name] = text
        if self._session is not None:
            self._register({"formats": {name: text}})

    def resource(self, name: str, capacity: int = 1) -> None:
        """Create (or resize) a resource of this module; handlers may be attached to it."""
        self._resources[name] = capacity
        if self._session is not None:
            self._register({"resources": [{"name": name, "capacity": capacity}]})
            self._ensure_workers()

    def define(self, name: str, cls: str = "query", format: str = "", reply_format: str = "") -> None:
        """Define a message this module sends but does not handle."""
        if cls not in CLASSES:
            raise Refused(f"unknown message class {cls!r}; known: {', '.join(CLASSES)}")
        spec = {"name": name, "class": cls, "format": format, "reply_format": reply_format, "handle": False}
        self._defines[name] = spec
        if self._session is not None:
            self._register({"messages": [spec]})

    def handler(self, name: str, *, cls: str = "query", format: str = "", reply_format: str = "",
                resource: str | None = None, inline: bool = False,
                arrays: Arrays = "list") -> Callable[[Callable], Callable]:
        """Decorator: handle message ``name``. The function gets the decoded data (and a
        :class:`Context` if it takes a second argument) and returns the reply value.
        ``arrays="numpy"``: the data's arrays of numbers and booleans arrive as read-only
        NumPy arrays (``Format.decode(data, arrays="numpy")``); the reply may hold NumPy
        arrays whatever ``arrays`` says."""
        if cls not in CLASSES:
            raise Refused(f"unknown message class {cls!r}; known: {', '.join(CLASSES)}")
        if arrays not in ("list", "numpy"):
            raise ValueError(f"arrays must be 'list' or 'numpy', not {arrays!r}")

        def deco(fn: Callable) -> Callable:
            try:
                wants_ctx = len(inspect.signature(fn).parameters) >= 2
            except (TypeError, ValueError):
                wants_ctx = False
            h = _Handler(name, cls, format or "", reply_format or "", fn, resource, inline, wants_ctx,
                         arrays=arrays)
            h.fmt = self.formats.compile(h.format) if h.format else None
            h.rfmt = self.formats.compile(h.reply_format) if h.reply_format else None
            self._handlers[name] = h
            if self._session is not None:
                self._register({"messages": [self._spec(h)]})
            return fn

        return deco

    def subscribe(self, name: str, *, format: str = "", inline: bool = False,
                  arrays: Arrays = "list") -> Callable[[Callable], Callable]:
        """Decorator: receive every ``broadcast`` of message ``name`` (``arrays``: as for
        :meth:`handler`)."""
        return self.handler(name, cls="broadcast", format=format, inline=inline, arrays=arrays)

    @staticmethod
    def _spec(h: _Handler) -> dict[str, Any]:
        spec: dict[str, Any] = {"name": h.name, "class": h.cls, "format": h.format,
                                "reply_format": h.reply_format, "handle": True}
        if h.resource:
            spec["resource"] = h.resource
        return spec

    # -- lifecycle ---------------------------------------------------------------------
    def connect(self, retry_for: float | None = None) -> "Module":
        """Open the session, declare presence, register; returns the module.

        Waits for central: while nothing answers at the address, retries with
        exponential backoff (0.1 s doubling to 2 s, with a little jitter), logging one
        line on logger ``tca.module`` when the wait starts and then every ~10 s, and
        connects as soon as central is there. ``retry_for`` bounds the wait in seconds
        (default: ``$TCA_CONNECT_TIMEOUT`` if set, else forever); past it, NotConnected.
        A refusal fails fast with NotConnected, without waiting out the bound: when
        zenoh's handshake fails although something accepts TCP connections at a
        ``tcp/``/``tls/`` address (wrong credentials, a missing login, a certificate that
        does not check), which zenoh's own error does not tell apart from "nothing
        listens" (it says "Unable to connect" for both).

        Runs on the calling thread and blocks it. Ctrl-C while waiting raises
        KeyboardInterrupt there with nothing left open; :meth:`close` from another thread
        ends the wait with NotConnected."""
        if self._session is not None:
            return self
        bound = _connect_bound(retry_for)
        conf = client_config(self.address, self.user, self._password, tls_ca=self.tls_ca)  # NotConnected: bad TLS setup
        start = time.monotonic()
        deadline = None if bound is None else start + bound
        wait = _Backoff(deadline)
        refusals = 0
        while True:
            if self._closed.is_set():
                raise NotConnected(f"module {self.name!r}: closed while waiting for central at {self.address}")
            try:
                session = open_client(conf)
                break
            except Exception as e:  # zenoh.ZError: nothing listens there (yet), or it refused us
                reason = _zenoh_reason(e)
                refused = _something_listens(self.address)
                refusals = refusals + 1 if refused else 0
                if refusals >= _REFUSALS or wait.expired():
                    raise NotConnected(self._connect_failure(reason, refused, wait.waited())) from None
                if not refused:  # a refusal fails within a second: no waiting line
                    wait.log(self.name, self.address, reason)
                wait.pause(self._closed)  # a Ctrl-C here raises KeyboardInterrupt: nothing is open yet
        self._session = s = session
        try:  # a failure (or Ctrl-C) from here on closes what was opened
            self._decls.append(s.liveliness().declare_token(key_alive(self.name, self.instance)))
            self._handle_key = s.declare_keyexpr(key_handle(self.name))  # replies: no key parsing each
            # Direct (on zenoh's thread): _on_handle only queues, or runs an inline handler.
            self._decls.append(s.declare_queryable(key_handle(self.name),
                                                   zenoh.handlers.Callback(self._on_handle, indirect=False)))
            # Direct callbacks (they only set flags): an indirect one is a non-daemon thread that
            # would keep the interpreter from exiting while the module is not closed.
            self._decls.append(s.declare_subscriber(key_control(self.name),
                                                    zenoh.handlers.Callback(self._on_control, indirect=False)))
            self._decls.append(s.liveliness().declare_subscriber(
                key_central_alive("*"), zenoh.handlers.Callback(self._on_central, indirect=False), history=True))
            while True:
                try:
                    self._register_all()
                    break
                except NotConnected as e:
                    # central's zenoh router takes sessions a moment before central answers on
                    # its keys (it is starting): keep waiting, within the same bound
                    if self._closed.is_set() or wait.expired():
                        raise NotConnected(f"module {self.name!r}: central's router at {self.address} took the "
                                           f"session but central did not answer the registration within "
                                           f"{wait.waited():.3g} s (is it starting, or stuck?): {e}") from None
                    wait.log(self.name, self.address, "its router is up, central does not answer yet")
                    wait.pause(self._closed)
        except BaseException:
            self.close()
            raise
        if wait.logged:
            log.warning("module %r: reached central at %s after %.1f s", self.name, self.address, wait.waited())
        self._ensure_workers()
        threading.Thread(target=self._reregister_loop, name=f"{self.name}-reregister", daemon=True).start()
        _connected.add(self)
        return self

    def _connect_failure(self, reason: str, refused: bool, waited: float) -> str:
        """The NotConnected message for a connect() that gives up: what to check."""
        tls = self.address.strip().lower().startswith("tls/")
        if refused:
            if self._password:
                who = (f"central refused the credentials of user {self.user!r}: check TCA_USER/TCA_PASSWORD "
                       "(or user=/password=) against the [access] table of central's tca.toml")
            else:
                who = ("central has an access policy and this module gave no login: set TCA_USER/TCA_PASSWORD "
                       "(or user=/password=)")
            if tls:
                who += "; or central's TLS certificate is not signed by the CA given (TCA_TLS_CA) or names another host"
            return (f"module {self.name!r}: cannot reach central at {self.address}: something listens there "
                    f"but refused the zenoh session ({who}): {reason}")
        if self._password:
            who = f"as user {self.user!r}: central refused the credentials or is not there"
        else:
            who = ("is `tca central` running? set --connect or TCA_CENTRAL; "
                   "a central with an access policy also needs TCA_USER/TCA_PASSWORD")
        if tls:
            who += "; over TLS, central's certificate must be signed by the CA given (TCA_TLS_CA) and name the host"
        return (f"module {self.name!r}: cannot reach central at {self.address} ({who}; waited {waited:.3g} s, "
                f"TCA_CONNECT_TIMEOUT or connect(retry_for=...) sets how long): {reason}")

    def _register_all(self) -> Any:
        return self._register({
            "formats": dict(self._named_formats),
            "resources": [{"name": n, "capacity": c} for n, c in self._resources.items()],
            "messages": [self._spec(h) for h in self._handlers.values()] + list(self._defines.values()),
        })

    # -- reconnection: central restarted or a link came back --------------------------------
    def _on_central(self, sample: zenoh.Sample) -> None:
        epoch = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            if epoch == self._central_epoch:
                self._central_lost = True
                log.warning("module %s: lost central at %s (epoch %s); waiting for it to come back",
                            self.name, self.address, epoch)
            return
        known, lost = self._central_epoch, self._central_lost
        self._central_epoch, self._central_lost = epoch, False
        if known is not None and (epoch != known or lost):
            log.warning("module %s: central at %s is back (epoch %s); registering again",
                        self.name, self.address, epoch)
            self._rereg.set()

    def _reregister_loop(self) -> None:
        while not self._closed.is_set():
            if not self._rereg.wait(0.5):
                continue
            self._rereg.clear()
            delay = 0.05
            while not self._closed.is_set():
                try:
                    self._register_all()
                    self.reconnects += 1
                    log.info("module %s registered again with central", self.name)
                    break
                except TcaError as e:
                    log.warning("module %s: registering again failed (%s); retrying in %.2g s",
                                self.name, e, delay)
                    if self._closed.wait(delay):
                        return
                    delay = min(delay * 2, 2.0)

    def _ensure_workers(self) -> None:
        want = max(self._resources.values() or [1])
        while len(self._workers) < want:
            t = threading.Thread(target=self._worker, name=f"{self.name}-handler-{len(self._workers)}",
                                 daemon=True)
            t.start()
            self._workers.append(t)

    def close(self) -> None:
        """Cancel the module's timers, withdraw from central and close the session.
        Safe to call twice, and from any thread."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._stop.set()
        _connected.discard(self)
        with self._lock:
            timers = list(self._timers)
        for timer in timers:
            timer.cancel()
        for _ in self._workers:
            self._work.put(None)
        if self._session is not None:
            try:
                self._ctl("unregister", {"module": self.name, "instance": self.instance,
                                         "_token": self._token}, timeout=1.0)
            except TcaError:
                pass
            self.bb.close()
            for d in reversed(self._decls):
                try:
                    d.undeclare()
                except Exception:
                    pass
            self._decls.clear()
            for worker in self._workers:
                worker.join(timeout=2.0)
            self._session.close()
            self._session = None

    def __enter__(self) -> "Module":
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, handle_signals: bool = True) -> None:
        """Serve until close() or SIGINT/SIGTERM, then close; runs on (and blocks) the
        calling thread. Connects first if needed (waiting for central, see :meth:`connect`);
        with ``handle_signals``, Ctrl-C during that wait also just ends run()."""
        if self._session is None:
            try:
                self.connect()
            except KeyboardInterrupt:
                if not handle_signals:
                    raise
                log.warning("module %r: interrupted while waiting for central at %s", self.name, self.address)
                self.close()
                return
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self._stop.set())
        while not self._stop.wait(0.2):
            pass
        self.close()

    def stop(self) -> None:
        """Make run() return (from another thread or a handler)."""
        self._stop.set()

    # -- timers and people ------------------------------------------------------------------
    def every(self, period_s: float, fn: Callable[[], Any], *, name: str | None = None) -> "Timer":
        """Call ``fn()`` every ``period_s`` seconds until the returned Timer's ``cancel()``
        or :meth:`close`; the first call is one period from now. Like a ROS 2 timer.

        ``fn`` runs on a thread of the timer's own (named ``name``, default
        ``<module>-timer-<n>``), not on a handler worker nor zenoh's threads, so it may send
        messages (once the module is connected) and block; one tick runs at a time. The
        schedule is fixed (no drift); ticks that ``fn`` overran are skipped, not bursted,
        and counted in ``Timer.missed``. An exception from ``fn`` is logged (logger
        ``tca.module``) and the timer goes on."""
        from .timers import Timer

        if self._closed.is_set():
            raise NotConnected(f"module {self.name!r} is closed: it runs no new timers")
        with self._lock:
            n = next(self._timer_ids)
            t = Timer(period_s, fn, name=name or f"{self.name}-timer-{n}", on_end=self._timer_ended)
            self._timers.add(t)
        if self._closed.is_set():  # close() ran meanwhile
            t.cancel(wait=None)
        return t

    def _timer_ended(self, t: "Timer") -> None:
        with self._lock:
            self._timers.discard(t)

    def ask(self, question: str, choices: list[str] | None = None, timeout: float | None = None) -> str:
        """Ask a person ``question`` (optionally to pick one of ``choices``) and block until
        someone answers (the viewer's page, ``tca answer ID TEXT``): returns the answer's text.

        The question is the blackboard fact ``tca.ask.<id>`` and the answer
        ``tca.answer.<id>`` (see :mod:`modules.ask`). Raises :class:`Timeout` when nobody
        answered within ``timeout`` seconds (None: wait forever), and marks the question
        ``expired``. Runs on (and blocks) the calling thread; needs a connected module."""
        from .ask import ask

        return ask(self, question, choices, timeout)

    @property
    def session(self) -> zenoh.Session:
        """The module's zenoh session; :class:`NotConnected` before :meth:`connect`."""
        if self._session is None:
            raise NotConnected(f"module {self.name!r} is not connected (call connect() or use `with`)")
        return self._session

    @property
    def token(self) -> str | None:
        """Central's session token for this module (a secured central, PROTOCOL.md §14);
        None on an open central or before registration. Requests that act as the module
        carry it."""
        return self._token

    # -- central's control operations (PROTOCOL.md: tca/central/by/<module>/ctl/<op>) ---------
    def ping(self, timeout: float = 5.0) -> dict[str, Any]:
        """Central's ``ctl/ping`` answer: that it is there, and what it is (its ``db``
        path, ``epoch``, version, ...). :class:`NotConnected` when it does not answer."""
        out: dict[str, Any] = self._ctl("ping", {}, timeout=timeout)
        return out

    def modules(self, timeout: float = 5.0) -> dict[str, Any]:
        """Central's ``ctl/modules`` snapshot of the system: ``modules``, ``messages``,
        ``resources``, ``formats``, ``taps``, ``stats``, ... (the CLI's `tca status`)."""
        out: dict[str, Any] = self._ctl("modules", {}, timeout=timeout)
        return out

    def describe(self, name: str, timeout: float = 5.0) -> dict[str, Any]:
        """Central's ``ctl/describe`` of message ``name``: ``class``, ``format``,
        ``reply_format``, the named ``formats`` they use, ``handlers``, ...
        :class:`UnknownMessage` if nobody defined it."""
        out: dict[str, Any] = self._ctl("describe", {"name": name}, timeout=timeout)
        return out

    def tap(self, pattern: str, *, replies: bool = False, timeout: float = 5.0) -> dict[str, Any]:
        """Ask central for a tap on the messages matching ``pattern`` (``ctl/tap``,
        PROTOCOL.md §16): ``{"tap": id, "key", "epoch"}``. :class:`tca.tap.Tap` is the
        way to use one."""
        req: dict[str, Any] = {"pattern": pattern, "replies": bool(replies)}
        if self._token:
            req["_token"] = self._token
        out: dict[str, Any] = self._ctl("tap", req, timeout=timeout)
        return out

    def message_info(self, name: str) -> MessageInfo:
        """What this module sends message ``name`` with (class, formats, key; described by
        central on first use and kept). :class:`UnknownMessage` if nobody defined it."""
        return self._msginfo(name)

    def next_message_id(self) -> int:
        """A fresh message id of this module (the ``id`` of a header, PROTOCOL.md §3), for
        tools that send raw messages (``tca replay``)."""
        return next(self._ids)

    @property
    def central_lost(self) -> bool:
        """Whether central went away and the module has not registered again yet."""
        return self._central_lost

    def untap(self, tap_id: int, timeout: float = 5.0) -> None:
        """End tap ``tap_id`` at central (``ctl/untap``)."""
        req: dict[str, Any] = {"tap": tap_id}
        if self._token:
            req["_token"] = self._token
        self._ctl("untap", req, timeout=timeout)

    # -- talking to central ---------------------------------------------------------------
    def _check_size(self, what: str, body: bytes, attachment: bytes | None = None) -> None:
        """DataError if ``body`` (or the attachment) is over the payload limit: never sent."""
        size = max(len(body), len(attachment or b""))
        if size > self.max_payload:
            raise DataError(f"module {self.name!r}: {what} is {size} bytes, over the limit of "
                            f"{self.max_payload} bytes (TCA_MAX_PAYLOAD); not sent")

    def _call(self, key: str, body: bytes, timeout: float, attachment: bytes | None = None) -> bytes:
        self._check_size(f"the request on {key}", body, attachment)  # oversized: refused here
        replies = self.session.get(key, payload=body, attachment=attachment, timeout=timeout,
                                   consolidation=_NONE)
        for r in replies:
            if r.ok is not None:
                return r.ok.payload.to_bytes()
            raise error_from_reply(parse_error_payload(r.result.payload.to_bytes()))
        raise NotConnected(f"module {self.name!r}: central at {self.address} did not answer on {key}")

    def _ctl(self, op: str, req: dict[str, Any], timeout: float = 5.0) -> Any:
        return json.loads(self._call(key_ctl(op, self.name), json.dumps(req).encode(), timeout))

    def _register(self, part: dict[str, Any]) -> Any:
        req = {"protocol": PROTOCOL_VERSION, "module": self.name, "instance": self.instance,
               "pid": os.getpid(), "lang": self.lang, **part}
        if self._password:  # a secured central: prove the user's password on a fresh nonce (§14)
            try:
                ch = self._ctl("challenge", {})
            except NotConnected:
                if self._call(key_ctl("ping"), b"{}", 2.0):  # central is there: its ACL dropped our key
                    raise Denied(f"module {self.name!r}: central's access policy does not let user {self.user!r} "
                                 f"run as {self.name!r} (zenoh's ACL dropped the request on "
                                 f"tca/central/by/{self.name}/ctl/challenge); check TCA_USER and the names of "
                                 "the user's entry in central's config", module=self.name) from None
                raise
            req["user"] = self.user
            req["nonce"] = str(ch["nonce"])
            req["auth"] = register_proof(self._password, self.name, self.instance, req["nonce"], str(ch["epoch"]))
        out = self._ctl("register", req)
        if isinstance(out, dict) and out.get("token"):
            self._token = out["token"]
        return out

    def _msginfo(self, name: str) -> MessageInfo:
        info = self._info.get(name)
        if info is not None:
            return info
        desc = self.describe(name)
        for fname, text in desc.get("formats", {}).items():
            if fname not in self.formats.names():
                try:
                    self.formats.define(fname, text)
                except TcaError:
                    pass
        fmt = self.formats.compile(desc["format"]) if desc["format"] else None
        rfmt = self.formats.compile(desc["reply_format"]) if desc["reply_format"] else None
        info = MessageInfo(desc["class"], fmt, rfmt, key_msg(self.name, name), header_tail(self._name_b, name.encode()),
                        CLASSES[desc["class"]])
        info.querier = self.session.declare_querier(info.key, consolidation=_NONE,
                                                    timeout=self.timeout + _GRACE)
        self._decls.append(info.querier)
        self._info[name] = info
        return info

    def _send(self, name: str, data: Any, timeout: float | None, parent: int,
              want: str | None) -> tuple[MessageInfo, zenoh.Session, bytes, bytes, float]:
        info = self._msginfo(name)
        if want is not None and info.cls != want:
            raise Refused(f"message {name!r} is a {info.cls} message, not a {want}", msg=name)
        try:
            body = info.fmt.encode(data) if info.fmt is not None else b""
        except DataError as e:
            raise DataError(f"message {name!r}: {e}") from e
        if info.fmt is None and data is not None:
            raise DataError(f"message {name!r} carries no data (no format), got {type(data).__name__}")
        if len(body) > self.max_payload:  # oversized: refused here
            self._check_size(f"the body of message {name!r}", body)
        t = self.timeout if timeout is None else timeout
        att = pack_fixed(info.code, next(self._ids), parent, int(t * 1000)) + info.tail
        return info, self.session, body, att, t

    def query(self, name: str, data: Any = None, timeout: float | None = None, *, parent: int = 0,
              arrays: Arrays = "list") -> Any:
        """Send query ``name`` and block until its reply (decoded) or a MessageError.
        ``arrays="numpy"``: the reply's arrays of numbers and booleans as read-only NumPy
        arrays (``Format.decode(data, arrays="numpy")``). ``data`` may hold NumPy arrays."""
        info, s, body, att, t = self._send(name, data, timeout, parent, "query")
        t0 = time.monotonic()
        if timeout is None:
            replies = info.querier.get(payload=body, attachment=att)
        else:
            replies = s.get(info.key, payload=body, attachment=att, timeout=t + _GRACE, consolidation=_NONE)
        for r in replies:
            if r.ok is not None:
                raw = r.ok.payload.to_bytes()
                return info.rfmt.decode(raw, arrays) if info.rfmt is not None else None
            err = parse_error_payload(r.result.payload.to_bytes())
            raise error_from_kind(err.get("kind", "error"), err.get("message", ""), msg=name,
                                  module=err.get("module", ""), data=err.get("data"))
        raise self._no_answer(name, t, time.monotonic() - t0)

    def _no_answer(self, name: str, t: float, waited: float) -> TcaError:
        """The error for a query that ended without any reply: central's deadline passed
        (Timeout), or zenoh ended it early because the connection to central dropped."""
        if waited < t:
            return NotConnected(f"query {name!r}: the connection to central at {self.address} was lost "
                                f"after {waited:.3g} s while the query was in flight (central restarted or "
                                "the link failed, or central is not there); it was not resent")
        return Timeout(f"query {name!r}: no answer from central at {self.address} within {t:.3g} s",
                       msg=name)

    def query_async(self, name: str, data: Any = None, timeout: float | None = None, *,
                    parent: int = 0, arrays: Arrays = "list") -> Pending:
        """Send query ``name`` without blocking; the returned Pending gives the reply
        (``arrays``: as for :meth:`query`)."""
        info, s, body, att, t = self._send(name, data, timeout, parent, "query")
        p = Pending()

        def on_reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                try:
                    raw = r.ok.payload.to_bytes()
                    p.set_result(info.rfmt.decode(raw, arrays) if info.rfmt is not None else None)
                except DataError as e:
                    p.set_error(e)
            else:
                err = parse_error_payload(r.result.payload.to_bytes())
                p.set_error(error_from_kind(err.get("kind", "error"), err.get("message", ""), msg=name,
                                             module=err.get("module", "")))

        t0 = time.monotonic()

        def on_done() -> None:
            if not p.done():
                p.set_error(self._no_answer(name, t, time.monotonic() - t0))

        cb = zenoh.handlers.Callback(on_reply, on_done, indirect=False)  # they only set an Event
        if timeout is None:
            info.querier.get(cb, payload=body, attachment=att)
        else:
            s.get(info.key, cb, payload=body, attachment=att, timeout=t + _GRACE, consolidation=_NONE)
        return p

    def inform(self, name: str, data: Any = None, *, parent: int = 0) -> None:
        """Send one-way message ``name``; returns once central accepted it."""
        info, s, body, att, t = self._send(name, data, None, parent, "inform")
        self._accepted(name, s, info.key, body, att)

    def broadcast(self, name: str, data: Any = None) -> None:
        """Send ``name`` to every subscriber; returns once central accepted it."""
        info, s, body, att, t = self._send(name, data, None, 0, "broadcast")
        self._accepted(name, s, info.key, body, att)

    def _accepted(self, name: str, s: zenoh.Session, key: str, body: bytes, att: bytes) -> None:
        for r in s.get(key, payload=body, attachment=att, timeout=5.0, consolidation=_NONE):
            if r.ok is not None:
                return
            err = parse_error_payload(r.result.payload.to_bytes())
            raise error_from_kind(err.get("kind", "error"), err.get("message", ""), msg=name)
        raise NotConnected(f"message {name!r}: central at {self.address} did not answer")

    # -- handling ------------------------------------------------------------------------
    def _on_handle(self, q: zenoh.Query) -> None:
        att = q.attachment
        try:
            h = unpack_header(att.to_bytes() if att is not None else b"")
        except ValueError as e:
            q.reply_err(error_payload("bad_request", f"module {self.name!r}: bad header: {e}"))
            q.drop()
            return
        handler = self._handlers.get(h.name)
        if handler is None:
            q.reply_err(error_payload("no_handler", f"module {self.name!r} has no handler for {h.name!r}"))
            q.drop()
            return
        if handler.inline:
            self._dispatch(q, h, handler)
        else:
            self._work.put((q, h, handler))

    def _worker(self) -> None:
        while True:
            item = self._work.get()
            if item is None:
                return
            self._dispatch(*item)

    def _dispatch(self, q: zenoh.Query, h: Any, handler: _Handler) -> None:
        ctx = None
        try:
            pl = q.payload
            raw = pl.to_bytes() if pl is not None else b""
            data = handler.fmt.decode(raw, handler.arrays) if handler.fmt is not None else None
            if h.parent:
                set_current_node(h.parent)  # messages sent from the handler belong to this node
            if handler.wants_ctx or h.cls in _TASK_CODES:
                ctx = Context(h.name, h.sender, h.id, h.parent,
                              time.monotonic() + (h.timeout_ms or 0) / 1000.0, self,
                              node=h.parent if h.cls in _TASK_CODES else 0)
                if ctx.node:
                    self._active[ctx.node] = ctx
            if handler.wants_ctx:
                out = handler.fn(data, ctx)
            else:
                out = handler.fn(data)
            if handler.rfmt is not None:
                body = handler.rfmt.encode(out)
            else:
                body = b""
            if len(body) > self.max_payload:  # oversized: handler_failed, not sent
                self._check_size(f"the reply to {h.name!r}", body)
            q.reply(self._handle_key, body)
        except MessageError as e:
            q.reply_err(error_payload(e.kind, f"{e}", module=self.name, data=e.data))
        except Exception as e:
            log.exception("handler %s of module %s failed", h.name, self.name)
            q.reply_err(error_payload("handler_failed", f"{type(e).__name__}: {e}", module=self.name))
        finally:
            q.drop()
            if h.parent:
                set_current_node(0)
            if ctx is not None and ctx.node:
                self._active.pop(ctx.node, None)

    def _on_control(self, sample: zenoh.Sample) -> None:
        """Central suspends, resumes or kills a node whose handler runs here."""
        try:
            doc = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        ctx = self._active.get(int(doc.get("node", 0)))
        if ctx is None:
            return
        op = doc.get("op")
        if op == "suspend":
            ctx.suspended.set()
        elif op == "resume":
            ctx.suspended.clear()
        elif op == "kill":
            ctx.killed.set()

