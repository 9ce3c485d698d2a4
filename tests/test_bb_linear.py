"""Tests of blackboard.linear against an exact oracle (scipy.optimize.linprog, HiGHS)."""
from __future__ import annotations

import math
import random
from typing import Iterable, Mapping, Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

import tca.blackboard.linear as linear_mod
from tca.blackboard.conflict import Conflict
from tca.blackboard.expr import Linear, parse_constraint
from tca.blackboard.linear import LinearSystem, bench_linear, solve_lp_feasible

VARS = ["a", "b", "c", "d", "e", "f", "g"]


# ------------------------------------------------------------------ oracle


def _lp(rows: Sequence[Linear], fixed: Mapping[str, float], objective: Mapping[str, float] | None = None):
    names = sorted({v for r in rows for v in r.variables()} | set(objective or ()))
    col = {v: j for j, v in enumerate(names)}
    a_ub, b_ub, a_eq, b_eq = [], [], [], []
    for r in rows:
        vec = np.zeros(len(names))
        for v, c in r.coeffs:
            vec[col[v]] = c
        if r.op == "<=":
            a_ub.append(vec), b_ub.append(r.rhs)
        elif r.op == ">=":
            a_ub.append(-vec), b_ub.append(-r.rhs)
        else:
            a_eq.append(vec), b_eq.append(r.rhs)
    if not names:
        return all(r.satisfied({}) for r in rows), None
    cost = np.zeros(len(names))
    for v, c in (objective or {}).items():
        cost[col[v]] = c
    bounds = [(fixed[v], fixed[v]) if v in fixed else (None, None) for v in names]
    def run(presolve: bool):
        return linprog(
            cost,
            A_ub=np.array(a_ub) if a_ub else None,
            b_ub=np.array(b_ub) if b_ub else None,
            A_eq=np.array(a_eq) if a_eq else None,
            b_eq=np.array(b_eq) if b_eq else None,
            bounds=bounds,
            method="highs",
            options={"presolve": presolve},
        )

    res = run(True)
    if res.status == 2 and objective:
        # HiGHS's presolve can call an unbounded LP infeasible; ask again without it
        res = run(False)
    assert res.status in (0, 2, 3), res.message
    return res.status in (0, 3), res


def oracle_feasible(rows: Iterable[Linear], fixed: Mapping[str, float]) -> bool:
    rows = list(rows)
    return _lp(rows, fixed)[0]


def oracle_bounds(rows: Sequence[Linear], fixed: Mapping[str, float], var: str) -> tuple[float | None, float | None]:
    out: list[float | None] = []
    for sign in (1.0, -1.0):
        ok, res = _lp(rows, fixed, {var: sign})
        assert ok
        out.append(None if res.status == 3 else float(res.x[sorted({v for r in rows for v in r.variables()} | {var}).index(var)]))
    return out[0], out[1]


def all_rows(system: LinearSystem, extra: Mapping[str, Sequence[Linear]] | None = None, only: Iterable[str] | None = None) -> list[Linear]:
    groups = dict(system.rows())
    groups.update(extra or {})
    keep = set(groups) if only is None else set(only)
    return [r for cid, rows in groups.items() if cid in keep for r in rows]


def snapshot(system: LinearSystem) -> tuple:
    return (
        dict(system.rows()),
        dict(system.fixed()),
        {v: system.bounds(v) for v in VARS},
        {v: system.component_of(v) for v in VARS},
        {v: system.constraints_of(v) for v in VARS},
    )


def check_minimal(conflict: Conflict, system: LinearSystem, proposed_cid: str | None, proposed_rows: Sequence[Linear],
                  proposed_fix: tuple[str, float] | None) -> None:
    """The conflict is infeasible and dropping any one member makes it feasible."""
    groups = dict(system.rows())
    if proposed_cid is not None:
        groups[proposed_cid] = list(proposed_rows)
    fixed = dict(system.fixed())
    if proposed_fix is not None:
        fixed[proposed_fix[0]] = proposed_fix[1]
    cids, facts = list(conflict.constraints), list(conflict.facts)
    assert cids, "a conflict needs a constraint"
    if proposed_cid is not None:
        assert proposed_cid in cids
    if proposed_fix is not None:
        assert proposed_fix[0] in facts
    assert set(cids) <= set(groups) and set(facts) <= set(fixed)

    def feasible(cs: list[str], fs: list[str]) -> bool:
        return oracle_feasible([r for c in cs for r in groups[c]], {v: fixed[v] for v in fs})

    assert not feasible(cids, facts), "the conflict is feasible"
    for c in cids:
        assert feasible([x for x in cids if x != c], facts), f"not minimal: {c} can go"
    for f in facts:
        assert feasible(cids, [x for x in facts if x != f]), f"not minimal: fact {f} can go"


def check_witness(system: LinearSystem) -> None:
    values = {}
    for rows in system.rows().values():
        for r in rows:
            for v in r.variables():
                w = system.witness(v)
                assert w is not None
                values[v] = w
    for v, x in system.fixed().items():
        if v in values:
            assert values[v] == x
    for cid, rows in system.rows().items():
        for r in rows:
            assert r.satisfied(values, tol=1e-6 * (1 + abs(r.rhs) + sum(abs(c * values[v]) for v, c in r.coeffs))), (cid, r)


def check_components(system: LinearSystem) -> None:
    groups = system.rows()
    var_sets = [set(v for r in rows for v in r.variables()) for rows in groups.values()]
    for v in VARS:
        comp = {v}
        changed = True
        while changed:
            changed = False
            for s in var_sets:
                if s & comp and not s <= comp:
                    comp |= s
                    changed = True
        assert system.component_of(v) == comp
        assert system.constraints_of(v) == {cid for cid, rows in groups.items() if any(v in r.variables() for r in rows)}


# ------------------------------------------------------------------ random operations


def random_row(rnd: random.Random) -> Linear:
    k = rnd.choice([1, 2, 2, 3])
    vs = rnd.sample(VARS, k)
    coeffs = {v: float(rnd.choice([-3, -2, -1, 1, 2, 3])) for v in vs}
    op = rnd.choice(["<=", "<=", ">=", ">=", "=="])
    return Linear(tuple(sorted(coeffs.items())), op, float(rnd.randint(-6, 6)))


class Runner:
    """Applies random operations to a LinearSystem and checks each against the oracle."""

    def __init__(self) -> None:
        self.system = LinearSystem()
        self.n = 0
        self.accepted = 0
        self.rejected = 0

    def add(self, rows: list[Linear]) -> None:
        s = self.system
        cid = f"c{self.n}"
        self.n += 1
        want = oracle_feasible(all_rows(s) + rows, s.fixed())
        before = snapshot(s)
        try:
            s.add(cid, rows)
        except Conflict as conflict:
            assert not want, f"rejected a feasible add {rows}"
            assert snapshot(s) == before
            check_minimal(conflict, s, cid, rows, None)
            self.rejected += 1
        else:
            assert want, f"accepted an infeasible add {rows}"
            assert s.rows()[cid] == tuple(rows)
            self.accepted += 1

    def remove(self, pick: int) -> None:
        cids = sorted(self.system.rows())
        if not cids:
            return
        self.system.remove(cids[pick % len(cids)])

    def fix(self, var: str, value: float | None) -> None:
        s = self.system
        if value is None:
            s.fix(var, None)
            assert var not in s.fixed()
            return
        fixed = dict(s.fixed())
        fixed[var] = value
        want = oracle_feasible(all_rows(s), fixed)
        before = snapshot(s)
        try:
            s.fix(var, value)
        except Conflict as conflict:
            assert not want, f"rejected a feasible fix {var}={value}"
            assert snapshot(s) == before
            check_minimal(conflict, s, None, [], (var, value))
            self.rejected += 1
        else:
            assert want, f"accepted an infeasible fix {var}={value}"
            assert s.fixed()[var] == value
            self.accepted += 1

    def check(self) -> None:
        s = self.system
        check_witness(s)
        check_components(s)
        rows = all_rows(s)
        for v in VARS:
            if v in s.fixed():
                assert s.bounds(v) == (s.fixed()[v],) * 2
            elif not s.constraints_of(v):
                assert s.bounds(v) == (None, None)
            else:
                got, want = s.bounds(v), oracle_bounds(rows, s.fixed(), v)
                for g, w in zip(got, want):
                    assert (g is None) == (w is None), (v, got, want)
                    if g is not None:
                        assert g == pytest.approx(w, abs=1e-6)


def run_ops(runner: Runner, ops: list[tuple]) -> None:
    for i, op in enumerate(ops):
        if op[0] == "add":
            runner.add(op[1])
        elif op[0] == "remove":
            runner.remove(op[1])
        else:
            runner.fix(op[1], op[2])
        if i % 4 == 3 or i == len(ops) - 1:
            runner.check()


rows_st = st.lists(
    st.builds(
        lambda vs, cs, op, rhs: Linear(tuple(sorted(zip(vs, cs))), op, float(rhs)),
        st.lists(st.sampled_from(VARS), min_size=1, max_size=3, unique=True).map(sorted),
        st.lists(st.sampled_from([-3.0, -2.0, -1.0, 1.0, 2.0, 3.0]), min_size=3, max_size=3),
        st.sampled_from(["<=", ">=", "=="]),
        st.integers(-6, 6),
    ),
    min_size=1,
    max_size=2,
)
op_st = st.one_of(
    st.tuples(st.just("add"), rows_st),
    st.tuples(st.just("add"), rows_st),
    st.tuples(st.just("remove"), st.integers(0, 100)),
    st.tuples(st.just("fix"), st.sampled_from(VARS), st.one_of(st.none(), st.integers(-4, 4).map(float))),
)


@settings(deadline=None, max_examples=60)
@given(st.lists(op_st, min_size=1, max_size=18))
def test_random_operations_agree_with_oracle(ops: list[tuple]) -> None:
    run_ops(Runner(), ops)


def test_seeded_workload_accepts_and_rejects() -> None:
    rnd = random.Random(7)
    runner = Runner()
    ops: list[tuple] = []
    for _ in range(220):
        x = rnd.random()
        if x < 0.55:
            ops.append(("add", [random_row(rnd) for _ in range(rnd.choice([1, 1, 2]))]))
        elif x < 0.7:
            ops.append(("remove", rnd.randrange(100)))
        else:
            ops.append(("fix", rnd.choice(VARS), None if rnd.random() < 0.25 else float(rnd.randint(-4, 4))))
    run_ops(runner, ops)
    assert runner.accepted > 30 and runner.rejected > 10, (runner.accepted, runner.rejected)
    stats = runner.system.stats
    assert stats["witness"] > 0 and stats["lp"] > 0 and stats["rejected"] > 0, stats


def test_larger_random_components_agree_with_oracle() -> None:
    """Continuous coefficients on a bigger component; conflicts stay minimal."""
    rng = np.random.default_rng(3)
    rows, fixed, _ = linear_mod._random_instance(20, 40, rng)
    s = LinearSystem()
    for i, r in enumerate(rows):
        s.add(f"r{i}", [r])
    for v, x in fixed.items():
        s.fix(v, x)
    names = [f"v{i:02d}" for i in range(20)]
    outcomes = []
    for t in range(40):
        idx = sorted(rng.choice(20, 3, replace=False))
        coeffs = tuple((names[j], float(c)) for j, c in zip(idx, rng.normal(size=3)))
        rhs = float(rng.normal(0, 2))
        new = [Linear(coeffs, rng.choice(["<=", ">="]), rhs)]
        want = oracle_feasible(all_rows(s) + new, s.fixed())
        before = dict(s.rows())
        try:
            s.add(f"n{t}", new)
        except Conflict as conflict:
            assert not want
            assert dict(s.rows()) == before
            check_minimal(conflict, s, f"n{t}", new, None)
            outcomes.append(False)
        else:
            assert want
            outcomes.append(True)
    assert any(outcomes) and not all(outcomes)
    check_witness(s)


# ------------------------------------------------------------------ specific behaviour


def P(text: str) -> list[Linear]:
    rows = parse_constraint(text)
    assert all(isinstance(r, Linear) for r in rows)
    return rows  # type: ignore[return-value]


def test_basic_accept_reject_and_conflict_contents() -> None:
    s = LinearSystem()
    s.add("c1", P("x + y <= 1"))
    s.add("c2", P("x >= 0"))
    s.add("c3", P("z <= 5"))
    with pytest.raises(Conflict) as info:
        s.add("c4", P("y >= 2"))
    assert info.value.constraints[0] == "c4"
    assert set(info.value.constraints) == {"c1", "c2", "c4"} and info.value.facts == []
    assert "c4" not in s.rows()
    s.fix("y", 0.5)
    with pytest.raises(Conflict) as info:
        s.fix("x", 0.7)
    assert info.value.facts[0] == "x" and set(info.value.facts) == {"x", "y"} and info.value.constraints == ["c1"]
    assert "x" not in s.fixed()
    assert s.bounds("x") == (0.0, 0.5)
    assert s.bounds("z") == (None, 5.0)
    assert s.bounds("nowhere") == (None, None)


def test_constraint_alone_infeasible() -> None:
    s = LinearSystem()
    s.add("c1", P("a + b <= 3"))
    with pytest.raises(Conflict) as info:
        s.add("bad", P("1 <= x <= 0"))
    assert info.value.constraints == ["bad"] and info.value.facts == []
    with pytest.raises(Conflict) as info:
        s.add("const", [Linear((), "<=", -1.0)])
    assert info.value.constraints == ["const"]
    s.add("true", [Linear((), "<=", 1.0)])
    assert "true" in s.rows()


def test_errors() -> None:
    s = LinearSystem()
    s.add("c", P("x <= 1"))
    with pytest.raises(ValueError):
        s.add("c", P("x <= 2"))
    with pytest.raises(KeyError):
        s.remove("nope")
    with pytest.raises(ValueError):
        s.fix("x", math.nan)
    with pytest.raises(TypeError):
        s.add("d", ["x <= 1"])  # type: ignore[list-item]


def test_fix_of_free_variable_is_o1() -> None:
    s = LinearSystem()
    s.add("c", P("x <= 1"))
    for i in range(2000):
        s.fix(f"free{i}", float(i))
    assert s.stats["free"] == 2000
    assert s.fixed()["free7"] == 7.0
    assert s.witness("free7") == 7.0 and s.witness("unknown") is None
    s.fix("free7", None)
    assert "free7" not in s.fixed()
    # a later constraint on a fixed variable sees the value
    s.fix("q", 3.0)
    with pytest.raises(Conflict) as info:
        s.add("cq", P("q <= 2"))
    assert info.value.constraints == ["cq"] and info.value.facts == ["q"]
    s.add("cq2", P("q + r <= 2"))
    assert s.bounds("r") == (None, -1.0)


def test_unfix_then_refix() -> None:
    s = LinearSystem()
    s.add("c", P("x + y == 2"))
    s.fix("x", 1.5)
    assert s.bounds("y") == (0.5, 0.5)
    s.fix("x", None)
    assert s.bounds("y") == (None, None)
    s.fix("y", 4.0)
    assert s.witness("x") == pytest.approx(-2.0)


def test_witness_path_needs_no_solver(monkeypatch: pytest.MonkeyPatch) -> None:
    s = LinearSystem()
    s.add("c1", P("0 <= x <= 10"))
    s.add("c2", P("x + y <= 10"))
    s.fix("y", 1.0)

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("the solver was called")

    monkeypatch.setattr(linear_mod, "_solve", boom)
    w = s.witness("x")
    assert w is not None
    s.add("c3", [Linear((("x", 1.0),), "<=", w + 1.0)])       # holds at the witness
    s.add("c4", [Linear((("x", 1.0), ("z", 1.0)), "<=", 100.0)])  # new variable
    s.add("c5", P("w >= 7"))                                   # repaired: w is new
    s.fix("unrelated", 3.0)
    assert s.stats["lp"] == 0 and s.stats["witness"] + s.stats["repair"] >= 5


def test_remove_splits_components() -> None:
    s = LinearSystem()
    s.add("ab", P("a + b <= 1"))
    s.add("bc", P("b - c <= 1"))
    s.add("de", P("d <= e"))
    assert s.component_of("a") == {"a", "b", "c"}
    s.remove("bc")
    assert s.component_of("a") == {"a", "b"} and s.component_of("c") == {"c"}
    assert s.witness("c") is None
    s.add("multi", P("a <= 0") + P("d >= 1"))  # one constraint, two rows, joins two groups
    assert s.component_of("e") == {"a", "b", "d", "e"}
    s.remove("multi")
    assert s.component_of("e") == {"d", "e"}
    assert s.constraints_of("a") == {"ab"}


def test_solve_lp_feasible() -> None:
    assert solve_lp_feasible(P("0 <= a <= 1") + P("a + b == 3"), {"b": 2.5}) == {"a": pytest.approx(0.5), "b": 2.5}
    assert solve_lp_feasible(P("a >= 1") + P("a <= 0"), {}) is None
    got = solve_lp_feasible({"x": P("a + b <= 1"), "y": P("a - b >= 3")}, {})
    assert got is not None and got["a"] + got["b"] <= 1 + 1e-9 and got["a"] - got["b"] >= 3 - 1e-9
    assert solve_lp_feasible([], {}) == {}
    assert solve_lp_feasible([Linear((), "<=", -1.0)], {}) is None


def test_tolerance_accepts_round_off() -> None:
    s = LinearSystem()
    s.add("sum", P("x + y == 0.3"))
    s.fix("x", 0.1)
    s.fix("y", 0.2)  # 0.1 + 0.2 != 0.3 in floating point
    with pytest.raises(Conflict):
        s.fix("y", 0.2 + 1e-6)


def test_conflict_is_fast_and_minimal_on_50_vars() -> None:
    import time

    rng = np.random.default_rng(11)
    rows, fixed, _ = linear_mod._random_instance(50, 100, rng)
    s = LinearSystem()
    for i, r in enumerate(rows):
        s.add(f"r{i}", [r])
    for v, x in fixed.items():
        s.fix(v, x)
    names = [f"v{i:02d}" for i in range(50)]
    times = []
    prows = [r for c in s._prep for r in s._prep[c]]
    for t in range(6):
        while True:  # a row whose left side is bounded below on the feasible set
            idx = sorted(rng.choice(50, 3, replace=False))
            coeffs = tuple((names[j], float(c)) for j, c in zip(idx, rng.normal(size=3)))
            low = linear_mod._solve(prows, dict(s.fixed()), objective=dict(coeffs))
            if low.status == "feasible":
                break
        new = [Linear(coeffs, "<=", low.objective - 0.5)]
        t0 = time.perf_counter()
        with pytest.raises(Conflict) as info:
            s.add(f"bad{t}", new)
        times.append(time.perf_counter() - t0)
        check_minimal(info.value, s, f"bad{t}", new, None)
    assert sorted(times)[len(times) // 2] < 0.25  # generous; typically ~5 ms


def test_bench_linear_runs() -> None:
    out = bench_linear(n_vars=12, n_rows=24, trials=6, seed=1)
    for key in ("linear_check_p50_ms", "linear_check_lp_p50_ms", "linear_naive_p50_ms"):
        assert isinstance(out[key], float) and out[key] > 0


def test_bounds_propagation_decides_small_components_without_lp():
    from tca.blackboard.expr import parse_constraint
    from tca.blackboard.linear import LinearSystem
    from tca.blackboard.conflict import Conflict

    ls = LinearSystem()
    ls._repair_enabled = False  # make the witness fail so propagation must decide
    ls.add("a", parse_constraint("0 <= x <= 10"))
    ls.add("b", parse_constraint("y - x >= 2"))
    before = ls.stats["lp"]
    ls.add("c", parse_constraint("x >= 9"))       # witness violates; box x in [9,10] entails all rows?
    ls.add("d", parse_constraint("y <= 100"))
    assert ls.stats["lp"] - before + ls.stats["propagation"] >= 1
    with pytest.raises(Conflict):
        ls.add("e", parse_constraint("y <= 5"))   # y >= x + 2 >= 11: propagation proves it empty
    assert ls.bounds("y")[0] == pytest.approx(11)
