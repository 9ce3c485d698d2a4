"""Watching routed messages: central's tap (PROTOCOL.md §16).

    from tca.sdk import Module
    from tca.tap import Tap

    with Module("watcher").connect() as m, Tap(m, "hero.**") as tap:
        for rec in tap:                      # TapRecord, as central routes them
            print(rec.sender, "->", rec.handler, rec.name, rec.decoded(), rec.outcome)

A tap is a control operation of the tapping module: ``ctl/tap`` with ``{"pattern",
"replies"}`` answers ``{"tap": id, "key": "tca/tap/<module>/<id>"}``, and central then
puts a copy of every routed message whose name matches on that key (zenoh congestion
control *drop*: a slow reader loses records, it never slows routing). The tap lives as
long as the module's registration (or until ``ctl/untap``).

A record on the wire (:func:`pack_record` / :func:`unpack_record`):

- the zenoh **attachment**: ``u8 version (1) | u32 H | H bytes: the sender's message
  header exactly as it sent it (PROTOCOL.md §3) | u32 J | J bytes: a UTF-8 JSON object``
  (all integers little-endian) with ``event`` (``"sent"``: central accepted the message
  for this handler; ``"done"``: the delivery ended), ``ts`` (central's receipt time,
  Unix seconds), ``class``, ``name``, ``sender``, ``handler``, ``id``, ``parent``,
  ``size`` (data bytes), and for ``done``: ``outcome`` (``ok`` or the error kind),
  ``latency_ms``, ``error`` (the error text, or null), ``reply_size`` (only when the
  reply body is included);
- the zenoh **payload**: the message's data (``size`` bytes, exactly as sent), then the
  reply body (``reply_size`` bytes) when included.
"""
from __future__ import annotations

import json
import logging
import queue
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterator

from .errors import DataError, TcaError
from .formats import Format, FormatRegistry
from .protocol import Header, unpack_header

if TYPE_CHECKING:  # pragma: no cover
    from .sdk import Module

__all__ = ["Tap", "TapRecord", "TAP_VERSION", "pack_record", "unpack_record", "key_tap"]

log = logging.getLogger("tca.tap")

TAP_VERSION = 1
_U32 = struct.Struct("<I")


def key_tap(module: str, tap_id: int) -> str:
    """Where central puts the records of tap ``tap_id`` of module ``module``."""
    return f"tca/tap/{module}/{tap_id}"


def pack_record(header: bytes, meta: dict[str, Any], data: bytes, reply: bytes | None = None) -> tuple[bytes, bytes]:
    """``(payload, attachment)`` of one tap record (see the module docs). ``meta`` gets
    ``size`` and, with a ``reply``, ``reply_size``."""
    meta["size"] = len(data)
    if reply is not None:
        meta["reply_size"] = len(reply)
    j = json.dumps(meta, separators=(",", ":")).encode()
    att = b"".join((bytes((TAP_VERSION,)), _U32.pack(len(header)), header, _U32.pack(len(j)), j))
    return (data + reply if reply else data), att


def unpack_record(payload: bytes, attachment: bytes) -> tuple[bytes, dict[str, Any], bytes, bytes | None]:
    """``(header bytes, meta, data, reply or None)`` of a tap record; ValueError saying
    what is wrong with a malformed one."""
    if len(attachment) < 9 or attachment[0] != TAP_VERSION:
        raise ValueError(f"not a tap record of version {TAP_VERSION} ({len(attachment)} attachment bytes, "
                         f"version {attachment[0] if attachment else None})")
    (hlen,) = _U32.unpack_from(attachment, 1)
    header = attachment[5:5 + hlen]
    at = 5 + hlen
    if len(header) != hlen or len(attachment) < at + 4:
        raise ValueError("tap record truncated in the header")
    (jlen,) = _U32.unpack_from(attachment, at)
    raw = attachment[at + 4:at + 4 + jlen]
    if len(raw) != jlen:
        raise ValueError("tap record truncated in its JSON metadata")
    meta = json.loads(raw)
    if not isinstance(meta, dict):
        raise ValueError("tap record metadata is not a JSON object")
    size = int(meta.get("size", len(payload)))
    if size > len(payload):
        raise ValueError(f"tap record payload is {len(payload)} bytes, its metadata says {size} of data")
    data = payload[:size]
    reply = None
    if "reply_size" in meta:
        reply = payload[size:size + int(meta["reply_size"])]
    return header, meta, data, reply


@dataclass
class TapRecord:
    """One routed message as a tap saw it.

    ``ts``: central's receipt time (Unix seconds); ``cls``, ``name``, ``sender``,
    ``handler`` (the module it was delivered to); ``data``: the body exactly as sent;
    ``format``: the message's format text (from ``ctl/describe``, None if it has none or
    is unknown); ``reply``: the reply body (replies taps, ok queries), ``reply_format``;
    ``outcome`` (``ok`` or an error kind; None for a ``sent`` record), ``latency_ms``,
    ``error``; ``event`` (``sent`` or ``done``), ``header`` (the sender's header bytes),
    ``id`` and ``parent`` (from the header)."""

    ts: float
    cls: str
    name: str
    sender: str
    handler: str | None
    data: bytes
    format: str | None = None
    reply: bytes | None = None
    reply_format: str | None = None
    outcome: str | None = None
    latency_ms: float | None = None
    error: str | None = None
    event: str = "done"
    header: bytes = b""
    id: int = 0
    parent: int = 0
    _formats: FormatRegistry | None = field(default=None, repr=False, compare=False)

    def parsed_header(self) -> Header:
        """The sender's header, decoded (ValueError if malformed)."""
        return unpack_header(self.header)

    def _compile(self, text: str | None) -> Format | None:
        if not text:
            return None
        reg = self._formats if self._formats is not None else FormatRegistry()
        return reg.compile(text)

    def decoded(self) -> Any:
        """The data decoded with the message's format (None for a message without data);
        DataError if the format is unknown or the bytes do not fit it."""
        if not self.data and not self.format:
            return None
        if self.format is None:
            raise DataError(f"tap record of message {self.name!r}: its format is unknown (not in ctl/describe)")
        fmt = self._compile(self.format)
        return fmt.decode(self.data) if fmt is not None else None

    def decoded_reply(self) -> Any:
        """The reply decoded with the reply format (None without a reply or reply format)."""
        if self.reply is None or not self.reply_format:
            return None
        fmt = self._compile(self.reply_format)
        return fmt.decode(self.reply) if fmt is not None else None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (data and reply as hex; decoded values where they decode)."""
        doc: dict[str, Any] = {"ts": self.ts, "event": self.event, "class": self.cls, "name": self.name,
                               "sender": self.sender, "handler": self.handler, "id": self.id,
                               "parent": self.parent, "data": self.data.hex(), "format": self.format,
                               "outcome": self.outcome, "latency_ms": self.latency_ms, "error": self.error,
                               "reply": self.reply.hex() if self.reply is not None else None,
                               "reply_format": self.reply_format}
        for key, fn in (("value", self.decoded), ("reply_value", self.decoded_reply)):
            try:
                doc[key] = fn()
            except (TcaError, ValueError):
                doc[key] = None
        return doc


_CLOSED = object()


class Tap:
    """A tap of ``module`` (connected) on message names matching ``pattern`` (blackboard
    pattern syntax over the dotted name: ``*`` one chunk, ``**`` any number, ``*`` inside
    a chunk any characters but a dot; PROTOCOL.md §16). ``replies``: one record per
    delivery when it ends (with outcome, latency and, for an ok query, the reply);
    False: one record per delivery when central accepts it (no outcome).

    A context manager (``open()`` on enter, ``close()`` on exit) and an iterator of
    :class:`TapRecord` (blocking; it ends when the tap is closed). ``get(timeout)`` waits
    for one record (None at the timeout). At most ``max_buffered`` records wait unread;
    more are dropped and counted in ``dropped`` (central drops too when the link is
    congested). Errors: :class:`~modules.errors.Denied` (the access policy: only
    operators tap a secured central), :class:`~modules.errors.Refused` (a limit, an
    unregistered module, a bad pattern)."""

    def __init__(self, module: "Module", pattern: str, replies: bool = True, *, max_buffered: int = 100_000,
                 timeout: float = 5.0) -> None:
        self.module = module
        self.pattern = pattern
        self.replies = replies
        self.timeout = timeout
        self.id: int | None = None
        self.key: str | None = None
        self.dropped = 0
        self._q: queue.Queue = queue.Queue(max_buffered)
        self._sub: Any = None
        self._lock = threading.Lock()
        self._described: dict[str, tuple[str | None, str | None]] = {}
        self._formats = FormatRegistry()
        self._epoch: str | None = None  # central's epoch the tap was made in
        self._watch: Any = None         # central's liveliness: tap again after a restart
        self.retaps = 0                 # times the tap was made again after central restarted

    # -- lifecycle --------------------------------------------------------------------
    def open(self) -> "Tap":
        """Ask central for the tap and subscribe to its key."""
        import zenoh

        if self._sub is not None:
            return self
        self._tap()
        from .protocol import key_central_alive

        self._watch = self.module.session.liveliness().declare_subscriber(
            key_central_alive("*"), zenoh.handlers.Callback(self._on_central, indirect=False), history=True)
        return self

    def _tap(self) -> None:
        """Ask central for the tap and subscribe to its key (again, after a restart)."""
        import zenoh

        out = self.module.tap(self.pattern, replies=bool(self.replies), timeout=self.timeout)
        sub = self.module.session.declare_subscriber(
            str(out["key"]), zenoh.handlers.Callback(self._on_sample, indirect=False))
        old, self._sub = self._sub, sub
        self.id, self.key, self._epoch = int(out["tap"]), str(out["key"]), out.get("epoch")
        if old is not None:
            try:
                old.undeclare()
            except Exception:
                pass

    def _on_central(self, sample: Any) -> None:
        """Central's liveliness token: a new epoch means central restarted and the tap
        is gone with it; make it again once the module has registered again."""
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT or self._sub is None:
            return
        epoch = str(sample.key_expr).rsplit("/", 1)[-1]
        if self._epoch is not None and epoch != self._epoch:
            self._epoch = epoch
            threading.Thread(target=self._retap, name="tap-retap", daemon=True).start()

    def _retap(self, patience: float = 60.0) -> None:
        deadline = time.monotonic() + patience
        while self._sub is not None and time.monotonic() < deadline:
            try:
                self._tap()
                self.retaps += 1
                return
            except TcaError:  # the module has not registered again yet
                time.sleep(0.2)
            except Exception:  # the session is closing
                return

    def close(self) -> None:
        """Stop the tap at central (``ctl/untap``) and end the iteration."""
        sub, self._sub = self._sub, None
        if sub is None:
            return
        for d in (sub, self._watch):
            try:
                if d is not None:
                    d.undeclare()
            except Exception:  # the session is already closed
                pass
        self._watch = None
        if self.id is not None:
            try:
                self.module.untap(self.id, timeout=self.timeout)
            except Exception as e:  # central gone, or the module: the tap went with it
                log.info("module %s: untapping %s (tap %s) failed: %s; central drops the tap with the "
                         "module's registration", self.module.name, self.pattern, self.id, e)
        try:
            self._q.put_nowait(_CLOSED)
        except queue.Full:
            try:
                self._q.get_nowait()
            except queue.Empty:
                pass
            self._q.put_nowait(_CLOSED)

    def __enter__(self) -> "Tap":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ----------------------------------------------------------------------
    def _on_sample(self, sample: Any) -> None:
        att = sample.attachment
        try:
            item = (sample.payload.to_bytes(), att.to_bytes() if att is not None else b"")
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def get(self, timeout: float | None = None) -> TapRecord | None:
        """The next record, waiting at most ``timeout`` seconds (None: forever); None if
        none came or the tap is closed. A malformed record is skipped."""
        while True:
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                return None
            if item is _CLOSED:
                self._q.put_nowait(_CLOSED)  # later calls end too
                return None
            try:
                return self.record(*item)
            except (ValueError, KeyError, TypeError):
                continue

    def __iter__(self) -> Iterator[TapRecord]:
        while True:
            rec = self.get()
            if rec is None:
                return
            yield rec

    def record(self, payload: bytes, attachment: bytes) -> TapRecord:
        """A :class:`TapRecord` from a record's bytes, with its formats (``ctl/describe``,
        asked once per message name)."""
        header, meta, data, reply = unpack_record(payload, attachment)
        name = str(meta["name"])
        fmt, rfmt = self._describe(name)
        lat = meta.get("latency_ms")
        return TapRecord(ts=float(meta["ts"]), cls=str(meta["class"]), name=name, sender=str(meta["sender"]),
                         handler=meta.get("handler"), data=data, format=fmt, reply=reply, reply_format=rfmt,
                         outcome=meta.get("outcome"), latency_ms=float(lat) if lat is not None else None,
                         error=meta.get("error"), event=str(meta.get("event", "done")), header=header,
                         id=int(meta.get("id", 0)), parent=int(meta.get("parent", 0)), _formats=self._formats)

    def _describe(self, name: str) -> tuple[str | None, str | None]:
        with self._lock:
            got = self._described.get(name)
        if got is not None:
            return got
        try:
            desc = self.module.describe(name, timeout=self.timeout)
        except TcaError:
            return None, None  # not cached: asked again next time
        for fname, text in (desc.get("formats") or {}).items():
            if fname not in self._formats:
                try:
                    self._formats.define(fname, text)
                except TcaError:
                    pass
        got = (desc.get("format") or None, desc.get("reply_format") or None)
        with self._lock:
            self._described[name] = got
        return got
