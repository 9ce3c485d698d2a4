"""Who may connect to central and what each module may do: the access policy.

Central reads it from a TOML file (``tca central --config tca.toml`` or
``$TCA_CONFIG``). Without one, access is open, as suits local development: any
module may connect, under any name, and write any blackboard key. With an
``[access]`` table, central locks the system down at two levels:

- zenoh: user/password authentication of every session (a client without the right
  credentials cannot open one) and an access-control list built from the policy: a
  module may query central under its own names (``tca/central/by/<name>/**``, and the
  anonymous reads ``tca/central/ctl/*``), declare its own queryable ``tca/handle/<name>``, its own
  liveliness token ``tca/alive/<name>/*`` and subscribe to its control key, its taps'
  keys ``tca/tap/<name>/*`` (PROTOCOL.md §16; only operators may tap) and to
  blackboard changes, and nothing else unless its entry adds key expressions
  (``put``, ``query``, ``declare``). So no module can take another's messages or
  pose as present under another's name.
- tca: registering under a name needs proof of that user's password (an HMAC over the
  module name, instance and a single-use nonce from central's ``challenge``, see
  PROTOCOL.md §14); central answers with a session token that every later blackboard,
  task and control request carries, and that only the module's own key
  ``tca/central/by/<name>/...`` accepts (the ACL keeps other logins off it). A
  blackboard write (set, delete, constrain, retract) is allowed only on keys that
  match one of the module's ``bb_write`` patterns; a denied one is refused with
  kind ``denied`` and written to the message log.

The file::

    [access]
    bb_write = []                   # patterns for modules that set none (default: none)

    [access.modules.battery]        # one table per zenoh user
    password = "..."
    bb_write = ["hero.battery.*"]   # blackboard keys it may write
    names = ["battery"]             # module names it may run as (default: its own;
                                    # a trailing * matches any suffix: "tca-cli-*")
    put = []                        # extra zenoh key expressions it may put on,
    query = []                      # query,
    declare = []                    # or declare subscribers/queryables/tokens on

``tca.example.toml`` at the repository root is a locked-down example.
"""
from __future__ import annotations

import hmac
import json
import os
import secrets
import stat
import threading
import time
import tomllib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tca.blackboard.board import compile_pattern
from tca.blackboard.errors import ParseError
from tca.errors import Denied, TcaError
from tca.protocol import register_proof

from .registry import NAME_RE

__all__ = ["AccessPolicy", "ModuleAccess", "ConfigError", "Nonces", "NONCE_TTL", "register_proof", "OPEN"]

_ENTRY_KEYS = {"password", "bb_write", "names", "put", "query", "declare", "role", "reserve", "messages",
               "resources"}
ROLES = ("", "operator")


def _name_pattern(n: str) -> bool:
    """A name of the policy's names/reserve/messages/resources: a module or message name,
    optionally ending in ``*`` (a prefix)."""
    return NAME_RE.match(n.removesuffix("*")) is not None

# zenoh ACL message kinds (zenoh 1.x)
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


class ConfigError(TcaError):
    """central's config file (tca.toml) is missing, unreadable or wrong."""


def read_config(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed TOML document of central's config file; :class:`ConfigError` naming
    the file when it is missing or unreadable. Each part of the config ([access], [tls],
    [tasks.retention], [log.retention]) reads its own tables from it."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"config file {p}: {e}") from None


NONCE_TTL = 30          # seconds a registration nonce stays good (PROTOCOL.md §14)
NONCES_PER_NAME = 16    # outstanding nonces per module name; an older one is forgotten
NONCE_NAMES = 4096      # module names with outstanding nonces; the stalest name is forgotten


class Nonces:
    """Single-use registration nonces, each kept for one module name only, for at most
    ``ttl`` seconds. Bounded: at most ``per_name`` per name and ``names`` names, so a
    flood of challenges costs central a fixed amount of memory. Thread-safe."""

    def __init__(self, ttl: float = NONCE_TTL, per_name: int = NONCES_PER_NAME, names: int = NONCE_NAMES) -> None:
        self.ttl, self.per_name, self.names = ttl, per_name, names
        self._by_name: "OrderedDict[str, OrderedDict[str, float]]" = OrderedDict()
        self._lock = threading.Lock()

    def issue(self, name: str) -> str:
        nonce = secrets.token_hex(16)
        with self._lock:
            mine = self._by_name.pop(name, None) or OrderedDict()
            self._by_name[name] = mine  # most recently used name last
            mine[nonce] = time.monotonic() + self.ttl
            while len(mine) > self.per_name:
                mine.popitem(last=False)
            while len(self._by_name) > self.names:
                self._by_name.popitem(last=False)
        return nonce

    def take(self, name: str, nonce: str) -> bool:
        """True (and the nonce is used up) if ``nonce`` was issued for ``name`` and is fresh."""
        with self._lock:
            mine = self._by_name.get(name)
            expiry = mine.pop(nonce, None) if mine is not None else None
            if mine is not None and not mine:
                del self._by_name[name]
        return expiry is not None and expiry >= time.monotonic()


def _name_keyexpr(name: str) -> str:
    """A module name pattern as one zenoh key chunk: ``tca-cli-*`` -> ``tca-cli-$*``."""
    return name[:-1] + "$*" if name.endswith("*") else name


def _name_matches(pattern: str, name: str) -> bool:
    return name.startswith(pattern[:-1]) if pattern.endswith("*") else name == pattern


@dataclass
class ModuleAccess:
    """One zenoh user of the policy and what it may do."""

    user: str
    password: str
    bb_write: list[str]
    names: list[str]
    put: list[str] = field(default_factory=list)
    query: list[str] = field(default_factory=list)
    declare: list[str] = field(default_factory=list)
    role: str = ""                                         # "operator": acts on every tree and resource
    reserve: list[str] = field(default_factory=list)       # others' resources it may reserve
    messages: list[str] = field(default_factory=list)      # message names beyond its own namespace
    resources: list[str] = field(default_factory=list)     # resource names beyond its own namespace

    def may_run_as(self, module: str) -> bool:
        return any(_name_matches(p, module) for p in self.names)

    def may_write(self, key: str) -> bool:
        return any(compile_pattern(p)(key) for p in self.bb_write)


class AccessPolicy:
    """The access policy of one central; :data:`OPEN` (no config) allows everything."""

    def __init__(self, modules: dict[str, ModuleAccess] | None = None, *, enabled: bool = False,
                 source: str = "") -> None:
        self.enabled = enabled
        self.modules = modules or {}
        self.source = source

    # -- loading ----------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike) -> "AccessPolicy":
        """Read a tca.toml; :class:`ConfigError` naming the file and the entry at fault.
        A file without an ``[access]`` table gives the open policy."""
        return cls.from_dict(read_config(path), source=str(path))

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<dict>") -> "AccessPolicy":
        access = doc.get("access")
        if access is None:
            return cls(source=source)
        if not isinstance(access, dict):
            raise ConfigError(f"{source}: [access] must be a table")
        unknown = set(access) - {"bb_write", "modules", "enabled"}
        if unknown:
            raise ConfigError(f"{source}: [access] has unknown keys {sorted(unknown)}; "
                              "known: bb_write, modules, enabled")
        if access.get("enabled", True) is False:
            return cls(source=source)
        default_write = _str_list(access.get("bb_write", []), f"{source}: [access] bb_write")
        mods = access.get("modules", {})
        if not isinstance(mods, dict) or not mods:
            raise ConfigError(f"{source}: [access] needs at least one [access.modules.<user>] table "
                              "(a policy nobody may connect under is a mistake)")
        out: dict[str, ModuleAccess] = {}
        for user, entry in mods.items():
            where = f"{source}: [access.modules.{user}]"
            if not NAME_RE.match(user):
                raise ConfigError(f"{where}: bad user name (letters, digits, _ . -)")
            if not isinstance(entry, dict):
                raise ConfigError(f"{where} must be a table")
            unknown = set(entry) - _ENTRY_KEYS
            if unknown:
                raise ConfigError(f"{where} has unknown keys {sorted(unknown)}; known: {sorted(_ENTRY_KEYS)}")
            pw = entry.get("password")
            if not isinstance(pw, str) or not pw or ":" in pw or "\n" in pw:
                raise ConfigError(f"{where}: password must be a non-empty string without ':' or newlines")
            names = _str_list(entry.get("names", [user]), f"{where} names")
            for n in names:
                if not _name_pattern(n):
                    raise ConfigError(f"{where}: bad module name pattern {n!r} (a name, optionally ending in *)")
            writes = _str_list(entry.get("bb_write", default_write), f"{where} bb_write")
            for pat in writes:
                try:
                    compile_pattern(pat)
                except ParseError as e:
                    raise ConfigError(f"{where}: bad bb_write pattern {pat!r}: {e}") from None
            role = entry.get("role", "")
            if role not in ROLES:
                raise ConfigError(f"{where}: role must be \"operator\" or absent, got {role!r}")
            grants = {}
            for k in ("reserve", "messages", "resources"):
                grants[k] = _str_list(entry.get(k, []), f"{where} {k}")
                for n in grants[k]:
                    if not _name_pattern(n):
                        raise ConfigError(f"{where}: bad {k} name pattern {n!r} (a name, optionally ending in *)")
            out[user] = ModuleAccess(user, pw, writes, names,
                                     _str_list(entry.get("put", []), f"{where} put"),
                                     _str_list(entry.get("query", []), f"{where} query"),
                                     _str_list(entry.get("declare", []), f"{where} declare"),
                                     role, grants["reserve"], grants["messages"], grants["resources"])
        return cls(out, enabled=True, source=source)

    # -- zenoh ------------------------------------------------------------------------
    def apply(self, conf: Any, workdir: str | os.PathLike) -> Path | None:
        """Add user/password authentication and the ACL to central's zenoh router config.
        Writes the credentials file zenoh reads into ``workdir`` (mode 0600) and returns
        its path (central deletes it on close); None when access is open."""
        if not self.enabled:
            return None
        d = Path(workdir)
        d.mkdir(parents=True, exist_ok=True)
        path = d / f".tca-users-{os.getpid()}"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
        with os.fdopen(fd, "w") as f:
            for m in self.modules.values():
                f.write(f"{m.user}:{m.password}\n")
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(path)))
        conf.insert_json5("access_control", json.dumps(self.acl()))
        return path

    def acl(self) -> dict[str, Any]:
        """The zenoh ``access_control`` document: deny by default; what central sends out
        is allowed; what each user sends in is limited to its own keys."""
        rules: list[dict[str, Any]] = [
            {"id": "egress", "permission": "allow", "flows": ["egress"], "messages": _ALL_MESSAGES,
             "key_exprs": ["**"]},
            {"id": "central", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
             "key_exprs": ["tca/central/ctl/*"]},  # the anonymous reads; each user's own chunks below
            {"id": "watch", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_liveliness_subscriber", "liveliness_query", "declare_subscriber"],
             "key_exprs": ["tca/central/alive/*", "tca/bb/change/**"]},
        ]
        subjects: list[dict[str, Any]] = []
        policies: list[dict[str, Any]] = []
        for i, m in enumerate(self.modules.values()):
            names = [_name_keyexpr(n) for n in m.names]
            own = [
                {"id": f"u{i}-by", "permission": "allow", "flows": ["ingress"],
                 "messages": ["query"], "key_exprs": [f"tca/central/by/{n}/**" for n in names]},
                {"id": f"u{i}-handle", "permission": "allow", "flows": ["ingress"],
                 "messages": ["declare_queryable", "reply"], "key_exprs": [f"tca/handle/{n}" for n in names]},
                {"id": f"u{i}-alive", "permission": "allow", "flows": ["ingress"],
                 "messages": ["liveliness_token"], "key_exprs": [f"tca/alive/{n}/*" for n in names]},
                {"id": f"u{i}-control", "permission": "allow", "flows": ["ingress"],
                 "messages": ["declare_subscriber"],
                 "key_exprs": [f"tca/control/{n}" for n in names] + [f"tca/tap/{n}/*" for n in names]},
            ]
            for kind, msgs in (("put", ["put", "delete"]), ("query", ["query"]),
                               ("declare", ["declare_subscriber", "declare_queryable", "reply",
                                            "liveliness_token", "declare_liveliness_subscriber",
                                            "liveliness_query"])):
                keys = getattr(m, kind)
                if keys:
                    own.append({"id": f"u{i}-{kind}", "permission": "allow", "flows": ["ingress"],
                                "messages": msgs, "key_exprs": keys})
            rules += own
            subjects.append({"id": f"user-{i}", "usernames": [m.user]})
            policies.append({"rules": ["egress", "central", "watch"] + [r["id"] for r in own],
                             "subjects": [f"user-{i}"]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}

    # -- tca --------------------------------------------------------------------------
    def authenticate(self, req: dict[str, Any], nonce: str, epoch: str) -> None:
        """Check a register request's ``user`` and ``auth`` (the proof over ``nonce``, which
        central has already used up, and central's ``epoch``); :class:`Denied` if wrong."""
        if not self.enabled:
            return
        module, instance = str(req.get("module", "")), str(req.get("instance", ""))
        user = str(req.get("user") or module)
        entry = self.modules.get(user)
        if entry is None:
            raise Denied(f"module {module!r}: user {user!r} is not in central's access policy", module=module)
        if not entry.may_run_as(module):
            raise Denied(f"module {module!r}: user {user!r} may not run as {module!r} "
                         f"(its names: {', '.join(entry.names)})", module=module)
        proof = req.get("auth")
        if not isinstance(proof, str) or not hmac.compare_digest(
                proof, register_proof(entry.password, module, instance, nonce, epoch)):
            raise Denied(f"module {module!r}: wrong or missing password proof for user {user!r} "
                         "(set TCA_USER/TCA_PASSWORD, or Module(user=, password=))", module=module)

    def may_write(self, user: str | None, key: str) -> bool:
        """Whether the policy lets ``user`` write blackboard key ``key`` (always, when open)."""
        if not self.enabled:
            return True
        entry = self.modules.get(user) if user else None
        return entry is not None and entry.may_write(key)


def _str_list(value: Any, where: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"{where} must be a list of non-empty strings, got {value!r}")
    return list(value)


OPEN = AccessPolicy()
