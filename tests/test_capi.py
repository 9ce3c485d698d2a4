"""The C API (modules/capi): libtca_c and include/tca.h, used from C as a user would.

tools/capi.py builds the crate and installs it into a prefix once per session; the C
examples (modules/capi/examples/c) are built with CMake against that prefix
(find_package(tca CONFIG), tca::tca), once plainly and once with
-fsanitize=address,undefined, and run against a real central on a free loopback port:

* the shared format vectors encode and decode through the C API byte for byte, and
  NULL pointers, bad UTF-8 and wrong value types are TCA_E_INVALID_ARGUMENT, never a
  crash (capi_check, also under valgrind: no error, no leak);
* the C battery's handlers (query, inform, broadcast, goal, command) answer a Python
  client and a Rust client (the crate's battery relays and delegates);
* the C client (capi_check client, sanitized) queries a Python handler and a Rust
  handler, sends informs, broadcasts, goals and commands, and uses the blackboard, with
  typed error codes whose messages name the message and the module;
* a C module killed mid-query gives the Python requester ModuleDied;
* the C bench handler echoes like the Rust one; the static library links and runs; the
  header declares every exported function; pkg-config alone builds a module.

Skipped only when cargo or cmake is missing.
"""
from __future__ import annotations

import json
import os
import queue
import secrets
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tca.errors import HandlerFailed, NoHandler, TaskFailed
from tca.sdk import Module
from tca.tools import procs, rust

from handler_checks import check_bench_handler, kill_mid_query, resources

EXAMPLES = procs.REPO / "modules" / "capi" / "examples" / "c"
VECTORS = procs.REPO / "modules" / "vectors" / "vectors.json"
SANITIZER_MARKS = ("ERROR: AddressSanitizer", "ERROR: LeakSanitizer", "runtime error:",
                   "SUMMARY: UndefinedBehaviorSanitizer", "SUMMARY: AddressSanitizer")


def _need_tools() -> None:
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed (apt-get install cmake, or bash tools/setup.sh): "
                    "the C examples cannot be built")
    try:
        rust.cargo()
    except rust.CargoMissing as e:
        pytest.skip(str(e))


@pytest.fixture(scope="session")
def prefix() -> Path:
    """The C API built and installed (lib/, include/, pkg-config and CMake package files)."""
    _need_tools()
    from tca.tools import capi
    return capi.install()


@pytest.fixture(scope="session")
def cbin(prefix: Path) -> Path:
    from tca.tools import capi
    return capi.c_examples("release", prefix)


@pytest.fixture(scope="session")
def asan(prefix: Path) -> Path:
    from tca.tools import capi
    return capi.c_examples("asan", prefix)


@pytest.fixture(scope="session")
def rust_bins() -> Path:
    _need_tools()
    return rust.build(release=True)


def _asan_env() -> dict[str, str]:
    return {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1",
            "LSAN_OPTIONS": f"suppressions={EXAMPLES / 'lsan.supp'}:print_suppressions=0",
            "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}


def _clean(log: Path) -> None:
    text = log.read_text(errors="replace") if log.exists() else ""
    marks = [m for m in SANITIZER_MARKS if m in text]
    assert not marks, f"sanitizer reports {marks} in {log}:\n{text[-6000:]}"


def _start(exe: Path, address: str, log: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    out = open(log, "ab")
    try:
        return subprocess.Popen([str(exe), *args], env={**os.environ, "TCA_CENTRAL": address, **(env or {})},
                                stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        out.close()


def _battery(central: Any, exe: Path, name: str = "cbat", *args: str, env: dict[str, str] | None = None,
             log: str | None = None) -> subprocess.Popen:
    p = _start(exe, central.address, central.db.parent / (log or f"{name}.log"), "--name", name,
               "--key", f"robot.{name}", "--stdin-eof", *args, env=env)
    central.children.append(p)
    procs.wait_for(lambda: procs.central_has(central.address, f"{name}.recharge"), 30,
                   f"the C battery {name} to register")
    return p


class CClient:
    """capi_check client: one TAB-separated command per line in, one JSON object per line out.
    A str field is sent as is (a JSON argument must be json.dumps'ed), anything else as JSON."""

    def __init__(self, exe: Path, address: str, log: Path, name: str = "cclient",
                 env: dict[str, str] | None = None) -> None:
        self.log = log
        err = open(log, "ab")
        self.p = subprocess.Popen([str(exe), "client", name], env={**os.environ, "TCA_CENTRAL": address, **(env or {})},
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True,
                                  start_new_session=True)
        err.close()
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        ready = self._next(60)
        assert ready.get("ready") == name, ready

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)

    def _next(self, timeout: float) -> dict[str, Any]:
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no answer from the C client in {timeout} s; its log:\n"
                                 f"{self.log.read_text(errors='replace')[-4000:]}") from None
        return json.loads(line)

    def __call__(self, *fields: Any, timeout: float = 30.0) -> dict[str, Any]:
        assert self.p.stdin is not None
        self.p.stdin.write("\t".join(f if isinstance(f, str) else json.dumps(f) for f in fields) + "\n")
        self.p.stdin.flush()
        return self._next(timeout)

    def ok(self, *fields: Any, timeout: float = 30.0) -> dict[str, Any]:
        r = self(*fields, timeout=timeout)
        assert r["ok"] is True, (fields, r)
        return r

    def fails(self, const: str, *fields: Any, timeout: float = 30.0) -> dict[str, Any]:
        r = self(*fields, timeout=timeout)
        assert r["ok"] is False and r["const"] == const, (fields, r)
        assert r["code_name"] == r["kind"] or const in ("TCA_E_OTHER",), r
        return r

    def quit(self) -> int:
        self.ok("quit")
        return self.p.wait(30)


# -- no central: the contract of the library itself ------------------------------------------

def test_header_declares_every_export_and_states_the_rules(prefix: Path) -> None:
    from tca.tools import capi
    assert capi.header_current(), "include/tca.h is stale: python -m tca.tools.capi --header"
    header = (prefix / "include" / "tca.h").read_text()
    assert header == capi.HEADER.read_text()  # the installed one is the committed one
    for rule in ("Ownership.", "Threads.", "tca_value_free", "tca_string_free", "TAKE", "borrowed",
                 "worker threads", "TCA_E_INVALID_ARGUMENT"):
        assert rule in header, rule
    so = prefix / "lib" / "libtca_c.so"
    assert so.is_symlink() and os.readlink(so) == "libtca_c.so.0"
    nm = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True, check=True).stdout
    exported = {line.split()[-1] for line in nm.splitlines() if line.split()[-1].startswith("tca_")}
    assert len(exported) > 60
    missing = sorted(s for s in exported if f" {s}(" not in header and f"*{s}(" not in header)
    assert not missing, f"exported but not declared in tca.h: {missing}"
    cfg = (prefix / "lib" / "cmake" / "tca" / "tcaConfig.cmake").read_text()
    assert "tca::tca " in cfg and "tca::tca_static" in cfg


def test_pkg_config_alone_builds_a_module(prefix: Path, tmp_path: Path) -> None:
    """tca.h is clean under -Wall -Wextra -Wpedantic -Werror in C99 and C++11; a module
    builds and runs from `pkg-config --cflags --libs tca` alone (the rpath finds the library)."""
    if shutil.which("pkg-config") is None or shutil.which("cc") is None or shutil.which("c++") is None:
        pytest.skip("pkg-config, cc or c++ is missing (bash tools/setup.sh installs them)")
    env = {**os.environ, "PKG_CONFIG_PATH": str(prefix / "lib" / "pkgconfig")}
    flags = subprocess.run(["pkg-config", "--cflags", "--libs", "tca"], env=env, capture_output=True, text=True,
                           check=True).stdout.split()
    # pkg-config's -I makes tca.h a user header: a -Werror build sees every warning in it
    strict = ["-Wall", "-Wextra", "-Wpedantic", "-Wshadow", "-Werror"]
    hdr = tmp_path / "h.c"
    hdr.write_text("#include <tca.h>\nint main(void) { return tca_value_type(NULL) == TCA_NULL ? 0 : 1; }\n")
    incs = [f for f in flags if f.startswith("-I")]
    for cmd in (["cc", "-std=c99", *strict, "-fsyntax-only", str(hdr), *incs],
                ["c++", "-std=c++11", "-x", "c++", *strict, "-fsyntax-only", str(hdr), *incs]):
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0, f"{' '.join(cmd)}:\n{r.stderr[-3000:]}"
    exe = tmp_path / "battery"
    r = subprocess.run(["cc", "-O1", *strict, str(EXAMPLES / "battery.c"), *flags, "-lpthread", "-o", str(exe)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(exe), "--bogus"], capture_output=True, text=True, timeout=10)  # runs (rpath), says usage
    assert r.returncode == 2 and "usage: battery" in r.stderr


def test_format_vectors_byte_for_byte(cbin: Path, asan: Path) -> None:
    for exe, env in ((cbin, {}), (asan, _asan_env())):
        r = subprocess.run([str(exe / "capi_check"), "vectors", str(VECTORS)], capture_output=True, text=True,
                           timeout=120, env={**os.environ, **env})
        assert r.returncode == 0, r.stdout + r.stderr[-6000:]
        assert ", 0 failures" in r.stdout, r.stdout
        assert not any(m in r.stderr for m in SANITIZER_MARKS), r.stderr[-6000:]


def test_bad_arguments_are_invalid_argument_never_a_crash(cbin: Path, asan: Path) -> None:
    for exe, env in ((cbin, {}), (asan, _asan_env())):
        r = subprocess.run([str(exe / "capi_check"), "args"], capture_output=True, text=True, timeout=60,
                           env={**os.environ, **env})
        assert r.returncode == 0 and "args: 0 failures" in r.stdout, r.stdout + r.stderr[-6000:]
        assert not any(m in r.stderr for m in SANITIZER_MARKS), r.stderr[-6000:]


def _valgrind() -> list[str]:
    vg = shutil.which("valgrind")
    assert vg, "valgrind is not installed: bash tools/setup.sh (or apt-get install valgrind)"
    return [vg, "-q", "--error-exitcode=99", "--leak-check=full", "--errors-for-leak-kinds=definite,indirect,possible",
            "--num-callers=40", f"--suppressions={EXAMPLES / 'valgrind.supp'}"]


def test_valgrind_clean(cbin: Path, central: Any, module_factory: Any) -> None:
    """valgrind over the C programs: the library's offline contract, a C client and a C
    handler module against central. No invalid access, no leak (only zenoh's and tokio's
    runtime, which lives until exit, is suppressed: examples/c/valgrind.supp)."""
    for args in (["args"], ["vectors", str(VECTORS)]):
        r = subprocess.run([*_valgrind(), str(cbin / "capi_check"), *args], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, f"valgrind {args}: exit {r.returncode}\n{r.stdout}\n{r.stderr[-6000:]}"
    central.spawn(["-m", "tests.modules_for_tests.adder", "adder"], name="adder")
    procs.wait_for(lambda: procs.central_has(central.address, "add"), 20, "the Python adder")
    session = "\n".join(["query\tadd\t" + json.dumps({"a": 1, "b": 2}), "query\tboom\t" + json.dumps("x"),
                         "bb_set\trobot.v\t0.5", "bb_get\trobot.nosuch", "quit"]) + "\n"
    r = subprocess.run([*_valgrind(), str(cbin / "capi_check"), "client", "vgclient"], input=session,
                       capture_output=True, text=True, timeout=300, env={**os.environ, "TCA_CENTRAL": central.address})
    assert r.returncode == 0, f"valgrind client: exit {r.returncode}\n{r.stdout}\n{r.stderr[-6000:]}"
    outs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [o["ok"] for o in outs] == [True, True, False, True, False, True] and outs[1]["reply"] == 3, outs
    log = central.db.parent / "vgbat.log"
    vg = subprocess.Popen([*_valgrind(), f"--log-file={log}.vg", str(cbin / "battery"), "--name", "vgbat",
                           "--key", "robot.vgbat", "--stdin-eof"], env={**os.environ, "TCA_CENTRAL": central.address},
                          stdin=subprocess.PIPE, stdout=open(log, "ab"), stderr=subprocess.STDOUT,
                          start_new_session=True)
    central.children.append(vg)
    procs.wait_for(lambda: procs.central_has(central.address, "vgbat.recharge"), 60, "the battery under valgrind")
    m = module_factory("vgasker").connect()
    assert m.query("vgbat.level", timeout=20) == 1.0
    m.inform("vgbat.drain", 0.5)
    procs.wait_for(lambda: m.query("vgbat.status", timeout=20)["drains"] == 1, 20, "the drain")
    assert m.wait(m.expand_goal("vgbat.recharge", 0.2), timeout=30)["state"] == "achieved"
    with pytest.raises(HandlerFailed):
        m.query("vgbat.fail", "x", timeout=20)
    vg.send_signal(signal.SIGTERM)
    rc = vg.wait(60)
    report = Path(f"{log}.vg").read_text(errors="replace")
    assert rc == 0, f"valgrind battery: exit {rc}\n{report[-6000:]}\n{log.read_text(errors='replace')[-2000:]}"


# -- through central ----------------------------------------------------------------------------

def test_c_handlers_answer_python_and_rust_clients(asan: Path, rust_bins: Path, central: Any,
                                                   module_factory: Any) -> None:
    log = central.db.parent / "cbat.log"
    bat = _battery(central, asan / "battery", "cbat", "--level", "0.5", env=_asan_env())
    rb = rust.rust_battery(central.address, central.db.parent / "battery.log")
    central.children.append(rb)
    procs.wait_for(lambda: procs.central_has(central.address, "battery.relay"), 30, "the Rust battery")
    m = module_factory("pyside").connect()

    # Python -> C: a query, a struct reply, an inform, a broadcast, a failing handler.
    assert m.query("cbat.level") == 0.5
    st = m.query("cbat.status")
    assert st == {"level": 0.5, "writes": 1, "drains": 0, "charges": 0, "sender": "", "last_error": ""}
    m.inform("cbat.drain", 0.125)
    procs.wait_for(lambda: m.query("cbat.status")["drains"] == 1, 5, "the drain")
    st = m.query("cbat.status")
    assert st["level"] == 0.375 and st["sender"] == "pyside"
    fact = m.bb.get("robot.cbat")
    assert fact.value == 0.375 and fact.writer == "cbat"
    m.broadcast("power.reset", 0.25)
    procs.wait_for(lambda: m.query("cbat.level") == 0.25, 5, "the broadcast")
    with pytest.raises(HandlerFailed, match='cannot do "fly"') as ei:
        m.query("cbat.fail", "fly")
    assert "cbat" in str(ei.value)
    mods = {x["name"]: x for x in m.modules()["modules"]}
    assert mods["cbat"]["lang"] == "c" and mods["cbat"]["pid"] == bat.pid

    # Python -> C goal: two C commands, children of the goal's node, in order.
    root = m.expand_goal("cbat.recharge", 0.25)
    done = m.wait(root, timeout=15)
    assert done["state"] == "achieved" and done["module"] == "cbat"
    kids = m.tree(root)[0]["children"]
    assert [(c["name"], c["class"], c["state"], c["sender"], c["parent"]) for c in kids] == [
        ("cbat.charge", "command", "achieved", "cbat", root)] * 2
    assert m.query("cbat.level") == 0.5 and m.query("cbat.status")["charges"] == 2
    # a C command failing on purpose: task_failed with its message
    cmd = m.execute_command("cbat.charge", -1.0)
    with pytest.raises(TaskFailed, match="cannot charge a negative amount") as failed:
        m.wait(cmd, timeout=10)
    assert failed.value.data == {"amount": -1.0, "level": 0.5}  # what the C handler left in *out
    # the blackboard refuses a C write: the level is kept and the C side reports it
    m.bb.constrain("robot.cbat <= 0.75")
    m.broadcast("power.reset", 0.9)
    procs.wait_for(lambda: m.query("cbat.status")["last_error"] != "", 5, "the refusal")
    assert "inconsistent" in m.query("cbat.status")["last_error"] and m.query("cbat.level") == 0.5

    # Rust -> C: the crate's battery relays a query and delegates a goal to the C module.
    relay = json.loads(m.query("battery.relay", {"msg": "cbat.status", "data": "null"}))
    assert relay["ok"] is True and relay["reply"]["level"] == 0.5, relay
    boom = json.loads(m.query("battery.relay", {"msg": "cbat.fail", "data": json.dumps("swim")}))
    assert boom["ok"] is False and boom["kind"] == "handler_failed" and 'cannot do \\"swim\\"' in json.dumps(boom)
    dele = json.loads(m.query("battery.delegate", {"msg": "cbat.recharge", "data": "0.2"}, timeout=20))
    assert dele["ok"] is True and dele["state"] == "achieved", dele
    assert m.query("cbat.level") == pytest.approx(0.7)
    assert m.query("cbat.status")["charges"] == 4

    # SIGTERM: a clean exit that withdraws from central; the sanitizers saw nothing.
    bat.send_signal(signal.SIGTERM)
    assert bat.wait(15) == 0, log.read_text(errors="replace")[-4000:]
    procs.wait_for(lambda: not procs.central_has(central.address, "cbat.level"), 5, "cbat to be gone")
    with pytest.raises(NoHandler):
        m.query("cbat.level")
    _clean(log)
    assert "cbat stopped" in log.read_text()


def test_c_client_queries_python_and_rust_and_uses_the_blackboard(asan: Path, rust_bins: Path, central: Any,
                                                                  module_factory: Any) -> None:
    central.spawn(["-m", "tests.modules_for_tests.adder", "adder"], name="adder")
    rb = rust.rust_battery(central.address, central.db.parent / "battery.log",
                           ["--level", "0.2", "--time-scale", "0.01"])
    central.children.append(rb)
    procs.wait_for(lambda: procs.central_has(central.address, "add"), 20, "the Python adder")
    procs.wait_for(lambda: procs.central_has(central.address, "battery.recharge_plan"), 30, "the Rust battery")
    news: list[Any] = []
    py = module_factory("pynews")
    py.subscribe("py.news", format="string")(lambda text: news.append(text))
    py.connect()
    log = central.db.parent / "cclient.log"
    c = CClient(asan / "capi_check", central.address, log, env=_asan_env())

    # C -> Python and C -> Rust queries
    assert c.ok("query", "add", {"a": 2, "b": 40})["reply"] == 42
    assert c.ok("query", "battery.level", "")["reply"] == 0.2
    r = c.fails("TCA_E_HANDLER_FAILED", "query", "boom", json.dumps("x"))
    assert r["msg"] == "boom" and r["module"] == "adder" and "cannot handle" in r["message"]
    assert 'message "boom"' in r["message"] and 'module "adder"' in r["message"]
    r = c.fails("TCA_E_UNKNOWN_MESSAGE", "query", "nosuch", "")
    assert r["msg"] == "nosuch" and "nosuch" in r["message"]
    r = c.fails("TCA_E_DATA", "query", "add", {"a": "two", "b": 1})  # refused before sending
    assert "add" in r["message"] and r["module"] == "cclient"
    r = c.fails("TCA_E_TIMEOUT", "query", "slow", 3.0, "0.3", timeout=20)
    assert r["msg"] == "slow"
    # C -> Python inform and broadcast
    c.ok("inform", "note", json.dumps("hello from C"))
    procs.wait_for(lambda: c.ok("query", "notes", "")["reply"] == [1, ["hello from C"]], 5, "the note")
    c.ok("broadcast", "py.news", json.dumps("extra"))
    procs.wait_for(lambda: news == ["extra"], 5, "the broadcast")
    # C -> Rust goal and command, waited for
    node = c.ok("goal", "battery.recharge_plan", 10.0)["node"]
    doc = c.ok("wait", str(node), "20", timeout=30)["doc"]
    assert doc["state"] == "achieved" and doc["name"] == "battery.recharge_plan" and doc["sender"] == "cclient"
    cmd = c.ok("command", "battery.charge", -1.0)["node"]
    r = c.fails("TCA_E_TASK_FAILED", "wait", str(cmd), "20", timeout=30)
    assert "negative duration" in r["message"]
    failed = c.ok("node", str(cmd))["doc"]  # tca_task_node: the failure with the Rust handler's data
    assert failed["state"] == "failed" and failed["failure"]["data"]["seconds"] == -1.0, failed
    r = c.fails("TCA_E_NOT_FOUND", "node", "987654321")
    assert "987654321" in r["message"]

    # the blackboard, with typed errors that name the operation and the module
    fact = c.ok("bb_set", "robot.speed", 0.5)["fact"]
    assert fact["value"] == 0.5 and fact["writer"] == "cclient"
    assert c.ok("bb_get", "robot.speed")["fact"]["value"] == 0.5
    r = c.fails("TCA_E_NOT_FOUND", "bb_get", "robot.nosuch")
    assert r["code"] == 2 and "robot.nosuch" in r["message"] and 'module "cclient"' in r["message"]
    cid = c.ok("bb_constrain", "robot.speed <= 1")["id"]
    assert cid
    r = c.fails("TCA_E_INCONSISTENT", "bb_set", "robot.speed", 1.5)
    assert "robot.speed" in r["message"] and "conflict" in r["message"] and cid in r["message"]
    assert c.ok("bb_get", "robot.speed")["fact"]["value"] == 0.5  # refused: unchanged
    reach = c.ok("bb_constrain", "robot.reach <= 3")["id"]  # a key with no fact: bounded by constraints only
    b = c.ok("bb_bounds", "robot.reach")
    assert b["hi"] == 3.0 and b["lo"] is None
    r = c.fails("TCA_E_PARSE_ERROR", "bb_constrain", "robot.speed <=")
    assert "position" in r["message"]
    c.ok("bb_retract", reach)
    assert c.ok("bb_bounds", "robot.reach")["hi"] is None
    c.ok("bb_retract", cid)
    c.fails("TCA_E_NOT_FOUND", "bb_retract", cid)
    c.ok("bb_delete", "robot.speed")
    assert py.bb.get("hero.battery").writer == "battery"

    assert c.quit() == 0, log.read_text(errors="replace")[-4000:]
    _clean(log)


def test_c_module_killed_mid_query_gives_module_died(cbin: Path, central: Any, module_factory: Any) -> None:
    bat = _battery(central, cbin / "battery", "kbat")
    m = module_factory("asker").connect()
    kill_mid_query(m, bat, central.address, slow="kbat.slow", resource="kbat", handled="kbat.level")


def test_c_module_closes_promptly_with_a_handler_running(cbin: Path, central: Any, module_factory: Any) -> None:
    """SIGTERM while a C handler runs: tca_module_run returns only after the callback did
    (no callback runs after it), and the callback sees tca_handler_killed() and gives up,
    so the module exits at once (clean, code 0) and the requester gets the callback's
    own answer (the module withdraws only then)."""
    bat = _battery(central, cbin / "battery", "tbat")
    m = module_factory("asker").connect()
    pending = m.query_async("tbat.slow", 30.0, timeout=20.0)
    procs.wait_for(lambda: resources(m)["tbat"]["in_use"] >= 1, 5, "tbat.slow to be running")
    t0 = time.monotonic()
    bat.send_signal(signal.SIGTERM)
    assert bat.wait(10) == 0
    assert time.monotonic() - t0 < 5.0
    # the callback was waited for while the module was still connected: its own answer
    with pytest.raises(HandlerFailed, match="the battery is closing"):
        pending.result(10.0)
    log = (central.db.parent / "tbat.log").read_text(errors="replace")
    assert "tbat stopped" in log and "still running" not in log, log


def test_c_bench_handler_and_the_static_library(cbin: Path, central: Any, module_factory: Any) -> None:
    from tca.tools import capi
    p = capi.c_bench_handler(central.address, central.db.parent / "bench-handler.log")
    central.children.append(p)
    sbat = _battery(central, cbin / "battery_static", "sbat")
    procs.wait_for(lambda: procs.central_has(central.address, "bench.echo"), 20, "the C bench handler")
    m = module_factory("bench-client").connect()
    check_bench_handler(m)
    # the statically linked battery works the same
    assert m.query("sbat.level") == 1.0
    # SIGTERM and stdin EOF: clean exits that unregister.
    p.send_signal(signal.SIGTERM)
    assert p.wait(5) == 0
    assert sbat.stdin is not None
    sbat.stdin.close()
    assert sbat.wait(5) == 0
    procs.wait_for(lambda: not procs.central_has(central.address, "bench.echo"), 5, "bench-handler to be gone")
    procs.wait_for(lambda: not procs.central_has(central.address, "sbat.level"), 5, "sbat to be gone")


def test_c_modules_log_in_at_a_secured_central(cbin: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Credentials (PROTOCOL.md §14) through the C API ($TCA_USER / $TCA_PASSWORD when
    tca_module_new gets NULL): the C battery and the C client log in, register with their
    password proof, are held to their bb_write patterns (TCA_E_DENIED, naming the module),
    and a wrong password fails at connect, saying why."""
    pw = {u: secrets.token_hex(8) for u in ("operator", "cmod")}
    cfg = tmp_path / "tca.toml"
    cfg.write_text(f"""
[access]
[access.modules.operator]
password = "{pw['operator']}"
names = ["operator", "tca-cli-*"]
bb_write = ["**"]
[access.modules.cmod]
password = "{pw['cmod']}"
names = ["cmod", "cmod-*"]
bb_write = ["robot.c.**"]
messages = ["power.reset"]
""")
    monkeypatch.setenv("TCA_USER", "operator")  # the probes of tools/procs and the Python module
    monkeypatch.setenv("TCA_PASSWORD", pw["operator"])
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp_path / "central.db", log=tmp_path / "central.log",
                                  extra=["--config", str(cfg)])
    started: list[subprocess.Popen] = [central]
    try:
        creds = {"TCA_USER": "cmod", "TCA_PASSWORD": pw["cmod"]}
        bat = _start(cbin / "battery", address, tmp_path / "cmod.log", "--name", "cmod", "--key", "robot.c.level",
                     "--stdin-eof", env=creds)
        started.append(bat)
        procs.wait_for(lambda: procs.central_has(address, "cmod.level"), 30, "the C battery to log in and register")
        with Module("operator", connect=address) as m:
            assert m.query("cmod.level") == 1.0
            assert m.bb.get("robot.c.level").writer == "cmod"
        c = CClient(cbin / "capi_check", address, tmp_path / "cclient.log", name="cmod-client", env=creds)
        started.append(c.p)
        assert c.ok("bb_set", "robot.c.speed", 0.5)["fact"]["writer"] == "cmod-client"
        r = c.fails("TCA_E_DENIED", "bb_set", "robot.other", 0.5)
        assert r["module"] == "cmod-client" and "robot.other" in r["message"], r
        assert c.ok("query", "cmod.level", "")["reply"] == 1.0
        assert c.quit() == 0
        bad = subprocess.run([str(cbin / "capi_check"), "client", "cmod-x"], input="quit\n", capture_output=True,
                             text=True, timeout=30, env={**os.environ, "TCA_CENTRAL": address, "TCA_USER": "cmod",
                                                         "TCA_PASSWORD": "wrong", "TCA_CONNECT_TIMEOUT": "5"})
        assert bad.returncode == 1 and "ready" not in bad.stdout, bad
        assert "not_connected" in bad.stderr and 'refused the credentials of user "cmod"' in bad.stderr, bad.stderr
        bat.send_signal(signal.SIGTERM)
        assert bat.wait(10) == 0
    finally:
        for p in reversed(started):
            procs.stop(p)
        procs.close_probes()
