"""Byte codec of the tca format language: the reference codec.

A compiled format is a tree of :class:`Codec` objects, one per type. Each
codec can encode a Python value into a ``bytearray`` and decode a value from
``bytes`` at an offset. This is the *reference* implementation: it checks
everything and its errors name the path of the offending item ("field 'y' of
{x: double, y: double}: expected a number, got 'a'"). The per-message hot path
runs code generated from the same tree (see "fast path" below), which falls
back to this codec whenever it meets anything unusual, so the two never
disagree on what is valid.

The byte stream is little-endian without padding; see modules/vectors/README.md.
"""
from __future__ import annotations

import array
import itertools
import operator
import re
import struct
import sys
import threading
from collections.abc import Mapping
from math import prod
from typing import Any, Sequence

from tca.errors import DataError
from tca.format_limits import EMPTY_LISTS_FREE

__all__ = [
    "Codec",
    "IntCodec",
    "FloatCodec",
    "BoolCodec",
    "CharCodec",
    "StringCodec",
    "EnumCodec",
    "StructCodec",
    "StructField",
    "FixedArrayCodec",
    "VarArrayCodec",
    "PointerCodec",
    "Forward",
    "primitive",
    "show",
    "nest",
    "flatten_checked",
    "build_fast",
    "Reject",
    "BUDGET",
    "empty_lists",
    "NP_DTYPES",
    "np_code",
    "is_ndarray",
    "ndarray_bytes",
    "ndarray_view",
    "MODE",
]

#: struct code, low, high of every integer primitive
INT_SPECS: dict[str, tuple[str, int, int]] = {
    "byte": ("b", -(2**7), 2**7 - 1),
    "ubyte": ("B", 0, 2**8 - 1),
    "short": ("h", -(2**15), 2**15 - 1),
    "ushort": ("H", 0, 2**16 - 1),
    "int": ("i", -(2**31), 2**31 - 1),
    "uint": ("I", 0, 2**32 - 1),
    "long": ("q", -(2**63), 2**63 - 1),
    "ulong": ("Q", 0, 2**64 - 1),
}
FLOAT_SPECS: dict[str, str] = {"float": "f", "double": "d"}

_U8 = struct.Struct("<B")
_U32 = struct.Struct("<I")
_MAX_STRING = 2**32 - 1


def show(value: Any) -> str:
    """A short description of an offending value for error messages."""
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    if isinstance(value, bool) or not isinstance(value, (int, float, str, bytes, list, tuple, dict)):
        if value is not None:
            text += f" ({type(value).__name__})"
    return text


def _short(text: str) -> str:
    """A format text abbreviated for use inside error messages."""
    return text if len(text) <= 60 else text[:57] + "..."


def _truncated(what: str, need: int, data: bytes, pos: int) -> DataError:
    have = max(len(data) - pos, 0)
    return DataError(
        f"truncated: {what} needs {need} byte{'s' if need != 1 else ''} at offset {pos}, "
        f"only {have} left"
    )


def _is_integer(value: Any) -> bool:
    """True for ints (and objects with __index__, like numpy integers), never bools."""
    if value is True or value is False:
        return False
    try:
        operator.index(value)
    except TypeError:
        return False
    return True


class Codec:
    """One type of a compiled format.

    ``text`` is its canonical format text, ``fixed_size`` its byte size when that
    is constant (else None), ``min_size`` the fewest bytes any value takes, and
    ``constrained`` whether some byte patterns of the right length are still
    invalid (it contains a boolean or an enum).
    """

    __slots__ = ("text", "fixed_size", "min_size", "constrained", "cols")

    def __init__(self, text: str, fixed_size: int | None, min_size: int, constrained: bool) -> None:
        self.text = text
        self.fixed_size = fixed_size
        self.min_size = min_size
        self.constrained = constrained
        self.cols: Any = None  # see _columns

    def enc(self, value: Any, out: bytearray) -> None:
        """Append the encoding of ``value`` to ``out``; DataError if it does not fit."""
        raise NotImplementedError

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        """Decode one value at ``pos``; return it and the offset after it."""
        raise NotImplementedError

    def skip(self, data: bytes, pos: int) -> int:
        """Check one value at ``pos`` as ``dec`` does (the same errors), building as
        little as it can; return the offset after it."""
        return self.dec(data, pos)[1]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.text!r})"


# ----------------------------------------------------------------------------- primitives


class IntCodec(Codec):
    """byte, ubyte, short, ushort, int, uint, long, ulong."""

    __slots__ = ("code", "lo", "hi", "_s")

    def __init__(self, name: str) -> None:
        self.code, self.lo, self.hi = INT_SPECS[name]
        self._s = struct.Struct("<" + self.code)
        super().__init__(name, self._s.size, self._s.size, False)

    def enc(self, value: Any, out: bytearray) -> None:
        if not _is_integer(value):
            raise DataError(f"expected an integer ({self.text}), got {show(value)}")
        try:
            out += self._s.pack(value)
        except (struct.error, OverflowError):
            raise DataError(
                f"{operator.index(value)} is out of range for {self.text} ({self.lo}..{self.hi})"
            ) from None

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        try:
            return self._s.unpack_from(data, pos)[0], pos + self._s.size
        except struct.error:
            raise _truncated(self.text, self._s.size, data, pos) from None


class FloatCodec(Codec):
    """float (IEEE-754 binary32) and double (binary64). Ints are accepted, bools are not."""

    __slots__ = ("code", "_s")

    def __init__(self, name: str) -> None:
        self.code = FLOAT_SPECS[name]
        self._s = struct.Struct("<" + self.code)
        super().__init__(name, self._s.size, self._s.size, False)

    def enc(self, value: Any, out: bytearray) -> None:
        if value is True or value is False:
            raise DataError(f"expected a number, got {show(value)}")
        try:
            out += self._s.pack(value)
        except (struct.error, TypeError):
            raise DataError(f"expected a number, got {show(value)}") from None
        except OverflowError:
            raise DataError(f"{show(value)} is out of range for {self.text}") from None

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        try:
            return self._s.unpack_from(data, pos)[0], pos + self._s.size
        except struct.error:
            raise _truncated(self.text, self._s.size, data, pos) from None


class BoolCodec(Codec):
    """boolean: one byte, 0 or 1; the value must be exactly True or False."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__("boolean", 1, 1, True)

    def enc(self, value: Any, out: bytearray) -> None:
        if value is True:
            out.append(1)
        elif value is False:
            out.append(0)
        else:
            raise DataError(f"expected True or False, got {show(value)}")

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        if pos >= len(data):
            raise _truncated("boolean", 1, data, pos)
        byte = data[pos]
        if byte > 1:
            raise DataError(f"invalid boolean byte 0x{byte:02x} at offset {pos} (must be 0 or 1)")
        return byte == 1, pos + 1


class CharCodec(Codec):
    """char: one byte; the value is a 1-character string with code point < 256."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__("char", 1, 1, False)

    def enc(self, value: Any, out: bytearray) -> None:
        if not isinstance(value, str) or len(value) != 1:
            raise DataError(f"expected a 1-character string, got {show(value)}")
        code = ord(value)
        if code > 255:
            raise DataError(
                f"character {value!r} does not fit in one byte (code point {code} > 255)"
            )
        out.append(code)

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        if pos >= len(data):
            raise _truncated("char", 1, data, pos)
        return chr(data[pos]), pos + 1


class StringCodec(Codec):
    """string: u32 byte length, then that many bytes of UTF-8."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__("string", None, 4, False)

    def enc(self, value: Any, out: bytearray) -> None:
        if not isinstance(value, str):
            raise DataError(f"expected a string, got {show(value)}")
        try:
            raw = value.encode("utf-8")
        except UnicodeEncodeError as e:
            raise DataError(f"string cannot be encoded as UTF-8: {e.reason} at index {e.start}") from None
        if len(raw) > _MAX_STRING:
            raise DataError(f"string of {len(raw)} bytes is longer than {_MAX_STRING}")
        out += _U32.pack(len(raw))
        out += raw

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        try:
            (n,) = _U32.unpack_from(data, pos)
        except struct.error:
            raise _truncated("string length", 4, data, pos) from None
        start = pos + 4
        end = start + n
        if end > len(data):
            raise _truncated(f"string of {n} bytes", n, data, start)
        try:
            return data[start:end].decode("utf-8"), end
        except UnicodeDecodeError as e:
            raise DataError(
                f"string at offset {start} is not valid UTF-8 ({e.reason} at byte {start + e.start})"
            ) from None


class EnumCodec(Codec):
    """{enum A, B, C}: u32 index; the value is the label (encode also takes the index)."""

    __slots__ = ("labels", "index")

    def __init__(self, text: str, labels: Sequence[str]) -> None:
        super().__init__(text, 4, 4, True)
        self.labels = tuple(labels)
        self.index = {label: i for i, label in enumerate(self.labels)}

    def enc(self, value: Any, out: bytearray) -> None:
        if isinstance(value, str):
            i = self.index.get(value)
            if i is None:
                raise DataError(f"{value!r} is not one of {', '.join(self.labels)}")
        elif _is_integer(value):
            i = operator.index(value)
            if not 0 <= i < len(self.labels):
                raise DataError(f"enum index {i} out of range 0..{len(self.labels) - 1} for {self.text}")
        else:
            raise DataError(
                f"expected an enum label ({', '.join(self.labels)}) or index, got {show(value)}"
            )
        out += _U32.pack(i)

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        try:
            (i,) = _U32.unpack_from(data, pos)
        except struct.error:
            raise _truncated("enum", 4, data, pos) from None
        if i >= len(self.labels):
            raise DataError(
                f"enum index {i} at offset {pos} out of range 0..{len(self.labels) - 1} for {_short(self.text)}"
            )
        return self.labels[i], pos + 4


_PRIMITIVE_CODECS: dict[str, Codec] = {
    **{name: IntCodec(name) for name in INT_SPECS},
    **{name: FloatCodec(name) for name in FLOAT_SPECS},
    "boolean": BoolCodec(),
    "char": CharCodec(),
    "string": StringCodec(),
}


def primitive(name: str) -> Codec:
    """The shared codec of primitive ``name``."""
    return _PRIMITIVE_CODECS[name]


# ----------------------------------------------------------------------------- NumPy arrays
#
# Arrays of numbers (byte .. ulong, float, double) and of booleans encode from NumPy arrays
# and, on request (decode with arrays="numpy"), decode to them. The byte stream is the same
# as for lists: little-endian, no padding, row-major, which is exactly a C-ordered NumPy
# array of a little-endian dtype. So encoding an array of the format's own dtype is
# ``a.tobytes()``, and decoding is ``np.frombuffer(data, dtype, count, offset)``: a
# read-only view into the message's bytes, no copy. NumPy is imported only when a NumPy
# decode is asked for: a value can only be an ndarray if its caller imported NumPy.

#: the NumPy dtype of the elements of each leaf codec that has one (by struct code; "?" boolean)
NP_DTYPES: dict[str, str] = {
    "b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4",
    "q": "<i8", "Q": "<u8", "f": "<f4", "d": "<f8", "?": "?",
}


def np_code(elem: Codec) -> str | None:
    """The struct code ("f", "?", ...) of ``elem`` if arrays of it map to NumPy arrays."""
    if isinstance(elem, (IntCodec, FloatCodec)):
        return elem.code
    if isinstance(elem, BoolCodec):
        return "?"
    return None


def is_ndarray(value: Any) -> bool:
    """True if ``value`` is a NumPy array (without importing NumPy)."""
    np = sys.modules.get("numpy")
    return np is not None and isinstance(value, np.ndarray)


def _np_kind(dtype: Any) -> str:
    return f"a{'n' if dtype.name[0] in 'aeiou' else ''} {dtype.name} array"


def ndarray_bytes(elem: Codec, value: Any, dims: Sequence[int], text: str) -> bytes | None:
    """The encoding of NumPy array ``value`` as ``prod(dims)`` elements of ``elem``, or None
    if ``elem`` has no NumPy dtype or ``value`` holds Python objects (the caller then
    encodes ``value.tolist()``). DataError, naming the element, for a wrong shape, a
    dtype that does not fit (floats for integers, booleans for numbers, numbers for
    booleans) or a value out of range; an array of the format's own dtype is only
    copied out (``tobytes``), another numeric dtype is converted (``astype``) after a
    range check."""
    code = np_code(elem)
    if code is None or value.dtype.kind == "O":
        return None
    import numpy as np

    shape = tuple(operator.index(d) for d in dims)
    if value.shape != shape:
        raise DataError(f"expected an array of shape {shape} for {_short(text)}, got shape {value.shape}")
    target = np.dtype(NP_DTYPES[code])
    dtype = value.dtype
    if dtype == target:
        return value.tobytes()
    kind = dtype.kind
    if code == "?":
        raise DataError(f"expected booleans for {_short(text)}, got {_np_kind(dtype)}")
    if kind not in "iuf" or (kind == "f" and isinstance(elem, IntCodec)):
        what = "integers" if isinstance(elem, IntCodec) else "numbers"
        raise DataError(f"expected {what} ({elem.text}) for {_short(text)}, got {_np_kind(dtype)}")
    if isinstance(elem, IntCodec):
        info = np.iinfo(dtype)
        if value.size and (info.min < elem.lo or info.max > elem.hi):
            lo, hi = int(value.min()), int(value.max())
            if lo < elem.lo or hi > elem.hi:
                bad = lo if lo < elem.lo else hi
                at = int(np.argmax(value.reshape(-1) == bad))
                raise DataError(f"element {_index_text(at, shape)} of {_short(text)}: {bad} is out of "
                                f"range for {elem.text} ({elem.lo}..{elem.hi})")
        return value.astype(target).tobytes()
    with np.errstate(over="ignore"):
        out = value.astype(target)
    if kind == "f" and target.itemsize < dtype.itemsize and value.size:
        over = np.isinf(out) & ~np.isinf(value)
        if over.any():
            at = int(np.argmax(over.reshape(-1)))
            raise DataError(f"element {_index_text(at, shape)} of {_short(text)}: "
                            f"{float(value.reshape(-1)[at])!r} is out of range for {elem.text}")
    return out.tobytes()


def ndarray_view(code: str, data: bytes, pos: int, count: int, dims: Sequence[int]) -> Any:
    """``count`` valid elements of struct code ``code`` at ``pos`` as a NumPy array of shape
    ``dims``: a read-only view into ``data`` (no copy)."""
    import numpy as np

    a = np.frombuffer(data, NP_DTYPES[code], count, pos)
    return a if len(dims) == 1 else a.reshape(dims)


class _Mode(threading.local):
    """How the decode running in this thread returns arrays of numbers: as lists, or
    (``numpy``) as NumPy arrays."""

    numpy = False


MODE = _Mode()


# ----------------------------------------------------------------------------- composites


class StructField:
    """A field of a StructCodec. ``dims`` holds, for a variable array, the
    0-based indices of the length fields, and ``dim_labels`` how they were
    written (for messages)."""

    __slots__ = ("name", "codec", "dims", "dim_labels", "label")

    def __init__(
        self,
        name: str | None,
        codec: Codec,
        number: int,
        dims: tuple[int, ...] | None = None,
        dim_labels: tuple[str, ...] = (),
    ) -> None:
        self.name = name
        self.codec = codec
        self.dims = dims
        self.dim_labels = dim_labels
        self.label = repr(name) if name is not None else str(number)


class StructCodec(Codec):
    """{a, b} (tuple/list value, decoded as tuple) or {x: a, y: b} (dict value)."""

    __slots__ = ("fields", "named", "names", "length_fields")

    def __init__(self, text: str, fields: Sequence[StructField], named: bool) -> None:
        sizes = [f.codec.fixed_size for f in fields]
        fixed = None if any(s is None for s in sizes) else sum(sizes)  # type: ignore[arg-type]
        minimum = sum(0 if f.dims is not None else f.codec.min_size for f in fields)
        super().__init__(text, fixed, minimum, any(f.codec.constrained for f in fields))
        self.fields = tuple(fields)
        self.named = named
        self.names = tuple(f.name for f in fields) if named else ()
        self.length_fields = frozenset(j for f in fields if f.dims is not None for j in f.dims)

    def _values(self, value: Any) -> Sequence[Any]:
        """The field values of ``value`` in field order, after checking its shape."""
        if self.named:
            if not isinstance(value, Mapping):
                raise DataError(f"expected a dict for {_short(self.text)}, got {show(value)}")
            for name in self.names:
                if name not in value:
                    raise DataError(f"missing field {name!r} of {_short(self.text)}")
            if len(value) != len(self.names):
                extra = [k for k in value if k not in self.names]
                raise DataError(f"unexpected field {extra[0]!r} for {_short(self.text)}")
            return [value[name] for name in self.names]
        if not isinstance(value, (tuple, list)):
            raise DataError(f"expected a tuple or list for {_short(self.text)}, got {show(value)}")
        if len(value) != len(self.fields):
            raise DataError(
                f"{_short(self.text)} has {len(self.fields)} field{'s' if len(self.fields) != 1 else ''}, "
                f"got {len(value)} value{'s' if len(value) != 1 else ''}"
            )
        return value

    def enc(self, value: Any, out: bytearray) -> None:
        values = self._values(value)
        for i, field in enumerate(self.fields):
            try:
                if field.dims is None:
                    field.codec.enc(values[i], out)
                else:
                    lengths = [values[j] for j in field.dims]
                    field.codec.enc_dims(values[i], out, lengths, field.dim_labels)  # type: ignore[attr-defined]
            except DataError as e:
                raise DataError(f"field {field.label} of {_short(self.text)}: {e}") from None

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        values: list[Any] = []
        for field in self.fields:
            try:
                if field.dims is None:
                    item, pos = field.codec.dec(data, pos)
                else:
                    lengths = [values[j] for j in field.dims]
                    item, pos = field.codec.dec_dims(data, pos, lengths, field.dim_labels)  # type: ignore[attr-defined]
            except DataError as e:
                raise DataError(f"field {field.label} of {_short(self.text)}: {e}") from None
            values.append(item)
        if self.named:
            return dict(zip(self.names, values, strict=False)), pos
        return tuple(values), pos

    def skip(self, data: bytes, pos: int) -> int:
        values: list[Any] = [None] * len(self.fields)  # the length fields only
        lengths = self.length_fields
        for i, field in enumerate(self.fields):
            try:
                if field.dims is not None:
                    pos = field.codec.skip_dims(  # type: ignore[attr-defined]
                        data, pos, [values[j] for j in field.dims], field.dim_labels)
                elif i in lengths:
                    values[i], pos = field.codec.dec(data, pos)
                else:
                    pos = field.codec.skip(data, pos)
            except DataError as e:
                raise DataError(f"field {field.label} of {_short(self.text)}: {e}") from None
        return pos


def _index_text(flat_index: int, dims: Sequence[int]) -> str:
    """'[1][2]' for the element at ``flat_index`` of a row-major array."""
    parts = []
    for d in reversed(dims):
        flat_index, r = divmod(flat_index, d) if d else (flat_index, 0)
        parts.append(f"[{r}]")
    return "".join(reversed(parts))


def flatten_checked(value: Any, dims: Sequence[int], text: str) -> list[Any]:
    """The elements of nested lists ``value`` with shape ``dims``, row-major;
    DataError naming the first place the shape is wrong."""
    flat: list[Any] = []

    def walk(item: Any, level: int, path: str) -> None:
        where = f"row {path} of " if path else ""
        if is_ndarray(item):  # a row given as a NumPy array
            item = item.tolist()
        want = dims[level]
        if not isinstance(item, (list, tuple)):
            raise DataError(f"expected a list of {want} for {where}{_short(text)}, got {show(item)}")
        if len(item) != want:
            raise DataError(
                f"expected {want} element{'s' if want != 1 else ''} for {where}{_short(text)}, "
                f"got {len(item)}"
            )
        if level == len(dims) - 1:
            flat.extend(item)
        else:
            for i, sub in enumerate(item):
                walk(sub, level + 1, f"{path}[{i}]")

    walk(value, 0, "")
    return flat


def empty_lists(dims: Sequence[int]) -> int:
    """The lists a variable array of shape ``dims`` with no element builds: itself,
    and the rows up to the first zero length. (5, 0) -> 6, (0, 5) -> 1, (2, 3, 0) -> 9."""
    lists = level = 1
    for d in dims[:-1]:
        level *= d
        if not level:
            break
        lists += level
    return lists


class _Budget(threading.local):
    """How many more lists without elements the decode running in this thread may
    build (EMPTY_LISTS_FREE + 1 per byte of its data): they cost no input bytes,
    so without a budget 16 bytes could ask for 2**64 of them."""

    left = 1 << 62


BUDGET = _Budget()


def spend_empty_lists(dims: Sequence[int]) -> None:
    """Charge the lists of an empty variable array of shape ``dims`` to BUDGET."""
    lists = empty_lists(dims)
    left = BUDGET.left - lists
    if left < 0:
        raise DataError(
            f"array dimensions {tuple(dims)} describe {lists} nested lists without elements, more "
            f"than this decode may still build (at most {EMPTY_LISTS_FREE} + 1 per byte of data: "
            "EMPTY_LISTS_FREE)")
    BUDGET.left = left


def nest(items: Sequence[Any], dims: Sequence[int]) -> list[Any]:
    """Row-major ``items`` as nested lists of shape ``dims`` (dimensions may be 0;
    the caller charged the lists of an empty shape to BUDGET)."""
    if len(dims) == 1:
        return list(items)
    step = prod(dims[1:])
    rest = dims[1:]
    return [nest(items[i * step : (i + 1) * step], rest) for i in range(dims[0])]


class FixedArrayCodec(Codec):
    """[T:d1,d2,...]: prod(dims) elements, row-major; the value is nested lists."""

    __slots__ = ("elem", "dims", "count")

    def __init__(self, text: str, elem: Codec, dims: Sequence[int]) -> None:
        self.elem = elem
        self.dims = tuple(dims)
        self.count = prod(self.dims)
        size = None if elem.fixed_size is None else elem.fixed_size * self.count
        super().__init__(text, size, elem.min_size * self.count, elem.constrained)

    def enc(self, value: Any, out: bytearray) -> None:
        if is_ndarray(value):
            raw = ndarray_bytes(self.elem, value, self.dims, self.text)
            if raw is not None:
                out += raw
                return
            value = value.tolist()
        items = flatten_checked(value, self.dims, self.text)
        _enc_elements(self.elem, items, self.dims, self.text, out)

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        if MODE.numpy:
            code = np_code(self.elem)
            if code is not None:
                end = _dec_elements(self.elem, self.count, self.dims, self.text, data, pos, False)[1]
                return ndarray_view(code, data, pos, self.count, self.dims), end
        items, pos = _dec_elements(self.elem, self.count, self.dims, self.text, data, pos)
        return nest(items, self.dims), pos

    def skip(self, data: bytes, pos: int) -> int:
        return _dec_elements(self.elem, self.count, self.dims, self.text, data, pos, False)[1]


def _enc_elements(elem: Codec, items: Sequence[Any], dims: Sequence[int], text: str, out: bytearray) -> None:
    for i, item in enumerate(items):
        try:
            elem.enc(item, out)
        except DataError as e:
            raise DataError(f"element {_index_text(i, dims)} of {_short(text)}: {e}") from None


def _dec_elements(
    elem: Codec, count: int, dims: Sequence[int], text: str, data: bytes, pos: int, build: bool = True
) -> tuple[list[Any], int]:
    """The ``count`` elements at ``pos`` (``build`` False: only checked, no list).

    Many fixed-size elements are checked at once, at C speed: their booleans and
    enums column by column (so that 16 MiB of bad data is refused as quickly as
    good data is accepted), leaf elements also read at once."""
    size = elem.fixed_size
    if count > 16 and size is not None and pos + count * size <= len(data) and _items(elem, {}) <= _FLAT_ITEMS:
        if elem.constrained:
            bad = _first_bad(elem, data, pos, count)
            if bad is not None:
                try:
                    elem.dec(data, pos + bad * size)
                except DataError as e:
                    raise DataError(f"element {_index_text(bad, dims)} of {_short(text)}: {e}") from None
                raise AssertionError(f"element {bad} of {text} is valid")  # pragma: no cover
        if not build:
            return [], pos + count * size
        if elem.__class__ in _BULK:
            return _bulk_values(elem, data, pos, count), pos + count * size
    items = []
    for i in range(count):
        try:
            if build:
                item, pos = elem.dec(data, pos)
                items.append(item)
            else:
                pos = elem.skip(data, pos)
        except DataError as e:
            raise DataError(f"element {_index_text(i, dims)} of {_short(text)}: {e}") from None
    return items, pos


_BOOLEANS = (False, True)
_CHARS = tuple(chr(i) for i in range(256))
_NOT_01 = re.compile(rb"[^\x00\x01]")


def _bulk_values(elem: Codec, data: bytes, pos: int, count: int) -> list[Any]:
    """``count`` valid leaf elements at ``pos``, read at once."""
    kind = elem.__class__
    if kind is BoolCodec:
        return list(map(_BOOLEANS.__getitem__, data[pos : pos + count]))
    if kind is CharCodec:
        return list(map(_CHARS.__getitem__, data[pos : pos + count]))
    if kind is EnumCodec:
        return list(map(elem.labels.__getitem__, _READERS["I"](data, pos, count)))  # type: ignore[attr-defined]
    return _READERS[elem.code](data, pos, count)  # type: ignore[attr-defined]


def _columns(codec: Codec) -> tuple[tuple[int, int, int, int], ...]:
    """(item index, byte offset, largest valid value, width) of every boolean (width 1)
    and enum (width 4) of fixed-size ``codec``, computed once."""
    cols = codec.cols
    if cols is None:
        found: list[tuple[int, int, int, int]] = []
        _constrained_items(codec, 0, 0, found)
        codec.cols = cols = tuple(found)
    return cols


def _first_bad(elem: Codec, data: bytes, pos: int, count: int) -> int | None:
    """The index of the first of ``count`` fixed-size elements at ``pos`` with a bad
    boolean or enum, or None. Column by column, each at C speed."""
    size = elem.fixed_size
    end = pos + count * size  # type: ignore[operator]
    first: int | None = None
    for _, byte, top, width in _columns(elem):
        if width == 1:
            m = _NOT_01.search(data[pos + byte : end : size])
            at = m.start() if m else None
        else:
            raw = bytearray(4 * count)
            for j in range(4):
                raw[j::4] = data[pos + byte + j : end : size]
            values = array.array("I")
            values.frombytes(raw)
            if not _LITTLE_ENDIAN:
                values.byteswap()
            at = _first_above(values, top)
        if at is not None and (first is None or at < first):
            first = at
    return first


def _first_above(values: Any, top: int) -> int | None:
    """The index of the first of ``values`` above ``top``, or None (C speed, mostly)."""
    for start in range(0, len(values), 4096):
        chunk = values[start : start + 4096]
        if max(chunk) > top:
            for i, x in enumerate(chunk):
                if x > top:
                    return start + i
    return None


class VarArrayCodec(Codec):
    """<T:f1,f2,...>: the dimensions are values of earlier fields of the enclosing
    struct; only the elements are on the wire. The StructCodec passes the
    lengths in through ``enc_dims`` / ``dec_dims``."""

    __slots__ = ("elem",)

    def __init__(self, text: str, elem: Codec) -> None:
        super().__init__(text, None, 0, elem.constrained)
        self.elem = elem

    @staticmethod
    def _dims(lengths: Sequence[Any], labels: Sequence[str]) -> list[int]:
        dims = []
        for n, label in zip(lengths, labels, strict=False):
            n = operator.index(n)
            if n < 0:
                raise DataError(f"length field {label} is {n}; a length cannot be negative")
            dims.append(n)
        return dims

    def enc_dims(self, value: Any, out: bytearray, lengths: Sequence[Any], labels: Sequence[str]) -> None:
        dims = self._dims(lengths, labels)
        try:
            if is_ndarray(value):
                raw = ndarray_bytes(self.elem, value, dims, self.text)
                if raw is not None:
                    out += raw
                    return
                value = value.tolist()
            items = flatten_checked(value, dims, self.text)
        except DataError as e:
            if str(e).startswith("element "):
                raise
            said = ", ".join(f"field {label} = {n}" for label, n in zip(labels, dims, strict=False))
            raise DataError(f"{e} (the length comes from {said})") from None
        _enc_elements(self.elem, items, dims, self.text, out)

    def _checked_dims(self, data: bytes, pos: int, lengths: Sequence[Any],
                      labels: Sequence[str]) -> tuple[list[int], int]:
        """The dimensions and element count, refused before any allocation if the data
        left cannot hold them (or they are too many empty lists)."""
        dims = self._dims(lengths, labels)
        count = prod(dims)
        need = count * self.elem.min_size
        if need > len(data) - pos:
            raise _truncated(f"{_short(self.text)} of {count} elements", need, data, pos)
        if not count:
            spend_empty_lists(dims)
        return dims, count

    def dec_dims(
        self, data: bytes, pos: int, lengths: Sequence[Any], labels: Sequence[str]
    ) -> tuple[Any, int]:
        dims, count = self._checked_dims(data, pos, lengths, labels)
        if MODE.numpy:
            code = np_code(self.elem)
            if code is not None:
                end = _dec_elements(self.elem, count, dims, self.text, data, pos, False)[1]
                return ndarray_view(code, data, pos, count, dims), end
        items, pos = _dec_elements(self.elem, count, dims, self.text, data, pos)
        return nest(items, dims), pos

    def skip_dims(self, data: bytes, pos: int, lengths: Sequence[Any], labels: Sequence[str]) -> int:
        dims, count = self._checked_dims(data, pos, lengths, labels)
        return _dec_elements(self.elem, count, dims, self.text, data, pos, False)[1]


class PointerCodec(Codec):
    """*T: byte 0 for None, or byte 1 then the T value."""

    __slots__ = ("target",)

    def __init__(self, text: str, target: Codec) -> None:
        super().__init__(text, None, 1, True)
        self.target = target

    def enc(self, value: Any, out: bytearray) -> None:
        if value is None:
            out.append(0)
            return
        out.append(1)
        try:
            self.target.enc(value, out)
        except DataError as e:
            raise DataError(f"pointee of {_short(self.text)}: {e}") from None

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        if pos >= len(data):
            raise _truncated("pointer flag", 1, data, pos)
        flag = data[pos]
        if flag == 0:
            return None, pos + 1
        if flag != 1:
            raise DataError(f"invalid pointer flag 0x{flag:02x} at offset {pos} (must be 0 or 1)")
        try:
            return self.target.dec(data, pos + 1)
        except DataError as e:
            raise DataError(f"pointee of {_short(self.text)}: {e}") from None

    def skip(self, data: bytes, pos: int) -> int:
        if pos >= len(data):
            raise _truncated("pointer flag", 1, data, pos)
        flag = data[pos]
        if flag == 0:
            return pos + 1
        if flag != 1:
            raise DataError(f"invalid pointer flag 0x{flag:02x} at offset {pos} (must be 0 or 1)")
        try:
            return self.target.skip(data, pos + 1)
        except DataError as e:
            raise DataError(f"pointee of {_short(self.text)}: {e}") from None


class Forward(Codec):
    """A recursive use of named format ``text`` (always under a pointer); its
    ``target`` is set once the named format's codec is built."""

    __slots__ = ("target",)

    def __init__(self, name: str) -> None:
        super().__init__(name, None, 1, True)
        self.target: Codec | None = None

    def enc(self, value: Any, out: bytearray) -> None:
        self.target.enc(value, out)  # type: ignore[union-attr]

    def dec(self, data: bytes, pos: int) -> tuple[Any, int]:
        return self.target.dec(data, pos)  # type: ignore[union-attr]

    def skip(self, data: bytes, pos: int) -> int:
        return self.target.skip(data, pos)  # type: ignore[union-attr]


# ============================================================================= fast path
#
# For every compiled format we generate three small Python functions (encode,
# decode, check) specialised to it: consecutive fixed-size items are packed and
# unpacked with ONE precomputed struct.Struct call, arrays of numbers are
# passed to struct (or array.array) whole, strings are length-prefixed inline,
# recursion through named formats becomes recursive functions. A format made
# only of fixed-size items therefore encodes with one pack and decodes with one
# unpack. The generated code checks what it can cheaply and raises on anything
# it does not like (its own Reject, or whatever struct/str raise); the caller
# then re-runs the reference codec above, which either produces the precise
# DataError or handles the unusual-but-valid value (a namedtuple, an enum given
# by index, a str subclass, ...). Ordinary valid input never reaches it.


class Reject(Exception):
    """Raised by generated code for input it leaves to the reference codec."""


class TooBig(Exception):
    """The generated code would be unreasonably large; use the reference codec."""


_MAX_LINES = 5000  # generated lines per format
_MAX_CHARS = 1 << 16  # struct format characters per inline run
_RUN_CODES = 2048  # struct codes (items, or "<n>d" runs) of one generated Struct
_INLINE_ITEMS = 256  # a longer fixed array of numbers is read whole (array module), not unpacked
_FLAT_ITEMS = 4096  # a fixed-size value of at most this many items is unpacked flat, at once
_SEQ_CODES = 1024  # struct codes of one Struct that packs/unpacks repeated multi-item elements

_LITTLE_ENDIAN = sys.byteorder == "little"


class _StructCache(dict):
    """Struct methods keyed by (format chars, repeat count), made on first use."""

    def __init__(self, method: str) -> None:
        super().__init__()
        self.method = method

    def __missing__(self, key: tuple[str, int]) -> Any:
        chars, n = key
        # one item: a single struct code "<nd" however large n is; several: n copies,
        # which callers keep to _SEQ_CODES codes (_pack_seq, _unpack_seq)
        fn = getattr(struct.Struct(f"<{n}{chars}" if len(chars) == 1 else "<" + chars * n), self.method)
        if len(self) >= 512:
            self.clear()
        self[key] = fn
        return fn


def _array_reader(code: str, size: int) -> Any:
    """A function (data, pos, n) -> list of n numbers of struct ``code``."""
    if array.array(code).itemsize == size:

        def read(data: bytes, pos: int, n: int) -> list[Any]:
            items = array.array(code)
            items.frombytes(data[pos : pos + n * size])
            if not _LITTLE_ENDIAN:
                items.byteswap()
            return items.tolist()

    else:  # pragma: no cover - exotic platform

        def read(data: bytes, pos: int, n: int) -> list[Any]:
            return list(_UNPACK_N[code, n](data, pos))

    return read


def _small_ndarray(value: Any, dims: Sequence[Any]) -> list[Any]:
    """A NumPy array of shape ``dims`` as (nested) lists of Python numbers, for the arrays
    packed item by item with the rest of a value; Reject for anything else (the reference
    codec then says what is wrong)."""
    np = sys.modules.get("numpy")
    if np is None or value.__class__ is not np.ndarray or value.shape != tuple(dims):
        raise Reject
    return value.tolist()


def _fast_flatten(value: Any, dims: tuple[Any, ...]) -> Any:
    """Row-major elements of nested lists (or NumPy arrays) of shape ``dims``; Reject if
    the shape is off."""
    if value.__class__ is not list and value.__class__ is not tuple:
        value = _small_ndarray(value, dims)
    if len(value) != dims[0]:
        raise Reject
    if len(dims) == 1:
        return value
    rest = dims[1:]
    out: list[Any] = []
    for row in value:
        out += _fast_flatten(row, rest)
    return out


_PACK_N = _StructCache("pack")
_UNPACK_N = _StructCache("unpack_from")
_READERS = {code: _array_reader(code, struct.calcsize("<" + code)) for code in "bBhHiIqQfd"}
_BULK = frozenset({IntCodec, FloatCodec, BoolCodec, CharCodec, EnumCodec})


def _codes(chars: str) -> int:
    """The struct codes of format ``chars`` ("i200d?" has 3)."""
    return sum(1 for c in chars if not c.isdigit())


def _pack_seq(chars: str, n: int, args: Any) -> bytes:
    """Pack ``n`` repetitions of ``chars`` from the flat iterable ``args``, with
    Structs of at most _SEQ_CODES codes (a Struct costs memory per code)."""
    if len(chars) == 1 or len(chars) * n <= _SEQ_CODES:
        return _PACK_N[chars, n](*args)
    if args.__class__ is not list and args.__class__ is not tuple:
        args = list(args)
    k = len(chars)
    if len(args) != n * k:
        raise Reject
    per = max(1, _SEQ_CODES // k)  # elements per chunk
    pack = _PACK_N[chars, per]
    full = n - n % per
    parts = [pack(*args[i : i + per * k]) for i in range(0, full * k, per * k)]
    if full < n:
        parts.append(_PACK_N[chars, n - full](*args[full * k :]))
    return b"".join(parts)


def _unpack_seq(chars: str, n: int, data: bytes, pos: int) -> Any:
    """The flat items of ``n`` repetitions of ``chars`` at ``pos`` (see _pack_seq)."""
    if len(chars) == 1 or len(chars) * n <= _SEQ_CODES:
        return _UNPACK_N[chars, n](data, pos)
    per = max(1, _SEQ_CODES // len(chars))
    unpack = _UNPACK_N[chars, per]
    step = unpack.__self__.size
    full = n - n % per
    out: list[Any] = []
    for at in range(pos, pos + (full // per) * step, step):
        out += unpack(data, at)
    if full < n:
        out += _UNPACK_N[chars, n - full](data, pos + (full // per) * step)
    return out


def _constrained_items(codec: Codec, at: int, byte: int, out: list[tuple[int, int, int, int]]) -> tuple[int, int]:
    """Append (item index, byte offset, largest valid value, width) of each boolean
    (width 1) and enum (width 4) item of a fixed-size ``codec`` whose flat items start
    at index ``at`` and byte ``byte``; return the index and byte after it."""
    if isinstance(codec, StructCodec):
        for f in codec.fields:
            at, byte = _constrained_items(f.codec, at, byte, out)
        return at, byte
    if isinstance(codec, FixedArrayCodec):
        if not codec.elem.constrained:  # no need to go through its elements
            return at + codec.count * _items(codec.elem, {}), byte + codec.fixed_size  # type: ignore[operator]
        for _ in range(codec.count):
            at, byte = _constrained_items(codec.elem, at, byte, out)
        return at, byte
    if isinstance(codec, BoolCodec):
        out.append((at, byte, 1, 1))
    elif isinstance(codec, EnumCodec):
        out.append((at, byte, len(codec.labels) - 1, 4))
    return at + 1, byte + codec.fixed_size  # type: ignore[operator]


def _check_columns(items: Sequence[int], width: int, columns: Sequence[tuple[int, int, int, int]]) -> None:
    """Reject unless every item at ``index + k * width`` is at most its largest valid value."""
    for index, _, top, _ in columns:
        column = items[index::width]
        if column and max(column) > top:
            raise Reject


def _check_booleans(data: bytes, pos: int, n: int, size: int, columns: Sequence[tuple[int, int, int, int]]) -> None:
    """Reject unless the boolean bytes of ``n`` elements of ``size`` bytes at ``pos``
    (at the byte offsets of ``columns``) are all 0 or 1: strided slices, no numbers built."""
    end = pos + n * size
    for _, byte, _, _ in columns:
        if data[pos + byte : end : size].translate(None, b"\x00\x01"):
            raise Reject


def _has_np_array(codec: Codec) -> bool:
    """True if fixed-size ``codec`` contains an array that decodes to a NumPy array."""
    if isinstance(codec, StructCodec):
        return any(_has_np_array(f.codec) for f in codec.fields)
    if isinstance(codec, FixedArrayCodec):
        return np_code(codec.elem) is not None or _has_np_array(codec.elem)
    return False


def _items(codec: Codec, memo: dict[int, int]) -> int:
    """How many struct items a fixed-size ``codec`` unpacks to."""
    key = id(codec)
    got = memo.get(key)
    if got is None:
        if isinstance(codec, StructCodec):
            got = sum(_items(f.codec, memo) for f in codec.fields)
        elif isinstance(codec, FixedArrayCodec):
            got = codec.count * _items(codec.elem, memo)
        else:
            got = 1
        memo[key] = got
    return got
_NUMBER_CODECS = (IntCodec, FloatCodec)
_LEAF_CODECS = (IntCodec, FloatCodec, CharCodec, BoolCodec, EnumCodec)
_NOT_BOOL = frozenset({bool}).isdisjoint
_ALL_BOOL = frozenset({bool}).issuperset


def _leaf_array(value: Any, code: str, dims: tuple[Any, ...]) -> bytes:
    """The bytes of an array of numbers (or booleans, code "?") of shape ``dims``: from
    (nested) lists or tuples, or from a NumPy array. Reject if anything is off."""
    if value.__class__ is list or value.__class__ is tuple:
        if len(dims) == 1:
            if len(value) != dims[0]:
                raise Reject
            items = value
        else:
            if min(dims) < 0:
                raise Reject
            items = _fast_flatten(value, dims)
        if not (_ALL_BOOL if code == "?" else _NOT_BOOL)(map(type, items)):
            raise Reject
        return _PACK_N[code, len(items)](*items)
    np = sys.modules.get("numpy")
    if np is None or value.__class__ is not np.ndarray:
        raise Reject
    if value.shape != dims:
        raise Reject
    if value.dtype == NP_DTYPES[code]:
        return value.tobytes()
    try:
        raw = ndarray_bytes(_CODE_CODECS[code], value, dims, "")
    except DataError:
        raise Reject from None
    if raw is None:
        raise Reject
    return raw


_CODE_CODECS: dict[str, Codec] = {
    **{c.code: c for c in _PRIMITIVE_CODECS.values() if isinstance(c, (IntCodec, FloatCodec))},
    "?": _PRIMITIVE_CODECS["boolean"],
}

_BASE_NAMESPACE: dict[str, Any] = {
    "_F": Reject,
    "_type": type,
    "_NB": frozenset({bool}).isdisjoint,  # _NB(map(_type, xs)): no bool among xs
    "_AB": frozenset({bool}).issuperset,  # _AB(map(_type, xs)): all of xs are bools
    "_CH": {chr(i): i for i in range(256)},
    "_C": tuple(chr(i) for i in range(256)),
    "_B": (False, True),
    "_chain": itertools.chain.from_iterable,
    "_flatten": _fast_flatten,
    "_nest": nest,
    "_VP": _PACK_N,
    "_VU": _UNPACK_N,
    "_VPS": _pack_seq,
    "_VUS": _unpack_seq,
    "_EF": EMPTY_LISTS_FREE,
    "_01": b"\x00\x01",
    "_CK": _check_columns,
    "_CB": _check_booleans,
    "_EL": empty_lists,
    "_AE": _leaf_array,
    "_SA": _small_ndarray,
    "_NV": ndarray_view,
    **{f"_R{code}": reader for code, reader in _READERS.items()},
}


def _unpack_code(codec: Codec) -> str:
    """The struct code a leaf codec is read with (booleans as bytes, to check them)."""
    if isinstance(codec, _NUMBER_CODECS):
        return codec.code
    if isinstance(codec, (BoolCodec, CharCodec)):
        return "B"
    return "I"  # enum


class _Gen:
    """Collects the generated functions of one format and their constants."""

    def __init__(self, numpy: bool = False) -> None:
        self.numpy = numpy  # decode arrays of numbers to NumPy arrays
        self.ns: dict[str, Any] = dict(_BASE_NAMESPACE)
        self.sources: list[str] = []
        self.lines = 0
        self.emitted = 0  # statements emitted so far (stops runaway generation early)
        self.counter = 0
        self.memo: dict[tuple[Any, ...], Any] = {}
        self.item_counts: dict[int, int] = {}

    def emit_line(self) -> None:
        self.emitted += 1
        if self.emitted > 2 * _MAX_LINES:
            raise TooBig

    def columns(self, codec: Codec) -> str:
        """A constant: the (item index, byte offset, largest valid value) of every
        boolean and enum item of small fixed-size ``codec`` (see _check_columns)."""
        key = ("K", id(codec))
        if key not in self.memo:
            self.memo[key] = name = self.name("K")
            self.ns[name] = _columns(codec)
        return self.memo[key]

    def only_booleans(self, codec: Codec) -> bool:
        """True when the constrained items of small ``codec`` are all booleans."""
        name = self.columns(codec)
        return all(width == 1 for _, _, _, width in self.ns[name])

    def small(self, codec: Codec) -> bool:
        """True for a fixed-size codec of at most _FLAT_ITEMS items (unpacked flat)."""
        return (codec.fixed_size is not None and _items(codec, self.item_counts) <= _FLAT_ITEMS
                and not (self.numpy and _has_np_array(codec)))

    def name(self, prefix: str) -> str:
        self.counter += 1
        return f"{prefix}{self.counter}"

    def const(self, key: tuple[Any, ...], value: Any, prefix: str) -> str:
        """A namespace name for ``value``, one per ``key``."""
        if key not in self.memo:
            self.memo[key] = name = self.name(prefix)
            self.ns[name] = value
        return self.memo[key]

    def packer(self, chars: str) -> str:
        return self.const(("P", chars), struct.Struct("<" + chars).pack, "P")

    def unpacker(self, chars: str) -> str:
        return self.const(("U", chars), struct.Struct("<" + chars).unpack_from, "U")

    def enum_index(self, codec: EnumCodec) -> str:
        return self.const(("E", id(codec)), codec.index, "E")

    def enum_labels(self, codec: EnumCodec) -> str:
        return self.const(("L", id(codec)), codec.labels, "N")

    def add(self, lines: list[str]) -> None:
        self.lines += len(lines)
        if self.lines > _MAX_LINES:
            raise TooBig
        self.sources.append("\n".join(lines))

    def finish(self, *names: str) -> list[Any]:
        source = "\n\n".join(self.sources) + "\n"
        exec(compile(source, "<tca format>", "exec"), self.ns)
        return [self.ns[n] for n in names]

    # -- helper functions shared by the emitters

    def flat_encoder(self, codec: Codec) -> tuple[str, str]:
        """(function name, pack chars) of ``f(value) -> tuple of pack arguments``
        for a fixed-size codec."""
        key = ("G", id(codec))
        if key not in self.memo:
            fn = self.name("_g")
            e = _Enc(self, flat=True)
            e.emit(codec, "v")
            e.check_numbers()
            args = ", ".join(expr for _, expr in e.pending)
            self.add([f"def {fn}(v):", *e.lines, f"    return ({args},)"])
            self.memo[key] = (fn, "".join(chars for chars, _ in e.pending))
        return self.memo[key]

    def flat_decoder(self, codec: Codec) -> tuple[str, str, int]:
        """(function name, unpack chars, leaf count) of ``f(t, o) -> value``
        building a fixed-size value from tuple ``t`` starting at index ``o``."""
        key = ("H", id(codec))
        if key not in self.memo:
            fn = self.name("_h")
            d = _Dec(self, check=False, flat=("t", "o"))
            expr = d.value(codec)
            self.add([f"def {fn}(t, o):", *d.lines, f"    return {expr}"])
            self.memo[key] = (fn, "".join(d.run), d.run_n)
        return self.memo[key]

    def named_encoder(self, codec: Codec) -> str:
        """``f(value, append)`` for a recursively used named format."""
        key = ("RE", id(codec))
        if key not in self.memo:
            self.memo[key] = fn = self.name("_re")
            e = _Enc(self, straight=False)
            e.emit(codec, "v")
            e.flush()
            self.add([f"def {fn}(v, _a):", *e.lines])
        return self.memo[key]

    def named_decoder(self, codec: Codec, check: bool) -> str:
        """``f(data, pos) -> (value, pos)`` (check: ``-> pos``) for a recursive named format."""
        key = ("RD", id(codec), check)
        if key not in self.memo:
            self.memo[key] = fn = self.name("_rd")
            d = _Dec(self, check=check)
            expr = d.value(codec)
            d.flush()
            tail = "    return p" if check else f"    return {expr}, p"
            self.add([f"def {fn}(b, p, E):", "    L = len(b)", *d.lines, tail])
        return self.memo[key]


class _Enc:
    """Emits encoder statements. Fixed-size items accumulate in ``pending`` as
    (struct chars, argument expression) and go out as one pack call on
    ``flush``. While the code is straight-line the resulting byte parts are
    collected in ``parts`` and concatenated by the final return; once a loop
    or branch is needed they are appended to a list with ``_a`` instead
    (``parts`` is None). In ``flat`` mode (helper functions for array
    elements) nothing may be flushed: the caller packs."""

    def __init__(self, gen: _Gen, flat: bool = False, straight: bool = True) -> None:
        self.g = gen
        self.flat = flat
        self.lines: list[str] = []
        self.indent = 1
        self.pending: list[tuple[str, str]] = []
        self.pending_codes = 0
        self.numbers: list[str] = []  # pending number variables still to check for bools
        self.parts: list[str] | None = [] if straight else None

    def line(self, text: str) -> None:
        self.g.emit_line()
        self.lines.append("    " * self.indent + text)

    def pend(self, chars: str, expr: str, codes: int = 1) -> None:
        """Add a fixed-size item to the pending pack call (packing what is pending
        first if the call would get more than _RUN_CODES codes)."""
        if self.pending_codes + codes > _RUN_CODES and self.pending and not self.flat:
            self.flush()
        self.pending.append((chars, expr))
        self.pending_codes += codes

    def put(self, expr: str) -> None:
        """Output the bytes object ``expr`` (after everything pending)."""
        self.flush()
        self._put(expr)

    def _put(self, expr: str) -> None:
        if self.parts is not None:
            self.parts.append(expr)
        else:
            self.line(f"_a({expr})")

    def list_mode(self) -> None:
        """Switch to appending parts (before a loop or a branch)."""
        self.flush()
        if self.parts is not None:
            parts, self.parts = self.parts, None
            for expr in parts:
                self._put(expr)

    def pack_call(self) -> str:
        chars = "".join(chars for chars, _ in self.pending)
        return f"{self.g.packer(chars)}({', '.join(expr for _, expr in self.pending)})"

    def check_numbers(self) -> None:
        """One statement rejecting bools among the pending number variables."""
        if self.numbers:
            test = " or ".join(f"{x} is True or {x} is False" for x in self.numbers)
            self.line(f"if {test}: raise _F")
            self.numbers = []

    def flush(self) -> None:
        self.check_numbers()
        if self.pending:
            if self.flat:  # pragma: no cover - flat codecs never need it
                raise TooBig
            call = self.pack_call()
            self.pending = []
            self.pending_codes = 0
            self._put(call)

    def result(self) -> str:
        """The return expression of a straight-line encoder."""
        self.flush()
        assert self.parts is not None
        if len(self.parts) <= 3:
            return " + ".join(self.parts) or "b''"
        return "b''.join((" + ", ".join(self.parts) + ",))"

    def chunk(self, chars: str, arg: str, count: int | None, seq: str) -> None:
        """``count`` fixed items of ``chars`` (None: ``len(seq)`` items) from the
        flat iterable ``arg``."""
        codes = 1 if len(chars) == 1 else _codes(chars) * (count or 0)
        if count is not None and codes <= _RUN_CODES:
            self.pend(f"{count}{chars}" if len(chars) == 1 else chars * count, f"*{arg}", codes)
        elif self.flat:
            raise TooBig
        else:
            n = str(count) if count is not None else f"len({seq})"
            self.put(f"_VPS({chars!r}, {n}, {arg})")

    def emit(self, c: Codec, x: str) -> None:
        """Statements encoding the value in variable ``x`` with codec ``c``."""
        if isinstance(c, _NUMBER_CODECS):
            self.numbers.append(x)
            self.pend(c.code, x)
        elif isinstance(c, BoolCodec):
            self.line(f"if {x} is not True and {x} is not False: raise _F")
            self.pend("?", x)
        elif isinstance(c, CharCodec):
            self.pend("B", f"_CH[{x}]")
        elif isinstance(c, EnumCodec):
            self.pend("I", f"{self.g.enum_index(c)}[{x}]")
        elif isinstance(c, StringCodec):
            s = self.g.name("s")
            self.line(f"if {x}.__class__ is not str: raise _F")
            self.line(f"{s} = {x}.encode()")
            self.pend("I", f"len({s})")
            self.put(s)
        elif isinstance(c, StructCodec):
            self.struct(c, x)
        elif isinstance(c, FixedArrayCodec) and not self.flat and c.count > _INLINE_ITEMS and np_code(c.elem):
            self.put(f"_AE({x}, {np_code(c.elem)!r}, {c.dims!r})")  # lists or a NumPy array
        elif isinstance(c, FixedArrayCodec):
            if len(c.dims) == 1:
                self.line(f"if {x}.__class__ is not list and {x}.__class__ is not tuple: "
                          f"{x} = _SA({x}, {c.dims!r})")  # a NumPy array: its Python numbers
                self.line(f"if len({x}) != {c.count}: raise _F")
                items = x
            else:
                items = self.g.name("l")
                self.line(f"{items} = _flatten({x}, {c.dims!r})")
            self.elements(c.elem, items, c.count)
        elif isinstance(c, PointerCodec):
            self.list_mode()
            self.line(f"if {x} is None:")
            self.line("    _a(b'\\x00')")
            self.line("else:")
            self.indent += 1
            self.pend("B", "1")
            self.emit(c.target, x)
            self.flush()
            self.indent -= 1
        elif isinstance(c, Forward):
            fn = self.g.named_encoder(c.target)  # type: ignore[arg-type]
            self.list_mode()
            self.line(f"{fn}({x}, _a)")
        else:  # pragma: no cover
            raise TypeError(f"no encoder for {c!r}")

    def struct(self, c: StructCodec, x: str) -> None:
        names = [self.g.name("f") for _ in c.fields]
        if c.named:
            self.line(f"if {x}.__class__ is not dict or len({x}) != {len(names)}: raise _F")
            for field, v in zip(c.fields, names, strict=False):
                self.line(f"{v} = {x}[{field.name!r}]")
        else:
            self.line(f"if {x}.__class__ is not tuple and {x}.__class__ is not list: raise _F")
            self.line(f"{', '.join(names)}, = {x}")
        for field, v in zip(c.fields, names, strict=False):
            if field.dims is None:
                self.emit(field.codec, v)
                continue
            dims = [names[j] for j in field.dims]
            code = np_code(field.codec.elem)  # type: ignore[attr-defined]
            if code is not None and not self.flat:  # lists or a NumPy array
                self.put(f"_AE({v}, {code!r}, ({', '.join(dims)},))")
                continue
            if len(dims) == 1:
                self.line(f"if {v}.__class__ is not list and {v}.__class__ is not tuple "
                          f"or len({v}) != {dims[0]}: raise _F")
                items = v
            else:
                self.line(f"if {' or '.join(f'{d} < 0' for d in dims)}: raise _F")
                items = self.g.name("l")
                self.line(f"{items} = _flatten({v}, ({', '.join(dims)},))")
            self.elements(field.codec.elem, items, None)  # type: ignore[attr-defined]

    def elements(self, elem: Codec, items: str, count: int | None) -> None:
        """The elements in sequence ``items``: ``count`` of them, or len(items)."""
        if isinstance(elem, _NUMBER_CODECS):
            self.line(f"if not _NB(map(_type, {items})): raise _F")
            self.chunk(elem.code, items, count, items)
        elif isinstance(elem, BoolCodec):
            self.line(f"if not _AB(map(_type, {items})): raise _F")
            self.chunk("?", items, count, items)
        elif isinstance(elem, CharCodec):
            self.chunk("B", f"map(_CH.__getitem__, {items})", count, items)
        elif isinstance(elem, EnumCodec):
            self.chunk("I", f"map({self.g.enum_index(elem)}.__getitem__, {items})", count, items)
        elif self.g.small(elem):
            fn, chars = self.g.flat_encoder(elem)
            self.chunk(chars, f"_chain(map({fn}, {items}))", count, items)
        else:
            self.list_mode()
            e = self.g.name("e")
            self.line(f"for {e} in {items}:")
            self.indent += 1
            self.emit(elem, e)
            self.flush()
            self.indent -= 1


class _Dec:
    """Emits decoder (or, with ``check``, validator) statements over ``b`` at
    offset ``p`` (``L = len(b)``). Fixed-size items accumulate in a run that
    one unpack_from call reads on ``flush``; value expressions refer to the
    run's tuple. In ``flat`` mode (t, o) the items come from tuple ``t`` at
    index ``o`` instead and nothing is read."""

    def __init__(self, gen: _Gen, check: bool, flat: tuple[str, str | None] | None = None) -> None:
        self.g = gen
        self.check = check
        self.flat = flat
        self.lines: list[str] = []
        self.indent = 1
        self.run: list[str] = []
        self.run_var = flat[0] if flat else ""
        self.run_n = 0
        self.run_size = 0
        self.run_codes = 0
        self.post: list[str] = []

    def line(self, text: str) -> None:
        self.g.emit_line()
        self.lines.append("    " * self.indent + text)

    def leaf(self, chars: str, n: int, size: int, codes: int = 1) -> tuple[str, str]:
        """Add ``n`` items to the run; return (tuple name, index expression of the first).
        A run grows to _RUN_CODES struct codes at most: then it is read and a new one starts."""
        if not self.flat and self.run and self.run_codes + codes > _RUN_CODES:
            self.flush()
        if not self.flat and not self.run:
            self.run_var = self.g.name("t")
        i = self.run_n
        self.run.append(chars)
        self.run_n += n
        self.run_size += size
        self.run_codes += codes
        if self.flat and self.flat[1]:
            return self.run_var, f"{self.flat[1]} + {i}"
        return self.run_var, str(i)

    def item(self, chars: str, size: int) -> str:
        t, i = self.leaf(chars, 1, size)
        return f"{t}[{i}]"

    def flush(self) -> None:
        if self.run and not self.flat:
            self.line(f"{self.run_var} = {self.g.unpacker(''.join(self.run))}(b, p)")
            self.line(f"p += {self.run_size}")
            for text in self.post:
                self.line(text)
            self.run, self.run_n, self.run_size, self.run_codes, self.post = [], 0, 0, 0, []

    def value(self, c: Codec) -> str:
        """Statements decoding one ``c`` value; returns an expression for it
        (valid once the run is flushed; meaningless in check mode)."""
        if isinstance(c, _NUMBER_CODECS):
            return self.item(c.code, c.fixed_size)  # type: ignore[arg-type]
        if isinstance(c, CharCodec):
            return f"_C[{self.item('B', 1)}]"
        if isinstance(c, BoolCodec):
            r = self.item("B", 1)
            if self.check:
                self.post.append(f"if {r} > 1: raise _F")
            return f"_B[{r}]"
        if isinstance(c, EnumCodec):
            r = self.item("I", 4)
            if self.check:
                self.post.append(f"if {r} >= {len(c.labels)}: raise _F")
            return f"{self.g.enum_labels(c)}[{r}]"
        if isinstance(c, StringCodec):
            n = self.item("I", 4)
            self.flush()
            q = self.g.name("q")
            self.line(f"{q} = p + {n}")
            s = self.g.name("s")
            self.line(f"{s} = b[p:{q}].decode()" if not self.check else f"b[p:{q}].decode()")
            self.line(f"p = {q}")
            return s
        if isinstance(c, StructCodec):
            exprs: list[str] = []
            for field in c.fields:
                if field.dims is None:
                    exprs.append(self.value(field.codec))
                else:
                    self.flush()
                    exprs.append(self.var_array(field.codec.elem, [exprs[j] for j in field.dims]))  # type: ignore[attr-defined]
            if c.named:
                return "{" + ", ".join(f"{f.name!r}: {e}" for f, e in zip(c.fields, exprs, strict=False)) + "}"
            return "(" + ", ".join(exprs) + ",)"
        if isinstance(c, FixedArrayCodec):
            return self.fixed_array(c)
        if isinstance(c, PointerCodec):
            flag = self.item("B", 1)
            self.flush()
            v = self.g.name("v")
            self.line(f"if {flag} == 1:")
            self.indent += 1
            e = self.value(c.target)
            self.flush()
            if not self.check:
                self.line(f"{v} = {e}")
            self.indent -= 1
            self.line(f"elif {flag}: raise _F")
            if not self.check:
                self.line(f"else: {v} = None")
            return v
        if isinstance(c, Forward):
            self.flush()
            fn = self.g.named_decoder(c.target, self.check)  # type: ignore[arg-type]
            v = self.g.name("v")
            self.line(f"p = {fn}(b, p, E)" if self.check else f"{v}, p = {fn}(b, p, E)")
            return v
        raise TypeError(f"no decoder for {c!r}")  # pragma: no cover

    def _leaf_items(self, elem: Codec, seq: str) -> str:
        """An iterable of the decoded values of leaf ``elem`` from raw ``seq``."""
        if isinstance(elem, _NUMBER_CODECS):
            return seq
        if isinstance(elem, CharCodec):
            return f"map(_C.__getitem__, {seq})"
        if isinstance(elem, BoolCodec):
            return f"map(_B.__getitem__, {seq})"
        return f"map({self.g.enum_labels(elem)}.__getitem__, {seq})"  # type: ignore[arg-type]

    def _leaf_check(self, elem: Codec, seq: str, nonempty: str = "") -> str | None:
        """A statement validating raw leaf values ``seq`` in check mode, if needed."""
        guard = f"{nonempty} and " if nonempty else ""
        if isinstance(elem, BoolCodec):
            return f"if {guard}max({seq}) > 1: raise _F"
        if isinstance(elem, EnumCodec):
            return f"if {guard}max({seq}) >= {len(elem.labels)}: raise _F"
        return None

    @staticmethod
    def _shape(items: str, dims: str, one_dim: bool, is_list: bool) -> str:
        if one_dim:
            return items if is_list else f"list({items})"
        return f"_nest({items if is_list else f'list({items})'}, {dims})"

    def numpy_leaf(self, elem: Codec, n: str, shape: str) -> str:
        """``n`` numbers or booleans at ``p`` as a NumPy array (room already checked)."""
        out = self.g.name("a")
        code = np_code(elem)
        if code == "?":
            self.line(f"if b[p:p + {n}].translate(None, _01): raise _F")
        self.line(f"{out} = _NV({code!r}, b, p, {n}, {shape})")
        self.line(f"p += {n} * {elem.fixed_size}")
        return out

    def fixed_array(self, c: FixedArrayCodec) -> str:
        elem, n = c.elem, c.count
        one = len(c.dims) == 1
        if self.g.numpy and not self.check and np_code(elem) is not None:
            self.flush()
            self.line(f"if {n * elem.fixed_size} > L - p: raise _F")  # type: ignore[operator]
            return self.numpy_leaf(elem, str(n), repr(c.dims))
        if isinstance(elem, _LEAF_CODECS):
            if not self.flat and n > _INLINE_ITEMS:
                self.flush()
                self.line(f"if {n * elem.fixed_size} > L - p: raise _F")  # type: ignore[operator]
                return self._bulk(elem, str(n), repr(c.dims), one)
            code = _unpack_code(elem)
            t, i = self.leaf(f"{n}{code}", n, n * elem.fixed_size)  # type: ignore[operator]
            raw = f"{t}[{i}:{i} + {n}]"
            if self.check:
                test = self._leaf_check(elem, raw)
                if test:
                    self.post.append(test)
                return "None"
            return self._shape(self._leaf_items(elem, raw), repr(c.dims), one, False)
        if self.g.small(elem):
            fn, chars, w = self.g.flat_decoder(elem)
            codes = _codes(chars) * n
            if self.flat or codes <= _RUN_CODES:
                if len(chars) * n > _MAX_CHARS:  # pragma: no cover - flat values are small
                    raise TooBig
                t, i = self.leaf(chars * n, n * w, n * elem.fixed_size, codes)  # type: ignore[operator]
                items = f"[{fn}({t}, _o) for _o in range({i}, {i} + {n * w}, {w})]"
                if self.check:
                    if elem.constrained:
                        self.post.append(f"_CK({t}[{i}:{i} + {n * w}], {w}, {self.g.columns(elem)})")
                    return "None"
                return self._shape(items, repr(c.dims), one, True)
            self.flush()
            self.line(f"if {n * elem.fixed_size} > L - p: raise _F")  # type: ignore[operator]
            return self._sequence(elem, str(n), repr(c.dims), one)
        return self._loop(elem, str(n), repr(c.dims), one)

    def _loop(self, elem: Codec, count: str, dims: str, one: bool) -> str:
        """Decode ``count`` elements one by one."""
        self.flush()
        lst = self.g.name("a")
        if not self.check:
            self.line(f"{lst} = []")
        self.line(f"for _ in range({count}):")
        self.indent += 1
        e = self.value(elem)
        self.flush()
        if not self.check:
            self.line(f"{lst}.append({e})")
        self.indent -= 1
        return self._shape(lst, dims, one, True)

    def _bulk(self, elem: Codec, n: str, shape: str, one: bool) -> str:
        """``n`` leaf elements read whole at ``p`` (bounds already checked)."""
        out = self.g.name("a")
        size = elem.fixed_size
        if isinstance(elem, _NUMBER_CODECS):
            raw = f"_R{elem.code}(b, p, {n})"
        elif isinstance(elem, EnumCodec):
            raw = f"_RI(b, p, {n})"
        else:
            raw = f"b[p:p + {n}]"
        if self.check:
            if isinstance(elem, BoolCodec):  # any byte but 0 and 1 left after deleting them
                self.line(f"if b[p:p + {n}].translate(None, _01): raise _F")
            else:
                test = self._leaf_check(elem, raw, nonempty=n)
                if test:
                    self.line(test)
        else:  # the readers of numbers return lists already
            is_list = isinstance(elem, _NUMBER_CODECS)
            self.line(f"{out} = {self._shape(self._leaf_items(elem, raw), shape, one, is_list)}")
        self.line(f"p += {n} * {size}")
        return out

    def _sequence(self, elem: Codec, n: str, shape: str, one: bool) -> str:
        """``n`` small fixed-size elements unpacked at ``p`` (bounds already checked)."""
        out = self.g.name("a")
        fn, chars, w = self.g.flat_decoder(elem)
        if self.check and elem.constrained and self.g.only_booleans(elem):
            self.line(f"_CB(b, p, {n}, {elem.fixed_size}, {self.g.columns(elem)})")
        elif not self.check or elem.constrained:
            tt = self.g.name("t")
            self.line(f"{tt} = _VUS({chars!r}, {n}, b, p)")
            if self.check:
                self.line(f"_CK({tt}, {w}, {self.g.columns(elem)})")
            else:
                items = f"[{fn}({tt}, _o) for _o in range(0, {n} * {w}, {w})]"
                self.line(f"{out} = {self._shape(items, shape, one, True)}")
        self.line(f"p += {n} * {elem.fixed_size}")
        return out

    def var_array(self, elem: Codec, dims: list[str]) -> str:
        """A variable array whose dimensions are the expressions ``dims``."""
        n = self.g.name("n")
        one = len(dims) == 1
        if one:
            self.line(f"{n} = {dims[0]}")
            self.line(f"if {n} < 0 or {n} * {elem.min_size} > L - p: raise _F")
        else:
            self.line(f"if {' or '.join(f'{d} < 0' for d in dims)}: raise _F")
            self.line(f"{n} = {' * '.join(dims)}")
            self.line(f"if {n} * {elem.min_size} > L - p: raise _F")
        # no byte bounds the lists of an empty array, (2**64 - 1, 0): charge them to E
        self.line(f"if not {n}:")
        self.line("    E[0] -= " + ("1" if one else f"_EL(({', '.join(dims)},))"))
        self.line("    if E[0] < 0: raise _F")
        shape = f"({', '.join(dims)},)"
        if self.g.numpy and not self.check and np_code(elem) is not None:
            return self.numpy_leaf(elem, n, shape)
        if isinstance(elem, _LEAF_CODECS):
            return self._bulk(elem, n, shape, one)
        if self.g.small(elem):
            return self._sequence(elem, n, shape, one)
        return self._loop(elem, n, shape, one)


def build_fast(codec: Codec) -> tuple[Any, Any, Any] | None:
    """Generated (encode, decode, check) functions for ``codec``, or None when
    the format is too large for generated code. ``encode(value) -> bytes``,
    ``decode(data) -> value`` and ``check(data) -> None`` raise anything (not
    necessarily DataError) on input they do not accept."""
    try:
        return _build_fast(codec)
    except (TooBig, SyntaxError, RecursionError, MemoryError, OverflowError, struct.error):
        # too large or too deeply nested for generated code (Python's compiler allows
        # 20 nested blocks): the reference codec does all
        return None


def build_numpy_decoder(codec: Codec) -> Any:
    """A generated ``decode(data) -> value`` for ``codec`` that returns its arrays of numbers
    and booleans as NumPy arrays (views into ``data``), or None when the format is too large
    for generated code. Like build_fast's, it raises anything on input it does not accept."""
    try:
        g = _Gen(numpy=True)
        if g.small(codec):
            return build_fast(codec)[1]  # type: ignore[index]  # no array of numbers in it
        d = _Dec(g, check=False)
        expr = d.value(codec)
        d.flush()
        g.add(["def _decode(b):", "    L = len(b)", "    p = 0", "    E = [L + _EF]", *d.lines,
               "    if p != L: raise _F", f"    return {expr}"])
        return g.finish("_decode")[0]
    except (TooBig, SyntaxError, RecursionError, MemoryError, OverflowError, struct.error, TypeError):
        return None


def _build_fast(codec: Codec) -> tuple[Any, Any, Any]:
    g = _Gen()

    e = _Enc(g)
    e.emit(codec, "v")
    if e.parts is not None:
        result = e.result()  # may still emit statements
        body = [*e.lines, f"    return {result}"]
    else:
        e.flush()
        body = ["    _p = []", "    _a = _p.append", *e.lines, "    return b''.join(_p)"]
    g.add(["def _encode(v):", *body])

    if g.small(codec):  # fixed size, few items: one unpack of the whole value
        d = _Dec(g, check=False, flat=("t", None))
        expr = d.value(codec)
        chars = "".join(d.run)
        unpack = g.const(("X", chars), struct.Struct("<" + chars).unpack, "X")
        trivial = "(" + ", ".join(f"t[{i}]" for i in range(d.run_n)) + ",)"
        if expr == trivial:  # a flat tuple of numbers: unpack is the decoder
            g.add(["_decode = " + unpack])
        else:
            g.add(["def _decode(b):", f"    t = {unpack}(b)", *d.lines, f"    return {expr}"])
        if codec.constrained:
            g.add(["def _check(b):", "    _decode(b)"])
        else:
            g.add(["def _check(b):", f"    if len(b) != {codec.fixed_size}: raise _F"])
    else:
        for check, fn in ((False, "_decode"), (True, "_check")):
            if check and codec.fixed_size is not None and not codec.constrained:
                g.add(["def _check(b):", f"    if len(b) != {codec.fixed_size}: raise _F"])
                continue
            d = _Dec(g, check=check)
            expr = d.value(codec)
            d.flush()
            # E: how many more lists without elements this decode may build
            g.add([f"def {fn}(b):", "    L = len(b)", "    p = 0", "    E = [L + _EF]", *d.lines,
                   "    if p != L: raise _F", f"    return {'None' if check else expr}"])
    enc, dec, chk = g.finish("_encode", "_decode", "_check")
    return enc, dec, chk
