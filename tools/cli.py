"""`tca`: the command line of the task control architecture.

Every command that talks to central finds it by --connect or $TCA_CENTRAL
(default tcp/127.0.0.1:7447). Reading commands take --json and then print one JSON
document. Exit codes: 0 ok; 1 refused or failed (a blackboard rejection, an error
reply); 2 bad usage; 3 central unreachable; 4 not found.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
import sys
import time
from typing import Any, Callable, Sequence

from modules.errors import NotConnected, TcaError

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_FAIL", "EXIT_USAGE", "EXIT_UNREACHABLE",
           "EXIT_NOT_FOUND"]

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_NOT_FOUND = 0, 1, 2, 3, 4


def default_db() -> str:
    return os.environ.get("TCA_DB") or "tca.db"


def print_json(doc: Any) -> None:
    print(json.dumps(doc, indent=2, default=str))


def client(args: argparse.Namespace) -> Any:
    """A short-lived module for a command: `tca-cli-<pid>`."""
    from modules.sdk import Module

    return Module(f"tca-cli-{os.getpid()}", connect=args.connect, timeout=args.timeout,
                  tls_ca=getattr(args, "tls_ca", None)).connect(retry_for=1.0)


# -- tca central ------------------------------------------------------------------------------
def cmd_central(args: argparse.Namespace) -> int:
    from router.central import Central

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from router.access import OPEN, AccessPolicy, ConfigError
    from router.tls import TlsConfig, check_listen

    from router.msglog import LogRetention
    from router.tasks import Retention

    config = args.config or os.environ.get("TCA_CONFIG")
    try:
        access = AccessPolicy.load(config) if config else OPEN
        tls = TlsConfig.load(config) if config else None
        check_listen(tls, args.listen, config or "")
        retention = Retention.load(config) if config else Retention()
        log_retention = LogRetention.load(config) if config else LogRetention()
    except ConfigError as e:
        print(f"tca central: {e}", file=sys.stderr)
        return 2
    from router.transport import NativeMissing

    native = {"auto": None, "native": True, "python": False}[args.session]
    try:
        c = Central(args.listen, args.db, log_data=args.log_data, access=access, native=native, tls=tls,
                    log_retention=log_retention)
    except ValueError as e:  # a limit from the environment ($TCA_MAX_*) that is not a number >= 1
        print(f"tca central: {e} (PROTOCOL.md §15)", file=sys.stderr)
        return 2
    c.task_retention = retention  # read by the task layer (router/tasks.py) when central starts
    try:
        c.start()
    except NativeMissing as e:
        print(f"tca central: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # zenoh could not open the router (port taken, TLS files zenoh refuses, ...)
        if tls is None:
            raise
        print(f"tca central: cannot listen on {args.listen} with {tls.describe()}: {e}",
              file=sys.stderr)
        return 2
    mode = (f"access locked down by {config}" if access.enabled
            else f"access open (no [access] in {config})" if config else "access open (no --config)")
    link = (f"links encrypted by {tls.describe()}" if tls is not None
            else "links NOT encrypted (plain tcp; add [tls] to the config)")
    print(f"central: listening on {args.listen}, blackboard and log in {os.path.abspath(args.db)}, "
          f"{mode}, {link}, {c.backend} session (pid {os.getpid()})", flush=True)

    def stop(*_: object) -> None:
        c._stop.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        c.wait()
    finally:
        c._stop.clear()
        c.close()
    return EXIT_OK


# -- tca modules --------------------------------------------------------------------------------
def cmd_modules(args: argparse.Namespace) -> int:
    with client(args) as m:
        snap = m._ctl("modules", {})
    me = f"tca-cli-{os.getpid()}"
    snap["modules"] = [x for x in snap["modules"] if x["name"] != me]
    if args.json:
        print_json(snap)
        return EXIT_OK
    st = snap.get("stats", {})
    if st.get("backend") == "native":
        print(f"central: native session; {st.get('fast', 0)} of {st.get('received', 0)} messages took the fast lane")
    elif st:
        print(f"central: zenoh-python session; {st.get('received', 0)} messages")
    if not snap["modules"]:
        print("no modules connected")
    for mod in snap["modules"]:
        print(f"{mod['name']}  pid {mod['pid']}  {mod['lang']}  in flight {mod['in_flight']}")
        for r in mod["resources"]:
            print(f"  resource {r['name']}: capacity {r['capacity']}, in use {r['in_use']}, "
                  f"queued {r['queued']}, handled {r['handled']}")
        for h in mod["handles"]:
            print(f"  handles {h}")
    return EXIT_OK


# -- tca log ------------------------------------------------------------------------------------
def _log_line(r: dict[str, Any]) -> str:
    t = time.strftime("%H:%M:%S", time.localtime(r["ts"])) + f".{int((r['ts'] % 1) * 1000):03d}"
    lat = f"{r['latency_ms']:.2f} ms" if r.get("latency_ms") is not None else "-"
    line = (f"{t}  {r['class']:<9} {r['name']:<20} {r['sender']} -> {r['handler'] or '-'}  "
            f"{r['outcome']}  {lat}  {r['size']} B")
    if r.get("error") and r["outcome"] != "ok":
        line += f"  ({r['error']})"
    if "value" in r:
        v = r["value"] if isinstance(r["value"], str) else json.dumps(r["value"], default=str)
        line += "  " + (v if len(v) <= 300 else v[:297] + "...")
    elif r.get("data"):
        line += f"  0x{r['data'][:64]}{'...' if len(r['data']) > 64 else ''}"
    return line


class _LogDecoder:
    """Adds ``value`` to log rows with data: the body decoded by the message's format in
    force at the row's time (router.msglog.read_formats, the ``message_formats`` table).
    Rows keep only their hex ``data`` when no format is known or decoding fails."""

    def __init__(self, db: str) -> None:
        self.db = db
        self._formats: dict[str, list[dict[str, Any]]] = {}
        self._loaded = 0.0
        self._cache: dict[tuple[str, str], Any] = {}
        self._ok = True
        self._load()

    def _load(self) -> None:
        self._loaded = time.monotonic()
        try:
            from router.msglog import read_formats
        except ImportError:  # an older router: no message_formats table
            self._ok = False
            return
        try:
            self._formats = read_formats(self.db)
        except Exception:  # an unreadable or locked file: no decoding, the rows still print
            self._formats = {}

    def _row(self, name: str, ts: float) -> dict[str, Any] | None:
        rows = self._formats.get(name)
        if not rows:
            return None
        best = rows[0]
        for f in rows:
            if f["ts"] <= ts:
                best = f
            else:
                break
        return best

    def __call__(self, r: dict[str, Any]) -> dict[str, Any]:
        if not self._ok or r.get("data") is None:
            return r
        f = self._row(r["name"], r["ts"])
        if (f is None or f["ts"] > r["ts"]) and time.monotonic() - self._loaded > 1.0:
            self._load()  # following: a definition newer than the last read
            f = self._row(r["name"], r["ts"])
        if f is None:
            return r
        text = f.get("format") or ""
        named = f.get("named") or {}
        key = (text, json.dumps(named, sort_keys=True))
        try:
            fmt = self._cache.get(key)
            if fmt is None and text:
                from modules.formats import FormatRegistry

                reg = FormatRegistry()
                for n, t in named.items():
                    reg.define(n, t)
                fmt = self._cache[key] = reg.compile(text)
            r["value"] = fmt.decode(bytes.fromhex(r["data"])) if fmt is not None else None
        except (TcaError, ValueError):
            pass
        return r


def cmd_log(args: argparse.Namespace) -> int:
    from router.msglog import follow_log, read_log

    if not os.path.exists(args.db):
        print(f"tca log: no database at {args.db} (give --db or set TCA_DB)", file=sys.stderr)
        return EXIT_NOT_FOUND
    decode = _LogDecoder(args.db)
    if args.follow:
        try:
            for r in follow_log(args.db, module=args.module, msg=args.msg, start_last=args.limit or 20):
                r = decode(r)
                print(json.dumps(r, default=str) if args.json else _log_line(r), flush=True)
        except KeyboardInterrupt:
            pass
        return EXIT_OK
    rows = [decode(r) for r in read_log(args.db, module=args.module, msg=args.msg, limit=args.limit)]
    if args.json:
        print_json(rows)
    else:
        for r in rows:
            print(_log_line(r))
    return EXIT_OK


# -- parser ---------------------------------------------------------------------------------------
def _common(p: argparse.ArgumentParser, *, json_flag: bool = False) -> None:
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="central's zenoh endpoint (default $TCA_CENTRAL or tcp/127.0.0.1:7447)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for an answer (default 10)")
    p.add_argument("--tls-ca", default=None, metavar="PEM",
                   help="for a tls/ endpoint: the CA certificate that signed central's (default $TCA_TLS_CA)")
    if json_flag:
        p.add_argument("--json", action="store_true", help="print one JSON document")


def build_parser() -> argparse.ArgumentParser:
    from . import cli_bb, cli_bench, cli_tree, cli_view

    parser = argparse.ArgumentParser(
        prog="tca", description="tca: a task control architecture for robots, with a global constraint "
                                "database (the blackboard) at its hub.",
        epilog="Exit codes: 0 ok, 1 refused/failed, 2 bad usage, 3 central unreachable, 4 not found.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("central", help="run central control (the zenoh router, dispatcher and blackboard)",
                       description="Run central: a zenoh session in router mode that routes every message, "
                                   "owns the blackboard and keeps the message log.")
    p.add_argument("--listen", default=os.environ.get("TCA_LISTEN", "tcp/127.0.0.1:7447"), metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (default $TCA_LISTEN or tcp/127.0.0.1:7447); "
                        "tls/<host>:<port> when the config has a [tls] table (it must then)")
    p.add_argument("--db", default=default_db(), help="SQLite file for the blackboard and the log "
                                                      "(default $TCA_DB or tca.db)")
    p.add_argument("--log-data", action="store_true", help="keep every message body in the log")
    p.add_argument("--config", metavar="TOML", help="access policy: users, passwords, ACL and blackboard "
                   "write permissions ([access]), TLS certificates ([tls]) and the retention of ended task trees "
                   "([tasks.retention]) (default $TCA_CONFIG; "
                   "none: open access, plain tcp). See tca.example.toml")
    p.add_argument("--session", choices=["auto", "native", "python"], default="auto",
                   help="the router session: native (Rust, with the fast lane; built by make, or "
                        "`python -m tools.native`), python (zenoh-python), or auto: native when built, "
                        "unless $TCA_NATIVE=0 (default)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(fn=cmd_central)

    p = sub.add_parser("modules", help="list connected modules, their messages and queues",
                       description="List the modules connected to central, with their resources, queues "
                                   "and handled messages.")
    _common(p, json_flag=True)
    p.set_defaults(fn=cmd_modules)

    p = sub.add_parser("log", help="read the message log (also when central is not running)",
                       description="Read central's message log from the SQLite file. Rows with data (central "
                                   "run with --log-data, or a sender that asked for it) show it decoded by the "
                                   "message's format in force at the row's time; --json gives it as \"value\" "
                                   "beside the raw \"data\" (hex), which alone stays when no format is known "
                                   "or the bytes do not decode.")
    p.add_argument("--db", default=default_db(), help="the database file (default $TCA_DB or tca.db)")
    p.add_argument("--follow", "-f", action="store_true", help="keep printing new records")
    p.add_argument("--json", action="store_true", help="print JSON (one document; one line per record with -f)")
    p.add_argument("--module", help="only messages sent or handled by this module")
    p.add_argument("--msg", help="only messages of this name")
    p.add_argument("--limit", type=int, default=None, help="only the newest N records")
    p.set_defaults(fn=cmd_log)

    cli_bb.add_parser(sub, _common)
    cli_tree.add_parsers(sub, _common)
    cli_view.add_parsers(sub, _common)
    cli_bench.add_parser(sub)
    from . import cli_hero, cli_rover

    cli_rover.add_parsers(sub, _common)
    cli_hero.add_parsers(sub, _common)
    from . import cli_shell

    cli_shell.add_parsers(sub, _common)
    return parser


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    from .cli_tree import rewrite_argv

    parser = build_parser()
    args = parser.parse_args(rewrite_argv(list(sys.argv[1:] if argv is None else argv)))
    fn: Callable[[argparse.Namespace], int] = args.fn
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL and threading.current_thread() is threading.main_thread():
        # SIGTERM unwinds like Ctrl-C, so that a command's `finally` stops what it started
        # (`tca hero run` its module processes, a bench its central); commands that stop
        # on their own terms (central, echo, record) install their own handler
        signal.signal(signal.SIGTERM, _terminated)
    try:
        return fn(args)
    except NotConnected as e:
        print(f"tca {args.command}: {e}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except KeyError as e:  # NotFound is a KeyError too
        print(f"tca {args.command}: {e}", file=sys.stderr)
        return EXIT_NOT_FOUND
    except TcaError as e:
        print(f"tca {args.command}: {e}", file=sys.stderr)
        return EXIT_FAIL
    except BrokenPipeError:
        return EXIT_OK
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
