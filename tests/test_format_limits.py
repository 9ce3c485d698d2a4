"""Issue #14, "no module can freeze central": a format must do bounded work.

Every limit of modules/format_limits.py is refused quickly, at the right place, with
a message that names it; the largest accepted formats still compile quickly and
their largest bodies check and decode in linear time; ordinary formats are
unaffected (tests/test_formats.py, tests/test_format_vectors.py). The Rust crate has
the same tests (modules/rust/src/format.rs).
"""
from __future__ import annotations

import struct
import time
from typing import Any, Callable

import pytest

from tca import format_limits as lim
from tca._format_codec import _PACK_N, _UNPACK_N
from tca.errors import DataError, FormatError
from tca.formats import FormatRegistry, compile_format

QUICK = 2.0  # seconds: generous, the machine is shared


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - t


def refused(text: str, position: int, limit: str, reg: FormatRegistry | None = None) -> FormatError:
    """``text`` is refused at ``position`` with a message naming ``limit``, quickly."""
    reg = reg or FormatRegistry()
    t = time.perf_counter()
    with pytest.raises(FormatError) as info:
        reg.compile(text)
    took = time.perf_counter() - t
    e = info.value
    assert took < QUICK, f"{limit}: refusing took {took:.2f} s"
    assert e.position == position, str(e)[:300]
    assert limit in str(e), str(e)[:300]
    assert len(str(e)) < 2 * min(len(text), lim.MAX_TEXT_LENGTH) + 500  # not the text many times
    return e


# ============================================================================= the attacks


def test_a_14_byte_format_cannot_ask_for_gigabytes() -> None:
    e = refused("[int:20000000]", 5, "MAX_ARRAY_ELEMENTS")
    assert "20000000" in str(e) and str(lim.MAX_ARRAY_ELEMENTS) in str(e)
    refused("[int:2147483647]", 5, "MAX_ARRAY_ELEMENTS")
    refused("[int:4096,4097]", 10, "MAX_ARRAY_ELEMENTS")
    refused("[int:" + "9" * 5000 + "]", 5, "MAX_ARRAY_ELEMENTS")  # more digits than int() takes
    refused("{int, <int:" + "9" * 5000 + ">}", 11, "length field")


def test_a_20k_field_struct_is_refused() -> None:
    refused("{" + ", ".join(["int"] * 20_000) + "}", lim.MAX_TEXT_LENGTH, "MAX_TEXT_LENGTH")
    refused("{" + ", ".join(["int"] * 13_000) + "}", 1 + 5 * lim.MAX_FIELDS, "MAX_FIELDS")
    named = "{" + ", ".join(f"f{i}: int" for i in range(lim.MAX_FIELDS + 1)) + "}"
    refused(named, named.rindex(f"f{lim.MAX_FIELDS}:"), "MAX_FIELDS")


def test_long_texts_are_refused_before_they_are_read() -> None:
    e = refused("int" + " " * (10 << 20), lim.MAX_TEXT_LENGTH, "MAX_TEXT_LENGTH")
    assert len(str(e)) < 400 and len(e.text) == 3 + (10 << 20)
    reg = FormatRegistry()
    with pytest.raises(FormatError, match="MAX_TEXT_LENGTH"):
        reg.define("Long", "int" + " " * lim.MAX_TEXT_LENGTH)
    assert "Long" not in reg
    f, took = timed(lambda: compile_format("int" + " " * (lim.MAX_TEXT_LENGTH - 3)))
    assert f.text == "int" and took < QUICK
    # 30k characters of 2 bytes each: not too long (characters count), a bad character
    e = refused("int " + "\u00e9" * 30_000, 4, "unexpected character")


def test_nesting() -> None:
    n = lim.MAX_NESTING
    refused("{" * (n + 1) + "int" + "}" * (n + 1), n, "MAX_NESTING")
    refused("[" * (n + 1) + "int" + ":1]" * (n + 1), n, "MAX_NESTING")
    refused("*{int, " * (n // 2) + "*int" + "}" * (n // 2), 7 * (n // 2), "MAX_NESTING")
    # struct 1, array 2, then structs from 3: the one at level n + 1 is refused
    refused("{n: int, a: <" + "{" * n + "int" + "}" * n + ":n>}", len("{n: int, a: <") + n - 2, "MAX_NESTING")
    reg = FormatRegistry()
    reg.define("Point", "{x: double, y: double}")
    refused("{x: " * n + "Point" + "}" * n, 4 * n, "MAX_NESTING", reg)  # the name is a level
    e = refused("{x: " * (n - 1) + "Point" + "}" * (n - 1), 4 * (n - 1), "MAX_NESTING", reg)  # and its struct
    assert "through format 'Point'" in str(e)
    reg.compile("{x: " * (n - 2) + "Point" + "}" * (n - 2))


def test_labels_and_dimensions() -> None:
    text = "{enum " + ", ".join(f"L{i}" for i in range(lim.MAX_LABELS + 1)) + "}"
    refused(text, text.rindex(f"L{lim.MAX_LABELS}"), "MAX_LABELS")
    d = lim.MAX_DIMENSIONS
    refused("[int:" + ",".join(["1"] * (d + 1)) + "]", 5 + 2 * d, "MAX_DIMENSIONS")
    refused("{int, <int:" + ",".join(["1"] * (d + 1)) + ">}", 11 + 2 * d, "MAX_DIMENSIONS")
    refused("{n: int, a: <int:" + ",".join(["n"] * (d + 1)) + ">}", 17 + 2 * d, "MAX_DIMENSIONS")


def test_minimum_size() -> None:
    e = refused("[double:2097153]", 0, "MAX_MIN_SIZE")
    assert "16777224" in str(e) and "16777216" in str(e)
    refused("{int, [double:2097152]}", 0, "MAX_MIN_SIZE")  # the struct: 16 MiB + 4
    refused("*{int, [double:2097153]}", 7, "MAX_MIN_SIZE")  # under a pointer too: never sendable
    refused("{int, <[[int:4096]:4097]:1>}", 7, "MAX_MIN_SIZE")  # an element of a variable array
    compile_format("{int, *[double:2097152]}")
    compile_format("[double:2097152]")


def test_names_cannot_multiply_work() -> None:
    # A0 = double, A<k> = {a: A<k-1>, b: A<k-1>}: 2**(k+2) - 2 nodes. Defined top down,
    # nothing below is known when each is defined; compiling meets them all.
    reg = FormatRegistry()
    for k in range(60, 0, -1):
        reg.define(f"A{k}", f"{{a: A{k - 1}, b: A{k - 1}}}")
    reg.define("A0", "double")
    e = refused("A60", 0, "MAX_NESTING", reg)  # 121 levels: the first limit met
    e = refused("A15", 0, "MAX_NODES", reg)  # 31 levels, 2**17 - 2 nodes
    assert "65537" in str(e) and "through format 'A15'" in str(e)
    f, took = timed(lambda: reg.compile("A14"))  # 65534 nodes: the largest accepted
    assert f.fixed_size == 8 << 14 and took < QUICK
    refused("{A14, A14}", 6, "MAX_NODES", reg)
    # defined bottom up, a definition over a limit is refused when it is defined
    reg = FormatRegistry()
    reg.define("A0", "double")
    for k in range(1, 15):
        reg.define(f"A{k}", f"{{a: A{k - 1}, b: A{k - 1}}}")
    with pytest.raises(FormatError) as info:
        reg.define("A15", "{a: A14, b: A14}")
    assert info.value.position == 12 and "in format 'A15'" in str(info.value) and "MAX_NODES" in str(info.value)
    assert "A15" not in reg


def test_pointers_cannot_multiply_work_either() -> None:
    # P<k> = {a: *P<k-1>, ... d: *P<k-1>}: 6 + 4 * nodes(P<k-1>), 3 levels each
    reg = FormatRegistry()
    for k in range(20, 0, -1):
        reg.define(f"P{k}", "{" + ", ".join(f"{x}: *P{k - 1}" for x in "abcd") + "}")
    reg.define("P0", "int")
    refused("P20", 0, "MAX_NESTING", reg)
    refused("P8", 0, "MAX_NODES", reg)  # 262142 nodes, 25 levels
    f, took = timed(lambda: reg.compile("P7"))  # 65534 nodes
    assert took < QUICK
    assert f.decode(b"\x00" * 4) == {"a": None, "b": None, "c": None, "d": None}


def test_a_long_chain_of_names_is_deep_not_a_long_recursion() -> None:
    reg = FormatRegistry()
    for k in range(20_000):
        reg.define(f"C{k}", f"C{k + 1}")
    reg.define("C20000", "int")
    refused("C0", 0, "MAX_NESTING", reg)  # no RecursionError
    reg = FormatRegistry()
    reg.define("D0", "int")
    for k in range(1, 40):  # defined bottom up: refused once too deep
        try:
            reg.define(f"D{k}", f"D{k - 1}")
        except FormatError as e:
            assert "MAX_NESTING" in str(e)
            break
    assert k == lim.MAX_NESTING and reg.compile(f"D{k - 1}").decode(b"\x01\x00\x00\x00") == 1


def test_recursion_through_pointers_counts_once() -> None:
    reg = FormatRegistry()
    reg.define("Tree", "{value: int, left: *Tree, right: *Tree}")
    reg.define("Node", "{name: string, edges: *Edge}")
    reg.define("Edge", "{weight: float, to: Node, next: *Edge}")
    f = reg.compile("{a: Tree, b: Tree, n: Node, e: Edge}")
    v = {"a": {"value": 1, "left": None, "right": None}, "b": {"value": 2, "left": None, "right": None},
         "n": {"name": "x", "edges": None}, "e": {"weight": 0.5, "to": {"name": "y", "edges": None}, "next": None}}
    assert f.decode(f.encode(v)) == v


def test_defining_order_only_decides_when_a_format_is_refused() -> None:
    """Defined before what it uses, a definition over a limit passes, and is refused
    wherever it is compiled; the vectors' named formats are within limits in any order."""
    reg = FormatRegistry()
    reg.define("Big", "{a: Part, b: Part}")
    reg.define("Part", "[double:1500000]")  # 12 MB; Big: 24 MB
    refused("Big", 0, "MAX_MIN_SIZE", reg)
    refused("{int, *Big}", 7, "MAX_MIN_SIZE", reg)
    reg2 = FormatRegistry()
    reg2.define("Part", "[double:1500000]")
    with pytest.raises(FormatError, match="MAX_MIN_SIZE"):
        reg2.define("Big", "{a: Part, b: Part}")


# ============================================================================= what is accepted


def test_the_largest_accepted_formats_compile_quickly_and_work() -> None:
    labels = ", ".join(f"L{i}" for i in range(lim.MAX_LABELS))
    texts = {
        "[double:1000000]": None,  # 8 MB: fine
        "[ubyte:16777216]": None,  # 16 MiB: the largest fixed array
        "[ubyte:480,640,3]": None,  # an image
        "{" + ", ".join(["[double:2048]"] * lim.MAX_FIELDS) + "}": None,  # 16 MiB in 1024 arrays
        "[{int, boolean}:3355443]": None,  # 16 MiB of small structs
        "{" + ", ".join(["ubyte"] * lim.MAX_FIELDS) + "}": None,
        "{" + ", ".join(["string"] * lim.MAX_FIELDS) + "}": None,
        "{enum " + labels + "}": None,
        "{" * lim.MAX_NESTING + "int" + "}" * lim.MAX_NESTING: None,
        "*{int, " * (lim.MAX_NESTING // 2 - 1) + "*int" + "}" * (lim.MAX_NESTING // 2 - 1): None,
        "[ubyte:" + ",".join(["1"] * lim.MAX_DIMENSIONS) + "]": None,
        "int" + " " * (lim.MAX_TEXT_LENGTH - 3): None,
    }
    for text in texts:
        f, took = timed(lambda: FormatRegistry().compile(text))
        assert took < QUICK, f"compiling {text[:40]!r} took {took:.2f} s"
    nested = compile_format("{" * lim.MAX_NESTING + "int" + "}" * lim.MAX_NESTING)
    v: Any = 5
    for _ in range(lim.MAX_NESTING):
        v = (v,)
    assert nested.decode(nested.encode(v)) == v
    pointers = compile_format("*{int, " * (lim.MAX_NESTING // 2 - 1) + "*int" + "}" * (lim.MAX_NESTING // 2 - 1))
    w: Any = 7
    for _ in range(lim.MAX_NESTING // 2 - 1):
        w = (1, w)
    assert pointers.decode(pointers.encode(w)) == w  # 30 nested ifs: too deep for generated code
    assert pointers._encode_reference(w) == pointers.encode(w)


def test_big_arrays_use_the_fast_path_and_are_linear() -> None:
    f = compile_format("[double:1000000]")
    assert f._fast_decode != f._decode_reference  # generated code, not element by element
    v = [i * 0.5 for i in range(1_000_000)]
    raw, took = timed(lambda: f.encode(v))
    assert len(raw) == 8_000_000 and took < QUICK
    back, took = timed(lambda: f.decode(raw))
    assert back == v and took < QUICK
    assert f._decode_reference(raw) == v
    _, took = timed(lambda: f.check(raw))
    assert took < 0.1
    # 16 MiB bodies: checked without building values, in linear time
    zeros = bytes(16 << 20)
    n = ((16 << 20) - 4) // 5
    cases = [  # (format, a body of 16 MiB, the offset of a boolean or enum to spoil)
        ("[boolean:16777216]", zeros, (16 << 20) - 1),
        ("[{boolean, boolean}:8388608]", zeros, (16 << 20) - 1),
        ("[{enum A, B}:4194304]", zeros, (16 << 20) - 4),
        ("{uint, <{boolean, int}:1>}", struct.pack("<I", n) + bytes(5 * n), 4 + 5 * (n - 1)),
        ("{" + ", ".join(["[boolean:16384]"] * 1024) + "}", zeros, (16 << 20) - 1),
    ]
    for text, body, spoil in cases:
        g = compile_format(text)
        _, took = timed(lambda: g.check(body))
        assert took < QUICK, f"checking 16 MiB of {text[:40]} took {took:.2f} s"
        bad = bytearray(body)
        bad[spoil] = 2
        bad_body = bytes(bad)
        t = time.perf_counter()
        with pytest.raises(DataError, match="element"):  # the precise error, found as quickly
            g.check(bad_body)
        took = time.perf_counter() - t
        assert took < QUICK, f"refusing 16 MiB of {text[:40]} took {took:.2f} s"


def test_struct_caches_stay_small() -> None:
    """Structs made for arrays of several items per element hold at most a few
    thousand codes, however long the array (each code costs memory)."""
    f = compile_format("{uint, <{int, boolean}:1>}")
    for n in (100_000, 100_001, 300_007):
        value = (n, [(i, i % 2 == 0) for i in range(n)])
        assert f.decode(f.encode(value)) == value
    for cache in (_PACK_N, _UNPACK_N):
        for (chars, n), _fn in cache.items():
            assert len(chars) == 1 or len(chars) * n <= 1024, (chars, n)


def test_ordinary_formats_are_unchanged() -> None:
    reg = FormatRegistry()
    reg.define("Point", "{x: double, y: double}")
    f = reg.compile("{header: {stamp: double, frame: string}, path: {n: uint, points: <Point:n>}}")
    v = {"header": {"stamp": 1.5, "frame": "map"}, "path": {"n": 2, "points": [{"x": 0.0, "y": 1.0}, {"x": 2.0, "y": 3.0}]}}
    assert f.decode(f.encode(v)) == v
    assert compile_format("{int, double}").decode(compile_format("{int, double}").encode((1, 2.0))) == (1, 2.0)


# ============================================================================= lists without elements


def test_lists_without_elements_are_budgeted() -> None:
    f = compile_format("{uint, uint, <int:1,2>}")

    def body(rows: int, cols: int) -> bytes:
        return struct.pack("<II", rows, cols)

    assert f.decode(body(3, 0)) == (3, 0, [[], [], []])
    ok = lim.EMPTY_LISTS_FREE - 1 + 8  # 1 + rows lists <= 65536 + 8 bytes
    assert len(f.decode(body(ok, 0))[2]) == ok
    f.check(body(ok, 0))
    assert len(f._decode_reference(body(ok, 0))[2]) == ok
    for fn in (f.decode, f.check, f._decode_reference):
        with pytest.raises(DataError, match="EMPTY_LISTS_FREE"):
            fn(body(ok + 1, 0))
    # the budget is the decode's, not the array's
    g = compile_format("{uint, uint, <int:1,2>, <int:1,2>}")
    for fn in (g.decode, g.check, g._decode_reference):
        with pytest.raises(DataError, match="nested lists"):
            fn(body(40_000, 0))
    g.decode(body(30_000, 0))
    # many empty arrays of one byte each
    h = compile_format("{uint, <{ubyte, " + ", ".join(["<int:1>"] * 100) + "}:1>}")
    for fn in (h.decode, h.check, h._decode_reference):
        with pytest.raises(DataError, match="nested lists"):
            fn(struct.pack("<I", 700) + bytes(700))  # 70,000 lists from 704 bytes
    h.decode(struct.pack("<I", 600) + bytes(600))
    h.check(struct.pack("<I", 600) + bytes(600))
    # recursion shares the budget too (recursive generated functions pass it on)
    reg = FormatRegistry()
    reg.define("L", "{ubyte, " + ", ".join(["<int:1>"] * 500) + ", *L}")
    r = reg.compile("L")
    chain = b"\x00\x01" * 149 + b"\x00\x00"  # 150 x 500 = 75,000 empty lists from 300 bytes
    for fn in (r.decode, r.check, r._decode_reference):
        with pytest.raises(DataError, match="nested lists"):
            fn(chain)
    shorter = b"\x00\x01" * 99 + b"\x00\x00"  # 50,000
    assert r.decode(shorter) == r._decode_reference(shorter)
    r.check(shorter)


# ============================================================================= the paths agree

def _big_cases(rnd: Any) -> list[tuple[str, Any]]:
    """Formats with large arrays (the bulk paths), and a random valid value of each."""
    def b() -> bool:
        return rnd.random() < 0.5

    def n(top: int) -> int:
        return rnd.randrange(0, top)

    k = n(2000)
    rows = n(40)
    return [
        ("[boolean:300]", [b() for _ in range(300)]),
        ("[char:300]", [chr(n(256)) for _ in range(300)]),
        ("[{enum A, B, C}:300]", [rnd.choice("ABC") for _ in range(300)]),
        ("[short:2,150]", [[n(1000) - 500 for _ in range(150)] for _ in range(2)]),
        ("[double:300]", [rnd.random() for _ in range(300)]),
        ("[{int, boolean}:300]", [(n(100), b()) for _ in range(300)]),
        ("[{boolean, [boolean:3], {enum X, Y}}:300]", [(b(), [b(), b(), b()], rnd.choice("XY")) for _ in range(300)]),
        ("[{float, char}:1100]", [(0.5, chr(n(256))) for _ in range(1100)]),
        ("{uint, <boolean:1>}", (k, [b() for _ in range(k)])),
        ("{uint, <{enum A, B}:1>}", (k, [rnd.choice("AB") for _ in range(k)])),
        ("{uint, <{boolean, int}:1>}", (k, [(b(), n(9)) for _ in range(k)])),
        ("{uint, <{short, char}:1>}", (k, [(n(9), "c") for _ in range(k)])),
        ("{uint, uint, <boolean:1,2>}", (rows, 60, [[b() for _ in range(60)] for _ in range(rows)])),
        ("{ubyte, [{boolean, *int}:40]}", (7, [(b(), n(9) if b() else None) for _ in range(40)])),
        ("{uint, <[{boolean, ubyte}:3]:1>}", (k, [[(b(), n(256)) for _ in range(3)] for _ in range(k)])),
        ("{" + ", ".join(["[boolean:300]"] * 300) + "}",  # too large for generated code
         tuple([b() for _ in range(300)] for _ in range(300))),
    ]


def _outcome(fn: Callable[[bytes], Any], raw: bytes) -> Any:
    try:
        return "ok", fn(raw)
    except DataError as e:
        return "error", str(e)


def test_fast_reference_and_check_agree_on_big_arrays() -> None:
    """The bulk paths (arrays read whole, checked column by column, packed in chunks)
    give the same values and the same errors as element by element."""
    import random

    rnd = random.Random(14)
    for text, value in _big_cases(rnd):
        f = compile_format(text)
        raw = f.encode(value)
        assert raw == f._encode_reference(value)
        assert f.decode(raw) == value
        assert f._decode_reference(raw) == value
        f.check(raw)
        f._check_reference(raw)
        for _ in range(40):
            bad = bytearray(raw)
            how = rnd.choice(["flip", "truncate", "extend"])
            if how == "flip" and bad:
                bad[rnd.randrange(len(bad))] = rnd.choice([2, 3, 0x80, 0xFF])
            elif how == "truncate" and bad:
                del bad[rnd.randrange(len(bad)):]
            else:
                bad += b"\x00"
            data = bytes(bad)
            ref = _outcome(f._decode_reference, data)
            assert _outcome(f.decode, data) == ref, text
            assert _outcome(f._check_reference, data) == (ref if ref[0] == "error" else ("ok", None)), text
            if ref[0] == "error":
                with pytest.raises(DataError):
                    f.check(data)
            else:
                f.check(data)
