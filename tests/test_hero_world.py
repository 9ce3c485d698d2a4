"""The Hero's world, robot, battery, printer and scenario (pybullet DIRECT)."""
from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from tca.hero.battery import Battery
from tca.hero.printer import DONE, IDLE, PRINTING, Printer
from tca.hero.robot import REACH, GraspError, Robot
from tca.hero.scenario import PAPER_CUPS, Event, Timeline, apply, paper_events, random_events
from tca.hero.sonar import cast_rays
from tca.hero.world import PLACES, World
from tca.errors import DataError, TcaError


@pytest.fixture
def world() -> Iterator[World]:
    w = World(seed=0)
    yield w
    w.close()


def _door_ray_hits(world: World) -> bool:
    starts = np.array([[7.5, y, 0.5] for y in (2.7, 3.0, 3.3)])
    ends = starts + np.array([1.3, 0.0, 0.0])
    hit, _, pts = cast_rays(world.client, starts, ends)
    return bool(hit.any() and (pts[hit, 0] < 8.2).all())


def test_world_builds_and_steps(world: World) -> None:
    kinds = {o.kind for o in world.objects()}
    assert {"door", "bin", "printer", "tray", "dock", "desk"} <= kinds
    cup = world.add_cup(3.0, 1.6)
    world.step(1.0)
    assert world.time == pytest.approx(1.0)
    info = world.info(cup)
    assert info.kind == "cup"
    assert math.hypot(info.x - 3.0, info.y - 1.6) < 0.01
    assert info.z == pytest.approx(0.06, abs=0.01)  # standing on the floor
    world.remove(cup)
    assert cup not in {o.id for o in world.objects()}
    with pytest.raises(DataError):
        world.remove(world.door)  # fixtures stay


def test_worlds_are_independent() -> None:
    with World() as a, World() as b:
        assert a.client != b.client
        a.add_cup(2.0, 2.0)
        assert sum(o.kind == "cup" for o in a.objects()) == 1
        assert sum(o.kind == "cup" for o in b.objects()) == 0
        b.set_door(False)
        assert a.door_open and not b.door_open


def test_door_blocks_when_closed(world: World) -> None:
    assert world.door_open
    assert not _door_ray_hits(world)
    world.set_door(False)
    assert not world.door_open
    assert _door_ray_hits(world)
    robot = Robot(world, *PLACES["door_in"], 0.0)
    assert not robot.drive_to(*PLACES["door_out"], max_time=20.0)
    assert robot.collisions >= 1
    assert robot.pose[0] < 8.0  # still in the lab
    world.set_door(True)
    assert robot.drive_to(*PLACES["door_out"], max_time=20.0)
    assert robot.collisions == 1


def test_robot_records_every_contact(world: World) -> None:
    box = world.add_obstacle(3.0, 3.0, 0.4)
    robot = Robot(world, 2.0, 3.0, 0.0)
    assert not robot.drive_to(4.0, 3.0, max_time=10.0)
    assert robot.collisions == 1
    first = robot.contacts[0]
    assert first["collision"] and first["cause"] == "bumper" and first["body"] == box
    assert first["kind"] == "obstacle" and first["distance"] < 0.0
    assert first["x"] == pytest.approx(2.8, abs=0.01) and first["y"] == pytest.approx(3.0, abs=0.05)
    assert first["t"] == pytest.approx(world.time, abs=1.5) and len(first["pose"]) == 3
    assert all(not c["collision"] for c in robot.contacts[1:])  # one collision, several blocked steps
    # something appearing on the base is a contact, not a collision, and the base may leave it
    robot.set_pose(5.0, 1.0, 0.0)
    other = world.add_obstacle(5.3, 1.0, 0.3)
    n = len(robot.contacts)
    assert robot.drive_to(4.0, 1.0, max_time=10.0)
    assert robot.collisions == 1
    assert [c["cause"] for c in robot.contacts[n:]] == ["appeared"] and robot.contacts[n]["body"] == other


def test_robot_grasp_carry_release(world: World) -> None:
    cup = world.add_cup(2.0, 4.5)
    robot = Robot(world, 1.55, 4.5, 0.0)
    far = world.add_cup(4.0, 4.5)
    with pytest.raises(GraspError):
        robot.grasp(far)  # beyond reach
    with pytest.raises(GraspError):
        robot.grasp(world.printer)  # not a thing to pick up
    assert isinstance(GraspError("x"), TcaError)
    robot.grasp(cup)
    assert robot.holding == cup
    assert robot.drive_to(*PLACES["bin_approach"])
    assert robot.face(*PLACES["bin"])
    world.step(0.5)
    held = world.info(cup)
    assert math.hypot(held.x - robot.xy[0], held.y - robot.xy[1]) < REACH
    assert held.z > 0.4  # lifted above the base
    robot.release(PLACES["bin"], z=0.02)
    world.step(1.0)
    placed = world.info(cup)
    bx, by = PLACES["bin"]
    assert abs(placed.x - bx) < 0.15 and abs(placed.y - by) < 0.15 and placed.z < 0.15
    assert robot.holding is None and robot.collisions == 0
    with pytest.raises(GraspError):
        robot.release()


def test_battery_drains_and_charges() -> None:
    b = Battery(capacity=40.0, charge=40.0)
    used = b.drain(distance=10.0, dt=30.0, arm_uses=2)
    assert used == pytest.approx(10 * 0.25 + 30 * 0.004 + 2 * 0.1)
    assert b.charge == pytest.approx(40.0 - used)
    need = b.estimate_needed(20.0, arm_uses=1)
    assert need > 20.0 * b.per_metre
    assert b.suffices(20.0)
    b.set_fraction(0.2)
    assert b.low and not b.suffices(200.0)
    before = b.charge
    b.update(10.0, docked=True)
    assert b.charge > before
    b.recharge(b.time_to_charge(1.0) + 1.0)
    assert b.fraction == pytest.approx(1.0)
    b.drain(distance=1e6)
    assert b.empty and b.charge == 0.0
    with pytest.raises(DataError):
        b.drain(distance=-1.0)


def test_printer_prints_then_paper_waits_on_tray(world: World) -> None:
    printer = Printer(world)
    assert printer.status == IDLE
    printer.submit("report", duration=5.0)
    world.step(2.0)
    assert printer.update() == PRINTING and printer.paper_id is None
    world.step(3.5)
    assert printer.update() == DONE
    paper = printer.paper_id
    assert paper is not None
    info = world.info(paper)
    assert math.hypot(info.x - printer.tray_xy[0], info.y - printer.tray_xy[1]) < 0.01
    robot = Robot(world, *printer.approach_xy, math.pi / 2)
    robot.grasp(paper)
    printer.collected()
    assert printer.status == IDLE


def test_paper_events_unfold_on_the_timeline(world: World) -> None:
    events = paper_events()
    kinds = [e.kind for e in events]
    assert kinds.count("add_cup") == 2 and "printer_request" in kinds and "battery" in kinds
    assert [e.args["open"] for e in events if e.kind == "door"] == [False, True]  # closed, reopened
    timeline = Timeline(events)
    printer, battery = Printer(world), Battery()

    def release(now: float) -> list[str]:
        out = []
        for e in timeline.due(now):
            apply(world, e, printer=printer, battery=battery)
            out.append(e.kind)
        return out

    assert release(0.0) == ["add_cup", "add_cup"]
    cups = sorted((round(o.x, 1), round(o.y, 1)) for o in world.objects() if o.kind == "cup")
    assert cups == sorted(PAPER_CUPS)
    assert release(500.0) == []  # nothing more until the robot gets on
    timeline.milestone("first_cup_dropped", 20.0)
    assert release(22.0) == [] and release(23.0) == ["printer_request"]
    assert printer.status == PRINTING
    timeline.milestone("paper_picked", 60.0)
    assert release(61.0) == ["add_obstacle"]
    assert release(70.0) == ["battery", "door"]
    assert battery.low and not world.door_open
    timeline.milestone("docked", 80.0)
    assert release(200.0) == ["door"] and world.door_open
    assert timeline.pending == []
    with pytest.raises(DataError):
        timeline.milestone("lunch", 1.0)
    with pytest.raises(DataError):
        apply(world, Event(0.0, "printer_request", {"job": "x"}))  # no printer given
    with pytest.raises(DataError):
        apply(world, Event(0.0, "teleport", {}))


def test_random_events_deterministic_per_seed() -> None:
    a, b, c = random_events(7), random_events(7), random_events(8)
    assert a == b
    assert a != c
    for seed in range(5):
        ev = random_events(seed)
        assert sum(e.kind == "add_cup" for e in ev) == 2
        assert [e.args["open"] for e in ev if e.kind == "door"] == [False, True]
        assert all(e.after is None or e.after in ("first_cup_dropped", "paper_picked", "docked") for e in ev)
        with World() as w:
            for e in ev:
                apply(w, e, printer=Printer(w), battery=Battery())
            for o in w.objects():
                if o.kind in ("cup", "distractor", "obstacle"):
                    assert w.in_lab(o.x, o.y)
