"""`tca up` / `tca down`: a system file, its supervisor, restarts, stopping, bad files."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Iterator

import pytest

from tca.tools import procs
from tca.router.system import ConfigError, load_system, pid_alive

MODULE = '''
import sys
from tca.sdk import Module

name = sys.argv[1]
m = Module(name)

@m.handler(name + ".hello", reply_format="string")
def hello(_):
    return "hello from " + name

m.run()
'''


class Up:
    """A `tca up` subprocess with its --jsonl events read on a thread."""

    def __init__(self, file: Path, *extra: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "tca.tools.cli_up", "up", str(file), "--jsonl", *extra],
                                     cwd=str(procs.REPO), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True)
        self.events: list[dict[str, Any]] = []
        self.stderr = ""
        self._out = threading.Thread(target=self._read, daemon=True)
        self._out.start()
        self._err = threading.Thread(target=self._read_err, daemon=True)
        self._err.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.events.append(json.loads(line))

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        self.stderr = self.proc.stderr.read()

    def states(self, module: str) -> list[str]:
        return [e["state"] for e in list(self.events) if e["module"] == module]

    def pids(self) -> set[int]:
        return {e["pid"] for e in list(self.events) if e.get("pid")}

    def wait_state(self, module: str, state: str, timeout: float = 30.0) -> None:
        procs.wait_for(lambda: state in self.states(module), timeout, f"{module} {state} (events {self.events})")

    def wait(self, timeout: float = 30.0) -> int:
        code = self.proc.wait(timeout)
        self._out.join(5)
        self._err.join(5)
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        for pid in self.pids():
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


@pytest.fixture
def ups() -> Iterator[list[Up]]:
    started: list[Up] = []
    yield started
    for u in started:
        u.kill()


def _system(tmp: Path, modules: str, *, name: str = "t") -> Path:
    (tmp / "mod.py").write_text(MODULE)
    f = tmp / "system.toml"
    f.write_text(f'name = "{name}"\nrun_dir = "run"\n[central]\nlisten = "tcp/127.0.0.1:{procs.free_port()}"\n'
                 f'args = ["--session", "python"]\n{modules}')
    return f


TWO = '''
[modules.b]                 # listed first, started second
command = ["python", "mod.py", "b"]
after = ["a"]
ready = "handles:b.hello"
[modules.a]
command = "python mod.py a"
ready = "registered"
env = { TCA_TEST_VAR = "${name}" }
'''


def _all_gone(u: Up) -> None:
    pids = u.pids()
    assert pids
    procs.wait_for(lambda: not any(pid_alive(p) for p in pids), 10, f"pids {pids} to be gone")


def test_up_starts_in_after_order_and_sigterm_stops_all(tmp_path: Path, ups: list[Up]) -> None:
    u = Up(_system(tmp_path, TWO))
    ups.append(u)
    u.wait_state("b", "ready", 40)
    order = [(e["module"], e["state"]) for e in u.events]
    assert order.index(("a", "ready")) < order.index(("b", "starting"))
    assert order.index(("central", "ready")) < order.index(("a", "starting"))
    state = json.loads((tmp_path / "run" / "up.json").read_text())
    assert state["pid"] == u.proc.pid and set(state["modules"]) == {"a", "b"}
    assert procs.central_has(state["central"], "a.hello") and procs.central_has(state["central"], "b.hello")
    u.proc.send_signal(signal.SIGTERM)
    assert u.wait() == 0, u.stderr
    assert {"a", "b", "central"} <= {e["module"] for e in u.events if e["state"] == "stopped"}
    stopped = [e["module"] for e in u.events if e["state"] == "stopped"]
    assert stopped.index("b") < stopped.index("a") < stopped.index("central")
    _all_gone(u)
    assert not (tmp_path / "run" / "up.json").exists()
    assert (tmp_path / "run" / "a.log").exists() and (tmp_path / "run" / "central.log").exists()
    assert "Traceback" not in u.stderr


def test_crashing_module_is_restarted_then_given_up(tmp_path: Path, ups: list[Up]) -> None:
    f = _system(tmp_path, '''
[modules.a]
command = ["python", "mod.py", "a"]
[modules.crash]
command = ["python", "-c", "print('crashing'); raise SystemExit(3)"]
after = ["a"]
restart = "on-failure"
max_restarts = 2
backoff = 0.1
''')
    u = Up(f)
    ups.append(u)
    assert u.wait(60) == 1  # a required module failed for good: the system is stopped
    assert u.states("crash").count("backoff") == 2
    assert u.states("crash")[-1] == "failed"
    assert [e["restarts"] for e in u.events if e["module"] == "crash" and e["state"] == "failed"] == [2]
    assert "stopped" in u.states("a") and "stopped" in u.states("central")
    assert (tmp_path / "run" / "crash.log").read_text().count("crashing") == 3
    _all_gone(u)


def test_sigint_and_tca_down_stop_everything(tmp_path: Path, ups: list[Up]) -> None:
    one = tmp_path / "one"
    one.mkdir()
    u = Up(_system(one, '[modules.a]\ncommand = ["python", "mod.py", "a"]\nready = "registered"\n', name="one"))
    ups.append(u)
    u.wait_state("a", "ready", 40)
    u.proc.send_signal(signal.SIGINT)
    assert u.wait() == 0, u.stderr
    _all_gone(u)

    two = tmp_path / "two"
    two.mkdir()
    f = _system(two, '[modules.a]\ncommand = ["python", "mod.py", "a"]\nready = "registered"\n', name="two")
    u = Up(f)
    ups.append(u)
    u.wait_state("a", "ready", 40)
    down = subprocess.run([sys.executable, "-m", "tca.tools.cli_up", "down", str(f)], cwd=str(procs.REPO),
                          capture_output=True, text=True, timeout=60)
    assert down.returncode == 0, down.stderr
    assert "stopped system 'two'" in down.stderr
    assert u.wait(10) == 0
    _all_gone(u)
    again = subprocess.run([sys.executable, "-m", "tca.tools.cli_up", "down", str(f)], cwd=str(procs.REPO),
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "nothing is running" in again.stderr


def test_busy_port_is_reported(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        (tmp_path / "s.toml").write_text(f'[central]\nlisten = "tcp/127.0.0.1:{port}"\n'
                                         '[modules.a]\ncommand = "python -c pass"\n')
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli_up", "up", str(tmp_path / "s.toml"), "--run-dir",
                            str(tmp_path / "run")], cwd=str(procs.REPO), capture_output=True, text=True, timeout=60)
    assert r.returncode == 3
    assert "port is busy" in r.stderr and "Traceback" not in r.stderr


BAD = [
    ('[modules.a]\ncommand = 3\n', "modules.a.command"),
    ('[modules.a]\ncommand = "x"\nrestart = "sometimes"\n', "modules.a.restart"),
    ('[modules.a]\ncommand = "x"\nafter = ["b"]\n', "modules.a.after"),
    ('[modules.a]\ncommand = "x"\nafter = ["b"]\n[modules.b]\ncommand = "x"\nafter = ["a"]\n', "cycle"),
    ('[modules.a]\ncommand = "x"\nstop_timeout = -1\n', "modules.a.stop_timeout"),
    ('[modules.a]\ncommand = "x"\nready = "soon"\n', "modules.a.ready"),
    ('[modules.a]\ncommand = "x"\ncolour = "red"\n', "modules.a.colour"),
    ('[modules.a]\nenv = {A = 1}\n', "modules.a.command"),
    ('[modules.a]\ncommand = "x ${nope}"\n', "${nope}"),
    ('[central]\nlisten = 7447\n[modules.a]\ncommand = "x"\n', "central.listen"),
    ('[central]\nconnect = "tcp/127.0.0.1:1"\ndb = "x.db"\n[modules.a]\ncommand = "x"\n', "central.db"),
    ('[central]\n', "[modules]"),
    ('name = "a b"\n[modules.a]\ncommand = "x"\n', "name"),
    ('[modules.a\n', "not valid TOML"),
]


@pytest.mark.parametrize("text,key", BAD)
def test_bad_files_name_the_key(tmp_path: Path, text: str, key: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_system(f)
    assert str(f) in str(e.value) and key in str(e.value)


def test_bad_file_exits_2_without_traceback(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('[modules.a]\ncommand = "x"\nmax_restarts = "many"\n')
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli_up", "up", str(f)], cwd=str(procs.REPO),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "modules.a.max_restarts" in r.stderr and "integer" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert not (tmp_path / ".tca").exists()
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli_up", "up", str(tmp_path / "missing.toml")],
                       cwd=str(procs.REPO), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_examples_are_valid() -> None:
    for f in ("rover/system.toml", "hero/system.toml"):
        spec = load_system(procs.REPO / f, run_dir="/tmp/unused")
        assert spec.modules and spec.order()
    rover = load_system(procs.REPO / "rover/system.toml", {"seed": "4"}, run_dir="/tmp/unused")
    assert "4" in rover.modules["sim"].command


def test_detach_then_down(tmp_path: Path) -> None:
    f = _system(tmp_path, '[modules.a]\ncommand = ["python", "mod.py", "a"]\nready = "registered"\n'
                          '[modules.helper]\ncommand = "python -c \\"import time; time.sleep(600)\\""\n'
                          'required = false\nstop_timeout = 1\n', name="bg")
    run = [sys.executable, "-m", "tca.tools.cli_up"]
    pids: set[int] = set()
    try:
        r = subprocess.run([*run, "up", str(f), "--detach", "--wait", "40"], cwd=str(procs.REPO),
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "is up" in r.stderr and r.stdout == ""
        state = json.loads((tmp_path / "run" / "up.json").read_text())
        pids = {state["pid"], state["central_pid"], *(m["pid"] for m in state["modules"].values())}
        assert all(pid_alive(p) for p in pids)
        again = subprocess.run([*run, "up", str(f)], cwd=str(procs.REPO), capture_output=True, text=True, timeout=60)
        assert again.returncode == 1 and "already up" in again.stderr
        down = subprocess.run([*run, "down", "--run-dir", str(tmp_path / "run")], cwd=str(procs.REPO),
                              capture_output=True, text=True, timeout=60)
        assert down.returncode == 0, down.stderr
        procs.wait_for(lambda: not any(pid_alive(p) for p in pids), 10, f"pids {pids} to be gone")
        log = (tmp_path / "run" / "up.log").read_text()
        assert "helper" in log and "stopped" in log and "Traceback" not in log
    finally:
        for p in pids:
            try:
                os.killpg(p, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def test_module_after_a_failed_one_fails(tmp_path: Path, ups: list[Up]) -> None:
    f = _system(tmp_path, '''
[modules.flaky]
command = ["python", "-c", "raise SystemExit(5)"]
ready = "registered"        # never: it exits first
required = false
[modules.user]
command = ["python", "mod.py", "user"]
after = ["flaky"]
ready = "registered"
''')
    u = Up(f)
    ups.append(u)
    assert u.wait(40) == 1
    assert u.states("flaky")[-1] == "failed" and u.states("user") == ["failed"]
    assert "user cannot start: flaky failed" in u.stderr
    _all_gone(u)
