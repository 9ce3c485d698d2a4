"""`tca hero run`: the Hero 2000 scenario on tca's central, task trees and blackboard."""
from __future__ import annotations

import argparse
import json
from typing import Any, Callable

__all__ = ["add_parsers", "cmd_run"]


def cmd_run(args: argparse.Namespace) -> int:
    """Run the scenario; print where the outputs are and the headline figures."""
    from hero.tca_run import run_on_tca

    out = args.out or (f"out/hero-{args.scenario}" + (f"-{args.seed}" if args.scenario == "random" else ""))
    m = run_on_tca(args.scenario, seed=args.seed, out=out, progress=not args.json and not args.quiet,
                   connect=args.connect, timeout=args.timeout)
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        print(f"{m['scenario']} (seed {m['seed']}): {m['cups_delivered']}/{m['cups_total']} cups delivered, "
              f"printout {'delivered' if m['printout_delivered'] else 'NOT delivered'}, {m['collisions']} collisions, "
              f"battery min {m['battery_min']:.0%}; {m['sim_time_s']:.0f} s simulated in {m['wall_s']:.0f} s")
        print(f"beats: {', '.join(m['beats'])}")
        print(f"outputs: {out}/trace.jsonl, {out}/tree.json, {out}/paths.png, {out}/metrics.json "
              f"(logs and central's database in {out}/logs/)")
    ok = m["done"] and m["cups_delivered"] == m["cups_total"] and m["collisions"] == 0
    return 0 if ok else 1


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    """Add `tca hero run`."""
    hero = sub.add_parser("hero", help="the Hero 2000 testbed on tca",
                          description="The Hero 2000 indoor testbed (after Simmons 1990): cups, a printer, a door, "
                                      "a battery, run by tca modules through central.")
    hsub = hero.add_subparsers(dest="hero_command", metavar="COMMAND")
    hsub.required = True
    p = hsub.add_parser("run", help="run a scenario and write trace, trees, picture and metrics",
                        description="Start a central on a free loopback port (or use --connect), the simulated "
                                    "world and the robot's modules, run the scenario, and write DIR/trace.jsonl, "
                                    "DIR/tree.json, DIR/paths.png and DIR/metrics.json. Exit 1 if a cup is left or "
                                    "the robot collided.")
    p.add_argument("--scenario", choices=["paper", "random"], default="paper",
                   help="the 1990 paper's story, or a variant generated from --seed")
    p.add_argument("--seed", type=int, default=0, help="the random variant's seed (default 0)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default out/hero-paper or out/hero-random-SEED)")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="use the central at ENDPOINT instead of starting one")
    p.add_argument("--timeout", type=float, default=300.0, help="wall seconds before giving up (default 300)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--quiet", "-q", action="store_true", help="do not print the beats as they happen")
    p.set_defaults(fn=cmd_run)
