"""`tca bb ...`: the blackboard from the command line.

Against a running central by default; with --db PATH, reads work offline on the file
(read-only), also while central runs. Writes always go through central, which owns
the board.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Callable

from modules.errors import TcaError

__all__ = ["add_parser", "describe_conflict"]

READS = {"get", "query", "constraints", "bounds", "history", "solve", "sql"}


def describe_conflict(conflict: list[dict[str, Any]]) -> str:
    """A conflict as plain-words lines."""
    lines = []
    for item in conflict:
        if item.get("type") == "fact":
            tag = " (the proposed value)" if item.get("proposed") else ""
            lines.append(f"  fact {item.get('key')} = {json.dumps(item.get('value'))}{tag}"
                         f" written by {item.get('writer', '?')}")
        else:
            tag = " (the proposed constraint)" if item.get("proposed") else ""
            lines.append(f"  constraint {item.get('id')}: {item.get('expr')}{tag} owned by {item.get('owner', '?')}")
    return "\n".join(lines)


class _Offline:
    """The read operations of module.bb, served from the file."""

    def __init__(self, path: str) -> None:
        from blackboard import Blackboard
        import os

        if not os.path.exists(path):
            raise FileNotFoundError(f"no blackboard file at {path}")
        self.bb = Blackboard(path, readonly=True)

    def get(self, key: str, as_of: float | None = None) -> Any:
        f = self.bb.get(key, as_of=as_of) if as_of is not None else self.bb.get(key)
        return f.to_json()

    def query(self, pattern: str, where: str | None = None) -> Any:
        return [f.to_json() for f in self.bb.query(pattern, where=where)]

    def constraints(self) -> Any:
        return self.bb.constraints()

    def bounds(self, key: str) -> Any:
        return self.bb.bounds(key)

    def history(self, key: str) -> Any:
        return [f.to_json() for f in self.bb.history(key)]

    def solve(self) -> Any:
        return self.bb.solve()

    def sql(self, sql: str) -> Any:
        return self.bb.sql(sql)

    def close(self) -> None:
        self.bb.close()


def _fmt_value(v: Any) -> str:
    return json.dumps(v) if not isinstance(v, str) else v


def _print_fact(f: dict[str, Any]) -> None:
    ts = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(f.get("ts", 0)))
    print(f"{f['key']} = {_fmt_value(f['value'])}   (v{f.get('version')}, {ts}, by {f.get('writer')})")


def run(args: argparse.Namespace) -> int:
    from .cli import EXIT_FAIL, EXIT_OK, EXIT_USAGE, client, print_json

    op = args.bb_op
    if args.db and op not in READS and op != "watch":
        print(f"tca bb {op}: writes go through central (which owns the board); drop --db", file=sys.stderr)
        return EXIT_USAGE
    if args.db and op == "watch":
        print("tca bb watch: needs a running central; drop --db", file=sys.stderr)
        return EXIT_USAGE
    m = None
    try:
        if args.db:
            try:
                api: Any = _Offline(args.db)
            except FileNotFoundError as e:
                print(f"tca bb {op}: {e}", file=sys.stderr)
                return 4
        else:
            m = client(args)
            api = m.bb
        try:
            return _dispatch(op, args, api, print_json)
        except TcaError as e:
            from blackboard.errors import Inconsistent

            if isinstance(e, Inconsistent):
                if getattr(args, "json", False):
                    print_json({"ok": False, "error": "inconsistent", "message": str(e), "conflict": e.conflict})
                else:
                    print(f"tca bb {op}: {e}", file=sys.stderr)
                    if e.conflict:
                        print("conflicting set:\n" + describe_conflict(e.conflict), file=sys.stderr)
                return EXIT_FAIL
            raise
    finally:
        if m is not None:
            m.close()
        elif args.db and "api" in locals() and hasattr(api, "close"):
            api.close()


def _dispatch(op: str, args: argparse.Namespace, api: Any, print_json: Callable[[Any], None]) -> int:
    j = getattr(args, "json", False)
    if op == "get":
        f = api.get(args.key)
        print_json(f) if j else _print_fact(f)
    elif op == "set":
        try:
            value = json.loads(args.value)
        except ValueError:
            print(f"tca bb set: VALUE must be JSON (e.g. 0.3, true, '\"open\"'), got {args.value!r}",
                  file=sys.stderr)
            return 2
        f = api.set(args.key, value)
        print_json(f) if j else _print_fact(f)
    elif op == "query":
        facts = api.query(args.pattern, where=args.where)
        if j:
            print_json(facts)
        else:
            for f in facts:
                _print_fact(f)
            if not facts:
                print(f"no facts match {args.pattern}" + (f" where {args.where}" if args.where else ""))
    elif op == "constrain":
        cid = api.constrain(args.expr, soft=args.soft, id=args.id)
        print_json({"id": cid}) if j else print(cid)
    elif op == "retract":
        api.retract(args.id)
        print(f"retracted {args.id}")
    elif op == "constraints":
        cs = api.constraints()
        if j:
            print_json(cs)
        else:
            for c in cs:
                kind = "hard" if c.get("hard") else f"soft (weight {c.get('weight')})"
                print(f"{c['id']}: {c['expr']}   [{c.get('kind')}, {kind}, owner {c.get('owner')}]")
            if not cs:
                print("no constraints")
    elif op == "bounds":
        lo, hi = api.bounds(args.key)
        if j:
            print_json({"key": args.key, "lo": lo, "hi": hi})
        else:
            print(f"{args.key} in [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
    elif op == "history":
        hs = api.history(args.key)
        if j:
            print_json(hs)
        else:
            for f in hs:
                _print_fact(f)
    elif op == "solve":
        r = api.solve()
        if j:
            print_json(r)
        else:
            print(f"status: {r.get('status')}   objective: {r.get('objective')}")
            for k, v in sorted((r.get("values") or {}).items()):
                print(f"  {k} = {v:.6g}" if isinstance(v, (int, float)) else f"  {k} = {v}")
            for v in r.get("violations") or []:
                print(f"  violated {v.get('id')}: {v.get('expr')} by {v.get('amount'):.6g} "
                      f"(weight {v.get('weight')})")
    elif op == "sql":
        rows = api.sql(args.sql)
        if j:
            print_json(rows)
        else:
            if rows:
                cols = list(rows[0])
                print("\t".join(cols))
                for r in rows:
                    print("\t".join(str(r[c]) for c in cols))
    elif op == "watch":
        import threading

        done = threading.Event()

        def show(ev: dict[str, Any]) -> None:
            print(json.dumps(ev, default=str) if j else _event_line(ev), flush=True)

        w = api.watch(args.pattern, show)
        try:
            done.wait(args.duration if args.duration else None)
        except KeyboardInterrupt:
            pass
        w.cancel()
    return 0


def _event_line(ev: dict[str, Any]) -> str:
    fact = ev.get("fact") or {}
    if ev.get("op") == "set" and fact:
        return f"set {fact.get('key')} = {_fmt_value(fact.get('value'))} (v{fact.get('version')}, by {fact.get('writer')})"
    return json.dumps(ev, default=str)


def add_parser(sub: Any, common: Callable[..., None]) -> None:
    p = sub.add_parser("bb", help="read and write the blackboard", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    ops = p.add_subparsers(dest="bb_op", metavar="OP")
    ops.required = True

    def op(name: str, help: str, *, reads: bool = True, json_flag: bool = True) -> argparse.ArgumentParser:
        q = ops.add_parser(name, help=help, description=help)
        common(q, json_flag=json_flag)
        q.add_argument("--db", default=None, metavar="PATH",
                       help="read the SQLite file offline instead of asking central" if reads else argparse.SUPPRESS)
        q.set_defaults(fn=run)
        return q

    q = op("get", "print one fact")
    q.add_argument("key", help="a dotted key, e.g. rover.speed")
    q = op("set", "write a fact (VALUE is JSON); refused if it breaks a hard constraint", reads=False)
    q.add_argument("key")
    q.add_argument("value", help="JSON: 0.3, true, '\"open\"', '{\"x\": 1}'")
    q = op("query", "facts whose keys match a pattern (* one chunk, ** any)")
    q.add_argument("pattern", help="e.g. hero.cup.* or rover.**")
    q.add_argument("--where", help="filter on the value, e.g. 'value < 0.2'")
    q = op("constrain", "add a constraint; refused if it conflicts with the hard ones", reads=False)
    q.add_argument("expr", help="e.g. 'rover.speed <= 0.5', 'end(g1) + 5 <= start(g2)', 'hero.door in {open, closed}'")
    q.add_argument("--soft", type=float, default=None, metavar="W", help="make it soft, with weight W")
    q.add_argument("--id", default=None, metavar="NAME", help="the constraint's id (default c1, c2, ...)")
    q = op("retract", "remove a constraint", reads=False, json_flag=False)
    q.add_argument("id")
    op("constraints", "list the constraints")
    q = op("bounds", "feasible range of a free variable (or a time point's earliest/latest)")
    q.add_argument("key")
    q = op("history", "every change of a key, oldest first")
    q.add_argument("key")
    q = op("watch", "print changes of keys matching a pattern until Ctrl-C", reads=False)
    q.add_argument("pattern")
    q.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    op("solve", "values for the free variables that minimise the weighted violation of soft constraints")
    q = op("sql", "run a read-only SQL query on the board's database")
    q.add_argument("sql", help='e.g. "SELECT key, value FROM facts"')
