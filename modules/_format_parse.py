"""Parser of the tca format language (TCA / IPC style).

This module turns format text into a small syntax tree and writes the tree
back as canonical text. It knows nothing about named formats beyond their
names: resolving them, and the checks that need them, happen in
:mod:`modules.formats`. The byte codec lives in :mod:`modules._format_codec`.

Grammar (whitespace between tokens is free)::

    format    := <empty> | type
    type      := PRIMITIVE | NAME | struct | enum | fixed | pointer
    struct    := "{" field ("," field)* "}"          all fields named, or none
    field     := NAME ":" ftype | ftype
    ftype     := type | var                          a variable array only here
    enum      := "{" "enum" LABEL ("," LABEL)* "}"
    fixed     := "[" type ":" INT ("," INT)* "]"
    var       := "<" type ":" dim ("," dim)* ">"
    dim       := INT | NAME                          1-based field number or field name
    pointer   := "*" type

Tokens: punctuation ``{ } [ ] < > * : ,``; identifiers ``[A-Za-z_][A-Za-z0-9_]*``;
integers ``[0-9]+``. Spaces, tabs, CR and LF separate tokens. Anything else is
an error at its offset. Every error is a :class:`FormatError` whose
``position`` is the 0-based offset (in characters) of the token at fault, or
``len(text)`` for an unexpected end.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Union

from tca.errors import FormatError
from tca.format_limits import (
    MAX_ARRAY_ELEMENTS,
    MAX_DIMENSIONS,
    MAX_FIELDS,
    MAX_LABELS,
    MAX_NESTING,
    MAX_TEXT_LENGTH,
)

__all__ = [
    "PRIMITIVES",
    "INTEGER_PRIMITIVES",
    "MAX_DIMENSION",
    "Prim",
    "Ref",
    "Field",
    "Struct",
    "Enum",
    "FixedArray",
    "Dim",
    "VarArray",
    "Pointer",
    "Node",
    "parse",
    "canonical",
    "is_identifier",
]

INTEGER_PRIMITIVES: frozenset[str] = frozenset(
    {"byte", "ubyte", "short", "ushort", "int", "uint", "long", "ulong"}
)
PRIMITIVES: frozenset[str] = INTEGER_PRIMITIVES | {"char", "float", "double", "boolean", "string"}

#: Largest element count of one fixed array (kept for old users; see modules.format_limits).
MAX_DIMENSION = MAX_ARRAY_ELEMENTS

_IDENT_START = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_")
_IDENT_REST = _IDENT_START | frozenset("0123456789")
# one token after optional whitespace: punctuation, identifier, integer, or any other
# character but whitespace (a "bad" token); only trailing whitespace would match nothing
_TOKEN_RE = re.compile(r"[ \t\r\n]*(?:([{}\[\]<>*:,])|([A-Za-z_][A-Za-z0-9_]*)|([0-9]+)|([^ \t\r\n]))")
_KINDS = (None, "punct", "ident", "int", "bad")
_SPACE = " \t\r\n"


# ----------------------------------------------------------------------------- tree


@dataclass(frozen=True, slots=True)
class Prim:
    """A primitive type such as ``int`` or ``string``."""

    name: str
    pos: int


@dataclass(frozen=True, slots=True)
class Ref:
    """A reference to a named format of the registry."""

    name: str
    pos: int


@dataclass(frozen=True, slots=True)
class Field:
    """One struct field; ``name`` is None in a positional struct."""

    name: str | None
    type: "Node"
    pos: int


@dataclass(frozen=True, slots=True)
class Struct:
    """``{int, string}`` (positional) or ``{x: double, y: double}`` (named)."""

    fields: tuple[Field, ...]
    named: bool
    pos: int


@dataclass(frozen=True, slots=True)
class Enum:
    """``{enum A, B, C}``: the value is the label, the wire carries its index."""

    labels: tuple[str, ...]
    pos: int


@dataclass(frozen=True, slots=True)
class FixedArray:
    """``[T:d1,d2,...]``: a row-major array with constant dimensions."""

    elem: "Node"
    dims: tuple[int, ...]
    pos: int


@dataclass(frozen=True, slots=True)
class Dim:
    """One dimension of a variable array: the enclosing struct's field ``index``.

    ``ref`` is the dimension as written (a 1-based number or a field name);
    ``index`` is the resolved 0-based field index.
    """

    ref: int | str
    index: int
    pos: int


@dataclass(frozen=True, slots=True)
class VarArray:
    """``<T:1>`` or ``<T:n>``: dimensions taken from earlier fields of the struct."""

    elem: "Node"
    dims: tuple[Dim, ...]
    pos: int


@dataclass(frozen=True, slots=True)
class Pointer:
    """``*T``: a value of T, or None."""

    target: "Node"
    pos: int


Node = Union[Prim, Ref, Struct, Enum, FixedArray, VarArray, Pointer]


def is_identifier(name: str) -> bool:
    """True when ``name`` is a valid identifier of the format language."""
    return bool(name) and name[0] in _IDENT_START and all(c in _IDENT_REST for c in name)


# ----------------------------------------------------------------------------- tokens


@dataclass(slots=True)
class _Token:
    kind: str  # "punct", "ident", "int", "bad" (a character no token starts with), "end"
    value: str
    pos: int


def _tokenize(text: str) -> list[_Token]:
    """Split ``text`` into tokens. A bad character becomes a "bad" token so that
    the parser reports it only when it gets there (errors come left to right)."""
    tokens: list[_Token] = []
    append = tokens.append
    # without trailing whitespace every match starts where the last one ended (with
    # it, each position would rescan the rest: quadratic)
    for m in _TOKEN_RE.finditer(text.rstrip(_SPACE)):
        group = m.lastindex
        kind = _KINDS[group]  # type: ignore[index]
        append(_Token(kind, m.group(group), m.start(group)))  # type: ignore[arg-type]
        if group == 4:
            break  # nothing after a bad character matters
    end = _Token("end", "", len(text))
    tokens += (end, end, end)  # so that looking ahead never runs off the list
    return tokens


def _small_int(digits: str) -> int:
    """The value of a decimal token, capped (a 10,000-digit dimension is simply too
    large; Python refuses to convert more than 4300 digits)."""
    digits = digits.lstrip("0") or "0"
    return int(digits) if len(digits) <= 18 else 10**18


def _describe(tok: _Token) -> str:
    if tok.kind == "end":
        return "the end of the format"
    return repr(tok.value)


# ----------------------------------------------------------------------------- parser


class _Scope:
    """The fields of the struct being parsed, for the dimensions of its variable arrays."""

    __slots__ = ("fields", "index")

    def __init__(self) -> None:
        self.fields: list[Field] = []
        self.index: dict[str, int] = {}  # field name -> 0-based index


class _Parser:
    """Recursive-descent parser over the token list of one format text.

    ``level`` is the nesting depth of the type being parsed (see MAX_NESTING):
    every struct, array, pointer and name counts one, so the recursion is as
    deep as MAX_NESTING at most."""

    def __init__(self, text: str) -> None:
        self.text = text
        self.tokens = _tokenize(text)
        self.i = 0

    # -- token helpers

    def peek(self, ahead: int = 0) -> _Token:
        tok = self.tokens[self.i + ahead]  # the parser stops at the first "end"
        if tok.kind == "bad":
            raise self.error(f"unexpected character {tok.value!r}", tok.pos)
        return tok

    def next(self) -> _Token:
        tok = self.peek()
        self.i += 1
        return tok

    def is_punct(self, value: str, ahead: int = 0) -> bool:
        tok = self.peek(ahead)
        return tok.kind == "punct" and tok.value == value

    def expect_punct(self, value: str, what: str) -> _Token:
        tok = self.peek()
        if tok.kind != "punct" or tok.value != value:
            raise self.error(f"expected {what}, found {_describe(tok)}", tok.pos)
        return self.next()

    def error(self, message: str, pos: int) -> FormatError:
        return FormatError(message, self.text, pos)

    def enter(self, level: int, what: str, pos: int) -> int:
        """The level of a struct, array, pointer or name at ``level``; FormatError
        if that is deeper than MAX_NESTING."""
        if level > MAX_NESTING:
            raise self.error(
                f"{what} is nested {level} levels deep, deeper than the limit of "
                f"{MAX_NESTING} levels (MAX_NESTING)", pos)
        return level

    # -- grammar

    def parse(self) -> Node:
        node = self.type(None, 1)
        tok = self.peek()
        if tok.kind != "end":
            raise self.error(f"unexpected {_describe(tok)} after the end of the format", tok.pos)
        return node

    def type(self, scope: _Scope | None, level: int) -> Node:
        """Parse one type at nesting ``level`` (1 at the top). ``scope`` holds the
        earlier fields of the enclosing struct when this type is directly a struct
        field (the only place a variable array may appear), else None."""
        tok = self.peek()
        if tok.kind == "ident":
            if tok.value in PRIMITIVES:
                self.next()
                return Prim(tok.value, tok.pos)
            if tok.value == "enum":
                raise self.error("'enum' must come right after '{'", tok.pos)
            self.enter(level, f"name {tok.value!r}", tok.pos)
            self.next()
            return Ref(tok.value, tok.pos)
        if tok.kind == "punct":
            if tok.value == "{":
                return self.struct(level)
            if tok.value == "[":
                return self.fixed_array(level)
            if tok.value == "*":
                self.enter(level, "a pointer", tok.pos)
                self.next()
                if self.is_punct("*"):
                    raise self.error(
                        "a pointer to a pointer is not allowed (None would be ambiguous)",
                        self.peek().pos,
                    )
                return Pointer(self.type(None, level + 1), tok.pos)
            if tok.value == "<":
                if scope is None:
                    raise self.error(
                        "a variable array must be directly a field of a struct", tok.pos
                    )
                return self.var_array(scope, level)
        raise self.error(f"expected a type, found {_describe(tok)}", tok.pos)

    def struct(self, level: int) -> Struct | Enum:
        open_tok = self.peek()  # "{"
        first = self.peek(1)
        if first.kind == "ident" and first.value == "enum" and not self.is_punct(":", 2):
            self.next()
            return self.enum(open_tok.pos)
        self.enter(level, "a struct", open_tok.pos)
        self.next()
        if self.is_punct("}"):
            raise self.error("a struct needs at least one field", self.peek().pos)
        scope = _Scope()
        fields = scope.fields
        named: bool | None = None
        while True:
            start = self.peek()
            if len(fields) == MAX_FIELDS:
                raise self.error(
                    f"a struct with more than {MAX_FIELDS} fields: field {MAX_FIELDS + 1} exceeds "
                    f"the limit of {MAX_FIELDS} fields per struct (MAX_FIELDS)", start.pos)
            is_named = start.kind == "ident" and self.is_punct(":", 1)
            if named is None:
                named = is_named
            elif is_named != named:
                raise self.error(
                    "a struct cannot mix named and positional fields", start.pos
                )
            name: str | None = None
            if is_named:
                name = start.value
                if name in scope.index:
                    raise self.error(f"duplicate field name {name!r}", start.pos)
                self.next()
                self.next()  # ":"
            ftype = self.type(scope, level + 1)
            if name is not None:
                scope.index[name] = len(fields)
            fields.append(Field(name, ftype, start.pos))
            if self.is_punct(","):
                self.next()
                continue
            self.expect_punct("}", "',' or '}'")
            return Struct(tuple(fields), bool(named), open_tok.pos)

    def enum(self, pos: int) -> Enum:
        self.next()  # "enum"
        labels: list[str] = []
        seen: set[str] = set()
        while True:
            tok = self.peek()
            if tok.kind != "ident":
                raise self.error(f"expected an enum label, found {_describe(tok)}", tok.pos)
            if len(labels) == MAX_LABELS:
                raise self.error(
                    f"an enum with more than {MAX_LABELS} labels: label {MAX_LABELS + 1} exceeds "
                    f"the limit of {MAX_LABELS} labels per enum (MAX_LABELS)", tok.pos)
            if tok.value in seen:
                raise self.error(f"duplicate enum label {tok.value!r}", tok.pos)
            labels.append(tok.value)
            seen.add(tok.value)
            self.next()
            if self.is_punct(","):
                self.next()
                continue
            self.expect_punct("}", "',' or '}'")
            return Enum(tuple(labels), pos)

    def too_many_dimensions(self, tok: _Token) -> FormatError:
        return self.error(
            f"an array with more than {MAX_DIMENSIONS} dimensions: dimension {MAX_DIMENSIONS + 1} "
            f"exceeds the limit of {MAX_DIMENSIONS} dimensions per array (MAX_DIMENSIONS)", tok.pos)

    def fixed_array(self, level: int) -> FixedArray:
        open_tok = self.peek()  # "["
        self.enter(level, "an array", open_tok.pos)
        self.next()
        elem = self.type(None, level + 1)
        self.expect_punct(":", "':' and the array dimensions")
        dims: list[int] = []
        total = 1
        while True:
            tok = self.peek()
            if tok.kind != "int":
                raise self.error(f"expected an array dimension, found {_describe(tok)}", tok.pos)
            if len(dims) == MAX_DIMENSIONS:
                raise self.too_many_dimensions(tok)
            value = _small_int(tok.value)
            if value < 1:
                raise self.error("an array dimension must be at least 1", tok.pos)
            total *= value
            if total > MAX_ARRAY_ELEMENTS:
                shown = total if value < 10**18 else "more than 10**18"
                raise self.error(
                    f"a fixed array of {shown} elements exceeds the limit of {MAX_ARRAY_ELEMENTS} "
                    "elements per fixed array (MAX_ARRAY_ELEMENTS)", tok.pos)
            dims.append(value)
            self.next()
            if self.is_punct(","):
                self.next()
                continue
            self.expect_punct("]", "',' or ']'")
            return FixedArray(elem, tuple(dims), open_tok.pos)

    def var_array(self, scope: _Scope, level: int) -> VarArray:
        open_tok = self.peek()  # "<"
        self.enter(level, "an array", open_tok.pos)
        self.next()
        elem = self.type(None, level + 1)
        self.expect_punct(":", "':' and the length field(s)")
        dims: list[Dim] = []
        while True:
            tok = self.peek()
            if len(dims) == MAX_DIMENSIONS and tok.kind in ("int", "ident"):
                raise self.too_many_dimensions(tok)
            dims.append(self.dim(tok, scope))
            self.next()
            if self.is_punct(","):
                self.next()
                continue
            self.expect_punct(">", "',' or '>'")
            return VarArray(elem, tuple(dims), open_tok.pos)

    def dim(self, tok: _Token, scope: _Scope) -> Dim:
        """Resolve one dimension of a variable array to an earlier field."""
        fields = scope.fields
        ref: int | str
        if tok.kind == "int":
            ref = _small_int(tok.value)
            if not 1 <= ref <= len(fields):
                raise self.error(
                    f"length field {ref} must be one of the fields before the array "
                    f"(1..{len(fields)})" if fields else
                    f"length field {ref} must come before the array, and no field does",
                    tok.pos,
                )
            index = ref - 1
        elif tok.kind == "ident":
            ref = tok.value
            if fields and fields[0].name is None:
                raise self.error(
                    f"length field {ref!r} given by name, but the struct's fields have no names",
                    tok.pos,
                )
            found = scope.index.get(ref)
            if found is None:
                raise self.error(f"no field named {ref!r} comes before the array", tok.pos)
            index = found
        else:
            raise self.error(
                f"expected a length field (number or name), found {_describe(tok)}", tok.pos
            )
        target = fields[index].type
        if isinstance(target, Prim):
            if target.name not in INTEGER_PRIMITIVES:
                raise self.error(
                    f"length field {ref!r} is {target.name}, not an integer type", tok.pos
                )
        elif not isinstance(target, Ref):  # a named format is checked once resolved
            raise self.error(
                f"length field {ref!r} is {canonical(target)}, not an integer type", tok.pos
            )
        return Dim(ref, index, tok.pos)


def text_too_long(text: str) -> FormatError:
    """The error for a format text longer than MAX_TEXT_LENGTH. Its message shows only
    the start of the text (``.text`` is all of it), so that it stays short."""
    shown = text[:40] + "..."
    e = FormatError(
        f"a format text of {len(text)} characters is longer than the limit of "
        f"{MAX_TEXT_LENGTH} characters (MAX_TEXT_LENGTH), at position {MAX_TEXT_LENGTH} "
        f"in format {shown!r}")
    e.text = text
    e.position = MAX_TEXT_LENGTH
    return e


def parse(text: str | None) -> Node | None:
    """Parse format ``text``; None for the empty format ("no data")."""
    if text is None:
        return None
    if not isinstance(text, str):
        raise FormatError(f"a format must be a string, got {type(text).__name__}")
    if len(text) > MAX_TEXT_LENGTH:
        raise text_too_long(text)
    if not text.strip(_SPACE):
        return None
    return _Parser(text).parse()


# ----------------------------------------------------------------------------- canonical text


def canonical(node: Node | None) -> str:
    """The canonical text of a tree: one space after each comma and after a
    field name's colon, none elsewhere. ``parse(canonical(t))`` gives ``t`` back
    (up to positions)."""
    if node is None:
        return ""
    if isinstance(node, (Prim, Ref)):
        return node.name
    if isinstance(node, Struct):
        parts = [
            f"{f.name}: {canonical(f.type)}" if f.name is not None else canonical(f.type)
            for f in node.fields
        ]
        return "{" + ", ".join(parts) + "}"
    if isinstance(node, Enum):
        return "{enum " + ", ".join(node.labels) + "}"
    if isinstance(node, FixedArray):
        return f"[{canonical(node.elem)}:{','.join(map(str, node.dims))}]"
    if isinstance(node, VarArray):
        return f"<{canonical(node.elem)}:{','.join(str(d.ref) for d in node.dims)}>"
    if isinstance(node, Pointer):
        return "*" + canonical(node.target)
    raise TypeError(f"not a format node: {node!r}")
