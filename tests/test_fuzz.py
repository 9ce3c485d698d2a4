"""Bad-input fuzzing (issue "Reliability and security").

What is fuzzed, and the contract each must keep:

* the format parser (random text, token soup): a tree or a FormatError, never anything
  else; canonical text re-parses to itself;
* the unmarshaller (random bytes, and mutations of valid encodings, against random
  compiled formats): a value or a DataError; ``check()`` (what central runs) and
  ``decode()`` (what a handler runs) agree; valid encodings round-trip;
* the constraint-expression parser and the filter parser (random text and near-valid
  mutations of valid expressions): rows or a ParseError whose position lies in the text;
  a compiled filter never raises;
* central's decoding of every request it serves: random attachments and payloads sent with
  a raw zenoh get to ``tca/central/by/<module>/msg/<name>``, ``ctl/<op>``, ``bb/<op>``, ``task/<op>``
  of a real central process. Every get is answered exactly once, within its deadline, ok or
  with an error reply whose kind is one of PROTOCOL.md §7 (never ``error`` nor ``internal``);
  central still answers a normal query afterwards and its process is alive.
* the identity paths of a secured central (PROTOCOL.md §2, §14; section 7): random
  ``by/<module>`` key chunks against header senders, random, foreign, stale and misplaced
  session tokens, registrations with fresh, foreign, used, made-up and missing nonces and
  right or wrong proofs, challenge floods (and a nonce past ``expires_in``). Beyond the
  contract above: a key the login may not use gets no answer (zenoh's ACL) or ``denied``; a
  header sender other than the key's module, a request without the key's module's live
  token, a registration without a fresh nonce and the login's proof: ``denied``.

No call may hang: pure functions run under an alarm, gets under a zenoh timeout.

Bugs this file found have a ``test_known_*`` test each, with the failing input: a strict
xfail while open, a plain regression test once fixed (none is open now). The random fuzzers
keep out of NaN in JSON unless ``TCA_FUZZ_STRICT=1``.
The catch-all kinds ``error`` and ``internal`` (central hit a bug) break the contract.

Knobs: ``TCA_FUZZ_EXAMPLES`` (default 100) examples per property; ``TCA_FUZZ_STRICT``.
"""
from __future__ import annotations

import json
import math
import os
import re
import string
import struct
import threading
import time
from typing import Any

import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from tca.blackboard.errors import ParseError
from tca.blackboard.expr import Difference, Linear, Member, parse_constraint, parse_filter
from tca._format_parse import canonical, parse
from tca.errors import BadData, DataError, FormatError, TcaError
from tca.formats import FormatRegistry
from tca.protocol import CLASSES, FLAG_EXT, client_config, pack_ext, pack_header, unpack_header
from tca.tools import procs

EXAMPLES = int(os.environ.get("TCA_FUZZ_EXAMPLES", "100"))
STRICT = os.environ.get("TCA_FUZZ_STRICT", "") not in ("", "0")
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=False, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large, HealthCheck.filter_too_much])
# Against central a broken call may cost its whole deadline: no shrinking there unless asked
# (TCA_FUZZ_SHRINK=1, or strict), so a failure is reported within the time budget.
SHRINK = STRICT or os.environ.get("TCA_FUZZ_SHRINK", "") not in ("", "0")
FUZZ_CENTRAL = settings(FUZZ, phases=[Phase.explicit, Phase.reuse, Phase.generate] + ([Phase.shrink] if SHRINK else []))
HANG_S = 5.0  # a pure function that runs longer than this on a small input hangs

# PROTOCOL.md §7, plus task_failed (§13). "error" (central's catch-all) is not a valid answer.
KNOWN_KINDS = frozenset({"unknown_message", "no_handler", "bad_data", "bad_request", "handler_failed",
                         "module_died", "timeout", "refused", "inconsistent", "parse_error", "not_found",
                         "blackboard", "task_failed", "denied"})


class Hang(BaseException):
    """Raised by the alarm inside code that took too long (BaseException: no `except
    Exception` in the code under test may swallow it)."""


def no_hang(what: str, seconds: float = HANG_S) -> Any:
    return procs.alarm(seconds, lambda: Hang(f"{what} did not return within {seconds} s"))


# =============================================================================================
# 1. the format parser
# =============================================================================================
FORMAT_TOKENS = ["{", "}", "[", "]", "<", ">", "*", ":", ",", " ", "int", "double", "string", "char",
                 "boolean", "ulong", "byte", "float", "enum", "x", "y", "n", "A", "B", "Point", "List",
                 "Len", "Nope", "1", "2", "3", "0", "01", "2147483647", "2147483648", "99999999999999999999",
                 "\t", "\n", "_", "é", "-", "#", "\x00"]


def _registry() -> FormatRegistry:
    reg = FormatRegistry()
    reg.define("Point", "{x: double, y: double}")
    reg.define("List", "{int, *List}")
    reg.define("Len", "uint")
    return reg


format_text = st.one_of(
    st.text(max_size=40),
    st.text(alphabet=string.printable, max_size=40),
    st.lists(st.sampled_from(FORMAT_TOKENS), max_size=30).map("".join),
    st.lists(st.sampled_from(FORMAT_TOKENS), max_size=30).map(" ".join),
)


@FUZZ
@given(text=format_text, data=st.binary(max_size=48))
def test_format_parser_random_text(text, data):
    with no_hang(f"parse({text!r})"):
        try:
            tree = parse(text)
        except FormatError as e:
            assert 0 <= e.position <= len(text), (text, e.position)
            tree = "bad"
        if tree != "bad":
            canon = canonical(tree)
            assert canonical(parse(canon)) == canon, (text, canon)
        reg = _registry()
        try:
            fmt = reg.compile(text)
        except FormatError:
            return
        try:
            reg2 = _registry()
            reg2.define("Fz", text)
        except FormatError:
            pass  # an empty text cannot be a named format
        for b in (data, b"", data[:1], data * 3):
            _decode_contract(fmt, b)


# =============================================================================================
# 2. the unmarshaller: random formats with matching values, then bytes and mutations
# =============================================================================================
INT_RANGES = {"byte": (-2**7, 2**7 - 1), "ubyte": (0, 2**8 - 1), "short": (-2**15, 2**15 - 1),
              "ushort": (0, 2**16 - 1), "int": (-2**31, 2**31 - 1), "uint": (0, 2**32 - 1),
              "long": (-2**63, 2**63 - 1), "ulong": (0, 2**64 - 1)}
LABELS = ["A", "B", "C", "enum", "int", "x_1", "Zz"]
FIELD_NAMES = ["a", "b", "c", "n", "m", "int", "enum", "x9", "p", "q", "r", "s"]


def _prim_value(draw: Any, name: str) -> Any:
    if name in INT_RANGES:
        lo, hi = INT_RANGES[name]
        return draw(st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0])))
    if name == "float":
        return draw(st.floats(width=32, allow_nan=False))
    if name == "double":
        return draw(st.floats(allow_nan=False))
    if name == "boolean":
        return draw(st.booleans())
    if name == "char":
        return draw(st.characters(max_codepoint=255))
    return draw(st.text(max_size=6))  # string


def _shape(maker: Any, dims: list[int]) -> Any:
    """A maker of nested lists of shape ``dims`` of ``maker``'s values."""
    if not dims:
        return maker
    inner = _shape(maker, dims[1:])
    return lambda draw: [inner(draw) for _ in range(dims[0])]


@st.composite
def format_maker(draw: Any, depth: int = 0) -> tuple[str, Any]:
    """A random format text and a maker: ``maker(draw)`` draws a value of it (as decode()
    returns it)."""
    kinds = ["prim"] * 3 + ["enum", "named"]
    if depth < 3:
        kinds += ["struct", "nstruct", "fixed", "pointer"]
    kind = draw(st.sampled_from(kinds))
    if kind == "prim":
        name = draw(st.sampled_from(sorted(INT_RANGES) + ["float", "double", "boolean", "char", "string"]))
        return name, lambda d: _prim_value(d, name)
    if kind == "enum":
        labels = draw(st.lists(st.sampled_from(LABELS), min_size=1, max_size=4, unique=True))
        return "{enum " + ", ".join(labels) + "}", lambda d: d(st.sampled_from(labels))
    if kind == "named":
        which = draw(st.sampled_from(["Point", "List", "Len"]))
        if which == "Point":
            return "Point", lambda d: {"x": _prim_value(d, "double"), "y": _prim_value(d, "double")}
        if which == "Len":
            return "Len", lambda d: _prim_value(d, "uint")

        def linked(d: Any) -> Any:
            value: Any = (_prim_value(d, "int"), None)
            for _ in range(d(st.integers(0, 3))):
                value = (_prim_value(d, "int"), value)
            return value
        return "List", linked
    if kind == "fixed":
        text, maker = draw(format_maker(depth + 1))
        dims = draw(st.lists(st.integers(1, 3), min_size=1, max_size=2))
        return f"[{text}:{','.join(map(str, dims))}]", _shape(maker, dims)
    if kind == "pointer":
        text, maker = draw(format_maker(depth + 1))
        if text.startswith("*"):
            return text, maker
        return "*" + text, lambda d: maker(d) if d(st.booleans()) else None
    # struct: positional or named; a variable array gets its length fields just before it
    named = kind == "nstruct"
    names = iter(draw(st.permutations(FIELD_NAMES)))
    texts: list[str] = []
    parts: list[tuple[str, Any]] = []  # (key, maker); a var array's maker takes the lengths
    for _ in range(draw(st.integers(1, 3))):
        if draw(st.booleans()) and depth < 3:  # a variable array, 1 or 2 dimensions
            refs, idx = [], []
            for _ in range(draw(st.integers(1, 2))):
                ltype = draw(st.sampled_from(["int", "ulong", "ubyte", "long", "Len"]))
                key = next(names)
                texts.append(f"{key}: {ltype}" if named else ltype)
                parts.append((key, "len"))
                idx.append(len(parts) - 1)
                refs.append(key if named and draw(st.booleans()) else str(len(texts)))
            etext, emaker = draw(format_maker(depth + 1))
            key = next(names)
            var = f"<{etext}:{','.join(refs)}>"
            texts.append(f"{key}: {var}" if named else var)
            parts.append((key, ("var", idx, emaker)))
        else:
            ftext, fmaker = draw(format_maker(depth + 1))
            key = next(names)
            texts.append(f"{key}: {ftext}" if named else ftext)
            parts.append((key, fmaker))

    def make(d: Any) -> Any:
        values: list[Any] = [None] * len(parts)
        for i, (_, mk) in enumerate(parts):
            if mk == "len":
                values[i] = d(st.integers(0, 2))
            elif isinstance(mk, tuple):
                _, idx, emaker = mk
                values[i] = _shape(emaker, [values[j] for j in idx])(d)
            else:
                values[i] = mk(d)
        return dict(zip([k for k, _ in parts], values)) if named else tuple(values)

    return "{" + ", ".join(texts) + "}", make


@st.composite
def typed(draw: Any) -> tuple[str, Any]:
    """A format text and a value of it."""
    text, maker = draw(format_maker())
    return text, maker(draw)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def _decode_contract(fmt: Any, data: bytes) -> Any:
    """decode() gives a value or DataError; check() agrees; a value re-encodes to ``data``."""
    with no_hang(f"{fmt!r}.decode({data[:40]!r})"):
        try:
            value = fmt.decode(data)
        except DataError as e:
            value, derr = None, e
        else:
            derr = None
        try:
            fmt.check(data)
            cerr = None
        except DataError as e:
            cerr = e
    if derr is not None:
        assert cerr is not None, f"check() accepts what decode() refuses: {fmt!r} {data!r}: {derr}"
        return None
    assert cerr is None, f"check() refuses what decode() accepts: {fmt!r} {data!r}: {cerr}"
    with no_hang(f"{fmt!r}.encode(...)"):
        again = fmt.encode(value)
    assert _same(fmt.decode(again), value), (fmt, data, value)
    return value


@st.composite
def mutated(draw: Any, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "set", "cut", "insert", "append", "drop", "len"]))
        i = draw(st.integers(0, max(0, len(b) - 1)))
        if op == "flip" and b:
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and b:
            b[i] = draw(st.sampled_from([0, 1, 2, 0x7F, 0x80, 0xFF]))
        elif op == "cut":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=4))
        elif op == "append":
            b += draw(st.binary(min_size=1, max_size=8))
        elif op == "drop" and b:
            del b[i]
        elif op == "len" and len(b) >= i + 4:  # a huge length where a length might be
            b[i:i + 4] = struct.pack("<I", draw(st.sampled_from([2**31 - 1, 2**32 - 1, 2**24, 65536])))
    return bytes(b)


@FUZZ
@given(tv=typed(), data=st.data())
def test_unmarshal_random_formats(tv, data):
    text, value = tv
    reg = _registry()
    fmt = reg.compile(text)
    with no_hang(f"encode for {text}"):
        raw = fmt.encode(value)
    assert _same(_decode_contract(fmt, raw), value), (text, value)
    for _ in range(6):
        _decode_contract(fmt, data.draw(mutated(raw)))
    _decode_contract(fmt, data.draw(st.binary(max_size=64)))


@FUZZ
@given(data=st.binary(max_size=200), text=st.sampled_from([
    "int", "string", "{int, <double:1>}", "{ulong, ulong, <string:1,2>}", "{n: long, xs: <*List:n>}",
    "List", "[boolean:3,2]", "{enum A, B}", "*Point", "{uint, [<char:1>:2]}".replace("[<char:1>:2]", "<char:1>"),
    "{byte, ubyte, short, ushort, <{enum A}:1,2,3,4>}", "{Len, <string:1>}",
]))
def test_unmarshal_random_bytes(data, text):
    _decode_contract(_registry().compile(text), data)


# =============================================================================================
# 3. the constraint-expression and filter parsers
# =============================================================================================
VALID_CONSTRAINTS = [
    "rover.speed <= 0.5", "0 <= hero.battery <= 1", "2*a.x + b.y - 3 >= c.z", "-(a - b) <= 2",
    "3*(a + 2*b) <= c/2", "x + y in [0, 10]", "x in [-inf, 3]", "end(g1) <= start(g2)",
    "end(g1) + 5 <= start(g2)", "start(g3) - end(g2) in [2, 10]", "end(g1) <= 30",
    'hero.door in {open, closed, "half open"}', "a.b-c == 1e3", "rover.leg.3.foot.z >= -0.25",
    "end(n1.achievement) <= start(n2.achievement)", "a < b", "1 <= 2", ".5*a + 1.e2 > b",
]
VALID_FILTERS = ["value < 0.2", "0 < value < 1", "value in {a, 'b', 3}", "value not in {1, 2}",
                 "not value", "value == null or value != 'x' and value >= -3", "(value)", "true",
                 'value == "q\\"uote"']
EXPR_ALPHABET = string.ascii_letters[:6] + string.digits[:4] + " ._-+*/()[]{},<>=!'\"\\\tinfe" + "é\x00"


@st.composite
def near_valid(draw: Any, pool: list[str]) -> str:
    s = draw(st.sampled_from(pool))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(s)))
        op = draw(st.sampled_from(["del", "ins", "dup", "swap", "cut", "rep"]))
        if op == "del":
            s = s[:i] + s[i + 1:]
        elif op == "ins":
            s = s[:i] + draw(st.sampled_from(list(EXPR_ALPHABET) + ["in", "inf", "start(", "end(", "not ",
                                                                      " and ", " or ", "1e308", "1e999"])) + s[i:]
        elif op == "dup":
            s = s[:i] + s[i:] + s[i:]
        elif op == "swap" and 0 < i < len(s):
            s = s[:i - 1] + s[i] + s[i - 1] + s[i + 1:]
        elif op == "cut":
            s = s[:i]
        elif op == "rep" and i < len(s):
            s = s[:i] + draw(st.sampled_from(list(EXPR_ALPHABET))) + s[i + 1:]
    return s


expr_text = st.one_of(st.text(max_size=40), st.text(alphabet=EXPR_ALPHABET, max_size=40),
                      near_valid(VALID_CONSTRAINTS), near_valid(VALID_FILTERS))


def _constraint_contract(text: str) -> None:
    with no_hang(f"parse_constraint({text!r})"):
        try:
            rows = parse_constraint(text)
        except ParseError as e:
            assert 0 <= e.position <= len(text), (text, e.position, str(e))
            return
    assert isinstance(rows, list) and rows, text
    assert all(isinstance(r, (Linear, Difference, Member)) for r in rows), (text, rows)


@FUZZ
@given(text=expr_text)
def test_constraint_parser_random_and_near_valid(text):
    _constraint_contract(text)


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=STRICT),
                      st.text(max_size=8))
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(
    st.text(max_size=6), c, max_size=4), max_leaves=10)


@FUZZ
@given(text=expr_text, values=st.lists(json_value, max_size=4))
def test_filter_parser_random_and_near_valid(text, values):
    with no_hang(f"parse_filter({text!r})"):
        try:
            pred = parse_filter(text)
        except ParseError as e:
            assert 0 <= e.position <= len(text), (text, e.position, str(e))
            return
        for v in values:
            assert pred(v) in (True, False)


def test_valid_expressions_parse():
    for text in VALID_CONSTRAINTS:
        assert parse_constraint(text), text
    for text in VALID_FILTERS:
        assert parse_filter(text)(0.1) in (True, False), text


# =============================================================================================
# 4. central's request decoding, against a real central
# =============================================================================================
MSG_NAMES = ["fz.q", "fz.i", "fz.b", "fz.g", "fz.c", "fz.e", "fz.p"]
CTL_OPS = ["ping", "describe", "modules", "register", "unregister"]
BB_OPS = ["set", "get", "delete", "constrain", "retract", "query", "bounds", "history", "constraints",
          "solve", "snapshot", "windows", "sql"]
TASK_OPS = ["tree", "node", "explain", "suspend", "resume", "kill", "fail", "constrain", "monitor",
            "fire", "reserve", "release", "stats", "wait"]
PROTECTED = {"fzh", "fzc"}  # the fuzz handler and client: never unregistered/reserved by the fuzz
op_name = st.from_regex(r"[A-Za-z_][A-Za-z0-9_.-]{0,10}", fullmatch=True)


def _op(draw: Any, ops: list[str]) -> str:
    """Mostly a real operation; sometimes any name."""
    return draw(st.sampled_from(ops)) if draw(st.integers(0, 9)) else draw(op_name)


def _fuzz_handler(module_factory: Any) -> Any:
    m = module_factory("fzh", capacity=4)
    m.define_format("List", "{int, *List}")

    @m.handler("fz.q", format="{n: int, xs: <double:n>, s: string}", reply_format="{n: int, xs: <double:n>, s: string}")
    def echo(x):
        return x

    @m.handler("fz.i", cls="inform", format="string")
    def inform(x):
        return None

    @m.handler("fz.b", cls="broadcast", format="int")
    def bcast(x):
        return None

    @m.handler("fz.g", cls="goal", format="int")
    def goal(x):
        return None

    @m.handler("fz.c", cls="command", format="{enum A, B}")
    def command(x):
        return None

    @m.handler("fz.e")
    def empty(x):
        return None

    @m.handler("fz.p", format="*List", reply_format="boolean")
    def plist(x):
        return x is None

    m.connect()
    return m


class Raw:
    """A bare zenoh client of central: sends what the SDK would never send (logged in as
    ``user`` for a secured central)."""

    def __init__(self, address: str, user: str | None = None, password: str | None = None) -> None:
        self.session = zenoh.open(client_config(address, user, password))
        self.violations: list[str] = []
        self.calls = 0

    def close(self) -> None:
        self.session.close()

    def call(self, key: str, payload: bytes, attachment: bytes | None = None,
             deadline: float = 3.0, known: str | None = None, may_drop: bool = False) -> Any:
        """One get: ("ok", body) or ("err", error doc); AssertionError if it breaks the
        contract (see the module docstring), unless ``known`` names a known bug. With
        ``may_drop`` (a key zenoh's ACL keeps this login off) no reply at all is allowed
        too: then None."""
        self.calls += 1
        t0 = time.monotonic()
        replies = list(self.session.get(key, payload=payload, attachment=attachment, timeout=deadline + 1.0,
                                        consolidation=zenoh.ConsolidationMode.NONE))
        elapsed = time.monotonic() - t0
        problem = None
        if not replies and may_drop:
            return None
        if len(replies) != 1:
            problem = f"{len(replies)} replies"
        elif elapsed > deadline:
            problem = f"answered after {elapsed:.2f} s (deadline {deadline} s)"
        elif replies[0].err is not None:
            raw = replies[0].err.payload.to_bytes()
            try:
                doc = json.loads(raw)
            except ValueError:
                doc = None
            if not isinstance(doc, dict) or doc.get("kind") not in KNOWN_KINDS or \
                    not isinstance(doc.get("message"), str) or not doc["message"]:
                problem = f"untyped error reply {raw[:300]!r}"
        if problem is not None:
            if known is not None and not STRICT:
                return None  # a known bug (see the test_known_* tests)
            self.violations.append(problem)
            raise AssertionError(f"{problem}: get {key} payload={payload!r} attachment={attachment!r}")
        r = replies[0]
        return ("ok", r.ok.payload.to_bytes()) if r.ok is not None else ("err", json.loads(r.err.payload.to_bytes()))

    def assert_clean(self) -> None:
        assert not self.violations, f"{len(self.violations)} of {self.calls} calls broke the contract: " + \
            "; ".join(self.violations[:5])


@pytest.fixture
def fuzz_central(central, module_factory):
    """A real central with the fuzz handler module connected, a raw client, and at the end
    the check that central still routes a normal query and is alive."""
    handler = _fuzz_handler(module_factory)
    raw = Raw(central.address)
    try:
        yield central, raw, handler
        client = module_factory("fzc", timeout=5.0)
        client.connect()
        x = {"n": 2, "xs": [1.5, -2.0], "s": "still here"}
        assert client.query("fz.q", x) == x
        assert client.query("fz.p", None) is True
        assert procs.ping(central.address, timeout=2.0) is not None
        assert central.proc.poll() is None, "central exited"
        raw.assert_clean()
    finally:
        raw.close()


def _body(draw: Any, structured: Any) -> bytes:
    """A request body: a structured JSON request, any JSON, garbage, or a mutated request."""
    kind = draw(st.sampled_from(["structured"] * 6 + ["json", "bytes", "mutated", "empty"]))
    if kind == "structured":
        return json.dumps(draw(structured)).encode()
    if kind == "json":
        return json.dumps(draw(json_value)).encode()
    if kind == "bytes":
        return draw(st.binary(max_size=64))
    if kind == "mutated":
        return draw(mutated(json.dumps(draw(structured)).encode()))
    return b""


# --- msg ---------------------------------------------------------------------------------------
@st.composite
def msg_request(draw: Any) -> tuple[str, bytes, bytes | None, str | None]:
    name = draw(st.sampled_from(MSG_NAMES + ["nosuch"]) | op_name)
    hname = name if draw(st.integers(0, 5)) else draw(st.sampled_from(MSG_NAMES) | op_name)
    known = None
    if draw(st.integers(0, 6)) == 0:
        att = draw(st.binary(max_size=40))
    else:
        flags = draw(st.sampled_from([0, 0, 1, FLAG_EXT, 0x10, 0xFFFF]) | st.integers(0, 0xFFFF))
        sender = draw(st.sampled_from([b"fzr", b""]) | st.binary(max_size=12) | st.text(max_size=8).map(str.encode))
        timeout_ms = draw(st.sampled_from([0, 1, 50, 2000]) | st.integers(0, 3000))
        att = pack_header(draw(st.integers(0, 255) | st.sampled_from(sorted(CLASSES.values()))),
                          draw(st.integers(0, 2**64 - 1)), sender[:255], hname.encode()[:255],
                          parent=draw(st.sampled_from([0, 0, 0, 1, MAX_PARENT]) | st.integers(0, MAX_PARENT)),
                          timeout_ms=timeout_ms, flags=flags)
        if flags & FLAG_EXT and draw(st.booleans()):
            ext = draw(st.fixed_dictionaries({}, optional={
                "label": st.text(max_size=6) | json_value,
                "constraints": st.lists(st.sampled_from(VALID_CONSTRAINTS) | st.text(max_size=12), max_size=3)
                | json_value,
                "cleanup": st.fixed_dictionaries({"name": st.sampled_from(MSG_NAMES), "data": json_value})}))
            att += pack_ext(ext) if draw(st.integers(0, 4)) else draw(st.binary(max_size=12))
    payload = draw(st.one_of(st.binary(max_size=48), st.sampled_from(
        [b"", struct.pack("<i", 7), struct.pack("<I", 1), b"\x01" + struct.pack("<iB", 5, 0),
         struct.pack("<i", 2) + struct.pack("<dd", 1.0, 2.0) + struct.pack("<I", 1) + b"x"])))
    if draw(st.booleans()):
        payload = draw(mutated(payload))
    return name, payload, att, known


def _sender_of(att: bytes | None) -> str:
    """The key chunk to send a fuzzed message under: its header's sender when that is a
    usable key chunk (else central answers the mismatch as denied, also a typed answer)."""
    try:
        sender = unpack_header(att or b"").sender
    except (ValueError, UnicodeDecodeError):
        return "fzr"
    return sender if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.\-]{0,127}", sender) else "fzr"


def _module_of(body: bytes) -> str:
    """The key chunk for a fuzzed control request: the module it names, when usable."""
    try:
        doc = json.loads(body)
    except (ValueError, RecursionError):
        return "fzr"
    name = doc.get("module") if isinstance(doc, dict) else None
    return name if isinstance(name, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.\-]{0,127}", name) else "fzr"


MAX_PARENT = 2**64 - 1  # (K9, fixed: a parent >= 2**63 killed central's log writer)
CLASSES_OF = {"fz.q": "query", "fz.i": "inform", "fz.b": "broadcast", "fz.g": "goal", "fz.c": "command",
              "fz.e": "query", "fz.p": "query"}


@FUZZ_CENTRAL
@given(reqs=st.lists(msg_request(), min_size=1, max_size=8))
def _msg_property(fz, reqs):
    central, raw, _ = fz
    for name, payload, att, known in reqs:
        raw.call(f"tca/central/by/{_sender_of(att)}/msg/{name}", payload, att, deadline=4.0, known=known)


def test_central_msg_decoding(fuzz_central):
    _msg_property(fuzz_central)


# --- ctl -----------------------------------------------------------------------------------------
module_name = st.from_regex(r"fz[a-z0-9]{1,4}", fullmatch=True).filter(lambda n: n not in PROTECTED)
fmt_value = format_text


@st.composite
def register_body(draw: Any) -> dict[str, Any]:
    typed_json = json_value  # (K4, fixed: wrongly typed fields got no answer)
    req: dict[str, Any] = {"module": draw(module_name | json_value),
                           "instance": draw(st.text(max_size=6))}
    opt = draw(st.fixed_dictionaries({}, optional={
        "protocol": st.sampled_from([1, 1, 2, "1", None]),
        "pid": st.integers(-2**70, 2**70) | st.sampled_from(["x", None, 1.5]),
        "lang": st.text(max_size=5),
        "formats": st.dictionaries(st.sampled_from(["A", "B", "List", "int", "bad name"]) | op_name, fmt_value,
                                   max_size=3) | typed_json,
        "resources": st.lists(st.fixed_dictionaries({"name": op_name | st.sampled_from(["fzh"])}, optional={
            "capacity": st.integers(-3, 2**70) | st.sampled_from(["2", None, 1.5]) | (
                st.floats(allow_nan=STRICT))}), max_size=3) | typed_json,
        "messages": st.lists(st.fixed_dictionaries({"name": st.sampled_from(MSG_NAMES + ["fz.new", "tca.decide.fzh"])
                                                    | op_name | st.text(max_size=6)}, optional={
            "class": st.sampled_from(list(CLASSES)) | st.text(max_size=6),
            "format": fmt_value | st.sampled_from(["int", "{enum A, B}", "*List"]),
            "reply_format": fmt_value | st.sampled_from(["boolean", "string"]),
            "handle": st.booleans() | json_value, "resource": op_name | json_value}), max_size=3) | typed_json,
    }))
    req.update(opt)
    return req


@st.composite
def ctl_request(draw: Any) -> tuple[str, bytes, str | None]:
    op = _op(draw, CTL_OPS)
    structured = {
        "register": register_body(),
        "describe": st.fixed_dictionaries({"name": st.sampled_from(MSG_NAMES) | json_value}),
        "unregister": st.fixed_dictionaries({"module": module_name | st.integers(), "instance": json_value}),
    }.get(op, st.fixed_dictionaries({}))
    body = _body(draw, structured)
    known = None
    if op == "unregister" and any(p.encode() in body for p in PROTECTED):
        body = b"{}"
    return op, body, known


@FUZZ_CENTRAL
@given(reqs=st.lists(ctl_request(), min_size=1, max_size=6))
def _ctl_property(fz, reqs):
    central, raw, _ = fz
    for op, body, known in reqs:
        raw.call(f"tca/central/by/{_module_of(body)}/ctl/{op}", body, deadline=3.0, known=known)


def test_central_ctl_decoding(fuzz_central):
    _ctl_property(fuzz_central)


# --- bb --------------------------------------------------------------------------------------------
bb_key = st.from_regex(r"fz(\.[a-z0-9_-]{1,4}){0,3}", fullmatch=True) | st.text(max_size=10)
SQLS = ["SELECT 1", "SELECT * FROM facts", "SELECT count(*) FROM facts WHERE key LIKE 'fz%'",
        "DELETE FROM facts", "SELECT * FROM nosuch", "PRAGMA table_info(facts)", "SELECT ?", "select 1; select 2"]


@st.composite
def bb_request(draw: Any) -> tuple[str, bytes, str | None]:
    op = _op(draw, BB_OPS)
    key = {"key": bb_key}
    expr = st.sampled_from(VALID_CONSTRAINTS) | near_valid(VALID_CONSTRAINTS)
    structured = {
        "set": st.fixed_dictionaries(dict(key, value=json_value), optional={"format": st.none() | format_text}),
        "get": st.fixed_dictionaries(key, optional={"as_of": st.floats(allow_nan=False) | st.none()}),
        "delete": st.fixed_dictionaries(key), "bounds": st.fixed_dictionaries(key),
        "history": st.fixed_dictionaries(key),
        "constrain": st.fixed_dictionaries({"expr": expr}, optional={
            "soft": st.none() | st.floats(0, 10), "id": st.none() | st.text(max_size=4),
            "expiry": st.none() | st.floats(allow_nan=False)}),
        "retract": st.fixed_dictionaries({"id": st.sampled_from(["c1", "c2", "nosuch"]) | json_value}),
        "query": st.fixed_dictionaries({"pattern": st.sampled_from(["**", "fz.*", "fz.**", "*"]) | bb_key},
                                       optional={"where": st.sampled_from(VALID_FILTERS) | near_valid(VALID_FILTERS)}),
        "snapshot": st.fixed_dictionaries({}, optional={"as_of": st.floats(allow_nan=False) | st.none()}),
        "sql": st.fixed_dictionaries({"sql": st.sampled_from(SQLS) | near_valid(SQLS)}),
    }.get(op, st.fixed_dictionaries({}))
    body = _body(draw, structured)
    return op, body, None


@FUZZ_CENTRAL
@given(reqs=st.lists(bb_request(), min_size=1, max_size=6))
def _bb_property(fz, reqs):
    central, raw, _ = fz
    for op, body, known in reqs:
        raw.call(f"tca/central/by/fzr/bb/{op}", body, deadline=10.0 if op == "solve" else 4.0, known=known)


def test_central_bb_decoding(fuzz_central):
    _bb_property(fuzz_central)


# --- task ----------------------------------------------------------------------------------------
node_ref = st.integers(-2, 40) | st.sampled_from(["n1", "n2", "g1", "nosuch", ""]) | json_value


@st.composite
def task_request(draw: Any) -> tuple[str, bytes, str | None]:
    op = _op(draw, TASK_OPS)
    mod = {"_module": st.sampled_from(["fzr", "x"])}
    cond = st.fixed_dictionaries({}, optional={"query": st.sampled_from(["fz.p", "fz.q", "nosuch"]),
                                               "expr": expr_text, "data": json_value})
    action = st.fixed_dictionaries({}, optional={"class": st.sampled_from(["goal", "command", "inform", "query"]),
                                                 "name": st.sampled_from(MSG_NAMES + ["nosuch"]), "data": json_value})
    structured = {
        "monitor": st.fixed_dictionaries(dict(mod, kind=st.sampled_from(["point", "interval", "expr", "demon", "x"])),
                                         optional={"condition": cond | json_value,  # (K6, fixed)
                                                   "action": action | json_value,
                                                   "period": st.floats(0.2, 5) | json_value,
                                                   "max_fires": st.integers(1, 3), "duration": st.floats(0.1, 2),
                                                   "parent": st.integers(0, 3), "label": st.text(max_size=4)}),
        "reserve": st.fixed_dictionaries(dict(mod, resource=op_name.filter(lambda r: r not in PROTECTED))),
        "release": st.fixed_dictionaries(dict(mod, resource=op_name)),
        "constrain": st.fixed_dictionaries(dict(mod, node=node_ref, expr=expr_text)),
        "fire": st.fixed_dictionaries(dict(mod, monitor=node_ref), optional={"data": json_value}),
        "fail": st.fixed_dictionaries(dict(mod, node=node_ref), optional={"reason": json_value, "data": json_value}),
        # wait is held until the node ends: only on nodes that do not exist
        "wait": st.fixed_dictionaries(dict(mod, node=st.integers(10**6, 10**9) | st.sampled_from(["nosuch"]))),
    }.get(op, st.fixed_dictionaries(dict(mod), optional={"node": node_ref, "all": st.booleans()}))
    body = _body(draw, structured)
    if op == "wait":  # held until the node ends: only ever on nodes that do not exist
        body = json.dumps(draw(structured)).encode()
    if op == "reserve" and any(p.encode() in body for p in PROTECTED):
        body = b"{}"
    return op, body, None


@FUZZ_CENTRAL
@given(reqs=st.lists(task_request(), min_size=1, max_size=6))
def _task_property(fz, reqs):
    central, raw, _ = fz
    for op, body, known in reqs:
        raw.call(f"tca/central/by/fzr/task/{op}", body, deadline=4.0, known=known)


def test_central_task_decoding(fuzz_central):
    _task_property(fuzz_central)


# =============================================================================================
# 5. oversized payloads and full queues (the limits of router/central.py)
# =============================================================================================
def test_oversized_payload_refused_by_central_and_sdk(tmp_path):
    from tca.sdk import Module

    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    c = procs.start_central(port, tmp_path / "c.db", log=tmp_path / "c.log", env={"TCA_MAX_PAYLOAD": "4096"})
    raw = Raw(address)
    try:
        with Module("big", connect=address, max_payload=1 << 30) as m:  # this SDK would send it
            @m.handler("big.echo", format="string", reply_format="string")
            def echo(s):
                return s
            assert m.query("big.echo", "x" * 3000) == "x" * 3000
            with pytest.raises(BadData, match=r"over the limit of 4096 bytes"):
                m.query("big.echo", "x" * 5000)
            for key in ("tca/central/ctl/ping", "tca/central/by/fzr/bb/set", "tca/central/by/fzr/task/tree",
                        "tca/central/by/fzr/msg/big.echo"):
                out = raw.call(key, b"{" + b" " * 5000 + b"}")
                assert out[0] == "err" and out[1]["kind"] == "bad_data" and "4096" in out[1]["message"], (key, out)
            m.max_payload = 4096  # the SDK's own limit: refused before sending
            with pytest.raises(DataError, match="over the limit"):
                m.query("big.echo", "x" * 5000)
            with pytest.raises(DataError, match="over the limit"):
                m._ctl("ping", {"pad": "x" * 5000})
            assert m.query("big.echo", "ok") == "ok"
        raw.assert_clean()
    finally:
        raw.close()
        procs.stop(c)
        procs.close_probes()


def test_full_queue_refused_with_backpressure(tmp_path):
    from tca.errors import Refused
    from tca.sdk import Module

    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    c = procs.start_central(port, tmp_path / "c.db", log=tmp_path / "c.log", env={"TCA_MAX_QUEUE": "5"})
    try:
        with Module("slowpoke", connect=address) as h, Module("pusher", connect=address) as m:
            import threading
            gate = threading.Event()

            @h.handler("sp.wait", format="int", reply_format="int")
            def wait(i):
                gate.wait(10)
                return i

            @h.handler("sp.note", cls="inform", format="int")
            def note(i):
                gate.wait(10)

            pend = [m.query_async("sp.wait", i, timeout=10) for i in range(6)]  # 1 running + 5 queued
            procs.wait_for(lambda: m.modules()["resources"] and any(
                r["queued"] == 5 for r in m.modules()["resources"]), 5, "5 queued")
            with pytest.raises(Refused, match=r"resource 'slowpoke' queue is full \(5 waiting\)"):
                m.query("sp.wait", 99, timeout=5)
            with pytest.raises(Refused, match=r"queue is full \(5 waiting\)"):
                m.inform("sp.note", 1)
            gate.set()
            assert [p.result(10) for p in pend] == list(range(6))  # none lost
            assert m.query("sp.wait", 7) == 7  # room again
            res = next(r for r in m.modules()["resources"] if r["name"] == "slowpoke")
            assert res["refused"] >= 1 and res["queued"] == 0
            # the blackboard's request queue is bounded too: hold its thread with a slow read
            # (one that sql()'s own time limit, 0.5 s, stops if it is not done by then)
            slow = m.bb._req_async("sql", {"sql": "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x+1 "
                                                  "FROM c LIMIT 50000000) SELECT count(*) AS n FROM c"},
                                 lambda doc: doc)  # the reply as it comes
            time.sleep(0.05)
            writes = [m.bb.set(f"bp.k{i}", i, wait=False) for i in range(40)]
            outcomes = []
            for p in writes:
                try:
                    outcomes.append(p.result(20).value)
                except Refused as e:
                    assert "the blackboard queue is full" in str(e), e
                    outcomes.append("refused")
            with pytest.raises(TcaError, match="limit"):
                slow.result(30)
            assert "refused" in outcomes and any(o != "refused" for o in outcomes), outcomes
            for i, o in enumerate(outcomes):  # what was accepted was written
                if o != "refused":
                    assert o == i and m.bb.get(f"bp.k{i}").value == i
    finally:
        procs.stop(c)
        procs.close_probes()


# =============================================================================================
# 6. known bugs found by this file: each a strict xfail with its failing input (an XPASS
#    means it was fixed: drop the marker, and the avoidance in the generators above)
# =============================================================================================
def _bug(reason: str) -> Any:
    return pytest.mark.xfail(strict=True, reason="BUG: " + reason)


# fixed (was K1: check() accepted a variable array whose dimensions describe more than 2**20
# empty lists, which decode() refuses): kept as a regression test
def test_known_check_accepts_what_decode_refuses():
    fmt = FormatRegistry().compile("{int, int, <byte:1,2>}")
    data = struct.pack("<ii", 2**24, 0)  # dims (16777216, 0): no element, 2**24 empty lists
    with pytest.raises(DataError):
        fmt.decode(data)
    with pytest.raises(DataError):
        fmt.check(data)


DEEP_FORMATS = {
    "var arrays 22 deep (SyntaxError: too many statically nested blocks)": "{int, <" * 22 + "int" + ":1>}" * 22,
    "pointers to structs 99 deep (IndentationError)": "*{" * 99 + "int" + "}" * 99,
    "structs 200 deep (SyntaxError: too many nested parentheses)": "{" * 200 + "int" + "}" * 200,
    "fixed arrays 331 deep (RecursionError)": "[" * 331 + "int" + ":1]" * 331,
}


# fixed (was K2): kept as a regression test
def test_known_deep_format_breaks_compiler():
    broken = []
    for what, text in DEEP_FORMATS.items():
        try:
            FormatRegistry().compile(text)
        except FormatError:
            pass
        except BaseException as e:  # noqa: BLE001
            broken.append(f"{what}: {type(e).__name__}")
    assert not broken, broken


DEEP_EXPRESSIONS = {
    "parse_constraint: 253 nested parentheses": (parse_constraint, "(" * 253 + "a" + ")" * 253 + " <= 1"),
    "parse_constraint: 995 unary minus": (parse_constraint, "-" * 995 + "a <= 1"),
    "parse_filter: 995 not": (parse_filter, "not " * 995 + "value"),
    "parse_filter: 204 nested parentheses": (parse_filter, "(" * 204 + "value" + ")" * 204),
}


# fixed (was K3): kept as a regression test
def test_known_deep_expression_breaks_parser():
    broken = []
    for what, (fn, text) in DEEP_EXPRESSIONS.items():
        try:
            fn(text)
        except ParseError:
            pass
        except BaseException as e:  # noqa: BLE001
            broken.append(f"{what}: {type(e).__name__}")
    assert not broken, broken


@pytest.fixture(scope="module")
def shared_central(tmp_path_factory):
    """One central (and the fuzz handler) for the known-bug tests that share it."""
    from tca.sdk import Module

    tmp = tmp_path_factory.mktemp("fuzz-known")
    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    proc = procs.start_central(port, tmp / "c.db", log=tmp / "c.log")
    made: list[Any] = []

    def factory(name: str, **kw: Any) -> Any:
        m = Module(name, connect=address, **kw)
        made.append(m)
        return m

    _fuzz_handler(factory)
    raw = Raw(address)
    try:
        yield address, raw
    finally:
        raw.close()
        for m in made:
            m.close()
        procs.stop(proc)
        procs.close_probes()


def _unanswered(raw: Raw, cases: dict[str, tuple[str, bytes, bytes | None]], deadline: float = 2.0) -> list[str]:
    broken = []
    for what, (key, payload, att) in cases.items():
        try:
            raw.call(key, payload, att, deadline=deadline)
        except AssertionError as e:
            broken.append(f"{what}: {str(e).split(':')[0]}")
    raw.violations.clear()
    return broken


# fixed (was K4): kept as a regression test
def test_known_ctl_requests_without_answer(shared_central):
    address, raw = shared_central
    reg = "tca/central/by/{}/ctl/register"
    broken = _unanswered(raw, {
        "formats is not an object (AttributeError)": (reg.format("k4a"), b'{"module": "k4a", "instance": "i", "formats": true}', None),
        "messages is a string (AttributeError)": (reg.format("k4b"), b'{"module": "k4b", "instance": "i", "messages": "ab"}', None),
        "a message spec is not an object": (reg.format("k4c"), b'{"module": "k4c", "instance": "i", "messages": [1]}', None),
        "pid 1e400 (OverflowError)": (reg.format("k4d"), b'{"module": "k4d", "instance": "i", "pid": 1e400}', None),
        "capacity Infinity (OverflowError)": (reg.format("k4e"), b'{"module": "k4e", "instance": "i", "resources": '
                                                   b'[{"name": "k4e", "capacity": Infinity}]}', None),
        "a format nested 200 deep (K2)": (reg.format("k4f"), json.dumps({"module": "k4f", "instance": "i", "formats": {
            "Deep": "{" * 200 + "int" + "}" * 200}}).encode(), None),
        "JSON nested 2000 deep (RecursionError)": ("tca/central/ctl/ping", b'{"a":' * 2000 + b"1" + b"}" * 2000, None),
    })
    assert not broken, broken


# fixed (was K5): kept as a regression test
def test_known_header_name_differs_from_key(shared_central):
    address, raw = shared_central
    att = pack_header(CLASSES["query"], 1, b"fzr", b"fz.e", timeout_ms=1000)
    out = raw.call("tca/central/by/fzr/msg/fz.q", b"", att, deadline=2.0)  # should be bad_request (or routed + answered)
    assert out is not None


# fixed (was K6): kept as a regression test
def test_known_task_requests_without_answer(shared_central):
    address, raw = shared_central
    mon = "tca/central/by/fzr/task/monitor"

    def goal(ext: bytes) -> tuple[str, bytes, bytes]:
        att = pack_header(CLASSES["goal"], 1, b"fzr", b"fz.g", timeout_ms=1000, flags=FLAG_EXT)
        return "tca/central/by/fzr/msg/fz.g", struct.pack("<i", 1), att + struct.pack("<I", len(ext)) + ext

    broken = _unanswered(raw, {
        "monitor action is a string": (mon, b'{"kind": "point", "action": "x"}', None),
        "monitor condition is a string": (mon, b'{"kind": "point", "condition": "x", '
                                               b'"action": {"name": "fz.i", "class": "inform"}}', None),
        "JSON nested 2000 deep": ("tca/central/by/fzr/task/tree", b"[" * 2000 + b"]" * 2000, None),
        "goal extension is a JSON list": goal(b"[1]"),
        "goal label is a list": goal(b'{"label": [1]}'),
        "goal constraints is a number": goal(b'{"constraints": 5}'),
    }, deadline=0.5)
    assert not broken, broken


# fixed (was K7): kept as a regression test
def test_known_bb_untyped_errors(shared_central):
    address, raw = shared_central
    broken = _unanswered(raw, {
        "JSON nested 2000 deep": ("tca/central/by/fzr/bb/set", b"[" * 2000 + b"]" * 2000, None),
        "a filter with 995 'not'": ("tca/central/by/fzr/bb/query", json.dumps(
            {"pattern": "**", "where": "not " * 995 + "value"}).encode(), None),
        "a constraint with 300 nested parentheses": ("tca/central/by/fzr/bb/constrain", json.dumps(
            {"expr": "(" * 300 + "a" + ")" * 300 + " <= 1"}).encode(), None),
    })
    assert not broken, broken


# fixed (was K8): kept as a regression test
def test_known_sql_without_time_limit(central):
    raw = Raw(central.address)
    try:
        endless = b'{"sql": "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x+1 FROM c) SELECT count(*) FROM c"}'
        broken = _unanswered(raw, {
            "recursive CTE": ("tca/central/by/fzr/bb/sql", endless, None),
            "a get after it": ("tca/central/by/fzr/bb/get", b'{"key": "a"}', None),
        }, deadline=1.0)
        assert not broken, broken
    finally:
        raw.close()


# fixed (was K9): kept as a regression test
def test_known_huge_parent_kills_log_writer(central, module_factory):
    from tca.router.msglog import read_log

    _fuzz_handler(module_factory)
    raw = Raw(central.address)
    try:
        good = pack_header(CLASSES["query"], 1, b"fzr", b"fz.e", timeout_ms=1000)
        bad = pack_header(CLASSES["query"], 2, b"fzr", b"fz.e", parent=2**63, timeout_ms=1000)
        for att in (good, bad):  # in one flush of the log writer (every 0.2 s)
            assert raw.call("tca/central/by/fzr/msg/fz.e", b"", att)[0] == "ok"
        time.sleep(0.6)
        broken = _unanswered(raw, {"a blackboard write after it": (
            "tca/central/by/fzr/bb/set", b'{"key": "fz.after", "value": 1}', None)}, deadline=3.0)
        later = pack_header(CLASSES["query"], 3, b"fzlater", b"fz.e", timeout_ms=1000)
        raw.call("tca/central/by/fzlater/msg/fz.e", b"", later)
        time.sleep(0.6)
        if not any(r["sender"] == "fzlater" for r in read_log(str(central.db), msg="fz.e")):
            broken.append("a message sent after it was never logged (the log writer thread is dead)")
        assert not broken, broken
    finally:
        raw.close()


# fixed (was K11): kept as a regression test
def test_known_sdk_header_fields_out_of_range():
    from tca.protocol import header_tail, key_msg
    from tca.sdk import MessageInfo, Module

    m = Module("fzsdk")  # never connected: the header is packed before anything is sent
    m._info["fz.e"] = MessageInfo("query", None, None, key_msg("fzsdk", "fz.e"), header_tail(b"fzsdk", b"fz.e"),
                                   CLASSES["query"])
    broken = []
    for what, kw in {"timeout 5e6 s": {"timeout": 5e6}, "parent -1": {"parent": -1},
                     "parent 2**64": {"parent": 2**64}}.items():
        try:
            m._send("fz.e", None, kw.get("timeout"), kw.get("parent", 0), "query")
        except TcaError:
            pass
        except Exception as e:  # noqa: BLE001
            broken.append(f"{what}: {type(e).__name__}: {e}")
    assert not broken, broken


# =============================================================================================
# 7. identity paths, against a secured central (PROTOCOL.md §2, §14): by/<module> key chunks
#    against header senders, session tokens, registration nonces and proofs, challenge floods.
#    On top of the contract of section 4 (one typed answer, in time): a get on a key the
#    login may not use gets no answer (zenoh's ACL) or ``denied``; a message whose header
#    names another sender than its key is ``denied``; a bb/task/unregister request without
#    the key's module's own live token is ``denied``; a registration is ok only with a fresh
#    nonce of that name and the login's proof, else ``denied``.
# =============================================================================================
ID_NAMES = {"fuzz": "fz*", "other": "ot*"}  # login -> the module names it may run as
ID_PROTECTED = {"fzh", "fzc", "otm"}        # registered by the fixture: never unregistered by the fuzz
ID_MSGS = {"fz.q": struct.pack("<i", 1) + struct.pack("<d", 1.5) + struct.pack("<I", 1) + b"x",
           "fz.i": struct.pack("<I", 2) + b"hi", "fz.b": struct.pack("<i", 7), "fz.e": b"",
           "fz.g": struct.pack("<i", 1)}


def _permitted(chunk: str) -> bool:
    """Whether login ``fuzz`` may use the key chunk ``by/<chunk>`` (its names: fz*)."""
    return chunk.startswith("fz")


class SecuredFuzz:
    """A secured central for the identity fuzz. Login ``fuzz`` runs as ``fz*`` (``raw`` is
    logged in as fuzz), login ``other`` as ``ot*``. Tokens: the fuzz handler ``fzh``'s (good
    on by/fzh only), ``otm``'s (login other), ``fzgone``'s (registered, then left: stale)."""

    def __init__(self, tmp: Any) -> None:
        import secrets

        self.pw = {u: secrets.token_hex(8) for u in ID_NAMES}
        self.config = tmp / "tca.toml"
        self.config.write_text("[access]\n" + "".join(
            f'[access.modules.{u}]\npassword = "{self.pw[u]}"\nnames = ["{n}"]\nbb_write = ["{n[:2]}.**"]\n'
            f'messages = ["{n}"]\nresources = ["{n}"]\n' for u, n in ID_NAMES.items()))
        self.port = procs.free_port()
        self.address = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp / "c.db"
        self.log = tmp / "c.log"
        self.proc: Any = None
        self.made: list[Any] = []
        self.tokens: dict[str, str] = {}
        self.raw: Raw | None = None

    def module(self, name: str, user: str = "fuzz", **kw: Any) -> Any:
        from tca.sdk import Module

        m = Module(name, connect=self.address, user=user, password=self.pw[user], timeout=5.0, **kw)
        self.made.append(m)
        return m

    def start(self) -> "SecuredFuzz":
        old = {k: os.environ.get(k) for k in ("TCA_USER", "TCA_PASSWORD")}
        os.environ["TCA_USER"], os.environ["TCA_PASSWORD"] = "fuzz", self.pw["fuzz"]  # start_central's ping
        try:
            self.proc = procs.start_central(self.port, self.db, log=self.log, extra=["--config", str(self.config)])
        finally:
            procs.close_probes()
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self.handler = _fuzz_handler(lambda name, **kw: self.module(name, **kw))
        self.tokens["fzh"] = self.handler._token
        self.tokens["otm"] = self.module("otm", user="other").connect()._token
        gone = self.module("fzgone").connect()
        self.tokens["fzgone"] = gone._token
        gone.close()
        self.raw = Raw(self.address, "fuzz", self.pw["fuzz"])
        procs.wait_for(lambda: not self._listed("fzgone"), 10, "fzgone to be gone")
        return self

    def _listed(self, name: str) -> bool:
        out = self.raw.call("tca/central/ctl/modules", b"{}")
        return any(m["name"] == name for m in json.loads(out[1])["modules"])

    def stop(self) -> None:
        if self.raw is not None:
            self.raw.close()
        for m in self.made:
            m.close()
        if self.proc is not None:
            procs.stop(self.proc)
        procs.close_probes()


@pytest.fixture
def secured_fuzz(tmp_path):
    """The secured central, and at the end the check that it still routes a normal query
    (from a module logged in as fuzz), answers a ping and is alive."""
    fz = SecuredFuzz(tmp_path)
    try:
        fz.start()
        yield fz
        client = fz.module("fzc").connect()
        x = {"n": 2, "xs": [1.5, -2.0], "s": "still here"}
        assert client.query("fz.q", x) == x
        assert client.bb.set("fz.after", 1).writer == "fzc"
        out = fz.raw.call("tca/central/ctl/ping", b"{}", deadline=2.0)
        assert out[0] == "ok", out
        assert fz.proc.poll() is None, "central exited"
        fz.raw.assert_clean()
    finally:
        fz.stop()


@st.composite
def id_chunk(draw: Any) -> str:
    """A key chunk: mostly one the fuzz login may use (fz*), sometimes one it may not."""
    if draw(st.integers(0, 4)):
        return draw(st.sampled_from(["fzh", "fzr", "fzc", "fzgone", "fz"]) |
                    st.from_regex(r"fz[a-z0-9_-]{1,6}", fullmatch=True))
    return draw(st.sampled_from(["otm", "otx", "operator", "battery", "f"]) | op_name)


def _utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


@st.composite
def id_msg_request(draw: Any) -> tuple[str, str, bytes, str, bytes, bytes]:
    chunk = draw(id_chunk())
    name = draw(st.sampled_from(sorted(ID_MSGS)))
    how = draw(st.sampled_from(["same", "same", "chunk", "chunk", "text", "bytes"]))
    sender = {"same": lambda: chunk.encode(), "chunk": lambda: draw(id_chunk()).encode(),
              "text": lambda: draw(st.text(max_size=8)).encode()[:255],
              "bytes": lambda: draw(st.binary(max_size=12))}[how]()
    hname = name if draw(st.integers(0, 5)) else draw(st.sampled_from(MSG_NAMES))
    att = pack_header(CLASSES[CLASSES_OF[name]], draw(st.integers(0, 2**64 - 1)), sender, hname.encode(),
                      timeout_ms=draw(st.sampled_from([0, 1, 2000])))
    payload = ID_MSGS[name] if draw(st.integers(0, 4)) else draw(st.binary(max_size=16))
    return chunk, name, sender, hname, att, payload


@FUZZ_CENTRAL
@given(reqs=st.lists(id_msg_request(), min_size=1, max_size=8))
def _id_msg_property(fz, reqs):
    raw = fz.raw
    for chunk, name, sender, hname, att, payload in reqs:
        key = f"tca/central/by/{chunk}/msg/{name}"
        out = raw.call(key, payload, att, deadline=4.0, may_drop=not _permitted(chunk))
        what = f"message {name} on by/{chunk} with header sender {sender!r}, name {hname!r}: {out!r}"
        if not _permitted(chunk):
            assert out is None or (out[0] == "err" and out[1]["kind"] == "denied"), what
        elif hname == name and sender != chunk.encode() and _utf8(sender):
            assert out[0] == "err" and out[1]["kind"] == "denied", what
        elif hname != name and sender == chunk.encode():
            assert out[0] == "err" and out[1]["kind"] == "bad_request", what


def test_identity_key_chunk_vs_header_sender(secured_fuzz):
    _id_msg_property(secured_fuzz)


TOKEN_KINDS = ["none", "random", "empty", "number", "list", "foreign", "stale", "own", "own", "own_elsewhere"]
TOKEN_OPS = ["bb/get", "bb/set", "bb/query", "bb/constraints", "bb/constrain", "bb/delete", "task/tree",
             "task/stats", "task/node", "task/kill", "task/suspend", "ctl/unregister"]


@st.composite
def id_token_request(draw: Any) -> tuple[str, str, str, dict[str, Any]]:
    chunk = draw(id_chunk())
    what = draw(st.sampled_from(TOKEN_OPS))
    key = draw(st.from_regex(r"fz(\.[a-z0-9]{1,3}){1,2}", fullmatch=True) | bb_key)
    body = {"bb/get": {"key": key}, "bb/set": {"key": key, "value": draw(json_value)}, "bb/delete": {"key": key},
            "bb/query": {"pattern": draw(st.sampled_from(["**", "fz.*"]))}, "bb/constraints": {},
            "bb/constrain": {"expr": f"{key} <= 5" if draw(st.booleans()) else draw(expr_text)},
            "task/tree": {}, "task/stats": {}, "task/node": {"node": draw(node_ref)},
            "task/kill": {"node": draw(node_ref)}, "task/suspend": {"node": draw(node_ref)},
            "ctl/unregister": {"module": draw(st.sampled_from([chunk, "fzh", "fzr"]) | id_chunk()),
                               "instance": draw(st.text(max_size=6))}}[what]
    if draw(st.integers(0, 3)) == 0:
        body["_module"] = draw(st.sampled_from(["fzh", "otm", "operator"]))  # ignored (§2)
    return chunk, draw(st.sampled_from(TOKEN_KINDS)), what, body


def _token(fz: SecuredFuzz, kind: str, chunk: str) -> tuple[Any, bool]:
    """The ``_token`` to send on by/<chunk> (``...`` = none) and whether it is that module's own live one."""
    import secrets

    own = fz.tokens["fzh"]
    token = {"none": ..., "random": secrets.token_hex(32), "empty": "", "number": 12345, "list": [own],
             "foreign": fz.tokens["otm"], "stale": fz.tokens["fzgone"],
             "own": own if chunk == "fzh" else secrets.token_hex(32), "own_elsewhere": own}[kind]
    return token, chunk == "fzh" and isinstance(token, str) and token == own


@FUZZ_CENTRAL
@given(reqs=st.lists(id_token_request(), min_size=1, max_size=6))
def _id_token_property(fz, reqs):
    raw = fz.raw
    for chunk, kind, what, body in reqs:
        token, valid = _token(fz, kind, chunk)
        if valid and what == "ctl/unregister" and body.get("module") in ID_PROTECTED | {chunk}:
            body["module"] = "fzr"  # never unregister the fuzz handler itself
        if token is not ...:
            body["_token"] = token
        key = f"tca/central/by/{chunk}/{what}"
        out = raw.call(key, json.dumps(body).encode(), deadline=4.0, may_drop=not _permitted(chunk))
        said = f"{what} on by/{chunk} with token {kind}: {out!r}"
        if not _permitted(chunk) or not valid:
            assert out is None or (out[0] == "err" and out[1]["kind"] == "denied"), said


def test_identity_session_tokens(secured_fuzz):
    _id_token_property(secured_fuzz)


NONCE_KINDS = ["fresh", "fresh", "fresh", "foreign", "used", "random", "missing", "number"]
AUTH_KINDS = ["right", "right", "right", "wrong", "missing", "other_password", "other_instance", "other_epoch"]


@st.composite
def id_register_request(draw: Any) -> dict[str, Any]:
    chunk = draw(id_chunk().filter(lambda c: c not in ID_PROTECTED))
    return {"chunk": chunk, "nonce": draw(st.sampled_from(NONCE_KINDS)), "auth": draw(st.sampled_from(AUTH_KINDS)),
            "user": draw(st.sampled_from(["fuzz", "fuzz", "fuzz", "other", "nosuch", None])),
            "module": chunk if draw(st.integers(0, 5)) else draw(id_chunk()),
            "instance": draw(st.text(alphabet="0123456789abcdef", min_size=1, max_size=12)),
            "extra": draw(st.fixed_dictionaries({}, optional={
                "messages": st.just([{"name": "fz.fuzzed", "class": "inform", "format": "int"}]),
                "resources": st.just([{"name": chunk + ".r", "capacity": 2}])}))}


def _challenge(raw: Raw, chunk: str) -> tuple[str | None, str | None]:
    out = raw.call(f"tca/central/by/{chunk}/ctl/challenge", b"{}", may_drop=not _permitted(chunk))
    if out is None or out[0] != "ok":
        return None, None
    doc = json.loads(out[1])
    assert re.fullmatch(r"[0-9a-f]{32}", doc["nonce"]) and doc["expires_in"] > 0, doc
    return doc["nonce"], doc["epoch"]


@FUZZ_CENTRAL
@given(reqs=st.lists(id_register_request(), min_size=1, max_size=4))
def _id_register_property(fz, reqs):
    import secrets

    from tca.protocol import register_proof

    raw = fz.raw
    for r in reqs:
        chunk, module = r["chunk"], r["module"]
        nonce, epoch = _challenge(raw, chunk)
        epoch = epoch or _challenge(raw, "fzr")[1]
        if r["nonce"] == "foreign":
            nonce = _challenge(raw, "fzforeign")[0]
        elif r["nonce"] == "used" and nonce is not None:  # a registration that used it already
            first = {"protocol": 2, "module": chunk, "instance": r["instance"], "user": "fuzz", "nonce": nonce,
                     "auth": register_proof(fz.pw["fuzz"], chunk, r["instance"], nonce, epoch)}
            raw.call(f"tca/central/by/{chunk}/ctl/register", json.dumps(first).encode())
        elif r["nonce"] == "random" or (r["nonce"] == "fresh" and nonce is None):
            nonce = secrets.token_hex(16)
        body: dict[str, Any] = {"protocol": 2, "module": module, "instance": r["instance"], **r["extra"]}
        if r["user"] is not None:
            body["user"] = r["user"]
        if r["nonce"] == "number":
            body["nonce"] = 12345
        elif r["nonce"] != "missing":
            body["nonce"] = nonce
        pw = fz.pw.get(r["user"] or "", "x")
        proof = {"right": lambda: register_proof(pw, module, r["instance"], str(nonce), str(epoch)),
                 "wrong": lambda: secrets.token_hex(32),
                 "other_password": lambda: register_proof(fz.pw["other"] if r["user"] != "other" else fz.pw["fuzz"],
                                                          module, r["instance"], str(nonce), str(epoch)),
                 "other_instance": lambda: register_proof(pw, module, r["instance"] + "0", str(nonce), str(epoch)),
                 "other_epoch": lambda: register_proof(pw, module, r["instance"], str(nonce), "0" * 12),
                 "missing": lambda: None}[r["auth"]]()
        if proof is not None:
            body["auth"] = proof
        out = raw.call(f"tca/central/by/{chunk}/ctl/register", json.dumps(body).encode(), deadline=4.0,
                       may_drop=not _permitted(chunk))
        said = f"register on by/{chunk} {r} : {out!r}"
        good = (_permitted(chunk) and module == chunk and r["user"] == "fuzz" and r["nonce"] == "fresh"
                and r["auth"] == "right")
        if not _permitted(chunk):
            assert out is None or (out[0] == "err" and out[1]["kind"] == "denied"), said
        elif good:  # ok, or refused when an earlier example holds the name with another instance
            assert out[0] == "ok" or out[1]["kind"] == "refused", said
            if out[0] == "ok":
                doc = json.loads(out[1])
                assert doc["module"] == chunk and isinstance(doc.get("token"), str) and doc["token"], said
        elif module == chunk:
            assert out[0] == "err" and out[1]["kind"] == "denied", said
        else:  # the body names another module than the key: never registered as that one
            assert out[0] == "err" and out[1]["kind"] in ("denied", "refused", "bad_request"), said


def test_identity_registration_nonces_and_proofs(secured_fuzz):
    _id_register_property(secured_fuzz)


def test_identity_challenge_flood(secured_fuzz):
    """4,000 challenges at once over 200 names: each answered with a fresh nonce, central keeps
    answering; at most 16 nonces outstanding per name (an older one is forgotten: denied), the
    newest works; foreign names get no answer or denied; a nonce past ``expires_in``: denied."""
    from tca.protocol import register_proof

    fz = secured_fuzz
    raw = fz.raw
    early, epoch = _challenge(raw, "fzexp")
    t_issued = time.monotonic()
    expires_in = json.loads(raw.call("tca/central/by/fzexp/ctl/challenge", b"{}")[1])["expires_in"]
    got: list[Any] = []
    lock = threading.Lock()
    done = threading.Semaphore(0)
    n = 4000

    def on_reply(r: Any) -> None:
        with lock:
            got.append(r.ok.payload.to_bytes() if r.ok is not None else ("err", r.err.payload.to_bytes()))

    t0 = time.monotonic()
    for i in range(n):
        raw.session.get(f"tca/central/by/fzflood{i % 200}/ctl/challenge",
                        zenoh.handlers.Callback(on_reply, done.release, indirect=False), payload=b"{}",
                        timeout=30.0, consolidation=zenoh.ConsolidationMode.NONE)
    ping = raw.call("tca/central/ctl/ping", b"{}", deadline=10.0)  # answered while the flood is on
    assert ping[0] == "ok", ping
    for _ in range(n):
        assert done.acquire(timeout=60), f"only {len(got)} of {n} challenges answered within 60 s"
    flood_s = time.monotonic() - t0
    bad = [g for g in got if not isinstance(g, bytes)]
    assert not bad and len(got) == n, f"{len(bad)} errors, {len(got)} answers of {n}: {bad[:3]}"
    nonces = [json.loads(g)["nonce"] for g in got]
    assert len(set(nonces)) == n and all(re.fullmatch(r"[0-9a-f]{32}", x) for x in nonces)
    # foreign names: nothing
    for chunk in ("otm", "operator", "otflood"):
        out = raw.call(f"tca/central/by/{chunk}/ctl/challenge", b"{}", may_drop=True)
        assert out is None or out[1]["kind"] == "denied", (chunk, out)
    # 20 more for one name, one after the other: the 4 oldest are forgotten, the newest is good
    mine = [_challenge(raw, "fzbound") for _ in range(20)]

    def reg(nonce: str, ep: str, inst: str, name: str = "fzbound") -> Any:
        body = {"protocol": 2, "module": name, "instance": inst, "user": "fuzz", "nonce": nonce,
                "auth": register_proof(fz.pw["fuzz"], name, inst, nonce, ep)}
        return raw.call(f"tca/central/by/{name}/ctl/register", json.dumps(body).encode())

    out = reg(*mine[0], "i0")
    assert out[0] == "err" and out[1]["kind"] == "denied", ("the oldest of 20 nonces", out)
    out = reg(*mine[-1], "i0")
    assert out[0] == "ok", ("the newest of 20 nonces", out)
    # the flood did not cost the fuzz handler its answers
    client = fz.module("fzflooder").connect()
    x = {"n": 1, "xs": [0.5], "s": "after the flood"}
    assert client.query("fz.q", x) == x
    # a nonce past expires_in
    procs.wait_for(lambda: time.monotonic() > t_issued + expires_in + 1.0, expires_in + 5.0,
                   f"the first nonce to expire ({expires_in} s, the flood took {flood_s:.1f} s)", interval=0.5)
    out = reg(early, epoch, "i1", "fzexp")
    assert out[0] == "err" and out[1]["kind"] == "denied", ("a nonce past expires_in", out)
    raw.assert_clean()
