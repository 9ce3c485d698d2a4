"""A whole tca system from one file: `tca up SYSTEM.toml`, `tca down`, and the supervisor.

The system file (TOML) names central's settings and the modules to run. Everything is
checked before anything starts; a mistake is a :class:`ConfigError` naming the file, the
table and key, and what was expected (`tca up` exits 2 on it). The format::

    name = "rover"                  # the system's name (default: the file's stem); the run
                                    # directory is .tca/up/<name>/ (relative to the current
                                    # directory) unless run_dir says otherwise
    run_dir = "out/run"             # optional; relative to the file's directory

    [vars]                          # optional: ${NAME} in commands, env, cwd and [central]
    seed = "0"                      # strings (numbers are taken as their text); override
                                    # with `tca up FILE --set seed=3`

    [central]
    listen = "tcp/127.0.0.1:7447"   # central's endpoint (default tcp/127.0.0.1:7447);
                                    # port 0 = a free port chosen at start
    db = "${run_dir}/central.db"    # blackboard + message log (this is the default)
    config = "tca.toml"             # optional: access policy / TLS (tca central --config)
    log_data = false                # keep message bodies in the log (--log-data)
    args = ["--session", "python"]  # extra arguments of `tca central`
    start_timeout = 30              # seconds for central to answer a ping
    # connect = "tcp/10.0.0.2:7447" # use a running central instead (then listen, db, config,
                                    # log_data and args must not be given)

    [modules.sim]                   # one table per module; the name is the table's key
    command = ["python", "-m", "tca.rover.modules", "sim", "--seed", "${seed}"]
                                    # argv list, or one string split like a shell would
                                    # (no shell runs); "python" means the Python running tca
    env = { ROVER_DEBUG = "1" }     # added to the environment (which always has
                                    # TCA_CENTRAL=central's address and the repo on PYTHONPATH)
    cwd = "."                       # relative to the file's directory (the default)
    restart = "on-failure"          # "no" (default) | "on-failure" (exit code != 0) | "always"
    max_restarts = 5                # restarts before giving up (default 5)
    backoff = 1.0                   # seconds before the first restart, doubled each time
    backoff_max = 30.0              # ... up to this (default 30)
    after = ["mapper"]              # start once these modules are ready
    ready = "registered"            # when this module counts as ready (for `after`):
                                    #   "started"     -- its process is running (default)
                                    #   "registered"  -- a module of its process (same pid)
                                    #                    is registered at central
                                    #   "handles:MSG" -- some module handles message MSG
    ready_timeout = 60              # seconds to become ready, else it failed (default 60)
    stop_timeout = 5                # seconds between SIGTERM and SIGKILL (default 5)
    required = true                 # when it fails for good (restart "no" and a non-zero
                                    # exit, restarts exhausted, not ready in time), `tca up`
                                    # stops the system and exits 1 (default true); false:
                                    # it is reported failed and the rest keep running

Built-in variables: ``${run_dir}`` (absolute), ``${here}`` (the file's directory),
``${central}`` (central's address, in commands and env only), ``${name}``; ``$$`` is a
literal ``$``. An unknown ``${X}`` is an error.

Order: modules start when every module in their ``after`` is ready (a cycle or an unknown
name is an error); a module whose ``after`` names one that failed for good (or exited)
does not start and counts as failed. A module that exits with 0 under restart "no" or
"on-failure" has *exited* (not a failure). A restarted module does not restart the
modules that came after it. Each module writes stdout+stderr to
``<run_dir>/<module>.log`` (central to ``central.log``), appended run after run.
``<run_dir>/up.json`` records the supervising process (pid, file, central, modules' pids)
for `tca down`. Stopping: modules in reverse start order get SIGTERM (to their process
group), SIGKILL after their ``stop_timeout``; then central. (A `tca up` killed with
SIGKILL cannot stop anything: its processes are left running.)

``python -m PKG`` imports PKG from the module's ``cwd`` first: for tca's own packages
set ``cwd`` to the repository (the example files say ``cwd = ".."``).
"""
from __future__ import annotations

import atexit
import dataclasses
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import zenoh

from tca import settings
from tca.errors import TcaError
from tca.protocol import client_config, key_ctl, open_client

__all__ = ["ConfigError", "SystemError_", "CentralFailed", "ModuleFailed", "CentralSpec", "ModuleSpec",
           "SystemSpec", "load_system", "parse_system", "Supervisor", "STATE_FILE", "read_state", "pid_alive",
           "ping", "central_has", "registered_pids", "close_probes", "wait_for", "stop_process", "REPO"]

REPO = Path(__file__).resolve().parent.parent
STATE_FILE = "up.json"
RESTARTS = ("no", "on-failure", "always")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
_VAR = re.compile(r"\$(\$|\{([A-Za-z_][A-Za-z0-9_.-]*)\})")


# -- probes: is central there, who is registered, who handles a message ----------------------------
_probe_sessions: dict[str, zenoh.Session] = {}


def _probe(address: str, tls_ca: str | None = None) -> zenoh.Session:
    """A plain zenoh session to ``address`` (with $TCA_USER/$TCA_PASSWORD when set, for a
    central with an access policy; for a tls/ address, the CA ``tls_ca`` or $TCA_TLS_CA)."""
    s = _probe_sessions.get(address)
    if s is None:
        conf = client_config(address, settings.user(), settings.password(), tls_ca=tls_ca)
        s = _probe_sessions[address] = open_client(conf)
    return s


def ping(address: str, timeout: float = 0.5, tls_ca: str | None = None) -> dict[str, Any] | None:
    """Central's ping answer, or None if it does not answer."""
    try:
        for r in _probe(address, tls_ca).get(key_ctl("ping"), payload=b"{}", timeout=timeout):
            if r.ok is not None:
                doc: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
                return doc
    except Exception:
        _probe_sessions.pop(address, None)
    return None


def central_has(address: str, message: str, tls_ca: str | None = None) -> bool:
    """True once some module handles ``message``."""
    for r in _probe(address, tls_ca).get(key_ctl("describe"), payload=json.dumps({"name": message}).encode(),
                                         timeout=0.5):
        if r.ok is not None:
            return bool(json.loads(r.ok.payload.to_bytes()).get("handlers"))
    return False


def registered_pids(address: str) -> set[int]:
    """The process ids of the modules registered at central (empty if it does not answer)."""
    for r in _probe(address).get(key_ctl("modules"), payload=b"{}", timeout=1.0):
        if r.ok is not None:
            return {int(x.get("pid") or 0) for x in json.loads(r.ok.payload.to_bytes()).get("modules", [])}
    return set()


@atexit.register
def close_probes() -> None:
    """Close the probe sessions (also at exit)."""
    for s in _probe_sessions.values():
        try:
            s.close()
        except Exception:
            pass
    _probe_sessions.clear()


def wait_for(cond: Callable[[], bool], timeout: float, what: str, interval: float = 0.02) -> None:
    """Poll ``cond`` until true; TimeoutError naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if cond():
                return
        except Exception:
            pass
        if time.monotonic() >= deadline:
            raise TimeoutError(f"timed out after {timeout:.3g} s waiting for {what}")
        time.sleep(interval)


class ConfigError(TcaError):
    """The system file is wrong: the message names the file, the key and what is expected."""


class SystemError_(TcaError):
    """A system could not be run as its file says."""


class CentralFailed(SystemError_):
    """Central did not start (port busy, exited, did not answer) or cannot be reached."""


class ModuleFailed(SystemError_):
    """A required module failed for good."""


@dataclass
class CentralSpec:
    listen: str = DEFAULT_LISTEN
    db: str = "${run_dir}/central.db"
    config: str | None = None
    log_data: bool = False
    args: list[str] = field(default_factory=list)
    start_timeout: float = 30.0
    connect: str | None = None


@dataclass
class ModuleSpec:
    name: str
    command: list[str]
    env: dict[str, str] = field(default_factory=dict)
    cwd: str = "."
    restart: str = "no"
    max_restarts: int = 5
    backoff: float = 1.0
    backoff_max: float = 30.0
    after: list[str] = field(default_factory=list)
    ready: str = "started"
    ready_timeout: float = 60.0
    stop_timeout: float = 5.0
    required: bool = True


@dataclass
class SystemSpec:
    name: str
    path: Path
    run_dir: Path
    central: CentralSpec
    modules: dict[str, ModuleSpec]
    vars: dict[str, str] = field(default_factory=dict)

    def order(self) -> list[str]:
        """Module names in a start order that respects ``after`` (file order otherwise)."""
        done: list[str] = []
        left = list(self.modules)
        while left:
            for n in left:
                if all(a in done for a in self.modules[n].after):
                    done.append(n)
                    left.remove(n)
                    break
            else:  # checked by parse_system; kept for specs built in code
                raise ConfigError(f"{self.path}: modules {left} wait for each other ('after' has a cycle)")
        return done

    def without(self, *names: str) -> "SystemSpec":
        """A copy without these modules (and without them in the others' ``after``)."""
        mods = {n: dataclasses.replace(m, after=[a for a in m.after if a not in names])
                for n, m in self.modules.items() if n not in names}
        return dataclasses.replace(self, modules=mods)


# -- parsing -------------------------------------------------------------------------------------
class _Reader:
    """Typed reads of one TOML table, with errors that say where."""

    def __init__(self, path: Path, where: str, table: Any) -> None:
        self.path, self.where = path, where
        if not isinstance(table, dict):
            raise self.error(None, f"a table, got {_kind(table)}")
        self.table = table

    def error(self, key: str | None, expected: str) -> ConfigError:
        at = f"{self.where}.{key}" if key and self.where else (key or self.where or "top level")
        return ConfigError(f"{self.path}: [{at}]: expected {expected}" if not key else
                           f"{self.path}: {at}: expected {expected}")

    def known(self, keys: Iterable[str]) -> None:
        allowed = set(keys)
        for k in self.table:
            if k not in allowed:
                raise self.error(k, f"one of the known keys {sorted(allowed)} (unknown key {k!r})")

    def text(self, key: str, default: Any = None, *, choices: tuple[str, ...] = ()) -> Any:
        v = self.table.get(key, default)
        if v is default:
            return v
        if not isinstance(v, str) or not v:
            raise self.error(key, f"a non-empty string, got {_kind(v)}")
        if choices and v not in choices:
            raise self.error(key, f"one of {', '.join(repr(c) for c in choices)}, got {v!r}")
        return v

    def num(self, key: str, default: float, *, integer: bool = False, minimum: float = 0.0) -> Any:
        v = self.table.get(key, default)
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok or v < minimum:
            what = "an integer" if integer else "a number"
            raise self.error(key, f"{what} >= {minimum:g}, got {_kind(v)}")
        return int(v) if integer else float(v)

    def flag(self, key: str, default: bool) -> bool:
        v = self.table.get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"true or false, got {_kind(v)}")
        return v

    def strlist(self, key: str, default: list[str] | None = None, *, split: bool = False) -> list[str]:
        v = self.table.get(key, default if default is not None else [])
        if split and isinstance(v, str):
            try:
                v = shlex.split(v)
            except ValueError as e:
                raise self.error(key, f"a command line that splits into words ({e})") from None
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise self.error(key, f"a list of strings{' or a string' if split else ''}, got {_kind(v)}")
        return list(v)

    def strtable(self, key: str) -> dict[str, str]:
        v = self.table.get(key, {})
        if not isinstance(v, dict):
            raise self.error(key, f"a table of NAME = \"value\", got {_kind(v)}")
        out = {}
        for k, x in v.items():
            if isinstance(x, bool) or not isinstance(x, (str, int, float)):
                raise self.error(f"{key}.{k}", f"a string (or a number), got {_kind(x)}")
            out[k] = str(x)
        return out


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if isinstance(v, (int, float)):
        return f"a number ({v})"
    if isinstance(v, str):
        return f"a string ({v!r})" if v else "an empty string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def _subst(text: str, values: dict[str, str], where: Callable[[], ConfigError]) -> str:
    def one(m: re.Match[str]) -> str:
        if m.group(1) == "$":
            return "$"
        name = m.group(2)
        if name not in values:
            err = where()
            raise ConfigError(f"{err}: unknown variable ${{{name}}} (known: {', '.join(sorted(values))}; "
                              f"define it in [vars] or with --set {name}=VALUE)")
        return values[name]

    return _VAR.sub(one, text)


TOP_KEYS = ("name", "run_dir", "vars", "central", "modules")
CENTRAL_KEYS = ("listen", "db", "config", "log_data", "args", "start_timeout", "connect")
MODULE_KEYS = ("command", "env", "cwd", "restart", "max_restarts", "backoff", "backoff_max", "after", "ready",
               "ready_timeout", "stop_timeout", "required")


def load_system(path: str | os.PathLike, overrides: dict[str, str] | None = None,
                run_dir: str | os.PathLike | None = None) -> SystemSpec:
    """Read and check a system file; ``overrides`` set [vars] (``--set``), ``run_dir``
    replaces the file's. Raises :class:`ConfigError` (never anything else for a bad file)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file (give the path of a system file, e.g. rover/system.toml)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read it: {e}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return parse_system(doc, p, overrides, run_dir)


def parse_system(doc: dict[str, Any], path: Path, overrides: dict[str, str] | None = None,
                 run_dir: str | os.PathLike | None = None) -> SystemSpec:
    """Check a parsed system file (see the module docstring) and substitute its variables."""
    top = _Reader(path, "", doc)
    top.known(TOP_KEYS)
    here = path.resolve().parent
    name = top.text("name", path.stem)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise top.error("name", f"letters, digits, '.', '_' or '-' (it names the run directory), got {name!r}")
    rd = Path(run_dir) if run_dir is not None else None
    if rd is None:
        given = top.text("run_dir", None)
        rd = here / given if given else Path(".tca") / "up" / name
    rd = rd.resolve()
    values = {**top.strtable("vars"), **(overrides or {})}
    values.update({"run_dir": str(rd), "here": str(here), "name": name})

    central = _parse_central(_Reader(path, "central", doc.get("central", {})), values, here)
    mods_doc = doc.get("modules", {})
    mr = _Reader(path, "modules", mods_doc)
    modules: dict[str, ModuleSpec] = {}
    for mname, table in mods_doc.items():
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", mname):
            raise mr.error(mname, "a module name of letters, digits, '.', '_' or '-' (it names its log file)")
        modules[mname] = _parse_module(mname, _Reader(path, f"modules.{mname}", table), values, here)
    if not modules:
        raise ConfigError(f"{path}: [modules]: expected at least one [modules.NAME] table with a command")
    for m in modules.values():
        for a in m.after:
            if a not in modules:
                raise ConfigError(f"{path}: modules.{m.name}.after: expected names of modules in this file, "
                                  f"got {a!r} (modules: {', '.join(modules)})")
            if a == m.name:
                raise ConfigError(f"{path}: modules.{m.name}.after: a module cannot wait for itself")
    spec = SystemSpec(name, path, rd, central, modules, values)
    spec.order()
    return spec


def _parse_central(r: _Reader, values: dict[str, str], here: Path) -> CentralSpec:
    r.known(CENTRAL_KEYS)
    sub = lambda key, v: _subst(v, values, lambda: r.error(key, "a known variable"))  # noqa: E731
    c = CentralSpec()
    connect = r.text("connect", None)
    if connect is not None:
        for k in ("listen", "db", "config", "log_data", "args"):
            if k in r.table:
                raise r.error(k, f"nothing: with connect = {connect!r} central is not started here")
        c.connect = sub("connect", connect)
        c.start_timeout = r.num("start_timeout", c.start_timeout)
        return c
    c.listen = sub("listen", r.text("listen", DEFAULT_LISTEN))
    if "/" not in c.listen:
        raise r.error("listen", f"a zenoh endpoint like tcp/127.0.0.1:7447, got {c.listen!r}")
    c.db = str(here / sub("db", r.text("db", c.db)))
    cfg = r.text("config", None)
    c.config = str(here / sub("config", cfg)) if cfg else None
    c.log_data = r.flag("log_data", False)
    c.args = [sub("args", a) for a in r.strlist("args")]
    c.start_timeout = r.num("start_timeout", c.start_timeout)
    return c


def _parse_module(name: str, r: _Reader, values: dict[str, str], here: Path) -> ModuleSpec:
    r.known(MODULE_KEYS)
    if "command" not in r.table:
        raise r.error("command", "a command: an argv list like [\"python\", \"-m\", \"pkg\"] or a string")
    late = {**values, "central": "${central}"}  # central's address is known only at start
    sub = lambda key, v: _subst(v, late, lambda: r.error(key, "a known variable"))  # noqa: E731
    command = [sub("command", a) for a in r.strlist("command", split=True)]
    if not command:
        raise r.error("command", "a non-empty command")
    m = ModuleSpec(name, command)
    m.env = {k: sub(f"env.{k}", v) for k, v in r.strtable("env").items()}
    m.cwd = str((here / sub("cwd", r.text("cwd", "."))).resolve())
    m.restart = r.text("restart", "no", choices=RESTARTS)
    m.max_restarts = r.num("max_restarts", 5, integer=True)
    m.backoff = r.num("backoff", 1.0)
    m.backoff_max = r.num("backoff_max", max(30.0, m.backoff))
    m.after = r.strlist("after")
    ready = r.text("ready", "started")
    if ready not in ("started", "registered") and not (ready.startswith("handles:") and len(ready) > 8):
        raise r.error("ready", f"\"started\", \"registered\" or \"handles:MESSAGE\", got {ready!r}")
    m.ready = ready
    m.ready_timeout = r.num("ready_timeout", 60.0)
    m.stop_timeout = r.num("stop_timeout", 5.0)
    m.required = r.flag("required", True)
    return m


# -- the supervisor --------------------------------------------------------------------------------
def _base_env(address: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    env["TCA_CENTRAL"] = address
    return env


def _port_of(endpoint: str) -> tuple[str, int] | None:
    m = re.fullmatch(r"(?:tcp|tls)/(.+):(\d+)", endpoint)
    return (m.group(1).strip("[]"), int(m.group(2))) if m else None


def _port_free(host: str, port: int) -> bool:
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _free_port(host: str) -> int:
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is not alive
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def read_state(run_dir: Path) -> dict[str, Any] | None:
    """The state file of a `tca up` in ``run_dir``, or None."""
    try:
        return json.loads((run_dir / STATE_FILE).read_text())
    except (OSError, ValueError):
        return None


def _tail(path: Path, n: int = 1500) -> str:
    try:
        return path.read_text(errors="replace")[-n:].strip()
    except OSError:
        return ""


def _killpg(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_process(proc: subprocess.Popen, timeout: float) -> int | None:
    """SIGTERM to the process group, SIGKILL after ``timeout`` s; returns the exit code."""
    if proc.poll() is None:
        _killpg(proc, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            _killpg(proc, signal.SIGKILL)
            proc.wait(10)
    _killpg(proc, signal.SIGKILL)  # whatever the leader left in its group
    return proc.returncode


@dataclass
class _Mod:
    spec: ModuleSpec
    state: str = "waiting"  # waiting, starting, ready, backoff, exited, failed, stopped
    proc: subprocess.Popen | None = None
    restarts: int = 0
    since: float = 0.0
    retry_at: float = 0.0
    exit: int | None = None


Event = dict[str, Any]


class Supervisor:
    """Runs a :class:`SystemSpec`: central, then the modules in ``after`` order, restarts,
    logs in the run directory, the state file; :meth:`stop` ends it all.

    Drive it with :meth:`run` (until :meth:`request_stop` or a required module's failure),
    or step by step: :meth:`start_central`, :meth:`wait_ready` (or :meth:`step`), then
    :meth:`stop`. ``on_event(event)`` gets every state change: ``{"t", "module", "state",
    "pid", "exit", "restarts", "detail"}`` (module "central" for central's).
    """

    def __init__(self, spec: SystemSpec, on_event: Callable[[Event], None] | None = None,
                 state_file: bool = True) -> None:
        self.spec = spec
        self.on_event = on_event or (lambda e: None)
        self.state_file = state_file
        self.central: subprocess.Popen | None = None
        self.address = spec.central.connect or ""
        self.central_ready = False
        self.mods = {n: _Mod(spec.modules[n]) for n in spec.order()}
        self.fatal: str | None = None
        self._stop_requested = False
        self._logs: list[Any] = []

    # -- events and state ---------------------------------------------------------------------
    def _emit(self, module: str, state: str, *, pid: int | None = None, exit: int | None = None,
              detail: str = "") -> None:
        restarts = self.mods[module].restarts if module in self.mods else 0
        self.on_event({"t": round(time.time(), 3), "module": module, "state": state, "pid": pid, "exit": exit,
                       "restarts": restarts, "detail": detail})
        self._write_state()

    def _write_state(self) -> None:
        if not self.state_file:
            return
        doc = {"pid": os.getpid(), "name": self.spec.name, "file": str(self.spec.path.resolve()),
               "run_dir": str(self.spec.run_dir), "central": self.address,
               "central_pid": self.central.pid if self.central else None,
               "modules": {n: {"state": m.state, "pid": m.proc.pid if m.proc else None, "restarts": m.restarts}
                           for n, m in self.mods.items()},
               "stop_timeout": self.stop_budget()}
        tmp = self.spec.run_dir / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(self.spec.run_dir / STATE_FILE)

    def stop_budget(self) -> float:
        """Seconds a full stop may take at most (every module's stop_timeout, and central's)."""
        return sum(m.spec.stop_timeout for m in self.mods.values()) + 10.0

    def states(self) -> dict[str, str]:
        return {n: m.state for n, m in self.mods.items()}

    def processes(self) -> list[subprocess.Popen]:
        """The live processes: central's (when started here) first, then the modules'."""
        ps = [self.central] if self.central else []
        return ps + [m.proc for m in self.mods.values() if m.proc is not None]

    def log_path(self, module: str) -> Path:
        return self.spec.run_dir / f"{module}.log"

    def _open_log(self, name: str) -> Any:
        f = open(self.log_path(name), "ab")
        self._logs.append(f)
        return f

    # -- central --------------------------------------------------------------------------------
    def start_central(self, wait: bool = True) -> str:
        """Start central (or check the one named by ``connect``); returns its address. With
        ``wait``, until it answers a ping (:class:`CentralFailed` if it exits or does not)."""
        self.spec.run_dir.mkdir(parents=True, exist_ok=True)
        self._write_state()
        c = self.spec.central
        if c.connect:
            self.address = c.connect
            if wait:
                self._wait_central()
            return self.address
        listen = c.listen
        hp = _port_of(listen)
        if hp and hp[1] == 0:
            listen = f"{listen.split('/', 1)[0]}/{hp[0] if ':' not in hp[0] else '[' + hp[0] + ']'}:{_free_port(hp[0])}"
        elif hp and not _port_free(*hp):
            raise CentralFailed(f"central cannot listen on {listen}: the port is busy (another central? "
                                f"`tca down`, or set [central] listen in {self.spec.path} to another port, "
                                f"or port 0 for a free one)")
        self.address = listen
        Path(c.db).parent.mkdir(parents=True, exist_ok=True)
        argv = [sys.executable, "-m", "tca.tools.cli", "central", "--listen", listen, "--db", c.db]
        argv += (["--config", c.config] if c.config else []) + (["--log-data"] if c.log_data else []) + c.args
        self.central = subprocess.Popen(argv, env=_base_env(listen), stdout=self._open_log("central"),
                                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=str(REPO),
                                        start_new_session=True)
        self._emit("central", "starting", pid=self.central.pid, detail=listen)
        if wait:
            self._wait_central()
        return self.address

    def _ping(self) -> bool:
        return ping(self.address, timeout=0.5) is not None

    def _wait_central(self) -> None:
        deadline = time.monotonic() + self.spec.central.start_timeout
        while not self.check_central():
            if self._stop_requested:  # Ctrl-C while central starts: run() stops at once
                return
            if time.monotonic() > deadline:
                what = "did not answer" if self.central else "cannot be reached"
                raise CentralFailed(f"central at {self.address} {what} within "
                                    f"{self.spec.central.start_timeout:g} s" +
                                    (f"; its log ({self.log_path('central')}):\n{_tail(self.log_path('central'))}"
                                     if self.central else ""))
            time.sleep(0.05)

    def check_central(self) -> bool:
        """Whether central answers (once it has, that it is still running); raises
        :class:`CentralFailed` when central started here has exited."""
        if self.central is not None and self.central.poll() is not None:
            code = self.central.returncode
            tail = _tail(self.log_path("central"))
            raise CentralFailed(f"central exited with {code}" + (f"; its log ({self.log_path('central')}):\n{tail}"
                                                                  if tail else ""))
        if not self.central_ready and self._ping():
            self.central_ready = True
            self._emit("central", "ready", pid=self.central.pid if self.central else None, detail=self.address)
        return self.central_ready

    # -- modules --------------------------------------------------------------------------------
    def _launch(self, m: _Mod) -> None:
        s = m.spec
        argv = [a.replace("${central}", self.address) for a in s.command]
        if argv[0] == "python":
            argv[0] = sys.executable
        env = _base_env(self.address)
        env.update({k: v.replace("${central}", self.address) for k, v in s.env.items()})
        try:
            m.proc = subprocess.Popen(argv, env=env, cwd=s.cwd, stdout=self._open_log(s.name),
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as e:
            m.proc = None
            self._failed(m, f"cannot start {argv[0]!r}: {e.strerror or e}", exit=None)
            return
        m.since = time.monotonic()
        if s.ready == "started":
            m.state = "ready"
            self._emit(s.name, "ready", pid=m.proc.pid, detail="started")
        else:
            m.state = "starting"
            self._emit(s.name, "starting", pid=m.proc.pid, detail=f"waiting until {s.ready}")

    def _is_ready(self, m: _Mod) -> bool:
        if m.spec.ready.startswith("handles:"):
            return central_has(self.address, m.spec.ready[8:])
        return m.proc is not None and m.proc.pid in self._registered_pids()

    def _registered_pids(self) -> set[int]:
        return registered_pids(self.address)

    def _failed(self, m: _Mod, why: str, exit: int | None) -> None:
        s = m.spec
        if s.restart == "always" or (s.restart == "on-failure" and exit != 0):
            if m.restarts < s.max_restarts:
                delay = min(s.backoff * (2 ** m.restarts), s.backoff_max)
                m.state, m.retry_at = "backoff", time.monotonic() + delay
                self._emit(s.name, "backoff", exit=exit, detail=f"{why}; restart {m.restarts + 1} of "
                                                                 f"{s.max_restarts} in {delay:g} s")
                return
            why += f"; gave up after {m.restarts} restart(s)"
        if exit == 0 and s.restart != "always":
            m.state = "exited"
            self._emit(s.name, "exited", exit=0, detail=why)
            return
        m.state = "failed"
        self._emit(s.name, "failed", exit=exit, detail=why)
        if s.required and self.fatal is None:
            self.fatal = f"module {s.name} failed: {why} (log: {self.log_path(s.name)})"

    def _check_running(self, m: _Mod, now: float) -> None:
        assert m.proc is not None
        code = m.proc.poll()
        if code is not None:
            m.exit = code
            why = f"exited with {code}" if code >= 0 else f"killed by signal {-code}"
            self._failed(m, why, exit=code)
            return
        if m.state == "starting":
            try:
                ok = self._is_ready(m)
            except Exception:  # central busy: asked again next step
                ok = False
            if ok:
                m.state = "ready"
                self._emit(m.spec.name, "ready", pid=m.proc.pid, detail=m.spec.ready)
            elif now - m.since > m.spec.ready_timeout:
                stop_process(m.proc, m.spec.stop_timeout)
                self._failed(m, f"not {m.spec.ready} within {m.spec.ready_timeout:g} s", exit=m.proc.returncode)

    def step(self) -> None:
        """One pass: start what may start, check readiness, handle exits and restarts."""
        if not self.check_central():
            return
        now = time.monotonic()
        for m in self.mods.values():
            if self._stop_requested:
                return
            if m.state == "waiting":
                gone = [a for a in m.spec.after if self.mods[a].state in ("failed", "exited")]
                if gone:
                    m.state = "failed"
                    self._emit(m.spec.name, "failed", detail=f"not started: {', '.join(gone)} (in its after) "
                                                             f"{self.mods[gone[0]].state}")
                    if m.spec.required and self.fatal is None:
                        self.fatal = f"module {m.spec.name} cannot start: {gone[0]} {self.mods[gone[0]].state}"
                elif all(self.mods[a].state == "ready" for a in m.spec.after):
                    self._launch(m)
            elif m.state in ("starting", "ready"):
                self._check_running(m, now)
            elif m.state == "backoff" and now >= m.retry_at:
                m.restarts += 1
                self._launch(m)

    def all_ready(self) -> bool:
        return all(m.state == "ready" for m in self.mods.values())

    def wait_ready(self, timeout: float | None = None) -> None:
        """Step until every module is ready; :class:`ModuleFailed` when a required one
        fails for good (or a module it waits for does), :class:`TimeoutError` after ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.all_ready():
            self.step()
            if self.fatal:
                raise ModuleFailed(self.fatal)
            if any(m.state in ("failed", "exited") for m in self.mods.values()) and not self._can_get_ready():
                raise ModuleFailed("modules cannot get ready: " + ", ".join(
                    f"{n} {m.state}" for n, m in self.mods.items() if m.state in ("failed", "exited")))
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"modules not ready after {timeout:g} s: " + ", ".join(
                    f"{n} {m.state}" for n, m in self.mods.items() if m.state != "ready"))
            time.sleep(0.05)

    def _can_get_ready(self) -> bool:
        return all(m.state not in ("failed", "exited") for m in self.mods.values())

    # -- the whole run -------------------------------------------------------------------------
    def request_stop(self, *_: Any) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop_requested = True

    def run(self, interval: float = 0.1) -> int:
        """Start everything and supervise until :meth:`request_stop` (0) or a required
        module fails for good (1); then stop it all. :class:`CentralFailed` if central
        does not start or exits."""
        try:
            self.start_central()
            while not self._stop_requested and self.fatal is None:
                self.step()
                time.sleep(interval)
            return 1 if self.fatal else 0
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the modules (reverse start order), then central; remove the state file."""
        self._stop_requested = True
        for m in reversed(list(self.mods.values())):
            if m.proc is not None and m.state not in ("stopped",):
                was_running = m.proc.poll() is None
                code = stop_process(m.proc, m.spec.stop_timeout)
                if was_running:
                    m.state = "stopped"
                    self._emit(m.spec.name, "stopped", pid=m.proc.pid, exit=code)
        if self.central is not None:
            was_running = self.central.poll() is None
            code = stop_process(self.central, 10.0)
            if was_running:
                self._emit("central", "stopped", pid=self.central.pid, exit=code)
        for f in self._logs:
            f.close()
        self._logs.clear()
        if self.state_file:
            (self.spec.run_dir / STATE_FILE).unlink(missing_ok=True)
        close_probes()

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()
