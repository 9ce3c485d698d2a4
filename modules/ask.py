"""A module asks a person a question through central, and waits for the answer
(:meth:`modules.Module.ask`; the viewer, tools/view, shows the questions and takes answers).

Central has no question store: questions live on the blackboard, so they survive in
its file, show in `tca bb query "tca.ask.*"`, and need nothing new at central.

- A module asks by writing the fact ``tca.ask.<id>`` =
  ``{"question": text, "from": module, "choices": [...] | null, "state": "open", "asked_at": t}``
  and waits for the fact ``tca.answer.<id>`` (watched, and polled as a fallback).
- A person answers (web page, ``tca answer ID TEXT``, or :func:`answer`) by writing
  ``tca.answer.<id>`` = ``{"text": ..., "by": ..., "at": t}`` and setting the question's
  ``state`` to ``"answered"`` (with ``answer`` and ``by`` copied in).
- A question whose asker gave up (its timeout passed) is set to ``"expired"``.

    from tca import Module

    with Module("planner") as m:
        door = m.ask("Is the lab door open?", choices=["open", "closed"], timeout=300)

Threading: every function here runs on the calling thread and blocks it while it talks
to central; :func:`wait_answer` also gets the answer through a blackboard watch, whose
callback (on zenoh's thread) only sets an Event. ``module`` is a connected
:class:`modules.Module` (anything with ``name`` and a blackboard client ``bb``).
"""
from __future__ import annotations

import re
import threading
import time
import uuid
from typing import Any

from .errors import Refused, Timeout

__all__ = ["ask", "post_question", "wait_answer", "open_questions", "questions", "answer",
           "ASK_PREFIX", "ANSWER_PREFIX"]

ASK_PREFIX = "tca.ask."
ANSWER_PREFIX = "tca.answer."
_ID_RE = re.compile(r"[A-Za-z0-9_-]+\Z")
_POLL = 1.0  # seconds between fallback polls of the answer fact


def _new_id(module_name: str) -> str:
    base = re.sub(r"[^A-Za-z0-9_-]", "_", module_name)[:40] or "q"
    return f"{base}-{uuid.uuid4().hex[:8]}"


def _check_id(qid: str) -> str:
    if not isinstance(qid, str) or not _ID_RE.match(qid):
        raise Refused(f"bad question id {qid!r} (letters, digits, _ and - only)")
    return qid


def post_question(module: Any, question: str, choices: list[str] | None = None) -> str:
    """Write an open question on the blackboard; returns its id (does not wait)."""
    if not isinstance(question, str) or not question.strip():
        raise Refused("a question needs some text")
    if choices is not None:
        choices = [str(c) for c in choices]
        if not choices:
            choices = None
    qid = _new_id(module.name)
    module.bb.set(ASK_PREFIX + qid, {"question": question, "from": module.name, "choices": choices,
                                      "state": "open", "asked_at": time.time()})
    return qid


def _answer_text(v: Any) -> str | None:
    """The text of an answer fact's value (None if it is not an answer)."""
    if isinstance(v, dict) and "text" in v:
        return str(v["text"])
    return None


def _get_answer(module: Any, qid: str) -> str | None:
    from tca.blackboard.errors import NotFound

    try:
        return _answer_text(module.bb.get(ANSWER_PREFIX + qid).value)
    except NotFound:
        return None


def wait_answer(module: Any, qid: str, timeout: float | None = None) -> str:
    """Block until question ``qid`` is answered; returns the answer's text.

    Raises :class:`modules.errors.Timeout` after ``timeout`` seconds (None: forever) and
    marks the question ``expired`` so people no longer see it as open."""
    _check_id(qid)
    got: list[str] = []
    ev = threading.Event()

    def on_change(event: dict[str, Any]) -> None:
        if event.get("op") == "set":
            fact = event.get("fact")
            text = _answer_text(fact.get("value") if isinstance(fact, dict) else None)
            if text is not None and not ev.is_set():
                got.append(text)
                ev.set()

    watch = module.bb.watch(ANSWER_PREFIX + qid, on_change)
    try:
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            text = _get_answer(module, qid)       # also covers an answer written before the watch
            if text is not None:
                return text
            left = _POLL if end is None else min(_POLL, end - time.monotonic())
            if left <= 0:
                break
            if ev.wait(left):
                return got[0]
    finally:
        watch.cancel()
    _expire(module, qid)
    raise Timeout(f"question {qid} was not answered within {timeout:.3g} s")


def _expire(module: Any, qid: str) -> None:
    from tca.blackboard.errors import NotFound

    try:
        f = module.bb.get(ASK_PREFIX + qid)
        v = dict(f.value) if isinstance(f.value, dict) else {}
        if v.get("state") == "open":
            v["state"] = "expired"
            module.bb.set(ASK_PREFIX + qid, v)
    except (NotFound, Exception):  # best effort: the asker is giving up anyway
        pass


def ask(module: Any, question: str, choices: list[str] | None = None,
        timeout: float | None = None) -> str:
    """Ask a person ``question`` (optionally one of ``choices``) and block for the answer.

    ``module`` is a connected :class:`modules.Module`. Returns the answer's text; raises
    :class:`modules.errors.Timeout` if nobody answered within ``timeout`` seconds."""
    qid = post_question(module, question, choices)
    return wait_answer(module, qid, timeout)


def _doc(key: str, v: Any, ts: float | None = None) -> dict[str, Any] | None:
    """The question stored at ``key`` with value ``v`` (None if it is not one)."""
    if not isinstance(v, dict) or "question" not in v:
        return None
    return {"id": key[len(ASK_PREFIX):], "question": v.get("question"), "from": v.get("from"),
            "choices": v.get("choices"), "state": v.get("state", "open"), "asked_at": v.get("asked_at", ts),
            "answer": v.get("answer"), "by": v.get("by")}


def questions(module: Any, state: str | None = None) -> list[dict[str, Any]]:
    """Every question on the blackboard (oldest first), or those in ``state``."""
    out = [d for d in (_doc(f.key, f.value, f.ts) for f in module.bb.query(ASK_PREFIX + "*")) if d is not None]
    if state is not None:
        out = [d for d in out if d["state"] == state]
    out.sort(key=lambda d: d.get("asked_at") or 0)
    return out


def open_questions(module: Any) -> list[dict[str, Any]]:
    """The questions waiting for an answer: ``[{"id", "question", "from", "choices", "asked_at", ...}]``."""
    return questions(module, "open")


def answer(module: Any, qid: str, text: str, by: str | None = None) -> dict[str, Any]:
    """Answer open question ``qid`` with ``text``; returns the question as now stored.

    Raises ``blackboard.NotFound`` for an unknown id and ``modules.errors.Refused`` when the
    question is no longer open or ``text`` is not one of its choices."""
    from tca.blackboard.errors import NotFound

    _check_id(qid)
    text = str(text)
    try:
        f = module.bb.get(ASK_PREFIX + qid)
    except NotFound:
        raise NotFound(f"no question {qid!r} (see `tca ask` for the open ones)") from None
    q = dict(f.value) if isinstance(f.value, dict) else {}
    state = q.get("state", "open")
    if state != "open":
        raise Refused(f"question {qid} is {state}, not open" +
                      (f" (answered {q.get('answer')!r} by {q.get('by')})" if state == "answered" else ""))
    choices = q.get("choices")
    if choices and text not in choices:
        raise Refused(f"question {qid} takes one of {', '.join(map(repr, choices))}; got {text!r}")
    who = by or module.name
    module.bb.set(ANSWER_PREFIX + qid, {"text": text, "by": who, "at": time.time()})
    q.update(state="answered", answer=text, by=who)
    module.bb.set(ASK_PREFIX + qid, q)
    return _doc(ASK_PREFIX + qid, q) or q
