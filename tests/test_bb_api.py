"""The one blackboard interface: Blackboard, module.bb and the CLI's offline reader are all a BoardAPI.

Checked twice: by mypy (the assignments below are type-checked: a mismatch in a parameter or a
return type is an error) and at runtime with inspect.signature (names, kinds and defaults of every
parameter the Protocol names, in order; anything more optional and, but for the board's sql
params, keyword-only).
"""
from __future__ import annotations

import inspect
import subprocess
import sys
import typing
from pathlib import Path
from typing import Any

import pytest

from tca.bbclient import BlackboardClient, BoardLink
from tca.bbclient import Watch as ClientWatch
from tca.blackboard.api import BoardAPI, BoardWatch
from tca.blackboard.board import Blackboard
from tca.blackboard.board import Watch as BoardWatchImpl
from tca.blackboard.facts import Fact
from tca.tools.cli_bb import OfflineBoard

IMPLEMENTATIONS: list[type[Any]] = [Blackboard, BlackboardClient, OfflineBoard]
#: parameters an implementation may take beyond the Protocol's, positional (all others keyword-only)
POSITIONAL_EXTRAS = {("Blackboard", "sql"): {"params"}}


def _protocol_methods() -> list[str]:
    return sorted(n for n, v in vars(BoardAPI).items() if inspect.isfunction(v) and not n.startswith("_"))


def _typed(path: str) -> None:
    """What mypy checks in this file (never run): each holder of a board is a BoardAPI."""
    board: BoardAPI = Blackboard(path)
    offline: BoardAPI = OfflineBoard(path)
    link: BoardLink = _fake_link()
    client: BoardAPI = BlackboardClient(link)
    fact: Fact = client.get("a.b")
    watch: BoardWatch = board.watch("**", print)
    del offline, fact, watch


def _fake_link() -> BoardLink:
    raise NotImplementedError


def test_the_protocol_names_the_shared_operations() -> None:
    assert set(_protocol_methods()) == {"set", "get", "delete", "query", "history", "snapshot", "constrain",
                                        "retract", "constraints", "bounds", "windows", "solve", "sql", "watch"}


@pytest.mark.parametrize("impl", IMPLEMENTATIONS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("op", _protocol_methods())
def test_same_parameters_and_return_annotations(impl: type[Any], op: str) -> None:
    want = inspect.signature(getattr(BoardAPI, op))
    got = inspect.signature(getattr(impl, op))
    wp, gp = list(want.parameters.values()), list(got.parameters.values())
    assert [(p.name, p.kind, p.default) for p in gp[:len(wp)]] == [(p.name, p.kind, p.default) for p in wp], \
        f"{impl.__name__}.{op}{got} vs BoardAPI.{op}{want}"
    extras = gp[len(wp):]
    allowed = POSITIONAL_EXTRAS.get((impl.__name__, op), set())
    for p in extras:
        assert p.default is not inspect.Parameter.empty, f"{impl.__name__}.{op}: extra {p.name} must be optional"
        assert p.kind is inspect.Parameter.KEYWORD_ONLY or p.name in allowed, \
            f"{impl.__name__}.{op}: extra {p.name} must be keyword-only"
    # the same return type, as written (the modules use postponed annotations: strings); the
    # client's set is overloaded (wait=False gives a Pending): its first overload is the Protocol's;
    # watch returns each one's own Watch class, a BoardWatch (test_runtime_checkable)
    if op == "watch":
        return
    if impl is BlackboardClient and op == "set":
        got = inspect.signature(typing.get_overloads(BlackboardClient.set)[0])
    assert str(got.return_annotation).replace("'", "") == str(want.return_annotation).replace("'", ""), \
        f"{impl.__name__}.{op} returns {got.return_annotation}, BoardAPI.{op} {want.return_annotation}"


def test_runtime_checkable(tmp_path: Path) -> None:
    path = str(tmp_path / "bb.db")
    with Blackboard(path) as b:
        assert isinstance(b, BoardAPI)
        b.set("a.x", 1.0)
        w = b.watch("**", lambda ev: None)
        assert isinstance(w, BoardWatch) and isinstance(w, BoardWatchImpl) and w.active
        w.cancel()
        assert not w.active
    off = OfflineBoard(path)
    try:
        assert isinstance(off, BoardAPI)
        assert off.get("a.x") == Fact("a.x", 1.0, 1, off.get("a.x").ts, "api")
        assert [f.key for f in off.query()] == ["a.x"] and off.snapshot()["a.x"].value == 1.0
    finally:
        off.close()
    assert isinstance(ClientWatch("**", None), BoardWatch)


def test_module_client_returns_facts(central: Any, module_factory: Any) -> None:
    with module_factory("apiuser") as m:
        client = m.bb
        assert isinstance(client, BoardAPI)
        f = m.bb.set("api.x", 0.25)
        assert isinstance(f, Fact) and f.value == 0.25 and f.writer == "apiuser" and f.version == 1
        assert m.bb.get("api.x") == f
        assert m.bb.set("api.x", 0.5, wait=False).result(10).version == 2
        assert m.bb.get("api.x", as_of=f.ts).value == 0.25
        assert [x.key for x in m.bb.query("api.*")] == ["api.x"]
        assert [x.value for x in m.bb.history("api.x")] == [0.25, 0.5]
        assert [x.value for x in m.bb.history("api.x", 1)] == [0.5]
        assert m.bb.snapshot()["api.x"].value == 0.5


def test_errors_have_one_root_and_the_blackboard_imports_no_sdk() -> None:
    import tca.blackboard.errors as bbe
    import tca.errors as te

    assert te.TcaError is bbe.TcaError and issubclass(bbe.NotFound, te.TcaError)
    for src in sorted((Path(__file__).resolve().parents[1] / "blackboard").glob("*.py")):
        for line in src.read_text().splitlines():
            words = line.split()
            if words[:1] in (["from"], ["import"]) and len(words) > 1 and words[1].startswith("tca"):
                assert words[1].startswith("tca.blackboard"), f"{src.name}: {line.strip()}"
    code = "import sys, tca.blackboard.errors; print('tca.sdk' in sys.modules, 'zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(Path(__file__).resolve().parents[1]))
    assert out.stdout.split() == ["False", "False"], out.stdout


def test_no_import_cycle_between_the_client_and_the_module() -> None:
    src = (Path(__file__).resolve().parents[1] / "modules" / "bbclient.py").read_text()
    assert "from .sdk" not in src and "tca.sdk" not in src
