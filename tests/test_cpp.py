"""C++ modules: the header-only wrapper modules/capi/include/tca.hpp over the C API.

The C API is built and installed into a prefix by tools/capi.py (once per session); the
C++ examples (modules/capi/examples/cpp) are then built with CMake against that prefix,
as a user builds them (find_package(tca CONFIG), target tca::tca), with
-fsanitize=address,undefined, and run against a real central on a free port:

* the value API alone (builders, readers, spans, ownership, the codec): `asker --values`;
* a Python client and a Rust client (the crate's battery relays) query the C++
  range sensor; a handler that throws is handler_failed for them; a C++ command handler
  that throws tca::TaskFailed fails its node (task_failed); a C++ goal handler expands
  into C++ commands;
* the C++ asker queries a Python handler, a Rust handler and the C++ one, and the
  blackboard, with typed exceptions (a nested call's error keeps its kind through a
  C++ handler);
* the C++ module killed mid-query gives the Python requester ModuleDied, and a Rust
  handler killed mid-query gives the C++ requester tca::ModuleDied; SIGTERM while a C++
  handler runs is a clean exit;
* the same sources build with `pkg-config --cflags --libs tca` alone, and the installed
  headers compile under -Wall -Wextra -Wpedantic -Werror as pkg-config includes them.

Every sanitized program must exit cleanly with no AddressSanitizer, LeakSanitizer or
UndefinedBehaviorSanitizer report. Skipped only when cargo, cmake, pkg-config or a C++
compiler is missing.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tca.errors import HandlerFailed, ModuleDied, NoHandler, TaskFailed
from tca.tools import procs, rust

from handler_checks import kill_mid_query, resources

EXAMPLES = procs.REPO / "modules" / "capi" / "examples" / "cpp"
SUPPRESSIONS = EXAMPLES / "lsan.supp"
SANITIZER_MARKS = ("ERROR: AddressSanitizer", "ERROR: LeakSanitizer", "runtime error:",
                   "SUMMARY: UndefinedBehaviorSanitizer", "SUMMARY: AddressSanitizer")


def _need_tools() -> None:
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed (apt-get install cmake): the C++ examples cannot be built")
    try:
        rust.cargo()
    except rust.CargoMissing as e:
        pytest.skip(str(e))


@pytest.fixture(scope="session")
def prefix() -> Path:
    """The C API built and installed (lib/, include/, pkg-config and CMake package files)."""
    _need_tools()
    from tca.tools import capi
    return Path(capi.install())


@pytest.fixture(scope="session")
def rust_bins() -> Path:
    _need_tools()
    return rust.build(release=True)


@pytest.fixture(scope="session")
def cpp_bins(prefix: Path) -> Path:
    """range_sensor and asker, built with CMake against the prefix, sanitized."""
    from tca.tools import capi
    out = capi.cmake_build(EXAMPLES, capi.build_dir("examples-cpp-asan"), prefix, defines=["TCA_SANITIZE=ON"])
    for prog in ("range_sensor", "asker"):
        assert b"__asan_init" in (out / prog).read_bytes(), f"{prog} was not built with AddressSanitizer"
    return out


def _san_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ASAN_OPTIONS"] = "detect_leaks=1:abort_on_error=0:halt_on_error=1:exitcode=86"
    env["LSAN_OPTIONS"] = f"suppressions={SUPPRESSIONS}:print_suppressions=0:exitcode=87"
    env["UBSAN_OPTIONS"] = "print_stacktrace=1:halt_on_error=1:exitcode=88"
    env.pop("LD_PRELOAD", None)
    return env


def _start(bins: Path, prog: str, central: Any, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    log = central.db.parent / f"{prog}.log"
    e = _san_env()
    e.update(env or {})
    with open(log, "ab") as out:
        p = subprocess.Popen([str(bins / prog), central.address, *args], env=e, stdin=subprocess.DEVNULL,
                             stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    central.children.append(p)  # stopped with the central fixture, also on failure
    return p


def _log(central: Any, name: str) -> str:
    f = central.db.parent / f"{name}.log"
    return f.read_text(errors="replace") if f.exists() else ""


def _assert_clean(text: str, what: str) -> None:
    bad = [m for m in SANITIZER_MARKS if m in text]
    assert not bad, f"{what}: sanitizer reports {bad}:\n{text[-6000:]}"


def _start_ranger(cpp_bins: Path, central: Any) -> subprocess.Popen:
    p = _start(cpp_bins, "range_sensor", central)
    # it prints this once registered and ranger.ready is written
    procs.wait_for(lambda: p.poll() is not None or "range_sensor: serving as ranger" in _log(central, "range_sensor"),
                   30, "the C++ range sensor to register")
    assert p.poll() is None, f"range_sensor exited with {p.returncode}:\n{_log(central, 'range_sensor')}"
    return p


def _start_battery(central: Any) -> subprocess.Popen:
    p = rust.rust_battery(central.address, central.db.parent / "battery.log")
    central.children.append(p)
    procs.wait_for(lambda: procs.central_has(central.address, "battery.level"), 20,
                   "the Rust battery module to register")
    return p


def _checks(out: str) -> list[dict[str, Any]]:
    return [json.loads(x) for x in out.splitlines() if x.startswith("{")]


def test_cpp_values_without_central(cpp_bins):
    """Builders, readers, spans, clone/move, JSON and the codec: no central needed."""
    r = subprocess.run([str(cpp_bins / "asker"), "--values"], env=_san_env(), capture_output=True, text=True,
                       timeout=60)
    lines = _checks(r.stdout)
    failed = [x for x in lines if x.get("ok") is False]
    assert not failed, f"value checks failed: {failed}\n{r.stderr[-4000:]}"
    names = {x["check"] for x in lines if "check" in x}
    assert {"value struct", "value clone is deep", "span of doubles", "int32 span", "wrong type",
            "codec round trip", "codec refuses a misfit"} <= names, names
    assert lines[-1] == {"done": True, "failures": 0} and r.returncode == 0, (r.returncode, r.stderr[-4000:])
    _assert_clean(r.stderr, "asker --values")


def test_cpp_handlers_answer_python_and_rust_clients(cpp_bins, rust_bins, central, module_factory):
    ranger = _start_ranger(cpp_bins, central)
    m = module_factory("pyside").connect()

    # Python -> C++
    assert m.query("range", {"x": 3.0, "y": 4.0}) == 5.0
    assert m.query("scan", {"n": 3}) == {"n": 3, "ranges": [1.0, 2.0, 3.0]}
    assert m.query("scan", {"n": 0}) == {"n": 0, "ranges": []}
    assert m.query("scan.sum", {"n": 3, "ranges": [0.5, 1.5, 2.0]}) == 4.0
    assert m.query("scan.first", {"n": 2, "ranges": [7.5, 1.0]}) == 7.5
    with pytest.raises(HandlerFailed, match="out of range"):  # tca::InvalidArgument of an empty array
        m.query("scan.first", {"n": 0, "ranges": []})
    assert m.query("range.quick", {"x": 8.0, "y": 15.0}) == 17.0  # an inline handler
    assert m.query("range.read", 0.0) == (1.0, 0.0)  # a tuple struct {float, float}
    with pytest.raises(HandlerFailed, match="cannot range wall") as ei:
        m.query("range.fail", "wall")
    assert "ranger" in str(ei.value) or getattr(ei.value, "module", "") == "ranger"
    with pytest.raises(HandlerFailed, match="n must be >= 0"):  # a std::invalid_argument
        m.query("scan", {"n": -1})
    assert m.query("range", {"x": 6.0, "y": 8.0}) == 10.0  # a throwing handler leaves the module serving
    fact = m.bb.get("ranger.ready")
    assert fact.value is True and fact.writer == "ranger"
    for i in range(3):
        m.inform("range.note", f"note {i}")
    procs.wait_for(lambda: m.query("range.notes") == 3, 5, "the three informs to be handled")
    mods = {x["name"]: x for x in m.modules()["modules"]}
    assert mods["ranger"]["pid"] == ranger.pid

    # A C++ command handler: done, or failed on purpose by throwing tca::TaskFailed.
    ok = m.execute_command("range.calibrate", 0.25)
    assert m.wait(ok, timeout=10)["state"] == "achieved"
    assert m.bb.get("ranger.offset").value == 0.25
    bad = m.execute_command("range.calibrate", -1.0)
    with pytest.raises(TaskFailed, match="negative offset") as failed:
        m.wait(bad, timeout=10)
    assert failed.value.data == {"offset": -1.0}  # what the C++ handler's TaskFailed carried
    node = m.tree(bad)[0]
    assert node["state"] == "failed" and node["failure"]["kind"] == "task_failed", node
    # A C++ goal handler expands into two C++ commands (children of its node, in sequence).
    survey = m.expand_goal("range.survey", 0.5)
    assert m.wait(survey, timeout=10)["state"] == "achieved"
    tree = m.tree(survey)[0]
    assert [(c["name"], c["state"]) for c in tree["children"]] == [("range.calibrate", "achieved")] * 2, tree
    assert m.bb.get("ranger.offset").value == 0.25
    assert m.query("range.whoami") == "pyside"  # tca::this_handler::sender()
    m.broadcast("range.beacon", "hello")
    procs.wait_for(lambda: m.query("range.beacons") == 1, 5, "the broadcast to reach the C++ module")

    # Rust -> C++: the crate's battery relays queries to whichever module handles them.
    _start_battery(central)

    def relay(msg: str, data: Any) -> dict:
        return json.loads(m.query("battery.relay", {"msg": msg, "data": json.dumps(data)}))
    assert relay("range", {"x": 5.0, "y": 12.0}) == {"ok": True, "reply": 13.0}
    assert relay("scan", {"n": 2}) == {"ok": True, "reply": {"n": 2, "ranges": [1.0, 2.0]}}
    boom = relay("range.fail", "door")
    assert boom["ok"] is False and boom["kind"] == "handler_failed" and "cannot range door" in boom["message"], boom

    # SIGTERM: a clean exit (code 0) that unregisters, with nothing for the sanitizers to say.
    ranger.send_signal(signal.SIGTERM)
    assert ranger.wait(10) == 0, _log(central, "range_sensor")
    procs.wait_for(lambda: not procs.central_has(central.address, "range"), 5, "ranger to be gone")
    _assert_clean(_log(central, "range_sensor"), "range_sensor")


def test_cpp_client_asks_python_rust_and_cpp(cpp_bins, rust_bins, central, module_factory):
    central.spawn(["-m", "tests.modules_for_tests.adder", "adder"], name="adder")
    procs.wait_for(lambda: procs.central_has(central.address, "notes"), 20, "the Python adder to register")
    _start_battery(central)
    ranger = _start_ranger(cpp_bins, central)
    r = subprocess.run([str(cpp_bins / "asker"), central.address], env={**_san_env(), "ASKER_RANGER": "1"},
                       capture_output=True, text=True, timeout=120)
    lines = _checks(r.stdout)
    failed = [x for x in lines if x.get("ok") is False]
    assert not failed, f"asker checks failed: {failed}\n{r.stderr[-4000:]}"
    names = {x["check"] for x in lines if "check" in x}
    assert {"python add", "python boom is handler_failed", "python slow times out", "rust battery.level",
            "c++ range", "c++ queries from 4 threads", "c++ scan span", "c++ scan.sum", "c++ handler that throws",
            "c++ relays to rust", "c++ handler passes a nested timeout on", "c++ sees the sender",
            "c++ goal achieved", "c++ command fails on purpose", "c++ failure carries data", "c++ broadcast reached c++", "bb request",
            "bb refused write", "bb bounds", "bb missing key", "closed"} <= names, names
    assert lines[-1] == {"done": True, "failures": 0}
    assert r.returncode == 0, r.stderr[-4000:]
    _assert_clean(r.stderr, "asker")
    # the inform reached the Python handler (after `slow`, which the asker gave up on, ends)
    m = module_factory("pycheck").connect()
    assert m.query("notes", timeout=10) == (1, ["from c++"])
    langs = {x["name"]: x["lang"] for x in m.modules()["modules"]}
    assert langs["ranger"] == "c++" and langs["adder"] == "python", langs  # tca.hpp registers as C++, not C
    # m.stop() from inside a handler: the module answers, run() returns, main exits 0
    assert m.query("range.shutdown") is True
    assert ranger.wait(10) == 0, _log(central, "range_sensor")
    _assert_clean(_log(central, "range_sensor"), "range_sensor")


def test_cpp_module_killed_mid_query_gives_module_died(cpp_bins, central, module_factory):
    ranger = _start_ranger(cpp_bins, central)
    m = module_factory("waiter").connect()
    kill_mid_query(m, ranger, central.address, slow="range.slow", resource="ranger", handled="range")
    with pytest.raises(NoHandler):
        m.query("range", {"x": 1.0, "y": 1.0})


def test_cpp_handlers_on_a_resource_of_their_own(cpp_bins, central, module_factory):
    """tca::Module::handle_on: range.sweep runs on resource `laser` (capacity 1): a second
    sweep waits in central's queue while the module's own resource goes on serving."""
    ranger = _start_ranger(cpp_bins, central)
    m = module_factory("sweeper").connect()
    assert m.describe("range.sweep")["resources"] == {"ranger": "laser"}
    first, second = (m.query_async("range.sweep", 0.6, timeout=20.0) for _ in range(2))

    procs.wait_for(lambda: resources(m)["laser"]["in_use"] == 1 and resources(m)["laser"]["queued"] == 1, 5,
                   "one sweep running, one queued")
    assert resources(m)["laser"]["capacity"] == 1
    assert m.query("range", {"x": 3.0, "y": 4.0}) == 5.0  # the module's own resource is free
    assert (first.result(10.0), second.result(10.0)) == (0.6, 0.6)
    ranger.send_signal(signal.SIGTERM)
    assert ranger.wait(10) == 0, _log(central, "range_sensor")


def test_cpp_requester_gets_module_died(cpp_bins, rust_bins, central, module_factory):
    """The reverse: a C++ requester whose (Rust) handler is killed mid-query catches tca::ModuleDied."""
    battery = _start_battery(central)
    m = module_factory("watcher").connect()
    asker = _start(cpp_bins, "asker", central, "--ask", "battery.slow", "30.0", "20.0")

    procs.wait_for(lambda: asker.poll() is not None or resources(m)["battery"]["in_use"] >= 1, 10,
                   "battery.slow to be running")
    assert asker.poll() is None, _log(central, "asker")
    os.killpg(battery.pid, signal.SIGKILL)
    assert asker.wait(10) == 0, _log(central, "asker")
    out = _log(central, "asker")
    caught = [json.loads(x) for x in out.splitlines() if x.startswith('{"caught"')]
    assert caught == [{"caught": "ModuleDied", "kind": "module_died", "module": "battery", "msg": "battery.slow"}], out
    _assert_clean(out, "asker --ask")


def _pkg_config_flags(prefix: Path) -> list[str]:
    if shutil.which("pkg-config") is None:
        pytest.skip("pkg-config is not installed")
    env = {**os.environ, "PKG_CONFIG_PATH": str(prefix / "lib" / "pkgconfig")}
    flags = subprocess.run(["pkg-config", "--cflags", "--libs", "tca"], env=env, capture_output=True, text=True)
    assert flags.returncode == 0, flags.stderr
    return flags.stdout.split()


def _cxx() -> str:
    cxx = shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    return cxx


def test_cpp_examples_build_with_pkg_config_alone(prefix, tmp_path):
    """A user without CMake: c++ -std=c++17 x.cpp $(pkg-config --cflags --libs tca)."""
    exe = tmp_path / "range_sensor"
    cmd = ["nice", "-n", "15", _cxx(), "-std=c++17", "-Wall", str(EXAMPLES / "range_sensor.cpp"), "-o", str(exe),
           *_pkg_config_flags(prefix)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{' '.join(cmd)}:\n{r.stderr[-4000:]}"
    # it loads the installed library (the rpath of tca.pc) and says why it cannot connect:
    # nothing listens there
    port = procs.free_port()
    run_env = {**os.environ, "TCA_CONNECT_TIMEOUT": "0.5"}
    run_env.pop("LD_LIBRARY_PATH", None)
    r = subprocess.run([str(exe), f"tcp/127.0.0.1:{port}"], env=run_env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "not_connected" in r.stderr and f"127.0.0.1:{port}" in r.stderr, r.stderr


def test_cpp_module_stopped_while_a_handler_runs(cpp_bins, central, module_factory):
    """SIGTERM while a C++ handler runs: the module closes once the handler returned (its
    lambdas live until the module is freed), exits 0, and the sanitizers have nothing to say."""
    ranger = _start_ranger(cpp_bins, central)
    m = module_factory("stopper").connect()
    pending = m.query_async("range.slow", 0.5, timeout=10.0)

    procs.wait_for(lambda: resources(m)["ranger"]["in_use"] >= 1, 5, "range.slow to be running")
    ranger.send_signal(signal.SIGTERM)
    assert ranger.wait(15) == 0, _log(central, "range_sensor")
    _assert_clean(_log(central, "range_sensor"), "range_sensor")
    # The requester hears of it at once either way: the reply if it was sent before the
    # module withdrew, else module_died (what the C API does today: close withdraws first).
    try:
        assert pending.result(10.0) == 0.5
    except ModuleDied:
        pass


def test_cpp_headers_compile_without_warnings(prefix, tmp_path):
    """tca.h and tca.hpp under -Wall -Wextra -Wpedantic -Werror as pkg-config includes them.

    pkg-config's -I makes the installed headers user headers (CMake's imported target makes
    them system headers, which hides their warnings), so a user building with -Werror sees
    every warning in them. Known failure (C API side, 2026-12-22): line 3 of tca.h, from the
    `header` text of modules/capi/cbindgen.toml, says `modules/capi/src/*.rs` inside the
    block comment, and `/*` within a comment is -Wcomment (in -Wall): a -Werror build of any
    program including tca.h fails. The fix is in cbindgen.toml's header (no `/*` in it).
    """
    src = tmp_path / "headers.cpp"
    src.write_text("#include <tca.hpp>\nint main() { tca::Value v{{\"x\", 1.0}}; return v[\"x\"].as<int>() - 1; }\n")
    flags = [f for f in _pkg_config_flags(prefix) if f.startswith("-I")]
    cmd = [_cxx(), "-std=c++17", "-Wall", "-Wextra", "-Wpedantic", "-Wshadow", "-Wconversion", "-Werror",
           "-fsyntax-only", str(src), *flags]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{' '.join(cmd)}:\n{r.stderr[-4000:]}"
