"""`tca`: the command line of the task control architecture.

Every command that talks to central finds it by --connect or $TCA_CENTRAL
(default tcp/127.0.0.1:7447). Reading commands take --json and then print one JSON
document; streams take --jsonl (one JSON object per line). Exit codes (tools/exit_codes.py):
0 ok; 1 refused or failed (a blackboard rejection, an error reply); 2 bad usage; 3 central
unreachable; 4 not found; 5 internal error; 130 interrupted. No command prints a traceback
(TCA_DEBUG=1 prints it for an internal error).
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

from tca import settings
from tca.errors import NotConnected, TcaError

from .exit_codes import (EPILOG, EXIT_FAIL, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_NOT_FOUND, EXIT_OK,
                         EXIT_UNREACHABLE, EXIT_USAGE, UsageError, strip_source)
from .cli_common import (CLI_PREFIX, central_endpoint, cli_module_name, client, connect_wait, default_db,
                         endpoint_problem, error, is_helper_module, parse_time, positive_float, positive_int,
                         print_json)

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_FAIL", "EXIT_USAGE", "EXIT_UNREACHABLE",
           "EXIT_NOT_FOUND", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "cli_module_name", "is_helper_module",
           "error", "positive_float", "positive_int", "parse_time", "CLI_PREFIX", "client", "connect_wait",
           "default_db", "endpoint_problem", "print_json"]


# -- tca central ------------------------------------------------------------------------------
def _check_listen(listen: str) -> str | None:
    """What is wrong with a --listen endpoint (None if it looks right)."""
    return endpoint_problem(listen, "--listen")


def _check_db(db: str) -> str | None:
    """What is wrong with central's --db (None if it can be used)."""
    folder = os.path.dirname(os.path.abspath(db))
    if not os.path.isdir(folder):
        return f"cannot use --db {db}: the directory {folder} does not exist (create it or choose another path)"
    if os.path.isdir(db):
        return f"cannot use --db {db}: it is a directory (give a file path, e.g. {os.path.join(db, 'tca.db')})"
    if os.path.exists(db) and not _is_sqlite(db):
        return f"cannot use --db {db}: it is not a tca database (not an SQLite file); give another path"
    return None


def _is_sqlite(path: str) -> bool:
    """Empty, or starting with SQLite's header."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return False
    return head == b"" or head == b"SQLite format 3\x00"


def _start_error(listen: str, e: BaseException) -> str:
    """A failure of zenoh to open the router, in words."""
    text = strip_source(str(e))
    low = text.lower()
    if "address already in use" in low or "addrinuse" in low or "os error 98" in low or "can not create a new" in low \
            or "cannot bind" in low or "unable to bind" in low:
        return (f"cannot listen on {listen}: the port is taken (another central, or another program, listens "
                f"there; `tca modules --connect {listen}` tells if it is a central); stop it or choose another "
                f"--listen ({text})")
    return f"cannot listen on {listen}: {text}"


def cmd_central(args: argparse.Namespace) -> int:
    problem = _check_listen(args.listen) or _check_db(args.db)
    if problem:
        error("central", problem)
        return EXIT_USAGE
    from tca.router.central import Central, DbInUse

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from tca.router.access import OPEN, AccessPolicy, ConfigError
    from tca.router.tls import TlsConfig, check_listen

    from tca.router.msglog import LogRetention
    from tca.router.tasks import Retention

    config = args.config or settings.config()
    try:
        access = AccessPolicy.load(config) if config else OPEN
        tls = TlsConfig.load(config) if config else None
        check_listen(tls, args.listen, config or "")
        retention = Retention.load(config) if config else Retention()
        log_retention = LogRetention.load(config) if config else LogRetention()
    except ConfigError as e:
        error("central", e)
        return EXIT_USAGE
    from tca.router.transport import NativeMissing

    native = {"auto": None, "native": True, "python": False}[args.session]
    try:
        c = Central(args.listen, args.db, log_data=args.log_data, access=access, native=native, tls=tls,
                    log_retention=log_retention)
    except ValueError as e:  # a limit from the environment ($TCA_MAX_*) that is not a number >= 1
        error("central", f"{e} (PROTOCOL.md §15)")
        return EXIT_USAGE
    c.task_retention = retention  # read by the task layer (router/tasks.py) when central starts
    try:
        c.start()
    except DbInUse as e:
        error("central", e)
        return EXIT_FAIL
    except NativeMissing as e:
        error("central", e)
        return EXIT_USAGE
    except TcaError:
        raise
    except Exception as e:  # zenoh could not open the router (port taken, TLS files zenoh refuses, ...)
        import sqlite3

        if isinstance(e, sqlite3.DatabaseError):
            error("central", f"cannot use --db {args.db}: {e} (is it a tca database?)")
            return EXIT_USAGE
        what = _start_error(args.listen, e)
        error("central", what if tls is None else f"{what} (with {tls.describe()})")
        return EXIT_FAIL
    mode = (f"access locked down by {config}" if access.enabled
            else f"access open (no [access] in {config})" if config else "access open (no --config)")
    link = (f"links encrypted by {tls.describe()}" if tls is not None
            else "links NOT encrypted (plain tcp; add [tls] to the config)")
    print(f"central: listening on {args.listen}, blackboard and log in {os.path.abspath(args.db)}, "
          f"{mode}, {link}, {c.backend} session (pid {os.getpid()})", flush=True)

    def stop(*_: object) -> None:
        c.stop()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        c.wait()
    finally:
        c.close()
    return EXIT_OK


# -- tca modules --------------------------------------------------------------------------------
def cmd_modules(args: argparse.Namespace) -> int:
    with client(args) as m:
        snap = m.modules()
    me = m.name
    mods = [x for x in snap["modules"] if x["name"] != me]
    hidden = [x for x in mods if is_helper_module(x["name"])]
    if not args.all:
        mods = [x for x in mods if not is_helper_module(x["name"])]
    snap["modules"] = mods
    snap["hidden"] = 0 if args.all else len(hidden)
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
    if snap["hidden"]:
        print(f"({snap['hidden']} helper module(s) of tca's own tools hidden; --all shows them)")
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
            from tca.router.msglog import read_formats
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
                from tca.formats import FormatRegistry

                reg = FormatRegistry()
                for n, t in named.items():
                    reg.define(n, t)
                fmt = self._cache[key] = reg.compile(text)
            r["value"] = fmt.decode(bytes.fromhex(r["data"])) if fmt is not None else None
        except (TcaError, ValueError):
            pass
        return r


def _log_db(args: argparse.Namespace) -> tuple[str, str]:
    """The database `tca log` reads, and why: --db / $TCA_DB if given, else the file the
    running central uses (its ctl ping), else ./tca.db."""
    if args.db:
        return args.db, "--db"
    if settings.db():
        return settings.db() or "", "$TCA_DB"
    sdk_log = logging.getLogger("tca.module")
    level = sdk_log.level
    sdk_log.setLevel(logging.ERROR)  # no "waiting for central" line: no central is a normal case here
    try:
        from tca.sdk import Module

        with Module(cli_module_name(), connect=central_endpoint(args), timeout=min(args.timeout, 3.0),
                    tls_ca=getattr(args, "tls_ca", None)).connect(retry_for=min(0.5, connect_wait())) as m:
            db = m.ping().get("db")
        if db:
            return str(db), "central's database"
    except TcaError:
        pass
    finally:
        sdk_log.setLevel(level)
    return "tca.db", "central not reachable"


def cmd_log(args: argparse.Namespace) -> int:
    from tca.router.msglog import follow_log, read_log

    if args.follow and args.json:
        error("log", "--follow prints a stream: use --jsonl (one JSON object per line), not --json")
        return EXIT_USAGE
    args.db, why = _log_db(args)
    if why != "--db":
        print(f"tca log: reading {os.path.abspath(args.db)} ({why})", file=sys.stderr)
    if not os.path.exists(args.db):
        error("log", f"no database at {args.db} (give --db or set TCA_DB)")
        return EXIT_NOT_FOUND
    from .cli_bb import check_database

    problem = check_database(args.db)
    if problem:
        error("log", problem)
        return EXIT_USAGE
    if check_database(args.db, "messages"):
        error("log", f"no message log in {args.db} (no central has run on it; give --db the file central uses)")
        return EXIT_NOT_FOUND
    decode = _LogDecoder(args.db)
    if args.follow:
        try:
            for r in follow_log(args.db, module=args.module, msg=args.msg, start_last=args.limit or 20):
                r = decode(r)
                print(json.dumps(r, default=str) if args.jsonl else _log_line(r), flush=True)
        except KeyboardInterrupt:
            pass
        return EXIT_OK
    rows = [decode(r) for r in read_log(args.db, module=args.module, msg=args.msg, limit=args.limit)]
    if args.json:
        print_json(rows)
    elif args.jsonl:
        for r in rows:
            print(json.dumps(r, default=str))
    else:
        for r in rows:
            print(_log_line(r))
    return EXIT_OK


# -- tca completion ----------------------------------------------------------------------------------
def cmd_completion(args: argparse.Namespace) -> int:
    import argcomplete

    print(argcomplete.shellcode(["tca"], shell=args.shell))
    return EXIT_OK


# -- parser ---------------------------------------------------------------------------------------
def _common(p: argparse.ArgumentParser, *, json_flag: bool = False) -> None:
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="central's zenoh endpoint (default $TCA_CENTRAL or tcp/127.0.0.1:7447)")
    p.add_argument("--timeout", type=positive_float, default=10.0,
                   help="seconds to wait for an answer, a positive number (default 10)")
    p.add_argument("--tls-ca", default=None, metavar="PEM",
                   help="for a tls/ endpoint: the CA certificate that signed central's (default $TCA_TLS_CA)")
    if json_flag:
        p.add_argument("--json", action="store_true", help="print one JSON document")


def version_text() -> str:
    """``tca <version> (protocol <n>)``: the installed distribution's version and the wire protocol."""
    from importlib import metadata

    try:
        v = metadata.version("tca")
    except metadata.PackageNotFoundError:
        v = "unknown (not installed; `pip install -e .`)"
    from tca.protocol import PROTOCOL_VERSION

    return f"tca {v} (protocol {PROTOCOL_VERSION})"


class _Version(argparse.Action):
    """--version, computed only when asked (start-up stays light)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kw: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="print tca's version and protocol version, then exit")

    def __call__(self, parser: argparse.ArgumentParser, *_: Any, **__: Any) -> None:
        print(version_text())
        parser.exit(EXIT_OK)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    from . import cli_bb, cli_bench, cli_tree, cli_view

    parser = argparse.ArgumentParser(
        prog="tca", description="tca: a task control architecture for robots, with a global constraint "
                                "database (the blackboard) at its hub.",
        epilog=EPILOG + " Reading commands take --json (one JSON document), streams --jsonl (one object per "
                        "line). TCA_DEBUG=1 prints the traceback of an internal error. Shell completion: "
                        "eval \"$(tca completion bash)\" (or zsh).")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("central", help="run central control (the zenoh router, dispatcher and blackboard)",
                       description="Run central: a zenoh session in router mode that routes every message, "
                                   "owns the blackboard and keeps the message log. It holds <db>.central.lock "
                                   "while it runs: a second central on the same database is refused.",
                       epilog=EPILOG)
    p.add_argument("--listen", default=settings.listen("tcp/127.0.0.1:7447"), metavar="ENDPOINT",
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
                        "`python -m tca.tools.native`), python (zenoh-python), or auto: native when built, "
                        "unless $TCA_NATIVE=0 (default)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(fn=cmd_central)

    p = sub.add_parser("modules", help="list connected modules, their messages and queues",
                       description="List the modules connected to central, with their resources, queues "
                                   "and handled messages. The helper modules of tca's own tools (tca-cli-*, "
                                   "tca-view-*, tca.*) are hidden unless --all.", epilog=EPILOG)
    _common(p, json_flag=True)
    p.add_argument("--all", action="store_true", help="also list tca's own helper modules")
    p.set_defaults(fn=cmd_modules)

    p = sub.add_parser("log", help="read the message log (also when central is not running)",
                       description="Read central's message log from the SQLite file: --db, else $TCA_DB, else "
                                   "the file the running central uses (asked at --connect), else ./tca.db; it "
                                   "says which file it read. Rows with data (central "
                                   "run with --log-data, or a sender that asked for it) show it decoded by the "
                                   "message's format in force at the row's time; --json gives it as \"value\" "
                                   "beside the raw \"data\" (hex), which alone stays when no format is known "
                                   "or the bytes do not decode.", epilog=EPILOG)
    _common(p)
    p.add_argument("--db", default=None, help="the database file (default $TCA_DB, else central's, else tca.db)")
    p.add_argument("--follow", "-f", action="store_true", help="keep printing new records (a stream: --jsonl)")
    p.add_argument("--json", action="store_true", help="print one JSON document (a list of records)")
    p.add_argument("--jsonl", action="store_true", help="print one JSON object per line (with -f, as they come)")
    p.add_argument("--module", help="only messages sent or handled by this module")
    p.add_argument("--msg", help="only messages of this name")
    p.add_argument("--limit", type=positive_int, default=None, help="only the newest N records")
    p.set_defaults(fn=cmd_log)

    cli_bb.add_parser(sub, _common)
    cli_tree.add_parsers(sub, _common)
    cli_view.add_parsers(sub, _common)
    cli_bench.add_parser(sub, full=command in (None, "bench"))
    from . import cli_hero, cli_rover

    cli_rover.add_parsers(sub, _common)
    cli_hero.add_parsers(sub, _common)
    from . import cli_shell

    cli_shell.add_parsers(sub, _common)
    from . import cli_up

    cli_up.add_parsers(sub, _common)

    p = sub.add_parser("completion", help="print the shell completion script (eval it in your shell's rc file)",
                       description="Print the script that completes tca's commands and options in bash or "
                                   "zsh. Add to ~/.bashrc:  eval \"$(tca completion bash)\"  (zsh: "
                                   "eval \"$(tca completion zsh)\" in ~/.zshrc).", epilog=EPILOG)
    p.add_argument("shell", choices=["bash", "zsh"], help="the shell")
    p.set_defaults(fn=cmd_completion)
    return parser


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def command_name(args: argparse.Namespace) -> str:
    """``bb get``, ``bench route``, ``tree prune``, ``central``: the command as typed."""
    from .cli_tree import PRUNE_COMMAND

    cmd = str(getattr(args, "command", "") or "")
    if cmd == PRUNE_COMMAND:
        return "tree prune"
    for attr in ("bb_op", "bench", "rover_command", "hero_command"):
        sub = getattr(args, attr, None)
        if isinstance(sub, str) and sub:
            return f"{cmd} {sub}"
    return cmd


class _Watched:
    """A stream that remembers whether anything was written (stdout) or what was written
    last (stderr), delegating everything else; installed for --json commands only."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream  # the stream it stands for
        self.written = False
        self.last = ""

    def write(self, text: str) -> int:
        if text.strip():
            self.written = True
            self.last = text.strip()
        return self.stream.write(text)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


#: the error kind of a --json failure document, by exit code
_KIND_OF_CODE = {EXIT_FAIL: "failed", EXIT_USAGE: "usage", EXIT_UNREACHABLE: "not_connected",
                 EXIT_NOT_FOUND: "not_found", EXIT_INTERNAL: "internal", EXIT_INTERRUPTED: "interrupted"}


def _run(name: str, fn: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a command; every failure is one message on stderr and an exit code of the table.
    With --json, a failure that printed nothing on stdout also prints one document there:
    {"ok": false, "error": KIND, "message", "exit"}."""
    if getattr(args, "json", False) is not True:
        return _guarded(name, fn, args)
    out, err = _Watched(sys.stdout), _Watched(sys.stderr)
    sys.stdout, sys.stderr = out, err
    try:
        code = _guarded(name, fn, args)
    finally:
        sys.stdout, sys.stderr = out.stream, err.stream
    if code != EXIT_OK and not out.written:
        prefix = f"tca {name}: "
        message = err.last.splitlines()[0] if err.last else ""
        print(json.dumps({"ok": False, "error": getattr(args, "error_kind", None) or _KIND_OF_CODE.get(code, "failed"),
                          "message": message[len(prefix):] if message.startswith(prefix) else message,
                          "exit": code}))
    return code


def _guarded(name: str, fn: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """``fn(args)`` with every exception turned into one message and an exit code."""
    try:
        if hasattr(args, "connect"):  # every command that talks to central: a malformed endpoint is usage
            central_endpoint(args)
        return fn(args)
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except SystemExit:
        raise
    except Exception as e:
        code, kind, text = _failure(name, e)
        print(text, file=sys.stderr)
        args.error_kind = kind
        return code


def _failure(name: str, e: Exception) -> tuple[int, str, str]:
    """(exit code, error kind, the stderr text) of a command's exception."""
    from tca.blackboard.errors import NotFound as BbNotFound
    from tca.blackboard.errors import ParseError
    from tca.errors import UnknownMessage

    def line(text: object) -> str:
        return f"tca {name}: {strip_source(str(text))}"

    if isinstance(e, UsageError):
        return EXIT_USAGE, "usage", line(e)
    if isinstance(e, NotConnected):
        return EXIT_UNREACHABLE, "not_connected", line(e)
    if isinstance(e, ParseError):
        from .cli_bb import describe_parse_error

        return EXIT_USAGE, "parse_error", describe_parse_error(name, e)
    if isinstance(e, (BbNotFound, UnknownMessage)) or (isinstance(e, TcaError) and (
            getattr(e, "kind", "") == "not_found" or isinstance(e, KeyError))):
        return EXIT_NOT_FOUND, str(getattr(e, "kind", "") or "not_found"), line(e)
    if isinstance(e, TcaError):
        return EXIT_FAIL, str(getattr(e, "kind", "") or type(e).__name__), line(e)
    if isinstance(e, ModuleNotFoundError):  # `pip install tca` without the extra this command needs
        from .extras import missing_extra

        hint = missing_extra(e)
        if hint:
            return EXIT_FAIL, "missing_extra", line(hint)
    from .capi import CMakeMissing
    from .rust import CargoMissing

    if isinstance(e, (CargoMissing, CMakeMissing)):  # a build tool this command needs is not installed
        return EXIT_FAIL, "missing_tool", line(e)
    if settings.debug():  # a bug: one line, the traceback on demand
        import traceback

        traceback.print_exception(e)
    return EXIT_INTERNAL, "internal", (f"tca {name}: internal error: {type(e).__name__}: {strip_source(str(e))} "
                                       "(please report; run with TCA_DEBUG=1 for the traceback)")


def _quiet_stdout() -> None:
    """After a closed pipe (`tca ... | head`): no second error when Python flushes stdout at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: Sequence[str] | None = None) -> int:
    from .cli_tree import rewrite_argv

    argv = list(sys.argv[1:] if argv is None else argv)
    completing = "_ARGCOMPLETE" in os.environ
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(None if completing else (first or ""))
    if completing:  # the shell asks for completions (tca completion bash)
        import argcomplete

        argcomplete.autocomplete(parser)
    if not argv:
        parser.print_help()
        return EXIT_USAGE
    try:
        args = parser.parse_args(rewrite_argv(argv))
    except SystemExit as e:  # --help, --version (0) or a usage error (2): argparse printed it
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    fn: Callable[[argparse.Namespace], int] = args.fn
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL and threading.current_thread() is threading.main_thread():
        # SIGTERM unwinds like Ctrl-C, so that a command's `finally` stops what it started
        # (`tca hero run` its module processes, a bench its central); commands that stop
        # on their own terms (central, echo, record) install their own handler
        signal.signal(signal.SIGTERM, _terminated)
    return _run(command_name(args), fn, args)


if __name__ == "__main__":
    sys.exit(main())
