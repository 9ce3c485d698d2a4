"""Central control: the zenoh router session that every message passes through.

Central decides when, and by which module, each message is handled. A message from a
module arrives as a zenoh query on ``tca/central/by/<module>/msg/<name>`` (the key names
who sends it: its header must agree, PROTOCOL.md §2); central checks it
against the message's definition and format, puts it in the queue of the handler's
resource, and forwards it (asynchronously, never blocking) as a query to the handler
module's ``tca/handle/<module>`` queryable when the resource has capacity. The
handler's answer goes back to the sender; every message is logged.

Lifecycle: ``Central(...)`` does no I/O; ``start()`` opens the router session and the
database; ``wait()`` blocks until ``stop()`` (idempotent, safe from a signal handler);
``close()`` stops everything (idempotent, also after ``stop()``). It is a context manager.
The task layer (router/tasks.py) gets central as a :class:`router.dispatch.Dispatcher`
and uses nothing else of it. Central declares a
liveliness token ``tca/central/alive/<epoch>`` (a new epoch each start) once it is
ready, so modules see it restart and register again.

The session (router/transport.py) is native when the Rust extension router/_native is
built: then the plain case of a query, inform or broadcast (a handler with a free slot,
nobody queued, data that fits) is routed in Rust without entering Python, and every
other message comes to ``_on_message`` here. Python keeps the rules; the lane shares
each resource's slot counter (``Resource.cell``) and writes the same log rows.

Access (router/access.py): with an access policy, central's router authenticates every
session (user/password) and applies the policy's ACL, which lets a login use only the
``by/<name>`` keys of the names it may run as; registration is a challenge-response and
yields a session token that only that module's key accepts; router/authority.py decides
what the module may do (task nodes, resources, names, blackboard writes). Limits on
every request and on queued memory: router/limits.py.
"""
from __future__ import annotations

import itertools
import json
import logging
import os
import queue
import re
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from tca.blackboard.board import compile_pattern
from tca.blackboard.errors import BlackboardError
from tca.blackboard.limits import short
from tca.errors import DataError, Denied, Refused, TcaError
from tca.protocol import (FLAG_LOG_DATA, HANDLER_KINDS, PROTOCOL_VERSION, Header, error_payload,
                              header_tail, key_central_alive, key_control, module_of_key, pack_fixed,
                              parse_error_payload, router_config, unpack_header)
from tca import settings
from tca.settings import DEFAULT_TIMEOUT  # seconds, when a sender gives none (defined once, for the SDK too)
from tca.tap import key_tap, pack_record

from .access import NONCE_TTL, OPEN, AccessPolicy, Nonces
from .limits import (ALIVE_DEADLINE, DEFAULT_MAX_MODULES, DEFAULT_MAX_PAYLOAD, DEFAULT_MAX_QUEUE,
                     DEFAULT_MAX_QUEUE_BYTES, DEFAULT_MAX_REQUEST, MAX_DEFINITIONS, MAX_FORMATS_PER_MODULE,
                     MAX_INSTANCE_CHARS, MAX_LANG_CHARS, MAX_MESSAGES_PER_MODULE, MAX_RESOURCES_PER_MODULE,
                     MAX_TAPS, MAX_TAPS_PER_MODULE, ByteBudget, env_limit)
from .authority import DECIDE_PREFIX, Authority
from .bbservice import BlackboardService
from .control import ControlThread
from .job import Job
from .msglog import LogRetention, MessageLog
from .registry import MessageDef, Registry, Resource
from .retention import Retention
from .routes import RouteSync
from .tasks import TaskLayer
from .transport import ConfigPairs, open_router

__all__ = ["Central", "DbInUse", "DEFAULT_TIMEOUT", "DEFAULT_MAX_QUEUE", "DEFAULT_MAX_PAYLOAD", "lock_path"]


class DbInUse(RuntimeError):
    """Another central owns this database file (its lock file is held), or the file's
    directory does not exist: central refuses to start on it."""


def lock_path(db: str) -> str:
    """The lock file a central holds (fcntl.flock) for its whole life: ``<db>.central.lock``
    beside the database. Not a POSIX lock on the SQLite file itself: closing any descriptor
    of that file would drop SQLite's own locks."""
    return os.path.abspath(db) + ".central.lock"


def _lock_db(db: str) -> int | None:
    """Take ``db``'s central lock; the descriptor to keep open (None for ":memory:").
    :class:`DbInUse` if the directory is missing or another central holds the lock."""
    db = os.fspath(db)
    if db == ":memory:" or db.startswith("file:"):
        return None
    import fcntl

    folder = os.path.dirname(os.path.abspath(db))
    if not os.path.isdir(folder):
        raise DbInUse(f"cannot use the database {db}: its directory {folder} does not exist "
                      "(create it, or give --db a path in an existing directory)")
    path = lock_path(db)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise DbInUse(f"cannot create the lock file {path} for the database {db}: {e.strerror} "
                      "(give --db a path in a writable directory)") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        try:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
        finally:
            os.close(fd)
        raise DbInUse(f"another central (pid {holder}) is using the database {os.path.abspath(db)} "
                      f"(it holds {path}); stop it, or give this one another --db") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    return fd

log = logging.getLogger("tca.central")
_INSTANCE = re.compile(rf"[A-Za-z0-9_.-]{{0,{MAX_INSTANCE_CHARS}}}")
_LANG = re.compile(rf"[A-Za-z0-9+#._-]{{0,{MAX_LANG_CHARS}}}")

_BY = "tca/central/by/"          # + <module>/msg/<name>, /ctl/<op>, /bb/<op>, /task/<op> (PROTOCOL.md §2)
_ANONYMOUS_CTL = frozenset({"ping", "describe", "modules"})  # tca/central/ctl/<op>: no identity needed
_FORWARD_TIMEOUT = 3600.0  # the longest zenoh timeout of a forward (task handlers run up to an hour)

# -- limits: every request does bounded work, memory stays bounded (router/limits.py) ----------
# A message that would make a resource's queue longer than max_queue, or the bytes waiting
# in all queues more than max_queue_bytes, is refused (kind "refused", "... queue is full"):
# the sender backs off, central's memory stays bounded. The same limits bound the
# blackboard/task request queue. A request whose body (or attachment) is larger than
# max_payload (a JSON request: max_request) is refused with bad_data before any other work.
# Per central: Central(max_queue=, ...), else $TCA_MAX_QUEUE, $TCA_MAX_QUEUE_BYTES,
# $TCA_MAX_PAYLOAD, $TCA_MAX_REQUEST, $TCA_MAX_MODULES.
_limit = env_limit
MAX_ALIVE_TOKENS = 100_000  # liveliness tokens remembered before their module registers
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # names a format text may refer to
NO_REPLY_GRACE = 1.0  # s a delivery that ended without a reply waits for its module's token to go (§8)


def _names(specs: Any) -> list[str]:
    """The string ``name`` fields of a registration's list of message or resource specs."""
    return [x["name"] for x in specs or [] if isinstance(x, dict) and isinstance(x.get("name"), str)]


@dataclass(eq=False, slots=True)
class Tap:
    """A module's tap (PROTOCOL.md §16): copies of routed messages whose name matches
    ``pattern`` go to ``key``."""

    id: int
    module: str
    instance: str
    pattern: str
    match: Callable[[str], bool]
    replies: bool
    key: str

    def to_json(self) -> dict[str, Any]:
        return {"tap": self.id, "key": self.key, "module": self.module, "pattern": self.pattern,
                "replies": self.replies}


class Central:
    """The central control. ``listen`` is a zenoh endpoint such as tcp/127.0.0.1:7447."""

    def __init__(self, listen: str = "tcp/127.0.0.1:7447", db: str = "tca.db", *,
                 log_data: bool = False, max_queue: int | None = None,
                 max_payload: int | None = None, access: AccessPolicy | None = None,
                 native: bool | None = None, tls: Any = None, max_queue_bytes: int | None = None,
                 max_request: int | None = None, max_modules: int | None = None,
                 log_retention: LogRetention | None = None) -> None:
        self.listen = listen
        self.log_retention = log_retention or LogRetention()  # [log.retention]: the message log's size
        self.tls = tls  # router.tls.TlsConfig: certificates for a tls/ listen endpoint (PROTOCOL.md §14)
        self.native = native  # None: $TCA_NATIVE, else native when built (router/transport.py)
        self.access = access or OPEN
        self.epoch = uuid.uuid4().hex[:12]
        self._tokens: dict[str, tuple[str, str]] = {}  # session token -> (module, user); secured only
        self._nonces = Nonces()                         # registration challenges (secured only)
        self._alive: set[tuple[str, str]] = set()       # (module, instance) with a live token (§14.5)
        self._users_file: Path | None = None
        self.max_queue = _limit(max_queue, "TCA_MAX_QUEUE", DEFAULT_MAX_QUEUE)        # reliability limits
        self.max_payload = _limit(max_payload, "TCA_MAX_PAYLOAD", DEFAULT_MAX_PAYLOAD)  # (see above)
        self.max_request = min(self.max_payload, _limit(max_request, "TCA_MAX_REQUEST", DEFAULT_MAX_REQUEST))
        self.max_queue_bytes = _limit(max_queue_bytes, "TCA_MAX_QUEUE_BYTES", DEFAULT_MAX_QUEUE_BYTES)
        self.max_modules = _limit(max_modules, "TCA_MAX_MODULES", DEFAULT_MAX_MODULES)
        self.bb_bytes = ByteBudget(self.max_queue_bytes)  # bytes of blackboard/task requests waiting
        self.db_path = db
        self.log_data = log_data
        self.registry = Registry(queue_budget=ByteBudget(self.max_queue_bytes))
        self.authority = Authority(self)  # who may act on what (router/authority.py)
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self._session: Any = None  # router/transport.py: the native or the zenoh-python session
        self._decls: list[Any] = []
        self._log: MessageLog | None = None
        self._stop = threading.Event()
        self._later: queue.SimpleQueue = queue.SimpleQueue()  # jobs whose get ended without a reply
        self._threads: list[threading.Thread] = []
        self._control: ControlThread | None = None  # the control thread: the board, task steps, timers
        self.tasks: TaskLayer | None = None  # the task layer (router/tasks.py), started with central
        self.task_retention: Retention | None = None  # [tasks.retention]; None: the defaults
        self._closed = False
        self.started_at = 0.0
        self._db_lock: int | None = None  # the descriptor holding <db>.central.lock (see lock_path)
        self.stats = {"received": 0, "forwarded": 0, "errors": 0, "refused_full": 0, "refused_large": 0}
        # taps (PROTOCOL.md §16): the hot path reads only _tapping while there is none
        self._taps: dict[int, Tap] = {}
        self._tap_ids = itertools.count(1)
        self._tapping = False
        self._tapmap: dict[str, tuple[Tap, ...]] = {}  # message name -> matching taps (a cache)

    # -- lifecycle ------------------------------------------------------------------
    def start(self) -> "Central":
        self.started_at = time.time()
        if self._db_lock is None:
            self._db_lock = _lock_db(self.db_path)  # before the port: a second central fails fast
        try:
            return self._start()
        except BaseException:
            self._release_db()
            raise

    def _release_db(self) -> None:
        fd, self._db_lock = self._db_lock, None
        if fd is not None:
            os.close(fd)  # closing the descriptor drops the flock

    def _start(self) -> "Central":
        conf = router_config(self.listen, ConfigPairs())
        if self.tls is not None:
            self.tls.apply_router(conf)
        self._users_file = self.access.apply(conf, Path(os.path.abspath(self.db_path)).parent)
        try:
            self._session = open_router(conf, self.native)
        finally:
            self._forget_users_file()  # zenoh read it at open
        s = self._session
        self.registry.new_cell = s.new_cell
        self._routes = RouteSync(self.registry, s.lane)  # the fast lane's table, kept in step
        self._control = ControlThread(self.db_path, BlackboardService(self).handle, self._publish)
        log_conn = sqlite3.connect(self.db_path, check_same_thread=False, timeout=10.0)
        log_conn.execute("PRAGMA journal_mode=WAL")
        log_conn.execute("PRAGMA synchronous=NORMAL")
        self._log = MessageLog(log_conn, self.log_retention)
        self._control.start()
        self.tasks = TaskLayer(self, self.task_retention)
        # Everything a registered module may use is declared before ctl (register, ping), so
        # that a module (or a readiness probe) that got an answer from ctl finds it all.
        self._decls += [
            s.declare_queryable(_BY + "*/bb/*", self._gated(self._control.on_query, True)),
            s.declare_queryable(_BY + "*/task/*", self._gated(self._on_task, True)),
            s.declare_queryable(_BY + "*/msg/*", self._on_message) if s.lane is None else
            s.lane.lane_start(self._on_message, self.repump, DEFAULT_TIMEOUT, self.max_payload, self.max_queue,
                              self.log_data),
            s.alive_subscriber("tca/alive/**", self._on_alive),
        ]
        # Protocol-1 keys: answered with the version-2 key to use, never served.
        self._decls += [s.declare_queryable(f"tca/central/{k}/*", self._on_v1) for k in ("msg", "bb", "task")]
        if settings.raw("TCA_BENCH_FORWARDER"):
            self._decls.append(s.declare_queryable("tca/central/bench/forward", self._bench_forward))
        for target in (self._sweeper, self._log_writer, self._event_loop):
            t = threading.Thread(target=target, name=f"central-{target.__name__}", daemon=True)
            t.start()
            self._threads.append(t)
        self._decls.append(s.declare_queryable(_BY + "*/ctl/*", self._gated(self._on_ctl, False)))
        self._decls.append(s.declare_queryable("tca/central/ctl/*", self._gated(self._on_ctl, False)))
        # Last: modules that see this token register (again), so everything must be ready.
        self._decls.append(s.token(key_central_alive(self.epoch)))
        log.info("central listening on %s, db %s, epoch %s, access %s, %s session", self.listen, self.db_path,
                 self.epoch, f"locked down by {self.access.source}" if self.access.enabled else "open", s.backend)
        return self

    def _forget_users_file(self) -> None:
        if self._users_file is not None:
            try:
                self._users_file.unlink()
            except OSError:
                pass
            self._users_file = None

    # -- identity (access policy) ---------------------------------------------------------------
    def identify(self, key: str, req: dict[str, Any]) -> str:
        """The module a blackboard/task/control request acts for: the ``<module>`` of its
        key ``tca/central/by/<module>/...`` (PROTOCOL.md §2), never a field of the request;
        it is written into ``req["_module"]`` for the layers below. Secured: the request's
        session token must be the one that module earned at registration; :class:`Denied`
        otherwise."""
        who = module_of_key(key)
        if who is None:
            raise Denied(f"central: a request on {key} names no module (send on tca/central/by/<module>/...)")
        if self.access.enabled:
            owner = self._tokens.get(str(req.get("_token", "")))
            if owner is None or owner[0] != who:
                why = "a token of another module" if owner is not None else "no valid session token"
                raise Denied(f"request as {who!r} with {why}: central's access policy needs the token it "
                             "gave that module at registration (connect a Module with user and password)",
                             module=who)
        req["_module"] = who
        return who

    def user_of(self, module: str) -> str | None:
        """The access-policy user a registered module runs under (None when open)."""
        info = self.registry.modules.get(module)
        return info.user if info is not None else None

    def stop(self) -> None:
        """Ask central to stop: :meth:`wait` returns. Idempotent, and safe from a signal
        handler or another thread; :meth:`close` (after ``wait``) releases everything."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """Whether :meth:`stop` or :meth:`close` was called."""
        return self._stop.is_set()

    def close(self) -> None:
        """Stop central and release everything (threads, session, database). Idempotent;
        it may follow :meth:`stop`."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._decls.clear()
        if self._control is not None:
            self._control.close()
        if self._session is not None:
            self._session.close()
            self._drain_lane_log()
            self._session = None
        if self._log is not None:
            self._log.flush()
        self._forget_users_file()
        self._release_db()

    def __enter__(self) -> "Central":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait(self) -> None:
        """Block until stop() or close() is called from another thread or a signal handler."""
        while not self._stop.wait(0.5):
            pass

    @property
    def session(self) -> Any:
        """Central's router session (router/transport.py): ``put``, ``get``, ..."""
        assert self._session is not None, "central is not started"
        return self._session

    @property
    def control(self) -> ControlThread:
        """Central's control thread (router/control.py): the board, task steps, timers."""
        assert self._control is not None, "central is not started"
        return self._control

    # -- the task layer's dispatcher (router/dispatch.py) ---------------------------------------
    def dispatch(self, job: Job) -> None:
        """Send a job to its handler: queued at its resource, forwarded when it has room."""
        self._submit(job)

    def tell(self, module: str, doc: dict[str, Any]) -> None:
        """Put a control message to a module (``{"op": "kill", "node": 12}``)."""
        self.session.put(key_control(module), json.dumps(doc).encode())

    def handled_messages(self) -> set[str]:
        """The names of the messages some registered module handles now (registration binds
        handlers under central's lock: a consistent view)."""
        with self._lock:
            return {name for name, hs in self.registry.handlers.items() if hs}

    def _publish(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    @property
    def _lane(self) -> Any:
        """The native session's fast lane, or None (zenoh-python, or not started)."""
        return self._session.lane if self._session is not None else None

    @property
    def backend(self) -> str:
        """``native`` (the Rust session and fast lane) or ``python`` (zenoh-python)."""
        return self._session.backend if self._session is not None else "none"

    # -- routing: the hot path ------------------------------------------------------------
    def _on_message(self, query: Any) -> None:
        t0 = time.perf_counter()
        self.stats["received"] += 1
        att = query.attachment
        pl = query.payload
        if self._too_big(query, pl, att):  # oversized: refused before any other work
            return
        raw_att = bytes(att) if att is not None else b""
        try:
            header = unpack_header(raw_att)
        except ValueError as e:
            self._reply_error(query, "bad_request", f"central: bad message header on {query.key_expr}: {e}")
            return
        key = str(query.key_expr)
        if key != f"{_BY}{header.sender}/msg/{header.name}":
            who = module_of_key(key) or "unauthenticated"
            if key.endswith("/msg/" + header.name) and who != header.sender:
                text = (f"central: message {header.name!r} came on {who!r}'s key {key} but its header names "
                        f"sender {header.sender!r}: a module sends only as itself")
                self.log_denied(f"msg.{header.name}", who, text)
                self._reply_error(query, "denied", text, msg=header.name, to_log=False)
            else:
                self._reply_error(query, "bad_request", f"central: the key {key} does not name the message of "
                                                        f"the header ({header.name!r})")
            return
        mdef = self.registry.messages.get(header.name)
        if mdef is None:
            self._reply_error(query, "unknown_message",
                              f"unknown message {header.name!r} from {header.sender!r}: no module defined it",
                              msg=header.name)
            return
        payload = bytes(pl) if pl is not None else b""
        fmt = mdef.format
        if fmt is not None or payload:
            try:
                if fmt is None:
                    raise DataError(f"message {mdef.name!r} carries no data but {len(payload)} bytes came")
                fmt.check(payload)
            except DataError as e:
                self._reply_error(query, "bad_data",
                                  f"message {mdef.name!r} from {header.sender!r}: data does not fit "
                                  f"format {mdef.format_text!r}: {e}", msg=mdef.name)
                return
        timeout = header.timeout_ms / 1000.0 if header.timeout_ms else DEFAULT_TIMEOUT
        cls = mdef.cls
        handlers = self.registry.handlers.get(mdef.name)
        if not handlers:
            self._reply_error(query, "no_handler",
                              f"message {mdef.name!r} from {header.sender!r}: no module handles it now",
                              msg=mdef.name)
            return
        received = time.time()
        if cls in ("goal", "command"):  # the task layer makes a node and answers with its id
            full = self._bb_full()  # bounded queues: the task layer's queue too
            if full is not None:
                self._reply_error(query, "refused", f"message {mdef.name!r} from {header.sender!r}: {full}",
                                  msg=mdef.name)
                return
            tasks, control = self.tasks, self.control
            assert tasks is not None
            control.submit(lambda: tasks.new_message(query, mdef, header, payload))
            return
        if cls == "query":
            self._submit(Job(query, mdef, header, handlers[0], None, payload, received, t0,
                             t0 + timeout, raw_att))
            return
        # inform, broadcast (and the task classes until the task layer owns them): accepted now
        targets = handlers if cls == "broadcast" else handlers[:1]
        fulls = [self._queue_full(m, mdef, len(payload)) for m in targets]  # bounded queues: refuse before accepting
        if all(fulls):  # (a broadcast is refused only if no subscriber has room; full copies are dropped)
            self.stats["refused_full"] += 1
            self._reply_error(query, "refused", f"message {mdef.name!r} from {header.sender!r}: {fulls[0]}",
                              msg=mdef.name, module=targets[0])
            return
        query.reply(query.key_expr, b"")
        query.drop()
        for module in targets:
            self._submit(Job(None, mdef, header, module, None, payload, received, t0,
                             t0 + timeout, raw_att))

    def _submit(self, job: Job) -> None:
        full = None
        with self._lock:
            res = self.registry.resource_of(job.module, job.mdef.name)
            if res is None:
                start = None
            else:
                job.resource = res
                job.id = next(self._ids)
                if (res.reserved_by is None or job.header.sender == res.reserved_by) and res.cell.take_if_free():
                    job.state = "running"
                    start = [job]
                elif len(res.queue) >= self.max_queue or not res.enqueue(job):  # bounded: refuse, not grow
                    full = self._full_text(res)
                    res.refused += 1
                    self.stats["refused_full"] += 1
                else:
                    job.state = "queued"
                    start = self._pump(res) if res.in_use < res.capacity else None
        if res is None:
            self._finish(job, "no_handler", f"message {job.mdef.name!r}: module {job.module!r} is gone")
            return
        if full is not None:
            self._finish(job, "refused", f"message {job.mdef.name!r} from {job.header.sender!r}: {full}")
            return
        if self._tapping:
            self._tap_sent(job)
        for j in start or ():
            self._launch(j)

    # -- reliability limits: bounded queues, oversized payloads (see DEFAULT_MAX_QUEUE) ------------
    def _queue_full(self, module: str, mdef: MessageDef, size: int = 0) -> str | None:
        """The refusal text if the queue of ``module``'s resource for ``mdef`` is full, else None."""
        res = self.registry.resource_of(module, mdef.name)
        budget = self.registry.queue_budget
        if res is None or (len(res.queue) < self.max_queue and (budget.used == 0 or
                                                               budget.used + size <= budget.limit)):
            return None
        return self._full_text(res)

    def _full_text(self, res: Resource) -> str:
        budget = self.registry.queue_budget
        if len(res.queue) < self.max_queue:
            return (f"resource {res.name!r} cannot queue more: {budget.used} bytes wait in central's queues; the "
                    f"limit is {budget.limit} bytes (TCA_MAX_QUEUE_BYTES), retry later")
        return (f"resource {res.name!r} queue is full ({len(res.queue)} waiting); the limit is "
                f"{self.max_queue} (TCA_MAX_QUEUE), retry later")

    def _bb_full(self) -> str | None:
        """The refusal text if the blackboard/task request queue is full, else None."""
        n = self._control.pending() if self._control is not None else 0
        if n < self.max_queue:
            return None
        self.stats["refused_full"] += 1
        return f"the blackboard queue is full ({n} waiting); the limit is {self.max_queue} (TCA_MAX_QUEUE), retry later"

    def _too_big(self, query: Any, pl: Any, att: Any, limit: int | None = None) -> bool:
        """Refuse (bad_data) a request whose body or attachment exceeds ``limit`` (default
        max_payload); True if refused."""
        size = max(len(pl) if pl is not None else 0, len(att) if att is not None else 0)
        limit = self.max_payload if limit is None else limit
        if size <= limit:
            return False
        self.stats["refused_large"] += 1
        key = str(query.key_expr)
        ctx: dict[str, Any] = {"msg": key.rsplit("/", 1)[-1]} if key.startswith(_BY) and "/msg/" in key else {}
        setting = "TCA_MAX_PAYLOAD" if limit == self.max_payload else "TCA_MAX_REQUEST"
        self._reply_error(query, "bad_data", f"central: the request on {key} is {size} bytes, over the "
                                             f"limit of {limit} bytes ({setting}); refused unread", **ctx)
        return True

    def _gated(self, fn: Any, queued: bool) -> Any:
        """``fn`` behind the JSON request limit (and, if ``queued``, the blackboard queue's
        length and byte limits: the bytes are taken here and given back by whoever handles
        the request, ``bb_done``)."""
        def gate(query: Any) -> None:
            pl = query.payload
            if self._too_big(query, pl, query.attachment, self.max_request):
                return
            if queued:
                full = self._bb_full()
                if full is None and not self.bb_bytes.take(len(pl) if pl is not None else 0):
                    full = (f"the blackboard queue holds {self.bb_bytes.used} bytes of requests; the limit is "
                            f"{self.bb_bytes.limit} (TCA_MAX_QUEUE_BYTES), retry later")
                if full is not None:
                    self._reply_error(query, "refused", f"central: {full}")
                    return
            fn(query)
        return gate

    def bb_done(self, query: Any) -> None:
        """A queued blackboard/task request was handled: its bytes leave the queue."""
        pl = query.payload
        self.bb_bytes.give(len(pl) if pl is not None else 0)

    def _forward(self, job: Job) -> None:
        info = self.registry.modules.get(job.module)
        if job.resource is None:
            info = None
        remaining = job.deadline - time.perf_counter()
        if info is None or remaining <= 0:
            if info is None:
                self._finish(job, "module_died", f"message {job.mdef.name!r}: module {job.module!r} is gone")
            else:
                self._finish(job, "timeout", f"message {job.mdef.name!r} to {job.module!r}: timed out "
                                             "while waiting in the queue of resource "
                                             f"{job.resource.name if job.resource else '?'!r}")
            return
        info.in_flight.add(job)
        att = job.attachment  # the sender's header goes on unchanged (see PROTOCOL.md)
        self.stats["forwarded"] += 1

        def on_reply(reply: Any, job: Job = job) -> None:
            if job.state == "done":
                return
            ok = reply.ok
            if ok is not None:
                if len(ok.payload) > self.max_payload:  # oversized reply: refused unread (reliability limits)
                    self.stats["refused_large"] += 1
                    self._finish(job, "handler_failed", f"message {job.mdef.name!r}: the reply of {job.module!r} "
                                 f"is {len(ok.payload)} bytes, over the limit of {self.max_payload} bytes "
                                 "(TCA_MAX_PAYLOAD)")
                    return
                body = bytes(ok.payload)
                job.reply_size = len(body)
                rfmt = job.mdef.reply_format
                if job.query is not None and rfmt is not None:
                    try:
                        rfmt.check(body)
                    except DataError as e:
                        self._finish(job, "handler_failed",
                                     f"message {job.mdef.name!r}: the reply of {job.module!r} does not fit "
                                     f"reply format {job.mdef.reply_format_text!r}: {e}")
                        return
                self._finish(job, "ok", None, body)
            else:
                raw = bytes(reply.err.payload)
                err = parse_error_payload(raw)
                kind, said = err.get("kind", "handler_failed"), err.get("message", "")
                if not isinstance(kind, str):
                    kind = json.dumps(kind)
                if not isinstance(said, str):
                    said = json.dumps(said)
                if kind == "timeout" and not raw.lstrip().startswith(b"{"):  # zenoh's own bare "Timeout"
                    text = (f"message {job.mdef.name!r} to {job.module!r}: no answer within "
                            f"{(job.deadline - job.t0):.3g} s")
                elif kind == "timeout":  # the handler's own: its text goes on (PROTOCOL.md §12)
                    text = f"message {job.mdef.name!r}: handler {job.module!r} answered timeout: {said}"
                elif kind in HANDLER_KINDS:
                    text = f"message {job.mdef.name!r}: handler {job.module!r} failed: {said}"
                else:  # a kind a handler may not send (§7): handler_failed, its text kept
                    why = "" if kind == "error" else (f" (it answered kind {kind!r}, which a handler may not "
                                                      "send: PROTOCOL.md §7)")
                    kind = "handler_failed"
                    text = f"message {job.mdef.name!r}: handler {job.module!r} failed: {said}{why}"
                self._finish(job, kind, text, data=err.get("data"))

        def on_done(job: Job = job) -> None:
            # May run inside zenoh's teardown of a dead module's link: never call into zenoh
            # from here; hand over to central's event thread.
            if job.state != "done":
                self._later.put(job)

        try:
            # The zenoh timeout is the job's own deadline (plus a grace): zenoh keeps a get's
            # state until its timeout, so a long fixed one made central grow per message (K10).
            self.session.get(info.key, on_reply, on_done, payload=job.payload, attachment=att,
                             timeout=min(remaining, _FORWARD_TIMEOUT) + 0.5)
        except Exception as e:  # zenoh refused (session closing): fail the job, never the router
            self._finish(job, "error", f"message {job.mdef.name!r}: central could not forward to "
                                       f"{job.module!r}: {e}")

    def _finish(self, job: Job, outcome: str, error: str | None, body: bytes = b"",
                data: Any = None) -> None:
        """Answer the sender, free the resource, start the next waiting job, log."""
        with self._lock:
            if job.state == "done":
                return
            state, job.state = job.state, "done"
            info = self.registry.modules.get(job.module)
            if info is not None:
                info.in_flight.discard(job)
            nxt: list[Job] = []
            res = job.resource
            if res is not None and state == "queued":
                res.dequeue(job)
            elif res is not None and state == "running":
                res.cell.release(True)
                if res.queue:
                    nxt = self._pump(res)
        q = job.query
        if q is not None:
            job.query = None
            try:
                if outcome == "ok":
                    q.reply(self.session.reply_key(job.header.sender, job.mdef.name), body)
                else:
                    ctx: dict[str, Any] = {"msg": job.mdef.name, "module": job.module}
                    if data is not None:
                        ctx["data"] = data
                    q.reply_err(error_payload(outcome, error or outcome, **ctx))
                q.drop()
            except Exception:  # the sender's query is gone; nothing to answer
                pass
        if outcome != "ok":
            self.stats["errors"] += 1
            log.debug("%s", error)
        if self._tapping:
            self._tap_done(job, outcome, error, body)
        lg = self._log
        if lg is not None:
            lg.append((job.received, job.mdef.cls, job.mdef.name, job.header.sender, job.module, outcome,
                       (time.perf_counter() - job.t0) * 1000.0, len(job.payload), job.reply_size,
                       job.header.parent, error,
                       job.payload if (self.log_data or job.header.flags & FLAG_LOG_DATA) else None))
        hook = job.hook
        if hook is not None:
            hook(outcome, body, error, data)
        for j in nxt or ():
            self._launch(j)

    def _on_task(self, query: Any) -> None:
        key = str(query.key_expr)
        op = key.rsplit("/", 1)[-1]
        try:
            req = json.loads(bytes(query.payload)) if query.payload is not None else {}
            if not isinstance(req, dict):
                raise ValueError("the request body must be a JSON object")
            self.identify(key, req)
        except Denied as e:
            self.bb_done(query)
            self.log_denied(f"task.{op}", module_of_key(key) or "unauthenticated", str(e))
            query.reply_err(error_payload(e.kind, str(e)))
            query.drop()
            return
        except (ValueError, RecursionError) as e:
            self.bb_done(query)
            query.reply_err(error_payload("bad_request", f"central: bad task request {op}: {e!r}"[:500]))
            query.drop()
            return
        if op in ("reserve", "release"):
            self.bb_done(query)
            try:
                out = self._reserve(req, op == "reserve")
                query.reply(query.key_expr, json.dumps(out).encode())
            except Denied as e:
                self.log_denied(f"task.{op}", str(req["_module"]), str(e))
                query.reply_err(error_payload(e.kind, str(e)))
            except TcaError as e:
                query.reply_err(error_payload(getattr(e, "kind", "refused"), str(e)))
            query.drop()
            return

        tasks = self.tasks
        assert tasks is not None

        def run() -> Any:
            self.bb_done(query)
            return tasks.task_op(query, op, req)

        self.control.submit(run)

    def _reserve(self, req: dict[str, Any], reserve: bool) -> dict[str, Any]:
        """A module reserves a resource: messages from others wait until it releases it."""
        who = str(req["_module"])  # set by identify() from the key
        start: list[Job] = []
        with self._lock:
            res = self.registry.resources.get(str(req.get("resource")))
            if res is None:
                raise Refused(f"{who}: no resource named {req.get('resource')!r}")
            self.authority.check_reserve(who, res, reserve)
            if reserve:
                if res.reserved_by not in (None, who):
                    raise Refused(f"{who}: resource {res.name!r} is reserved by {res.reserved_by!r}")
                res.reserved_by = who
            else:
                if res.reserved_by not in (None, who) and not self.authority.is_operator(who):
                    raise Refused(f"{who}: resource {res.name!r} is reserved by {res.reserved_by!r}, not by {who!r}")
                res.reserved_by = None
                start = self._pump(res)
        for j in start:
            self._launch(j)
        return {"resource": res.name, "reserved_by": res.reserved_by}

    def _pump(self, res: Resource, chosen: Job | None = None) -> list[Job]:
        """Jobs that may start on ``res`` now (lock held).

        FIFO among the eligible ones (not held back by another module's reservation, nor
        by the suspension of their task node) — unless a module registered a decision
        handler for the resource (message ``tca.decide.<resource>``) and two or more
        wait: then a decision job asks it which one, holding the slot meanwhile."""
        out: list[Job] = []
        while res.queue and res.in_use < res.capacity:
            eligible = [j for j in res.queue if (res.reserved_by is None or j.header.sender == res.reserved_by)
                        and not j.held]
            if not eligible:
                break
            if chosen is not None and chosen in eligible:
                pick, chosen = chosen, None
            elif len(eligible) >= 2 and not res.deciding and self.registry.handlers.get(DECIDE_PREFIX + res.name):
                if not res.cell.try_acquire():  # the slot waits for the decision
                    break
                res.deciding = True
                out.append(self._decision_job(res, eligible))
                break
            else:
                pick = eligible[0]
            if not res.cell.try_acquire():  # the fast lane took the free slot meanwhile
                break
            res.dequeue(pick)
            pick.state = "running"
            out.append(pick)
        return out

    def _decision_job(self, res: Resource, eligible: list[Job]) -> Job:
        name = DECIDE_PREFIX + res.name
        mdef = self.registry.messages[name]
        now = time.perf_counter()
        cands = []
        for j in eligible:
            c: dict[str, Any] = {"id": j.id, "msg": j.mdef.name, "class": j.mdef.cls, "sender": j.header.sender,
                                 "waited_s": round(now - j.t0, 4), "node": j.node or None}
            try:
                c["data"] = j.mdef.format.decode(j.payload) if j.mdef.format is not None else None
            except DataError:
                c["data"] = None
            if j.node and self.tasks is not None:
                c.update(self.tasks.decision_context(j.node))
            cands.append(c)
        payload = mdef.format.encode(json.dumps({"resource": res.name, "candidates": cands}, default=str)) \
            if mdef.format is not None else b""
        hdr = Header(mdef.code, 0, "central", name)
        att = pack_fixed(mdef.code, 0, 0, 10000) + header_tail(b"central", name.encode())
        job = Job(None, mdef, hdr, self.registry.handlers[name][0], None, payload, time.time(), now,
                  now + 10.0, att)
        job.hook = lambda outcome, body, error, data, res=res, job=job: self._decided(res, job, outcome, body, error)
        return job

    def _decided(self, res: Resource, djob: Job, outcome: str, body: bytes, error: str | None) -> None:
        choice, reason = None, ""
        if outcome == "ok":
            try:
                text = djob.mdef.reply_format.decode(body) if djob.mdef.reply_format is not None else "{}"
                doc = json.loads(text)
                choice, reason = doc.get("choice"), str(doc.get("reason", ""))
            except (DataError, ValueError, AttributeError):
                reason = "the decision could not be read; FIFO"
        else:
            reason = f"the decision failed ({error}); FIFO"
        with self._lock:
            res.deciding = False
            res.cell.release(False)
            chosen = next((j for j in res.queue if j.id == choice), None)
            jobs = self._pump(res, chosen)
        lg = self._log
        if lg is not None:
            lg.append((time.time(), "decision", djob.mdef.name, "central", djob.module, "chose",
                       None, 0, 0, 0, f"resource {res.name}: chose {choice} ({reason})", None))
        tasks = self.tasks
        if chosen is not None and chosen.node and tasks is not None:
            nid = chosen.node
            self.control.submit(lambda: tasks.note_decision(nid, f"{djob.module} chose it for resource "
                                                                 f"{res.name!r}: {reason}"))
        for j in jobs:
            self._launch(j)

    def _launch(self, job: Job) -> None:
        """Start a job _pump picked (forward it), or submit a decision job to its decider."""
        if job.state == "new":
            self._submit(job)
        else:
            self._forward(job)

    def repump(self, resource: str) -> None:
        """Look at a resource's queue again (after a resume released held jobs)."""
        with self._lock:
            res = self.registry.resources.get(resource)
            jobs = self._pump(res) if res is not None else []
        for j in jobs:
            self._launch(j)

    def log_denied(self, what: str, who: str, text: str) -> None:
        """Write a refusal by the access policy to the message log (outcome ``denied``)."""
        log.warning("denied: %s", text)
        lg = self._log
        if lg is not None:
            lg.append((time.time(), "access", what, who, None, "denied", None, 0, 0, 0, text, None))

    def _reply_error(self, query: Any, kind: str, text: str, to_log: bool = True, **ctx: Any) -> None:
        self.stats["errors"] += 1
        try:
            query.reply_err(error_payload(kind, text, **ctx))
            query.drop()
        except Exception:
            pass
        lg = self._log
        if lg is not None and to_log:
            lg.append((time.time(), "?", ctx.get("msg", "?"), "?", None, kind, None, 0, 0, 0, text, None))

    def _bench_forward(self, query: Any) -> None:
        """`tca bench route` only: the least a Python forwarder in this session can do
        (no header, no checks, no queue, no log), as a floor for the routed figure."""
        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                query.reply(query.key_expr, bytes(reply.ok.payload))
            else:
                query.reply_err(bytes(reply.err.payload))
            query.drop()

        pl = query.payload
        self.session.get("bench/raw", on_reply, payload=bytes(pl) if pl is not None else None)

    # -- module presence --------------------------------------------------------------
    def _on_alive(self, key: str, gone: bool) -> None:
        parts = key.split("/")
        if len(parts) != 4:
            return
        _, _, name, instance = parts
        if gone:
            self._alive.discard((name, instance))
            self.module_gone(name, instance, "its liveliness token was withdrawn (it exited, was killed, or its link to central was lost)")
            return
        with self._lock:
            if len(self._alive) < MAX_ALIVE_TOKENS:
                self._alive.add((name, instance))
            info = self.registry.modules.get(name)
            if info is not None and info.instance == instance:
                info.seen_alive = True

    def module_gone(self, name: str, instance: str | None, why: str) -> None:
        """Unregister a module and fail everything pending on it."""
        with self._lock:
            info = self.registry.modules.get(name)
            if info is None or (instance is not None and info.instance != instance):
                return
            pending = list(info.in_flight)
            queued = [j for r in self.registry.resources.values() if r.owner == name for j in r.queue]
            for r in self.registry.resources.values():
                if r.owner == name:
                    r.set_queue([])
            self.registry.remove_module(name)
            self._tokens.pop(info.token, None)
            self._routes.touch_module(name)
            if any(t.module == name for t in self._taps.values()):
                self._taps = {i: t for i, t in self._taps.items() if t.module != name}
                self._taps_changed()
        lane = self._lane
        fast = lane.module_gone(name, why) if lane is not None else 0
        log.info("module %s gone: %s; failing %d pending and %d queued", name, why, len(pending) + fast, len(queued))
        for job in pending + queued:
            job.resource = None  # gone with the module: nothing to release
            self._finish(job, "module_died",
                         f"message {job.mdef.name!r} from {job.header.sender!r}: handler module {name!r} "
                         f"died before answering ({why})")

    # -- control operations ---------------------------------------------------------------
    def _on_ctl(self, query: Any) -> None:
        key = str(query.key_expr)
        op = key.rsplit("/", 1)[-1]
        who = module_of_key(key)  # None on the anonymous tca/central/ctl/<op>
        try:
            req = json.loads(bytes(query.payload)) if query.payload is not None else {}
            if not isinstance(req, dict):
                raise Refused("the request body must be a JSON object")
            fn = getattr(self, f"_ctl_{op}", None)
            if fn is None:  # bad_request, as an unknown bb/* or task/* operation (PROTOCOL.md §5)
                known = ", ".join(sorted(n[5:] for n in dir(self) if n.startswith("_ctl_")))
                query.reply_err(error_payload("bad_request", f"central: unknown control operation {op!r}; "
                                                             f"known: {known}"))
                query.drop()
                return
            if who is None and op not in _ANONYMOUS_CTL:
                raise Refused(f"control operation {op!r} acts as a module: send it on "
                              f"tca/central/by/<module>/ctl/{op} (protocol {PROTOCOL_VERSION}, PROTOCOL.md §2)")
            if op == "challenge":  # no lock: nonces have their own
                out = self._ctl_challenge(req, who)
            else:
                with self._lock:
                    out = fn(req, who)
            query.reply(query.key_expr, json.dumps(out).encode())
        except Denied as e:
            self.log_denied(f"ctl.{op}", who or "unauthenticated", str(e))
            query.reply_err(error_payload(e.kind, str(e)))
        except TcaError as e:
            kind = getattr(e, "kind", "refused")
            query.reply_err(error_payload(kind, str(e)))
        except (ValueError, TypeError, KeyError, AttributeError, RecursionError, OverflowError) as e:
            query.reply_err(error_payload("bad_request", f"central: bad {op} request: {e!r}"[:500]))
        except Exception as e:  # a bug must still be answered
            log.exception("control operation %s failed", op)
            query.reply_err(error_payload("internal", f"central: control operation {op!r} failed: {e!r}"[:500]))
        query.drop()

    def _on_v1(self, query: Any) -> None:
        """A request on a protocol-1 key: say which key protocol 2 uses instead."""
        key = str(query.key_expr)
        kind, op = key.split("/")[2:4] if key.count("/") >= 3 else ("?", "?")
        self._reply_error(query, "refused", f"central speaks protocol {PROTOCOL_VERSION}: {key} is a protocol-1 key; "
                                            f"send on tca/central/by/<module>/{kind}/{op} (PROTOCOL.md §2)")

    def _ctl_challenge(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        """A fresh single-use registration nonce for ``who`` (PROTOCOL.md §14)."""
        assert who is not None
        return {"nonce": self._nonces.issue(who), "epoch": self.epoch, "expires_in": NONCE_TTL}

    def _ctl_ping(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        return {"ok": True, "protocol": PROTOCOL_VERSION, "pid": os.getpid(), "listen": self.listen,
                "db": os.path.abspath(self.db_path), "started_at": self.started_at}

    def _ctl_register(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        name = req["module"]
        if req.get("protocol", PROTOCOL_VERSION) != PROTOCOL_VERSION:
            raise Refused(f"module {name!r} speaks protocol {req.get('protocol')}, central speaks "
                          f"{PROTOCOL_VERSION}", module=name)
        if name != who:
            raise Denied(f"module {who!r} may not register as {name!r}: a module registers on its own key "
                         f"tca/central/by/{name}/ctl/register", module=str(who))
        if self.access.enabled:
            nonce = req.get("nonce")
            if not isinstance(nonce, str) or not self._nonces.take(name, nonce):
                raise Denied(f"module {name!r}: the registration's nonce is unknown, used or expired; get a fresh "
                             f"one from tca/central/by/{name}/ctl/challenge first (PROTOCOL.md §14)", module=name)
            self.access.authenticate(req, nonce, self.epoch)
            self.authority.check_names(name, str(req.get("user") or name), req, self.registry)
        reg = self.registry
        self._check_registration_limits(name, req)
        info = reg.add_module(name, req.get("instance", ""), req.get("pid", 0), req.get("lang", ""))
        info.seen_alive = info.seen_alive or (info.name, info.instance) in self._alive
        if self.access.enabled and not info.token:
            info.user = str(req.get("user") or name)
            info.token = uuid.uuid4().hex + uuid.uuid4().hex
            self._tokens[info.token] = (info.name, info.user)
        d = info.defined
        info.defined = (d[0] + len(req.get("messages") or []), d[1] + len(req.get("formats") or {}),
                        d[2] + len(req.get("resources") or []))
        out = []
        try:
            for fname, text in (req.get("formats") or {}).items():
                reg.define_format(fname, text, name)
            for r in req.get("resources") or []:
                reg.set_resource(name, r["name"], int(r.get("capacity", 1)))
            for spec in req.get("messages") or []:
                known = isinstance(spec, dict) and spec.get("name") in reg.messages
                mdef = reg.define(spec, name)
                if not known:
                    self._log_definition(mdef)
                if spec.get("handle", True):
                    reg.bind(name, mdef, spec.get("resource"))
                out.append(mdef.name)
        finally:  # also after a refusal half-way: what was registered before it stays
            self._routes.touch_module(name, _names(req.get("messages")), _names(req.get("resources")))
        log.info("module %s registered %d message(s)", name, len(out))
        doc: dict[str, Any] = {"ok": True, "module": info.name, "messages": out, "epoch": self.epoch}
        if info.token:
            doc["token"] = info.token
        return doc

    def _log_definition(self, mdef: MessageDef) -> None:
        """Write a message definition central accepted to the log's message_formats table
        (router/msglog.py; written by the log thread), with the named formats it uses."""
        lg = self._log
        if lg is None:
            return
        fr = self.registry.formats
        fmt = mdef.format.text if mdef.format is not None else ""
        rfmt = mdef.reply_format.text if mdef.reply_format is not None else ""
        named: dict[str, str] = {}
        todo = _IDENT.findall(fmt) + _IDENT.findall(rfmt)
        while todo and len(named) < MAX_FORMATS_PER_MODULE:
            n = todo.pop()
            if n not in named and n in fr:
                named[n] = fr.text(n)
                todo += _IDENT.findall(named[n])
        lg.append_format((time.time(), mdef.name, mdef.cls, fmt, rfmt, named, mdef.definer))

    def _check_registration_limits(self, name: str, req: dict[str, Any]) -> None:
        """Refused, before anything is registered, if the request would pass a registration
        limit (router/limits.py): modules, and what one module or everyone defines."""
        reg = self.registry
        inst, lang, pid = req.get("instance", ""), req.get("lang", ""), req.get("pid", 0)
        if not isinstance(inst, str) or not _INSTANCE.fullmatch(inst):
            raise Refused(f"module {name!r}: instance {short(inst)} must be a string of at most "
                          f"{MAX_INSTANCE_CHARS} letters, digits, '_', '-' or '.' (it is a key chunk of the "
                          f"liveliness token tca/alive/{name}/<instance>, PROTOCOL.md §14.5)", module=name)
        if not isinstance(lang, str) or not _LANG.fullmatch(lang):
            size = f" ({len(lang):,} characters)" if isinstance(lang, str) else ""
            raise Refused(f"module {name!r}: lang {short(lang)}{size} must be a string of at most {MAX_LANG_CHARS} "
                          "letters, digits or '+#._-' (like \"python\", \"c++\")", module=name)
        if isinstance(pid, bool) or not isinstance(pid, int) or not 0 <= pid < 2**31:
            raise Refused(f"module {name!r}: pid {short(pid)} must be an integer from 0 to 2^31 - 1", module=name)
        msgs, fmts, ress = req.get("messages") or [], req.get("formats") or {}, req.get("resources") or []
        if not isinstance(msgs, list) or not isinstance(fmts, dict) or not isinstance(ress, list):
            raise Refused(f"module {name!r}: messages and resources must be lists and formats an object",
                          module=name)
        cur = reg.modules.get(name)
        if (cur is None or cur.instance != str(req.get("instance", ""))) and len(reg.modules) >= self.max_modules:
            raise Refused(f"module {name!r}: central has {len(reg.modules)} modules connected, its limit "
                          f"(TCA_MAX_MODULES); retry when one has left", module=name)
        have = cur.defined if cur is not None and cur.instance == str(req.get("instance", "")) else (0, 0, 0)
        for what, n, old, limit in (("messages", len(msgs), have[0], MAX_MESSAGES_PER_MODULE),
                                    ("named formats", len(fmts), have[1], MAX_FORMATS_PER_MODULE),
                                    ("resources", len(ress), have[2], MAX_RESOURCES_PER_MODULE)):
            if n + old > limit:
                raise Refused(f"module {name!r}: {n + old} {what} is over central's limit of {limit} per "
                              "module", module=name)
        if len(reg.messages) + len(msgs) > MAX_DEFINITIONS or len(reg.formats) + len(fmts) > MAX_DEFINITIONS:
            raise Refused(f"module {name!r}: central holds its limit of {MAX_DEFINITIONS} message or format "
                          "definitions", module=name)

    def _ctl_describe(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        mdef = self.registry.messages.get(req["name"])
        if mdef is None:
            from tca.errors import UnknownMessage
            raise UnknownMessage(f"unknown message {req['name']!r}: no module defined it", msg=req["name"])
        handlers = list(self.registry.handlers.get(mdef.name, []))
        on = {h: r.name for h in handlers if (r := self.registry.resource_of(h, mdef.name)) is not None}
        return dict(mdef.to_json(), handlers=handlers, resources=on,
                    formats={n: self.registry.formats.text(n) for n in self.registry.formats.names()})

    def _ctl_modules(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        snap = self.registry.snapshot()
        snap["resources"] = [r.to_json() for r in self.registry.resources.values()]
        stats: dict[str, Any] = dict(self.stats, backend=self.backend)
        lane = self._lane
        if lane is not None:  # the fast lane's messages too
            fast = lane.lane_stats()
            stats.update(received=fast["received"], forwarded=stats["forwarded"] + fast["forwarded"],
                         errors=stats["errors"] + fast["errors"], fast=fast["fast"], lane=fast)
            for m in snap["modules"]:
                m["in_flight"] += lane.inflight(m["name"])
        if self._log is not None:
            stats["log"] = {"written": self._log.written, "trimmed": self._log.trimmed,
                            "retention": self.log_retention.to_json()}
        stats["db"] = os.path.abspath(self.db_path)  # `tca log` reads this file
        snap["stats"] = stats
        snap["taps"] = [t.to_json() for t in self._taps.values()]
        return snap

    def _ctl_unregister(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        name = req["module"]
        if self.identify(f"{_BY}{who}/ctl/unregister", req) != name:
            raise Denied(f"module {who!r} may not unregister {name!r}", module=str(who))
        threading.Thread(target=self.module_gone, args=(name, req.get("instance"), "it closed"),
                         daemon=True).start()
        return {"ok": True}

    # -- taps (PROTOCOL.md §16) -------------------------------------------------------------
    def _ctl_tap(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        """Start a tap for module ``who``: copies of routed messages whose name matches
        ``pattern`` are put on ``tca/tap/<who>/<id>`` while ``who`` stays registered."""
        who = self.identify(f"{_BY}{who}/ctl/tap", req)
        info = self.registry.modules.get(who)
        if info is None:
            raise Refused(f"module {who!r} may not tap: it is not registered (a tap lives as long as its "
                          "module's registration; register first)", module=who)
        if self.access.enabled and not self.authority.is_operator(who):
            raise Denied(f"module {who!r} may not tap messages: central's access policy lets only modules whose "
                         "entry has role = \"operator\" tap (a tap sees every sender's data)", module=who)
        pattern, replies = req.get("pattern", "**"), req.get("replies", True)
        if not isinstance(replies, bool):
            raise ValueError(f"replies must be true or false, got {replies!r}")
        try:
            match = compile_pattern(pattern)
        except BlackboardError as e:
            raise Refused(f"module {who!r}: bad tap pattern {pattern!r}: {e}", module=who) from None
        mine = sum(1 for t in self._taps.values() if t.module == who)
        if mine >= MAX_TAPS_PER_MODULE:
            raise Refused(f"module {who!r} holds {mine} taps, central's limit MAX_TAPS_PER_MODULE = "
                          f"{MAX_TAPS_PER_MODULE}; untap one first", module=who)
        if len(self._taps) >= MAX_TAPS:
            raise Refused(f"module {who!r}: central holds {len(self._taps)} taps, its limit MAX_TAPS = "
                          f"{MAX_TAPS}; retry when one has ended", module=who)
        tid = next(self._tap_ids)
        tap = Tap(tid, who, info.instance, pattern, match, replies, key_tap(who, tid))
        self._taps[tid] = tap
        self._taps_changed()
        log.info("module %s taps %r (replies %s) on %s", who, pattern, replies, tap.key)
        return dict(tap.to_json(), epoch=self.epoch)

    def _ctl_untap(self, req: dict[str, Any], who: str | None) -> dict[str, Any]:
        """End a tap of module ``who`` (``{"tap": id}``)."""
        who = self.identify(f"{_BY}{who}/ctl/untap", req)
        tid = req.get("tap")
        tap = self._taps.get(tid) if isinstance(tid, int) else None
        if tap is None or tap.module != who:
            raise Refused(f"module {who!r} has no tap {tid!r}", module=who)
        del self._taps[tap.id]
        self._taps_changed()
        return {"ok": True, "tap": tap.id}

    def _taps_changed(self) -> None:
        """After a tap came or went (lock held): the cache, the hot path's flag, the lane."""
        self._tapmap = {}
        self._tapping = bool(self._taps)
        lane = self._lane
        if lane is not None:
            lane.set_taps([(t.id, t.key, t.pattern, t.replies) for t in self._taps.values()])

    def _taps_for(self, name: str) -> tuple[Tap, ...]:
        got = self._tapmap.get(name)
        if got is None:
            got = tuple(t for t in self._taps.values() if t.match(name))
            tapmap = self._tapmap
            if len(tapmap) < MAX_DEFINITIONS:
                tapmap[name] = got
        return got

    def _tap_meta(self, job: Job, event: str) -> dict[str, Any]:
        return {"event": event, "ts": job.received, "class": job.mdef.cls, "name": job.mdef.name,
                "sender": job.header.sender, "handler": job.module, "id": job.header.id,
                "parent": job.header.parent}

    def _tap_sent(self, job: Job) -> None:
        taps = [t for t in self._taps_for(job.mdef.name) if not t.replies]
        if taps:
            payload, att = pack_record(job.attachment, self._tap_meta(job, "sent"), job.payload)
            for t in taps:
                self._tap_put(t.key, payload, att)

    def _tap_done(self, job: Job, outcome: str, error: str | None, body: bytes) -> None:
        taps = [t for t in self._taps_for(job.mdef.name) if t.replies]
        if taps:
            meta = self._tap_meta(job, "done")
            meta.update(outcome=outcome, latency_ms=(time.perf_counter() - job.t0) * 1000.0, error=error)
            reply = body if outcome == "ok" and job.mdef.cls == "query" else None
            payload, att = pack_record(job.attachment, meta, job.payload, reply)
            for t in taps:
                self._tap_put(t.key, payload, att)

    def _tap_put(self, key: str, payload: bytes, attachment: bytes) -> None:
        """Publish a tap record: a zenoh put with congestion control drop, which never
        blocks routing (a slow subscriber loses records)."""
        try:
            lane = self._lane
            (lane if lane is not None else self.session).tap_put(key, payload, attachment)
        except Exception as e:  # the session is closing: a record lost, never the routing
            log.debug("tap record on %s not published: %s", key, e)

    # -- background threads ---------------------------------------------------------------
    def _sweeper(self) -> None:
        """Time out messages that waited in a queue past their deadline; drop registrations
        whose liveliness token never came (PROTOCOL.md §14.5)."""
        next_reap = 0.0
        while not self._stop.wait(0.02):
            now = time.perf_counter()
            if now >= next_reap:
                next_reap = now + 0.25
                wall = time.time()
                with self._lock:
                    stale = [(m.name, m.instance) for m in self.registry.modules.values()
                             if not m.seen_alive and wall - m.connected_at > ALIVE_DEADLINE]
                for name, instance in stale:
                    self.module_gone(name, instance, f"no liveliness token tca/alive/{name}/{instance} within "
                                                     f"{ALIVE_DEADLINE:g} s of its registration")
            expired: list[Job] = []
            with self._lock:
                for res in self.registry.resources.values():
                    if res.queue and any(j.deadline <= now for j in res.queue):
                        keep = [j for j in res.queue if j.deadline > now]
                        expired += [j for j in res.queue if j.deadline <= now]
                        res.set_queue(keep)
                for j in expired:
                    j.state = "expired"  # out of the queue already
            with self._lock:
                late = [j for info in self.registry.modules.values() for j in info.in_flight
                        if j.deadline <= now]
            for job in late:
                self._finish(job, "timeout", f"message {job.mdef.name!r} to {job.module!r}: no answer within "
                                             f"{job.deadline - job.t0:.3g} s")
            for job in expired:
                self._finish(job, "timeout", f"message {job.mdef.name!r} to {job.module!r}: timed out after "
                                             f"{job.deadline - job.t0:.3g} s waiting in the queue of "
                                             f"resource {job.resource.name if job.resource else '?'!r}")

    def _event_loop(self) -> None:
        """Fail jobs whose forward ended with no reply (PROTOCOL.md §8). A handler module
        that died is failed by module_gone (module_died) when its token goes, within
        NO_REPLY_GRACE; one still registered after that ended the delivery itself:
        handler_failed, and it stays registered."""
        late: list[tuple[float, Job]] = []
        while not self._stop.is_set():
            wait = 0.2 if not late else max(0.0, min(0.2, late[0][0] - time.perf_counter()))
            try:
                job = self._later.get(timeout=wait)
                if job.state != "done":
                    late.append((time.perf_counter() + NO_REPLY_GRACE, job))
            except queue.Empty:
                pass
            now = time.perf_counter()
            while late and late[0][0] <= now:
                _, job = late.pop(0)
                if job.state == "done":
                    continue
                if now >= job.deadline:
                    self._finish(job, "timeout", f"message {job.mdef.name!r} to {job.module!r}: no answer within "
                                                 f"{job.deadline - job.t0:.3g} s")
                elif job.module in self.registry.modules:
                    self._finish(job, "handler_failed",
                                 f"message {job.mdef.name!r} from {job.header.sender!r}: handler module "
                                 f"{job.module!r} ended the delivery without a reply (its liveliness token is "
                                 "still there: it stays registered)")
                else:
                    self._finish(job, "module_died",
                                 f"message {job.mdef.name!r} from {job.header.sender!r}: handler module "
                                 f"{job.module!r} did not answer (it exited or was killed)")

    def _log_writer(self) -> None:
        while not self._stop.wait(0.2):
            try:
                self._drain_lane_log()
                if self._log is not None:
                    self._log.flush()
            except sqlite3.Error as e:
                log.warning("message log write failed: %s", e)

    def _drain_lane_log(self) -> None:
        """Move the fast lane's log rows into the message log's buffer, and zenoh's own
        refusals (failed logins and TLS handshakes, ACL denials) into denied rows."""
        lane = self._lane
        if lane is not None and self._log is not None:
            for row in lane.drain_log():
                self._log.append(row)
            drain = getattr(lane, "drain_zenoh_denials", None)
            if drain is not None:
                rows, dropped = drain()
                for _t, kind, text, repeats in rows:
                    user, _, text = text.partition("\x1f")
                    who, what = self._zenoh_denial(kind, user, text)
                    if repeats:
                        what += f" (and {repeats} more like it since the last such row)"
                    self.log_denied(f"zenoh.{kind}", who, what)
                if dropped:
                    self.log_denied("zenoh", "unauthenticated", f"{dropped} more zenoh refusals were not kept "
                                    "(more than 1000 waiting at once)")

    def _zenoh_denial(self, kind: str, user: str, text: str) -> tuple[str, str]:
        """Who a zenoh refusal is logged under (the zenoh user it names, if the policy has
        it, else ``unauthenticated``) and what to log of it."""
        if kind == "acl":
            who = user if user and user in {m.user for m in self.access.modules.values()} else "unauthenticated"
            return who, f"zenoh's ACL denied user {who!r}: {text} (PROTOCOL.md §14: a user may use only its " \
                        f"own keys, and those its policy entry lists)"
        if kind == "login":
            why = "unknown user" if "Invalid user" in text else "wrong password"
            return "unauthenticated", f"zenoh refused a login: {why} (zenoh names neither the user nor the link)"
        return "unauthenticated", f"a TLS handshake failed: {text}"

