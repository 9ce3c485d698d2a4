"""`tca bench peers` with tiny counts: the JSON document's shape, IPC measured or skipped
with a reason (measured when ../shared/peers/ipc is beside the repo and gcc/make exist;
always skipped with --ipc-dir pointing at an empty directory)."""
from __future__ import annotations

import json
import subprocess
import sys

from tca.tools import procs, rust

TINY = ["--n", "50", "--window", "4", "--rounds", "1", "--secs", "0.3"]
FIGURES = {"p50_us", "p99_us", "qps", "p99_over_p50", "rounds"}
RATIOS = {"python_p50_over_ipc_tcp", "rust_p50_over_ipc_tcp", "rust_qps_over_ipc_tcp",
          "python_p99_over_p50", "rust_p99_over_p50"}


def _peers(*args: str, timeout: float = 600) -> dict:
    r = subprocess.run([sys.executable, "-m", "tca.tools.cli", "bench", "peers", "--json", *TINY, *args],
                       cwd=procs.REPO, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


def _measured(m: dict) -> None:
    assert FIGURES <= set(m), m
    assert 0 < m["p50_us"] <= m["p99_us"] and m["qps"] > 0
    assert len(m["rounds"]) == 1


def test_peers_ipc_measured_or_skipped_rust_and_python():
    """As CI runs it: the shared peer beside the clone. The Rust system is included when
    modules/rust was built before (cached in $TCA_CARGO_TARGET, as tests/test_rust.py
    leaves it; the client then builds in well under a minute); on a machine where it was
    not, compiling zenoh would take minutes, so it is left out (--no-rust)."""
    built = (rust.target_dir() / "release" / "tca-bench-handler").exists()
    r = _peers() if built else _peers("--no-rust")
    assert r["n"] == 50 and r["rounds"] == 1 and r["in_flight"] == 4 and r["warmup"] == 300
    assert r["body_bytes"] == 52
    assert set(r["ratios"]) == RATIOS
    _measured(r["tca"]["python"])
    assert r["tca"]["python"]["bad_replies"] == 0
    if built:
        _measured(r["tca"]["rust"])
        assert r["tca"]["rust"]["bad_replies"] == 0
        assert r["ratios"]["rust_p99_over_p50"] >= 1
    else:
        assert "skipped" in r["tca"]["rust"]
    if "skipped" in r["ipc"]:
        assert isinstance(r["ipc"]["skipped"], str) and r["ipc"]["skipped"]
        assert r["ratios"]["python_p50_over_ipc_tcp"] is None
    else:
        _measured(r["ipc"]["routed_tcp"])
        _measured(r["ipc"]["routed_unix"])
        assert r["ratios"]["python_p50_over_ipc_tcp"] > 0
        if built:
            assert r["ratios"]["rust_p50_over_ipc_tcp"] > 0 and r["ratios"]["rust_qps_over_ipc_tcp"] > 0
    assert r["ratios"]["python_p99_over_p50"] >= 1


def test_peers_without_ipc_source_skips_ipc_and_measures_tca(tmp_path):
    r = _peers("--ipc-dir", str(tmp_path), "--no-rust")
    assert set(r["ipc"]) == {"skipped"} and "no IPC peer source" in r["ipc"]["skipped"]
    assert str(tmp_path) in r["ipc"]["skipped"]
    _measured(r["tca"]["python"])
    assert "skipped" in r["tca"]["rust"]
    assert r["ratios"]["python_p50_over_ipc_tcp"] is None and r["ratios"]["rust_qps_over_ipc_tcp"] is None
    assert r["ratios"]["python_p99_over_p50"] >= 1
