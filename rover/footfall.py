"""Footfall selection on the elevation map: score the cells a leg can reach, pick the best.

Every map cell inside the leg's reach is a candidate foothold for the sole.  Its *pad*
(the cell and its 8 neighbours, which covers the spherical foot) is judged on the map
layers of :meth:`rover.elevation.ElevationMap.layers`:

* refused outright: unknown pad cells, slope, roughness or step height (beyond what the
  local inclination explains) over their limits,
  height uncertainty (standard deviation) over its limit, too close to an edge or
  obstacle (a cell whose step exceeds ``edge_step``, or steeper than ``max_slope``), outside the horizontal or vertical
  reach, too close to another foot or to a place where a guarded move met an obstacle;
* otherwise scored in [0, 1] (1 best) from normalised penalties on slope, roughness,
  step, uncertainty, edge clearance and distance from the nominal foothold.

:func:`score_cells` does the work on a window around the reach and returns every
candidate's score and refusal reason; :func:`select_footfall` picks the best cell.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter

from tca.rover.kinematics import BodyPose, LegGeometry

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.elevation import ElevationMap

__all__ = [
    "FootfallParams",
    "LegReach",
    "Footfall",
    "CellScores",
    "REFUSALS",
    "score_cells",
    "select_footfall",
    "bench_footfall",
]

#: Refusal codes of :class:`CellScores` (0 = candidate).
REFUSALS = ("ok", "reach", "unknown", "steep", "rough", "step", "uncertain", "edge", "crowded", "vertical")


@dataclass(frozen=True)
class FootfallParams:
    """Limits and weights of footfall scoring (metres, radians)."""

    max_slope: float = float(np.radians(30.0))
    #: Slope that costs a full penalty (cells between this and max_slope are accepted but
    #: scored as poorly as possible on slope).
    slope_scale: float = float(np.radians(20.0))
    max_roughness: float = 0.025
    max_step: float = 0.06
    #: A cell whose step exceeds this is an edge or obstacle.
    edge_step: float = 0.06
    #: Refuse pads closer than this (sole centre to edge-cell centre).
    min_edge_distance: float = 0.12
    #: No edge penalty beyond this distance.
    good_edge_distance: float = 0.25
    max_sigma: float = 0.04
    #: Keep this far from other feet and from guarded-move contacts.
    avoid_radius: float = 0.22
    #: Distance from the nominal foothold that costs a full penalty.
    distance_scale: float = 0.45
    w_slope: float = 1.0
    w_roughness: float = 1.0
    w_step: float = 1.0
    w_sigma: float = 0.5
    w_edge: float = 1.5
    w_distance: float = 2.5


@dataclass(frozen=True)
class LegReach:
    """Where one leg's sole can go, in the world: an annular sector about the hip plus a
    range of heights."""

    hip_xy: tuple[float, float]
    #: World direction of the sector's centre line (radians).
    heading: float
    r_min: float
    r_max: float
    half_angle: float
    z_min: float = -np.inf
    z_max: float = np.inf

    @classmethod
    def of_leg(cls, leg: LegGeometry, pose: BodyPose, radial_margin: float = 0.05,
               angle_margin: float = float(np.radians(4.0)), vertical_margin: float = 0.05) -> "LegReach":
        """Reach of ``leg`` with the body at ``pose`` (level-body approximation for z)."""
        hip_w = pose.to_world(np.asarray(leg.hip, dtype=float))
        z_hi = hip_w[2] - leg.vertical_min - leg.foot_radius - vertical_margin
        z_lo = hip_w[2] - leg.vertical_max - leg.foot_radius + vertical_margin
        return cls(
            hip_xy=(float(hip_w[0]), float(hip_w[1])),
            heading=float(leg.heading + pose.yaw),
            r_min=leg.radial_min + radial_margin,
            r_max=leg.radial_max - radial_margin,
            half_angle=float(leg.shoulder_limit - angle_margin),
            z_min=float(z_lo),
            z_max=float(z_hi),
        )

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Horizontal reach test for world points (vectorised)."""
        dx = np.asarray(x) - self.hip_xy[0]
        dy = np.asarray(y) - self.hip_xy[1]
        r = np.hypot(dx, dy)
        a = (np.arctan2(dy, dx) - self.heading + np.pi) % (2 * np.pi) - np.pi
        return (r >= self.r_min) & (r <= self.r_max) & (np.abs(a) <= self.half_angle)

    def bbox(self) -> tuple[float, float, float, float]:
        """World (xmin, xmax, ymin, ymax) bounding the sector."""
        angles = np.linspace(self.heading - self.half_angle, self.heading + self.half_angle, 9)
        pts = [(self.hip_xy[0] + r * np.cos(a), self.hip_xy[1] + r * np.sin(a))
               for r in (self.r_min, self.r_max) for a in angles]
        for k in range(4):  # the arc may pass an axis extreme
            a = k * np.pi / 2
            if abs((a - self.heading + np.pi) % (2 * np.pi) - np.pi) <= self.half_angle:
                pts.append((self.hip_xy[0] + self.r_max * np.cos(a), self.hip_xy[1] + self.r_max * np.sin(a)))
        arr = np.array(pts)
        return float(arr[:, 0].min()), float(arr[:, 0].max()), float(arr[:, 1].min()), float(arr[:, 1].max())


@dataclass(frozen=True)
class Footfall:
    """A chosen foothold for one leg."""

    leg: int
    x: float
    y: float
    #: Expected sole height at touch-down (highest height in the pad).
    z: float
    score: float
    #: The chosen cell's penalty terms and how many candidates each rule refused.
    reasons: dict[str, float] = field(default_factory=dict)

    @property
    def xyz(self) -> np.ndarray:
        """(x, y, z)."""
        return np.array([self.x, self.y, self.z])


@dataclass
class CellScores:
    """Scores of the cells in a window ``[j0:j1, i0:i1]`` of the map."""

    j0: int
    i0: int
    score: np.ndarray
    #: Refusal code per cell (index into :data:`REFUSALS`; 0 = candidate).
    refusal: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    terms: dict[str, np.ndarray]

    def counts(self) -> dict[str, int]:
        """How many cells each rule refused (and how many are candidates)."""
        codes = np.bincount(self.refusal.ravel(), minlength=len(REFUSALS))
        return {name: int(codes[k]) for k, name in enumerate(REFUSALS)}


def _reach_of(reach: Any, nominal_xy: np.ndarray) -> LegReach:
    """Accept a :class:`LegReach` or a plain radius about the nominal foothold."""
    if isinstance(reach, LegReach):
        return reach
    r = float(reach)
    return LegReach(hip_xy=(float(nominal_xy[0]), float(nominal_xy[1])), heading=0.0, r_min=0.0,
                    r_max=r, half_angle=np.pi)


def score_cells(
    layers: dict[str, np.ndarray],
    map: "ElevationMap",
    nominal_xy: Sequence[float] | np.ndarray,
    reach: LegReach | float,
    params: FootfallParams = FootfallParams(),
    avoid_xy: Sequence[Sequence[float]] = (),
) -> CellScores | None:
    """Score every map cell inside ``reach`` (see the module docstring).

    ``avoid_xy``: points (other feet, guarded-move contacts) to keep ``avoid_radius`` from;
    a third value in a point is its own radius.
    Returns None when the reach lies entirely off the map.
    """
    nominal = np.asarray(nominal_xy, dtype=float)[:2]
    rch = _reach_of(reach, nominal)
    res = map.resolution
    ny, nx = map.shape
    xmin, xmax, ymin, ymax = rch.bbox()
    pad = int(np.ceil(params.good_edge_distance / res)) + 2
    i0 = max(int(np.floor((xmin - map.origin[0]) / res)) - pad, 0)
    i1 = min(int(np.ceil((xmax - map.origin[0]) / res)) + pad + 1, nx)
    j0 = max(int(np.floor((ymin - map.origin[1]) / res)) - pad, 0)
    j1 = min(int(np.ceil((ymax - map.origin[1]) / res)) + pad + 1, ny)
    if i0 >= i1 or j0 >= j1:
        return None
    win = np.s_[j0:j1, i0:i1]
    h = layers["height"][win]
    known = layers["known"][win]
    slope = np.where(np.isfinite(layers["slope"][win]), layers["slope"][win], np.inf)
    rough = np.where(known, layers["roughness"][win], np.inf)
    step = np.where(known, layers["step"][win], np.inf)
    var = np.where(known, layers["variance"][win], np.inf)

    # Pad (3x3) statistics: the foot covers a cell and its neighbours.
    pad_known = minimum_filter(known.astype(np.uint8), size=3, mode="constant", cval=0).astype(bool)
    pad_slope = maximum_filter(slope, size=3, mode="nearest")
    pad_rough = maximum_filter(rough, size=3, mode="nearest")
    # Step height beyond what an inclined plane explains (a 3x3 window on a plane of
    # slope s spans up to 2*sqrt(2)*res*tan(s)): a uniform slope is not an edge.
    plane = 2.0 * np.sqrt(2.0) * res * np.tan(np.minimum(slope, params.max_slope))
    step = np.maximum(step - np.where(np.isfinite(plane), plane, 0.0), 0.0)
    pad_step = maximum_filter(step, size=3, mode="nearest")
    pad_sigma = np.sqrt(maximum_filter(var, size=3, mode="nearest"))
    pad_z = maximum_filter(np.where(known, h, -np.inf), size=3, mode="nearest")

    edge = known & ((step > params.edge_step) | (slope > params.max_slope))
    if edge.any():
        edge_dist = distance_transform_edt(~edge) * res
    else:
        edge_dist = np.full(h.shape, np.inf)

    jj, ii = np.mgrid[j0:j1, i0:i1]
    x = map.origin[0] + ii * res
    y = map.origin[1] + jj * res
    in_reach = rch.contains(x, y)
    crowded = np.zeros(h.shape, dtype=bool)
    for q in avoid_xy:
        r_avoid = float(q[2]) if len(q) > 2 else params.avoid_radius
        crowded |= np.hypot(x - q[0], y - q[1]) < r_avoid

    refusal = np.zeros(h.shape, dtype=np.int8)

    def refuse(mask: np.ndarray, code: str) -> None:
        refusal[(refusal == 0) & mask] = REFUSALS.index(code)

    refuse(~in_reach, "reach")
    refuse(~pad_known, "unknown")
    refuse(pad_slope > params.max_slope, "steep")
    refuse(pad_rough > params.max_roughness, "rough")
    refuse(pad_step > params.max_step, "step")
    refuse(pad_sigma > params.max_sigma, "uncertain")
    refuse(edge_dist < params.min_edge_distance, "edge")
    refuse(crowded, "crowded")
    refuse((pad_z < rch.z_min) | (pad_z > rch.z_max), "vertical")

    with np.errstate(invalid="ignore"):
        terms = {
            "slope": np.clip(pad_slope / params.slope_scale, 0.0, 1.0),
            "roughness": np.clip(pad_rough / params.max_roughness, 0.0, 1.0),
            "step": np.clip(pad_step / params.max_step, 0.0, 1.0),
            "sigma": np.clip(pad_sigma / params.max_sigma, 0.0, 1.0),
            "edge": np.clip(1.0 - (edge_dist - params.min_edge_distance)
                            / (params.good_edge_distance - params.min_edge_distance), 0.0, 1.0),
            "distance": np.clip(np.hypot(x - nominal[0], y - nominal[1]) / params.distance_scale, 0.0, 1.0),
        }
    weights = {
        "slope": params.w_slope, "roughness": params.w_roughness, "step": params.w_step,
        "sigma": params.w_sigma, "edge": params.w_edge, "distance": params.w_distance,
    }
    total = sum(weights.values())
    penalty = sum(weights[k] * np.nan_to_num(terms[k], nan=1.0) for k in terms) / total
    score = np.where(refusal == 0, 1.0 - penalty, -np.inf)
    return CellScores(j0=j0, i0=i0, score=score, refusal=refusal, x=x, y=y, z=pad_z, terms=terms)


def select_footfall(
    layers: dict[str, np.ndarray],
    map: "ElevationMap",
    leg: int,
    nominal_xy: Sequence[float] | np.ndarray,
    reach: LegReach | float,
    params: FootfallParams = FootfallParams(),
    avoid_xy: Sequence[Sequence[float]] = (),
) -> Footfall | None:
    """The best-scoring foothold for ``leg`` within ``reach``, or None if every cell is refused.

    ``reasons`` of the result holds the chosen cell's penalty terms and, as
    ``refused_<rule>``, how many cells each rule refused.
    """
    cs = score_cells(layers, map, nominal_xy, reach, params, avoid_xy)
    if cs is None:
        return None
    k = int(np.argmax(cs.score))
    s = float(cs.score.flat[k])
    if not np.isfinite(s):
        return None
    reasons: dict[str, float] = {name: float(v.flat[k]) for name, v in cs.terms.items()}
    for name, n in cs.counts().items():
        if name != "ok":
            reasons[f"refused_{name}"] = float(n)
    reasons["candidates"] = float(cs.counts()["ok"])
    return Footfall(leg=leg, x=float(cs.x.flat[k]), y=float(cs.y.flat[k]), z=float(cs.z.flat[k]),
                    score=s, reasons=reasons)


def bench_footfall(repeats: int = 60, seed: int = 0) -> float:
    """p50 wall time (ms) of one footfall decision on a realistic map.

    The map is a rocky terrain scanned from four poses along the walk (as the walker
    would see it); layers are computed once (the map does that once per scan), then
    :func:`select_footfall` is timed for every leg in turn at a body pose on the rocks.
    """
    from tca.rover.elevation import ElevationMap
    from tca.rover.kinematics import WALKER_LEGS, neutral_foot_body
    from tca.rover.laser import LaserScanner, sensor_pose
    from tca.rover.terrain import make_terrain

    terrain = make_terrain("rocky", seed=seed, length=10.0)
    scanner = LaserScanner(terrain, seed=seed)
    emap = ElevationMap(terrain.extent, resolution=terrain.resolution)
    for bx in (1.0, 1.6, 2.2, 2.8):
        scan = scanner.scan(sensor_pose(bx, 0.0, 0.65))
        emap.fuse(scan.points, scan.origin)
    layers = emap.layers()
    pose = BodyPose(3.2, 0.0, 0.65)
    times = []
    for r in range(repeats):
        k = r % len(WALKER_LEGS)
        leg = WALKER_LEGS[k]
        nominal = pose.to_world(neutral_foot_body(leg, 0.65) + np.array([0.25, 0.0, 0.0]))
        reach = LegReach.of_leg(leg, pose)
        t0 = time.perf_counter()
        select_footfall(layers, emap, k, nominal[:2], reach)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))
