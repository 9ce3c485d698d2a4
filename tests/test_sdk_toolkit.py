"""The SDK's toolkit (issue #18): modules wait for central, Module.ask, Module.every, Rate.

Real centrals on free loopback ports; every wait has a deadline; processes and modules
are cleaned up on failure.
"""
from __future__ import annotations

import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from tca import Module, Rate, Timer
from tca.errors import NotConnected, Timeout
from tca.settings import BadSetting
from tca.tools import procs

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def cleanup() -> Iterator[list[Any]]:
    """Things to close at the end: Modules, Timers, Popen (central or module processes)."""
    things: list[Any] = []
    yield things
    for t in reversed(things):
        try:
            if isinstance(t, subprocess.Popen):
                procs.stop(t)
            elif isinstance(t, Timer):
                t.cancel()
            else:
                t.close()
        except Exception:
            pass
    procs.close_probes()


def _no_zenoh_path(text: str) -> None:
    assert ".rs:" not in text and "/.cargo/" not in text, text


# -- waiting for central -------------------------------------------------------------------------
def test_a_module_started_before_central_connects_once_central_comes_up(
        tmp_path: Path, cleanup: list[Any], caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="tca.module")
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    m = Module("early", connect=address)
    cleanup.append(m)

    @m.handler("early.echo", format="int", reply_format="int")
    def echo(x: int) -> int:
        return x

    out: dict[str, Any] = {}

    def connect() -> None:
        try:
            m.connect(retry_for=60.0)  # a bound only so that a broken test cannot hang
            out["at"] = time.monotonic()
        except BaseException as e:  # noqa: BLE001 (looked at below)
            out["error"] = e

    t = threading.Thread(target=connect, daemon=True)
    t.start()
    procs.wait_for(lambda: any("waiting for central at" in r.getMessage() for r in caplog.records), 5,
                   "the module to say it waits for central")
    line = next(r.getMessage() for r in caplog.records if "waiting for central" in r.getMessage())
    assert line.startswith("module 'early': waiting for central at " + address), line
    _no_zenoh_path(line)
    time.sleep(0.5)
    assert t.is_alive() and not out, out  # still waiting
    cleanup.append(procs.start_central(port, tmp_path / "central.db", log=tmp_path / "central.log"))
    up = time.monotonic()
    t.join(15)
    assert not t.is_alive(), "connect() did not return after central came up"
    assert "error" not in out, out
    assert out["at"] - up < 4.0  # the backoff is capped at 2 s
    procs.wait_for(lambda: procs.central_has(address, "early.echo"), 10, "the early module to register")
    with Module("late", connect=address) as late:
        assert late.query("early.echo", 7, timeout=5.0) == 7
    waits = [r for r in caplog.records if "waiting for central" in r.getMessage()]
    assert len(waits) <= 2, [r.getMessage() for r in waits]  # one line, then one per ~10 s


def test_retry_for_and_tca_connect_timeout_bound_the_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    address = f"tcp/127.0.0.1:{procs.free_port()}"
    t0 = time.monotonic()
    with pytest.raises(NotConnected) as ei:
        Module("bounded", connect=address).connect(retry_for=0.6)
    took = time.monotonic() - t0
    assert 0.5 <= took < 3.0, took
    text = str(ei.value)
    assert text.startswith(f"module 'bounded': cannot reach central at {address}"), text
    assert "is `tca central` running?" in text and "retry_for" in text and "Unable to connect" in text, text
    _no_zenoh_path(text)
    assert ei.value.__cause__ is None  # the zenoh error (with its path) is not chained on

    monkeypatch.setenv("TCA_CONNECT_TIMEOUT", "0.3")
    t0 = time.monotonic()
    with pytest.raises(NotConnected, match="cannot reach central"):
        Module("bounded", connect=address).connect()
    assert time.monotonic() - t0 < 2.5
    monkeypatch.setenv("TCA_CONNECT_TIMEOUT", "soon")
    with pytest.raises(BadSetting, match="TCA_CONNECT_TIMEOUT='soon' is not a number"):
        Module("bounded", connect=address).connect()


def test_a_refused_login_fails_fast_instead_of_waiting(tmp_path: Path, cleanup: list[Any],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    pw = secrets.token_hex(8)
    config = tmp_path / "tca.toml"
    config.write_text(f'[access]\n[access.modules.battery]\npassword = "{pw}"\nbb_write = ["**"]\n')
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    monkeypatch.setenv("TCA_USER", "battery")
    monkeypatch.setenv("TCA_PASSWORD", pw)  # for start_central's ping probe
    cleanup.append(procs.start_central(port, tmp_path / "central.db", log=tmp_path / "central.log",
                                       extra=["--config", str(config)]))
    procs.close_probes()
    monkeypatch.delenv("TCA_USER")
    monkeypatch.delenv("TCA_PASSWORD")
    for password, says in (("wrong", "refused the credentials of user 'battery'"),
                           ("", "gave no login: set TCA_USER/TCA_PASSWORD")):
        t0 = time.monotonic()
        with pytest.raises(NotConnected) as ei:
            Module("battery", connect=address, password=password).connect()  # no bound: would wait forever
        assert time.monotonic() - t0 < 3.0
        assert "something listens there but refused" in str(ei.value) and says in str(ei.value), str(ei.value)
        _no_zenoh_path(str(ei.value))
    m = Module("battery", connect=address, password=pw)
    cleanup.append(m)
    assert m.connect()._token


_WAITER = """
import sys, time
from tca import Module
try:
    Module("waiter", connect=sys.argv[1]).connect()
    print("connected?!", flush=True)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(3)
"""


_RUNNER = """
import sys
from tca import Module
Module("runner", connect=sys.argv[1]).run()   # serve until Ctrl-C
print("returned", flush=True)
"""


@pytest.mark.parametrize("script, code, says", [(_WAITER, 3, "interrupted"), (_RUNNER, 0, "returned")],
                         ids=["connect", "run"])
def test_ctrl_c_while_waiting_for_central_ends_cleanly(tmp_path: Path, cleanup: list[Any], script: str,
                                                       code: int, says: str) -> None:
    address = f"tcp/127.0.0.1:{procs.free_port()}"
    err = tmp_path / "waiter.err"
    with open(err, "wb") as e:
        p = subprocess.Popen([sys.executable, "-c", script, address], cwd=str(REPO), stdout=subprocess.PIPE,
                             stderr=e, env={**os.environ, "PYTHONPATH": str(REPO)}, start_new_session=True)
    cleanup.append(p)
    procs.wait_for(lambda: "waiting for central" in err.read_text(errors="replace"), 15,
                   "the waiter to say it waits for central")
    time.sleep(0.3)
    assert p.poll() is None
    t0 = time.monotonic()
    os.kill(p.pid, signal.SIGINT)
    out, _ = p.communicate(timeout=10)
    assert time.monotonic() - t0 < 2.0
    text = err.read_text(errors="replace")
    assert p.returncode == code and out.decode().strip() == says, (p.returncode, out, text)
    assert "Traceback" not in text and "Exception ignored" not in text, text


def test_a_rust_module_started_before_central_connects_once_central_comes_up(tmp_path: Path,
                                                                               cleanup: list[Any]) -> None:
    from tca.tools import rust

    try:
        rust.build(release=True)  # cached after the first build (which takes minutes)
    except rust.CargoMissing as e:
        pytest.skip(str(e))
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "battery.log"
    bat = rust.rust_battery(address, log)
    cleanup.append(bat)
    procs.wait_for(lambda: "waiting for central at" in log.read_text(errors="replace"), 15,
                   "the Rust battery to say it waits for central")
    time.sleep(0.5)
    assert bat.poll() is None, log.read_text(errors="replace")
    cleanup.append(procs.start_central(port, tmp_path / "central.db", log=tmp_path / "central.log"))
    procs.wait_for(lambda: procs.central_has(address, "battery.level"), 15, "the Rust battery to register")
    # central sees the registration a moment before the module writes its line
    procs.wait_for(lambda: "reached central" in log.read_text(errors="replace"), 10,
                   "the Rust battery to say it reached central")
    text = log.read_text(errors="replace")
    assert f'module "battery": waiting for central at {address}: Unable to connect' in text, text
    assert "reached central" in text, text
    _no_zenoh_path(text)


# -- Module.ask ----------------------------------------------------------------------------------
def test_module_ask_is_answered_through_the_blackboard_by_another_module(central: Any,
                                                                          module_factory: Any) -> None:
    from tca.ask import answer, open_questions

    asker = module_factory("asker").connect()
    person = module_factory("person").connect()
    got: dict[str, Any] = {}

    def ask() -> None:
        try:
            got["answer"] = asker.ask("Is the lab door open?", choices=["open", "closed"], timeout=20)
        except BaseException as e:  # noqa: BLE001 (looked at below)
            got["error"] = e

    t = threading.Thread(target=ask, daemon=True)
    t.start()
    procs.wait_for(lambda: len(open_questions(person)) == 1, 10, "the question to be open")
    q = open_questions(person)[0]
    assert (q["question"], q["from"], q["choices"]) == ("Is the lab door open?", "asker", ["open", "closed"])
    answer(person, q["id"], "closed")
    t.join(10)
    assert got == {"answer": "closed"}, got
    with pytest.raises(Timeout, match="not answered within"):
        asker.ask("Anyone?", timeout=0.3)
    assert open_questions(person) == []  # the unanswered one expired
    import tca.tools.view.ask as view_ask  # the viewer's names are the SDK's
    import tca.ask as sdk_ask
    assert view_ask.ask is sdk_ask.ask and view_ask.answer is sdk_ask.answer


# -- timers and rates ----------------------------------------------------------------------------
def test_every_ticks_at_its_rate_survives_errors_cancels_and_stops_on_close(
        cleanup: list[Any], caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR, logger="tca.module")
    m = Module("ticker")  # timers need no central
    cleanup.append(m)
    ticks: list[float] = []
    threads: set[str] = set()

    def tick() -> None:
        ticks.append(time.monotonic())
        threads.add(threading.current_thread().name)
        if len(ticks) == 3:
            raise RuntimeError("the third tick fails on purpose")

    t0 = time.monotonic()
    t = m.every(0.05, tick, name="ticker-beat")
    cleanup.append(t)
    procs.wait_for(lambda: len(ticks) >= 10, 5, "ten ticks")
    took = ticks[9] - t0
    assert 0.45 <= took < 0.75, took  # tick k at start + k * 50 ms
    assert threads == {"ticker-beat"} and t.errors == 1
    assert any("timer ticker-beat failed" in r.getMessage() for r in caplog.records)
    t.cancel()
    assert t.cancelled and not t.is_alive()
    n = len(ticks)
    time.sleep(0.15)
    assert len(ticks) == n, "a tick after cancel()"

    slow_runs: list[float] = []
    slow = m.every(0.02, lambda: (slow_runs.append(time.monotonic()), time.sleep(0.07)))
    other = m.every(0.05, lambda: None)
    procs.wait_for(lambda: len(slow_runs) >= 4, 5, "four slow ticks")
    gaps = [b - a for a, b in zip(slow_runs, slow_runs[1:])]
    assert min(gaps) > 0.05, gaps  # overrun ticks are skipped, not run in a burst
    assert slow.missed >= 3, slow
    m.close()
    assert slow.cancelled and other.cancelled and not slow.is_alive() and not other.is_alive()
    with pytest.raises(NotConnected, match="closed"):
        m.every(0.1, lambda: None)


def test_rate_holds_a_loop_near_its_rate() -> None:
    r = Rate(40)
    t0 = time.monotonic()
    for i in range(20):
        time.sleep(0.01 if i % 2 else 0.0)  # uneven work inside the period
        r.sleep()
    took = time.monotonic() - t0
    assert 0.47 <= took < 0.65, took  # 20 periods of 25 ms, without drift
    assert r.missed == 0
    t0 = time.monotonic()
    time.sleep(0.11)  # one iteration overruns by ~3 periods
    r.sleep()
    assert r.missed >= 3 and time.monotonic() - t0 < 0.2
    t1 = time.monotonic()
    r.sleep()
    r.sleep()
    assert time.monotonic() - t1 > 0.02  # no burst to catch up
    with pytest.raises(ValueError):
        Rate(0)
