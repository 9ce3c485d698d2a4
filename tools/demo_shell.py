"""`make demo`, the system from the shell: `tca describe`, `tca call`, `tca broadcast`,
`tca echo` (a live decoded stream from central's tap), `tca record` to MCAP and `tca
replay` of the recording back into central, against the demo's running modules."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from tca.sdk import Module
from tca.tools import procs

REPO = procs.REPO


def _cli(address: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "tca.tools.cli", *args, "--connect", address]


def _show(cmd: list[str]) -> None:
    shown = ["tca"] + [a if " " not in a and "{" not in a else repr(a) for a in cmd[3:-2]]
    print("$ " + " ".join(shown), flush=True)


def _while_running(proc: subprocess.Popen, m: Module, deadline: float) -> None:
    """Send range queries until ``proc`` (a tap reader with --count) has what it wants."""
    end = time.monotonic() + deadline
    i = 0
    while proc.poll() is None and time.monotonic() < end:
        m.query("range", {"x": float(i % 5), "y": 4.0})
        i += 1
        time.sleep(0.1)
    if proc.poll() is None:
        proc.terminate()


def shell(address: str, out: Path) -> None:
    """The demo's shell section (central at ``address``, the demo modules running)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for args in (("describe", "range"), ("call", "range", '{"x": 6.0, "y": 8.0}'),
                 ("call", "battery.level", "--json"), ("broadcast", "tick", "2")):
        cmd = _cli(address, *args)
        _show(cmd)
        subprocess.run(cmd, cwd=REPO, env=env, timeout=60)
    mcap = out / "demo.mcap"
    with Module("demo-traffic", connect=address) as m:
        echo = _cli(address, "echo", "range", "--replies", "--count", "3")
        _show(echo)
        p = subprocess.Popen(echo, cwd=REPO, env=env)
        _while_running(p, m, 30)
        p.wait(10)
        rec = _cli(address, "record", str(mcap), "--msg", "range", "--count", "5")
        _show(rec)
        p = subprocess.Popen(rec, cwd=REPO, env=env)
        _while_running(p, m, 30)
        p.wait(10)
    replay = _cli(address, "replay", str(mcap), "--rate", "0")
    _show(replay)
    subprocess.run(replay, cwd=REPO, env=env, timeout=60)
    print(f"the recording: {os.path.relpath(mcap, REPO)} (MCAP: Foxglove and the mcap tools open it)")
