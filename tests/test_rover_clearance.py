"""The swing clearance QP keeps the foot above the terrain profile by the clearance."""

from __future__ import annotations

import numpy as np

from tca.rover.clearance import path_stations, plan_swing


def _box_terrain(s: np.ndarray) -> np.ndarray:
    """Ground height along the path: a 0.2 m box between s = 0.25 and 0.35 m."""
    return np.where((s >= 0.25) & (s <= 0.35), 0.2, 0.0)


def _profile(samples: int, length: float) -> np.ndarray:
    """Highest ground within half a station spacing of each station (what the gait feeds)."""
    s = np.linspace(0.0, length, samples)
    half = 0.5 * length / (samples - 1)
    fine = np.linspace(0.0, length, 20001)
    h = _box_terrain(fine)
    return np.array([h[(fine >= sk - half) & (fine <= sk + half)].max() for sk in s])


def test_clearance_over_box_obstacle() -> None:
    samples, length, clearance = 20, 0.6, 0.05
    prof = _profile(samples, length)
    start = np.array([0.0, 0.0, 0.03])
    end = np.array([length, 0.0, 0.03])
    plan = plan_swing(start, end, prof, clearance=clearance, samples=samples)
    z = plan.xyz[:, 2]
    assert plan.xyz.shape == (samples, 3)
    assert z[0] == start[2] and z[-1] == end[2]
    assert np.all(z[1:-1] >= prof[1:-1] + clearance - 1e-9)
    assert plan.min_clearance >= clearance - 1e-9
    # The chords between interior stations clear the true box everywhere.
    s = np.linspace(0.0, length, samples)
    fine = np.linspace(s[1], s[-2], 5001)
    foot = np.interp(fine, s, z)
    assert np.min(foot - _box_terrain(fine)) >= clearance - 1e-9
    # Not absurdly high: the apex is within a few clearances of the box top.
    assert plan.apex <= 0.2 + 3 * clearance
    # Horizontal path is the straight segment.
    assert np.allclose(plan.xyz[:, :2], path_stations(start, end, samples))


def test_speed_limit_is_relaxed_when_infeasible() -> None:
    prof = np.zeros(12)
    prof[3:6] = 0.25
    plan = plan_swing([0, 0, 0.0], [0.5, 0, 0.0], prof, clearance=0.05, samples=12, max_dz=0.01)
    assert plan.max_dz > 0.01
    assert plan.min_clearance >= 0.05 - 1e-9
    # The limit that was finally used holds (up to the final projection onto the bounds).
    assert np.max(np.abs(np.diff(plan.xyz[:, 2]))) <= plan.max_dz + 1e-3


def test_flat_swing_stays_low_and_smooth() -> None:
    plan = plan_swing([0, 0, 0.0], [0.4, 0.1, 0.1], np.zeros(15), clearance=0.04, samples=15)
    z = plan.xyz[:, 2]
    assert np.all(z[1:-1] >= 0.04 - 1e-9)
    assert plan.apex <= 0.16
    assert np.max(np.abs(np.diff(z, 2))) < 0.05
