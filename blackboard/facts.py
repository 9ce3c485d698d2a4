"""Facts: the values on the blackboard, and the rules for what a value may be.

A fact's value is one of four types:

``number``
    ``int`` or ``float`` (finite). ``bool`` is *not* a number.
``boolean``
    ``True`` / ``False``.
``string``
    ``str``.
``structured``
    a ``dict`` (string keys) or ``list`` that JSON can represent, optionally tagged
    with a ``format`` name (for instance a format of ``modules``).

``None`` is not a value: to remove a fact, delete it. Values are stored as JSON text;
a tuple is stored (and read back) as a list.
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass
from typing import Any

from tca.blackboard.errors import BlackboardError, InvalidArgument

__all__ = ["Fact", "NUMBER", "BOOLEAN", "STRING", "STRUCTURED", "value_type", "normalise", "encode", "decode"]

NUMBER = "number"
BOOLEAN = "boolean"
STRING = "string"
STRUCTURED = "structured"

_EXACT: dict[type, str] = {float: NUMBER, int: NUMBER, bool: BOOLEAN, str: STRING}
_dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode


@dataclass(frozen=True, slots=True)
class Fact:
    """One version of one fact.

    ``deleted`` is ``True`` only for the tombstones :meth:`Blackboard.history` returns
    for deletions (their ``value`` is ``None``); a live fact never has it set.
    """

    key: str
    value: Any
    version: int
    ts: float
    writer: str
    format: str | None = None
    deleted: bool = False

    @property
    def type(self) -> str | None:
        """The value's type name (``"number"``, ...); ``None`` for a tombstone."""
        return None if self.deleted else value_type(self.value)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Fact":
        """The fact back from :meth:`to_json`'s dict (as central sends it; ``type`` is
        derived, so it is not read)."""
        return cls(d["key"], d.get("value"), int(d.get("version", 0)), float(d.get("ts", 0.0)),
                   str(d.get("writer", "")), d.get("format"), bool(d.get("deleted", False)))

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of every field, plus ``type``."""
        return {
            "key": self.key,
            "value": self.value,
            "type": self.type,
            "format": self.format,
            "version": self.version,
            "ts": self.ts,
            "writer": self.writer,
            "deleted": self.deleted,
        }


def value_type(value: Any) -> str:
    """The type name of ``value``; :class:`BlackboardError` if it is not a fact value."""
    t = _EXACT.get(type(value))
    if t is not None:
        if t is NUMBER and type(value) is float and not math.isfinite(value):
            raise BlackboardError(f"a fact value must be finite, not {value!r}")
        return t
    if value is None:
        raise BlackboardError("None is not a fact value; delete the fact instead")
    if isinstance(value, bool):
        return BOOLEAN
    if isinstance(value, numbers.Real):  # int/float subclasses, numpy scalars
        if not math.isfinite(float(value)):
            raise BlackboardError(f"a fact value must be finite, not {value!r}")
        return NUMBER
    if isinstance(value, str):
        return STRING
    if isinstance(value, (dict, list, tuple)):
        return STRUCTURED
    raise BlackboardError(
        f"a fact value must be a number, boolean, string, dict or list, not {type(value).__name__}"
    )


def normalise(value: Any) -> tuple[Any, str, str]:
    """Check ``value`` and return ``(value, type, json_text)``.

    Numbers become plain ``int``/``float``; structured values are round-tripped through
    JSON so that what is stored is exactly what a later read returns.
    """
    tv = type(value)
    if tv is float:
        if value - value == 0.0:  # finite (inf - inf and nan - nan are nan)
            return value, NUMBER, float.__repr__(value)
        raise BlackboardError(f"a fact value must be finite, not {value!r}")
    if tv is int:
        try:
            return value, NUMBER, int.__repr__(value)
        except ValueError:  # over Python's int-to-text digit limit
            raise InvalidArgument(f"an integer fact value of {value.bit_length():,} bits is too large to store") from None
    t = value_type(value)
    if t is NUMBER:
        if type(value) not in (int, float):
            value = int(value) if isinstance(value, numbers.Integral) else float(value)
        return value, t, _dumps(value)
    if t is STRUCTURED:
        try:
            text = _dumps(value)
        except (TypeError, ValueError, RecursionError) as exc:
            raise InvalidArgument(f"a structured fact value must be JSON-serialisable: {exc}") from None
        return json.loads(text), t, text
    return value, t, _dumps(value)


def encode(value: Any) -> str:
    """The JSON text a value is stored as."""
    return _dumps(value)


def decode(text: str | None) -> Any:
    """The value back from its stored JSON text (``None`` for a tombstone)."""
    return None if text is None else json.loads(text)
