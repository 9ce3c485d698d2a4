"""`tca bench peers`: tca's routed query beside CMU IPC's, measured in the same run.

IPC (CMU IPC 3.9.2, the successor of TCA's communication layer) is the closest peer of
tca's routing: a `central` that routes every message. Its source, build and bench live
beside the repository in ``../shared/peers/ipc`` (README.md, build.sh, run.sh,
ipc_bench.c). Four systems, each answering the same 52-byte ``{int, [double:6]}`` echo
(``bench.echo``; IPC's ``bench_echo``):

* ``ipc_tcp``: IPC central routes, modules reach it over TCP 127.0.0.1 (``run.sh routed``);
* ``ipc_unix``: IPC central routes, modules reach it over its Unix socket (``run.sh routed-unix``);
* ``tca_python``: tca central, Python client (this process) and Python handler
  (tools/bench_handler.py), started by tools/bench_route.py's ``serving``;
* ``tca_rust``: tca central, Rust client (``tca-bench-peers-client``) and Rust handler
  (``tca-bench-handler``), both binaries of modules/rust.

Each system, the same method as ipc_bench.c: a fresh central on a free loopback port,
300 warm-up queries, ``n`` (2000) blocking round trips timed one by one (p50, p99:
``sorted[min(n-1, int(p*n))]``), then queries/s with ``window`` (64) in flight for
``secs`` (3) seconds. ``rounds`` (3) rounds interleave the systems (the order rotates
each round) so that drift on the machine hits all alike; the figures are medians over
rounds. Ratios are tca / IPC over TCP: above 1 for latency means tca is slower, below 1
for throughput means tca answers fewer queries per second.

IPC is built once into ``$TCA_IPC_DIR`` (default ``~/.cache/tca/ipc``) by build.sh and
reused. Without the peer directory, gcc or make (or when the build fails), IPC is skipped
with the reason (``"ipc": {"skipped": why}``) and tca is still measured; likewise the Rust
system without cargo.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any, Callable

from tca import settings
from tca.formats import compile_format
from tca.sdk import Module
from tca.tools import procs
from tca.tools.bench_handler import FORMAT
from tca.tools.bench_route import DATA, measure_qps, pct, serving

__all__ = ["run", "add_bench", "IPC_SRC", "ipc_build_dir", "build_ipc", "build_rust_client"]

#: the peer's source: ../shared/peers/ipc beside the repository
IPC_SRC = procs.REPO.parent / "shared" / "peers" / "ipc"
WARMUP = 300  # as ipc_bench.c
SYSTEMS = ("ipc_tcp", "ipc_unix", "tca_python", "tca_rust")



# ---------------------------------------------------------------- IPC

def ipc_build_dir() -> Path:
    """Where IPC is built: $TCA_IPC_DIR, else ~/.cache/tca/ipc (as build.sh)."""
    env = settings.text("TCA_IPC_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "tca" / "ipc"


def build_ipc(src: Path, dest: Path | None = None) -> tuple[Path | None, str | None]:
    """Build IPC and ipc_bench from ``src`` into ``dest`` with its build.sh (a no-op when
    built): (dest, None), or (None, why it cannot be measured)."""
    dest = dest or ipc_build_dir()
    for f in ("build.sh", "run.sh", "ipc_bench.c", "ipc-3.9.2-src.tar.gz"):
        if not (src / f).is_file():
            return None, f"no IPC peer source: {src / f} is missing (expected the shared/ directory beside the repo)"
    bench = dest / "ipc_bench"
    built = ((dest / "bin" / "central").exists() and bench.exists()
             and bench.stat().st_mtime > (src / "ipc_bench.c").stat().st_mtime)  # build.sh's test
    for tool in ("bash", "ss") if built else ("gcc", "make", "bash", "ss"):
        if not shutil.which(tool):
            return None, f"{tool} is not installed: IPC cannot be {'run' if built else 'built'}"
    if not built:
        print(f"tca: building CMU IPC from {src} into {dest} (under a minute)", file=sys.stderr, flush=True)
    r = subprocess.run(["bash", str(src / "build.sh"), str(dest)], capture_output=True, text=True)
    if r.returncode != 0:
        tail = " | ".join((r.stderr or r.stdout).strip().splitlines()[-5:])
        return None, f"IPC build failed ({src / 'build.sh'} exit {r.returncode}): {tail}"
    return dest, None


def ipc_once(src: Path, dest: Path, mode: str, n: int, window: int, secs: float) -> dict[str, Any]:
    """One `run.sh MODE 64 n window secs`: its JSON line (fresh IPC central on a free port)."""
    env = dict(os.environ, TCA_IPC_DIR=str(dest))
    r = subprocess.run(["bash", str(src / "run.sh"), mode, "64", str(n), str(window), str(secs)],
                       capture_output=True, text=True, env=env, timeout=120 + secs)
    if r.returncode != 0:
        raise RuntimeError(f"IPC run.sh {mode} failed (exit {r.returncode}): {r.stderr.strip()[-800:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- tca

def tca_python_once(n: int, window: int, secs: float) -> dict[str, Any]:
    """tca routed, Python client (this process) and Python handler, on a fresh central."""
    with serving("python", prefix="tca-bench-peers-") as address:
        with Module("bench-client", connect=address, timeout=5.0) as m:
            fmt = m.message_info("bench.echo").fmt
            assert fmt is not None, "bench.echo has a format"
            body = fmt.encode(DATA)
            for _ in range(WARMUP):
                m.query("bench.echo", DATA)
            lat: list[float] = []
            pc = time.perf_counter
            bad = 0
            for _ in range(n):
                t = pc()
                r = m.query("bench.echo", DATA)
                lat.append(pc() - t)
                bad += r[0] != 7 or r[1][5] != 6.0
            done, elapsed = measure_qps(m, window, secs, DATA)
            central = m.modules()["stats"].get("backend", "python")
    return {"system": "tca", "client": "python", "central": central, "n": n,
            "p50_us": round(pct(lat, 0.5) * 1e6, 1), "p99_us": round(pct(lat, 0.99) * 1e6, 1),
            "mean_us": round(statistics.fmean(lat) * 1e6, 1), "min_us": round(min(lat) * 1e6, 1),
            "qps": round(done / elapsed), "in_flight": window, "bad_replies": bad, "body_bytes": len(body)}


def build_rust_client() -> Path:
    """Build modules/rust (its binaries tca-bench-handler and tca-bench-peers-client);
    the client's path."""
    from tca.tools import rust

    return rust.build() / "tca-bench-peers-client"


def tca_rust_once(client: Path, n: int, window: int, secs: float) -> dict[str, Any]:
    """tca routed, Rust client and Rust handler, on a fresh central."""
    with serving("rust", prefix="tca-bench-peers-") as address:
        r = subprocess.run([str(client), address, str(n), str(window), str(secs), str(WARMUP)],
                           capture_output=True, text=True, timeout=120 + secs)
    if r.returncode != 0:
        raise RuntimeError(f"{client.name} failed (exit {r.returncode}): {r.stderr.strip()[-800:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["qps"] = round(out["qps"])  # an integer, as the others
    return out


# ---------------------------------------------------------------- the run

def _median(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    med = {k: round(statistics.median(r[k] for r in rounds), 1) for k in ("p50_us", "p99_us", "qps")}
    med["qps"] = round(med["qps"])
    med["p99_over_p50"] = round(med["p99_us"] / med["p50_us"], 2)
    med["rounds"] = [{k: r[k] for k in ("p50_us", "p99_us", "qps")} for r in rounds]
    return med


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 2) if a is not None and b else None


def run(rounds: int = 3, n: int = 2000, window: int = 64, secs: float = 3.0, ipc_dir: Path | None = None,
        rust: bool = True, progress: bool = True) -> dict[str, Any]:
    src = Path(ipc_dir) if ipc_dir else IPC_SRC
    skipped: dict[str, str] = {}
    ipc_dest, why = build_ipc(src)
    if why:
        skipped["ipc_tcp"] = skipped["ipc_unix"] = why
    client: Path | None = None
    if not rust:
        skipped["tca_rust"] = "not asked for (--no-rust)"
    else:
        try:
            client = build_rust_client()
        except Exception as e:  # CargoMissing, a failed build
            skipped["tca_rust"] = str(e)
    if progress:
        for s in ("ipc_tcp", "tca_rust"):
            if s in skipped:
                print(f"tca: skipping {'IPC' if s == 'ipc_tcp' else s}: {skipped[s]}", file=sys.stderr, flush=True)
    once: dict[str, Callable[[], dict[str, Any]]] = {
        "ipc_tcp": lambda: ipc_once(src, ipc_dest, "routed", n, window, secs),  # type: ignore[arg-type]
        "ipc_unix": lambda: ipc_once(src, ipc_dest, "routed-unix", n, window, secs),  # type: ignore[arg-type]
        "tca_python": lambda: tca_python_once(n, window, secs),
        "tca_rust": lambda: tca_rust_once(client, n, window, secs),  # type: ignore[arg-type]
    }
    todo = [s for s in SYSTEMS if s not in skipped]
    results: dict[str, list[dict[str, Any]]] = {s: [] for s in todo}
    for k in range(rounds):
        order = todo[k % len(todo):] + todo[:k % len(todo)]
        for s in order:
            if progress:
                print(f"tca: round {k + 1}/{rounds}: {s}", file=sys.stderr, flush=True)
            results[s].append(once[s]())
    med = {s: _median(results[s]) for s in todo}
    for s in ("tca_python", "tca_rust"):
        if s in results and results[s]:
            med[s]["bad_replies"] = sum(r["bad_replies"] for r in results[s])
    if "tca_python" in med:
        med["tca_python"]["central"] = results["tca_python"][-1]["central"]
    body_bytes = len(compile_format(FORMAT).encode(DATA))  # IPC's {int, [double:6]} too: 4 + 6 * 8
    g = lambda s, k: med[s][k] if s in med else None  # noqa: E731
    out: dict[str, Any] = {
        "rounds": rounds, "n": n, "warmup": WARMUP, "in_flight": window, "qps_seconds": secs,
        "body_bytes": body_bytes,
        "ipc": ({"skipped": why} if why else
                {"dir": str(ipc_dest), "source": str(src), "routed_tcp": med["ipc_tcp"],
                 "routed_unix": med["ipc_unix"]}),
        "tca": {"python": med.get("tca_python", {"skipped": skipped.get("tca_python")}),
                "rust": med.get("tca_rust", {"skipped": skipped.get("tca_rust")})},
        "ratios": {
            "python_p50_over_ipc_tcp": _ratio(g("tca_python", "p50_us"), g("ipc_tcp", "p50_us")),
            "rust_p50_over_ipc_tcp": _ratio(g("tca_rust", "p50_us"), g("ipc_tcp", "p50_us")),
            "rust_qps_over_ipc_tcp": _ratio(g("tca_rust", "qps"), g("ipc_tcp", "qps")),
            "python_p99_over_p50": g("tca_python", "p99_over_p50"),
            "rust_p99_over_p50": g("tca_rust", "p99_over_p50"),
        },
    }
    return out


def table(r: dict[str, Any]) -> str:
    rows = [("IPC routed, TCP", r["ipc"].get("routed_tcp"), r["ipc"].get("skipped")),
            ("IPC routed, Unix socket", r["ipc"].get("routed_unix"), r["ipc"].get("skipped")),
            ("tca, Python client and handler", r["tca"]["python"], r["tca"]["python"].get("skipped")),
            ("tca, Rust client and handler", r["tca"]["rust"], r["tca"]["rust"].get("skipped"))]
    lines = [f"medians of {r['rounds']} round(s); {r['n']} round trips after {r['warmup']} warm-ups; "
             f"queries/s with {r['in_flight']} in flight for {r['qps_seconds']} s; body {r['body_bytes']} bytes",
             f"{'system':<32} {'p50 us':>9} {'p99 us':>9} {'p99/p50':>8} {'queries/s':>10}"]
    for name, m, why in rows:
        if why or not m:
            lines.append(f"{name:<32} skipped: {why}")
        else:
            lines.append(f"{name:<32} {m['p50_us']:>9} {m['p99_us']:>9} {m['p99_over_p50']:>8} {m['qps']:>10}")
    q = r["ratios"]
    lines.append(f"tca / IPC-TCP: p50 Python {q['python_p50_over_ipc_tcp']}, p50 Rust {q['rust_p50_over_ipc_tcp']}, "
                 f"queries/s Rust {q['rust_qps_over_ipc_tcp']}")
    return "\n".join(lines)


def cmd(args: argparse.Namespace) -> int:
    r = run(rounds=args.rounds, n=args.n, window=args.window, secs=args.secs, ipc_dir=args.ipc_dir,
            rust=not args.no_rust)
    print(json.dumps(r) if args.json else table(r))
    return 0


def _paragraphs(text: str) -> str:
    return "\n\n".join(textwrap.fill(t, 92) for t in text.split("\n\n"))


def add_bench(b: Any) -> None:
    q = b.add_parser(
        "peers", help="tca's routed query beside CMU IPC's (TCP and Unix socket), same run, same body",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_paragraphs("Routed query round trip and throughput of CMU IPC 3.9.2 (TCA's successor: a central "
                    "that routes every message) and of tca, measured in one run.\n\n"
                    "Systems: IPC routed over TCP (run.sh routed), IPC routed over its Unix socket "
                    "(run.sh routed-unix), tca with a Python client and handler, tca with a Rust client and "
                    "handler. All echo the same 52-byte {int, [double:6]} body. Each system in each round gets "
                    "a fresh central on a free loopback port; 300 warm-ups, then N blocking round trips timed "
                    "one by one (p50, p99), then queries/s with WINDOW in flight for SECS s (ipc_bench.c's "
                    "method). Rounds interleave the systems; figures are medians over rounds.\n\n"
                    "Reading it: compare only within one run (this kind of VM is slower when quiet). "
                    "ratios *_p50_over_ipc_tcp above 1: tca's round trip is that many times IPC's over TCP; "
                    "rust_qps_over_ipc_tcp below 1: tca answers that share of IPC's queries/s; *_p99_over_p50: "
                    "the tail.\n\n"
                    "IPC is built once from ../shared/peers/ipc (beside the repo; --ipc-dir) into $TCA_IPC_DIR "
                    "(default ~/.cache/tca/ipc) and reused; without the source, gcc or make it is skipped with "
                    "the reason (JSON: \"ipc\": {\"skipped\": why}) and tca is still measured. The Rust client "
                    "is built with cargo next to modules/rust (skipped without cargo)."))
    q.add_argument("--rounds", type=int, default=3, help="rounds, systems interleaved (default 3)")
    q.add_argument("--n", type=int, default=2000, help="timed blocking round trips per system and round (default 2000)")
    q.add_argument("--window", type=int, default=64, help="queries in flight for queries/s (default 64)")
    q.add_argument("--secs", type=float, default=3.0, help="seconds of the queries/s part (default 3)")
    q.add_argument("--ipc-dir", type=Path, default=None,
                   help=f"IPC peer source directory (default {IPC_SRC})")
    q.add_argument("--no-rust", action="store_true", help="leave out tca with the Rust client and handler")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd)
