"""Central killed with SIGKILL and started again: modules reconnect and register again by
themselves, acknowledged blackboard writes are still there, and a query in flight at the
kill fails at once with a clear error instead of hanging until its timeout."""
from __future__ import annotations

import os
import secrets
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from tca.errors import NotConnected, TcaError
from tca.sdk import Module
from tca.tools import procs


def _start(port: int, db: Path, log: Path, config: Path | None) -> subprocess.Popen:
    extra = ["--config", str(config)] if config else []
    try:
        return procs.start_central(port, db, log=log, extra=extra)
    finally:
        procs.close_probes()


@pytest.mark.parametrize("secured", [False, True], ids=["open", "secured"])
def test_central_restart_modules_come_back_by_themselves(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         secured: bool) -> None:
    config = None
    env: dict[str, str] = {}
    if secured:
        pw = secrets.token_hex(8)
        config = tmp_path / "tca.toml"
        config.write_text(f'[access.modules.adder]\npassword = "{pw}"\nmessages = ["add", "slow", "boom", "note", "notes", "bad_reply"]\n'
                          f'[access.modules.user]\npassword = "{pw}"\nbb_write = ["**"]\n')
        monkeypatch.setenv("TCA_USER", "user")  # the ping probe's login
        monkeypatch.setenv("TCA_PASSWORD", pw)
        env = {"TCA_USER": "adder", "TCA_PASSWORD": pw}
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    db, log = tmp_path / "central.db", tmp_path / "central.log"
    central = _start(port, db, log, config)
    handler = procs.start_python(["-m", "tests.modules_for_tests.adder"], address=address,
                                 log=tmp_path / "adder.log", env=env)
    user = Module("user", connect=address, timeout=5.0)
    try:
        procs.wait_for(lambda: procs.central_has(address, "add"), 30, "the adder to register")
        user.connect()
        assert user.query("add", {"a": 2, "b": 3}) == 5
        user.bb.set("plan.step", 7)  # acknowledged: must survive the kill
        token_before = user.token

        # a query in flight when central dies fails at once, clearly
        failed: list[BaseException] = []

        def in_flight() -> None:
            try:
                user.query("slow", 3.0, timeout=30.0)
            except TcaError as e:
                failed.append(e)

        t = threading.Thread(target=in_flight)
        t.start()
        time.sleep(0.3)  # let it reach the handler
        os.killpg(central.pid, signal.SIGKILL)
        central.wait(10)
        t0 = time.monotonic()
        t.join(10)
        assert failed and isinstance(failed[0], NotConnected), failed
        assert "was lost" in str(failed[0]) and "not resent" in str(failed[0])
        assert time.monotonic() - t0 < 2.0  # not at the 30 s timeout, nor when the 3 s handler ends

        central = _start(port, db, log, config)
        procs.wait_for(lambda: procs.central_has(address, "add"), 30, "the adder to register again")

        def works() -> bool:
            try:
                return user.query("add", {"a": 20, "b": 22}, timeout=2.0) == 42
            except TcaError:
                return False

        procs.wait_for(works, 30, "queries through the restarted central")
        procs.wait_for(lambda: user.reconnects >= 1, 10, "the user module to register again")
        assert user.bb.get("plan.step").value == 7
        user.bb.set("plan.step", 8)  # writes work again (secured: with the new token)
        if secured:
            assert user.token and user.token != token_before
    finally:
        user.close()
        procs.stop(handler)
        procs.stop(central)
        procs.close_probes()
