"""The overhead camera, vision on its image, and the sonars."""
from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from tca.hero.camera import OverheadCamera
from tca.hero.robot import Robot
from tca.hero.scenario import PAPER_CUPS, apply, paper_events
from tca.hero.sonar import SonarRing, matches_cup_model, measure_object
from tca.hero.vision import SeenMap, classify_pixels, find_blobs, find_cups, find_robot, occupancy_grid
from tca.hero.world import PLACES, World


@pytest.fixture
def paper_world() -> Iterator[World]:
    """The paper's start: two cups, the robot at its start."""
    w = World(seed=0)
    for e in paper_events():
        if e.after is None:
            apply(w, e)
    w.step(0.2)
    yield w
    w.close()


def test_camera_plan_view_mapping(paper_world: World) -> None:
    cam = OverheadCamera(paper_world)
    img = cam.capture()
    assert img.rgb.shape == (260, 340, 3) and img.rgb.dtype == np.uint8
    for x, y, z in [(0.5, 0.5, 0.0), (7.9, 5.9, 0.0), (4.0, 3.0, 0.5), (7.0, 1.0, 1.0)]:
        u, v = img.world_to_pixel(x, y, z)
        assert img.pixel_to_world(u, v, z) == pytest.approx((x, y), abs=1e-9)
    # A cup is red at the pixel where it stands.
    u, v = img.world_to_pixel(*PAPER_CUPS[0], z=0.12)
    assert classify_pixels(img)["red"][int(round(v)), int(round(u))]


def test_vision_finds_the_paper_cups_and_an_obstacle(paper_world: World) -> None:
    Robot(paper_world, *PLACES["start"], 0.0)
    paper_world.add_obstacle(4.0, 3.0, 0.4)
    img = OverheadCamera(paper_world).capture()
    blobs = find_blobs(img)
    cups = [b for b in blobs if b.kind == "cup"]
    assert len(cups) == 2
    for cx, cy in PAPER_CUPS:
        d = min(math.hypot(b.x - cx, b.y - cy) for b in cups)
        assert d < 0.1
        assert d < 0.03  # in fact about a pixel
    obstacles = [b for b in blobs if b.kind == "obstacle"]
    assert len(obstacles) == 1
    assert math.hypot(obstacles[0].x - 4.0, obstacles[0].y - 3.0) < 0.05
    assert obstacles[0].size == pytest.approx(0.45, abs=0.1)
    # Walls and what stands against them are structure, not obstacles.
    assert any(b.kind == "structure" for b in blobs)
    # The robot is seen, and not reported as an obstacle.
    seen = find_robot(img)
    assert seen is not None and math.hypot(seen.x - 1.0, seen.y - 2.5) < 0.05
    assert seen.theta is not None and abs(seen.theta) < 0.15
    assert all(math.hypot(b.x - 1.0, b.y - 2.5) > 0.3 for b in blobs)


def test_vision_ignores_zones_and_held_cup(paper_world: World) -> None:
    robot = Robot(paper_world, PAPER_CUPS[0][0] - 0.45, PAPER_CUPS[0][1], 0.0)
    cup = min((o for o in paper_world.objects() if o.kind == "cup"),
              key=lambda o: math.hypot(o.x - PAPER_CUPS[0][0], o.y - PAPER_CUPS[0][1]))
    robot.grasp(cup.id)
    robot.drive_to(2.0, 3.0)
    img = OverheadCamera(paper_world).capture()
    cups = find_cups(img)
    assert len(cups) == 1  # the carried cup is part of the robot's blob
    assert math.hypot(cups[0].x - PAPER_CUPS[1][0], cups[0].y - PAPER_CUPS[1][1]) < 0.05
    assert find_cups(img, ignore=[(*PAPER_CUPS[1], 0.3)]) == []


def test_occupancy_grid_walls_door_and_inflation(paper_world: World) -> None:
    cam = OverheadCamera(paper_world)
    grid = occupancy_grid(cam.capture())
    assert grid.resolution == 0.05
    assert not grid.is_free(-0.07, 3.0, "occupied")        # west wall
    assert grid.is_free(4.0, 3.0, "inflated")               # open floor
    assert grid.is_free(8.07, 3.0, "occupied")              # open doorway
    assert not grid.is_free(0.1, 3.0, "inflated")           # too near the wall for the robot
    assert not grid.is_free(*PAPER_CUPS[0], "occupied")     # cups are obstacles too ...
    no_cups = occupancy_grid(cam.capture(), include_cups=False)
    assert no_cups.is_free(*PAPER_CUPS[0], "occupied")       # ... unless left out
    paper_world.set_door(False)
    closed = occupancy_grid(cam.capture())
    assert not closed.is_free(8.07, 3.0, "occupied")


def test_sonar_ring_ranges_and_determinism(paper_world: World) -> None:
    robot = Robot(paper_world, 2.0, 3.0, 0.0)
    ring = SonarRing(n=16, seed=5)
    r1 = ring.sweep(robot)
    assert r1.shape == (16,) and ring.rays_per_beam == 15
    # West wall (face at x=0) is 2 m behind, the north wall 3 m to the left.
    assert r1[ring.beam_index(math.pi)] == pytest.approx(2.0, abs=0.1)
    assert r1[ring.beam_index(math.pi / 2)] == pytest.approx(3.0, abs=0.12)
    # Same seed, same readings; the floor gives no echo at short range.
    assert np.array_equal(r1, SonarRing(n=16, seed=5).sweep(robot))
    assert (r1 > 0.9).all()
    # An obstacle ahead shows up in the front beam.
    paper_world.add_obstacle(3.0, 3.0, 0.4)
    r2 = ring.sweep(robot)
    assert r2[0] == pytest.approx(0.8, abs=0.05)
    assert not ring.clear_ahead(r2, 1.0) and ring.clear_ahead(r1, 1.0)
    pts = ring.points(robot, r2)
    assert len(pts) >= 10


@pytest.mark.parametrize("heading", [0.0, 2.0, -2.5])
def test_sonar_measures_cup_and_rejects_low_wide_box(paper_world: World, heading: float) -> None:
    cx, cy = PAPER_CUPS[0]
    robot = Robot(paper_world, cx - 0.5 * math.cos(heading), cy - 0.5 * math.sin(heading), heading)
    rng = np.random.default_rng(1)
    # Vision's estimate of the cup, a few centimetres off.
    h, w = measure_object(robot, (cx + 0.03, cy - 0.02), rng=rng)
    assert h == pytest.approx(0.12, abs=0.015)
    assert w == pytest.approx(0.16, abs=0.025)
    assert matches_cup_model(h, w)
    box = paper_world.add_distractor(5.0, 1.5)
    bx, by = paper_world.info(box).x, paper_world.info(box).y
    robot.set_pose(bx - 0.55 * math.cos(heading), by - 0.55 * math.sin(heading), heading)
    h2, w2 = measure_object(robot, (bx, by), rng=rng)
    assert h2 == pytest.approx(0.05, abs=0.015)
    assert w2 > 0.2
    assert not matches_cup_model(h2, w2)
    # Nothing there: no echo, no match.
    robot.set_pose(4.0, 3.0, 0.0)
    assert measure_object(robot, (4.5, 3.0)) == (0.0, 0.0)


def test_seen_map_keeps_what_the_robot_hides_and_what_the_sonar_cannot_see(paper_world: World) -> None:
    box = paper_world.add_distractor(5.0, 1.5)
    robot = Robot(paper_world, *PLACES["start"], 0.0)
    cam = OverheadCamera(paper_world)
    seen = SeenMap()
    first = seen.update(cam.capture())
    assert not first.is_free(5.0, 1.5, "occupied") and not first.is_free(4.9, 1.5, "occupied")
    # the robot stands where it measured the box: one image alone loses the near half of it
    robot.set_pose(5.0 - 0.45, 1.5, 0.0)
    img = cam.capture()
    assert occupancy_grid(img).is_free(4.9, 1.5, "occupied")
    grid = seen.update(img)
    assert not grid.is_free(4.9, 1.5, "occupied") and not grid.is_free(5.0, 1.5, "occupied")
    # a footprint kept with a margin is occupied beyond the box, whatever the images show
    x0, y0, x1, y1 = 5.0 - 0.12, 1.5 - 0.12, 5.0 + 0.12, 1.5 + 0.12
    seen.keep("box", (x0, y0, x1, y1), 0.1)
    grid = seen.update(img)
    assert not grid.is_free(x1 + 0.08, 1.5, "occupied") and grid.is_free(x1 + 0.2, 1.5, "occupied")
    seen.forget("box")
    assert seen.update(img).is_free(x1 + 0.08, 1.5, "occupied")
    # a cup picked up is gone once the robot has left its spot (until then it stays)
    cup = min((o for o in paper_world.objects() if o.kind == "cup"),
              key=lambda o: math.hypot(o.x - PAPER_CUPS[0][0], o.y - PAPER_CUPS[0][1]))
    robot.set_pose(PAPER_CUPS[0][0] - 0.45, PAPER_CUPS[0][1], 0.0)
    assert not seen.update(cam.capture()).is_free(*PAPER_CUPS[0], "occupied")
    robot.grasp(cup.id)
    assert not seen.update(cam.capture()).is_free(*PAPER_CUPS[0], "occupied")
    robot.set_pose(2.0, 3.5, 0.0)
    gone = seen.update(cam.capture())
    assert gone.is_free(*PAPER_CUPS[0], "occupied")
    assert not gone.is_free(5.0, 1.5, "occupied")  # the box, in view again
    assert paper_world.kind(box) == "distractor"
