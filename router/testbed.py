"""One testbed run on tca: central and the testbed's modules from its system file, a client
module to drive the run, the viewer's picture at the end, everything stopped afterwards.

The rover (:mod:`tca.rover.tca_run`) and Hero (:mod:`tca.hero.tca_run`) share this part;
each keeps only its own: the goal it posts, how it follows the run, its metrics and report.

    spec = testbed_spec(SYSTEM, {"seed": "1"}, logs, connect=None)   # central on a free port
    with Testbed(spec, out, client="rover.run", snapshot=None) as tb:
        m = tb.start(stall=90.0)              # central, then the modules, until all are ready
        ...                                   # drive the run with the client module m
        tb.snapshot_view()                    # view.png, when a snapshot callback was given
    # the modules and central are stopped here

Readiness is the supervisor's (:mod:`tca.router.system`): each module's ``ready`` in the
system file (``handles:MSG``: a module hosted by :func:`tca.host.host` handles its last
message once it is installed). Starting has no wall-clock limit of its own unless
``timeout`` is given: it fails (:class:`NotStarted`) when a process exits or a required
module fails for good, or when the processes use no CPU time for ``stall`` seconds (hung,
not slow). The picture is the caller's concern: ``snapshot(address, path, db=...)`` (e.g.
``tca.tools.view.report.snapshot_view``) is handed in; the testbeds do not import tools.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

from tca.sdk import Module

from .system import CentralFailed, ModuleFailed, Supervisor, SystemSpec, load_system

__all__ = ["Snapshot", "NotStarted", "Testbed", "testbed_spec", "fresh_logs", "cpu_seconds", "write_json",
           "log_tail"]

class Snapshot(Protocol):
    """``snapshot(address, png_path, db=...)``: a picture of the viewer against central at
    ``address`` (``db``: central's database when the run started it); the path, or None."""

    def __call__(self, address: str, path: Path, *, db: str | None = None) -> Path | None: ...


class NotStarted(Exception):
    """The processes of a run did not come up (one exited or failed, or none made progress)."""


def testbed_spec(path: str | os.PathLike[str], values: Mapping[str, str], logs: Path, connect: str | None = None,
                 *, without: tuple[str, ...] = (), ready_timeout: float | None = None) -> SystemSpec:
    """A testbed's system file for one run: its variables set, logs and central's database
    in ``logs``, central on a free loopback port (or the running one at ``connect``),
    without the modules ``without``; ``ready_timeout`` replaces every module's."""
    spec = load_system(path, dict(values), run_dir=logs)
    if without:
        spec = spec.without(*without)
    if connect is None:
        spec.central.listen = "tcp/127.0.0.1:0"
    else:
        spec.central.connect = connect
    if ready_timeout is not None:
        for m in spec.modules.values():
            m.ready_timeout = ready_timeout
    return spec


def fresh_logs(out: Path, *, clear: bool) -> Path:
    """``out/logs``, made; with ``clear`` emptied first, else only central's old database
    removed (a fresh board)."""
    logs = out / "logs"
    if clear and logs.exists():
        shutil.rmtree(logs)
    logs.mkdir(parents=True, exist_ok=True)
    for suffix in ("", "-wal", "-shm"):
        Path(str(logs / "central.db") + suffix).unlink(missing_ok=True)
    return logs


def cpu_seconds(ps: list[subprocess.Popen[bytes]]) -> float:
    """CPU seconds the processes have used so far (Linux /proc; 0 where it cannot be read)."""
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for p in ps:
        try:
            fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def log_tail(path: Path, n: int = 2000) -> str:
    """The last ``n`` characters of a log ('' if it cannot be read)."""
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def write_json(path: Path, doc: Any) -> None:
    """``doc`` as indented JSON (what the runs' tree.json files are)."""
    path.write_text(json.dumps(doc, indent=1, default=str) + "\n")


class Testbed:
    """A testbed run: the supervisor of its system, a client module, the snapshot callback.

    The constructor does no I/O. :meth:`start` starts central (unless the spec connects to a
    running one) and the modules and opens the client module; :meth:`stop` (or leaving the
    ``with`` block) closes the client and stops what was started, in reverse order."""

    def __init__(self, spec: SystemSpec, out: Path, *, client: str, client_timeout: float = 30.0,
                 snapshot: Snapshot | None = None) -> None:
        self.spec, self.out = spec, Path(out)
        self.client_name, self.client_timeout = client, client_timeout
        self.snapshot = snapshot
        self.supervisor = Supervisor(spec, state_file=False)
        self.module: Module | None = None
        self.address = ""

    @property
    def logs(self) -> Path:
        """Where the modules' logs (and central's database, when started here) are."""
        return self.spec.run_dir

    @property
    def db(self) -> str | None:
        """Central's database, when this run started central; None on a shared central."""
        return None if self.spec.central.connect else str(self.logs / "central.db")

    def start(self, stall: float, timeout: float | None = None,
              before_modules: Callable[[str], None] | None = None) -> Module:
        """Central, then the modules in the system file's order until every one is ready;
        returns the connected client module. ``before_modules(address)`` runs once central
        answers. :class:`NotStarted` (with the end of the failed module's log) if they do not
        come up: see the module docstring."""
        sup = self.supervisor
        deadline = None if timeout is None else time.monotonic() + timeout
        self.address = sup.start_central(wait=False)
        self._wait(sup.check_central, stall, deadline, "central to answer")
        if before_modules is not None:
            before_modules(self.address)
        self._wait(self._stepped, stall, deadline, "the modules to be ready")
        self.module = Module(self.client_name, connect=self.address, timeout=self.client_timeout)
        self.module.connect()
        return self.module

    def _stepped(self) -> bool:
        sup = self.supervisor
        sup.step()
        if sup.fatal:
            raise ModuleFailed(sup.fatal)
        return sup.all_ready()

    def _failed_module(self) -> str:
        """The first failed (or exited) module, with its exit and the end of its log."""
        for n, mod in self.supervisor.mods.items():
            if mod.state in ("failed", "exited") or (mod.proc is not None and mod.proc.poll() is not None):
                code = mod.exit if mod.exit is not None else (mod.proc.returncode if mod.proc else None)
                return f"{n} exited with {code}:\n{log_tail(self.supervisor.log_path(n))}"
        return ""

    def _wait(self, cond: Callable[[], bool], stall: float, deadline: float | None, what: str) -> None:
        """Until ``cond()``; NotStarted when a process exits or a module fails, when the
        processes use no CPU time for ``stall`` s, or past ``deadline``."""
        sup = self.supervisor
        cpu, moved = cpu_seconds(sup.processes()), time.monotonic()
        while True:
            try:
                if cond():
                    return
            except ModuleFailed as e:
                raise NotStarted(f"waiting for {what}: {self._failed_module() or e}") from None
            except CentralFailed as e:
                raise NotStarted(f"waiting for {what}: {e}") from None
            except Exception:  # not up yet: a probe that could not connect
                pass
            ps = sup.processes()
            if any(p.poll() is not None for p in ps):
                raise NotStarted(f"waiting for {what}: {self._failed_module() or 'central exited'} "
                                 f"(logs in {self.logs})")
            now, c = time.monotonic(), cpu_seconds(ps)
            if c > cpu + 0.01:
                cpu, moved = c, now
            elif now - moved > stall:
                raise NotStarted(f"waiting for {what}: no progress (no CPU time used) for {stall:.0f} s "
                                 f"(logs in {self.logs})")
            if deadline is not None and now > deadline:
                raise NotStarted(f"waiting for {what}: not done after the start's time limit: "
                                 + ", ".join(f"{n} {s}" for n, s in sup.states().items()) + f" (logs in {self.logs})")
            time.sleep(0.1)

    def snapshot_view(self) -> Path | None:
        """``out/view.png`` from the snapshot callback (None without one, or if it fails)."""
        if self.snapshot is None or not self.address:
            return None
        return self.snapshot(self.address, self.out / "view.png", db=self.db)

    def stop(self) -> None:
        """Close the client module, stop the modules and central (what this run started)."""
        try:
            if self.module is not None:
                self.module.close()
        finally:
            self.module = None
            self.supervisor.stop()

    def __enter__(self) -> "Testbed":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
