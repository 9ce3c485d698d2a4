"""`tca view`, `tca ask`, `tca answer`: the web viewer, and questions modules ask a person.

Questions live on the blackboard (``tca.ask.<id>``, answers ``tca.answer.<id>``), see
tools/view/ask.py; a module asks with ``tools.view.ask.ask(module, "question?")``.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from typing import Any, Callable

__all__ = ["add_parsers"]


def cmd_view(args: argparse.Namespace) -> int:
    from .exit_codes import EXIT_FAIL
    from .view.server import View, ViewServer

    view = View(args.connect, db=args.db, timeout=args.timeout).connect(retry_for=2.0)
    try:
        srv = ViewServer(view, args.host, args.port, token=args.token or None)
    except OSError as e:
        view.close()
        print(f"tca view: cannot listen on {args.host}:{args.port}: {e} (try --port 0 for a free one)",
              file=sys.stderr)
        return EXIT_FAIL
    if srv.exposed:
        print(f"tca view: listening on {args.host}:{srv.port}, beyond this machine: anyone who can reach it and "
              f"has the token can steer the robot. Every request needs the token (the URL below carries it; "
              f"requests without it get 401). Bind 127.0.0.1 to serve this machine only.",
              file=sys.stderr, flush=True)
    print(f"tca view: {srv.url}  (central {view.m.address}; Ctrl-C stops)", flush=True)

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)
    try:
        srv.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        srv.server_close()
        view.close()
    return 0


def _age(t: float | None) -> str:
    if not t:
        return "?"
    s = max(0.0, time.time() - t)
    return f"{s:.0f} s ago" if s < 120 else f"{s / 60:.0f} min ago" if s < 7200 else f"{s / 3600:.1f} h ago"


def cmd_ask(args: argparse.Namespace) -> int:
    from .cli_common import client, print_json
    from .view import ask as askmod

    with client(args) as m:
        qs = askmod.questions(m) if args.all else askmod.open_questions(m)
    if args.json:
        print_json(qs)
        return 0
    if not qs:
        print("no open questions" if not args.all else "no questions")
        return 0
    for q in qs:
        line = f"{q['id']}  {q['from']} asks ({_age(q.get('asked_at'))}): {q['question']}"
        if q.get("choices"):
            line += f"  [{' | '.join(q['choices'])}]"
        if q["state"] != "open":
            line += f"  -> {q['state']}" + (f": {q['answer']!r} by {q['by']}" if q["state"] == "answered" else "")
        print(line)
    return 0


def cmd_answer(args: argparse.Namespace) -> int:
    import getpass

    from .cli_common import client, print_json
    from .view import ask as askmod

    try:
        who = getpass.getuser()
    except Exception:
        who = "someone"
    with client(args) as m:
        q = askmod.answer(m, args.id, args.text, by=args.by or f"{who} (tca answer)")
    if args.json:
        print_json(q)
    else:
        print(f"{q['id']}: answered {q['answer']!r} ({q['from']} asked: {q['question']})")
    return 0


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    DEFAULT_PORT = 8765  # tools.view.server.DEFAULT_PORT (not imported here: it costs start-up)

    p = sub.add_parser("view", help="serve a live web page of central: modules, task trees, blackboard, log",
                       description="Serve a local web page that shows central live: the modules with their "
                                   "resources and queues, the task trees with node states and interval timelines, "
                                   "the blackboard (facts, constraints, soft violations, the history of a key) "
                                   "and the message log. From the page a person can add goals, suspend, resume "
                                   "or kill subtrees, add or retract constraints and answer modules' questions.")
    common(p)
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"HTTP port (default {DEFAULT_PORT}; 0 = a free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; anything else exposes control of the robot and "
                        "needs a token: --token, or one is generated and printed in the URL)")
    p.add_argument("--token", default=None,
                   help="the token requests must carry when --host is not loopback (?token=..., then a cookie; "
                        "or header X-TCA-Token); default: a random one, printed once in the URL")
    p.add_argument("--db", default=None, help="central's SQLite file for the message log (default: the path "
                                              "central reports; give it when central runs elsewhere)")
    p.set_defaults(fn=cmd_view)

    p = sub.add_parser("ask", help="list the questions modules are asking a person",
                       description="List the open questions modules asked a person through central (facts "
                                   "tca.ask.<id> on the blackboard). Answer one with `tca answer ID TEXT`.")
    common(p, json_flag=True)
    p.add_argument("--all", action="store_true", help="also answered and expired questions")
    p.set_defaults(fn=cmd_ask)

    p = sub.add_parser("answer", help="answer a module's question",
                       description="Answer question ID (from `tca ask`) with TEXT; the module waiting in ask() "
                                   "gets TEXT. Refused (exit 1) if the question is no longer open or TEXT is not "
                                   "one of its choices; exit 4 if there is no such question.")
    common(p, json_flag=True)
    p.add_argument("id", help="the question's id")
    p.add_argument("text", help="the answer")
    p.add_argument("--by", default=None, help="who answers (default: your user name)")
    p.set_defaults(fn=cmd_answer)
