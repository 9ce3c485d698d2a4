"""`make demo`, a whole system from one file: `tca up FILE --detach` starts a central and
two modules in dependency order, a module killed with SIGKILL is restarted by its policy,
and `tca down FILE` stops everything. The file is written into the demo's output folder
so that a reader can open it beside rover/system.toml and hero/system.toml."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

from tca.tools import procs
from tca.router.system import pid_alive, read_state

__all__ = ["up_down"]

REPO = procs.REPO

SYSTEM = """\
# The demo's small system: `tca up {file}` starts central and these two modules.
name = "demo-up"

[central]
listen = "{address}"
db = "${{run_dir}}/central.db"

[modules.ranger]
command = ["python", "-m", "tca.tools.demo_modules", "ranger"]
cwd = "{repo}"
ready = "registered"

[modules.battery]
command = ["python", "-m", "tca.tools.demo_modules", "battery"]
cwd = "{repo}"
after = ["ranger"]          # starts once ranger is registered
ready = "registered"
restart = "on-failure"      # a crash is restarted ...
max_restarts = 3            # ... at most 3 times
backoff = 0.5
"""


def _run(*args: str, timeout: float = 120) -> None:
    print("$ tca " + " ".join(a if " " not in a else repr(a) for a in args), flush=True)
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], cwd=REPO, timeout=timeout,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    if r.returncode:
        print(f"(exit {r.returncode})", flush=True)


def _state(run_dir: Path) -> dict:
    return read_state(run_dir) or {}


def up_down(out: Path) -> None:
    """The demo's `tca up` section; everything it starts is stopped before it returns."""
    out.mkdir(parents=True, exist_ok=True)
    address = f"tcp/127.0.0.1:{procs.free_port()}"
    system = out / "system.toml"
    system.write_text(SYSTEM.format(file=os.path.relpath(system, REPO), address=address, repo=REPO))
    run_dir = out / "run"
    print(textwrap.indent(system.read_text(), "    "), end="")
    try:
        _run("up", str(system), "--run-dir", str(run_dir), "--detach", "--wait", "90")
        _run("modules", "--connect", address)
        battery = _state(run_dir).get("modules", {}).get("battery", {})
        if battery.get("pid"):
            print(f"kill -9 the battery module (pid {battery['pid']}): its restart policy brings it back",
                  flush=True)
            os.kill(battery["pid"], signal.SIGKILL)
            procs.wait_for(lambda: (_state(run_dir).get("modules", {}).get("battery", {}).get("restarts", 0) >= 1
                                    and _state(run_dir)["modules"]["battery"]["state"] == "ready"),
                           60, "the battery module to be restarted")
            b = _state(run_dir)["modules"]["battery"]
            print(f"battery: {b['state']} again, pid {b['pid']}, restarts {b['restarts']}", flush=True)
        print(f"each module's output: {os.path.relpath(run_dir, REPO)}/ranger.log, battery.log, central.log")
    finally:
        _run("down", "--run-dir", str(run_dir))
    st = _state(run_dir)
    alive = [n for n, m in st.get("modules", {}).items() if m.get("pid") and pid_alive(m["pid"])]
    print(f"after tca down: {', '.join(alive) if alive else 'no module'} running", flush=True)


if __name__ == "__main__":
    up_down(Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "out" / "demo-up")
