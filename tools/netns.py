"""Network namespaces joined by veth pairs: more than one "host" on one machine, for tests.

    with netns.network(["handler", "asker"]) as net:
        c = net.run_in(net.central_ns, [sys.executable, "-m", "tca.tools.cli", "central",
                                        "--listen", f"tcp/0.0.0.0:{port}", "--db", db])
        h = net.run_in(net.ns("handler"), [...], env={"TCA_CENTRAL": net.central_endpoint("handler", port)})
        net.cut("handler"); ...; net.restore("handler")
    # every process in the namespaces is killed, every veth and namespace deleted

Topology: one *central* namespace and one namespace per host, each host joined to the
central namespace by its own veth pair, a /30 of 10.B.C.0/24 per pair (B in 200..254 and
C picked at random per run: link i has 10.B.C.(4i+1) at the central end, 10.B.C.(4i+2) at
the host end). Hosts reach only central; there are no routes beyond the links. Names are
unique per run: namespaces ``tca-<pid>-<rand>-c`` and ``tca-<pid>-<rand>-m<i>``, veths
``v<rand>c<i>`` / ``v<rand>m<i>``, created directly inside their namespaces
(``ip -n NS link add ... peer ... netns NS2``), so the host's own interfaces, routes and
addresses are never touched.

Cutting a link: ``cut(host)`` sets both veth ends down (``ip link set DEV down``), a
pulled cable: both kernels lose the carrier and the connected route, so local sends fail
with "network unreachable" while TCP connections stay open and retransmit. ``restore``
sets both ends up again and waits for the carrier; the kernel re-adds the connected
routes. (A silent drop with tc or iptables would be the other choice, but minimal kernels
such as this CI's ship without netem, tc classifiers, iptables or nft; the veth link
state works everywhere ``ip netns`` does.) ``cut(host, mode="silent")`` is a silent drop
that needs none of those: it points both ends' neighbour entries at a MAC address that
does not exist, so frames leave and the peer discards them, links and routes stay up,
nobody gets an error; TCP only sees lost segments.

Needs root (CAP_NET_ADMIN and CAP_SYS_ADMIN) and iproute2; :func:`available` says
whether both are there.
"""
from __future__ import annotations

import contextlib
import os
import random
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

__all__ = ["Link", "Network", "network", "available", "sweep_stale", "IpError"]

REPO = Path(__file__).resolve().parent.parent
_PREFIX = "tca"
_NAME_RE = re.compile(rf"^{_PREFIX}-(\d+)-([0-9a-f]+)-(c|m\d+)$")
_BOGUS_MAC = "02:00:00:00:00:01"  # a locally administered address no interface here has


class IpError(RuntimeError):
    """An ``ip`` command failed; the message has the command and its stderr."""


def _ip_binary() -> str | None:
    found = shutil.which("ip")
    if found:
        return found
    for p in ("/usr/sbin/ip", "/sbin/ip", "/usr/bin/ip", "/bin/ip"):
        if os.access(p, os.X_OK):
            return p
    return None


def _ip(*args: str, check: bool = True, timeout: float = 10.0) -> subprocess.CompletedProcess:
    ip = _ip_binary()
    if ip is None:
        raise IpError("`ip` (iproute2) not found")
    r = subprocess.run([ip, *args], capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise IpError(f"ip {' '.join(args)}: exit {r.returncode}: {r.stderr.strip() or r.stdout.strip()}")
    return r


_available: tuple[bool, str] | None = None


def available() -> tuple[bool, str]:
    """(True, "") when namespaces and veth pairs can be made here; else (False, why).
    Really tries: makes a probe namespace with a veth pair in it and deletes it."""
    global _available
    if _available is not None:
        return _available
    if os.geteuid() != 0:
        _available = (False, "network namespaces need root (CAP_NET_ADMIN, CAP_SYS_ADMIN); "
                             f"running as uid {os.geteuid()}")
        return _available
    if _ip_binary() is None:
        _available = (False, "`ip` (iproute2) is not installed; tools/setup.sh installs it")
        return _available
    probe = f"{_PREFIX}-{os.getpid()}-{random.getrandbits(24):06x}-c"
    try:
        _ip("netns", "add", probe)
        try:
            _ip("-n", probe, "link", "add", "name", "vprobe0", "type", "veth", "peer", "name", "vprobe1")
        finally:
            _ip("netns", "del", probe, check=False)
        _available = (True, "")
    except (IpError, OSError, subprocess.TimeoutExpired) as e:
        _available = (False, f"`ip netns` / veth do not work here: {e}")
    return _available


@dataclass
class Link:
    """The veth pair between the central namespace and one host's namespace."""

    host: str            # the host's label, as given to network()
    ns: str              # the host's namespace
    central_dev: str     # the veth end in the central namespace
    host_dev: str        # the veth end in the host's namespace
    central_addr: str    # address of the central end, no prefix length
    host_addr: str       # address of the host end
    prefixlen: int = 30
    cut_mode: str | None = None  # "down" / "silent" while cut, None while up


class Network:
    """Namespaces and veth pairs of one run; see the module docstring. Use :func:`network`
    (a context manager that always tears down) rather than this class directly."""

    def __init__(self, hosts: Sequence[str]) -> None:
        if not hosts:
            raise ValueError("network(): give at least one host")
        if len(set(hosts)) != len(hosts):
            raise ValueError(f"network(): host labels must be unique, got {list(hosts)}")
        if len(hosts) > 63:
            raise ValueError("network(): at most 63 hosts (one /24 of /30 links)")
        self.tag = f"{random.getrandbits(24):06x}"
        self.base = f"{_PREFIX}-{os.getpid()}-{self.tag}"
        self.central_ns = f"{self.base}-c"
        self.net = (random.randint(200, 254), random.randint(0, 255))
        self.links: dict[str, Link] = {}
        for i, h in enumerate(hosts, start=1):
            b, c = self.net
            self.links[h] = Link(h, f"{self.base}-m{i}", f"v{self.tag}c{i}", f"v{self.tag}m{i}",
                                 f"10.{b}.{c}.{4 * (i - 1) + 1}", f"10.{b}.{c}.{4 * (i - 1) + 2}")
        self.made: list[str] = []                 # namespaces made, in order
        self.procs: list[subprocess.Popen] = []   # processes started by run_in
        self._closed = False

    # -- building ------------------------------------------------------------------------
    def create(self) -> "Network":
        """Make the namespaces, the veth pairs, the addresses; bring everything up."""
        try:
            for ns in [self.central_ns] + [lk.ns for lk in self.links.values()]:
                _ip("netns", "add", ns)
                self.made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for lk in self.links.values():
                _ip("-n", self.central_ns, "link", "add", "name", lk.central_dev, "type", "veth",
                    "peer", "name", lk.host_dev, "netns", lk.ns)
                _ip("-n", self.central_ns, "addr", "add", f"{lk.central_addr}/{lk.prefixlen}",
                    "dev", lk.central_dev)
                _ip("-n", lk.ns, "addr", "add", f"{lk.host_addr}/{lk.prefixlen}", "dev", lk.host_dev)
                self._set(lk, "up")
            for lk in self.links.values():
                self._wait_carrier(lk)
        except BaseException:
            self.close()
            raise
        return self

    def ns(self, host: str) -> str:
        """The namespace of ``host``."""
        return self.links[host].ns

    def central_addr(self, host: str) -> str:
        """The central end's address on ``host``'s link: what ``host`` connects to."""
        return self.links[host].central_addr

    def central_endpoint(self, host: str, port: int) -> str:
        """The zenoh endpoint ``host`` uses to reach central: ``tcp/<central end>:<port>``."""
        return f"tcp/{self.central_addr(host)}:{port}"

    # -- cutting -------------------------------------------------------------------------
    def _set(self, lk: Link, state: str) -> None:
        _ip("-n", self.central_ns, "link", "set", "dev", lk.central_dev, state)
        _ip("-n", lk.ns, "link", "set", "dev", lk.host_dev, state)

    def _carrier(self, lk: Link) -> bool:
        for ns, dev in ((self.central_ns, lk.central_dev), (lk.ns, lk.host_dev)):
            out = _ip("-n", ns, "-o", "link", "show", "dev", dev).stdout
            flags = out.split("<", 1)[1].split(">", 1)[0].split(",") if "<" in out else []
            if "UP" not in flags or "LOWER_UP" not in flags:
                return False
        return True

    def _wait_carrier(self, lk: Link, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while not self._carrier(lk):
            if time.monotonic() >= deadline:
                raise IpError(f"link of {lk.host!r} ({lk.central_dev} <-> {lk.host_dev}) has no carrier "
                              f"after {timeout:g} s")
            time.sleep(0.02)

    def _mac(self, ns: str, dev: str) -> str:
        out = _ip("-n", ns, "-o", "link", "show", "dev", dev).stdout
        m = re.search(r"link/ether ([0-9a-f:]{17})", out)
        if not m:
            raise IpError(f"no MAC address on {dev} in {ns}: {out.strip()}")
        return m.group(1)

    def cut(self, host: str, mode: str = "down") -> None:
        """Cut ``host``'s link. ``down``: both veth ends down (carrier lost on both sides);
        ``silent``: frames still leave but go to a MAC nobody has, so both sides' packets
        vanish without any local error."""
        lk = self.links[host]
        if lk.cut_mode is not None:
            raise RuntimeError(f"the link of {host!r} is already cut ({lk.cut_mode})")
        if mode == "down":
            self._set(lk, "down")
        elif mode == "silent":
            for ns, dev, peer in ((self.central_ns, lk.central_dev, lk.host_addr),
                                  (lk.ns, lk.host_dev, lk.central_addr)):
                _ip("-n", ns, "neigh", "replace", peer, "lladdr", _BOGUS_MAC, "dev", dev, "nud", "permanent")
        else:
            raise ValueError(f"cut mode {mode!r}: use 'down' or 'silent'")
        lk.cut_mode = mode

    def restore(self, host: str) -> None:
        """Undo :meth:`cut`; returns once both ends have a carrier (and, for ``silent``,
        the neighbour entries are back on the peers' real addresses)."""
        lk = self.links[host]
        if lk.cut_mode == "down":
            self._set(lk, "up")
        elif lk.cut_mode == "silent":
            for ns, dev, peer, (pns, pdev) in (
                    (self.central_ns, lk.central_dev, lk.host_addr, (lk.ns, lk.host_dev)),
                    (lk.ns, lk.host_dev, lk.central_addr, (self.central_ns, lk.central_dev))):
                _ip("-n", ns, "neigh", "replace", peer, "lladdr", self._mac(pns, pdev), "dev", dev,
                    "nud", "reachable")
        lk.cut_mode = None
        self._wait_carrier(lk)

    @contextlib.contextmanager
    def cut_for(self, host: str, mode: str = "down") -> Iterator[None]:
        """``with net.cut_for("h"):`` the link is cut inside the block, restored after it."""
        self.cut(host, mode)
        try:
            yield
        finally:
            self.restore(host)

    # -- processes -----------------------------------------------------------------------
    def run_in(self, ns: str, argv: Sequence[str], *, env: dict[str, str] | None = None,
               log: str | os.PathLike | None = None, **popen: Any) -> subprocess.Popen:
        """Start ``argv`` inside namespace ``ns`` (``ip netns exec``) in a new session,
        so :meth:`close` (or :func:`tools.procs.stop`) can kill it as a group.
        The environment is ours plus the repository on PYTHONPATH plus ``env``; output
        goes to ``log`` (appended) unless ``stdout``/``stderr`` are given."""
        if ns not in self.made:
            raise ValueError(f"{ns!r} is not a namespace of this network")
        e = dict(os.environ)
        e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
        e.setdefault("PYTHONUNBUFFERED", "1")
        e.update(env or {})
        out = open(log, "ab") if log else None
        try:
            popen.setdefault("stdout", out if out is not None else subprocess.DEVNULL)
            popen.setdefault("stderr", subprocess.STDOUT if out is not None else subprocess.DEVNULL)
            popen.setdefault("cwd", str(REPO))
            p = subprocess.Popen([_ip_binary() or "ip", "netns", "exec", ns, *argv], env=e,
                                 start_new_session=True, **popen)
        finally:
            if out is not None:
                out.close()  # the child has its own copy
        self.procs.append(p)
        return p

    def pids(self, ns: str) -> list[int]:
        """Every process inside namespace ``ns``."""
        r = _ip("netns", "pids", ns, check=False)
        return [int(x) for x in r.stdout.split() if x.isdigit()]

    # -- teardown ------------------------------------------------------------------------
    def _kill_all(self, timeout: float = 3.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(2.0)
        # anything else still inside our namespaces (children that left the group)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            left = [pid for ns in self.made for pid in self.pids(ns)]
            for pid in left:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, sig)
            deadline = time.monotonic() + timeout
            while left and time.monotonic() < deadline:
                left = [pid for ns in self.made for pid in self.pids(ns)]
                time.sleep(0.05)
            if not left:
                break

    def close(self) -> None:
        """Kill every process in the namespaces, delete the veths and the namespaces.
        Safe to call twice; raises IpError only if a namespace could not be deleted."""
        if self._closed:
            return
        self._closed = True
        try:
            self._kill_all()
        finally:
            for lk in self.links.values():
                if self.central_ns in self.made:
                    _ip("-n", self.central_ns, "link", "del", "dev", lk.central_dev, check=False)
            failed = []
            for ns in reversed(self.made):
                r = _ip("netns", "del", ns, check=False)
                if r.returncode != 0 and ns in _list_netns():
                    failed.append(f"{ns}: {r.stderr.strip()}")
            self.made = [ns for ns in self.made if ns in _list_netns()]
            if failed:
                raise IpError("could not delete namespaces: " + "; ".join(failed))

    def describe(self) -> str:
        """One line per link, for logs and failure messages."""
        lines = [f"central namespace {self.central_ns}"]
        for lk in self.links.values():
            lines.append(f"  {lk.host}: {lk.ns}  {lk.central_dev} {lk.central_addr}/{lk.prefixlen} <-> "
                         f"{lk.host_dev} {lk.host_addr}/{lk.prefixlen}"
                         + (f"  (cut: {lk.cut_mode})" if lk.cut_mode else ""))
        return "\n".join(lines)


def _list_netns() -> list[str]:
    r = _ip("netns", "list", check=False)
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]


def sweep_stale(min_age: float = 600.0) -> list[str]:
    """Delete namespaces left by runs that were killed before their teardown: only names
    of this module's pattern (``tca-<pid>-<hex>-c|m<i>``) whose pid is gone and that are
    older than ``min_age`` seconds. Returns the names deleted."""
    gone = []
    for ns in _list_netns():
        m = _NAME_RE.match(ns)
        if not m or int(m.group(1)) == os.getpid():
            continue
        pid = int(m.group(1))
        try:
            os.kill(pid, 0)
            continue  # that run is alive
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        try:
            age = time.time() - os.stat(f"/run/netns/{ns}").st_mtime
        except OSError:
            age = min_age
        if age < min_age:
            continue
        r = _ip("netns", "pids", ns, check=False)
        for pid_s in r.stdout.split():
            with contextlib.suppress(ProcessLookupError, PermissionError, ValueError):
                os.kill(int(pid_s), signal.SIGKILL)
        if _ip("netns", "del", ns, check=False).returncode == 0:
            gone.append(ns)
    return gone


@contextlib.contextmanager
def network(hosts: Sequence[str]) -> Iterator[Network]:
    """Make a :class:`Network` of a central namespace and one namespace per host; always
    torn down on exit (processes killed, veths and namespaces deleted), failure or not."""
    net = Network(hosts)
    net.create()
    try:
        yield net
    finally:
        net.close()


if __name__ == "__main__":  # python -m tca.tools.netns sweep: remove namespaces of killed runs
    import sys

    if sys.argv[1:2] == ["sweep"]:
        for name in sweep_stale(min_age=float(sys.argv[2]) if len(sys.argv) > 2 else 0.0):
            print(f"deleted {name}")
    else:
        print(__doc__)
        print("usage: python -m tca.tools.netns sweep [MIN_AGE_S]")
