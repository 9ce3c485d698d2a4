"""`tca rover ...`: the rover testbed from the command line (being built)."""
from __future__ import annotations

from typing import Any, Callable


def add_parsers(sub: Any, common: Callable[..., None]) -> None:
    """Add the `tca rover` subcommands (none yet)."""
