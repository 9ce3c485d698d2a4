"""The walker over many seeds: one standalone walk (:func:`rover.run.walk`) per terrain and seed.

``sweep(["rocky", "steps"], seeds=range(20), distance=20.0, jobs=2)`` walks every
(terrain, seed) in its own worker process (pybullet, open3d and cvxpy state stay apart;
the solver's banner on the worker's stdout is silenced) and returns a summary::

    {"distance_goal_m": 20.0, "seeds": [...], "wall_s": ..., "ok": bool,
     "terrains": {"rocky": {"runs": 20, "falls": 0, "reached": 20, "failed_seeds": [],
                            "min_distance_m": ..., "mean_distance_m": ..., "collisions": ...,
                            "guarded_stops": ..., "wall_s_per_m": ...}, ...},
     "runs": [metrics of every walk, in (terrain, seed) order]}

A run *fails* when it falls or ends before the distance (stuck, no progress, step limit,
or an exception in the worker, reported as ``ended: "error: ..."``); ``ok`` is true when
no run failed.  Deterministic per (terrain, seed).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from typing import Any, Callable, Iterable, Sequence

__all__ = ["walk_one", "sweep", "summarise", "failed"]


def _quiet_worker() -> None:
    """Worker start-up: stdout (fd 1) to /dev/null, so C libraries' banners (HiGHS) never
    reach the parent's stdout (which may carry JSON); one BLAS/OpenMP thread per worker."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.close(null)


def walk_one(terrain: str, seed: int, distance: float) -> dict[str, Any]:
    """One standalone walk's metrics (an exception becomes ``ended: "error: ..."``)."""
    t0 = time.perf_counter()
    try:
        from tca.rover.run import terrain_for, walk

        ter = terrain_for(terrain, seed, distance)
        return walk(ter, distance, seed=seed).metrics
    except Exception as e:  # noqa: BLE001 - reported per run, the sweep goes on
        return {"testbed": "walker", "terrain": terrain, "seed": int(seed), "distance_goal_m": float(distance),
                "distance_m": 0.0, "steps": 0, "falls": 0, "collisions": 0, "guarded_stops": 0,
                "ended": f"error: {type(e).__name__}: {e}", "wall_s": round(time.perf_counter() - t0, 3)}


def failed(m: dict[str, Any]) -> bool:
    """Whether a run fell or did not reach its distance."""
    return bool(m.get("falls", 0)) or m.get("ended") != "distance reached"


def summarise(runs: Sequence[dict[str, Any]], terrains: Sequence[str], seeds: Sequence[int],
              distance: float, wall_s: float) -> dict[str, Any]:
    """The summary dict of the module docstring from the runs' metrics."""
    per: dict[str, Any] = {}
    for t in terrains:
        rs = [m for m in runs if m["terrain"] == t]
        dist = [float(m.get("distance_m", 0.0)) for m in rs]
        walked = sum(dist)
        wall = sum(float(m.get("wall_s", 0.0)) for m in rs)
        per[t] = {
            "runs": len(rs),
            "falls": sum(int(m.get("falls", 0)) for m in rs),
            "reached": sum(1 for m in rs if not failed(m)),
            "failed_seeds": [{"seed": m["seed"], "ended": m.get("ended"), "distance_m": m.get("distance_m")}
                             for m in rs if failed(m)],
            "min_distance_m": round(min(dist), 3) if dist else 0.0,
            "mean_distance_m": round(walked / len(dist), 3) if dist else 0.0,
            "collisions": sum(int(m.get("collisions", 0)) for m in rs),
            "guarded_stops": sum(int(m.get("guarded_stops", 0)) for m in rs),
            "max_tilt_deg": max([float(m.get("max_tilt_deg", 0.0)) for m in rs] or [0.0]),
            "wall_s_per_m": round(wall / walked, 3) if walked > 0.05 else None,
        }
    return {
        "distance_goal_m": float(distance),
        "seeds": [int(s) for s in seeds],
        "wall_s": round(wall_s, 2),
        "ok": all(not failed(m) for m in runs) and len(runs) == len(terrains) * len(seeds),
        "terrains": per,
        "runs": list(runs),
    }


def sweep(terrains: Iterable[str], seeds: Iterable[int], distance: float, jobs: int = 1,
          on_done: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Walk every (terrain, seed) ``distance`` metres in ``jobs`` worker processes.

    ``on_done(metrics)`` is called in the parent as each run ends (a progress bar).
    """
    terrains = list(terrains)
    seeds = [int(s) for s in seeds]
    tasks = [(t, s) for t in terrains for s in seeds]
    t0 = time.perf_counter()
    results: dict[tuple[str, int], dict[str, Any]] = {}
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, int(jobs)), mp_context=ctx, initializer=_quiet_worker) as ex:
        pending: dict[Future, tuple[str, int]] = {ex.submit(walk_one, t, s, distance): (t, s) for t, s in tasks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                key = pending.pop(f)
                try:
                    m = f.result()
                except Exception as e:  # noqa: BLE001 - a worker died (e.g. killed)
                    m = {"testbed": "walker", "terrain": key[0], "seed": key[1], "distance_goal_m": float(distance),
                         "distance_m": 0.0, "falls": 0, "ended": f"error: worker: {type(e).__name__}: {e}"}
                results[key] = m
                if on_done is not None:
                    on_done(m)
    runs = [results[k] for k in tasks]
    return summarise(runs, terrains, seeds, distance, time.perf_counter() - t0)
