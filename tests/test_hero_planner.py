"""Planning on the camera's grid, monitoring, segment replanning, driving the plan."""
from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tca.hero.battery import Battery
from tca.hero.camera import OverheadCamera
from tca.hero.planner import (
    Node,
    Path,
    Segment,
    WallFollower,
    astar,
    escape_cells,
    line_free,
    nearest_free,
    path_blocked,
    plan_path,
    plan_route,
    remaining_nodes,
    replan_segment,
    route_from_workstation,
    route_to_workstation,
)
from tca.hero.printer import Printer
from tca.hero.robot import RADIUS, Robot
from tca.hero.scenario import PAPER_OBSTACLE, Timeline, apply, paper_events, random_events
from tca.hero.sonar import SonarRing, matches_cup_model, measure_object
from tca.hero.vision import Blob, OccupancyGrid, find_cups, occupancy_grid
from tca.hero.world import DESK_Z, PLACES, World


@pytest.fixture
def world() -> Iterator[World]:
    w = World(seed=0)
    for e in paper_events():
        if e.after is None:
            apply(w, e)
    w.step(0.2)
    yield w
    w.close()


def _grid(world: World) -> OccupancyGrid:
    return occupancy_grid(OverheadCamera(world).capture())


def _clear_of_walls(world: World, robot: Robot) -> None:
    """Every body is at least a few millimetres from the robot."""
    assert robot.touching(margin=0.0) == []


def test_astar_finds_a_free_smoothed_path(world: World) -> None:
    world.add_obstacle(4.0, 3.0, 0.5)
    grid = _grid(world)
    pts = astar(grid, PLACES["start"], (7.0, 3.0))
    assert pts is not None
    assert pts[0] == PLACES["start"] and pts[-1] == (7.0, 3.0)
    free = ~grid.inflated
    assert all(line_free(grid, a, b, free) for a, b in zip(pts[:-1], pts[1:]))
    assert 3 <= len(pts) <= 6  # smoothed: a few corners round the obstacle
    length = sum(math.dist(a, b) for a, b in zip(pts[:-1], pts[1:]))
    assert 6.0 < length < 6.8
    assert astar(grid, PLACES["start"], (4.0, 3.0)) is None  # goal inside the obstacle
    assert nearest_free(grid, (4.0, 3.0)) is not None


def test_blocked_segment_is_detected_and_detoured(world: World) -> None:
    grid = _grid(world)
    path = route_to_workstation(grid, PLACES["printer_approach"], "printer")
    assert path is not None
    assert [s.kind for s in path.segments] == ["grid", "door", "sonar", "sonar"]
    assert path.nodes == ["printer", "door_in", "door_out", "corridor", "workstation_approach"]
    assert path_blocked(path, grid) is None
    ox, oy, size = PAPER_OBSTACLE
    world.add_obstacle(ox, oy, size)
    grid2 = _grid(world)
    seg = path_blocked(path, grid2)
    assert seg == 0
    detour = replan_segment(path, seg, grid2)
    assert detour is not None
    assert path_blocked(detour, grid2) is None
    new = detour.segments[0]
    assert new.revision == 1 and new.start == "printer" and new.end == "door_in"
    assert new.waypoints[0] == PLACES["printer_approach"] and new.waypoints[-1] == PLACES["door_in"]
    assert new.length > path.segments[0].length
    assert detour.segments[1:] == path.segments[1:]  # only that segment changed
    # Every waypoint keeps the robot clear of the obstacle.
    for wp in new.waypoints:
        assert max(abs(wp[0] - ox), abs(wp[1] - oy)) > size / 2 + RADIUS
    # Replanning from the robot's position on the segment works too.
    from_here = replan_segment(path, seg, grid2, start=(6.7, 4.6))
    assert from_here is not None and from_here.segments[0].waypoints[0] == (6.7, 4.6)


def test_blocked_doorway_needs_a_higher_level_replan(world: World) -> None:
    grid = _grid(world)
    path = route_to_workstation(grid, PLACES["start"], "start")
    assert path is not None
    world.add_obstacle(7.75, 3.0, 0.45)  # in the doorway, on door_in
    grid2 = _grid(world)
    seg = path_blocked(path, grid2)
    assert seg == 0
    assert replan_segment(path, seg, grid2) is None
    assert plan_route(grid2, PLACES["start"], remaining_nodes(path, seg)) is None


def test_closed_door_blocks_the_door_segment(world: World) -> None:
    grid = _grid(world)
    path = route_to_workstation(grid, PLACES["start"], "start")
    assert path is not None
    world.set_door(False)
    grid2 = _grid(world)
    seg = path_blocked(path, grid2)
    assert seg is not None and path.segments[seg].kind == "door"
    assert replan_segment(path, seg, grid2) is None
    world.set_door(True)
    assert path_blocked(path, _grid(world)) is None


def test_robot_drives_a_planned_path_without_collisions(world: World) -> None:
    world.add_obstacle(4.0, 3.0, 0.5)
    world.add_obstacle(2.5, 3.8, 0.35)
    robot = Robot(world, *PLACES["start"], 0.0)
    img = OverheadCamera(world).capture()
    cup = max(find_cups(img), key=lambda b: math.dist((b.x, b.y), robot.xy))  # the far cup
    grid = occupancy_grid(img)
    approach = nearest_free(grid, (cup.x - 0.45, cup.y))
    assert approach is not None
    path = plan_path(grid, robot.xy, approach, "start", "cup")
    assert path is not None
    assert robot.follow(path.waypoints)
    assert robot.collisions == 0
    assert math.dist(robot.xy, approach) < 0.03
    assert robot.odometer == pytest.approx(path.length, rel=0.02)
    _clear_of_walls(world, robot)


def test_lab_to_workstation_and_back_with_sonar_navigation(world: World) -> None:
    robot = Robot(world, *PLACES["printer_approach"], -math.pi / 2)
    grid = _grid(world)
    out = route_to_workstation(grid, robot.xy, "printer")
    assert out is not None
    follower = WallFollower(SonarRing(seed=2))
    for seg in out.segments:
        if seg.kind == "sonar":
            assert follower.run(robot, seg) == "arrived"
        else:
            assert robot.follow(seg.waypoints)
    assert math.dist(robot.xy, PLACES["workstation_approach"]) < 0.08
    assert robot.collisions == 0
    back = route_from_workstation(grid, PLACES["bin_approach"], "bin")
    assert back is not None and [s.kind for s in back.segments] == ["sonar", "sonar", "door", "grid"]
    for seg in back.segments:
        if seg.kind == "sonar":
            assert follower.run(robot, seg) == "arrived"
        else:
            assert robot.follow(seg.waypoints)
    assert math.dist(robot.xy, PLACES["bin_approach"]) < 0.03
    assert robot.collisions == 0


def test_wall_follower_stops_for_an_obstacle_in_the_corridor(world: World) -> None:
    world.add_obstacle(9.15, 6.0, 0.4)
    robot = Robot(world, *PLACES["corridor"], math.pi / 2)
    grid = _grid(world)
    path = plan_route(grid, robot.xy, [Node("workstation_approach", PLACES["workstation_approach"],
                                            "sonar", "right")], "corridor")
    assert path is not None
    status = WallFollower(SonarRing(seed=0)).run(robot, path.segments[0])
    assert status == "blocked"
    assert 5.0 < robot.xy[1] < 5.6 and robot.collisions == 0


def test_planning_is_deterministic_per_seed() -> None:
    def run(seed: int) -> tuple[list, np.ndarray]:
        with World(seed=seed) as w:
            for e in random_events(seed):
                if e.after is None:
                    apply(w, e)
            w.step(0.2)
            img = OverheadCamera(w).capture()
            grid = occupancy_grid(img)
            path = route_to_workstation(grid, PLACES["start"], "start")
            return (path.waypoints if path else []), img.rgb

    (p1, i1), (p2, i2) = run(3), run(3)
    assert p1 == p2 and np.array_equal(i1, i2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_variants_cups_seen_and_obstacle_detoured(seed: int) -> None:
    events = random_events(seed)
    with World(seed=seed) as w:
        for e in events:
            if e.after is None:
                apply(w, e)
        w.step(0.2)
        img = OverheadCamera(w).capture()
        truth = [(o.x, o.y) for o in w.objects() if o.kind in ("cup", "distractor")]
        cups = find_cups(img)
        assert len(cups) == len(truth)
        for x, y in truth:
            assert min(math.dist((x, y), (b.x, b.y)) for b in cups) < 0.1
        grid = occupancy_grid(img)
        path = route_to_workstation(grid, PLACES["printer_approach"], "printer")
        assert path is not None
        late = next(e for e in events if e.kind == "add_obstacle" and e.after == "paper_picked")
        apply(w, late)
        grid2 = occupancy_grid(OverheadCamera(w).capture())
        seg = path_blocked(path, grid2)
        assert seg == 0  # the late obstacle lands on the printer -> door leg
        detour = replan_segment(path, seg, grid2)
        assert detour is not None and path_blocked(detour, grid2) is None


class _TaskStandIn:
    """A minimal stand-in for the task layer: just enough to run the paper's story
    through the library (the real one goes through tca's central and blackboard)."""

    def __init__(self) -> None:
        self.world = World(seed=0)
        self.robot = Robot(self.world, *PLACES["start"], 0.0)
        self.camera = OverheadCamera(self.world)
        self.ring = SonarRing(seed=0)
        self.printer = Printer(self.world)
        self.battery = Battery()
        self.timeline = Timeline(paper_events())
        self.log: list[str] = []
        self._odo = 0.0
        self.tick(0.0)

    def tick(self, dt: float) -> None:
        if dt:
            self.world.step(dt)
        moved, self._odo = self.robot.odometer - self._odo, self.robot.odometer
        self.battery.update(dt, moved, 0, self.world.at_dock(*self.robot.xy))
        for e in self.timeline.due(self.world.time):
            apply(self.world, e, printer=self.printer, battery=self.battery)
            self.log.append(e.kind)
        self.printer.update()

    def grid(self, include_cups: bool = True) -> OccupancyGrid:
        """The camera's grid now, cups in the bin left out."""
        return occupancy_grid(self.camera.capture(), include_cups=include_cups, ignore=[(*PLACES["bin"], 0.3)])

    def wait(self, cond: Callable[[], bool], dt: float = 1.0, limit: float = 2000.0) -> None:
        t0 = self.world.time
        while not cond():
            assert self.world.time - t0 < limit
            self.tick(dt)

    def drive(self, path: Path | None, dt: float = 0.1, monitor_every: int = 20) -> bool:
        """Drive ``path``, watching the camera; False when a segment has no detour."""
        assert path is not None
        i, steps = 0, 0
        while i < len(path.segments):
            seg = path.segments[i]
            if seg.kind == "sonar":
                assert WallFollower(self.ring).run(self.robot, seg) == "arrived"
                self.tick(0.0)
                i += 1
                continue
            replanned = False
            for wp in seg.waypoints[1:]:
                stuck = 0
                while math.dist(self.robot.xy, wp) > 0.02 and not replanned:
                    self.robot.step_towards(wp, dt)
                    stuck = stuck + 1 if self.robot.blocked else 0
                    assert stuck < 20, f"robot stuck at {self.robot.pose}"
                    self.tick(dt)
                    steps += 1
                    if steps % monitor_every == 0:
                        grid = self.grid()
                        b = path_blocked(path, grid, i)
                        if b is not None:
                            new = replan_segment(path, b, grid, start=self.robot.xy if b == i else None)
                            self.log.append(f"blocked:{path.segments[b].kind}:{'detour' if new else 'none'}")
                            if new is None:
                                return False
                            path, replanned = new, True
                if replanned:
                    break
            if not replanned:
                i += 1
        return True

    def collect_cup(self, cup: Blob) -> None:
        grid = self.grid(include_cups=False)
        d = math.dist(self.robot.xy, (cup.x, cup.y))
        ux, uy = (cup.x - self.robot.xy[0]) / d, (cup.y - self.robot.xy[1]) / d
        approach = nearest_free(grid, (cup.x - 0.45 * ux, cup.y - 0.45 * uy))
        assert approach is not None and self.drive(plan_path(grid, self.robot.xy, approach))
        self.robot.face(cup.x, cup.y)
        assert matches_cup_model(*measure_object(self.robot, (cup.x, cup.y)))
        body = min((o for o in self.world.objects() if o.kind == "cup"),  # the body the gripper closes on
                   key=lambda o: math.dist((o.x, o.y), (cup.x, cup.y)))
        self.robot.grasp(body.id)
        assert self.drive(plan_path(self.grid(), self.robot.xy, PLACES["bin_approach"]))
        self.robot.face(*PLACES["bin"])
        self.robot.release(PLACES["bin"], z=0.02)


def test_paper_scenario_runs_end_to_end_on_the_library() -> None:
    run = _TaskStandIn()
    w, robot = run.world, run.robot
    cups = sorted(find_cups(run.camera.capture()), key=lambda b: math.dist((b.x, b.y), robot.xy))
    assert len(cups) == 2
    run.collect_cup(cups[0])                                  # the closer cup first
    run.timeline.milestone("first_cup_dropped", w.time)
    run.wait(lambda: run.printer.status != "idle")             # the printer request arrives
    assert run.drive(plan_path(run.grid(), robot.xy, run.printer.approach_xy))
    robot.face(*run.printer.tray_xy)
    run.wait(lambda: run.printer.done, dt=0.5)                 # monitor until printed
    paper = run.printer.paper_id
    assert paper is not None
    robot.grasp(paper)
    run.printer.collected()
    run.timeline.milestone("paper_picked", w.time)
    route = route_to_workstation(run.grid(), robot.xy, "printer")
    assert route is not None
    assert not run.drive(route)                                # detour, then the door is closed
    assert "blocked:grid:detour" in run.log and run.log[-1] == "blocked:door:none"
    assert run.battery.low
    park = nearest_free(run.grid(), (5.8, 4.8))                # set the printout down near the printer
    assert park is not None and run.drive(plan_path(run.grid(), robot.xy, park))
    robot.release()
    assert run.drive(plan_path(run.grid(), robot.xy, PLACES["dock"]))
    assert w.at_dock(*robot.xy)
    run.timeline.milestone("docked", w.time)
    run.wait(lambda: w.door_open and run.battery.fraction > 0.9, dt=2.0)
    info = w.info(paper)
    approach = nearest_free(run.grid(), (info.x - 0.45, info.y))
    assert approach is not None and run.drive(plan_path(run.grid(), robot.xy, approach))
    robot.grasp(paper)
    assert run.drive(route_to_workstation(run.grid(), robot.xy))
    robot.release(PLACES["workstation"], z=DESK_Z)
    back = route_from_workstation(run.grid(), (6.0, 3.5))
    assert run.drive(back)
    left = find_cups(run.camera.capture(), ignore=[(*PLACES["bin"], 0.3)])
    assert len(left) == 1
    run.collect_cup(left[0])
    assert robot.collisions == 0
    final = {o.kind: [] for o in w.objects()}
    for o in w.objects():
        final[o.kind].append((o.x, o.y, o.z))
    bx, by = PLACES["bin"]
    assert all(math.dist((x, y), (bx, by)) < 0.15 for x, y, _ in final["cup"])
    (px, py, pz), = final["paper"]
    assert math.dist((px, py), PLACES["workstation"]) < 0.05 and pz > DESK_Z
    w.close()


def test_a_robot_inside_the_margin_leaves_without_getting_nearer(world: World) -> None:
    world.add_distractor(4.0, 2.0)
    grid = _grid(world).with_obstacle(4.0, 2.0, 0.27)  # the box plus a margin, as kept for a rejected "cup"
    start = (4.0 - 0.45, 2.0)  # where the robot measured it
    assert not grid.is_free(*start, "collision")
    c0 = grid.clearance(*start)
    esc = escape_cells(grid, start, "collision")
    assert esc.any() and not (esc & grid.occupied).any()
    pts = astar(grid, start, (5.5, 2.0))  # the other side: round the box, never nearer it than at the start
    assert pts is not None
    for a, b in zip(pts[:-1], pts[1:]):
        for t in np.linspace(0.0, 1.0, 40):
            p = (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t)
            assert grid.clearance(*p) >= c0 - 0.05
    path = plan_path(grid, start, (5.5, 2.0))
    assert path is not None and path_blocked(path, grid) is None  # its way out is not "blocked"
    into = Path((Segment("robot", "goal", (start, (4.0, 2.0))),))
    assert path_blocked(into, grid) == 0                         # but straight at the box is
