"""Static stability: support-polygon margins and the body-move LP (cvxpy).

:func:`stability_margin` is the signed distance from the centre of mass to the edge of the
support polygon (the convex hull of the stance feet), positive inside.

:func:`plan_body_move` chooses the next horizontal body translation ``d = (dx, dy)`` as a
linear program::

    maximise    progress . d  -  w_y * |y + dy - y_ref|
    subject to  com + d inside every support polygon given, shrunk by its margin
                every stance foot stays inside its leg's horizontal reach
                (an inscribed polygon of the radial-max disc, the radial-min half-plane
                through the current foot, the shoulder-angle wedge), all with margins
                |dx|, |dy| <= max_step

The LP is parametrised (cvxpy DPP) and cached per size class, so it is compiled once
and each solve costs a few milliseconds.  The support polygons are typically "all stance feet" and "all stance feet but one" for
every leg that might lift next, so that whatever leg swings next the body stays
statically stable.  The body yaw is held during the move, so the reach constraints are
linear in ``d``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import cvxpy as cp
import numpy as np

from tca.rover.kinematics import LegGeometry

__all__ = [
    "convex_hull",
    "stability_margin",
    "support_halfplanes",
    "BodyMove",
    "ReachLimits",
    "reach_rows",
    "plan_body_move",
]


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain) of 2-D points ``(n, 2)``."""
    pts = np.unique(np.asarray(points, dtype=float)[:, :2], axis=0)
    if pts.shape[0] <= 2:
        return pts
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    pts = pts[order]

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[np.ndarray] = []
    for pt in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], pt) <= 1e-12:
            lower.pop()
        lower.append(pt)
    upper: list[np.ndarray] = []
    for pt in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], pt) <= 1e-12:
            upper.pop()
        upper.append(pt)
    return np.array(lower[:-1] + upper[:-1])


def support_halfplanes(feet_xy: np.ndarray, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``A @ c <= b`` of the support polygon shrunk by ``margin``.

    ``A`` rows are outward unit normals of the hull edges.  Fewer than three non-collinear
    feet give an empty polygon: a single infeasible row is returned.
    """
    hull = convex_hull(feet_xy)
    if hull.shape[0] < 3:
        return np.array([[0.0, 0.0]]), np.array([-1.0])
    a = hull
    b = np.roll(hull, -1, axis=0)
    e = b - a
    normals = np.column_stack([e[:, 1], -e[:, 0]])  # outward for a CCW polygon
    norms = np.linalg.norm(normals, axis=1)
    keep = norms > 1e-9
    normals = normals[keep] / norms[keep, None]
    offsets = np.einsum("ij,ij->i", normals, a[keep]) - margin
    return normals, offsets


def stability_margin(feet_xy: np.ndarray, com_xy: np.ndarray) -> float:
    """Signed distance (m) from ``com_xy`` to the support polygon's boundary; > 0 inside.

    With fewer than three (non-collinear) feet the margin is ``-inf``.
    """
    feet = np.asarray(feet_xy, dtype=float)
    if feet.shape[0] < 3:
        return float("-inf")
    A, b = support_halfplanes(feet, 0.0)
    if A.shape[0] == 1 and b[0] < 0:
        return float("-inf")
    c = np.asarray(com_xy, dtype=float)[:2]
    inside_dist = b - A @ c  # distance to each edge line, positive inside
    if np.all(inside_dist >= 0):
        return float(np.min(inside_dist))
    # Outside: Euclidean distance to the polygon, negated.
    hull = convex_hull(feet)
    best = np.inf
    for k in range(hull.shape[0]):
        p0, p1 = hull[k], hull[(k + 1) % hull.shape[0]]
        e = p1 - p0
        t = np.clip(np.dot(c - p0, e) / max(np.dot(e, e), 1e-18), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(c - (p0 + t * e))))
    return -best


@dataclass(frozen=True)
class ReachLimits:
    """Margins kept inside the horizontal joint limits during body moves."""

    radial_margin: float = 0.03
    angle_margin: float = np.radians(3.0)
    disc_sides: int = 16


@dataclass(frozen=True)
class BodyMove:
    """A planned horizontal body translation."""

    dx: float
    dy: float
    #: Smallest stability margin over the polygons given, after the move.
    margin: float
    status: str
    ms: float

    @property
    def delta(self) -> np.ndarray:
        """(dx, dy)."""
        return np.array([self.dx, self.dy])


def reach_rows(
    leg: LegGeometry,
    foot_xy: np.ndarray,
    body_xy: np.ndarray,
    yaw: float,
    limits: ReachLimits,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``G @ d <= h`` keeping the foot in reach after the body translates by ``d``.

    Foot relative to the hip, in the body frame: ``u = R(-yaw) (f - body - d) - hip``.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    Rt = np.array([[c, s], [-s, c]])  # world -> body
    u0 = Rt @ (np.asarray(foot_xy, float) - np.asarray(body_xy, float)) - leg.hip_xy
    # u(d) = u0 - Rt d  => a . u <= h  <=>  -(a @ Rt) d <= h - a . u0
    rows: list[np.ndarray] = []
    rhs: list[float] = []
    n = limits.disc_sides
    rmax = (leg.radial_max - limits.radial_margin) * np.cos(np.pi / n)
    for k in range(n):
        a = np.array([np.cos(2 * np.pi * k / n), np.sin(2 * np.pi * k / n)])
        rows.append(-(a @ Rt))
        rhs.append(rmax - a @ u0)
    r0 = float(np.linalg.norm(u0))
    if r0 > 1e-9:
        e0 = u0 / r0  # u . e0 >= rmin  <=>  -e0 . u <= -rmin
        rows.append(e0 @ Rt)
        rhs.append(-(leg.radial_min + limits.radial_margin) + e0 @ u0)
    half = leg.shoulder_limit - limits.angle_margin
    hi, lo = leg.heading + half, leg.heading - half
    n_hi = np.array([-np.sin(hi), np.cos(hi)])  # n_hi . u <= 0
    n_lo = np.array([-np.sin(lo), np.cos(lo)])  # n_lo . u >= 0
    rows.append(-(n_hi @ Rt))
    rhs.append(-(n_hi @ u0))
    rows.append(n_lo @ Rt)
    rhs.append(n_lo @ u0)
    return np.array(rows), np.array(rhs)


_LP_CACHE: dict[int, dict[str, Any]] = {}


def _cached_lp(n_rows: int) -> dict[str, Any]:
    """A parametrised (DPP) body-move LP with room for ``n_rows`` constraint rows, built
    once per size class so cvxpy compiles it only once."""
    rows = int(32 * np.ceil(max(n_rows, 1) / 32))
    lp = _LP_CACHE.get(rows)
    if lp is None:
        d = cp.Variable(2)
        G = cp.Parameter((rows, 2))
        h = cp.Parameter(rows)
        direction = cp.Parameter(2)
        wy = cp.Parameter(nonneg=True)
        y_off = cp.Parameter()
        step = cp.Parameter(nonneg=True)
        t = cp.Variable(nonneg=True)  # |y + dy - y_ref|
        cons = [G @ d <= h, cp.abs(d) <= step, t >= y_off + d[1], t >= -(y_off + d[1])]
        prob = cp.Problem(cp.Maximize(direction @ d - wy * t), cons)
        lp = {"prob": prob, "d": d, "G": G, "h": h, "dir": direction, "wy": wy, "y_off": y_off, "step": step}
        _LP_CACHE[rows] = lp
    return lp


def plan_body_move(
    body_xy: np.ndarray,
    yaw: float,
    com_xy: np.ndarray,
    stance: dict[int, np.ndarray],
    legs: Sequence[LegGeometry],
    polygons: Sequence[tuple[Sequence[int], float]],
    max_step: float = 0.15,
    progress: tuple[float, float] = (1.0, 0.0),
    y_ref: float | None = 0.0,
    w_y: float = 1.5,
    limits: ReachLimits = ReachLimits(),
) -> BodyMove | None:
    """Solve the body-move LP (module docstring); None when infeasible.

    ``stance``: leg index -> world foot position (x, y[, z]) of every stance foot.
    ``polygons``: ``(legs, margin)`` pairs; the COM must stay inside the polygon of those
    legs' feet shrunk by ``margin``.  ``progress``: world direction to maximise along.
    """
    t0 = time.perf_counter()
    body_xy = np.asarray(body_xy, dtype=float)[:2]
    com = np.asarray(com_xy, dtype=float)[:2]
    G_all: list[np.ndarray] = []
    h_all: list[np.ndarray] = []
    for k, foot in stance.items():
        G, h = reach_rows(legs[k], np.asarray(foot, float)[:2], body_xy, yaw, limits)
        G_all.append(G)
        h_all.append(h)
    poly_rows: list[tuple[np.ndarray, np.ndarray]] = []
    for members, margin in polygons:
        feet = np.array([np.asarray(stance[k], float)[:2] for k in members if k in stance])
        if feet.shape[0] < 3:
            return None
        A, b = support_halfplanes(feet, margin)
        poly_rows.append((A, b + margin))
        G_all.append(A)
        h_all.append(b - A @ com)
    G = np.vstack(G_all)
    h = np.concatenate(h_all)
    direction = np.asarray(progress, dtype=float)
    lp = _cached_lp(G.shape[0])
    rows = lp["G"].shape[0]
    Gp = np.zeros((rows, 2))
    hp = np.ones(rows)  # padding rows read 0 <= 1
    Gp[: G.shape[0]] = G
    hp[: G.shape[0]] = h
    lp["G"].value = Gp
    lp["h"].value = hp
    lp["dir"].value = direction
    lp["wy"].value = float(w_y) if y_ref is not None else 0.0
    lp["y_off"].value = float(body_xy[1] - (y_ref if y_ref is not None else 0.0))
    lp["step"].value = float(max_step)
    prob, d = lp["prob"], lp["d"]
    try:
        prob.solve(solver=cp.HIGHS)
    except cp.SolverError:
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.SolverError:
            return None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or d.value is None:
        return None
    dv = np.asarray(d.value, dtype=float)
    margin_after = float("inf")
    for A, b in poly_rows:
        margin_after = min(margin_after, float(np.min(b - A @ (com + dv))))
    return BodyMove(float(dv[0]), float(dv[1]), margin_after, str(prob.status),
                    (time.perf_counter() - t0) * 1e3)
