"""Runs mypy over tca with the installed module names (``tca``, ``tca.router``, ...).

pyproject.toml maps the design's top-level folders onto one import name by package-dir
(modules/ -> ``tca``, router/ -> ``tca.router``, ...). An editable install reaches them through
setuptools' import finder, which mypy cannot follow, so this script builds a tree of symlinks under
.tca/typecheck/ that mirrors the installed layout, runs mypy on it, and maps the paths mypy reports
back to repo paths (``.tca/typecheck/tca/router/central.py`` -> ``router/central.py``).

    python tools/typecheck.py                  # the whole package (make lint)
    python tools/typecheck.py router/tasks.py  # only these repo files (imports followed silently)
    python tools/typecheck.py tests/test_x.py  # tests too, on request (they are not in make lint)

Exit status is mypy's (0 clean, 1 errors found, 2 usage error). Standard library only: it runs
before anything of tca is importable.
"""
from __future__ import annotations

import fcntl
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

__all__ = ["ROOT", "TREE", "LAYOUT", "build_tree", "to_tree", "to_repo", "main"]

ROOT = Path(__file__).resolve().parent.parent
TREE = ROOT / ".tca" / "typecheck"
# repo folder -> its import name; the order matters for to_repo (longest tree path first)
LAYOUT: dict[str, str] = {
    "router": "tca.router",
    "blackboard": "tca.blackboard",
    "rover": "tca.rover",
    "hero": "tca.hero",
    "tools": "tca.tools",
    "modules": "tca",
    "tests": "tests",
}
_SKIP = {"rust", "vectors", "__pycache__", "native", "target"}


def _tree_dir(folder: str) -> Path:
    return TREE.joinpath(*LAYOUT[folder].split("."))


def build_tree() -> Path:
    """(Re)builds .tca/typecheck/: tca/ holds modules/'s files, tca/router links to router/, ..."""
    for old in ("tca", "tests"):  # links are unlinked, never followed (rmtree does not follow them)
        path = TREE / old
        if path.is_symlink():
            path.unlink()
        elif path.is_dir():
            shutil.rmtree(path)
    for folder in ("modules", "tests"):  # real folders of links: tests/ gets an __init__.py
        top = _tree_dir(folder)
        top.mkdir(parents=True, exist_ok=True)
        for entry in sorted((ROOT / folder).iterdir()):
            if entry.name in _SKIP or entry.name.startswith("."):
                continue
            (top / entry.name).symlink_to(os.path.relpath(entry, top))
        (top / "__init__.py").touch()  # tests.conftest is one module, not also `conftest`
    for folder in LAYOUT:
        if folder in ("modules", "tests"):
            continue
        link = _tree_dir(folder)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(ROOT / folder, link.parent), target_is_directory=True)
    return TREE


def to_tree(repo_path: str) -> Path:
    """The tree path of a repo file (``router/x.py`` -> ``.tca/typecheck/tca/router/x.py``)."""
    rel = Path(os.path.relpath(Path(repo_path).resolve(), ROOT))
    folder = rel.parts[0]
    if folder not in LAYOUT:
        raise SystemExit(f"typecheck: {repo_path} is not in one of {', '.join(sorted(LAYOUT))}")
    return _tree_dir(folder).joinpath(*rel.parts[1:])


_REPORTED = re.compile(r"^(?P<path>[^\s:]+\.pyi?)(?P<rest>:.*)$")


def to_repo(line: str) -> str:
    """A line of mypy's output with its tree path turned back into a repo path."""
    m = _REPORTED.match(line)
    if not m:
        return line
    path = Path(m.group("path"))
    try:
        rel = (path if path.is_absolute() else Path.cwd() / path).relative_to(TREE)
    except ValueError:
        return line
    parts = rel.parts
    for folder, name in LAYOUT.items():
        pkg = tuple(name.split("."))
        if folder == "modules":
            if parts[:1] == pkg:
                return str(Path("modules", *parts[1:])) + m.group("rest")
        elif parts[: len(pkg)] == pkg:
            return str(Path(folder, *parts[len(pkg):])) + m.group("rest")
    return line


def main(argv: list[str] | None = None) -> int:
    """Builds the tree, runs mypy (the [tool.mypy] of pyproject.toml) and prints repo paths.
    Runs one at a time (a lock file): the tree and mypy's cache are shared by everyone's runs."""
    args = sys.argv[1:] if argv is None else argv
    TREE.mkdir(parents=True, exist_ok=True)
    with open(TREE.parent / "typecheck.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _check(args)


def _check(args: list[str]) -> int:
    build_tree()
    cmd = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml")]
    if args:
        cmd += ["--follow-imports=silent", *(os.path.relpath(to_tree(a), ROOT) for a in args)]
    else:
        cmd.append(os.path.relpath(_tree_dir("modules"), ROOT))
    proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout.splitlines():
        print(to_repo(line))
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
