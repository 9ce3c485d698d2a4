"""tca.host: parts are installed before their module connects, started once all are connected,
and a message a part declares in start() is registered last (the readiness the testbeds use)."""
from __future__ import annotations

import threading
from pathlib import Path

from tca.host import Part, host
from tca.sdk import Module
from tca.tools import procs


class Echo(Part):
    name = "hosttest.echo"

    def __init__(self, log: list[str]) -> None:
        self.log = log

    def install(self, module: Module) -> None:
        self.m = module
        self.log.append(f"install {self.name}")
        module.handler("hosttest.echo", format="int", reply_format="int")(lambda v: v)

    def start(self) -> None:
        self.log.append(f"start {self.name}")
        self.m.bb.set("hosttest.before_ready", 1)
        self.m.handler("hosttest.ready", reply_format="int")(lambda _: 1)


class Second(Part):
    name = "hosttest.second"

    def __init__(self, log: list[str]) -> None:
        self.log = log

    def install(self, module: Module) -> None:
        self.m = module
        self.log.append(f"install {self.name}")
        module.handler("hosttest.second", reply_format="string")(lambda _: "ok")

    def start(self) -> None:
        self.log.append(f"start {self.name}")


def test_host_installs_connects_then_starts(tmp_path: Path) -> None:
    port = procs.free_port()
    central = procs.start_central(port, tmp_path / "c.db")
    address = f"tcp/127.0.0.1:{port}"
    log: list[str] = []
    stop = threading.Event()
    th = threading.Thread(target=host, args=([Echo(log), Second(log)], address), kwargs={"stop": stop}, daemon=True)
    try:
        th.start()
        procs.wait_for(lambda: procs.central_has(address, "hosttest.ready"), 20, "the part's start to register")
        assert log == ["install hosttest.echo", "install hosttest.second",
                       "start hosttest.echo", "start hosttest.second"]
        with Module("hosttest.user", connect=address) as u:
            assert u.query("hosttest.echo", 7) == 7 and u.query("hosttest.second") == "ok"
            assert u.bb.get("hosttest.before_ready").value == 1  # written before the ready message was there
        stop.set()
        th.join(10)
        assert not th.is_alive()
        procs.wait_for(lambda: not procs.central_has(address, "hosttest.echo"), 10, "the modules to close")
    finally:
        stop.set()
        procs.stop(central)
        procs.close_probes()
