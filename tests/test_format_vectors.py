"""Run the shared cross-language vectors (modules/vectors/vectors.json) against
modules.formats: both the generated fast path and the reference codec."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from tca.errors import DataError, FormatError
from tca.formats import FormatRegistry

VECTOR_DIR = Path(__file__).resolve().parent.parent / "modules" / "vectors"
DOC: dict[str, Any] = json.loads((VECTOR_DIR / "vectors.json").read_text(encoding="utf-8"))


def as_json(value: Any) -> Any:
    """A decoded value as JSON holds it: tuples become lists."""
    if isinstance(value, (list, tuple)):
        return [as_json(v) for v in value]
    if isinstance(value, dict):
        return {k: as_json(v) for k, v in value.items()}
    return value


def same(a: Any, b: Any) -> bool:
    """JSON-value equality that tells 1 from 1.0 and True, and -0.0 from 0.0."""
    if type(a) is not type(b):
        return False
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, float):
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return bool(a == b)


@pytest.fixture(scope="module")
def reg() -> FormatRegistry:
    r = FormatRegistry()
    for name, text in DOC["formats"].items():
        r.define(name, text)
    return r


def test_document_shape() -> None:
    assert DOC["version"] == 1
    # the format sections, and the protocol sections (header, error payloads: tests/test_protocol_vectors.py)
    assert set(DOC) == {"version", "formats", "valid", "invalid_formats", "invalid_bytes", "invalid_values",
                        "headers", "invalid_headers", "errors", "handler_kinds", "not_handler_kinds"}
    assert len(DOC["valid"]) >= 40
    assert len(DOC["invalid_formats"]) >= 15
    assert len(DOC["invalid_bytes"]) >= 15
    assert len(DOC["invalid_values"]) >= 10
    names = [v["name"] for v in DOC["valid"]]
    assert len(names) == len(set(names))
    for section, keys in [("valid", {"name", "format", "value", "hex"}), ("invalid_formats", {"format", "position"}),
                          ("invalid_bytes", {"format", "hex"}), ("invalid_values", {"format", "value"})]:
        for entry in DOC[section]:
            assert set(entry) == keys, entry


def test_defined_in_any_order() -> None:
    """The Rust side reads "formats" into a sorted map: definition order must not matter."""
    r = FormatRegistry()
    for name in sorted(DOC["formats"], reverse=True):
        r.define(name, DOC["formats"][name])
    assert sorted(r.names()) == sorted(DOC["formats"])


@pytest.mark.parametrize("vec", DOC["valid"], ids=[v["name"] for v in DOC["valid"]])
def test_valid(reg: FormatRegistry, vec: dict[str, Any]) -> None:
    f = reg.compile(vec["format"])
    raw = bytes.fromhex(vec["hex"])
    assert f.encode(vec["value"]).hex() == vec["hex"]
    assert f._encode_reference(vec["value"]).hex() == vec["hex"]
    decoded = as_json(f.decode(raw))
    assert same(decoded, vec["value"]), decoded
    assert same(as_json(f._decode_reference(raw)), vec["value"])
    f.check(raw)
    if f.fixed_size is not None:
        assert f.fixed_size == len(raw)


def short(text: str) -> str:
    """A test id for a format text (some are 64 KiB long)."""
    return text if len(text) <= 40 else f"{text[:30]}...({len(text)} chars)"


@pytest.mark.parametrize("vec", DOC["invalid_formats"], ids=[short(v["format"]) for v in DOC["invalid_formats"]])
def test_invalid_format(reg: FormatRegistry, vec: dict[str, Any]) -> None:
    with pytest.raises(FormatError) as info:
        reg.compile(vec["format"])
    assert info.value.position == vec["position"], str(info.value)[:300]
    assert len(str(info.value)) < 2 * len(vec["format"]) + 400  # the message is not the text many times


@pytest.mark.parametrize("vec", DOC["invalid_bytes"], ids=[f"{short(v['format'])}:{v['hex'][:40]}" for v in DOC["invalid_bytes"]])
def test_invalid_bytes(reg: FormatRegistry, vec: dict[str, Any]) -> None:
    f = reg.compile(vec["format"])
    raw = bytes.fromhex(vec["hex"])
    with pytest.raises(DataError):
        f.decode(raw)
    with pytest.raises(DataError):
        f.check(raw)
    with pytest.raises(DataError):
        f._decode_reference(raw)


@pytest.mark.parametrize("vec", DOC["invalid_values"], ids=[f"{short(v['format'])}:{v['value']!r}" for v in DOC["invalid_values"]])
def test_invalid_value(reg: FormatRegistry, vec: dict[str, Any]) -> None:
    f = reg.compile(vec["format"])
    with pytest.raises(DataError):
        f.encode(vec["value"])
    with pytest.raises(DataError):
        f._encode_reference(vec["value"])


def test_vectors_file_is_current() -> None:
    """vectors.json is what modules/vectors/generate.py writes (whose byte
    strings are assembled by hand, independently of the codec)."""
    from tca.vectors import generate

    current = (VECTOR_DIR / "vectors.json").read_text(encoding="utf-8")
    assert generate.render(generate.build()) == current, "run: python -m tca.vectors.generate"
