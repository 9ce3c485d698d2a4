"""The Rust module crate (modules/rust): build it and start its binaries.

    from tca.tools import rust
    bin_dir = rust.build()                               # cargo build --release, cached
    p = rust.rust_bench_handler("tcp/127.0.0.1:7447", "handler.log")

Builds go to ``$TCA_CARGO_TARGET`` (default ``~/.cache/tca/rust-target``), outside the
checkout, so a fresh clone on the same machine reuses the compiled dependencies (the
first build compiles zenoh: several minutes on two cores). Cargo's own progress goes
to stderr.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

from tca import settings

__all__ = ["CRATE", "CargoMissing", "target_dir", "cargo", "cargo_env", "build", "cargo_test", "start",
           "rust_bench_handler", "rust_battery"]

REPO = Path(__file__).resolve().parent.parent
CRATE = REPO / "modules" / "rust"

_built: dict[tuple[bool, bool], Path] = {}


class CargoMissing(RuntimeError):
    """cargo is not installed (or not on PATH)."""


def target_dir() -> Path:
    """Where cargo puts its builds: $TCA_CARGO_TARGET, else ~/.cache/tca/rust-target."""
    env = settings.text("TCA_CARGO_TARGET")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "tca" / "rust-target"


def cargo() -> str:
    """The cargo executable; CargoMissing with what to do if there is none."""
    found = shutil.which("cargo")
    if found:
        return found
    home = Path(os.environ.get("CARGO_HOME", Path.home() / ".cargo")) / "bin" / "cargo"
    if home.is_file() and os.access(home, os.X_OK):
        return str(home)
    raise CargoMissing(
        "cargo was not found on PATH or in ~/.cargo/bin: the Rust module crate (modules/rust) "
        "cannot be built. Install a Rust toolchain (https://rustup.rs: "
        "`curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh`), then retry.")


def cargo_env() -> dict[str, str]:
    """This process's environment with cargo pointed at the shared target directory."""
    env = dict(os.environ)
    env["CARGO_TARGET_DIR"] = str(target_dir())
    return env


def build(release: bool = True, tests: bool = False) -> Path:
    """``cargo build`` the crate (``--release`` by default) and return the directory of
    its binaries. ``tests=True`` also compiles the test targets (``cargo test --no-run``)
    so that a later :func:`cargo_test` only runs them. Cached per process."""
    key = (release, tests)
    if key in _built:
        return _built[key]
    exe = cargo()
    tdir = target_dir()
    tdir.mkdir(parents=True, exist_ok=True)
    profile = ["--release"] if release else []
    first = not (tdir / ("release" if release else "debug") / "tca-bench-handler").exists()
    print(f"tca: building the Rust crate {CRATE} into {tdir}"
          + (" (first build: compiles zenoh, several minutes)" if first else ""),
          file=sys.stderr, flush=True)
    t0 = time.monotonic()
    cmds = [[exe, "build", "--locked", *profile, "--bins"]]
    if tests:
        cmds.append([exe, "test", "--locked", *profile, "--no-run"])
    for cmd in cmds:
        r = subprocess.run(cmd, cwd=CRATE, env=cargo_env(), stdout=sys.stderr, stderr=sys.stderr)
        if r.returncode != 0:
            raise RuntimeError(f"`{' '.join(cmd[1:])}` in {CRATE} failed with exit code {r.returncode} "
                               "(see cargo's messages above)")
    print(f"tca: Rust crate built in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    out = tdir / ("release" if release else "debug")
    _built[key] = out
    return out


def cargo_test(release: bool = True, timeout: float = 1800.0) -> subprocess.CompletedProcess:
    """Run ``cargo test`` of the crate (format vectors included); output captured."""
    cmd = [cargo(), "test", "--locked", *(["--release"] if release else [])]
    return subprocess.run(cmd, cwd=CRATE, env=cargo_env(), capture_output=True, text=True, timeout=timeout)


def start(binary: str, address: str, log: str | os.PathLike | None = None, args: Sequence[str] = (),
          *, release: bool = True, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Build, then start ``binary`` of the crate with TCA_CENTRAL=address (and ``env`` on top
    of this process's environment) in a new session (process group), output appended to
    ``log``. Its stdin is a pipe from this process and it is started with ``--stdin-eof``,
    so it also exits when this process dies."""
    extra = env
    exe = build(release) / binary
    if not exe.is_file():
        raise FileNotFoundError(f"{exe} was not built: no binary {binary!r} in {CRATE}")
    env = dict(os.environ)
    env["TCA_CENTRAL"] = address
    env.update(extra or {})
    out = open(log, "ab") if log else subprocess.DEVNULL
    try:
        return subprocess.Popen([str(exe), "--stdin-eof", *args], env=env, stdin=subprocess.PIPE,
                                stdout=out, stderr=subprocess.STDOUT, cwd=str(CRATE),
                                start_new_session=True)
    finally:
        if not isinstance(out, int):  # not subprocess.DEVNULL
            out.close()  # the child has its own copy


def rust_bench_handler(address: str, log: str | os.PathLike | None) -> subprocess.Popen:
    """Start the Rust twin of tools/bench_handler.py (`tca bench route --handler rust`)."""
    return start("tca-bench-handler", address, log)


def rust_battery(address: str, log: str | os.PathLike | None = None, args: Sequence[str] = (),
                 env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start the example Rust module `tca-battery` (see modules/rust/src/bin/tca-battery.rs)."""
    return start("tca-battery", address, log, args, env=env)


if __name__ == "__main__":  # python -m tca.tools.rust: build and print the bin dir
    print(build())
