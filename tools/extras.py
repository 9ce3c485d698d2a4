"""Which extra of ``pip install tca[...]`` brings a missing import: one line for the user.

``pip install tca`` is zenoh and the SDK only. Central's solvers, the benches, the testbeds and
the tests come with extras (pyproject.toml: ``central``, ``rover``, ``hero``, ``test``). A command
that needs one of them fails with :class:`ModuleNotFoundError`; :func:`missing_extra` turns that
into the sentence to print instead of a traceback:

    except ModuleNotFoundError as e:
        hint = missing_extra(e)   # "this needs numpy: pip install 'tca[central]'" (None: not ours)

The extras are read from the installed distribution's metadata (its ``Requires-Dist`` lines), so
they follow pyproject.toml; standard library only.
"""
from __future__ import annotations

import importlib.metadata
import re
import tomllib
from functools import cache
from pathlib import Path

__all__ = ["EXTRAS", "extra_for", "missing_extra"]

EXTRAS = ("central", "rover", "hero", "test")  # the smallest first: the one to suggest
# import names whose distribution is named otherwise
_DIST_OF = {"open3d": "open3d-cpu", "PIL": "pillow", "mpl_toolkits": "matplotlib", "zenoh": "eclipse-zenoh"}
_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)[^;]*;\s*.*extra\s*==\s*['\"]([A-Za-z0-9_-]+)['\"]")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@cache
def _extras_of_dists() -> dict[str, list[str]]:
    """distribution (normalized) -> the extras that require it, directly or through another extra."""
    try:
        reqs = importlib.metadata.requires("tca") or []
    except importlib.metadata.PackageNotFoundError:
        reqs = []
    if not any("extra" in r for r in reqs):  # a source tree whose install predates the extras
        reqs = _from_pyproject()
    direct: dict[str, set[str]] = {}
    includes: dict[str, set[str]] = {}  # extra -> the extras it pulls in (tca[central] inside [rover])
    for line in reqs:
        m = _REQ.match(line)
        if not m:
            continue
        dist, extra = _norm(m.group(1)), m.group(2)
        if dist == "tca":
            brackets = re.search(r"\[([^\]]*)\]", line)
            named = brackets.group(1) if brackets else ""
            includes.setdefault(extra, set()).update(x.strip() for x in named.split(","))
        else:
            direct.setdefault(dist, set()).add(extra)
    out: dict[str, list[str]] = {}
    for dist, extras in direct.items():
        every = set(extras)
        for outer, inner in includes.items():
            if inner & extras:
                every.add(outer)
        out[dist] = sorted(every, key=lambda x: EXTRAS.index(x) if x in EXTRAS else len(EXTRAS))
    return out


def _from_pyproject() -> list[str]:
    """The extras' requirements of the source tree's pyproject.toml, as ``Requires-Dist`` lines."""
    path = Path(__file__).resolve().parent.parent / "pyproject.toml"
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, ValueError):
        return []
    extras: dict[str, list[str]] = doc.get("project", {}).get("optional-dependencies", {})
    return [f'{req}; extra == "{extra}"' for extra, reqs in extras.items() for req in reqs]


def extra_for(module: str) -> str | None:
    """The extra that installs import name ``module`` (its top level), None if no extra does."""
    top = module.split(".")[0]
    extras = _extras_of_dists().get(_norm(_DIST_OF.get(top, top)))
    return extras[0] if extras else None


def missing_extra(e: ModuleNotFoundError) -> str | None:
    """One line naming the missing module and the extra to install, None when no extra of tca
    brings it (a bug, not a missing extra)."""
    if not e.name:
        return None
    extra = extra_for(e.name)
    if extra is None:
        return None
    return f"this needs {e.name.split('.')[0]}, which tca installs with an extra: pip install 'tca[{extra}]'"
