"""The C API of tca (modules/capi): build it, install it into a prefix, build C programs on it.

    from tca.tools import capi
    lib_dir = capi.build()                 # cargo build --release of modules/capi, cached
    prefix = capi.install()                # lib/, include/, pkg-config and CMake package files
    bin_dir = capi.cmake_build(capi.EXAMPLES_C, build_dir, prefix)   # as a user builds
    p = capi.c_bench_handler("tcp/127.0.0.1:7447", "handler.log")

:func:`build` compiles the crate into the same target directory as tools/rust.py
(``$TCA_CARGO_TARGET``, default ``~/.cache/tca/rust-target``), so zenoh compiled for the
Rust module crate is reused. Its build script regenerates ``include/tca.h`` (cbindgen).

:func:`install` lays out a prefix (default ``~/.cache/tca/capi/prefix``) the way a
packaged library would be installed::

    lib/libtca_c.so.0            the shared library (soname libtca_c.so.0)
    lib/libtca_c.so -> libtca_c.so.0
    lib/libtca_c.a               the static library (link with -lpthread -ldl -lm)
    include/tca.h                the C header (and include/tca.hpp, the C++ wrapper, if present)
    lib/pkgconfig/tca.pc         pkg-config --cflags --libs tca
    lib/cmake/tca/tcaConfig.cmake, tcaConfigVersion.cmake
                                 find_package(tca CONFIG) -> tca::tca (shared), tca::tca_static

A file is only written when its content changed, so a CMake build against the prefix is not
redone for nothing. ``python -m tca.tools.capi [--prefix P]`` builds, installs and prints the prefix.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator, Sequence

from tca.tools import rust

__all__ = ["CRATE", "HEADER", "HEADER_CPP", "EXAMPLES_C", "VERSION", "SONAME", "STATIC_LIBS", "CMakeMissing",
           "default_prefix", "build", "install", "cmake", "cmake_build", "c_examples", "c_bench_handler", "main"]

REPO = Path(__file__).resolve().parent.parent
CRATE = REPO / "modules" / "capi"
HEADER = CRATE / "include" / "tca.h"
HEADER_CPP = CRATE / "include" / "tca.hpp"
EXAMPLES_C = CRATE / "examples" / "c"
SONAME = "libtca_c.so.0"
# what a program linking libtca_c.a needs beside it (rustc --print native-static-libs, glibc)
STATIC_LIBS = ("pthread", "dl", "m")


def _version() -> str:
    m = re.search(r'^version\s*=\s*"([^"]+)"', (CRATE / "Cargo.toml").read_text(), re.M)
    return m.group(1) if m else "0.0.0"


VERSION = _version()

_built: dict[bool, Path] = {}
_examples: dict[tuple[str, str], Path] = {}


class CMakeMissing(RuntimeError):
    """cmake is not installed (or not on PATH)."""


def default_prefix() -> Path:
    """Where :func:`install` installs by default: $TCA_CAPI_PREFIX, else ~/.cache/tca/capi/prefix."""
    env = os.environ.get("TCA_CAPI_PREFIX", "")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "tca" / "capi" / "prefix"


def build(release: bool = True) -> Path:
    """``cargo build`` modules/capi (``--release`` by default) into the shared target and
    return the directory holding libtca_c.so and libtca_c.a. Cached per process; cargo's
    progress goes to stderr. :class:`tca.tools.rust.CargoMissing` without cargo."""
    if release in _built:
        return _built[release]
    exe = rust.cargo()
    tdir = rust.target_dir()
    tdir.mkdir(parents=True, exist_ok=True)
    out = tdir / ("release" if release else "debug")
    first = not (out / "libtca_c.so").exists()
    print(f"tca: building the C API {CRATE} into {tdir}"
          + (" (first build: may compile zenoh, several minutes)" if first else ""), file=sys.stderr, flush=True)
    t0 = time.monotonic()
    cmd = [exe, "build", "--locked", *(["--release"] if release else [])]
    r = subprocess.run(cmd, cwd=CRATE, env=rust.cargo_env(), stdout=sys.stderr, stderr=sys.stderr)
    if r.returncode != 0:
        raise RuntimeError(f"`{' '.join(cmd[1:])}` in {CRATE} failed with exit code {r.returncode} "
                           "(see cargo's messages above)")
    for f in ("libtca_c.so", "libtca_c.a"):
        if not (out / f).is_file():
            raise FileNotFoundError(f"cargo built {CRATE} but {out / f} is missing")
    print(f"tca: C API built in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    _built[release] = out
    return out


def _put(dst: Path, data: bytes, mode: int = 0o644) -> bool:
    """Write ``data`` to ``dst`` unless it already holds exactly that (atomically); True if written."""
    if dst.is_file() and not dst.is_symlink() and dst.read_bytes() == data:
        return False
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.chmod(mode)
    os.replace(tmp, dst)
    return True


def _link(dst: Path, target: str) -> bool:
    if dst.is_symlink() and os.readlink(dst) == target:
        return False
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.symlink_to(target)
    return True


@contextlib.contextmanager
def _locked(prefix: Path) -> Iterator[None]:
    """One installer at a time per prefix (tests may run in parallel processes)."""
    prefix.mkdir(parents=True, exist_ok=True)
    with open(prefix / ".install.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _pc(prefix: Path) -> str:
    return f"""# tca: the C API of the Task Control Architecture (installed by tools/capi.py)
prefix={prefix}
libdir=${{prefix}}/lib
includedir=${{prefix}}/include

Name: tca
Description: C API of tca modules (connect to central, handle and send messages, the blackboard)
Version: {VERSION}
Libs: -L${{libdir}} -Wl,-rpath,${{libdir}} -ltca_c
Libs.private: {' '.join('-l' + x for x in STATIC_LIBS)}
Cflags: -I${{includedir}}
"""


def _cmake_config() -> str:
    static = ";".join(STATIC_LIBS)
    return f"""# tcaConfig.cmake -- find_package(tca CONFIG): the C API of tca (installed by tools/capi.py).
#   tca::tca         the shared library libtca_c.so (+ include/tca.h, include/tca.hpp)
#   tca::tca_static  the static library libtca_c.a (brings -lpthread -ldl -lm)
get_filename_component(_tca_prefix "${{CMAKE_CURRENT_LIST_DIR}}/../../.." ABSOLUTE)
set(tca_VERSION "{VERSION}")
set(tca_INCLUDE_DIRS "${{_tca_prefix}}/include")
if(NOT TARGET tca::tca)
  add_library(tca::tca SHARED IMPORTED)
  set_target_properties(tca::tca PROPERTIES
    IMPORTED_LOCATION "${{_tca_prefix}}/lib/{SONAME}"
    IMPORTED_SONAME "{SONAME}"
    INTERFACE_INCLUDE_DIRECTORIES "${{_tca_prefix}}/include")
endif()
if(NOT TARGET tca::tca_static)
  add_library(tca::tca_static STATIC IMPORTED)
  set_target_properties(tca::tca_static PROPERTIES
    IMPORTED_LOCATION "${{_tca_prefix}}/lib/libtca_c.a"
    IMPORTED_LINK_INTERFACE_LANGUAGES "C"
    INTERFACE_INCLUDE_DIRECTORIES "${{_tca_prefix}}/include"
    INTERFACE_LINK_LIBRARIES "{static}")
endif()
set(tca_LIBRARIES tca::tca)
set(tca_FOUND TRUE)
unset(_tca_prefix)
"""


def _cmake_version() -> str:
    major = VERSION.split(".")[0]
    return f"""# tcaConfigVersion.cmake: the installed tca is {VERSION}; compatible with requests of the same
# major version that are not newer.
set(PACKAGE_VERSION "{VERSION}")
if(PACKAGE_FIND_VERSION VERSION_GREATER PACKAGE_VERSION)
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
elseif(NOT PACKAGE_FIND_VERSION_MAJOR STREQUAL "" AND NOT PACKAGE_FIND_VERSION_MAJOR STREQUAL "{major}")
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
else()
  set(PACKAGE_VERSION_COMPATIBLE TRUE)
  if(PACKAGE_FIND_VERSION STREQUAL PACKAGE_VERSION)
    set(PACKAGE_VERSION_EXACT TRUE)
  endif()
endif()
if(NOT CMAKE_SIZEOF_VOID_P STREQUAL "" AND NOT CMAKE_SIZEOF_VOID_P STREQUAL "8")
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
  set(PACKAGE_VERSION_UNSUITABLE TRUE)
endif()
"""


def install(prefix: str | os.PathLike | None = None) -> Path:
    """Build (:func:`build`), then install the libraries, the headers, ``tca.pc`` and the
    CMake package into ``prefix`` (default :func:`default_prefix`); returns the prefix
    (absolute). Only files whose content changed are written."""
    lib_src = build()
    pre = Path(prefix).expanduser().resolve() if prefix is not None else default_prefix().resolve()
    with _locked(pre):
        lib, inc = pre / "lib", pre / "include"
        changed = [
            _put(lib / SONAME, (lib_src / "libtca_c.so").read_bytes(), 0o755),
            _link(lib / "libtca_c.so", SONAME),
            _put(lib / "libtca_c.a", (lib_src / "libtca_c.a").read_bytes()),
            _put(inc / "tca.h", HEADER.read_bytes()),
            _put(lib / "pkgconfig" / "tca.pc", _pc(pre).encode()),
            _put(lib / "cmake" / "tca" / "tcaConfig.cmake", _cmake_config().encode()),
            _put(lib / "cmake" / "tca" / "tcaConfigVersion.cmake", _cmake_version().encode()),
        ]
        if HEADER_CPP.is_file():
            changed.append(_put(inc / "tca.hpp", HEADER_CPP.read_bytes()))
        elif (inc / "tca.hpp").exists():
            (inc / "tca.hpp").unlink()
            changed.append(True)
    if any(changed):
        print(f"tca: C API installed into {pre}", file=sys.stderr, flush=True)
    return pre


def cmake() -> str:
    """The cmake executable; :class:`CMakeMissing` saying what to install if there is none."""
    found = shutil.which("cmake")
    if not found:
        raise CMakeMissing("cmake was not found on PATH: the C and C++ examples cannot be built "
                           "(Debian/Ubuntu: `apt-get install cmake pkg-config g++`, or `bash tools/setup.sh`)")
    return found


def cmake_build(source: str | os.PathLike, build_dir: str | os.PathLike, prefix: str | os.PathLike | None = None,
                *, build_type: str = "RelWithDebInfo", defines: Sequence[str] = (),
                env: dict[str, str] | None = None) -> Path:
    """Configure and build the CMake project ``source`` in ``build_dir`` against the
    installed C API (``prefix``: default :func:`install`'s), as a user would:
    ``cmake -S source -B build_dir -DCMAKE_PREFIX_PATH=prefix`` then ``cmake --build``.
    ``defines`` are more ``-D`` settings (``"CMAKE_C_FLAGS=-fsanitize=address"``).
    Returns ``build_dir``; RuntimeError with cmake's output on failure."""
    exe = cmake()
    pre = Path(prefix) if prefix is not None else install()
    bdir = Path(build_dir)
    bdir.mkdir(parents=True, exist_ok=True)
    conf = [exe, "-S", str(source), "-B", str(bdir), f"-DCMAKE_PREFIX_PATH={pre}", f"-DCMAKE_BUILD_TYPE={build_type}",
            *(f"-D{d}" for d in defines)]
    full_env = {**os.environ, **(env or {})}
    for cmd in (conf, [exe, "--build", str(bdir), "-j", "2"]):
        r = subprocess.run(cmd, env=full_env, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"`{' '.join(cmd)}` failed with exit code {r.returncode}:\n{r.stdout[-4000:]}\n"
                               f"{r.stderr[-4000:]}")
    return bdir


def c_examples(variant: str = "release", prefix: str | os.PathLike | None = None) -> Path:
    """The C examples (modules/capi/examples/c) built with CMake against the installed
    prefix into ``~/.cache/tca/capi/examples-c-<variant>`` and that directory (cached per
    process). ``variant`` ``"asan"`` builds with -fsanitize=address,undefined."""
    pre = Path(prefix) if prefix is not None else install()
    key = (variant, str(pre))
    if key in _examples:
        return _examples[key]
    defines: list[str] = []
    if variant == "asan":
        flags = "-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined"
        defines = [f"CMAKE_C_FLAGS={flags}", f"CMAKE_EXE_LINKER_FLAGS={flags}"]
    elif variant != "release":
        raise ValueError(f"unknown variant {variant!r}: release or asan")
    out = cmake_build(EXAMPLES_C, Path.home() / ".cache" / "tca" / "capi" / f"examples-c-{variant}", pre,
                      defines=defines)
    _examples[key] = out
    return out


def c_bench_handler(address: str, log: str | os.PathLike | None = None) -> subprocess.Popen:
    """Start the C twin of tools/bench_handler.py (examples/c/bench_handler.c; ``tca bench
    route --handler c``) with TCA_CENTRAL=address in its own session, output appended to
    ``log``; its stdin is a pipe from this process (``--stdin-eof``: it exits with it)."""
    exe = c_examples() / "bench_handler"
    env = {**os.environ, "TCA_CENTRAL": address}
    out = open(log, "ab") if log else subprocess.DEVNULL
    try:
        return subprocess.Popen([str(exe), "--stdin-eof"], env=env, stdin=subprocess.PIPE, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        if not isinstance(out, int):
            out.close()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tca.tools.capi",
                                 description="Build the C API of tca and install it into a prefix; print the prefix.")
    ap.add_argument("--prefix", default=None, help=f"where to install (default {default_prefix()})")
    args = ap.parse_args(argv)
    try:
        print(install(args.prefix))
    except rust.CargoMissing as e:
        print(f"tca: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
