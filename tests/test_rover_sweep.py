"""`tca rover sweep`: the walker over a few seeds, its JSON, its exit status."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _tca(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], capture_output=True, text=True,
                          cwd=str(REPO), timeout=timeout)


def test_sweep_two_seeds_short_walk_json(tmp_path: Path) -> None:
    """Two seeds on rocky ground, 0.6 m each, two workers: both reach, no fall, and the
    JSON on stdout parses (no solver banner mixed in)."""
    r = _tca("rover", "sweep", "--terrain", "rocky", "--seeds", "2", "--first-seed", "3", "--distance", "0.6",
             "--jobs", "2", "--quiet", "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    d = json.loads(r.stdout)
    assert d["ok"] is True
    assert d["seeds"] == [3, 4]
    t = d["terrains"]["rocky"]
    assert t["runs"] == 2 and t["falls"] == 0 and t["reached"] == 2 and t["failed_seeds"] == []
    assert t["min_distance_m"] >= 0.6
    assert [m["seed"] for m in d["runs"]] == [3, 4]
    for m in d["runs"]:
        assert m["ended"] == "distance reached" and m["falls"] == 0
        assert 0.0 <= m["map_2sigma_share"] <= 1.0
    assert json.loads((tmp_path / "sweep.json").read_text())["ok"] is True
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["seed"] for x in lines) == [3, 4]


def test_sweep_failure_is_exit_1_and_listed(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """A run that falls (here a stand-in for the walk) makes the sweep fail: exit 1, and the
    seed is listed with how it ended."""
    import tca.rover.sweep as sw
    from tca.tools.cli_rover import cmd_sweep

    def fake_walk(terrain: str, seed: int, distance: float) -> dict:
        fell = seed == 1
        return {"terrain": terrain, "seed": seed, "distance_m": 0.3 if fell else distance,
                "falls": int(fell), "ended": "fall" if fell else "distance reached", "wall_s": 0.1}

    def fake_sweep(terrains, seeds, distance, jobs=1, on_done=None):  # noqa: ANN001, ANN202
        runs = [fake_walk(t, s, distance) for t in terrains for s in seeds]
        for m in runs:
            on_done and on_done(m)
        return sw.summarise(runs, list(terrains), list(seeds), distance, 1.0)

    monkeypatch.setattr(sw, "sweep", fake_sweep)
    args = argparse.Namespace(terrain=["steps"], seeds=3, first_seed=0, distance=2.0, jobs=1, out=None,
                              quiet=True, json=True)
    assert cmd_sweep(args) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["ok"] is False
    s = d["terrains"]["steps"]
    assert s["falls"] == 1 and s["reached"] == 2
    assert s["failed_seeds"] == [{"seed": 1, "ended": "fall", "distance_m": 0.3}]
    args.json = False
    assert cmd_sweep(args) == 1
    out = capsys.readouterr().out
    assert "1 falls" in out and "seed 1: fall" in out and "FAILED" in out


def test_sweep_bad_arguments_exit_2() -> None:
    r = _tca("rover", "sweep", "--seeds", "0", "--json", timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    r = _tca("bench", "rover-sweep", "--help", timeout=60)
    assert r.returncode == 0 and "--seeds" in r.stdout
