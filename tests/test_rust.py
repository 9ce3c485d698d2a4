"""The native Rust module crate (modules/rust) against the Python central.

The crate is built once per session (cached in $TCA_CARGO_TARGET across runs). Nothing
here is skipped: without cargo the build fixture fails, saying how to install it.
"""
from __future__ import annotations

import json
import signal
import time

import pytest

from tca.errors import NoHandler, TaskFailed
from tca.tools import procs, rust

from handler_checks import check_bench_handler, kill_mid_query


@pytest.fixture(scope="session")
def rust_bin():
    """Build the crate (binaries and test targets); fails loudly if cargo is missing."""
    return rust.build(release=True, tests=True)


def _start_battery(central, *args: str):
    p = rust.rust_battery(central.address, central.db.parent / "battery.log", args)
    central.children.append(p)  # stopped with the central fixture
    procs.wait_for(lambda: procs.central_has(central.address, "battery.level"), 20,
                   "the Rust battery module to register")
    return p


def _log(central, name: str) -> str:
    f = central.db.parent / f"{name}.log"
    return f.read_text(errors="replace") if f.exists() else ""


def test_cargo_test_passes(rust_bin):
    """`cargo test --release`: the format vectors of modules/vectors/vectors.json and unit tests."""
    r = rust.cargo_test(release=True)
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"cargo test failed:\n{out[-6000:]}"
    assert "valid_vectors_encode_and_decode ... ok" in out
    assert "invalid_formats_fail_at_their_position ... ok" in out
    assert "invalid_bytes_fail_to_decode ... ok" in out
    assert "invalid_values_fail_to_encode ... ok" in out


def test_rust_and_python_modules_talk_both_ways(rust_bin, central, module_factory):
    adder = central.spawn(["-m", "tests.modules_for_tests.adder", "adder"], name="adder")
    procs.wait_for(lambda: procs.central_has(central.address, "add"), 20, "the Python adder to register")
    bat = _start_battery(central)
    m = module_factory("pyside").connect()

    # Python -> Rust: a query and an inform; the Rust module writes the blackboard.
    assert m.query("battery.level") == 1.0
    assert m.bb.get("hero.battery").writer == "battery"
    m.inform("battery.drain", 0.25)
    procs.wait_for(lambda: m.query("battery.level") == 0.75, 5, "the drain to be handled")
    fact = m.bb.get("hero.battery")
    assert fact.value == 0.75 and fact.writer == "battery"
    mods = {x["name"]: x for x in m.modules()["modules"]}
    assert mods["battery"]["lang"] == "rust" and mods["battery"]["pid"] == bat.pid

    # Rust -> Python: from inside a Rust handler (no deadlock), with describe-and-cache.
    relay = lambda msg, data: json.loads(m.query("battery.relay", {"msg": msg, "data": json.dumps(data)}))
    assert relay("add", {"a": 2, "b": 40}) == {"ok": True, "reply": 42}
    assert relay("add", {"a": -5, "b": 5}) == {"ok": True, "reply": 0}
    boom = relay("boom", "x")
    assert boom["ok"] is False and boom["kind"] == "handler_failed" and "cannot handle" in boom["message"]
    assert relay("nosuch", None)["kind"] == "unknown_message"
    assert relay("add", {"a": "two", "b": 1})["kind"] == "data_error"  # refused before sending

    # Rust -> Rust through central (the relay asks its own module).
    assert relay("battery.level", None) == {"ok": True, "reply": 0.75}

    # The blackboard refuses a write that breaks a constraint; the Rust module reports it.
    cid = m.bb.constrain("0 <= hero.battery <= 1")
    out = json.loads(m.query("battery.set", 1.5))
    assert out["ok"] is False and out["kind"] == "inconsistent", out
    conflict = out["conflict"]
    assert {"type": "constraint", "id": cid, "expr": "0 <= hero.battery <= 1", "owner": "pyside"} in conflict
    proposed = [c for c in conflict if c.get("proposed")]
    assert proposed and proposed[0]["key"] == "hero.battery" and proposed[0]["value"] == 1.5
    assert m.bb.get("hero.battery").value == 0.75  # refused: unchanged
    assert m.query("battery.level") == 0.75
    assert json.loads(m.query("battery.status"))["last_rejection"]["kind"] == "inconsistent"
    assert "the blackboard refused hero.battery = 1.5" in _log(central, "battery")
    ok = json.loads(m.query("battery.set", 0.5))
    assert ok["ok"] is True and ok["fact"]["value"] == 0.5
    m.inform("battery.drain", 0.75)  # would go below 0: refused, level kept
    procs.wait_for(lambda: json.loads(m.query("battery.status"))["last_rejection"]["message"] != out["message"],
                   5, "the second rejection")
    assert m.query("battery.level") == 0.5

    # SIGKILL while the Rust module handles a slow query: central answers module_died.
    kill_mid_query(m, bat, central.address, slow="battery.slow", resource="battery", handled="battery.level")
    with pytest.raises(NoHandler):
        m.query("battery.level")
    assert m.query("add", {"a": 1, "b": 1}) == 2  # the rest of the system lives on
    assert adder.poll() is None


def test_rust_bench_handler_echoes_and_stops_on_sigterm(rust_bin, central, module_factory):
    p = rust.rust_bench_handler(central.address, central.db.parent / "bench-handler.log")
    central.children.append(p)
    procs.wait_for(lambda: procs.central_has(central.address, "bench.echo"), 20, "the Rust bench handler")
    m = module_factory("bench-client").connect()
    check_bench_handler(m)
    # SIGTERM: a clean exit that unregisters.
    p.send_signal(signal.SIGTERM)
    assert p.wait(5) == 0, _log(central, "bench-handler")
    procs.wait_for(lambda: not procs.central_has(central.address, "bench.echo"), 5, "bench-handler to be gone")


def test_rust_goals_and_commands_in_python_task_trees(rust_bin, central, module_factory):
    """The task layer across languages: a Python goal handled by Rust expands into Rust
    commands; a Rust command fails on purpose; a Rust module posts a goal handled by
    Python (which expands into Rust commands); suspend and kill reach a Rust handler."""
    # 1 simulated second = 0.02 s; 0.01 of charge per simulated second
    _start_battery(central, "--level", "0.2", "--time-scale", "0.02", "--charge-rate", "0.01")
    procs.wait_for(lambda: procs.central_has(central.address, "battery.recharge_plan"), 10, "the task handlers")
    planner = module_factory("pyplanner")

    @planner.handler("py.top_up", cls="goal", format="double")
    def top_up(secs, ctx):
        assert ctx.node > 0
        planner.execute_command("battery.charge", secs)  # a child of ctx.node, handled by Rust

    planner.connect()
    user = module_factory("pyuser").connect()
    status = lambda: json.loads(user.query("battery.status"))

    # Python -> Rust goal -> two Rust commands, in order.
    root = user.expand_goal("battery.recharge_plan", 20.0)  # two charges of 10 simulated s
    done = user.wait(root, timeout=15)
    assert done["state"] == "achieved" and done["name"] == "battery.recharge_plan"
    tree = user.tree(root)[0]
    assert tree["class"] == "goal" and tree["module"] == "battery" and tree["sender"] == "pyuser"
    kids = tree["children"]
    assert [(c["name"], c["class"], c["state"], c["sender"], c["parent"]) for c in kids] == [
        ("battery.charge", "command", "achieved", "battery", root)] * 2
    assert [c["label"] for c in kids] == [f"charge{root}a", f"charge{root}b"]  # labels from the Rust side
    (a0, a1), (b0, b1) = kids[0]["intervals"]["achievement"], kids[1]["intervals"]["achievement"]
    assert a0 <= a1 <= b0 <= b1  # one after the other
    assert tree["intervals"]["achievement"][1] >= b1
    st = status()
    assert st["plans"] == [{"node": root, "children": [kids[0]["id"], kids[1]["id"]]}]  # ctx.node of the goal
    assert [(c["node"], c["outcome"]) for c in st["charges"]] == [(kids[0]["id"], "done"), (kids[1]["id"], "done")]
    assert abs(st["level"] - 0.4) < 1e-6
    assert abs(user.bb.get("hero.battery").value - 0.4) < 1e-6

    # A Rust command fails on purpose: its node fails, and so does the goal above it.
    cmd = user.execute_command("battery.charge", -1.0)
    with pytest.raises(TaskFailed, match="negative duration") as ei:
        user.wait(cmd, timeout=10)
    assert ei.value.data == {"seconds": -1.0, "level": pytest.approx(0.4)}
    failed = user.tree(cmd)[0]
    assert failed["state"] == "failed" and failed["failure"]["kind"] == "task_failed"
    root2 = user.expand_goal("battery.recharge_plan", -4.0)
    with pytest.raises(TaskFailed, match="negative duration"):
        user.wait(root2, timeout=10)
    t2 = user.tree(root2)[0]
    # the first charge failed; a second one, if the goal posted it before the failure, was killed
    states = [c["state"] for c in t2["children"]]
    assert t2["state"] == "failed" and states[0] == "failed" and set(states[1:]) <= {"killed"}, states
    assert abs(user.query("battery.level") - 0.4) < 1e-6  # nothing charged

    # Rust -> Python goal (as a new tree) -> a Rust command; the Rust side waits for it.
    delegate = lambda msg, data: json.loads(user.query("battery.delegate", {"msg": msg, "data": json.dumps(data)},
                                                       timeout=15.0))
    out = delegate("py.top_up", 10.0)
    assert out["ok"] is True and out["state"] == "achieved", out
    t = out["tree"]
    assert (t["id"], t["name"], t["sender"], t["module"], t["parent"]) == (out["node"], "py.top_up", "battery",
                                                                          "pyplanner", 0)
    assert [(c["name"], c["module"], c["sender"], c["state"]) for c in t["children"]] == [
        ("battery.charge", "battery", "pyplanner", "achieved")]
    assert abs(user.query("battery.level") - 0.5) < 1e-6
    # ... and a Python goal whose Rust command fails reaches the Rust waiter as task_failed.
    bad = delegate("py.top_up", -3.0)
    assert bad["ok"] is False and bad["kind"] == "task_failed" and "negative duration" in bad["message"], bad
    assert user.tree(bad["node"])[0]["state"] == "failed"
    assert delegate("nosuch.goal", None)["kind"] == "unknown_message"

    # Suspend and kill reach the running Rust handler (tca/control/battery).
    long = user.execute_command("battery.charge", 500.0)  # 10 s if left alone
    procs.wait_for(lambda: status()["charging"] == [long], 5, "the long charge to run")
    user.suspend(long)
    time.sleep(0.15)
    l1 = user.query("battery.level")
    time.sleep(0.3)
    assert user.query("battery.level") == l1  # paused while suspended
    user.resume(long)
    procs.wait_for(lambda: user.query("battery.level") > l1, 5, "the charge to go on after resume")
    t0 = time.monotonic()
    user.kill(long)
    assert user.wait(long, timeout=5)["state"] == "killed"
    procs.wait_for(lambda: status()["charges"][-1]["node"] == long, 3, "the Rust handler to stop")
    assert status()["charges"][-1]["outcome"] == "killed" and status()["charging"] == []
    assert time.monotonic() - t0 < 3.0
