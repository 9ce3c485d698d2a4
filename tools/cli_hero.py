"""`tca hero run | audit | sweep`: the Hero 2000 scenario on tca's central, task trees and
blackboard; the audit of a run from its trace; a sweep of generated variants."""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

__all__ = ["add_parsers", "cmd_run", "cmd_audit", "cmd_sweep", "parse_seeds", "sweep"]


def cmd_run(args: argparse.Namespace) -> int:
    """Run the scenario; print where the outputs are and the headline figures."""
    from .cli_rover import bad_input, unwritable

    if args.seed < 0:
        return bad_input("tca hero run", f"--seed must be >= 0, got {args.seed}")
    out = args.out or (f"out/hero-{args.scenario}" + (f"-{args.seed}" if args.scenario == "random" else ""))
    why = unwritable(out)
    if why:
        return bad_input("tca hero run", why)
    from tca.hero.tca_run import run_on_tca
    from tca.tools.view.report import snapshot_view

    m = run_on_tca(args.scenario, seed=args.seed, out=out, progress=not args.json and not args.quiet,
                   connect=args.connect, timeout=args.timeout, stall=args.stall, max_sim=args.max_sim,
                   snapshot=snapshot_view)
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        print(f"{m['scenario']} (seed {m['seed']}): {m['cups_delivered']}/{m['cups_total']} cups delivered, "
              f"printout {'delivered' if m['printout_delivered'] else 'NOT delivered'}, {m['collisions']} collisions, "
              f"battery min {m['battery_min']:.0%}; {m['sim_time_s']:.0f} s simulated in {m['wall_s']:.0f} s")
        print(f"beats: {', '.join(m['beats'])}")
        a = m["audit"]
        print("audit: " + ("every invariant holds" if a["ok"] else "FAILED: " + "; ".join(a["failures"])))
        for w in a.get("warnings", []):
            print(f"audit warning: {w}")
        print(f"outputs: {out}/trace.jsonl, {out}/tree.json, {out}/paths.png, {out}/metrics.json "
              f"(logs and central's database in {out}/logs/)")
    return 0 if m["audit"]["ok"] else 1


def cmd_audit(args: argparse.Namespace) -> int:
    """Recompute the invariants of a run from its trace.jsonl."""
    from tca.hero.audit import audit_file

    path = Path(args.trace)
    if not path.exists():
        print(f"tca hero audit: no such file: {path}", file=sys.stderr)
        return 4
    try:
        r = audit_file(path)
    except (ValueError, KeyError, TypeError) as e:
        print(f"tca hero audit: {path} is not a Hero trace: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r, indent=2, default=str))
    else:
        f = r["figures"]
        for name, ok in r["invariants"].items():
            print(f"{'ok  ' if ok else 'FAIL'} {name}")
        for line in r["failures"]:
            print(f"failure: {line}")
        for w in r["warnings"]:
            print(f"warning: {w}")
        print(f"{f.get('cups_delivered')}/{f.get('cups_total')} cups, printout "
              f"{'delivered' if f.get('printout_delivered') else 'not delivered'}"
              f"{'' if f.get('printout_requested') else ' (none requested)'}, {f.get('collisions')} collisions, "
              f"{f.get('contacts')} contacts, min clearance {f.get('min_clearance_m')} m "
              f"({(f.get('min_clearance') or {}).get('with')}), battery min {f.get('battery_min')}, "
              f"{f.get('sim_time_s')} s simulated, {f.get('poses')} poses")
    return 0 if r["ok"] else 1


def parse_seeds(text: str) -> list[int]:
    """``"1-100"``, ``"5,17,36"``, ``"1-10,17"`` -> the seeds, in order, each once (all >= 0)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        a, dash, b = part.partition("-")
        try:
            lo, hi = (int(a), int(b)) if dash else (int(part), int(part))
        except ValueError:
            raise ValueError(f"{part!r} is not a seed (N >= 0) or a range of seeds (A-B)") from None
        if hi < lo:
            raise ValueError(f"seed range {part!r} is empty")
        out.extend(range(lo, hi + 1))
    return list(dict.fromkeys(out))  # each seed once, in the order given


def _one(scenario: str, seed: int, out: Path, keep: str, stall: float | None,
         max_sim: float | None) -> dict[str, Any]:
    """Run and audit one seed; what the sweep reports of it."""
    from tca.hero.tca_run import run_on_tca

    d = out / f"seed-{seed}"
    t0 = time.monotonic()
    try:
        m = run_on_tca(scenario, seed=seed, out=d, progress=False, stall=stall, max_sim=max_sim)
    except Exception as e:  # a run that broke: a failure of this seed, the sweep goes on
        return {"seed": seed, "ok": False, "failures": [f"run: {type(e).__name__}: {e}"], "warnings": [],
                "wall_s": round(time.monotonic() - t0, 1), "out": str(d)}
    a = m["audit"]
    res = {"seed": seed, "ok": a["ok"], "failures": a["failures"], "warnings": a["warnings"],
           "cups": f"{m['cups_delivered']}/{m['cups_total']}", "printout_requested": m["printer_requested"],
           "printout_delivered": m["printout_delivered"], "collisions": m["collisions"], "contacts": m["contacts"],
           "min_clearance_m": m["min_clearance_m"], "battery_min": m["battery_min"], "sim_time_s": m["sim_time_s"],
           "wall_s": m["wall_s"], "end": m["end"], "out": str(d)}
    if keep == "none" or (keep == "failed" and a["ok"]):  # the trace and metrics stay: they are small
        shutil.rmtree(d / "logs", ignore_errors=True)
        for name in ("view.png", "tree.json"):
            (d / name).unlink(missing_ok=True)
    return res


def sweep(seeds: list[int], scenario: str = "random", out: str | Path = "out/hero-sweep", jobs: int = 1,
          keep: str = "failed", stall: float | None = None, max_sim: float | None = None,
          say: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)) -> dict[str, Any]:
    """Run and audit every seed (``jobs`` at a time); the sweep's JSON document."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    results: dict[int, dict[str, Any]] = {}

    def run(seed: int) -> dict[str, Any]:
        r = _one(scenario, seed, out, keep, stall, max_sim)
        results[seed] = r
        n = len(results)
        line = (f"[{n}/{len(seeds)}] seed {seed}: " + ("ok" if r["ok"] else "FAIL") +
                (f" ({r.get('cups')} cups, {r.get('collisions')} collisions, min clearance {r.get('min_clearance_m')}"
                 f" m, {r.get('sim_time_s')} s simulated, {r.get('wall_s')} s)" if "cups" in r else
                 f" ({r.get('wall_s')} s)"))
        say(line + ("" if r["ok"] else " -- " + "; ".join(r["failures"])))
        return r

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        list(pool.map(run, seeds))
    ordered = [results[s] for s in seeds]
    failed = [r for r in ordered if not r["ok"]]
    doc = {"scenario": scenario, "seeds": len(seeds), "passed": len(seeds) - len(failed), "failed": len(failed),
           "wall_s": round(time.monotonic() - t0, 1), "out": str(out),
           "failures": [{"seed": r["seed"], "failures": r["failures"], "out": r["out"]} for r in failed],
           "warnings": [{"seed": r["seed"], "warnings": r["warnings"]} for r in ordered if r.get("warnings")],
           "results": ordered}
    (out / "sweep.json").write_text(json.dumps(doc, indent=1))
    return doc


def _progress(total: int, quiet: bool) -> tuple[Callable[[str], None], Callable[[], None]]:
    """A tqdm bar on stderr over ``total`` seeds: (say a seed's line and advance, close)."""
    if quiet:
        return (lambda line: None), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, unit="seed", desc="hero sweep", file=sys.stderr)

    def say(line: str) -> None:
        bar.write(line, file=sys.stderr)
        if bar.n < (bar.total or 0):  # never past the total (tqdm's "clamping frac")
            bar.update(1)

    return say, bar.close


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run generated variants over a range of seeds, audit each; JSON on stdout."""
    from .cli_rover import bad_input, unwritable

    cmd = "tca hero sweep"
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        return bad_input(cmd, f"bad --seeds {args.seeds!r}: {e} (write e.g. 1-100, 5,17,36 or 1-10,17)")
    if not seeds:
        return bad_input(cmd, f"--seeds {args.seeds!r} names no seeds (write e.g. 1-100)")
    if args.jobs < 1:
        return bad_input(cmd, f"--jobs must be >= 1, got {args.jobs}")
    why = unwritable(args.out)
    if why:
        return bad_input(cmd, why)
    say, close = _progress(len(seeds), args.quiet)
    try:
        doc = sweep(seeds, args.scenario, args.out, args.jobs, args.keep, args.stall, args.max_sim, say=say)
    finally:
        close()
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(f"{doc['passed']}/{doc['seeds']} seeds pass every invariant ({doc['wall_s']:.0f} s); "
              f"results in {doc['out']}/sweep.json")
        for f in doc["failures"]:
            print(f"seed {f['seed']}: " + "; ".join(f["failures"]) + f" ({f['out']})")
    return 0 if doc["failed"] == 0 else 1


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    """Add `tca hero run`, `tca hero audit`, `tca hero sweep`."""
    hero = sub.add_parser("hero", help="the Hero 2000 testbed on tca",
                          description="The Hero 2000 indoor testbed (after Simmons 1990): cups, a printer, a door, "
                                      "a battery, run by tca modules through central.")
    hsub = hero.add_subparsers(dest="hero_command", metavar="COMMAND")
    hsub.required = True
    p = hsub.add_parser("run", help="run a scenario and write trace, trees, picture and metrics",
                        description="Start a central on a free loopback port (or use --connect), the simulated "
                                    "world and the robot's modules, run the scenario, and write DIR/trace.jsonl, "
                                    "DIR/tree.json, DIR/paths.png and DIR/metrics.json. The run gives up when "
                                    "nothing progresses for --stall wall seconds or past --max-sim simulated "
                                    "seconds. Exit 1 unless the audit of the trace finds every invariant holding "
                                    "(every cup and the printout delivered, no collision, no task node left "
                                    "unfinished, ...; see `tca hero audit`).")
    p.add_argument("--scenario", choices=["paper", "random"], default="paper",
                   help="the 1990 paper's story, or a variant generated from --seed")
    p.add_argument("--seed", type=int, default=0, help="the random variant's seed (default 0)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default out/hero-paper or out/hero-random-SEED)")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="use the central at ENDPOINT instead of starting one")
    p.add_argument("--stall", type=float, default=None, metavar="S",
                   help="give up after S wall seconds without progress (default 120)")
    p.add_argument("--max-sim", type=float, default=None, metavar="S",
                   help="give up past S simulated seconds (default 7200)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="also give up after S wall seconds in all (default: no such limit)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress on stderr (the bar and the beats as they happen)")
    p.set_defaults(fn=cmd_run)

    a = hsub.add_parser("audit", help="recompute a run's invariants from its trace.jsonl",
                        description="Check a run from its trace alone: the mission finished, every cup in the bin "
                                    "and the printout on the desk at the end, no contact of the base (its contact "
                                    "records, and its poses against the layout, the obstacles and the door), no "
                                    "task node left unfinished, the battery never empty, poses at the trace's rate "
                                    "without gaps, priorities kept, every scenario event applied. Exit 0 if all "
                                    "hold, 1 if not, 4 if there is no such file.")
    a.add_argument("trace", metavar="TRACE", help="a trace.jsonl, or the run's output directory")
    a.add_argument("--json", action="store_true", help="print the whole result as JSON")
    a.set_defaults(fn=cmd_audit)

    s = hsub.add_parser("sweep", help="run and audit generated variants over a range of seeds",
                        description="Run the random scenario for each seed (each with its own central on a free "
                                    "port), audit each trace, and report: progress on stderr, one JSON document "
                                    "on stdout with --json (per seed: outcome, figures, failures; the failures "
                                    "listed), also written to DIR/sweep.json. Exit 0 only if every seed passes.")
    s.add_argument("--seeds", default="1-100", help="seeds: a range and/or a list, e.g. 1-100 or 5,17,36 "
                                                     "(default 1-100)")
    s.add_argument("--scenario", choices=["random", "paper"], default="random", help="default random")
    s.add_argument("--out", default="out/hero-sweep", metavar="DIR",
                   help="where each seed's outputs go, DIR/seed-N (default out/hero-sweep)")
    s.add_argument("--jobs", "-j", type=int, default=1, help="seeds run at once (default 1)")
    s.add_argument("--keep", choices=["failed", "all", "none"], default="failed",
                   help="whose logs, trees and view to keep besides trace and metrics (default: failed seeds')")
    s.add_argument("--stall", type=float, default=None, metavar="S", help="per run (default 120)")
    s.add_argument("--max-sim", type=float, default=None, metavar="S", help="per run (default 7200)")
    s.add_argument("--json", action="store_true", help="print the sweep's JSON document on stdout")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar and no per-seed lines on stderr")
    s.set_defaults(fn=cmd_sweep)
