"""`tca tree`, `tca tree prune`, `tca goal`, `tca suspend|resume|kill`, `tca explain`: the
task layer from the command line, as a person would use it."""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    from tca.task_api import TreeNode

__all__ = ["add_parsers", "draw", "PRUNE_COMMAND", "rewrite_argv"]

#: `tca tree prune ...` is parsed as this hidden command (`tca tree NODE` takes a node).
PRUNE_COMMAND = "tree-prune"


def rewrite_argv(argv: list[str]) -> list[str]:
    """``tree prune ...`` -> ``tree-prune ...`` (a node labelled "prune" is named by id)."""
    return [PRUNE_COMMAND, *argv[2:]] if argv[:2] == ["tree", "prune"] else argv

_MARK = {"achieved": "+", "failed": "x", "killed": "-", "active": ">", "pending": ".", "planned": "~",
         "suspended": "|"}


def _span(iv: list[float | None], t0: float) -> str:
    a, b = iv
    if a is None:
        return "-"
    return f"{a - t0:.2f}-{'...' if b is None else f'{b - t0:.2f}'}s"


def draw(trees: "list[TreeNode]") -> str:
    """Trees as indented text with states and interval times (relative to each root)."""
    lines: list[str] = []

    def walk(n: "TreeNode", prefix: str, last: bool, t0: float, top: bool) -> None:
        branch = "" if top else ("`- " if last else "|- ")
        who = f"{n.cls} -> {n['module']}"
        iv = n["intervals"]
        times = f"plan {_span(iv['planning'], t0)}  achieve {_span(iv['achievement'], t0)}"
        extra = ""
        if n.get("failure"):
            extra = f"  !! {n['failure'].get('reason')}"
        elif n.get("waiting_on"):
            extra = f"  ({n['waiting_on']})"
        lines.append(f"{prefix}{branch}[{_MARK.get(n.state, '?')}] {n.label} {n.name} "
                     f"{n.state}  {who}  {times}{extra}")
        kids = n.children
        for i, c in enumerate(kids):
            walk(c, prefix + ("" if top else ("   " if last else "|  ")), i == len(kids) - 1, t0, False)

    for t in trees:
        walk(t, "", True, t["created"], True)
    return "\n".join(lines) if lines else "no task trees"


def cmd_tree(args: argparse.Namespace) -> int:
    from .exit_codes import EXIT_USAGE
    from .cli_common import client, error

    if args.follow and args.json:
        error("tree", "--follow prints a stream: use --jsonl (one JSON document per redraw, one per line), "
                      "not --json")
        return EXIT_USAGE
    with client(args) as m:
        while True:
            trees = m.tree(args.node, all=args.all)
            if args.json or args.jsonl:
                docs = [t.to_dict() for t in trees]  # the wire form, as central sent it
                print(json.dumps(docs, default=str) if args.jsonl else json.dumps(docs, indent=2, default=str),
                      flush=True)
            else:
                if args.follow:
                    sys.stdout.write("\x1b[2J\x1b[H" if sys.stdout.isatty() else "\n")
                    print(time.strftime("%H:%M:%S"))
                print(draw(trees), flush=True)
            if not args.follow:
                return 0
            try:
                time.sleep(args.interval)
            except KeyboardInterrupt:
                return 0


def cmd_goal(args: argparse.Namespace) -> int:
    from .exit_codes import EXIT_USAGE
    from .cli_common import client, print_json

    try:
        data = json.loads(args.data) if args.data is not None else None
    except ValueError:
        print(f"tca goal: DATA must be JSON, got {args.data!r}", file=sys.stderr)
        return EXIT_USAGE
    with client(args) as m:
        info = m.message_info(args.name)
        if info.fmt is not None and isinstance(data, list) and info.fmt.text.startswith("{") \
                and ":" not in info.fmt.text.split(",")[0]:
            data = tuple(data)
        nid = m.expand_goal(args.name, data, label=args.label) if info.cls == "goal" else \
            m.execute_command(args.name, data, label=args.label)
        if args.wait:
            doc = m.wait(nid, timeout=args.wait)
            print_json(doc) if args.json else print(f"node {nid}: {doc['state']}")
        else:
            print_json({"node": nid}) if args.json else print(nid)
    return 0


#: the states a node ends in
FINAL_STATES = frozenset({"achieved", "failed", "killed"})


def _control(op: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        from .exit_codes import EXIT_FAIL
        from .cli_common import client, error, print_json

        with client(args) as m:
            before = m.explain(args.node)["node"]
            if before.get("state") in FINAL_STATES:
                text = (f"node {before.get('label')} ({before.get('name')}) has already ended: "
                        f"{before.get('state')}; there is nothing to {op}")
                if args.json:
                    print_json({"ok": False, "error": "ended", "message": text, "node": before})
                error(op, text)
                return EXIT_FAIL
            doc = getattr(m, op)(args.node)
        print_json(doc) if args.json else print(f"{doc['label']} ({doc['name']}): {doc['state']}")
        return 0
    return run


def cmd_prune(args: argparse.Namespace) -> int:
    from .exit_codes import EXIT_USAGE
    from .cli_common import client, print_json

    for name in ("keep", "older_than"):
        v = getattr(args, name)
        if v is not None and v < 0:
            print(f"tca tree prune: --{name.replace('_', '-')} must be >= 0, got {v:g}", file=sys.stderr)
            return EXIT_USAGE
    if args.node is not None and (args.keep is not None or args.older_than is not None):
        print("tca tree prune: give a NODE or --keep/--older-than, not both", file=sys.stderr)
        return EXIT_USAGE
    with client(args) as m:
        doc = m.prune(args.node, keep=args.keep, older_than=args.older_than, dry_run=args.dry_run)
    if args.json:
        print_json(doc)
        return 0
    verb = "would prune" if doc["dry_run"] else "pruned"
    print(f"{verb} {doc['trees']} ended tree(s), {doc['nodes']} node(s); {doc['ended_trees']} ended tree(s) "
          f"kept; retention: keep {doc['retention']['keep_trees']} ended trees, max age "
          f"{doc['retention']['max_age']:g} s ({doc['retention']['source']})")
    for r in doc["roots"]:
        print(f"  {r['id']} {r['label']} {r['name']} {r['state']}")
    return 0


def cmd_explain(args: argparse.Namespace) -> int:
    from .cli_common import client, print_json

    with client(args) as m:
        doc = m.explain(args.node)
    if args.json:
        print_json(doc)
        return 0
    for line in doc["explanation"]:
        print(line)
    if args.history and doc["history"]:
        t0 = doc["node"]["created"]
        for h in doc["history"]:
            print(f"  {h['time'] - t0:8.3f}s  {h['what']}")
    return 0


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    from .cli_common import positive_float
    from .exit_codes import EPILOG
    p = sub.add_parser("tree", help="draw the live task trees with states and times (also: tca tree prune)",
                       description="Draw the task trees central keeps: each node's state, handler and its planning "
                                   "and achievement intervals (seconds from the root's creation). "
                                   "`tca tree prune --help`: forget ended trees now.")
    common(p, json_flag=True)
    p.add_argument("node", nargs="?", default=None, help="only the tree under this node (id or label)")
    p.add_argument("--follow", "-f", action="store_true", help="redraw until Ctrl-C (a stream: --jsonl)")
    p.add_argument("--jsonl", action="store_true", help="one JSON document per line (with --follow, per redraw)")
    p.add_argument("--interval", type=positive_float, default=1.0, help="seconds between redraws with --follow")
    p.add_argument("--all", action="store_true", help="include trees that ended long ago")
    p.set_defaults(fn=cmd_tree)

    p = sub.add_parser(PRUNE_COMMAND, prog="tca tree prune",  # no help=: not listed as a command of its own
                       description="Prune ended task trees now: forget them in central's memory and database (their "
                                   "nodes, history, time points and constraint log), leaving a tombstone per node so "
                                   "that `tca explain` says when it went. Without options, as central's retention "
                                   "says ([tasks.retention] in its config: keep_trees, max_age); with NODE, that "
                                   "node's whole tree (it must have ended). Exit 0 ok, 1 refused (the tree has not "
                                   "ended, or not allowed), 2 bad usage, 3 central unreachable, 4 no such node.",
                       epilog="Live trees are never pruned.")
    common(p, json_flag=True)
    p.add_argument("node", nargs="?", default=None, help="prune this node's tree (id, key or label)")
    p.add_argument("--keep", type=int, default=None, metavar="N", help="keep the newest N ended trees, prune the rest")
    p.add_argument("--older-than", type=float, default=None, metavar="S",
                   help="prune the trees that ended more than S seconds ago")
    p.add_argument("--dry-run", action="store_true", help="only list what would be pruned")
    p.set_defaults(fn=cmd_prune)

    p = sub.add_parser("goal", help="add a top-level goal (or command), as a person would",
                       description="Post a top-level goal message NAME with DATA (JSON) to central.")
    common(p, json_flag=True)
    p.add_argument("name")
    p.add_argument("data", nargs="?", default=None, help="the goal's data as JSON (per its format)")
    p.add_argument("--label", default=None, help="a name for the node (default n<id>)")
    p.add_argument("--wait", type=positive_float, default=None, metavar="S",
                   help="wait up to S seconds for the outcome")
    p.set_defaults(fn=cmd_goal)

    for op, text in (("suspend", "suspend a subtree: nothing in it is dispatched, running handlers are told"),
                     ("resume", "resume a suspended subtree where it stopped"),
                     ("kill", "kill a subtree: it ends, running handlers are told")):
        p = sub.add_parser(op, help=text, description=text[0].upper() + text[1:] + ". A node that has already "
                           "ended (achieved, failed, killed) is refused (exit 1, saying its state).", epilog=EPILOG)
        common(p, json_flag=True)
        p.add_argument("node", help="node id or label")
        p.set_defaults(fn=_control(op))

    p = sub.add_parser("explain", help="why a node is where it is",
                       description="Tell why a node is where it is: the resource or constraint it waits on, the "
                                   "decision that chose it, the failure and the handler that took it.")
    common(p, json_flag=True)
    p.add_argument("node", help="node id or label")
    p.add_argument("--history", action="store_true", help="also print what happened to it, in order")
    p.set_defaults(fn=cmd_explain)
