"""The running system from the shell: `tca call`, `tca broadcast`, `tca describe`, `tca echo`,
`tca record`, `tca replay` (after `ros2 service call`, `ros2 topic pub/echo`, `ros2 bag`).

Data is given and shown as JSON and checked against the message's format (from central's
``ctl/describe``) before anything is sent; a value that does not fit is bad usage (exit 2)
with the field named. `tca echo` and `tca record` read central's tap (``ctl/tap``,
:mod:`modules.tap`); recordings are MCAP files (:mod:`tools.mcap_io`).
"""
from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import time
from typing import Any, Callable, Iterator

from tca.errors import DataError, FormatError, MessageError, NotConnected, TcaError, UnknownMessage

__all__ = ["add_parsers", "parse_data", "name_matches", "used_formats", "NO_TAP"]

from .exit_codes import (EXIT_FAIL, EXIT_INTERNAL, EXIT_NOT_FOUND, EXIT_OK, EXIT_UNREACHABLE, EXIT_USAGE,
                         UsageError, strip_source)

NO_TAP = "central has no tap (ctl/tap unknown): it is older than `tca echo`/`tca record`; run a newer central"


class Usage(Exception):
    """Bad usage (exit 2): the text says what is wrong and what to do."""


class Failed(Exception):
    """A failure with an exit code and an error kind (for --json)."""

    def __init__(self, text: str, code: int = EXIT_FAIL, kind: str = "failed") -> None:
        super().__init__(text)
        self.code = code
        self.kind = kind


# -- helpers -------------------------------------------------------------------------------------
def name_matches(pattern: str, name: str) -> bool:
    """A message-name pattern as central's tap reads it (blackboard patterns,
    blackboard.board.compile_pattern): ``.`` separates chunks, ``*`` is one chunk (or, inside
    a chunk, any characters but a dot), ``**`` any number of chunks. Usage if malformed."""
    return _matcher(pattern)(name)


def _matcher(pattern: str) -> Callable[[str], bool]:
    from tca.blackboard.board import compile_pattern

    try:
        return compile_pattern(pattern)
    except TcaError as e:
        raise Usage(f"bad pattern {pattern!r}: {e} ('.' separates chunks, '*' matches within one, '**' any "
                    "number of them)") from None


_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def used_formats(text: str, named: dict[str, str]) -> dict[str, str]:
    """The named formats ``text`` refers to, directly or through each other."""
    out: dict[str, str] = {}
    todo = [text]
    while todo:
        for ident in _IDENT.findall(todo.pop()):
            if ident in named and ident not in out:
                out[ident] = named[ident]
                todo.append(named[ident])
    return out


def _registry(named: dict[str, str]) -> Any:
    from tca.formats import FormatRegistry

    reg = FormatRegistry()
    for n, t in named.items():
        try:
            reg.define(n, t)
        except TcaError:
            pass
    return reg


def compile_or_none(text: str | None, named: dict[str, str]) -> Any:
    """The compiled format, or None for no format (an empty body)."""
    if not text:
        return None
    return _registry(used_formats(text, named)).compile(text)


def parse_data(name: str, text: str | None, fmt_text: str, fmt: Any) -> Any:
    """DATA (JSON text) as the value to send, checked against the format; Usage if it does not fit.

    For a ``string`` format, text that is not a JSON string is taken as the string itself
    (``tca call note 'hello there'`` sends those eleven characters)."""
    if fmt is None:
        if text not in (None, "", "null"):
            raise Usage(f"message {name!r} carries no data (it has no format); give no DATA")
        return None
    if text is None:
        raise Usage(f"message {name!r} takes DATA of format {fmt_text!r}; give it as JSON "
                    "(`tca describe " + name + "` shows the format)")
    if text == "-":
        text = sys.stdin.read()
    try:
        value = json.loads(text)
    except ValueError as e:
        if fmt_text == "string":
            value = text
        else:
            raise Usage(f"DATA for {name!r} is not JSON ({e}): {_abbrev(text)}; format {fmt_text!r}") from None
    if fmt_text == "string" and not isinstance(value, str):
        value = text
    try:
        fmt.encode(value)
    except DataError as e:
        raise Usage(f"DATA does not fit message {name!r} (format {fmt_text!r}): {e}") from None
    return value


def _abbrev(text: str, n: int = 80) -> str:
    return text if len(text) <= n else text[:n - 3] + "..."


def show(value: Any, limit: int | None = None) -> str:
    """A value as one line: a string as itself, anything else as JSON."""
    s = value if isinstance(value, str) else json.dumps(value, default=str)
    s = s.replace("\n", "\\n")
    return s if limit is None or len(s) <= limit else s[:limit - 3] + "..."


def _describe(m: Any, name: str) -> dict[str, Any]:
    try:
        doc: dict[str, Any] = m.describe(name)
    except UnknownMessage:
        raise Failed(f"no message {name!r}: no module defined it (`tca modules` lists the messages)",
                     EXIT_NOT_FOUND, "unknown_message") from None
    return doc


def _kind(e: BaseException) -> str:
    return str(getattr(e, "kind", "") or type(e).__name__)


def _run(cmd: str, args: argparse.Namespace, body: Callable[[], int],
         err_doc: Callable[[], dict[str, Any]] | None = None) -> int:
    """Run a command: every failure one line on stderr (and, with --json and ``err_doc``,
    a JSON document on stdout) with its exit code; never a traceback."""
    def fail(code: int, kind: str, text: str) -> int:
        text = strip_source(text)
        print(f"tca {cmd}: {text}", file=sys.stderr)
        if getattr(args, "json", False) and err_doc is not None:
            print(json.dumps(dict(err_doc(), ok=False, error=kind, message=text), default=str), flush=True)
        return code

    try:
        return body()
    except (Usage, UsageError) as e:
        return fail(EXIT_USAGE, "usage", str(e))
    except Failed as e:
        return fail(e.code, e.kind, str(e))
    except NotConnected as e:
        return fail(EXIT_UNREACHABLE, "not_connected", f"{e}")
    except UnknownMessage as e:
        return fail(EXIT_NOT_FOUND, e.kind, str(e))
    except (MessageError, FormatError, DataError) as e:
        return fail(EXIT_FAIL, _kind(e), f"{_kind(e)}: {e}")
    except TcaError as e:
        return fail(EXIT_FAIL, _kind(e), str(e))
    except OSError as e:
        return fail(EXIT_FAIL, "os_error", f"{e}")
    except Exception as e:  # a bug: still one line, saying so
        from tca import settings

        if settings.debug():
            import traceback

            traceback.print_exc()
        return fail(EXIT_INTERNAL, "internal", f"internal error: {type(e).__name__}: {e} (please report; run with "
                                               "TCA_DEBUG=1 for the traceback)")


class StopFlag:
    """Ctrl-C (SIGINT) and SIGTERM set a flag instead of raising KeyboardInterrupt, so that a
    stream stops between two records (never inside zenoh or in the middle of writing a file)
    and ends cleanly: `with StopFlag() as stop: ... if stop: break`. Only the main thread can
    install it; elsewhere it is a flag nobody sets."""

    def __init__(self) -> None:
        import threading

        self.event = threading.Event()
        self._old: dict[int, Any] = {}

    def __bool__(self) -> bool:
        return self.event.is_set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; True if stopped meanwhile."""
        return self.event.wait(max(0.0, seconds))

    def _set(self, *_: object) -> None:
        self.event.set()

    def __enter__(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._set)
            except ValueError:  # not the main thread
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


class Progress:
    """The progress of a stream on stderr: rewritten in place on a terminal (every 0.5 s),
    else a line at the first record and then every 10 s."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self._last = 0.0
        self._first = True
        self._dirty = False

    def show(self, n: int, text: Callable[[], str]) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self._last >= 0.5:
                self._last = now
                print("\r" + text() + " ", end="", file=sys.stderr, flush=True)
                self._dirty = True
        elif n and (self._first or now - self._last >= 10.0):
            self._first, self._last = False, now
            print(text(), file=sys.stderr, flush=True)

    def end(self) -> None:
        if self._dirty:
            print("", file=sys.stderr, flush=True)


# -- tca call / tca broadcast ------------------------------------------------------------------
def _send(args: argparse.Namespace, want: str | None) -> int:
    from .cli_common import client

    cmd = "call" if want is None else "broadcast"
    state: dict[str, Any] = {"name": args.name, "class": None}

    def body() -> int:
        if args.timeout <= 0:
            raise Usage(f"--timeout must be > 0 seconds, got {args.timeout:g}")
        with client(args) as m:
            desc = _describe(m, args.name)
            cls = state["class"] = desc["class"]
            if want is not None and cls != want:
                raise Usage(f"message {args.name!r} is a {cls} message, not a broadcast; use `tca call` for it"
                            if cls in ("query", "inform") else
                            f"message {args.name!r} is a {cls} message, not a broadcast")
            if want is None and cls not in ("query", "inform"):
                hint = {"broadcast": f"`tca broadcast {args.name} DATA` sends it",
                        "goal": f"`tca goal {args.name} DATA` posts it as a top-level goal",
                        "command": f"`tca goal {args.name} DATA` posts it as a top-level command"}
                raise Usage(f"message {args.name!r} is a {cls} message; `tca call` sends queries and informs"
                            + (f"; {hint[cls]}" if cls in hint else ""))
            named = desc.get("formats") or {}
            try:
                fmt = compile_or_none(desc.get("format"), named)
            except FormatError as e:
                raise Failed(f"central's format of {args.name!r} does not compile here: {e}") from None
            value = parse_data(args.name, args.data, desc.get("format") or "", fmt)
            t0 = time.perf_counter()
            if cls == "query":
                reply = m.query(args.name, value, timeout=args.timeout)
            elif cls == "inform":
                reply = None
                m.inform(args.name, value)
            else:
                reply = None
                m.broadcast(args.name, value)
            ms = (time.perf_counter() - t0) * 1000.0
        if args.json:
            print(json.dumps({"name": args.name, "class": cls, "reply": reply, "latency_ms": round(ms, 3)},
                             default=str), flush=True)
        elif cls == "query":
            print(show(reply) if desc.get("reply_format") else f"ok ({ms:.2f} ms, no reply data)", flush=True)
        else:
            print(f"{cls} {args.name}: accepted by central ({ms:.2f} ms)", flush=True)
        return EXIT_OK

    return _run(cmd, args, body, lambda: dict(state))


def cmd_call(args: argparse.Namespace) -> int:
    return _send(args, None)


def cmd_broadcast(args: argparse.Namespace) -> int:
    return _send(args, "broadcast")


# -- tca describe ---------------------------------------------------------------------------------
def cmd_describe(args: argparse.Namespace) -> int:
    from .cli_common import client

    def body() -> int:
        with client(args) as m:
            desc = _describe(m, args.name)
            try:
                mods = m.modules().get("modules", [])
            except TcaError:
                mods = []
        named = desc.get("formats") or {}
        used = used_formats(f"{desc.get('format') or ''} {desc.get('reply_format') or ''}", named)
        handlers = list(desc.get("handlers") or [])
        on = desc.get("resources")  # handler module -> the resource it handles this message on
        by_mod = {x["name"]: x for x in mods}
        handler_res = {h: [{"name": r["name"], "capacity": r["capacity"], "in_use": r["in_use"],
                            "queued": r["queued"]} for r in by_mod.get(h, {}).get("resources", [])
                           if not isinstance(on, dict) or on.get(h) in (None, r["name"])]
                       for h in handlers}
        doc = {"name": desc["name"], "class": desc["class"], "format": desc.get("format") or "",
               "reply_format": desc.get("reply_format") or "", "defined_by": desc.get("defined_by"),
               "handlers": handlers, "handler_resources": handler_res, "formats": used}
        res = sorted(set(on.values())) if isinstance(on, dict) else []
        if res:
            doc["resource"] = res[0] if len(res) == 1 else res
        if args.json:
            print(json.dumps(doc, indent=2, default=str))
            return EXIT_OK
        print(f"{doc['name']}  ({doc['class']})")
        print(f"  format:        {doc['format'] or '(none: no data)'}")
        if doc["class"] == "query":
            print(f"  reply format:  {doc['reply_format'] or '(none: an empty reply)'}")
        print(f"  defined by:    {doc['defined_by'] or '-'}")
        if not handlers:
            print("  handlers:      none connected now (a send fails with no_handler)")
        for h in handlers:
            rs = handler_res.get(h) or []
            rtxt = ", ".join(f"{r['name']} (capacity {r['capacity']}, in use {r['in_use']}, queued {r['queued']})"
                             for r in rs)
            print(f"  handler:       {h}" + (f"; on resource {rtxt}" if rtxt else ""))
        for n, t in used.items():
            print(f"  named format:  {n} = {t}")
        return EXIT_OK

    return _run("describe", args, body, lambda: {"name": args.name})


# -- the tap: a live stream of routed messages (modules/tap.py, PROTOCOL.md §16) ----------------
def _named_formats(m: Any) -> dict[str, str]:
    """Every named format central knows ({} if it cannot say)."""
    try:
        return dict(m.modules().get("formats") or {})
    except TcaError:
        return {}


def _open_tap(m: Any, pattern: str, replies: bool) -> Any:
    """Central's tap (modules.tap.Tap) on ``pattern``, open; Failed with NO_TAP when there is none."""
    try:
        from tca.tap import Tap
    except ImportError:
        raise Failed(NO_TAP + " (this checkout has no modules/tap.py)", EXIT_FAIL, "no_tap") from None
    try:
        return Tap(m, pattern, replies=replies).open()
    except MessageError as e:
        if "unknown control operation" in str(e) and "tap" in str(e):
            raise Failed(NO_TAP, EXIT_FAIL, "no_tap") from None
        if "bad tap pattern" in str(e):
            raise Usage(f"{e} ('.' separates chunks, '*' matches within one, '**' any number of them)") from None
        raise Failed(f"central refused the tap on {pattern!r}: {_kind(e)}: {e}", EXIT_FAIL, _kind(e)) from None


class LiveTap:
    """Central's tap with notices on stderr: central forgets its taps when it stops, and
    :class:`modules.tap.Tap` makes its tap again once central is back (``Tap.retaps``); this
    says when central was lost and when the tap is back (what was routed meanwhile is missed)."""

    def __init__(self, m: Any, pattern: str, replies: bool, cmd: str) -> None:
        self.m, self.pattern, self.cmd = m, pattern, cmd
        self.tap = _open_tap(m, pattern, replies)
        self._retaps = int(getattr(self.tap, "retaps", 0))
        self._lost_said = False

    @property
    def dropped(self) -> int:
        return int(self.tap.dropped)

    def get(self, timeout: float) -> Any:
        retaps = int(getattr(self.tap, "retaps", 0))
        if retaps != self._retaps:
            self._retaps = retaps
            self._lost_said = False
            print(f"tca {self.cmd}: central is back; tapping {self.pattern!r} again (what was routed meanwhile "
                  "is missed)", file=sys.stderr, flush=True)
        elif getattr(self.m, "central_lost", False) and not self._lost_said:
            self._lost_said = True
            print(f"tca {self.cmd}: lost central at {self.m.address}; waiting for it to come back (Ctrl-C ends)",
                  file=sys.stderr, flush=True)
        return self.tap.get(timeout=timeout)

    def close(self) -> None:
        self.tap.close()


def _records(tap: Any, tick: float = 0.2) -> Iterator[Any]:
    """The tap's records, and ``None`` every ``tick`` seconds without one (so that a loop
    keeps its deadline); Ctrl-C interrupts the wait."""
    while True:
        yield tap.get(timeout=tick)


def echo_doc(rec: Any, replies: bool = True) -> dict[str, Any]:
    """A tap record as a JSON object: raw bodies in hex, with ``value`` (and ``reply_value``)
    beside them when they decode by their formats."""
    doc: dict[str, Any] = {"ts": rec.ts, "event": rec.event, "class": rec.cls, "name": rec.name,
                           "sender": rec.sender, "handler": rec.handler, "id": rec.id, "parent": rec.parent,
                           "outcome": rec.outcome, "latency_ms": rec.latency_ms, "error": rec.error,
                           "format": rec.format, "data": bytes(rec.data).hex()}
    try:
        doc["value"] = rec.decoded()
    except (TcaError, ValueError):
        pass
    if replies and rec.reply is not None:
        doc["reply_format"] = rec.reply_format
        doc["reply"] = bytes(rec.reply).hex()
        try:
            if rec.reply_format or not rec.reply:
                doc["reply_value"] = rec.decoded_reply()
        except (TcaError, ValueError):
            pass
    return doc


def _clock(ts: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(ts)) + f".{int((ts % 1) * 1000):03d}"


def echo_line(doc: dict[str, Any], limit: int | None = 400) -> str:
    """A tap record (as :func:`echo_doc`) as one human line."""
    lat = f"{doc['latency_ms']:.2f} ms" if isinstance(doc.get("latency_ms"), (int, float)) else "-"
    if not doc.get("format") and not doc.get("data"):
        data = "-"  # a message without data
    else:
        data = show(doc["value"], limit) if "value" in doc else f"0x{doc['data']}"
    outcome = f"  {doc['outcome']}  {lat}" if doc.get("outcome") else ""
    line = (f"{_clock(float(doc['ts'] or 0))}  {str(doc['class']):<9} {doc['name']}  {doc['sender']} -> "
            f"{doc['handler'] or '-'}{outcome}  {data}")
    if doc.get("error") and doc.get("outcome") != "ok":
        line += f"  ({doc['error']})"
    if "reply" in doc:
        if not doc.get("reply_format") and not doc["reply"]:
            line += "  => -"
        else:
            line += "  => " + (show(doc["reply_value"], limit) if "reply_value" in doc else f"0x{doc['reply']}")
    return line


def _positive(args: argparse.Namespace, *names: str) -> None:
    for n in names:
        v = getattr(args, n, None)
        if v is not None and v <= 0:
            raise Usage(f"--{n.replace('_', '-')} must be > 0, got {v:g}")


def cmd_echo(args: argparse.Namespace) -> int:
    from .cli_common import client

    def body() -> int:
        if args.json:
            raise Usage("echo prints a stream: use --jsonl (one JSON object per line); --json prints one document")
        _positive(args, "count", "duration")
        n = 0
        end = time.monotonic() + args.duration if args.duration else None
        with StopFlag() as stop, client(args) as m:
            tap = LiveTap(m, args.pattern, args.replies, "echo")
            try:
                if sys.stderr.isatty() and not args.jsonl:
                    print(f"echoing {args.pattern!r} from {m.address} (Ctrl-C ends it)", file=sys.stderr, flush=True)
                for rec in _records(tap):
                    if stop or (end is not None and time.monotonic() >= end):
                        break
                    if rec is None:
                        continue
                    doc = echo_doc(rec, args.replies)
                    print(json.dumps(doc, default=str) if args.jsonl else echo_line(doc, None if args.full else 400),
                          flush=True)
                    n += 1
                    if args.count and n >= args.count:
                        break
            finally:
                tap.close()
            if tap.dropped:
                print(f"tca echo: {tap.dropped} records were dropped (read too slowly)", file=sys.stderr)
        return EXIT_OK

    return _run("echo", args, body)


# -- tca record / tca replay ------------------------------------------------------------------------
def cmd_record(args: argparse.Namespace) -> int:
    from collections import OrderedDict

    from .cli_common import client
    from .mcap_io import Recorder

    def body() -> int:
        _positive(args, "count", "duration")
        if not args.file.endswith(".mcap"):
            raise Usage(f"FILE should end in .mcap, got {args.file!r}")
        replies = not args.no_replies
        progress = Progress()
        with StopFlag() as stop, client(args) as m:
            tap = LiveTap(m, args.msg, replies, "record")
            try:
                out = Recorder(args.file, source=m.address)
            except OSError as e:
                tap.close()
                raise Failed(f"cannot write {args.file}: {e}") from None
            t0 = time.monotonic()
            end = t0 + args.duration if args.duration else None
            stopped = "the duration passed"
            seen_bcast: OrderedDict[tuple[str, int], None] = OrderedDict()  # a broadcast: a record per handler
            try:
                out.formats.update(_named_formats(m))
                if progress.tty:
                    print(f"recording {args.msg!r} from {m.address} to {args.file} (Ctrl-C ends it)",
                          file=sys.stderr, flush=True)
                for rec in _records(tap):
                    now = time.monotonic()
                    if stop:
                        stopped = "interrupted"
                        break
                    if end is not None and now >= end:
                        break
                    if rec is not None:
                        if rec.cls == "broadcast":
                            k = (rec.sender, rec.id)
                            if k in seen_bcast:
                                continue
                            seen_bcast[k] = None
                            if len(seen_bcast) > 10000:
                                seen_bcast.popitem(last=False)
                        if rec.name not in out.names:
                            out.formats.update(_named_formats(m))
                        lat = rec.latency_ms
                        out.add(ts=rec.ts, cls=rec.cls, name=rec.name, sender=rec.sender, handler=rec.handler,
                                data=bytes(rec.data), format=rec.format,
                                reply=rec.reply if replies and rec.cls == "query" else None,
                                reply_format=rec.reply_format,
                                reply_ts=rec.ts + lat / 1000.0 if lat is not None else None)
                    progress.show(out.count, lambda: f"recorded {out.count} messages ({len(out.names)} names) "
                                                     f"in {time.monotonic() - t0:.1f} s")
                    if args.count and out.count >= args.count:
                        stopped = "the count was reached"
                        break
            finally:
                tap.close()
                out.formats.update(_named_formats(m))
                out.finish()
                progress.end()
            secs = time.monotonic() - t0
            dropped = tap.dropped
        doc = {"file": args.file, "messages": out.count, "replies": out.replies, "names": sorted(out.names),
               "seconds": round(secs, 3), "stopped": stopped, "dropped": dropped}
        if args.json:
            print(json.dumps(doc))
        else:
            print(f"recorded {out.count} messages ({out.replies} replies) of {len(out.names)} names in {secs:.1f} s "
                  f"to {args.file} ({stopped})" + (f"; {dropped} dropped (read too slowly)" if dropped else ""))
        return EXIT_OK

    return _run("record", args, body)


#: classes `tca replay` sends; goals and commands are not replayed (see cmd_replay's help).
REPLAYED = ("query", "inform", "broadcast")
IN_FLIGHT = 256  # messages `tca replay` has sent and central has not answered yet, at most


def cmd_replay(args: argparse.Namespace) -> int:
    import os
    import threading

    from .cli_common import client
    from .mcap_io import read_recording

    def body() -> int:
        if args.rate < 0:
            raise Usage(f"--rate must be >= 0 (0: as fast as possible), got {args.rate:g}")
        if not os.path.exists(args.file):
            raise Failed(f"no file {args.file}", EXIT_NOT_FOUND, "not_found")
        match = _matcher(args.msg) if args.msg is not None else None
        try:
            items = [r for r in read_recording(args.file) if r.role == "request"
                     and (match is None or match(r.name))]
        except Exception as e:  # not an MCAP file, or a damaged one
            raise Usage(f"cannot read {args.file} as an MCAP recording: {type(e).__name__}: {e}") from None
        from tca.protocol import pack_fixed, parse_error_payload
        import zenoh

        lock = threading.Lock()
        sent: dict[str, int] = {}
        ok: dict[str, int] = {}
        errors: dict[str, int] = {}
        skipped: dict[str, int] = {}
        outstanding = [0]
        done = threading.Condition(lock)

        def skip(why: str) -> None:
            skipped[why] = skipped.get(why, 0) + 1

        t_start = time.monotonic()
        with StopFlag() as stop, client(args) as m:
            infos: dict[str, Any] = {}
            s = m.session
            timeout = args.timeout
            ts0 = items[0].ts if items else 0.0
            wall0 = time.monotonic()
            for i, r in enumerate(items):
                if stop:
                    skipped["interrupted (not sent)"] = len(items) - i
                    break
                if r.cls not in REPLAYED:
                    skip(f"{r.cls or 'unknown class'} not replayed")
                    continue
                info = infos.get(r.name)
                if info is None:
                    try:
                        described = m.describe(r.name)
                        info = infos[r.name] = (described, m.message_info(r.name))
                    except UnknownMessage:
                        info = infos[r.name] = (None, None)
                        print(f"tca replay: message {r.name!r} is unknown to this central; its records "
                              "are skipped", file=sys.stderr)
                desc, mi = info
                if desc is None or mi is None:
                    skip("unknown message")
                    continue
                if desc["class"] != r.cls:
                    skip(f"class changed ({r.cls} recorded, {desc['class']} now)")
                    continue
                if (desc.get("format") or "") != (r.format or ""):
                    skip("format changed")
                    continue
                if args.rate > 0:
                    delay = wall0 + (r.ts - ts0) / args.rate - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        skipped["interrupted (not sent)"] = len(items) - i
                        break
                att = pack_fixed(mi.code, m.next_message_id(), 0, int(timeout * 1000)) + mi.tail
                cls = r.cls

                def on_reply(reply: zenoh.Reply, cls: str = cls) -> None:
                    with lock:
                        if reply.ok is not None:
                            ok[cls] = ok.get(cls, 0) + 1
                        else:
                            kind = str(parse_error_payload(reply.result.payload.to_bytes()).get("kind", "error"))
                            errors[kind] = errors.get(kind, 0) + 1

                def on_end() -> None:
                    with lock:
                        outstanding[0] -= 1
                        done.notify_all()

                with lock:  # at most IN_FLIGHT unanswered (central's queues have limits)
                    while outstanding[0] >= IN_FLIGHT and not stop:
                        done.wait(0.2)
                    outstanding[0] += 1
                    sent[cls] = sent.get(cls, 0) + 1
                s.get(mi.key, zenoh.handlers.Callback(on_reply, on_end, indirect=False), payload=r.data,
                      attachment=att, timeout=timeout + 1.0, consolidation=zenoh.ConsolidationMode.NONE)
            with lock:
                done.wait_for(lambda: outstanding[0] <= 0, timeout=timeout + 2.0)
        answered = sum(ok.values()) + sum(errors.values())
        unanswered = sum(sent.values()) - answered
        if unanswered > 0:
            errors["no_answer"] = errors.get("no_answer", 0) + unanswered
        secs = time.monotonic() - t_start
        doc = {"file": args.file, "records": len(items), "sent": sent, "ok": ok, "errors": errors,
               "skipped": skipped, "seconds": round(secs, 3), "rate": args.rate}
        if args.json:
            print(json.dumps(doc))
        else:
            nsent = sum(sent.values())
            by = ", ".join(f"{n} {c}" for c, n in sorted(sent.items())) or "none"
            line = f"replayed {nsent} of {len(items)} messages from {args.file} in {secs:.1f} s ({by}); " \
                   f"{sum(ok.values())} accepted or answered ok"
            if errors:
                line += "; errors: " + ", ".join(f"{k} {v}" for k, v in sorted(errors.items()))
            if skipped:
                line += "; skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(skipped.items()))
            print(line)
        return EXIT_FAIL if errors else EXIT_OK

    return _run("replay", args, body)


# -- parsers -------------------------------------------------------------------------------------------
def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    codes = ("Exit codes: 0 ok, 1 refused/failed (the error kind and text printed), 2 bad usage (also DATA "
             "that does not fit the format), 3 central unreachable, 4 no such message.")
    p = sub.add_parser(
        "call", help="send a query (print its reply) or an inform, with DATA as JSON",
        description="Send message MSG to the running system, as `ros2 service call` does: a query waits for "
                    "its reply and prints it (decoded by the reply format), an inform returns once central "
                    "accepted it. DATA is JSON text checked against the message's format (`tca describe MSG`) "
                    "before it is sent: a named struct is an object, a positional struct or array a list, an "
                    "enum its label, a pointer null or the value; for a `string` format any text that is not "
                    "a JSON string is the string itself. DATA '-' reads it from stdin. Goals and commands are "
                    "posted with `tca goal`, broadcasts sent with `tca broadcast`.",
        epilog=codes + " Example: tca call hero.battery.suffices '{\"length\": 3.0, \"arm_uses\": 1}'")
    common(p, json_flag=False)
    p.add_argument("name", metavar="MSG", help="the message name")
    p.add_argument("data", metavar="DATA", nargs="?", default=None, help="the data as JSON (none if the message "
                                                                         "has no format)")
    p.add_argument("--json", action="store_true",
                   help='print one JSON document: {"name", "class", "reply", "latency_ms"} (on failure '
                        '{"name", "class", "ok": false, "error": KIND, "message"})')
    p.set_defaults(fn=cmd_call)

    p = sub.add_parser(
        "broadcast", help="send a broadcast to every module subscribed to it",
        description="Broadcast message MSG with DATA (JSON, checked against its format as by `tca call`) to "
                    "every module that handles it, as `ros2 topic pub --once` does.", epilog=codes)
    common(p, json_flag=False)
    p.add_argument("name", metavar="MSG", help="the message name (a broadcast message)")
    p.add_argument("data", metavar="DATA", nargs="?", default=None, help="the data as JSON")
    p.add_argument("--json", action="store_true",
                   help='print one JSON document: {"name", "class", "reply": null, "latency_ms"}')
    p.set_defaults(fn=cmd_broadcast)

    p = sub.add_parser(
        "describe", help="a message's class, formats, handlers and their resources",
        description="Describe message MSG as central knows it: its class, format, reply format, the module that "
                    "defined it, the modules that handle it now and their resources, and the named formats "
                    "its formats use.", epilog=codes)
    common(p, json_flag=True)
    p.add_argument("name", metavar="MSG", help="the message name")
    p.set_defaults(fn=cmd_describe)

    p = sub.add_parser(
        "echo", help="print routed messages whose names match PATTERN as they pass (live)",
        description="Print every message central routes whose name matches PATTERN, decoded by its format, as "
                    "`ros2 topic echo` does: one line each (time, class, name, sender -> handler, outcome, "
                    "latency, data). PATTERN: '.' separates chunks, '*' matches within a chunk, '**' any number "
                    "of chunks ('hero.*', 'hero.**', '**'). Runs until Ctrl-C (exit 0), --count or --duration. "
                    "Needs a central with a tap (ctl/tap).",
        epilog="Exit codes: 0 ok (also on Ctrl-C), 1 failed (e.g. the central has no tap), 2 bad usage, "
               "3 central unreachable.")
    common(p, json_flag=False)
    p.add_argument("pattern", metavar="PATTERN", nargs="?", default="**", help="message names to show "
                                                                               "(default '**': all)")
    p.add_argument("--jsonl", action="store_true",
                   help="one JSON object per line: ts, class, name, sender, handler, outcome, latency_ms, format, "
                        "data (hex) and value (decoded, when it decodes); with --replies also reply, reply_value")
    p.add_argument("--json", action="store_true", help="refused: echo is a stream, use --jsonl")
    p.add_argument("--replies", action="store_true", help="also show each query's reply")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--full", action="store_true", help="do not shorten long data in the human lines")
    p.set_defaults(fn=cmd_echo)

    p = sub.add_parser(
        "record", help="record routed messages to an MCAP file (like `ros2 bag record`)",
        description="Record the messages central routes (from its tap) to FILE.mcap, the format rosbag2 and "
                    "Foxglove read: a channel per message name (metadata class, sender, handler, formats), the "
                    "message's format as its schema (encoding 'tca-format', data the format text), the tca body "
                    "bytes as each message's data, central's receipt time as its log time; query replies on "
                    "channel 'NAME/reply' with the reply format. Runs until Ctrl-C, --count or --duration; the "
                    "file is finished and readable in every case.",
        epilog="Exit codes: 0 ok (also on Ctrl-C), 1 failed (e.g. no tap, FILE not writable), 2 bad usage, "
               "3 central unreachable.")
    common(p, json_flag=True)
    p.add_argument("file", metavar="FILE.mcap", help="the recording to write (overwritten)")
    p.add_argument("--msg", default="**", metavar="PATTERN", help="only messages whose names match (default '**')")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    p.add_argument("--no-replies", action="store_true", help="do not record query replies")
    p.set_defaults(fn=cmd_record)

    p = sub.add_parser(
        "replay", help="send a recording's messages into a running central (like `ros2 bag play`)",
        description="Send the messages of FILE.mcap (from `tca record`) into the running central, at the recorded "
                    "pace (scaled by --rate), each with its recorded class: informs and broadcasts as such, "
                    "queries as queries (their replies counted, not printed). They are sent by the replaying "
                    "module, not by their recorded senders (central takes a sender from its key). Goals and "
                    "commands are not replayed: their nodes belong to task trees of the recorded run, and a goal "
                    "handler posts its children again by itself; post a top-level goal with `tca goal`. Messages "
                    "that central does not know, or knows with another class or format, are skipped and counted.",
        epilog="Exit codes: 0 every sent message accepted, 1 some were refused or failed (counted by kind), 2 bad "
               "usage (not an MCAP file), 3 central unreachable, 4 no such file.")
    common(p, json_flag=True)
    p.add_argument("file", metavar="FILE.mcap", help="the recording")
    p.add_argument("--rate", type=float, default=1.0, metavar="X",
                   help="speed factor: 2 twice as fast, 0.5 half; 0 as fast as possible (default 1)")
    p.add_argument("--msg", default=None, metavar="PATTERN", help="only messages whose names match")
    p.set_defaults(fn=cmd_replay)
