"""Build central's native session, the Rust extension router/_native (router/native/).

``python -m tca.tools.native`` runs ``cargo build --release`` of router/native into the
shared target directory (tools/rust.py: ``$TCA_CARGO_TARGET``, default
``~/.cache/tca/rust-target``, where the module crate's zenoh build is reused) and copies
the library to ``router/_native.abi3.so``. ``make demo`` and ``make test`` run it. Without
cargo it says so and leaves central on zenoh-python (exit 0; ``--require`` makes that
exit 1). ``--check`` only reports whether the built library is older than its sources.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tca.tools import rust

__all__ = ["CRATE", "TARGET", "build", "stale"]

ROOT = Path(__file__).resolve().parent.parent
CRATE = ROOT / "router" / "native"
TARGET = ROOT / "router" / "_native.abi3.so"
_SOURCES = [CRATE / "Cargo.toml", CRATE / "Cargo.lock", *sorted((CRATE / "src").glob("*.rs")),
            *sorted((ROOT / "modules" / "rust" / "src").glob("*.rs")), ROOT / "modules" / "rust" / "Cargo.toml"]


def stale() -> bool:
    """Whether router/_native.abi3.so is missing or older than a source it is built from."""
    if not TARGET.exists():
        return True
    built = TARGET.stat().st_mtime
    return any(p.exists() and p.stat().st_mtime > built for p in _SOURCES)


def build() -> Path:
    """Build the extension and install it as router/_native.abi3.so; returns its path."""
    exe = rust.cargo()
    tdir = rust.target_dir()
    tdir.mkdir(parents=True, exist_ok=True)
    env = dict(rust.cargo_env(), PYO3_PYTHON=sys.executable)
    first = not (tdir / "release" / "libtca_central_native.so").exists()
    print(f"tca: building central's native session ({CRATE.relative_to(ROOT)}) into {tdir}"
          + (" (first build: compiles zenoh, several minutes)" if first else ""), file=sys.stderr, flush=True)
    t0 = time.monotonic()
    r = subprocess.run([exe, "build", "--locked", "--release"], cwd=CRATE, env=env, stdout=sys.stderr,
                       stderr=sys.stderr)
    if r.returncode != 0:
        raise RuntimeError(f"cargo build in {CRATE} failed with exit code {r.returncode} (see cargo's messages above)")
    lib = tdir / "release" / "libtca_central_native.so"
    tmp = TARGET.with_suffix(".tmp")
    shutil.copyfile(lib, tmp)
    os.replace(tmp, TARGET)  # atomic: a running central keeps the file it mapped
    print(f"tca: native session built in {time.monotonic() - t0:.1f} s -> {TARGET.relative_to(ROOT)}",
          file=sys.stderr, flush=True)
    return TARGET


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tca.tools.native", description=__doc__.split("\n\n")[0])
    ap.add_argument("--require", action="store_true", help="fail (exit 1) when cargo is missing")
    ap.add_argument("--check", action="store_true", help="only say whether a build is needed (exit 1 if so)")
    ap.add_argument("--force", action="store_true", help="build even if the library is up to date")
    args = ap.parse_args(argv)
    if args.check:
        need = stale()
        print("router/_native: " + ("needs a build" if need else "up to date"))
        return 1 if need else 0
    if not (args.force or stale()):
        return 0
    try:
        build()
    except rust.CargoMissing as e:
        print(f"tca: {e}\ntca: central runs on zenoh-python without its native session (slower routing)",
              file=sys.stderr)
        return 1 if args.require else 0
    except (RuntimeError, OSError) as e:
        print(f"tca: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
