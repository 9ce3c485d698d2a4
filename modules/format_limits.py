"""Limits of the tca format language: a format must do bounded work.

Central compiles every format a module registers, under its global lock, and
checks every message body against it; a format such as ``[int:20000000]`` (14
bytes of text) must not make it allocate gigabytes. These limits are part of the
cross-language contract (modules/vectors/README.md, "Limits"); the Rust crate
(modules/rust/src/format.rs) has the same constants with the same values, and
``vectors.json`` holds formats that every implementation refuses.

Each limit is checked before anything proportional to the limited quantity is
allocated; a format over a limit is refused with a :class:`~modules.errors.FormatError`
that names the limit, the value and the format.

Format limits (checked by ``FormatRegistry.define`` and ``compile``):

``MAX_TEXT_LENGTH``
    characters (code points) of one format text, whitespace included.
``MAX_NESTING``
    nesting depth: the structs, arrays (fixed or variable), pointers and names
    on the path from the top of a format to any of its types, inclusive, with
    names replaced by their definitions (a name and the root of its definition
    both count). Primitives and enums do not count. ``{x: [double:3]}`` is 2
    deep; ``{p: Point}`` with ``Point = {x: double, y: double}`` is 3 deep.
``MAX_FIELDS``
    fields of one struct.
``MAX_LABELS``
    labels of one enum.
``MAX_DIMENSIONS``
    dimensions of one array (fixed or variable).
``MAX_ARRAY_ELEMENTS``
    elements of one fixed array (the product of its dimensions).
``MAX_NODES``
    types of a format once every name is replaced by its definition (each
    primitive, enum, struct, array, pointer and name counts one; a name used
    recursively, under a pointer, counts one and is not expanded again).
    Guards against exponential expansion (``A = {a: B, b: B}``, ``B = {a: C,
    b: C}``, ...).
``MAX_MIN_SIZE``
    the fewest bytes a value of any type of the format takes (its fixed size,
    or minimum size: a pointer 1, a variable array 0, a string 4). A type that
    needs more could never be sent: central's default payload limit is 16 MiB.

Data limit (checked while decoding):

``EMPTY_LISTS_FREE``
    lists that hold no element (an empty variable array, or the rows of a
    multi-dimensional one with a zero length) cost no bytes of input, so one
    decode may build at most ``EMPTY_LISTS_FREE + len(data)`` of them; more is a
    data error. Every other part of a decoded value takes at least one byte,
    so decoding allocates in proportion to the size of the data.
"""
from __future__ import annotations

__all__ = [
    "MAX_TEXT_LENGTH",
    "MAX_NESTING",
    "MAX_FIELDS",
    "MAX_LABELS",
    "MAX_DIMENSIONS",
    "MAX_ARRAY_ELEMENTS",
    "MAX_NODES",
    "MAX_MIN_SIZE",
    "EMPTY_LISTS_FREE",
]

MAX_TEXT_LENGTH = 65536  # characters of one format text
MAX_NESTING = 32  # structs, arrays, pointers and names on one path (through names)
MAX_FIELDS = 1024  # fields of one struct
MAX_LABELS = 4096  # labels of one enum
MAX_DIMENSIONS = 16  # dimensions of one array
MAX_ARRAY_ELEMENTS = 1 << 24  # elements of one fixed array (16,777,216)
MAX_NODES = 65536  # types of a format with every name expanded
MAX_MIN_SIZE = 16 << 20  # bytes: the minimum encoded size of any type (16 MiB)
EMPTY_LISTS_FREE = 65536  # lists without elements one decode builds beyond 1 per byte of data
