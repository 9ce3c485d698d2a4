"""Reading the fields of a task request (a JSON object) with typed refusals.

A task operation reads its request through these, so a missing or mistyped field is
answered ``bad_request`` (:class:`tca.errors.BadRequest`) naming the field, never by a
``KeyError`` or ``TypeError`` escaping from the operation (which would be a bug of
central's, answered ``internal``).
"""
from __future__ import annotations

import math
from typing import Any

from tca.errors import BadRequest

__all__ = ["need", "table", "number", "optional_number", "whole"]


def need(req: dict[str, Any], name: str, what: str = "task request") -> Any:
    """``req[name]``; :class:`BadRequest` if it is missing (or null)."""
    v = req.get(name)
    if v is None:
        raise BadRequest(f"{what}: the field {name!r} is missing")
    return v


def table(req: dict[str, Any], name: str, what: str = "task request") -> dict[str, Any]:
    """``req[name]`` as an object ({} if missing or null); :class:`BadRequest` if it is another type."""
    v = req.get(name)
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise BadRequest(f"{what}: the field {name!r} must be an object, got {type(v).__name__}")
    return v


def optional_number(req: dict[str, Any], name: str, what: str = "task request") -> float | None:
    """``req[name]`` as a finite number, None if missing; :class:`BadRequest` otherwise."""
    v = req.get(name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BadRequest(f"{what}: the field {name!r} must be a number, got {v!r}"[:300])
    return float(v)


def number(req: dict[str, Any], name: str, default: float, what: str = "task request") -> float:
    """``req[name]`` as a finite number (``default`` if missing); :class:`BadRequest` otherwise."""
    v = optional_number(req, name, what)
    return default if v is None else v


def whole(req: dict[str, Any], name: str, what: str = "task request") -> int | None:
    """``req[name]`` as a whole number, None if missing; :class:`BadRequest` otherwise."""
    v = req.get(name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise BadRequest(f"{what}: the field {name!r} must be a whole number, got {v!r}"[:300])
    return v
