"""Central's control thread: one thread that owns the blackboard and runs everything on it.

Blackboard requests (router/bbservice.py), task-layer steps (router/tasks.py) and timers
all run here, one after another, in batches: each batch runs in one transaction of the
board (group commit), and every answer of the batch goes out only after that commit, so
an acknowledged write survives a kill -9 of central. The board's changes are then handed
to the listeners (the task layer's expression monitors, as a step of their own) and
published for watchers on ``tca/bb/change/<key path>``.

Lifecycle: ``ControlThread(...)`` does no I/O; ``start()`` opens the board on the thread
and waits until it is open (raising what opening raised); ``close()`` stops the thread
after the work already queued.
"""
from __future__ import annotations

import functools
import heapq
import itertools
import json
import logging
import queue
import threading
import time
from typing import Any, Callable

from tca.blackboard import Blackboard
from tca.protocol import error_payload, key_change

__all__ = ["ControlThread", "Answer", "Step", "MAX_BATCH"]

log = logging.getLogger("tca.central.bb")

MAX_BATCH = 512
_WAKE = object()  # a no-op item that wakes the control thread (a timer was added)

#: One answer to send after the batch commits: (query, ok bytes, error bytes).
Answer = tuple[Any, "bytes | None", "bytes | None"]
#: A unit of work for the control thread; it may return answers to send after the commit.
Step = Callable[[], "list[Answer] | None"]


class ControlThread:
    """Runs blackboard requests, task steps and timers on one thread; see the module docstring.

    ``handle(board, query)`` answers one blackboard request (a zenoh query) and
    ``publish(key, payload)`` sends a change notification."""

    def __init__(self, path: str, handle: Callable[[Blackboard, Any], Answer],
                 publish: Callable[[str, bytes], None]) -> None:
        self.path = path
        self.bb: Blackboard | None = None
        self._handle = handle
        self._publish = publish
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="central-blackboard", daemon=True)
        self._events: list[dict[str, Any]] = []
        self._late: list[Answer] = []
        self._timers: list[tuple[float, int, Callable[[], Any]]] = []
        self._timer_lock = threading.Lock()
        self._timer_seq = itertools.count()
        self.listeners: list[Callable[[list[dict[str, Any]]], Any]] = []  # run after each commit
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.batches = 0

    @property
    def board(self) -> Blackboard:
        """The board (open once start() returned)."""
        assert self.bb is not None, "the control thread is not started"
        return self.bb

    def start(self) -> None:
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(timeout=5)

    def pending(self) -> int:
        """Items waiting for the control thread (requests and steps; bounded by central)."""
        return self._q.qsize()

    def on_query(self, query: Any) -> None:
        """zenoh callback: queue a blackboard request for the control thread (never blocks)."""
        self._q.put(query)

    def submit(self, fn: Step) -> None:
        """Run ``fn()`` on the control thread, inside its next batch transaction. It may
        return a list of (query, ok_bytes, err_bytes) to answer after the commit."""
        self._q.put(fn)

    def reply_later(self, query: Any, doc: Any) -> None:
        """Answer a held query (JSON) after the current batch commits (control thread only)."""
        self._late.append((query, json.dumps(doc, default=str).encode(), None))

    def call_later(self, delay: float, fn: Callable[[], Any]) -> None:
        """Run ``fn`` on the control thread after ``delay`` seconds (for monitors, timers)."""
        with self._timer_lock:
            heapq.heappush(self._timers, (time.monotonic() + delay, next(self._timer_seq), fn))
        self._q.put(_WAKE)

    # -- the control thread -------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self.bb = Blackboard(self.path)
            self.bb.watch("**", self._events.append)
        except BaseException as e:  # reported by start()
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        bb = self.bb
        while True:
            batch = self._next_batch()
            if batch is None:
                break
            answers = self._run_batch(bb, batch)
            self.batches += 1
            if self._late:
                answers.extend(self._late)
                self._late.clear()
            self._answer(answers)
            if self._events:
                self._after_commit()
        bb.close()

    def _next_batch(self) -> list[Any] | None:
        """The next batch: what is queued (at most MAX_BATCH) and the timers due; None to stop."""
        timeout = None
        with self._timer_lock:
            if self._timers:
                timeout = max(0.0, self._timers[0][0] - time.monotonic())
        try:
            first = self._q.get(timeout=timeout) if timeout is None or timeout > 0 else _WAKE
        except queue.Empty:
            first = _WAKE
        if first is None:
            return None
        batch = [first]
        now = time.monotonic()
        with self._timer_lock:
            while self._timers and self._timers[0][0] <= now:
                batch.append(heapq.heappop(self._timers)[2])
        while len(batch) < MAX_BATCH:
            try:
                nxt = self._q.get_nowait()
            except queue.Empty:
                break
            if nxt is None:
                self._q.put(None)
                break
            batch.append(nxt)
        return batch

    def _run_batch(self, bb: Blackboard, batch: list[Any]) -> list[Answer]:
        """Run a batch in one transaction; the answers to send once it committed."""
        answers: list[Answer] = []
        try:
            with bb.atomic():
                for item in batch:
                    if item is _WAKE:
                        continue
                    if callable(item):
                        try:
                            more = item()
                        except Exception:
                            log.exception("task layer step failed")
                            more = None
                        if more:
                            answers.extend(more)
                    else:
                        answers.append(self._handle(bb, item))
        except Exception as e:  # the commit itself failed: nobody may be told "ok"
            log.error("blackboard commit failed: %s", e)
            answers = [(q, None, error_payload("error", f"blackboard commit failed: {e}"))
                       for q, _, _ in answers]
            self._events.clear()
        return answers

    @staticmethod
    def _answer(answers: list[Answer]) -> None:
        for q, ok, err in answers:
            if q is None:
                continue
            try:
                if err is None:
                    q.reply(q.key_expr, ok or b"null")
                else:
                    q.reply_err(err)
                q.drop()
            except Exception:
                pass

    def _after_commit(self) -> None:
        """Hand the batch's changes to the listeners (as steps) and publish them."""
        events, self._events[:] = list(self._events), []
        for listener in self.listeners:
            self.submit(functools.partial(listener, events))
        for ev in events:
            key = ev.get("key") or ev.get("fact", {}).get("key")
            if key:
                try:
                    self._publish(key_change(key), json.dumps(ev, default=str).encode())
                except Exception as e:
                    log.warning("could not publish change of %s: %s", key, e)
