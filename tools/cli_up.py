"""`tca up SYSTEM.toml` and `tca down`: a whole system (central and its modules) from one file.

The file format is described in :mod:`tca.router.system`. `tca up` prints state changes as
lines on stderr (``--jsonl``: one JSON object per state change on stdout instead); it
stops everything on Ctrl-C or SIGTERM and exits 0; 1 when a required module fails for
good or central exits; 2 for a bad file; 3 when central cannot start or be reached.
`tca down` sends SIGTERM to the `tca up` recorded in the run directory and waits.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from tca.router.system import (STATE_FILE, CentralFailed, ConfigError, Supervisor, load_system, pid_alive,
                          read_state)

__all__ = ["add_parsers", "cmd_up", "cmd_down", "main"]

from tca.tools.exit_codes import EXIT_FAIL, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNREACHABLE, EXIT_USAGE

UP_EPILOG = """examples:
  tca up rover/system.toml                      # central + sim, mapper, planner; Ctrl-C stops all
  tca up rover/system.toml --set terrain=rocky --set seed=2
  tca up hero/system.toml --jsonl > events.jsonl   # state changes as JSON lines on stdout
  tca up my.toml --connect tcp/10.0.0.2:7447    # modules only, on a running central
  tca up my.toml --listen tcp/127.0.0.1:0       # central on any free port
  tca up my.toml --detach && tca down my.toml   # in the background, then stop it
  tca up my.toml --check                        # only check the file

The file format: `python -c "import tca.router.system; help(tca.router.system)"` (or router/system.py).
Exit codes: 0 stopped by Ctrl-C/SIGTERM/tca down, 1 a required module failed for good or
central exited, 2 bad file or usage, 3 central could not start (e.g. port busy) or be reached."""

DOWN_EPILOG = """examples:
  tca down rover/system.toml      # the run directory named by the file
  tca down --name rover           # .tca/up/rover/
  tca down --run-dir out/run

Exit codes: 0 stopped (or nothing was running), 1 it did not stop in time, 2 bad usage."""


def _say(text: str) -> None:
    print(f"tca up: {text}", file=sys.stderr, flush=True)


def _line(e: dict[str, Any]) -> str:
    bits = [f"{e['module']:<14} {e['state']:<9}"]
    if e.get("pid"):
        bits.append(f"pid {e['pid']}")
    if e.get("exit") is not None:
        bits.append(f"exit {e['exit']}")
    if e.get("restarts"):
        bits.append(f"restarts {e['restarts']}")
    if e.get("detail"):
        bits.append(str(e["detail"]))
    return "  ".join(bits)


def _printer(jsonl: bool, quiet: bool) -> Callable[[dict[str, Any]], None]:
    def on_event(e: dict[str, Any]) -> None:
        if jsonl:
            print(json.dumps(e), flush=True)
        elif not quiet or e["state"] in ("failed", "backoff"):
            _say(_line(e))
    return on_event


def _overrides(pairs: Sequence[str]) -> dict[str, str]:
    out = {}
    for p in pairs:
        k, sep, v = p.partition("=")
        if not sep or not k:
            raise ConfigError(f"--set {p!r}: expected NAME=VALUE")
        out[k] = v
    return out


def _load(args: argparse.Namespace) -> Any:
    spec = load_system(args.file, _overrides(args.set or []), args.run_dir)
    if args.connect:
        spec.central.connect = args.connect
    elif args.listen:
        spec.central.listen = args.listen
    return spec


def cmd_up(args: argparse.Namespace) -> int:
    if args.json:
        print("tca up: prints a stream of state changes: use --jsonl (one JSON object per line)", file=sys.stderr)
        return EXIT_USAGE
    try:
        spec = _load(args)
    except ConfigError as e:
        print(f"tca up: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.check:
        print(f"tca up: {args.file}: ok: system {spec.name!r}, modules in start order: "
              f"{', '.join(spec.order())}; run directory {spec.run_dir}", file=sys.stderr)
        return EXIT_OK
    st = read_state(spec.run_dir)
    if st and pid_alive(int(st.get("pid", 0))) and st.get("pid") != os.getpid():
        print(f"tca up: system {spec.name!r} is already up (pid {st['pid']}, run directory {spec.run_dir}); "
              f"`tca down {args.file}` stops it", file=sys.stderr)
        return EXIT_FAIL
    if getattr(args, "tls_ca", None):  # for the pings of a tls/ central, and the modules
        os.environ["TCA_TLS_CA"] = args.tls_ca
    if args.detach:
        try:
            return _detach(args, spec)
        except OSError as e:
            print(f"tca up: cannot write in the run directory {spec.run_dir}: {e.strerror or e}", file=sys.stderr)
            return EXIT_FAIL
    sup = Supervisor(spec, _printer(args.jsonl, args.quiet))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, sup.request_stop)
    if not args.jsonl:
        _say(f"system {spec.name!r} from {args.file}; logs in {spec.run_dir}/; Ctrl-C stops it")
    try:
        code = sup.run()
    except CentralFailed as e:
        _say(str(e))
        return EXIT_UNREACHABLE if not sup.central_ready else EXIT_FAIL
    except OSError as e:  # the run directory or a log file cannot be written
        _say(f"cannot write in the run directory {spec.run_dir}: {e.strerror or e} "
             f"(choose another with --run-dir, or run_dir in {args.file})")
        return EXIT_FAIL
    if sup.fatal:
        _say(f"stopped the system: {sup.fatal}")
    elif not args.jsonl:
        _say(f"system {spec.name!r} stopped")
    return code


def _detach(args: argparse.Namespace, spec: Any) -> int:
    """Run `tca up` again in the background (its own session, output in up.log); wait until
    every module is ready or it has exited."""
    spec.run_dir.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "tca.tools.cli_up", "up", str(args.file), "--run-dir", str(spec.run_dir)]
    argv += [f"--set={s}" for s in args.set or []] + (["--connect", args.connect] if args.connect else [])
    argv += ["--listen", args.listen] if args.listen else []
    log = open(spec.run_dir / "up.log", "ab")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True, env=env)
    log.close()
    deadline = time.monotonic() + args.wait
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            print(f"tca up: the detached `tca up` exited with {proc.returncode}; see {spec.run_dir / 'up.log'}",
                  file=sys.stderr)
            return proc.returncode or EXIT_FAIL
        st = read_state(spec.run_dir)
        if st and st.get("pid") == proc.pid and st.get("modules") and all(
                m["state"] == "ready" for m in st["modules"].values()):
            how = f"--run-dir {spec.run_dir}" if args.run_dir else str(args.file)
            print(f"tca up: system {spec.name!r} is up (pid {proc.pid}, central {st['central']}); "
                  f"`tca down {how}` stops it", file=sys.stderr)
            return EXIT_OK
        time.sleep(0.1)
    print(f"tca up: system {spec.name!r} not ready after {args.wait:g} s; it keeps trying (pid {proc.pid}, "
          f"{spec.run_dir / 'up.log'})", file=sys.stderr)
    return EXIT_FAIL


def cmd_down(args: argparse.Namespace) -> int:
    if args.run_dir:
        run_dir = Path(args.run_dir).resolve()
    elif args.name:
        run_dir = (Path(".tca") / "up" / args.name).resolve()
    elif args.file:
        try:
            run_dir = load_system(args.file).run_dir
        except ConfigError as e:
            print(f"tca down: {e}", file=sys.stderr)
            return EXIT_USAGE
    else:
        print("tca down: give the system file, --name NAME or --run-dir DIR", file=sys.stderr)
        return EXIT_USAGE
    st = read_state(run_dir)
    pid = int(st.get("pid") or 0) if st else 0
    if not st or not pid_alive(pid):
        if st:
            (run_dir / STATE_FILE).unlink(missing_ok=True)
        print(f"tca down: nothing is running in {run_dir}" + (" (removed a stale state file)" if st else ""),
              file=sys.stderr)
        return EXIT_OK
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        print(f"tca down: nothing is running in {run_dir}", file=sys.stderr)
        return EXIT_OK
    wait = args.wait if args.wait is not None else float(st.get("stop_timeout") or 30.0)
    deadline = time.monotonic() + wait
    while pid_alive(pid):
        if time.monotonic() > deadline:
            print(f"tca down: `tca up` (pid {pid}) still running after {wait:g} s", file=sys.stderr)
            return EXIT_FAIL
        time.sleep(0.05)
    print(f"tca down: stopped system {st.get('name')!r} (pid {pid})", file=sys.stderr)
    return EXIT_OK


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    """Register `up` and `down` on the `tca` subparsers."""
    p = sub.add_parser("up", help="start a whole system (central and modules) from a TOML file",
                       description="Start central (unless the file or --connect names a running one) and the "
                                   "modules of SYSTEM.toml in dependency order; restart them per their policy; "
                                   "write their output to the run directory; stop everything on Ctrl-C or "
                                   "SIGTERM (or `tca down`).",
                       epilog=UP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="SYSTEM.toml", help="the system file")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="set a [vars] variable (repeatable)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="logs and state here (default: the file's run_dir, else .tca/up/<name>/)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="central listens here instead of the file's [central] listen (port 0: a free port)")
    p.add_argument("--jsonl", action="store_true",
                   help="state changes as JSON lines on stdout (t, module, state, pid, exit, restarts, detail)")
    p.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # refused: a stream takes --jsonl
    p.add_argument("-q", "--quiet", action="store_true", help="only failures on stderr")
    p.add_argument("--check", action="store_true", help="check the file and exit (0 ok, 2 bad)")
    p.add_argument("--detach", "-d", action="store_true", help="run in the background; return once all are ready")
    p.add_argument("--wait", type=float, default=120.0, help="with --detach: seconds to wait for ready (120)")
    common(p)
    p.set_defaults(fn=cmd_up)

    p = sub.add_parser("down", help="stop a system started by `tca up`",
                       description="Stop the `tca up` recorded in a run directory (its up.json): SIGTERM, then "
                                   "wait until it has stopped its modules and central.",
                       epilog=DOWN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?", metavar="SYSTEM.toml", help="the system file (for its run directory)")
    p.add_argument("--name", help="the system's name: its run directory is .tca/up/NAME/")
    p.add_argument("--run-dir", default=None, metavar="DIR", help="the run directory")
    p.add_argument("--wait", type=float, default=None,
                   help="seconds to wait for it to stop (default: the modules' stop_timeouts + 10)")
    p.set_defaults(fn=cmd_down)


def _common(p: argparse.ArgumentParser, *, json_flag: bool = False) -> None:
    p.add_argument("--connect", default=None, metavar="ENDPOINT", help="use the central at ENDPOINT")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for an answer (default 10)")
    p.add_argument("--tls-ca", default=None, metavar="PEM", help="for a tls/ endpoint: the CA certificate")


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m tca.tools.cli_up up|down ...` (until `tca` registers the commands)."""
    parser = argparse.ArgumentParser(prog="tca")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    add_parsers(sub, _common)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except ConfigError as e:
        print(f"tca {args.command}: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
