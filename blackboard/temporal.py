"""An incremental Simple Temporal Network (STN).

Time points are nodes; an edge ``u -> v`` of weight ``w`` means ``t_v - t_u <= w``.
The origin :data:`blackboard.expr.ORIGIN` is time 0. A :class:`Difference`
``lo <= t_b - t_a <= hi`` becomes the edges ``a -> b`` (``hi``) and ``b -> a``
(``-lo``); a fixed time point ``t_x = s`` becomes ``ORIGIN -> x`` (``s``) and
``x -> ORIGIN`` (``-s``).

Consistency is kept incrementally, never by an all-pairs recheck. The network holds a
*potential* ``p``, one feasible solution: ``p(v) - p(u) <= w`` on every edge, so every
reduced cost ``w + p(u) - p(v)`` is non-negative. A new edge the potential already
satisfies costs O(1). Otherwise the potential is repaired by a Dijkstra search from the
edge's head over reduced costs that visits only the nodes whose potential must drop; if
it reaches the edge's tail the new edge closes a negative cycle, and the predecessor
edges along the search give that cycle, which is reported as the explanation
(Ramalingam, Song, Joskowicz & Miller 1999, "Solving systems of difference constraints
incrementally"; Cesta & Oddi 1996). Removing edges keeps the potential feasible.

Windows (earliest, latest) come from two Dijkstra searches over reduced costs, one from
the origin and one to it.
"""
from __future__ import annotations

import heapq
import math
import random
import statistics
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

from tca.blackboard.conflict import Conflict

__all__ = ["TemporalNetwork", "bench_temporal", "ORIGIN"]

try:  # the one name shared with the expression module; "@0" is its documented value
    from tca.blackboard.expr import ORIGIN
except ImportError:  # pragma: no cover - only while expr.py is being written
    ORIGIN = "@0"

#: Tolerance: a cycle must be more negative than this to count as a contradiction.
EPS = 1e-9
# Cycles are judged with a tolerance relative to the magnitudes involved: time points are
# seconds since the Unix epoch (~1.8e9), where one float64 ulp is ~2.4e-7.
REL_EPS = 1e-12
# Where a point with no anchor starts: this far beyond the latest fixed value. Time points
# of plans are fixed one after another as they happen; starting the free ones "later than
# anything fixed" keeps each fix from repairing the potential of every future point.
FAR_AHEAD = 1e6

_FACT = "fact"
_CONSTRAINT = "constraint"


@dataclass(frozen=True, slots=True)
class _Edge:
    """``t_v - t_u <= w``, put there by a constraint or by a fixed time point."""

    eid: int
    u: str
    v: str
    w: float
    kind: str  # _CONSTRAINT or _FACT
    name: str  # constraint id, or the fixed time point


class TemporalNetwork:
    """Hard temporal constraints between time points, kept consistent incrementally."""

    def __init__(self) -> None:
        self._out: dict[str, dict[int, _Edge]] = {ORIGIN: {}}
        self._in: dict[str, dict[int, _Edge]] = {ORIGIN: {}}
        self._p: dict[str, float] = {ORIGIN: 0.0}
        self._far = 0.0  # see FAR_AHEAD
        self._cons: dict[str, tuple] = {}
        self._cedges: dict[str, list[int]] = {}
        self._fixed: dict[str, tuple[float, list[int]]] = {}
        self._edges: dict[int, _Edge] = {}
        self._next = 0

    # -- public ------------------------------------------------------------------
    def add(self, cid: str, rows: Sequence) -> None:
        """Add constraint ``cid`` (its :class:`Difference` rows).

        Raises :class:`Conflict` with the constraints and fixed time points of a negative
        cycle, and changes nothing, if the network would become inconsistent.
        """
        if cid in self._cons:
            raise ValueError(f"constraint {cid!r} is already in the temporal network")
        rows = tuple(rows)
        edges: list[tuple[str, str, float]] = []
        for d in rows:
            if d.hi is not None:
                edges.append((d.a, d.b, float(d.hi)))
            if d.lo is not None:
                edges.append((d.b, d.a, -float(d.lo)))
        eids = self._insert_all(edges, _CONSTRAINT, cid)
        self._cons[cid] = rows
        self._cedges[cid] = eids

    def remove(self, cid: str) -> None:
        """Remove constraint ``cid`` (``KeyError`` if unknown). Never inconsistent."""
        eids = self._cedges.pop(cid)
        del self._cons[cid]
        for eid in eids:
            self._delete_edge(eid)

    def fix(self, tp: str, value: float | None) -> None:
        """Fix time point ``tp`` at ``value`` seconds (``None`` frees it).

        Raises :class:`Conflict` (``facts`` includes ``tp``) and changes nothing if the
        value is inconsistent with the constraints and the other fixed points.
        """
        if tp == ORIGIN:
            raise ValueError("the origin is fixed at 0 and cannot be refixed")
        old = self._fixed.get(tp)
        if value is None:
            if old is not None:
                del self._fixed[tp]
                for eid in old[1]:
                    self._delete_edge(eid)
            return
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"cannot fix {tp} at {value}")
        # New unanchored points start "late" (see _ensure): fixing points at increasing
        # times then lowers potentials instead of pushing every future point ahead.
        self._far = max(self._far, value + FAR_AHEAD)
        if old is not None and old[0] == value:
            return
        saved = [self._edges[eid] for eid in old[1]] if old is not None else []
        saved_p = self._p.get(tp)
        for e in saved:
            self._delete_edge(e.eid)
        try:
            eids = self._insert_all([(ORIGIN, tp, value), (tp, ORIGIN, -value)], _FACT, tp)
        except Conflict:
            if saved and tp not in self._p and saved_p is not None:
                self._new_node(tp, saved_p)
            for e in saved:  # the restored potential satisfied them before
                self._link(e)
            raise
        self._fixed[tp] = (value, eids)

    def window(self, tp: str) -> tuple[float | None, float | None]:
        """``(earliest, latest)`` time of ``tp``; ``None`` for an unbounded side."""
        if tp not in self._p:
            return (None, None)
        if tp in self._fixed:
            v = self._fixed[tp][0]
            return (v, v)
        if tp == ORIGIN:
            return (0.0, 0.0)
        back = self._search(ORIGIN, forward=False, target=tp)
        fwd = self._search(ORIGIN, forward=True, target=tp)
        return self._window_of(tp, back, fwd)

    def windows(self) -> dict[str, tuple[float | None, float | None]]:
        """``(earliest, latest)`` of every time point, from two single-source searches."""
        back = self._search(ORIGIN, forward=False)
        fwd = self._search(ORIGIN, forward=True)
        return {tp: self._window_of(tp, back, fwd) for tp in self._p if tp != ORIGIN}

    def points(self) -> set[str]:
        """Every time point some constraint or fix mentions (the origin excluded)."""
        return {tp for tp in self._p if tp != ORIGIN}

    def constraints(self) -> Mapping[str, tuple]:
        """The constraints, by id, as their :class:`Difference` rows."""
        return dict(self._cons)

    def fixed(self) -> dict[str, float]:
        """The fixed time points and their values."""
        return {tp: v for tp, (v, _) in self._fixed.items()}

    def solution(self) -> dict[str, float]:
        """One consistent assignment of every time point (the maintained potential)."""
        p0 = self._p[ORIGIN]
        return {tp: p - p0 for tp, p in self._p.items() if tp != ORIGIN}

    def edges(self) -> list[tuple[str, str, float]]:
        """All edges ``(u, v, w)`` meaning ``t_v - t_u <= w`` (for checks and oracles)."""
        return [(e.u, e.v, e.w) for es in self._out.values() for e in es.values()]

    def __len__(self) -> int:
        return len(self._p) - 1

    # -- edges -------------------------------------------------------------------
    def _insert_all(self, edges: list[tuple[str, str, float]], kind: str, name: str) -> list[int]:
        """Insert edges one by one; on a negative cycle undo them all and raise."""
        undo: list[tuple[str, float]] = []
        created: list[str] = []
        inserted: list[_Edge] = []
        try:
            for u, v, w in edges:
                if u == v:
                    if w < -EPS:
                        raise self._conflict([], kind, name)
                    continue  # a satisfied self-loop constrains nothing
                for node in (u, v):
                    if node not in self._p:
                        created.append(node)
                self._ensure(u, v, w)
                p = self._p
                if p[v] - p[u] > w:
                    undo.extend(self._repair(u, v, w, kind, name))
                e = _Edge(self._next, u, v, w, kind, name)
                self._next += 1
                self._link(e)
                inserted.append(e)
        except Conflict:
            for e in reversed(inserted):
                self._unlink(e)
            for node, old in reversed(undo):
                self._p[node] = old
            for node in created:
                self._drop_if_isolated(node)
            raise
        return [e.eid for e in inserted]

    def _ensure(self, u: str, v: str, w: float) -> None:
        """Create missing end points with a potential that already satisfies the edge."""
        p = self._p
        if u not in p and v not in p:
            base = max(p[ORIGIN], self._far + p[ORIGIN])
            self._new_node(u, base)
            self._new_node(v, base + min(w, 0.0))
        elif v not in p:
            self._new_node(v, p[u] + w)
        elif u not in p:
            self._new_node(u, p[v] - w)

    def _new_node(self, node: str, potential: float) -> None:
        self._p[node] = potential
        self._out[node] = {}
        self._in[node] = {}

    def _link(self, e: _Edge) -> None:
        self._edges[e.eid] = e
        self._out[e.u][e.eid] = e
        self._in[e.v][e.eid] = e

    def _unlink(self, e: _Edge) -> None:
        del self._edges[e.eid]
        del self._out[e.u][e.eid]
        del self._in[e.v][e.eid]

    def _delete_edge(self, eid: int) -> None:
        e = self._edges[eid]
        self._unlink(e)
        self._drop_if_isolated(e.u)
        self._drop_if_isolated(e.v)

    def _drop_if_isolated(self, node: str) -> None:
        if node != ORIGIN and node in self._p and not self._out[node] and not self._in[node]:
            del self._p[node], self._out[node], self._in[node]

    # -- the incremental repair ----------------------------------------------------
    def _repair(self, u: str, v: str, w: float, kind: str, name: str) -> list[tuple[str, float]]:
        """Lower potentials so that ``p(v) - p(u) <= w`` holds; raise on a negative cycle.

        Dijkstra from ``v`` over reduced costs of the *old* potential; a node ``x``
        reached with key ``k < 0`` must drop by ``-k``. Reaching ``u`` with ``k < 0``
        means the cycle ``u -> v ~> u`` has weight ``k``. Returns the undo log.
        """
        p = self._p
        out = self._out
        delta = p[u] + w - p[v]
        key: dict[str, float] = {v: delta}
        pred: dict[str, _Edge | None] = {v: None}
        done: dict[str, float] = {}
        heap: list[tuple[float, str]] = [(delta, v)]
        pop, push = heapq.heappop, heapq.heappush
        while heap:
            k, x = pop(heap)
            if x in done:
                continue
            done[x] = k
            px = p[x] + k
            for e in out[x].values():
                y = e.v
                if y in done:
                    continue
                nk = px + e.w - p[y]
                if nk < 0.0 and nk < key.get(y, 0.0):
                    if y == u:
                        if nk < -(EPS + REL_EPS * (abs(px) + abs(e.w) + abs(p[y]))):
                            pred[y] = e
                            raise self._cycle(pred, u, kind, name)
                        continue  # a zero-weight cycle (within tolerance): u stays put
                    key[y] = nk
                    pred[y] = e
                    push(heap, (nk, y))
        undo = [(x, p[x]) for x in done]
        for x, k in done.items():
            p[x] += k
        return undo

    def _cycle(self, pred: dict[str, _Edge | None], u: str, kind: str, name: str) -> Conflict:
        labels: list[tuple[str, str]] = []
        e = pred[u]
        while e is not None:
            labels.append((e.kind, e.name))
            e = pred[e.u]
        return self._conflict(labels, kind, name)

    @staticmethod
    def _conflict(labels: list[tuple[str, str]], kind: str, name: str) -> Conflict:
        labels = [(kind, name)] + labels
        cons = [n for k, n in labels if k == _CONSTRAINT]
        facts = [n for k, n in labels if k == _FACT]
        return Conflict(constraints=cons, facts=facts, reason="negative cycle in the temporal network")

    # -- windows -------------------------------------------------------------------
    def _search(self, source: str, forward: bool, target: str | None = None) -> dict[str, float]:
        """Reduced-cost distances from (``forward``) or to ``source``."""
        p = self._p
        adj = self._out if forward else self._in
        dist: dict[str, float] = {}
        best = {source: 0.0}
        heap = [(0.0, source)]
        pop, push = heapq.heappop, heapq.heappush
        while heap:
            d, x = pop(heap)
            if x in dist:
                continue
            dist[x] = d
            if x == target:
                break
            px = p[x]
            for e in adj[x].values():
                if forward:
                    y = e.v
                    rc = e.w + px - p[y]
                else:
                    y = e.u
                    rc = e.w + p[y] - px
                if y in dist:
                    continue
                nd = d + (rc if rc > 0.0 else 0.0)
                if nd < best.get(y, float("inf")):
                    best[y] = nd
                    push(heap, (nd, y))
        return dist

    def _window_of(self, tp: str, back: dict[str, float], fwd: dict[str, float]) -> tuple[float | None, float | None]:
        if tp in self._fixed:
            v = self._fixed[tp][0]
            return (v, v)
        p, p0 = self._p[tp], self._p[ORIGIN]
        earliest = p - p0 - back[tp] if tp in back else None
        latest = fwd[tp] - p0 + p if tp in fwd else None
        return (earliest, latest)


# -- benchmark ---------------------------------------------------------------------
def _random_network(n: int, rng: random.Random) -> tuple[TemporalNetwork, list[str], dict[str, float]]:
    """A plan-like consistent network: n/2 activities with durations, precedences, deadlines."""
    from tca.blackboard.expr import Difference

    net = TemporalNetwork()
    acts = max(1, n // 2)
    times: dict[str, float] = {}
    tps: list[str] = []
    t = 0.0
    for i in range(acts):
        s, e = f"start(a{i})", f"end(a{i})"
        dur = rng.uniform(1.0, 20.0)
        t += rng.uniform(0.0, 5.0)
        times[s], times[e] = t, t + dur
        tps += [s, e]
        net.add(f"d{i}", [Difference(s, e, dur * 0.8, dur * 1.2)])
    k = 0
    for i in range(acts):  # precedences consistent with the hidden schedule
        for _ in range(2):
            j = rng.randrange(acts)
            a, b = f"end(a{i})", f"start(a{j})"
            gap = times[b] - times[a]
            net.add(f"p{k}", [Difference(a, b, gap - rng.uniform(0, 30), None)])
            k += 1
    for i in range(0, acts, 10):  # release times and deadlines from the origin
        s = f"start(a{i})"
        net.add(f"w{i}", [Difference(ORIGIN, s, times[s] - 50.0, times[s] + 50.0)])
    return net, tps, times


def _floyd_warshall_consistent(net: TemporalNetwork) -> bool:
    """Full recheck: all-pairs shortest paths in NumPy; consistent iff no negative diagonal."""
    import numpy as np

    nodes = [ORIGIN] + sorted(net.points())
    index = {n: i for i, n in enumerate(nodes)}
    m = len(nodes)
    d = np.full((m, m), np.inf)
    np.fill_diagonal(d, 0.0)
    for u, v, w in net.edges():
        i, j = index[u], index[v]
        if w < d[i, j]:
            d[i, j] = w
    for k in range(m):
        np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :], out=d)
    return bool((np.diagonal(d) >= -EPS).all())


def bench_temporal(n: int = 1000, trials: int = 200, seed: int = 0, full_trials: int = 3) -> dict:
    """Median time to add one constraint to an ``n``-point network, incrementally and by a
    NumPy Floyd-Warshall recheck of the same network (run only ``full_trials`` times).

    Returns ``{"temporal_check_p50_ms", "temporal_full_p50_ms", ...}``; also the share of
    trials that were rejected and the network size.
    """
    from tca.blackboard.expr import Difference

    rng = random.Random(seed)
    net, tps, times = _random_network(n, rng)
    samples: list[float] = []
    rejected = 0
    sol = net.solution()
    for t in range(trials):
        a, b = rng.sample(tps, 2)
        # Make the trial demanding: a bound near the tightest feasible one, so that about
        # a quarter are rejected and most of the rest force a repair of the potential.
        back = net._search(a, forward=False, target=b)  # noqa: SLF001 (a bench of this file's class) reduced distance b -> a
        if b in back:
            least = -(back[b] - net._p[b] + net._p[a])  # noqa: SLF001 (as above) min feasible t_b - t_a
            hi = least + rng.uniform(-10.0, 30.0)
        else:
            hi = sol[b] - sol[a] - rng.uniform(0.0, 30.0)
        cid = f"x{t}"
        t0 = time.perf_counter()
        try:
            net.add(cid, [Difference(a, b, None, hi)])
            ok = True
        except Conflict:
            ok = False
        samples.append((time.perf_counter() - t0) * 1e3)
        if ok:
            net.remove(cid)
            sol = net.solution()
        else:
            rejected += 1
    full: list[float] = []
    for _ in range(max(1, full_trials)):
        a, b = rng.sample(tps, 2)
        net.add("full", [Difference(a, b, None, times[b] - times[a] + 10.0)])
        t0 = time.perf_counter()
        _floyd_warshall_consistent(net)
        full.append((time.perf_counter() - t0) * 1e3)
        net.remove("full")
    return {
        "temporal_check_p50_ms": statistics.median(samples),
        "temporal_check_p95_ms": sorted(samples)[int(0.95 * (len(samples) - 1))],
        "temporal_full_p50_ms": statistics.median(full),
        "temporal_points": len(net),
        "temporal_rejected_share": rejected / max(1, trials),
    }
