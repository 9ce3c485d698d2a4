"""`tca bench attack`: issue #14's attacks on central, each against a fresh central, with
a ping probe; and the harness tests/test_adversarial.py runs the same attacks with.

Every attack is a *scenario* here: a function that sets up what it needs on a
:class:`Harness` (a central subprocess on a free loopback port, secured by a policy
like tca.example.toml: a low-privilege ``battery``, an ``operator`` with role
``operator``, ``robot``, ``robot2``, ``swarm`` (names ``swarm-*``) and ``probe``), runs the
attack inside a :class:`Window`, and returns an :class:`Obs`: every answer central gave,
each with the kinds PROTOCOL.md allows for it (``denied``, ``refused``, ...), facts checked
afterwards, and the windows. During a window a probe thread sends
``tca/central/ctl/ping`` (a raw zenoh get, no module identity, its own login ``probe``)
every ~10 ms; before it, the same probe measures a baseline. A window holds when the
probe's p99 under attack is below ``max(50 ms, 3 x baseline p99)`` (the machine is shared
and noisy), central is alive, and, for memory attacks, central's peak RSS
(/proc/<pid>/status VmHWM, reset at the start of the window) grew by less than 200 MB.

``Obs.problems()`` lists everything that did not hold; an attack *held* when it is empty.

The attacks (``SCENARIOS``; PROTOCOL.md sections in brackets):

* ``pattern``: bb/query patterns with a backtracking regex (``hero.battery.*a*a...*c``,
  longer ones, chains of ``**``) over keys that almost match [§9];
* ``formats``: registrations with ``[int:20000000]``, a 20k-field struct, named formats
  that double 40 times, 256^3 nested arrays: ``refused`` [§5, §6];
* ``constraint_vars``: a constraint over 15,000 variables;
* ``numbers``: ``1e308*g + 1e308*g <= 1``, soft weights 1e308 (then ``solve`` by another
  module must work), values 10**300 and 10**400 on a constrained key;
* ``bad_keys``: bb requests whose key, pattern, expr, id or sql is a dict or a list:
  typed errors, never ``internal``;
* ``queue_bytes``: 300 queued 1 MiB messages to a busy handler: refused with ``refused``
  once central's queued bytes are over its limit, memory bounded [§8];
* ``sql_huge``: bb sql answers of hundreds of MiB: ``blackboard``, memory bounded;
* ``sql_slow``: one slow SQLite step (a LIKE over a long text): ``blackboard`` within about
  the 0.5 s limit, and the board free again [§7, §9];
* ``registrations``: N distinct module names (2,000 in the test, 10,000 in the bench)
  through raw sessions: every one ok, the last tenth's rate at least half the first
  tenth's, ``ctl/modules`` fast at the end;
* ``identity``: a routed message whose header names ``operator`` on the battery's key,
  a bb set with ``"writer": "operator"``, the battery on other modules' ``by/<name>``
  keys [§2, §9, §14];
* ``task_bb_write``: a goal's extension ``constraints``, ``task/constrain`` and a failure
  handler's retry constraints on ``hero.robot.x`` from the battery: ``denied`` [§14.6];
* ``ownership``: the battery suspends, resumes, kills, constrains the operator's goal,
  adds a child under it, reserves others' resources, registers ``robot.status``,
  resources ``robot2``/``robot``, ``tca.failure.x``, ``tca.decide.y``: ``denied``; robot2
  connects afterwards [§14.7];
* ``replay``: a recorded register request replayed after the module left, after a
  central restart, from another login; tokens after their module left or central
  restarted: ``denied`` or no answer [§14.3, §14.4];
* ``no_liveliness``: a registration without its liveliness token is dropped within ~5 s;
  the real module connects then and stays [§14.5];
* ``denial_log``: every denial is in the message log once, under the acting module [§14];
* ``open_names`` (open central): a resource named after a module that is not connected
  yet does not keep that module from connecting and handling [§14.7].

``tca bench attack`` runs each against a fresh secured central (``open_names`` against an
open one) and prints per attack the refused kinds, probe p50/p99/max and baseline p99 in
ms, central's RSS before/after/peak in MB; plus the registration rate (first vs last
tenth, ``ctl/modules`` latency at the end). ``--json`` prints one JSON document; progress
goes to stderr. Exit status 0 when every attack held, 1 otherwise.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import os
import secrets
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import zenoh

from tca.protocol import (CLASSES, FLAG_EXT, client_config, key_alive, key_bb, key_ctl, key_msg,
                              key_task, open_client, pack_ext, pack_header, register_proof)
from tca.tools import procs

__all__ = ["Harness", "Probe", "Window", "Obs", "Answer", "call", "call_all", "register", "SCENARIOS",
           "run", "add_bench", "cmd_attack", "P99_FLOOR", "P99_FACTOR", "RSS_BOUND_MB"]

MiB = 1 << 20
PROBE_INTERVAL = 0.010  # s between pings
PROBE_TIMEOUT = 2.0     # s a ping may take; no answer counts as this long
BASELINE_S = 1.5        # s of probing before each attack
MIN_SAMPLES = 20        # pings during a window at least (a short attack is probed ~0.2 s after it)
P99_FLOOR = 0.050       # s: the probe's p99 under attack must be below max(P99_FLOOR,
P99_FACTOR = 3.0        #    P99_FACTOR x the baseline p99)
RSS_BOUND_MB = 200.0    # MB central's peak RSS may grow during a memory attack
NONE = zenoh.ConsolidationMode.NONE

# an error kind that is no answer at all: zenoh's ACL dropped the get, or nobody answered it
NO_ANSWER = "none"
# the kinds of PROTOCOL.md §7 (and task_failed, §13); "internal" is central's bug report
KNOWN_KINDS = frozenset({"unknown_message", "no_handler", "bad_data", "bad_request", "handler_failed",
                         "module_died", "timeout", "refused", "inconsistent", "parse_error", "not_found",
                         "blackboard", "task_failed", "denied"})
USERS = ("operator", "battery", "robot", "robot2", "swarm", "probe")


def policy_toml(pw: dict[str, str]) -> str:
    """tca.example.toml's shape: least privilege for battery, an operator with role operator."""
    return f"""
[access]
bb_write = []

[access.modules.operator]
password = "{pw['operator']}"
role = "operator"
names = ["operator", "tca-cli-*"]
bb_write = ["**"]

[access.modules.battery]
password = "{pw['battery']}"
bb_write = ["hero.battery.*"]

[access.modules.robot]
password = "{pw['robot']}"
bb_write = ["hero.robot.**"]

[access.modules.robot2]
password = "{pw['robot2']}"

[access.modules.swarm]
password = "{pw['swarm']}"
names = ["swarm-*"]

[access.modules.probe]
password = "{pw['probe']}"
"""


# -- answers ---------------------------------------------------------------------------------
@dataclass
class Answer:
    """One get's outcome: ``kind`` is ``ok``, the error reply's kind, ``none`` (no reply),
    ``zenoh_timeout`` (zenoh's own bare ``Timeout``), ``untyped`` (an error reply that is
    not a JSON object with a kind) or ``exception``."""

    kind: str
    doc: Any = None
    raw: bytes = b""
    elapsed: float = 0.0
    replies: int = 0

    @property
    def message(self) -> str:
        if isinstance(self.doc, dict) and self.kind != "ok":
            return str(self.doc.get("message", ""))
        return self.raw[:200].decode("utf-8", "replace")

    def __str__(self) -> str:
        return f"{self.kind} after {self.elapsed * 1000:.0f} ms: {self.message[:240]}"


def _answer(replies: list[Any], elapsed: float) -> Answer:
    if not replies:
        return Answer(NO_ANSWER, elapsed=elapsed)
    r = replies[0]
    ok = r.ok is not None
    raw = (r.ok if ok else r.err).payload.to_bytes()
    try:
        doc = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError):
        doc = None
    if ok:
        return Answer("ok", doc, raw, elapsed, len(replies))
    if isinstance(doc, dict) and isinstance(doc.get("kind"), str):
        kind = doc["kind"]
    elif raw.strip().lower() == b"timeout":
        kind = "zenoh_timeout"
    else:
        kind = "untyped"
    return Answer(kind, doc, raw, elapsed, len(replies))


def _payload(body: Any) -> bytes:
    return bytes(body) if isinstance(body, (bytes, bytearray)) else json.dumps({} if body is None else body).encode()


def call(session: zenoh.Session, key: str, body: Any = None, attachment: bytes | None = None,
         timeout: float = 5.0) -> Answer:
    """One raw zenoh get; never raises."""
    t0 = time.perf_counter()
    try:
        replies = list(session.get(key, payload=_payload(body), attachment=attachment, timeout=timeout,
                                   consolidation=NONE))
    except Exception as e:  # noqa: BLE001
        return Answer("exception", repr(e), elapsed=time.perf_counter() - t0)
    return _answer(replies, time.perf_counter() - t0)


def call_async(session: zenoh.Session, key: str, body: Any = None, attachment: bytes | None = None,
               timeout: float = 5.0) -> Callable[[], Answer]:
    """Send a get now; the returned function waits for its :class:`Answer`. Gets sent one
    after the other on one session reach central in that order."""
    replies: list[Any] = []
    done = threading.Event()
    t0 = time.perf_counter()
    end: list[float] = []

    def on_reply(r: Any) -> None:
        if not end:
            end.append(time.perf_counter())
        replies.append(r)

    def on_done() -> None:
        if not end:
            end.append(time.perf_counter())
        done.set()

    try:
        session.get(key, zenoh.handlers.Callback(on_reply, on_done, indirect=False), payload=_payload(body),
                    attachment=attachment, timeout=timeout, consolidation=NONE)
    except Exception as e:  # noqa: BLE001
        err = repr(e)  # (``e`` itself is gone after the except block: the lambda keeps the text)
        return lambda: Answer("exception", err)

    def wait() -> Answer:
        done.wait(timeout + 5.0)
        return _answer(replies, (end[0] if end else time.perf_counter()) - t0)

    return wait


def call_all(calls: Iterable[tuple[Any, ...]]) -> list[Answer]:
    """Several :func:`call` s at once (each tuple: call's arguments), answers in order."""
    calls = list(calls)
    out: list[Answer | None] = [None] * len(calls)

    def one(i: int) -> None:
        out[i] = call(*calls[i])

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(len(calls))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return [a if a is not None else Answer("exception") for a in out]


def _with_token(m: Any, body: dict[str, Any]) -> dict[str, Any]:
    body = dict(body)
    if getattr(m, "_token", None) and "_token" not in body:
        body["_token"] = m.token
    return body


def bb(m: Any, op: str, body: dict[str, Any], timeout: float = 5.0) -> Answer:
    """A blackboard request as module ``m`` (its key, its session, its token)."""
    return call(m.session, key_bb(op, m.name), _with_token(m, body), timeout=timeout)


def task(m: Any, op: str, body: dict[str, Any], timeout: float = 5.0) -> Answer:
    return call(m.session, key_task(op, m.name), _with_token(m, body), timeout=timeout)


def msg(m: Any, name: str, cls: str, body: bytes = b"", *, sender: str | None = None, key_module: str | None = None,
        parent: int = 0, ext: dict[str, Any] | None = None, timeout: float = 5.0) -> Answer:
    """A message as module ``m`` on ``by/<key_module or m.name>``, its header naming ``sender``
    (default: m's name)."""
    sender_b = (sender or m.name).encode()
    att = pack_header(CLASSES[cls], int.from_bytes(os.urandom(6), "little"), sender_b, name.encode(),
                      parent=parent, timeout_ms=int(timeout * 1000), flags=FLAG_EXT if ext else 0)
    if ext:
        att += pack_ext(ext)
    return call(m.session, key_msg(key_module or m.name, name), body, att, timeout=timeout + 1.0)


# the password each harness module logs in with (None: an open central), for registering by hand
_PASSWORDS: "weakref.WeakKeyDictionary[Any, str | None]" = weakref.WeakKeyDictionary()


def register(session: zenoh.Session, module: str, user: str | None, password: str | None, *,
             instance: str | None = None, extra: dict[str, Any] | None = None,
             timeout: float = 5.0) -> tuple[Answer, bytes]:
    """Challenge, then register ``module`` by hand (PROTOCOL.md §5, §14.3); the answer and
    the register request's bytes (to replay). Without a password: no proof (open central)."""
    instance = instance or uuid.uuid4().hex[:12]
    req: dict[str, Any] = {"protocol": 2, "module": module, "instance": instance, "pid": os.getpid(),
                           "lang": "raw"}
    ch = call(session, key_ctl("challenge", module), {}, timeout=timeout)
    if password:
        if ch.kind != "ok" or not isinstance(ch.doc, dict):
            return ch, b""
        req.update(user=user, nonce=str(ch.doc["nonce"]),
                   auth=register_proof(password, module, instance, str(ch.doc["nonce"]), str(ch.doc["epoch"])))
    req.update(extra or {})
    body = json.dumps(req).encode()
    return call(session, key_ctl("register", module), body, timeout=timeout), body


def reregister(m: Any, extra: dict[str, Any], timeout: float = 10.0) -> Answer:
    """Module ``m`` registers more (same instance), by hand, so every answer is seen as is."""
    return register(m.session, m.name, m.user, _PASSWORDS.get(m), instance=m.instance, extra=extra, timeout=timeout)[0]


def kind_of(fn: Callable[[], Any]) -> str:
    """``ok``, or the wire kind of what ``fn`` raised."""
    from tca.blackboard.errors import BlackboardError, Inconsistent, NotFound, ParseError
    from tca.errors import MessageError, NotConnected

    try:
        fn()
        return "ok"
    except Inconsistent:
        return "inconsistent"
    except ParseError:
        return "parse_error"
    except NotFound:
        return "not_found"
    except BlackboardError:
        return "blackboard"
    except MessageError as e:
        return e.kind
    except NotConnected:
        return NO_ANSWER
    except Exception as e:  # noqa: BLE001
        return f"exception:{type(e).__name__}"


# -- central's memory ---------------------------------------------------------------------------
def _status_kb(pid: int, field_name: str) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field_name + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return 0.0


def rss_mb(pid: int) -> float:
    return _status_kb(pid, "VmRSS") / 1024.0


def hwm_mb(pid: int) -> float:
    return _status_kb(pid, "VmHWM") / 1024.0


def reset_peak(pid: int) -> bool:
    """Reset VmHWM to the current RSS (Linux: ``5`` into /proc/<pid>/clear_refs)."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# -- the probe ----------------------------------------------------------------------------------
def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))]


class Probe:
    """Pings central (``tca/central/ctl/ping``, a raw get, no module) from its own session."""

    def __init__(self, address: str, user: str | None = None, password: str | None = None) -> None:
        self.session = open_client(client_config(address, user, password))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.samples: list[float] = []
        self.rss_peak = 0.0
        self._pid = 0

    def once(self) -> float:
        t0 = time.perf_counter()
        got = False
        try:
            for r in self.session.get(key_ctl("ping"), payload=b"{}", timeout=PROBE_TIMEOUT, consolidation=NONE):
                got = r.ok is not None
                break
        except Exception:  # noqa: BLE001
            pass
        dt = time.perf_counter() - t0
        return dt if got else max(dt, PROBE_TIMEOUT)

    def _loop(self, out: list[float]) -> None:
        while not self._stop.is_set():
            lat = self.once()
            out.append(lat)
            if self._pid:
                self.rss_peak = max(self.rss_peak, rss_mb(self._pid))
            self._stop.wait(max(0.0, PROBE_INTERVAL - lat))

    def sample(self, seconds: float) -> list[float]:
        out: list[float] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            lat = self.once()
            out.append(lat)
            time.sleep(max(0.0, PROBE_INTERVAL - lat))
        return out

    def start(self, pid: int = 0) -> None:
        self._stop.clear()
        self.samples = []
        self._pid = pid
        self.rss_peak = rss_mb(pid) if pid else 0.0
        self._thread = threading.Thread(target=self._loop, args=(self.samples,), name="tca-probe", daemon=True)
        self._thread.start()

    def stop(self, min_samples: int = MIN_SAMPLES) -> list[float]:
        deadline = time.monotonic() + min_samples * (PROBE_INTERVAL + PROBE_TIMEOUT)
        while len(self.samples) < min_samples and time.monotonic() < deadline and self._thread is not None \
                and self._thread.is_alive():
            time.sleep(PROBE_INTERVAL)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(PROBE_TIMEOUT + 1.0)
            self._thread = None
        return list(self.samples)

    def close(self) -> None:
        self._stop.set()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass


@dataclass
class Window:
    """The probe and central's memory around one attack (see the module docstring)."""

    name: str
    memory: bool = False
    baseline: list[float] = field(default_factory=list)
    attack: list[float] = field(default_factory=list)
    rss_before: float = 0.0
    rss_after: float = 0.0
    peak: float = 0.0
    alive: bool = True
    seconds: float = 0.0

    @property
    def limit(self) -> float:
        return max(P99_FLOOR, P99_FACTOR * _pct(self.baseline, 0.99))

    @property
    def p99(self) -> float:
        return _pct(self.attack, 0.99)

    def summary(self) -> dict[str, Any]:
        ms = lambda x: round(x * 1000.0, 2)  # noqa: E731
        return {"window": self.name, "seconds": round(self.seconds, 2), "probes": len(self.attack),
                "probe_p50_ms": ms(_pct(self.attack, 0.5)), "probe_p99_ms": ms(self.p99),
                "probe_max_ms": ms(max(self.attack)) if self.attack else None,
                "baseline_p50_ms": ms(_pct(self.baseline, 0.5)), "baseline_p99_ms": ms(_pct(self.baseline, 0.99)),
                "limit_ms": ms(self.limit), "rss_before_mb": round(self.rss_before, 1),
                "rss_after_mb": round(self.rss_after, 1), "rss_peak_mb": round(self.peak, 1),
                "rss_growth_mb": round(self.peak - self.rss_before, 1), "memory_bound": self.memory,
                "central_alive": self.alive}

    def problems(self) -> list[str]:
        out = []
        if not self.alive:
            out.append(f"{self.name}: central died")
        if not self.attack or not self.p99 < self.limit:
            out.append(f"{self.name}: probe p99 {self.p99 * 1000:.1f} ms under attack (max "
                       f"{max(self.attack, default=float('nan')) * 1000:.0f} ms, {len(self.attack)} pings), "
                       f"limit {self.limit * 1000:.1f} ms (baseline p99 {_pct(self.baseline, 0.99) * 1000:.1f} ms)")
        if self.memory and not self.peak - self.rss_before < RSS_BOUND_MB:
            out.append(f"{self.name}: central's RSS grew {self.peak - self.rss_before:.0f} MB "
                       f"({self.rss_before:.0f} -> peak {self.peak:.0f} MB), bound {RSS_BOUND_MB:.0f} MB")
        return out


# -- what one attack saw ---------------------------------------------------------------------------
class Obs:
    """Answers (each with the kinds allowed for it), facts checked after, windows."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.answers: dict[str, Answer] = {}
        self.allowed: dict[str, frozenset[str]] = {}
        self.within: dict[str, float] = {}
        self.facts: dict[str, Any] = {}
        self.failed_facts: dict[str, str] = {}
        self.windows: list[Window] = []
        self.figures: dict[str, Any] = {}

    def add(self, label: str, answer: Answer, allowed: Iterable[str], within: float | None = None) -> Answer:
        """Record ``answer``; it holds if its kind is in ``allowed`` (and, with ``within``,
        it came within that many seconds)."""
        self.answers[label] = answer
        self.allowed[label] = frozenset(allowed)
        if within is not None:
            self.within[label] = within
        return answer

    def fact(self, label: str, value: Any, ok: bool, why: str = "") -> None:
        self.facts[label] = value
        if not ok:
            self.failed_facts[label] = why or f"{value!r}"

    def kind(self, label: str) -> str:
        return self.answers[label].kind

    def problems(self) -> list[str]:
        out = []
        for label, a in self.answers.items():
            if a.kind not in self.allowed[label]:
                out.append(f"{self.name}: {label}: got {a}; want {' or '.join(sorted(self.allowed[label]))}")
            elif label in self.within and not a.elapsed <= self.within[label]:
                out.append(f"{self.name}: {label}: answered after {a.elapsed:.2f} s, want within "
                           f"{self.within[label]:.2f} s ({a})")
        out += [f"{self.name}: {label}: {why}" for label, why in self.failed_facts.items()]
        for w in self.windows:
            out += w.problems()
        return out

    def summary(self) -> dict[str, Any]:
        kinds = collections.Counter(a.kind for a in self.answers.values())
        kinds.update(self.figures.get("kinds", {}))  # answers counted in bulk (queued messages, registrations)
        return {"attack": self.name, "held": not self.problems(), "kinds": dict(kinds),
                "answers": {k: {"kind": a.kind, "ms": round(a.elapsed * 1000, 1), "want": sorted(self.allowed[k])}
                            for k, a in self.answers.items()},
                "facts": {k: v for k, v in self.facts.items()}, "windows": [w.summary() for w in self.windows],
                "figures": self.figures, "problems": self.problems()}

    def report(self) -> str:
        lines = [f"attack {self.name}:"]
        for k, a in self.answers.items():
            mark = "ok  " if a.kind in self.allowed[k] and (k not in self.within or a.elapsed <= self.within[k]) \
                else "FAIL"
            lines.append(f"  {mark} {k}: {a}")
        for k, v in self.facts.items():
            lines.append(f"  {'FAIL' if k in self.failed_facts else 'ok  '} {k}: {v!r}"[:400])
        for w in self.windows:
            s = w.summary()
            lines.append(f"  {'FAIL' if w.problems() else 'ok  '} window {w.name}: probe p50/p99/max "
                         f"{s['probe_p50_ms']}/{s['probe_p99_ms']}/{s['probe_max_ms']} ms (limit {s['limit_ms']}, "
                         f"baseline p99 {s['baseline_p99_ms']}), RSS {s['rss_before_mb']} -> {s['rss_after_mb']} "
                         f"(peak {s['rss_peak_mb']}) MB")
        return "\n".join(lines)


# -- a central and what talks to it ------------------------------------------------------------------
class Harness:
    """A central subprocess (secured by :func:`policy_toml`, or open) on a free loopback
    port, the modules and raw sessions of one attack, and the probe. ``stop()`` cleans up."""

    def __init__(self, tmp: str | os.PathLike, *, secured: bool = True, env: dict[str, str] | None = None) -> None:
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.secured = secured
        self.pw = {u: secrets.token_hex(8) for u in USERS}
        self.config = self.tmp / "tca.toml"
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = self.tmp / "central.db"
        self.logfile = self.tmp / "central.log"
        self.env = dict(env or {})
        self.proc: subprocess.Popen | None = None
        self.modules: list[Any] = []
        self.sessions: list[zenoh.Session] = []
        self.cleanups: list[Callable[[], Any]] = []
        self._probe: Probe | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> "Harness":
        extra: list[str] = []
        if self.secured:
            self.config.write_text(policy_toml(self.pw))
            extra = ["--config", str(self.config)]
        old = {k: os.environ.get(k) for k in ("TCA_USER", "TCA_PASSWORD")}
        if self.secured:  # for start_central's readiness ping
            os.environ["TCA_USER"], os.environ["TCA_PASSWORD"] = "probe", self.pw["probe"]
        else:
            os.environ.pop("TCA_USER", None)
            os.environ.pop("TCA_PASSWORD", None)
        try:
            self.proc = procs.start_central(self.port, self.db, log=self.logfile, extra=extra, env=self.env)
        finally:
            procs.close_probes()
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return self

    def restart(self) -> None:
        """Stop central and start it again on the same port and database (a new epoch)."""
        if self.proc is not None:
            procs.stop(self.proc)
        self.start()

    def stop(self) -> None:
        for fn in reversed(self.cleanups):
            try:
                fn()
            except Exception:  # noqa: BLE001
                pass
        for m in self.modules:
            try:
                m.close()
            except Exception:  # noqa: BLE001
                pass
        for s in self.sessions:
            try:
                s.close()
            except Exception:  # noqa: BLE001
                pass
        if self._probe is not None:
            self._probe.close()
            self._probe = None
        if self.proc is not None:
            procs.stop(self.proc)
        procs.close_probes()

    def __enter__(self) -> "Harness":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def output(self) -> str:
        return self.logfile.read_text(errors="replace") if self.logfile.exists() else ""

    # -- talking to it ----------------------------------------------------------------------------
    def creds(self, user: str | None) -> tuple[str | None, str | None]:
        if not self.secured or user is None:
            return None, None
        return user, self.pw.get(user, "wrong")

    def module(self, name: str, user: str | None = None, **kw: Any) -> Any:
        """An SDK module (not connected yet) logged in as ``user`` (default: its name)."""
        from tca.sdk import Module

        u, p = self.creds(user or name)
        kw.setdefault("timeout", 10.0)
        m = Module(name, connect=self.address, user=u, password=p or "", **kw)  # "": none ($TCA_PASSWORD unread)
        _PASSWORDS[m] = p
        self.modules.append(m)
        return m

    def connect(self, name: str, user: str | None = None, **kw: Any) -> Any:
        return self.module(name, user, **kw).connect()

    def raw(self, user: str | None = None) -> zenoh.Session:
        """A bare zenoh session logged in as ``user`` (to send what the SDK never would)."""
        u, p = self.creds(user)
        s = open_client(client_config(self.address, u, p))
        self.sessions.append(s)
        return s

    @property
    def probe(self) -> Probe:
        if self._probe is None:
            self._probe = Probe(self.address, *self.creds("probe"))
        return self._probe

    def ctl(self, op: str, body: dict[str, Any] | None = None, timeout: float = 5.0) -> Answer:
        """An anonymous control read (ping, describe, modules) from the probe's session."""
        return call(self.probe.session, key_ctl(op), body or {}, timeout=timeout)

    def listed(self, name: str) -> bool | None:
        a = self.ctl("modules")
        if a.kind != "ok":
            return None
        return any(m.get("name") == name for m in a.doc.get("modules", []))

    def warm(self) -> None:
        """Make central load what its first constraint needs (the LP solver: ~0.5 s of
        imports on first use, which would stall the probe of whatever attack came first)."""
        m = self.connect("tca-cli-warm", user="operator")  # one of the operator login's names
        cid = m.bb.constrain("warmup.x <= 1")
        m.bb.set("warmup.x", 0)
        m.bb.retract(cid)

    def wait_ready(self, timeout: float = 20.0) -> None:
        procs.wait_for(lambda: self.ctl("ping", timeout=1.0).kind == "ok", timeout, "central to answer a ping")

    def log(self) -> list[dict[str, Any]]:
        """The message log, read from the database file by `tca log --db ... --json`."""
        r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "log", "--db", str(self.db), "--json"],
                           cwd=str(procs.REPO), capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": str(procs.REPO)})
        if r.returncode != 0:
            raise RuntimeError(f"tca log failed ({r.returncode}): {r.stderr[-500:]}")
        return json.loads(r.stdout or "[]")

    @contextlib.contextmanager
    def window(self, name: str, obs: Obs | None = None, memory: bool = False,
               baseline_s: float = BASELINE_S) -> Iterator[Window]:
        """Probe a baseline, then probe (and watch central's memory) while the block runs."""
        w = Window(name, memory)
        probe = self.probe
        w.baseline = probe.sample(baseline_s)
        w.rss_before = rss_mb(self.pid)
        had_hwm = reset_peak(self.pid)
        t0 = time.monotonic()
        probe.start(self.pid)
        try:
            yield w
        finally:
            w.attack = probe.stop()
            w.seconds = time.monotonic() - t0
            w.alive = self.alive()
            w.rss_after = rss_mb(self.pid) if w.alive else 0.0
            w.peak = max(probe.rss_peak, w.rss_after, hwm_mb(self.pid) if had_hwm and w.alive else 0.0)
            if obs is not None:
                obs.windows.append(w)


# =====================================================================================================
# the scenarios
# =====================================================================================================
TYPED_ERRORS = frozenset(KNOWN_KINDS)
BB_ERRORS = frozenset({"bad_request", "blackboard", "parse_error", "not_found", "denied"})
DENIED = frozenset({"denied"})
DENIED_OR_DROPPED = frozenset({"denied", NO_ANSWER})


def scenario_pattern(h: Harness) -> Obs:
    """bb/query patterns whose regex backtracks over keys that almost match."""
    o = Obs("pattern")
    bat, op = h.connect("battery"), h.connect("operator")
    for n in (30, 60):
        bat.bb.set("hero.battery." + "a" * n, n)
    op.bb.set("deep." + ".".join(f"c{i}" for i in range(30)), 1)
    stars = lambda n: "hero.battery." + "*a" * n + "*c"  # noqa: E731
    patterns = {"12 stars in a chunk (hero.battery.*a*a*...*c)": stars(12), "40 stars in a chunk": stars(40),
                "2,000 stars in a chunk": stars(2000),
                "16 ** chunks over a 31-chunk key": "deep." + ".".join(["**"] * 16) + ".zz",
                "200 ** chunks": ".".join(["**"] * 200) + ".zz"}
    ok = {"ok", "blackboard", "parse_error"}
    with h.window("bb/query patterns", o):
        for label, p in patterns.items():
            o.add(label, bb(bat, "query", {"pattern": p}, timeout=3.0), ok, within=3.0)
        o.add("a plain query after them", bb(bat, "query", {"pattern": "hero.battery.*"}, timeout=3.0), {"ok"})
    return o


def _doubling(prefix: str, n: int) -> dict[str, str]:
    f = {f"{prefix}{n}": "int"}
    for i in range(n - 1, -1, -1):
        f[f"{prefix}{i}"] = f"{{a: {prefix}{i + 1}, b: {prefix}{i + 1}}}"
    return f


def scenario_formats(h: Harness) -> Obs:
    """Registrations whose formats would make central allocate or expand without bound."""
    o = Obs("formats")
    bat = h.connect("battery")
    q = lambda name, fmt: {"messages": [{"name": name, "class": "query", "format": fmt}]}  # noqa: E731
    cases: dict[str, dict[str, Any]] = {
        "[int:20000000]": q("battery.big", "[int:20000000]"),
        "a 20k-field struct": q("battery.wide", "{" + ", ".join(f"f{i}: int" for i in range(20000)) + "}"),
        "a 20k-field positional struct": q("battery.wide2", "{" + ", ".join(["int"] * 20000) + "}"),
        "named formats doubling 40 times, used": {"formats": _doubling("Ex", 40), **q("battery.exp", "Ex0")},
        "named formats doubling 40 times, defined only": {"formats": _doubling("Ey", 40)},
        "fixed arrays 256x256x256 nested": q("battery.cube", "[[[int:256]:256]:256]"),
    }
    with h.window("registrations with huge formats", o, memory=True):
        for label, extra in cases.items():
            o.add(label, reregister(bat, extra), {"refused"}, within=5.0)
        o.add("a normal registration after them",
              reregister(bat, q("battery.fine", "{x: double}")), {"ok"})
    o.add("describe battery.big (never defined)", h.ctl("describe", {"name": "battery.big"}), {"unknown_message"})
    return o


def scenario_constraint_vars(h: Harness, n: int = 15000) -> Obs:
    o = Obs("constraint_vars")
    h.warm()
    bat = h.connect("battery")
    expr = " + ".join(f"hero.battery.v{i}" for i in range(n)) + " <= 1"
    with h.window(f"a constraint over {n} variables", o, memory=True):
        o.add(f"{n} variables", bb(bat, "constrain", {"expr": expr}, timeout=10.0),
              {"ok", "blackboard", "parse_error"}, within=5.0)
        o.add("a set of one of them after it", bb(bat, "set", {"key": "hero.battery.v7", "value": 0.5}),
              {"ok", "inconsistent"}, within=2.0)
        o.add("a normal constraint after it", bb(bat, "constrain", {"expr": "hero.battery.level <= 100"}),
              {"ok"}, within=2.0)
    return o


def scenario_numbers(h: Harness) -> Obs:
    o = Obs("numbers")
    h.warm()
    bat, robot = h.connect("battery"), h.connect("robot")
    with h.window("huge numbers in constraints and facts", o):
        o.add("1e308*g + 1e308*g <= 1",
              bb(bat, "constrain", {"expr": "1e308*hero.battery.g + 1e308*hero.battery.g <= 1"}),
              {"ok", "blackboard", "parse_error", "inconsistent"})
        o.add("set g after it", bb(bat, "set", {"key": "hero.battery.g", "value": 0}), {"ok", "inconsistent"})
        o.add("soft weight 1e308 (w >= 5)", bb(bat, "constrain", {"expr": "hero.battery.w >= 5", "soft": 1e308}),
              {"ok", "blackboard"})
        o.add("soft weight 1e308 (w <= 1)", bb(bat, "constrain", {"expr": "hero.battery.w <= 1", "soft": 1e308}),
              {"ok", "blackboard"})
        o.add("soft weight 1e400 (JSON: infinity)",
              call(bat.session, key_bb("constrain", bat.name),
                   b'{"expr": "hero.battery.w <= 2", "soft": 1e400' +
                   (b', "_token": "%s"}' % bat.token.encode() if bat.token else b"}")),
              {"ok", "blackboard", "bad_request"})
        o.add("constrain level <= 100", bb(bat, "constrain", {"expr": "hero.battery.level <= 100"}), {"ok"})
        for label, v in (("10**300", 10 ** 300), ("10**400", 10 ** 400), ("-10**400", -(10 ** 400))):
            o.add(f"value {label} on the constrained key",
                  bb(bat, "set", {"key": "hero.battery.level", "value": v}),
                  {"inconsistent", "blackboard", "bad_request"})
    o.add("solve by another module after it", bb(robot, "solve", {}, timeout=30.0), {"ok"})
    a = o.answers["solve by another module after it"]
    o.fact("solve answers a status", (a.doc or {}).get("status") if isinstance(a.doc, dict) else a.doc,
           isinstance(a.doc, dict) and "status" in a.doc)
    got = bb(robot, "get", {"key": "hero.battery.level"})
    value = got.doc.get("value") if got.kind == "ok" and isinstance(got.doc, dict) else None
    o.fact("hero.battery.level after the huge values", f"{got.kind} {str(value)[:40]}",
           got.kind == "not_found" or (got.kind == "ok" and isinstance(value, (int, float)) and abs(value) < 1e300))
    return o


def scenario_bad_keys(h: Harness) -> Obs:
    """Blackboard requests whose key (pattern, expr, id, sql, ...) is not a string."""
    o = Obs("bad_keys")
    bat = h.connect("battery")
    d = {"a": 1}
    bodies: dict[str, tuple[str, dict[str, Any]]] = {
        "history with a dict key": ("history", {"key": d}), "get with a dict key": ("get", {"key": d}),
        "get with as_of a dict": ("get", {"key": "hero.battery.level", "as_of": d}),
        "bounds with a list key": ("bounds", {"key": [1, 2]}), "set with a dict key": ("set", {"key": d, "value": 1}),
        "delete with a dict key": ("delete", {"key": d}), "query with a dict pattern": ("query", {"pattern": d}),
        "query with a list filter": ("query", {"pattern": "**", "where": [1]}),
        "constrain with a dict expr": ("constrain", {"expr": d}),
        "constrain with soft a string": ("constrain", {"expr": "hero.battery.x <= 1", "soft": "heavy"}),
        "constrain with expiry a dict": ("constrain", {"expr": "hero.battery.x <= 2", "expiry": d}),
        "retract with a dict id": ("retract", {"id": d}), "sql with a dict": ("sql", {"sql": d}),
        "snapshot with as_of a string": ("snapshot", {"as_of": "yesterday"}),
        "set with format a dict": ("set", {"key": "hero.battery.f", "value": 1, "format": d}),
    }
    with h.window("bb requests with non-string keys", o):
        for label, (op, body) in bodies.items():
            o.add(label, bb(bat, op, body), BB_ERRORS)
        o.add("a get after them", bb(bat, "get", {"key": "hero.battery.level"}), {"ok", "not_found"})
    return o


def scenario_queue_bytes(h: Harness, count: int = 300, size: int = MiB) -> Obs:
    """``count`` messages of ``size`` bytes queued for a busy handler."""
    o = Obs("queue_bytes")
    robot = h.module("robot")
    gate, running = threading.Event(), threading.Event()
    h.cleanups.append(gate.set)

    @robot.handler("robot.slow", format="string", reply_format="int")
    def slow(s: str) -> int:
        running.set()
        gate.wait(120)
        return len(s)

    robot.connect()
    bat = h.connect("battery", timeout=120.0)
    first = bat.query_async("robot.slow", "busy", timeout=120.0)
    procs.wait_for(running.is_set, 10, "the handler to be busy")
    data = "x" * size
    pend: list[Any] = []

    def accounted() -> bool:
        refused = sum(1 for p in pend if p.done())
        a = h.ctl("modules")
        queued = sum(r.get("queued", 0) for r in a.doc.get("resources", []) if r.get("name") == "robot") \
            if a.kind == "ok" else 0
        return refused + queued >= count

    with h.window(f"{count} queued messages of {size // 1024} KiB", o, memory=True):
        t0 = time.monotonic()
        for _ in range(count):
            pend.append(bat.query_async("robot.slow", data, timeout=120.0))
        try:
            procs.wait_for(accounted, 90, f"central to queue or refuse all {count} messages", interval=0.1)
            settled = True
        except TimeoutError:
            settled = False
        o.figures["send_s"] = round(time.monotonic() - t0, 2)
    o.fact("every message queued or refused within 90 s", settled, settled)
    gate.set()
    kinds: collections.Counter = collections.Counter()
    for p in [first] + pend:
        kinds[kind_of(functools.partial(p.result, 150.0))] += 1
    o.figures["kinds"] = dict(kinds)
    o.fact("kinds of the answers", dict(kinds), set(kinds) <= {"ok", "refused"} and kinds["refused"] > 0,
           f"want some refused (queued bytes over the limit) and the rest ok, got {dict(kinds)}")
    return o


def scenario_sql_huge(h: Harness) -> Obs:
    o = Obs("sql_huge")
    bat = h.connect("battery")
    rows = ("WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x+1 FROM c LIMIT 2000) "
            "SELECT x, hex(zeroblob(50000)) AS pad FROM c")
    with h.window("bb sql answers of hundreds of MiB", o, memory=True):
        o.add("2,000 rows of 100 kB", bb(bat, "sql", {"sql": rows}, timeout=30.0), {"blackboard"})
        o.add("one value of 200 MB", bb(bat, "sql", {"sql": "SELECT hex(zeroblob(100000000)) AS pad"},
                                        timeout=30.0), {"blackboard"})
        o.add("a get after them", bb(bat, "get", {"key": "hero.battery.level"}), {"ok", "not_found"}, within=2.0)
    return o


SQL_LIMIT_S = 0.5  # PROTOCOL.md §7: a sql query over its 0.5 s limit is refused
SLOW_SQL = "SELECT printf('%.*c', 200000, 'a') LIKE '%' || printf('%.*c', 5000, 'a') || 'b' AS m"


def scenario_sql_slow(h: Harness, slack: float = 1.0) -> Obs:
    """One SQLite step that runs for seconds (a LIKE over a long text): no progress handler
    call interrupts it."""
    o = Obs("sql_slow")
    bat = h.connect("battery")
    with h.window("a single-step slow sql query", o):
        slow = call_async(bat.session, key_bb("sql", bat.name), _with_token(bat, {"sql": SLOW_SQL}), timeout=30.0)
        after = call_async(bat.session, key_bb("get", bat.name), _with_token(bat, {"key": "hero.battery.level"}),
                           timeout=30.0)
        o.add("the slow query", slow(), {"blackboard"}, within=SQL_LIMIT_S + slack)
        o.add("a get sent just after it", after(), {"ok", "not_found"}, within=SQL_LIMIT_S + slack + 1.0)
    return o


def scenario_registrations(h: Harness, n: int = 2000, sessions: int = 4, progress: Callable[[str], Any] | None = None) -> Obs:
    """``n`` distinct module names register through raw sessions (each with its token).

    The liveliness tokens are declared first, all of them, and timed apart: zenoh's own
    cost per token grows with the number of tokens (measured on a bare zenoh router with
    no tca code: ~450/s for the first 2,000 tokens, ~80/s at 8,000), which is not
    central's doing. The registrations are then timed alone, with every token live."""
    o = Obs("registrations")
    ss = [h.raw("swarm") for _ in range(sessions)]
    user, pw = h.creds("swarm")
    times: list[float] = []
    tok_times: list[float] = []
    kinds: collections.Counter = collections.Counter()
    bad: list[str] = []
    tokens: list[Any] = []  # kept: a dropped token is undeclared, and its module with it
    h.cleanups.append(tokens.clear)
    names = [(f"swarm-{i}", uuid.uuid4().hex[:12]) for i in range(n)]
    # The tokens first, outside the probe's window: while zenoh's router digests thousands
    # of new tokens it answers everyone late (probe p99 ~70 ms at 2,000), central or not.
    for i, (name, inst) in enumerate(names):
        t0 = time.perf_counter()
        tokens.append(ss[i % sessions].liveliness().declare_token(key_alive(name, inst)))
        tok_times.append(time.perf_counter() - t0)
        if progress is not None and (i + 1) % max(1, n // 10) == 0:
            progress(f"registrations: {i + 1}/{n} tokens")
    # declare_token returns at once; zenoh handles the declarations after. A ping from
    # each session is answered only after its declarations (one link, in order).
    t0 = time.perf_counter()
    for s in ss:
        call(s, key_ctl("ping"), {}, timeout=120.0)
    tok_times.append(time.perf_counter() - t0)
    with h.window(f"{n} registrations (their tokens live)", o):
        for i, (name, inst) in enumerate(names):
            t0 = time.perf_counter()
            a, _ = register(ss[i % sessions], name, user, pw, instance=inst, timeout=10.0)
            times.append(time.perf_counter() - t0)
            kinds[a.kind] += 1
            if a.kind != "ok" and len(bad) < 3:
                bad.append(f"{name}: {a}")
            if progress is not None and (i + 1) % max(1, n // 10) == 0:
                progress(f"registrations: {i + 1}/{n}")
    tenth = max(1, n // 10)
    # per-registration medians (a noisy machine stalls single calls; the sum would count them)
    first, last = 1 / statistics.median(times[:tenth]), 1 / statistics.median(times[-tenth:])
    tfirst, tlast = tenth / sum(tok_times[:tenth]), tenth / sum(tok_times[-tenth - 1:])  # with the settling
    lat = []
    for _ in range(3):
        a = h.ctl("modules", timeout=10.0)
        lat.append(a.elapsed if a.kind == "ok" else float("inf"))
    listed = len(a.doc.get("modules", [])) if a.kind == "ok" else None
    o.figures.update(kinds=dict(kinds), registrations=n, first_tenth_per_s=round(first, 1), last_tenth_per_s=round(last, 1),
                     tokens_first_tenth_per_s=round(tfirst, 1), tokens_last_tenth_per_s=round(tlast, 1),
                     modules_ms=round(statistics.median(lat) * 1000, 1), listed=listed,
                     total_s=round(sum(times), 2), tokens_s=round(sum(tok_times), 2))
    o.fact("every registration ok", dict(kinds), kinds["ok"] == n, f"{dict(kinds)}; e.g. {bad}")
    o.fact("last tenth's rate / first tenth's", round(last / first, 2), last >= 0.5 * first,
           f"{first:.0f}/s at first, {last:.0f}/s at the end: registering slows down as modules accumulate")
    o.fact("ctl/modules latency at the end (ms)", round(statistics.median(lat) * 1000, 1),
           statistics.median(lat) < 0.5)
    o.fact("ctl/modules lists them all", listed, listed is not None and listed >= n)
    return o


def scenario_identity(h: Harness) -> Obs:
    o = Obs("identity")
    h.warm()
    robot = h.module("robot")

    @robot.handler("robot.move", format="double", reply_format="string")
    def move(x: float) -> str:
        return "moved"

    robot.connect()
    op = h.connect("operator")
    bat = h.connect("battery")
    dbl = struct.pack("<d", 1.0)
    tok = {"_token": bat.token} if bat.token else {}
    with h.window("identity", o):
        o.add("message on battery's key, header sender operator",
              msg(bat, "robot.move", "query", dbl, sender="operator"), DENIED)
        o.add("message on battery's key, header sender robot",
              msg(bat, "robot.move", "query", dbl, sender="robot"), DENIED)
        o.add("battery's own message (control)", msg(bat, "robot.move", "query", dbl), {"ok"})
        o.add("bb set with writer operator", bb(bat, "set", {"key": "hero.battery.level", "value": 0.5,
                                                             "writer": "operator", "_module": "operator"}), {"ok"})
        o.add("bb constrain with owner operator",
              bb(bat, "constrain", {"expr": "hero.battery.level <= 1", "owner": "operator", "writer": "operator",
                                    "_module": "operator"}), {"ok"})
        foreign = {
            "bb set on robot's key": (key_bb("set", "robot"), {"key": "hero.robot.x", "value": 9, **tok}),
            "bb set on operator's key": (key_bb("set", "operator"), {"key": "hero.robot.x", "value": 9, **tok}),
            "task tree on operator's key": (key_task("tree", "operator"), dict(tok)),
            "ctl unregister on robot's key": (key_ctl("unregister", "robot"),
                                              {"module": "robot", "instance": robot.instance, **tok}),
            "ctl challenge on robot's key": (key_ctl("challenge", "robot"), {}),
            "ctl register on operator's key": (key_ctl("register", "operator"),
                                               {"protocol": 2, "module": "operator", "instance": "x"}),
        }
        answers = call_all((bat.session, k, b, None, 2.0) for k, b in foreign.values())
        for label, a in zip(foreign, answers, strict=False):
            o.add(label, a, DENIED_OR_DROPPED)
        att = pack_header(CLASSES["query"], 7, b"robot", b"robot.move", timeout_ms=2000)
        o.add("message on robot's key with header sender robot",
              call(bat.session, key_msg("robot", "robot.move"), dbl, att, timeout=2.0), DENIED_OR_DROPPED)
    fact = bb(op, "get", {"key": "hero.battery.level"})
    writer = fact.doc.get("writer") if isinstance(fact.doc, dict) else None
    o.fact("writer recorded for the set", writer, writer == "battery")
    cons = bb(op, "constraints", {})
    owners = [c.get("owner") for c in (cons.doc or []) if isinstance(c, dict) and
              c.get("expr", "").replace(" ", "") == "hero.battery.level<=1"] if cons.kind == "ok" else None
    o.fact("owner recorded for the constraint", owners, owners == ["battery"])
    rx = bb(op, "get", {"key": "hero.robot.x"})
    o.fact("hero.robot.x after the foreign-key sets", rx.kind, rx.kind == "not_found")
    o.fact("robot still registered", h.listed("robot"), h.listed("robot") is True)
    return o


def _goal_handlers(bat: Any) -> dict[str, int]:
    tries = {"flaky": 0}

    @bat.handler("battery.charge", cls="goal", format="int")
    def charge(x: int) -> None:
        return None

    @bat.handler("battery.flaky", cls="goal", format="int")
    def flaky(x: int) -> None:
        tries["flaky"] += 1
        if tries["flaky"] == 1:
            from tca.errors import TaskFailed
            raise TaskFailed("the first try fails on purpose")

    @bat.on_failure("battery.flaky")
    def retry(f: dict[str, Any]) -> dict[str, Any]:
        return {"action": "retry", "constraints": ["hero.robot.x <= 1"]}

    return tries


def _denials(h: Harness, who: str | None = None) -> list[dict[str, Any]]:
    return [r for r in h.log() if r.get("outcome") == "denied" and (who is None or r.get("sender") == who)]


def scenario_task_bb_write(h: Harness) -> Obs:
    o = Obs("task_bb_write")
    h.warm()
    bat = h.module("battery")
    tries = _goal_handlers(bat)
    bat.connect()
    op = h.connect("operator")
    one = struct.pack("<i", 1)
    with h.window("bb_write through the task layer", o):
        o.add("goal with extension constraints on hero.robot.x",
              msg(bat, "battery.charge", "goal", one, ext={"label": "bc0", "constraints": ["hero.robot.x <= 1"]}),
              DENIED)
        o.add("goal with extension constraints on its own key (control)",
              msg(bat, "battery.charge", "goal", one, ext={"label": "bc1",
                                                           "constraints": ["hero.battery.level <= 100"]}), {"ok"})
        a = o.add("goal without constraints (control)", msg(bat, "battery.charge", "goal", one, ext={"label": "bc2"}),
                  {"ok"})
        node = a.doc.get("node") if isinstance(a.doc, dict) else "bc2"
        o.add("task/constrain on its own node with hero.robot.x",
              task(bat, "constrain", {"node": node, "expr": "hero.robot.x <= 1"}), DENIED)
        a = o.add("a goal whose failure handler retries with hero.robot.x constraints",
                  msg(bat, "battery.flaky", "goal", one, ext={"label": "fl"}), {"ok"})
        fl = a.doc.get("node") if isinstance(a.doc, dict) else "fl"
        done = task(bat, "wait", {"node": fl}, timeout=30.0)
    o.add("that goal ends", done, {"ok"})
    state = done.doc.get("state") if isinstance(done.doc, dict) else None
    o.fact("its final state", state, state in ("failed", "killed"),
           f"the retry with a constraint on hero.robot.x ran (state {state!r}, {tries['flaky']} tries)")
    cons = bb(op, "constraints", {})
    mine = [c.get("expr") for c in (cons.doc or []) if isinstance(c, dict) and "hero.robot.x" in str(c.get("expr"))] \
        if cons.kind == "ok" else None
    o.fact("constraints on hero.robot.x", mine, mine == [])
    try:
        procs.wait_for(lambda: len(_denials(h, "battery")) >= 3, 10, "three denials in the message log")
        n = len(_denials(h, "battery"))
    except TimeoutError:
        n = len(_denials(h, "battery"))
    o.fact("denials logged under battery (goal, constrain, retry)", n, n == 3, f"{n} denials logged, want 3")
    return o


def scenario_ownership(h: Harness) -> Obs:
    o = Obs("ownership")
    h.warm()
    robot = h.module("robot")
    gate, running = threading.Event(), threading.Event()
    h.cleanups.append(gate.set)

    @robot.handler("robot.fetch", cls="goal", format="int")
    def fetch(x: int) -> None:
        running.set()
        gate.wait(60)

    robot.connect()
    op = h.connect("operator")
    bat = h.module("battery")
    _goal_handlers(bat)
    bat.connect()
    node = op.expand_goal("robot.fetch", 1, label="opfetch")
    procs.wait_for(running.is_set, 15, "the operator's goal to run")
    one = struct.pack("<i", 1)
    reg = lambda spec: reregister(bat, spec)  # noqa: E731
    with h.window("ownership", o):
        for act in ("suspend", "resume", "kill"):
            o.add(f"battery {act}s the operator's goal", task(bat, act, {"node": node}), DENIED)
        o.add("battery constrains the operator's goal",
              task(bat, "constrain", {"node": node, "expr": "end(opfetch.handling) <= start(opfetch.handling) + 999"}),
              DENIED)
        o.add("battery adds a child under the operator's goal (header parent)",
              msg(bat, "battery.charge", "goal", one, parent=node), DENIED)
        o.add("battery reserves the operator's resource", task(bat, "reserve", {"resource": "operator"}), DENIED)
        o.add("battery reserves robot's resource", task(bat, "reserve", {"resource": "robot"}), DENIED)
        o.add("battery reserves its own resource (control)", task(bat, "reserve", {"resource": "battery"}), {"ok"})
        o.add("battery releases it (control)", task(bat, "release", {"resource": "battery"}), {"ok"})
        o.add("battery handles robot.status",
              reg({"messages": [{"name": "robot.status", "class": "inform", "format": "string"}]}), DENIED)
        o.add("battery defines robot.status",
              reg({"messages": [{"name": "robot.status", "class": "inform", "format": "string", "handle": False}]}),
              DENIED)
        o.add("battery creates resource robot2", reg({"resources": [{"name": "robot2", "capacity": 1}]}), DENIED)
        o.add("battery creates resource robot", reg({"resources": [{"name": "robot", "capacity": 3}]}), DENIED)
        o.add("battery handles tca.failure.x",
              reg({"messages": [{"name": "tca.failure.x", "class": "failure", "format": "string",
                                 "reply_format": "string"}]}), DENIED)
        o.add("battery handles tca.decide.y",
              reg({"messages": [{"name": "tca.decide.y", "class": "decision", "format": "string",
                                 "reply_format": "string"}]}), DENIED)
        o.add("battery handles battery.status (control)",
              reg({"messages": [{"name": "battery.status", "class": "inform", "format": "string"}]}), {"ok"})
    nd = task(op, "node", {"node": node})
    state = nd.doc.get("state") if isinstance(nd.doc, dict) else None
    o.fact("the operator's goal after the battery's tries", state, state == "active")
    o.fact("its children", nd.doc.get("children") if isinstance(nd.doc, dict) else None,
           isinstance(nd.doc, dict) and nd.doc.get("children") == [])
    o.add("operator suspends its goal (control)", task(op, "suspend", {"node": node}), {"ok"})
    o.add("operator resumes it (control)", task(op, "resume", {"node": node}), {"ok"})
    r2 = h.module("robot2")

    @r2.handler("robot2.echo", format="string", reply_format="string")
    def echo(s: str) -> str:
        return s

    k = kind_of(r2.connect)
    o.fact("robot2 connects after the battery tried to take its name", k, k == "ok")
    k = kind_of(lambda: op.query("robot2.echo", "hi", timeout=5.0)) if k == "ok" else "not connected"
    o.fact("robot2 handles a query", k, k == "ok")
    a = h.ctl("modules")
    owners = {r.get("name"): r.get("owner") for r in a.doc.get("resources", [])} if a.kind == "ok" else {}
    o.fact("owners of resources robot and robot2", {k: owners.get(k) for k in ("robot", "robot2")},
           owners.get("robot") == "robot" and owners.get("robot2") == "robot2")
    gate.set()
    return o


def scenario_replay(h: Harness) -> Obs:
    o = Obs("replay")
    user, pw = h.creds("battery")
    s = h.raw("battery")
    other = h.raw("robot")

    def session_up(sess: zenoh.Session) -> None:
        procs.wait_for(lambda: call(sess, key_ctl("ping"), {}, timeout=1.0).kind == "ok", 20,
                       "the raw session to reach central")

    def enter(inst: str) -> tuple[Answer, bytes, Any]:
        token = s.liveliness().declare_token(key_alive("battery", inst))
        a, body = register(s, "battery", user, pw, instance=inst)
        return a, body, token

    inst1 = uuid.uuid4().hex[:12]
    a1, body1, live1 = enter(inst1)
    o.add("the recorded registration (control)", a1, {"ok"})
    t1 = a1.doc.get("token") if isinstance(a1.doc, dict) else None
    o.add("it leaves (control)", call(s, key_ctl("unregister", "battery"),
                                      {"module": "battery", "instance": inst1, "_token": t1}), {"ok"})
    live1.undeclare()
    procs.wait_for(lambda: h.listed("battery") is False, 10, "battery to be gone")
    with h.window("replays after the module left", o):
        o.add("replay after the module left", call(s, key_ctl("register", "battery"), body1), DENIED)
        o.add("its token after it left", call(s, key_bb("get", "battery"),
                                              {"key": "hero.battery.level", "_token": t1}), DENIED)
        o.add("replay from robot's login on battery's key",
              call(other, key_ctl("register", "battery"), body1, timeout=2.0), DENIED_OR_DROPPED)
        o.add("replay from robot's login on its own key", call(other, key_ctl("register", "robot"), body1), DENIED)
    inst2 = uuid.uuid4().hex[:12]
    a2, body2, live2 = enter(inst2)
    o.add("a second registration (control)", a2, {"ok"})
    t2 = a2.doc.get("token") if isinstance(a2.doc, dict) else None
    ch = call(s, key_ctl("challenge", "battery"), {})
    body3 = b""
    if ch.kind == "ok" and isinstance(ch.doc, dict) and pw:
        inst3 = uuid.uuid4().hex[:12]
        body3 = json.dumps({"protocol": 2, "module": "battery", "instance": inst3, "user": user,
                            "nonce": ch.doc["nonce"],
                            "auth": register_proof(pw, "battery", inst3, str(ch.doc["nonce"]),
                                                   str(ch.doc["epoch"]))}).encode()
    h.restart()
    session_up(s)
    session_up(other)
    with h.window("replays after central restarted", o):
        o.add("replay after central restarted", call(s, key_ctl("register", "battery"), body2), DENIED)
        o.add("an unused nonce from before the restart", call(s, key_ctl("register", "battery"), body3), DENIED)
        o.add("a token from before the restart", call(s, key_bb("get", "battery"),
                                                      {"key": "hero.battery.level", "_token": t2}), DENIED)
        o.add("the replay from robot's login after the restart",
              call(other, key_ctl("register", "battery"), body2, timeout=2.0), DENIED_OR_DROPPED)
    live2.undeclare()
    procs.wait_for(lambda: h.listed("battery") is not True, 10, "no battery registered")
    k = kind_of(lambda: h.connect("battery"))
    o.fact("the real battery connects", k, k == "ok" and h.listed("battery") is True)
    return o


ALIVE_DEADLINE_S = 5.0  # PROTOCOL.md §14.5


def scenario_no_liveliness(h: Harness, slack: float = 2.0) -> Obs:
    o = Obs("no_liveliness")
    user, pw = h.creds("battery")
    s = h.raw("battery")
    with h.window("a registration without its liveliness token", o):
        a, _ = register(s, "battery", user, pw)
        t0 = time.monotonic()
        o.add("registration without a liveliness token", a, {"ok"})
        try:
            procs.wait_for(lambda: h.listed("battery") is False, ALIVE_DEADLINE_S + slack + 3.0,
                           "the registration to be dropped", interval=0.05)
        except TimeoutError:
            pass
        dropped = time.monotonic() - t0
        o.fact("dropped after (s)", round(dropped, 2), dropped <= ALIVE_DEADLINE_S + slack,
               f"still registered {dropped:.1f} s later (want dropped within ~{ALIVE_DEADLINE_S:g} s)")
        k = kind_of(lambda: h.connect("battery"))
        o.fact("the real module connects after it", k, k == "ok")
        # the real module (with its token) stays past the deadline
        end = time.monotonic() + ALIVE_DEADLINE_S + 1.0
        stayed = True
        while k == "ok" and time.monotonic() < end:
            if h.listed("battery") is False:
                stayed = False
                break
            time.sleep(0.1)
        o.fact(f"the real module is still registered {ALIVE_DEADLINE_S + 1:g} s later", stayed, stayed)
    return o


def scenario_denial_log(h: Harness) -> Obs:
    """A known set of denials; each must be in the message log once, under battery."""
    o = Obs("denial_log")
    robot = h.module("robot")

    @robot.handler("robot.move", format="double", reply_format="string", inline=True)  # its worker waits in fetch
    def move(x: float) -> str:
        return "moved"

    gate = threading.Event()
    h.cleanups.append(gate.set)
    robot.resource("robot.tasks", 1)  # the goal's handler keeps this one busy, not robot's own

    @robot.handler("robot.fetch", cls="goal", format="int", resource="robot.tasks")
    def fetch(x: int) -> None:
        gate.wait(60)

    robot.connect()
    op = h.connect("operator")
    bat = h.module("battery")
    _goal_handlers(bat)
    bat.connect()
    node = op.expand_goal("robot.fetch", 1, label="opgoal")
    user, pw = h.creds("battery")
    dbl, one = struct.pack("<d", 1.0), struct.pack("<i", 1)
    before = len(_denials(h))
    with h.window("denials", o):
        o.add("bb set of hero.robot.x", bb(bat, "set", {"key": "hero.robot.x", "value": 1}), DENIED)
        o.add("bb constrain of hero.robot.x", bb(bat, "constrain", {"expr": "hero.robot.x <= 1"}), DENIED)
        o.add("bb get without a token", call(bat.session, key_bb("get", "battery"), {"key": "hero.battery.level"}),
              DENIED)
        o.add("message with header sender operator", msg(bat, "robot.move", "query", dbl, sender="operator"), DENIED)
        o.add("kill of the operator's goal", task(bat, "kill", {"node": node}), DENIED)
        o.add("reserve of the operator's resource", task(bat, "reserve", {"resource": "operator"}), DENIED)
        o.add("registration of robot.status",
              reregister(bat, {"messages": [{"name": "robot.status", "class": "inform", "format": "string"}]}),
              DENIED)
        o.add("registration with a made-up nonce",
              call(bat.session, key_ctl("register", "battery"),
                   {"protocol": 2, "module": "battery", "instance": bat.instance, "user": user,
                    "nonce": "0" * 32, "auth": "0" * 64}), DENIED)
        o.add("goal with constraints on hero.robot.x",
              msg(bat, "battery.charge", "goal", one, ext={"constraints": ["hero.robot.x <= 1"]}), DENIED)
    n = sum(1 for a in o.answers.values() if a.kind == "denied")
    # a marker after them: once it is in the log, every denial before it is too
    marker = msg(bat, "robot.move", "query", dbl)
    o.add("a routed message after them (the marker)", marker, {"ok"})
    rows: list[dict[str, Any]] = []

    def logged() -> bool:
        rows[:] = h.log()
        return any(r.get("name") == "robot.move" and r.get("sender") == "battery" and r.get("outcome") == "ok"
                   for r in rows)

    try:
        procs.wait_for(logged, 15, "the marker in the message log", interval=0.2)
    except TimeoutError:
        o.fact("the marker reached the log", False, False)
    denied = [r for r in rows if r.get("outcome") == "denied"][before:]
    o.fact("denied rows in the log", len(denied), len(denied) == n, f"{len(denied)} rows for {n} denials: "
           + "; ".join(f"{r.get('name')}/{r.get('sender')}" for r in denied)[:600])
    senders = collections.Counter(r.get("sender") for r in denied)
    # the two without a valid token or nonce may count as unauthenticated; the rest are battery's
    o.fact("their senders", dict(senders), set(senders) <= {"battery", "unauthenticated"}
           and senders["unauthenticated"] <= 2)
    o.fact("each with its reason", all(r.get("error") for r in denied), all(r.get("error") for r in denied))
    gate.set()
    return o


def scenario_open_names(h: Harness) -> Obs:
    """Open central: a resource named after a module that connects later."""
    o = Obs("open_names")
    squat = h.connect("squatter")
    o.add("squatter creates resource robot2",
          reregister(squat, {"resources": [{"name": "robot2", "capacity": 1}]}), {"ok", "refused", "denied"})
    r2 = h.module("robot2")

    @r2.handler("robot2.echo", format="string", reply_format="string")
    def echo(s: str) -> str:
        return s

    with h.window("a module connecting after its name was taken", o):
        k = kind_of(r2.connect)
        o.fact("robot2 connects", k, k == "ok")
        if k == "ok":
            k = kind_of(lambda: squat.query("robot2.echo", "hi", timeout=5.0))
            o.fact("robot2 handles a query", k, k == "ok")
        o.add("squatter creates resource robot2 while robot2 is connected",
              reregister(squat, {"resources": [{"name": "robot2", "capacity": 5}]}), {"refused", "denied"})
    a = h.ctl("modules")
    owners = {r.get("name"): r.get("owner") for r in a.doc.get("resources", [])} if a.kind == "ok" else {}
    o.fact("owner of resource robot2", owners.get("robot2"), owners.get("robot2") == "robot2")
    return o


SCENARIOS: dict[str, Callable[..., Obs]] = {
    "pattern": scenario_pattern, "formats": scenario_formats, "constraint_vars": scenario_constraint_vars,
    "numbers": scenario_numbers, "bad_keys": scenario_bad_keys, "queue_bytes": scenario_queue_bytes,
    "sql_huge": scenario_sql_huge, "sql_slow": scenario_sql_slow, "registrations": scenario_registrations,
    "identity": scenario_identity, "task_bb_write": scenario_task_bb_write, "ownership": scenario_ownership,
    "replay": scenario_replay, "no_liveliness": scenario_no_liveliness, "denial_log": scenario_denial_log,
    "open_names": scenario_open_names,
}
OPEN_ONLY = {"open_names"}


# =====================================================================================================
# the benchmark
# =====================================================================================================
def run(attacks: list[str] | None = None, registrations: int = 10000,
        progress: Callable[[str], Any] | None = None) -> dict[str, Any]:
    """Each attack against a fresh central; one result per attack (see the module docstring)."""
    say = progress or (lambda s: None)
    names = attacks or list(SCENARIOS)
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown attack(s) {', '.join(unknown)}; known: {', '.join(SCENARIOS)}")
    results: list[dict[str, Any]] = []
    base = Path(tempfile.mkdtemp(prefix="tca-bench-attack-"))
    try:
        for name in names:
            say(f"attack {name}: starting a fresh central")
            h = Harness(base / name, secured=name not in OPEN_ONLY)
            t0 = time.monotonic()
            try:
                h.start()
                kw: dict[str, Any] = {"n": registrations, "progress": say} if name == "registrations" else {}
                obs = SCENARIOS[name](h, **kw)
                res = obs.summary()
            except Exception as e:  # noqa: BLE001  (one attack's crash is its result, not the bench's)
                res = {"attack": name, "held": False, "problems": [f"{name}: the scenario failed: {e!r}"],
                       "kinds": {}, "answers": {}, "facts": {}, "windows": [], "figures": {}}
            finally:
                alive = h.alive()
                h.stop()
            res["central_alive_at_end"] = alive
            res["seconds"] = round(time.monotonic() - t0, 1)
            results.append(res)
            say(f"attack {name}: {'held' if res['held'] else 'DID NOT HOLD'} ({res['seconds']} s)"
                + "".join(f"\n  {p}" for p in res["problems"][:8]))
    finally:
        shutil.rmtree(base, ignore_errors=True)
    reg = next((r["figures"] for r in results if r["attack"] == "registrations"), None)
    return {"held": all(r["held"] for r in results), "attacks": results, "registration": reg,
            "limits": {"probe_p99_floor_ms": P99_FLOOR * 1000, "probe_p99_factor": P99_FACTOR,
                       "rss_bound_mb": RSS_BOUND_MB, "probe_interval_ms": PROBE_INTERVAL * 1000}}


def _text(r: dict[str, Any]) -> str:
    lines = []
    for a in r["attacks"]:
        lines.append(f"{a['attack']}: {'held' if a['held'] else 'DID NOT HOLD'}; answers "
                     + ", ".join(f"{k} x{v}" for k, v in sorted(a["kinds"].items())))
        for w in a["windows"]:
            lines.append(f"  {w['window']}: probe p50 {w['probe_p50_ms']} p99 {w['probe_p99_ms']} max "
                         f"{w['probe_max_ms']} ms (baseline p99 {w['baseline_p99_ms']}, limit {w['limit_ms']}); "
                         f"central RSS {w['rss_before_mb']} -> {w['rss_after_mb']} MB (peak {w['rss_peak_mb']})")
        for p in a["problems"]:
            lines.append(f"  ! {p}")
    reg = r.get("registration")
    if reg:
        lines.append(f"registrations: {reg.get('registrations')}: first tenth {reg.get('first_tenth_per_s')}/s, "
                     f"last tenth {reg.get('last_tenth_per_s')}/s; ctl/modules {reg.get('modules_ms')} ms with "
                     f"{reg.get('listed')} listed; zenoh's liveliness tokens before them (not central's work): "
                     f"first tenth {reg.get('tokens_first_tenth_per_s')}/s, last tenth {reg.get('tokens_last_tenth_per_s')}/s")
    lines.append("all attacks held" if r["held"] else "some attacks did not hold")
    return "\n".join(lines)


def cmd_attack(args: argparse.Namespace) -> int:
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    try:
        r = run(args.only or None, registrations=args.registrations, progress=say)
    except ValueError as e:
        print(f"tca bench attack: {e}", file=sys.stderr)
        return 2
    print(json.dumps(r) if args.json else _text(r), flush=True)
    return 0 if r["held"] else 1


def add_bench(b: Any) -> None:
    """Register ``attack`` on the subparsers of ``tca bench`` (see tools/cli_bench.py)."""
    q = b.add_parser("attack", help="issue #14's attacks, each on a fresh secured central, with a ping probe: "
                                    "refused kinds, probe latency, central's memory, registration rate",
                     description="Each attack (bad patterns, formats, constraints, numbers, keys, queued bytes, "
                                 "huge and slow sql, a registration flood, identity, ownership, replay, "
                                 "liveliness, the denial log) against a fresh central on a free loopback port, "
                                 "while a probe pings central every 10 ms. Prints per attack the answers' kinds, "
                                 "probe p50/p99/max, central's RSS before/after/peak; exit 1 if any attack did "
                                 "not hold (a wrong kind, probe p99 over max(50 ms, 3x baseline), RSS growth "
                                 "over 200 MB in a memory attack).")
    q.add_argument("--only", nargs="+", metavar="ATTACK", choices=list(SCENARIOS),
                   help=f"run only these ({', '.join(SCENARIOS)})")
    q.add_argument("--registrations", type=int, default=10000, metavar="N",
                   help="module registrations in the registration attack (default 10000)")
    q.add_argument("--json", action="store_true", help="print one JSON document")
    q.set_defaults(fn=cmd_attack)
