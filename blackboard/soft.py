"""Soft constraints: the assignment that violates them least, by weighted squares.

:func:`solve` minimises ``sum(weight_c * sum(slack_r ** 2 for r in rows of c))``
over the soft constraints ``c`` (a slack per row, ``>= 0``; an ``==`` row gets one
slack bounding both sides) subject to the hard rows, with fixed variables as
constants, plus ``1e-6 * ||x||^2`` so the QP is strictly convex and its solution
unique. The QP is solved by OSQP through cvxpy (tolerances 1e-7, polishing on).
The regularisation would leave every active, satisfiable soft row violated by
about ``1e-6 * |x| / weight``; such nearly-held rows are made hard (when an exact
LP allows it) and the QP is solved once more, so they are reported as held.

The QPs of one :func:`solve` share QP_TIME_LIMIT (OSQP's own ``time_limit``; a chain of
2,000 temporal constraints took OSQP 8 s): past it the status is ``"user_limit"`` and the
values are OSQP's last iterate, approximate.

OSQP is approximate, so it never judges hard feasibility: that is decided first
by an exact LP (HiGHS, :func:`blackboard.linear.solve_lp_feasible`). Rows may be
:class:`~blackboard.expr.Linear` or :class:`~blackboard.expr.Difference` (converted
with :func:`~blackboard.expr.difference_to_linear`); the origin time point
:data:`~blackboard.expr.ORIGIN` is taken as fixed at 0 unless ``fixed`` says
otherwise.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from tca.blackboard.expr import ORIGIN, Difference, Linear, difference_to_linear
from tca.blackboard.limits import QP_TIME_LIMIT
from tca.blackboard.linear import solve_lp_feasible

__all__ = ["SoftSolution", "solve", "REGULARISATION", "VIOLATION_EPS"]

REGULARISATION = 1e-6
"""Weight of ``||x||^2`` in the objective (makes the solution unique)."""
VIOLATION_EPS = 1e-6
"""Violations at or below this are not reported."""


@dataclass
class SoftSolution:
    """The outcome of :func:`solve`.

    ``status``: "optimal", "infeasible" (the hard constraints are infeasible) or
    the solver's status (e.g. "optimal_inaccurate"). ``values``: every free
    variable that appears in any row. ``violations``: soft constraint id -> the
    largest violation among its rows, evaluated at ``values`` (only > 1e-6).
    ``objective``: the weighted sum of squared row violations at ``values``
    (the regularisation excluded).
    """

    status: str
    values: dict[str, float] = field(default_factory=dict)
    violations: dict[str, float] = field(default_factory=dict)
    objective: float = 0.0


def _linear_rows(rows: Sequence[Linear | Difference]) -> list[Linear]:
    out: list[Linear] = []
    for r in rows:
        if isinstance(r, Difference):
            out.extend(difference_to_linear(r))
        elif isinstance(r, Linear):
            out.append(r)
        else:
            raise TypeError(f"rows must be Linear or Difference, not {type(r).__name__}")
    return out


def _violation(row: Linear, values: Mapping[str, float]) -> float:
    """How far ``row`` is from holding at ``values`` (0 if it holds)."""
    r = row.evaluate(values)
    if row.op == "<=":
        return max(r, 0.0)
    if row.op == ">=":
        return max(-r, 0.0)
    return abs(r)


def _evaluate(
    soft: Mapping[str, tuple[list[Linear], float]], values: Mapping[str, float]
) -> tuple[dict[str, float], float]:
    """Violations above :data:`VIOLATION_EPS` and the weighted squared objective."""
    violations: dict[str, float] = {}
    objective = 0.0
    for sid, (rows, weight) in soft.items():
        amounts = [_violation(r, values) for r in rows]
        objective += weight * sum(a * a for a in amounts)
        worst = max(amounts, default=0.0)
        if worst > VIOLATION_EPS:
            violations[sid] = worst
    return violations, objective


def solve(
    hard: Mapping[str, Sequence[Linear]],
    soft: Mapping[str, tuple[Sequence[Linear], float]],
    fixed: Mapping[str, float],
) -> SoftSolution:
    """Minimise the weighted squared violation of ``soft`` subject to ``hard``.

    ``hard``: id -> rows; ``soft``: id -> (rows, weight >= 0); ``fixed``: variables
    held at a fact's value. Returns a :class:`SoftSolution`; status "infeasible"
    (and no values) if the hard rows cannot hold together with ``fixed``.
    """
    hard_rows = {hid: _linear_rows(rows) for hid, rows in hard.items()}
    soft_rows: dict[str, tuple[list[Linear], float]] = {}
    for sid, (rows, weight) in soft.items():
        w = float(weight)
        if not math.isfinite(w) or w < 0:
            raise ValueError(f"soft constraint {sid!r}: weight must be finite and >= 0, not {weight!r}")
        soft_rows[sid] = (_linear_rows(rows), w)
    fixed_values = {v: float(x) for v, x in fixed.items()}
    every = [r for rows in hard_rows.values() for r in rows] + [r for rows, _ in soft_rows.values() for r in rows]
    names = sorted({v for r in every for v in r.variables()})
    if ORIGIN in names and ORIGIN not in fixed_values:
        fixed_values[ORIGIN] = 0.0
    free = [v for v in names if v not in fixed_values]

    witness = solve_lp_feasible(hard_rows, fixed_values)
    if witness is None:
        return SoftSolution("infeasible", {}, {}, math.inf)
    active = {sid: (rows, w) for sid, (rows, w) in soft_rows.items() if w > 0 and rows}
    if not free or not active:
        values = {v: witness.get(v, 0.0) for v in free}
        violations, objective = _evaluate(soft_rows, {**values, **fixed_values})
        return SoftSolution("optimal", values, violations, objective)

    deadline = time.monotonic() + QP_TIME_LIMIT
    status, x = _qp(hard_rows, active, fixed_values, free, deadline)
    if x is None:
        return SoftSolution(status, {}, {}, math.nan)
    values = dict(zip(free, map(float, x), strict=False))
    if status == "optimal":
        status, values = _harden(hard_rows, active, fixed_values, free, status, values, deadline)
    violations, objective = _evaluate(soft_rows, {**values, **fixed_values})
    return SoftSolution(status, values, violations, objective)


def _harden(
    hard: dict[str, list[Linear]],
    soft: dict[str, tuple[list[Linear], float]],
    fixed: dict[str, float],
    free: list[str],
    status: str,
    values: dict[str, float],
    deadline: float,
) -> tuple[str, dict[str, float]]:
    """Remove the regularisation's bias on soft rows that can hold exactly.

    The ``1e-6 * ||x||^2`` term pulls the solution off every active soft row by
    about ``1e-6 * |x| / (weight * |a|)``, which would report satisfiable soft
    constraints as slightly violated. Rows violated by no more than ten times that
    bias are made hard, if an exact LP says they can hold together with the hard
    rows, and the QP is solved again.
    """
    point = {**values, **fixed}
    norm = math.sqrt(sum(v * v for v in values.values()))
    tight: list[Linear] = []
    for rows, weight in soft.values():
        for r in rows:
            size = math.sqrt(sum(c * c for v, c in r.coeffs if v not in fixed)) or 1.0
            bias = 10 * REGULARISATION * (1.0 + norm) / (weight * size) + 1e-6
            if 0.0 < _violation(r, point) <= bias:
                tight.append(r)
    if not tight:
        return status, values
    hardened = {**hard, "\0soft-tight": tight}
    if solve_lp_feasible(hardened, fixed) is None:
        return status, values
    if time.monotonic() >= deadline:
        return status, values
    status2, x2 = _qp(hardened, soft, fixed, free, deadline)
    if x2 is None or status2 != "optimal":
        return status, values
    return status2, dict(zip(free, map(float, x2), strict=False))


def _matrix(rows: Sequence[Linear], col: Mapping[str, int], fixed: Mapping[str, float]) -> tuple[Any, np.ndarray]:
    """Sparse ``A`` over the free columns and the rhs with fixed terms moved over (a dense
    one of thousands of rows by thousands of time points took gigabytes)."""
    import scipy.sparse as sp

    data: list[float] = []
    ri: list[int] = []
    ci: list[int] = []
    b = np.zeros(len(rows))
    for i, r in enumerate(rows):
        rhs = r.rhs
        for v, c in r.coeffs:
            if v in fixed:
                rhs -= c * fixed[v]
            else:
                data.append(c)
                ri.append(i)
                ci.append(col[v])
        b[i] = rhs
    return sp.csr_matrix((data, (ri, ci)), shape=(len(rows), len(col))), b


def _qp(
    hard: Mapping[str, list[Linear]],
    soft: Mapping[str, tuple[list[Linear], float]],
    fixed: Mapping[str, float],
    free: list[str],
    deadline: float,
) -> tuple[str, np.ndarray | None]:
    """Solve the QP with cvxpy + OSQP, by ``deadline`` (monotonic); (cvxpy status, free
    variable values)."""
    import cvxpy as cp
    import osqp

    col = {v: j for j, v in enumerate(free)}
    x = cp.Variable(len(free))
    constraints: list[cp.Constraint] = []
    hrows = [r for rows in hard.values() for r in rows if any(v in col for v in r.variables())]
    for op in ("<=", ">=", "=="):
        group = [r for r in hrows if r.op == op]
        if group:
            a, b = _matrix(group, col, fixed)
            expr = a @ x
            constraints.append(expr <= b if op == "<=" else expr >= b if op == ">=" else expr == b)
    srows: list[Linear] = []
    weights: list[float] = []
    for rows, w in soft.values():
        for r in rows:
            srows.append(r)
            weights.append(w)
    s = cp.Variable(len(srows), nonneg=True)
    a, b = _matrix(srows, col, fixed)
    sign_le = np.array([1.0 if r.op in ("<=", "==") else 0.0 for r in srows])
    sign_ge = np.array([1.0 if r.op in (">=", "==") else 0.0 for r in srows])
    le = np.flatnonzero(sign_le)
    ge = np.flatnonzero(sign_ge)
    if len(le):
        constraints.append(a[le] @ x - b[le] <= s[le])
    if len(ge):
        constraints.append(b[ge] - a[ge] @ x <= s[ge])
    objective = cp.sum(cp.multiply(np.array(weights), cp.square(s))) + REGULARISATION * cp.sum_squares(x)
    problem = cp.Problem(cp.Minimize(objective), constraints)
    polish = "polish" if int(osqp.__version__.split(".")[0]) < 1 else "polishing"
    try:
        with warnings.catch_warnings():  # an inaccurate or time-limited status says it already
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(
                solver=cp.OSQP, eps_abs=1e-7, eps_rel=1e-7, max_iter=200_000, **{polish: True},
                time_limit=max(1e-3, deadline - time.monotonic()),
            )
    except cp.SolverError as exc:
        return f"solver_error: {exc}", None
    status = str(problem.status)
    if x.value is None:
        return status, None
    return status, np.asarray(x.value, dtype=float)
