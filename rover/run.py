"""A standalone rover run: walk (or drive the single-leg rig) and write metrics, map and report.

``run("rocky", seed=1, distance=5)`` builds the terrain, walks the six-legged walker
along +x with the deliberate gait (:mod:`rover.gait`) and writes into ``out``:

* ``metrics.json`` -- distance_m, steps, falls, collisions, guarded_stops, map_rmse_m,
  map_2sigma_share (known cells with |error| <= 2 sigma),
  ms_per_scan, ms_per_map, ms_per_plan, wall_s, wall_s_per_m, terrain, seed, ...
* ``map.png`` -- the elevation map with the footfalls and the body path;
* ``report.md`` -- a short human report with those figures and the picture.

``testbed="single-leg"`` runs the seed's single-leg rig (:mod:`rover.single_leg`) instead.
Also a command line: ``python -m tca.rover.run rocky --seed 1 --distance 5``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tca.rover.course import bar_to, map_extent, metre_bar, terrain_for
from tca.rover.elevation import ElevationMap
from tca.rover.gait import Gait, GaitParams, Perception, StepReport
from tca.rover.laser import LaserScanner
from tca.rover.terrain import KINDS, Terrain
from tca.rover.walker import Walker

__all__ = ["WalkResult", "map_extent", "walk", "terrain_for", "run", "write_outputs", "main", "metre_bar", "bar_to"]


@dataclass
class WalkResult:
    """What a walk did, and the objects it used (for pictures and tests)."""

    metrics: dict[str, Any]
    gait: Gait
    reports: list[StepReport] = field(default_factory=list)


def _two_sigma_share(emap: ElevationMap, terrain: Terrain) -> float:
    """Share of the map's known cells whose error is within 2 sigma (NaN if none)."""
    err = emap.errors_against(terrain)
    if not err.size:
        return float("nan")
    var = emap.variance[np.isfinite(emap.height)].astype(np.float64)
    return float(np.mean(np.abs(err) <= 2.0 * np.sqrt(var)))


def walk(
    terrain: Terrain,
    distance: float,
    seed: int = 0,
    start: tuple[float, float] = (1.0, 0.0),
    params: GaitParams | None = None,
    progress: bool = False,
    on_gait: Callable[[Gait], None] | None = None,
    max_steps: int | None = None,
) -> WalkResult:
    """Walk ``distance`` metres along +x from ``start``; stops early on a fall or when stuck.

    ``on_gait`` is called with the :class:`Gait` before the first step (tests use it to
    install hooks).  Deterministic for a terrain and seed.
    """
    params = params or GaitParams()
    t0 = time.perf_counter()
    xmin, xmax, _, _ = terrain.extent
    x_range = (max(xmin, start[0] - 3.0), min(xmax, start[0] + distance + 3.0))
    walker = Walker(terrain, start=start, x_range=x_range)
    try:
        scanner = LaserScanner(terrain, seed=seed)
        emap = ElevationMap(map_extent(terrain, start[0], distance), resolution=terrain.resolution)
        perception = Perception(scanner, emap, params)
        gait = Gait(walker, perception, params)
        if on_gait is not None:
            on_gait(gait)
        x0 = walker.body_pose().x
        reports: list[StepReport] = []
        limit = max_steps if max_steps is not None else int(distance / 0.02) + 60
        bar = metre_bar(distance, f"{terrain.kind} seed {seed}") if progress else None
        ended = "distance reached"
        no_progress = 0
        while walker.body_pose().x - x0 < distance:
            if len(reports) >= limit:
                ended = "step limit"
                break
            r = gait.step()
            reports.append(r)
            here = min(walker.body_pose().x - x0, distance)
            bar_to(bar, here)
            if gait.fell:
                ended = "fall"
                break
            if r.reason.startswith("stuck"):
                ended = r.reason
                break
            no_progress = no_progress + 1 if r.body_dx < 0.005 else 0
            if no_progress >= 30:
                ended = "no progress"
                break
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - t0
        pose = walker.body_pose()
        dist = float(pose.x - x0)
        metrics = {
            "testbed": "walker",
            "terrain": terrain.kind,
            "seed": int(seed),
            "distance_goal_m": float(distance),
            "distance_m": round(dist, 4),
            "steps": int(gait.steps),
            "falls": int(gait.fell),
            "collisions": int(gait.collisions),
            "guarded_stops": int(gait.guarded_stops),
            "ended": ended,
            "map_rmse_m": round(emap.rmse_against(terrain), 5),
            "map_2sigma_share": round(_two_sigma_share(emap, terrain), 4),
            "ms_per_scan": round(float(np.mean(perception.scan_ms)), 3) if perception.scan_ms else 0.0,
            "ms_per_map": round(float(np.mean(perception.map_ms)), 3) if perception.map_ms else 0.0,
            "ms_per_plan": round(float(np.mean(gait.plan_ms)), 3) if gait.plan_ms else 0.0,
            "scans": len(perception.scan_ms),
            "sim_steps": int(walker.sim_steps),
            "sim_s": round(walker.sim_steps * walker.cfg.dt, 2),
            "wall_s": round(wall, 3),
            "wall_s_per_m": round(wall / dist, 3) if dist > 0.05 else None,
            "max_tilt_deg": round(max([r.pose.tilt_deg() for r in reports] or [0.0]), 3),
            "final_pose": [round(pose.x, 4), round(pose.y, 4), round(pose.z, 4)],
        }
        return WalkResult(metrics, gait, reports)
    finally:
        walker.close()


def write_outputs(out: Path, metrics: dict[str, Any], emap: ElevationMap,
                  footfalls_xy: list[tuple[float, float]], path_xy: list[tuple[float, float]],
                  title: str) -> None:
    """Write metrics.json, map.png and report.md into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    emap.to_png(str(out / "map.png"), footfalls=footfalls_xy, path_xy=path_xy,
                title=f"{title}: terrain {metrics.get('terrain')}, seed {metrics.get('seed')}, "
                      f"{float(metrics.get('distance_m') or 0):.2f} m in {metrics.get('steps')} steps")
    rows = "\n".join(f"| {k} | {v} |" for k, v in metrics.items())
    text = (
        f"# {title}\n\n"
        f"Terrain `{metrics.get('terrain')}`, seed {metrics.get('seed')}: "
        f"{metrics.get('distance_m')} m in {metrics.get('steps')} steps, "
        f"{metrics.get('falls')} falls, ended: {metrics.get('ended')}.\n\n"
        "| figure | value |\n|---|---|\n"
        f"{rows}\n\n"
        "`collisions` counts body-terrain contacts; `guarded_stops` counts leg moves stopped "
        "by the guarded-move reflex (each followed by a new footfall).\n\n"
        "![elevation map with footfalls (red) and body path (white)](map.png)\n"
    )
    (out / "report.md").write_text(text)


def run(
    terrain: str = "flat",
    seed: int = 0,
    distance: float = 5.0,
    testbed: str = "walker",
    out: str | Path = "out/rover",
    progress: bool = True,
) -> dict[str, Any]:
    """Run one testbed on one terrain and write metrics.json, map.png and report.md to ``out``.

    Returns the metrics.
    """
    if terrain not in KINDS:
        raise ValueError(f"unknown terrain {terrain!r}; expected one of {KINDS}")
    out = Path(out)
    if testbed == "single-leg":
        from tca.rover.single_leg import run_rig

        metrics, emap, footfalls, path_xy = run_rig(terrain, seed=seed, distance=distance, progress=progress)
        write_outputs(out, metrics, emap, footfalls, path_xy, "Single-leg rig run")
        return metrics
    if testbed != "walker":
        raise ValueError(f"unknown testbed {testbed!r}; expected 'walker' or 'single-leg'")
    ter = terrain_for(terrain, seed, distance)
    res = walk(ter, distance, seed=seed, progress=progress)
    g = res.gait
    write_outputs(out, res.metrics, g.perception.map, [(f.x, f.y) for f in g.footfalls], g.path_xy,
                  "Walker run")
    return res.metrics


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m tca.rover.run KIND [--seed N] [--distance M] [--testbed T] [--out DIR]``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("terrain", nargs="?", default="flat", choices=KINDS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distance", type=float, default=5.0)
    ap.add_argument("--testbed", default="walker", choices=("walker", "single-leg"))
    ap.add_argument("--out", default="out/rover")
    ap.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    m = run(a.terrain, a.seed, a.distance, a.testbed, a.out, progress=not a.quiet)
    print(json.dumps(m, indent=2))
    return 0 if m.get("falls", 0) == 0 else 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
