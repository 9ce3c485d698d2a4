"""`tca rover` and `tca hero` on bad input: one line on stderr, exit 2, no traceback; -q
everywhere; progress bars never pass their total."""
from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest

from tca.tools import procs


def _tca(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(procs.REPO))
    return subprocess.run([sys.executable, "-m", "tca.tools.cli", *args], capture_output=True, text=True, env=env,
                          cwd=str(procs.REPO), timeout=60)


@pytest.mark.parametrize("argv, words", [
    (["rover", "run", "--seed", "-1"], "--seed must be >= 0"),
    (["rover", "run", "--out", "/proc/no-such-dir"], "cannot write the output directory"),
    (["rover", "sweep", "--first-seed", "-3", "-q"], "--first-seed >= 0"),
    (["rover", "sweep", "--seeds", "0"], "--seeds >= 1"),
    (["rover", "sweep", "--out", "/proc/no-such-dir", "--quiet"], "cannot write the output directory"),
    (["hero", "run", "--out", "/proc/no-such-dir", "-q"], "cannot write the output directory"),
    (["hero", "run", "--seed", "-2"], "--seed must be >= 0"),
    (["hero", "sweep", "--seeds", "9-3", "-q"], "is empty"),
    (["hero", "sweep", "--seeds", "a-b"], "is not a seed"),
    (["hero", "sweep", "--seeds", "1", "--out", "/proc/no-such-dir"], "cannot write the output directory"),
])
def test_bad_input_one_line_exit_2(argv: list[str], words: str) -> None:
    r = _tca(*argv)
    assert r.returncode == 2, (argv, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr


def test_bad_terrain_is_a_usage_error() -> None:
    r = _tca("rover", "run", "--terrain", "lava")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "invalid choice: 'lava'" in r.stderr


def test_quiet_both_spellings() -> None:
    from tca.tools.cli import build_parser

    p = build_parser()
    for cmd in (["rover", "run"], ["rover", "sweep"], ["hero", "run"], ["hero", "sweep"], ["bench", "rover-sweep"]):
        for flag in ("-q", "--quiet"):
            assert p.parse_args([*cmd, flag]).quiet is True, (cmd, flag)


def test_bar_never_passes_its_total() -> None:
    import io

    from tqdm import tqdm

    from tca.rover.run import bar_to

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # TqdmWarning "clamping frac" would raise here
        bar = tqdm(total=1.005, file=io.StringIO())
        for x in (0.3333, 0.6667, 0.99999, 1.0049999, 1.2, 0.5, 7.0):
            bar_to(bar, x)
            assert bar.n <= bar.total
        assert bar.n == bar.total
        bar.close()
