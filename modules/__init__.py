"""tca modules: the format language, the wire protocol and the Python module SDK.

    from tca import Module            # the SDK (imports zenoh on first use)
    from tca import Rate, Timer       # loops at a rate; Module.every(...) gives a Timer
    from tca.formats import compile_format
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .errors import TcaError

if TYPE_CHECKING:
    from .sdk import Context, Module, Pending
    from .timers import Rate, Timer

__all__ = ["Module", "Context", "Pending", "Rate", "Timer", "TcaError"]


def __getattr__(name: str) -> Any:  # lazy: importing the package does not open zenoh
    if name in ("Module", "Context", "Pending"):
        from . import sdk
        return getattr(sdk, name)
    if name in ("Rate", "Timer"):
        from . import timers
        return getattr(timers, name)
    raise AttributeError(name)
