"""Every blackboard request does bounded work and is refused over a limit with a typed error.

Issue #14 ("no module can freeze central"), the blackboard's part: each attack found
against central's board is refused quickly with the right error (and the board answers
normally afterwards), at the library level, ``":memory:"`` or a file. The time bounds are
generous (the machine is shared); the limits themselves are in :mod:`blackboard.limits`.
"""
from __future__ import annotations

import math
import random
import re
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

import tca.blackboard.board as board_mod
import tca.blackboard.linear as linear_mod
import tca.blackboard.soft as soft_mod
from tca.blackboard import (
    Blackboard,
    BlackboardError,
    ExpressionLimit,
    Inconsistent,
    InvalidArgument,
    LimitExceeded,
    NotFound,
    ParseError,
    SolverFailed,
)
from tca.blackboard import limits
from tca.blackboard.board import compile_pattern
from tca.blackboard.expr import parse_constraint, parse_filter

QUICK = 0.5  # seconds: a refusal that costs nothing, on a busy 2-core machine


@pytest.fixture
def bb() -> Iterator[Blackboard]:
    b = Blackboard(":memory:")
    try:
        yield b
    finally:
        b.close()


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """``(result or the exception raised, seconds)``."""
    t0 = time.perf_counter()
    try:
        out: Any = fn()
    except Exception as exc:  # noqa: BLE001 - the caller checks what it is
        out = exc
    return out, time.perf_counter() - t0


def refused(fn: Callable[[], Any], kind: type[BaseException], within: float = QUICK, limit: str | None = None,
            match: str | None = None) -> BaseException:
    """``fn()`` raises ``kind`` within ``within`` seconds; its message names ``limit``."""
    out, dt = timed(fn)
    assert isinstance(out, kind), f"wanted {kind.__name__}, got {out!r}"
    assert dt < within, f"{kind.__name__} took {dt:.3f} s (> {within} s): {out}"
    if limit is not None:
        assert limit in str(out), str(out)
        assert isinstance(out, LimitExceeded) and out.limit == limit, (out, getattr(out, "limit", None))
    if match is not None:
        assert re.search(match, str(out)), str(out)
    return out


def still_works(b: Blackboard) -> None:
    """The board answers normal requests after an attack."""
    b.set("ok.speed", 0.25, writer="after")
    assert b.get("ok.speed").value == 0.25
    cid = b.constrain("0 <= ok.speed <= 1", writer="after")
    assert b.bounds("ok.speed") == (0.25, 0.25)
    with pytest.raises(Inconsistent):
        b.set("ok.speed", 2.0)
    assert [f.key for f in b.query("ok.*")] == ["ok.speed"]
    b.retract(cid)


# -- 1. key patterns ---------------------------------------------------------------------------
def _regex_pattern(pattern: str) -> Callable[[str], bool]:
    """The matcher the board had before (a regex): the reference semantics, for small inputs."""
    parts = []
    for chunk in pattern.split("."):
        if "*" not in chunk:
            parts.append(r"\." + re.escape(chunk))
        elif chunk == "**":
            parts.append(r"(?:\.[^.]+)*")
        elif chunk == "*":
            parts.append(r"\.[^.]+")
        else:
            parts.append(r"\." + r"[^.]*".join(re.escape(p) for p in chunk.split("*")))
    if "*" not in pattern:
        return pattern.__eq__
    rx = re.compile("".join(parts))
    return lambda key: rx.fullmatch("." + key) is not None


def test_backtracking_patterns_answer_at_once(bb: Blackboard) -> None:
    for n in (30, 60):
        bb.set("hero.battery." + "a" * n, n)
    bb.set("deep." + ".".join(f"c{i}" for i in range(30)), 1)
    attack = "hero.battery.*a*a*a*a*a*a*a*a*a*a*a*a*c"  # minutes with the regex
    assert len(attack) == 39
    out, dt = timed(lambda: bb.query(attack))
    assert out == [] and dt < QUICK, (out, dt)
    out, dt = timed(lambda: bb.query("deep." + ".".join(["**"] * 16) + ".zz"))
    assert out == [] and dt < QUICK, (out, dt)
    out, dt = timed(lambda: bb.query("hero.battery.*a*a*a*"))
    assert [f.key for f in out] == ["hero.battery." + "a" * 30, "hero.battery." + "a" * 60] and dt < QUICK
    refused(lambda: bb.query("hero.battery." + "*a" * 2000 + "*c"), ExpressionLimit, limit="MAX_PATTERN_LENGTH")
    refused(lambda: bb.query(".".join(["**"] * 200) + ".zz"), ExpressionLimit, limit="MAX_PATTERN_LENGTH")
    refused(lambda: bb.query(".".join(["*"] * 40)), ExpressionLimit, limit="MAX_PATTERN_CHUNKS")
    e = refused(lambda: bb.watch("x." * 200 + "y", lambda ev: None), ParseError)
    assert isinstance(e, LimitExceeded)
    still_works(bb)


def test_pattern_semantics_match_the_regex_reference() -> None:
    rng = random.Random(14)

    def key_chunk() -> str:
        return "".join(rng.choice("ab") for _ in range(rng.randint(1, 4)))

    def pattern_chunk() -> str:
        r = rng.random()
        if r < 0.2:
            return "*"
        if r < 0.4:
            return "**"
        if r < 0.7:
            return key_chunk()
        c = "".join(rng.choice("ab*") for _ in range(rng.randint(1, 5)))
        while "**" in c:
            c = c.replace("**", "*")
        return c

    for _ in range(4000):
        p = ".".join(pattern_chunk() for _ in range(rng.randint(1, 5)))
        k = ".".join(key_chunk() for _ in range(rng.randint(1, 6)))
        assert compile_pattern(p)(k) == _regex_pattern(p)(k), (p, k)
    # the documented cases
    m = compile_pattern("rover.**")
    assert m("rover") and m("rover.leg.3") and not m("roverx")
    assert compile_pattern("start(*)")("start(g1)") and not compile_pattern("start(*)")("end(g1)")
    assert compile_pattern("*.leg*")("rover.leg3") and not compile_pattern("*.leg*")("rover.arm")
    assert compile_pattern("a.**.b.**.c")("a.b.c") and compile_pattern("a.**.b.**.c")("a.x.b.y.z.c")
    assert not compile_pattern("a.**.b.**.c")("a.c.b")
    assert compile_pattern("hero.cup.?")("hero.cup.?") and not compile_pattern("hero.cup.?")("hero.cup.1")
    with pytest.raises(ParseError):
        compile_pattern("hero..cup")
    with pytest.raises(ParseError):
        compile_pattern("a**.b")
    with pytest.raises(InvalidArgument):
        compile_pattern({"a": 1})  # type: ignore[arg-type]


def test_keys_are_bounded(bb: Blackboard) -> None:
    long_key = "k." + "x" * limits.MAX_KEY_LENGTH
    refused(lambda: bb.set(long_key, 1), LimitExceeded, limit="MAX_KEY_LENGTH")
    ok_key = "k." + "x" * (limits.MAX_KEY_LENGTH - 2)
    bb.set(ok_key, 1)
    assert [f.key for f in bb.query("k.*")] == [ok_key]
    refused(lambda: bb.constrain(long_key + " <= 1"), ExpressionLimit, limit="MAX_KEY_LENGTH")
    refused(lambda: bb.set("k.y", 1, writer="w" * 1000), LimitExceeded, limit="MAX_NAME_LENGTH")
    refused(lambda: bb.constrain("k.y <= 1", id="c" * 1000), LimitExceeded, limit="MAX_NAME_LENGTH")
    # a wildcard pattern never matches a key over the limit (none can be written)
    assert not compile_pattern("k.*")("k." + "x" * 10_000)


# -- 2. constraint sizes and counts --------------------------------------------------------------
def test_huge_constraints_are_refused_at_once(bb: Blackboard) -> None:
    before = bb.constraints()
    wide = " + ".join(f"hero.battery.v{i}" for i in range(15_000)) + " <= 1"  # 179 KiB, 6 s before
    assert len(wide) > 170_000
    e = refused(lambda: bb.constrain(wide), ExpressionLimit, limit="MAX_EXPR_LENGTH")
    assert len(str(e)) < 1000  # the message quotes an excerpt, not the 179 KiB
    many = " + ".join(f"v{i}" for i in range(limits.MAX_CONSTRAINT_VARS + 1)) + " <= 1"
    e = refused(lambda: bb.constrain(many), ExpressionLimit, limit="MAX_CONSTRAINT_VARS")
    assert isinstance(e, ParseError) and e.position == many.index(f"v{limits.MAX_CONSTRAINT_VARS} ")
    refused(lambda: bb.constrain("x" + " + 1" * limits.MAX_EXPR_TOKENS + " <= 1"), ExpressionLimit,
            limit="MAX_EXPR_TOKENS")
    refused(lambda: bb.constrain("(" * 40 + "x" + ")" * 40 + " <= 1"), ExpressionLimit, limit="MAX_EXPR_DEPTH")
    refused(lambda: bb.constrain("-" * 40 + "x <= 1"), ExpressionLimit, limit="MAX_EXPR_DEPTH")
    refused(lambda: bb.constrain(" <= ".join(f"x{i}" for i in range(40))), ExpressionLimit,
            limit="MAX_CONSTRAINT_ROWS")
    big = "(" + " + ".join(f"v{i}" for i in range(200)) + ")"
    refused(lambda: bb.constrain(big + "*2" * 500 + " <= 1"), ExpressionLimit, limit="MAX_EXPR_TERMS")
    assert bb.constraints() == before
    still_works(bb)


def test_the_largest_accepted_constraint_is_cheap(bb: Blackboard) -> None:
    n = limits.MAX_CONSTRAINT_VARS
    expr = " + ".join(f"2.5*rover.leg.v{i}" for i in range(n)) + " >= 10"  # the witness (0) violates it
    assert len(expr) <= limits.MAX_EXPR_LENGTH
    out, dt = timed(lambda: parse_constraint(expr))
    assert len(out) == 1 and len(out[0].coeffs) == n and dt < QUICK, dt
    cid, dt = timed(lambda: bb.constrain(expr))
    assert isinstance(cid, str) and dt < QUICK, (cid, dt)
    lo, hi = bb.bounds("rover.leg.v0")
    assert lo is None and hi is None
    parens = "(" * 30 + "x" + ")" * 30 + " <= 1"  # deep but within MAX_EXPR_DEPTH
    assert bb.constrain(parens)


def test_filters_are_bounded(bb: Blackboard) -> None:
    bb.set("f.a", 0.1)
    refused(lambda: bb.query("f.*", where="value < 1 or " * 200 + "false"), ExpressionLimit,
            limit="MAX_FILTER_LENGTH")
    refused(lambda: bb.query("f.*", where="not " * 40 + "true"), ExpressionLimit, limit="MAX_EXPR_DEPTH")
    refused(lambda: parse_filter("(" * 40 + "value" + ")" * 40), ExpressionLimit, limit="MAX_EXPR_DEPTH")
    assert [f.key for f in bb.query("f.*", where="value < 0.2 and not (value > 1)")] == ["f.a"]


def test_constraint_counts_are_bounded(bb: Blackboard, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(board_mod, "MAX_CONSTRAINTS", 6)
    monkeypatch.setattr(board_mod, "MAX_CONSTRAINTS_PER_OWNER", 3)
    for i in range(3):
        bb.constrain(f"a.x{i} <= 1", writer="a")
    refused(lambda: bb.constrain("a.y <= 1", writer="a"), LimitExceeded, limit="MAX_CONSTRAINTS_PER_OWNER",
            match="retract")
    for i in range(3):
        bb.constrain(f"b.x{i} <= 1", writer="b")
    refused(lambda: bb.constrain("c.x <= 1", writer="c"), LimitExceeded, limit="MAX_CONSTRAINTS")
    bb.retract("c1", writer="a")  # room again, for c and for a
    assert bb.constrain("c.x <= 1", writer="c")
    bb.retract("c2")
    assert bb.constrain("a.y <= 1", writer="a")
    with bb.atomic():  # a rolled-back constraint gives its room back
        bb.retract("c3")
        bb.constrain("a.z <= 1", writer="a")
        with pytest.raises(LimitExceeded):
            bb.constrain("a.w <= 1", writer="a")
    assert len(bb.constraints()) == 6


def test_linear_components_are_bounded(bb: Blackboard) -> None:
    rng = random.Random(3)
    names = [f"w.v{i}" for i in range(300)]
    per = 250
    added = 0
    with pytest.raises(LimitExceeded) as info:
        for i in range(limits.MAX_COMPONENT_TERMS // per + 2):
            vs = rng.sample(names, per)
            bb.constrain(" + ".join(f"{rng.uniform(0.5, 2):.3f}*{v}" for v in vs) + " <= 100", id=f"big{i}")
            added += per
    assert info.value.limit == "MAX_COMPONENT_TERMS" and added <= limits.MAX_COMPONENT_TERMS
    refused(lambda: bb.constrain("w.v0 + w.v1 + " + " + ".join(names[2:per]) + " <= 7"), LimitExceeded,
            limit="MAX_COMPONENT_TERMS")
    assert bb.constrain("other.x + other.y <= 1")  # keys of their own: a component of their own
    for v in names[:20]:
        bb.set(v, 0.0)
    out, dt = timed(lambda: bb.bounds("w.v100"))
    assert isinstance(out, tuple) and dt < 2.0, (out, dt)
    still_works(bb)


def test_refusal_in_a_large_component_is_bounded(bb: Blackboard) -> None:
    """A write refused in a component at its size limit: the conflict search is bounded by
    CONFLICT_WORK_BUDGET (then the set may not be minimal, and the message says so)."""
    rng = random.Random(4)
    names = [f"w.v{i}" for i in range(300)]
    with bb.atomic():
        for _i in range(6):
            vs = rng.sample(names, 250)
            bb.constrain(" + ".join(f"{rng.uniform(0.5, 2):.3f}*{v}" for v in vs) + " <= 100")
        for v in names:
            bb.constrain(f"{v} >= -1")
    e = refused(lambda: bb.set("w.v7", 1e6), Inconsistent, within=5.0)
    assert any(c.get("proposed") for c in e.conflict)
    assert len(str(e)) < 10_000  # the sentence names the first items only
    assert "w.v7" not in bb.snapshot()  # nothing changed
    still_works(bb)


def test_solve_is_bounded(bb: Blackboard, monkeypatch: pytest.MonkeyPatch) -> None:
    n = limits.MAX_SOLVE_TERMS // 4 + 10  # two rows of two terms per constraint
    with bb.atomic():
        for i in range(n):
            bb.constrain(f"end(s{i + 1}) - end(s{i}) in [1, 10]")
    bb.constrain("end(s5) <= 3", soft=1.0)
    refused(lambda: bb.solve(), LimitExceeded, limit="MAX_SOLVE_TERMS")
    for i in range(20):
        bb.retract(f"c{i + 1}")
    monkeypatch.setattr(soft_mod, "QP_TIME_LIMIT", 0.0)
    out, dt = timed(bb.solve)
    assert isinstance(out, dict) and out["status"] == "user_limit" and dt < 5.0, (out, dt)
    monkeypatch.undo()
    out, dt = timed(bb.solve)  # the QP has QP_TIME_LIMIT; past it the status says so
    assert isinstance(out, dict) and out["status"] in ("optimal", "optimal_inaccurate", "user_limit"), out
    assert dt < 5.0, dt


# -- 3. numbers ----------------------------------------------------------------------------------
def test_overflowing_expressions_are_refused(bb: Blackboard) -> None:
    e = refused(lambda: bb.constrain("1e308*g + 1e308*g <= 1"), ExpressionLimit, limit="MAX_COEFFICIENT")
    assert e.position == 6
    refused(lambda: bb.constrain("(1e308*10 - 1e308*10)*x <= 1"), ExpressionLimit)
    refused(lambda: bb.constrain("1e200*1e200 + x <= 1"), ExpressionLimit, limit="MAX_MAGNITUDE")
    refused(lambda: bb.constrain("1e5*x <= 1"), ExpressionLimit, limit="MAX_COEFFICIENT")
    refused(lambda: bb.constrain("1e-5*x <= 1"), ExpressionLimit, limit="MIN_COEFFICIENT")
    refused(lambda: bb.constrain("x <= 2e12"), ExpressionLimit, limit="MAX_MAGNITUDE")
    refused(lambda: bb.constrain("x in [-1e13, 1]"), ExpressionLimit, limit="MAX_MAGNITUDE")
    refused(lambda: bb.constrain("end(a) - start(b) <= 1e13"), ExpressionLimit, limit="MAX_MAGNITUDE")
    refused(lambda: bb.constrain("x <= 1e999"), ParseError, match="out of range")
    assert bb.constraints() == []
    assert bb.bounds("g") == (None, None)
    assert bb.constrain("end(g1) <= 1.8e9")  # epoch seconds are fine
    assert bb.constrain("1e4*x + 1e-4*y <= 1e12")
    still_works(bb)


def test_soft_weights_are_bounded_and_solve_works_for_everyone(bb: Blackboard) -> None:
    for w in (1e308, 1e4, 10 ** 400):
        refused(lambda w=w: bb.constrain("w.x >= 5", soft=w), LimitExceeded, limit="MAX_SOFT_WEIGHT")
    refused(lambda: bb.constrain("w.x >= 5", soft=1e-4), LimitExceeded, limit="MIN_SOFT_WEIGHT")
    for w in (math.inf, math.nan, -1.0, 0, "heavy", True, {"a": 1}):
        refused(lambda w=w: bb.constrain("w.x >= 5", soft=w), InvalidArgument)
    assert bb.constraints() == []
    bb.constrain("w.x >= 5", soft=limits.MAX_SOFT_WEIGHT)
    bb.constrain("w.x <= 1", soft=limits.MIN_SOFT_WEIGHT)
    out = bb.solve()
    assert out["status"] == "optimal" and out["values"]["w.x"] == pytest.approx(5, abs=1e-3), out


def test_huge_values_on_constrained_keys_are_refused(bb: Blackboard) -> None:
    bb.constrain("0 <= hero.battery.level <= 100")
    bb.set("hero.battery.level", 50)
    for v in (10 ** 300, 10 ** 400, -(10 ** 400), 1e300, 2e12):
        refused(lambda v=v: bb.set("hero.battery.level", v), LimitExceeded, limit="MAX_MAGNITUDE")
    assert bb.get("hero.battery.level").value == 50
    bb.constrain("hero.energy >= 1", soft=2.0)
    refused(lambda: bb.set("hero.energy", 1e300), LimitExceeded, limit="MAX_MAGNITUDE")  # solve() needs it too
    bb.constrain("end(t1) - start(t1) in [1, 5]")
    refused(lambda: bb.set("end(t1)", 1e13), LimitExceeded, limit="MAX_MAGNITUDE")
    bb.set("free.big", 10 ** 300)  # a key in no numeric constraint may hold any JSON number
    refused(lambda: bb.constrain("free.big <= 1"), LimitExceeded, limit="MAX_MAGNITUDE")
    refused(lambda: bb.constrain("free.big <= 1", soft=1.0), LimitExceeded, limit="MAX_MAGNITUDE")
    assert bb.solve()["status"] == "optimal"
    with pytest.raises(InvalidArgument):
        bb.set("free.huge", 10 ** 5000)  # beyond what Python turns into text
    still_works(bb)


def test_times_must_be_finite(bb: Blackboard) -> None:
    bb.set("t.x", 1)
    for bad in (math.nan, math.inf, "yesterday", {"a": 1}, [1], True):
        refused(lambda bad=bad: bb.set("t.x", 2, ts=bad), InvalidArgument)
        refused(lambda bad=bad: bb.get("t.x", as_of=bad), InvalidArgument)
        refused(lambda bad=bad: bb.snapshot(as_of=bad), InvalidArgument)
        refused(lambda bad=bad: bb.constrain("t.y <= 1", expiry=bad), InvalidArgument)
        refused(lambda bad=bad: bb.delete("t.x", ts=bad), InvalidArgument)
    for big in (1e300, 10 ** 400):
        refused(lambda big=big: bb.constrain("t.y <= 1", expiry=big), LimitExceeded, limit="MAX_MAGNITUDE")
        refused(lambda big=big: bb.get("t.x", as_of=big), LimitExceeded, limit="MAX_MAGNITUDE")
    assert bb.get("t.x").value == 1 and bb.get("t.x").version == 1
    assert bb.constraints() == []


def test_solver_failures_are_contained(bb: Blackboard, monkeypatch: pytest.MonkeyPatch) -> None:
    bb.constrain("x + y <= 4", id="sum")
    bb.constrain("x - y >= 1", id="diff")
    bb.set("y", 1.0)
    before = (bb.constraints(), bb.snapshot())

    def broken(*a: Any, **k: Any) -> Any:
        raise IndexError("list index out of range")  # what HiGHS's empty answer once gave

    monkeypatch.setattr(linear_mod, "_solve", broken)
    monkeypatch.setattr(linear_mod, "PROPAGATE_MAX_ROWS", 0)
    refused(lambda: bb.constrain("x >= 3.5"), SolverFailed, match="checking constraint")  # needs an LP
    refused(lambda: bb.set("y", 10.0), SolverFailed)  # infeasible: the LPs decide (and fail)
    refused(lambda: bb.bounds("x"), SolverFailed)
    assert (bb.constraints(), bb.snapshot()) == before
    monkeypatch.undo()
    assert bb.bounds("x") == (pytest.approx(2.0), pytest.approx(3.0))
    assert bb.constrain("x >= 2.5")
    bb.set("y", 0.5)
    monkeypatch.setattr(linear_mod, "LP_TIME_LIMIT", 0.0)  # HiGHS's own time limit
    refused(lambda: bb.bounds("x"), SolverFailed, match="LP_TIME_LIMIT")
    monkeypatch.undo()

    def qp_fails(*a: Any, **k: Any) -> Any:
        raise ValueError("Problem data contains NaN or Inf")  # what cvxpy said of weight 1e308

    bb.constrain("x <= 1", soft=1.0)
    monkeypatch.setattr(soft_mod, "_qp", qp_fails)
    refused(lambda: bb.solve(), SolverFailed, within=30, match="solve")
    monkeypatch.undo()
    assert bb.solve()["status"] == "optimal"
    still_works(bb)


# -- 4. argument types ---------------------------------------------------------------------------
BAD = [{"a": 1}, [1, 2], 3, None, 1.5, b"k"]


@pytest.mark.parametrize("bad", BAD, ids=[type(b).__name__ for b in BAD])
def test_arguments_of_the_wrong_type_are_typed_errors(bb: Blackboard, bad: Any) -> None:
    bb.set("hero.battery.level", 0.5)
    bb.constrain("hero.battery.level <= 1", id="cap")
    calls: dict[str, Callable[[], Any]] = {
        "history": lambda: bb.history(bad),
        "get": lambda: bb.get(bad),
        "bounds": lambda: bb.bounds(bad),
        "set key": lambda: bb.set(bad, 1),
        "set writer": lambda: bb.set("hero.battery.level", 0.4, writer=bad),
        "delete": lambda: bb.delete(bad),
        "retract": lambda: bb.retract(bad),
        "watch": lambda: bb.watch(bad, lambda e: None),
        "sql": lambda: bb.sql(bad),
    }
    if bad is not None:
        calls.update({
            "query pattern": lambda: bb.query(bad),
            "query where": lambda: bb.query("**", where=bad),
            "constrain expr": lambda: bb.constrain(bad),
            "constrain id": lambda: bb.constrain("hero.battery.level >= 0", id=bad),
            "constrain writer": lambda: bb.constrain("hero.battery.level >= 0", writer=bad),
            "set format": lambda: bb.set("hero.battery.level", 0.4, format=bad),
            "sql params": lambda: bb.sql("SELECT ?", bad) if not isinstance(bad, (list,)) else bb.sql("SELECT ?", [bad]),
        })
    for name, call in calls.items():
        out, dt = timed(call)
        assert isinstance(out, BlackboardError), f"{name}({bad!r}) gave {out!r}"
        assert not isinstance(out, (Inconsistent, NotFound)) or name in ("retract",), f"{name}: {out!r}"
        assert dt < QUICK
    assert bb.get("hero.battery.level").value == 0.5
    assert [c["id"] for c in bb.constraints()] == ["cap"]


# -- 5. sql ----------------------------------------------------------------------------------------
@pytest.fixture(params=["file", "memory"])
def sqlbb(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Blackboard]:
    b = Blackboard(str(tmp_path / "sql.db") if request.param == "file" else ":memory:")
    b.set("hero.battery.level", 0.5)
    try:
        yield b
    finally:
        b.close()


def test_sql_answers_are_bounded_in_bytes(sqlbb: Blackboard) -> None:
    rows = ("WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x+1 FROM c LIMIT 2000) "
            "SELECT x, hex(zeroblob(50000)) AS pad FROM c")  # 190 MiB of answer before
    refused(lambda: sqlbb.sql(rows), LimitExceeded, within=3.0, limit="SQL_MAX_ANSWER_BYTES")
    refused(lambda: sqlbb.sql("SELECT hex(zeroblob(100000000)) AS pad"), LimitExceeded, within=3.0,
            limit="SQL_MAX_ANSWER_BYTES")
    refused(lambda: sqlbb.sql("SELECT 'a' LIKE ?", ["%a" * 1000]), LimitExceeded, limit="SQL_MAX_LIKE_PATTERN")
    refused(lambda: sqlbb.sql("SELECT 1" + " " * limits.SQL_MAX_LENGTH), LimitExceeded, limit="SQL_MAX_LENGTH")
    many = "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x+1 FROM c LIMIT 100001) SELECT x FROM c"
    e = refused(lambda: sqlbb.sql(many), LimitExceeded, within=3.0)
    assert e.limit in ("SQL_MAX_ROWS", "SQL_TIME_LIMIT"), e  # whichever a busy machine reaches first
    assert sqlbb.sql("SELECT key, value FROM facts") == [{"key": "hero.battery.level", "value": "0.5"}]
    assert sqlbb.sql("SELECT ? AS a, ? AS b", (1, "x")) == [{"a": 1, "b": "x"}]
    with pytest.raises(BlackboardError, match="read-only"):
        sqlbb.sql("DELETE FROM facts")
    refused(lambda: sqlbb.sql("SELECT ?", [2 ** 70]), InvalidArgument)


def test_sql_time_limit_holds_for_multi_step_queries(sqlbb: Blackboard) -> None:
    forever = "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x+1 FROM c) SELECT count(*) FROM c"
    refused(lambda: sqlbb.sql(forever), LimitExceeded, within=limits.SQL_TIME_LIMIT + 1.0, limit="SQL_TIME_LIMIT")
    out, dt = timed(lambda: sqlbb.get("hero.battery.level").value)
    assert out == 0.5 and dt < QUICK


def test_sql_time_limit_holds_for_one_long_step(tmp_path: Path) -> None:
    """One SQLite step of seconds (instr() of long texts; no progress handler or interrupt
    gets in): on a file board the helper process is killed at the limit."""
    with Blackboard(str(tmp_path / "slow.db")) as b:
        b.set("hero.battery.level", 0.5)
        b.sql("SELECT 1")  # the helper process is up
        slow = "SELECT instr(printf('%.*c', 2000000, 'a'), printf('%.*c', 100000, 'a') || 'b') AS m"  # 12 s
        refused(lambda: b.sql(slow), LimitExceeded, within=limits.SQL_TIME_LIMIT + 1.0, limit="SQL_TIME_LIMIT")
        out, dt = timed(lambda: b.get("hero.battery.level").value)
        assert out == 0.5 and dt < QUICK
        out, dt = timed(lambda: b.sql("SELECT count(*) AS n FROM facts"))
        assert out == [{"n": 1}] and dt < 5.0, (out, dt)  # a new helper process
        helper = b._store._helper
        assert helper is not None and helper.proc is not None
        proc = helper.proc
    assert proc.poll() is not None  # closing the board ends its helper


# -- reading the past, expiries ---------------------------------------------------------------------
def test_history_and_snapshot_are_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with Blackboard(str(tmp_path / "h.db")) as b:
        with b.atomic():
            for i in range(3000):
                b.set("h.k", i, ts=1000.0 + i)
            b.delete("h.k", ts=5000.0)
            b.set("h.other", "x", ts=1500.0)
        hist = b.history("h.k")
        assert len(hist) == 3001 and hist[0].value == 0 and hist[-1].deleted
        assert [f.value for f in b.history("h.k", limit=3)] == [2998, 2999, None]
        monkeypatch.setattr(board_mod, "MAX_HISTORY_VERSIONS", 100)
        out, dt = timed(lambda: b.history("h.k"))
        assert len(out) == 100 and out[-1].deleted and dt < QUICK
        refused(lambda: b.history("h.k", limit=101), LimitExceeded, limit="MAX_HISTORY_VERSIONS")
        refused(lambda: b.history("h.k", limit=0), InvalidArgument)
        snap = b.snapshot(as_of=2000.0)
        assert snap["h.k"].value == 1000 and snap["h.other"].value == "x"
        assert set(b.snapshot(as_of=6000.0)) == {"h.other"}
        assert b.snapshot(as_of=10.0) == {}
        assert b.get("h.k", as_of=1500.5).value == 500


def test_many_expiries_at_once_are_spread_over_requests(bb: Blackboard, monkeypatch: pytest.MonkeyPatch) -> None:
    now = time.time()
    with bb.atomic():
        for i in range(30):
            bb.constrain(f"e.x{i} <= 1", expiry=now + 0.3 + i * 1e-3)
    monkeypatch.setattr(board_mod, "MAX_EXPIRIES_PER_REQUEST", 10)
    time.sleep(0.4)
    events: list[dict[str, Any]] = []
    bb.watch("e.**", events.append)
    bb.set("e.y", 1)
    dropped = [e for e in events if e["op"] == "retract"]
    assert len(dropped) == 10 and all(e["reason"] == "expired" for e in dropped)
    assert [e["id"] for e in dropped] == [f"c{i}" for i in range(1, 11)]  # the earliest first
    assert len(bb.constraints()) == 10  # this request dropped 10 more
    assert bb.constraints() == []
    assert [r["op"] for r in bb.constraint_log()].count("expire") == 30


# -- 6. the limits module ----------------------------------------------------------------------------
def test_every_limit_is_in_the_table() -> None:
    doc = limits.__doc__ or ""
    names = [n for n in limits.__all__ if n.isupper()]
    assert len(names) >= 25
    for name in names:
        value = getattr(limits, name)
        assert isinstance(value, (int, float)) and value > 0, name
        assert re.search(rf"^{name[:30]}", doc, re.M) or name in doc, f"{name} is not in the table"
    for line in doc.splitlines():  # the values in the table are the values in the code
        m = re.match(r"^([A-Z_]+)\s+([0-9][0-9,.e+-]*)( MiB| s)?\s", line)
        if m and hasattr(limits, m.group(1)):
            text, unit = m.group(2).replace(",", ""), m.group(3)
            want = float(text) * (1024 * 1024 if unit == " MiB" else 1)
            assert getattr(limits, m.group(1)) == pytest.approx(want), line


def test_normal_use_is_unchanged(tmp_path: Path) -> None:
    with Blackboard(str(tmp_path / "n.db")) as b:
        b.set("rover.speed", 0.3, writer="planner")
        cid = b.constrain("rover.speed <= 0.5", writer="planner")
        with pytest.raises(Inconsistent):
            b.set("rover.speed", 0.9)
        b.constrain("end(g1) + 5 <= start(g2)")
        b.constrain("0 <= rover.power <= 10")
        b.constrain("rover.power + rover.speed <= 4")
        assert b.bounds("rover.power") == (pytest.approx(0), pytest.approx(3.7))
        b.constrain("rover.power >= 5", soft=2.0)
        assert b.solve()["values"]["rover.power"] == pytest.approx(3.7, abs=1e-4)
        assert [f.key for f in b.query("rover.*", where="value < 1")] == ["rover.speed"]
        assert len(b.history("rover.speed")) == 1
        assert b.sql("SELECT count(*) AS n FROM facts") == [{"n": 1}]
        b.retract(cid)
        assert b.set("rover.speed", 0.4).version == 2
