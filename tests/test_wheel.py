"""`pip install tca` alone is enough to write and run a module (issue #19, item 6).

Builds the wheel from this tree, installs it with no extras into a clean venv (no system site
packages, nothing of the repo on its path), checks that only zenoh came with it (no numpy,
cvxpy, pybullet, open3d, pytest) and that it installs one top-level name, ``tca``, then runs
README.md's Python module from that venv against a central started from the repo's .venv,
and README's one-line client, also from that venv, gets README's answer. The module's code
is read from README.md at test time, so the test fails when README drifts from the SDK.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from tca.tools import procs

REPO = Path(__file__).resolve().parent.parent
# the folders pyproject.toml maps onto tca (package-dir); what a build needs besides them
SOURCES = ["modules", "router", "blackboard", "rover", "hero", "tools"]
BUILD_FILES = ["pyproject.toml", "README.md"]
ZENOH = "eclipse-zenoh"
NOT_INSTALLED = ["numpy", "scipy", "cvxpy", "osqp", "highspy", "pybullet", "open3d", "matplotlib", "pytest",
                 "hypothesis", "psutil", "mcap"]


def readme_module() -> tuple[str, str, str]:
    """README's module example (the first ```python block after "Write a module in Python"),
    its client expression and the answer README promises (``Module("asker")...`` → ``5.0``)."""
    text = (REPO / "README.md").read_text()
    start = text.index("Write a module in Python")
    m = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert m, "README.md: no ```python block after 'Write a module in Python'"
    code = m.group(1)
    after = text[start + m.end():]
    c = re.search(r"`(Module\(\"asker\"\)[^`]*)`\s*→\s*`([^`]+)`", after)
    assert c, "README.md: no `Module(\"asker\")...` → `answer` after the module example"
    return code, c.group(1), c.group(2)


def _run(cmd: list[str], timeout: float, cwd: str | None = None,
         env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)
    assert r.returncode == 0, f"{cmd} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    return r


def _clean_env(**extra: str) -> dict[str, str]:
    """The environment with nothing of this repo or its .venv on any path."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP") and not k.startswith("TCA_")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if not p.startswith(str(REPO)))
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def build_wheel(dest: Path) -> Path:
    """The wheel of this tree's sources, built from a copy (the build's own files stay out of
    the repo); the native session's .so and the Rust crates are left out."""
    src = dest / "src"
    src.mkdir()
    for f in BUILD_FILES:
        shutil.copy2(REPO / f, src / f)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "rust", "native", "target", "*.so", "*.tmp")
    for d in SOURCES:
        shutil.copytree(REPO / d, src / d, ignore=ignore)
    out = dest / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src)],
         timeout=120, cwd=str(dest))
    wheels = list(out.glob("tca-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def _pins(lines: list[str]) -> dict[str, str]:
    out = {}
    for line in lines:
        req = line.split("#")[0].split(";")[0].strip()
        if "==" in req and not req.startswith("tca["):
            name, _, version = req.partition("==")
            out[re.sub(r"[-_.]+", "-", name).lower()] = version.strip()
    return out


def test_every_pin_of_pyproject_is_the_locked_one() -> None:
    """pyproject's dependencies and extras pin exactly what requirements.lock (what `make`
    installs) pins; the base install is zenoh alone."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["dependencies"] == [f"{ZENOH}==1.10.2"], project["dependencies"]
    locked = _pins((REPO / "requirements.lock").read_text().splitlines())
    wanted = _pins(project["dependencies"] + [r for reqs in project["optional-dependencies"].values() for r in reqs])
    wrong = {n: (v, locked.get(n)) for n, v in wanted.items() if locked.get(n) != v}
    assert not wrong, f"pyproject pin != requirements.lock pin (or not locked): {wrong}"


@pytest.mark.slow
def test_the_wheel_alone_runs_the_readme_module(tmp_path: Path) -> None:
    code, client, answer = readme_module()
    wheel = build_wheel(tmp_path)

    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"tca"}, tops  # one import name, no `modules`

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], timeout=60)
    py = venv / "bin" / "python"
    cfg = (venv / "pyvenv.cfg").read_text()
    assert "include-system-site-packages = false" in cfg, cfg
    # pip of the repo's .venv installs into the clean venv (--python); eclipse-zenoh comes from the
    # registry (or pip's cache), nothing from this repo
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--disable-pip-version-check",
          str(wheel)], timeout=240, env=_clean_env())

    probe = ("import importlib.metadata as md, importlib.util as u, json, sys\n"
             f"missing = {NOT_INSTALLED!r}\n"
             "print(json.dumps({'dists': sorted(d.metadata['Name'].lower() for d in md.distributions()),\n"
             "                  'found': [n for n in missing if u.find_spec(n) is not None],\n"
             "                  'tca': __import__('tca').__file__}))\n")
    r = _run([str(py), "-c", probe], timeout=60, cwd=str(tmp_path), env=_clean_env())
    got = json.loads(r.stdout)
    assert set(got["dists"]) == {"tca", ZENOH}, got["dists"]  # the SDK installs alone: zenoh and nothing else
    assert got["found"] == [], got["found"]
    assert got["tca"].startswith(str(venv)), got["tca"]

    port = procs.free_port()
    address = f"tcp/127.0.0.1:{port}"
    central = procs.start_central(port, tmp_path / "central.db", log=tmp_path / "central.log")
    module: subprocess.Popen[bytes] | None = None
    try:
        (tmp_path / "ranger.py").write_text(code)
        log = open(tmp_path / "ranger.log", "wb")
        module = subprocess.Popen([str(py), str(tmp_path / "ranger.py")], cwd=str(tmp_path), stdout=log,
                                  stderr=subprocess.STDOUT, env=_clean_env(TCA_CENTRAL=address),
                                  start_new_session=True)
        procs.wait_for(lambda: module is not None and module.poll() is None and procs.central_has(address, "range"),
                       30, "the README module (from the clean venv) to register 'range'")
        asker = f"from tca import Module\nprint(repr({client}))\n"
        r = _run([str(py), "-c", asker], timeout=60, cwd=str(tmp_path), env=_clean_env(TCA_CENTRAL=address))
        assert r.stdout.strip() == answer, (r.stdout, r.stderr)
        # the command line comes with the SDK; a command that needs an extra names it in one line
        r = subprocess.run([str(venv / "bin" / "tca"), "--version"], capture_output=True, text=True, timeout=60,
                           cwd=str(tmp_path), env=_clean_env())
        assert r.returncode == 0 and r.stdout.startswith("tca "), (r.stdout, r.stderr)
        r = subprocess.run([str(venv / "bin" / "tca"), "hero", "run", "--json"], capture_output=True, text=True,
                           timeout=60, cwd=str(tmp_path), env=_clean_env())
        assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
        assert "pip install 'tca[" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert json.loads(r.stdout)["error"] == "missing_extra", r.stdout
    finally:
        if module is not None:
            procs.stop(module)
        procs.stop(central)
        procs.close_probes()
