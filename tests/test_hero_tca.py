"""The Hero 2000 scenario run through central: the paper's beats in order (from trace.jsonl
and the task trees), invariants over a few generated variants, and the audit of a run from
its trace alone. (The sweep over many seeds is a command, `tca hero sweep`, not a test.)"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from tca.hero.audit import INVARIANTS, audit, audit_file
from tca.hero.tca_run import run_on_tca
from tca.task_api import TreeNode, walk_trees
from tca.tools.cli import main as tca_main

PAPER_BEATS = ["cups_spotted", "cup_goals_prioritized", "receptacle_path_preplanned", "cup_verified_by_sonar",
               "cup_picked", "cup_delivered", "printer_request", "cup_goal_suspended", "printer_monitored",
               "workstation_path_preplanned", "printout_picked", "obstacle_detected", "path_replanned",
               "battery_low_continue", "door_closed", "goals_reprioritized", "printout_set_down", "docked_charging"]
AFTER_CHARGING = ["cup_goal_resumed", "printout_delivered"]
RANDOM_SEEDS = [17, 5, 36, 18]
# 17: the cup-like red box the sonar rejects is the closest "cup", low under the sonar ring, and on
#     the way to both cups (it used to be driven into again and again: issue #15); 5 and 36: the same
#     kind of box, passed within millimetres before it was kept in the planning grid with a margin;
# 18: the printer request preempts cup 2 after its check, before its grasp; the grasp ran when the
#     goal resumed, with the robot on the charger (out of reach), and used to leave the goal blocked
#     as if the gripper were busy until the time limit


def _load(out: Path) -> dict[str, Any]:
    records = [json.loads(line) for line in (out / "trace.jsonl").read_text().splitlines()]
    return {"metrics": json.loads((out / "metrics.json").read_text()), "records": records,
            "tree": json.loads((out / "tree.json").read_text()), "out": out}


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("hero-paper")
    run_on_tca("paper", out=out, progress=False)  # limits from progress (stall, simulated time), not wall time
    return _load(out)


def _first(beats: list[str], name: str, start: int = 0) -> int:
    assert name in beats[start:], f"beat {name} missing after position {start} in {beats}"
    return beats.index(name, start)


def _roots(tree: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Top-level nodes by label, and the first of each kind (park, recharge) by kind."""
    out = {t["label"]: t for t in tree["trees"]}
    for t in tree["trees"]:
        out.setdefault(t["label"].rstrip("0123456789"), t)
    return out


def _history(tree: dict[str, Any], node: dict[str, Any]) -> list[str]:
    return [h["what"] for h in tree["explain"][str(node["id"])]["history"]]


def test_paper_beats_happen_in_order(paper: dict[str, Any]) -> None:
    recs = paper["records"]
    assert [r["time"] for r in recs] == sorted(r["time"] for r in recs)  # in simulated-time order
    beats = [r["beat"] for r in recs if r.get("beat")]
    assert beats == paper["metrics"]["beats"]
    pos = [_first(beats, b) for b in PAPER_BEATS]
    assert pos == sorted(pos), f"paper beats out of order: {beats}"
    # the detour and the battery check come after the obstacle, the set-down after the re-prioritization
    charged = pos[-1]
    resumed, delivered = (_first(beats, b, charged) for b in AFTER_CHARGING)
    assert beats.count("cup_delivered") == 2 and beats.index("cup_delivered", resumed) > resumed
    # which comes first after charging depends on the door: it reopened during the charge here,
    # so the printer goal (higher priority) is served before the suspended cup goal resumes
    door_open = next(r["time"] for r in recs if r["kind"] == "world" and r["data"]["kind"] == "door"
                     and r["data"]["args"]["open"])
    charge_end = next(r["time"] for r in recs if r["what"].startswith("recharge") and "achieved" in r["what"])
    assert door_open < charge_end and delivered < resumed
    # every beat is a record with its module, what was decided and why
    for r in recs:
        if r.get("beat"):
            assert r["module"].startswith("hero.") and r["what"] and "time" in r and "why" in r


def test_paper_decisions_and_facts_behind_the_beats(paper: dict[str, Any]) -> None:
    recs = paper["records"]
    by_beat = {r["beat"]: r for r in reversed(recs) if r.get("beat")}
    prio = by_beat["cup_goals_prioritized"]
    ranks = prio["data"]["ranks"]
    assert prio["data"]["chosen"] == min(ranks, key=lambda k: ranks[k][1]) == "cup1"  # the closer cup first
    cont = next(r for r in recs if r.get("beat") == "battery_low_continue")
    assert cont["data"]["suffices"] and cont["data"]["need"] + 0.1 <= cont["data"]["charge"]
    assert cont["data"]["may_use"] == pytest.approx(cont["data"]["charge"] - 0.1, abs=1e-6)
    rep = by_beat["goals_reprioritized"]
    assert "door" in rep["why"] and rep["data"]["suffices"] is False  # recharge first
    replanned = next(r for r in recs if r.get("beat") == "path_replanned")
    assert replanned["module"] == "hero.navigation" and replanned["time"] >= by_beat["obstacle_detected"]["time"]


def test_paper_task_trees(paper: dict[str, Any]) -> None:
    tree = paper["tree"]
    roots = _roots(tree)
    for label in ("cup1", "cup2", "printer1", "recharge", "park"):
        assert label in roots, sorted(roots)
    assert roots["cup1"]["state"] == roots["cup2"]["state"] == roots["printer1"]["state"] == "achieved"
    # the printer goal was formed after the first cup was in the bin, and achieved before cup 2
    iv = {k: roots[k]["intervals"]["achievement"] for k in ("cup1", "cup2", "printer1")}
    assert iv["cup1"][1] <= roots["printer1"]["created"] and iv["printer1"][1] <= iv["cup2"][1]
    # cup 2: suspended first by the decision, resumed, suspended for the printer, resumed after it
    hist = _history(tree, roots["cup2"])
    assert hist.count("suspended") >= 2 and hist.count("resumed") >= 2
    # the printer goal was suspended and re-expanded when the door closed
    assert roots["printer1"]["retries"] >= 1 and "suspended" in _history(tree, roots["printer1"])
    assert [c["name"] for c in roots["cup1"]["children"]] == ["hero.face", "hero.goto", "hero.verify", "hero.pick",
                                                             "hero.goto", "hero.place"]
    # the decision that ordered the cups is on record at the node central chose
    chosen = [v for v in tree["explain"].values() if any("decision" in line for line in v.get("explanation", []))]
    assert chosen and any("closer cup first" in line for v in chosen for line in v["explanation"])
    # the printer was watched by an interval monitor, the battery by an expression monitor
    names = {(n.name, n.cls) for n in walk_trees([TreeNode.from_dict(t) for t in tree["trees"]])}
    assert ("monitor.interval", "monitor") in names and ("monitor.expr", "monitor") in names
    assert ("hero.nav.check", "command") in names and ("hero.charge", "command") in names


def test_paper_outputs_and_metrics(paper: dict[str, Any]) -> None:
    m = paper["metrics"]
    assert m["done"] and m["cups_delivered"] == m["cups_total"] == 2 and m["printout_delivered"]
    assert m["collisions"] == 0 and m["contacts"] == 0 and 0.0 < m["battery_min"] < 0.25
    assert m["priority_violations"] == []
    assert m["audit"]["ok"], m["audit"]
    png = (paper["out"] / "paths.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_paper_trace_audits_from_the_trace_alone(paper: dict[str, Any]) -> None:
    recs = paper["records"]
    r = audit_file(paper["out"] / "trace.jsonl")
    assert r["ok"] and set(r["invariants"]) == set(INVARIANTS), r["failures"]
    f = r["figures"]
    assert f["cups_delivered"] == f["cups_total"] == 2 and f["printout_delivered"] and f["collisions"] == 0
    assert f["unfinished_nodes"] == [] and f["task_nodes"] > 50 and f["pose_gap_max_s"] == pytest.approx(0.1)
    assert 0.0 < f["min_clearance_m"] < 0.5 and f["battery_min"] == pytest.approx(paper["metrics"]["battery_min"],
                                                                                  abs=1e-3)
    # the robot's pose at 10 Hz of simulated time, from t = 0 to the end
    poses = [q for q in recs if q["kind"] == "pose"]
    assert poses[0]["time"] == 0.0 and len(poses) == pytest.approx(paper["metrics"]["sim_time_s"] * 10, abs=2)
    assert {"x", "y", "theta", "battery", "holding"} <= set(poses[0]["data"])
    assert any(q["data"]["holding"] == "paper" for q in poses) and any(q["data"]["holding"] == "cup" for q in poses)
    assert tca_main(["hero", "audit", str(paper["out"])]) == 0

    def tampered(change: Any) -> dict[str, Any]:
        rs = copy.deepcopy(recs)
        change(rs)
        return audit(rs)

    def move_cup(rs: list[dict[str, Any]]) -> None:
        final = next(q for q in rs if q["kind"] == "final")["data"]
        next(o for o in final["objects"] if o["kind"] == "cup").update(x=3.0, y=3.0)

    def collide(rs: list[dict[str, Any]]) -> None:
        rs.insert(50, {"time": 5.0, "module": "hero.sim", "kind": "contact", "what": "", "why": "", "data": {
            "t": 5.0, "body": 3, "kind": "wall", "x": 0.0, "y": 1.0, "distance": -0.01, "collision": True}})

    def into_the_wall(rs: list[dict[str, Any]]) -> None:
        next(q for q in rs if q["kind"] == "pose" and q["time"] > 30)["data"].update(x=0.1, y=3.0)

    def pending_node(rs: list[dict[str, Any]]) -> None:
        nodes = next(q for q in rs if q["kind"] == "tasks")["data"]["nodes"]
        next(n for n in nodes if n[4] == "command")[5] = "pending"

    def gap(rs: list[dict[str, Any]]) -> None:
        k = next(i for i, q in enumerate(rs) if q["kind"] == "pose" and q["time"] > 40)
        del rs[k:k + 3]

    def not_done(rs: list[dict[str, Any]]) -> None:
        next(q for q in rs if q["kind"] == "end")["data"].update(done=False, reason="stalled")

    for change, name in ((move_cup, "cups_delivered"), (collide, "no_collision"), (into_the_wall, "no_collision"),
                         (pending_node, "no_unfinished_nodes"), (gap, "poses_complete"), (not_done, "finished")):
        bad = tampered(change)
        assert not bad["ok"] and not bad["invariants"][name], (name, bad["failures"])
        assert [k for k, v in bad["invariants"].items() if not v] == [name]


@pytest.mark.parametrize("seed", RANDOM_SEEDS)
def test_random_variants_keep_the_invariants(seed: int, tmp_path: Path) -> None:
    m = run_on_tca("random", seed=seed, out=tmp_path, progress=False)
    run = _load(tmp_path)
    recs = run["records"]
    assert m["audit"]["ok"], m["audit"]["failures"]                 # recomputed from trace.jsonl alone
    assert m["done"], "the run did not finish"
    assert m["cups_delivered"] == m["cups_total"]                    # every cup delivered in the end
    assert m["battery_min"] > 0.0                                    # the battery never empty
    assert m["collisions"] == 0                                      # no collision
    assert m["printout_delivered"] == m["printer_requested"]
    # a higher-priority goal is served first: no cup goal started or resumed while the
    # printer goal could run, the closer cup chosen first, the printout before the cups it preempted
    assert m["priority_violations"] == []
    prio = next(r for r in recs if r.get("beat") == "cup_goals_prioritized")
    ranks = prio["data"]["ranks"]
    assert prio["data"]["chosen"] == min(ranks, key=lambda k: tuple(ranks[k]))
    for r in recs:  # every time a cup goal got the robot, the printer goal (if any) could not run
        if r["module"] == "hero.task" and r["kind"] == "decision" and r["what"].startswith("cup") \
                and (" starts" in r["what"] or " resumed" in r["what"]):
            printer = [v for v in r["data"]["agenda"].values() if v["kind"] == "printer"]
            assert all(v["blocked"] for v in printer), r
    beats = m["beats"]
    if "cup_goal_suspended" in beats:  # the printer request preempted a cup goal
        assert beats.index("printer_monitored") > beats.index("cup_goal_suspended")
    # what the sonar rejected stayed an obstacle for planning, with a margin: never near it again
    rejected = [r for r in recs if r["module"] == "hero.vision" and "kept as obstacle" in r["what"]]
    boxes = [r for r in recs if r["kind"] == "world" and r["data"]["kind"] == "add_distractor"]
    assert len(rejected) == len(boxes)
    if boxes:
        assert m["contacts"] == 0 and audit(recs)["figures"]["min_clearance_below_sonar_m"] >= 0.05


def test_a_grasp_out_of_reach_plans_the_goal_again() -> None:
    """Out of reach (the goal waited and the robot left) is not a busy gripper: the cup goal
    plans again from where the robot is, and only a full hand blocks it."""
    from types import SimpleNamespace

    from tca.hero.modules.sim import _grasp_failure
    from tca.hero.modules.task import Task
    from tca.hero.robot import GraspError

    far = _grasp_failure(SimpleNamespace(holding=None), GraspError("robot: body 15 is 3.96 m away, beyond reach 0.6 m"))
    full = _grasp_failure(SimpleNamespace(holding=7), GraspError("robot: already holding body 7, cannot grasp 9"))
    assert far == {"reach": True} and full == {"grasp": True, "holding": True}

    blocked: list[str] = []
    task = SimpleNamespace(roots={1: SimpleNamespace(kind="cup", label="cup2")}, trace=lambda *a, **k: None,
                           _block=lambda r, why, event: blocked.append(why))
    f = {"context": 1, "context_retries": 0, "reason": "robot: body 15 is 3.96 m away, beyond reach 0.6 m", "data": far}
    assert Task.root_failed(task, f)["action"] == "replan" and not blocked
    f = {**f, "reason": "robot: already holding body 7, cannot grasp 9", "data": full}
    assert Task.root_failed(task, f)["action"] == "replan" and blocked == ["the gripper holds a cup"]


def test_the_sonar_check_is_not_made_from_afar() -> None:
    """A cup check whose goal waited while the robot left is not a measure of the cup: it
    fails as out of reach (the goal plans again), not as 'not a cup'."""
    from types import SimpleNamespace

    from tca.hero.modules.manipulation import Manipulation
    from tca.errors import TaskFailed

    asked: list[str] = []
    part = SimpleNamespace(state=lambda: {"pose": [0.6, 4.5, 0.0]}, ask=lambda name, data=None: asked.append(name))
    with pytest.raises(TaskFailed) as e:
        Manipulation.verify(part, {"cup": 2, "x": 5.0, "y": 1.2})
    assert e.value.data == {"reach": True} and asked == []
