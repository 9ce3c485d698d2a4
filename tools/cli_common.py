"""Helpers every `tca` sub-command shares: the CLI's module (:func:`client`), its name,
output (:func:`print_json`, :func:`error`) and argparse types.

Their own module so that the sub-command files (cli_bb, cli_shell, cli_tree, cli_view,
cli_bench, bench_lifecycle) and cli.py, which registers them, import these without
importing one another.
"""
from __future__ import annotations

import argparse
import getpass
import json
import os
import re
import socket
import sys
import time
from typing import TYPE_CHECKING, Any

from tca import settings

from .exit_codes import UsageError, strip_source

if TYPE_CHECKING:  # pragma: no cover
    from tca.sdk import Module

__all__ = ["CLI_PREFIX", "default_db", "print_json", "error", "cli_module_name", "is_helper_module",
           "positive_float", "positive_int", "parse_time", "connect_wait", "endpoint_problem", "central_endpoint",
           "client"]

#: the prefix of every CLI process's module name (access configs grant "tca-cli-*")
CLI_PREFIX = "tca-cli-"


def default_db() -> str:
    return settings.db() or "tca.db"


def print_json(doc: Any) -> None:
    print(json.dumps(doc, indent=2, default=str))


def error(cmd: str, text: object) -> None:
    """One line on stderr: ``tca <cmd>: <text>``, without zenoh's Rust source paths."""
    print(f"tca {cmd}: {strip_source(str(text))}", file=sys.stderr)


def _chunk(text: str, fallback: str) -> str:
    """``text`` as letters, digits, _ and - only (a module name allows . between them)."""
    out = re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-")
    return out[:40] or fallback


def cli_module_name(pid: int | None = None) -> str:
    """The module a CLI process connects as: ``tca-cli-<user>.<host>.<pid>``: readable (who
    wrote a fact, from where), unique per process (two commands at once do not collide),
    and under the ``tca-cli-*`` name that access configs grant the operator. Central's
    module names allow letters, digits, ``_ . -`` only (router/registry.py NAME_RE), so
    ``cli:<user>@<host>`` is spelt with dots."""
    try:
        user = getpass.getuser()
    except Exception:  # no passwd entry, no $USER
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    host = socket.gethostname().split(".")[0]
    return f"{CLI_PREFIX}{_chunk(user, 'user')}.{_chunk(host, 'host')}.{os.getpid() if pid is None else pid}"


_HELPERS = re.compile(r"^(tca-cli-|tca-view-|tca\.)")  # tca.failure.fetch, tca.decide.arm, ...


def is_helper_module(name: str) -> bool:
    """A module of tca's own tooling (the CLI, the viewer, failure/decision helpers), hidden
    from `tca modules` unless --all."""
    return bool(_HELPERS.match(name))


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (a timeout, an interval, a weight)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def parse_time(text: str) -> float:
    """argparse type for --as-of: seconds since the epoch, negative seconds meaning that long
    ago (-60: a minute ago), or ISO 8601 (2026-12-22T05:00:00, local time unless it has an
    offset or Z)."""
    try:
        v = float(text)
    except ValueError:
        pass
    else:
        if v != v or v in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"must be a finite time, got {text!r}")
        return time.time() + v if v < 0 else v
    from datetime import datetime

    try:
        return datetime.fromisoformat(text.replace("Z", "+00:00") if text.endswith("Z") else text).timestamp()
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be seconds since the epoch, negative seconds (that long ago) or ISO 8601 "
            f"(e.g. 2026-12-22T05:00:00), got {text!r}") from None


def connect_wait(default: float = 1.0) -> float:
    """How long a command waits for central to answer: $TCA_CONNECT_TIMEOUT seconds, else
    ``default`` (also for 'forever': a command should fail soon when central is not there);
    UsageError naming the variable when it is not a number of seconds (tca.settings)."""
    try:
        v = settings.connect_timeout()
    except settings.BadSetting as e:
        raise UsageError(str(e)) from None
    return default if v is None else v


def endpoint_problem(endpoint: str, what: str) -> str | None:
    """What is wrong with a zenoh endpoint (None if it looks right): ``<protocol>/<address>``."""
    proto, slash, addr = endpoint.partition("/")
    if not slash:
        return f"bad {what} {endpoint!r}: a zenoh endpoint is <protocol>/<address> (did you mean tcp/{endpoint}?)"
    if not proto or not addr or not re.match(r"^[a-z][a-z0-9+-]*$", proto):
        return f"bad {what} {endpoint!r}: a zenoh endpoint is <protocol>/<address>, e.g. tcp/127.0.0.1:7447"
    return None


def central_endpoint(args: argparse.Namespace) -> str | None:
    """--connect, else $TCA_CENTRAL (None: the SDK's default); UsageError if malformed."""
    if getattr(args, "connect", None):
        endpoint, what = args.connect, "--connect"
    elif settings.central():
        endpoint, what = settings.central() or "", "$TCA_CENTRAL"
    else:
        return None
    problem = endpoint_problem(endpoint, what)
    if problem:
        raise UsageError(problem)
    return endpoint


def client(args: argparse.Namespace) -> "Module":
    """A short-lived module for a command (:func:`cli_module_name`)."""
    from tca.sdk import Module

    return Module(cli_module_name(), connect=central_endpoint(args), timeout=args.timeout,
                  tls_ca=getattr(args, "tls_ca", None)).connect(retry_for=connect_wait())
