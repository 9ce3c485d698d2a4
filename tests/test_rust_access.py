"""The Rust module crate against a secured central (PROTOCOL.md §14) and across a
SIGKILL + restart of central (§8): the Rust battery module logs in with its
credentials, registers with its password proof, handles queries from Python, is held
to its ``bb_write`` patterns by its session token, and registers again by itself when
central comes back (a query of its own in flight at the kill fails at once, clearly).

Every wait is on a condition with a deadline; every process is stopped on failure.
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
from pathlib import Path

import pytest

from modules.errors import NotConnected, TcaError
from modules.sdk import Module
from tools import procs, rust


@pytest.fixture(scope="session")
def rust_bin():
    """Build the crate (as tests/test_rust.py does: the same cached build)."""
    return rust.build(release=True, tests=True)


class System:
    """A central (secured or open) on a free port, the Rust battery and Python modules."""

    def __init__(self, tmp: Path, monkeypatch: pytest.MonkeyPatch, secured: bool) -> None:
        self.tmp, self.secured = tmp, secured
        self.pw = {u: secrets.token_hex(8) for u in ("operator", "battery")}
        self.config: Path | None = None
        if secured:
            self.config = tmp / "tca.toml"
            self.config.write_text(f"""
[access]
[access.modules.operator]
password = "{self.pw['operator']}"
names = ["operator", "tca-cli-*"]
bb_write = ["**"]
[access.modules.battery]
password = "{self.pw['battery']}"
names = ["battery", "battery-*"]
bb_write = ["hero.battery.**"]
""")
            # the ping probe of tools/procs logs in with these
            monkeypatch.setenv("TCA_USER", "operator")
            monkeypatch.setenv("TCA_PASSWORD", self.pw["operator"])
        else:
            monkeypatch.delenv("TCA_USER", raising=False)
            monkeypatch.delenv("TCA_PASSWORD", raising=False)
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.central: subprocess.Popen | None = None
        self.procs: list[subprocess.Popen] = []
        self.modules: list[Module] = []

    def start_central(self) -> None:
        extra = ["--config", str(self.config)] if self.config else []
        try:
            self.central = procs.start_central(self.port, self.db, log=self.tmp / "central.log", extra=extra)
        finally:
            procs.close_probes()  # a probe session of a dead central is no use

    def kill_central(self) -> None:
        assert self.central is not None
        os.killpg(self.central.pid, signal.SIGKILL)
        self.central.wait(10)

    def battery(self, *args: str, user: str | None = None, password: str | None = None,
                log: str = "battery") -> subprocess.Popen:
        """Start the Rust battery with these credentials in its environment (default: the
        battery's own when secured, none when open)."""
        if password is None and self.secured:
            password = self.pw["battery"]
        env = {"TCA_USER": user or "", "TCA_PASSWORD": password or ""}
        p = rust.rust_battery(self.address, self.tmp / f"{log}.log", args, env=env)
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        f = self.tmp / f"{name}.log"
        return f.read_text(errors="replace") if f.exists() else ""

    def operator(self) -> Module:
        kw = {"user": "operator", "password": self.pw["operator"]} if self.secured else {}
        m = Module("operator", connect=self.address, timeout=5.0, **kw)
        self.modules.append(m)
        return m.connect()

    def stop(self) -> None:
        for m in self.modules:
            m.close()
        for p in self.procs:
            procs.stop(p)
        if self.central is not None:
            procs.stop(self.central)
        procs.close_probes()


@pytest.fixture
def system_factory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    made: list[System] = []

    def make(secured: bool) -> System:
        s = System(tmp_path, monkeypatch, secured)
        made.append(s)
        s.start_central()
        return s

    yield make
    for s in made:
        s.stop()


def _status(m: Module) -> dict:
    return json.loads(m.query("battery.status"))


def test_rust_module_logs_in_and_is_held_to_its_bb_write(rust_bin, system_factory) -> None:
    s = system_factory(secured=True)
    # wrong and missing credentials: the sessions cannot open (tried while the right one starts)
    wrong = s.battery("--name", "battery-wrong", user="battery", password="not-the-password", log="wrong")
    bare = s.battery("--name", "battery-bare", password="", log="bare")
    s.battery()
    procs.wait_for(lambda: procs.central_has(s.address, "battery.level"), 30, "the Rust battery to register")
    op = s.operator()

    # a query from a Python module, handled in Rust; the module is known by its login
    assert op.query("battery.level") == 1.0
    mods = {x["name"]: x for x in op._ctl("modules", {})["modules"]}
    assert mods["battery"]["lang"] == "rust"
    st = _status(op)
    assert st["user"] == "battery" and st["has_token"] is True and st["reconnects"] == 0
    fact = op.bb.get("hero.battery")  # its first write at start, inside its bb_write
    assert fact["value"] == 1.0 and fact["writer"] == "battery"

    # inside bb_write: allowed (the writer is the module the token names)
    out = json.loads(op.query("battery.set", 0.5))
    assert out["ok"] is True and out["fact"]["writer"] == "battery", out
    out = json.loads(op.query("battery.write", {"key": "hero.battery.temp", "value": "31.5"}))
    assert out["ok"] is True and out["fact"]["value"] == 31.5, out
    assert op.bb.get("hero.battery")["value"] == 0.5

    # outside bb_write: denied, naming the module and the key; nothing changes
    out = json.loads(op.query("battery.write", {"key": "hero.robot.x", "value": "1"}))
    assert out["ok"] is False and out["kind"] == "denied", out
    assert "'battery'" in out["message"] and "hero.robot.x" in out["message"], out
    assert "hero.battery.**" in out["message"], out
    assert "the blackboard refused hero.robot.x" in s.log("battery")
    with pytest.raises(TcaError):
        op.bb.get("hero.robot.x")  # never written

    # the refused logins: the processes exit saying why
    for p, log, says in ((wrong, "wrong", "refused the credentials"), (bare, "bare", "TCA_PASSWORD")):
        try:
            code = p.wait(30)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the battery with {log} credentials did not give up: {s.log(log)[-2000:]}")
        assert code != 0 and "cannot reach central" in s.log(log) and says in s.log(log), s.log(log)
    names = {x["name"] for x in op._ctl("modules", {})["modules"]}
    assert "battery-wrong" not in names and "battery-bare" not in names


@pytest.mark.parametrize("secured", [False, True], ids=["open", "secured"])
def test_rust_module_survives_a_central_restart(rust_bin, system_factory, secured: bool) -> None:
    s = system_factory(secured=secured)
    bat = s.battery()
    procs.wait_for(lambda: procs.central_has(s.address, "battery.level"), 30, "the Rust battery to register")
    op = s.operator()
    assert op.query("battery.level") == 1.0
    assert json.loads(op.query("battery.set", 0.75))["ok"] is True

    # A query of the Rust module in flight when central dies (battery.relay asks
    # battery.slow through central) fails at once with "connection lost ... not resent",
    # not when the 3 s handler ends nor at its ~20 s timeout.
    pending = op.query_async("battery.relay", {"msg": "battery.slow", "data": "3.0"}, timeout=20.0)

    def both_running() -> bool:
        res = {r["name"]: r for r in op._ctl("modules", {})["resources"]}
        return res["battery"]["in_use"] >= 2
    procs.wait_for(both_running, 10, "battery.relay and battery.slow to be running")
    s.kill_central()
    with pytest.raises(NotConnected):
        pending.result(5.0)  # the Python sender's query ends too
    procs.wait_for(lambda: "battery.relay of battery.slow failed: not_connected" in s.log("battery"), 2.5,
                   "the Rust query in flight to fail")
    line = [x for x in s.log("battery").splitlines() if "battery.relay of battery.slow failed" in x][-1]
    assert "connection to central" in line and "was lost" in line and "not resent" in line, line
    assert bat.poll() is None  # the module lives on without central

    s.start_central()
    procs.wait_for(lambda: procs.central_has(s.address, "battery.level"), 30,
                   "the Rust battery to register again by itself")

    def works() -> bool:
        try:
            return op.query("battery.level", timeout=2.0) == 0.75
        except TcaError:
            return False
    procs.wait_for(works, 30, "queries to the Rust module through the restarted central")
    procs.wait_for(lambda: _status(op)["reconnects"] >= 1, 10, "the Rust module to count its re-registration")
    st = _status(op)
    assert st["has_token"] is secured
    # blackboard writes work again (secured: with the token of the new registration)
    out = json.loads(op.query("battery.set", 0.25))
    assert out["ok"] is True and out["fact"]["writer"] == "battery", out
    assert op.bb.get("hero.battery")["value"] == 0.25
    assert "registered again with central" in s.log("battery")
    assert bat.poll() is None
