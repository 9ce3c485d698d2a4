"""Soak: 8 modules (5 of them separate processes) exchanging routed queries and blackboard
writes through one central, on loopback, bounded in time (tools/bench_soak.py does the work).

Checked: every query answered exactly once with the right value, no delivery seen twice by
a handler, every write acknowledged once and readable with its final value and version,
central's RSS growth (after a warm-up) under a bound, a SIGKILLed module noticed quickly.

``TCA_SOAK_SCALE`` multiplies the load: 1 (default) is 5,000 messages and 2,000 writes;
10 (or ``full``) is the full 50,000 messages and 20,000 writes.
"""
from __future__ import annotations

import json
import os
from typing import Any

import pytest

from tca.tools import procs
from tca.tools.bench_soak import run

_raw = os.environ.get("TCA_SOAK_SCALE", "1").strip().lower()
SCALE = 10.0 if _raw == "full" else float(_raw or 1)
MESSAGES = int(5000 * SCALE)
WRITES = int(2000 * SCALE)
RSS_BOUND_MB = 32.0       # central's RSS growth after the warm-up, whatever the scale: flat
DEATH_BOUND_MS = 2000.0   # SIGKILL of a module -> central no longer lists it
TIME_BOUND_S = 120.0 * max(1.0, SCALE)


def time_bound(seconds: float) -> Any:
    return procs.alarm(seconds, lambda: TimeoutError(f"the soak did not finish within {seconds:.0f} s"))


@pytest.mark.slow
def test_soak_eight_modules_nothing_lost_memory_flat():
    with time_bound(TIME_BOUND_S):
        r = run(messages=MESSAGES, writes=WRITES, modules=8, processes=5, deaths=3, timeout=30.0)
    print(json.dumps(r))
    # routed messages: every query answered exactly once, with the right value
    assert r["sent"] == MESSAGES and r["handled"] == MESSAGES, r
    assert r["lost"] == 0 and r["no_reply"] == 0 and r["errors"] == {}, r
    assert r["duplicated"] == 0 and r["wrong_values"] == 0, r["examples"]
    # blackboard: every write acknowledged once; every key holds its last value, one version per write
    assert r["bb_writes"] == WRITES and r["bb_lost"] == 0 and r["bb_dup_replies"] == 0, r
    assert r["bb_keys"] == min(WRITES, 8 * 64) and r["bb_wrong_final"] == 0, r["examples"]
    # central's memory stays flat, and a killed module is noticed at once
    assert r["rss_growth_mb"] < RSS_BOUND_MB, (r["rss_growth_mb"], r["rss_by_chunk_mb"])
    assert r["detect_death_ms"] is not None and r["detect_death_ms"] < DEATH_BOUND_MS, r["detect_death_all_ms"]


# fixed (was K10: a 24 h forward timeout made zenoh keep each get's state): a regression test
@pytest.mark.slow
def test_known_central_memory_grows_per_routed_message():
    with time_bound(120):
        # 2 s message timeouts: state kept for a message's own deadline would be gone within the run
        r = run(messages=24000, writes=0, modules=2, processes=1, deaths=0, chunks=4, timeout=30.0,
                msg_timeout=2.0)
    assert r["lost"] == 0
    # flat: the second half of the load adds (next to) nothing
    assert r["rss_growth_last_half_mb"] < 3.0, r["rss_by_chunk_mb"]
