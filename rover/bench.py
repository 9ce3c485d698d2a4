"""Rover perception benchmark: ray casting, map fusion, map accuracy and calibration
(and footfall timing).

``python -m tca.rover.bench [--quick]`` prints the figures as JSON.
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from typing import Any, Callable

import numpy as np

from tca.rover.elevation import ElevationMap
from tca.rover.laser import LaserScanner, ScannerConfig, sensor_pose
from tca.rover.terrain import make_terrain

BODY_HEIGHT = 0.6  # body above ground, metres


def _p50_ms(fn: Callable[[int], Any], reps: int, warmup: int = 2,
            clock: Callable[[], float] = time.perf_counter) -> float:
    """Median time of ``fn(k)`` in milliseconds (wall time unless ``clock`` says otherwise)."""
    for k in range(warmup):
        fn(k)
    times = []
    for k in range(reps):
        t0 = clock()
        fn(k)
        times.append(clock() - t0)
    return float(np.median(times) * 1e3)


def _body_pose(terrain: Any, x: float, y: float) -> np.ndarray:
    """Scanner pose for a body at (x, y), BODY_HEIGHT above the local ground."""
    return sensor_pose(x, y, float(terrain.height_at(x, y)) + BODY_HEIGHT)


def _accuracy(kind: str, seed: int, xs: tuple[float, ...]) -> dict[str, Any]:
    """Map a terrain from noisy scans at body positions ``xs``; accuracy and calibration.

    Known cells are compared with the true height at their centres: RMSE, max |error|,
    the share with ``|error| <= 2 sigma`` (sigma from the map's variance) and the same
    for the *unseen* cells: known cells that no ray of a noise-free scan from the same
    poses reaches (noisy points pushed there by range noise).  ``fuse_ms``: the median
    wall time of one fuse (the default 256x256 scanner).
    """
    terrain = make_terrain(kind, seed=seed)
    scanner = LaserScanner(terrain, seed=seed + 1)
    clean = LaserScanner(terrain, ScannerConfig(noise_sigma0=0.0, noise_k=0.0), seed=seed)
    emap = ElevationMap(terrain.extent, resolution=terrain.resolution)
    ny, nx = emap.shape
    seen = np.zeros(ny * nx, dtype=bool)
    n_pts, fuse_ms = [], []
    stats = {"gated": 0, "points": 0}
    for x in xs:
        pose = _body_pose(terrain, x, 0.0)
        c = clean.scan(pose)
        j, i = (np.asarray(a) for a in emap.cell_of(c.points[:, 0], c.points[:, 1]))
        ok = emap.in_bounds(j, i)
        seen[j[ok] * nx + i[ok]] = True
        s = scanner.scan(pose)
        t0 = time.perf_counter()
        info = emap.fuse(s.points, s.origin)
        fuse_ms.append((time.perf_counter() - t0) * 1e3)
        n_pts.append(s.points.shape[0])
        stats["gated"] += info["gated"]
        stats["points"] += info["points"]
    known = np.isfinite(emap.height)
    j, i = np.nonzero(known)
    cx, cy = emap.center_of(j, i)
    err = emap.height[j, i].astype(np.float64) - np.asarray(terrain.height_at(cx, cy))
    sd = np.sqrt(emap.variance[j, i].astype(np.float64))
    within = np.abs(err) <= 2.0 * sd
    unseen = ~seen.reshape(ny, nx)[j, i]
    return {
        "points_per_scan": int(np.median(n_pts)),
        "rmse_m": float(np.sqrt(np.mean(err * err))),
        "abs_err_p95_m": float(np.percentile(np.abs(err), 95)),
        "max_err_m": float(np.max(np.abs(err))),
        "known_cells": int(err.size),
        "2sigma_share": float(np.mean(within)),
        "rms_sigma_m": float(np.sqrt(np.mean(sd * sd))),
        "unseen_cells": int(unseen.sum()),
        "unseen_rmse_m": float(np.sqrt(np.mean(err[unseen] ** 2))) if unseen.any() else 0.0,
        "unseen_max_err_m": float(np.max(np.abs(err[unseen]))) if unseen.any() else 0.0,
        "unseen_2sigma_share": float(np.mean(within[unseen])) if unseen.any() else 1.0,
        "gated_fraction": stats["gated"] / max(stats["points"], 1),
        "fuse_ms": float(np.median(fuse_ms)),
    }


def _repeat(kind: str, seed: int, scans: int) -> dict[str, Any]:
    """``scans`` noisy scans from ONE pose: does sigma keep up with the error?"""
    terrain = make_terrain(kind, seed=seed, length=12.0, width=6.0)
    scanner = LaserScanner(terrain, seed=seed + 5)
    emap = ElevationMap(terrain.extent, resolution=terrain.resolution)
    pose = _body_pose(terrain, 1.0, 0.0)
    for _ in range(scans):
        s = scanner.scan(pose)
        emap.fuse(s.points, s.origin)
    j, i = np.nonzero(np.isfinite(emap.height))
    cx, cy = emap.center_of(j, i)
    err = emap.height[j, i].astype(np.float64) - np.asarray(terrain.height_at(cx, cy))
    sd = np.sqrt(emap.variance[j, i].astype(np.float64))
    return {"rmse_m": float(np.sqrt(np.mean(err * err))), "rms_sigma_m": float(np.sqrt(np.mean(sd * sd))),
            "2sigma_share": float(np.mean(np.abs(err) <= 2.0 * sd))}


#: Terrains of the accuracy and calibration figures (noisy scans; rocky first: the
#: unsuffixed ``map_*`` keys are its figures, as before).
ACCURACY_TERRAINS = ("rocky", "steps")


def run(quick: bool = False, seed: int = 0) -> dict[str, Any]:
    """Measure the perception pipeline; returns a flat dict of figures.

    * ``raycast_100k_p50_ms``: open3d ``cast_rays`` of 320x320 rays at the rocky mesh;
    * ``scan_100k_p50_ms``: the same plus noise and world points (a full ``scan``);
    * ``fuse_100k_p50_ms``: :meth:`ElevationMap.fuse` of one such scan into a warm map
      (wall time), ``fuse_100k_cpu_p50_ms`` the same in thread CPU time (what the fuse
      costs, less sensitive to other load on the machine);
    * per terrain of :data:`ACCURACY_TERRAINS` (rocky, steps), after noisy scans from a
      few poses along the path with the default 256x256 scanner:
      ``map_rmse_m_<t>``, ``map_max_err_m_<t>``, ``map_abs_err_p95_m_<t>``,
      ``map_known_cells_<t>``, ``map_2sigma_share_<t>`` (share of known cells with
      ``|error| <= 2 sigma``; target >= 0.9), ``map_rms_sigma_m_<t>``, the same for the
      unseen cells (``map_unseen_cells_<t>``, ``map_unseen_rmse_m_<t>``,
      ``map_unseen_max_err_m_<t>``, ``map_unseen_2sigma_share_<t>``: known cells no ray
      of a noise-free scan reaches), ``gated_fraction_<t>`` and ``map_fuse_ms_<t>``;
    * ``map_rmse_m``, ``map_abs_err_p95_m``, ``map_known_cells``, ``gated_fraction``,
      ``points_per_scan``: the rocky figures (as before); ``map_max_err_m`` its max;
    * ``map_2sigma_share``: the smallest ``map_2sigma_share_<t>`` (the calibration target
      holds on every terrain);
    * ``repeat_<n>_*_steps``: ``n`` scans from one pose on the steps terrain (16, quick 8):
      RMSE, RMS sigma and 2-sigma share (sigma must not shrink below the error);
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
    out["fuse_100k_cpu_p50_ms"] = _p50_ms(
        lambda k: fmap.fuse(scans[k % len(scans)].points, scans[k % len(scans)].origin), reps * 2,
        clock=time.thread_time)
    out["layers_ms"] = _p50_ms(lambda k: (fmap.fuse(scans[0].points[:10], scans[0].origin),
                                          fmap.layers()), 3, warmup=1)

    # --- accuracy and calibration: noisy scans along the path, default scanner
    xs = (1.0, 1.5, 2.0, 2.5) if quick else (1.0, 1.4, 1.8, 2.2, 2.6, 3.0)
    shares = []
    for kind in ACCURACY_TERRAINS:
        acc = _accuracy(kind, seed, xs)
        for key in ("rmse_m", "max_err_m", "abs_err_p95_m", "known_cells", "2sigma_share", "rms_sigma_m",
                    "unseen_cells", "unseen_rmse_m", "unseen_max_err_m", "unseen_2sigma_share"):
            out[f"map_{key}_{kind}"] = acc[key]
        out[f"gated_fraction_{kind}"] = acc["gated_fraction"]
        out[f"map_fuse_ms_{kind}"] = acc["fuse_ms"]
        shares.append(acc["2sigma_share"])
        if kind == "rocky":
            out["points_per_scan"] = acc["points_per_scan"]
            out["map_rmse_m"] = acc["rmse_m"]
            out["map_abs_err_p95_m"] = acc["abs_err_p95_m"]
            out["map_max_err_m"] = acc["max_err_m"]
            out["map_known_cells"] = acc["known_cells"]
            out["gated_fraction"] = acc["gated_fraction"]
    out["map_2sigma_share"] = float(min(shares))
    n_rep = 8 if quick else 16
    rep = _repeat("steps", seed, n_rep)
    for key, v in rep.items():
        out[f"repeat_{n_rep}_{key}_steps"] = v

    # --- footfall timing, from the locomotion side when present
    try:
        footfall = importlib.import_module("tca.rover.footfall")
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
