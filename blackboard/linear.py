"""Hard linear constraints over numeric variables, checked incrementally.

:class:`LinearSystem` holds hard constraints (each an id with one or more
:class:`~blackboard.expr.Linear` rows) and the variables fixed by facts, and keeps
them feasible: a change that would make them infeasible raises
:class:`~blackboard.conflict.Conflict` with a minimal conflicting set and leaves the
system exactly as it was.

How a change is checked (cheapest first):

1. **Components.** Variables are grouped into connected components (two variables
   are connected when a constraint mentions both); only the component a change
   touches is looked at.
2. **Witness.** Every component keeps a feasible assignment. If the witness (with
   the newly fixed value substituted, new variables at 0) satisfies the new or
   affected rows, the change is accepted in O(rows touched) with no solver.
3. **Local repair.** Otherwise, for each violated row, one free variable of it is
   moved inside the interval that all of its rows allow with the other variables at
   the witness; if every new/affected row then holds (re-verified), the change is
   accepted, still with no solver.
4. **Exact LP.** Otherwise HiGHS (highspy, dual simplex, presolve off) decides on
   the component's rows with fixed variables as column bounds. The LP maximises a
   common margin ``t`` in [0, 1] of the inequality rows (distance to each row's
   hyperplane in the free variables), so the new witness is well inside the
   feasible set and later changes take path 2 more often.
5. **Conflict** (only on rejection): a deletion filter over the component's
   constraint ids and fixed variables, each test an LP, seeded and accelerated with
   the support of HiGHS's Farkas dual ray. The result is irreducible.

Bounded work (:mod:`blackboard.limits`): a component may hold at most
MAX_COMPONENT_TERMS terms (a constraint that would make one larger is refused with
:class:`~blackboard.errors.LimitExceeded`), every LP runs under HiGHS's time limit
LP_TIME_LIMIT (past it: :class:`~blackboard.errors.SolverFailed`, nothing changed), and
the conflict search stops once its LPs have taken CONFLICT_WORK_BUDGET terms in all, with
the smallest set it has proved infeasible so far (then not necessarily irreducible; a
budget in terms rather than seconds gives the same answer on a busy machine). LPs with an objective (bounds, the
centring LP) run primal simplex: HiGHS's dual simplex took seconds, even minutes, to
bound one variable of a few thousand rows that primal simplex bounds in milliseconds.

Interval propagation is not used: it can only prove infeasibility, and a rejection
needs the LPs of the conflict extraction anyway; a small HiGHS solve costs about
as much as a few Python propagation sweeps.

Tolerance: a row ``lo <= a.x <= hi`` counts as satisfied by an assignment when it
is violated by at most ``TOL * (1 + |bound| + sum |a_i x_i|)`` with ``TOL = 1e-9``
(relative to the magnitude of the terms). HiGHS runs with primal/dual feasibility
tolerances of 1e-9. OSQP is never used here: it is approximate.
"""
from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Iterable, Iterator, Mapping, Sequence

import highspy
import numpy as np

from tca.blackboard.conflict import Conflict
from tca.blackboard.errors import SolverFailed
from tca.blackboard.expr import Linear
from tca.blackboard.limits import CONFLICT_WORK_BUDGET, LP_TIME_LIMIT, MAX_COMPONENT_TERMS, over

__all__ = ["TOL", "LinearSystem", "solve_lp_feasible", "bench_linear"]

TOL = 1e-9
# Bounds propagation runs before any LP on components of at most this many rows; on larger
# ones (where pure-Python propagation costs more than HiGHS and seldom decides) the LP
# decides directly. Propagation proves infeasibility (an empty domain) or feasibility (every
# row entailed by the propagated box); otherwise the exact LP decides.
PROPAGATE_MAX_ROWS = 40
"""Relative feasibility tolerance (see the module docstring)."""

_INF = math.inf
_MARGIN_CAP = 1.0  # the centring LP's largest margin t


# --------------------------------------------------------------------------- rows


@dataclass(frozen=True, eq=False)
class _Row:
    """A prepared row ``lo <= sum(coef[v] * v) <= hi`` of constraint ``cid``."""

    cid: str
    vars: tuple[str, ...]
    coefs: tuple[float, ...]
    lo: float
    hi: float
    coef: dict[str, float] = field(repr=False)


def _prepare(cid: str, lin: Linear) -> _Row:
    """Validate ``lin`` and turn it into a :class:`_Row`."""
    if not isinstance(lin, Linear):
        raise TypeError(f"constraint {cid!r}: rows must be Linear, not {type(lin).__name__}")
    coef: dict[str, float] = {}
    for v, c in lin.coeffs:
        c = float(c)
        if not math.isfinite(c):
            raise ValueError(f"constraint {cid!r}: coefficient of {v!r} is not finite")
        if c != 0.0:
            coef[v] = coef.get(v, 0.0) + c
    coef = {v: c for v, c in coef.items() if c != 0.0}
    rhs = float(lin.rhs)
    if not math.isfinite(rhs):
        raise ValueError(f"constraint {cid!r}: right-hand side is not finite")
    lo = rhs if lin.op in (">=", "==") else -_INF
    hi = rhs if lin.op in ("<=", "==") else _INF
    names = tuple(sorted(coef))
    return _Row(cid, names, tuple(coef[v] for v in names), lo, hi, coef)


def _row_ok(row: _Row, values: Mapping[str, float]) -> bool:
    """Whether ``row`` holds at ``values`` within the relative tolerance."""
    act = 0.0
    mag = 0.0
    for v, c in zip(row.vars, row.coefs, strict=False):
        t = c * values[v]
        act += t
        mag += abs(t)
    if act < row.lo:
        return row.lo - act <= TOL * (1.0 + mag + abs(row.lo))
    if act > row.hi:
        return act - row.hi <= TOL * (1.0 + mag + abs(row.hi))
    return True


class _Values(Mapping[str, float]):
    """A read-through view: ``changes`` over ``base`` over ``fixed``, else ``default``."""

    def __init__(self, changes: Mapping[str, float], base: Mapping[str, float], fixed: Mapping[str, float]) -> None:
        self.changes, self.base, self.fixed = changes, base, fixed

    def __getitem__(self, v: str) -> float:
        if v in self.changes:
            return self.changes[v]
        if v in self.fixed:
            return self.fixed[v]
        return self.base.get(v, 0.0)

    def __iter__(self) -> Iterator[str]:
        return iter(set(self.changes) | set(self.base))

    def __len__(self) -> int:
        return len(set(self.changes) | set(self.base))


# --------------------------------------------------------------------------- HiGHS

_tls = threading.local()
_banner_lock = threading.Lock()
_banner_done = False


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence file descriptor 1 (HiGHS prints a banner from C++ on first use)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        with contextlib.suppress(Exception):
            ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _highs() -> highspy.Highs:
    """This thread's HiGHS instance, configured for small exact LPs."""
    global _banner_done
    h = getattr(_tls, "highs", None)
    if h is None:
        with _banner_lock:
            if not _banner_done:
                with _quiet_stdout():
                    h = highspy.Highs()
                _banner_done = True
            else:
                h = highspy.Highs()
        for name, value in (
            ("output_flag", False),
            ("presolve", "off"),
            ("solver", "simplex"),
            ("primal_feasibility_tolerance", 1e-9),
            ("dual_feasibility_tolerance", 1e-9),
        ):
            h.setOptionValue(name, value)
        _tls.highs = h
    return h


@dataclass
class _LPResult:
    """Outcome of one LP: ``status`` is "feasible", "infeasible" or "unbounded"."""

    status: str
    values: dict[str, float]
    objective: float = 0.0
    ray_rows: list[int] | None = None  # indices of rows with a nonzero Farkas multiplier
    ray_cols: list[str] | None = None  # fixed columns with a nonzero reduced ray


def _solve(
    rows: Sequence[_Row],
    fixed: Mapping[str, float],
    objective: Mapping[str, float] | None = None,
    centre: bool = False,
    ray: bool = False,
) -> _LPResult:
    """Solve ``min objective`` over ``rows`` with ``fixed`` columns; exact (HiGHS).

    ``centre`` adds a margin column ``t`` in [0, 1] that is maximised (only when no
    ``objective`` is given). ``ray`` asks for the Farkas ray's support when
    infeasible.
    """
    col: dict[str, int] = {}
    for r in rows:
        for v in r.vars:
            if v not in col:
                col[v] = len(col)
    for v in objective or ():
        col.setdefault(v, len(col))
    n = len(col)
    lower = np.full(n, -_INF)
    upper = np.full(n, _INF)
    for v, fx in fixed.items():
        j = col.get(v)
        if j is not None:
            lower[j] = upper[j] = fx
    cost = np.zeros(n)
    for v, c in (objective or {}).items():
        cost[col[v]] = c
    if centre and not objective:
        starts, index, value = _with_margin(rows, col, fixed)
        lower = np.append(lower, 0.0)
        upper = np.append(upper, _MARGIN_CAP)
        cost = np.append(cost, -1.0)
    else:
        starts = np.zeros(len(rows) + 1, dtype=np.int32)
        np.cumsum([len(r.vars) for r in rows], out=starts[1:])
        index = np.array([col[v] for r in rows for v in r.vars], dtype=np.int32)
        value = np.array([c for r in rows for c in r.coefs], dtype=float)
    lp = highspy.HighsLp()
    lp.num_col_ = len(cost)
    lp.num_row_ = len(rows)
    lp.col_cost_ = cost
    lp.col_lower_ = lower
    lp.col_upper_ = upper
    lp.row_lower_ = np.array([r.lo for r in rows], dtype=float)
    lp.row_upper_ = np.array([r.hi for r in rows], dtype=float)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
    lp.a_matrix_.start_ = starts
    lp.a_matrix_.index_ = index
    lp.a_matrix_.value_ = value
    h = _highs()
    status = _run(h, lp)
    if status == "infeasible":
        res = _LPResult("infeasible", {})
        if ray:
            _fill_ray(h, res, rows, fixed)
        return res
    if status == "unbounded":
        return _LPResult("unbounded", {})
    x = h.getSolution().col_value
    values = {v: float(x[j]) for v, j in col.items()}
    for v in fixed:
        if v in values:
            values[v] = fixed[v]
    obj = float(sum(c * values[v] for v, c in objective.items())) if objective else 0.0
    return _LPResult("feasible", values, obj)


def _with_margin(
    rows: Sequence[_Row], col: Mapping[str, int], fixed: Mapping[str, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row-wise matrix with an extra margin column: each inequality row gets the
    norm of its free coefficients on the column ``len(col)``."""
    n = len(col)
    starts = [0]
    index: list[int] = []
    value: list[float] = []
    for r in rows:
        index.extend(col[v] for v in r.vars)
        value.extend(r.coefs)
        if r.lo != r.hi:
            s = math.sqrt(sum(c * c for v, c in zip(r.vars, r.coefs, strict=False) if v not in fixed))
            if s > 0.0:
                index.append(n)
                value.append(s if r.hi < _INF else -s)
        starts.append(len(index))
    return np.array(starts, dtype=np.int32), np.array(index, dtype=np.int32), np.array(value, dtype=float)


_PRIMAL, _DUAL = 4, 1  # HiGHS simplex_strategy values


def _run(h: highspy.Highs, lp: highspy.HighsLp) -> str:
    """Pass and run ``lp``; "feasible", "infeasible" or "unbounded".

    On numerical trouble it retries with presolve, then with the other simplex; all the
    attempts share one LP_TIME_LIMIT. :class:`SolverFailed` if none decides.
    """
    ms = highspy.HighsModelStatus
    st = ms.kNotset
    first = _PRIMAL if np.any(lp.col_cost_) else _DUAL
    # HiGHS compares time_limit with the instance's run time summed over every run
    h.setOptionValue("time_limit", h.getRunTime() + LP_TIME_LIMIT)
    for strategy, presolve in ((first, "off"), (first, "on"), (_DUAL + _PRIMAL - first, "on")):
        h.setOptionValue("simplex_strategy", strategy)
        h.setOptionValue("presolve", presolve)
        h.clearModel()
        h.passModel(lp)
        h.run()
        st = h.getModelStatus()
        h.setOptionValue("presolve", "off")
        if st == ms.kOptimal or st == ms.kModelEmpty:
            return "feasible"
        if st == ms.kInfeasible:
            return "infeasible"
        if st == ms.kUnbounded:
            return "unbounded"
        if st == ms.kUnboundedOrInfeasible:
            if not np.any(lp.col_cost_):
                return "infeasible"  # with a zero objective, unbounded is impossible
            lp.col_cost_ = np.zeros(lp.num_col_)  # feasible then means unbounded
            return "unbounded" if _run(h, lp) == "feasible" else "infeasible"
        if st in (ms.kTimeLimit, ms.kIterationLimit):
            break  # a retry would take as long again
    raise SolverFailed(f"HiGHS could not decide a linear program of {lp.num_row_} rows and {lp.num_col_} "
                       f"columns ({h.modelStatusToString(st)}; its time limit is LP_TIME_LIMIT = {LP_TIME_LIMIT:g} s); "
                       "nothing changed")


def _fill_ray(h: highspy.Highs, res: _LPResult, rows: Sequence[_Row], fixed: Mapping[str, float]) -> None:
    """Store the support of HiGHS's Farkas dual ray in ``res`` (if there is one)."""
    try:
        status, has, y = h.getDualRay()  # type: ignore[attr-defined]  # not in highspy's stubs
    except Exception:
        return
    if not has or y is None or len(y) != len(rows):
        return
    y = np.asarray(y, dtype=float)
    big = float(np.max(np.abs(y))) if len(y) else 0.0
    if big <= 0.0:
        return
    eps = 1e-9 * big
    res.ray_rows = [i for i in range(len(rows)) if abs(y[i]) > eps]
    red: dict[str, float] = {}
    mag: dict[str, float] = {}
    for i in res.ray_rows:
        for v, c in zip(rows[i].vars, rows[i].coefs, strict=False):
            red[v] = red.get(v, 0.0) + y[i] * c
            mag[v] = mag.get(v, 0.0) + abs(y[i] * c)
    res.ray_cols = [v for v, r in red.items() if v in fixed and abs(r) > 1e-9 * mag[v]]


def solve_lp_feasible(
    rows: Iterable[Linear] | Mapping[str, Sequence[Linear]], fixed: Mapping[str, float]
) -> dict[str, float] | None:
    """A feasible assignment of every variable of ``rows`` (fixed ones at their value),
    or None if the rows are infeasible. Exact (HiGHS); ``rows`` may be a list of
    :class:`Linear` or a mapping id -> rows.
    """
    if isinstance(rows, Mapping):
        items = [(str(cid), lin) for cid, group in rows.items() for lin in group]
    else:
        items = [("", lin) for lin in rows]
    prepared: list[_Row] = []
    for cid, lin in items:
        r = _prepare(cid, lin)
        if not r.vars:
            if not (r.lo - TOL * (1 + abs(r.lo)) <= 0.0 <= r.hi + TOL * (1 + abs(r.hi))):
                return None
            continue
        prepared.append(r)
    fx = {v: float(x) for v, x in fixed.items()}
    if not prepared:
        return {}
    res = _solve(prepared, fx, centre=True)
    return res.values if res.status == "feasible" else None


# --------------------------------------------------------------------------- system


def _propagate(rows: Sequence[_Row], fixed: Mapping[str, float], *, sweeps: int = 3,
               budget: int = 1500) -> tuple[str, dict[str, tuple[float, float]]]:
    """Interval bounds propagation over ``rows`` (fixed variables as points).

    Returns ("infeasible", {}) when some domain becomes empty (a proof), ("entailed",
    box) when every row holds for every point of the box (a proof of feasibility), or
    ("unknown", box) when it cannot decide within ``sweeps`` / ``budget`` steps."""
    box: dict[str, list[float]] = {}
    for r in rows:
        for v in r.vars:
            if v not in box:
                x = fixed.get(v)
                box[v] = [x, x] if x is not None else [-_INF, _INF]
    work = 0
    for _ in range(sweeps):
        changed = False
        for r in rows:
            # min and max of the row's sum over the box, with the count of infinite parts
            mn = mx = 0.0
            n_mn = n_mx = 0
            for v, a in zip(r.vars, r.coefs, strict=False):
                lo, hi = box[v]
                lo_t, hi_t = (a * lo, a * hi) if a > 0 else (a * hi, a * lo)
                if lo_t == -_INF:
                    n_mn += 1
                else:
                    mn += lo_t
                if hi_t == _INF:
                    n_mx += 1
                else:
                    mx += hi_t
            if n_mn == 0 and mn > r.hi + _tol(r.hi):
                return "infeasible", {}
            if n_mx == 0 and mx < r.lo - _tol(r.lo):
                return "infeasible", {}
            for v, a in zip(r.vars, r.coefs, strict=False):
                work += 1
                lo, hi = box[v]
                lo_t, hi_t = (a * lo, a * hi) if a > 0 else (a * hi, a * lo)
                # bounds of the rest of the row
                rest_mn = (mn - lo_t) if lo_t != -_INF and n_mn == 0 else (mn if lo_t == -_INF and n_mn == 1 else -_INF)
                rest_mx = (mx - hi_t) if hi_t != _INF and n_mx == 0 else (mx if hi_t == _INF and n_mx == 1 else _INF)
                # r.lo - rest_mx <= a*v <= r.hi - rest_mn
                t_lo = r.lo - rest_mx if r.lo != -_INF and rest_mx != _INF else -_INF
                t_hi = r.hi - rest_mn if r.hi != _INF and rest_mn != -_INF else _INF
                n_lo, n_hi = (t_lo / a, t_hi / a) if a > 0 else (t_hi / a, t_lo / a)
                if n_lo > lo + _tol(lo) * 10:
                    box[v][0] = lo = n_lo
                    changed = True
                if n_hi < hi - _tol(hi) * 10:
                    box[v][1] = hi = n_hi
                    changed = True
                if lo > hi + _tol(hi) * 10:
                    return "infeasible", {}
            if work > budget:
                break
        if not changed or work > budget:
            break
    for r in rows:
        mn = sum(min(a * box[v][0], a * box[v][1]) for v, a in zip(r.vars, r.coefs, strict=False))
        mx = sum(max(a * box[v][0], a * box[v][1]) for v, a in zip(r.vars, r.coefs, strict=False))
        if not (mn >= r.lo - _tol(r.lo) and mx <= r.hi + _tol(r.hi)):
            return "unknown", {v: (b[0], b[1]) for v, b in box.items()}
    return "entailed", {v: (b[0], b[1]) for v, b in box.items()}


def _tol(x: float) -> float:
    return TOL * (1.0 + abs(x)) if math.isfinite(x) else 0.0


def _clamp_into(box: Mapping[str, tuple[float, float]], values: Mapping[str, float]) -> dict[str, float]:
    """The point of ``box`` nearest to ``values`` (every row entailed by the box holds there)."""
    out = {}
    for v, (lo, hi) in box.items():
        x = values.get(v, 0.0) if v in values else 0.0
        out[v] = min(max(x, lo), hi)
    return out


@dataclass
class _Component:
    vars: set[str] = field(default_factory=set)
    cids: set[str] = field(default_factory=set)
    terms: int = 0  # nonzero coefficients of its rows (MAX_COMPONENT_TERMS)


class LinearSystem:
    """Hard linear constraints over numeric variables; some variables are fixed by facts.

    Invariant: the constraints with the fixed values are feasible, and
    ``witness`` is a feasible assignment of every variable in some constraint.
    ``stats`` counts how changes were decided: "witness", "repair", "lp",
    "rejected", "free" (fix of a variable in no constraint).
    """

    def __init__(self, max_component_terms: int = MAX_COMPONENT_TERMS) -> None:
        self.max_component_terms = max_component_terms
        self._rows: dict[str, tuple[Linear, ...]] = {}
        self._prep: dict[str, tuple[_Row, ...]] = {}
        self._var_rows: dict[str, list[_Row]] = {}
        self._fixed: dict[str, float] = {}
        self._witness: dict[str, float] = {}
        self._comp_of: dict[str, int] = {}
        self._comps: dict[int, _Component] = {}
        self._next_comp = 0
        self._repair_enabled = True
        self.stats: Counter[str] = Counter()

    # ------------------------------------------------------------------ queries

    def rows(self) -> Mapping[str, tuple[Linear, ...]]:
        """The constraints, id -> rows as added (read-only snapshot)."""
        return MappingProxyType(dict(self._rows))

    def fixed(self) -> Mapping[str, float]:
        """The fixed variables, name -> value (read-only snapshot)."""
        return MappingProxyType(dict(self._fixed))

    def constraints_of(self, var: str) -> set[str]:
        """Ids of the constraints that mention ``var``."""
        return {r.cid for r in self._var_rows.get(var, ())}

    def component_of(self, var: str) -> set[str]:
        """Variables connected to ``var`` through constraints (``{var}`` if in none)."""
        cid = self._comp_of.get(var)
        return set(self._comps[cid].vars) if cid is not None else {var}

    def witness(self, var: str) -> float | None:
        """The current feasible value of ``var`` if it is in some constraint (or
        fixed); None otherwise."""
        if var in self._fixed:
            return self._fixed[var]
        return self._witness.get(var)

    def bounds(self, var: str) -> tuple[float | None, float | None]:
        """Feasible min and max of ``var`` (None = unbounded); fixed -> ``(v, v)``."""
        if var in self._fixed:
            v = self._fixed[var]
            return (v, v)
        if var not in self._var_rows:
            return (None, None)
        comp = self._comps[self._comp_of[var]]
        rows = [r for c in comp.cids for r in self._prep[c]]
        fixed = {v: self._fixed[v] for v in comp.vars if v in self._fixed}
        out: list[float | None] = []
        for sign in (1.0, -1.0):
            res = _solve(rows, fixed, objective={var: sign})
            out.append(None if res.status != "feasible" else res.values[var] + 0.0)
        return (out[0], out[1])

    # ------------------------------------------------------------------ changes

    def add(self, cid: str, rows: Sequence[Linear]) -> None:
        """Add constraint ``cid`` (its rows must hold together with everything else).

        Raises :class:`Conflict` and changes nothing if that is infeasible;
        ValueError if ``cid`` exists already.
        """
        if cid in self._rows:
            raise ValueError(f"constraint {cid!r} exists already")
        original = tuple(rows)
        prepared: list[_Row] = []
        for lin in original:
            r = _prepare(cid, lin)
            if r.vars:
                prepared.append(r)
            elif not _row_ok(r, {}):
                self.stats["rejected"] += 1
                raise Conflict([cid], [], reason=f"constraint {cid!r} has a row that is never true: {lin}")
        if not prepared:
            self._rows[cid] = original
            self._prep[cid] = ()
            return
        new_vars = {v for r in prepared for v in r.vars}
        comp_ids = {self._comp_of[v] for v in new_vars if v in self._comp_of}
        self._check_size(cid, prepared, comp_ids)
        changes: dict[str, float] = {
            v: self._fixed.get(v, 0.0) for v in new_vars if v not in self._witness
        }
        values = _Values(changes, self._witness, self._fixed)
        violated = [r for r in prepared if not _row_ok(r, values)]
        if not violated:
            self.stats["witness"] += 1
            self._commit_add(cid, original, prepared, comp_ids, changes)
            return
        by_var: dict[str, list[_Row]] = {}
        for r in prepared:
            for v in r.vars:
                by_var.setdefault(v, []).append(r)
        if self._repair_enabled:
            repaired = self._repair(violated, prepared, by_var, changes, locked=set())
            if repaired is not None:
                self.stats["repair"] += 1
                self._commit_add(cid, original, prepared, comp_ids, repaired)
                return
        cids = {c for k in comp_ids for c in self._comps[k].cids}
        old_rows = [r for c in cids for r in self._prep[c]]
        fixed = {v: self._fixed[v] for v in self._vars_of(comp_ids) | new_vars if v in self._fixed}
        all_rows = old_rows + prepared
        verdict, box = _propagate(all_rows, fixed) if len(all_rows) <= PROPAGATE_MAX_ROWS else ("unknown", {})
        if verdict == "entailed":
            self.stats["propagation"] += 1
            self._commit_add(cid, original, prepared, comp_ids,
                             _clamp_into(box, {v: values[v] for v in box}))
            return
        res = _solve(all_rows, fixed) if verdict == "unknown" else _LPResult("infeasible", {})
        if res.status != "feasible":
            groups = {c: list(self._prep[c]) for c in cids}
            groups[cid] = prepared
            conflict, values2 = self._conflict(groups, fixed, proposed_cid=cid)
            if conflict is not None:
                self.stats["rejected"] += 1
                raise conflict
            res = _LPResult("feasible", values2 or {})
        self.stats["lp"] += 1
        self._commit_add(cid, original, prepared, comp_ids, _blend(res.values, values, violated, all_rows))

    def remove(self, cid: str) -> None:
        """Remove constraint ``cid``; KeyError if unknown. Never infeasible."""
        if cid not in self._rows:
            raise KeyError(cid)
        del self._rows[cid]
        prepared = self._prep.pop(cid)
        touched = {v for r in prepared for v in r.vars}
        if not touched:
            return
        comp = self._comps.pop(self._comp_of[next(iter(touched))])
        for v in touched:
            self._var_rows[v] = [r for r in self._var_rows[v] if r.cid != cid]
        comp.cids.discard(cid)
        for v in list(comp.vars):
            del self._comp_of[v]
            if not self._var_rows[v]:
                del self._var_rows[v]
                self._witness.pop(v, None)
                comp.vars.discard(v)
        self._split(comp)

    def fix(self, var: str, value: float | None) -> None:
        """Fix ``var`` to a fact's value, or unfix it (``None``).

        Raises :class:`Conflict` and changes nothing if the fixed value is infeasible
        with the constraints and the other fixed variables. O(1) for a variable that
        is in no constraint.
        """
        if value is None:
            self._fixed.pop(var, None)
            return
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"cannot fix {var!r} to {value}")
        if var not in self._var_rows:
            self.stats["free"] += 1
            self._fixed[var] = value
            return
        if self._fixed.get(var) == value:
            return
        changes = {var: value}
        fixed = dict(self._fixed)
        fixed[var] = value
        values = _Values(changes, self._witness, fixed)
        violated = [r for r in self._var_rows[var] if not _row_ok(r, values)]
        if not violated:
            self.stats["witness"] += 1
            self._commit_fix(var, value, changes)
            return
        if self._repair_enabled:
            repaired = self._repair(violated, [], {}, changes, locked={var}, fixed=fixed)
            if repaired is not None:
                self.stats["repair"] += 1
                self._commit_fix(var, value, repaired)
                return
        comp = self._comps[self._comp_of[var]]
        rows = [r for c in comp.cids for r in self._prep[c]]
        cfixed = {v: fixed[v] for v in comp.vars if v in fixed}
        verdict, box = _propagate(rows, cfixed) if len(rows) <= PROPAGATE_MAX_ROWS else ("unknown", {})
        if verdict == "entailed":
            self.stats["propagation"] += 1
            self._commit_fix(var, value, _clamp_into(box, {v: values[v] for v in box}))
            return
        res = _solve(rows, cfixed) if verdict == "unknown" else _LPResult("infeasible", {})
        if res.status != "feasible":
            groups = {c: list(self._prep[c]) for c in comp.cids}
            conflict, values2 = self._conflict(groups, cfixed, proposed_fact=var)
            if conflict is not None:
                self.stats["rejected"] += 1
                raise conflict
            res = _LPResult("feasible", values2 or {})
        self.stats["lp"] += 1
        self._commit_fix(var, value, _blend(res.values, values, violated, rows))

    # ------------------------------------------------------------------ internals

    def _check_size(self, cid: str, prepared: Sequence[_Row], comp_ids: Iterable[int]) -> None:
        """Refuse a constraint that would make a component larger than the limit: every
        later change in it is checked by LPs over the whole component."""
        terms = sum(len(r.vars) for r in prepared) + sum(self._comps[k].terms for k in comp_ids)
        if terms > self.max_component_terms:
            raise over(f"constraint {cid} would join linear constraints of {terms:,} terms in all (they share "
                       "keys, so each change among them is checked together)", terms, "MAX_COMPONENT_TERMS",
                       "use separate keys for unrelated constraints, or retract ones no longer needed")

    def _vars_of(self, comp_ids: Iterable[int]) -> set[str]:
        return {v for k in comp_ids for v in self._comps[k].vars}

    def _commit_add(
        self, cid: str, original: tuple[Linear, ...], prepared: list[_Row], comp_ids: set[int], values: Mapping[str, float]
    ) -> None:
        """Store an accepted constraint, merge components, update the witness."""
        self._rows[cid] = original
        self._prep[cid] = tuple(prepared)
        for r in prepared:
            for v in r.vars:
                self._var_rows.setdefault(v, []).append(r)
        comps = sorted((self._comps[k] for k in comp_ids), key=lambda c: len(c.vars), reverse=True)
        if comps:
            target_id = self._comp_of[next(iter(comps[0].vars))]
            target = comps[0]
        else:
            target_id, target = self._new_component()
        for other in comps[1:]:
            other_id = self._comp_of[next(iter(other.vars))]
            target.vars |= other.vars
            target.cids |= other.cids
            target.terms += other.terms
            for v in other.vars:
                self._comp_of[v] = target_id
            del self._comps[other_id]
        target.cids.add(cid)
        target.terms += sum(len(r.vars) for r in prepared)
        for r in prepared:
            for v in r.vars:
                if v not in target.vars:
                    target.vars.add(v)
                    self._comp_of[v] = target_id
        for v, x in values.items():
            if v in self._var_rows:
                self._witness[v] = x
        for v in target.vars:
            if v in self._fixed:
                self._witness[v] = self._fixed[v]

    def _commit_fix(self, var: str, value: float, values: Mapping[str, float]) -> None:
        self._fixed[var] = value
        for v, x in values.items():
            if v in self._var_rows:
                self._witness[v] = self._fixed.get(v, x)
        self._witness[var] = value

    def _new_component(self) -> tuple[int, _Component]:
        k = self._next_comp
        self._next_comp += 1
        comp = _Component()
        self._comps[k] = comp
        return k, comp

    def _split(self, comp: _Component) -> None:
        """Re-derive the connected components of ``comp``'s variables."""
        left = set(comp.vars)
        while left:
            seed = left.pop()
            k, new = self._new_component()
            stack = [seed]
            new.vars.add(seed)
            while stack:
                v = stack.pop()
                self._comp_of[v] = k
                for cid in {r.cid for r in self._var_rows[v]} - new.cids:
                    new.cids.add(cid)
                    new.terms += sum(len(r.vars) for r in self._prep[cid])
                    for r in self._prep[cid]:  # all rows of a constraint connect
                        for u in r.vars:
                            if u not in new.vars:
                                new.vars.add(u)
                                left.discard(u)
                                stack.append(u)

    def _rows_with(self, v: str, by_var: Mapping[str, list[_Row]]) -> list[_Row]:
        return self._var_rows.get(v, []) + by_var.get(v, [])

    def _repair(
        self,
        violated: list[_Row],
        new_rows: list[_Row],
        by_var: Mapping[str, list[_Row]],
        changes: dict[str, float],
        locked: set[str],
        fixed: Mapping[str, float] | None = None,
    ) -> dict[str, float] | None:
        """Move one free variable per violated row inside the interval its rows
        allow; the changed assignment if every touched row then holds, else None."""
        fixed = self._fixed if fixed is None else fixed
        changes = dict(changes)
        values = _Values(changes, self._witness, fixed)
        moved: set[str] = set()
        for row in violated:
            if _row_ok(row, values):
                continue
            for v in sorted(row.vars, key=lambda u: -abs(row.coef[u])):
                if v in locked or v in fixed:
                    continue
                span = self._interval(v, self._rows_with(v, by_var), values)
                if span is None:
                    continue
                changes[v] = _pick(span, values[v])
                moved.add(v)
                if _row_ok(row, values):
                    break
            else:
                return None
        check = {id(r): r for r in new_rows}
        for v in moved | locked:
            for r in self._rows_with(v, by_var):
                check[id(r)] = r
        if all(_row_ok(r, values) for r in check.values()):
            return changes
        return None

    @staticmethod
    def _interval(v: str, rows: Iterable[_Row], values: Mapping[str, float]) -> tuple[float, float] | None:
        """The values of ``v`` that keep every row in ``rows`` true, the others fixed."""
        lo, hi = -_INF, _INF
        for r in rows:
            a = r.coef[v]
            rest = sum(c * values[u] for u, c in zip(r.vars, r.coefs, strict=False) if u != v)
            lo_r, hi_r = (r.lo - rest) / a, (r.hi - rest) / a
            if a < 0:
                lo_r, hi_r = hi_r, lo_r
            lo, hi = max(lo, lo_r), min(hi, hi_r)
        if not lo <= hi:
            return None
        return lo, hi

    def _conflict(
        self,
        groups: dict[str, list[_Row]],
        facts: Mapping[str, float],
        proposed_cid: str | None = None,
        proposed_fact: str | None = None,
    ) -> tuple[Conflict | None, dict[str, float] | None]:
        """A minimal infeasible subset of ``groups`` (ids) and ``facts`` (fixed vars).

        Returns ``(None, witness)`` if the whole set is in fact feasible.
        """

        Sets = tuple[set[str], set[str]]

        spent = [0]  # terms of the LPs solved (CONFLICT_WORK_BUDGET)

        def test(cids: set[str], fvars: set[str]) -> tuple[bool, Sets | None, dict[str, float]]:
            """(infeasible?, the Farkas ray's support if any, the witness if feasible)."""
            rows = [r for c in sorted(cids) for r in groups[c]]
            spent[0] += max(50, sum(len(r.vars) for r in rows))  # a tiny LP still costs its set-up
            res = _solve(rows, {v: facts[v] for v in fvars}, ray=True)
            if res.status != "infeasible":
                return False, None, res.values
            if res.ray_rows is None or res.ray_cols is None:
                return True, None, {}
            ray = ({rows[i].cid for i in res.ray_rows} | (keep_c & cids), set(res.ray_cols) | (keep_f & fvars))
            return True, ray, {}

        keep_c = {proposed_cid} if proposed_cid else set()
        keep_f = {proposed_fact} if proposed_fact else set()
        s_c = set(groups)
        mentioned = {v for g in groups.values() for r in g for v in r.vars}
        s_f = {v for v in facts if v in mentioned}
        infeasible, ray, witness = test(s_c, s_f)
        if not infeasible:
            return None, witness
        # Deletion filter. A member stays when the set without it is feasible; the
        # first pass also shrinks to each infeasible LP's ray support (unverified,
        # so the result is checked and the filter rerun without rays if needed).
        # Past CONFLICT_WORK_BUDGET the filter stops with the last set proved infeasible.
        verified: Sets = (s_c, s_f)
        sc, sf = ray or verified
        cut = False
        for use_rays in (True, False):
            if not use_rays:
                sc, sf = verified
            members = [("c", c) for c in sorted(sc - keep_c)] + [("f", v) for v in sorted(sf - keep_f)]
            for kind, m in members:
                if spent[0] > CONFLICT_WORK_BUDGET:
                    sc, sf = verified
                    cut = True
                    break
                if m not in (sc if kind == "c" else sf):
                    continue
                tc, tf = (sc - {m}, sf) if kind == "c" else (sc, sf - {m})
                infeasible, ray, _ = test(tc, tf)
                if infeasible:
                    verified = (tc, tf)
                    sc, sf = (ray or verified) if use_rays else verified
            if cut or (sc, sf) == verified or test(sc, sf)[0]:
                break
        cids = ([proposed_cid] if proposed_cid in sc else []) + sorted(sc - keep_c)
        fvars = ([proposed_fact] if proposed_fact in sf else []) + sorted(sf - keep_f)
        what = f"constraint {proposed_cid!r}" if proposed_cid else f"fixing {proposed_fact!r}"
        reason = f"{what} conflicts with constraints {cids} and fixed {fvars}"
        if cut:
            self.stats["conflict_cut"] += 1
            reason += (f" (perhaps not a minimal set: the search stopped at CONFLICT_WORK_BUDGET = "
                       f"{CONFLICT_WORK_BUDGET:,} terms)")
        return Conflict(cids, fvars, reason=reason, minimal=not cut), None


def _blend(
    vertex: dict[str, float], start: Mapping[str, float], violated: Sequence[_Row], rows: Sequence[_Row]
) -> dict[str, float]:
    """A witness between the LP's (vertex) solution and the previous witness.

    ``start`` (the old witness with the change applied) satisfies every row but
    ``violated``; ``vertex`` satisfies all. Points ``lam*start + (1-lam)*vertex``
    with ``lam`` at half the largest value that keeps ``violated`` true are
    feasible and usually far from the boundary, so later changes are more often
    decided by the witness alone. Falls back to ``vertex`` if the blend does not
    verify (rounding) or brings nothing.
    """
    lam = 1.0
    for r in violated:
        at_v = sum(c * vertex[v] for v, c in zip(r.vars, r.coefs, strict=False))
        at_s = sum(c * start[v] for v, c in zip(r.vars, r.coefs, strict=False))
        if at_s > r.hi:
            lam = min(lam, (r.hi - at_v) / (at_s - at_v))
        elif at_s < r.lo:
            lam = min(lam, (r.lo - at_v) / (at_s - at_v))
    lam = 0.5 * max(lam, 0.0)
    if lam <= 1e-6:
        return vertex
    blended = {v: lam * start[v] + (1.0 - lam) * x for v, x in vertex.items()}
    return blended if all(_row_ok(r, blended) for r in rows) else vertex


def _pick(span: tuple[float, float], current: float) -> float:
    """A point of ``span`` for a repaired variable: the midpoint if bounded, else
    the current value reflected across the violated bound (keeps the scale)."""
    lo, hi = span
    if lo <= current <= hi:
        return current
    if math.isfinite(lo) and math.isfinite(hi):
        return 0.5 * (lo + hi)
    return 2 * lo - current if current < lo else 2 * hi - current


# --------------------------------------------------------------------------- benchmark


def _random_instance(n_vars: int, n_rows: int, rng: np.random.Generator) -> tuple[list[Linear], dict[str, float], np.ndarray]:
    """A connected feasible component: rows over 2-4 variables, a few equalities,
    a few fixed variables; all hold at a hidden point ``x0``."""
    names = [f"v{i:02d}" for i in range(n_vars)]
    x0 = rng.uniform(-1, 1, n_vars)
    rows: list[Linear] = []
    for i in range(n_rows):
        if i < n_vars - 1:
            idx = [i, i + 1]
        else:
            idx = list(rng.choice(n_vars, int(rng.integers(2, 5)), replace=False))
        a = rng.normal(size=len(idx))
        act = float(a @ x0[idx])
        coeffs = tuple(sorted((names[j], float(c)) for j, c in zip(idx, a, strict=False)))
        if i % 20 == 7:
            rows.append(Linear(coeffs, "==", act))
        else:
            rows.append(Linear(coeffs, "<=", act + float(rng.uniform(0.05, 1.0))))
    fixed = {names[j]: float(x0[j]) for j in rng.choice(n_vars, 5, replace=False)}
    return rows, fixed, x0


def _random_row(names: list[str], rng: np.random.Generator) -> tuple[tuple[tuple[str, float], ...], np.ndarray, list[str]]:
    idx = sorted(rng.choice(len(names), 3, replace=False))
    a = rng.normal(size=3)
    vs = [names[j] for j in idx]
    return tuple(zip(vs, map(float, a), strict=False)), a, vs


def bench_linear(n_vars: int = 50, n_rows: int = 100, trials: int = 200, seed: int = 0) -> dict:
    """Time :meth:`LinearSystem.add` of one random 3-variable row on a connected
    ``n_vars``-variable, ``n_rows``-row component.

    ``linear_check_p50_ms``: the witness already satisfies the row (no solver).
    ``linear_check_lp_p50_ms``: the witness violates the (feasible) row and local
    repair is disabled, so the LP decides. ``linear_naive_p50_ms``: building a
    cvxpy problem of the whole component plus the row (matrix form) and solving it
    with HiGHS. Extra keys: the same violated rows with repair enabled, the share
    of them repair settled, and the p50 of a rejection (LP + minimal conflict).
    """
    import cvxpy as cp
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    rows, fixed, _ = _random_instance(n_vars, n_rows, rng)
    names = [f"v{i:02d}" for i in range(n_vars)]
    system = LinearSystem()
    for i, r in enumerate(rows):
        system.add(f"r{i}", [r])
    for v, x in fixed.items():
        system.fix(v, x)

    def timed(lin: Linear) -> tuple[float, bool]:
        t0 = time.perf_counter()
        try:
            system.add("trial", [lin])
            ok = True
        except Conflict:
            ok = False
        dt = (time.perf_counter() - t0) * 1e3
        if ok:
            system.remove("trial")
        return dt, ok

    def lp_min(coeffs: tuple[tuple[str, float], ...]) -> float | None:
        """The least value of the row's left side over the feasible set (None: -inf)."""
        prows = [r for c in system._prep for r in system._prep[c]]  # noqa: SLF001 (a bench of this file's class)
        res = _solve(prows, dict(system.fixed()), objective=dict(coeffs))
        return sum(c * res.values[v] for v, c in coeffs) if res.status == "feasible" else None

    fast: list[float] = []
    for _ in range(trials):
        coeffs, a, vs = _random_row(names, rng)
        act = sum(c * system.witness(v) for v, c in coeffs)  # type: ignore[operator, misc]
        fast.append(timed(Linear(coeffs, "<=", act + float(rng.uniform(0.1, 1.0))))[0])

    def violated_row() -> Linear:
        while True:
            coeffs, a, vs = _random_row(names, rng)
            act = sum(c * system.witness(v) for v, c in coeffs)  # type: ignore[operator, misc]
            low = lp_min(coeffs)
            if low is None or act - low > 1e-3:
                gap = 1.0 if low is None else act - low
                return Linear(coeffs, "<=", act - float(rng.uniform(0.2, 0.8)) * gap)

    lp_times: list[float] = []
    system._repair_enabled = False  # noqa: SLF001 (the bench measures the LP path of this file's class)
    for _ in range(trials):
        lp_times.append(timed(violated_row())[0])
    system._repair_enabled = True  # noqa: SLF001 (as above)
    before = system.stats["repair"]
    mixed: list[float] = []
    for _ in range(trials):
        mixed.append(timed(violated_row())[0])
    repaired = system.stats["repair"] - before

    rejects: list[float] = []
    for _ in range(max(10, trials // 10)):
        while True:
            coeffs, a, vs = _random_row(names, rng)
            low = lp_min(coeffs)
            if low is not None:
                break
        dt, ok = timed(Linear(coeffs, "<=", low - float(rng.uniform(0.1, 1.0))))
        if not ok:
            rejects.append(dt)

    col = {v: j for j, v in enumerate(names)}
    naive: list[float] = []
    for _ in range(trials):
        coeffs, a, vs = _random_row(names, rng)
        act = sum(c * system.witness(v) for v, c in coeffs)  # type: ignore[operator, misc]
        new = Linear(coeffs, "<=", act + 0.5)
        t0 = time.perf_counter()
        all_rows = list(rows) + [new]
        le = [r for r in all_rows if r.op == "<="]
        eq = [r for r in all_rows if r.op == "=="]

        def matrix(rs: list[Linear]) -> sp.csr_matrix:
            data = [c for r in rs for _, c in r.coeffs]
            ri = [i for i, r in enumerate(rs) for _ in r.coeffs]
            ci = [col[v] for r in rs for v, _ in r.coeffs]
            return sp.csr_matrix((data, (ri, ci)), shape=(len(rs), n_vars))

        xs = cp.Variable(n_vars)
        cons = [matrix(le) @ xs <= np.array([r.rhs for r in le]), matrix(eq) @ xs == np.array([r.rhs for r in eq])]
        fidx = [col[v] for v in fixed]
        cons.append(xs[fidx] == np.array([fixed[v] for v in fixed]))
        prob = cp.Problem(cp.Minimize(0), cons)
        prob.solve(solver="HIGHS")
        naive.append((time.perf_counter() - t0) * 1e3)
        assert prob.status == "optimal"

    def p50(xs: list[float]) -> float:
        return float(np.median(xs)) if xs else float("nan")

    return {
        "linear_check_p50_ms": p50(fast),
        "linear_check_lp_p50_ms": p50(lp_times),
        "linear_naive_p50_ms": p50(naive),
        "linear_check_violated_p50_ms": p50(mixed),
        "linear_repair_share": repaired / trials,
        "linear_reject_p50_ms": p50(rejects),
    }
