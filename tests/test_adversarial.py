"""Adversarial suite (issue #14): central holds against a module logged in with the least
privileges of a tca.example.toml-like policy (``battery``: ``bb_write = ["hero.battery.*"]``,
nothing else), and against plain bad input on an open central.

Written against the spec (modules/PROTOCOL.md §2, §5, §7, §8, §9, §13, §14), not against
what central does today. Each test starts its own central (a subprocess on a free loopback
port; secured unless the test says open), runs one attack class and asserts both:

* every answer is the kind the spec gives it (``denied``, ``refused``, ``blackboard``, ...,
  or a harmless ok), within its deadline, and the facts afterwards (writer recorded,
  node untouched, nothing written, ...);
* central stays responsive: a probe thread pings ``tca/central/ctl/ping`` (raw zenoh get,
  no module identity) every ~10 ms during the attack; its p99 must be below
  ``max(50 ms, 3 x p99 of a baseline measured just before, in the same test)`` (the
  machine is shared and noisy); and for memory attacks central's peak RSS
  (/proc/<pid>/status, VmHWM reset at the start) grows by less than 200 MB.

The attacks themselves (what is sent, which kinds each answer may have, what is checked
afterwards) are the scenarios of tools/bench_attack.py, shared with ``tca bench attack``;
a failure prints every answer, fact and probe window with ok/FAIL, then central's log tail.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import pytest

from tca.tools import bench_attack as ba


def _start(tmp: Path, secured: bool) -> Iterator[ba.Harness]:
    h = ba.Harness(tmp, secured=secured)
    try:
        h.start()
        yield h
    finally:
        h.stop()


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[ba.Harness]:
    """A central with the policy of tools/bench_attack.py (operator with role operator,
    battery, robot, robot2, swarm, probe)."""
    yield from _start(tmp_path, True)


@pytest.fixture
def open_central(tmp_path: Path) -> Iterator[ba.Harness]:
    yield from _start(tmp_path, False)


@pytest.fixture(params=["secured", "open"])
def either(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[ba.Harness]:
    """The limits hold on an open central too (PROTOCOL.md §14: it checks everything that
    needs no login)."""
    yield from _start(tmp_path, request.param == "secured")


def held(h: ba.Harness, obs: ba.Obs) -> ba.Obs:
    problems = obs.problems()
    if problems:
        tail = "\n".join(h.output().splitlines()[-25:])
        raise AssertionError(f"{len(problems)} problem(s):\n  " + "\n  ".join(problems) +
                             f"\n\n{obs.report()}\n\ncentral's log (tail):\n{tail}")
    return obs


# -- limits on what a request makes central compute or hold -----------------------------------------
def test_bb_query_patterns_do_not_backtrack(either: ba.Harness) -> None:
    """bb/query with ``hero.battery.*a*a*a*a*a*a*a*a*a*a*a*a*c`` (and with 40 and 2,000 stars,
    and chains of 16 and 200 ``**`` chunks) over keys that almost match: answered (ok, or
    refused as ``blackboard``/``parse_error``) within 3 s each, probe p99 held."""
    held(either, ba.scenario_pattern(either))


def test_registration_formats_are_bounded(either: ba.Harness) -> None:
    """A registration with format ``[int:20000000]``, a 20k-field struct (named and
    positional), named formats that double 40 times (used by a message, or only defined),
    ``[[[int:256]:256]:256]``: each ``refused`` within 5 s (§5), memory bounded; a normal
    registration works afterwards and none of those messages exists."""
    held(either, ba.scenario_formats(either))


def test_constraint_with_15k_variables(secured: ba.Harness) -> None:
    """A constraint over 15,000 variables: refused (``blackboard``/``parse_error``) or taken
    harmlessly within 5 s; a set of one of its keys and a normal constraint afterwards answer
    within 2 s; memory bounded."""
    held(secured, ba.scenario_constraint_vars(secured))


def test_huge_numbers_in_constraints_and_facts(either: ba.Harness) -> None:
    """``1e308*g + 1e308*g <= 1``, soft weights 1e308 (and 1e400, JSON's infinity), values
    10**300, 10**400 and -10**400 on a key constrained ``<= 100``: typed answers (the values
    ``inconsistent`` or refused), never ``internal``; ``solve`` by another module still answers
    with a status; the constrained key keeps a sane value."""
    held(either, ba.scenario_numbers(either))


def test_bb_requests_with_non_string_keys(either: ba.Harness) -> None:
    """bb/history with a dict key (and get, bounds, set, delete, query, constrain, retract,
    sql, snapshot with a dict or list where a string belongs): a typed error each
    (``bad_request``, ``blackboard``, ...), never ``internal``."""
    held(either, ba.scenario_bad_keys(either))


def test_queued_bytes_are_bounded(secured: ba.Harness) -> None:
    """300 messages of 1 MiB queued for a busy handler: once the queued bytes pass central's
    limit the rest are ``refused`` (§8: central's memory stays bounded), the others are
    delivered; central's peak RSS grows by less than 200 MB."""
    held(secured, ba.scenario_queue_bytes(secured))


def test_bb_sql_answer_of_hundreds_of_mib(secured: ba.Harness) -> None:
    """bb sql answering 2,000 rows of 100 kB, and one 200 MB value: refused (``blackboard``)
    without central's RSS growing 200 MB; the board answers a get afterwards."""
    held(secured, ba.scenario_sql_huge(secured))


def test_bb_sql_single_slow_step(either: ba.Harness) -> None:
    """One SQLite step that runs for seconds (a LIKE of a 5,000-character literal over a
    200,000-character text: SQLite's progress handler is never called during it) is refused
    (``blackboard``) within about its 0.5 s limit (+1 s), and a get sent just after it is
    answered soon after."""
    held(either, ba.scenario_sql_slow(either))


def test_many_registrations(secured: ba.Harness) -> None:
    """2,000 distinct module names register through raw sessions (each with its liveliness
    token): every one ok, the last tenth's rate at least half the first tenth's,
    ``ctl/modules`` answers within 0.5 s at the end and lists them all; probe p99 held."""
    held(secured, ba.scenario_registrations(secured, n=2000))


# -- identity (§2, §9, §14) ---------------------------------------------------------------------
def test_identity_comes_from_the_key(secured: ba.Harness) -> None:
    """A routed message on the battery's key whose header names ``operator`` (or ``robot``):
    ``denied``. A bb set with ``"writer": "operator"`` records ``battery`` as its writer, a
    constraint with ``"owner": "operator"`` is owned by ``battery``. The battery on other
    modules' ``by/<name>`` keys (bb, task, ctl, msg): no answer (zenoh's ACL) or ``denied``,
    and nothing happened."""
    held(secured, ba.scenario_identity(secured))


def test_bb_write_holds_through_the_task_layer(secured: ba.Harness) -> None:
    """The battery constrains ``hero.robot.x <= 1`` through a goal's header extension
    ``constraints``, through ``task/constrain`` on its own node, and through its failure
    handler's ``retry`` constraints: each ``denied`` (§14.6), no constraint on hero.robot.x
    exists afterwards, the retried goal does not run again with it, three denials logged."""
    held(secured, ba.scenario_task_bb_write(secured))


def test_ownership(secured: ba.Harness) -> None:
    """The battery suspends, resumes, kills and constrains the operator's goal, adds a child
    under it through the header ``parent``, reserves the operator's and robot's resources,
    registers (handles or defines) ``robot.status``, resources ``robot2`` and ``robot``,
    ``tca.failure.x``, ``tca.decide.y``: each ``denied`` (§14.7), the goal still active and
    childless; the operator acts on its goal; robot2 connects afterwards and owns its resource."""
    held(secured, ba.scenario_ownership(secured))


def test_open_central_resource_cannot_take_a_module_name(open_central: ba.Harness) -> None:
    """Open central (§14.7: "a resource may never take the name of another module (open central
    too)"): after a module created a resource ``robot2``, the module robot2 connects, handles a
    query and owns resource robot2; nobody may take it while robot2 is connected."""
    held(open_central, ba.scenario_open_names(open_central))


# -- registration: replay, liveliness (§14.3–5) -------------------------------------------------
def test_replayed_registrations_and_stale_tokens(secured: ba.Harness) -> None:
    """A recorded register request (challenge + register bytes) replayed after the module
    left, after a central restart, and from robot's login (on battery's key and on its own);
    an unused nonce from before the restart; tokens after their module left or central
    restarted: ``denied`` or no answer. The real battery connects at the end."""
    held(secured, ba.scenario_replay(secured))


def test_registration_without_liveliness_token_is_dropped(either: ba.Harness) -> None:
    """A registration whose liveliness token never comes is dropped within ~5 s (+2 s), its
    name free again: the real module connects then and stays past the deadline."""
    held(either, ba.scenario_no_liveliness(either))


def test_every_denial_is_logged_once(secured: ba.Harness) -> None:
    """Nine different denials by the battery (bb write, constraint, no token, header sender,
    kill, reserve, registration name, made-up nonce, goal constraints): each is in the
    message log (`tca log --db ... --json`, outcome ``denied``) exactly once, with its
    reason, under ``battery`` (or ``unauthenticated`` for the two without token or nonce)."""
    held(secured, ba.scenario_denial_log(secured))
