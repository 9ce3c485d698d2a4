"""The layout holds (issue #19): one import name, no import cycles, packages depend one way.

The module graph is computed from the source with ``ast``, under the installed names that
pyproject.toml's package-dir gives (modules/ -> ``tca``, router/ -> ``tca.router``, ...). An
import inside a function counts (it runs, only later); one under ``if TYPE_CHECKING:`` does
not. Each rule is its own test case, and a failure names the cycle or the edge (with file and
line) that breaks it:

* no import cycle inside any package, and none between packages;
* which package may import which (below, :data:`ALLOWED`): the SDK (``tca``) imports of the
  blackboard only what a module's client needs (its errors, its interface, :class:`Fact`), the
  blackboard nothing of tca's, central the SDK and the blackboard, the testbeds those and
  central (never ``tca.tools``), the tools anything;
* what a module imports at module level, all the way down, is the standard library and zenoh
  (``pip install tca`` brings nothing else; numpy is optional inside the codecs);
* nothing imports the old top-level names (``modules``, ``router``, ...);
* only ``tca.settings`` reads the environment's ``TCA_*`` settings;
* every folder that is a Python package is in pyproject's ``packages`` (else the wheel lacks
  it), and README's Layout table names the folders that exist.
"""
from __future__ import annotations

import ast
import re
import sys
import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SDK = "tca"
PACKAGES = ["tca.blackboard", "tca.router", "tca.rover", "tca.hero", "tca.tools"]  # SDK: the rest of tca
# package -> the packages it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    SDK: {"tca.blackboard"},
    "tca.blackboard": set(),
    "tca.router": {SDK, "tca.blackboard"},
    "tca.rover": {SDK, "tca.blackboard", "tca.router"},
    "tca.hero": {SDK, "tca.blackboard", "tca.router"},
    "tca.tools": {SDK, "tca.blackboard", "tca.router", "tca.rover", "tca.hero"},
}
# what of the blackboard the SDK may import: a module's client (errors, the interface, Fact)
SDK_FROM_BLACKBOARD = {"tca.blackboard", "tca.blackboard.errors", "tca.blackboard.api", "tca.blackboard.facts"}
SDK_THIRD_PARTY = {"zenoh"}  # all a module needs at import time (pip install tca)
OLD_NAMES = {"modules", "router", "blackboard", "rover", "hero", "tools"}


@dataclass(frozen=True)
class Import:
    """One import statement's target in a module: ``lazy`` if inside a function."""

    target: str
    line: int
    lazy: bool


@dataclass
class Mod:
    """A module of the tca package: its file and what it imports."""

    name: str
    path: Path
    is_pkg: bool
    internal: list[Import] = field(default_factory=list)   # modules of tca
    external: list[Import] = field(default_factory=list)   # top-level names outside tca and the stdlib

    def where(self, imp: Import) -> str:
        return f"{self.path.relative_to(REPO)}:{imp.line}"


@cache
def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def package_dirs() -> dict[str, Path]:
    """Each package of the wheel (pyproject's ``packages``) -> its folder (by ``package-dir``)."""
    st = pyproject()["tool"]["setuptools"]
    mapping: dict[str, str] = st["package-dir"]
    out = {}
    for pkg in st["packages"]:
        base = max((p for p in mapping if pkg == p or pkg.startswith(p + ".")), key=len)
        rest = pkg[len(base):].lstrip(".")
        out[pkg] = REPO / mapping[base] / Path(*rest.split(".")) if rest else REPO / mapping[base]
    return out


def package_of(name: str) -> str:
    for p in PACKAGES:
        if name == p or name.startswith(p + "."):
            return p
    return SDK


class _Imports(ast.NodeVisitor):
    def __init__(self) -> None:
        self.found: list[tuple[str, int, bool, int]] = []  # (module, line, lazy, level) ...
        self.names: list[tuple[str, str, int, bool, int]] = []  # (base, name, line, lazy, level)
        self.depth = 0

    def _func(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _func

    def visit_If(self, node: ast.If) -> None:
        if "TYPE_CHECKING" in ast.unparse(node.test):  # only for the type checker: skip its body
            for n in node.orelse:
                self.visit(n)
            return
        self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            self.found.append((a.name, node.lineno, self.depth > 0, 0))

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        for a in node.names:
            self.names.append((node.module or "", a.name, node.lineno, self.depth > 0, node.level))


@cache
def graph() -> dict[str, Mod]:
    """Every module of the wheel with its imports, by installed name."""
    mods: dict[str, Mod] = {}
    for pkg, folder in package_dirs().items():
        for f in sorted(folder.glob("*.py")):
            name = pkg if f.name == "__init__.py" else f"{pkg}.{f.stem}"
            mods[name] = Mod(name, f, f.name == "__init__.py")

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    std = set(sys.stdlib_module_names) | {"__future__"}
    for m in mods.values():
        v = _Imports()
        v.visit(ast.parse(m.path.read_text(), str(m.path)))
        targets: list[tuple[str, int, bool]] = []  # (dotted name, line, lazy)
        for name, line, lazy, _ in v.found:
            targets.append((name, line, lazy))
        for base, name, line, lazy, level in v.names:
            if level:
                parts = m.name.split(".") if m.is_pkg else m.name.split(".")[:-1]
                parts = parts[: len(parts) - (level - 1)]
                base = ".".join(parts + ([base] if base else []))
            full = f"{base}.{name}" if base else name
            targets.append((full if full in mods else base, line, lazy))
        for dotted, line, lazy in targets:
            top = dotted.split(".")[0]
            if top == "tca":
                t = resolve(dotted)
                if t and t != m.name:
                    m.internal.append(Import(t, line, lazy))
            elif top not in std:
                m.external.append(Import(top, line, lazy))
    return mods


def cycles(nodes: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(nodes):
        if root in index:
            continue
        work = [(root, iter(sorted(nodes[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(nodes.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def describe_cycle(comp: list[str]) -> str:
    """The edges inside a cycle, each with the line that makes it."""
    mods = graph()
    inside = set(comp)
    lines = []
    for a in comp:
        for imp in mods[a].internal:
            if imp.target in inside:
                lines.append(f"  {a} -> {imp.target}   ({mods[a].where(imp)}{', lazy' if imp.lazy else ''})")
    return "\n".join(sorted(set(lines)))


@pytest.mark.parametrize("package", [SDK, *PACKAGES])
def test_no_import_cycle_inside_a_package(package: str) -> None:
    mods = graph()
    nodes = {n: {i.target for i in m.internal if package_of(i.target) == package}
             for n, m in mods.items() if package_of(n) == package}
    found = cycles(nodes)
    assert not found, f"import cycles inside {package}:\n" + "\n".join(
        f"cycle {c}:\n{describe_cycle(c)}" for c in found)


def test_no_import_cycle_between_packages() -> None:
    mods = graph()
    nodes: dict[str, set[str]] = {p: set() for p in [SDK, *PACKAGES]}
    why: dict[tuple[str, str], str] = {}
    for n, m in mods.items():
        for i in m.internal:
            a, b = package_of(n), package_of(i.target)
            if a != b:
                nodes[a].add(b)
                why.setdefault((a, b), f"{n} -> {i.target} ({m.where(i)})")
    found = cycles(nodes)
    assert not found, "import cycles between packages:\n" + "\n".join(
        f"cycle {c}: " + "; ".join(why[(a, b)] for a in c for b in c if (a, b) in why) for c in found)


@pytest.mark.parametrize("package", [SDK, *PACKAGES])
def test_a_package_imports_only_what_it_may(package: str) -> None:
    mods = graph()
    wrong = []
    for n, m in sorted(mods.items()):
        if package_of(n) != package:
            continue
        for i in m.internal:
            target = package_of(i.target)
            if target == package:
                continue
            if target not in ALLOWED[package]:
                wrong.append(f"  {n} -> {i.target}   ({m.where(i)}): {package} may import only "
                             f"{sorted(ALLOWED[package]) or 'nothing of tca'}")
            elif package == SDK and target == "tca.blackboard" and i.target not in SDK_FROM_BLACKBOARD:
                wrong.append(f"  {n} -> {i.target}   ({m.where(i)}): the SDK may import of the blackboard "
                             f"only {sorted(SDK_FROM_BLACKBOARD)}")
    assert not wrong, f"{package} imports what it may not:\n" + "\n".join(dict.fromkeys(wrong))


def test_a_module_imports_only_the_stdlib_and_zenoh() -> None:
    """Everything the SDK imports at module level, followed into every tca module it reaches
    (and the packages above them, which Python imports first)."""
    mods = graph()
    seen: dict[str, str] = {}  # module -> how it was reached
    todo = [(n, n) for n in mods if package_of(n) == SDK]
    while todo:
        name, path = todo.pop()
        if name in seen:
            continue
        seen[name] = path
        parents = [".".join(name.split(".")[:k]) for k in range(1, name.count(".") + 1)]
        for p in parents:
            if p in mods:
                todo.append((p, f"{path} (package of {name})"))
        for i in mods[name].internal:
            if not i.lazy:
                todo.append((i.target, f"{path} -> {i.target}"))
    wrong = list(dict.fromkeys(f"  {e.target} at {mods[n].where(e)}, reached as {seen[n]}" for n in sorted(seen)
                               for e in mods[n].external if not e.lazy and e.target not in SDK_THIRD_PARTY))
    assert not wrong, ("a module's import of tca brings more than the standard library and "
                       f"{sorted(SDK_THIRD_PARTY)} (import it inside the function that needs it):\n" + "\n".join(wrong))


def test_nothing_imports_the_old_top_level_names() -> None:
    files = sorted({*REPO.joinpath("tests").rglob("*.py"), *(m.path for m in graph().values())})
    wrong = []
    for f in files:
        v = _Imports()
        v.visit(ast.parse(f.read_text(), str(f)))
        heads = [(n, line) for n, line, _, _ in v.found] + [(b, line) for b, _, line, _, level in v.names if not level]
        wrong += [f"  {f.relative_to(REPO)}:{line}: {n}" for n, line in heads if n.split(".")[0] in OLD_NAMES]
    assert not wrong, "imports of the old top-level names (use tca., tca.router, ...):\n" + "\n".join(wrong)


def _environ_reads(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, variable) of every read of a ``TCA_*`` variable: ``os.environ.get("TCA_X")``,
    ``os.environ["TCA_X"]``, ``os.getenv("TCA_X")``, ``"TCA_X" in os.environ``."""
    def environ(n: ast.AST) -> bool:
        return ast.unparse(n) in ("os.environ", "environ")

    def tca_name(n: ast.AST) -> str | None:
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value.startswith("TCA_"):
            return n.value
        return None

    out = []
    for n in ast.walk(tree):
        name = None
        if isinstance(n, ast.Call) and n.args:
            f = n.func
            if isinstance(f, ast.Attribute) and ((f.attr == "get" and environ(f.value)) or ast.unparse(f) == "os.getenv"):
                name = tca_name(n.args[0])
        elif isinstance(n, ast.Subscript) and isinstance(n.ctx, ast.Load) and environ(n.value):
            name = tca_name(n.slice)
        elif isinstance(n, ast.Compare) and any(environ(c) for c in n.comparators):
            name = tca_name(n.left)
        if name:
            out.append((getattr(n, "lineno", 0), name))
    return out


def test_settings_are_read_in_one_place() -> None:
    """tca.settings reads the environment (one parse, one error on a bad value); nothing else
    reads a TCA_ variable itself (setting one, for a child process, is fine)."""
    wrong = [f"  {m.path.relative_to(REPO)}:{line}: {name} (use tca.settings)"
             for m in graph().values() if m.name != "tca.settings"
             for line, name in _environ_reads(ast.parse(m.path.read_text()))]
    assert not wrong, "environment settings read outside tca.settings:\n" + "\n".join(wrong)


def test_every_package_folder_is_in_the_wheel() -> None:
    listed = {p.resolve() for p in package_dirs().values()}
    mapping = pyproject()["tool"]["setuptools"]["package-dir"]
    missing = []
    for top in sorted(set(mapping.values())):
        for init in sorted((REPO / top).rglob("__init__.py")):
            folder = init.parent
            if any(part in ("rust", "native", "target", "__pycache__") for part in folder.relative_to(REPO).parts):
                continue
            if folder.resolve() not in listed:
                missing.append(str(folder.relative_to(REPO)))
    assert not missing, f"Python packages missing from pyproject's [tool.setuptools] packages: {missing}"


def test_the_readme_layout_names_the_folders_that_exist() -> None:
    text = (REPO / "README.md").read_text()
    m = re.search(r"^## Layout\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README.md has no ## Layout section"
    table = m.group(1)
    rows = re.findall(r"^\| `([^`]+)` \|", table, re.M)
    mapped = set(pyproject()["tool"]["setuptools"]["package-dir"].values())
    assert mapped <= {r.rstrip("/") for r in rows}, f"README Layout lacks {sorted(mapped - {r.rstrip('/') for r in rows})}"
    paths = {p for p in re.findall(r"`([A-Za-z_][\w./-]*/[\w./-]*)`", table)}
    gone = sorted(p for p in paths if not (REPO / p).exists())
    assert not gone, f"README Layout names paths that do not exist: {gone}"
