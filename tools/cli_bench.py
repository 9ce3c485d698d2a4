"""`tca bench ...`: benchmarks that print figures (they are commands, not tests)."""
from __future__ import annotations

import argparse
import json
from typing import Any


def cmd_route(args: argparse.Namespace) -> int:
    from .bench_route import run

    r = run(n=args.n, window=args.window, handler=args.handler, backend=args.backend)
    _out(r, args.json, f"central {r['central']}: routed query p50 {r['routed_p50_us']} us, p99 "
                       f"{r['routed_p99_us']} us; raw zenoh get p50 {r['raw_p50_us']} us; ratio {r['ratio']}; "
                       f"{r['routed_qps']} routed queries/s with {r['in_flight']} in flight")
    return 0


def cmd_bb(args: argparse.Namespace) -> int:
    from .bench_bb import run

    r = run(quick=args.quick)
    _out(r, args.json, "\n".join(f"{k}: {v}" for k, v in r.items()))
    return 0


def cmd_tree(args: argparse.Namespace) -> int:
    from .bench_tree import run

    r = run(rounds=args.rounds)
    _out(r, args.json, "\n".join(f"{k}: {v}" for k, v in r.items()))
    return 0


def _out(r: dict[str, Any], as_json: bool, text: str) -> None:
    print(json.dumps(r) if as_json else text)


def add_parser(sub: Any, full: bool = True) -> None:
    """Register `tca bench` and its benches. ``full=False``: only route, bb and tree, for a
    command line that is not `tca bench ...` (the other benches import numpy, zenoh and the
    SDK when registered, ~150 ms of start-up that `tca bb get` need not pay)."""
    from .cli_common import positive_int
    from .exit_codes import EPILOG

    p = sub.add_parser("bench", help="run a benchmark and print its figures",
                       description="Benchmarks. Each starts what it needs on free loopback ports.", epilog=EPILOG)
    b = p.add_subparsers(dest="bench", metavar="BENCH")
    b.required = True
    q = b.add_parser("route", help="routed query vs raw zenoh get: latency and throughput",
                     description="Routed query round trip through central vs a raw zenoh get through the same "
                                 "router, and routed queries per second with many in flight.")
    q.add_argument("--n", type=positive_int, default=5000, help="round trips per path (default 5000)")
    q.add_argument("--window", type=positive_int, default=64, help="queries in flight for the throughput part")
    q.add_argument("--handler", choices=["python", "rust", "c"], default="python",
                   help="the handler module: Python, Rust (modules/rust) or C (modules/capi)")
    q.add_argument("--backend", choices=["auto", "native", "python"], default="auto",
                   help="central's session: native (the Rust fast lane), python (zenoh-python), or auto: "
                        "native when built, as $TCA_NATIVE says (default)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_route)
    q = b.add_parser("bb", help="tca.blackboard: write rates, consistency-check latencies",
                     description="Blackboard figures: API and module write rates, linear and temporal check "
                                 "latencies beside naive rechecks.")
    q.add_argument("--quick", action="store_true", help="fewer trials")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_bb)
    q = b.add_parser("tree", help="task layer: goals/s and commands/s on a 1,000-node tree, dispatch overhead",
                     description="A root goal expanding 10 sub-goals of 99 commands each: goal and command rates, "
                                 "and the latency the task layer adds per command over a plain routed query.")
    q.add_argument("--rounds", type=positive_int, default=3, help="trees to run (the median is reported)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_tree)
    if not full:  # `tca <another command>`: the benches' own modules are not imported
        return
    from . import bench_attack, bench_lifecycle, bench_peers, bench_soak, cli_rover

    for add in (cli_rover.add_bench, bench_soak.add_bench, bench_attack.add_bench, bench_lifecycle.add_bench,
                add_formats, bench_peers.add_bench):
        add(b)


def cmd_formats(args: argparse.Namespace) -> int:
    from .bench_formats import cmd_formats as run  # NumPy: imported when the bench runs, not when it is listed

    return run(args)


def add_formats(b: Any) -> None:
    """Register ``formats`` on the subparsers of ``tca bench`` (the bench is tools/bench_formats.py,
    which needs NumPy: `pip install tca` alone lists it, `tca[central]` runs it)."""
    q = b.add_parser("formats", help="typed arrays of numbers (<float:n>, NumPy) vs base64 strings + NumPy: "
                                     "encode and decode medians",
                     description="Encode and decode of a 100k-float <float:n> body and of the rover's map "
                                 "window, typed (NumPy arrays in, read-only NumPy views out) against base64 "
                                 "strings + NumPy (what the rover does today). Per-operation medians in "
                                 "microseconds and the ratio typed / base64. Exit 1 if a ratio is over 1.5.")
    q.add_argument("--n", type=int, default=100_000, help="floats in the first body (default 100000)")
    q.add_argument("--nj", type=int, default=100, help="rows of the map window (default 100)")
    q.add_argument("--ni", type=int, default=160, help="columns of the map window (default 160)")
    q.add_argument("--reps", type=int, default=2000, help="repetitions of each operation (default 2000)")
    q.add_argument("--rust", action="store_true", help="also the Rust crate's figures (cargo test --release)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_formats)
