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
from typing import TYPE_CHECKING, Any, Callable

from tca.errors import TcaError

if TYPE_CHECKING:  # pragma: no cover
    from tca.blackboard.api import BoardAPI, BoardWatch, Bounds, Event
    from tca.blackboard.facts import Fact

__all__ = ["add_parser", "describe_conflict", "describe_parse_error", "check_database", "OfflineBoard", "dump_doc",
           "DUMP_VERSION"]

READS = {"get", "query", "constraints", "bounds", "history", "solve", "sql", "dump"}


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


def check_database(path: str, table: str = "") -> str | None:
    """What keeps ``path`` from being read as a tca database (None if it can be): not an
    SQLite file, unreadable, or without ``table`` (``facts`` for the board, ``messages``
    for the log)."""
    import os
    import sqlite3

    if os.path.isdir(path):
        return f"{path} is a directory, not a tca database (give the .db file, e.g. {os.path.join(path, 'tca.db')})"
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as e:
        return f"cannot read {path}: {e.strerror}"
    if head != b"SQLite format 3\x00":
        return f"{path} is not a tca database (not an SQLite file); give --db the file central uses"
    if not table:
        return None
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
        try:
            found = conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name=?", (table,)).fetchone()
        finally:
            conn.close()
    except sqlite3.Error as e:
        return f"cannot read {path} as a tca database: {e}"
    if found is None:
        return f"{path} is an SQLite file but not a tca database (no {table} table); give --db the file central uses"
    return None


#: hints for parse errors, by what the text has at the error's position
_HINTS = (("=<", "<="), ("=>", ">="), ("< =", "<="), ("> =", ">="), ("= =", "=="), ("!=", "a range or two "
          "constraints (a != b is not linear)"), ("<>", "a range or two constraints"), ("&&", "and"), ("||", "or"))


def _parse_hint(text: str, pos: int) -> str:
    """``did you mean ...`` for a typo at ``pos`` (or "")."""
    around = text[max(0, pos - 1):pos + 3]
    for typo, fix in _HINTS:
        if typo in around:
            return f"did you mean {fix!r} instead of {typo!r}?" if fix[0] in "<>=ao" and len(fix) <= 3 else \
                f"{typo!r} is not an operator here: use {fix}"
    if text[pos:pos + 1] == "=" and text[pos:pos + 2] != "==":
        return "did you mean '==' (or '<=', '>=')?"
    return ""


def describe_parse_error(cmd: str, e: Any) -> str:
    """A blackboard parse error as a person reads it: the message, then the expression with a
    caret under the position and a hint. Errors from central carry the position but not the
    text; the text is then taken from the message (``... in '<text>'``)."""
    from tca.tools.exit_codes import strip_source

    msg = strip_source(str(e))
    text = getattr(e, "text", "") or ""
    pos = int(getattr(e, "position", -1) if getattr(e, "position", None) is not None else -1)
    head = msg
    marker = " at position "
    if marker in msg:
        head, _, rest = msg.partition(marker)
        if not text:
            _, _, quoted = rest.partition(" in ")
            try:
                import ast

                text = ast.literal_eval(quoted) if quoted[:1] in "'\"" else ""
            except (ValueError, SyntaxError):
                text = ""
    lines = [f"tca {cmd}: bad expression: {head}"]
    if text and 0 <= pos <= len(text) and len(text) <= 200 and "\n" not in text:
        lines += [f"  {text}", "  " + " " * pos + "^"]
        hint = "" if "did you mean" in head else _parse_hint(text, pos)
        if hint:
            lines.append(f"  hint: {hint}")
    return "\n".join(lines)


def _decode_json_columns(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`bb sql` rows with the board's JSON-encoded columns (``value``: a fact's value as
    stored) decoded, so that --json prints ``"open"``, not ``"\\"open\\""``."""
    out = []
    for r in rows:
        d = dict(r)
        for col, v in r.items():
            if isinstance(v, str) and (col == "value" or col.endswith("_value")):
                try:
                    d[col] = json.loads(v)
                except ValueError:
                    pass
        out.append(d)
    return out


class OfflineBoard:
    """The blackboard read from its file, offline (``--db``): a
    :class:`tca.blackboard.api.BoardAPI` over a read-only
    :class:`~tca.blackboard.board.Blackboard`, so that the commands read it exactly as they
    read ``module.bb``. Writes are refused (:class:`BlackboardError`: central owns the board)."""

    def __init__(self, path: str) -> None:
        import os

        from tca.blackboard import Blackboard

        if not os.path.exists(path):
            raise FileNotFoundError(f"no blackboard file at {path} (give --db the file central uses)")
        problem = check_database(path, "facts")
        if problem:
            raise _NotADatabase(problem)
        self.board = Blackboard(path, readonly=True)

    # -- facts -------------------------------------------------------------------
    def set(self, key: str, value: Any, *, format: str | None = None) -> Fact:
        """Refused: the file is read-only here."""
        return self.board.set(key, value, format=format)

    def get(self, key: str, *, as_of: float | None = None) -> Fact:
        """The fact at ``key`` (as it was at time ``as_of`` if given); ``NotFound``."""
        return self.board.get(key, as_of=as_of)

    def delete(self, key: str) -> None:
        """Refused: the file is read-only here."""
        self.board.delete(key)

    def query(self, pattern: str = "**", where: str | None = None) -> list[Fact]:
        """Facts whose key matches ``pattern`` and whose value passes ``where``, by key."""
        return self.board.query(pattern, where=where)

    def history(self, key: str, limit: int | None = None) -> list[Fact]:
        """The versions of ``key``, oldest first."""
        return self.board.history(key, limit)

    def snapshot(self, *, as_of: float | None = None) -> dict[str, Fact]:
        """Every fact by key, now or as it was at time ``as_of``."""
        return self.board.snapshot(as_of=as_of)

    # -- constraints -------------------------------------------------------------
    def constrain(self, expr: str, *, soft: float | None = None, id: str | None = None,
                  expiry: float | None = None) -> str:
        """Refused: the file is read-only here."""
        return self.board.constrain(expr, soft=soft, id=id, expiry=expiry)

    def retract(self, cid: str) -> None:
        """Refused: the file is read-only here."""
        self.board.retract(cid)

    def constraints(self) -> list[dict[str, Any]]:
        """Every constraint in force, as dicts."""
        return self.board.constraints()

    # -- reasoning ---------------------------------------------------------------
    def bounds(self, key: str) -> Bounds:
        """The feasible range of a numeric key, or a time point's ``(earliest, latest)``."""
        return self.board.bounds(key)

    def windows(self) -> dict[str, Bounds]:
        """``(earliest, latest)`` of every time point."""
        return self.board.windows()

    def solve(self) -> dict[str, Any]:
        """Best values under the constraints (see ``Blackboard.solve``)."""
        return self.board.solve()

    # -- SQL, watching -------------------------------------------------------------
    def sql(self, query: str) -> list[dict[str, Any]]:
        """One read-only SQL statement on the file; rows as dicts."""
        return self.board.sql(query)

    def watch(self, pattern: str, callback: Callable[[Event], Any]) -> BoardWatch:
        """Changes of the file as this reader sees them (it refreshes when central writes)."""
        return self.board.watch(pattern, callback)

    def close(self) -> None:
        """Close the file."""
        self.board.close()


class _NotADatabase(Exception):
    """--db names a file that is not a tca database (bad usage)."""


def _fmt_value(v: Any) -> str:
    return json.dumps(v) if not isinstance(v, str) else v


def _print_fact(f: "Fact") -> None:
    ts = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(f.ts))
    print(f"{f.key} = {_fmt_value(f.value)}   (v{f.version}, {ts}, by {f.writer})")


def run(args: argparse.Namespace) -> int:
    from .exit_codes import EXIT_FAIL, EXIT_NOT_FOUND, EXIT_USAGE
    from .cli_common import client, error, print_json

    op = args.bb_op
    cmd = f"bb {op}"
    if args.db and op not in READS:
        why = "needs a running central" if op == "watch" else "writes go through central (which owns the board)"
        error(cmd, f"{why}; drop --db")
        return EXIT_USAGE
    if op == "watch" and args.json:
        error(cmd, "a watch is a stream: use --jsonl (one JSON object per line); --json prints one document")
        return EXIT_USAGE
    if op == "load":  # the file is checked before central is asked
        code = _check_load_file(args)
        if code:
            return code
    m = None
    offline: OfflineBoard | None = None
    api: BoardAPI
    try:
        if args.db:
            try:
                api = offline = OfflineBoard(args.db)
            except FileNotFoundError as e:
                error(cmd, e)
                return EXIT_NOT_FOUND
            except _NotADatabase as e:
                error(cmd, e)
                return EXIT_USAGE
        else:
            m = client(args)
            api = m.bb
        try:
            return _dispatch(op, args, api, print_json)
        except TcaError as e:
            from tca.blackboard.errors import Inconsistent

            if isinstance(e, Inconsistent):
                if getattr(args, "json", False):
                    print_json({"ok": False, "error": "inconsistent", "message": str(e), "conflict": e.conflict})
                else:
                    error(cmd, e)
                    if e.conflict:
                        print("conflicting set:\n" + describe_conflict(e.conflict), file=sys.stderr)
                return EXIT_FAIL
            raise
    finally:
        if m is not None:
            m.close()
        elif offline is not None:
            offline.close()


def _load_value(text: str, cmd: str) -> tuple[bool, Any]:
    """(ok, value) of a JSON argument; prints the usage error when it is not JSON."""
    try:
        return True, json.loads(text)
    except ValueError:
        print(f"tca {cmd}: VALUE must be JSON (e.g. 0.3, true, '\"open\"'), got {text!r}", file=sys.stderr)
        return False, None


def _mentioned(api: "BoardAPI", key: str) -> bool:
    """Whether a fact or a constraint mentions ``key``."""
    from tca.blackboard.errors import NotFound
    from tca.blackboard.expr import constraint_keys

    try:
        api.get(key)
        return True
    except NotFound:
        pass
    for c in api.constraints():
        try:
            if key in constraint_keys(c.get("expr", "")):
                return True
        except Exception:  # a constraint this checkout cannot parse: say it mentions the key
            if key in str(c.get("expr", "")):
                return True
    return False


def _query_as_of(api: "BoardAPI", pattern: str, where: str | None, as_of: float) -> list["Fact"]:
    """`bb query --as-of`: the board's snapshot at that time, matched here."""
    from tca.blackboard.board import compile_pattern, value_filter

    match, keep = compile_pattern(pattern), value_filter(where)
    facts = [f for k, f in sorted(api.snapshot(as_of=as_of).items()) if match(k) and not f.deleted]
    return [f for f in facts if keep is None or keep(f.value)]


def _dispatch(op: str, args: argparse.Namespace, api: "BoardAPI", print_json: Callable[[Any], None]) -> int:
    from tca.blackboard.errors import NotFound

    j = getattr(args, "json", False)
    if op == "get":
        as_of = getattr(args, "as_of", None)
        f = api.get(args.key, as_of=as_of)
        print_json(f.to_json()) if j else _print_fact(f)
    elif op == "set":
        ok, value = _load_value(args.value, "bb set")
        if not ok:
            return 2
        f = api.set(args.key, value)
        print_json(f.to_json()) if j else _print_fact(f)
    elif op == "query":
        as_of = getattr(args, "as_of", None)
        facts = (_query_as_of(api, args.pattern, args.where, as_of) if as_of is not None
                 else api.query(args.pattern, where=args.where))
        if j:
            print_json([f.to_json() for f in facts])
        else:
            for f in facts:
                _print_fact(f)
            if not facts:
                print(f"no facts match {args.pattern}" + (f" where {args.where}" if args.where else ""))
    elif op == "constrain":
        cid = api.constrain(args.expr, soft=args.soft, id=args.id)
        print_json({"ok": True, "id": cid, "expr": args.expr, "soft": args.soft}) if j else print(cid)
    elif op == "retract":
        api.retract(args.id)
        print_json({"ok": True, "retracted": args.id}) if j else print(f"retracted {args.id}")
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
        if lo is None and hi is None and not _mentioned(api, args.key):
            raise NotFound(f"no fact or constraint mentions {args.key} (its range is unknown, not [-inf, inf]); "
                           "check the key (`tca bb query '**'`, `tca bb constraints`)")
        if j:
            print_json({"key": args.key, "lo": lo, "hi": hi})
        else:
            print(f"{args.key} in [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
    elif op == "history":
        hs = api.history(args.key)
        if not hs:
            raise NotFound(f"no history for {args.key}: no fact was ever written under that key")
        if j:
            print_json([f.to_json() for f in hs])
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
        rows = _decode_json_columns(_sql(api, args.sql))
        if j:
            print_json(rows)
        else:
            if rows:
                cols = list(rows[0])
                print("\t".join(cols))
                for r in rows:
                    print("\t".join(_fmt_value(r[c]) for c in cols))
    elif op == "dump":
        return _dump(api, args)
    elif op == "load":
        return _load(api, args, print_json)
    elif op == "watch":
        import threading

        done = threading.Event()

        def show(ev: dict[str, Any]) -> None:
            print(json.dumps(ev, default=str) if args.jsonl else _event_line(ev), flush=True)

        w = api.watch(args.pattern, show)
        try:
            done.wait(args.duration if args.duration else None)
        except KeyboardInterrupt:
            pass
        w.cancel()
    return 0


#: SQLite's words for a query that cannot run as written (bad usage, not a refusal)
_BAD_SQL = ("syntax error", "no such table", "no such column", "incomplete input", "unrecognized token")


def _sql(api: "BoardAPI", sql: str) -> list[dict[str, Any]]:
    """`bb sql`: a query SQLite cannot read is bad usage (exit 2)."""
    from tca.blackboard.errors import BlackboardError

    from .exit_codes import UsageError

    try:
        return api.sql(sql)
    except BlackboardError as e:
        if any(w in str(e) for w in _BAD_SQL):
            raise UsageError(f"{e} (tables: facts, history, constraints, constraint_history)") from None
        raise


#: the format of `tca bb dump` files
DUMP_VERSION = 1


def dump_doc(api: "BoardAPI") -> dict[str, Any]:
    """The board as one JSON document: facts (value, format, writer) and constraints (expr,
    soft, id, owner)."""
    facts = [{"key": f.key, "value": f.value, "format": f.format, "writer": f.writer,
              "version": f.version, "ts": f.ts}
             for f in api.query("**") if not f.deleted]
    cons = [{"id": c["id"], "expr": c["expr"], "soft": None if c.get("hard", True) else c.get("weight"),
             "owner": c.get("owner"), "expiry": c.get("expiry")} for c in api.constraints()]
    return {"tca_blackboard_dump": DUMP_VERSION, "dumped_at": time.time(), "facts": facts, "constraints": cons}


def _dump(api: "BoardAPI", args: argparse.Namespace) -> int:
    doc = dump_doc(api)
    text = json.dumps(doc, indent=2, default=str)
    if args.out and args.out != "-":
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text + "\n")
        print(f"dumped {len(doc['facts'])} fact(s) and {len(doc['constraints'])} constraint(s) to {args.out}",
              file=sys.stderr)
    else:
        print(text)
    return 0


def _read_dump(path: str) -> dict[str, Any]:
    """A dump file, checked; ValueError says what is wrong."""
    with open(path, encoding="utf-8") if path != "-" else sys.stdin as f:
        doc = json.load(f)
    if not isinstance(doc, dict) or not isinstance(doc.get("facts"), list) \
            or not isinstance(doc.get("constraints"), list):
        raise ValueError("not a `tca bb dump` file (want an object with \"facts\" and \"constraints\" lists)")
    for f in doc["facts"]:
        if not isinstance(f, dict) or not isinstance(f.get("key"), str) or "value" not in f:
            raise ValueError(f"a fact without a string \"key\" and a \"value\": {str(f)[:80]}")
    for c in doc["constraints"]:
        if not isinstance(c, dict) or not isinstance(c.get("expr"), str):
            raise ValueError(f"a constraint without a string \"expr\": {str(c)[:80]}")
    return doc


def _check_load_file(args: argparse.Namespace) -> int:
    """Read `bb load`'s FILE into ``args.dump``; an exit code (0 when it is a dump)."""
    from .exit_codes import EXIT_NOT_FOUND, EXIT_USAGE
    from .cli_common import error

    try:
        args.dump = _read_dump(args.file)
    except FileNotFoundError:
        error("bb load", f"no file {args.file}")
        return EXIT_NOT_FOUND
    except OSError as e:
        error("bb load", f"cannot read {args.file}: {e.strerror}")
        return EXIT_USAGE
    except ValueError as e:
        error("bb load", f"{args.file}: {e}")
        return EXIT_USAGE
    return 0


def _load(api: "BoardAPI", args: argparse.Namespace, print_json: Callable[[Any], None]) -> int:
    """`bb load FILE`: the facts first (so that constraints on them find their values), then
    the constraints under their ids (a constraint with that id already there is replaced)."""
    from tca.blackboard.errors import NotFound

    doc = args.dump
    for f in doc["facts"]:
        api.set(f["key"], f["value"], format=f.get("format"))
    ids = []
    for c in doc["constraints"]:
        cid = c.get("id")
        if cid:
            try:
                api.retract(cid)
            except NotFound:
                pass
        ids.append(api.constrain(c["expr"], soft=c.get("soft"), id=cid))
    out = {"ok": True, "facts": len(doc["facts"]), "constraints": ids}
    if args.json:
        print_json(out)
    else:
        print(f"loaded {len(doc['facts'])} fact(s) and {len(ids)} constraint(s) from {args.file}")
    return 0


def _event_line(ev: dict[str, Any]) -> str:
    fact = ev.get("fact") or {}
    if ev.get("op") == "set" and fact:
        return f"set {fact.get('key')} = {_fmt_value(fact.get('value'))} (v{fact.get('version')}, by {fact.get('writer')})"
    return json.dumps(ev, default=str)


def add_parser(sub: Any, common: Callable[..., None]) -> None:
    from .cli_common import parse_time, positive_float
    from .exit_codes import EPILOG

    p = sub.add_parser("bb", help="read and write the blackboard", description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    ops = p.add_subparsers(dest="bb_op", metavar="OP")
    ops.required = True

    def op(name: str, help: str, *, reads: bool = True, json_flag: bool = True,
           json_help: str = "print one JSON document") -> argparse.ArgumentParser:
        q = ops.add_parser(name, help=help, description=help, epilog=EPILOG)
        common(q, json_flag=False)
        if json_flag:
            q.add_argument("--json", action="store_true", help=json_help)
        q.add_argument("--db", default=None, metavar="PATH",
                       help="read the SQLite file offline instead of asking central" if reads else argparse.SUPPRESS)
        q.set_defaults(fn=run)
        return q

    as_of_help = ("the board as it was at TIME: seconds since the epoch, negative seconds for that long ago "
                  "(-60: a minute ago), or ISO 8601 (2026-12-22T05:00:00)")
    q = op("get", "print one fact")
    q.add_argument("key", help="a dotted key, e.g. rover.speed")
    q.add_argument("--as-of", type=parse_time, default=None, metavar="TIME", help=as_of_help)
    q = op("set", "write a fact (VALUE is JSON); refused if it breaks a hard constraint", reads=False,
           json_help="print the written fact as one JSON document")
    q.add_argument("key")
    q.add_argument("value", help="JSON: 0.3, true, '\"open\"', '{\"x\": 1}'")
    q = op("query", "facts whose keys match a pattern (* one chunk, ** any)")
    q.add_argument("pattern", help="e.g. hero.cup.* or rover.**")
    q.add_argument("--where", help="filter on the value, e.g. 'value < 0.2'")
    q.add_argument("--as-of", type=parse_time, default=None, metavar="TIME", help=as_of_help)
    q = op("constrain", "add a constraint; refused if it conflicts with the hard ones", reads=False,
           json_help='print {"ok", "id", "expr", "soft"} as one JSON document')
    q.add_argument("expr", help="e.g. 'rover.speed <= 0.5', 'end(g1) + 5 <= start(g2)', 'hero.door in {open, closed}'")
    q.add_argument("--soft", type=positive_float, default=None, metavar="W",
                   help="make it soft, with weight W (a positive number)")
    q.add_argument("--id", default=None, metavar="NAME", help="the constraint's id (default c1, c2, ...)")
    q = op("retract", "remove a constraint", reads=False, json_help='print {"ok", "retracted"} as one JSON document')
    q.add_argument("id")
    op("constraints", "list the constraints")
    q = op("bounds", "feasible range of a free variable (or a time point's earliest/latest); exit 4 if no fact "
                     "or constraint mentions it")
    q.add_argument("key")
    q = op("history", "every change of a key, oldest first; exit 4 if it was never written")
    q.add_argument("key")
    q = op("watch", "print changes of keys matching a pattern until Ctrl-C (a stream: --jsonl)", reads=False,
           json_help="refused: a watch is a stream, use --jsonl")
    q.add_argument("pattern")
    q.add_argument("--jsonl", action="store_true", help="one JSON object per change, one per line")
    q.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    op("solve", "values for the free variables that minimise the weighted violation of soft constraints")
    q = op("sql", "run a read-only SQL query on the board's database")
    q.add_argument("sql", help='e.g. "SELECT key, value FROM facts"')
    q = op("dump", "print the board as one JSON document (facts with value/format/writer, constraints with "
                   "expr/soft/id/owner); `tca bb load` writes it back",
           json_help="accepted: the dump is always one JSON document")
    q.add_argument("--out", default=None, metavar="FILE", help="write it to FILE instead of stdout")
    q = op("load", "write a `tca bb dump` file back: its facts, then its constraints (same ids)", reads=False,
           json_help='print {"ok", "facts", "constraints"} as one JSON document')
    q.add_argument("file", metavar="FILE", help="the dump (- for stdin)")
