"""(Re)write modules/vectors/vectors.json, the cross-language format test vectors.

Run ``python -m tca.vectors.generate`` (add ``--check`` to only verify the
file is up to date). Every valid vector's bytes are assembled here by hand
from the byte-stream rules in README.md (helpers ``i32``, ``f64``, ``s`` ...),
independently of the codec; the script then checks that modules.formats
agrees on every vector before writing anything.
"""
from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
OUT = HERE / "vectors.json"


# ----------------------------------------------------------------------------- byte helpers


def _p(code: str, *values: Any) -> bytes:
    return struct.pack("<" + code, *values)


def i8(x: int) -> bytes: return _p("b", x)
def u8(x: int) -> bytes: return _p("B", x)
def i16(x: int) -> bytes: return _p("h", x)
def u16(x: int) -> bytes: return _p("H", x)
def i32(x: int) -> bytes: return _p("i", x)
def u32(x: int) -> bytes: return _p("I", x)
def i64(x: int) -> bytes: return _p("q", x)
def u64(x: int) -> bytes: return _p("Q", x)
def f32(x: float) -> bytes: return _p("f", x)
def f64(x: float) -> bytes: return _p("d", x)


def s(text: str) -> bytes:
    """string: u32 byte length + UTF-8."""
    raw = text.encode("utf-8")
    return u32(len(raw)) + raw


NULL = b"\x00"  # pointer: null
SOME = b"\x01"  # pointer: a value follows


def cat(*parts: bytes) -> bytes:
    return b"".join(parts)


# ----------------------------------------------------------------------------- the vectors

# The limits of README.md §5 (the same values as modules/format_limits.py, written
# here again so that the vectors do not depend on the code under test).
MAX_TEXT_LENGTH = 65536
MAX_NESTING = 32
MAX_FIELDS = 1024
MAX_LABELS = 4096
MAX_DIMENSIONS = 16
MAX_ARRAY_ELEMENTS = 2**24
MAX_NODES = 65536
MAX_MIN_SIZE = 16 * 2**20
EMPTY_LISTS_FREE = 65536


def nested(levels: int, inner: str) -> str:
    """``{a: {a: ... inner}}``: ``levels`` named structs around ``inner``."""
    return "{a: " * levels + inner + "}" * levels


def nested_value(levels: int, inner: Any) -> Any:
    for _ in range(levels):
        inner = {"a": inner}
    return inner


def lists(levels: int, inner: Any) -> Any:
    for _ in range(levels):
        inner = [inner]
    return inner


# Twice<k> = {a: Twice<k-1>, b: Twice<k-1>}: a name, a struct and twice the one below,
# so 2**(k+2) - 2 nodes (Twice0 = double: 2); Twice14 = 65534 <= MAX_NODES.
TWICE = {"Twice0": "double", **{f"Twice{k}": f"{{a: Twice{k - 1}, b: Twice{k - 1}}}" for k in range(1, 15)}}
assert 2**(14 + 2) - 2 <= MAX_NODES < 1 + 2 * (2**(14 + 2) - 2)

FORMATS: dict[str, str] = {
    "Point": "{x: double, y: double}",
    "Pose": "{x: double, y: double, theta: double}",
    "Meters": "double",
    "Count": "uint",
    "Color": "{enum RED, GREEN, BLUE}",
    "List": "{int, *List}",
    "Tree": "{value: int, left: *Tree, right: *Tree}",
    "Path": "{n: Count, points: <Point:n>}",
    "Node": "{name: string, edges: *Edge}",
    "Edge": "{weight: float, to: Node, next: *Edge}",
    # -- at the limits (README.md §5); each is within them in any order of definition
    "Deep": nested(MAX_NESTING - 1, "int"),  # compiled as "Deep": the name + 31 structs = 32
    "Half": f"[double:{MAX_MIN_SIZE // 16}]",  # 8 MiB
    **TWICE,
}

VALID: list[tuple[str, str, Any, bytes]] = [
    # -- primitives
    ("char_ascii", "char", "A", u8(65)),
    ("char_latin1", "char", "\u00e9", u8(0xE9)),
    ("char_nul", "char", "\u0000", u8(0)),
    ("char_max", "char", "\u00ff", u8(255)),
    ("byte_min", "byte", -128, i8(-128)),
    ("byte_max", "byte", 127, i8(127)),
    ("ubyte_min", "ubyte", 0, u8(0)),
    ("ubyte_max", "ubyte", 255, u8(255)),
    ("short_min", "short", -32768, i16(-32768)),
    ("short_max", "short", 32767, i16(32767)),
    ("ushort_min", "ushort", 0, u16(0)),
    ("ushort_max", "ushort", 65535, u16(65535)),
    ("int_min", "int", -(2**31), i32(-(2**31))),
    ("int_max", "int", 2**31 - 1, i32(2**31 - 1)),
    ("int_minus_one", "int", -1, i32(-1)),
    ("uint_min", "uint", 0, u32(0)),
    ("uint_max", "uint", 2**32 - 1, u32(2**32 - 1)),
    ("long_min", "long", -(2**63), i64(-(2**63))),
    ("long_max", "long", 2**63 - 1, i64(2**63 - 1)),
    ("ulong_min", "ulong", 0, u64(0)),
    ("ulong_max", "ulong", 2**64 - 1, u64(2**64 - 1)),
    ("float_one_and_half", "float", 1.5, f32(1.5)),
    ("float_negative", "float", -0.15625, f32(-0.15625)),
    ("float_negative_zero", "float", -0.0, f32(-0.0)),
    ("float_2_pow_24", "float", 16777216.0, f32(16777216.0)),
    ("double_zero", "double", 0.0, f64(0.0)),
    ("double_tenth", "double", 0.1, f64(0.1)),
    ("double_negative", "double", -1024.75, f64(-1024.75)),
    ("double_2_pow_minus_20", "double", 9.5367431640625e-07, f64(2.0**-20)),
    ("double_large", "double", 1e15, f64(1e15)),
    ("boolean_true", "boolean", True, u8(1)),
    ("boolean_false", "boolean", False, u8(0)),
    ("string_empty", "string", "", u32(0)),
    ("string_ascii", "string", "hello", s("hello")),
    ("string_utf8", "string", "h\u00e9llo w\u00f6rld \u2713 \U0001f916", s("h\u00e9llo w\u00f6rld \u2713 \U0001f916")),
    ("string_escapes", "string", "tab\tnl\n\"q\"\\ nul\u0000", s("tab\tnl\n\"q\"\\ nul\u0000")),
    ("empty_format", "", None, b""),
    # -- structs
    ("struct_positional", "{int, string}", [42, "answer"], cat(i32(42), s("answer"))),
    ("struct_named", "{x: double, y: double}", {"x": 1.5, "y": -2.0}, cat(f64(1.5), f64(-2.0))),
    ("struct_one_field", "{ubyte}", [7], u8(7)),
    ("struct_whitespace", " {\tint ,\n string } ", [-5, ""], cat(i32(-5), u32(0))),
    ("struct_nested", "{id: int, pose: {x: double, y: double, theta: double}, tags: [string:2]}",
     {"id": 3, "pose": {"x": 1.0, "y": 2.0, "theta": -0.5}, "tags": ["a", "bc"]},
     cat(i32(3), f64(1.0), f64(2.0), f64(-0.5), s("a"), s("bc"))),
    ("struct_all_fixed", "{char, byte, short, int, long, float, double, boolean}",
     ["z", -1, -2, -3, -4, 0.5, 0.25, True],
     cat(u8(ord("z")), i8(-1), i16(-2), i32(-3), i64(-4), f32(0.5), f64(0.25), u8(1))),
    ("struct_field_named_like_types", "{int: int, enum: string}", {"int": 1, "enum": "e"},
     cat(i32(1), s("e"))),
    # -- fixed arrays
    ("fixed_array_double", "[double:3]", [1.0, 2.0, 3.0], cat(f64(1.0), f64(2.0), f64(3.0))),
    ("fixed_array_2d", "[int:2,3]", [[1, 2, 3], [4, 5, 6]], cat(*map(i32, [1, 2, 3, 4, 5, 6]))),
    ("fixed_array_3d", "[ubyte:2,2,2]", [[[1, 2], [3, 4]], [[5, 6], [7, 8]]], bytes(range(1, 9))),
    ("fixed_array_strings", "[string:2]", ["", "x"], cat(u32(0), s("x"))),
    ("fixed_array_structs", "[{short, char}:2]", [[1, "a"], [-1, "b"]],
     cat(i16(1), u8(97), i16(-1), u8(98))),
    ("fixed_array_of_arrays", "[[short:2]:2]", [[1, 2], [3, 4]], cat(*map(i16, [1, 2, 3, 4]))),
    ("fixed_array_booleans", "[boolean:4]", [True, False, False, True], bytes([1, 0, 0, 1])),
    ("fixed_array_chars", "[char:3]", ["a", "b", "\u00ff"], bytes([97, 98, 255])),
    ("fixed_array_mixed_struct", "{int, double, [float:3]}", [1, 2.0, [0.5, -0.5, 8.0]],
     cat(i32(1), f64(2.0), f32(0.5), f32(-0.5), f32(8.0))),
    # -- variable arrays
    ("var_array_doubles", "{int, <double:1>}", [3, [0.5, 1.5, 2.5]],
     cat(i32(3), f64(0.5), f64(1.5), f64(2.5))),
    ("var_array_empty", "{int, <double:1>}", [0, []], i32(0)),
    ("var_array_by_name", "{n: uint, data: <int:n>}", {"n": 2, "data": [-1, 1]},
     cat(u32(2), i32(-1), i32(1))),
    ("var_array_2d", "{int, int, <int:1,2>}", [2, 3, [[1, 2, 3], [4, 5, 6]]],
     cat(i32(2), i32(3), *map(i32, [1, 2, 3, 4, 5, 6]))),
    ("var_array_2d_zero_columns", "{int, int, <int:1,2>}", [2, 0, [[], []]], cat(i32(2), i32(0))),
    ("var_array_2d_zero_rows", "{int, int, <int:1,2>}", [0, 5, []], cat(i32(0), i32(5))),
    ("var_array_strings", "{ubyte, <string:1>}", [2, ["ab", "\u00e9"]], cat(u8(2), s("ab"), s("\u00e9"))),
    ("var_array_structs", "{int, <{x: double, y: double}:1>}", [2, [{"x": 0.0, "y": 1.0}, {"x": 2.5, "y": -1.0}]],
     cat(i32(2), f64(0.0), f64(1.0), f64(2.5), f64(-1.0))),
    ("var_array_shared_length", "{short, <char:1>, <boolean:1>}", [2, ["o", "k"], [False, True]],
     cat(i16(2), b"ok", bytes([0, 1]))),
    ("var_array_ulong_length", "{ulong, <ubyte:1>}", [3, [1, 2, 255]], cat(u64(3), bytes([1, 2, 255]))),
    ("var_array_of_pointers", "{byte, <*int:1>}", [3, [None, 7, None]], cat(i8(3), NULL, SOME, i32(7), NULL)),
    ("var_array_length_later_field", "{int, string, <long:1>}", [1, "s", [-(2**63)]],
     cat(i32(1), s("s"), i64(-(2**63)))),
    # -- pointers
    ("pointer_null", "*int", None, NULL),
    ("pointer_int", "*int", 5, cat(SOME, i32(5))),
    ("pointer_in_struct_null", "{int, *string}", [1, None], cat(i32(1), NULL)),
    ("pointer_in_struct_value", "{int, *string}", [1, "hi"], cat(i32(1), SOME, s("hi"))),
    ("pointer_to_struct", "*{x: double}", {"x": 4.0}, cat(SOME, f64(4.0))),
    ("pointer_array", "[*short:3]", [1, None, -1], cat(SOME, i16(1), NULL, SOME, i16(-1))),
    # -- enums
    ("enum_first", "{enum RED, GREEN, BLUE}", "RED", u32(0)),
    ("enum_last", "{ enum RED , GREEN , BLUE }", "BLUE", u32(2)),
    ("enum_array", "[{enum A, B}:3]", ["B", "A", "B"], cat(u32(1), u32(0), u32(1))),
    # -- named formats
    ("named_point", "Point", {"x": 1.0, "y": 2.0}, cat(f64(1.0), f64(2.0))),
    ("named_alias", "{Meters, Meters}", [0.5, 1.5], cat(f64(0.5), f64(1.5))),
    ("named_enum", "Color", "GREEN", u32(1)),
    ("named_in_var_array", "{int, <Point:1>}", [1, [{"x": -1.0, "y": 1.0}]], cat(i32(1), f64(-1.0), f64(1.0))),
    ("named_length_alias", "Path", {"n": 2, "points": [{"x": 0.0, "y": 0.0}, {"x": 1.0, "y": 0.5}]},
     cat(u32(2), f64(0.0), f64(0.0), f64(1.0), f64(0.5))),
    ("named_nested", "{pose: Pose, color: Color}", {"pose": {"x": 0.0, "y": 1.0, "theta": 3.0}, "color": "BLUE"},
     cat(f64(0.0), f64(1.0), f64(3.0), u32(2))),
    ("recursive_list_empty_tail", "List", [1, None], cat(i32(1), NULL)),
    ("recursive_list_three", "List", [1, [2, [3, None]]],
     cat(i32(1), SOME, i32(2), SOME, i32(3), NULL)),
    ("recursive_pointer_to_list", "*List", [9, None], cat(SOME, i32(9), NULL)),
    ("recursive_tree", "Tree", {"value": 2, "left": {"value": 1, "left": None, "right": None},
                                "right": {"value": 3, "left": None, "right": None}},
     cat(i32(2), SOME, i32(1), NULL, NULL, SOME, i32(3), NULL, NULL)),
    ("mutual_recursion", "Node",
     {"name": "a", "edges": {"weight": 0.5, "to": {"name": "b", "edges": None}, "next": None}},
     cat(s("a"), SOME, f32(0.5), s("b"), NULL, NULL)),
    # -- the largest accepted (README.md §5)
    ("limit_text_length", "int" + " " * (MAX_TEXT_LENGTH - 3), 7, i32(7)),
    ("limit_nesting", "{" * MAX_NESTING + "int" + "}" * MAX_NESTING, lists(MAX_NESTING, 1), i32(1)),
    ("limit_nesting_through_names", "Deep", nested_value(MAX_NESTING - 1, -1), i32(-1)),
    ("limit_fields", "{" + ", ".join(["ubyte"] * MAX_FIELDS) + "}", list(range(256)) * (MAX_FIELDS // 256),
     bytes(range(256)) * (MAX_FIELDS // 256)),
    ("limit_labels", "{enum " + ", ".join(f"L{i}" for i in range(MAX_LABELS)) + "}", f"L{MAX_LABELS - 1}",
     u32(MAX_LABELS - 1)),
    ("limit_dimensions", f"[ubyte:{','.join(['1'] * MAX_DIMENSIONS)}]", lists(MAX_DIMENSIONS, 7), u8(7)),
    ("limit_var_dimensions", f"{{ubyte, <ubyte:{','.join(['1'] * MAX_DIMENSIONS)}>}}",
     [1, lists(MAX_DIMENSIONS, 5)], bytes([1, 5])),
    ("limit_size_pointer", "{int, *Half}", [3, None], cat(i32(3), NULL)),
]

INVALID_FORMATS: list[tuple[str, int]] = [
    ("{int, string", 12),          # unexpected end
    ("{int,, string}", 5),         # a type expected
    ("{x: int, double}", 9),       # named and positional mixed
    ("{int, y: double}", 6),       # positional and named mixed
    ("{x: int, x: double}", 9),    # duplicate field name
    ("{}", 1),                     # empty struct
    ("[int:0]", 5),                # zero dimension
    ("[int:2,]", 7),               # missing dimension
    ("[int]", 4),                  # missing ':'
    ("<int:1>", 0),                # variable array outside a struct
    ("{int, [<int:1>:2]}", 7),     # variable array not directly a field
    ("{<int:1>, int}", 6),         # length field not before the array
    ("{int, <int:2>}", 11),        # length field is the array itself
    ("{double, <int:1>}", 14),     # length field not an integer
    ("{string, <int:1>}", 14),     # length field not an integer
    ("{int, <int:n>}", 11),        # field name in a positional struct
    ("{n: int, d: <double:m>}", 20),  # no such field
    ("{enum A, B, A}", 12),        # duplicate label
    ("{enum}", 5),                 # no labels
    ("**int", 1),                  # pointer to pointer
    ("int int", 4),                # trailing token
    ("{int, $}", 6),               # bad character
    ("{int, \u00e9}", 6),          # non-ASCII character
    ("Undefined", 0),              # undefined name
    ("{int, *Nope}", 7),           # undefined name under a pointer
    ("{Point, <int:1>}", 13),      # named length field not an integer
    ("[int:3", 6),                 # unexpected end
    ("enum", 0),                   # enum outside braces
    ("{int: }", 6),                # missing field type
    ("[int:2147483648]", 5),       # dimension too large
    # -- limits (README.md §5)
    ("int" + " " * (MAX_TEXT_LENGTH - 2), MAX_TEXT_LENGTH),        # text too long
    ("{" * (MAX_NESTING + 1) + "int" + "}" * (MAX_NESTING + 1), MAX_NESTING),  # structs too deep
    ("[" * (MAX_NESTING + 1) + "int" + ":1]" * (MAX_NESTING + 1), MAX_NESTING),  # arrays too deep
    ("*{int, " * (MAX_NESTING // 2) + "*int" + "}" * (MAX_NESTING // 2), 7 * (MAX_NESTING // 2)),  # pointers
    ("{x: " * MAX_NESTING + "Point" + "}" * MAX_NESTING, 4 * MAX_NESTING),  # a name too deep
    ("{Deep}", 1),                 # too deep through a name
    ("*Deep", 1),                  # too deep through a name
    ("{" + ", ".join(["int"] * (MAX_FIELDS + 1)) + "}", 1 + 5 * MAX_FIELDS),  # too many fields
    ("{enum " + ", ".join(f"L{i}" for i in range(MAX_LABELS + 1)) + "}",
     len("{enum " + ", ".join(f"L{i}" for i in range(MAX_LABELS))) + 2),  # too many labels
    (f"[int:{','.join(['1'] * (MAX_DIMENSIONS + 1))}]", 5 + 2 * MAX_DIMENSIONS),  # too many dimensions
    (f"{{int, <int:{','.join(['1'] * (MAX_DIMENSIONS + 1))}>}}", 11 + 2 * MAX_DIMENSIONS),
    (f"[int:{MAX_ARRAY_ELEMENTS + 1}]", 5),                       # too many elements
    ("[int:4096,4097]", 10),                                     # too many elements (product)
    ("{Twice14, Twice14}", 10),    # too many nodes through names
    (f"[double:{MAX_MIN_SIZE // 8 + 1}]", 0),                     # a value would take > 16 MiB
    (f"{{int, [double:{MAX_MIN_SIZE // 8}]}}", 0),                # the struct, not the array
    (f"{{int, [double:{MAX_MIN_SIZE // 8 + 1}]}}", 6),            # the array
    (f"*[double:{MAX_MIN_SIZE // 8 + 1}]", 1),                    # under a pointer too
    (f"{{int, <[double:{MAX_MIN_SIZE // 8 + 1}]:1>}}", 7),        # a variable array's element
    ("[[int:4096]:4097]", 0),                                    # nested arrays
    ("{Half, Half, byte}", 0),                                   # through names
    ("[Half:3]", 0),                                             # through names
]

INVALID_BYTES: list[tuple[str, bytes]] = [
    ("int", bytes(3)),                                  # truncated
    ("int", bytes(5)),                                  # trailing byte
    ("double", b""),                                    # empty
    ("char", b""),                                      # empty
    ("", b"\x00"),                                      # no-data format with data
    ("boolean", b"\x02"),                               # bad boolean
    ("[boolean:2]", b"\x00\x03"),                       # bad boolean in an array
    ("{enum A, B}", u32(2)),                            # enum index out of range
    ("*int", b"\x02" + i32(1)),                         # bad pointer flag
    ("*int", SOME + bytes(2)),                          # truncated pointee
    ("string", b"\x01\x00"),                            # truncated length
    ("string", u32(5) + b"abc"),                        # truncated contents
    ("string", u32(1) + b"\xff"),                       # invalid UTF-8
    ("string", u32(2) + b"\xc0\x80"),                   # overlong UTF-8
    ("string", u32(3) + b"\xed\xa0\x80"),               # UTF-8 encoded surrogate
    ("{int, string}", cat(i32(1), s("x"), b"\x00")),    # trailing byte
    ("{int, <double:1>}", cat(i32(2), f64(1.0))),       # fewer elements than the length says
    ("{int, <double:1>}", cat(i32(-1), f64(1.0))),      # negative length
    ("{int, int, <int:1,2>}", cat(i32(-1), i32(-1), i32(0))),  # negative lengths (product 1)
    ("{ulong, <ubyte:1>}", cat(u64(2**64 - 1), b"\x01")),  # huge length
    ("List", cat(i32(1), SOME, i32(2))),                # truncated recursive list
    ("List", cat(i32(1), b"\x05")),                     # bad flag deep inside
    ("[{enum A, B, C}:2]", cat(u32(0), u32(3))),        # bad enum in an array
    # more lists without elements than one decode may build (README.md §5)
    ("{uint, uint, <int:1,2>}", cat(u32(EMPTY_LISTS_FREE + 100), u32(0))),
    ("{uint, uint, <int:1,2>, <int:1,2>}", cat(u32(EMPTY_LISTS_FREE // 2 + 100), u32(0))),  # together
]

INVALID_VALUES: list[tuple[str, Any]] = [
    ("int", 2**31),
    ("int", -(2**31) - 1),
    ("int", 1.5),
    ("int", 1.0),
    ("int", True),
    ("int", "1"),
    ("ubyte", -1),
    ("ulong", 2**64),
    ("long", 2**63),
    ("double", "a"),
    ("double", True),
    ("double", None),
    ("boolean", 1),
    ("boolean", "true"),
    ("string", 5),
    ("string", None),
    ("char", "ab"),
    ("char", ""),
    ("char", "\u20ac"),
    ("{x: double, y: double}", {"x": 1.0}),
    ("{x: double, y: double}", {"x": 1.0, "y": 2.0, "z": 3.0}),
    ("{x: double, y: double}", [1.0, 2.0]),
    ("{int, string}", [1, "a", 2]),
    ("{int, string}", {"a": 1}),
    ("[double:3]", [1.0, 2.0]),
    ("[int:2,2]", [[1, 2], [3]]),
    ("{int, <double:1>}", [2, [1.0]]),
    ("{int, <double:1>}", [-1, []]),
    ("{int, int, <int:1,2>}", [2, 2, [[1, 2], [3]]]),
    ("{enum A, B}", "C"),
    ("{enum A, B}", 2),
    ("*int", "x"),
    ("", 0),
    ("List", [1, [2, "x"]]),
]


# ----------------------------------------------------------------------------- building


# ----------------------------------------------------------------------------- protocol vectors
# The message header (PROTOCOL.md §3) and error payloads (§7), assembled by hand here too.

def header(version: int, cls: int, flags: int, id: int, parent: int, timeout_ms: int, sender: str, name: str,
           ext: bytes | None = None) -> bytes:
    sb, nb = sender.encode(), name.encode()
    out = cat(u8(version), u8(cls), u16(flags), u64(id), u64(parent), u32(timeout_ms), u8(len(sb)), sb,
              u8(len(nb)), nb)
    return out + (u32(len(ext)) + ext if ext is not None else b"")


def _fields(cls: int, flags: int, id: int, parent: int, timeout_ms: int, sender: str, name: str,
            ext: Any = None) -> dict[str, Any]:
    return {"version": 2, "class": cls, "flags": flags, "id": id, "parent": parent, "timeout_ms": timeout_ms,
            "sender": sender, "name": name, "ext": ext}


_EXT = b'{"label":"g1","constraints":["end(g1.achievement) <= start(g2.achievement)"]}'
_EXT_DOC = {"label": "g1", "constraints": ["end(g1.achievement) <= start(g2.achievement)"]}

# (name, bytes, fields): decode(bytes) == fields; without an extension also encode(fields) == bytes
HEADERS: list[tuple[str, bytes, dict[str, Any]]] = [
    ("query", header(2, 1, 0, 1, 0, 0, "asker", "range"), _fields(1, 0, 1, 0, 0, "asker", "range")),
    ("inform_log_data", header(2, 2, 0x1, 7, 0, 2500, "a", "b.c"), _fields(2, 0x1, 7, 0, 2500, "a", "b.c")),
    ("broadcast_max_ids", header(2, 3, 0, 2**64 - 1, 2**64 - 1, 2**32 - 1, "tick.src", "tick"),
     _fields(3, 0, 2**64 - 1, 2**64 - 1, 2**32 - 1, "tick.src", "tick")),
    ("goal_task_flags", header(2, 4, 0x10 | 0x80, 42, 12, 0, "planner", "fetch"),
     _fields(4, 0x90, 42, 12, 0, "planner", "fetch")),
    ("utf8_names", header(2, 1, 0, 3, 0, 0, "mödule", "nämé"), _fields(1, 0, 3, 0, 0, "mödule", "nämé")),
    ("long_names", header(2, 5, 0, 9, 0, 0, "m" * 128, "n" * 128), _fields(5, 0, 9, 0, 0, "m" * 128, "n" * 128)),
    ("goal_with_extension", header(2, 4, 0x2, 5, 0, 0, "planner", "fetch", _EXT),
     _fields(4, 0x2, 5, 0, 0, "planner", "fetch", _EXT_DOC)),
]

_OK = header(2, 1, 0, 1, 0, 0, "asker", "range")
# (name, bytes): decoding fails (central answers bad_request)
INVALID_HEADERS: list[tuple[str, bytes]] = [
    ("empty", b""),
    ("too_short", _OK[:25]),
    ("version_1", b"\x01" + _OK[1:]),
    ("version_3", b"\x03" + _OK[1:]),
    ("truncated_sender", header(2, 1, 0, 1, 0, 0, "asker", "")[:27]),
    ("truncated_name", _OK[:-1]),
    ("trailing_byte", _OK + b"\x00"),
    ("ext_flag_without_length", header(2, 4, 0x2, 5, 0, 0, "planner", "fetch")),
    ("ext_length_too_long", header(2, 4, 0x2, 5, 0, 0, "planner", "fetch")[:] + u32(10) + b"{}"),
    ("ext_not_an_object", header(2, 4, 0x2, 5, 0, 0, "planner", "fetch", b"[1]")),
    ("ext_not_json", header(2, 4, 0x2, 5, 0, 0, "planner", "fetch", b"{x")),
    ("sender_not_utf8", header(2, 1, 0, 1, 0, 0, "ab", "range").replace(b"ab", b"\xff\xfe")),
]

# (name, payload bytes, kind, message, context): parsing the payload gives them
ERRORS: list[tuple[str, bytes, str, str, dict[str, Any]]] = [
    ("no_handler", b'{"kind": "no_handler", "message": "message \'range\' from \'asker\': no module handles it now", '
                   b'"msg": "range"}', "no_handler", "message 'range' from 'asker': no module handles it now",
     {"msg": "range"}),
    ("handler_failed_with_module", b'{"kind":"handler_failed","message":"ZeroDivisionError: division by zero",'
                                   b'"msg":"div","module":"calc"}', "handler_failed",
     "ZeroDivisionError: division by zero", {"msg": "div", "module": "calc"}),
    ("task_failed_with_data", b'{"kind": "task_failed", "message": "cup not found", "data": {"tried": [1, 2]}}',
     "task_failed", "cup not found", {"data": {"tried": [1, 2]}}),
    ("inconsistent_conflict", b'{"kind": "inconsistent", "message": "refused", "conflict": [{"type": "constraint", '
                              b'"id": "c1", "expr": "x <= 1", "owner": "m"}]}', "inconsistent", "refused",
     {"conflict": [{"type": "constraint", "id": "c1", "expr": "x <= 1", "owner": "m"}]}),
    ("parse_error_position", b'{"kind": "parse_error", "message": "bad", "position": 4}', "parse_error", "bad",
     {"position": 4}),
    ("zenoh_bare_timeout", b"Timeout", "timeout", "Timeout", {}),
    ("zenoh_bare_text", b"link closed", "error", "link closed", {}),
    ("json_without_kind", b'{"message": "x"}', "error", '{"message": "x"}', {}),
]

# The kinds central passes on from a handler (PROTOCOL.md §7); any other becomes handler_failed.
HANDLER_KINDS = ["bad_data", "bad_request", "denied", "handler_failed", "module_died", "no_handler", "refused",
                 "task_failed", "timeout", "unknown_message"]
# Kinds a handler may not send: central answers the sender handler_failed instead.
NOT_HANDLER_KINDS = ["not_found", "inconsistent", "parse_error", "blackboard", "internal", "no_such_kind", ""]


def build_protocol() -> dict[str, Any]:
    """The protocol sections, after checking modules.protocol against them."""
    from tca.protocol import HANDLER_KINDS as PY_KINDS
    from tca.protocol import pack_ext, pack_header, parse_error_payload, unpack_header

    assert sorted(PY_KINDS) == HANDLER_KINDS, sorted(PY_KINDS)
    for name, raw, f in HEADERS:
        h = unpack_header(raw)
        got = {"version": h.version, "class": h.cls, "flags": h.flags, "id": h.id, "parent": h.parent,
               "timeout_ms": h.timeout_ms, "sender": h.sender, "name": h.name,
               "ext": json.loads(h.ext) if h.ext else None}
        assert got == f, f"header {name}: {got}"
        if f["ext"] is None:
            again = pack_header(f["class"], f["id"], f["sender"].encode(), f["name"].encode(), f["parent"],
                                f["timeout_ms"], f["flags"])
            assert again == raw, f"header {name}: packs as {again.hex()}"
        else:
            again = pack_header(f["class"], f["id"], f["sender"].encode(), f["name"].encode(), f["parent"],
                                f["timeout_ms"], f["flags"]) + pack_ext(f["ext"])
            assert json.loads(unpack_header(again).ext) == f["ext"]
    for name, raw in INVALID_HEADERS:
        try:
            unpack_header(raw)
        except ValueError:
            pass
        else:
            raise AssertionError(f"invalid header {name} decoded")
    for name, raw, kind, message, ctx in ERRORS:
        doc = parse_error_payload(raw)
        assert doc.get("kind") == kind and doc.get("message") == message, f"error {name}: {doc}"
        for k, v in ctx.items():
            assert doc.get(k) == v, f"error {name}: {k} = {doc.get(k)!r}"
    return {
        "headers": [{"name": n, "hex": r.hex(), "fields": f} for n, r, f in HEADERS],
        "invalid_headers": [{"name": n, "hex": r.hex()} for n, r in INVALID_HEADERS],
        "errors": [{"name": n, "payload_hex": r.hex(), "kind": k, "message": m, "context": c}
                   for n, r, k, m, c in ERRORS],
        "handler_kinds": HANDLER_KINDS,
        "not_handler_kinds": NOT_HANDLER_KINDS,
    }


def build() -> dict[str, Any]:
    """The vectors document, after checking modules.formats against every vector."""
    sys.path.insert(0, str(HERE.parent.parent))
    from tca.errors import DataError, FormatError
    from tca.formats import FormatRegistry

    reg = FormatRegistry()
    for name, text in FORMATS.items():
        reg.define(name, text)

    names = [v[0] for v in VALID]
    assert len(names) == len(set(names)), "duplicate vector names"
    for name, text, value, raw in VALID:
        f = reg.compile(text)
        got = f.encode(value)
        assert got == raw, f"{name}: encode gives {got.hex()}, expected {raw.hex()}"
        assert _normal(f.decode(raw)) == value, f"{name}: decode gives {f.decode(raw)!r}"
    for text, pos in INVALID_FORMATS:
        try:
            reg.compile(text)
        except FormatError as e:
            assert e.position == pos, f"{text!r}: position {e.position}, expected {pos}"
        else:
            raise AssertionError(f"{text!r} compiled")
    for text, raw in INVALID_BYTES:
        try:
            reg.compile(text).decode(raw)
        except DataError:
            pass
        else:
            raise AssertionError(f"{text!r} decoded {raw.hex()}")
    for text, value in INVALID_VALUES:
        try:
            reg.compile(text).encode(value)
        except DataError:
            pass
        else:
            raise AssertionError(f"{text!r} encoded {value!r}")

    return {
        "version": 1,
        "formats": FORMATS,
        "valid": [{"name": n, "format": t, "value": v, "hex": r.hex()} for n, t, v, r in VALID],
        "invalid_formats": [{"format": t, "position": p} for t, p in INVALID_FORMATS],
        "invalid_bytes": [{"format": t, "hex": r.hex()} for t, r in INVALID_BYTES],
        "invalid_values": [{"format": t, "value": v} for t, v in INVALID_VALUES],
        **build_protocol(),
    }


def _normal(value: Any) -> Any:
    """A decoded value as JSON would hold it (tuples become lists)."""
    if isinstance(value, (list, tuple)):
        return [_normal(v) for v in value]
    if isinstance(value, dict):
        return {k: _normal(v) for k, v in value.items()}
    return value


def render(doc: dict[str, Any]) -> str:
    """The JSON text: one vector per line, so diffs stay readable."""
    def dump(value: Any) -> str:
        return json.dumps(value, ensure_ascii=False)

    lines = ["{", f'  "version": {doc["version"]},', '  "formats": {']
    items = list(doc["formats"].items())
    for i, (name, text) in enumerate(items):
        lines.append(f"    {dump(name)}: {dump(text)}{',' if i < len(items) - 1 else ''}")
    lines.append("  },")
    sections = ["valid", "invalid_formats", "invalid_bytes", "invalid_values", "headers", "invalid_headers",
                "errors", "handler_kinds", "not_handler_kinds"]
    for k, section in enumerate(sections):
        if isinstance(doc[section], list) and doc[section] and isinstance(doc[section][0], str):
            lines.append(f'  "{section}": {dump(doc[section])}' + ("," if k < len(sections) - 1 else ""))
            continue
        lines.append(f'  "{section}": [')
        entries = doc[section]
        for i, entry in enumerate(entries):
            lines.append(f"    {dump(entry)}{',' if i < len(entries) - 1 else ''}")
        lines.append("  ]" + ("," if k < len(sections) - 1 else ""))
    lines.append("}")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    text = render(build())
    if "--check" in argv:
        current = OUT.read_text(encoding="utf-8") if OUT.exists() else ""
        if current != text:
            print(f"{OUT} is out of date; run python -m tca.vectors.generate", file=sys.stderr)
            return 1
        print(f"{OUT} is up to date")
        return 0
    OUT.write_text(text, encoding="utf-8")
    doc = json.loads(text)
    print(f"wrote {OUT}: {len(doc['valid'])} valid, {len(doc['invalid_formats'])} invalid formats, "
          f"{len(doc['invalid_bytes'])} invalid byte strings, {len(doc['invalid_values'])} invalid values")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
