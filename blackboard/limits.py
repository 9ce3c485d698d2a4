"""The blackboard's limits: every request does bounded work.

Central serves the board from one database thread, so one request that runs long holds up
every module. Each limit below bounds one kind of work; a request over a limit is refused
before it costs anything, with a typed error (:class:`blackboard.errors.LimitExceeded`, or
:class:`~blackboard.errors.ExpressionLimit` for expression text, which is also a
:class:`~blackboard.errors.ParseError` with a position) whose message names what failed,
the limit, and what to do instead. Nothing on the board changes.

The values are generous for robots (the testbeds use a small fraction of each); the times
are what the worst accepted request costs on a 2-core machine (tests/test_bb_limits.py).

==============================  ===========  ==============================================
limit                           value        what it bounds
==============================  ===========  ==============================================
MAX_KEY_LENGTH                  256          characters of a fact key or time point (also
                                             a key written in an expression)
MAX_NAME_LENGTH                 256          characters of a writer, format or constraint id
MAX_PATTERN_LENGTH              256          characters of a key pattern (query, watch)
MAX_PATTERN_CHUNKS              32           dot-separated chunks of a key pattern
MAX_EXPR_LENGTH                 16,384       characters of a constraint expression
MAX_EXPR_TOKENS                 2,048        tokens of a constraint expression
MAX_EXPR_TERMS                  8,192        term operations while parsing one constraint
                                             (each + - * / counts the terms it touches)
MAX_EXPR_DEPTH                  32           nesting of parentheses, signs and ``not``
MAX_CONSTRAINT_VARS             256          keys and time points in one constraint
MAX_CONSTRAINT_ROWS             32           comparisons (rows) in one constraint
MAX_FILTER_LENGTH               1,024        characters of a ``where`` filter
MAX_CONSTRAINTS                 10,000       constraints in force on the board
MAX_CONSTRAINTS_PER_OWNER       5,000        constraints in force of one owner
MAX_EXPIRIES_PER_REQUEST        500          expired constraints one request drops (earliest
                                             first; the rest at the next requests)
MAX_COMPONENT_TERMS             2,000        terms (nonzero coefficients) of the hard linear
                                             constraints connected to each other through
                                             their keys (one LP of the consistency check)
MAX_SOLVE_TERMS                 5,000        terms of all rows one ``solve()`` takes
MAX_MAGNITUDE                   1e12         absolute value of a constant or bound in a
                                             constraint, of a number on a key in a numeric
                                             constraint, of a time (ts, expiry, as_of)
MAX_COEFFICIENT                 1e4          absolute value of a coefficient of a key
MIN_COEFFICIENT                 1e-4         least absolute value of a nonzero coefficient
MIN_SOFT_WEIGHT                 1e-3         least weight of a soft constraint
MAX_SOFT_WEIGHT                 1e3          largest weight of a soft constraint
LP_TIME_LIMIT                   0.25 s       HiGHS time limit of one linear program
QP_TIME_LIMIT                   0.5 s        OSQP's time for the QPs of one ``solve()`` (past
                                             it the status is "user_limit")
CONFLICT_WORK_BUDGET            10,000       terms of all the LPs one search for a minimal
                                             conflict solves (at least 50 each); past it the
                                             refusal names a conflicting set that may not be
                                             minimal
MAX_HISTORY_VERSIONS            10,000       versions ``history(key)`` returns (the newest)
READ_TIME_LIMIT                 0.5 s        ``snapshot(as_of)`` and ``history()`` in SQLite
SQL_TIME_LIMIT                  0.5 s        one ``sql()`` query (the query runs in a
                                             helper process, killed at the limit)
SQL_MAX_ROWS                    100,000      rows of one ``sql()`` answer
SQL_MAX_ANSWER_BYTES            8 MiB        size of one ``sql()`` answer (as JSON, about)
SQL_MAX_LENGTH                  16,384       characters of one ``sql()`` query
SQL_MAX_LIKE_PATTERN            1,000        bytes of a LIKE or GLOB pattern in ``sql()``
==============================  ===========  ==============================================

Why these numbers.

*Magnitudes.* HiGHS takes 1e20 as infinity (a fact of 1e300 became a free variable and
then an IndexError) and works with absolute tolerances near 1e-9; with coefficients
spread over 1e-6..1e6 about 2% of random writes in a badly mixed component left HiGHS
undecided, with 1e-4..1e4 about 0.3% (those are refused as SolverFailed, nothing changed).
Time points are seconds since the Unix epoch (about 1.8e9), well inside 1e12. Soft
weights: solve() removes its regularisation's bias on rows within about 1e-5 |x| / weight
of holding, so weights far below 1e-3 were treated as hard; 1e308 overflowed the QP.

*Sizes*, measured at the limits on the shared 2-core machine these tests run on (wall
time; CPU time is often half of it there): parsing the largest accepted constraint
(2,048 tokens, 256 keys) 7 ms, constraining it 12 ms; a 179 KiB expression is refused in
3 ms; bounds() in a full component (1,936 terms, two LPs) 11 ms; a write refused in a full
component, conflict search included, 160 ms (the worst case, from CONFLICT_WORK_BUDGET); a
temporal refusal over a 10,000-constraint chain 50 ms and windows() over it 30 ms; a
wildcard query over 10,000 keys of 39 chunks 20-30 ms; solve() near MAX_SOLVE_TERMS up to
QP_TIME_LIMIT plus about 0.3 s; sql() is answered or refused within SQL_TIME_LIMIT + 0.1 s.
"""
from __future__ import annotations

import math
import numbers
from typing import Any

from tca.blackboard.errors import InvalidArgument, LimitExceeded

__all__ = [
    "MAX_KEY_LENGTH", "MAX_NAME_LENGTH", "MAX_PATTERN_LENGTH", "MAX_PATTERN_CHUNKS",
    "MAX_EXPR_LENGTH", "MAX_EXPR_TOKENS", "MAX_EXPR_TERMS", "MAX_EXPR_DEPTH",
    "MAX_CONSTRAINT_VARS", "MAX_CONSTRAINT_ROWS", "MAX_FILTER_LENGTH",
    "MAX_CONSTRAINTS", "MAX_CONSTRAINTS_PER_OWNER", "MAX_EXPIRIES_PER_REQUEST", "MAX_COMPONENT_TERMS", "MAX_SOLVE_TERMS",
    "MAX_MAGNITUDE", "MAX_COEFFICIENT", "MIN_COEFFICIENT", "MIN_SOFT_WEIGHT", "MAX_SOFT_WEIGHT",
    "LP_TIME_LIMIT", "QP_TIME_LIMIT", "CONFLICT_WORK_BUDGET", "MAX_HISTORY_VERSIONS", "READ_TIME_LIMIT",
    "SQL_TIME_LIMIT", "SQL_MAX_ROWS", "SQL_MAX_ANSWER_BYTES", "SQL_MAX_LENGTH", "SQL_MAX_LIKE_PATTERN",
    "over", "finite_number", "check_magnitude", "check_text", "short",
]

# -- names and patterns ---------------------------------------------------------------
MAX_KEY_LENGTH = 256
MAX_NAME_LENGTH = 256
MAX_PATTERN_LENGTH = 256
MAX_PATTERN_CHUNKS = 32

# -- expressions ----------------------------------------------------------------------
MAX_EXPR_LENGTH = 16_384
MAX_EXPR_TOKENS = 2_048
MAX_EXPR_TERMS = 8_192
MAX_EXPR_DEPTH = 32
MAX_CONSTRAINT_VARS = 256
MAX_CONSTRAINT_ROWS = 32
MAX_FILTER_LENGTH = 1_024

# -- the board as a whole ---------------------------------------------------------------
MAX_CONSTRAINTS = 10_000
MAX_CONSTRAINTS_PER_OWNER = 5_000
MAX_EXPIRIES_PER_REQUEST = 500
MAX_COMPONENT_TERMS = 2_000
MAX_SOLVE_TERMS = 5_000

# -- numbers ----------------------------------------------------------------------------
MAX_MAGNITUDE = 1e12
MAX_COEFFICIENT = 1e4
MIN_COEFFICIENT = 1e-4
MIN_SOFT_WEIGHT = 1e-3
MAX_SOFT_WEIGHT = 1e3

# -- solver time --------------------------------------------------------------------------
LP_TIME_LIMIT = 0.25
QP_TIME_LIMIT = 0.5
CONFLICT_WORK_BUDGET = 10_000

# -- reading the past ----------------------------------------------------------------------
MAX_HISTORY_VERSIONS = 10_000
READ_TIME_LIMIT = 0.5

# -- sql() ------------------------------------------------------------------------------
SQL_TIME_LIMIT = 0.5
SQL_MAX_ROWS = 100_000
SQL_MAX_ANSWER_BYTES = 8 * 1024 * 1024
SQL_MAX_LENGTH = 16_384
SQL_MAX_LIKE_PATTERN = 1_000


def over(what: str, value: Any, limit: str, advice: str) -> LimitExceeded:
    """The refusal for ``what`` (a phrase such as "the constraint has 300 keys") over the
    limit named ``limit`` (a constant of this module); ``advice`` says what to do."""
    maximum = globals()[limit]
    shown = f"{maximum:g}" if isinstance(maximum, float) else f"{maximum:,}"
    return LimitExceeded(f"{what}: over the blackboard's limit {limit} = {shown}; {advice}",
                         limit=limit, maximum=maximum, value=value)


def finite_number(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite real number (not a bool), else
    :class:`InvalidArgument` naming ``name``. A huge int is refused, not overflowed."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidArgument(f"{name} must be a number, not {type(value).__name__} {short(value)}")
    if isinstance(value, numbers.Integral) and abs(int(value)) > MAX_MAGNITUDE:
        raise over(f"{name} = {short(value)} is too large", value, "MAX_MAGNITUDE",
                   "use a value the solvers can handle (or other units)")
    x = float(value)
    if not math.isfinite(x):
        raise InvalidArgument(f"{name} must be a finite number, not {value!r}")
    return x


def check_magnitude(name: str, value: Any, limit: str = "MAX_MAGNITUDE") -> float:
    """``value`` as a float if finite and within ``±limit``; else a typed refusal."""
    x = finite_number(name, value)
    if abs(x) > globals()[limit]:
        raise over(f"{name} = {x:g} is too large", x, limit, "use a value the solvers can handle (or other units)")
    return x


def check_text(name: str, value: Any, limit: str, *, optional: bool = False) -> str | None:
    """``value`` if it is a string of at most ``limit`` characters (``None`` too if
    ``optional``); else :class:`InvalidArgument` or :class:`LimitExceeded`."""
    if value is None and optional:
        return None
    if not isinstance(value, str):
        raise InvalidArgument(f"{name} must be a string, not {type(value).__name__} {short(value)}")
    if len(value) > globals()[limit]:
        raise over(f"{name} is {len(value):,} characters ({value[:40]!r}...)", len(value), limit,
                   f"use a shorter {name}")
    return value


def short(value: Any) -> str:
    """``repr(value)``, cut to 60 characters (for messages about huge values)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"{'-' if value < 0 else ''}an integer of {value.bit_length():,} bits"  # repr may refuse it
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
