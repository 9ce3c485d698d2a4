"""The task layer on toy modules: planning ahead, sequencing, failures, suspension, monitors."""
from __future__ import annotations

import json
import threading
import time

import pytest

from tca.errors import TaskFailed
from tca.tools import procs


class Recorder:
    def __init__(self):
        self.events: list[tuple[float, str]] = []
        self.lock = threading.Lock()

    def __call__(self, what: str) -> None:
        with self.lock:
            self.events.append((time.monotonic(), what))

    def index(self, what: str) -> int:
        return [w for _, w in self.events].index(what)

    def names(self) -> list[str]:
        return [w for _, w in self.events]


def make_robot(module_factory, rec, *, move_time=0.15, capacity=1):
    robot = module_factory("robot", capacity=capacity)

    @robot.handler("move", cls="command", format="string")
    def move(where, ctx):
        rec(f"move {where} start")
        t_end = time.monotonic() + move_time
        while time.monotonic() < t_end:
            if ctx.killed.is_set():
                rec(f"move {where} killed")
                return
            time.sleep(0.01)
        rec(f"move {where} end")

    robot.connect()
    return robot


def test_goals_planned_ahead_commands_in_order(central, module_factory):
    rec = Recorder()
    make_robot(module_factory, rec)
    planner = module_factory("planner")

    @planner.handler("mission", cls="goal")
    def mission(_):
        rec("plan mission")
        planner.expand_goal("deliver", "A")
        planner.expand_goal("deliver", "B")

    @planner.handler("deliver", cls="goal", format="string")
    def deliver(what):
        rec(f"plan {what}")
        planner.execute_command("move", f"{what}1")
        planner.execute_command("move", f"{what}2")

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("mission")
    done = user.wait(root, timeout=20)
    assert done["state"] == "achieved"
    n = rec.names()
    # planning ran ahead: B was expanded before A's commands finished
    assert n.index("plan B") < n.index("move A2 end")
    # commands in order, one after another
    moves = [x for x in n if x.startswith("move")]
    assert moves == ["move A1 start", "move A1 end", "move A2 start", "move A2 end",
                     "move B1 start", "move B1 end", "move B2 start", "move B2 end"]
    tree = user.tree(root)[0]
    assert tree["state"] == "achieved" and [c["name"] for c in tree["children"]] == ["deliver", "deliver"]
    iv = tree["children"][0]["intervals"]
    assert iv["achievement"][0] <= iv["achievement"][1]
    # the intervals are time points in the blackboard
    lbl = tree["children"][1]["label"]
    assert user.bb.get(f"start({lbl}.achievement)").value >= user.bb.get(
        f"end({tree['children'][0]['label']}.achievement)").value


def test_plan_first_and_delay_planning(central, module_factory):
    rec = Recorder()
    make_robot(module_factory, rec, move_time=0.05)
    planner = module_factory("planner")

    @planner.handler("outer", cls="goal")
    def outer(_):
        planner.expand_goal("inner", "X", plan_first=True)
        planner.expand_goal("inner", "Y", delay_planning=True)

    @planner.handler("inner", cls="goal", format="string")
    def inner(what):
        rec(f"plan {what}")
        planner.execute_command("move", f"{what}1")
        planner.expand_goal("leaf", what)

    @planner.handler("leaf", cls="goal", format="string")
    def leaf(what):
        time.sleep(0.2)
        rec(f"plan leaf {what}")
        planner.execute_command("move", f"{what}-leaf")

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("outer")
    assert user.wait(root, timeout=20)["state"] == "achieved"
    n = rec.names()
    # plan first: X's whole subtree (its leaf) was planned before X's first command ran
    assert n.index("plan leaf X") < n.index("move X1 start")
    # delay planning: Y is expanded only after X is achieved
    assert n.index("plan Y") > n.index("move X-leaf end")


def test_point_constraints_between_nodes(central, module_factory):
    rec = Recorder()
    make_robot(module_factory, rec, move_time=0.05)
    planner = module_factory("planner")

    @planner.handler("pair", cls="goal")
    def pair(_):
        planner.execute_command("move", "first", label="c_first", parallel=True)
        planner.execute_command("move", "second", label="c_second",
                                constraints=["end(c_first.achievement) + 0.3 <= start(c_second.achievement)"])

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("pair")
    assert user.wait(root, timeout=20)["state"] == "achieved"
    t = {w: ts for ts, w in rec.events}
    assert t["move second start"] - t["move first end"] >= 0.28
    # an inconsistent constraint is refused with the conflict
    from tca.blackboard import Inconsistent
    with pytest.raises(Inconsistent):
        user.constrain_nodes(root, f"end(n{root}.achievement) - start(n{root}.achievement) in [-5, -1]")


def test_failure_handler_replans_segment_then_higher_goal(central, module_factory):
    rec = Recorder()
    robot = module_factory("robot")
    attempts = {"segment": 0}

    @robot.handler("drive", cls="command", format="string")
    def drive(seg):
        rec(f"drive {seg}")
        if seg.startswith("blocked"):
            robot.fail(f"segment {seg} is blocked", {"segment": seg})

    robot.connect()
    planner = module_factory("planner")

    @planner.handler("route", cls="goal", format="int")
    def route(version):
        rec(f"plan route v{version}")
        planner.expand_goal("segment", f"s{version}")

    @planner.handler("segment", cls="goal", format="string")
    def segment(name):
        attempts["segment"] += 1
        rec(f"plan segment {name} #{attempts['segment']}")
        # the first expansion and the detour are both blocked; after a higher replan it is clear
        planner.execute_command("drive", f"blocked-{name}" if attempts["segment"] <= 2 else name)

    @planner.on_failure("segment")
    def on_segment_failure(f):
        if f["context_retries"] == 0:
            rec("detour")
            return {"action": "replan", "node": f["context"]}  # re-expand the segment (a detour)
        rec("bypass to route")
        return {"action": "bypass"}

    replans = {"n": 0}

    @planner.on_failure("route")
    def on_route_failure(f):
        replans["n"] += 1
        rec("replan route")
        return {"action": "replan", "node": f["context"]}

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("route", 1)
    assert user.wait(root, timeout=20)["state"] == "achieved"
    n = rec.names()
    assert n.index("detour") < n.index("bypass to route") < n.index("replan route")
    assert n[-1].startswith("drive s1") and replans["n"] == 1
    expl = user.explain(root)
    assert any("created" in h["what"] for h in expl["history"])


def test_unhandled_failure_reaches_the_sender(central, module_factory):
    robot = module_factory("robot")

    @robot.handler("grasp", cls="command")
    def grasp(_):
        raise RuntimeError("gripper jammed")

    robot.connect()
    planner = module_factory("planner")

    @planner.handler("fetch", cls="goal")
    def fetch(_):
        planner.execute_command("grasp")

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("fetch")
    with pytest.raises(TaskFailed, match="gripper jammed"):
        user.wait(root, timeout=20)


def test_suspend_resume_and_kill(central, module_factory):
    rec = Recorder()
    make_robot(module_factory, rec, move_time=0.1)
    planner = module_factory("planner")

    @planner.handler("tour", cls="goal", format="string")
    def tour(name):
        for i in range(4):
            planner.execute_command("move", f"{name}{i}")

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("tour", "t")
    procs.wait_for(lambda: "move t0 end" in rec.names(), 10, "the first move")
    user.suspend(root)
    time.sleep(0.4)
    n_suspended = len([x for x in rec.names() if x.endswith("start")])
    assert n_suspended <= 2  # at most the one that was already running went on
    assert user.tree(root)[0]["state"] == "suspended"
    expl = user.explain(user.tree(root)[0]["children"][-1]["id"])
    assert any("suspended" in line for line in expl["explanation"])
    user.resume(root)
    assert user.wait(root, timeout=20)["state"] == "achieved"
    assert [x for x in rec.names() if x.endswith("end")] == [f"move t{i} end" for i in range(4)]
    # kill a tree in the middle
    root2 = user.expand_goal("tour", "k")
    procs.wait_for(lambda: "move k0 end" in rec.names(), 10, "k0")
    user.kill(root2)
    doc = user.tree(root2)[0]
    assert doc["state"] == "killed"
    time.sleep(0.3)
    assert "move k3 start" not in rec.names()


def test_reservation_holds_others_back(central, module_factory):
    rec = Recorder()
    cam = module_factory("camera")
    cam.resource("motors", 1)

    @cam.handler("drive_motors", format="string", reply_format="string", resource="motors")
    def drive_motors(who):
        rec(f"motors {who}")
        return who

    cam.connect()
    with module_factory("vision") as vision, module_factory("driver") as driver:
        vision.reserve("motors")
        pend = driver.query_async("drive_motors", "driver", timeout=10)
        time.sleep(0.3)
        assert rec.names() == []  # held back while reserved
        assert vision.query("drive_motors", "vision") == "vision"  # the reserver itself passes
        vision.release("motors")
        assert pend.result(10) == "driver"
        assert rec.names() == ["motors vision", "motors driver"]


def test_module_crash_mid_command_fails_node(central, module_factory):
    p = central.spawn(["-m", "tests.modules_for_tests.slow_robot"], name="slow_robot")
    procs.wait_for(lambda: procs.central_has(central.address, "slow_move"), 20, "slow robot")
    planner = module_factory("planner")

    @planner.handler("go", cls="goal")
    def go(_):
        planner.execute_command("slow_move", 30.0)

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("go")
    procs.wait_for(lambda: user.tree(root)[0]["children"] and
                   user.tree(root)[0]["children"][0]["state"] == "active", 10, "the command to run")
    import signal
    p.send_signal(signal.SIGKILL)
    with pytest.raises(TaskFailed, match="slow_robot"):
        user.wait(root, timeout=10)
    child = user.tree(root)[0]["children"][0]
    assert child["state"] == "failed" and child["failure"]["kind"] == "module_died"


def test_monitors_point_interval_and_expr(central, module_factory):
    rec = Recorder()
    sensor = module_factory("sensor")
    level = {"v": 0.5, "polls": 0}

    @sensor.handler("battery_low", reply_format="boolean")
    def battery_low(_):
        level["polls"] += 1
        return level["v"] < 0.2

    @sensor.handler("recharge", cls="goal")
    def recharge(_):
        rec("recharge")

    @sensor.handler("alarm", cls="inform", format="string")
    def alarm(text):
        rec(f"alarm {text}")

    sensor.connect()
    user = module_factory("user").connect()
    m1 = user.point_monitor("battery_low", ("goal", "recharge"))
    procs.wait_for(lambda: user.tree(m1)[0]["state"] == "achieved", 10, "the point monitor to end")
    assert "recharge" not in rec.names()  # the condition was false at its one check
    m2 = user.interval_monitor("battery_low", ("goal", "recharge"), period=0.05, max_fires=1)
    time.sleep(0.3)
    assert "recharge" not in rec.names() and level["polls"] >= 3
    level["v"] = 0.1
    procs.wait_for(lambda: "recharge" in rec.names(), 10, "the interval monitor to fire")
    procs.wait_for(lambda: user.tree(m2)[0]["state"] == "achieved", 10, "max fires reached")
    # a blackboard expression monitor: no polling, evaluated on each change of the key
    user.bb.set("hero.battery", 0.6)
    user.expr_monitor("hero.battery < 0.2", ("inform", "alarm", "low"))
    user.bb.set("hero.battery", 0.4)
    time.sleep(0.2)
    assert "alarm low" not in rec.names()
    user.bb.set("hero.battery", 0.15)
    procs.wait_for(lambda: "alarm low" in rec.names(), 10, "the expression monitor")


def test_decision_prefers_higher_priority_and_suspends_lower(central, module_factory):
    rec = Recorder()
    robot = module_factory("robot")

    @robot.handler("move", cls="command", format="string")
    def move(where):
        rec(f"move {where}")
        time.sleep(0.4 if where == "warmup" else 0.1)

    robot.connect()
    boss = module_factory("boss")
    roots: dict[str, int] = {}
    decisions: list[str] = []

    @boss.handler("collect_cup", cls="goal")
    def collect_cup(_):
        for i in range(3):
            boss.execute_command("move", f"cup{i}")

    @boss.handler("fetch_printout", cls="goal")
    def fetch_printout(_):
        for i in range(2):
            boss.execute_command("move", f"printer{i}")

    @boss.handler("warm", cls="goal")
    def warm(_):
        boss.execute_command("move", "warmup")

    @boss.decision("robot")
    def choose(req):
        cands = req["candidates"]
        pri = {"fetch_printout": 2, "collect_cup": 1}
        best = max(cands, key=lambda c: pri.get(c.get("root_name"), 0))
        for c in cands:
            if c is not best and c.get("root_name") == "collect_cup":
                boss.suspend(c["root"])
                decisions.append("suspended cup")
        decisions.append(f"chose {best['root_name']}")
        return best["id"], f"{best['root_name']} has the higher priority"

    boss.connect()
    user = module_factory("user").connect()
    user.expand_goal("warm")
    procs.wait_for(lambda: "move warmup" in rec.names(), 10, "warm-up")
    roots["cup"] = user.expand_goal("collect_cup")
    roots["printer"] = user.expand_goal("fetch_printout")
    assert user.wait(roots["printer"], timeout=20)["state"] == "achieved"
    assert "chose fetch_printout" in decisions and "suspended cup" in decisions
    assert user.tree(roots["cup"])[0]["state"] == "suspended"
    assert not any(x.startswith("move cup") for x in rec.names())
    expl = user.explain(user.tree(roots["printer"])[0]["children"][0]["id"])
    assert any("decision" in line for line in expl["explanation"])
    user.resume(roots["cup"])
    assert user.wait(roots["cup"], timeout=20)["state"] == "achieved"
    moves = [x for x in rec.names() if x.startswith("move")]
    assert moves == ["move warmup", "move printer0", "move printer1", "move cup0", "move cup1", "move cup2"]
    from tca.router.msglog import read_log
    procs.wait_for(lambda: any(r["class"] == "decision" and r["outcome"] == "chose"
                               for r in read_log(str(central.db))), 5, "the decision in the log")


def test_sequential_planning_and_monitor_ends_with_its_node(central, module_factory):
    rec = Recorder()
    make_robot(module_factory, rec, move_time=0.05)
    planner = module_factory("planner", capacity=2)  # two goal handlers may run at once
    sensor = module_factory("sensor")

    @sensor.handler("never", reply_format="boolean")
    def never(_):
        return False

    @sensor.handler("noop", cls="goal")
    def noop(_):
        pass

    sensor.connect()

    @planner.handler("trip", cls="goal")
    def trip(_):
        planner.interval_monitor("never", ("goal", "noop"), period=0.05, label="watch")
        planner.expand_goal("leg", "a", sequential_planning=False)
        planner.expand_goal("leg", "b")

    @planner.handler("legs", cls="goal")
    def legs(_):
        planner.expand_goal("leg", "x")
        planner.expand_goal("leg", "y")

    @planner.handler("leg", cls="goal", format="string")
    def leg(name):
        rec(f"plan {name} start")
        time.sleep(0.15)
        planner.execute_command("move", name)
        rec(f"plan {name} end")

    planner.connect()
    user = module_factory("user").connect()
    root = user.expand_goal("trip")
    assert user.wait(root, timeout=20)["state"] == "achieved"
    n = rec.names()
    assert n.index("plan b start") < n.index("plan a end")  # planning runs concurrently by default
    mon = next(c for c in user.tree(root)[0]["children"] if c["label"] == "watch")
    assert mon["class"] == "monitor" and mon["state"] == "achieved"  # ended with its node
    rec.events.clear()
    root2 = user.expand_goal("legs", sequential_planning=True)
    assert user.wait(root2, timeout=20)["state"] == "achieved"
    n = rec.names()
    assert n.index("plan y start") > n.index("plan x end")  # one after another


def test_monitor_detects_blockage_reflex_reports_failure_and_handler_patches(central, module_factory):
    """A polling monitor under a drive goal sees the path blocked; the robot's reflex has
    already stopped, so a module reports the failure; the failure handler patches in a
    detour goal."""
    rec = Recorder()
    world = {"blocked": False}
    robot = module_factory("robot", capacity=3)  # it answers queries while it drives

    @robot.handler("path_blocked", reply_format="boolean")
    def path_blocked(_):
        return world["blocked"]

    @robot.handler("halt_and_report", cls="inform", format="string")
    def halt_and_report(_):
        rec("reflex halt")  # the motors stop at once; then central hears of it
        robot.fail_node(world["driving"], "obstacle on the path", {"at": 1.5})

    @robot.handler("drive", cls="command", format="string")
    def drive(where, ctx):
        rec(f"drive {where} start")
        world["driving"] = ctx.node
        world["blocked"] = where == "straight"
        end = time.monotonic() + 2.0
        while time.monotonic() < end and not ctx.killed.is_set():
            time.sleep(0.01)
        rec(f"drive {where} {'stopped' if ctx.killed.is_set() else 'end'}")

    @robot.handler("detour", cls="goal")
    def detour(_):
        world["blocked"] = False
        robot.execute_command("drive", "around")

    robot.connect()
    planner = module_factory("planner")

    @planner.handler("go_to_door", cls="goal")
    def go_to_door(_, ctx):
        planner.interval_monitor("path_blocked", ("inform", "halt_and_report", "x"), period=0.05, max_fires=1)
        planner.execute_command("drive", "straight")

    @planner.on_failure("go_to_door")
    def on_fail(f):
        rec(f"failure {f['reason']}")
        return {"action": "patch", "name": "detour", "class": "goal"}

    planner.connect()
    user = module_factory("user").connect()
    outer = module_factory("outer")

    @outer.handler("errand", cls="goal")
    def errand(_):
        outer.expand_goal("go_to_door")

    outer.connect()
    root = user.expand_goal("errand")
    assert user.wait(root, timeout=20)["state"] == "achieved"
    n = rec.names()
    assert "reflex halt" in n and "failure obstacle on the path" in n
    assert "drive straight stopped" in n and "drive around end" in n
    door = user.tree(root)[0]["children"][0]
    assert door["name"] == "go_to_door" and door["state"] == "achieved"
    kids = {c["name"]: c for c in door["children"]}
    assert kids["drive"]["state"] == "failed" and kids["detour"]["state"] == "achieved"  # patched in its place


def test_demon_monitor_hooks_and_kill_cleanup(central, module_factory):
    rec = Recorder()
    sensor = module_factory("sensor")

    @sensor.handler("bump.setup", cls="inform", format="string")
    def setup(doc):
        rec(f"setup {json.loads(doc)['label']}")
        sensor_state["monitor"] = json.loads(doc)["monitor"]

    @sensor.handler("bump.cancel", cls="inform", format="string")
    def cancel(doc):
        rec(f"cancel {json.loads(doc)['label']}")

    @sensor.handler("back_off", cls="goal")
    def back_off(_):
        rec("back off")

    @sensor.handler("tidy", cls="inform", format="string")
    def tidy(what):
        rec(f"tidy {what}")

    @sensor.handler("work", cls="command")
    def work(_, ctx):
        while not ctx.killed.is_set():
            time.sleep(0.01)
        rec("work stopped")

    sensor_state: dict = {}
    sensor.connect()
    user = module_factory("user").connect()
    mon = user.demon_monitor(("goal", "back_off"), setup=("bump.setup",), cancel=("bump.cancel",),
                             max_fires=1, label="bumper")
    procs.wait_for(lambda: "setup bumper" in rec.names(), 10, "the demon's set-up")
    sensor.fire(sensor_state["monitor"])
    procs.wait_for(lambda: "back off" in rec.names() and "cancel bumper" in rec.names(), 10, "fire and cancel")
    assert user.tree(mon)[0]["state"] == "achieved"
    # a monitor with a duration ends by itself
    m2 = user.demon_monitor(("goal", "back_off"), duration=0.2)
    procs.wait_for(lambda: user.tree(m2)[0]["state"] == "achieved", 5, "the duration to end the monitor")
    # kill runs the node's clean-up and tells its running handler
    job = user.execute_command("work", cleanup=("tidy", "the workbench"))
    procs.wait_for(lambda: user.tree(job)[0]["state"] == "active", 10, "work to run")
    user.kill(job)
    procs.wait_for(lambda: "tidy the workbench" in rec.names() and "work stopped" in rec.names(), 10,
                   "clean-up and stop")


def test_top_level_monitor_outlives_the_goals_it_fires(central, module_factory):
    rec = Recorder()
    sensor = module_factory("sensor")

    @sensor.handler("recharge", cls="goal")
    def recharge(_):
        rec("recharge")

    sensor.connect()
    user = module_factory("user").connect()
    user.bb.set("hero.battery", 0.9)
    mon = user.expr_monitor("hero.battery < 0.2", ("goal", "recharge"), max_fires=2)
    user.bb.set("hero.battery", 0.1)
    procs.wait_for(lambda: rec.names().count("recharge") == 1, 10, "the first fire")
    procs.wait_for(lambda: user.tree(mon)[0]["children"][0]["state"] == "achieved", 10, "its goal")
    assert user.tree(mon)[0]["state"] == "active"  # still watching
    user.bb.set("hero.battery", 0.5)
    user.bb.set("hero.battery", 0.05)
    procs.wait_for(lambda: rec.names().count("recharge") == 2, 10, "the second fire")
    procs.wait_for(lambda: user.tree(mon)[0]["state"] == "achieved", 10, "max fires reached")
