"""The wire contract in code: key expressions, the binary message header, classes,
error payloads and zenoh configuration. ``modules/PROTOCOL.md`` is the prose version
and the authority; this file and the Rust crate follow it.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import os
import struct
from typing import Any, NamedTuple

import zenoh

from . import settings
from .settings import DEFAULT_MAX_PAYLOAD, DEFAULT_TIMEOUT

__all__ = [
    "PROTOCOL_VERSION",
    "DEFAULT_CENTRAL",
    "DEFAULT_TIMEOUT",
    "DEFAULT_MAX_PAYLOAD",
    "CLASSES",
    "CLASS_CODES",
    "ERROR_KINDS",
    "HANDLER_KINDS",
    "Header",
    "pack_header",
    "pack_fixed",
    "pack_ext",
    "FLAG_EXT",
    "TASK_FLAGS",
    "header_tail",
    "unpack_header",
    "error_payload",
    "parse_error_payload",
    "central_address",
    "client_config",
    "MODULE_RUNTIME",
    "open_client",
    "low_latency",
    "router_config",
    "key_msg",
    "key_by",
    "module_of_key",
    "register_proof",
    "key_handle",
    "key_alive",
    "key_ctl",
    "key_central_alive",
    "key_bb",
    "key_task",
    "key_control",
    "key_change",
    "pattern_to_keyexpr",
]

PROTOCOL_VERSION = 2
DEFAULT_CENTRAL = "tcp/127.0.0.1:7447"
PREFIX = "tca"

# Message classes and their one-byte codes in the header.
CLASSES: dict[str, int] = {
    "query": 1,      # request/reply, the sender blocks until the reply
    "inform": 2,     # one-way to the one handler
    "broadcast": 3,  # one-way to every subscriber
    "goal": 4,       # reserved for the task layer
    "command": 5,
    "monitor": 6,
    "failure": 7,
    "decision": 8,
}
CLASS_CODES: dict[int, str] = {v: k for k, v in CLASSES.items()}

# The error kinds of PROTOCOL.md §7 (and task_failed, central_restarted of §13).
ERROR_KINDS = frozenset({"unknown_message", "no_handler", "bad_data", "bad_request", "handler_failed",
                         "module_died", "timeout", "refused", "denied", "inconsistent", "parse_error",
                         "not_found", "blackboard", "internal", "task_failed", "central_restarted"})
# The kinds a handler may answer a delivery with (PROTOCOL.md §7, §12): handler_failed,
# task_failed, and the kind of a message error it met itself while handling; central
# turns any other (a blackboard kind, internal, an unknown or empty one) into
# handler_failed, keeping the handler's text.
HANDLER_KINDS = frozenset({"handler_failed", "task_failed", "unknown_message", "no_handler", "bad_data",
                           "bad_request", "module_died", "timeout", "refused", "denied"})

FLAG_LOG_DATA = 0x0001        # ask central to keep the body in the message log
FLAG_EXT = 0x0002             # a JSON extension follows the header (u32 length + JSON object)
# task-layer flags of goal and command messages
FLAG_PLAN_FIRST = 0x0010      # plan the whole subtree before any of its commands run
FLAG_DELAY_PLANNING = 0x0020  # do not expand until the previous siblings are achieved
FLAG_SEQ_PLANNING = 0x0040    # (on a parent) its children are planned one after another
FLAG_PARALLEL = 0x0080        # (on a parent) its children achieve in parallel, not in sequence
TASK_FLAGS = {"plan_first": FLAG_PLAN_FIRST, "delay_planning": FLAG_DELAY_PLANNING,
              "sequential_planning": FLAG_SEQ_PLANNING, "parallel": FLAG_PARALLEL}

_FIXED = struct.Struct("<BBHQQI")  # version, class, flags, id, parent, timeout_ms


class Header(NamedTuple):
    """The header that travels as a zenoh attachment with every message (a NamedTuple:
    cheap to build on the per-message path)."""

    cls: int
    id: int
    sender: str
    name: str
    parent: int = 0
    timeout_ms: int = 0
    flags: int = 0
    version: int = PROTOCOL_VERSION
    ext: bytes = b""  # the JSON extension (FLAG_EXT), raw


def pack_header(cls: int, id: int, sender: bytes, name: bytes, parent: int = 0,
                timeout_ms: int = 0, flags: int = 0) -> bytes:
    """Header bytes: 24 fixed bytes, then sender and name, each a u8 length + UTF-8."""
    return b"".join((_FIXED.pack(PROTOCOL_VERSION, cls, flags, id, parent, timeout_ms),
                     bytes((len(sender),)), sender, bytes((len(name),)), name))


def header_tail(sender: bytes, name: bytes) -> bytes:
    """The variable part of a header, constant per (sender, message): precompute it."""
    return b"".join((bytes((len(sender),)), sender, bytes((len(name),)), name))


def pack_fixed(cls: int, id: int, parent: int = 0, timeout_ms: int = 0, flags: int = 0) -> bytes:
    """The 24 fixed bytes of a header; append :func:`header_tail`. DataError when a field
    does not fit (a parent outside u64, a timeout over u32 milliseconds, ~49.7 days)."""
    try:
        return _FIXED.pack(PROTOCOL_VERSION, cls, flags, id, parent, timeout_ms)
    except struct.error as e:
        from .errors import DataError

        raise DataError(f"message header field out of range (parent {parent}, timeout {timeout_ms} ms, "
                        f"flags {flags}): {e}") from None


def unpack_header(buf: bytes) -> Header:
    """Decode header bytes; raises ValueError with a reason on anything malformed."""
    if len(buf) < _FIXED.size + 2:
        raise ValueError(f"header too short ({len(buf)} bytes, need at least {_FIXED.size + 2})")
    version, cls, flags, mid, parent, timeout_ms = _FIXED.unpack_from(buf)
    if version != PROTOCOL_VERSION:
        raise ValueError(f"protocol version {version} not supported (central speaks {PROTOCOL_VERSION})")
    at = _FIXED.size
    slen = buf[at]
    sender = buf[at + 1: at + 1 + slen]
    at += 1 + slen
    if at >= len(buf):
        raise ValueError("header truncated in the sender name")
    nlen = buf[at]
    name = buf[at + 1: at + 1 + nlen]
    end = at + 1 + nlen
    ext = b""
    if flags & FLAG_EXT:  # then exactly 26 + S + N + 4 + E bytes, the last E a JSON object (§3)
        if len(buf) < end + 4:
            raise ValueError("header flag 0x2 is set but the extension length is missing")
        (elen,) = struct.unpack_from("<I", buf, end)
        ext = buf[end + 4: end + 4 + elen]
        if len(ext) != elen:
            raise ValueError("header extension truncated")
        end += 4 + elen
        if end == len(buf):
            try:
                doc = json.loads(ext)
            except ValueError as e:
                raise ValueError(f"the header extension is not JSON: {e}") from None
            if not isinstance(doc, dict):
                raise ValueError("the header extension is not a JSON object")
    if len(sender) != slen or len(name) != nlen or end != len(buf):
        raise ValueError("header length fields do not match its size")
    return Header(cls, mid, sender.decode("utf-8"), name.decode("utf-8"), parent, timeout_ms, flags, version,
                  ext)


def pack_ext(doc: dict[str, Any]) -> bytes:
    """The JSON extension that follows a header whose flags have FLAG_EXT."""
    raw = json.dumps(doc).encode()
    return struct.pack("<I", len(raw)) + raw


def error_payload(kind: str, message: str, **context: Any) -> bytes:
    """The JSON body of an error reply: {"kind", "message", ...context}."""
    return json.dumps({"kind": kind, "message": message, **context}).encode()


def parse_error_payload(raw: bytes) -> dict[str, Any]:
    """Decode an error reply; zenoh's own errors (e.g. b"Timeout") become a dict too."""
    try:
        doc = json.loads(raw)
        if isinstance(doc, dict) and "kind" in doc:
            return doc
    except ValueError:
        pass
    text = raw.decode("utf-8", "replace")
    kind = "timeout" if text.strip().lower() == "timeout" else "error"
    return {"kind": kind, "message": text}


# -- key expressions --------------------------------------------------------------

def key_by(module: str) -> str:
    """The prefix under which module ``module`` talks to central as itself (PROTOCOL.md §2):
    central takes the acting module from this key chunk, and a secured central's ACL lets
    a login use only the chunks of the names it may run as."""
    return f"{PREFIX}/central/by/{module}"


def key_msg(sender: str, name: str) -> str:
    """Where module ``sender`` sends message ``name`` to central."""
    return f"{PREFIX}/central/by/{sender}/msg/{name}"


def module_of_key(key: str) -> str | None:
    """The acting module of a key ``tca/central/by/<module>/...``; None for any other key."""
    parts = key.split("/", 4)
    if len(parts) >= 5 and parts[0] == PREFIX and parts[1] == "central" and parts[2] == "by" and parts[3]:
        return parts[3]
    return None


def register_proof(password: str, module: str, instance: str, nonce: str, epoch: str) -> str:
    """The ``auth`` field of a register request to a secured central (PROTOCOL.md §14):
    HMAC-SHA256 of ``module/instance/nonce/epoch`` keyed with the user's password, hex.
    ``nonce`` and ``epoch`` come from central's ``challenge``, so a proof is good once."""
    msg = f"{module}/{instance}/{nonce}/{epoch}".encode()
    return hmac.new(password.encode(), msg, hashlib.sha256).hexdigest()


def key_handle(module: str) -> str:
    """The queryable a module declares to receive the messages central routes to it."""
    return f"{PREFIX}/handle/{module}"


def key_alive(module: str, instance: str) -> str:
    """A module's liveliness token."""
    return f"{PREFIX}/alive/{module}/{instance}"


def key_central_alive(epoch: str) -> str:
    """Central's liveliness token; a new ``epoch`` each time central starts, so modules
    see it restart (and re-register)."""
    return f"{PREFIX}/central/alive/{epoch}"


def key_ctl(op: str, module: str | None = None) -> str:
    """Central's control operations as ``module`` (challenge, register, unregister, and the
    reads); with no module, the anonymous read-only ones (ping, describe, modules)."""
    return f"{PREFIX}/central/by/{module}/ctl/{op}" if module else f"{PREFIX}/central/ctl/{op}"


def key_task(op: str, module: str) -> str:
    """Central's task-layer operations as ``module`` (monitor, wait, suspend, resume, kill, tree, ...)."""
    return f"{PREFIX}/central/by/{module}/task/{op}"


def key_control(module: str) -> str:
    """Where central tells a module's running handlers to suspend, resume or stop."""
    return f"{PREFIX}/control/{module}"


def key_bb(op: str, module: str) -> str:
    """Central's blackboard operations as ``module``."""
    return f"{PREFIX}/central/by/{module}/bb/{op}"


def key_change(key: str) -> str:
    """Where central publishes a change of blackboard key ``a.b.c``: tca/bb/change/a/b/c."""
    return f"{PREFIX}/bb/change/" + key.replace(".", "/")


def pattern_to_keyexpr(pattern: str) -> str:
    """A blackboard pattern (``hero.cup.*``, ``rover.**``) as a zenoh key expression."""
    return f"{PREFIX}/bb/change/" + pattern.replace(".", "/")


# -- configuration ------------------------------------------------------------------

def central_address(connect: str | None = None) -> str:
    """--connect, else $TCA_CENTRAL, else the default tcp/127.0.0.1:7447."""
    return connect or settings.central() or DEFAULT_CENTRAL


def _base_config(mode: str, conf: Any = None) -> Any:
    conf = zenoh.Config() if conf is None else conf
    conf.insert_json5("mode", json.dumps(mode))
    # tca systems never find each other by multicast: central is named explicitly.
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def client_config(connect: str | None = None, user: str | None = None,
                  password: str | None = None, tls_ca: str | None = None) -> zenoh.Config:
    """A module's session: a zenoh client of central's router; with ``user`` and
    ``password``, authenticated (a central with an access policy needs them). A ``tls/``
    endpoint checks central's certificate against the CA file ``tls_ca``, else
    ``$TCA_TLS_CA`` (PROTOCOL.md §14); NotConnected if neither names a readable file."""
    address = central_address(connect)
    conf = _base_config("client")
    conf.insert_json5("connect/endpoints", json.dumps([address]))
    if address.strip().lower().startswith("tls/"):
        ca = tls_ca or settings.tls_ca()
        from .errors import NotConnected

        if not ca:
            raise NotConnected(f"central at {address} speaks TLS: give the CA certificate that signed its "
                               "certificate (set TCA_TLS_CA=<ca.pem>, or Module(tls_ca=<ca.pem>); "
                               "`tca` commands take --tls-ca)")
        ca = os.path.abspath(os.path.expanduser(ca))
        if not os.path.isfile(ca) or not os.access(ca, os.R_OK):
            raise NotConnected(f"central at {address} speaks TLS, but the CA file {ca} (from "
                               f"{'tls_ca' if tls_ca else 'TCA_TLS_CA'}) does not exist or is not readable")
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
    if password:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user or ""))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


#: The low-latency layout of zenoh's threads for a module's process (zenoh's
#: ``$ZENOH_RUNTIME`` syntax), used when ``$TCA_LOW_LATENCY=1``: receiving, timers and
#: accepting on one worker, transmitting on a thread of its own. zenoh's default pools
#: hand each message between several threads, and on a VM that halts idle vCPUs every
#: hand-off is a wake-up through the host: measured on 2 cores (tca bench peers), this
#: layout took a routed query's p99 from ~1.1-1.4 ms to ~0.5 ms and its p50 down 10-25%.
#: The price, and why it is not the default: every zenoh session of the process then
#: receives on that one thread, so a callback that blocks on zenoh's thread (a raw
#: subscriber waiting on something) stalls every other session of the process, where
#: zenoh's default pools keep the others going (tests/test_tap.py, a stalled subscriber).
#: Use it for processes whose callbacks never block.
MODULE_RUNTIME = ("(rx: (handover: app), net: (handover: app), acc: (handover: app), "
                  "app: (worker_threads: 1), tx: (worker_threads: 1))")
_RUNTIME_ENV = "ZENOH_RUNTIME"


def low_latency() -> bool:
    """True when ``$TCA_LOW_LATENCY`` asks for :data:`MODULE_RUNTIME` (1, true, yes, on; see
    :func:`tca.settings.low_latency`)."""
    return settings.low_latency()


def open_client(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(conf)``; with ``$TCA_LOW_LATENCY=1`` (and no ``$ZENOH_RUNTIME`` of the
    user's), on :data:`MODULE_RUNTIME`. zenoh reads ``$ZENOH_RUNTIME`` when its runtimes
    start, at the process's first session; the variable is set only for that moment, so
    child processes and later sessions see the environment as it was."""
    if not low_latency() or os.environ.get(_RUNTIME_ENV, "").strip():
        return zenoh.open(conf)
    os.environ[_RUNTIME_ENV] = MODULE_RUNTIME
    try:
        return zenoh.open(conf)
    finally:
        os.environ.pop(_RUNTIME_ENV, None)


def router_config(listen: str, conf: Any = None) -> Any:
    """Central's session: a zenoh router listening at ``listen``. Fills ``conf`` (anything
    with ``insert_json5``, such as router.transport.ConfigPairs), else a new zenoh.Config."""
    conf = _base_config("router", conf)
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf
