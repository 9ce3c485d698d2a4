"""The `tca` command line against a real central, and offline on the file."""
from __future__ import annotations

import json
import os
import subprocess
import time
import sys

import pytest

from tca.tools import procs
from tca.tools.cli import build_parser

REPO = procs.REPO


def tca(*args, central=None, check=None, timeout=60):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    if central is not None:
        env["TCA_CENTRAL"] = central.address
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], capture_output=True, text=True, env=env,
                       cwd=str(REPO), timeout=timeout)
    if check is not None:
        assert r.returncode == check, (r.returncode, r.stdout, r.stderr)
    return r


def _all_commands(parser, prefix=()):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield prefix + (name,)
                yield from _all_commands(sub, prefix + (name,))


def test_every_command_has_help():
    parser = build_parser()
    cmds = list(_all_commands(parser))
    assert ("bb", "get") in cmds and ("log",) in cmds and ("bench", "route") in cmds
    for cmd in cmds:
        sub = parser
        for part in cmd:
            sub = next(a for a in sub._actions if a.__class__.__name__ == "_SubParsersAction").choices[part]
        assert sub.description or sub.format_help(), cmd
        with pytest.raises(SystemExit) as e:
            parser.parse_args([*cmd, "--help"])
        assert e.value.code == 0


def test_bb_commands_end_to_end(central):
    tca("bb", "set", "rover.speed", "0.3", central=central, check=0)
    out = tca("bb", "constrain", "rover.speed <= 0.5", "--id", "speed_limit", central=central, check=0)
    assert out.stdout.strip() == "speed_limit"
    r = tca("bb", "set", "rover.speed", "0.9", central=central, check=1)
    assert "speed_limit" in r.stderr and "rover.speed" in r.stderr and "refused" in r.stderr
    r = tca("bb", "set", "rover.speed", "0.9", "--json", central=central, check=1)
    doc = json.loads(r.stdout)
    assert doc["error"] == "inconsistent" and doc["conflict"]
    doc = json.loads(tca("bb", "get", "rover.speed", "--json", central=central, check=0).stdout)
    assert doc["value"] == 0.3
    assert "rover.speed = 0.3" in tca("bb", "get", "rover.speed", central=central, check=0).stdout
    tca("bb", "set", "hero.cup.1", "0.1", central=central, check=0)
    tca("bb", "set", "hero.cup.2", '{"x": 1, "y": 2}', central=central, check=0)
    doc = json.loads(tca("bb", "query", "hero.cup.*", "--json", central=central, check=0).stdout)
    assert {f["key"] for f in doc} == {"hero.cup.1", "hero.cup.2"}
    doc = json.loads(tca("bb", "query", "hero.**", "--where", "value < 0.2", "--json", central=central,
                         check=0).stdout)
    assert [f["key"] for f in doc] == ["hero.cup.1"]
    doc = json.loads(tca("bb", "constraints", "--json", central=central, check=0).stdout)
    assert doc[0]["id"] == "speed_limit"
    tca("bb", "constrain", "0 <= x.a <= 4", central=central, check=0)
    doc = json.loads(tca("bb", "bounds", "x.a", "--json", central=central, check=0).stdout)
    assert (doc["lo"], doc["hi"]) == (0, 4)
    doc = json.loads(tca("bb", "history", "rover.speed", "--json", central=central, check=0).stdout)
    assert len(doc) == 1
    tca("bb", "constrain", "x.a >= 3", "--soft", "1", central=central, check=0)
    doc = json.loads(tca("bb", "solve", "--json", central=central, check=0).stdout)
    assert doc["status"] == "optimal" and doc["values"]["x.a"] >= 2.99
    r = tca("bb", "constrain", "x.a <= ", central=central, check=2)  # a bad expression is bad usage (#18)
    assert "x.a <= \n" in r.stderr and "^" in r.stderr  # the expression, a caret under the position
    rows = json.loads(tca("bb", "sql", "SELECT key FROM facts ORDER BY key", "--json", central=central,
                          check=0).stdout)
    assert {"key": "rover.speed"} in rows
    r = tca("bb", "sql", "DELETE FROM facts", central=central)
    assert r.returncode != 0
    tca("bb", "retract", "speed_limit", central=central, check=0)
    tca("bb", "set", "rover.speed", "0.9", central=central, check=0)
    r = tca("bb", "get", "nope.nope", central=central)
    assert r.returncode == 4
    r = tca("bb", "set", "a.b", "not json", central=central)
    assert r.returncode == 2
    # offline, on the file, while central runs
    doc = json.loads(tca("bb", "get", "rover.speed", "--json", "--db", str(central.db), check=0).stdout)
    assert doc["value"] == 0.9
    r = tca("bb", "set", "rover.speed", "1", "--db", str(central.db))
    assert r.returncode == 2
    # modules and log
    doc = json.loads(tca("modules", "--json", central=central, check=0).stdout)
    assert "modules" in doc
    doc = json.loads(tca("log", "--json", "--db", str(central.db), check=0).stdout)
    assert isinstance(doc, list)


def test_unreachable_central_exit_code(tmp_path):
    port = procs.free_port()
    r = tca("bb", "get", "a.b", "--connect", f"tcp/127.0.0.1:{port}", timeout=60)
    assert r.returncode == 3 and "central" in r.stderr


def test_log_reads_after_central_stopped(central, module_factory):
    p = central.spawn(["-m", "tests.modules_for_tests.adder"], name="adder")
    procs.wait_for(lambda: procs.central_has(central.address, "add"), 20, "adder")
    with module_factory("asker") as m:
        m.query("add", {"a": 1, "b": 2})
    procs.stop(p)
    procs.stop(central.proc)
    doc = json.loads(tca("log", "--json", "--msg", "add", "--db", str(central.db), check=0).stdout)
    assert doc and doc[-1]["handler"] == "adder" and doc[-1]["outcome"] == "ok"
    text = tca("log", "--module", "asker", "--db", str(central.db), check=0).stdout
    assert "add" in text and "asker -> adder" in text


def test_task_commands(central, module_factory):
    robot = module_factory("robot")

    @robot.handler("move", cls="command", format="double")
    def move(d, ctx):
        end = time.monotonic() + d
        while time.monotonic() < end and not ctx.killed.is_set():
            time.sleep(0.01)

    @robot.handler("tour", cls="goal", format="{int, double}")
    def tour(spec):
        n, d = spec
        for _ in range(n):
            robot.execute_command("move", d)

    robot.connect()
    out = tca("goal", "tour", "[2, 0.05]", "--label", "t1", "--wait", "20", central=central, check=0)
    assert "achieved" in out.stdout
    text = tca("tree", "t1", central=central, check=0).stdout
    assert "t1 tour achieved" in text and text.count("move achieved") == 2
    doc = json.loads(tca("tree", "--json", central=central, check=0).stdout)
    assert doc[0]["label"] == "t1" and len(doc[0]["children"]) == 2
    nid = tca("goal", "tour", "[200, 0.05]", "--label", "t2", central=central, check=0).stdout.strip()  # 10 s of moves: outlives the commands below on a loaded machine
    assert nid.isdigit()
    assert "suspended" in tca("suspend", "t2", central=central, check=0).stdout
    expl = tca("explain", "t2", central=central, check=0).stdout
    assert "t2 (goal tour, handled by robot)" in expl
    doc = json.loads(tca("explain", nid, "--json", central=central, check=0).stdout)
    assert doc["node"]["state"] == "suspended"
    tca("resume", "t2", central=central, check=0)
    assert "killed" in tca("kill", "t2", central=central, check=0).stdout
    r = tca("explain", "nosuch", central=central)
    assert r.returncode == 4
    r = tca("goal", "tour", "not json", central=central)
    assert r.returncode == 2


def test_bb_watch_prints_changes(central):
    env = dict(os.environ, PYTHONPATH=str(REPO), TCA_CENTRAL=central.address)
    w = subprocess.Popen([sys.executable, "-m", "tca.tools.cli", "bb", "watch", "hero.cup.*", "--duration", "20"],
                         stdout=subprocess.PIPE, text=True, env=env, cwd=str(REPO))
    try:
        got: list[str] = []

        def seen():
            tca("bb", "set", "hero.cup.7", "0.5", central=central, check=0)
            import select
            while select.select([w.stdout], [], [], 0.2)[0]:
                got.append(w.stdout.readline())
                if "hero.cup.7" in got[-1]:
                    return True
            return False

        procs.wait_for(seen, 20, "tca bb watch to print the change", interval=0.2)
        assert any("set hero.cup.7 = 0.5" in line for line in got)
    finally:
        w.kill()
        w.wait()
