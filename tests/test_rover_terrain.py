"""Tests for rover.terrain: determinism, feature geometry, mesh/height_at agreement."""

from __future__ import annotations

import numpy as np
import pytest

from tca.rover.terrain import KINDS, Terrain, make_terrain


def _profile(t: Terrain, x: np.ndarray, half_width: float = 1.0) -> np.ndarray:
    """Median height across the path (|y| < half_width) at each x (noise-robust)."""
    ys = np.arange(-half_width, half_width + 1e-9, t.resolution)
    gx, gy = np.meshgrid(x, ys)
    return np.median(np.asarray(t.height_at(gx, gy)), axis=0)


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_per_seed(kind: str) -> None:
    a = make_terrain(kind, seed=3, length=12.0, width=4.0)
    b = make_terrain(kind, seed=3, length=12.0, width=4.0)
    assert np.array_equal(a.heights, b.heights)
    assert a.heights.dtype == np.float64
    if kind != "flat":
        c = make_terrain(kind, seed=4, length=12.0, width=4.0)
        assert not np.array_equal(a.heights, c.heights)


def test_grid_layout_and_extent() -> None:
    t = make_terrain("flat", length=30.0, width=8.0, resolution=0.05)
    assert t.heights.shape == (161, 601)
    assert t.extent == pytest.approx((0.0, 30.0, -4.0, 4.0))
    assert t.origin == (0.0, -4.0)
    assert np.all(t.heights == 0.0)
    assert t.height_at(12.3, 1.1) == 0.0
    with pytest.raises(ValueError):
        make_terrain("lunar")


def test_height_at_matches_grid_points_and_is_vectorised() -> None:
    t = make_terrain("rocky", seed=1, length=10.0, width=4.0)
    j, i = 17, 93
    x = t.origin[0] + i * t.resolution
    y = t.origin[1] + j * t.resolution
    assert t.height_at(x, y) == pytest.approx(t.heights[j, i], abs=1e-12)
    xs = np.array([1.0, 2.5, 7.25])
    zs = t.height_at(xs, 0.3)
    assert zs.shape == (3,)
    assert isinstance(t.height_at(1.0, 0.3), float)


def test_ditch_geometry() -> None:
    t = make_terrain("ditch", seed=0)
    assert t.meta["ditch_x"] == 5.0
    x = np.array([3.0, 4.5, 5.0, 5.1, 5.5, 7.0])
    prof = _profile(t, x)
    assert prof[2] == pytest.approx(-0.3, abs=0.02)
    assert prof[3] == pytest.approx(-0.3, abs=0.02)
    for k in (0, 1, 4, 5):
        assert abs(prof[k]) < 0.02
    # width: the bottom spans ~0.4 m along x
    xs = np.arange(4.0, 6.0, t.resolution / 4)
    deep = _profile(t, xs) < -0.25
    assert deep.sum() * t.resolution / 4 == pytest.approx(0.4, abs=0.06)


def test_steps_geometry() -> None:
    t = make_terrain("steps", seed=2)
    edges = np.asarray(t.meta["step_edges"])
    assert np.allclose(np.diff(edges), 1.0)
    centres = np.concatenate([[edges[0] - 0.5], edges + 0.5])   # tread centres
    levels = _profile(t, centres)
    rises = np.diff(levels)
    assert len(rises) == len(edges)
    assert np.all(rises > 0.1 - 0.01) and np.all(rises < 0.2 + 0.01)
    assert levels[0] == pytest.approx(0.0, abs=0.01)


@pytest.mark.parametrize("deg", [15.0, 30.0])
def test_slope_angle(deg: float) -> None:
    t = make_terrain("slope", seed=0, slope_deg=deg)
    x = np.arange(t.meta["ramp_start"] + 0.5, t.meta["ramp_end"] - 0.5, 0.1)
    fit = np.polyfit(x, _profile(t, x), 1)
    assert np.degrees(np.arctan(fit[0])) == pytest.approx(deg, abs=0.3)
    med = np.median(t.slope_at(x, 0.0 * x))
    assert np.degrees(med) == pytest.approx(deg, abs=2.0)
    # plateau after the ramp, flat start before it
    assert _profile(t, np.array([2.0]))[0] == pytest.approx(0.0, abs=0.01)
    assert _profile(t, np.array([t.meta["ramp_end"] + 2.0]))[0] == pytest.approx(
        t.meta["plateau_height"], abs=0.01)
    with pytest.raises(ValueError):
        make_terrain("slope", slope_deg=35.0)


def test_rocky_heights_and_clear_start() -> None:
    t = make_terrain("rocky", seed=0)
    assert 0.2 < t.heights.max() < 0.4
    x = t.origin[0] + np.arange(t.heights.shape[1]) * t.resolution
    start = t.heights[:, x < 1.5]
    assert np.abs(start).max() < 0.05
    rocks = t.meta["rocks"]
    assert len(rocks) > 50
    assert all(0.05 <= r["height"] <= 0.35 for r in rocks)
    # a careful walker finds footholds: most of the ground is low
    assert (t.heights > 0.05).mean() < 0.2


def test_mesh_layout() -> None:
    t = make_terrain("steps", seed=0, length=6.0, width=2.0)
    v, tri = t.mesh()
    ny, nx = t.heights.shape
    assert v.dtype == np.float32 and v.shape == (ny * nx, 3)
    assert tri.dtype == np.uint32 and tri.shape == (2 * (ny - 1) * (nx - 1), 3)
    assert int(tri.max()) == ny * nx - 1
    # normals point up (counter-clockwise seen from above)
    a, b, c = (v[tri[:, k]].astype(np.float64) for k in range(3))
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)
    assert t.mesh()[0] is v   # cached


def test_height_at_agrees_with_mesh_raycast() -> None:
    o3d = pytest.importorskip("open3d")
    t = make_terrain("rocky", seed=5, length=8.0, width=4.0)
    v, tri = t.mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(tri))
    rng = np.random.default_rng(0)
    n = 20000
    x = rng.uniform(0.01, 7.99, n)
    y = rng.uniform(-1.99, 1.99, n)
    rays = np.zeros((n, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = x, y, 5.0, -1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    z_mesh = 5.0 - hit.astype(np.float64)
    z = t.height_at(rays[:, 0].astype(np.float64), rays[:, 1].astype(np.float64))
    assert np.all(np.isfinite(hit))
    assert np.max(np.abs(z_mesh - z)) < 2e-5
