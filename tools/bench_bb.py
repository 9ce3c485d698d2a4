"""`tca bench bb`: blackboard figures in one run.

- api_writes_per_s: Blackboard.set on a file-backed board (WAL, one commit per write)
- module_writes_per_s: module.bb.set over zenoh through central, many in flight
  (central answers each after its group commit)
- linear_check_p50_ms beside linear_naive_p50_ms (a cvxpy + HiGHS rebuild)
- temporal_check_p50_ms beside temporal_full_p50_ms (a Floyd-Warshall recheck)
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from tca.sdk import Module
from tca.tools import procs

__all__ = ["run", "module_writes"]


def module_writes(n: int = 20000, window: int = 256) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="tca-bench-bb-"))
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp / "bench.db", log=tmp / "central.log")
    try:
        with Module("bench-writer", connect=address, timeout=30.0) as m:
            for i in range(200):  # warm up
                m.bb.set(f"bench.warm.{i % 10}", i)
            inflight: list[Any] = []
            t0 = time.perf_counter()
            for i in range(n):
                inflight.append(m.bb.set(f"bench.k{i % 1000}", i * 0.5, wait=False))
                if len(inflight) >= window:
                    inflight.pop(0).result(30)
            for p in inflight:
                p.result(30)
            dt = time.perf_counter() - t0
            # one sequential round trip, for reference
            lat = []
            for i in range(300):
                t = time.perf_counter()
                m.bb.set("bench.seq", i)
                lat.append(time.perf_counter() - t)
            lat.sort()
            last = m.bb.get(f"bench.k{(n - 1) % 1000}")
            assert last.value == (n - 1) * 0.5, last
        return {"module_writes_per_s": round(n / dt), "module_write_p50_ms": round(lat[len(lat) // 2] * 1e3, 3),
                "module_writes": n, "module_window": window}
    finally:
        procs.stop(central)
        procs.close_probes()
        shutil.rmtree(tmp, ignore_errors=True)


def run(quick: bool = False) -> dict[str, Any]:
    from tca.blackboard import bench

    # Module writes first: what a module process achieves, before this process holds the
    # heap and the solver threads of the in-process benches (measured after them, the same
    # writes ran ~20% slower: a bench's leftovers, not central's cost).
    out = module_writes(n=5000 if quick else 20000)
    out.update(bench.run(quick=quick))
    return out
