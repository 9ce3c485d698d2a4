"""tca.settings reads every environment setting one way: a bad value is a BadSetting naming the
variable, its value and what is allowed, wherever it is read (the SDK, central, the CLI); and
tca.tools.extras names the extra that installs a missing import."""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Callable

import pytest

from tca import settings
from tca.errors import TcaError
from tca.settings import BadSetting
from tca.tools.extras import extra_for, missing_extra

REPO = Path(__file__).resolve().parent.parent


def test_unset_or_blank_means_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("TCA_MAX_PAYLOAD", "TCA_CONNECT_TIMEOUT", "TCA_LOW_LATENCY", "TCA_NATIVE", "TCA_CENTRAL"):
        monkeypatch.delenv(name, raising=False)
    assert settings.max_payload() == settings.DEFAULT_MAX_PAYLOAD == 16 * 1024 * 1024
    assert settings.connect_timeout() is None
    assert settings.low_latency() is False
    assert settings.native() is None
    assert settings.central() is None
    monkeypatch.setenv("TCA_MAX_PAYLOAD", "  ")
    assert settings.max_payload() == settings.DEFAULT_MAX_PAYLOAD


def test_good_values_parse(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TCA_MAX_PAYLOAD", " 4096 ")
    assert settings.max_payload() == 4096
    for text, want in (("0.25", 0.25), ("0", 0.0), ("forever", None), ("INF", None), ("none", None)):
        monkeypatch.setenv("TCA_CONNECT_TIMEOUT", text)
        assert settings.connect_timeout() == want, text
    for text, want in (("1", True), ("Yes", True), ("on", True), ("0", False), ("off", False), ("false", False)):
        monkeypatch.setenv("TCA_LOW_LATENCY", text)
        assert settings.low_latency() is want, text
    for text, native in (("auto", None), ("1", True), ("0", False), ("no", False)):
        monkeypatch.setenv("TCA_NATIVE", text)
        assert settings.native() is native, text
    monkeypatch.setenv("TCA_RESTORE_GRACE", "2.5")
    assert settings.seconds("TCA_RESTORE_GRACE", 10.0) == 2.5
    monkeypatch.setenv("TCA_CENTRAL_WORKERS", "64")
    assert settings.positive_int("TCA_CENTRAL_WORKERS", 2, maximum=64) == 64


@pytest.mark.parametrize("name, value, read, allowed", [
    ("TCA_MAX_PAYLOAD", "16MiB", settings.max_payload, "an integer >= 1"),
    ("TCA_MAX_PAYLOAD", "0", settings.max_payload, "an integer >= 1"),
    ("TCA_CONNECT_TIMEOUT", "soon", settings.connect_timeout, "a number of seconds >= 0 (or 'forever')"),
    ("TCA_CONNECT_TIMEOUT", "-1", settings.connect_timeout, "a number of seconds >= 0 (or 'forever')"),
    ("TCA_CONNECT_TIMEOUT", "nan", settings.connect_timeout, "a number of seconds >= 0 (or 'forever')"),
    ("TCA_LOW_LATENCY", "maybe", settings.low_latency, "a flag (1, true, yes, on or 0, false, no, off)"),
    ("TCA_NATIVE", "rust", settings.native, "a flag (1, true, yes, on or 0, false, no, off) or 'auto'"),
    ("TCA_RESTORE_GRACE", "inf", lambda: settings.seconds("TCA_RESTORE_GRACE", 10.0), "a number of seconds >= 0"),
    ("TCA_CENTRAL_WORKERS", "65", lambda: settings.positive_int("TCA_CENTRAL_WORKERS", 2, maximum=64),
     "an integer 1..64"),
])
def test_a_bad_value_is_one_typed_error_naming_it(monkeypatch: pytest.MonkeyPatch, name: str, value: str,
                                                  read: Callable[[], object], allowed: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(BadSetting) as ei:
        read()
    e = ei.value
    assert (e.name, e.value, e.allowed) == (name, value, allowed)
    assert str(e) == f"{name}={value!r} is not {allowed}; fix or unset it"
    assert isinstance(e, TcaError) and isinstance(e, ValueError)  # `except ValueError` callers keep working


def test_central_and_the_sdk_read_max_payload_alike(monkeypatch: pytest.MonkeyPatch) -> None:
    """The SDK fell back silently on a bad $TCA_MAX_PAYLOAD while central refused to start."""
    from tca.router.limits import env_limit
    from tca.sdk import Module

    monkeypatch.setenv("TCA_MAX_PAYLOAD", "lots")
    with pytest.raises(BadSetting, match="TCA_MAX_PAYLOAD='lots'"):
        Module("m")
    with pytest.raises(BadSetting, match="TCA_MAX_PAYLOAD='lots'"):
        env_limit(None, "TCA_MAX_PAYLOAD", settings.DEFAULT_MAX_PAYLOAD)
    monkeypatch.setenv("TCA_MAX_PAYLOAD", "4096")
    assert Module("m").max_payload == env_limit(None, "TCA_MAX_PAYLOAD", 1) == 4096


def test_the_wire_defaults_are_defined_once() -> None:
    from tca import protocol, sdk
    from tca.router import central, limits

    assert protocol.DEFAULT_TIMEOUT is sdk.DEFAULT_TIMEOUT is central.DEFAULT_TIMEOUT is settings.DEFAULT_TIMEOUT
    assert protocol.DEFAULT_MAX_PAYLOAD is limits.DEFAULT_MAX_PAYLOAD is settings.DEFAULT_MAX_PAYLOAD


def test_a_missing_import_names_its_extra() -> None:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(extras) == {"central", "rover", "hero", "test"}
    assert extra_for("numpy") == extra_for("highspy") == extra_for("cvxpy") == "central"
    assert extra_for("open3d") == "rover" and extra_for("pybullet") == "rover"
    assert extra_for("pytest") == "test"
    assert extra_for("zenoh") is None and extra_for("not_a_package") is None
    e = ModuleNotFoundError("No module named 'numpy'", name="numpy")
    assert missing_extra(e) == "this needs numpy, which tca installs with an extra: pip install 'tca[central]'"
    assert missing_extra(ModuleNotFoundError("x", name="not_a_package")) is None
