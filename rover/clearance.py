"""Swing trajectories with guaranteed terrain clearance: a small QP solved with OSQP.

The foot moves along the straight horizontal segment from lift-off to touch-down.  At
``samples`` evenly spaced stations ``s_k`` (k = 0 .. K, K = samples - 1) the QP chooses
the sole heights ``z_k``::

    minimise    w_smooth * sum_k (z_{k-1} - 2 z_k + z_{k+1})^2  +  w_height * sum_k z_k
    subject to  z_0 = start_z,  z_K = end_z
                z_k >= bound_k + clearance                      k = 1 .. K-1
                |z_{k+1} - z_k| <= max_dz                       (vertical speed limit)

``profile_heights[k]`` is the highest terrain (max-height layer, widened by the foot
radius) around station k.  The bound used is ``bound_k = max(profile[k-1..k+1])``: the
foot between stations is the straight chord of its neighbours, so as long as each profile
value covers the half-segments on both sides of its station, the chord can never come
closer than ``clearance`` to the terrain (see :func:`plan_swing`).  After the solve the
heights are projected onto the bounds, so the guarantee holds exactly, not to the
solver's tolerance.  If the speed limit makes the problem infeasible it is relaxed
(doubled) until feasible; ``SwingPlan.max_dz`` reports what was used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

__all__ = ["SwingPlan", "plan_swing", "path_stations"]


@dataclass(frozen=True)
class SwingPlan:
    """A planned swing: sole waypoints and the clearance they keep."""

    #: Sole waypoints (samples, 3): the straight horizontal path with the QP heights.
    xyz: np.ndarray
    #: Terrain profile at the stations (input).
    profile: np.ndarray
    #: Smallest z_k - profile_k over the interior stations (metres).
    min_clearance: float
    #: Vertical step limit per station actually used.
    max_dz: float
    status: str
    #: OSQP iterations (summed over relaxations).
    iterations: int

    @property
    def apex(self) -> float:
        """Highest sole height of the swing."""
        return float(self.xyz[:, 2].max())


def path_stations(start_xy: np.ndarray, end_xy: np.ndarray, samples: int) -> np.ndarray:
    """``samples`` evenly spaced x-y stations from ``start_xy`` to ``end_xy`` (inclusive)."""
    t = np.linspace(0.0, 1.0, int(samples))[:, None]
    a = np.asarray(start_xy, dtype=float)[:2]
    b = np.asarray(end_xy, dtype=float)[:2]
    return a + t * (b - a)


def _second_difference(n: int) -> sp.csc_matrix:
    """(n-2, n) second-difference operator."""
    if n < 3:
        return sp.csc_matrix((0, n))
    e = np.ones(n - 2)
    return sp.diags([e, -2.0 * e, e], [0, 1, 2], shape=(n - 2, n), format="csc")


def plan_swing(
    start_xyz: np.ndarray,
    end_xyz: np.ndarray,
    profile_heights: np.ndarray,
    clearance: float = 0.05,
    samples: int = 20,
    max_dz: float | None = None,
    w_smooth: float = 1.0,
    w_height: float = 1e-3,
    max_relax: int = 8,
) -> SwingPlan:
    """Plan sole heights over ``samples`` stations so the swing clears the terrain profile.

    ``profile_heights`` has ``samples`` entries (terrain height around each station; NaN
    is not allowed: the caller decides what unknown ground means).  ``max_dz`` bounds the
    height change between stations (default: a quarter of the largest rise needed, so the
    foot climbs over a few stations like the Ambler's lift-transfer-lower cycle).
    Returns a :class:`SwingPlan` whose ``min_clearance >= clearance`` unless the status
    says otherwise.
    """
    start = np.asarray(start_xyz, dtype=float).reshape(3)
    end = np.asarray(end_xyz, dtype=float).reshape(3)
    prof = np.asarray(profile_heights, dtype=float).reshape(-1)
    n = int(samples)
    if n < 3:
        raise ValueError("samples must be >= 3")
    if prof.size != n:
        raise ValueError(f"profile_heights has {prof.size} values, expected samples={n}")
    if not np.all(np.isfinite(prof)):
        raise ValueError("profile_heights must be finite")

    # Conservative bounds: each interior station covers both neighbouring chords.
    padded = np.concatenate([[prof[0]], prof, [prof[-1]]])
    bound = np.maximum(np.maximum(padded[:-2], padded[1:-1]), padded[2:]) + clearance
    lo = np.full(n, -np.inf)
    lo[1:-1] = bound[1:-1]
    need = float(np.max(lo[1:-1])) - min(start[2], end[2])
    if max_dz is None:
        max_dz = max(need / 4.0, 0.02)
    max_dz = float(max_dz)

    D2 = _second_difference(n)
    P = (2.0 * w_smooth * (D2.T @ D2) + 2e-6 * sp.eye(n)).tocsc()
    q = np.full(n, w_height)
    D1 = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n), format="csc")
    A = sp.vstack([sp.eye(n, format="csc"), D1], format="csc")
    l_box = lo.copy()
    u_box = np.full(n, np.inf)
    l_box[0] = u_box[0] = start[2]
    l_box[-1] = u_box[-1] = end[2]

    status = "unsolved"
    iterations = 0
    z = None
    for _ in range(max_relax + 1):
        l = np.concatenate([l_box, np.full(n - 1, -max_dz)])
        u = np.concatenate([u_box, np.full(n - 1, max_dz)])
        solver = osqp.OSQP()
        solver.setup(P, q, A, l, u, verbose=False, polishing=True, eps_abs=1e-7, eps_rel=1e-7,
                     max_iter=20000)
        res = solver.solve(raise_error=False)
        iterations += int(res.info.iter)
        status = str(res.info.status)
        if res.x is not None and np.all(np.isfinite(res.x)) and "infeasible" not in status:
            z = np.asarray(res.x, dtype=float)
            break
        max_dz *= 2.0
    if z is None:
        # Always-feasible fallback: lift, carry level over the highest bound, lower.
        top = float(np.max(lo[1:-1]))
        z = np.full(n, top)
        status = "fallback"
    z[0], z[-1] = start[2], end[2]
    z[1:-1] = np.maximum(z[1:-1], lo[1:-1])  # exact guarantee despite solver tolerance
    xy = path_stations(start, end, n)
    xyz = np.column_stack([xy, z])
    min_clear = float(np.min(z[1:-1] - prof[1:-1]))
    return SwingPlan(xyz=xyz, profile=prof, min_clearance=min_clear, max_dz=max_dz,
                     status=status, iterations=iterations)
