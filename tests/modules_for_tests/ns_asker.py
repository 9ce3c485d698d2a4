"""A module driven over stdin/stdout, for tests whose process cannot reach central itself
(central inside a network namespace): one JSON request a line in, one JSON answer a line out.

    {"op": "query", "name": "add", "data": {"a": 1, "b": 2}, "timeout": 2.0}
        -> {"ok": true, "value": 3, "elapsed": 0.004}
        -> {"ok": false, "error": "Timeout", "kind": "timeout", "message": "...", "elapsed": 2.0}
    {"op": "handlers", "name": "add"}   -> {"ok": true, "value": ["adder"]}   (central's describe)
    {"op": "modules"}                   -> {"ok": true, "value": {...}}       (central's modules)
    {"op": "alive"}                     -> {"ok": true, "value": ["tca/alive/adder/3f..", ...]}
                                           (zenoh liveliness tokens seen through central)
    {"op": "raw", "key": "tca/handle/adder"}  -> {"ok": true, "value": [{"ok": false, "text": ".."}]}
                                           (a bare zenoh get: is that queryable reachable?)
    {"op": "quit"}

Prints {"ready": true, ...} once connected. Usage: python -m tests.modules_for_tests.ns_asker NAME
"""
from __future__ import annotations

import json
import sys
import time

from tca.errors import NotConnected, TcaError
from tca.sdk import Module


def _answer(doc: dict) -> None:
    sys.stdout.write(json.dumps(doc) + "\n")
    sys.stdout.flush()


def main() -> int:
    name = sys.argv[1] if len(sys.argv) > 1 else "asker"
    # Central's router may accept the session a moment before its queryables exist (the
    # register get then has no answer): retry with a fresh module until it registers.
    deadline = time.monotonic() + 20.0
    while True:
        try:
            m = Module(name).connect(retry_for=max(0.1, deadline - time.monotonic()))
            break
        except NotConnected:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.1)
    _answer({"ready": True, "module": name, "central": m.address})
    try:
        for line in sys.stdin:
            if not line.strip():
                continue
            req = json.loads(line)
            op = req.get("op")
            if op == "quit":
                break
            t0 = time.monotonic()
            try:
                if op == "query":
                    value = m.query(req["name"], req.get("data"), timeout=req.get("timeout"))
                elif op == "handlers":
                    value = m.describe(req["name"], timeout=req.get("timeout", 2.0)).get(
                        "handlers", [])
                elif op == "modules":
                    value = m.modules(timeout=req.get("timeout", 2.0))
                elif op == "alive":
                    value = sorted(str(r.ok.key_expr) for r in m.session.liveliness().get(
                        "tca/alive/**", timeout=req.get("timeout", 2.0)) if r.ok is not None)
                elif op == "raw":
                    value = [{"ok": r.ok is not None,
                              "text": (r.ok or r.err).payload.to_bytes().decode("utf-8", "replace")}
                             for r in m.session.get(req["key"], timeout=req.get("timeout", 2.0))]
                else:
                    raise ValueError(f"unknown op {op!r}")
                _answer({"ok": True, "value": value, "elapsed": time.monotonic() - t0})
            except (TcaError, ValueError, KeyError) as e:
                _answer({"ok": False, "error": type(e).__name__, "kind": getattr(e, "kind", ""),
                         "message": str(e), "elapsed": time.monotonic() - t0})
    finally:
        m.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
