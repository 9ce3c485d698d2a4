"""`tca rover run ...` (the rover through central), `tca rover sweep ...` (standalone walks
over many seeds) and the `tca bench terrain` and `tca bench rover-sweep` subcommands.

Heavy imports (numpy, pybullet, open3d) happen only when a command runs, so building
the `tca` parser stays cheap.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

__all__ = ["add_parsers", "add_bench", "cmd_run", "cmd_sweep", "cmd_bench_terrain", "TERRAINS", "unwritable",
           "bad_input", "EXIT_USAGE"]

EXIT_USAGE = 2
"""Exit status for bad input (as argparse's own errors)."""

TERRAINS = ("flat", "rocky", "slope", "ditch", "steps")  # rover.terrain.KINDS, without importing numpy
BENCH_TARGETS = {"fuse_100k_p50_ms": 5.0, "footfall_p50_ms": 20.0}


def bad_input(cmd: str, message: str) -> int:
    """Say what was wrong with the command line, in one line on stderr; the exit status for it."""
    print(f"{cmd}: {message}", file=sys.stderr)
    return EXIT_USAGE


def unwritable(out: str | os.PathLike) -> str | None:
    """Why the output directory ``out`` cannot be written (made if missing), or None if it can."""
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        return f"cannot write the output directory {path}: {e.strerror or e} (give --out a directory you can write)"
    return None


def cmd_run(args: argparse.Namespace) -> int:
    """Run the rover's modules through central; print the figures and where the report is."""
    cmd = "tca rover run"
    if args.seed < 0:
        return bad_input(cmd, f"--seed must be >= 0, got {args.seed}")
    if not args.distance > 0:
        return bad_input(cmd, f"--distance must be > 0 metres, got {args.distance:g}")
    why = unwritable(args.out)
    if why:
        return bad_input(cmd, why)
    from tca.rover.tca_run import run_on_tca
    from tca.tools.view.report import snapshot_view

    m = run_on_tca(args.terrain, args.seed, args.distance, args.testbed, args.out, progress=not args.quiet,
                   connect=args.connect, snapshot=snapshot_view)
    out = Path(args.out)
    report = out / "report.md"
    if args.json:  # one JSON document on stdout, nothing else
        print(json.dumps({**m, "report": str(report), "out": str(out)}, indent=2))
    else:
        print(f"{m['testbed']} on {m['terrain']} (seed {m['seed']}): {m['distance_m']} m in {m['steps']} steps, "
              f"{m['falls']} falls, {m['collisions']} collisions, {m['guarded_stops']} guarded stops; "
              f"ended: {m['ended']}; {m['wall_s']} s ({m['wall_s_per_m']} s/m), map RMSE {m['map_rmse_m']} m")
        print(f"report: {report}  (metrics.json, map.png, tree.json beside it; logs in {out / 'logs'})")
    return 0 if m["falls"] == 0 and m["ended"] == "distance reached" else 1


def _seed_list(args: argparse.Namespace) -> list[int]:
    return list(range(args.first_seed, args.first_seed + args.seeds))


def cmd_sweep(args: argparse.Namespace) -> int:
    """Walk each terrain over ``--seeds`` seeds; print the falls and failures per terrain."""
    from tca.rover.sweep import failed, sweep

    cmd = "tca rover sweep"
    if args.seeds < 1 or args.first_seed < 0:
        return bad_input(cmd, f"seeds must be --first-seed >= 0 and --seeds >= 1, got --first-seed "
                              f"{args.first_seed} --seeds {args.seeds}")
    if not args.distance > 0 or args.jobs < 1:
        return bad_input(cmd, f"--distance must be > 0 and --jobs >= 1, got {args.distance:g} and {args.jobs}")
    if args.out and (why := unwritable(args.out)):
        return bad_input(cmd, why)
    terrains = list(dict.fromkeys(args.terrain or ["rocky", "steps"]))
    seeds = _seed_list(args)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(terrains) * len(seeds), unit="run", desc=f"sweep {'+'.join(terrains)}",
                   file=sys.stderr)

    runs_file = None
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        runs_file = Path(args.out) / "runs.jsonl"
        runs_file.write_text("")

    def done(m: dict[str, Any]) -> None:
        if runs_file is not None:  # each run as it ends: a long sweep cut short keeps its figures
            with runs_file.open("a") as f:
                f.write(json.dumps(m) + "\n")
        if bar is not None and bar.n < (bar.total or 0):  # never past the total (tqdm's "clamping frac")
            bar.update(1)
            if failed(m):
                bar.write(f"  {m['terrain']} seed {m['seed']}: {m.get('ended')} at {m.get('distance_m')} m",
                          file=sys.stderr)

    try:
        r = sweep(terrains, seeds, args.distance, jobs=args.jobs, on_done=done)
    finally:
        if bar is not None:
            bar.close()
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(r, indent=2) + "\n")
    if args.json:
        print(json.dumps(r))
    else:
        for t, s in r["terrains"].items():
            print(f"{t}: {s['runs']} seeds x {r['distance_goal_m']:g} m: {s['falls']} falls, "
                  f"{s['reached']}/{s['runs']} reached, min {s['min_distance_m']} m, "
                  f"{s['collisions']} collisions, {s['guarded_stops']} guarded stops, "
                  f"max tilt {s['max_tilt_deg']} deg, {s['wall_s_per_m']} s/m")
            for f in s["failed_seeds"]:
                print(f"  seed {f['seed']}: {f['ended']} at {f['distance_m']} m")
        print(f"wall {r['wall_s']} s; {'ok' if r['ok'] else 'FAILED'}")
        if args.out:
            print(f"sweep: {Path(args.out) / 'sweep.json'}")
    return 0 if r["ok"] else 1


def _sweep_args(q: Any, seeds: int, distance: float, terrain_default: str) -> None:
    q.add_argument("--terrain", choices=TERRAINS, action="append", default=None, metavar="KIND",
                   help=f"terrain kind, repeatable (one of {', '.join(TERRAINS)}; default {terrain_default})")
    q.add_argument("--seeds", type=int, default=seeds, metavar="N", help=f"seeds per terrain (default {seeds})")
    q.add_argument("--first-seed", type=int, default=0, metavar="S",
                   help="seeds are S .. S+N-1 (default 0)")
    q.add_argument("--distance", type=float, default=distance, metavar="M",
                   help=f"metres to walk along +x (default {distance:g})")
    q.add_argument("--jobs", type=int, default=1, metavar="J",
                   help="walks run at once, each in its own process (default 1)")
    q.add_argument("--out", default=None, metavar="DIR",
                   help="also write DIR/sweep.json at the end and DIR/runs.jsonl as each run ends")
    q.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    q.add_argument("--json", action="store_true", help="print one JSON object (summary and every run)")
    q.set_defaults(fn=cmd_sweep)


SWEEP_DESCRIPTION = ("Walk the six-legged walker (standalone: no central) DISTANCE metres along +x on "
                     "each terrain for each seed (terrain and sensor noise seed), every walk in its own "
                     "process, and report per terrain the falls, the runs that reached the distance, "
                     "the failed seeds and why they ended.")
SWEEP_EPILOG = "Exit status 0 when every run reached the distance without a fall, else 1."


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    """Add `tca rover run` and `tca rover sweep`."""
    p = sub.add_parser("rover", help="the Ambler-like rover testbed, run as tca modules",
                       description="The rover testbed: simulation, mapping and planning as tca modules "
                                   "talking through central and the blackboard.")
    r = p.add_subparsers(dest="rover_command", metavar="COMMAND")
    r.required = True
    q = r.add_parser("run", help="walk a terrain through central; writes metrics, map, report, task tree",
                     description="Start central (on a free loopback port, unless --connect), the modules "
                                 "rover.sim, rover.mapper and rover.planner as processes, post the goal "
                                 "'traverse to (x0 + distance, 0)' and wait for it. Writes DIR/metrics.json, "
                                 "DIR/map.png, DIR/report.md and DIR/tree.json.",
                     epilog="Exit status 0 when the distance was reached without a fall, else 1.")
    q.add_argument("--terrain", choices=TERRAINS, default="flat", help="terrain kind (default flat)")
    q.add_argument("--seed", type=int, default=0, help="terrain and sensor noise seed (default 0)")
    q.add_argument("--distance", type=float, default=5.0, metavar="M", help="metres to walk along +x (default 5)")
    q.add_argument("--testbed", choices=("walker", "single-leg"), default="walker",
                   help="the six-legged walker (default) or the single-leg rig")
    q.add_argument("--out", default="out/rover", metavar="DIR", help="output directory (default ./out/rover)")
    q.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="use this central instead of starting one (e.g. tcp/127.0.0.1:7447)")
    q.add_argument("--quiet", "-q", action="store_true", help="no progress bar (it goes to stderr)")
    q.add_argument("--json", action="store_true",
                   help="print one JSON document on stdout: the metrics, with report and out (the paths)")
    q.set_defaults(fn=cmd_run)
    q = r.add_parser("sweep", help="walk terrains over many seeds; falls and failures per terrain",
                     description=SWEEP_DESCRIPTION, epilog=SWEEP_EPILOG)
    _sweep_args(q, seeds=20, distance=20.0, terrain_default="rocky and steps")


def cmd_bench_terrain(args: argparse.Namespace) -> int:
    """rover.bench.run (ray casting, fusion, map accuracy) plus the footfall decision time."""
    from tca.rover.bench import run

    r = run(quick=args.quick)
    if "footfall_p50_ms" not in r:
        from tca.rover.footfall import bench_footfall

        r["footfall_p50_ms"] = float(bench_footfall())
    if args.json:
        print(json.dumps(r))
        return 0
    for k, v in r.items():
        goal = BENCH_TARGETS.get(k)
        mark = "" if goal is None else f"  (target <= {goal:g}: {'ok' if v <= goal else 'MISSED'})"
        print(f"{k}: {round(v, 4) if isinstance(v, float) else v}{mark}")
    return 0


def add_bench(b: Any) -> None:
    """Add `tca bench terrain` to the `tca bench` subparsers ``b`` (called from cli_bench)."""
    q = b.add_parser("terrain", help="rover perception: ray casting, map fusion, map accuracy, footfall choice",
                     description="Rover benchmark: open3d ray casting of ~100k rays, fusion of a ~100k-point "
                                 "scan into the elevation map, map RMSE on a rocky terrain and the p50 of one "
                                 "footfall decision. Targets: fuse_100k_p50_ms <= 5, footfall_p50_ms <= 20.")
    q.add_argument("--quick", action="store_true", help="fewer trials")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(fn=cmd_bench_terrain)
    q = b.add_parser("rover-sweep", help="tca.rover: 20 m on rocky and steps over 20 seeds each, falls per terrain",
                     description=SWEEP_DESCRIPTION + " The same as `tca rover sweep`.", epilog=SWEEP_EPILOG)
    _sweep_args(q, seeds=20, distance=20.0, terrain_default="rocky and steps")
