"""More than one host: central and two modules in their own network namespaces, joined by
veth pairs (tools/netns.py), with links cut and restored.

    central namespace  tca-<pid>-<rand>-c    tca central --listen tcp/0.0.0.0:7447
       |- veth 10.B.C.1/30 <-> 10.B.C.2/30   handler namespace (-m1): tests.modules_for_tests.adder
       '- veth 10.B.C.5/30 <-> 10.B.C.6/30   asker namespace (-m2): tests.modules_for_tests.ns_asker

Central takes one ``--listen`` endpoint (router/central.py, modules/protocol.router_config),
so it listens on 0.0.0.0 inside its own namespace: that binds only the namespace's own
interfaces (its lo and the two veth ends), and each module connects to the central end
of its own link. The test process (in the host's namespace) cannot reach central, so it
drives the asker module over stdin/stdout (tests/modules_for_tests/ns_asker.py).

Zenoh's lease is its default (modules/protocol.py sets none): transport/link/tx/lease
10 s with keep_alive 4 (a keep-alive every 2.5 s). A cut shorter than the lease leaves
the zenoh session up; a longer one makes both ends close it, and central declare the
module gone (its liveliness token is withdrawn).

Needs root and iproute2 (skipped otherwise, with the reason).
"""
from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from tca.tools import netns, procs

_OK, _WHY = netns.available()
pytestmark = pytest.mark.skipif(not _OK, reason=f"multi-host tests need network namespaces: {_WHY}")

PORT = 7447          # inside a fresh namespace nothing else listens: a fixed port is safe there
LEASE = 10.0         # zenoh's default transport/link/tx/lease, in seconds
SHORT_CUT = 1.5      # well below the lease
Q_TIMEOUT = 1.0      # timeout of the queries sent while a link is cut
GRACE = 1.0          # the SDK's zenoh timeout is the query's timeout plus this (sdk._GRACE)
PAIR = {"a": 20, "b": 22}


class NotReRegistered(AssertionError):
    """After a cut longer than the lease, the handler did not come back by itself."""


class Mesh:
    """The running system of one test: namespaces, central, the asker, the handler."""

    def __init__(self, net: netns.Network, tmp: Path) -> None:
        self.net = net
        self.tmp = tmp
        self.central_log = tmp / "central.log"
        self.central = net.run_in(net.central_ns, [sys.executable, "-m", "tca.tools.cli", "central",
                                                   "--listen", f"tcp/0.0.0.0:{PORT}",
                                                   "--db", str(tmp / "central.db")],
                                  log=self.central_log)
        self._asker_log = open(tmp / "asker.log", "ab")
        self.asker = net.run_in(net.ns("asker"), [sys.executable, "-m", "tests.modules_for_tests.ns_asker",
                                                  "asker"],
                                env={"TCA_CENTRAL": net.central_endpoint("asker", PORT)},
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._asker_log,
                                text=True, bufsize=1)
        self._lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True, name="ns-asker-reader").start()
        ready = self._line(25.0, "the asker to connect to central (central up, asker registered)")
        assert json.loads(ready).get("ready"), ready
        self.handler: subprocess.Popen | None = None

    def _read(self) -> None:
        assert self.asker.stdout is not None
        for line in self.asker.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _line(self, timeout: float, what: str) -> str:
        try:
            line = self._lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no answer from the asker within {timeout:g} s ({what})\n{self.tails()}") \
                from None
        if line is None:
            raise AssertionError(f"the asker exited (code {self.asker.poll()}) while {what}\n{self.tails()}")
        return line

    def call(self, req: dict[str, Any], timeout: float) -> dict[str, Any]:
        """One request to the asker; AssertionError if no answer within ``timeout``."""
        assert self.asker.stdin is not None
        self.asker.stdin.write(json.dumps(req) + "\n")
        self.asker.stdin.flush()
        return json.loads(self._line(timeout, f"answering {req}"))

    def query(self, timeout: float = Q_TIMEOUT) -> dict[str, Any]:
        """Query ``add`` from the asker; the answer also says how long it took."""
        return self.call({"op": "query", "name": "add", "data": PAIR, "timeout": timeout},
                         timeout + GRACE + 3.0)

    def handlers(self) -> list[str]:
        r = self.call({"op": "handlers", "name": "add"}, 5.0)
        assert r["ok"], r
        return r["value"]

    def start_handler(self) -> None:
        self.handler = self.net.run_in(self.net.ns("handler"),
                                       [sys.executable, "-m", "tests.modules_for_tests.adder", "adder"],
                                       env={"TCA_CENTRAL": self.net.central_endpoint("handler", PORT)},
                                       log=self.tmp / "adder.log")
        procs.wait_for(lambda: self.handlers() == ["adder"], 20, "the handler to register across namespaces")

    def central_said(self, text: str) -> bool:
        return text in (self.central_log.read_text(errors="replace") if self.central_log.exists() else "")

    def diagnose(self) -> str:
        """What zenoh and central see of the handler (for failure messages)."""
        out = []
        for req in ({"op": "handlers", "name": "add"}, {"op": "alive"},
                    {"op": "raw", "key": "tca/handle/adder", "timeout": 1.0}):
            try:
                out.append(f"{req['op']}: {self.call(req, 5.0)}")
            except AssertionError as e:
                out.append(f"{req['op']}: {str(e).splitlines()[0]}")
        return "\n".join(out)

    def tails(self, n: int = 15) -> str:
        parts = [self.net.describe()]
        for name in ("central.log", "adder.log", "asker.log"):
            p = self.tmp / name
            lines = p.read_text(errors="replace").splitlines()[-n:] if p.exists() else []
            parts.append(f"--- {name} (last {n} lines)\n" + "\n".join(lines))
        return "\n".join(parts)

    def close(self) -> None:
        try:
            if self.asker.poll() is None and self.asker.stdin is not None:
                try:
                    self.asker.stdin.write(json.dumps({"op": "quit"}) + "\n")
                    self.asker.stdin.flush()
                    self.asker.wait(3)
                except (OSError, subprocess.TimeoutExpired):
                    pass
        finally:
            self._asker_log.close()  # the network's teardown kills whatever is left


@pytest.fixture
def mesh(tmp_path: Path) -> Iterator[Mesh]:
    netns.sweep_stale()  # namespaces of runs killed before their teardown, if any
    with netns.network(["handler", "asker"]) as net:  # always torn down: processes, veths, namespaces
        m = Mesh(net, tmp_path)
        try:
            yield m
        finally:
            m.close()


def _assert_cut_error(r: dict[str, Any], timeout: float, kinds: set[str]) -> None:
    assert not r["ok"], f"a query across a cut link succeeded: {r}"
    assert r["kind"] in kinds, r
    assert "add" in r["message"], f"the error does not name the message: {r}"
    assert r["elapsed"] <= timeout + GRACE + 0.5, f"the query outlived its timeout of {timeout} s: {r}"


def _wait_recovered(m: Mesh, deadline: float, what: str) -> float:
    """Query until one succeeds (returns the time it took) or ``deadline`` seconds pass."""
    t0 = time.monotonic()
    last: dict[str, Any] = {}

    def ok() -> bool:
        nonlocal last
        last = m.query(timeout=0.5)
        return bool(last["ok"])

    try:
        procs.wait_for(ok, deadline, what, interval=0.1)
    except TimeoutError as e:
        raise AssertionError(f"{e}; last answer {last}") from None
    assert last["value"] == PAIR["a"] + PAIR["b"]
    return time.monotonic() - t0


def test_query_routes_across_namespaces(mesh: Mesh) -> None:
    with procs.alarm(40, lambda: AssertionError("test_query_routes_across_namespaces hung")):
        mesh.start_handler()
        for i in range(20):
            r = mesh.call({"op": "query", "name": "add", "data": {"a": i, "b": 1}, "timeout": 2.0}, 6.0)
            assert r["ok"] and r["value"] == i + 1, r
        snap = mesh.call({"op": "modules"}, 5.0)["value"]
        assert {x["name"] for x in snap["modules"]} >= {"adder", "asker"}


@pytest.mark.parametrize("mode", ["down", "silent"])
def test_short_cut_fails_queries_then_recovers(mesh: Mesh, mode: str) -> None:
    """A cut shorter than zenoh's lease: the session survives; queries across it time out
    (central's typed Timeout, on time) and succeed again soon after the link is back."""
    with procs.alarm(40, lambda: AssertionError(f"short cut ({mode}) hung\n{mesh.tails()}")):
        mesh.start_handler()
        assert mesh.query()["ok"]
        mesh.net.cut("handler", mode)
        t_cut = time.monotonic()
        try:
            r = mesh.query()
            _assert_cut_error(r, Q_TIMEOUT, {"timeout"})
            assert "adder" in r["message"], r
            assert mesh.handlers() == ["adder"]  # still registered: the lease has not expired
            time.sleep(max(0.0, t_cut + SHORT_CUT - time.monotonic()))  # the rest of the cut
        finally:
            mesh.net.restore("handler")
        recovery = _wait_recovered(mesh, 8.0, f"queries to succeed after a {SHORT_CUT} s cut ({mode})")
        assert mesh.handlers() == ["adder"]
        assert not mesh.central_said("module adder gone"), mesh.tails()
        print(f"short cut ({mode}): first query failed after {r['elapsed']:.2f} s ({r['kind']}: {r['message']}); "
              f"recovered {recovery:.2f} s after restore")


def test_long_cut_module_gone_then_reconnects_and_reregisters(mesh: Mesh) -> None:
    """A cut longer than the lease: central declares the handler gone (NoHandler), and once
    the link is back the module reconnects and registers its messages again by itself."""
    with procs.alarm(45, lambda: AssertionError(f"long cut hung\n{mesh.tails()}")):
        mesh.start_handler()
        assert mesh.query()["ok"]
        mesh.net.cut("handler")
        t_cut = time.monotonic()
        try:
            _assert_cut_error(mesh.query(), Q_TIMEOUT, {"timeout"})
            # the lease expires: central withdraws the module (a query in flight then: ModuleDied)
            procs.wait_for(lambda: mesh.handlers() == [], LEASE + 4.0, "central to declare the handler gone",
                           interval=0.05)
            t_gone = time.monotonic() - t_cut
            assert t_gone >= LEASE - 1.0, f"central gave up after {t_gone:.1f} s, before the lease"
            assert mesh.central_said("module adder gone")
            r = mesh.query()
            _assert_cut_error(r, Q_TIMEOUT, {"no_handler"})
            assert r["elapsed"] < 0.5, r  # answered at once, not after the timeout
            time.sleep(max(0.0, t_cut + LEASE + 1.5 - time.monotonic()))  # the rest of the cut
        finally:
            mesh.net.restore("handler")
        t_restore = time.monotonic()

        # zenoh's part: the client session comes back and re-declares token and queryable
        def redeclared() -> bool:
            alive = mesh.call({"op": "alive"}, 5.0)["value"]
            raw = mesh.call({"op": "raw", "key": "tca/handle/adder", "timeout": 0.5}, 5.0)["value"]
            return any(k.startswith("tca/alive/adder/") for k in alive) and bool(raw)

        procs.wait_for(redeclared, 10.0, "zenoh to reconnect the handler (token and queryable back)",
                       interval=0.2)
        t_zenoh = time.monotonic() - t_restore
        print(f"long cut: central declared the handler gone {t_gone:.1f} s after the cut; zenoh had its "
              f"token and queryable back {t_zenoh:.1f} s after the restore")
        # tca's part: the module registers again by itself, and queries reach it
        try:
            recovery = _wait_recovered(mesh, 8.0, "the handler to re-register after a cut longer than the lease")
        except AssertionError as e:
            raise NotReRegistered(f"{e}\nzenoh reconnected {t_zenoh:.1f} s after the restore, but central "
                                  f"has no handler for 'add':\n{mesh.diagnose()}\n{mesh.tails()}") from None
        assert mesh.handlers() == ["adder"]
        print(f"long cut: queries succeed again {time.monotonic() - t_restore:.1f} s after the restore "
              f"({recovery:.1f} s after zenoh was back)")
