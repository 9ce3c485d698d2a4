"""Checks the Rust, C and C++ test files share: what every bench handler answers, and what
a requester sees when a handler's process is killed in the middle of a query."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from typing import Any

import pytest

from tca.errors import ModuleDied, UnknownMessage
from tca.sdk import Module
from tca.tools import procs


def resources(m: Module) -> dict[str, dict[str, Any]]:
    """Central's resources by name (ctl/modules)."""
    return {r["name"]: r for r in m.modules()["resources"]}


def check_bench_handler(m: Module) -> None:
    """The bench handler's contract (tools/bench_route.py relies on it), whatever its
    language: bench.echo inline and threaded, the raw bench/raw echo, capacity 64."""
    data = (7, [1.0, 2.0, 3.0, 4.0, 5.0, -6.5])
    assert m.query("bench.echo", data) == data
    assert m.query("bench.echo_threaded", data) == data
    replies = list(m.session.get("bench/raw", payload=b"\x01\x02raw", timeout=3))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"\x01\x02raw"]
    pend = [m.query_async("bench.echo_threaded", (i, [float(i)] * 6)) for i in range(64)]
    assert [x.result(10.0) for x in pend] == [(i, [float(i)] * 6) for i in range(64)]
    desc = m.describe("bench.echo")
    assert desc["format"] == desc["reply_format"] == "{int, [double:6]}"
    assert resources(m)["bench-handler"]["capacity"] == 64
    with pytest.raises(UnknownMessage):
        m.query("bench.nosuch")


def kill_mid_query(m: Module, proc: subprocess.Popen, address: str, *, slow: str, resource: str,
                   handled: str) -> None:
    """SIGKILL the handler's process ``proc`` while it handles ``slow`` (30 s) on
    ``resource``: the requester gets module_died naming it within 5 s, and central forgets
    its message ``handled``."""
    pending = m.query_async(slow, 30.0, timeout=20.0)
    procs.wait_for(lambda: resources(m)[resource]["in_use"] >= 1, 5, f"{slow} to be running")
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGKILL)
    with pytest.raises(ModuleDied, match=resource):
        pending.result(10.0)
    assert time.monotonic() - t0 < 5.0
    proc.wait(5)
    procs.wait_for(lambda: not procs.central_has(address, handled), 5, f"{resource} to be gone")
