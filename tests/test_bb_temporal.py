"""The incremental temporal network against exact oracles."""
from __future__ import annotations

import math
import random

import pytest

from tca.blackboard.conflict import Conflict
from tca.blackboard.expr import ORIGIN, Difference
from tca.blackboard.temporal import TemporalNetwork, bench_temporal

INF = math.inf


# -- oracles ----------------------------------------------------------------------------
def edges_of(cons: dict[str, list[Difference]], fixed: dict[str, float]) -> list[tuple[str, str, float]]:
    """Edges u -> v (t_v - t_u <= w) of constraints and fixed points."""
    out = []
    for rows in cons.values():
        for d in rows:
            if d.hi is not None:
                out.append((d.a, d.b, d.hi))
            if d.lo is not None:
                out.append((d.b, d.a, -d.lo))
    for tp, v in fixed.items():
        out += [(ORIGIN, tp, v), (tp, ORIGIN, -v)]
    return out


def bellman_ford_consistent(edges: list[tuple[str, str, float]]) -> bool:
    """Exact: a virtual source to every node, |V| rounds; a further relaxation = negative cycle."""
    nodes = {ORIGIN} | {u for u, _, _ in edges} | {v for _, v, _ in edges}
    dist = {n: 0.0 for n in nodes}
    for _ in range(len(nodes)):
        changed = False
        for u, v, w in edges:
            if dist[u] + w < dist[v] - 1e-9:
                dist[v] = dist[u] + w
                changed = True
        if not changed:
            return True
    return False


def shortest(edges: list[tuple[str, str, float]], source: str) -> dict[str, float]:
    nodes = {ORIGIN} | {u for u, _, _ in edges} | {v for _, v, _ in edges}
    dist = {n: INF for n in nodes}
    dist[source] = 0.0
    for _ in range(len(nodes)):
        for u, v, w in edges:
            if dist[u] + w < dist[v]:
                dist[v] = dist[u] + w
    return dist


def windows_oracle(edges: list[tuple[str, str, float]]) -> dict[str, tuple[float | None, float | None]]:
    fwd = shortest(edges, ORIGIN)
    back = shortest([(v, u, w) for u, v, w in edges], ORIGIN)  # back[x] = dist(x -> ORIGIN)
    out = {}
    for tp in fwd:
        if tp == ORIGIN:
            continue
        out[tp] = (None if back[tp] == INF else -back[tp], None if fwd[tp] == INF else fwd[tp])
    return out


def state(net: TemporalNetwork) -> tuple:
    return (sorted(net.constraints().items()), sorted(net.points()), sorted(net.fixed().items()),
            sorted(net.windows().items()))


def assert_potential_feasible(net: TemporalNetwork) -> None:
    sol = net.solution()
    sol[ORIGIN] = 0.0
    for u, v, w in net.edges():
        assert sol[v] - sol[u] <= w + 1e-6, (u, v, w)


# -- tests ------------------------------------------------------------------------------
def test_basic_windows_and_fix() -> None:
    net = TemporalNetwork()
    net.add("c1", [Difference("end(g1)", "start(g2)", 0.0, None)])
    net.add("c2", [Difference("start(g1)", "end(g1)", 5.0, 10.0)])
    net.add("c3", [Difference(ORIGIN, "start(g1)", 100.0, None)])
    assert net.window("start(g2)") == (105.0, None)
    net.fix("start(g2)", 110.0)
    assert net.windows() == {"start(g1)": (100.0, 105.0), "end(g1)": (105.0, 110.0), "start(g2)": (110.0, 110.0)}
    before = state(net)
    with pytest.raises(Conflict) as info:
        net.fix("start(g2)", 104.0)
    assert set(info.value.constraints) == {"c1", "c2", "c3"}
    assert info.value.facts == ["start(g2)"]
    assert state(net) == before
    net.fix("start(g2)", None)
    assert net.window("start(g2)") == (105.0, None)
    assert net.window("start(nothing)") == (None, None)


def test_self_inconsistent_constraint_and_self_loop() -> None:
    net = TemporalNetwork()
    with pytest.raises(Conflict) as info:
        net.add("bad", [Difference("start(a)", "end(a)", 5.0, 3.0)])
    assert info.value.constraints == ["bad"]
    assert net.points() == set() and net.constraints() == {}
    net.add("ok", [Difference("start(a)", "start(a)", -1.0, 1.0)])  # 0 in [-1, 1]: vacuous
    with pytest.raises(Conflict):
        net.add("loop", [Difference("start(a)", "start(a)", 1.0, 2.0)])


def test_remove_restores_freedom_and_drops_points() -> None:
    net = TemporalNetwork()
    net.add("c1", [Difference(ORIGIN, "start(a)", 10.0, 20.0)])
    net.add("c2", [Difference("start(a)", "end(a)", 1.0, 2.0)])
    assert net.window("end(a)") == (11.0, 22.0)
    net.remove("c1")
    assert net.window("end(a)") == (None, None)
    net.remove("c2")
    assert net.points() == set()
    with pytest.raises(KeyError):
        net.remove("c2")


@pytest.mark.parametrize("seed", range(12))
def test_random_networks_agree_with_bellman_ford(seed: int) -> None:
    """Integer weights so that there is no tolerance question; both outcomes occur."""
    rng = random.Random(seed)
    n = rng.randint(4, 12)
    tps = [f"start(t{i})" for i in range(n)] + [ORIGIN]
    net = TemporalNetwork()
    cons: dict[str, list[Difference]] = {}
    fixed: dict[str, float] = {}
    accepted = rejected = 0
    for step in range(60):
        action = rng.random()
        if action < 0.12 and cons:
            cid = rng.choice(sorted(cons))
            net.remove(cid)
            del cons[cid]
            continue
        if action < 0.25:
            tp = rng.choice(tps[:-1])
            value = float(rng.randint(-20, 40)) if rng.random() < 0.85 else None
            trial = dict(fixed)
            if value is None:
                trial.pop(tp, None)
            else:
                trial[tp] = value
            expect = bellman_ford_consistent(edges_of(cons, trial))
            before = state(net)
            try:
                net.fix(tp, value)
                got = True
            except Conflict as exc:
                got = False
                assert tp in exc.facts
                assert state(net) == before
                # the explanation alone is inconsistent
                sub = {c: cons[c] for c in exc.constraints}
                subfix = {f: trial[f] for f in exc.facts}
                assert not bellman_ford_consistent(edges_of(sub, subfix))
            assert got == expect
            if got:
                fixed = trial
            continue
        a, b = rng.sample(tps, 2)
        lo = float(rng.randint(-15, 15)) if rng.random() < 0.7 else None
        hi = (lo if lo is not None else 0.0) + rng.randint(0, 10) if rng.random() < 0.7 else None
        if rng.random() < 0.1 and lo is not None:
            hi = lo - 1.0  # empty interval
        d = Difference(a, b, lo, hi)
        cid = f"c{step}"
        trial_cons = {**cons, cid: [d]}
        expect = bellman_ford_consistent(edges_of(trial_cons, fixed))
        before = state(net)
        try:
            net.add(cid, [d])
            got = True
        except Conflict as exc:
            got = False
            assert cid in exc.constraints
            assert state(net) == before
            sub = {c: trial_cons[c] for c in exc.constraints}
            subfix = {f: fixed[f] for f in exc.facts}
            assert not bellman_ford_consistent(edges_of(sub, subfix)), "explanation must be inconsistent"
        assert got == expect, (seed, step, d)
        if got:
            cons[cid] = [d]
            accepted += 1
        else:
            rejected += 1
        assert_potential_feasible(net)
    assert accepted >= 5 and rejected >= 1, (accepted, rejected)


@pytest.mark.parametrize("seed", range(6))
def test_windows_match_oracle(seed: int) -> None:
    rng = random.Random(100 + seed)
    times = {f"end(t{i})": float(rng.randint(0, 100)) for i in range(10)}
    net = TemporalNetwork()
    cons: dict[str, list[Difference]] = {}
    names = sorted(times)
    for i in range(25):
        a, b = rng.sample(names + [ORIGIN], 2)
        ta = 0.0 if a == ORIGIN else times[a]
        tb = 0.0 if b == ORIGIN else times[b]
        d = Difference(a, b, tb - ta - rng.randint(0, 20), tb - ta + rng.randint(0, 20) if rng.random() < 0.6 else None)
        net.add(f"c{i}", [d])  # consistent with the hidden schedule: never refused
        cons[f"c{i}"] = [d]
    fixed = {names[0]: times[names[0]]}
    net.fix(names[0], fixed[names[0]])
    expect = windows_oracle(edges_of(cons, fixed))
    got = net.windows()
    assert set(got) == set(expect)
    for tp, (lo, hi) in expect.items():
        glo, ghi = got[tp]
        assert (glo is None) == (lo is None) and (ghi is None) == (hi is None), tp
        if lo is not None:
            assert glo == pytest.approx(lo)
        if hi is not None:
            assert ghi == pytest.approx(hi)
        assert net.window(tp) == got[tp]


def test_conflict_cycle_is_minimal_on_a_chain() -> None:
    net = TemporalNetwork()
    for i in range(5):
        net.add(f"seq{i}", [Difference(f"end(t{i})", f"end(t{i + 1})", 1.0, None)])  # t_{i+1} >= t_i + 1
    net.add("unrelated", [Difference(ORIGIN, "end(x)", 0.0, 5.0)])
    with pytest.raises(Conflict) as info:
        net.add("close", [Difference("end(t0)", "end(t5)", None, 3.0)])  # needs >= 5
    assert set(info.value.constraints) == {"close", "seq0", "seq1", "seq2", "seq3", "seq4"}
    assert info.value.facts == []


def test_fixed_points_in_the_explanation() -> None:
    net = TemporalNetwork()
    net.add("order", [Difference("end(a)", "start(b)", 0.0, None)])
    net.fix("end(a)", 50.0)
    with pytest.raises(Conflict) as info:
        net.fix("start(b)", 40.0)
    assert info.value.constraints == ["order"]
    assert set(info.value.facts) == {"start(b)", "end(a)"}
    assert net.fixed() == {"end(a)": 50.0}
    net.fix("end(a)", 30.0)  # refix moves the window
    net.fix("start(b)", 40.0)
    assert net.window("start(b)") == (40.0, 40.0)


def test_incremental_is_fast_and_bench_keys() -> None:
    res = bench_temporal(n=200, trials=40, full_trials=1)
    assert set(res) >= {"temporal_check_p50_ms", "temporal_full_p50_ms"}
    assert res["temporal_check_p50_ms"] < res["temporal_full_p50_ms"]
    assert 0.0 < res["temporal_rejected_share"] < 1.0
