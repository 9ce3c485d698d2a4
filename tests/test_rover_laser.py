"""Tests for rover.laser: geometry of hits, misses, the range-noise model, poses."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("open3d")

from tca.rover.laser import LaserScanner, Scan, ScannerConfig, ray_directions, sensor_pose  # noqa: E402
from tca.rover.terrain import Terrain, make_terrain  # noqa: E402


def _plane(h: float, length: float = 20.0, width: float = 12.0) -> Terrain:
    """A level plane at height ``h`` (exact, no noise)."""
    nx, ny = int(length / 0.1) + 1, int(width / 0.1) + 1
    return Terrain(kind="flat", seed=0, heights=np.full((ny, nx), h), resolution=0.1,
                   origin=(0.0, -width / 2))


def _true_ranges(scanner: LaserScanner, pose: np.ndarray, h: float) -> np.ndarray:
    """Analytic range to the plane z = h for every ray of ``scanner`` (rows, cols)."""
    d = ray_directions(scanner.config) @ pose[:3, :3].T
    with np.errstate(divide="ignore"):
        t = (h - pose[2, 3]) / d[:, 2]
    t[(d[:, 2] >= 0) | (t > scanner.config.max_range)] = np.inf
    return t.reshape(scanner.config.rows, scanner.config.cols)


def test_sensor_pose_geometry() -> None:
    p = sensor_pose(2.0, 1.0, 0.6, yaw=np.pi / 2, mount=(0.6, 0.0, 0.4), tilt_deg=35.0)
    assert p.shape == (4, 4)
    assert np.allclose(p[:3, 3], [2.0, 1.6, 1.0])
    boresight = p[:3, 0]
    assert np.allclose(boresight, [0.0, np.cos(np.radians(35)), -np.sin(np.radians(35))], atol=1e-12)
    assert np.allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3))
    assert np.linalg.det(p[:3, :3]) == pytest.approx(1.0)


def test_flat_ground_points_at_known_height() -> None:
    h = 0.25
    sc = LaserScanner(_plane(h), seed=1)
    pose = sensor_pose(2.0, 0.0, 0.6 + h)
    scan = sc.scan(pose)
    assert isinstance(scan, Scan)
    assert scan.ranges.shape == (256, 256) and scan.ranges.dtype == np.float32
    assert scan.points.shape == (256 * 256, 3) and scan.points.dtype == np.float64
    assert np.allclose(scan.origin, pose[:3, 3])
    r = np.linalg.norm(scan.points - scan.origin, axis=1)
    sigma = sc.config.sigma(r)
    dz = scan.points[:, 2] - h
    assert np.all(np.abs(dz) < 5.0 * sigma)
    assert abs(dz.mean()) < 1e-3
    # the points lie on the rays of the range image
    assert np.allclose(r, scan.ranges.ravel()[scan.pixels], atol=1e-5)


def test_misses_are_inf_and_removed() -> None:
    sc = LaserScanner(_plane(0.0), ScannerConfig(rows=64, cols=64), seed=0)
    pose = sensor_pose(2.0, 0.0, 0.6, tilt_deg=10.0)   # top rows look above the horizon
    scan = sc.scan(pose)
    miss = ~np.isfinite(scan.ranges)
    assert miss.any() and (~miss).any()
    assert np.all(np.isinf(scan.ranges[miss]))
    assert miss[0].all()                 # top row (12.5 deg above horizontal) misses
    assert not miss[-1].any()            # bottom row hits
    assert scan.points.shape[0] == int((~miss).sum())
    r_max = sc.config.max_range
    assert np.all(np.linalg.norm(scan.points - scan.origin, axis=1) <= r_max + 5 * sc.config.sigma(r_max))


def test_range_noise_grows_with_range() -> None:
    cfg = ScannerConfig(rows=128, cols=128, tilt_deg=20.0)
    sc = LaserScanner(_plane(0.0, length=30.0, width=20.0), cfg, seed=3)
    pose = sc.pose_on_body(2.0, 0.0, 0.6)          # uses cfg.tilt_deg
    assert np.allclose(pose, sensor_pose(2.0, 0.0, 0.6, tilt_deg=20.0))
    truth = _true_ranges(sc, pose, 0.0)
    res = []
    for _ in range(4):
        scan = sc.scan(pose)
        ok = np.isfinite(truth)
        res.append(scan.ranges[ok] - truth[ok])
    r = np.tile(truth[np.isfinite(truth)], 4)
    e = np.concatenate(res)
    near, far = r < 3.0, r > 7.0
    assert near.sum() > 1000 and far.sum() > 1000
    s_near, s_far = e[near].std(), e[far].std()
    assert s_far > 2.5 * s_near
    # matches the model sigma = s0 + k r^2 within 15 %
    for m in (near, far):
        assert e[m].std() == pytest.approx(np.sqrt(np.mean(cfg.sigma(r[m]) ** 2)), rel=0.15)


def test_deterministic_for_seed() -> None:
    t = make_terrain("rocky", seed=0, length=8.0, width=4.0)
    pose = sensor_pose(1.0, 0.0, 0.6)
    a = LaserScanner(t, ScannerConfig(rows=32, cols=32), seed=7).scan(pose)
    b = LaserScanner(t, ScannerConfig(rows=32, cols=32), seed=7).scan(pose)
    assert np.array_equal(a.points, b.points)
    assert np.array_equal(a.ranges, b.ranges)


def test_add_obstacle_mesh_blocks_rays() -> None:
    sc = LaserScanner(_plane(0.0), ScannerConfig(rows=32, cols=32), seed=0)
    pose = sensor_pose(2.0, 0.0, 0.6)
    before = sc.scan(pose).ranges
    # a vertical wall across the view, 1.5 m ahead of the sensor
    x = 2.6 + 1.5
    v = np.array([[x, -5, -1], [x, 5, -1], [x, 5, 3], [x, -5, 3]], dtype=np.float32)
    tri = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    sc.add_obstacle_mesh(v, tri)
    after = sc.scan(pose).ranges
    assert np.nanmax(np.where(np.isfinite(after), after, np.nan)) < 1.5 / np.cos(np.radians(60)) + 0.1
    assert after.mean() < before.mean()
