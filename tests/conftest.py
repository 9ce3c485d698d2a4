"""Shared fixtures: a real central on a free loopback port, module processes, cleanup."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tca.tools import procs  # noqa: E402


class CentralProc:
    def __init__(self, tmp: Path, env: dict[str, str] | None = None) -> None:
        self.env = env or {}
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "central.db"
        self.log = tmp / "central.log"
        self.proc: subprocess.Popen | None = None
        self.children: list[subprocess.Popen] = []

    def start(self) -> "CentralProc":
        self.proc = procs.start_central(self.port, self.db, log=self.log, env=self.env)
        return self

    def spawn(self, args: list[str], name: str = "module") -> subprocess.Popen:
        p = procs.start_python(args, address=self.address, log=self.db.parent / f"{name}.log")
        self.children.append(p)
        return p

    def stop(self) -> None:
        for p in self.children:
            procs.stop(p)
        if self.proc is not None:
            procs.stop(self.proc)
        procs.close_probes()

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


@pytest.fixture
def central(tmp_path: Path) -> Iterator[CentralProc]:
    c = CentralProc(tmp_path).start()
    try:
        yield c
    finally:
        c.stop()


def backend_env(backend: str) -> dict[str, str]:
    """The environment that makes central run on ``backend``: ``native`` (router/_native,
    the fast lane; skipped when not built) or ``python`` (zenoh-python only)."""
    if backend == "native":
        from tca.router.transport import native_available
        if not native_available():
            pytest.skip("router/_native is not built (python -m tca.tools.native needs cargo)")
        return {"TCA_NATIVE": "1"}
    return {"TCA_NATIVE": "0"}


@pytest.fixture(params=["native", "python"])
def central_each(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[CentralProc]:
    """A central on each session backend in turn (router/transport.py)."""
    c = CentralProc(tmp_path, backend_env(request.param)).start()
    c.backend = request.param
    try:
        yield c
    finally:
        c.stop()


@pytest.fixture
def module_factory(central: CentralProc):
    """Make connected in-process modules that are closed at the end of the test."""
    from tca.sdk import Module

    made: list[Module] = []

    def make(name: str, **kw) -> Module:
        m = Module(name, connect=central.address, **kw)
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()


# -- leaving the test process ----------------------------------------------------------------
# zenoh (zenoh-python, and router/_native) runs native threads. A thread that comes back
# from zenoh into Python while the interpreter finalizes is ended by Python from under
# Rust frames, which aborts the process ("FATAL: exception not rethrown", exit 134) after
# every test has passed. The suite leaves a great many sessions and threads behind over a
# run, so the test process skips interpreter finalization: it runs the exit handlers
# (modules closed, probes closed, native sessions closed) and then exits with pytest's
# status. TCA_TEST_FINALIZE=1 keeps the normal exit (to hunt such a thread down).
_exit_status: int | None = None


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    if _exit_status is None or os.environ.get("TCA_TEST_FINALIZE"):
        return
    import atexit

    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_exit_status)
