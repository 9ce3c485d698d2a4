"""Tests of blackboard.expr: the constraint and filter parsers."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tca.blackboard.errors import ParseError
from tca.blackboard.expr import (
    ORIGIN,
    Difference,
    Linear,
    Member,
    difference_to_linear,
    is_key,
    is_timepoint,
    parse_constraint,
    parse_filter,
    timepoint_node,
)


def lin(coeffs: dict[str, float], op: str, rhs: float) -> Linear:
    return Linear(tuple(sorted(coeffs.items())), op, rhs)


def same_set(rows: list, expected: list) -> bool:
    """Rows describe the same constraints (a row may be written either way round)."""
    def canon(r: Linear) -> Linear:
        if r.op == ">=":
            return Linear(tuple((v, -c + 0.0) for v, c in r.coeffs), "<=", -r.rhs + 0.0)
        return r
    return sorted(map(str, map(canon, rows))) == sorted(map(str, map(canon, expected)))


# ------------------------------------------------------------------ linear


@pytest.mark.parametrize(
    "text, expected",
    [
        ("rover.speed <= 0.5", [lin({"rover.speed": 1}, "<=", 0.5)]),
        ("0 <= hero.battery <= 1", [lin({"hero.battery": 1}, ">=", 0), lin({"hero.battery": 1}, "<=", 1)]),
        ("2*a.x + b.y - 3 >= c.z", [lin({"a.x": 2, "b.y": 1, "c.z": -1}, ">=", 3)]),
        ("x == 4", [lin({"x": 1}, "==", 4)]),
        ("-(a - b) <= 2", [lin({"a": -1, "b": 1}, "<=", 2)]),
        ("3*(a + 2*b) <= c/2", [lin({"a": 3, "b": 6, "c": -0.5}, "<=", 0)]),
        ("x <= 1e-3", [lin({"x": 1}, "<=", 1e-3)]),
        ("x >= -2.5E+2", [lin({"x": 1}, ">=", -250)]),
        ("rover.leg.3.foot.z < 0.1", [lin({"rover.leg.3.foot.z": 1}, "<=", 0.1)]),
        ("a.x > b", [lin({"a.x": 1, "b": -1}, ">=", 0)]),
        ("x + y in [0, 10]", [lin({"x": 1, "y": 1}, ">=", 0), lin({"x": 1, "y": 1}, "<=", 10)]),
        ("x + 1 in [-inf, 3]", [lin({"x": 1}, "<=", 2)]),
        ("x in [2, 2]", [lin({"x": 1}, "==", 2)]),
        ("x - x + y <= 1", [lin({"y": 1}, "<=", 1)]),
        ("0.1*x + 0.2*x - 0.3*x + y <= 1", [lin({"y": 1}, "<=", 1)]),
        ("rover.arm-left.angle <= 90", [lin({"rover.arm-left.angle": 1}, "<=", 90)]),
        ("_private >= 0", [lin({"_private": 1}, ">=", 0)]),
        ("2 * (x - 1) == 3 * (y + 1) / 4", [lin({"x": 2, "y": -0.75}, "==", 2.75)]),
    ],
)
def test_linear_examples(text: str, expected: list[Linear]) -> None:
    rows = parse_constraint(text)
    assert all(isinstance(r, Linear) for r in rows)
    assert same_set(rows, expected), (rows, expected)
    for r in rows:
        assert list(r.variables()) == sorted(r.variables())
        assert all(c != 0 for _, c in r.coeffs)
        assert r.op in ("<=", ">=", "==")


def test_chain_gives_one_row_per_comparison() -> None:
    rows = parse_constraint("0 <= a <= b <= 5")
    assert len(rows) == 3
    values = {"a": 1.0, "b": 2.0}
    assert all(r.satisfied(values) for r in rows)
    assert not all(r.satisfied({"a": 3.0, "b": 2.0}) for r in rows)


def test_linear_evaluate_and_satisfied() -> None:
    (r,) = parse_constraint("2*a.x + b.y - 3 >= c.z")
    vals = {"a.x": 1.0, "b.y": 2.0, "c.z": 1.0}
    assert r.evaluate(vals) == pytest.approx(2 + 2 - 1 - 3)
    assert r.satisfied(vals)
    assert not r.satisfied({**vals, "c.z": 1.5})
    (e,) = parse_constraint("x == 4")
    assert e.satisfied({"x": 4 + 1e-12}) and not e.satisfied({"x": 4.1})


def test_strict_operators_are_non_strict() -> None:
    (lt,) = parse_constraint("x < 1")
    (gt,) = parse_constraint("x > 1")
    assert lt.op == "<=" and gt.op == ">=" and lt.satisfied({"x": 1.0}) and gt.satisfied({"x": 1.0})


def test_constant_row() -> None:
    (r,) = parse_constraint("1 <= 2")
    assert r.coeffs == () and r.satisfied({})
    (r,) = parse_constraint("3 <= 2")
    assert not r.satisfied({})


def coeff_terms() -> st.SearchStrategy[list[tuple[int, str]]]:
    return st.lists(st.tuples(st.integers(-9, 9), st.sampled_from(["a", "b.c", "d.e.2", "f_g"])), min_size=1, max_size=6)


@settings(deadline=None, max_examples=60)
@given(coeff_terms(), st.integers(-50, 50), st.sampled_from(["<=", ">=", "=="]), coeff_terms())
def test_linear_random_round_trip(left: list[tuple[int, str]], k: int, op: str, right: list[tuple[int, str]]) -> None:
    def text(terms: list[tuple[int, str]]) -> str:
        return " ".join(f"{'+' if c >= 0 else '-'} {abs(c)}*{v}" for c, v in terms)

    source = f"{text(left)} + {k} {op} {text(right)}"
    want: dict[str, float] = {}
    for c, v in left:
        want[v] = want.get(v, 0) + c
    for c, v in right:
        want[v] = want.get(v, 0) - c
    want = {v: c for v, c in want.items() if c != 0}
    (row,) = parse_constraint(source)
    got = dict(row.coeffs)
    sign = 1.0
    if want and got and next(iter(got)) in want and math.copysign(1, got[next(iter(got))]) != math.copysign(1, want[next(iter(got))]):
        sign = -1.0  # the row was written the other way round
    assert {v: sign * c for v, c in got.items()} == pytest.approx(want)
    assert sign * row.rhs == pytest.approx(-k)
    flipped = {"<=": ">=", ">=": "<=", "==": "=="}
    assert row.op == (op if sign > 0 else flipped[op])


# ------------------------------------------------------------------ temporal


@pytest.mark.parametrize(
    "text, rows",
    [
        ("end(g1) <= start(g2)", [("end(g1)", "start(g2)", 0.0, None)]),
        ("end(g1) + 5 <= start(g2)", [("end(g1)", "start(g2)", 5.0, None)]),
        ("start(g3) - end(g2) in [2, 10]", [("end(g2)", "start(g3)", 2.0, 10.0)]),
        ("end(g1) <= 30", [(ORIGIN, "end(g1)", None, 30.0)]),
        ("30 >= end(hero.goal.3)", [(ORIGIN, "end(hero.goal.3)", None, 30.0)]),
        ("start(g1) >= 2", [(ORIGIN, "start(g1)", 2.0, None)]),
        ("-end(a) <= -3", [(ORIGIN, "end(a)", 3.0, None)]),
        ("start(x) - end(y) in [-inf, inf]", [("end(y)", "start(x)", None, None)]),
        ("start(x) - end(y) in [1, inf]", [("end(y)", "start(x)", 1.0, None)]),
        ("end(a) == start(b)", [("start(b)", "end(a)", 0.0, 0.0)]),
        ("start( g1 ) + 2 <= end(g1) + 1", [("start(g1)", "end(g1)", 1.0, None)]),
        ("0 <= start(a) <= 5", [(ORIGIN, "start(a)", 0.0, None), (ORIGIN, "start(a)", None, 5.0)]),
    ],
)
def test_temporal_examples(text: str, rows: list[tuple[str, str, float | None, float | None]]) -> None:
    got = parse_constraint(text)
    assert got == [Difference(*r) for r in rows]


def test_difference_to_linear() -> None:
    (d,) = parse_constraint("start(g3) - end(g2) in [2, 10]")
    rows = difference_to_linear(d)
    assert rows == [lin({"end(g2)": -1, "start(g3)": 1}, ">=", 2), lin({"end(g2)": -1, "start(g3)": 1}, "<=", 10)]
    (d,) = parse_constraint("end(g1) <= 30")
    assert difference_to_linear(d) == [lin({ORIGIN: -1, "end(g1)": 1}, "<=", 30)]
    assert difference_to_linear(Difference("a", "b", 3.0, 3.0)) == [lin({"a": -1, "b": 1}, "==", 3)]
    assert difference_to_linear(Difference("a", "b", None, None)) == []


@pytest.mark.parametrize(
    "text, position",
    [
        ("end(g1) + x <= 3", 10),         # numeric key mixed in
        ("2*end(g1) <= 3", 2),            # coefficient 2
        ("end(a) + end(b) <= 3", 9),      # two with the same sign
        ("end(a) - end(b) - end(c) <= 1", 18),
        ("start(a) <= 3 <= x", 14),       # chain mixing kinds
        ("end(a) - end(a) <= 3", 16),     # cancels
        ("0.5*start(a) - end(b) in [0, 1]", 4),
    ],
)
def test_temporal_errors(text: str, position: int) -> None:
    with pytest.raises(ParseError, match="temporal constraints must be differences of two time points") as info:
        parse_constraint(text)
    assert info.value.position == position


# ------------------------------------------------------------------ membership


def test_membership() -> None:
    assert parse_constraint("hero.door in {open, closed}") == [Member("hero.door", frozenset({"open", "closed"}))]
    assert parse_constraint('hero.door in {"half open", \'shut\', ajar}') == [
        Member("hero.door", frozenset({"half open", "shut", "ajar"}))
    ]
    assert parse_constraint("mode in {}") == [Member("mode", frozenset())]


# ------------------------------------------------------------------ errors


@pytest.mark.parametrize(
    "text, position, message",
    [
        ("x*y <= 1", 1, "not linear"),
        ("2*(a + 1)*(b - 1) <= 3", 9, "not linear"),
        ("x / y <= 2", 2, "not linear"),
        ("x / 0 <= 2", 2, "division by zero"),
        ("", 0, "empty"),
        ("x", 1, "expected a comparison"),
        ("x <= ", 5, "expected"),
        ("x <= 1 2", 7, "unexpected"),
        ("x != 3", 2, "!="),
        ("x # 3", 2, "unexpected character"),
        ('x in {"open', 6, "unterminated"),
        ("x <= (1 + y", 11, "expected ')'"),
        ("x in [1, y]", 9, "constants"),
        ("x in [1 2]", 8, "expected ','"),
        ("door in {open closed}", 14, "expected ',' or '}'"),
        ("door in {open, <=}", 15, "expected a value"),
        ("3x <= 1", 1, "unexpected"),
        ("start(1) <= 3", 6, "expected a name"),
        ("x <= in", 5, "expected a number"),
        ("x in [inf, 3]", 6, "empty interval"),
        ("x in [0, -inf]", 9, "empty interval"),
        ("x <= inf", 5, "only allowed as a bound"),
        ("x <= 1e999", 5, "out of range"),
        ("a- b <= 2", 3, "part of the name"),
    ],
)
def test_parse_errors(text: str, position: int, message: str) -> None:
    with pytest.raises(ParseError) as info:
        parse_constraint(text)
    assert info.value.position == position, str(info.value)
    assert message in str(info.value)
    assert info.value.text == text


def test_hyphen_is_part_of_a_name() -> None:
    assert parse_constraint("a-b <= 1") == [lin({"a-b": 1}, "<=", 1)]
    assert parse_constraint("a -b <= 1") == [lin({"a": 1, "b": -1}, "<=", 1)]
    assert parse_constraint("a - b <= 1") == [lin({"a": 1, "b": -1}, "<=", 1)]


# ------------------------------------------------------------------ names


def test_names() -> None:
    for good in ["a", "rover.speed", "rover.leg.3.foot.z", "_x", "a-b.c_d", "hero.goal.3"]:
        assert is_key(good), good
    for bad in ["", "3a", "a..b", ".a", "a.", "a b", "start(x)", "a.b(c)"]:
        assert not is_key(bad), bad
    assert is_timepoint("start(g1)") and is_timepoint("end(hero.goal.3)")
    assert not is_timepoint("start(g1") and not is_timepoint("begin(g1)") and not is_timepoint("start()")
    assert timepoint_node("start(g1)") == ("start", "g1")
    assert timepoint_node("end(hero.goal.3)") == ("end", "hero.goal.3")
    with pytest.raises(ValueError):
        timepoint_node("x")


# ------------------------------------------------------------------ filters


@pytest.mark.parametrize(
    "text, true, false",
    [
        ("value < 0.2", [0.1, -5, 0], [0.2, 1, "a", None, True, [1]]),
        ("value >= 1 and value != 3", [1, 2.5, 4], [0, 3, 3.0, "x", None]),
        ("value == \"open\" or value == 'closed'", ["open", "closed"], ["half", 1, None]),
        ("not value", [0, None, "", False, []], [1, "x", True, [0]]),
        ("value in {a, b}", ["a", "b"], ["c", 1, None, ["a"]]),
        ("value in {1, 2.5, true, null}", [1, 1.0, 2.5, True, None], [2, 0, False, "1"]),
        ("value not in {a, b}", ["c", 1], ["a"]),
        ("value == true", [True], [1, "true"]),
        ("value == 1", [1, 1.0], [True, "1"]),
        ("value == false", [False], [0, None]),
        ("value == null", [None], [0, False, ""]),
        ("value != null", [0, False, ""], [None]),
        ("(value > 1 or value < -1) and not (value == 5)", [2, -3], [0, 5, "z"]),
        ("0 < value < 1", [0.5], [0, 1, 2, "a"]),
        ("value > \"b\"", ["c", "bb"], ["a", 3]),
        ("value >= -2", [-2, 0], [-3, None]),
        ("true", [None, 0], []),
        ("value", [1, "a"], [0, None]),
    ],
)
def test_filters(text: str, true: list, false: list) -> None:
    f = parse_filter(text)
    for v in true:
        assert f(v) is True, (text, v)
    for v in false:
        assert f(v) is False, (text, v)


def test_filter_never_raises() -> None:
    class Weird:
        def __eq__(self, other: object) -> bool:
            raise RuntimeError("no")

        def __bool__(self) -> bool:
            raise RuntimeError("no")

        __hash__ = object.__hash__

    for text in ["value == 1", "not value", "value in {a}", "value < 2", "value"]:
        assert parse_filter(text)(Weird()) is False
    assert parse_filter("value < 1")(float("nan")) is False


@pytest.mark.parametrize(
    "text, position",
    [
        ("value <", 7),
        ("foo > 1", 0),
        ("value > 1 and", 13),
        ("(value", 6),
        ("value in {a,", 12),
        ("value.x > 1", 0),
        ("value > 1 1", 10),
        ("", 0),
        ("value in (a)", 9),
        ("value == 'x", 9),
    ],
)
def test_filter_errors(text: str, position: int) -> None:
    with pytest.raises(ParseError) as info:
        parse_filter(text)
    assert info.value.position == position, str(info.value)
