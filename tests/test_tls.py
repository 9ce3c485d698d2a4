"""TLS on every link (router/tls.py, the [tls] table of tca.toml; PROTOCOL.md §14 item 8):
the config is checked before central starts, and a real central on a tls/ endpoint serves
modules and the CLI that have the CA, and nobody else."""
from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from tca.errors import NotConnected
from tca.protocol import client_config
from tca.sdk import Module
from tca.router.access import ConfigError
from tca.router.tls import TlsConfig, check_listen
from tca.router.transport import ConfigPairs
from tca.tools import procs

from conftest import backend_env

REPO = Path(__file__).resolve().parent.parent

# zenoh-link-tls 1.10.2 reads and writes one rustls stream from two threads without a lock
# (LinkUnicastTls::get_mut_socket); while the receiving thread is inside rustls's
# process_new_packets, the connection's state is a placeholder error, and a write from the
# transmitting thread at that moment fails with "handshake not complete": zenoh closes the
# link and the module reconnects at once. Seen as "TX task failed: handshake not complete"
# in central's zenoh trace a few ms after the link opened, in about 1 of 20 runs of a
# three-module test with the native central (2 of 50 with zenoh's default runtime, 0 of 40
# with the zenoh-python central). A request in flight on that link fails with NotConnected,
# by design not resent. That one signature, and nothing else, gets a fresh run (a new
# central and new modules); a test failing any other way, or twice, fails.
ZENOH_TLS_RACE = [r"NotConnected: .*(was lost after .* while the .* was in flight|did not answer within)"]

pytestmark = [
    pytest.mark.skipif(shutil.which("openssl") is None,
                       reason="needs the openssl command line (tools/setup.sh installs it)"),
    pytest.mark.flaky(reruns=2, only_rerun=ZENOH_TLS_RACE),
]


# -- a throw-away PKI (openssl CLI) ----------------------------------------------------------
def _openssl(*args: str, cwd: Path) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"openssl {' '.join(args)}: {r.stderr}"


_EC = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")


def make_ca(d: Path, name: str) -> tuple[Path, Path]:
    """A self-signed CA: (certificate, key)."""
    d.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
             "-subj", f"/CN=tca test {name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    return d / f"{name}.pem", d / f"{name}.key"


def make_server(d: Path, name: str, ca: tuple[Path, Path], san: str = "IP:127.0.0.1,DNS:localhost"
                ) -> tuple[Path, Path]:
    """A server certificate signed by ``ca`` for ``san``: (certificate, key)."""
    (d / f"{name}.ext").write_text(f"subjectAltName={san}\nbasicConstraints=critical,CA:FALSE\n"
                                   "keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n")
    _openssl("req", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", str(ca[0]), "-CAkey", str(ca[1]),
             "-set_serial", "0x" + secrets.token_hex(8), "-days", "2", "-out", f"{name}.pem",
             "-extfile", f"{name}.ext", cwd=d)
    return d / f"{name}.pem", d / f"{name}.key"


class Pki:
    def __init__(self, root: Path) -> None:
        self.dir = root / "certs"
        self.ca = make_ca(self.dir, "ca")
        self.other_ca = make_ca(self.dir, "other-ca")
        self.central = make_server(self.dir, "central", self.ca)
        self.stranger = make_server(self.dir, "stranger", self.other_ca)            # not from our CA
        self.misnamed = make_server(self.dir, "misnamed", self.ca, "DNS:other.example")  # wrong host
        _openssl("pkey", "-in", "central.key", "-aes256", "-passout", "pass:secret", "-out", "encrypted.key",
                 cwd=self.dir)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return Pki(tmp_path_factory.mktemp("pki"))


def _tls_table(cert: str, key: str, ca: str) -> str:
    return f'[tls]\ncertificate = "{cert}"\nprivate_key = "{key}"\nroot_ca = "{ca}"\n'


# -- the [tls] table ---------------------------------------------------------------------------
def test_no_tls_table_is_none(tmp_path: Path) -> None:
    p = tmp_path / "tca.toml"
    p.write_text("[access.modules.a]\npassword = 'x'\n")
    assert TlsConfig.load(p) is None
    assert TlsConfig.from_dict({}, tmp_path) is None


def test_paths_are_relative_to_the_toml(pki: Pki) -> None:
    p = pki.dir.parent / "tca.toml"
    p.write_text(_tls_table("certs/central.pem", "certs/central.key", str(pki.ca[0])))
    tls = TlsConfig.load(p)
    assert tls is not None
    assert tls.certificate == pki.central[0] and tls.private_key == pki.central[1] and tls.root_ca == pki.ca[0]
    assert all(x.is_absolute() for x in (tls.certificate, tls.private_key, tls.root_ca))


@pytest.mark.parametrize("table, says", [
    ('[tls]\ncertificate = "certs/central.pem"\nprivate_key = "certs/central.key"\nroot_ca = "certs/ca.pem"\n'
     'cipher = "x"\n', "unknown keys"),
    ('[tls]\ncertificate = "certs/central.pem"\nprivate_key = "certs/central.key"\n', "lacks root_ca"),
    ('[tls]\ncertificate = "certs/central.pem"\nprivate_key = "certs/nope.key"\nroot_ca = "certs/ca.pem"\n',
     r"private_key = 'certs/nope.key': .*nope.key does not exist.*fix the path"),
    ('[tls]\ncertificate = 7\nprivate_key = "certs/central.key"\nroot_ca = "certs/ca.pem"\n',
     "certificate must be a file path"),
    ('tls = "on"\n', "must be a table"),
    # the key of another certificate
    ('[tls]\ncertificate = "certs/central.pem"\nprivate_key = "certs/stranger.key"\nroot_ca = "certs/ca.pem"\n',
     "do not make a key pair"),
    # a certificate our CA did not sign
    ('[tls]\ncertificate = "certs/stranger.pem"\nprivate_key = "certs/stranger.key"\nroot_ca = "certs/ca.pem"\n',
     "does not verify against root_ca"),
    ('[tls]\ncertificate = "certs/central.pem"\nprivate_key = "certs/encrypted.key"\nroot_ca = "certs/ca.pem"\n',
     "is encrypted; zenoh needs it without a passphrase"),
    ('[tls]\ncertificate = "certs/central.pem"\nprivate_key = "certs/central.key"\nroot_ca = "certs/central.ext"\n',
     "root_ca .* is not a PEM CA certificate"),
])
def test_bad_tls_table_names_the_problem(pki: Pki, table: str, says: str) -> None:
    p = pki.dir.parent / "bad.toml"
    p.write_text(table)
    with pytest.raises(ConfigError, match=says) as e:
        TlsConfig.load(p)
    assert str(p) in str(e.value)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_key_is_named(pki: Pki, tmp_path: Path) -> None:
    key = tmp_path / "central.key"
    key.write_bytes(pki.central[1].read_bytes())
    key.chmod(0)
    p = tmp_path / "tca.toml"
    p.write_text(_tls_table(str(pki.central[0]), "central.key", str(pki.ca[0])))
    with pytest.raises(ConfigError, match="private_key.*cannot read.*readable by central"):
        TlsConfig.load(p)


def test_listen_endpoint_must_match_the_tls_table(pki: Pki) -> None:
    tls = TlsConfig(pki.central[0], pki.central[1], pki.ca[0], source="tca.toml")
    check_listen(tls, "tls/127.0.0.1:7447")
    check_listen(None, "tcp/127.0.0.1:7447")
    with pytest.raises(ConfigError, match="not TLS; listen on a tls/ endpoint"):
        check_listen(tls, "tcp/127.0.0.1:7447")
    with pytest.raises(ConfigError, match=r"no \[tls\] table"):
        check_listen(None, "tls/127.0.0.1:7447", "tca.toml")


def test_router_and_client_zenoh_settings(pki: Pki, monkeypatch: pytest.MonkeyPatch) -> None:
    tls = TlsConfig(pki.central[0], pki.central[1], pki.ca[0])
    conf = ConfigPairs()
    tls.apply_router(conf)
    got = {k: json.loads(v) for k, v in conf}
    assert got == {"transport/link/tls/listen_certificate": str(pki.central[0]),
                   "transport/link/tls/listen_private_key": str(pki.central[1]),
                   "transport/link/tls/root_ca_certificate": str(pki.ca[0]),
                   "transport/link/protocols": ["tls"]}
    conf.to_zenoh()  # zenoh takes every key
    from tca.protocol import router_config

    tls.apply_router(router_config("tls/127.0.0.1:7447", ConfigPairs()))
    with pytest.raises(ConfigError, match="not TLS"):  # Central(tls=...) on a tcp/ endpoint
        tls.apply_router(router_config("tcp/127.0.0.1:7447", ConfigPairs()))
    with pytest.raises(ConfigError, match="not TLS"):
        tls.apply_router(router_config("tcp/127.0.0.1:7447"))
    monkeypatch.delenv("TCA_TLS_CA", raising=False)
    with pytest.raises(NotConnected, match="TCA_TLS_CA.*tls_ca"):
        client_config("tls/127.0.0.1:7447")
    with pytest.raises(NotConnected, match="nope.pem .*does not exist"):
        client_config("tls/127.0.0.1:7447", tls_ca=str(pki.dir / "nope.pem"))
    client_config("tcp/127.0.0.1:7447")  # plain tcp needs no CA
    monkeypatch.setenv("TCA_TLS_CA", str(pki.ca[0]))
    assert json.loads(client_config("tls/127.0.0.1:7447").get_json("transport/link/tls/root_ca_certificate")) \
        == str(pki.ca[0])


def _central_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tca.tools.cli", "central", *args], cwd=REPO,
                          env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=60)


def test_central_refuses_a_listen_endpoint_that_does_not_match(pki: Pki, tmp_path: Path) -> None:
    with_tls = tmp_path / "tls.toml"
    with_tls.write_text(_tls_table(str(pki.central[0]), str(pki.central[1]), str(pki.ca[0])))
    without = tmp_path / "plain.toml"
    without.write_text("# no tls\n")
    port = procs.free_port()
    r = _central_cli("--config", str(with_tls), "--listen", f"tcp/127.0.0.1:{port}", "--db", str(tmp_path / "x.db"))
    assert r.returncode == 2 and "not TLS" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = _central_cli("--listen", f"tls/127.0.0.1:{port}", "--db", str(tmp_path / "x.db"),
                     env={"TCA_CONFIG": str(without)})
    assert r.returncode == 2 and "no [tls] table" in r.stderr and "Traceback" not in r.stderr, r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(_tls_table(str(pki.central[0]), "missing.key", str(pki.ca[0])))
    r = _central_cli("--config", str(bad), "--listen", f"tls/127.0.0.1:{port}", "--db", str(tmp_path / "x.db"))
    assert r.returncode == 2 and "private_key" in r.stderr and "Traceback" not in r.stderr, r.stderr


# -- a real central on a tls/ endpoint ------------------------------------------------------
class TlsCentral:
    def __init__(self, tmp: Path, pki: Pki, backend: str) -> None:
        self.pki = pki
        self.ca = str(pki.ca[0])
        self.pw = {u: secrets.token_hex(8) for u in ("operator", "battery", "robot")}
        # the certificates next to the toml, named relative to it
        d = tmp / "conf"
        (d / "certs").mkdir(parents=True)
        for src in (pki.central[0], pki.central[1], pki.ca[0]):
            shutil.copy(src, d / "certs" / src.name)
        self.config = d / "tca.toml"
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

{_tls_table("certs/central.pem", "certs/central.key", "certs/ca.pem")}
""")
        self.port = procs.free_port()
        self.address = f"tls/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.log = tmp / "central.log"
        self.env = backend_env(backend)
        self.modules: list[Module] = []
        self.proc: subprocess.Popen | None = None

    def start(self) -> "TlsCentral":
        old = {k: os.environ.get(k) for k in ("TCA_USER", "TCA_PASSWORD")}
        os.environ["TCA_USER"], os.environ["TCA_PASSWORD"] = "operator", self.pw["operator"]  # for the ping probe
        try:
            self.proc = procs.start_central(self.port, self.db, log=self.log, env=self.env, scheme="tls",
                                            tls_ca=self.ca, extra=["--config", str(self.config)])
        except TimeoutError:
            if "not supported for tls protocol" in self.output():
                pytest.skip("router/_native was built without zenoh's transport_tls feature "
                            "(router/native/Cargo.toml): rebuild it with `python -m tca.tools.native`")
            raise AssertionError(f"central did not start:\n{self.output()}") from None
        finally:
            procs.close_probes()
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return self

    def module(self, name: str, user: str | None = None, *, tls_ca: str | None = "ours",
               connect: str | None = None) -> Module:
        user = user or name
        m = Module(name, connect=connect or self.address, user=user, password=self.pw[user], timeout=5.0,
                   tls_ca=self.ca if tls_ca == "ours" else tls_ca)
        self.modules.append(m)
        return m

    def cli(self, *args: str, ca: bool = True, **env: str) -> subprocess.CompletedProcess:
        e = {k: v for k, v in os.environ.items() if k != "TCA_TLS_CA"}
        e.update(TCA_CENTRAL=self.address, TCA_USER="operator", TCA_PASSWORD=self.pw["operator"])
        if ca:
            e["TCA_TLS_CA"] = self.ca
        e.update(env)
        return subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], cwd=REPO, env=e,
                              capture_output=True, text=True, timeout=60)

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def stop(self) -> None:
        for m in self.modules:
            m.close()
        self.modules.clear()
        if self.proc is not None:
            procs.stop(self.proc)


@pytest.fixture(scope="module", params=["native", "python"])
def tls_central(request: pytest.FixtureRequest, pki: Pki,
                tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsCentral]:
    c = TlsCentral(tmp_path_factory.mktemp(f"tls-{request.param}"), pki, request.param)
    try:
        c.start()
        yield c
    finally:
        c.stop()


@pytest.fixture
def tc(tls_central: TlsCentral, monkeypatch: pytest.MonkeyPatch) -> Iterator[TlsCentral]:
    """The module's TLS central, with no CA in the environment; modules closed after each test."""
    monkeypatch.delenv("TCA_TLS_CA", raising=False)
    try:
        yield tls_central
    finally:
        for m in tls_central.modules:
            m.close()
        tls_central.modules.clear()


def test_central_says_its_links_are_tls(tc: TlsCentral) -> None:
    out = tc.output()
    assert f"listening on {tc.address}" in out and "links encrypted by TLS" in out, out


def test_a_module_with_the_ca_registers_queries_and_writes(tc: TlsCentral) -> None:
    robot = tc.module("robot")

    @robot.handler("robot.move", format="double", reply_format="string")
    def move(x):  # noqa: ANN001
        return f"robot moved {x}"

    robot.connect()
    assert robot.token
    bat = tc.module("battery").connect()
    assert bat.bb.set("hero.battery.level", 42).value == 42
    op = tc.module("operator").connect()
    assert op.query("robot.move", 1.5) == "robot moved 1.5"
    assert op.bb.get("hero.battery.level").value == 42


def test_the_ca_from_the_environment(tc: TlsCentral, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TCA_TLS_CA", tc.ca)
    m = tc.module("battery", tls_ca=None).connect()
    assert m.bb.set("hero.battery.env", 1).value == 1


def test_without_the_right_ca_a_module_cannot_connect(tc: TlsCentral) -> None:
    with pytest.raises(NotConnected, match="TCA_TLS_CA.*tls_ca"):
        tc.module("battery", tls_ca=None).connect(retry_for=0.3)
    with pytest.raises(NotConnected, match="cannot reach central"):
        tc.module("battery", tls_ca=str(tc.pki.other_ca[0])).connect(retry_for=0.3)  # a CA that did not sign it


def test_the_cli_over_tls(tc: TlsCentral) -> None:
    r = tc.cli("bb", "set", "hero.robot.x", "0.25")
    assert r.returncode == 0, r.stdout + r.stderr + tc.output()
    r = tc.cli("bb", "get", "hero.robot.x", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["value"] == 0.25, r.stdout + r.stderr
    r = tc.cli("bb", "get", "hero.robot.x", "--json", "--tls-ca", tc.ca, ca=False)
    assert r.returncode == 0 and json.loads(r.stdout)["value"] == 0.25, r.stdout + r.stderr
    r = tc.cli("bb", "get", "hero.robot.x", ca=False)
    assert r.returncode == 3, r.stdout + r.stderr  # central unreachable
    assert "TCA_TLS_CA" in r.stderr and "--tls-ca" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = tc.cli("bb", "get", "hero.robot.x", TCA_TLS_CA=str(tc.pki.other_ca[0]))
    assert r.returncode == 3 and "Traceback" not in r.stderr, r.stdout + r.stderr


def test_plain_tcp_to_the_tls_port_fails(tc: TlsCentral) -> None:
    plain = f"tcp/127.0.0.1:{tc.port}"
    with pytest.raises(NotConnected, match="cannot reach central"):
        tc.module("battery", connect=plain).connect(retry_for=0.3)
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(plain, "operator", tc.pw["operator"])).close()


def test_the_certificate_must_name_the_host(pki: Pki, tmp_path: Path) -> None:
    """A certificate from the right CA for another host name is refused by the module."""
    conf = tmp_path / "tca.toml"
    conf.write_text(_tls_table(str(pki.misnamed[0]), str(pki.misnamed[1]), str(pki.ca[0])))
    port = procs.free_port()
    log = tmp_path / "central.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "tca.tools.cli", "central", "--config", str(conf),
                                 "--listen", f"tls/127.0.0.1:{port}", "--db", str(tmp_path / "c.db"),
                                 "--session", "python"],  # the module checks the name: any backend
                                cwd=REPO, env=procs._env(), stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        procs.wait_for(lambda: proc.poll() is not None or "listening on" in log.read_text(errors="replace"),
                       20, "central to listen")
        assert proc.poll() is None, log.read_text(errors="replace")
        with pytest.raises(NotConnected, match="cannot reach central"):
            Module("anyone", connect=f"tls/127.0.0.1:{port}", tls_ca=str(pki.ca[0])).connect(retry_for=0.3)
    finally:
        procs.stop(proc)
