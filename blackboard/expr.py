"""Constraint expressions and fact filters of the blackboard.

Constraint syntax (one constraint is one string; :func:`parse_constraint` turns it
into rows of a single kind):

* **Linear** arithmetic over numeric fact keys::

      rover.speed <= 0.5
      0 <= hero.battery <= 1           # a chain: one row per comparison
      2*a.x + b.y - 3 >= c.z
      -(a - b) <= 2
      3*(a + 2*b) <= c/2
      x + y in [0, 10]                 # interval form; inf / -inf allowed

  Operators ``<=``, ``>=``, ``==``; ``<`` and ``>`` are accepted and treated as
  ``<=`` and ``>=`` (the engines work with closed sets, so strictness is not kept).
  A product of two variables or a division by a variable is ``not linear``.

* **Temporal** difference constraints over time points ``start(NAME)`` and
  ``end(NAME)``::

      end(g1) <= start(g2)
      end(g1) + 5 <= start(g2)
      start(g3) - end(g2) in [2, 10]
      end(g1) <= 30                    # relative to the origin ORIGIN ("@0", time 0)

  After moving everything to one side, a temporal row must have coefficient +1
  on at most one time point and -1 on at most one other; time points cannot be
  mixed with numeric keys.

* **Membership** of a symbolic key: ``hero.door in {open, closed}`` (values are
  identifiers or quoted strings such as ``"half open"``).

Keys are dotted identifiers: chunks of ``[A-Za-z0-9_-]`` separated by dots, the
first character a letter or underscore (``rover.leg.3.foot.z``). Because ``-`` may
be part of a name, write subtraction with a space before the minus sign
(``a - b`` or ``a -b``); ``a-b`` is the single key ``a-b``.

Every malformed text raises :class:`blackboard.errors.ParseError` with the 0-based
position of the offending token (``len(text)`` for an unexpected end).

Parsing does bounded work (:mod:`blackboard.limits`): a constraint is at most
MAX_EXPR_LENGTH characters and MAX_EXPR_TOKENS tokens, nests at most MAX_EXPR_DEPTH
deep, mentions at most MAX_CONSTRAINT_VARS keys (each at most MAX_KEY_LENGTH
characters) in at most MAX_CONSTRAINT_ROWS comparisons, and folding its arithmetic may
touch at most MAX_EXPR_TERMS terms (sums are built in place, so that is linear in the
text). Its numbers must fold to coefficients of magnitude MIN_COEFFICIENT ..
MAX_COEFFICIENT and constants within MAX_MAGNITUDE, which the solvers handle exactly;
an overflow (``1e308*x + 1e308*x``) is refused, never taken as infinity. Every limit
is an :class:`blackboard.errors.ExpressionLimit` (a ParseError) with the position.

:func:`parse_filter` compiles a small boolean language over the name ``value``.
"""
from __future__ import annotations

import contextlib
import math
import numbers
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping, NamedTuple

from tca.blackboard.errors import ExpressionLimit, ParseError
from tca.blackboard.limits import (
    MAX_COEFFICIENT,
    MAX_CONSTRAINT_ROWS,
    MAX_CONSTRAINT_VARS,
    MAX_EXPR_DEPTH,
    MAX_EXPR_LENGTH,
    MAX_EXPR_TERMS,
    MAX_EXPR_TOKENS,
    MAX_FILTER_LENGTH,
    MAX_KEY_LENGTH,
    MAX_MAGNITUDE,
    MIN_COEFFICIENT,
)

__all__ = [
    "ORIGIN",
    "Linear",
    "Difference",
    "Member",
    "Row",
    "parse_constraint",
    "constraint_keys",
    "difference_to_linear",
    "is_timepoint",
    "timepoint_node",
    "is_key",
    "parse_filter",
]

ORIGIN = "@0"
"""The time point of time 0; a single time point in a constraint is relative to it."""

_OPS = ("<=", ">=", "==")


# --------------------------------------------------------------------------- rows


@dataclass(frozen=True)
class Linear:
    """One linear row ``sum(c * v for v, c in coeffs) OP rhs``.

    ``coeffs`` is sorted by variable and has no zero entries (it may be empty for a
    constant row such as ``0 <= 1``); ``op`` is one of ``"<="``, ``">="``, ``"=="``.
    """

    coeffs: tuple[tuple[str, float], ...]
    op: str
    rhs: float

    def __post_init__(self) -> None:
        if self.op not in _OPS:
            raise ValueError(f"Linear.op must be one of {_OPS}, not {self.op!r}")

    def variables(self) -> tuple[str, ...]:
        """The variables of the row, sorted."""
        return tuple(v for v, _ in self.coeffs)

    def evaluate(self, values: Mapping[str, float]) -> float:
        """``lhs - rhs`` at ``values`` (``<=`` holds iff the result is ``<= tol``)."""
        return sum(c * values[v] for v, c in self.coeffs) - self.rhs

    def satisfied(self, values: Mapping[str, float], tol: float = 1e-9) -> bool:
        """Whether the row holds at ``values`` within ``tol`` (absolute)."""
        r = self.evaluate(values)
        if self.op == "<=":
            return r <= tol
        if self.op == ">=":
            return r >= -tol
        return abs(r) <= tol

    def __str__(self) -> str:
        if not self.coeffs:
            return f"0 {self.op} {self.rhs:g}"
        parts: list[str] = []
        for i, (v, c) in enumerate(self.coeffs):
            sign = "-" if c < 0 else "+"
            mag = abs(c)
            term = v if mag == 1 else f"{mag:g}*{v}"
            parts.append((f"-{term}" if sign == "-" else term) if i == 0 else f"{sign} {term}")
        return f"{' '.join(parts)} {self.op} {self.rhs:g}"


@dataclass(frozen=True)
class Difference:
    """A temporal row ``lo <= t_b - t_a <= hi``; ``a``/``b`` may be :data:`ORIGIN`.

    ``lo``/``hi`` of ``None`` mean unbounded on that side.
    """

    a: str
    b: str
    lo: float | None
    hi: float | None

    def __str__(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{self.b} - {self.a} in [{lo}, {hi}]"


@dataclass(frozen=True)
class Member:
    """A symbolic key must take one of ``values``."""

    key: str
    values: frozenset[str]

    def __str__(self) -> str:
        return f"{self.key} in {{{', '.join(sorted(map(repr, self.values)))}}}"


Row = Linear | Difference | Member


_FLIP = {"<=": ">=", ">=": "<=", "==": "=="}


def make_linear(coeffs: Mapping[str, float], op: str, rhs: float) -> Linear:
    """A :class:`Linear` from a coefficient mapping: zeros dropped, variables sorted.

    A row whose coefficients are all negative is multiplied by -1 (``-x <= 0``
    becomes ``x >= 0``); the set it describes is the same.
    """
    items = tuple(sorted((v, float(c)) for v, c in coeffs.items() if c != 0))
    if items and all(c < 0 for _, c in items):
        return Linear(tuple((v, -c) for v, c in items), _FLIP[op], -float(rhs) + 0.0)
    return Linear(items, op, float(rhs) + 0.0)


def difference_to_linear(d: Difference) -> list[Linear]:
    """The linear rows of ``d`` over the variable names as given (ORIGIN included).

    ``lo == hi`` gives one ``==`` row; an unbounded side gives no row.
    """
    coeffs: dict[str, float] = {}
    coeffs[d.b] = coeffs.get(d.b, 0.0) + 1.0
    coeffs[d.a] = coeffs.get(d.a, 0.0) - 1.0
    if d.lo is not None and d.hi is not None and d.lo == d.hi:
        return [make_linear(coeffs, "==", d.lo)]
    rows: list[Linear] = []
    if d.lo is not None:
        rows.append(make_linear(coeffs, ">=", d.lo))
    if d.hi is not None:
        rows.append(make_linear(coeffs, "<=", d.hi))
    return rows


# --------------------------------------------------------------------------- names

_CHUNK = r"[A-Za-z0-9_-]+"
_KEY = rf"[A-Za-z_][A-Za-z0-9_-]*(?:\.{_CHUNK})*"
_KEY_RE = re.compile(rf"{_KEY}\Z")
_TIMEPOINT_RE = re.compile(rf"(start|end)\(({_KEY})\)\Z")


def is_key(name: str) -> bool:
    """Whether ``name`` is a valid dotted fact key (``rover.leg.3.foot.z``)."""
    return isinstance(name, str) and _KEY_RE.match(name) is not None


def is_timepoint(name: str) -> bool:
    """Whether ``name`` is a time point ``start(NAME)`` or ``end(NAME)``."""
    return isinstance(name, str) and _TIMEPOINT_RE.match(name) is not None


def timepoint_node(name: str) -> tuple[str, str]:
    """``"start(g1)"`` -> ``("start", "g1")``; ValueError if not a time point."""
    m = _TIMEPOINT_RE.match(name) if isinstance(name, str) else None
    if m is None:
        raise ValueError(f"not a time point: {name!r}")
    return m.group(1), m.group(2)


# --------------------------------------------------------------------------- tokens


class _Tok(NamedTuple):  # a tuple: made thousands of times per expression, cheaply
    kind: str  # "num", "name", "str", "op", "end"
    text: str
    pos: int
    value: Any = None


# one match per token, the whitespace after it included
_TOKEN_RE = re.compile(
    rf"""
    (?:
      (?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
    | (?P<name>{_KEY})
    | (?P<op><=|>=|==|!=|[<>+\-*/()\[\]{{}},])
    | (?P<str>["'])
    )\s*
    """,
    re.VERBOSE,
)
_SPACE_RE = re.compile(r"\s*")
_ESCAPES = {"n": "\n", "t": "\t", "\\": "\\", '"': '"', "'": "'"}


def _read_string(text: str, start: int) -> tuple[str, int]:
    """The string literal opening at ``start``; returns (value, index after it)."""
    quote = text[start]
    out: list[str] = []
    i = start + 1
    while i < len(text):
        ch = text[i]
        if ch == quote:
            return "".join(out), i + 1
        if ch == "\\" and i + 1 < len(text):
            out.append(_ESCAPES.get(text[i + 1], text[i + 1]))
            i += 2
            continue
        out.append(ch)
        i += 1
    raise ParseError("unterminated string", text, start)


def _limit(text: str, position: int, what: str, limit: str, maximum: float, advice: str,
           value: Any = None) -> ExpressionLimit:
    """The refusal of ``text`` over ``limit`` (a constant of :mod:`blackboard.limits`)."""
    shown = f"{maximum:g}" if isinstance(maximum, float) else f"{maximum:,}"
    return ExpressionLimit(f"{what}, over the blackboard's limit {limit} = {shown}; {advice}", text, position,
                           limit=limit, maximum=maximum, value=value)


#: operators people type for the ones the parser reads
_TYPOS = (("=<", "<="), ("=>", ">="), ("=", "=="))


def _typo_hint(text: str, i: int) -> str:
    """`` (did you mean '<='?)`` for a misspelt operator at ``i`` (or "")."""
    for typo, fix in _TYPOS:
        if text.startswith(typo, i):
            return f" (did you mean {fix!r}?)"
    return ""


def _tokenize(text: str, max_tokens: int = MAX_EXPR_TOKENS) -> list[_Tok]:
    """Split ``text`` into tokens, ending with an ``end`` token at ``len(text)``.
    :class:`ExpressionLimit` past ``max_tokens`` tokens (checked as they are read)."""
    toks: list[_Tok] = []
    append, match, n = toks.append, _TOKEN_RE.match, len(text)
    i = _SPACE_RE.match(text).end()  # type: ignore[union-attr]  # \s* always matches
    while i < n:
        if len(toks) >= max_tokens:
            raise _limit(text, i, f"the expression has more than {max_tokens:,} tokens", "MAX_EXPR_TOKENS",
                         max_tokens, "split it into several constraints")
        m = match(text, i)
        if m is None:
            raise ParseError(f"unexpected character {text[i]!r}{_typo_hint(text, i)}", text, i)
        kind = m.lastgroup or ""
        if kind == "str":
            value, end = _read_string(text, i)
            append(_Tok("str", text[i:end], i, value))
            i = _SPACE_RE.match(text, end).end()  # type: ignore[union-attr]  # \s* always matches
            continue
        word = m.group(kind)
        if kind == "num":
            number = float(word)
            if math.isinf(number):
                raise ParseError("number out of range", text, i)
            append(_Tok("num", word, i, number))
        else:
            append(_Tok(kind, word, i))
        i = m.end()
    append(_Tok("end", "", n))
    return toks


class _Cursor:
    """A position in a token list, with the error helpers of both parsers."""

    def __init__(self, text: str, max_length: int = MAX_EXPR_LENGTH, length_limit: str = "MAX_EXPR_LENGTH") -> None:
        if len(text) > max_length:
            raise _limit(text, max_length, f"the expression is {len(text):,} characters", length_limit, max_length,
                         "write a shorter one (or split it into several constraints)", len(text))
        self.text = text
        self.toks = _tokenize(text)
        self.i = 0
        self.depth = 0

    @contextlib.contextmanager
    def nested(self, tok: _Tok) -> Iterator[None]:
        """One level deeper (a parenthesis, a sign, a ``not``); refused past MAX_EXPR_DEPTH,
        long before Python's recursion limit."""
        if self.depth >= MAX_EXPR_DEPTH:
            raise _limit(self.text, tok.pos, f"the expression nests more than {MAX_EXPR_DEPTH} levels deep",
                         "MAX_EXPR_DEPTH", MAX_EXPR_DEPTH, "flatten it (fewer parentheses or signs)")
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def peek(self, k: int = 1) -> _Tok:
        return self.toks[min(self.i + k, len(self.toks) - 1)]

    def next(self) -> _Tok:
        t = self.toks[self.i]
        if t.kind != "end":
            self.i += 1
        return t

    def at(self, *texts: str) -> bool:
        t = self.toks[self.i]
        return t.text in texts and t.kind in ("op", "name")

    def error(self, message: str, tok: _Tok | None = None) -> ParseError:
        t = tok or self.tok
        return ParseError(message, self.text, t.pos)

    def expect(self, text: str, what: str = "") -> _Tok:
        if not self.at(text):
            raise self.error(f"expected {what or repr(text)}, found {_describe(self.tok)}")
        return self.next()

    def expect_end(self) -> None:
        if self.tok.kind != "end":
            hint = ""
            prev = self.toks[self.i - 1] if self.i else None
            if prev is not None and prev.kind == "name" and "-" in prev.text:
                hint = " ('-' directly after a name is part of the name; write 'a - b')"
            raise self.error(f"unexpected {_describe(self.tok)}{hint}")


def _describe(t: _Tok) -> str:
    return "end of text" if t.kind == "end" else repr(t.text)


# --------------------------------------------------------------------------- constraints


@dataclass
class _Affine:
    """``sum(coeffs[v] * v) + const`` while parsing; ``mags`` tracks cancellation."""

    coeffs: dict[str, float] = field(default_factory=dict)
    const: float = 0.0
    mags: dict[str, float] = field(default_factory=dict)
    pos: dict[str, int] = field(default_factory=dict)

    @staticmethod
    def var(name: str, pos: int) -> "_Affine":
        return _Affine({name: 1.0}, 0.0, {name: 1.0}, {name: pos})

    @property
    def is_const(self) -> bool:
        return not self.coeffs

    def scaled(self, k: float) -> "_Affine":
        return _Affine(
            {v: c * k for v, c in self.coeffs.items()},
            self.const * k,
            {v: m * abs(k) for v, m in self.mags.items()},
            dict(self.pos),
        )

    def plus(self, other: "_Affine", sign: float = 1.0) -> "_Affine":
        coeffs = dict(self.coeffs)
        mags = dict(self.mags)
        pos = dict(self.pos)
        for v, c in other.coeffs.items():
            coeffs[v] = coeffs.get(v, 0.0) + sign * c
            mags[v] = mags.get(v, 0.0) + other.mags[v]
            pos.setdefault(v, other.pos[v])
        return _Affine(coeffs, self.const + sign * other.const, mags, pos)

    def add(self, other: "_Affine", sign: float = 1.0) -> "_Affine":
        """``self += sign * other`` in place (``self`` is the parser's own, fresh sum): a
        sum of n terms costs O(n), where copying at each ``+`` cost O(n^2)."""
        coeffs, mags, pos = self.coeffs, self.mags, self.pos
        for v, c in other.coeffs.items():
            coeffs[v] = coeffs.get(v, 0.0) + sign * c
            mags[v] = mags.get(v, 0.0) + other.mags[v]
            pos.setdefault(v, other.pos[v])
        self.const += sign * other.const
        return self

    def scale(self, k: float) -> "_Affine":
        """``self *= k`` in place."""
        coeffs, mags, ak = self.coeffs, self.mags, abs(k)
        for v in coeffs:
            coeffs[v] *= k
            mags[v] *= ak
        self.const *= k
        return self

    def cleaned(self) -> dict[str, float]:
        """Coefficients with exact and round-off zeros (relative 1e-12) dropped."""
        return {v: c for v, c in self.coeffs.items() if abs(c) > 1e-12 * self.mags[v]}


class _ConstraintParser(_Cursor):
    """Recursive-descent parser of one constraint.

    Every sum it builds is its own (fresh from a sub-parser), so sums and products are
    folded in place; ``work`` counts the terms each step touches (MAX_EXPR_TERMS) and
    ``names`` the keys seen (MAX_CONSTRAINT_VARS), both checked as parsing goes.
    """

    def __init__(self, text: str) -> None:
        super().__init__(text)
        self.work = 0
        self.names: set[str] = set()

    def spend(self, terms: int, tok: _Tok) -> None:
        self.work += terms + 1
        if self.work > MAX_EXPR_TERMS:
            raise _limit(self.text, tok.pos, f"folding the expression touches more than {MAX_EXPR_TERMS:,} terms",
                         "MAX_EXPR_TERMS", MAX_EXPR_TERMS, "write it with fewer terms, or expanded (a*x + a*y)")

    # expr := term (('+' | '-') term)*
    def expr(self) -> _Affine:
        left = self.term()
        while self.at("+", "-"):
            op = self.next()
            sign = 1.0 if op.text == "+" else -1.0
            right = self.term()
            self.spend(len(right.coeffs), op)
            left.add(right, sign)
        return left

    # term := unary (('*' | '/') unary)*
    def term(self) -> _Affine:
        left = self.unary()
        while self.at("*", "/"):
            op = self.next()
            right = self.unary()
            if op.text == "*":
                if not left.is_const and not right.is_const:
                    raise self.error("not linear: product of two variables", op)
                k, left = (left.const, right) if left.is_const else (right.const, left)
                self.spend(len(left.coeffs), op)
                left.scale(k)
            else:
                if not right.is_const:
                    raise self.error("not linear: division by a variable", op)
                if right.const == 0:
                    raise self.error("division by zero", op)
                self.spend(len(left.coeffs), op)
                left.scale(1.0 / right.const)
        return left

    # unary := ('-' | '+') unary | primary
    def unary(self) -> _Affine:
        if self.at("-", "+"):
            op = self.next()
            with self.nested(op):
                inner = self.unary()
            if op.text == "-":
                self.spend(len(inner.coeffs), op)
                inner.scale(-1.0)
            return inner
        return self.primary()

    # primary := NUMBER | KEY | ('start' | 'end') '(' KEY ')' | '(' expr ')'
    def primary(self) -> _Affine:
        t = self.tok
        if t.kind == "num":
            self.next()
            return _Affine(const=float(t.value))
        if t.kind == "name":
            if t.text == "in":
                raise self.error("expected a number, a key or a time point, found 'in'")
            if t.text == "inf":
                raise self.error("'inf' is only allowed as a bound of 'in [lo, hi]'")
            self.next()
            if t.text in ("start", "end") and self.at("("):
                self.next()
                name = self.tok
                if name.kind != "name" or name.text == "in":
                    raise self.error(f"expected a name inside {t.text}(...), found {_describe(name)}")
                self.next()
                self.expect(")")
                return self.var(f"{t.text}({name.text})", t)
            return self.var(t.text, t)
        if self.at("("):
            with self.nested(self.next()):
                inner = self.expr()
            self.expect(")")
            return inner
        raise self.error(f"expected a number, a key or a time point, found {_describe(t)}")

    def var(self, name: str, tok: _Tok) -> _Affine:
        """A key or time point as a sum, within MAX_KEY_LENGTH and MAX_CONSTRAINT_VARS."""
        if len(name) > MAX_KEY_LENGTH:
            raise _limit(self.text, tok.pos, f"the key {name[:40]!r}... is {len(name):,} characters", "MAX_KEY_LENGTH",
                         MAX_KEY_LENGTH, "use a shorter key", len(name))
        if name not in self.names:
            self.names.add(name)
            if len(self.names) > MAX_CONSTRAINT_VARS:
                raise _limit(self.text, tok.pos, f"the constraint mentions more than {MAX_CONSTRAINT_VARS} keys",
                             "MAX_CONSTRAINT_VARS", MAX_CONSTRAINT_VARS, "split it into several constraints")
        return _Affine.var(name, tok.pos)

    def bound(self) -> float:
        """One interval bound: a constant expression, or ``inf`` / ``-inf``."""
        start = self.tok
        if self.at("-", "+") and self.peek().kind == "name" and self.peek().text == "inf":
            sign = -1.0 if self.next().text == "-" else 1.0
            self.next()
            return sign * math.inf
        if start.kind == "name" and start.text == "inf":
            self.next()
            return math.inf
        value = self.expr()
        if not value.is_const:
            raise self.error("interval bounds must be constants", start)
        return value.const

    def member(self) -> list[Row]:
        key = self.next()
        self.expect("in")
        self.expect("{")
        values: set[str] = set()
        while not self.at("}"):
            t = self.tok
            if t.kind == "str":
                values.add(t.value)
            elif t.kind == "name" and t.text != "in":
                values.add(t.text)
            else:
                raise self.error(f"expected a value (identifier or quoted string), found {_describe(t)}")
            self.next()
            if not self.at("}"):
                self.expect(",", "',' or '}'")
        self.next()
        self.expect_end()
        return [Member(key.text, frozenset(values))]

    def constraint(self) -> list[Row]:
        if self.tok.kind == "end":
            raise self.error("empty constraint")
        if (
            self.tok.kind == "name"
            and self.peek().kind == "name"
            and self.peek().text == "in"
            and self.peek(2).kind == "op"
            and self.peek(2).text == "{"
        ):
            return self.member()
        first = self.tok
        left = self.expr()
        if self.at("in"):
            self.next()
            self.expect("[")
            lo_tok = self.tok
            lo = self.bound()
            self.expect(",")
            hi_tok = self.tok
            hi = self.bound()
            self.expect("]")
            self.expect_end()
            if lo == math.inf or hi == -math.inf:
                raise self.error("empty interval", lo_tok if lo == math.inf else hi_tok)
            return _rows_of([(left, None if lo == -math.inf else lo, None if hi == math.inf else hi, first)], self)
        comparisons: list[tuple[_Affine, float | None, float | None, _Tok]] = []
        if not self.at("<=", ">=", "==", "<", ">"):
            if self.at("!="):
                raise self.error("'!=' is not a constraint (only <=, >=, ==, <, >)")
            if self.tok.kind == "end":
                raise self.error("expected a comparison (<=, >=, ==, <, >)")
            self.expect_end()
        while self.at("<=", ">=", "==", "<", ">"):
            op = self.next()
            if len(comparisons) >= MAX_CONSTRAINT_ROWS:
                raise _limit(self.text, op.pos, f"the constraint has more than {MAX_CONSTRAINT_ROWS} comparisons",
                             "MAX_CONSTRAINT_ROWS", MAX_CONSTRAINT_ROWS, "split the chain into several constraints")
            right = self.expr()
            self.spend(len(left.coeffs) + len(right.coeffs), op)
            diff = left.plus(right, -1.0)
            lo_side = 0.0 if op.text in (">=", ">", "==") else None
            hi_side = 0.0 if op.text in ("<=", "<", "==") else None
            comparisons.append((diff, lo_side, hi_side, op))
            left = right
        if self.at("!="):
            raise self.error("'!=' is not a constraint (only <=, >=, ==, <, >)")
        self.expect_end()
        return _rows_of(comparisons, self)


def _rows_of(
    comparisons: list[tuple[_Affine, float | None, float | None, _Tok]], p: _Cursor
) -> list[Row]:
    """Rows for ``lo <= expr <= hi`` comparisons, all of one kind."""
    rows: list[Row] = []
    kinds: set[str] = set()
    for expr, lo, hi, tok in comparisons:
        _check_finite(expr, tok, p)
        coeffs = expr.cleaned()
        timepoints = [v for v in coeffs if is_timepoint(v)]
        if timepoints or any(is_timepoint(v) for v in expr.coeffs):
            kinds.add("temporal")
            new: list[Row] = [_difference(expr, coeffs, lo, hi, tok, p)]
        else:
            kinds.add("linear")
            _check_coefficients(expr, coeffs, p)
            new = _linear_rows(coeffs, -expr.const, lo, hi)
        if len(kinds) > 1:
            raise p.error(
                "temporal constraints must be differences of two time points "
                "(a chain cannot mix time points and numeric keys)",
                tok,
            )
        for row in new:
            _check_constants(row, tok, p)
        rows.extend(new)
    return rows


def _check_finite(expr: _Affine, tok: _Tok, p: _Cursor) -> None:
    """Refuse a sum whose folding overflowed (``1e308*x + 1e308*x``): an infinite or NaN
    coefficient would otherwise be dropped as "zero" or reach a solver as infinity."""
    for v, c in expr.coeffs.items():
        if not (math.isfinite(c) and math.isfinite(expr.mags[v])):
            raise _limit(p.text, expr.pos[v], f"the coefficient of {v} overflows", "MAX_COEFFICIENT",
                         MAX_COEFFICIENT, "use smaller numbers (or other units)")
    if not math.isfinite(expr.const):
        raise _limit(p.text, tok.pos, "a constant of the comparison overflows", "MAX_MAGNITUDE", MAX_MAGNITUDE,
                     "use smaller numbers (or other units)")


def _check_coefficients(expr: _Affine, coeffs: Mapping[str, float], p: _Cursor) -> None:
    """Coefficients within MIN_COEFFICIENT .. MAX_COEFFICIENT (what the solvers take exactly)."""
    for v, c in coeffs.items():
        if abs(c) > MAX_COEFFICIENT:
            raise _limit(p.text, expr.pos[v], f"the coefficient {c:g} of {v} is too large", "MAX_COEFFICIENT",
                         MAX_COEFFICIENT, "use other units for the key", c)
        if abs(c) < MIN_COEFFICIENT:
            raise _limit(p.text, expr.pos[v], f"the coefficient {c:g} of {v} is too small", "MIN_COEFFICIENT",
                         MIN_COEFFICIENT, "use other units for the key (or leave the term out)", c)


def _check_constants(row: Row, tok: _Tok, p: _Cursor) -> None:
    """The constant side of a row within MAX_MAGNITUDE."""
    values = [row.rhs] if isinstance(row, Linear) else [b for b in (row.lo, row.hi) if b is not None] \
        if isinstance(row, Difference) else []
    for x in values:
        if not abs(x) <= MAX_MAGNITUDE:
            raise _limit(p.text, tok.pos, f"the constant {x:g} of the comparison is too large", "MAX_MAGNITUDE",
                         MAX_MAGNITUDE, "use smaller numbers (or other units)", x)


def _linear_rows(coeffs: dict[str, float], shift: float, lo: float | None, hi: float | None) -> list[Row]:
    """Rows for ``lo <= sum(coeffs) - shift' <= hi`` written as ``sum(coeffs) OP bound + shift``."""
    if lo is not None and hi is not None and lo == hi:
        return [make_linear(coeffs, "==", lo + shift)]
    rows: list[Row] = []
    if lo is not None:
        rows.append(make_linear(coeffs, ">=", lo + shift))
    if hi is not None:
        rows.append(make_linear(coeffs, "<=", hi + shift))
    return rows


_TEMPORAL_MSG = "temporal constraints must be differences of two time points"


def _difference(
    expr: _Affine, coeffs: dict[str, float], lo: float | None, hi: float | None, tok: _Tok, p: _Cursor
) -> Difference:
    """The :class:`Difference` for ``lo <= expr <= hi`` (``expr`` over time points)."""
    for v in expr.coeffs:
        if not is_timepoint(v):
            raise p.error(f"{_TEMPORAL_MSG} (cannot mix time points with the numeric key {v!r})", _at(expr.pos[v]))
    plus = [v for v, c in coeffs.items() if c > 0]
    minus = [v for v, c in coeffs.items() if c < 0]
    for v, c in coeffs.items():
        if abs(c - round(c)) > 1e-12 or abs(round(c)) != 1:
            raise p.error(f"{_TEMPORAL_MSG} (coefficient {c:g} on {v})", _at(expr.pos[v]))
    if len(plus) > 1 or len(minus) > 1:
        extra = (plus[1:] + minus[1:])[0]
        raise p.error(f"{_TEMPORAL_MSG} (too many time points with the same sign)", _at(expr.pos[extra]))
    if not coeffs:
        raise p.error(f"{_TEMPORAL_MSG} (the time points cancel out)", tok)
    b = plus[0] if plus else ORIGIN
    a = minus[0] if minus else ORIGIN
    c = expr.const
    lo2 = None if lo is None else lo - c
    hi2 = None if hi is None else hi - c
    # Canonical orientation: the origin is always ``a``; between two time points a
    # one-sided row is written with a lower bound (``t_b - t_a >= lo``, "b after a").
    if b == ORIGIN or (a != ORIGIN and lo2 is None and hi2 is not None):
        a, b, lo2, hi2 = b, a, (None if hi2 is None else -hi2), (None if lo2 is None else -lo2)
    return Difference(a, b, None if lo2 is None else lo2 + 0.0, None if hi2 is None else hi2 + 0.0)


def _at(pos: int) -> _Tok:
    """A stand-in token for an error at ``pos``."""
    return _Tok("name", "", pos)


def parse_constraint(text: str) -> list[Row]:
    """Parse one constraint into its rows (all :class:`Linear`, all :class:`Difference`
    or one :class:`Member`). Raises :class:`ParseError` with the position on bad text.
    """
    if not isinstance(text, str):
        raise ParseError(f"a constraint must be a string, not {type(text).__name__}")
    try:
        return _ConstraintParser(text).constraint()
    except RecursionError:
        raise ParseError("the expression is nested too deeply", text, 0) from None


def constraint_keys(text: str) -> frozenset[str]:
    """The fact keys and time points a constraint mentions; :class:`ParseError` on bad text."""
    out: set[str] = set()
    for r in parse_constraint(text):
        if isinstance(r, Linear):
            out.update(r.variables())
        elif isinstance(r, Difference):
            out.update(v for v in (r.a, r.b) if v != ORIGIN)
        elif isinstance(r, Member):
            out.add(r.key)
    return frozenset(out)


# --------------------------------------------------------------------------- filters

Fn = Callable[[Any], Any]
_CONSTS: dict[str, Any] = {"true": True, "false": False, "null": None, "True": True, "False": False, "None": None}
_FILTER_KEYWORDS = {"and", "or", "not", "in", "value", *_CONSTS}


def _is_num(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _eq(a: Any, b: Any) -> bool:
    """Equality where booleans equal only booleans and numbers compare numerically."""
    try:
        if isinstance(a, bool) or isinstance(b, bool):
            return isinstance(a, bool) and isinstance(b, bool) and a == b
        if _is_num(a) and _is_num(b):
            return bool(a == b)
        if _is_num(a) or _is_num(b):
            return False
        return bool(a == b)
    except Exception:
        return False


def _ordered(a: Any, b: Any) -> bool:
    return (_is_num(a) and _is_num(b)) or (isinstance(a, str) and isinstance(b, str))


def _compare(op: str, a: Any, b: Any) -> bool:
    """``a OP b``; False (never an exception) between incomparable values."""
    if op == "==":
        return _eq(a, b)
    if op == "!=":
        return not _eq(a, b)
    if not _ordered(a, b):
        return False
    try:
        if op == "<":
            return bool(a < b)
        if op == "<=":
            return bool(a <= b)
        if op == ">":
            return bool(a > b)
        return bool(a >= b)
    except Exception:
        return False


def _truthy(x: Any) -> bool:
    """Truth of a value; an exception here makes the whole predicate False."""
    return bool(x)


class _FilterParser(_Cursor):
    """Recursive-descent compiler of a filter into closures."""

    def filter(self) -> Fn:
        if self.tok.kind == "end":
            raise self.error("empty filter")
        fn = self.or_()
        self.expect_end()
        return fn

    def or_(self) -> Fn:
        parts = [self.and_()]
        while self.at("or"):
            self.next()
            parts.append(self.and_())
        if len(parts) == 1:
            return parts[0]
        return lambda v: any(_truthy(f(v)) for f in parts)

    def and_(self) -> Fn:
        parts = [self.not_()]
        while self.at("and"):
            self.next()
            parts.append(self.not_())
        if len(parts) == 1:
            return parts[0]
        return lambda v: all(_truthy(f(v)) for f in parts)

    def not_(self) -> Fn:
        if self.at("not"):
            with self.nested(self.next()):
                inner = self.not_()
            return lambda v: not _truthy(inner(v))
        return self.comparison()

    def comparison(self) -> Fn:
        left = self.operand()
        if self.at("in") or (self.at("not") and self.peek().kind == "name" and self.peek().text == "in"):
            negate = self.next().text == "not"
            if negate:
                self.next()
            elems = self.set_()
            if negate:
                return lambda v: not any(_eq(left(v), e) for e in elems)
            return lambda v: any(_eq(left(v), e) for e in elems)
        links: list[tuple[str, Fn]] = []
        while self.at("<", "<=", ">", ">=", "==", "!="):
            op = self.next().text
            links.append((op, self.operand()))
        if not links:
            return left
        if len(links) == 1:
            (op, right), = links

            return lambda v: _compare(op, left(v), right(v))

        def chain(v: Any) -> bool:
            a = left(v)
            for op, right in links:
                b = right(v)
                if not _compare(op, a, b):
                    return False
                a = b
            return True

        return chain

    def set_(self) -> tuple[Any, ...]:
        self.expect("{")
        elems: list[Any] = []
        while not self.at("}"):
            elems.append(self.literal(bare_names=True))
            if not self.at("}"):
                self.expect(",", "',' or '}'")
        self.next()
        return tuple(elems)

    def literal(self, bare_names: bool = False) -> Any:
        t = self.tok
        sign = 1.0
        if self.at("-", "+") and self.peek().kind == "num":
            sign = -1.0 if self.next().text == "-" else 1.0
            t = self.tok
        if t.kind == "num":
            self.next()
            v = sign * float(t.value)
            return int(v) if v.is_integer() and re.fullmatch(r"\d+", t.text) else v
        if t.kind == "str":
            self.next()
            return t.value
        if t.kind == "name" and t.text in _CONSTS:
            self.next()
            return _CONSTS[t.text]
        if bare_names and t.kind == "name" and t.text not in _FILTER_KEYWORDS:
            self.next()
            return t.text
        raise self.error(f"expected a literal, found {_describe(t)}")

    def operand(self) -> Fn:
        t = self.tok
        if t.kind == "name" and t.text == "value":
            self.next()
            return lambda v: v
        if self.at("("):
            with self.nested(self.next()):
                inner = self.or_()
            self.expect(")")
            return inner
        if t.kind == "name" and t.text not in _CONSTS:
            raise self.error(f"unknown name {t.text!r} (a filter can only use 'value')")
        const = self.literal()
        return lambda v: const


def _parse_filter(text: str) -> Callable[[Any], bool]:
    """Compile a filter over the fact's value into a predicate.

    Language: ``value``, numbers, quoted strings, ``true``/``false``/``null``,
    comparisons ``< <= > >= == !=`` (chains like ``0 < value < 1`` allowed),
    ``value in {a, "b", 3}`` and ``not in``, ``and``/``or``/``not``, parentheses.
    Ordering comparisons between incomparable types (e.g. a string and a number,
    or null) are False; ``==`` never equates a boolean with a number; ``!=`` is the
    negation of ``==``. The predicate never raises: a value whose truth or
    comparison fails makes it False.
    """
    if not isinstance(text, str):
        raise ParseError(f"a filter must be a string, not {type(text).__name__}")
    fn = _FilterParser(text, MAX_FILTER_LENGTH, "MAX_FILTER_LENGTH").filter()

    def predicate(value: Any) -> bool:
        try:
            return _truthy(fn(value))
        except Exception:
            return False

    return predicate


def parse_filter(text: str) -> Callable[[Any], bool]:  # noqa: F811 (the public wrapper)
    """Compile a filter over the fact's value into a predicate (see :func:`_parse_filter`
    for the language); ParseError on bad or too deeply nested text."""
    try:
        return _parse_filter(text)
    except RecursionError:
        raise ParseError("the filter is nested too deeply", text if isinstance(text, str) else "", 0) from None
