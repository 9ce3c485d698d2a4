"""Tests of blackboard.soft: weighted least violation under hard constraints."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from tca.blackboard.expr import ORIGIN, Difference, Linear, parse_constraint
from tca.blackboard.soft import SoftSolution, solve


def P(text: str) -> list:
    return parse_constraint(text)


def test_known_answer() -> None:
    sol = solve({"h": P("x >= 3")}, {"s1": (P("x <= 1"), 1.0), "s2": (P("x <= 2"), 1.0)}, {})
    assert isinstance(sol, SoftSolution)
    assert sol.status == "optimal"
    assert sol.values["x"] == pytest.approx(3.0, abs=1e-5)
    assert sol.violations == {"s1": pytest.approx(2.0, abs=1e-5), "s2": pytest.approx(1.0, abs=1e-5)}
    assert sol.objective == pytest.approx(5.0, abs=1e-4)


def test_hard_infeasible() -> None:
    sol = solve({"h1": P("x >= 3"), "h2": P("x <= 2")}, {"s": (P("x <= 1"), 1.0)}, {})
    assert sol.status == "infeasible" and sol.values == {} and sol.violations == {}
    sol = solve({"h": P("x + y <= 1")}, {}, {"x": 1.0, "y": 1.0})
    assert sol.status == "infeasible"


def test_weights_balance() -> None:
    # min (x-3)^2 + 2 (y-3)^2  s.t. x + y <= 4  ->  x = 5/3, y = 7/3
    sol = solve({"h": P("x + y <= 4")}, {"sx": (P("x == 3"), 1.0), "sy": (P("y >= 3"), 2.0)}, {})
    assert sol.status == "optimal"
    assert sol.values["x"] == pytest.approx(5 / 3, abs=1e-4)
    assert sol.values["y"] == pytest.approx(7 / 3, abs=1e-4)
    assert sol.violations["sx"] == pytest.approx(4 / 3, abs=1e-4)
    assert sol.violations["sy"] == pytest.approx(2 / 3, abs=1e-4)


def test_satisfiable_soft_has_no_violation_and_fixed_are_constants() -> None:
    sol = solve(
        {"h": P("x + y <= 10")},
        {"s1": (P("x >= 2"), 1.0), "s2": (P("0 <= z <= 1"), 5.0), "s3": (P("x + y >= 9"), 1.0)},
        {"y": 4.0},
    )
    assert sol.status == "optimal"
    assert set(sol.values) == {"x", "z"}  # y is fixed
    assert sol.violations == {}
    assert 5.0 - 1e-5 <= sol.values["x"] <= 6.0 + 1e-5
    assert -1e-5 <= sol.values["z"] <= 1 + 1e-5
    assert sol.objective == pytest.approx(0.0, abs=1e-8)


def test_no_soft_gives_a_hard_feasible_point() -> None:
    sol = solve({"h1": P("x + y <= 4"), "h2": P("x - y >= 1"), "h3": P("w == 2")}, {}, {"v": 1.0})
    assert sol.status == "optimal" and sol.violations == {} and sol.objective == 0.0
    x, y = sol.values["x"], sol.values["y"]
    assert x + y <= 4 + 1e-9 and x - y >= 1 - 1e-9 and sol.values["w"] == pytest.approx(2.0)
    assert solve({}, {}, {}).status == "optimal"


def test_temporal_rows_and_origin() -> None:
    hard = {"order": P("end(a) <= start(b)")}
    soft = {"late": (P("end(a) >= 5"), 1.0), "early": (P("start(b) <= 3"), 1.0)}
    sol = solve(hard, soft, {})
    assert sol.status == "optimal"
    assert ORIGIN not in sol.values  # the origin is fixed at 0
    assert sol.values["end(a)"] == pytest.approx(4.0, abs=1e-4)
    assert sol.values["start(b)"] == pytest.approx(4.0, abs=1e-4)
    assert sol.violations == {"late": pytest.approx(1.0, abs=1e-4), "early": pytest.approx(1.0, abs=1e-4)}
    # Difference objects are accepted as rows too; a moved origin moves everything
    sol = solve({"d": [Difference(ORIGIN, "end(a)", 2.0, 2.0)]}, {}, {ORIGIN: 10.0})
    assert sol.values["end(a)"] == pytest.approx(12.0)


def test_weights_validation_and_zero_weight() -> None:
    with pytest.raises(ValueError):
        solve({}, {"s": (P("x <= 1"), -1.0)}, {})
    sol = solve({"h": P("x >= 3")}, {"s": (P("x <= 1"), 0.0)}, {})
    assert sol.status == "optimal" and sol.violations == {"s": pytest.approx(sol.values["x"] - 1)}


def test_unique_solution_by_regularisation() -> None:
    # every x in [1, 2] satisfies the soft row; the regularisation picks the least norm
    sol = solve({"h": P("1 <= x <= 2")}, {"s": (P("x <= 5"), 1.0)}, {})
    assert sol.values["x"] == pytest.approx(1.0, abs=1e-4)


@settings(deadline=None, max_examples=25)
@given(
    st.integers(-5, 5),
    st.integers(0, 6),
    st.lists(
        st.tuples(st.sampled_from(["<=", ">=", "=="]), st.integers(-8, 8), st.sampled_from([0.5, 1.0, 3.0])),
        min_size=1,
        max_size=4,
    ),
)
def test_one_dimensional_against_brute_force(lo: int, width: int, softs: list[tuple[str, int, float]]) -> None:
    hi = lo + width
    hard = {"h": [Linear((("x", 1.0),), ">=", float(lo)), Linear((("x", 1.0),), "<=", float(hi))]}
    soft = {f"s{i}": ([Linear((("x", 1.0),), op, float(b))], w) for i, (op, b, w) in enumerate(softs)}

    def cost(x: float) -> float:
        total = 1e-6 * x * x
        for op, b, w in softs:
            v = max(x - b, 0.0) if op == "<=" else max(b - x, 0.0) if op == ">=" else abs(x - b)
            total += w * v * v
        return total

    best = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-9}).x if width else lo
    sol = solve(hard, soft, {})
    assert sol.status == "optimal"
    assert sol.values["x"] == pytest.approx(best, abs=1e-3)
    # OSQP is approximate (eps 1e-7): allow a relative 1e-6 on the optimal cost
    assert cost(sol.values["x"]) <= cost(best) + 1e-5 + 1e-6 * abs(cost(best))
    for _sid, amount in sol.violations.items():
        assert amount > 1e-6 and not math.isnan(amount)
