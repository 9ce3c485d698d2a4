"""Starting and stopping tca processes: used by benchmarks, the demo and the tests.

The probes (:func:`ping`, :func:`central_has`, :func:`close_probes`) and :func:`wait_for`
live in :mod:`tca.router.system` (the supervisor needs them too); they are re-exported here.

Free loopback ports only (never a fixed port); waits are on conditions with deadlines.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from tca.router.system import central_has, close_probes, ping, wait_for

__all__ = ["free_port", "start_central", "start_python", "wait_for", "ping", "central_has", "stop",
           "close_probes", "alarm", "REPO"]

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@contextlib.contextmanager
def alarm(seconds: float, error: Callable[[], BaseException]) -> Iterator[None]:
    """Raise ``error()`` in the main thread if the block runs longer than ``seconds``
    (SIGALRM: for tests that must never hang)."""
    def on_alarm(signum: int, frame: Any) -> None:
        raise error()

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def start_central(port: int, db: str | os.PathLike, *, extra: Sequence[str] = (),
                  timeout: float = 20.0, log: str | os.PathLike | None = None,
                  env: dict[str, str] | None = None, scheme: str = "tcp",
                  tls_ca: str | os.PathLike | None = None) -> subprocess.Popen:
    """Start `tca central` on 127.0.0.1:port and wait until it answers a ping. ``scheme``
    "tls" listens on tls/127.0.0.1:port (the config in ``extra`` needs a [tls] table);
    the ping then checks central's certificate against ``tls_ca`` (else $TCA_TLS_CA)."""
    address = f"{scheme}/127.0.0.1:{port}"
    ca = str(tls_ca) if tls_ca is not None else None
    out = open(log, "ab") if log else subprocess.DEVNULL
    proc = subprocess.Popen([sys.executable, "-m", "tca.tools.cli", "central", "--listen", address,
                             "--db", str(db), *extra], env={**_env(), **(env or {})}, stdout=out, stderr=subprocess.STDOUT,
                            cwd=str(REPO), start_new_session=True)
    try:
        wait_for(lambda: proc.poll() is None and ping(address, tls_ca=ca) is not None, timeout,
                 f"central on {address} to answer")
    except TimeoutError:
        stop(proc)
        raise
    if proc.poll() is not None:
        raise RuntimeError(f"central exited with {proc.returncode}")
    return proc


def start_python(args: Sequence[str], *, address: str, log: str | os.PathLike | None = None,
                 env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start `python ARGS...` with TCA_CENTRAL pointing at ``address``."""
    e = _env()
    e["TCA_CENTRAL"] = address
    if env:
        e.update(env)
    out = open(log, "ab") if log else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, *args], env=e, stdout=out, stderr=subprocess.STDOUT,
                            cwd=str(REPO), start_new_session=True)


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 5.0) -> None:
    """Stop a process (and its group); SIGKILL if it does not exit in time."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout)
