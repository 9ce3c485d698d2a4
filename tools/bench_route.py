"""`tca bench route`: the cost of central's routing against a raw zenoh round trip.

One run starts its own central and a handler process; this process is the client.
Routed: module.query() -> central -> handler module -> central -> back. Raw: a zenoh
get from the same client session to a queryable in the handler process, through the
same router. Both are measured in alternating blocks so drift hits both alike.

``backend``: central's session (router/transport.py): ``native`` (the Rust fast lane),
``python`` (zenoh-python), or ``auto``. The result says which ran (``central``), the
share of routed messages the lane took (``fast_share``) and the lane's own time per
message (``lane_us``, on the way in plus on the way back).
"""
from __future__ import annotations

import contextlib
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import zenoh

from tca.sdk import Module
from tca.tools import procs

__all__ = ["run", "serving", "measure_qps", "pct", "DATA"]


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))]


pct = _pct  # sorted(xs)[min(n - 1, int(p * n))], as ipc_bench.c (tools/bench_peers.py)

DATA = (7, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # bench.echo's body, {int, [double:6]}: 52 bytes


@contextlib.contextmanager
def serving(handler: str = "python", backend: str = "auto", prefix: str = "tca-bench-route-") -> Iterator[str]:
    """A fresh central on a free loopback port and the bench handler module (``python``:
    tools/bench_handler.py, ``rust``: tca-bench-handler, ``c``: modules/capi/examples/c/
    bench_handler.c built by tools/capi.py with CMake) registered with it; yields
    central's address and stops both on exit."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    env = {"TCA_BENCH_FORWARDER": "1"}
    if backend != "auto":
        env["TCA_NATIVE"] = "1" if backend == "native" else "0"
    central = procs.start_central(port, tmp / "bench.db", log=tmp / "central.log", env=env)
    procs_started = [central]
    try:
        if handler == "python":
            h = procs.start_python(["-m", "tca.tools.bench_handler"], address=address, log=tmp / "handler.log")
        elif handler == "rust":
            from tca.tools.rust import rust_bench_handler
            h = rust_bench_handler(address, tmp / "handler.log")
        elif handler == "c":
            from tca.tools.capi import c_bench_handler
            h = c_bench_handler(address, tmp / "handler.log")
        else:
            raise ValueError(f"unknown handler {handler!r}: python, rust or c")
        procs_started.append(h)
        procs.wait_for(lambda: procs.central_has(address, "bench.echo"), 60, "the bench handler to register")
        yield address
    finally:
        for p in reversed(procs_started):
            procs.stop(p)
        procs.close_probes()
        shutil.rmtree(tmp, ignore_errors=True)


def measure_qps(m: Module, window: int = 64, seconds: float = 3.0, data: Any = DATA) -> tuple[int, float]:
    """``bench.echo`` queries from ``m`` with ``window`` in flight for ``seconds``:
    (queries answered, elapsed seconds)."""
    pc = time.perf_counter
    done = 0
    inflight: list[Any] = []
    t_end = pc() + seconds
    t0 = pc()
    while pc() < t_end:
        while len(inflight) < window:
            inflight.append(m.query_async("bench.echo", data))
        p = inflight.pop(0)
        p.result(10.0)
        done += 1
    for p in inflight:
        p.result(10.0)
        done += 1
    return done, pc() - t0


def run(n: int = 5000, window: int = 64, qps_seconds: float = 3.0, handler: str = "python",
        progress: bool = False, backend: str = "auto") -> dict[str, Any]:
    with serving(handler, backend) as address:
        with Module("bench-client", connect=address, timeout=5.0) as m:
            s = m.session
            data = DATA
            fmt = m.message_info("bench.echo").fmt
            assert fmt is not None, "bench.echo has a format"
            body = fmt.encode(data)
            procs.wait_for(lambda: any(r.ok for r in s.get("bench/raw", payload=body, timeout=1.0)), 10,
                           "the raw queryable")
            querier = s.declare_querier("bench/raw", consolidation=zenoh.ConsolidationMode.NONE)
            floor = s.declare_querier("tca/central/bench/forward", consolidation=zenoh.ConsolidationMode.NONE)
            for _ in range(300):  # warm up both paths
                m.query("bench.echo", data)
                list(querier.get(payload=body))
                list(floor.get(payload=body))
            s0 = m.modules()["stats"]
            routed: list[float] = []
            forwarded: list[float] = []
            raw: list[float] = []
            threaded: list[float] = []
            block = 250
            pc = time.perf_counter
            while len(routed) < n:
                for _ in range(block):
                    t = pc()
                    m.query("bench.echo", data)
                    routed.append(pc() - t)
                for _ in range(block):
                    t = pc()
                    for r in querier.get(payload=body):
                        _ = r.ok
                    raw.append(pc() - t)
                for _ in range(block // 5):
                    t = pc()
                    m.query("bench.echo_threaded", data)
                    threaded.append(pc() - t)
                for _ in range(block // 5):
                    t = pc()
                    for r in floor.get(payload=body):
                        _ = r.ok
                    forwarded.append(pc() - t)
            # throughput with many in flight
            done, elapsed = measure_qps(m, window, qps_seconds, data)
            s1 = m.modules()["stats"]
        us = 1e6
        lane0, lane1 = s0.get("lane"), s1.get("lane")
        fast = (lane1["fast"] - lane0["fast"]) if lane0 and lane1 else 0
        msgs = s1["received"] - s0["received"]
        out = {
            "central": s1.get("backend", "python"),
            "handler": handler,
            "n": len(routed),
            "routed_p50_us": round(_pct(routed, 0.5) * us, 1),
            "routed_p99_us": round(_pct(routed, 0.99) * us, 1),
            "raw_p50_us": round(_pct(raw, 0.5) * us, 1),
            "raw_p99_us": round(_pct(raw, 0.99) * us, 1),
            "ratio": round(_pct(routed, 0.5) / _pct(raw, 0.5), 3),
            "routed_threaded_p50_us": round(_pct(threaded, 0.5) * us, 1),
            "bare_forwarder_p50_us": round(_pct(forwarded, 0.5) * us, 1),
            "bare_forwarder_ratio": round(_pct(forwarded, 0.5) / _pct(raw, 0.5), 3),
            "routed_qps": round(done / elapsed),
            "in_flight": window,
            "body_bytes": len(body),
            "mean_routed_us": round(statistics.fmean(routed) * us, 1),
            # the share of routed messages the native lane took, and its own time per message
            "fast_share": round(fast / msgs, 3) if msgs else 0.0,
            "lane_us": round((lane1["ns_in"] - lane0["ns_in"] + lane1["ns_out"] - lane0["ns_out"]) / fast / 1000, 2)
            if fast else None,
        }
        return out
