"""The access policy (router/access.py, tca.toml): authentication, the zenoh ACL, per-module
blackboard write permissions, and identity by session token — against a real central."""
from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from tca.errors import Denied, NotConnected, TcaError
from tca.protocol import client_config, key_bb, key_ctl, key_handle, parse_error_payload
from tca.sdk import Module
from tca.router.access import AccessPolicy, ConfigError
from tca.tools import procs

REPO = Path(__file__).resolve().parent.parent


class Secured:
    """A central started with a locked-down config; passwords made fresh per test."""

    def __init__(self, tmp: Path) -> None:
        self.pw = {u: secrets.token_hex(8) for u in ("operator", "battery", "robot")}
        self.config = tmp / "tca.toml"
        self.config.write_text(f"""
[access]
[access.modules.operator]
password = "{self.pw['operator']}"
names = ["operator", "tca-cli-*"]
bb_write = ["**"]
[access.modules.battery]
password = "{self.pw['battery']}"
bb_write = ["hero.battery.*"]
[access.modules.robot]
password = "{self.pw['robot']}"
bb_write = ["hero.robot.**"]
""")
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.log = tmp / "central.log"
        self.modules: list[Module] = []
        self.sessions: list[zenoh.Session] = []
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Secured":
        old = {k: os.environ.get(k) for k in ("TCA_USER", "TCA_PASSWORD")}
        os.environ["TCA_USER"], os.environ["TCA_PASSWORD"] = "operator", self.pw["operator"]  # for the ping probe
        try:
            self.proc = procs.start_central(self.port, self.db, log=self.log, extra=["--config", str(self.config)])
        finally:
            procs.close_probes()
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return self

    def module(self, name: str, user: str | None = None, password: str | None = None) -> Module:
        user = user or name
        m = Module(name, connect=self.address, user=user,
                   password=password if password is not None else self.pw.get(user, "x"), timeout=5.0)
        self.modules.append(m)
        return m

    def raw(self, user: str) -> zenoh.Session:
        """A bare zenoh session logged in as ``user`` (to try what the SDK would not do)."""
        s = zenoh.open(client_config(self.address, user, self.pw[user]))
        self.sessions.append(s)
        return s

    def stop(self) -> None:
        for m in self.modules:
            m.close()
        for s in self.sessions:
            s.close()
        if self.proc is not None:
            procs.stop(self.proc)


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[Secured]:
    s = Secured(tmp_path).start()
    try:
        yield s
    finally:
        s.stop()


def _get(s: zenoh.Session, key: str, body: dict) -> dict:
    for r in s.get(key, payload=json.dumps(body).encode(), timeout=3.0):
        if r.ok is not None:
            return {"ok": json.loads(r.ok.payload.to_bytes())}
        return {"err": parse_error_payload(r.err.payload.to_bytes())}
    return {}


# -- the config file ------------------------------------------------------------------------
def test_example_config_loads_and_builds_an_acl() -> None:
    pol = AccessPolicy.load(REPO / "tca.example.toml")
    assert pol.enabled and "battery" in pol.modules
    assert pol.modules["battery"].may_write("hero.battery.level")
    assert not pol.modules["battery"].may_write("hero.robot.x")
    acl = pol.acl()
    assert acl["default_permission"] == "deny"
    handles = [k for r in acl["rules"] for k in r["key_exprs"] if k.startswith("tca/handle/")]
    assert "tca/handle/battery" in handles and "tca/handle/tca-cli-$*" in handles


def test_no_access_table_is_open(tmp_path: Path) -> None:
    p = tmp_path / "tca.toml"
    p.write_text("# nothing here\n")
    assert not AccessPolicy.load(p).enabled


@pytest.mark.parametrize("text, says", [
    ("[access]\n", "at least one"),
    ("[access]\nfoo = 1\n[access.modules.a]\npassword='x'\n", "unknown keys"),
    ("[access.modules.a]\n", "password"),
    ("[access.modules.a]\npassword='a:b'\n", "password"),
    ("[access.modules.a]\npassword='x'\nbb_write='hero.*'\n", "list"),
    ("[access.modules.a]\npassword='x'\nbb_write=['hero..x']\n", "bad bb_write"),
    ("[access.modules.a]\npassword='x'\nnames=['a b']\n", "bad module name"),
    ("[access.modules.a]\npassword='x'\ncolour='red'\n", "unknown keys"),
    ("[access\n", "tca.toml"),
])
def test_bad_config_names_the_problem(tmp_path: Path, text: str, says: str) -> None:
    p = tmp_path / "tca.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=says):
        AccessPolicy.load(p)


def test_central_refuses_to_start_on_a_bad_config(tmp_path: Path) -> None:
    p = tmp_path / "tca.toml"
    p.write_text("[access]\n")
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "central", "--listen",
                        f"tcp/127.0.0.1:{procs.free_port()}", "--db", str(tmp_path / "x.db"), "--config", str(p)],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "at least one" in r.stderr
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "central", "--config", str(tmp_path / "none.toml"),
                        "--db", str(tmp_path / "x.db")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "does not exist" in r.stderr


# -- who may connect -------------------------------------------------------------------------
def test_only_listed_users_with_their_password_connect(secured: Secured) -> None:
    with pytest.raises(NotConnected, match="TCA_USER"):
        Module("battery", connect=secured.address, password="").connect(retry_for=0.5)
    with pytest.raises(NotConnected, match="refused the credentials"):
        secured.module("battery", password="wrong").connect(retry_for=0.5)
    with pytest.raises(NotConnected):
        secured.module("stranger", user="stranger", password="x").connect(retry_for=0.5)
    m = secured.module("battery").connect()
    assert m.token


def test_a_user_runs_only_under_its_own_names(secured: Secured) -> None:
    with pytest.raises(Denied, match="does not let user .battery. run as .robot."):
        secured.module("robot", user="battery").connect()
    cli = secured.module(f"tca-cli-{os.getpid()}", user="operator").connect()  # names = ["tca-cli-*"]
    assert cli.token


# -- blackboard write permissions -------------------------------------------------------------
def test_blackboard_writes_follow_bb_write_and_denials_are_logged(secured: Secured) -> None:
    bat = secured.module("battery").connect()
    assert bat.bb.set("hero.battery.level", 80).value == 80
    assert bat.bb.constrain("hero.battery.level >= 10")
    with pytest.raises(Denied, match="may not write blackboard key 'hero.robot.x'.*hero.battery"):
        bat.bb.set("hero.robot.x", 1.0)
    with pytest.raises(Denied, match="hero.robot.x"):
        bat.bb.constrain("hero.robot.x + hero.battery.level <= 100")
    robot = secured.module("robot").connect()
    cid = robot.bb.constrain("hero.robot.x <= 5")
    with pytest.raises(Denied, match="retract"):
        bat.bb.retract(cid)
    with pytest.raises(Denied):
        bat.bb.delete("hero.robot.x")
    assert bat.bb.get("hero.battery.level").value == 80  # reads are open
    with pytest.raises(TcaError):
        bat.bb.get("hero.robot.x")  # never written: the denied set changed nothing
    # the message log has every denial (read from the file, as `tca log` does without central;
    # central writes the log in batches, so wait for it)
    denied: list[dict] = []

    def logged() -> bool:
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "log", "--db", str(secured.db), "--json"],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        denied[:] = [x for x in json.loads(r.stdout) if x.get("outcome") == "denied"]
        return len(denied) >= 4

    procs.wait_for(logged, 10, "four denials in the message log")
    assert all(x["sender"] == "battery" for x in denied)


def _denied_rows(db: Path) -> list[dict]:
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "log", "--db", str(db), "--json"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return [x for x in json.loads(r.stdout) if x.get("outcome") == "denied"]


def test_zenohs_own_refusals_reach_the_message_log(secured: Secured) -> None:
    """A failed zenoh login and a put zenoh's ACL drops never reach central's Python code;
    on the native session they are logged all the same (router/native/src/zlog.rs)."""
    from tca.router.transport import native_available

    if not native_available():
        pytest.skip("zenoh's own refusals are surfaced only by the native session")
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(secured.address, "battery", "wrong-password"))
    s = secured.raw("battery")
    for _ in range(50):  # a flood of the same denied put: one row, with a repeat count
        s.put("tca/handle/robot", b"x")
    rows: list[dict] = []

    def logged() -> bool:
        rows[:] = [x for x in _denied_rows(secured.db) if x["name"].startswith("zenoh.")]
        return {"zenoh.login", "zenoh.acl"} <= {x["name"] for x in rows}

    procs.wait_for(logged, 15, "zenoh's login and ACL refusals in the message log")
    login = next(x for x in rows if x["name"] == "zenoh.login")
    assert login["sender"] == "unauthenticated" and "wrong password" in login["error"]
    acl = [x for x in rows if x["name"] == "zenoh.acl"]
    # only the puts: not the ACL's evaluation of every action on each key a module declares
    assert acl and all(x["sender"] == "battery" and "Put (ingress) on tca/handle/robot" in x["error"]
                       for x in acl), [(x["sender"], x["error"]) for x in acl]
    assert len(acl) <= 2, acl  # folded, not one row per put


def test_requests_act_for_the_key_and_token_not_the_claimed_name(secured: Secured) -> None:
    secured.module("robot").connect()
    s = secured.raw("battery")
    # no token: denied, whatever name it claims
    out = _get(s, key_bb("set", "battery"), {"key": "hero.robot.x", "value": 9, "_module": "operator"})
    assert out["err"]["kind"] == "denied" and "token" in out["err"]["message"]
    out = _get(s, key_ctl("unregister", "battery"), {"module": "robot"})
    assert out["err"]["kind"] == "denied"
    # the battery's own token with a lie about the name: it still acts as battery
    bat = secured.module("battery").connect()
    out = _get(s, key_bb("set", "battery"), {"key": "hero.robot.x", "value": 9, "_module": "operator",
                                             "_token": bat.token})
    assert out["err"]["kind"] == "denied" and "'battery'" in out["err"]["message"]
    out = _get(s, key_ctl("unregister", "battery"), {"module": "robot", "_token": bat.token})
    assert out["err"]["kind"] == "denied"
    # another module's key: zenoh's ACL does not even let the battery's login ask there
    out = _get(s, key_bb("set", "robot"), {"key": "hero.robot.x", "value": 9, "_token": bat.token})
    assert out == {}  # zenoh's ACL drops the query: no answer at all
    op = secured.module(f"tca-cli-{os.getpid()}", user="operator").connect()
    assert "robot" in [m["name"] for m in op.modules()["modules"]]  # robot is still there


# -- the zenoh ACL ------------------------------------------------------------------------------
def test_no_module_can_take_another_modules_messages(secured: Secured) -> None:
    robot = secured.module("robot")

    @robot.handler("robot.move", format="double", reply_format="string")
    def move(x):  # noqa: ANN001
        return "robot moved"

    robot.connect()
    s = secured.raw("battery")
    hijack = s.declare_queryable(key_handle("robot"), zenoh.handlers.Callback(
        lambda q: (q.reply(q.key_expr, b"hijacked"), q.drop()), indirect=False))
    token = s.liveliness().declare_token("tca/alive/robot/fake")
    got = []
    s.declare_subscriber("tca/bb/change/**", lambda smp: got.append(str(smp.key_expr)))
    time.sleep(0.3)  # give the (refused) declarations the time they would need to take effect
    op = secured.module(f"tca-cli-{os.getpid()}", user="operator").connect()
    for _ in range(20):
        assert op.query("robot.move", 1.0) == "robot moved"
    alive = [str(r.ok.key_expr) for r in op.session.liveliness().get("tca/alive/robot/**", timeout=1.0) if r.ok]
    assert "tca/alive/robot/fake" not in alive
    # a put on keys the policy does not give battery never reaches anyone
    seen = []
    op.session.declare_subscriber("tca/bb/change/**", lambda smp: seen.append(str(smp.key_expr)))
    time.sleep(0.2)
    s.put("tca/bb/change/hero/robot/x", b"{}")
    op.bb.set("hero.marker", 1)
    procs.wait_for(lambda: "tca/bb/change/hero/marker" in seen, 5, "the change of hero.marker")
    assert "tca/bb/change/hero/robot/x" not in seen
    # battery may watch changes (its own session's subscriber may see the put a moment later)
    procs.wait_for(lambda: "tca/bb/change/hero/marker" in got, 5, "battery to see the change")
    hijack.undeclare()
    token.undeclare()


def test_open_central_needs_no_credentials(central) -> None:  # noqa: ANN001
    with Module("anyone", connect=central.address) as m:
        assert m.token is None
        assert m.bb.set("any.key", 1).value == 1


def test_the_example_config_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """tca.example.toml as shipped: central starts with it (zenoh accepts its ACL) and the
    CLI, logged in as the operator, works under its tca-cli-* name."""
    import tomllib

    pw = {u: e["password"] for u, e in
          tomllib.loads((REPO / "tca.example.toml").read_text())["access"]["modules"].items()}
    monkeypatch.setenv("TCA_USER", "operator")
    monkeypatch.setenv("TCA_PASSWORD", pw["operator"])
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp_path / "c.db", log=tmp_path / "c.log",
                                  extra=["--config", str(REPO / "tca.example.toml")])
    try:
        env = dict(os.environ, TCA_CENTRAL=address)
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "bb", "set", "hero.battery.level", "0.5"],
                           cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        with Module("battery", connect=address, user="battery", password=pw["battery"]) as bat:
            with pytest.raises(Denied):
                bat.bb.set("hero.plan.next", 1)
        env["TCA_PASSWORD"] = "wrong"
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "modules"], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 3, r.stdout + r.stderr  # central unreachable (refused the login)
    finally:
        procs.stop(central)
        procs.close_probes()
