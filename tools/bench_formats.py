"""`tca bench formats`: typed arrays of numbers in the format language vs base64 + NumPy.

Usage (the NumPy API of modules/formats.py, e.g. for rover/modules/wire.py)::

    WINDOW = "{version: int, ..., nj: int, ni: int, h: <float:nj,ni>, v: <float:nj,ni>, m: <float:nj,ni>}"
    fmt.encode({..., "nj": nj, "ni": ni, "h": height[win]})   # np.ndarray: float32 -> tobytes, others astype
    w = fmt.decode(data, arrays="numpy")                      # w["h"]: read-only float32 view, shape (nj, ni)
    @m.handler("rover.map_since", format=..., reply_format=WINDOW)            # replies may hold ndarrays
    w = m.query("rover.map_since", 0, arrays="numpy")        # also @m.handler(..., arrays="numpy")

Decoded arrays are views into the message (``np.frombuffer``, no copy): ``.copy()`` one to
write to it or to keep a small part of a big message. Lists stay the default everywhere.

What is timed, in one process, each operation alone and the median over ``reps``
repetitions (round robin, so that a load on the shared machine hits both sides alike):

* ``floats``: a body ``{n: int, a: <float:n>}`` of ``n`` (100,000) float32 values:
  ``encode`` from a NumPy array and ``decode(arrays="numpy")``, against the same values as
  a base64 string, ``{n: int, a: string}``, which is what the rover does today:
  ``b64encode(a.tobytes())`` then encode, and decode then ``np.frombuffer(b64decode(s))``.
  ``list_*`` is the same typed body with Python lists (fewer repetitions), for scale.
* ``window``: the rover's map window (rover/modules/wire.py ``WINDOW`` and
  ``map_window``: three float32 layers h, v, m of a window of the map, ``nj`` x ``ni``
  cells, sliced from a larger map, some cells NaN), typed as ``<float:nj,ni>`` against
  today's three base64 strings; decoding gives the three (nj, ni) float32 arrays.
* ``rust`` (with ``--rust``; needs cargo, builds once): the same two bodies through the
  Rust crate (modules/rust): ``encode_typed`` / ``decode_typed`` and ``validate`` (the
  check central's fast lane can use), against ``encode`` / ``decode`` of JSON values.

Figures are microseconds; ``ratio`` is typed / base64 (below 1: typed is faster; the
target is at most 1.5).
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tca.formats import compile_format

__all__ = ["run", "cmd_formats", "FLOATS", "FLOATS_B64", "WINDOW", "WINDOW_B64"]

FLOATS = "{n: int, a: <float:n>}"
FLOATS_B64 = "{n: int, a: string}"
_HEAD = ("{version: int, x0: double, y0: double, res: double, ny: int, nx: int, "
         "j0: int, i0: int, nj: int, ni: int, ")
#: rover/modules/wire.py WINDOW, as it is (base64 strings) and typed
WINDOW_B64 = _HEAD + "h: string, v: string, m: string}"
WINDOW = _HEAD + "h: <float:nj,ni>, v: <float:nj,ni>, m: <float:nj,ni>}"

ROOT = Path(__file__).resolve().parent.parent


def _b64(a: np.ndarray) -> str:
    """rover/modules/wire.py floats_to_b64."""
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.float32).tobytes()).decode("ascii")


def _floats(s: str) -> np.ndarray:
    """rover/modules/wire.py b64_to_floats."""
    return np.frombuffer(base64.b64decode(s), dtype=np.float32)


def _medians(ops: dict[str, Callable[[], Any]], reps: int) -> dict[str, float]:
    """The median time of each op in microseconds, the ops run round robin ``reps`` times."""
    times: dict[str, list[int]] = {k: [] for k in ops}
    clock = time.perf_counter_ns
    for _ in range(reps):
        for k, fn in ops.items():
            t = clock()
            fn()
            times[k].append(clock() - t)
    return {k: round(statistics.median(v) / 1000.0, 2) for k, v in times.items()}


def _compare(typed: dict[str, float], b64: dict[str, float]) -> dict[str, Any]:
    enc, dec = typed["encode"], typed["decode"]
    benc, bdec = b64["encode"], b64["decode"]
    return {"typed_encode_us": enc, "typed_decode_us": dec, "b64_encode_us": benc, "b64_decode_us": bdec,
            "encode_ratio": round(enc / benc, 3), "decode_ratio": round(dec / bdec, 3),
            "ratio": round((enc + dec) / (benc + bdec), 3)}


def bench_floats(n: int, reps: int) -> dict[str, Any]:
    f, g = compile_format(FLOATS), compile_format(FLOATS_B64)
    a = np.random.default_rng(1).standard_normal(n).astype(np.float32)
    value = {"n": n, "a": a}
    data = f.encode(value)
    b64data = g.encode({"n": n, "a": _b64(a)})
    assert np.array_equal(f.decode(data, arrays="numpy")["a"], a)
    assert np.array_equal(_floats(g.decode(b64data)["a"]), a)

    def b64_decode() -> np.ndarray:
        return _floats(g.decode(b64data)["a"])

    m = _medians({"t_enc": lambda: f.encode(value), "t_dec": lambda: f.decode(data, arrays="numpy"),
                  "b_enc": lambda: g.encode({"n": n, "a": _b64(a)}), "b_dec": b64_decode}, reps)
    listed = {"n": n, "a": a.tolist()}
    lists = _medians({"encode": lambda: f.encode(listed), "decode": lambda: f.decode(data)}, max(reps // 50, 5))
    return {"n": n, "bytes": len(data), "b64_bytes": len(b64data),
            **_compare({"encode": m["t_enc"], "decode": m["t_dec"]}, {"encode": m["b_enc"], "decode": m["b_dec"]}),
            "list_encode_us": lists["encode"], "list_decode_us": lists["decode"]}


def _map(ny: int, nx: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(2)
    h = rng.standard_normal((ny, nx)).astype(np.float32)
    h[:, : nx // 3] = np.nan  # cells not seen yet
    return {"h": h, "v": np.abs(rng.standard_normal((ny, nx))).astype(np.float32),
            "m": (h + 0.01).astype(np.float32)}


def bench_window(nj: int, ni: int, reps: int) -> dict[str, Any]:
    ny, nx = nj + 40, ni + 200
    layers = _map(ny, nx)
    j0, i0 = 20, 100
    win = np.s_[j0 : j0 + nj, i0 : i0 + ni]
    f, g = compile_format(WINDOW), compile_format(WINDOW_B64)

    def head() -> dict[str, Any]:
        return {"version": 7, "x0": -1.0, "y0": -4.0, "res": 0.05, "ny": ny, "nx": nx, "j0": j0, "i0": i0,
                "nj": nj, "ni": ni}

    def typed_encode() -> bytes:  # map_window, typed
        return f.encode({**head(), "h": layers["h"][win], "v": layers["v"][win], "m": layers["m"][win]})

    def b64_encode() -> bytes:  # map_window as it is
        return g.encode({**head(), "h": _b64(layers["h"][win]), "v": _b64(layers["v"][win]),
                         "m": _b64(layers["m"][win])})

    data, b64data = typed_encode(), b64_encode()

    def typed_decode() -> list[np.ndarray]:  # apply_window's reads, typed
        w = f.decode(data, arrays="numpy")
        return [w["h"], w["v"], w["m"]]

    def b64_decode() -> list[np.ndarray]:  # apply_window's reads as they are
        w = g.decode(b64data)
        nj_, ni_ = w["nj"], w["ni"]
        return [_floats(w[k]).reshape(nj_, ni_) for k in "hvm"]

    for x, y in zip(typed_decode(), b64_decode(), strict=False):
        assert np.array_equal(x, y, equal_nan=True)
    assert np.array_equal(typed_decode()[0], layers["h"][win], equal_nan=True)
    m = _medians({"t_enc": typed_encode, "t_dec": typed_decode, "b_enc": b64_encode, "b_dec": b64_decode}, reps)
    return {"nj": nj, "ni": ni, "bytes": len(data), "b64_bytes": len(b64data),
            **_compare({"encode": m["t_enc"], "decode": m["t_dec"]}, {"encode": m["b_enc"], "decode": m["b_dec"]})}


def bench_rust(n: int, nj: int, ni: int, reps: int) -> dict[str, Any]:
    """The Rust figures: modules/rust/tests/typed.rs ``rust_bench`` (ignored by default),
    built with ``cargo test --release`` in the shared target directory."""
    from tca.tools import rust

    env = {**os.environ, **rust.cargo_env(), "TCA_BENCH_N": str(n), "TCA_BENCH_NJ": str(nj),
           "TCA_BENCH_NI": str(ni), "TCA_BENCH_REPS": str(reps)}
    cmd = ["cargo", "test", "--release", "--offline", "--test", "typed", "--", "--ignored", "--nocapture",
           "--exact", "rust_bench"]
    out = subprocess.run(cmd, cwd=ROOT / "modules" / "rust", env=env, capture_output=True, text=True)
    for line in out.stdout.splitlines() + out.stderr.splitlines():
        if line.startswith("TCA_BENCH "):
            return json.loads(line[len("TCA_BENCH "):])
    return {"error": f"cargo test exited {out.returncode}: {out.stderr[-500:]}"}


def run(n: int = 100_000, nj: int = 100, ni: int = 160, reps: int = 2000, with_rust: bool = False) -> dict[str, Any]:
    r: dict[str, Any] = {"floats": bench_floats(n, reps), "window": bench_window(nj, ni, reps), "reps": reps,
                         "numpy": np.__version__}
    if with_rust:
        r["rust"] = bench_rust(n, nj, ni, reps)
    r["target_ratio"] = 1.5
    r["ok"] = all(r[k]["ratio"] <= 1.5 for k in ("floats", "window"))
    return r


def _text(r: dict[str, Any]) -> str:
    lines = []
    for k in ("floats", "window"):
        x = r[k]
        what = f"{x['n']} floats" if k == "floats" else f"map window {x['nj']}x{x['ni']} (3 float layers)"
        lines.append(f"{what}: typed encode {x['typed_encode_us']} us, decode {x['typed_decode_us']} us; "
                     f"base64+numpy encode {x['b64_encode_us']} us, decode {x['b64_decode_us']} us; "
                     f"ratio {x['ratio']} (encode {x['encode_ratio']}, decode {x['decode_ratio']})")
    x = r["floats"]
    lines.append(f"(the same floats as Python lists: encode {x['list_encode_us']} us, decode {x['list_decode_us']} us)")
    if "rust" in r:
        lines.append("rust: " + json.dumps(r["rust"]))
    lines.append(f"target: typed within {r['target_ratio']}x of base64+numpy: {'met' if r['ok'] else 'NOT met'}")
    return "\n".join(lines)


def cmd_formats(args: argparse.Namespace) -> int:
    r = run(n=args.n, nj=args.nj, ni=args.ni, reps=args.reps, with_rust=args.rust)
    print(json.dumps(r) if args.json else _text(r))
    return 0 if r["ok"] else 1
