"""tca recordings as MCAP files (the container rosbag2 and Foxglove use).

Layout of a file written by :class:`Recorder` (``tca record``):

- profile ``tca``; a metadata record ``tca.formats`` holds the named formats known to
  central (``{name: format text}``) so that a reader can compile formats that refer to them;
  a metadata record ``tca.recording`` says where and when it was recorded;
- a **schema** per (message name, format text): encoding :data:`SCHEMA_ENCODING`
  (``tca-format``), name = the message name, data = the format text (UTF-8). A message with
  no format (an empty body) has no schema (schema id 0);
- a **channel** per (message name, class, sender, handler, role, formats): topic = the message name
  (``NAME/reply`` for replies), message encoding :data:`MESSAGE_ENCODING` (``tca``), metadata
  ``class``, ``sender``, ``handler``, ``role`` (``request`` or ``reply``), ``format`` and
  ``reply_format``;
- a **message** per routed message: data = the tca body bytes (marshalled by the format,
  modules/vectors/README.md), log_time = publish_time = central's receipt time in ns.

:func:`read_recording` reads such a file back with mcap's own reader.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Iterator

__all__ = ["SCHEMA_ENCODING", "MESSAGE_ENCODING", "PROFILE", "Recorder", "Recorded", "read_recording",
           "recording_formats"]

SCHEMA_ENCODING = "tca-format"
MESSAGE_ENCODING = "tca"
PROFILE = "tca"
REPLY_SUFFIX = "/reply"


class Recorder:
    """Writes routed messages to an MCAP file; :meth:`finish` (or ``with``) completes it."""

    def __init__(self, path: str, *, source: str = "") -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path
        self._f: BinaryIO = open(path, "wb")
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="tca record (mcap-python)")
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[tuple[str, ...], int] = {}
        self.formats: dict[str, str] = {}
        self.count = 0
        self.replies = 0
        self.names: set[str] = set()
        self.started = time.time()
        self.source = source
        self._done = False

    def _schema(self, name: str, fmt: str | None) -> int:
        if not fmt:
            return 0
        sid = self._schemas.get((name, fmt))
        if sid is None:
            sid = self._schemas[(name, fmt)] = self._w.register_schema(name, SCHEMA_ENCODING, fmt.encode())
        return sid

    def _channel(self, topic: str, cls: str, sender: str, handler: str, role: str, fmt: str | None,
                 reply_format: str | None) -> int:
        key = (topic, cls, sender, handler, role, fmt or "", reply_format or "")
        cid = self._channels.get(key)
        if cid is None:
            schema = self._schema(topic, reply_format if role == "reply" else fmt)
            meta = {"class": cls, "sender": sender, "handler": handler, "role": role,
                    "format": fmt or "", "reply_format": reply_format or ""}
            cid = self._channels[key] = self._w.register_channel(topic, MESSAGE_ENCODING, schema, meta)
        return cid

    def add(self, *, ts: float, cls: str, name: str, sender: str, handler: str | None, data: bytes,
            format: str | None, reply: bytes | None = None, reply_format: str | None = None,
            reply_ts: float | None = None) -> None:
        """One routed message (and its reply, when given)."""
        t = int(ts * 1e9)
        cid = self._channel(name, cls, sender, handler or "", "request", format, reply_format)
        self._w.add_message(cid, log_time=t, data=bytes(data), publish_time=t, sequence=self.count)
        self.count += 1
        self.names.add(name)
        if reply is not None:
            rt = int((reply_ts if reply_ts is not None else ts) * 1e9)
            rid = self._channel(name + REPLY_SUFFIX, cls, sender, handler or "", "reply", format, reply_format)
            self._w.add_message(rid, log_time=rt, data=bytes(reply), publish_time=rt, sequence=self.count)
            self.replies += 1

    def finish(self) -> None:
        """Write the metadata, the summary and the footer; the file is complete after this."""
        if self._done:
            return
        self._done = True
        try:
            self._w.add_metadata("tca.formats", {k: str(v) for k, v in self.formats.items()})
            self._w.add_metadata("tca.recording", {"source": self.source, "started": f"{self.started:.6f}",
                                                   "ended": f"{time.time():.6f}", "messages": str(self.count)})
            self._w.finish()
        finally:
            self._f.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


@dataclass
class Recorded:
    """One message read back from a recording."""

    ts: float
    name: str
    cls: str
    sender: str
    handler: str
    role: str          # "request" or "reply"
    format: str        # the request's format text ("" = no data)
    reply_format: str
    data: bytes
    meta: dict[str, str] = field(default_factory=dict)


def recording_formats(path: str) -> dict[str, str]:
    """The named formats saved in a recording (metadata ``tca.formats``)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        out: dict[str, str] = {}
        for md in make_reader(f).iter_metadata():
            if md.name == "tca.formats":
                out.update(md.metadata)
        return out


def read_recording(path: str) -> Iterator[Recorded]:
    """Every message of an MCAP recording in log-time order (mcap's reader).

    Channels without tca metadata (a file from elsewhere) come out with class ``""``."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            meta = dict(channel.metadata or {})
            role = meta.get("role", "request")
            name = channel.topic[:-len(REPLY_SUFFIX)] if role == "reply" and channel.topic.endswith(REPLY_SUFFIX) \
                else channel.topic
            fmt = meta.get("format")
            if fmt is None:
                fmt = schema.data.decode() if schema is not None and role != "reply" else ""
            yield Recorded(ts=message.log_time / 1e9, name=name, cls=meta.get("class", ""),
                           sender=meta.get("sender", ""), handler=meta.get("handler", ""), role=role,
                           format=fmt, reply_format=meta.get("reply_format", ""), data=bytes(message.data),
                           meta=meta)


def dumps(value: Any) -> str:
    return json.dumps(value, default=str)
