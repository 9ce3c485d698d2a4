"""`make demo`'s C and C++ section: modules in the languages most robot code is written in.

The C API (modules/capi) is built and installed into a prefix as a packaged library would
be (:mod:`tca.tools.capi`); the C battery and the C++ range sensor are built with CMake
against it, exactly as a user builds them, and answer a Python operator through a central
of their own (its own port and SQLite file, so their module names do not clash with the
demo's Python modules).
"""
from __future__ import annotations

import subprocess
from pathlib import Path

from tca.errors import HandlerFailed, TaskFailed
from tca.sdk import Module
from tca.tools import procs

__all__ = ["native_modules"]

CPP_EXAMPLES = procs.REPO / "modules" / "capi" / "examples" / "cpp"


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as f:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def native_modules(out: Path) -> None:
    """Build the C API and the examples (cached after the first time), run them, query them."""
    from tca.tools import capi, rust

    out.mkdir(parents=True, exist_ok=True)
    print("building the C API (libtca_c, tca.h, tca.hpp) and the examples with CMake; "
          "the first time compiles the Rust crate under it (a few minutes)", flush=True)
    try:
        prefix = capi.install()
        c_bin = capi.c_examples("release", prefix)
        cpp_bin = capi.cmake_build(CPP_EXAMPLES, capi.build_dir("examples-cpp-release"), prefix,
                                   build_type="Release")
    except (rust.CargoMissing, capi.CMakeMissing, RuntimeError) as e:
        print(f"skipped: the C API could not be built here: {str(e)[:300]}")
        return
    print(f"installed into {prefix} (pkg-config --cflags --libs tca, or CMake find_package(tca CONFIG))")

    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    db = out / "native.db"
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    started: list[subprocess.Popen] = [procs.start_central(port, db, log=out / "central.log")]
    try:
        started.append(_start([str(c_bin / "battery"), "--connect", address, "--key", "demo.battery"],
                              out / "battery-c.log"))
        started.append(_start([str(cpp_bin / "range_sensor"), address], out / "range_sensor-cpp.log"))
        procs.wait_for(lambda: procs.central_has(address, "battery.level") and procs.central_has(address, "range"),
                       30, "the C battery and the C++ range sensor to register")
        print(f"central on {address}; battery (C, {c_bin / 'battery'}) and ranger (C++, "
              f"{cpp_bin / 'range_sensor'}) joined")
        with Module("operator", connect=address) as m:
            print(f"operator -> C++ ranger: range to (3, 4) = {m.query('range', {'x': 3.0, 'y': 4.0})}")
            scan = m.query("scan", {"n": 5})
            print(f"operator -> C++ ranger: scan n=5 -> {list(scan['ranges'])} (a numeric array, no copies in C++)")
            m.inform("battery.drain", 0.25)
            print("operator informs the C battery battery.drain 0.25")
            procs.wait_for(lambda: m.query("battery.level") < 1.0, 5, "the drain to land")
            print(f"operator -> C battery: battery.level = {m.query('battery.level')}; "
                  f"the blackboard's demo.battery = {m.bb.get('demo.battery').value}")
            st = m.query("battery.status")
            print(f"operator -> C battery: battery.status (a struct) = {dict(st)}")
            try:
                m.query("range.fail", "no reason")
            except HandlerFailed as e:
                print(f"a C++ handler that throws is a typed error for Python: HandlerFailed: {e}")
            cmd = m.execute_command("battery.charge", -0.5)
            try:
                m.wait(cmd, timeout=10)
            except TaskFailed as e:
                print(f"a C command failing on purpose: TaskFailed {e.reason!r}, with the C handler's data {e.data}")
            langs = {x["name"]: x["lang"] for x in m.modules()["modules"]}
            print("central's module list, by language: " + ", ".join(f"{n} ({lang})" for n, lang in sorted(langs.items())))
    finally:
        for p in reversed(started):
            procs.stop(p)
        procs.close_probes()
