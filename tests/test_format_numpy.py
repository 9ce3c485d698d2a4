"""Arrays of numbers and booleans to and from NumPy arrays (issue #16 item 1).

Encoding takes NumPy arrays wherever a fixed or variable array of numbers or booleans
is; ``Format.decode(data, arrays="numpy")`` gives them back as read-only views into the
data. The byte stream is the one lists give (modules/vectors/README.md).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from tca import _format_codec as fc
from tca.errors import DataError
from tca.formats import FormatRegistry, compile_format

DTYPES = {
    "byte": np.int8, "ubyte": np.uint8, "short": np.int16, "ushort": np.uint16,
    "int": np.int32, "uint": np.uint32, "long": np.int64, "ulong": np.uint64,
    "float": np.float32, "double": np.float64, "boolean": np.bool_,
}


def sample(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """Values of ``name`` of ``shape`` that reach both ends of its range."""
    n = int(np.prod(shape))
    dtype = np.dtype(DTYPES[name])
    if dtype.kind == "b":
        flat = np.arange(n) % 3 == 0
    elif dtype.kind == "f":
        flat = np.linspace(-1e30 if name == "float" else -1e300, 1e30 if name == "float" else 1e300, n)
    else:
        info = np.iinfo(dtype)
        flat = np.resize(np.array([info.min, info.max, 0, 1], dtype=dtype), n)
    return flat.astype(dtype).reshape(shape)


def base(a: np.ndarray) -> Any:
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a


@pytest.mark.parametrize("name", list(DTYPES))
def test_round_trips_of_every_dtype(name: str) -> None:
    f = compile_format(f"{{n: uint, m: uint, a: <{name}:n,m>, b: [{name}:300], c: [{name}:2,3], d: <{name}:n>}}")
    value = {"n": 4, "m": 5, "a": sample(name, (4, 5)), "b": sample(name, (300,)), "c": sample(name, (2, 3)),
             "d": sample(name, (4,))}
    data = f.encode(value)
    as_lists = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in value.items()}
    assert data == f.encode(as_lists), "the same bytes as lists"
    back = f.decode(data, arrays="numpy")
    for key in "abcd":
        got = back[key]
        assert isinstance(got, np.ndarray) and got.dtype == value[key].dtype and got.shape == value[key].shape
        assert np.array_equal(got, value[key])
        assert not got.flags.writeable
        assert base(got) is data, "a view into the data, no copy"
        assert np.shares_memory(got, np.frombuffer(data, np.uint8))
    plain = f.decode(data)
    assert plain == as_lists and isinstance(plain["a"], list), "lists by default"


@pytest.mark.parametrize("name", ["float", "double", "int", "ubyte"])
def test_top_level_and_nested_arrays(name: str) -> None:
    reg = FormatRegistry()
    reg.define("Win", f"{{nj: int, ni: int, h: <{name}:nj,ni>}}")
    f = reg.compile(f"{{id: string, wins: [Win:2], p: *[{name}:3], q: [[{name}:2]:2], tag: [char:2]}}")
    w = [{"nj": 2, "ni": 3, "h": sample(name, (2, 3))}, {"nj": 0, "ni": 7, "h": sample(name, (0, 7))}]
    value = {"id": "x", "wins": w, "p": sample(name, (3,)), "q": [sample(name, (2,)), sample(name, (2,))],
             "tag": ["a", "b"]}
    data = f.encode(value)
    back = f.decode(data, arrays="numpy")
    assert back["id"] == "x" and back["tag"] == ["a", "b"], "other arrays stay lists"
    assert [x.shape for x in (back["wins"][0]["h"], back["wins"][1]["h"])] == [(2, 3), (0, 7)]
    assert np.array_equal(back["p"], value["p"])
    assert isinstance(back["q"], list) and np.array_equal(back["q"][1], value["q"][1])
    top = compile_format(f"[{name}:3,4]")
    a = sample(name, (3, 4))
    assert np.array_equal(top.decode(top.encode(a), arrays="numpy"), a)
    # the reference codec (formats too large for generated code, precise errors) agrees
    ref = f._decode_reference_numpy(data)
    assert np.array_equal(ref["wins"][0]["h"], back["wins"][0]["h"]) and base(ref["p"]) is data
    assert ref["tag"] == ["a", "b"] and isinstance(ref["q"][0], np.ndarray)
    assert f._encode_reference(value) == data


def test_conversions() -> None:
    f = compile_format("{n: int, f: <float:n>, u: <ubyte:n>, d: <double:n>}")
    ints = np.array([0, 1, 255])
    data = f.encode({"n": 3, "f": np.array([1.5, 2.5, -1.0]), "u": ints, "d": np.arange(3, dtype=np.int16)})
    back = f.decode(data, arrays="numpy")
    assert back["f"].dtype == np.float32 and back["f"].tolist() == [1.5, 2.5, -1.0]
    assert back["u"].dtype == np.uint8 and back["u"].tolist() == [0, 1, 255]
    assert back["d"].tolist() == [0.0, 1.0, 2.0]
    # big-endian, non-contiguous and object arrays
    g = compile_format("[int:2,2]")
    want = g.encode([[1, 2], [3, 4]])
    assert g.encode(np.array([[1, 2], [3, 4]], dtype=">i4")) == want
    assert g.encode(np.array([[1, 3], [2, 4]], dtype=np.int32).T) == want
    assert g.encode(np.array([[1, 2], [3, 4]], dtype=object)) == want
    assert compile_format("[char:2]").encode(np.array(["a", "b"])) == b"ab"


def data_error(fn: Any) -> str:
    with pytest.raises(DataError) as info:
        fn()
    return str(info.value)


def test_wrong_shapes_and_dtypes_name_the_path() -> None:
    f = compile_format("{nj: int, ni: int, h: <float:nj,ni>, m: [ubyte:4], ok: <boolean:ni>}")
    good = {"nj": 2, "ni": 3, "h": np.zeros((2, 3), np.float32), "m": np.zeros(4, np.uint8),
            "ok": np.zeros(3, bool)}
    f.encode(good)

    def bad(**change: Any) -> str:
        return data_error(lambda: f.encode({**good, **change}))

    e = bad(h=np.zeros((3, 2), np.float32))
    assert "field 'h'" in e and "shape (2, 3)" in e and "(3, 2)" in e and "'nj' = 2" in e, e
    e = bad(h=np.zeros(6, np.float32))
    assert "field 'h'" in e and "shape" in e, e
    e = bad(m=np.zeros((2, 2), np.uint8))
    assert "field 'm'" in e and "shape (4,)" in e, e
    e = bad(m=np.zeros(4))
    assert "field 'm'" in e and "float64" in e and "ubyte" in e, e
    e = bad(h=np.zeros((2, 3), bool))
    assert "field 'h'" in e and "bool" in e, e
    e = bad(ok=np.zeros(3, np.uint8))
    assert "field 'ok'" in e and "booleans" in e, e
    e = bad(h=np.zeros((2, 3), np.complex64))
    assert "field 'h'" in e and "complex64" in e, e


@pytest.mark.parametrize("name", [n for n in DTYPES if n not in ("float", "double", "boolean")])
def test_integer_overflow_is_refused(name: str) -> None:
    lo, hi = fc.INT_SPECS[name][1:]
    f = compile_format(f"{{n: int, a: <{name}:n>}}")
    for wrong, dtype in ((hi + 1, np.uint64 if hi + 1 >= 2**63 else np.int64), (lo - 1, np.int64)):
        if wrong < np.iinfo(dtype).min or wrong > np.iinfo(dtype).max:
            continue  # no NumPy integer holds it (below long's range, above ulong's)
        a = np.array([0, 0, wrong, 0], dtype=dtype)
        e = data_error(lambda: f.encode({"n": 4, "a": a}))
        assert "field 'a'" in e and "element [2]" in e and str(wrong) in e and "out of range" in e, e
    edge = np.array([lo, hi], dtype=np.int64 if hi < 2**63 else np.uint64)  # the ends: fine
    assert f.decode(f.encode({"n": 2, "a": edge}), arrays="numpy")["a"].tolist() == [lo, hi]


def test_float_overflow_is_refused() -> None:
    f = compile_format("{n: int, a: <float:n,n>}")
    e = data_error(lambda: f.encode({"n": 2, "a": np.array([[1.0, 2.0], [1e300, 3.0]])}))
    assert "field 'a'" in e and "element [1][0]" in e and "out of range for float" in e, e
    inf = np.array([[np.inf, np.nan], [0.0, -np.inf]])
    back = f.decode(f.encode({"n": 2, "a": inf}), arrays="numpy")
    assert np.array_equal(back["a"], inf.astype(np.float32), equal_nan=True), "inf and NaN stay"


def test_bad_data_is_refused_the_same() -> None:
    f = compile_format("{n: uint, a: <boolean:n>, b: [boolean:20]}")
    data = bytearray(f.encode({"n": 3, "a": [True, False, True], "b": [False] * 20}))
    for cut in (len(data) - 1, 6):
        with pytest.raises(DataError) as lists:
            f.decode(bytes(data[:cut]))
        with pytest.raises(DataError) as arrays:
            f.decode(bytes(data[:cut]), arrays="numpy")
        assert str(lists.value) == str(arrays.value)
    data[5] = 2
    e = data_error(lambda: f.decode(bytes(data), arrays="numpy"))
    assert e == data_error(lambda: f.decode(bytes(data))) and "field 'a'" in e and "element [1]" in e, e
    with pytest.raises(ValueError):
        f.decode(bytes(data), arrays="tuple")  # type: ignore[arg-type]


def test_non_bytes_data_is_copied_to_bytes() -> None:
    f = compile_format("[double:4]")
    raw = bytearray(f.encode([1.0, 2.0, 3.0, 4.0]))
    a = f.decode(memoryview(raw), arrays="numpy")
    raw[0:8] = b"\x00" * 8
    assert a[0] == 1.0 and not a.flags.writeable


def test_empty_lists_are_budgeted_the_same() -> None:
    f = compile_format("{uint, uint, <float:1,2>}")
    many = (70000).to_bytes(4, "little") + bytes(4)
    assert "EMPTY_LISTS_FREE" in data_error(lambda: f.decode(many, arrays="numpy"))
    few = (5).to_bytes(4, "little") + bytes(4)
    assert f.decode(few, arrays="numpy")[2].shape == (5, 0)


def test_module_handlers_and_replies_take_numpy(central: Any, module_factory: Any) -> None:
    """@m.handler(..., arrays="numpy") and m.query(..., arrays="numpy") through central."""
    win = "{nj: int, ni: int, h: <float:nj,ni>}"
    srv = module_factory("npsrv")
    seen: list[Any] = []

    @srv.handler("npsrv.double", format=win, reply_format=win, arrays="numpy")
    def double(w: dict[str, Any]) -> dict[str, Any]:
        seen.append(w["h"])
        return {**w, "h": w["h"] * 2}  # a float32 array back

    @srv.handler("npsrv.plain", format=win, reply_format="int")
    def plain(w: dict[str, Any]) -> int:
        seen.append(w["h"])
        return len(w["h"])

    srv.connect()
    cli = module_factory("npcli").connect()
    h = np.arange(6, dtype=np.float32).reshape(2, 3)
    out = cli.query("npsrv.double", {"nj": 2, "ni": 3, "h": h}, timeout=10, arrays="numpy")
    assert isinstance(seen[0], np.ndarray) and seen[0].shape == (2, 3) and not seen[0].flags.writeable
    assert isinstance(out["h"], np.ndarray) and np.array_equal(out["h"], h * 2)
    out = cli.query("npsrv.double", {"nj": 2, "ni": 3, "h": h}, timeout=10)
    assert out["h"] == (h * 2).tolist(), "lists by default"
    assert cli.query("npsrv.plain", {"nj": 2, "ni": 3, "h": h}, timeout=10) == 2
    assert seen[-1] == h.tolist()
    with pytest.raises(ValueError):
        srv.handler("npsrv.bad", format=win, arrays="arrays")  # type: ignore[arg-type]


def test_small_arrays_and_rows_from_numpy() -> None:
    """Short fixed arrays (packed with the rest of the value) and rows take NumPy arrays too."""
    f = compile_format("{pose: [double:6], nlegs: int, soles: <[double:3]:nlegs>, com: [float:2], "
                       "ids: [ubyte:3], grid: [int:2,2]}")
    lists = {"pose": [0.0, 1.0, 2.0, 3.0, 4.0, 5.0], "nlegs": 2, "soles": [[1.0, 1.0, 1.0], [0.0, 0.0, 0.5]],
             "com": [1.5, 2.0], "ids": [1, 2, 3], "grid": [[1, 2], [3, 4]]}
    arrays = {"pose": np.arange(6.0), "nlegs": 2, "soles": [np.ones(3), np.array([0.0, 0.0, 0.5])],
              "com": np.array([1.5, 2.0]), "ids": np.array([1, 2, 3]), "grid": np.array([[1, 2], [3, 4]])}
    want = f.encode(lists)
    assert f._fast_encode(arrays) == want, "the generated encoder takes them"
    assert f._encode_reference(arrays) == want
    assert f.encode({**arrays, "soles": np.array(lists["soles"])}) == want
    e = data_error(lambda: f.encode({**arrays, "ids": np.array([1, 2, 256])}))
    assert "field 'ids'" in e and "element [2]" in e and "256" in e, e
    e = data_error(lambda: f.encode({**arrays, "pose": np.zeros(5)}))
    assert "field 'pose'" in e and "(6,)" in e, e
    e = data_error(lambda: f.encode({**arrays, "soles": [np.ones(3), np.ones(2)]}))
    assert "field 'soles'" in e and "element [1]" in e and "(3,)" in e, e
    back = f.decode(want, arrays="numpy")
    assert back["pose"].dtype == np.float64 and back["grid"].shape == (2, 2)
    assert isinstance(back["soles"], list) and back["soles"][1].tolist() == [0.0, 0.0, 0.5]


def test_recursive_formats() -> None:
    reg = FormatRegistry()
    reg.define("L", "{v: [float:3], n: int, w: <double:n>, next: *L}")
    f = reg.compile("L")
    v = {"v": np.ones(3, np.float32), "n": 2, "w": np.arange(2.0),
         "next": {"v": [1.0, 2.0, 3.0], "n": 0, "w": [], "next": None}}
    data = f.encode(v)
    out = f.decode(data, arrays="numpy")
    assert out["next"]["v"].tolist() == [1.0, 2.0, 3.0] and out["next"]["w"].shape == (0,)
    assert base(out["next"]["v"]) is data and out["next"]["next"] is None
    assert f.decode(data)["w"] == [0.0, 1.0]
