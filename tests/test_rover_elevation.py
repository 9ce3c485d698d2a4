"""Tests for rover.elevation: Kalman fusion, gating, unknown cells, layers, accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from rover.elevation import ElevationMap, fuse_points_numpy
from rover.terrain import Terrain, make_terrain

EXTENT = (0.0, 4.0, -1.0, 1.0)
SENSOR = np.array([0.0, 0.0, 1.0])


def _plane_points(rng: np.random.Generator, n: int, z_of, region=(0.5, 3.5, -0.5, 0.5),
                  sigma: float = 0.005) -> np.ndarray:
    """``n`` noisy points of the surface z = z_of(x, y) over ``region``."""
    x = rng.uniform(region[0], region[1], n)
    y = rng.uniform(region[2], region[3], n)
    return np.stack([x, y, z_of(x, y) + sigma * rng.standard_normal(n)], axis=1)


def _inner(m: ElevationMap, region=(0.6, 3.4, -0.4, 0.4)) -> tuple[slice, slice]:
    j0, i0 = m.cell_of(region[0], region[2])
    j1, i1 = m.cell_of(region[1], region[3])
    return slice(j0, j1 + 1), slice(i0, i1 + 1)


def test_grid_geometry_and_lookup() -> None:
    m = ElevationMap(EXTENT, resolution=0.05)
    assert m.shape == (41, 81)
    assert m.origin == (0.0, -1.0)
    assert m.height.shape == m.shape and m.variance.shape == m.shape
    assert np.all(np.isnan(m.height)) and np.all(np.isinf(m.variance))
    assert np.all(np.isnan(m.max_height))
    j, i = m.cell_of(1.02, 0.26)
    assert (j, i) == (25, 20)
    assert m.center_of(j, i) == pytest.approx((1.0, 0.25))
    jj, ii = m.cell_of(np.array([0.0, 3.99]), np.array([-1.0, 0.99]))
    assert jj.tolist() == [0, 40] and ii.tolist() == [0, 80]
    assert np.isnan(m.height_at(1.0, 0.0))
    assert np.isnan(m.height_at(-5.0, 0.0))          # off the map


def test_flat_plane_and_unknown_cells_stay_unknown() -> None:
    rng = np.random.default_rng(0)
    h = 0.37
    m = ElevationMap(EXTENT)
    pts = _plane_points(rng, 30000, lambda x, y: np.full_like(x, h))
    info = m.fuse(pts, SENSOR)
    assert set(info) >= {"points", "cells_updated", "gated", "ms"}
    assert info["points"] == 30000 and info["gated"] == 0
    sl = _inner(m)
    assert np.all(np.isfinite(m.height[sl]))
    assert np.abs(m.height[sl] - h).max() < 0.006
    assert m.height_at(2.0, 0.0) == pytest.approx(h, abs=0.006)
    # never observed: stays unknown
    assert np.isnan(m.height_at(3.9, 0.9)) and np.isinf(m.variance_at(3.9, 0.9))
    known = m.layers()["known"]
    assert known.sum() == info["cells_updated"]
    assert np.all(np.isnan(m.height[~known])) and np.all(np.isinf(m.variance[~known]))
    assert np.all(m.max_height[known] >= m.height[known] - 1e-6)
    # points off the map or non-finite are ignored
    junk = np.array([[50.0, 0.0, 1.0], [1.0, 0.0, np.nan], [-3.0, -9.0, 0.0]])
    assert m.fuse(junk, SENSOR)["points"] == 0


def test_box_step_edge() -> None:
    """Scan a 0.2 m box with the laser: top and ground right, step layer at the edge."""
    pytest.importorskip("open3d")
    from rover.laser import LaserScanner, sensor_pose

    res = 0.05
    nx, ny = 161, 81
    heights = np.zeros((ny, nx))
    x = np.arange(nx) * res
    y = -2.0 + np.arange(ny) * res
    heights[np.ix_((y >= -0.5) & (y <= 0.5), (x >= 3.0) & (x <= 4.0))] = 0.2
    t = Terrain(kind="box", seed=0, heights=heights, resolution=res, origin=(0.0, -2.0))
    sc = LaserScanner(t, seed=0)
    m = ElevationMap(t.extent, resolution=res)
    for bx in (1.0, 1.3, 1.6):
        s = sc.scan(sensor_pose(bx, 0.0, 0.6))
        m.fuse(s.points, s.origin)
    assert m.height_at(3.5, 0.0) == pytest.approx(0.2, abs=0.01)
    assert m.height_at(2.5, 0.0) == pytest.approx(0.0, abs=0.01)
    assert m.height_at(5.0, 1.2) == pytest.approx(0.0, abs=0.01)
    step = m.layers()["step"]
    j, i0 = m.cell_of(2.9, 0.0)
    _, i1 = m.cell_of(3.1, 0.0)
    # cells straddling the face mix ground and top (mixed pixels), so a 3x3 step sees
    # most, not all, of the 0.2 m
    assert 0.14 < step[j, i0:i1 + 1].max() < 0.23
    j, i = m.cell_of(2.5, 0.0)
    assert step[j, i] < 0.02


def test_variance_shrinks_with_repeated_scans() -> None:
    rng = np.random.default_rng(1)
    m = ElevationMap(EXTENT)
    sl = _inner(m)
    means = []
    for _ in range(5):
        m.fuse(_plane_points(rng, 20000, lambda x, y: np.zeros_like(x), sigma=0.01), SENSOR)
        means.append(float(np.mean(m.variance[sl])))
    assert all(b < a for a, b in zip(means, means[1:]))
    assert means[-1] < 0.3 * means[0]
    assert np.abs(m.height[sl]).max() < 0.01


def test_spikes_are_gated_and_persistent_change_accepted() -> None:
    rng = np.random.default_rng(2)
    h = 0.1
    m = ElevationMap(EXTENT)
    flat = lambda x, y: np.full_like(x, h)  # noqa: E731
    m.fuse(_plane_points(rng, 20000, flat), SENSOR)
    m.fuse(_plane_points(rng, 20000, flat), SENSOR)
    pts = _plane_points(rng, 20000, flat)
    spikes = rng.choice(len(pts), 400, replace=False)
    pts[spikes, 2] += rng.uniform(0.3, 1.0, spikes.size) * rng.choice([-1.0, 1.0], spikes.size)
    info = m.fuse(pts, SENSOR)
    assert info["gated"] >= 400
    assert info["gated"] < 400 + 100          # the good points are (nearly all) kept
    sl = _inner(m)
    assert np.abs(m.height[sl] - h).max() < 0.01
    assert np.nanmax(m.max_height[sl]) < h + 0.05     # spikes stay out of the max layer
    # the ground really rises by 0.3 m: after a few scans the map follows
    raised = lambda x, y: np.full_like(x, h + 0.3)  # noqa: E731
    for _ in range(8):
        m.fuse(_plane_points(rng, 20000, raised), SENSOR)
    assert np.nanmedian(np.abs(m.height[sl] - (h + 0.3))) < 0.01


def test_first_observation_without_prior_is_not_gated() -> None:
    h = np.full(5, np.nan, dtype=np.float32)
    v = np.full(5, np.inf, dtype=np.float32)
    mx = np.full(5, np.nan, dtype=np.float32)
    cells = np.array([0, 0, 2, 4])                  # 4 = scratch cell (invalid point)
    z = np.array([1.0, 3.0, 5.0, 99.0], dtype=np.float32)
    var = np.array([1.0, 1.0, 4.0, 1.0], dtype=np.float32)
    updated, gated = fuse_points_numpy(h, v, mx, cells, z, var, 2.5, 1e-3, 1e-6)
    assert (updated, gated) == (2, 0)
    assert h[0] == pytest.approx(2.0) and v[0] == pytest.approx(0.5)
    assert h[2] == pytest.approx(5.0) and v[2] == pytest.approx(4.0)
    assert np.isnan(h[1]) and np.isinf(v[1]) and np.isnan(h[4])
    assert mx[0] == 3.0 and mx[2] == 5.0


def test_layers_slope_roughness_and_cache() -> None:
    rng = np.random.default_rng(3)
    tan20 = np.tan(np.radians(20.0))
    m = ElevationMap(EXTENT)
    m.fuse(_plane_points(rng, 40000, lambda x, y: tan20 * x, sigma=0.003), SENSOR)
    lay = m.layers()
    assert set(lay) >= {"height", "variance", "max_height", "known", "slope", "roughness", "step"}
    sl = _inner(m)
    assert np.degrees(np.nanmedian(lay["slope"][sl])) == pytest.approx(20.0, abs=1.0)
    assert lay["known"].dtype == bool
    assert m.layers() is lay                 # cached ...
    flat = ElevationMap(EXTENT)
    flat.fuse(_plane_points(rng, 40000, lambda x, y: np.zeros_like(x), sigma=0.003), SENSOR)
    lf = flat.layers()
    assert np.nanmedian(lf["roughness"][sl]) < 0.002
    assert np.nanmax(lf["roughness"][sl]) < 0.01
    assert np.degrees(np.nanmedian(lf["slope"][sl])) < 2.0
    assert np.nanmax(lf["step"][sl]) < 0.02
    assert np.all(np.isnan(lf["slope"][~lf["known"]]))
    m.fuse(_plane_points(rng, 100, lambda x, y: tan20 * x), SENSOR)
    assert m.layers() is not lay             # ... until the next fuse


def test_rmse_small_on_rocky_terrain_scan() -> None:
    pytest.importorskip("open3d")
    from rover.laser import LaserScanner, sensor_pose

    t = make_terrain("rocky", seed=1, length=12.0, width=6.0)
    sc = LaserScanner(t, seed=1)
    m = ElevationMap(t.extent, resolution=t.resolution)
    for bx in (1.0, 1.5, 2.0):
        s = sc.scan(sensor_pose(bx, 0.0, float(t.height_at(bx, 0.0)) + 0.6))
        m.fuse(s.points, s.origin)
    known = int(np.isfinite(m.height).sum())
    assert known > 3000
    assert m.rmse_against(t) < 0.02
    e = np.abs(m.errors_against(t))
    assert np.median(e) < 0.005


def test_to_png(tmp_path) -> None:
    from PIL import Image

    rng = np.random.default_rng(4)
    m = ElevationMap(EXTENT)
    m.fuse(_plane_points(rng, 5000, lambda x, y: 0.1 * x), SENSOR)
    out = tmp_path / "map.png"
    m.to_png(str(out), footfalls=[(1.0, 0.0), (2.0, 0.2, 0.1)], path_xy=[(0.5, 0.0), (3.0, 0.0)], scale=2)
    img = Image.open(out)
    assert img.size == (m.shape[1] * 2, m.shape[0] * 2)
    px = np.asarray(img.convert("RGB"))
    assert (px == 128).all(axis=-1).any()               # unknown cells are grey
    assert ((px[..., 0] > 200) & (px[..., 1] < 60)).any()  # a red footfall marker
