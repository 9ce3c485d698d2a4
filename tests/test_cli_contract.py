"""The CLI contract (issue #18), over every `tca` command: no traceback ever reaches a user,
--json prints one parseable document, streams take --jsonl, and one exit-code table
(tools/exit_codes.py) holds everywhere.

The command tree is walked from ``tools.cli.build_parser()``, so a new command is covered
without editing this file. Commands that start long runs (central, bench, rover/hero run
and sweep, up/down) are only invoked in ways that fail fast (bad arguments)."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest

from tca.tools import procs
from tca.tools.cli import build_parser, main
from tca.tools.exit_codes import (EXIT_FAIL, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_NOT_FOUND, EXIT_OK,
                              EXIT_UNREACHABLE, EXIT_USAGE, strip_source)

REPO = procs.REPO

#: commands that start something long (or a server): only ever given bad arguments here
LONG = {("central",), ("up",), ("down",), ("view",), ("rover", "run"), ("rover", "sweep"), ("hero", "run"),
        ("hero", "sweep")}
LONG_PREFIXES = {("bench",)}

#: placeholder values for positionals, by dest (else "x.y")
PLACEHOLDER = {"key": "a.b", "pattern": "a.*", "expr": "a.b <= 1", "value": "1", "data": "1", "node": "n1",
               "id": "c1", "sql": "SELECT 1", "name": "x.y"}


def run_tca(*args: str, central: str | None = None, timeout: float = 40, stdin: str | None = None,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    e = dict(os.environ, PYTHONPATH=str(REPO), **(env or {}))
    e.pop("TCA_DB", None)
    if central is not None:
        e["TCA_CENTRAL"] = central
    return subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], capture_output=True, text=True, env=e,
                          cwd=str(REPO), timeout=timeout, input=stdin)


def no_traceback(r: subprocess.CompletedProcess[str]) -> None:
    assert "Traceback" not in r.stdout + r.stderr, (r.args, r.stdout, r.stderr)


# -- the command tree --------------------------------------------------------------------------------
def leaves(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...],
                                                                                             argparse.ArgumentParser]]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix, parser
        return
    for name, sub in subs[0].choices.items():
        yield from leaves(sub, prefix + (name,))


def is_long(cmd: tuple[str, ...]) -> bool:
    return cmd in LONG or any(cmd[:len(p)] == p for p in LONG_PREFIXES)


def options(p: argparse.ArgumentParser) -> set[str]:
    return {o for a in p._actions for o in a.option_strings}


def positionals(p: argparse.ArgumentParser, tmp: Path) -> list[str]:
    out: list[str] = []
    for a in p._actions:
        if a.option_strings or isinstance(a, argparse._SubParsersAction) or a.nargs in ("?", "*"):
            continue
        if a.choices:
            out.append(str(list(a.choices)[0]))
        elif a.dest in ("file",) or "FILE" in str(a.metavar or ""):
            out.append(str(tmp / "no-such-file.mcap"))
        else:
            out.append(PLACEHOLDER.get(a.dest, "x.y"))
    return out


def fast_argv(cmd: tuple[str, ...], p: argparse.ArgumentParser, port: int, tmp: Path) -> list[str]:
    """Arguments that make ``cmd`` fail fast: no central at ``port``, a missing file."""
    argv = [*cmd, *positionals(p, tmp)]
    opts = options(p)
    if "--connect" in opts:
        argv += ["--connect", f"tcp/127.0.0.1:{port}"]
    if "--timeout" in opts:
        argv += ["--timeout", "1"]
    if "--db" in opts and cmd[0] == "log":
        argv += ["--db", str(tmp / "no-such.db")]
    return argv


ALL = list(leaves(build_parser()))


def test_the_tree_is_walked() -> None:
    names = {c for c, _ in ALL}
    assert {("bb", "get"), ("bb", "dump"), ("bb", "load"), ("log",), ("completion",), ("central",)} <= names


def test_bad_option_is_usage_everywhere(capsys: pytest.CaptureFixture[str]) -> None:
    """An unknown option: exit 2 with argparse's usage line, in-process (no process started)."""
    from tca.tools.cli_tree import rewrite_argv

    parser = build_parser()
    for cmd, _ in ALL:
        with pytest.raises(SystemExit) as e:
            parser.parse_args(rewrite_argv([*cmd, "--no-such-option-xyz"]))
        assert e.value.code == EXIT_USAGE, cmd
        err = capsys.readouterr().err
        assert "unrecognized arguments" in err or "error:" in err, cmd
    assert main(["bb", "get", "--no-such-option-xyz"]) == EXIT_USAGE  # main returns argparse's code


def fast_cases(tmp: Path) -> list[list[str]]:
    """Every command that does not start a long run, with placeholder arguments, no central
    at a free port, missing files; with --json where it exists (the same failure path, and
    stdout must then parse)."""
    port = procs.free_port()
    cases = []
    for cmd, p in ALL:
        if is_long(cmd) or cmd == ("completion",):  # completion prints a script: tested below
            continue
        argv = fast_argv(cmd, p, port, tmp)
        cases.append([*argv, "--json"] if "--json" in options(p) else argv)
    return cases


def contract_problems(argv: list[str], code: int, out: str, err: str) -> list[str]:
    problems = []
    if "Traceback" in out + err:
        problems.append("traceback")
    if code not in (EXIT_FAIL, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_NOT_FOUND):
        problems.append(f"exit {code}")
    if code != EXIT_OK and not err.strip():
        problems.append("no message on stderr")
    if ".rs:" in err:
        problems.append("a zenoh source path in the message")
    if "--json" in argv:
        try:
            doc = json.loads(out)
        except ValueError:
            problems.append("--json output is not one JSON document")
        else:
            if code != EXIT_OK and not (isinstance(doc, dict) and doc.get("ok") is False and "error" in doc):
                problems.append('--json failure without {"ok": false, "error": ...}')
    return problems


def test_every_command_fails_cleanly_without_central(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """In-process (main()), each with a 0.2 s wait for central: an exit code of the table,
    one message, no traceback, parseable --json."""
    import signal

    monkeypatch.setenv("TCA_CONNECT_TIMEOUT", "0.2")
    monkeypatch.delenv("TCA_DB", raising=False)
    term = signal.getsignal(signal.SIGTERM)
    bad = []
    try:
        for argv in fast_cases(tmp_path):
            code = main(argv)
            out = capsys.readouterr()
            problems = contract_problems(argv, code, out.out, out.err)
            if problems:
                bad.append((" ".join(argv), problems, out.err[-300:]))
    finally:
        signal.signal(signal.SIGTERM, term)
    assert not bad, "\n".join(map(str, bad))


@pytest.mark.parametrize("cmd", [("bb", "get"), ("bb", "set"), ("modules",), ("call",), ("echo",), ("tree",),
                                 ("log",), ("replay",)], ids=" ".join)
def test_real_processes_fail_cleanly_without_central(cmd: tuple[str, ...], tmp_path: Path) -> None:
    """The same as real processes (what a user sees, threads and exit included)."""
    argv = next(c for c in fast_cases(tmp_path) if tuple(c[:len(cmd)]) == cmd)
    r = run_tca(*argv, timeout=40, env={"TCA_CONNECT_TIMEOUT": "0.3"})
    assert not contract_problems(argv, r.returncode, r.stdout, r.stderr), (argv, r.returncode, r.stderr)


@pytest.mark.parametrize("argv", [
    ["central", "--session", "nope"],
    ["central", "--listen", "127.0.0.1:46369"],
    ["central", "--db", "/nonexistent/dir/x.db"],
    ["central", "--db", "/etc/passwd"],
    ["central", "--config", "/nonexistent/tca.toml"],
    ["bench", "route", "--n", "0"],
    ["bench", "tree", "--rounds", "zero"],
    ["rover", "run", "--no-such-option"],
    ["hero", "run", "--no-such-option"],
], ids=" ".join)
def test_long_commands_fail_fast_on_bad_arguments(argv: list[str]) -> None:
    r = run_tca(*argv, timeout=30)
    no_traceback(r)
    assert r.returncode in (EXIT_USAGE, EXIT_FAIL), (r.returncode, r.stderr)
    assert r.stderr.strip()


def test_central_listen_hint() -> None:
    r = run_tca("central", "--listen", "127.0.0.1:46369", timeout=30)
    assert r.returncode == EXIT_USAGE and "did you mean tcp/127.0.0.1:46369" in r.stderr, r.stderr


def test_central_missing_db_dir_is_usage() -> None:
    r = run_tca("central", "--db", "/nonexistent/dir/x.db", "--listen", f"tcp/127.0.0.1:{procs.free_port()}",
                timeout=30)
    assert r.returncode == EXIT_USAGE and "/nonexistent/dir" in r.stderr and "does not exist" in r.stderr


# -- top level --------------------------------------------------------------------------------------
def test_version() -> None:
    from importlib import metadata

    from tca.protocol import PROTOCOL_VERSION

    r = run_tca("--version", timeout=30)
    assert r.returncode == EXIT_OK
    assert metadata.version("tca") in r.stdout and f"protocol {PROTOCOL_VERSION}" in r.stdout


def test_bare_tca_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == EXIT_USAGE
    out = capsys.readouterr()
    assert "usage: tca" in out.out and "Exit codes:" in out.out and "error" not in out.err


def test_help_documents_the_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == EXIT_OK
    out = capsys.readouterr().out
    for code in ("0 ok", "1 refused", "2 bad usage", "3 central unreachable", "4 not found", "5 internal",
                 "130 interrupted"):
        assert code in " ".join(out.split()), code


@pytest.mark.parametrize("shell", ["bash", "zsh"])
def test_completion_script(shell: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["completion", shell]) == EXIT_OK
    out = capsys.readouterr().out
    assert "_ARGCOMPLETE" in out and "tca" in out


def test_completion_completes_subcommands(tmp_path: Path) -> None:
    out = tmp_path / "completions"
    env = dict(os.environ, PYTHONPATH=str(REPO), _ARGCOMPLETE="1", COMP_LINE="tca bb ge", COMP_POINT="9",
               _ARGCOMPLETE_IFS="\n", _ARGCOMPLETE_STDOUT_FILENAME=str(out))
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli"], capture_output=True, text=True, env=env,
                       cwd=str(REPO), timeout=30, stdin=subprocess.DEVNULL)
    no_traceback(r)
    assert r.returncode == 0 and out.read_text().split() == ["get"], (r.stderr, out.read_text())


def test_internal_error_is_one_line(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import tca.tools.cli as cli

    def boom(args: argparse.Namespace) -> int:
        raise ZeroDivisionError("1/0")

    monkeypatch.setattr(cli, "cmd_completion", boom)
    parser = cli.build_parser
    monkeypatch.setattr(cli, "build_parser", lambda command=None: _with_fn(parser(command), "completion", boom))
    monkeypatch.delenv("TCA_DEBUG", raising=False)
    assert cli.main(["completion", "bash"]) == EXIT_INTERNAL
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tca completion: internal error: ZeroDivisionError: 1/0" in err
    assert "TCA_DEBUG=1" in err and "Traceback" not in err
    monkeypatch.setenv("TCA_DEBUG", "1")
    assert cli.main(["completion", "bash"]) == EXIT_INTERNAL
    assert "Traceback" in capsys.readouterr().err

    def interrupted(args: argparse.Namespace) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", lambda command=None: _with_fn(parser(command), "completion", interrupted))
    assert cli.main(["completion", "bash"]) == EXIT_INTERRUPTED


def _with_fn(parser: argparse.ArgumentParser, cmd: str, fn: object) -> argparse.ArgumentParser:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    sub.choices[cmd].set_defaults(fn=fn)
    return parser


def test_strip_source() -> None:
    text = ("cannot reach central at tcp/127.0.0.1:7447: Unable to connect at "
            "/root/.cargo/git/checkouts/zenoh-cc237f2570fab813/0e8f9d5/zenoh/src/net/runtime/orchestrator.rs:447.")
    assert strip_source(text) == "cannot reach central at tcp/127.0.0.1:7447: Unable to connect"
    assert strip_source("[x: in use (os error 98) at /a/b/tcp.rs:61.]") == "[x: in use (os error 98)]"


def test_malformed_endpoint_is_usage_everywhere(monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """--connect or $TCA_CENTRAL without a protocol: exit 2 with the hint, before any command runs
    (also the long ones: nothing is started)."""
    for cmd, p in ALL:
        if "--connect" not in options(p):
            continue
        code = main([*cmd, *positionals(p, Path("/nonexistent")), "--connect", "localhost:7447"])
        err = capsys.readouterr().err
        assert code == EXIT_USAGE and "did you mean tcp/localhost:7447" in err, (cmd, code, err)
    monkeypatch.setenv("TCA_CENTRAL", "127.0.0.1:7447")
    assert main(["bb", "get", "a.b"]) == EXIT_USAGE
    assert "$TCA_CENTRAL" in capsys.readouterr().err


def test_bad_timeout_is_usage(capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("-1", "0", "nan", "soon"):
        assert main(["bb", "get", "a.b", "--timeout", bad]) == EXIT_USAGE, bad
    assert "positive number" in capsys.readouterr().err


def test_parse_error_shows_caret_and_hint(capsys: pytest.CaptureFixture[str]) -> None:
    from tca.blackboard.errors import ParseError
    from tca.blackboard.expr import parse_constraint
    from tca.tools.cli_bb import describe_parse_error

    with pytest.raises(ParseError) as e:
        parse_constraint("rover.speed =< 1")
    text = describe_parse_error("bb constrain", e.value)
    lines = text.splitlines()
    assert lines[1].strip() == "rover.speed =< 1"
    assert lines[2].index("^") == lines[1].index("=<")
    assert "'<='" in text
    remote = ParseError("unexpected character '=' (did you mean '<='?) at position 12 in 'rover.speed =< 1'")
    remote.position = 12
    assert describe_parse_error("bb constrain", remote).splitlines()[2].index("^") == 14


def test_cli_module_name() -> None:
    from tca.router.registry import NAME_RE
    from tca.tools.cli import cli_module_name, is_helper_module

    name = cli_module_name(1234)
    assert name.startswith("tca-cli-") and name.endswith(".1234") and NAME_RE.match(name)
    assert cli_module_name(1) != cli_module_name(2)
    assert is_helper_module(name) and is_helper_module("tca-view-9") and is_helper_module("tca.failure.fetch")
    assert not is_helper_module("rover") and not is_helper_module("tcam")


def test_as_of_times() -> None:
    import time

    from tca.tools.cli import parse_time

    assert parse_time("1700000000") == 1700000000.0
    assert abs(parse_time("-60") - (time.time() - 60)) < 2
    from datetime import datetime, timezone

    assert parse_time("2026-12-22T05:00:00Z") == datetime(2026, 12, 22, 5, tzinfo=timezone.utc).timestamp()
    assert parse_time("2026-12-22T05:00:00+01:00") == datetime(2026, 12, 22, 4, tzinfo=timezone.utc).timestamp()
    with pytest.raises(argparse.ArgumentTypeError):
        parse_time("yesterday")


# -- offline files ------------------------------------------------------------------------------------
def test_bb_db_not_a_database(tmp_path: Path) -> None:
    junk = tmp_path / "junk.db"
    junk.write_text("hello\n")
    for path in ("/etc/passwd", str(junk)):
        r = run_tca("bb", "get", "a.b", "--db", path, timeout=30)
        no_traceback(r)
        assert r.returncode == EXIT_USAGE and "not a tca database" in r.stderr, r.stderr
    r = run_tca("bb", "get", "a.b", "--db", str(tmp_path / "none.db"), timeout=30)
    assert r.returncode == EXIT_NOT_FOUND
    r = run_tca("log", "--db", "/etc/passwd", timeout=30)
    assert r.returncode == EXIT_USAGE and "not a tca database" in r.stderr, r.stderr


# -- against a central (in-process: main() with capsys, a module name per call) ----------------------
@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    from tests.conftest import CentralProc

    c = CentralProc(tmp_path_factory.mktemp("contract")).start()
    try:
        yield c
    finally:
        c.stop()


@pytest.fixture
def tca(live, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]):
    """``tca(*argv) -> (code, stdout, stderr)`` in this process, against ``live``."""
    import itertools
    import signal

    import tca.tools.cli as cli

    n = itertools.count()
    real = cli.cli_module_name
    monkeypatch.setattr(cli, "cli_module_name", lambda pid=None: f"{real(pid)}.t{next(n)}")
    monkeypatch.setenv("TCA_CENTRAL", live.address)
    monkeypatch.delenv("TCA_DB", raising=False)
    term = signal.getsignal(signal.SIGTERM)

    def run(*argv: str) -> tuple[int, str, str]:
        code = main(list(argv))
        out = capsys.readouterr()
        assert "Traceback" not in out.out + out.err, (argv, out.err)
        return code, out.out, out.err

    yield run
    signal.signal(signal.SIGTERM, term)


def test_named_exit_codes(tca) -> None:
    code, out, _ = tca("bb", "set", "rover.speed", "0.3")
    assert code == EXIT_OK and "tca-cli-" in out  # the writer: tca-cli-<user>.<host>.<pid>
    cases = [
        (EXIT_USAGE, ("bb", "set", "a.b", "not json"), "JSON"),
        (EXIT_USAGE, ("bb", "constrain", "rover.speed =< 1"), "^"),
        (EXIT_USAGE, ("bb", "query", "**", "--where", "value =< 1"), "^"),
        (EXIT_NOT_FOUND, ("bb", "history", "rover.nosuch"), "rover.nosuch"),
        (EXIT_NOT_FOUND, ("bb", "bounds", "rover.sped"), "no fact or constraint mentions rover.sped"),
        (EXIT_NOT_FOUND, ("bb", "get", "nope.nope"), "nope.nope"),
        (EXIT_NOT_FOUND, ("explain", "nosuch"), ""),
        (EXIT_USAGE, ("bb", "watch", "**", "--json"), "--jsonl"),
        (EXIT_USAGE, ("echo", "**", "--json"), "--jsonl"),
        (EXIT_USAGE, ("tree", "--follow", "--json"), "--jsonl"),
        (EXIT_USAGE, ("bb", "get", "rover.speed", "--as-of", "yesterday"), "ISO 8601"),
        (EXIT_USAGE, ("bb", "sql", "SELEC key FROM facts"), "syntax error"),
        (EXIT_USAGE, ("bb", "constrain", "a.b <= 1", "--soft", "-1"), "positive number"),
        (EXIT_NOT_FOUND, ("goal", "no.such.goal"), "no.such.goal"),
        (EXIT_NOT_FOUND, ("bb", "retract", "nosuch"), "nosuch"),
        (EXIT_NOT_FOUND, ("kill", "nosuch"), "nosuch"),
    ]
    for want, argv, says in cases:
        code, out, err = tca(*argv)
        assert code == want and says in err, (argv, code, out, err)
    code, out, err = tca("bb", "bounds", "rover.speed")
    assert code == EXIT_OK and "[0.3, 0.3]" in out


def test_json_outputs_parse(tca) -> None:
    assert tca("bb", "set", "hero.door", '"open"')[0] == 0
    assert tca("bb", "constrain", "0 <= x.a <= 4", "--id", "xa")[0] == 0
    docs = {}
    for argv in (("bb", "constrain", "x.b <= 3", "--id", "xb"), ("bb", "retract", "xb"),
                 ("bb", "get", "hero.door"), ("bb", "query", "**"), ("bb", "constraints"), ("bb", "bounds", "x.a"),
                 ("bb", "history", "hero.door"), ("bb", "solve"), ("bb", "sql", "SELECT key, value FROM facts"),
                 ("bb", "set", "hero.cup", "0.5"), ("bb", "dump"), ("modules",), ("tree",),
                 ("bb", "query", "hero.*", "--as-of", "-0.001")):
        code, out, err = tca(*argv, "--json")
        assert code == 0, (argv, err)
        docs[argv[:2]] = json.loads(out)
    assert {"key": "hero.door", "value": "open"} in docs[("bb", "sql")]  # decoded, not "\"open\""
    assert docs[("bb", "retract")] == {"ok": True, "retracted": "xb"}
    assert docs[("bb", "constrain")]["id"] == "xb"
    assert docs[("bb", "set")]["value"] == 0.5
    assert all(not m["name"].startswith("tca-cli-") for m in docs[("modules",)]["modules"])
    assert {f["key"] for f in docs[("bb", "query")]} >= {"hero.door", "hero.cup"}


def test_bb_dump_load_round_trip(tca, tmp_path: Path) -> None:
    assert tca("bb", "set", "dump.x", '{"a": [1, 2]}')[0] == 0
    assert tca("bb", "constrain", "dump.y <= 2", "--id", "dy", "--soft", "3")[0] == 0
    out = tmp_path / "board.json"
    assert tca("bb", "dump", "--out", str(out))[0] == 0
    doc = json.loads(out.read_text())
    fact = next(f for f in doc["facts"] if f["key"] == "dump.x")
    assert fact["value"] == {"a": [1, 2]} and fact["writer"].startswith("tca-cli-")
    con = next(c for c in doc["constraints"] if c["id"] == "dy")
    assert con["expr"] == "dump.y <= 2" and con["soft"] == 3 and con["owner"].startswith("tca-cli-")
    # load it back over changed values: the board returns to the dump
    assert tca("bb", "set", "dump.x", "7")[0] == 0
    assert tca("bb", "retract", "dy")[0] == 0
    code, text, err = tca("bb", "load", str(out), "--json")
    assert code == 0 and json.loads(text)["ok"] is True, err
    again = json.loads(tca("bb", "dump")[1])

    def board(d: dict) -> tuple[set, set]:
        return ({(f["key"], json.dumps(f["value"])) for f in d["facts"]},
                {(c["id"], c["expr"], c["soft"]) for c in d["constraints"]})

    assert board(again) == board(doc)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert tca("bb", "load", str(bad))[0] == EXIT_USAGE
    assert tca("bb", "load", str(tmp_path / "none.json"))[0] == EXIT_NOT_FOUND


def test_log_asks_central_for_its_db(live, tmp_path: Path) -> None:
    r = run_tca("log", "--json", "--limit", "5", "--connect", live.address, timeout=40, env={"TCA_DB": ""})
    no_traceback(r)
    assert r.returncode == 0, r.stderr
    assert str(live.db) in r.stderr and "central's database" in r.stderr
    assert isinstance(json.loads(r.stdout), list)
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "log", "--connect", f"tcp/127.0.0.1:{procs.free_port()}"],
                       capture_output=True, text=True, cwd=str(tmp_path), timeout=40,
                       env={k: v for k, v in dict(os.environ, PYTHONPATH=str(REPO)).items() if k != "TCA_DB"})
    assert r.returncode == EXIT_NOT_FOUND and "central not reachable" in r.stderr, r.stderr


def test_second_central_on_one_db_is_refused(live) -> None:
    r = run_tca("central", "--db", str(live.db), "--listen", f"tcp/127.0.0.1:{procs.free_port()}", timeout=30)
    no_traceback(r)
    assert r.returncode == EXIT_FAIL and "another central" in r.stderr and ".central.lock" in r.stderr, r.stderr


def test_busy_port_is_one_line(live, tmp_path: Path) -> None:
    r = run_tca("central", "--db", str(tmp_path / "b.db"), "--listen", live.address, timeout=30)
    no_traceback(r)
    assert r.returncode == EXIT_FAIL and "port is taken" in r.stderr and ".rs:" not in r.stderr, r.stderr


def test_control_of_an_ended_node_is_refused(tca, live) -> None:
    from tca.sdk import Module

    robot = Module("contract-robot", connect=live.address)

    @robot.handler("contract.blink", cls="command", format="double")
    def blink(d: float, ctx: object) -> None:
        return None

    robot.connect()
    try:
        code, out, err = tca("goal", "contract.blink", "0.01", "--label", "b1", "--wait", "20")
        assert code == EXIT_OK and "achieved" in out, err
        for op in ("resume", "kill", "suspend"):
            code, out, err = tca(op, "b1")
            assert code == EXIT_FAIL and "already ended" in err and "achieved" in err, (op, code, err)
        code, out, err = tca("kill", "b1", "--json")
        assert code == EXIT_FAIL and json.loads(out)["error"] == "ended"
    finally:
        robot.close()


def test_watch_streams_jsonl(tca, live) -> None:
    import threading
    import time

    from tca.sdk import Module

    def write() -> None:
        with Module("contract-writer", connect=live.address).connect() as m:
            for i in range(20):
                m.bb.set("w.x", i)
                time.sleep(0.1)

    t = threading.Thread(target=write, daemon=True)
    t.start()
    code, out, err = tca("bb", "watch", "w.*", "--jsonl", "--duration", "2.5")
    t.join(10)
    assert code == EXIT_OK, err
    events = [json.loads(line) for line in out.splitlines()]
    assert events and all(e["fact"]["key"] == "w.x" for e in events)


@pytest.mark.parametrize("tool", ["cmake", "cargo"])
def test_a_missing_build_tool_is_said_not_an_internal_error(tool: str, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """`tca bench route --handler c|rust` needs cmake and cargo: without them the command says
    which tool and how to install it (exit 1, error missing_tool), not "internal error, please report"."""
    from tca.tools import bench_route, capi, rust

    def missing(*_a: object, **_k: object) -> None:
        raise (capi.CMakeMissing("cmake was not found on PATH") if tool == "cmake"
               else rust.CargoMissing("cargo was not found on PATH"))

    monkeypatch.setattr(bench_route, "run", missing)
    assert main(["bench", "route", "--handler", "c", "--json"]) == EXIT_FAIL
    out = json.loads(capsys.readouterr().out)
    assert out["error"] == "missing_tool" and f"{tool} was not found" in out["message"], out
