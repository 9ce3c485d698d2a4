"""The protocol sections of the shared vectors (modules/vectors/vectors.json): message
headers (PROTOCOL.md §3) and error payloads (§7) against modules.protocol; the Rust
crate runs the same ones (modules/rust/tests/protocol_vectors.rs)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tca.protocol import ERROR_KINDS, HANDLER_KINDS, pack_ext, pack_header, parse_error_payload, unpack_header

DOC: dict[str, Any] = json.loads((Path(__file__).resolve().parent.parent / "modules" / "vectors" /
                                  "vectors.json").read_text(encoding="utf-8"))


def test_sections() -> None:
    assert len(DOC["headers"]) >= 6 and len(DOC["invalid_headers"]) >= 10 and len(DOC["errors"]) >= 6
    for e in DOC["headers"]:
        assert set(e) == {"name", "hex", "fields"}
        assert set(e["fields"]) == {"version", "class", "flags", "id", "parent", "timeout_ms", "sender", "name", "ext"}
    for e in DOC["invalid_headers"]:
        assert set(e) == {"name", "hex"}
    for e in DOC["errors"]:
        assert set(e) == {"name", "payload_hex", "kind", "message", "context"}


@pytest.mark.parametrize("vec", DOC["headers"], ids=[v["name"] for v in DOC["headers"]])
def test_header(vec: dict[str, Any]) -> None:
    raw, f = bytes.fromhex(vec["hex"]), vec["fields"]
    h = unpack_header(raw)
    assert (h.version, h.cls, h.flags, h.id, h.parent, h.timeout_ms, h.sender, h.name) == \
        (f["version"], f["class"], f["flags"], f["id"], f["parent"], f["timeout_ms"], f["sender"], f["name"])
    assert (json.loads(h.ext) if h.ext else None) == f["ext"]
    packed = pack_header(f["class"], f["id"], f["sender"].encode(), f["name"].encode(), f["parent"],
                         f["timeout_ms"], f["flags"])
    if f["ext"] is None:
        assert packed == raw
    else:  # the extension's JSON text may differ in spacing: compare what it decodes to
        assert json.loads(unpack_header(packed + pack_ext(f["ext"])).ext) == f["ext"]


@pytest.mark.parametrize("vec", DOC["invalid_headers"], ids=[v["name"] for v in DOC["invalid_headers"]])
def test_invalid_header(vec: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        unpack_header(bytes.fromhex(vec["hex"]))


@pytest.mark.parametrize("vec", DOC["errors"], ids=[v["name"] for v in DOC["errors"]])
def test_error_payload(vec: dict[str, Any]) -> None:
    doc = parse_error_payload(bytes.fromhex(vec["payload_hex"]))
    assert doc["kind"] == vec["kind"] and doc["message"] == vec["message"]
    for k, v in vec["context"].items():
        assert doc[k] == v


def test_handler_kinds() -> None:
    assert sorted(HANDLER_KINDS) == DOC["handler_kinds"]
    assert not set(DOC["not_handler_kinds"]) & HANDLER_KINDS
    assert HANDLER_KINDS <= ERROR_KINDS
