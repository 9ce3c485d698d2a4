"""The Rust module crate against a secured central (PROTOCOL.md §14) and across a
SIGKILL + restart of central (§8): the Rust battery module logs in with its
credentials, registers with its password proof on a fresh challenge nonce, handles
queries from Python, is held to its ``bb_write`` patterns by its session token, cannot
act as a name its login does not grant, connects over TLS with the CA from
``$TCA_TLS_CA``, and registers again by itself (a new challenge) when central comes back
(a query of its own in flight at the kill fails at once, clearly).

Every wait is on a condition with a deadline; every process is stopped on failure.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from tca.errors import NotConnected, TcaError
from tca.sdk import Module
from tca.tools import procs, rust

from test_tls import make_ca, make_server  # a throw-away openssl PKI


@pytest.fixture(scope="session")
def rust_bin():
    """Build the crate (as tests/test_rust.py does: the same cached build)."""
    return rust.build(release=True, tests=True)


class System:
    """A central (secured or open) on a free port, the Rust battery and Python modules."""

    def __init__(self, tmp: Path, monkeypatch: pytest.MonkeyPatch, secured: bool, tls: bool = False) -> None:
        self.tmp, self.secured, self.tls = tmp, secured, tls
        self.pw = {u: secrets.token_hex(8) for u in ("operator", "battery")}
        self.config: Path | None = None
        self.ca: str | None = None
        tls_table = ""
        if tls:  # central listens on tls/ with a certificate of a throw-away CA (§14 item 8)
            certs = tmp / "certs"
            ca = make_ca(certs, "ca")
            cert, key = make_server(certs, "central", ca)
            make_ca(certs, "other-ca")
            self.ca = str(ca[0])
            tls_table = f'[tls]\ncertificate = "{cert}"\nprivate_key = "{key}"\nroot_ca = "{ca[0]}"\n'
            # the probes of tools/procs, the Python modules and (inherited) the Rust battery
            monkeypatch.setenv("TCA_TLS_CA", self.ca)
        else:
            monkeypatch.delenv("TCA_TLS_CA", raising=False)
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

{tls_table}""")
            # the ping probe of tools/procs logs in with these
            monkeypatch.setenv("TCA_USER", "operator")
            monkeypatch.setenv("TCA_PASSWORD", self.pw["operator"])
        else:
            monkeypatch.delenv("TCA_USER", raising=False)
            monkeypatch.delenv("TCA_PASSWORD", raising=False)
        self.port = procs.free_port()
        self.scheme = "tls" if tls else "tcp"
        self.address = f"{self.scheme}/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.central: subprocess.Popen | None = None
        self.procs: list[subprocess.Popen] = []
        self.modules: list[Module] = []

    def start_central(self) -> None:
        extra = ["--config", str(self.config)] if self.config else []
        # TLS on zenoh-python's session: router/_native may be built without transport_tls
        env = {"TCA_NATIVE": "0"} if self.tls else None
        try:
            self.central = procs.start_central(self.port, self.db, log=self.tmp / "central.log", extra=extra,
                                               env=env, scheme=self.scheme, tls_ca=self.ca)
        finally:
            procs.close_probes()  # a probe session of a dead central is no use

    def kill_central(self) -> None:
        assert self.central is not None
        os.killpg(self.central.pid, signal.SIGKILL)
        self.central.wait(10)

    def battery(self, *args: str, user: str | None = None, password: str | None = None,
                log: str = "battery", tls_ca: str | None = None) -> subprocess.Popen:
        """Start the Rust battery with these credentials in its environment (default: the
        battery's own when secured, none when open) and ``tls_ca`` as $TCA_TLS_CA (default:
        the system's CA when it has TLS; "" for none)."""
        if password is None and self.secured:
            password = self.pw["battery"]
        env = {"TCA_USER": user or "", "TCA_PASSWORD": password or ""}
        if self.tls:
            env["TCA_TLS_CA"] = self.ca if tls_ca is None else tls_ca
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

    def make(secured: bool, tls: bool = False) -> System:
        s = System(tmp_path, monkeypatch, secured, tls)
        made.append(s)
        s.start_central()
        return s

    yield make
    for s in made:
        s.stop()


def _status(m: Module) -> dict:
    return json.loads(m.query("battery.status"))


def _gives_up(s: System, p: subprocess.Popen, log: str) -> str:
    """Wait for a battery that cannot get in to exit non-zero; its log."""
    try:
        code = p.wait(30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the battery ({log}) did not give up: {s.log(log)[-2000:]}")
    assert code != 0, s.log(log)
    return s.log(log)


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
    mods = {x["name"]: x for x in op.modules()["modules"]}
    assert mods["battery"]["lang"] == "rust"
    st = _status(op)
    assert st["user"] == "battery" and st["has_token"] is True and st["reconnects"] == 0
    fact = op.bb.get("hero.battery")  # its first write at start, inside its bb_write
    assert fact.value == 1.0 and fact.writer == "battery"

    # inside bb_write: allowed (the writer is the module the token names)
    out = json.loads(op.query("battery.set", 0.5))
    assert out["ok"] is True and out["fact"]["writer"] == "battery", out
    out = json.loads(op.query("battery.write", {"key": "hero.battery.temp", "value": "31.5"}))
    assert out["ok"] is True and out["fact"]["value"] == 31.5, out
    assert op.bb.get("hero.battery").value == 0.5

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
    names = {x["name"] for x in op.modules()["modules"]}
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
        res = {r["name"]: r for r in op.modules()["resources"]}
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
    assert op.bb.get("hero.battery").value == 0.25
    assert "registered again with central" in s.log("battery")
    assert bat.poll() is None


def test_rust_module_cannot_run_as_a_name_its_login_does_not_grant(rust_bin, system_factory) -> None:
    """A valid login (battery) under a name outside its entry's names: the ACL drops the
    challenge on tca/central/by/robot/ctl/challenge, and the module says so (denied)."""
    s = system_factory(secured=True)
    p = s.battery("--name", "robot", user="battery", log="robot")
    out = _gives_up(s, p, "robot")
    assert "denied" in out and "does not let user \"battery\" run as \"robot\"" in out, out
    assert "tca/central/by/robot/ctl/challenge" in out, out
    op = s.operator()
    assert "robot" not in {x["name"] for x in op.modules()["modules"]}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command line (tools/setup.sh)")
def test_rust_module_over_tls(rust_bin, system_factory) -> None:
    """A secured central on tls/: the Rust battery with the CA ($TCA_TLS_CA) logs in,
    registers and writes; without a CA, or with a CA that did not sign central's
    certificate, it gives up saying why."""
    s = system_factory(secured=True, tls=True)
    none = s.battery("--name", "battery-noca", tls_ca="", log="noca")
    other = s.battery("--name", "battery-otherca", tls_ca=str(s.tmp / "certs" / "other-ca.pem"), log="otherca")
    s.battery()
    procs.wait_for(lambda: procs.central_has(s.address, "battery.level"), 30, "the Rust battery to register over TLS")
    op = s.operator()
    assert op.query("battery.level") == 1.0
    st = _status(op)
    assert st["user"] == "battery" and st["has_token"] is True
    out = json.loads(op.query("battery.set", 0.5))
    assert out["ok"] is True and out["fact"]["writer"] == "battery", out
    assert op.bb.get("hero.battery").value == 0.5

    out = _gives_up(s, none, "noca")
    assert "speaks TLS" in out and "TCA_TLS_CA" in out, out
    out = _gives_up(s, other, "otherca")
    assert "cannot reach central" in out and "other-ca.pem" in out, out
    names = {x["name"] for x in op.modules()["modules"]}
    assert "battery-noca" not in names and "battery-otherca" not in names
