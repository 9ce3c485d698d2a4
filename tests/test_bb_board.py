"""The Blackboard facade: the public API end to end."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

import tca.blackboard.board as board_mod
from tca.blackboard import Blackboard, BlackboardError, Fact, Inconsistent, NotFound, ParseError


@pytest.fixture
def bb() -> Blackboard:
    with Blackboard(":memory:") as b:
        yield b


def rows_in(b: Blackboard, table: str) -> int:
    return b.sql(f"SELECT COUNT(*) AS n FROM {table}")[0]["n"]


# -- the example of the API -------------------------------------------------------------
def test_api_example(tmp_path: Path) -> None:
    with Blackboard(str(tmp_path / "state.db")) as bb:
        f = bb.set("rover.speed", 0.3, writer="planner")
        assert isinstance(f, Fact) and (f.key, f.value, f.version, f.writer) == ("rover.speed", 0.3, 1, "planner")
        cid = bb.constrain("rover.speed <= 0.5", writer="planner")
        assert cid == "c1"
        with pytest.raises(Inconsistent) as info:
            bb.set("rover.speed", 0.9)
        err = info.value
        assert str(err) == "refused: setting rover.speed = 0.9 conflicts with c1 'rover.speed <= 0.5' (owner planner)"
        assert {"type": "fact", "key": "rover.speed", "value": 0.9, "writer": "api", "proposed": True} in err.conflict
        assert {"type": "constraint", "id": "c1", "expr": "rover.speed <= 0.5", "owner": "planner"} in err.conflict
        assert bb.get("rover.speed").value == 0.3
        assert bb.bounds("rover.speed") == (0.3, 0.3)
        bb.delete("rover.speed")
        assert bb.bounds("rover.speed") == (None, 0.5)  # free again
        with pytest.raises(NotFound):
            bb.get("rover.speed")
        bb.retract(cid)
        with pytest.raises(NotFound):
            bb.retract(cid)
        assert bb.set("rover.speed", 0.9).version == 3  # versions continue after a delete


def test_refusal_changes_nothing(bb: Blackboard) -> None:
    bb.set("a.x", 1.0)
    bb.constrain("a.x + a.y <= 4")
    bb.set("a.y", 2.0)
    events: list[dict] = []
    bb.watch("**", events.append)
    counts = (rows_in(bb, "history"), rows_in(bb, "constraints"), rows_in(bb, "constraint_history"))
    with pytest.raises(Inconsistent) as info:
        bb.set("a.y", 3.5)
    assert {c.get("id") or c.get("key") for c in info.value.conflict} == {"c1", "a.x", "a.y"}
    with pytest.raises(Inconsistent):
        bb.constrain("a.x >= 3", id="too_big")
    assert (rows_in(bb, "history"), rows_in(bb, "constraints"), rows_in(bb, "constraint_history")) == counts
    assert events == []
    assert bb.get("a.y").value == 2.0 and [c["id"] for c in bb.constraints()] == ["c1"]
    assert bb.bounds("a.y") == (2.0, 2.0)
    bb.delete("a.y")
    assert bb.bounds("a.y") == (None, 3.0)
    assert bb.constrain("a.y >= 0") == "c2"  # a refused proposal did not use up an id


# -- facts ------------------------------------------------------------------------------
def test_history_as_of_and_snapshot(bb: Blackboard) -> None:
    bb.set("r.x", 1, ts=100.0)
    bb.set("r.x", 2, ts=200.0, writer="w2")
    bb.set("r.y", "hello", ts=150.0)
    bb.delete("r.x", ts=300.0, writer="cleaner")
    hist = bb.history("r.x")
    assert [(f.value, f.version, f.ts, f.writer, f.deleted) for f in hist] == [
        (1, 1, 100.0, "api", False), (2, 2, 200.0, "w2", False), (None, 3, 300.0, "cleaner", True)]
    assert bb.history("never.written") == []
    assert bb.get("r.x", as_of=150.0).value == 1
    assert bb.get("r.x", as_of=250.0).value == 2
    with pytest.raises(NotFound):
        bb.get("r.x", as_of=50.0)
    with pytest.raises(NotFound):
        bb.get("r.x", as_of=350.0)
    assert {k: f.value for k, f in bb.snapshot(as_of=160.0).items()} == {"r.x": 1, "r.y": "hello"}
    assert {k: f.value for k, f in bb.snapshot(as_of=250.0).items()} == {"r.x": 2, "r.y": "hello"}
    assert {k: f.value for k, f in bb.snapshot().items()} == {"r.y": "hello"}


def test_value_types_and_keys(bb: Blackboard) -> None:
    assert bb.set("t.n", 3).type == "number"
    assert bb.set("t.b", True).type == "boolean"
    assert bb.set("t.s", "x").type == "string"
    f = bb.set("t.pose", {"x": 1.0, "y": [1, 2]}, format="pose2d")
    assert (f.type, f.format, bb.get("t.pose").value) == ("structured", "pose2d", {"x": 1.0, "y": [1, 2]})
    for bad in (None, float("nan"), object()):
        with pytest.raises(BlackboardError):
            bb.set("t.bad", bad)
    for key in ("", "a..b", ".a", "a b", "3abc", "start(", 7):
        with pytest.raises(BlackboardError):
            bb.set(key, 1)  # type: ignore[arg-type]
    with pytest.raises(BlackboardError):
        bb.set("start(g1)", "soon")  # a time point is a number of seconds
    assert bb.set("start(g1)", 12.0).value == 12.0
    assert bb.bounds("start(g1)") == (12.0, 12.0)


def test_linear_keys_need_numbers(bb: Blackboard) -> None:
    bb.constrain("arm.z >= 0", writer="safety")
    for bad in ("high", True, [1]):
        with pytest.raises(Inconsistent) as info:
            bb.set("arm.z", bad)
        assert "needs a number" in str(info.value)
        assert info.value.conflict[0]["proposed"] is True
    bb.set("arm.mode", "fast")
    with pytest.raises(Inconsistent) as info:
        bb.constrain("arm.mode <= 3")
    assert "arm.mode" in str(info.value) and "not a number" in str(info.value)
    with pytest.raises(BlackboardError):
        bb.bounds("arm.mode")
    assert bb.bounds("arm.z") == (0.0, None)


def test_membership(bb: Blackboard) -> None:
    bb.set("hero.door", "open")
    bb.constrain("hero.door in {open, closed}", id="door")
    with pytest.raises(Inconsistent) as info:
        bb.set("hero.door", "ajar")
    assert "door 'hero.door in {open, closed}'" in str(info.value)
    with pytest.raises(Inconsistent):
        bb.set("hero.door", 1)
    bb.set("hero.door", "closed")
    with pytest.raises(Inconsistent) as info:
        bb.constrain("hero.door in {open, locked}")  # the fact 'closed' is not in it
    assert {c.get("key") for c in info.value.conflict if c["type"] == "fact"} == {"hero.door"}
    bb.delete("hero.door")
    bb.constrain("hero.door in {open, locked}", id="second")
    with pytest.raises(Inconsistent) as info:
        bb.constrain("hero.door in {locked, broken}", id="third")  # door and third share nothing
    assert {c["id"] for c in info.value.conflict if c["type"] == "constraint"} == {"third", "door"}
    with pytest.raises(Inconsistent):
        bb.set("hero.door", "closed")  # not allowed by 'second'
    bb.set("hero.door", "open")
    with pytest.raises(Inconsistent):
        bb.constrain("hero.door <= 2")  # a number and a name at once


# -- constraints ------------------------------------------------------------------------
def test_constraints_listing_ids_and_parse_errors(bb: Blackboard) -> None:
    assert bb.constrain("0 <= hero.battery <= 1", writer="power") == "c1"
    assert bb.constrain("hero.battery >= 0.2", soft=3.0, id="keep_charge") == "keep_charge"
    with pytest.raises(BlackboardError):
        bb.constrain("hero.battery <= 1", id="keep_charge")
    with pytest.raises(BlackboardError):
        bb.constrain("hero.battery <= 1", soft=-1)
    listed = bb.constraints()
    assert [c["id"] for c in listed] == ["c1", "keep_charge"]
    assert set(listed[0]) >= {"id", "expr", "kind", "hard", "weight", "owner", "created", "expiry"}
    assert (listed[0]["kind"], listed[0]["hard"], listed[0]["owner"]) == ("linear", True, "power")
    assert (listed[1]["hard"], listed[1]["weight"]) == (False, 3.0)
    with pytest.raises(ParseError) as info:
        bb.constrain("hero.battery <= <= 1")
    assert info.value.position == 16 and "position 16" in str(info.value)
    with pytest.raises(ParseError) as info:
        bb.constrain("a.x * a.y <= 1")
    assert info.value.position == 4
    with pytest.raises(ParseError) as info:
        bb.query("hero.*", where="value <")
    assert info.value.position == 7
    assert bb.constrain("end(g1) <= start(g2)") == "c2"
    assert bb.constraints()[-1]["kind"] == "temporal"


def test_soft_constraints_never_refuse_and_solve(bb: Blackboard) -> None:
    bb.constrain("rover.speed <= 0.5", writer="safety")
    bb.constrain("rover.speed >= 0.8", soft=1.0, id="hurry", writer="planner")
    bb.constrain("rover.speed >= 0.1", soft=5.0, id="move")
    bb.set("rover.mode", "drive")
    bb.constrain("rover.mode in {idle}", soft=2.0, id="rest")
    res = bb.solve()
    assert res["status"] == "optimal"
    assert res["values"]["rover.speed"] == pytest.approx(0.5, abs=1e-4)
    v = {x["id"]: x for x in res["violations"]}
    assert set(v) == {"hurry", "rest"}
    assert v["hurry"]["amount"] == pytest.approx(0.3, abs=1e-4) and v["hurry"]["weight"] == 1.0
    assert v["hurry"]["expr"] == "rover.speed >= 0.8"
    assert res["objective"] == pytest.approx(0.3 ** 2 + 2.0, abs=1e-3)
    bb.set("rover.speed", 0.2)  # a fact is fixed in the solve
    res = bb.solve()
    assert res["values"]["rover.speed"] == 0.2
    assert {x["id"] for x in res["violations"]} == {"hurry", "rest"}


def test_solve_with_time_points(bb: Blackboard) -> None:
    bb.constrain("end(g1) - start(g1) in [5, 10]")
    bb.constrain("start(g1) >= 100")
    bb.constrain("end(g1) <= 104", soft=1.0, id="early")
    res = bb.solve()
    assert res["values"]["start(g1)"] == pytest.approx(100.0, abs=1e-3)
    assert res["values"]["end(g1)"] == pytest.approx(105.0, abs=1e-3)
    assert [x["id"] for x in res["violations"]] == ["early"]
    empty = Blackboard(":memory:")
    assert empty.solve() == {"status": "optimal", "values": {}, "violations": [], "objective": 0}


def test_temporal_through_the_board(bb: Blackboard) -> None:
    bb.constrain("end(g1) <= start(g2)", writer="planner")
    bb.constrain("end(g1) - start(g1) in [5, 10]")
    bb.constrain("start(g1) >= 100")
    assert bb.bounds("start(g2)") == (105.0, None)
    bb.set("start(g2)", 110.0, writer="clock")
    assert bb.windows() == {"start(g1)": (100.0, 105.0), "end(g1)": (105.0, 110.0), "start(g2)": (110.0, 110.0)}
    with pytest.raises(Inconsistent) as info:
        bb.set("start(g2)", 104.0)
    assert {c["id"] for c in info.value.conflict if c["type"] == "constraint"} == {"c1", "c2", "c3"}
    with pytest.raises(Inconsistent) as info:
        bb.constrain("start(g2) <= 106")
    assert any(c["type"] == "fact" and c["key"] == "start(g2)" and c["value"] == 110.0 for c in info.value.conflict)
    bb.set("end(other)", 5.0)  # a time point in no constraint: just a fact
    assert bb.windows()["end(other)"] == (5.0, 5.0)
    bb.delete("start(g2)")
    assert bb.bounds("start(g2)") == (105.0, None)
    assert bb.bounds("end(unknown)") == (None, None)


def test_linear_bounds(bb: Blackboard) -> None:
    bb.constrain("0 <= a.x <= 10")
    bb.constrain("a.x + a.y <= 4")
    assert bb.bounds("a.y") == (None, 4.0)
    bb.set("a.y", 1)
    assert bb.bounds("a.x") == (pytest.approx(0.0), pytest.approx(3.0))
    assert bb.bounds("a.free") == (None, None)


def test_expiry_is_lazy_and_recorded(bb: Blackboard, monkeypatch: pytest.MonkeyPatch) -> None:
    now = [1000.0]
    monkeypatch.setattr(board_mod, "_time", lambda: now[0])
    events: list[dict] = []
    bb.watch("rover.**", events.append)
    bb.constrain("rover.speed <= 0.5", expiry=1010.0, id="slow_zone")
    with pytest.raises(Inconsistent):
        bb.set("rover.speed", 0.9)
    now[0] = 1011.0
    bb.set("rover.speed", 0.9)  # the constraint expired just before this write
    assert bb.constraints() == []
    log = bb.constraint_log()
    assert [(r["id"], r["op"]) for r in log] == [("slow_zone", "add"), ("slow_zone", "expire")]
    assert [e["op"] for e in events] == ["constrain", "retract", "set"]
    assert events[1]["reason"] == "expired"


# -- queries and watches -----------------------------------------------------------------
def test_query_patterns_and_filters(bb: Blackboard) -> None:
    for key, value in [("hero.cup.1", 0.1), ("hero.cup.2", 0.5), ("hero.cup.2.lid", 0.05), ("hero", 1),
                       ("hero.arm.joint.3", -0.1), ("rover.leg.3.foot.z", 0.15), ("rover.name", "r1")]:
        bb.set(key, value)
    keys = lambda facts: [f.key for f in facts]  # noqa: E731
    assert keys(bb.query("hero.cup.*")) == ["hero.cup.1", "hero.cup.2"]
    assert keys(bb.query("hero.cup.*", where="value < 0.2")) == ["hero.cup.1"]
    assert keys(bb.query("hero.**")) == ["hero", "hero.arm.joint.3", "hero.cup.1", "hero.cup.2", "hero.cup.2.lid"]
    assert keys(bb.query("**.lid")) == ["hero.cup.2.lid"]
    assert keys(bb.query("*.leg.*.foot.z")) == ["rover.leg.3.foot.z"]
    assert keys(bb.query("rover.**", where="value < 0.2 and value > 0")) == ["rover.leg.3.foot.z"]
    assert keys(bb.query("rover.name")) == ["rover.name"]
    assert keys(bb.query("hero.cup.?")) == []
    assert keys(bb.query("hero.*.joint.*", where='value == "x" or value < 0')) == ["hero.arm.joint.3"]
    assert len(bb.query("**")) == 7
    with pytest.raises(ParseError):
        bb.query("hero..cup")


def test_watch_events(bb: Blackboard) -> None:
    events: list[dict[str, Any]] = []
    everything: list[dict[str, Any]] = []
    w = bb.watch("rover.**", events.append)
    bb.watch("**", everything.append)
    bb.watch("rover.speed", lambda e: 1 / 0)  # a failing callback does not break writes
    bb.set("rover.speed", 0.3, writer="planner")
    bb.set("hero.x", 1)
    cid = bb.constrain("rover.speed <= 0.5")
    with pytest.raises(Inconsistent):
        bb.set("rover.speed", 0.9)
    bb.retract(cid)
    bb.delete("rover.speed")
    assert [e["op"] for e in events] == ["set", "constrain", "retract", "delete"]
    assert events[0]["key"] == "rover.speed" and events[0]["fact"]["value"] == 0.3
    assert events[0]["fact"]["writer"] == "planner"
    assert events[1]["id"] == cid and events[1]["constraint"]["expr"] == "rover.speed <= 0.5"
    assert events[2]["reason"] == "retracted"
    assert events[3]["fact"]["deleted"] is True
    assert len(everything) == 5
    w.cancel()
    assert not w.active
    bb.set("rover.speed", 0.1)
    assert len(events) == 4


# -- transactions ------------------------------------------------------------------------
def test_atomic_commits_together_and_rolls_back(bb: Blackboard) -> None:
    events: list[dict] = []
    bb.watch("**", events.append)
    bb.set("a.x", 1.0)
    with bb.atomic():
        bb.set("a.x", 2.0)
        bb.set("a.y", 3.0)
        cid = bb.constrain("a.x + a.y <= 5")
        assert events[-1]["op"] == "set" and len(events) == 1  # events wait for the commit
    assert [e["op"] for e in events] == ["set", "set", "set", "constrain"]
    history = rows_in(bb, "history")
    with pytest.raises(RuntimeError):
        with bb.atomic():
            bb.retract(cid)
            bb.set("a.x", 10.0)  # allowed inside: the constraint is gone
            bb.delete("a.y")
            bb.constrain("a.x >= 9", id="big")
            raise RuntimeError("abort")
    assert len(events) == 4
    assert rows_in(bb, "history") == history
    assert (bb.get("a.x").value, bb.get("a.y").value) == (2.0, 3.0)
    assert [c["id"] for c in bb.constraints()] == [cid]
    with pytest.raises(Inconsistent):
        bb.set("a.x", 2.5)  # the engines were restored too
    with bb.atomic():
        bb.set("a.z", 1)
        with pytest.raises(ValueError):
            with bb.atomic():  # a nested block undoes only itself
                bb.set("a.w", 1)
                raise ValueError
        with pytest.raises(Inconsistent):
            bb.set("a.x", 4.0)  # a refusal inside a block changes nothing and the block goes on
    assert "a.z" in bb.snapshot() and "a.w" not in bb.snapshot()
    assert [e["key"] for e in events[4:]] == ["a.z"]


# -- files -------------------------------------------------------------------------------
def test_persistence_across_reopen(tmp_path: Path) -> None:
    path = str(tmp_path / "p.db")
    with Blackboard(path) as bb:
        bb.set("rover.speed", 0.3, writer="planner", ts=10.0)
        bb.set("rover.pose", {"x": 1, "y": 2}, format="pose", ts=11.0)
        bb.constrain("rover.speed <= 0.5", writer="planner")
        bb.constrain("rover.speed >= 0.4", soft=2.0, id="quick")
        bb.constrain("end(g1) - start(g1) in [5, 10]")
        bb.set("start(g1)", 100.0, ts=12.0)
        bb.constrain("rover.mode in {a, b}")
        c4 = bb.constrain("rover.x >= 0")
        bb.retract(c4)
        before = (bb.snapshot(), bb.constraints(), bb.windows(), bb.history("rover.speed"))
    with Blackboard(path) as bb:
        assert (bb.snapshot(), bb.constraints(), bb.windows(), bb.history("rover.speed")) == before
        with pytest.raises(Inconsistent):
            bb.set("rover.speed", 0.9)  # the engines were rebuilt
        with pytest.raises(Inconsistent):
            bb.set("end(g1)", 120.0)
        with pytest.raises(Inconsistent):
            bb.set("rover.mode", "c")
        assert c4 == "c4" and bb.constrain("rover.y >= 0") == "c5"  # the retracted c4 is not reused
        assert bb.set("rover.speed", 0.35).version == 2


def test_readonly_mode(tmp_path: Path) -> None:
    path = str(tmp_path / "ro.db")
    with pytest.raises(NotFound):
        Blackboard(path, readonly=True)
    writer = Blackboard(path)
    writer.set("a.x", 1.0)
    writer.constrain("a.x <= 2")
    ro = Blackboard(path, readonly=True)
    assert ro.get("a.x").value == 1.0 and len(ro.constraints()) == 1
    for write in (lambda: ro.set("a.x", 2.0), lambda: ro.delete("a.x"), lambda: ro.constrain("a.y <= 1"),
                  lambda: ro.retract("c1")):
        with pytest.raises(BlackboardError, match="read-only"):
            write()
    with pytest.raises(BlackboardError):
        with ro.atomic():
            pass
    writer.set("a.x", 1.5)  # the reader follows the writer
    writer.set("a.y", 7)
    assert ro.get("a.x").value == 1.5 and ro.get("a.y").value == 7
    assert ro.bounds("a.x") == (1.5, 1.5)
    assert ro.sql("SELECT COUNT(*) AS n FROM facts") == [{"n": 2}]
    ro.close()
    writer.close()
    with pytest.raises(BlackboardError):
        writer.set("a.x", 1.0)


@pytest.mark.parametrize("memory", [False, True])
def test_sql_refuses_writes(tmp_path: Path, memory: bool) -> None:
    bb = Blackboard(":memory:" if memory else str(tmp_path / "s.db"))
    bb.set("a.x", 1)
    assert bb.sql("SELECT key, version FROM facts") == [{"key": "a.x", "version": 1}]
    for bad in ["INSERT INTO facts (key, value, type, version, ts, writer) VALUES ('b', '1', 'number', 1, 0, 'x')",
                "UPDATE facts SET value = '5'", "DROP TABLE history", f"ATTACH '{tmp_path / 'x.db'}' AS x",
                "PRAGMA journal_mode = DELETE", "DELETE FROM constraints", "CREATE TABLE evil (a)"]:
        with pytest.raises(BlackboardError):
            bb.sql(bad)
    with pytest.raises(BlackboardError):
        bb.sql("SELECT 1; DELETE FROM facts")
    assert bb.get("a.x").value == 1 and bb.sql("SELECT value FROM facts") == [{"value": "1"}]
    bb.set("a.x", 2)
    assert bb.sql("SELECT value FROM facts") == [{"value": "2"}]
    bb.close()


def test_unconstrained_writes_are_fast(tmp_path: Path) -> None:
    with Blackboard(str(tmp_path / "fast.db")) as bb:
        bb.constrain("other.key <= 1")
        bb.set("fast.k", 0.0)
        n = 3000
        t0 = time.perf_counter()
        for i in range(n):
            bb.set("fast.k", float(i))
        rate = n / (time.perf_counter() - t0)
    assert rate > 3000, rate  # loose: the machine may be busy; the bench measures properly


def test_package_import_is_light() -> None:
    code = ("import sys; from tca import blackboard; from tca.blackboard import Blackboard, Fact, Inconsistent, ParseError, "
            "NotFound, BlackboardError; b = Blackboard(); b.set('a.b', 1); b.constrain('end(x) <= 5'); "
            "print(sorted(m for m in ('cvxpy', 'highspy', 'osqp', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(Path(__file__).resolve().parents[1]))
    assert out.stdout.strip() == "[]"
    from tca import blackboard

    assert set(blackboard.__all__) == {"Blackboard", "Fact", "Inconsistent", "ParseError", "NotFound", "BlackboardError",
                                       "LimitExceeded", "ExpressionLimit", "InvalidArgument", "SolverFailed",
                                       "BoardAPI", "BoardWatch"}
