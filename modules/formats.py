"""The tca format language (after TCA / CMU IPC) and its marshalling.

A *format* describes the data of a message, e.g. ``"{x: double, y: double}"``
or ``"{int, <Point:1>}"``; compiling it gives a :class:`Format` that turns
Python values into bytes and back::

    reg = FormatRegistry()
    reg.define("Point", "{x: double, y: double}")
    path = reg.compile("{int, <Point:1>}")
    data = path.encode((2, [{"x": 0.0, "y": 1.0}, {"x": 2.5, "y": -1.0}]))
    path.decode(data)      # (2, [{'x': 0.0, 'y': 1.0}, {'x': 2.5, 'y': -1.0}])

Language
    primitives  char byte ubyte short ushort int uint long ulong float double boolean string
    {a, b}      positional struct (value: tuple, list accepted on encode)
    {x: a}      named struct (value: dict with exactly those keys)
    [T:3,4]     fixed array, row-major (value: nested lists)
    <T:1,n>     variable array, only directly as a struct field; its dimensions
                are the values of earlier integer fields (1-based number or name)
    *T          pointer (value: None or a T value)
    {enum A, B} enumeration (value: the label; encode also accepts the index)
    Name        a format defined with :meth:`FormatRegistry.define`; names may
                refer to each other and recurse, but only through a pointer.

The empty format ("" or None) means "no data": it encodes None as b"".
The exact byte stream is in modules/vectors/README.md; the test vectors in
modules/vectors/vectors.json are the cross-language contract.

NumPy: an array of numbers or booleans (``[float:100000]``, ``<double:ny,nx>``) may be
encoded from a NumPy array of its shape, and decodes to one with
``fmt.decode(data, arrays="numpy")``: a read-only view into ``data`` (``np.frombuffer``,
no copy), dtype ``<f4``, ``<f8``, ``u1``, ``<i4``, ``?``, ... (``Module.handler`` and
``Module.query`` take ``arrays="numpy"`` too). The bytes are the same as with lists,
which remain the default.

Errors: malformed or unresolvable formats raise :class:`FormatError` (with
``.position``); values or bytes that do not fit raise :class:`DataError`,
whose message names the path to the offending item.

Limits: a format must do bounded work (central compiles every format a module
registers). Texts, nesting, fields, labels, dimensions, fixed-array elements,
the expanded size through named formats and the minimum encoded size are
limited; see :mod:`modules.format_limits` and modules/vectors/README.md.
"""
from __future__ import annotations

import itertools

import threading
from dataclasses import dataclass
from typing import Any, Literal

from tca import _format_codec as fc
from tca._format_parse import (
    INTEGER_PRIMITIVES,
    PRIMITIVES,
    Enum,
    FixedArray,
    Node,
    Pointer,
    Prim,
    Ref,
    Struct,
    VarArray,
    canonical,
    is_identifier,
    parse,
)
from tca.errors import DataError, FormatError
from tca.format_limits import (
    EMPTY_LISTS_FREE,
    MAX_ARRAY_ELEMENTS,
    MAX_DIMENSIONS,
    MAX_FIELDS,
    MAX_LABELS,
    MAX_MIN_SIZE,
    MAX_NESTING,
    MAX_NODES,
    MAX_TEXT_LENGTH,
)

#: how :meth:`Format.decode` returns arrays of numbers: "list" (nested lists) or "numpy"
Arrays = Literal["list", "numpy"]

__all__ = [
    "Arrays", "Format", "FormatRegistry", "compile_format", "FormatError", "DataError",
    "MAX_TEXT_LENGTH", "MAX_NESTING", "MAX_FIELDS", "MAX_LABELS", "MAX_DIMENSIONS",
    "MAX_ARRAY_ELEMENTS", "MAX_NODES", "MAX_MIN_SIZE", "EMPTY_LISTS_FREE",
]


class Format:
    """A compiled format: ``encode``, ``decode`` and ``check`` its data.

    Compile through :meth:`FormatRegistry.compile` or :func:`compile_format`;
    the work of understanding the format is done once, here. ``text`` is the
    canonical text, ``fixed_size`` the byte size of every value when that is
    constant (0 for the empty format), else None.
    """

    __slots__ = ("text", "fixed_size", "_codec", "_fast_encode", "_fast_decode", "_fast_check", "_numpy_decode")

    def __init__(self, text: str, codec: fc.Codec | None) -> None:
        self.text = text
        self._codec = codec
        self._numpy_decode: Any = None  # made on the first decode(arrays="numpy")
        if codec is None:
            self.fixed_size: int | None = 0
            self._fast_encode, self._fast_decode, self._fast_check = _empty_encode, _empty_decode, _empty_decode
            return
        self.fixed_size = codec.fixed_size
        fast = fc.build_fast(codec)
        if fast is None:  # too large to generate code for: the reference codec does all
            self._fast_encode, self._fast_decode, self._fast_check = (
                self._encode_reference, self._decode_reference, self._check_reference)
        else:
            self._fast_encode, self._fast_decode, self._fast_check = fast

    def __repr__(self) -> str:
        return f"Format({self.text!r})"

    # -- the hot path

    def encode(self, value: Any) -> bytes:
        """The bytes of ``value``; DataError (naming the offending item) if it does not fit.

        An array of numbers or booleans may be given as a NumPy array of its shape (the
        format's dimensions; for a variable array, the values of its length fields):
        of the format's own dtype it is copied out whole (``tobytes``); another integer
        dtype is range-checked and converted, an integer or float one into float/double
        converted (a float too large for ``float`` is an error); floats for integers,
        booleans for numbers and numbers for booleans are refused. The bytes are those
        of the same value as lists."""
        try:
            return self._fast_encode(value)
        except DataError:
            raise
        except Exception:
            return self._encode_reference(value)

    def decode(self, data: bytes | bytearray | memoryview, arrays: Arrays = "list") -> Any:
        """The value encoded in ``data`` (all of it); DataError if the bytes do not fit.

        ``arrays="numpy"``: every array of numbers (byte .. ulong, float, double) or
        booleans, fixed or variable, decodes to a NumPy array of its little-endian dtype
        (``<f4`` for float, ``u1`` for ubyte, ``?`` for boolean, ...) and shape (its
        dimensions), not to (nested) lists: a read-only view into ``data``, made with
        ``np.frombuffer``, no copy (``data`` that is not ``bytes`` is copied to bytes
        first). The view keeps the whole message alive; ``.copy()`` it to keep a small
        part of a big one. Arrays of other elements (structs, strings, chars, enums)
        stay lists. Exactly the data the list decode accepts is accepted.
        """
        if data.__class__ is not bytes:
            data = _as_bytes(data)
        if arrays != "list":
            return self._decode_numpy(data, arrays)
        try:
            return self._fast_decode(data)
        except DataError:
            raise
        except Exception:
            return self._decode_reference(data)

    def _decode_numpy(self, data: bytes, arrays: str) -> Any:
        if arrays != "numpy":
            raise ValueError(f"arrays must be 'list' or 'numpy', not {arrays!r}")
        fn = self._numpy_decode
        if fn is None:
            if self._codec is None:
                fn = _empty_decode
            else:
                fn = fc.build_numpy_decoder(self._codec) or self._decode_reference_numpy
            self._numpy_decode = fn
        try:
            return fn(data)
        except DataError:
            raise
        except Exception:
            return self._decode_reference_numpy(data)

    def _decode_reference_numpy(self, data: bytes) -> Any:
        mode = fc.MODE
        mode.numpy = True
        try:
            return self._decode_reference(data)
        finally:
            mode.numpy = False

    def check(self, data: bytes | bytearray | memoryview) -> None:
        """Raise DataError unless ``decode(data)`` would succeed, building no
        values where that is cheaper (for a fixed-size format without booleans
        or enums it is only a length comparison)."""
        if data.__class__ is not bytes:
            data = _as_bytes(data)
        try:
            self._fast_check(data)
        except DataError:
            raise
        except Exception:
            self._check_reference(data)

    # -- the reference codec (precise errors)

    def _encode_reference(self, value: Any) -> bytes:
        if self._codec is None:
            if value is not None:
                raise DataError(f"the empty format takes no data (None), got {fc.show(value)}")
            return b""
        out = bytearray()
        try:
            self._codec.enc(value, out)
        except DataError:
            raise
        except RecursionError:
            raise DataError(f"value nests too deeply to encode as {_abbrev(self.text)}") from None
        except Exception as e:  # a value misbehaving in an unforeseen way
            raise DataError(f"cannot encode {fc.show(value)} as {_abbrev(self.text)}: {e!r}") from None
        return bytes(out)

    def _decode_reference(self, data: bytes) -> Any:
        if self._codec is None:
            if data:
                raise DataError(f"the empty format takes no data, got {len(data)} bytes")
            return None
        fc.BUDGET.left = len(data) + EMPTY_LISTS_FREE
        try:
            value, end = self._codec.dec(data, 0)
        except DataError:
            raise
        except RecursionError:
            raise DataError(f"data nests too deeply to decode as {_abbrev(self.text)}") from None
        self._trailing(data, end)
        return value

    def _check_reference(self, data: bytes) -> None:
        """What ``_decode_reference`` does, with the same errors, building no values
        where it can (arrays of numbers, booleans, chars and enums are checked whole)."""
        if self._codec is None:
            self._decode_reference(data)
            return
        fc.BUDGET.left = len(data) + EMPTY_LISTS_FREE
        try:
            end = self._codec.skip(data, 0)
        except DataError:
            raise
        except RecursionError:
            raise DataError(f"data nests too deeply to decode as {_abbrev(self.text)}") from None
        self._trailing(data, end)

    def _trailing(self, data: bytes, end: int) -> None:
        if end != len(data):
            raise DataError(
                f"{len(data) - end} trailing byte{'s' if len(data) - end != 1 else ''} after the end "
                f"of {_abbrev(self.text)} at offset {end}"
            )


def _empty_encode(value: Any) -> bytes:
    if value is None:
        return b""
    raise fc.Reject


def _empty_decode(data: bytes) -> None:
    if data:
        raise fc.Reject


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    raise DataError(f"expected bytes to decode, got {fc.show(data)}")


def _abbrev(text: str) -> str:
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass(frozen=True)
class _Definition:
    text: str  # as given
    canonical: str
    tree: Node


class FormatRegistry:
    """Named formats, and the cache of formats compiled against them.

    Names are defined once (redefining with the same canonical text is a
    no-op, with a different one a FormatError). A definition may refer to
    names not defined yet; they must exist by the time something using them
    is compiled. Compiled formats are cached by text. Thread-safe.
    """

    def __init__(self) -> None:
        self._defs: dict[str, _Definition] = {}
        self._valid: set[str] = set()  # names whose whole closure is defined and sound
        self._codecs: dict[str, fc.Codec] = {}
        self._expanded: dict[str, tuple[int, int, int]] = {}  # name -> (nodes, depth, min size)
        self._cache: dict[str, Format] = {}
        self._lock = threading.RLock()

    # -- names

    def define(self, name: str, text: str) -> None:
        """Define format ``name`` as ``text``; FormatError if the text is bad,
        refers to itself without a pointer, or ``name`` is taken by another text."""
        if not isinstance(name, str) or not is_identifier(name) or name in PRIMITIVES or name == "enum":
            raise FormatError(
                f"invalid format name {name!r}: it must be an identifier "
                "([A-Za-z_][A-Za-z0-9_]*) and not a primitive or 'enum'"
            )
        tree = parse(text)
        if tree is None:
            raise FormatError(f"format {name!r} needs a non-empty definition")
        canon = canonical(tree)
        with self._lock:
            old = self._defs.get(name)
            if old is not None:
                if old.canonical == canon:
                    return
                raise FormatError(
                    f"format {name!r} is already defined as {old.canonical!r}; "
                    f"cannot redefine it as {canon!r}"
                )
            self._defs[name] = _Definition(text, canon, tree)
            try:
                # as if compiled by its name: the name itself is one node and one level
                _Expansion(self._defs, self._expanded, text, name).walk(tree, 1, 1, name)
                _Checker(self._defs, self._valid, allow_undefined=True).check_name(name)
            except FormatError:
                del self._defs[name]
                raise

    def names(self, start: int = 0) -> list[str]:
        """The defined names, in definition order (from the ``start``-th on: names are never
        removed, so a caller that remembers ``len()`` gets only those defined since)."""
        return list(self._defs) if start == 0 else list(itertools.islice(self._defs, start, None))

    def __len__(self) -> int:
        return len(self._defs)

    def text(self, name: str) -> str:
        """The canonical text of named format ``name``."""
        d = self._defs.get(name)
        if d is None:
            raise FormatError(f"undefined format name {name!r}")
        return d.canonical

    def __contains__(self, name: object) -> bool:
        return name in self._defs

    # -- compiling

    def compile(self, text: str | None) -> Format:
        """The compiled :class:`Format` of ``text`` (cached by text)."""
        key = "" if text is None else text
        f = self._cache.get(key)
        if f is not None:
            return f
        try:
            return self._compile(text, key)
        except (RecursionError, SyntaxError, MemoryError) as e:  # a legal but absurdly deep format
            raise FormatError(f"the format is nested too deeply to compile ({type(e).__name__})",
                              key if isinstance(key, str) else "", 0) from None

    def _compile(self, text: str | None, key: str) -> Format:
        with self._lock:
            tree = parse(text)
            canon = canonical(tree)
            f = self._cache.get(canon)
            if f is None:
                codec = None
                if tree is not None:
                    _Expansion(self._defs, self._expanded, key, None).walk(tree, 0, 0)
                    _Checker(self._defs, self._valid, allow_undefined=False).check_tree(tree, key)
                    codec = _Builder(self._defs, self._codecs).build(tree)
                f = Format(canon, codec)
                self._cache[canon] = f
            if isinstance(key, str):
                self._cache[key] = f
            return f


_PRIM_SIZES: dict[str, int] = {name: fc.primitive(name).min_size for name in PRIMITIVES}


class _Expansion:
    """The limits that need the registry, checked on the format with every name
    replaced by its definition, before anything else looks at it: the number of
    types (MAX_NODES), the nesting depth through names (MAX_NESTING), and the
    minimum encoded size of every type (MAX_MIN_SIZE).

    The rule is a depth-first walk, left to right, over the expanded tree: a name
    already under expansion (recursion, under a pointer) and an undefined name
    (allowed while defining) count one node and one level and are not expanded.
    The first node past a limit is the error. The walk stops there, so its work
    is bounded however names multiply, and its recursion by MAX_NESTING.

    The same walk, faster: the result of expanding a name (its nodes, its depth,
    its minimum size) is remembered in the registry when the expansion met no
    undefined name and no recursion to the name itself or to a name opened
    before it; such an expansion is the same wherever the name is used. A
    remembered name that would not fit where it is used is walked again, so the
    error is the same as without remembering.

    Errors are located in ``text`` (the compiled format, or the definition being
    defined): at the offending type when it is written there, else at the name in
    ``text`` through which it was reached.
    """

    __slots__ = ("defs", "memo", "text", "owner", "count", "deepest", "open", "via")

    _NONE = 1 << 62  # "no cut": above every index of ``open``

    def __init__(self, defs: dict[str, _Definition], memo: dict[str, tuple[int, int, int]], text: str,
                 owner: str | None) -> None:
        self.defs = defs  # the registry's definitions and its expansion memo (FormatRegistry passes them)
        self.memo = memo
        self.text = text
        self.owner = owner
        self.count = 0
        self.deepest = 0
        self.open: dict[str, int] = {}  # names being expanded -> their index on the path
        self.via: Ref | None = None  # the name in ``text`` being expanded, if any

    def _error(self, message: str, node: Node) -> FormatError:
        if self.via is not None:
            pos = self.via.pos
            message += f" (through format {self.via.name!r})"
        else:
            pos = node.pos
        if self.owner is not None:
            message = f"in format {self.owner!r}: {message}"
        return FormatError(message, self.text, pos)

    def walk(self, node: Node, count: int, level: int, name: str | None = None) -> None:
        """Walk the tree of ``node``, a root with ``count`` nodes and ``level`` levels
        above it already (the definition of ``name``, if given); FormatError at the
        first limit passed."""
        self.count = count
        if name is not None:
            self.open[name] = 0
        self.visit(node, level)

    def visit(self, node: Node, level: int) -> tuple[int, int]:
        """(minimum encoded size of ``node``, whose parent is at nesting ``level``;
        the lowest index in ``open`` of a name a recursion was cut at, -1 for an
        undefined name, else _NONE)."""
        self.count += 1
        if self.count > MAX_NODES:
            raise self._error(
                f"the format has {self.count} types with its names expanded, more than the "
                f"limit of {MAX_NODES} (MAX_NODES)", node)
        kind = node.__class__
        if kind is Prim:
            return _PRIM_SIZES[node.name], self._NONE  # type: ignore[union-attr]
        if kind is Enum:
            return 4, self._NONE
        here = level + 1
        if here > MAX_NESTING:
            raise self._error(
                f"the format is nested {here} levels deep with its names expanded, deeper than "
                f"the limit of {MAX_NESTING} levels (MAX_NESTING)", node)
        if here > self.deepest:
            self.deepest = here
        if kind is Ref:
            return self._name(node, level)  # type: ignore[arg-type]
        cut = self._NONE
        if kind is Struct:
            size = 0
            for f in node.fields:  # type: ignore[union-attr]
                m, c = self.visit(f.type, here)
                if c < cut:
                    cut = c
                if f.type.__class__ is not VarArray:
                    size += m
        elif kind is FixedArray:
            fixed: FixedArray = node  # type: ignore[assignment]  # (kind is FixedArray: mypy does not narrow on it)
            n = 1
            for d in fixed.dims:
                n *= d
            m, cut = self.visit(fixed.elem, here)
            size = n * m
        elif kind is VarArray:
            return 0, self.visit(node.elem, here)[1]  # type: ignore[union-attr]
        else:  # Pointer
            return 1, self.visit(node.target, here)[1]  # type: ignore[union-attr]
        if size > MAX_MIN_SIZE:
            raise self._error(
                f"{_abbrev(canonical(node))} takes at least {size} bytes, more than the limit of "
                f"{MAX_MIN_SIZE} bytes (MAX_MIN_SIZE: central's largest payload; it could never "
                "be sent)", node)
        return size, cut

    def _name(self, node: Ref, level: int) -> tuple[int, int]:
        """A name at nesting ``level + 1``, already counted: expand it (or not)."""
        name = node.name
        d = self.defs.get(name)
        if d is None:
            return 0, -1
        index = self.open.get(name)
        if index is not None:
            return 0, index
        known = self.memo.get(name)
        if known is not None:
            nodes, depth, size = known
            if self.count - 1 + nodes <= MAX_NODES and level + depth <= MAX_NESTING:
                self.count += nodes - 1
                if level + depth > self.deepest:
                    self.deepest = level + depth
                return size, self._NONE
        top = self.via is None
        if top:
            self.via = node
        index = len(self.open)
        self.open[name] = index
        start, deepest = self.count - 1, self.deepest
        self.deepest = level + 1
        size, cut = self.visit(d.tree, level + 1)
        del self.open[name]
        if cut > index:
            self.memo[name] = (self.count - start, self.deepest - level, size)
        if deepest > self.deepest:
            self.deepest = deepest
        if top:
            self.via = None
        return size, (cut if cut < index else self._NONE)


class _Checker:
    """The checks that need the registry: names defined, no recursion except
    through a pointer, no pointer to a (named) pointer, variable-array length
    fields of a named integer type.

    Recursion is found with a depth-first search over the references that are
    *not* under a pointer (gray = on the current path); references under a
    pointer start new searches, so every reachable name is checked once.
    """

    def __init__(self, defs: dict[str, _Definition], valid: set[str], allow_undefined: bool) -> None:
        self.defs = defs    # the registry's definitions, and the names it knows are sound (added to)
        self.valid = valid
        self.allow_undefined = allow_undefined
        self.color: dict[str, str] = {}  # "gray" on the path, "black" done
        self.path: list[str] = []
        self.later: list[str] = []

    def check_name(self, name: str) -> None:
        self._root(name)
        self._drain()

    def check_tree(self, tree: Node, text: str) -> None:
        self._walk(tree, text, None, under_pointer=False)
        self._drain()
        if not self.allow_undefined:
            self.valid.update(self.color)

    def _drain(self) -> None:
        while self.later:
            name = self.later.pop()
            if name not in self.color and name not in self.valid:
                self._root(name)

    def _root(self, name: str) -> None:
        d = self.defs[name]
        self.color[name] = "gray"
        self.path.append(name)
        self._walk(d.tree, d.text, name, under_pointer=False)
        self.path.pop()
        self.color[name] = "black"

    def _error(self, message: str, text: str, owner: str | None, pos: int) -> FormatError:
        if owner is not None:
            message = f"in format {owner!r}: {message}"
        return FormatError(message, text, pos)

    def _final(self, node: Node) -> Node | None:
        """``node`` with named references followed; None if undefined or circular."""
        seen: set[str] = set()
        while isinstance(node, Ref):
            d = self.defs.get(node.name)
            if d is None or node.name in seen:
                return None
            seen.add(node.name)
            node = d.tree
        return node

    def _walk(self, node: Node, text: str, owner: str | None, under_pointer: bool) -> None:
        if isinstance(node, Ref):
            name = node.name
            if name not in self.defs:
                if self.allow_undefined:
                    return
                raise self._error(f"undefined format name {name!r}", text, owner, node.pos)
            if under_pointer:
                self.later.append(name)
                return
            state = self.color.get(name)
            if state == "gray":
                cycle = " -> ".join(self.path[self.path.index(name):] + [name])
                raise self._error(
                    f"format {name!r} contains itself without a pointer in between ({cycle})",
                    text, owner, node.pos,
                )
            if state is None and name not in self.valid:
                self._root(name)
        elif isinstance(node, Struct):
            for field in node.fields:
                if isinstance(field.type, VarArray):
                    self._check_dims(node, field.type, text, owner)
                self._walk(field.type, text, owner, under_pointer)
        elif isinstance(node, (FixedArray, VarArray)):
            self._walk(node.elem, text, owner, under_pointer)
        elif isinstance(node, Pointer):
            target = self._final(node.target)
            if isinstance(target, Pointer):
                raise self._error(
                    f"{canonical(node.target)} is a pointer; a pointer to a pointer is not "
                    "allowed (None would be ambiguous)", text, owner, node.target.pos,
                )
            self._walk(node.target, text, owner, True)

    def _check_dims(self, struct: Struct, array: VarArray, text: str, owner: str | None) -> None:
        for dim in array.dims:
            ftype = struct.fields[dim.index].type
            if not isinstance(ftype, Ref):
                continue  # primitives were checked by the parser
            final = self._final(ftype)
            if final is None:
                continue  # undefined (reported where it is used) or circular
            if not (isinstance(final, Prim) and final.name in INTEGER_PRIMITIVES):
                raise self._error(
                    f"length field {dim.ref!r} is {ftype.name} = {canonical(final)}, "
                    "not an integer type", text, owner, dim.pos,
                )


class _Builder:
    """Builds the codec tree of a checked format. Named formats are built once
    per registry and shared; a recursive use becomes a Forward patched when
    the named format is done."""

    def __init__(self, defs: dict[str, _Definition], codecs: dict[str, fc.Codec]) -> None:
        self.defs = defs      # the registry's definitions, and its codecs of named formats (added to)
        self.codecs = codecs
        self.open: dict[str, list[fc.Forward]] = {}

    def build(self, node: Node) -> fc.Codec:
        if isinstance(node, Prim):
            return fc.primitive(node.name)
        if isinstance(node, Ref):
            return self._named(node.name)
        text = canonical(node)
        if isinstance(node, Struct):
            fields = []
            for number, f in enumerate(node.fields, 1):
                if isinstance(f.type, VarArray):
                    elem = self.build(f.type.elem)
                    fields.append(fc.StructField(
                        f.name, fc.VarArrayCodec(canonical(f.type), elem), number,
                        tuple(d.index for d in f.type.dims),
                        tuple(repr(d.ref) if isinstance(d.ref, str) else str(d.ref) for d in f.type.dims),
                    ))
                else:
                    fields.append(fc.StructField(f.name, self.build(f.type), number))
            return fc.StructCodec(text, fields, node.named)
        if isinstance(node, Enum):
            return fc.EnumCodec(text, node.labels)
        if isinstance(node, FixedArray):
            return fc.FixedArrayCodec(text, self.build(node.elem), node.dims)
        if isinstance(node, Pointer):
            return fc.PointerCodec(text, self.build(node.target))
        raise TypeError(f"cannot build {node!r}")  # pragma: no cover - VarArray is handled above

    def _named(self, name: str) -> fc.Codec:
        codec = self.codecs.get(name)
        if codec is not None:
            return codec
        if name in self.open:  # recursion (through a pointer: the checker made sure)
            forward = fc.Forward(name)
            self.open[name].append(forward)
            return forward
        self.open[name] = []
        codec = self.build(self.defs[name].tree)
        for forward in self.open.pop(name):
            forward.target = codec
        self.codecs[name] = codec
        return codec


_DEFAULT_REGISTRY = FormatRegistry()


def compile_format(text: str | None, registry: FormatRegistry | None = None) -> Format:
    """Compile ``text`` against ``registry`` (default: a registry with no names)."""
    return (registry or _DEFAULT_REGISTRY).compile(text)
