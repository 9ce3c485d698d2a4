"""Rover perception benchmark: ray casting, map fusion, map accuracy (and footfall timing).

``python -m rover.bench [--quick]`` prints the figures as JSON.
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from typing import Any, Callable

import numpy as np

from rover.elevation import ElevationMap
from rover.laser import LaserScanner, ScannerConfig, sensor_pose
from rover.terrain import make_terrain

BODY_HEIGHT = 0.6  # body above ground, metres


def _p50_ms(fn: Callable[[int], Any], reps: int, warmup: int = 2) -> float:
    """Median wall time of ``fn(k)`` in milliseconds."""
    for k in range(warmup):
        fn(k)
    times = []
    for k in range(reps):
        t0 = time.perf_counter()
        fn(k)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _body_pose(terrain: Any, x: float, y: float) -> np.ndarray:
    """Scanner pose for a body at (x, y), BODY_HEIGHT above the local ground."""
    return sensor_pose(x, y, float(terrain.height_at(x, y)) + BODY_HEIGHT)


def run(quick: bool = False, seed: int = 0) -> dict[str, Any]:
    """Measure the perception pipeline; returns a flat dict of figures.

    * ``raycast_100k_p50_ms``: open3d ``cast_rays`` of 320x320 rays at the rocky mesh;
    * ``scan_100k_p50_ms``: the same plus noise and world points (a full ``scan``);
    * ``fuse_100k_p50_ms``: :meth:`ElevationMap.fuse` of one such scan into a warm map;
    * ``map_rmse_m``: RMSE of observed cells after scanning a rocky terrain from a few
      poses along the path (default 256x256 scanner);
    * ``footfall_p50_ms``: from ``rover.footfall.bench_footfall()`` when it exists.
    """
    reps = 10 if quick else 40
    terrain = make_terrain("rocky", seed=seed)
    vertices, triangles = terrain.mesh()
    out: dict[str, Any] = {"terrain_triangles": int(triangles.shape[0])}

    # --- ray casting, ~100k rays
    big = LaserScanner(terrain, ScannerConfig(rows=320, cols=320), seed=seed)
    poses = [_body_pose(terrain, 1.0 + 0.25 * k, 0.0) for k in range(8)]
    big.scan(poses[0])
    rays = big.last_rays.copy()                   # the rays of a real scan
    out["rays"] = int(rays.shape[0])
    out["raycast_100k_p50_ms"] = _p50_ms(lambda k: big.cast(rays), reps)
    scans = [big.scan(p) for p in poses]
    out["scan_100k_p50_ms"] = _p50_ms(lambda k: big.scan(poses[k % len(poses)]), reps // 2 or 1)

    # --- fusion of ~100k points into a warm map
    fmap = ElevationMap(terrain.extent, resolution=terrain.resolution)
    for s in scans:
        fmap.fuse(s.points, s.origin)
    out["fuse_points"] = int(scans[0].points.shape[0])
    out["map_cells"] = int(fmap.shape[0] * fmap.shape[1])
    out["fuse_100k_p50_ms"] = _p50_ms(
        lambda k: fmap.fuse(scans[k % len(scans)].points, scans[k % len(scans)].origin), reps * 2)
    out["layers_ms"] = _p50_ms(lambda k: (fmap.fuse(scans[0].points[:10], scans[0].origin),
                                          fmap.layers()), 3, warmup=1)

    # --- accuracy: a few scans along the path, default scanner
    scanner = LaserScanner(terrain, seed=seed + 1)
    emap = ElevationMap(terrain.extent, resolution=terrain.resolution)
    n_pts = []
    stats = {"gated": 0, "points": 0}
    for x in (1.0, 1.5, 2.0, 2.5) if quick else (1.0, 1.4, 1.8, 2.2, 2.6, 3.0):
        s = scanner.scan(_body_pose(terrain, x, 0.0))
        info = emap.fuse(s.points, s.origin)
        n_pts.append(s.points.shape[0])
        stats["gated"] += info["gated"]
        stats["points"] += info["points"]
    err = emap.errors_against(terrain)
    out["points_per_scan"] = int(np.median(n_pts))
    out["map_rmse_m"] = float(np.sqrt(np.mean(err * err)))
    out["map_abs_err_p95_m"] = float(np.percentile(np.abs(err), 95))
    out["map_known_cells"] = int(err.size)
    out["gated_fraction"] = stats["gated"] / max(stats["points"], 1)

    # --- footfall timing, from the locomotion side when present
    try:
        footfall = importlib.import_module("rover.footfall")
    except ImportError:
        footfall = None
    if footfall is not None and hasattr(footfall, "bench_footfall"):
        out["footfall_p50_ms"] = float(footfall.bench_footfall())
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: print :func:`run` as JSON."""
    args = sys.argv[1:] if argv is None else argv
    print(json.dumps(run(quick="--quick" in args), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
