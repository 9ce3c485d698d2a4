"""The blackboard through central: module.bb, rejections, watch, durability across kill -9."""
from __future__ import annotations

import signal
import threading

import pytest

from tca.blackboard import Blackboard, Inconsistent, NotFound, ParseError
from tca.tools import procs


def test_module_writes_reads_and_rejections(central, module_factory):
    with module_factory("planner") as m:
        f = m.bb.set("rover.speed", 0.3)
        assert f.value == 0.3 and f.writer == "planner" and f.version == 1
        cid = m.bb.constrain("rover.speed <= 0.5")
        with pytest.raises(Inconsistent) as e:
            m.bb.set("rover.speed", 0.9)
        kinds = {c["type"] for c in e.value.conflict}
        assert kinds == {"fact", "constraint"}
        assert any(c.get("id") == cid and c.get("owner") == "planner" for c in e.value.conflict)
        assert m.bb.get("rover.speed").value == 0.3  # nothing changed
        with pytest.raises(ParseError) as pe:
            m.bb.constrain("rover.speed <= <= 2")
        assert pe.value.position >= 0
        with pytest.raises(NotFound):
            m.bb.get("no.such.key")
        m.bb.constrain("0 <= rover.power <= 10")
        m.bb.constrain("rover.power + rover.speed <= 4")
        lo, hi = m.bb.bounds("rover.power")
        assert lo == pytest.approx(0) and hi == pytest.approx(3.7)
        m.bb.set("hero.cup.1", 0.1)
        m.bb.set("hero.cup.2", 0.5)
        got = m.bb.query("hero.cup.*", where="value < 0.2")
        assert [x.key for x in got] == ["hero.cup.1"]
        assert len(m.bb.history("rover.speed")) == 1
        m.bb.retract(cid)
        assert m.bb.set("rover.speed", 0.9).version == 2
        rows = m.bb.sql("SELECT count(*) AS n FROM facts")
        assert rows[0]["n"] >= 3


def test_watch_streams_changes(central, module_factory):
    with module_factory("writer") as w, module_factory("watcher") as r:
        seen: list[dict] = []
        got = threading.Event()

        def on(ev):
            seen.append(ev)
            if ev.get("key") == "hero.cup.2":
                got.set()

        watch = r.bb.watch("hero.cup.*", on)
        procs.wait_for(lambda: (w.bb.set("hero.probe", 1) and False) or _sub_ready(w, seen), 5, "watch ready",
                       interval=0.1)
        w.bb.set("hero.cup.1", 0.4)
        w.bb.set("hero.other", 1)
        w.bb.set("hero.cup.2", 0.6)
        assert got.wait(5)
        keys = [ev["key"] for ev in seen]
        assert "hero.other" not in keys and {"hero.cup.1", "hero.cup.2"} <= set(keys)
        watch.cancel()


def _sub_ready(w, seen):
    # zenoh subscriptions propagate asynchronously: write until the watcher sees a write
    w.bb.set("hero.cup.0", 0.0)
    return any(ev.get("key") == "hero.cup.0" for ev in seen)


def test_acknowledged_writes_survive_kill_9(central, module_factory):
    m = module_factory("writer").connect()
    pend = [m.bb.set(f"dur.k{i}", i, wait=False) for i in range(500)]
    acked = [p.result(20).key for p in pend]
    m.bb.constrain("dur.x <= 5", id="keep")
    central.proc.send_signal(signal.SIGKILL)
    central.proc.wait(10)
    m.close()
    with Blackboard(str(central.db), readonly=True) as bb:
        for k in acked:
            assert bb.get(k).value == int(k[len("dur.k"):])
        assert any(c["id"] == "keep" for c in bb.constraints())
