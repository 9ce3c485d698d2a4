"""`make demo`, reliability and access: central killed with SIGKILL and restarted (the
modules come back by themselves, the board is intact), and a locked-down central
(tca.example.toml) refusing a stranger and a write outside a module's permissions."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tca.errors import Denied, NotConnected, TcaError
from tca.sdk import Module
from tca.tools import procs

REPO = procs.REPO


def restart_central(address: str, port: int, db: Path, log: Path, central: subprocess.Popen) -> subprocess.Popen:
    """SIGKILL central, start a new one on the same port and db; wait for the modules."""
    with Module("operator", connect=address) as m:
        before = m.bb.get("hero.battery").value
        os.killpg(central.pid, signal.SIGKILL)
        central.wait(10)
        print(f"central (pid {central.pid}) killed with SIGKILL; hero.battery was {before}")
        t0 = time.monotonic()
        new = procs.start_central(port, db, log=log)
        procs.wait_for(lambda: all(procs.central_has(address, n) for n in ("range", "battery.level", "move", "fetch")),
                       30, "the demo modules to register again")
        print(f"a new central (pid {new.pid}) on the same port and db; ranger, battery, robot and planner "
              f"registered again by themselves within {time.monotonic() - t0:.1f} s")

        def answers() -> bool:
            try:
                return m.query("range", {"x": 6.0, "y": 8.0}, timeout=2.0) == 10.0
            except TcaError:
                return False

        procs.wait_for(answers, 20, "the operator's queries to work again")
        print(f"operator -> central -> ranger: range to (6, 8) = 10.0 (the operator registered again "
              f"{m.reconnects} time(s)); hero.battery on the board: {m.bb.get('hero.battery').value}")
    return new


def identity(address: str, pw: dict[str, str], bat: Module) -> None:
    """The battery, logged in with the least privileges, tries to act as someone else."""
    from tca.formats import FormatRegistry
    from tca.protocol import CLASSES, key_msg, pack_header, parse_error_payload

    robot = Module("robot", connect=address, password=pw["robot"])

    @robot.handler("robot.drive", cls="goal", format="string")
    def drive(where: str) -> None:
        time.sleep(1.0)

    robot.connect()
    op = Module(f"tca-cli-{os.getpid()}", connect=address, user="operator", password=pw["operator"]).connect()
    try:
        op.expand_goal("robot.drive", "dock", label="drive")
        for what, act in (("kills the operator's goal 'drive'", lambda: bat.kill("drive")),
                          ("reserves the robot's resource", lambda: bat.reserve("robot")),
                          ("constrains the goal's time points", lambda: bat.constrain_nodes(
                              "drive", "end(drive.achievement) <= start(drive.achievement)"))):
            try:
                act()
                print(f"battery {what}: allowed (unexpected)")
            except Denied as e:
                print(f"battery {what} -> DENIED: {str(e)[:96]}...")
        # a message whose header says it is from the operator, sent on the battery's own key
        att = pack_header(CLASSES["goal"], 1, b"operator", b"robot.drive", timeout_ms=2000)
        body = FormatRegistry().compile("string").encode("dock")
        for r in bat.session.get(key_msg("battery", "robot.drive"), payload=body, attachment=att, timeout=3.0):
            err = parse_error_payload(r.err.payload.to_bytes()) if r.err is not None else {"kind": "ok"}
            print(f"battery sends robot.drive with sender 'operator' in its header -> {err['kind'].upper()}: "
                  f"{str(err.get('message', ''))[:80]}...")
    finally:
        op.close()
        robot.close()


def access(out: Path) -> None:
    """A second central, locked down by tca.example.toml, for a few refusals."""
    import tomllib

    config = REPO / "tca.example.toml"
    pw = {u: e["password"] for u, e in tomllib.loads(config.read_text())["access"]["modules"].items()}
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    db = out / "secured.db"
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    os.environ["TCA_USER"], os.environ["TCA_PASSWORD"] = "operator", pw["operator"]  # the ping probe logs in
    try:
        central = procs.start_central(port, db, log=out / "secured.log", extra=["--config", str(config)])
    finally:
        procs.close_probes()
        os.environ.pop("TCA_USER", None)
        os.environ.pop("TCA_PASSWORD", None)
    print(f"central on {address} with --config tca.example.toml")
    try:
        try:
            Module("intruder", connect=address).connect(retry_for=0.5)
        except NotConnected as e:
            print(f"a module without credentials cannot connect: {str(e)[:110]}...")
        with Module("battery", connect=address, password=pw["battery"]) as bat:
            bat.bb.set("hero.battery.level", 0.9)
            print("battery (logged in) sets hero.battery.level = 0.9: allowed by bb_write hero.battery.*")
            try:
                bat.bb.set("hero.robot.x", 1.0)
            except Denied as e:
                print(f"battery sets hero.robot.x -> DENIED: {e}")
            try:
                Module("robot", connect=address, user="battery", password=pw["battery"]).connect()
            except Denied as e:
                print(f"battery tries to run as robot -> DENIED: {e}")
            identity(address, pw, bat)
        time.sleep(0.3)  # the log is written in batches
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "log", "--db", str(db), "--limit", "5"],
                           cwd=str(REPO), text=True, capture_output=True)
        print("$ tca log --db " + str(db.relative_to(REPO)) + " --limit 5")
        print(r.stdout, end="")
    finally:
        procs.stop(central)
