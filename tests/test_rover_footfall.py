"""Footfall scoring: refuses steep, rough, step and unknown cells, picks flat ground."""

from __future__ import annotations

import numpy as np

from tca.rover.elevation import ElevationMap
from tca.rover.footfall import (
    REFUSALS,
    FootfallParams,
    LegReach,
    bench_footfall,
    score_cells,
    select_footfall,
)
from tca.rover.kinematics import WALKER_LEGS, BodyPose


def _quadrant_map() -> tuple[ElevationMap, dict[str, np.ndarray]]:
    """A 2 m x 2 m hand-made map: NE steep, NW rough, SW unknown, SE flat and certain."""
    emap = ElevationMap((0.0, 2.0, -1.0, 1.0), resolution=0.05)
    ny, nx = emap.shape
    xs, ys = emap.cell_centers()
    X, Y = np.meshgrid(xs, ys)
    h = np.zeros((ny, nx))
    slope = np.full((ny, nx), 0.02)
    rough = np.full((ny, nx), 0.003)
    step = np.full((ny, nx), 0.01)
    var = np.full((ny, nx), 1e-5)
    east, north = X >= 1.0, Y >= 0.0
    ne, nw, sw = east & north, ~east & north, ~east & ~north
    slope[ne] = np.radians(35.0)
    h[ne] = (X[ne] - 1.0) * np.tan(np.radians(35.0))
    step[ne] = 0.05  # the steepness alone must refuse these cells
    rough[nw] = 0.05
    known = ~sw
    h[sw] = np.nan
    for a in (slope, rough, step):
        a[sw] = np.nan
    var[sw] = np.inf
    layers = {"height": h, "variance": var, "max_height": h.copy(), "known": known,
              "slope": slope, "roughness": rough, "step": step}
    return emap, layers


def test_refuses_steep_rough_unknown_and_picks_flat() -> None:
    emap, layers = _quadrant_map()
    # The nominal foothold is in the steep quadrant: distance alone would pick it.
    nominal = (1.5, 0.5)
    ff = select_footfall(layers, emap, 0, nominal, reach=2.0)
    assert ff is not None
    assert ff.x >= 1.0 and ff.y < 0.0, "must land in the flat, known (SE) quadrant"
    assert abs(ff.z) < 1e-9
    assert ff.reasons["refused_steep"] > 0
    assert ff.reasons["refused_rough"] > 0
    assert ff.reasons["refused_unknown"] > 0
    cs = score_cells(layers, emap, nominal, 2.0)
    assert cs is not None

    def code_at(x: float, y: float) -> str:
        j, i = emap.cell_of(x, y)
        return REFUSALS[int(cs.refusal[j - cs.j0, i - cs.i0])]

    assert code_at(1.5, 0.5) == "steep"
    assert code_at(0.5, 0.5) == "rough"
    assert code_at(0.5, -0.5) == "unknown"
    assert code_at(1.5, -0.5) == "ok"
    # Every candidate is flat and known.
    ok = cs.refusal == 0
    assert np.all(cs.x[ok] >= 1.0 - 1e-9) and np.all(cs.y[ok] < 0.0)


def test_edge_clearance_and_uncertainty() -> None:
    emap, layers = _quadrant_map()
    # A wall (step edge) through the flat quadrant at x = 1.5; one uncertain patch.
    j, i = emap.cell_of(1.5, -0.5)
    layers["step"][:, i] = 0.3
    layers["variance"][j - 2:j + 3, i + 6:i + 9] = 0.1**2
    cs = score_cells(layers, emap, (1.5, -0.5), 2.0)
    assert cs is not None
    codes = {REFUSALS[int(c)] for c in np.unique(cs.refusal)}
    assert {"edge", "uncertain"} <= codes
    ok = cs.refusal == 0
    assert np.all(np.abs(cs.x[ok] - 1.5) >= FootfallParams().min_edge_distance - 1e-9)


def test_avoid_points_and_reach_sector() -> None:
    emap, layers = _quadrant_map()
    leg = WALKER_LEGS[4]  # middle right: reaches towards -y
    pose = BodyPose(1.5, 0.6, 0.62)
    reach = LegReach.of_leg(leg, pose)
    ff = select_footfall(layers, emap, 4, (1.5, -0.4), reach)
    assert ff is not None
    assert reach.contains(np.array(ff.x), np.array(ff.y))
    ff2 = select_footfall(layers, emap, 4, (1.5, -0.4), reach, avoid_xy=[(ff.x, ff.y)])
    assert ff2 is not None
    assert np.hypot(ff2.x - ff.x, ff2.y - ff.y) >= FootfallParams().avoid_radius - 1e-9
    # All refused: nothing in reach is acceptable.
    layers["known"][:] = False
    assert select_footfall(layers, emap, 4, (1.5, -0.4), reach) is None


def test_fused_map_footfall_is_truly_flat() -> None:
    """On a real scanned rocky map the chosen footholds are gentle in the ground truth."""
    from tca.rover.laser import LaserScanner, sensor_pose
    from tca.rover.terrain import make_terrain

    terrain = make_terrain("rocky", seed=3, length=8.0)
    scanner = LaserScanner(terrain, seed=3)
    emap = ElevationMap(terrain.extent, resolution=terrain.resolution)
    for bx in (1.0, 1.5, 2.0):
        s = scanner.scan(sensor_pose(bx, 0.0, 0.65))
        emap.fuse(s.points, s.origin)
    layers = emap.layers()
    pose = BodyPose(2.8, 0.0, 0.65)
    for k in (0, 3):
        leg = WALKER_LEGS[k]
        reach = LegReach.of_leg(leg, pose)
        nominal = pose.to_world(np.array([leg.hip[0] + 0.6, leg.hip[1] + np.sign(leg.hip[1]) * 0.6, 0.0]))
        ff = select_footfall(layers, emap, k, nominal[:2], reach)
        assert ff is not None
        xs = ff.x + np.array([-0.04, 0.0, 0.04])
        ys = ff.y + np.array([-0.04, 0.0, 0.04])
        X, Y = np.meshgrid(xs, ys)
        true_slope = np.degrees(np.max(terrain.slope_at(X, Y)))
        assert true_slope < 30.0
        assert abs(ff.z - float(np.max(terrain.height_at(X, Y)))) < 0.05


def test_bench_footfall_under_target() -> None:
    ms = bench_footfall(repeats=12)
    assert ms <= 20.0, f"footfall decision p50 {ms:.2f} ms over the 20 ms target"


def test_score_cells_off_map_is_none() -> None:
    emap, layers = _quadrant_map()
    assert score_cells(layers, emap, (50.0, 50.0), 0.5) is None
