"""Walker kinematics, stability, short walks on every terrain, guarded moves, the rig."""

from __future__ import annotations

import numpy as np
import pytest

from tca.rover.footfall import Footfall
from tca.rover.gait import Gait
from tca.rover.kinematics import WALKER_LEGS, BodyPose, joint_limits_ok, leg_fk, leg_ik
from tca.rover.run import walk
from tca.rover.stability import plan_body_move, stability_margin
from tca.rover.terrain import KINDS, make_terrain


# ----------------------------------------------------------------------------- kinematics
def test_orthogonal_leg_ik_fk_round_trip() -> None:
    rng = np.random.default_rng(0)
    for leg in WALKER_LEGS:
        q = np.column_stack([
            rng.uniform(-leg.shoulder_limit, leg.shoulder_limit, 50),
            rng.uniform(leg.radial_min, leg.radial_max, 50),
            rng.uniform(leg.vertical_min, leg.vertical_max, 50),
        ])
        sole = leg_fk(leg, q)
        assert np.allclose(leg_ik(leg, sole), q, atol=1e-9)
        assert np.all(joint_limits_ok(leg, q))
        # Horizontal and vertical motion are decoupled.
        q2 = q.copy()
        q2[:, 2] += 0.1
        assert np.allclose(leg_fk(leg, q2)[:, :2], sole[:, :2])
    pose = BodyPose(1.0, 2.0, 0.6, 0.05, -0.03, 0.4)
    p = np.array([[0.3, -0.2, 0.1]])
    assert np.allclose(pose.to_body(pose.to_world(p)), p)


# ----------------------------------------------------------------------------- stability
def test_stability_margin_of_known_triangle() -> None:
    tri = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    r = (3.0 + 3.0 - 3.0 * np.sqrt(2.0)) / 2.0  # inradius of the right isosceles triangle
    assert stability_margin(tri, [r, r]) == pytest.approx(r)
    assert stability_margin(tri, [1.0, 1.0]) == pytest.approx(1.0 / np.sqrt(2.0))  # hypotenuse
    assert stability_margin(tri, [0.5, 1.0]) == pytest.approx(0.5)
    # Incentre of the 3-4-5 triangle: inradius 1.
    tri345 = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    assert stability_margin(tri345, [1.0, 1.0]) == pytest.approx(1.0)
    # Outside: minus the distance to the polygon.
    assert stability_margin(tri, [-0.5, 1.0]) == pytest.approx(-0.5)
    assert stability_margin(tri, [0.0, 0.0]) == pytest.approx(0.0)
    assert stability_margin(tri[:2], [0.0, 0.0]) == float("-inf")


def test_body_move_lp_keeps_margin_and_reach() -> None:
    body = np.array([1.0, 0.0])
    feet = {k: body + leg_fk(leg, np.array([0.0, leg.radial_neutral, 0.6]))[:2]
            for k, leg in enumerate(WALKER_LEGS)}
    polygons = [(list(feet), 0.12)] + [([j for j in feet if j != k], 0.08) for k in feet]
    mv = plan_body_move(body, 0.0, body, feet, WALKER_LEGS, polygons, max_step=0.5)
    assert mv is not None and mv.dx > 0.1
    assert mv.margin >= 0.08 - 1e-6
    moved = BodyPose(body[0] + mv.dx, body[1] + mv.dy, 0.6)
    for k, leg in enumerate(WALKER_LEGS):
        sole = np.array([feet[k][0], feet[k][1], 0.0])
        assert joint_limits_ok(leg, leg_ik(leg, moved.to_body(sole)))
        sub = np.array([feet[j] for j in feet if j != k])
        assert stability_margin(sub, body + mv.delta) >= 0.08 - 1e-6
    # Impossible margin: no move.
    assert plan_body_move(body, 0.0, body, feet, WALKER_LEGS, [(list(feet), 5.0)]) is None


def test_physics_is_real_unsupported_body_tips_over() -> None:
    """Retracting the left legs while extending the right ones: physics tips the body over
    (nothing but the feet holds it)."""
    from tca.rover.walker import Walker

    terrain = make_terrain("flat", seed=0, length=6.0)
    with Walker(terrain, x_range=(0.0, 4.0)) as w:
        assert not w.fallen()
        assert all(c is not None for c in w.contacts())
        q = w.joint_positions()
        for k in (0, 1, 2):
            q[k, 2] = WALKER_LEGS[k].vertical_min
        for k in (3, 4, 5):
            q[k, 2] += 0.45
        w.command(q)
        w.step(480)
        assert w.fallen()
        assert w.body_pose().tilt_deg() > 20.0


# ----------------------------------------------------------------------------- walking
#: (kind, make_terrain kwargs, start x): starts are chosen so 1.5 m reaches the feature.
WALKS = {
    "flat": ({}, 1.0),
    "rocky": ({}, 1.0),
    "slope": ({}, 2.2),
    "ditch": ({"ditch_x": 3.0}, 1.8),
    "steps": ({}, 2.2),
}


@pytest.mark.parametrize("kind", KINDS)
def test_short_walk_without_fall(kind: str) -> None:
    kwargs, start_x = WALKS[kind]
    terrain = make_terrain(kind, seed=0, length=8.0, **kwargs)
    res = walk(terrain, 1.5, seed=0, start=(start_x, 0.0))
    m = res.metrics
    assert m["falls"] == 0, m
    assert m["collisions"] == 0, m
    assert m["ended"] == "distance reached", m
    assert m["distance_m"] >= 1.5
    assert m["max_tilt_deg"] < 15.0  # the body pitches with slopes, by design
    assert abs(m["final_pose"][1]) < 0.3
    g = res.gait
    assert len(g.footfalls) >= 6
    # Every footfall landed on ground the truth agrees with.
    for f in g.footfalls:
        assert abs(f.z - float(terrain.height_at(f.x, f.y))) < 0.06
    if kind in ("slope", "steps"):
        assert m["final_pose"][2] > 0.62 + 0.1  # it climbed
    if kind == "ditch":
        dx, dw = kwargs["ditch_x"], 0.4
        assert not any(abs(f.x - dx) < dw / 2 - 0.08 and f.z > -0.1 for f in g.footfalls)
        assert any(f.x > dx + dw / 2 for f in g.footfalls)


def test_walk_is_deterministic_for_a_seed() -> None:
    terrain = make_terrain("rocky", seed=2, length=8.0)
    a = walk(terrain, 0.4, seed=2)
    b = walk(terrain, 0.4, seed=2)
    assert a.metrics["final_pose"] == b.metrics["final_pose"]
    assert [(f.leg, f.x, f.y) for f in a.gait.footfalls] == [(f.leg, f.x, f.y) for f in b.gait.footfalls]


def test_guarded_move_stop_then_new_footfall() -> None:
    """An obstacle (not in the map) is put where a swinging front leg is heading: the
    guarded move stops the leg, and a new footfall is chosen and reached."""
    terrain = make_terrain("flat", seed=0, length=8.0)
    placed: dict[str, object] = {}

    def hook(gait: Gait, k: int, target: Footfall) -> None:
        if "box" not in placed and k in (0, 3) and "put_back" not in target.reasons:
            placed["box"] = gait.walker.add_box((target.x, target.y, 0.1), (0.08, 0.08, 0.1))
            placed["target"] = target
            placed["leg"] = k

    res = walk(terrain, 1.0, seed=0, on_gait=lambda g: setattr(g, "before_swing", hook))
    m = res.metrics
    assert "box" in placed
    assert m["guarded_stops"] >= 1, m
    assert m["falls"] == 0 and m["ended"] == "distance reached", m
    target = placed["target"]
    assert isinstance(target, Footfall)
    leg = placed["leg"]
    after = [f for f in res.gait.footfalls if f.leg == leg]
    assert after, "the leg found a new footfall"
    # The first foothold that leg reached after the stop is clear of the box.
    first = after[0] if after[0] is not target else after[1]
    assert max(abs(first.x - target.x), abs(first.y - target.y)) > 0.08 + 0.04
    assert res.gait.hazards


def test_single_leg_rig_advances_carriage() -> None:
    from tca.rover.single_leg import run_rig

    m, emap, footfalls, path = run_rig("rocky", seed=0, distance=1.0)
    assert m["distance_m"] >= 1.0, m
    assert m["steps"] >= 2
    assert len(footfalls) >= 2
    xs = [p[0] for p in path]
    assert all(b >= a - 0.02 for a, b in zip(xs, xs[1:])), "the carriage only rolls forward"
    assert np.isfinite(m["map_rmse_m"])


def test_run_writes_metrics_map_and_report(tmp_path) -> None:
    import json

    from tca.rover.run import run

    m = run("flat", seed=0, distance=0.3, out=tmp_path, progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("distance_m", "steps", "falls", "collisions", "map_rmse_m", "ms_per_scan", "ms_per_map",
                "ms_per_plan", "wall_s", "wall_s_per_m", "terrain", "seed"):
        assert key in saved
    assert saved == m
    assert m["falls"] == 0 and m["distance_m"] >= 0.3
    assert (tmp_path / "map.png").stat().st_size > 1000
    assert "map.png" in (tmp_path / "report.md").read_text()
