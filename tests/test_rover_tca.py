"""The rover through central: modules as processes, the task tree, blackboard limits, recovery."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from tca.sdk import Module
from tca.task_api import TreeNode

KEYS = ("distance_m", "steps", "falls", "collisions", "map_rmse_m", "ms_per_scan", "ms_per_map",
        "ms_per_plan", "wall_s", "wall_s_per_m", "guarded_stops", "ended", "terrain", "seed")


def _nodes(tree: dict) -> list[TreeNode]:
    return list(TreeNode.from_dict(tree).walk())


def test_map_window_round_trip() -> None:
    """The mapper ships changed cells; a replica built from the windows equals the map."""
    from tca.rover.elevation import ElevationMap
    from tca.rover.modules import apply_window, map_window

    src = ElevationMap((0.0, 2.0, -1.0, 1.0), resolution=0.05)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0.2, 1.0, 500), rng.uniform(-0.5, 0.5, 500), rng.normal(0, 0.01, 500)])
    src.fuse(pts, np.array([0.0, 0.0, 1.0]))
    rep = apply_window(None, map_window(src, 1, (0, src.shape[0], 0, src.shape[1])))
    rep.layers()
    src.fuse(pts + [0.5, 0.0, 0.0], np.array([0.5, 0.0, 1.0]))
    rep = apply_window(rep, map_window(src, 2, (0, src.shape[0], 10, 40)))
    assert rep.shape == src.shape and rep.origin == src.origin
    np.testing.assert_array_equal(rep.height, src.height)
    np.testing.assert_array_equal(rep.layers()["known"], src.layers()["known"])  # cached layers were dropped


def test_cli_parsers() -> None:
    from tca.tools import cli_rover

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    cli_rover.add_parsers(sub, lambda *a, **k: None)
    a = p.parse_args(["rover", "run", "--terrain", "rocky", "--seed", "2", "--distance", "1.5",
                      "--testbed", "single-leg", "--out", "x"])
    assert (a.terrain, a.seed, a.distance, a.testbed, a.out, a.connect) == ("rocky", 2, 1.5, "single-leg", "x", None)
    assert p.parse_args(["rover", "run"]).out == "out/rover"
    b = argparse.ArgumentParser().add_subparsers(dest="bench")
    cli_rover.add_bench(b)
    assert "terrain" in b.choices


def test_walk_through_central_recovers_from_guarded_stop(central, tmp_path) -> None:
    """1 m on flat through central, with a box (not in the map) put on a front leg's
    footfall: the guarded move stops, central hands the failure to the planner's
    on_failure handler, which retries the leg move with a new footfall."""
    from tca.blackboard import Inconsistent
    from tca.rover.tca_run import run_on_tca

    def setup(m: Module) -> None:
        assert m.query("rover.obstacle_on_swing", {"nlegs": 2, "legs": [0, 3], "half": [0.08, 0.08, 0.1]}) is True

    out = tmp_path / "run"
    m = run_on_tca("flat", 0, 1.0, "walker", out, progress=False, connect=central.address, setup=setup)
    saved = json.loads((out / "metrics.json").read_text())
    for key in KEYS:
        assert key in saved, key
    assert saved["falls"] == 0 and saved["ended"] == "distance reached", saved
    assert saved["distance_m"] >= 1.0 and saved["guarded_stops"] >= 1
    assert m["recoveries"].get("guarded_stop", 0) >= 1
    assert (out / "map.png").stat().st_size > 1000 and "map.png" in (out / "report.md").read_text()

    # the task tree: traverse -> monitors, survey, step goals -> commands and the body goal
    tree = json.loads((out / "tree.json").read_text())
    assert tree["name"] == "rover.traverse" and tree["state"] == "achieved"
    kids = tree["children"]
    monitors = {n["monitor"]["kind"]: n for n in kids if n["class"] == "monitor"}
    assert monitors["expr"]["monitor"]["condition"]["expr"] == "rover.body.tilt_deg > 15"
    assert monitors["demon"]["monitor"]["fires"] >= 1  # the reflex told central about the contact
    steps = [n for n in kids if n["name"] == "rover.step"]
    assert len(steps) >= 5
    for s in steps:
        if s["children"]:
            assert [c["name"] for c in s["children"]] == ["rover.scan", "rover.map", "rover.move_leg", "rover.body"]
            assert s["children"][0]["class"] == "command"
            assert [c["name"] for c in s["children"][3]["children"]] == ["rover.move_body"]
    # planning ran ahead: a step was expanded before the previous step was achieved
    assert any(b["intervals"]["planning"][0] < a["intervals"]["achievement"][1] for a, b in zip(steps, steps[1:], strict=False))
    retried = [n for n in _nodes(tree) if n["name"] == "rover.move_leg" and n["retries"] >= 1]
    assert retried and all(n["state"] == "achieved" for n in retried)

    with Module("probe", connect=central.address) as probe:
        why = probe.explain(retried[0]["id"])
        assert any("failure handler chose retry" in h["what"] for h in why["history"])
        facts = {f.key: f.value for f in probe.bb.query("rover.**")}
        for key in ("rover.body.pose", "rover.body.tilt_deg", "rover.step.margin", "rover.swing.clearance",
                    "rover.lift.margin", "rover.leg.contact", "rover.map.scans", "rover.map.hazards"):
            assert key in facts, key
        assert any(k.startswith("rover.leg.") and k.endswith(".reach") for k in facts)
        assert facts["rover.map.scans"] >= 8 + len(steps) - 1
        ids = {c["id"] for c in probe.bb.constraints()}
        assert {"rover_leg3_reach", "rover_swing_clearance", "rover_step_margin", "rover_lift_margin"} <= ids
        with pytest.raises(Inconsistent):  # the limits are the blackboard's: a bad choice is refused
            probe.bb.set("rover.step.margin", 0.01)
        with pytest.raises(Inconsistent):
            probe.bb.set("rover.leg.3.reach", 1.2)
