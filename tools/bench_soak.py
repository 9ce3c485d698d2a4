"""`tca bench soak`: many modules exchanging routed messages and blackboard writes for a
while, with every answer checked; central's memory watched; module deaths timed.

One run starts its own central on a free loopback port and ``modules`` (default 8) soak
modules: ``processes`` (default 5) of them separate processes (``python -m
tca.tools.bench_soak --worker I``), the rest Module objects in this process. Module I handles
query ``soak<I>.echo`` (it answers its input and its own index) and, when asked by
``soak<I>.run``, sends its share of the queries round-robin to the others and its share of
the blackboard writes (keys ``soak.m<I>.k<J>``, the value the write's sequence number),
each with a window of requests in flight, counting every reply it gets:

* a query is *received* when exactly one ok reply came with the right value (the input
  echoed by the module it was sent to); *lost* when no ok reply came (an error reply, or
  none); *duplicated* counts replies beyond the first, and deliveries a handler saw twice;
* a write is *acked* when its one ok reply came; at the end every key is read back: its
  value must be the last one written and its version the number of writes (none lost or
  applied twice).

Each query carries the module's timeout (``msg_timeout``, default 3 s: answers take
milliseconds). zenoh keeps a get's state until its timeout, so central's memory rises for
the first ``msg_timeout`` seconds of load and is flat after that. Central's RSS is read
(psutil) after a warm-up (``warmup``, default 25 % of the load, a few seconds: longer than
``msg_timeout``), after each of ``chunks`` parts of the rest, and at the end:
``rss_growth_mb`` (end minus after warm-up), ``rss_growth_last_half_mb``. Then ``deaths`` (default 5) throw-away module processes are started and
SIGKILLed one by one; ``detect_death_ms`` is the median time from the kill to central no
longer listing the module (polling ``tca/central/ctl/modules``).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, cast

import zenoh

from tca.protocol import client_config, key_bb, key_ctl, open_client, pack_fixed
from tca.sdk import Module
from tca.tools import procs

__all__ = ["run", "add_bench", "cmd_soak"]

ECHO_FORMAT = "{src: int, seq: long, v: double}"
ECHO_REPLY = "{src: int, seq: long, v: double, by: int}"
KEYS = 64        # blackboard keys per module; writes go round-robin over them
WINDOW = 32      # requests in flight per module and kind (<= KEYS: writes to one key stay ordered)
_NONE = zenoh.ConsolidationMode.NONE
_CB = zenoh.handlers.Callback


def _value(src: int, seq: int) -> float:
    return src * 1e7 + seq * 0.5  # exact in a double


def _key(idx: int, n: int) -> str:
    return f"soak.m{idx}.k{n % KEYS}"


class Worker:
    """One soak module: handles its echo, and sends its share when asked (``soak<I>.run``)."""

    def __init__(self, idx: int, address: str | None = None, timeout: float = 30.0) -> None:
        self.idx = idx
        self.m = Module(f"soak{idx}", connect=address, capacity=4, timeout=timeout)
        self.seen: collections.Counter = collections.Counter()
        self._lock = threading.Lock()
        m = self.m

        @m.handler(f"soak{idx}.echo", format=ECHO_FORMAT, reply_format=ECHO_REPLY, inline=True)
        def echo(x: dict[str, Any]) -> dict[str, Any]:
            with self._lock:
                self.seen[(x["src"], x["seq"])] += 1
            return dict(x, by=idx)

        m.resource(f"soak{idx}.ctl", 1)  # the long-running control handlers stay out of the echo's way

        @m.handler(f"soak{idx}.run", format="string", reply_format="string", resource=f"soak{idx}.ctl")
        def run_share(params: str) -> str:
            return json.dumps(self.work(**json.loads(params)))

        @m.handler(f"soak{idx}.report", reply_format="string", resource=f"soak{idx}.ctl")
        def report(_: Any) -> str:
            with self._lock:
                return json.dumps({"handled": sum(self.seen.values()),
                                   "dup": sum(c - 1 for c in self.seen.values() if c > 1)})

    # -- sending ------------------------------------------------------------------------
    def work(self, peers: list[int], messages: int, writes: int, seq0: int = 0, wseq0: int = 0,
             timeout: float = 30.0) -> dict[str, Any]:
        out: dict[str, Any] = {}
        t0 = time.monotonic()
        th = threading.Thread(target=lambda: out.update(self._writes(writes, wseq0, timeout)), daemon=True)
        th.start()
        out.update(self._queries(peers, messages, seq0, timeout))
        th.join()
        out["elapsed_s"] = round(time.monotonic() - t0, 3)
        return out

    def _queries(self, peers: list[int], n: int, seq0: int, timeout: float) -> dict[str, Any]:
        m, idx = self.m, self.idx
        window = threading.Semaphore(WINDOW)
        lock = threading.Lock()
        replies: collections.Counter = collections.Counter()
        good: set[int] = set()
        wrong: list[str] = []
        errors: collections.Counter = collections.Counter()
        for i in range(n):
            seq = seq0 + i
            peer = peers[i % len(peers)]
            name = f"soak{peer}.echo"
            data = {"src": idx, "seq": seq, "v": _value(idx, seq)}
            # The SDK's own send path (format, header), then a get whose replies we count
            # ourselves: Pending would hide a second reply.
            info = m.message_info(name)  # what the SDK's send path does (format, header), by its public parts
            body = info.fmt.encode(data) if info.fmt is not None else b""
            att = pack_fixed(info.code, m.next_message_id(), 0, int(m.timeout * 1000)) + info.tail
            window.acquire()

            def on_reply(r: zenoh.Reply, seq: int = seq, data: dict = data, peer: int = peer,
                         info: Any = info) -> None:
                with lock:
                    replies[seq] += 1
                    first = replies[seq] == 1
                if not first:
                    return
                if r.ok is not None:
                    try:
                        got = info.rfmt.decode(r.ok.payload.to_bytes())
                    except Exception as e:  # noqa: BLE001
                        got = repr(e)
                    if got == dict(data, by=peer):
                        with lock:
                            good.add(seq)
                    else:
                        with lock:
                            wrong.append(f"seq {seq}: sent {data} to soak{peer}, got {got}")
                else:
                    err = cast(zenoh.ReplyError, r.err)  # not ok: an error reply
                    try:
                        kind = json.loads(err.payload.to_bytes()).get("kind", "?")
                    except ValueError:
                        kind = err.payload.to_bytes().decode(errors="replace")[:40]
                    with lock:
                        errors[kind] += 1

            info.querier.get(_CB(on_reply, window.release, indirect=False), payload=body, attachment=att)
        for _ in range(WINDOW):  # all answered (or timed out)
            if not window.acquire(timeout=timeout + 5):
                break
        return {"sent": n, "received": len(good), "wrong": wrong[:10], "wrong_n": len(wrong),
                "errors": dict(errors), "no_reply": n - len(replies),
                "dup_replies": sum(c - 1 for c in replies.values() if c > 1)}

    def _writes(self, n: int, wseq0: int, timeout: float) -> dict[str, Any]:
        s, idx = self.m.session, self.idx
        window = threading.Semaphore(min(WINDOW, KEYS))
        lock = threading.Lock()
        acks: collections.Counter = collections.Counter()
        errors: collections.Counter = collections.Counter()
        last: dict[str, int] = {}
        count: collections.Counter = collections.Counter()
        key_set = key_bb("set", self.m.name)
        for i in range(n):
            wseq = wseq0 + i
            key = _key(idx, wseq)
            last[key] = wseq
            count[key] += 1
            body = json.dumps({"key": key, "value": wseq}).encode()
            window.acquire()

            def on_reply(r: zenoh.Reply, wseq: int = wseq) -> None:
                with lock:
                    acks[wseq] += 1
                    if acks[wseq] == 1 and r.err is not None:
                        try:
                            errors[json.loads(r.err.payload.to_bytes()).get("kind", "?")] += 1
                        except ValueError:
                            errors["?"] += 1

            s.get(key_set, _CB(on_reply, window.release, indirect=False), payload=body, timeout=timeout,
                  consolidation=_NONE)
        for _ in range(min(WINDOW, KEYS)):
            if not window.acquire(timeout=timeout + 5):
                break
        ok = sum(1 for w, c in acks.items() if c >= 1) - sum(errors.values())
        return {"writes": n, "write_acked": ok, "write_errors": dict(errors),
                "write_no_reply": n - len(acks), "write_dup_replies": sum(c - 1 for c in acks.values() if c > 1),
                "last": last, "count": dict(count)}


# -- the run ------------------------------------------------------------------------------
def _split(total: int, parts: int) -> list[int]:
    return [total // parts + (1 if i < total % parts else 0) for i in range(parts)]


def _listed(session: zenoh.Session, name: str) -> bool | None:
    for r in session.get(key_ctl("modules"), payload=b"{}", timeout=2.0, consolidation=_NONE):
        if r.ok is not None:
            return any(m["name"] == name for m in json.loads(r.ok.payload.to_bytes())["modules"])
    return None


def _time_deaths(address: str, tmp: Path, deaths: int, probe: zenoh.Session) -> list[float]:
    out: list[float] = []
    for k in range(deaths):
        name = f"victim{k}"
        p = procs.start_python(["-m", "tca.tools.bench_soak", "--victim", name], address=address,
                               log=tmp / f"{name}.log")
        try:
            def registered(name: str = name) -> bool:
                return _listed(probe, name) is True

            procs.wait_for(registered, 30, f"{name} to register")
            time.sleep(0.1)
            t0 = time.perf_counter()
            os.kill(p.pid, signal.SIGKILL)
            while _listed(probe, name) is not False:  # None: no answer (yet); keep asking
                if time.perf_counter() - t0 > 30:
                    raise TimeoutError(f"central still lists {name} 30 s after SIGKILL")
                time.sleep(0.002)
            out.append((time.perf_counter() - t0) * 1000.0)
        finally:
            procs.stop(p)
    return out


def run(messages: int = 50000, writes: int = 20000, *, modules: int = 8, processes: int = 5,
        deaths: int = 5, warmup: float = 0.25, chunks: int = 4, timeout: float = 30.0,
        msg_timeout: float = 3.0, central_env: dict[str, str] | None = None,
        progress: bool = False) -> dict[str, Any]:
    import psutil

    if modules < 2 or not 0 <= processes <= modules:
        raise ValueError("need at least 2 modules, and at most that many processes")
    tmp = Path(tempfile.mkdtemp(prefix="tca-bench-soak-"))
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp / "soak.db", log=tmp / "central.log", env=central_env)
    started = [central]
    local: list[Worker] = []
    probe = open_client(client_config(address))
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if progress else (lambda *a: None)
    try:
        cproc = psutil.Process(central.pid)
        for i in range(processes):
            started.append(procs.start_python(["-m", "tca.tools.bench_soak", "--worker", str(i), "--timeout",
                                               str(msg_timeout)], address=address, log=tmp / f"soak{i}.log"))
        for i in range(processes, modules):
            w = Worker(i, address, msg_timeout)
            w.m.connect()
            local.append(w)
        procs.wait_for(lambda: all(procs.central_has(address, f"soak{i}.run") for i in range(modules)), 60,
                       "the soak modules to register")
        say(f"soak: {modules} modules up ({processes} processes); central pid {central.pid}")
        with Module("soak-coord", connect=address, timeout=600.0) as coord:
            seqs = [0] * modules
            wseqs = [0] * modules
            totals: dict[str, Any] = collections.defaultdict(int)
            errors: collections.Counter = collections.Counter()
            wrong: list[str] = []
            last: dict[str, int] = {}
            count: collections.Counter = collections.Counter()

            def phase(n_msgs: int, n_writes: int) -> float:
                shares, wshares = _split(n_msgs, modules), _split(n_writes, modules)
                t0 = time.monotonic()
                pend = []
                for i in range(modules):
                    params = {"peers": [j for j in range(modules) if j != i], "messages": shares[i],
                              "writes": wshares[i], "seq0": seqs[i], "wseq0": wseqs[i], "timeout": timeout}
                    pend.append(coord.query_async(f"soak{i}.run", json.dumps(params), timeout=600.0))
                    seqs[i] += shares[i]
                    wseqs[i] += wshares[i]
                for p in pend:
                    r = json.loads(p.result(620.0))
                    for k in ("sent", "received", "wrong_n", "no_reply", "dup_replies", "writes", "write_acked",
                              "write_no_reply", "write_dup_replies"):
                        totals[k] += r[k]
                    errors.update(r["errors"])
                    errors.update({f"bb:{k}": v for k, v in r["write_errors"].items()})
                    wrong.extend(r["wrong"])
                    last.update(r["last"])
                    count.update(r["count"])
                return time.monotonic() - t0

            warm_m, warm_w = int(messages * warmup), int(writes * warmup)
            phase(warm_m, warm_w)
            rss0 = cproc.memory_info().rss
            peak = [rss0]
            sampling = threading.Event()

            def sample() -> None:
                while not sampling.wait(0.25):
                    try:
                        peak[0] = max(peak[0], cproc.memory_info().rss)
                    except psutil.Error:
                        return

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            say(f"soak: warm-up done ({warm_m} messages, {warm_w} writes); central RSS {rss0 / 2**20:.1f} MB")
            # the main load in ``chunks`` equal parts, RSS after each: flat, or growing per part?
            elapsed, series = 0.0, []
            for n_m, n_w in zip(_split(messages - warm_m, chunks), _split(writes - warm_w, chunks), strict=False):
                elapsed += phase(n_m, n_w)
                series.append(round(cproc.memory_info().rss / 2**20, 1))
            sampling.set()
            sampler.join()
            rss1 = cproc.memory_info().rss
            say(f"soak: main phase done in {elapsed:.1f} s; central RSS {rss1 / 2**20:.1f} MB")
            # every write readable with its final value, applied exactly once
            bb_wrong: list[str] = []
            for key, want in last.items():
                fact = coord.bb.get(key)
                if fact.value != want or fact.version != count[key]:
                    bb_wrong.append(f"{key}: value {fact.value} version {fact.version}, "
                                    f"want {want} after {count[key]} writes")
            handled = dup_handled = 0
            for i in range(modules):
                rep = json.loads(coord.query(f"soak{i}.report", timeout=30.0))
                handled += rep["handled"]
                dup_handled += rep["dup"]
        say("soak: timing module deaths")
        death_ms = _time_deaths(address, tmp, deaths, probe) if deaths else []
        sent, received = totals["sent"], totals["received"]
        return {
            "modules": modules, "processes": processes,
            "sent": sent, "received": received, "lost": sent - received,
            "duplicated": totals["dup_replies"] + dup_handled,
            "wrong_values": totals["wrong_n"], "no_reply": totals["no_reply"],
            "handled": handled, "errors": dict(errors),
            "bb_writes": totals["writes"], "bb_acked": totals["write_acked"],
            "bb_lost": totals["writes"] - totals["write_acked"], "bb_dup_replies": totals["write_dup_replies"],
            "bb_keys": len(last), "bb_wrong_final": len(bb_wrong),
            "rss_start_mb": round(rss0 / 2**20, 1), "rss_end_mb": round(rss1 / 2**20, 1),
            "rss_peak_mb": round(peak[0] / 2**20, 1), "rss_growth_mb": round((rss1 - rss0) / 2**20, 2),
            "rss_by_chunk_mb": series,
            "rss_growth_last_half_mb": round(series[-1] - series[len(series) // 2 - 1], 2) if len(series) > 1 else None,
            "main_phase_s": round(elapsed, 2),
            "msgs_per_s": round((messages - warm_m) / elapsed) if elapsed else None,
            "writes_per_s": round((writes - warm_w) / elapsed) if elapsed else None,
            "detect_death_ms": round(statistics.median(death_ms), 1) if death_ms else None,
            "detect_death_all_ms": [round(x, 1) for x in death_ms],
            "examples": {"wrong": wrong[:5], "bb_wrong": bb_wrong[:5]},
        }
    finally:
        for w in local:
            w.m.close()
        try:
            probe.close()
        except Exception:  # noqa: BLE001
            pass
        for p in reversed(started):
            procs.stop(p)
        procs.close_probes()
        shutil.rmtree(tmp, ignore_errors=True)


# -- the CLI ----------------------------------------------------------------------------------
def cmd_soak(args: argparse.Namespace) -> int:
    r = run(messages=args.messages, writes=args.writes, msg_timeout=args.msg_timeout, warmup=args.warmup,
            progress=not args.json)
    if args.json:
        print(json.dumps(r))
    else:
        print("\n".join(f"{k}: {v}" for k, v in r.items()))
    bad = r["lost"] or r["duplicated"] or r["wrong_values"] or r["bb_lost"] or r["bb_wrong_final"]
    return 1 if bad else 0


def add_bench(b: Any) -> None:
    """Register ``soak`` on the subparsers of ``tca bench`` (see tools/cli_bench.py)."""
    q = b.add_parser("soak", help="8 modules, routed messages and blackboard writes: none lost or duplicated, "
                                  "central's memory flat, module death detection time",
                     description="Soak: 8 modules (5 processes) exchange routed queries and blackboard writes; "
                                 "every answer and every final value is checked; central's RSS growth and the "
                                 "time to notice a SIGKILLed module are measured. Exit 1 if anything was lost.")
    q.add_argument("--messages", type=int, default=50000, help="routed queries in all (default 50000)")
    q.add_argument("--writes", type=int, default=20000, help="blackboard writes in all (default 20000)")
    q.add_argument("--msg-timeout", type=float, default=3.0, metavar="S",
                   help="each query's timeout (default 3 s; central keeps a get's state this long)")
    q.add_argument("--warmup", type=float, default=0.25, metavar="FRACTION",
                   help="share of the load before the memory baseline is read (default 0.25)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_soak)


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="a soak worker or victim process (started by run())")
    p.add_argument("--worker", type=int)
    p.add_argument("--timeout", type=float, default=30.0, help="the worker's message timeout")
    p.add_argument("--victim")
    a = p.parse_args(argv)
    if a.worker is not None:
        Worker(a.worker, timeout=a.timeout).m.run()
    elif a.victim:
        with Module(a.victim) as m:
            @m.handler(f"{a.victim}.ping")
            def ping(_: Any) -> None:
                return None
            m.run()
    return 0


if __name__ == "__main__":
    sys.exit(_main())
