"""Benchmarks of the blackboard: write throughput and the consistency checks.

``python -m tca.blackboard.bench [--quick]`` prints the figures as JSON.
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["run", "bench_writes"]


def bench_writes(n: int = 50_000, keys: int = 1000) -> dict:
    """``n`` durable sets (one commit each, WAL, synchronous=NORMAL) cycling over
    ``keys`` keys that are in no constraint, on a file-backed board in a temporary
    directory that also holds a few hard constraints on other keys.

    Returns ``api_writes_per_s`` (wall clock), ``api_writes_cpu_per_s`` (the same
    writes per second of this process's CPU time: what an idle machine would reach)
    and ``api_write_us``.
    """
    from tca.blackboard.board import Blackboard

    with tempfile.TemporaryDirectory(prefix="tca-bb-bench-") as tmp:
        with Blackboard(str(Path(tmp) / "bench.db")) as bb:
            bb.constrain("0 <= bench.limits.speed <= 1", writer="bench")
            bb.constrain("end(bench.task) - start(bench.task) in [1, 5]", writer="bench")
            bb.set("bench.limits.speed", 0.5, writer="bench")
            names = [f"bench.rover.k{i}" for i in range(keys)]
            for k in names:  # first writes validate keys and look up versions
                bb.set(k, 0.0, writer="bench")
            set_ = bb.set
            c0, t0 = time.process_time(), time.perf_counter()
            for i in range(n):
                set_(names[i % keys], i * 0.5, writer="bench")
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
        return {"api_writes_per_s": n / dt, "api_writes_cpu_per_s": n / max(dc, 1e-9),
                "api_write_us": dt / n * 1e6, "api_writes": n}


def run(quick: bool = False) -> dict:
    """All the blackboard figures: api_writes_per_s, linear_check_p50_ms,
    linear_naive_p50_ms (and the other keys of :func:`blackboard.linear.bench_linear`),
    temporal_check_p50_ms, temporal_full_p50_ms."""
    from tca.blackboard.linear import bench_linear
    from tca.blackboard.temporal import bench_temporal

    out: dict = {}
    out.update(bench_writes(n=10_000 if quick else 50_000))
    out.update(bench_linear(trials=30 if quick else 200))
    out.update(bench_temporal(n=1000, trials=50 if quick else 200, full_trials=1 if quick else 3))
    return out


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
