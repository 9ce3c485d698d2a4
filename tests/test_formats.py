"""Unit and property tests of the format language (modules/formats.py)."""
from __future__ import annotations

import collections
import math
import struct
from typing import Any, Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tca import _format_codec as fc
from tca.errors import DataError, FormatError, TcaError
from tca.formats import Format, FormatRegistry, compile_format


def as_json(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [as_json(v) for v in value]
    if isinstance(value, dict):
        return {k: as_json(v) for k, v in value.items()}
    return value


def data_error(fn: Callable[[], Any]) -> str:
    with pytest.raises(DataError) as info:
        fn()
    return str(info.value)


def format_error(fn: Callable[[], Any]) -> FormatError:
    with pytest.raises(FormatError) as info:
        fn()
    return info.value


# ============================================================================= compiling


def test_errors_are_tca_errors() -> None:
    assert issubclass(FormatError, TcaError) and issubclass(DataError, TcaError)


@pytest.mark.parametrize("text, canonical, size", [
    ("{int,double}", "{int, double}", 12),
    ("  { x :double ,y: double }  ", "{x: double, y: double}", 16),
    ("{int, double, [float:3]}", "{int, double, [float:3]}", 24),
    ("[ int : 2 , 3 ]", "[int:2,3]", 24),
    ("{ n:int, d:< double : n > }", "{n: int, d: <double:n>}", None),
    ("*int", "*int", None),
    ("{enum  A ,B,C}", "{enum A, B, C}", 4),
    ("string", "string", None),
    ("{char, byte, ubyte, short, ushort, boolean}", "{char, byte, ubyte, short, ushort, boolean}", 8),
    ("{long, ulong}", "{long, ulong}", 16),
    ("", "", 0),
    (" \n\t", "", 0),
])
def test_canonical_text_and_fixed_size(text: str, canonical: str, size: int | None) -> None:
    f = compile_format(text)
    assert isinstance(f, Format)
    assert f.text == canonical
    assert f.fixed_size == size
    assert compile_format(canonical).text == canonical


def test_none_is_no_data() -> None:
    f = compile_format(None)
    assert f.text == "" and f.fixed_size == 0
    assert f.encode(None) == b""
    assert f.decode(b"") is None
    f.check(b"")
    assert "no data" in data_error(lambda: f.encode(0))
    data_error(lambda: f.decode(b"\x00"))
    data_error(lambda: f.check(b"\x00"))


def test_compile_is_cached_by_text() -> None:
    reg = FormatRegistry()
    a = reg.compile("{int, string}")
    assert reg.compile("{int, string}") is a
    assert reg.compile("{ int ,string }") is a  # same canonical text


def test_registry_define_names_text() -> None:
    reg = FormatRegistry()
    reg.define("Point", "{x: double,y: double}")
    reg.define("Meters", "double")
    reg.define("Point", "{ x: double, y: double }")  # same canonical text: fine
    assert reg.names() == ["Point", "Meters"]
    assert reg.text("Point") == "{x: double, y: double}"
    assert "Point" in reg and "Nope" not in reg
    e = format_error(lambda: reg.define("Point", "{x: float, y: float}"))
    assert "Point" in str(e) and "already defined" in str(e)
    assert "'Nope'" in str(format_error(lambda: reg.text("Nope")))
    for bad in ["int", "enum", "9lives", "a b", "", "Point!"]:
        format_error(lambda: reg.define(bad, "int"))
    format_error(lambda: reg.define("Empty", ""))
    format_error(lambda: reg.define("Bad", "{int"))
    assert "Bad" not in reg


def test_undefined_name_is_named() -> None:
    reg = FormatRegistry()
    e = format_error(lambda: reg.compile("{int, Pose}"))
    assert "'Pose'" in str(e) and e.position == 6 and e.text == "{int, Pose}"
    reg.define("Later", "{int, Missing}")  # forward references are fine ...
    e = format_error(lambda: reg.compile("Later"))  # ... until something is compiled
    assert "'Missing'" in str(e) and e.text == "{int, Missing}" and e.position == 6
    reg.define("Missing", "double")
    assert reg.compile("Later").encode((1, 2.0)) == b"\x01\x00\x00\x00" + fc.FloatCodec("double")._s.pack(2.0)


def test_recursion_only_through_a_pointer() -> None:
    reg = FormatRegistry()
    reg.define("List", "{int, *List}")
    reg.define("Tree", "{int, [*Tree:2]}")
    reg.define("A", "{int, *B}")
    reg.define("B", "{double, A}")  # A -> B -> A passes a pointer
    e = format_error(lambda: reg.define("Self", "{int, Self}"))
    assert "without a pointer" in str(e) and e.position == 6
    reg.define("C", "{int, D}")
    e = format_error(lambda: reg.define("D", "[C:2]"))
    assert "C -> D -> C" in str(e) or "D -> C -> D" in str(e)
    assert "D" not in reg
    format_error(lambda: reg.define("E", "E"))
    format_error(lambda: reg.define("L", "*L"))  # a pointer to a pointer
    assert reg.compile("List").decode(b"\x01\x00\x00\x00\x00") == (1, None)
    assert reg.compile("B").encode((1.0, (2, None))).hex() == "000000000000f03f" + "0200000000"


def test_format_error_positions() -> None:
    e = format_error(lambda: compile_format("{int, <int:2>}"))
    assert e.position == 11 and e.text == "{int, <int:2>}"
    assert "position 11" in str(e)
    assert format_error(lambda: compile_format("{x: int, double}")).position == 9
    assert format_error(lambda: compile_format("{int")).position == 4
    assert format_error(lambda: compile_format("[string:3")).position == 9
    assert format_error(lambda: compile_format("{int, [<int:1>:2]}")).position == 7
    assert format_error(lambda: compile_format("*<int:1>")).position == 1
    e = format_error(lambda: compile_format(5))  # type: ignore[arg-type]
    assert "string" in str(e)


def test_variable_array_length_fields() -> None:
    reg = FormatRegistry()
    reg.define("Count", "ushort")
    reg.define("Alias", "Count")
    reg.define("Name", "string")
    assert reg.compile("{Alias, <int:1>}").encode((2, [1, 2])).hex() == "0200" + "01000000" + "02000000"
    e = format_error(lambda: reg.compile("{Name, <int:1>}"))
    assert "not an integer" in str(e) and e.position == 12
    assert "not an integer" in str(format_error(lambda: compile_format("{char, <int:1>}")))
    assert "not an integer" in str(format_error(lambda: compile_format("{boolean, <int:1>}")))
    assert "not an integer" in str(format_error(lambda: compile_format("{{enum A}, <int:1>}")))
    f = compile_format("{rows: int, cols: ubyte, m: <double:rows,cols>, again: <int:1,2>}")
    value = {"rows": 1, "cols": 2, "m": [[1.0, 2.0]], "again": [[3, 4]]}
    assert f.decode(f.encode(value)) == value


# ============================================================================= encoding errors


def test_error_names_the_field() -> None:
    f = compile_format("{x: double, y: double}")
    assert data_error(lambda: f.encode({"x": 1.0, "y": "a"})) == \
        "field 'y' of {x: double, y: double}: expected a number, got 'a'"
    assert "missing field 'y'" in data_error(lambda: f.encode({"x": 1.0}))
    assert "unexpected field 'z'" in data_error(lambda: f.encode({"x": 1.0, "y": 2.0, "z": 3}))
    assert "expected a dict" in data_error(lambda: f.encode([1.0, 2.0]))
    g = compile_format("{int, string}")
    assert data_error(lambda: g.encode((1, 2))) == "field 2 of {int, string}: expected a string, got 2"
    assert "2 fields, got 3" in data_error(lambda: g.encode((1, "a", 3)))


def test_error_names_the_element() -> None:
    f = compile_format("[int:5]")
    assert data_error(lambda: f.encode([1, 2, 3, 4.5, 5])) == \
        "element [3] of [int:5]: expected an integer (int), got 4.5"
    assert "expected 5 elements" in data_error(lambda: f.encode([1, 2]))
    g = compile_format("{p: [double:2,3]}")
    msg = data_error(lambda: g.encode({"p": [[1, 2, 3], [4, None, 6]]}))
    assert msg == "field 'p' of {p: [double:2,3]}: element [1][1] of [double:2,3]: expected a number, got None"
    assert "row [1]" in data_error(lambda: g.encode({"p": [[1, 2, 3], [4, 5]]}))
    h = compile_format("{int, <string:1>}")
    msg = data_error(lambda: h.encode((2, ["a", 7])))
    assert msg.startswith("field 2 of {int, <string:1>}: element [1] of <string:1>")
    assert "field 1 = 3" in data_error(lambda: h.encode((3, ["a"])))
    assert "negative" in data_error(lambda: h.encode((-1, [])))
    p = compile_format("*{int}")
    assert data_error(lambda: p.encode(("x",))).startswith("pointee of *{int}: field 1 of {int}")


@pytest.mark.parametrize("text, value, words", [
    ("int", True, "got True (bool)"),
    ("ubyte", False, "expected an integer"),
    ("int", 1.0, "expected an integer"),
    ("int", "3", "expected an integer"),
    ("ubyte", 256, "256 is out of range for ubyte (0..255)"),
    ("byte", -129, "out of range for byte (-128..127)"),
    ("short", 2**15, "out of range"),
    ("ushort", -1, "out of range"),
    ("uint", 2**32, "out of range"),
    ("long", -(2**63) - 1, "out of range"),
    ("ulong", -1, "out of range"),
    ("boolean", 1, "expected True or False, got 1"),
    ("boolean", None, "expected True or False"),
    ("double", True, "expected a number"),
    ("double", "1.0", "expected a number"),
    ("float", 1e300, "out of range for float"),
    ("char", "ab", "1-character string"),
    ("char", b"a", "1-character string"),
    ("char", "\u20ac", "does not fit in one byte"),
    ("string", b"bytes", "expected a string"),
    ("string", "bad \udc80 surrogate", "UTF-8"),
    ("{enum A, B}", "C", "'C' is not one of A, B"),
    ("{enum A, B}", 5, "out of range"),
    ("{enum A, B}", True, "expected an enum label"),
    ("{enum A, B}", 1.0, "expected an enum label"),
    ("[double:2]", "ab", "expected a list"),
    ("[double:2]", {1: 2.0, 2: 3.0}, "expected a list"),
    ("{int, int}", {1: 2, 3: 4}, "expected a tuple or list"),
    ("{int, int}", "ab", "expected a tuple or list"),
])
def test_encode_rejects(text: str, value: Any, words: str) -> None:
    assert words in data_error(lambda: compile_format(text).encode(value))


def test_encode_accepts_friendly_variants() -> None:
    """Values the generated fast path leaves to the reference codec still encode."""
    Pair = collections.namedtuple("Pair", "a b")
    f = compile_format("{int, double}")
    assert f.encode(Pair(1, 2)) == f.encode((1, 2.0)) == f.encode([1, 2.0])
    assert compile_format("[int:2]").encode((1, 2)) == compile_format("[int:2]").encode([1, 2])
    e = compile_format("{enum A, B, C}")
    assert e.encode(2) == e.encode("C") == b"\x02\x00\x00\x00"
    assert compile_format("[{enum A, B}:2]").encode([1, "A"]) == b"\x01\x00\x00\x00\x00\x00\x00\x00"

    class Sub(str):
        pass

    assert compile_format("string").encode(Sub("hi")) == b"\x02\x00\x00\x00hi"
    assert compile_format("{x: int}").encode(collections.OrderedDict(x=1)) == b"\x01\x00\x00\x00"
    numpy = pytest.importorskip("numpy")
    assert compile_format("{int, double}").encode((numpy.int32(3), numpy.float64(0.5))) == \
        compile_format("{int, double}").encode((3, 0.5))
    assert compile_format("[double:2]").encode([numpy.float32(1.5), 2]) == \
        compile_format("[double:2]").encode([1.5, 2.0])


def test_self_referencing_value_is_a_data_error() -> None:
    reg = FormatRegistry()
    reg.define("List", "{int, *List}")
    loop: list[Any] = [1, None]
    loop[1] = loop
    assert "deeply" in data_error(lambda: reg.compile("List").encode(loop))


def test_long_recursive_list_round_trips() -> None:
    reg = FormatRegistry()
    reg.define("List", "{int, *List}")
    f = reg.compile("List")
    value: Any = None
    for i in range(200):
        value = (i, value)
    assert f.decode(f.encode(value)) == value


# ============================================================================= decoding errors


@pytest.mark.parametrize("text, hexdata, words", [
    ("int", "010203", "truncated: int needs 4 bytes at offset 0, only 3 left"),
    ("int", "0100000000", "1 trailing byte after the end of int at offset 4"),
    ("boolean", "02", "invalid boolean byte 0x02 at offset 0"),
    ("{int, boolean}", "0000000007", "field 2 of {int, boolean}: invalid boolean byte 0x07 at offset 4"),
    ("{enum A, B}", "05000000", "enum index 5 at offset 0 out of range 0..1"),
    ("*int", "0301000000", "invalid pointer flag 0x03"),
    ("string", "02000000ff00", "not valid UTF-8"),
    ("string", "05000000616263", "truncated: string of 5 bytes"),
    ("{int, <double:1>}", "ffffffff", "negative"),
    ("{uint, <double:1>}", "ffffffff", "truncated"),
    ("[short:3]", "01000200", "element [2] of [short:3]: truncated"),
])
def test_decode_errors(text: str, hexdata: str, words: str) -> None:
    f = compile_format(text)
    assert words in data_error(lambda: f.decode(bytes.fromhex(hexdata)))
    assert words in data_error(lambda: f.check(bytes.fromhex(hexdata)))


def test_decode_input_types() -> None:
    f = compile_format("{int, string}")
    raw = f.encode((5, "é"))
    assert f.decode(bytearray(raw)) == f.decode(memoryview(raw)) == (5, "é")
    f.check(bytearray(raw))
    assert "expected bytes" in data_error(lambda: f.decode("abc"))  # type: ignore[arg-type]
    assert "expected bytes" in data_error(lambda: f.decode(5))  # type: ignore[arg-type]


def test_check_of_fixed_format_is_a_length_comparison() -> None:
    f = compile_format("{int, double, [float:3]}")
    f.check(bytes(24))
    data_error(lambda: f.check(bytes(23)))
    data_error(lambda: f.check(bytes(25)))
    g = compile_format("{int, boolean}")  # booleans constrain the bytes: check looks at them
    g.check(b"\x00\x00\x00\x00\x01")
    data_error(lambda: g.check(b"\x00\x00\x00\x00\x02"))


# ============================================================================= the fast path


def _packers(fn: Any) -> list[str]:
    return [n for n in fn.__code__.co_names if n[0] == "P" and n[1:].isdigit()]


def test_fixed_format_is_one_struct_call() -> None:
    f = compile_format("{int, double, [float:3]}")
    assert len(_packers(f._fast_encode)) == 1  # one Struct.pack for the whole value
    g = compile_format("{int, double}")
    assert isinstance(getattr(g._fast_decode, "__self__", None), struct.Struct)  # decode IS Struct.unpack
    assert g.decode(g.encode((1, 2.0))) == (1, 2.0)


def test_too_large_for_generated_code_still_works() -> None:
    reg = FormatRegistry()
    reg.define("A0", "{double, int}")
    for i in range(1, 14):
        reg.define(f"A{i}", f"{{A{i - 1}, A{i - 1}}}")
    f = reg.compile("A13")
    assert f._fast_encode == f._encode_reference  # fell back to the reference codec
    assert f.fixed_size == 12 * 2**13

    def value(level: int) -> Any:
        return (0.5, 7) if level == 0 else (value(level - 1), value(level - 1))

    v = value(13)
    assert as_json(f.decode(f.encode(v))) == as_json(v)


def test_big_fixed_arrays() -> None:
    f = compile_format("[double:100000]")
    v = [float(i) for i in range(100000)]
    assert f.decode(f.encode(v)) == v
    g = compile_format("[{int, char}:30000]")
    w = [(i, "x") for i in range(30000)]
    assert g.decode(g.encode(w)) == w


def test_reference_fallback_cannot_hide_bad_data() -> None:
    """Values the fast path rejects are re-checked precisely, not waved through."""
    f = compile_format("{int, int, <int:1,2>}")
    data_error(lambda: f.encode((0, -5, [])))
    assert f.encode((0, 5, [])) == b"\x00\x00\x00\x00\x05\x00\x00\x00"


# ============================================================================= properties

INT_RANGES = {name: (lo, hi) for name, (_, lo, hi) in fc.INT_SPECS.items()}
NAMED = {
    "Point": "{x: double, y: double}",
    "Color": "{enum RED, GREEN, BLUE}",
    "List": "{int, *List}",
    "Count": "ubyte",
}
REG = FormatRegistry()
for _name, _text in NAMED.items():
    REG.define(_name, _text)

# A spec is a small tree that both renders to format text and generates values:
#   ("prim", name) ("enum", labels) ("ptr", spec) ("fixed", spec, dims) ("ref", name)
#   ("struct", named, [(field name or None, spec)]) where a field spec may be
#   ("var", spec, [indices of earlier length fields], use_names)
NAMED_SPECS: dict[str, Any] = {
    "Point": ("struct", True, [("x", ("prim", "double")), ("y", ("prim", "double"))]),
    "Color": ("enum", ["RED", "GREEN", "BLUE"]),
    "List": ("struct", False, [(None, ("prim", "int")), (None, ("ptr", ("ref", "List")))]),
    "Count": ("prim", "ubyte"),
}
PRIMS = sorted(INT_RANGES) + ["char", "float", "double", "boolean", "string"]
LENGTH_TYPES = sorted(INT_RANGES) + ["Count"]


def render(spec: Any) -> str:
    kind = spec[0]
    if kind in ("prim", "ref"):
        return spec[1]
    if kind == "enum":
        return "{enum " + ", ".join(spec[1]) + "}"
    if kind == "ptr":
        return "*" + render(spec[1])
    if kind == "fixed":
        return f"[{render(spec[1])}:{','.join(map(str, spec[2]))}]"
    fields = spec[2]
    parts = []
    for name, fspec in fields:
        if fspec[0] == "var":
            dims = [fields[j][0] if fspec[3] else str(j + 1) for j in fspec[2]]
            text = f"<{render(fspec[1])}:{','.join(dims)}>"
        else:
            text = render(fspec)
        parts.append(f"{name}: {text}" if spec[1] else text)
    return "{" + ", ".join(parts) + "}"


def specs(depth: int = 0) -> st.SearchStrategy[Any]:
    leaf = st.one_of(
        st.sampled_from(PRIMS).map(lambda p: ("prim", p)),
        st.sampled_from(sorted(NAMED_SPECS)).map(lambda n: ("ref", n)),
        st.lists(st.sampled_from(["A", "B", "C", "D"]), min_size=1, max_size=4, unique=True).map(lambda l: ("enum", l)),
    )
    if depth >= 3:
        return leaf
    sub = st.deferred(lambda: specs(depth + 1))
    return st.one_of(
        leaf,
        sub.filter(lambda s: s[0] != "ptr").map(lambda s: ("ptr", s)),  # no pointer to pointer
        st.tuples(sub, st.lists(st.integers(1, 2), min_size=1, max_size=2)).map(lambda t: ("fixed", t[0], t[1])),
        struct_specs(depth),
    )


@st.composite
def struct_specs(draw: Any, depth: int) -> Any:
    named = draw(st.booleans())
    n = draw(st.integers(1, 4))
    fields: list[tuple[str | None, Any]] = []
    for i in range(n):
        name = f"f{i}" if named else None
        lengths = [j for j, (_, s) in enumerate(fields)
                   if s[0] == "prim" and s[1] in INT_RANGES or s == ("ref", "Count")]
        if lengths and draw(st.integers(0, 2)) == 0:
            dims = draw(st.lists(st.sampled_from(lengths), min_size=1, max_size=2))
            fields.append((name, ("var", draw(specs(depth + 1)), dims, named and draw(st.booleans()))))
        elif draw(st.integers(0, 2)) == 0:  # an integer field, a candidate length field
            length = draw(st.sampled_from(LENGTH_TYPES))
            fields.append((name, ("ref", length) if length == "Count" else ("prim", length)))
        else:
            fields.append((name, draw(specs(depth + 1))))
    return ("struct", named, fields)


def draw_value(draw: Any, spec: Any, depth: int = 0) -> Any:
    kind = spec[0]
    if kind == "prim":
        p = spec[1]
        if p in INT_RANGES:
            return draw(st.integers(*INT_RANGES[p]))
        if p == "float":
            return draw(st.floats(width=32, allow_nan=False))
        if p == "double":
            return draw(st.floats(allow_nan=False))
        if p == "boolean":
            return draw(st.booleans())
        if p == "char":
            return draw(st.characters(max_codepoint=255))
        return draw(st.text(max_size=8))
    if kind == "ref":
        return draw_value(draw, NAMED_SPECS[spec[1]], depth + 1)
    if kind == "enum":
        return draw(st.sampled_from(spec[1]))
    if kind == "ptr":
        if depth > 6 or draw(st.booleans()):
            return None
        return draw_value(draw, spec[1], depth + 1)
    if kind == "fixed":
        return draw_array(draw, spec[1], spec[2], depth)
    fields = spec[2]
    length_fields = {j for _, s in fields if s[0] == "var" for j in s[2]}
    values: list[Any] = []
    for j, (_, fspec) in enumerate(fields):
        if j in length_fields:
            values.append(draw(st.integers(0, 3)))
        elif fspec[0] == "var":
            values.append(draw_array(draw, fspec[1], [values[k] for k in fspec[2]], depth))
        else:
            values.append(draw_value(draw, fspec, depth + 1))
    if spec[1]:
        return {name: v for (name, _), v in zip(fields, values)}
    return tuple(values) if draw(st.booleans()) else values


def draw_array(draw: Any, elem: Any, dims: list[int], depth: int) -> Any:
    if len(dims) == 1:
        return [draw_value(draw, elem, depth + 1) for _ in range(dims[0])]
    return [draw_array(draw, elem, dims[1:], depth) for _ in range(dims[0])]


@st.composite
def format_and_value(draw: Any) -> tuple[str, Any]:
    spec = draw(specs())
    return render(spec), draw_value(draw, spec)


def has_nan(value: Any) -> bool:
    if isinstance(value, float):
        return math.isnan(value)
    if isinstance(value, (list, tuple)):
        return any(has_nan(v) for v in value)
    if isinstance(value, dict):
        return any(has_nan(v) for v in value.values())
    return False


PROPERTY = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPERTY
@given(format_and_value(), st.randoms(use_true_random=False))
def test_round_trip(case: tuple[str, Any], rnd: Any) -> None:
    text, value = case
    f = REG.compile(text)
    raw = f.encode(value)
    assert raw == f._encode_reference(value)
    if f.fixed_size is not None:
        assert len(raw) == f.fixed_size
    decoded = f.decode(raw)
    assert as_json(decoded) == as_json(value)
    assert as_json(f._decode_reference(raw)) == as_json(decoded)
    f.check(raw)
    assert f.encode(decoded) == raw
    # whitespace is free: a spaced-out text is the same (cached) Format
    spaced = "".join(c + rnd.choice(["", "", " ", "\t", "\n "]) if c in "{}[]<>*:," else c for c in text)
    assert REG.compile(spaced) is f


@st.composite
def format_and_bytes(draw: Any) -> tuple[str, bytes]:
    text, value = draw(format_and_value())
    raw = REG.compile(text).encode(value)
    how = draw(st.sampled_from(["random", "truncate", "extend", "flip"]))
    if how == "random" or not raw:
        return text, draw(st.binary(max_size=48))
    if how == "truncate":
        return text, raw[: draw(st.integers(0, len(raw) - 1))]
    if how == "extend":
        return text, raw + draw(st.binary(min_size=1, max_size=4))
    i = draw(st.integers(0, len(raw) - 1))
    return text, raw[:i] + bytes([raw[i] ^ draw(st.integers(1, 255))]) + raw[i + 1:]


@PROPERTY
@given(format_and_bytes())
def test_decode_raises_only_data_error(case: tuple[str, bytes]) -> None:
    text, raw = case
    f = REG.compile(text)
    try:
        value = f.decode(raw)
    except DataError:
        with pytest.raises(DataError):
            f.check(raw)
        with pytest.raises(DataError):
            f._decode_reference(raw)
        return
    f.check(raw)
    assert as_json(f._decode_reference(raw)) == as_json(value) or has_nan(value)
    if not has_nan(value):
        assert f.encode(value) == raw  # the byte stream is canonical


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**65), 2**65) | st.floats() | st.text(max_size=3),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(["x", "y", "f0", "f1"]), inner, max_size=3),
    max_leaves=12,
)


@PROPERTY
@given(st.data())
def test_encode_raises_only_data_error(data: Any) -> None:
    f = REG.compile(render(data.draw(specs())))
    value = data.draw(json_values)
    try:
        raw = f.encode(value)
    except DataError:
        with pytest.raises(DataError):
            f._encode_reference(value)
        return
    assert raw == f._encode_reference(value)


FORMAT_CHARS = "{}[]<>*:, \t\n" + "0123456789" + "abcdefghijklmnopqrstuvwxyz" + "ABC_$é"
TOKENS = ["{", "}", "[", "]", "<", ">", "*", ":", ",", " ", "int", "double", "string", "enum", "boolean",
          "A", "B", "x", "y", "1", "2", "0", "Point", "List", "Nope", "ulong", "char"]


@PROPERTY
@given(st.one_of(st.text(alphabet=FORMAT_CHARS, max_size=30),
                 st.lists(st.sampled_from(TOKENS), max_size=16).map("".join),
                 st.text(max_size=12)))
def test_parser_raises_only_format_error(text: str) -> None:
    try:
        f = REG.compile(text)
    except FormatError as e:
        assert 0 <= e.position <= len(text)
        assert e.text == text
        return
    assert REG.compile(f.text) is f  # the canonical text means the same



def test_huge_empty_dimensions_are_refused_not_built():
    """(2**64 - 1, 0) holds no element, so no byte bounds it: decode must refuse, not hang."""
    import struct

    from tca.errors import DataError
    from tca.formats import compile_format

    f = compile_format("{ulong, ulong, <int:1,2>}")
    with pytest.raises(DataError, match="nested lists"):
        f.decode(struct.pack("<QQ", 2**64 - 1, 0))
    assert f.decode(struct.pack("<QQ", 3, 0)) == (3, 0, [[], [], []])
