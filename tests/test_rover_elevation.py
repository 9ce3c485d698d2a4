"""Tests for rover.elevation: Kalman fusion, gating, unknown cells, layers, accuracy, and
calibration (sigma means what it says: noise along the ray, spilled points, correlated
errors of repeated scans, real changes learned)."""

from __future__ import annotations

import numpy as np
import pytest

from tca.rover.elevation import ElevationMap, fuse_points_numpy
from tca.rover.terrain import Terrain, make_terrain

EXTENT = (0.0, 4.0, -1.0, 1.0)
SENSOR = np.array([0.0, 0.0, 1.0])


def _plane_points(rng: np.random.Generator, n: int, z_of, region=(0.5, 3.5, -0.5, 0.5),
                  sigma: float = 0.005) -> np.ndarray:
    """``n`` noisy points of the surface z = z_of(x, y) over ``region``."""
    x = rng.uniform(region[0], region[1], n)
    y = rng.uniform(region[2], region[3], n)
    return np.stack([x, y, z_of(x, y) + sigma * rng.standard_normal(n)], axis=1)


def _ray_points(rng: np.random.Generator, n: int, z_of, sensor: np.ndarray = SENSOR,
                region=(0.5, 3.5, -0.5, 0.5)) -> np.ndarray:
    """``n`` points of the surface z = z_of(x, y) seen from ``sensor``, with the map's
    default range noise (``sigma_r = 0.005 + 0.0008 r^2``) along each ray."""
    x = rng.uniform(region[0], region[1], n)
    y = rng.uniform(region[2], region[3], n)
    p = np.stack([x, y, z_of(x, y)], axis=1)
    d = p - sensor
    r = np.linalg.norm(d, axis=1)
    r_noisy = r + (0.005 + 0.0008 * r * r) * rng.standard_normal(n)
    return sensor + d * (r_noisy / r)[:, None]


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
    from tca.rover.laser import LaserScanner, sensor_pose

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
    """Independent noise (range noise as modelled, from changing viewpoints) averages out."""
    rng = np.random.default_rng(1)
    m = ElevationMap(EXTENT)
    sl = _inner(m)
    means = []
    for k in range(6):
        sensor = np.array([0.0, 0.3 * (k % 3 - 1), 1.0])
        m.fuse(_ray_points(rng, 4000, lambda x, y: np.zeros_like(x), sensor), sensor)
        means.append(float(np.nanmean(np.where(np.isfinite(m.variance[sl]), m.variance[sl], np.nan))))
    assert all(b < a for a, b in zip(means, means[1:]))
    assert means[-1] < 0.4 * means[0]
    assert np.nanmin(m.variance) >= m.min_variance * (1 - 1e-6)
    assert np.nanmax(np.abs(m.height[sl])) < 0.01


def test_spikes_are_gated_and_persistent_change_accepted() -> None:
    rng = np.random.default_rng(2)
    h = 0.1
    m = ElevationMap(EXTENT)
    flat = lambda x, y: np.full_like(x, h)  # noqa: E731
    m.fuse(_ray_points(rng, 20000, flat), SENSOR)
    m.fuse(_ray_points(rng, 20000, flat), SENSOR)
    sl = _inner(m)
    before = m.height[sl].copy()
    pts = _ray_points(rng, 20000, flat)
    spikes = rng.choice(len(pts), 400, replace=False)
    pts[spikes, 2] += rng.uniform(0.3, 1.0, spikes.size) * rng.choice([-1.0, 1.0], spikes.size)
    info = m.fuse(pts, SENSOR)
    assert info["gated"] >= 400 - info["dropped"]
    assert info["gated"] < 400 + 0.03 * 20000   # the good points are (nearly all) kept
    assert np.nanmax(np.abs(m.height[sl] - before)) < 0.003   # the spikes moved nothing
    assert np.abs(m.height[sl] - h).max() < 0.01
    assert np.nanmax(m.max_height[sl]) < h + 0.05     # spikes stay out of the max layer
    # the ground really rises by 0.3 m: after a few scans the map follows
    raised = lambda x, y: np.full_like(x, h + 0.3)  # noqa: E731
    for _ in range(m.reinit_after):
        m.fuse(_ray_points(rng, 20000, raised), SENSOR)
    assert np.nanmedian(np.abs(m.height[sl] - (h + 0.3))) < 0.01
    assert np.nanmax(m.max_height[sl]) < h + 0.3 + 0.05       # the max layer starts afresh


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
    from tca.rover.laser import LaserScanner, sensor_pose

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
    assert img.size[0] >= m.shape[1] * 2 and img.size[1] >= m.shape[0] * 2  # the map plus axes and colour bar
    px = np.asarray(img.convert("RGB"))
    assert (px == 128).all(axis=-1).any()               # unknown cells are grey
    assert ((px[..., 0] > 200) & (px[..., 1] < 60)).any()  # a red footfall marker


# ---------------------------------------------------------------------- calibration
def _errors(m: ElevationMap, terrain: Terrain) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Error (map - truth), sigma and (x, y) of the known cells."""
    j, i = np.nonzero(np.isfinite(m.height))
    cx, cy = m.center_of(j, i)
    err = m.height[j, i].astype(np.float64) - np.asarray(terrain.height_at(cx, cy))
    sd = np.sqrt(m.variance[j, i].astype(np.float64))
    return err, sd, np.stack([cx, cy], axis=1)


def test_noise_is_projected_along_the_ray() -> None:
    """Height variance = (sigma_r |u_z|)^2 on flat ground; a step riser seen head-on adds
    the horizontal error through the slope."""
    m = ElevationMap(EXTENT)
    sensor = np.array([0.0, 0.0, 1.0])
    x = np.array([1.0, 3.0])
    pts = np.stack([x, np.zeros(2), np.zeros(2)], axis=1)
    var = m.point_variance(pts, sensor)
    r = np.hypot(x, 1.0)
    sigma_r = 0.005 + 0.0008 * r * r
    expect = (sigma_r / r) ** 2 + m.cell_sigma ** 2          # |u_z| = 1 / r here
    assert var == pytest.approx(expect, rel=0.05)
    assert var[1] < 0.2 * sigma_r[1] ** 2                     # a shallow beam: far below sigma_r^2
    # a known 0.2 m step at x = 2: the cell at its foot, seen from the sensor, is uncertain
    xs, _ = m.cell_centers()
    m.height[:, :] = np.where(xs[None, :] >= 2.0, 0.2, 0.0)
    m.variance[:, :] = 1e-6
    foot = m.point_variance(np.array([[1.95, 0.0, 0.0], [1.0, 0.0, 0.0]]), sensor)
    assert foot[0] > 20 * foot[1]


def test_point_variance_matches_the_laser_on_flat_ground() -> None:
    """The laser's height scatter on level ground, point by point, is what the map assumes."""
    pytest.importorskip("open3d")
    from tca.rover.laser import LaserScanner, sensor_pose

    t = make_terrain("flat", seed=0, length=12.0, width=6.0)
    sc = LaserScanner(t, seed=2)
    m = ElevationMap(t.extent, resolution=t.resolution, cell_sigma=0.0)
    s = sc.scan(sensor_pose(1.0, 0.0, 0.6))
    var = m.point_variance(s.points, s.origin)
    ok = np.isfinite(var)
    zn = s.points[ok, 2] / np.sqrt(var[ok])               # truth is z = 0
    r = np.linalg.norm(s.points[ok] - s.origin, axis=1)
    for band in (r < 2.0, (r >= 2.0) & (r < 3.0), r >= 3.0):
        assert band.sum() > 5000
        assert np.std(zn[band]) == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_calibrated_on_noisy_steps(seed: int) -> None:
    """On noisy scans of a terrain with steps, >= 90 % of known cells are within 2 sigma."""
    pytest.importorskip("open3d")
    from tca.rover.laser import LaserScanner, sensor_pose

    t = make_terrain("steps", seed=seed, length=12.0, width=6.0)
    sc = LaserScanner(t, seed=seed + 1)
    m = ElevationMap(t.extent, resolution=t.resolution)
    for bx in (1.0, 1.6, 2.2, 2.8):
        s = sc.scan(sensor_pose(bx, 0.0, float(t.height_at(bx, 0.0)) + 0.6))
        m.fuse(s.points, s.origin)
    err, sd, _ = _errors(m, t)
    assert err.size > 3000
    assert np.mean(np.abs(err) <= 2.0 * sd) >= 0.9
    assert np.percentile(np.abs(err) / sd, 99) < 4.0          # no tail of confident blunders
    assert np.sqrt(np.mean(err * err)) < 0.02


@pytest.mark.parametrize("kind", ["flat", "steps"])
def test_sigma_keeps_up_with_the_error_on_repeated_scans(kind: str) -> None:
    """16 scans from ONE pose: the same sampling and the same smearing each time, so sigma
    must not shrink below the error (near the sensor, and anywhere)."""
    pytest.importorskip("open3d")
    from tca.rover.laser import LaserScanner, sensor_pose

    t = make_terrain(kind, seed=0, length=12.0, width=6.0)
    sc = LaserScanner(t, seed=5)
    m = ElevationMap(t.extent, resolution=t.resolution)
    pose = sensor_pose(1.0, 0.0, float(t.height_at(1.0, 0.0)) + 0.6)
    first_sigma = None
    for k in range(16):
        s = sc.scan(pose)
        m.fuse(s.points, s.origin)
        if k not in (0, 3, 15):
            continue
        err, sd, xy = _errors(m, t)
        near = np.hypot(xy[:, 0] - s.origin[0], xy[:, 1] - s.origin[1]) < 1.5
        assert near.sum() > 300
        assert np.mean(np.abs(err) <= 2.0 * sd) >= 0.95
        assert np.percentile(np.abs(err) / sd, 99) < 3.0
        rms_err_near = np.sqrt(np.mean(err[near] ** 2))
        rms_sd_near = np.sqrt(np.mean(sd[near] ** 2))
        assert rms_sd_near >= 0.7 * rms_err_near
        first_sigma = rms_sd_near if first_sigma is None else first_sigma
    if kind == "steps":
        # the error near the first step edge does not average away: neither does sigma
        assert rms_sd_near > 0.5 * first_sigma


def _box(x0: float, x1: float, y0: float, y1: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed box (no bottom) from the ground to height ``h``: vertices, triangles."""
    v = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0],
                  [x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]], dtype=np.float32)
    f = np.array([[4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                  [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.uint32)
    return v, f


def test_rock_placed_later_is_learned_and_so_is_its_removal() -> None:
    """A rock that appears is gated at first (the map does not jump on one scan), reported
    in doubt, and learned after ``reinit_after`` consistent scans; so is its removal."""
    pytest.importorskip("open3d")
    from tca.rover.laser import LaserScanner, sensor_pose

    t = make_terrain("flat", seed=0, length=12.0, width=6.0)
    sc = LaserScanner(t, seed=3)
    m = ElevationMap(t.extent, resolution=t.resolution)
    pose = sensor_pose(1.0, 0.0, 0.6)
    for _ in range(3):
        s = sc.scan(pose)
        m.fuse(s.points, s.origin)
    j0, i0 = m.cell_of(2.9, -0.1)
    j1, i1 = m.cell_of(3.1, 0.1)
    top = np.s_[j0:j1 + 1, i0:i1 + 1]                      # inside the rock's 0.4 m top
    assert np.abs(m.height[top]).max() < 0.005
    rock = 0.15
    sc.add_obstacle_mesh(*_box(2.8, 3.2, -0.2, 0.2, rock))
    for k in range(m.reinit_after):
        s = sc.scan(pose)
        info = m.fuse(s.points, s.origin)
        if k == 0:
            assert info["gated"] > 0
            assert np.abs(m.height[top]).max() < 0.005        # one scan does not move it ...
            assert np.all(np.sqrt(m.variance[top]) > rock / 2)  # ... but sigma admits the doubt
    assert np.abs(m.height[top] - rock).max() < 0.01
    assert np.all(np.sqrt(m.variance[top]) < 0.01)
    assert np.abs(m.max_height[top] - rock).max() < 0.03
    # the rock goes away (a scanner of the bare terrain)
    sc2 = LaserScanner(t, seed=4)
    for _ in range(m.reinit_after):
        s = sc2.scan(pose)
        m.fuse(s.points, s.origin)
    assert np.abs(m.height[top]).max() < 0.01
    assert np.nanmax(m.max_height[top]) < 0.03               # the max layer starts afresh
