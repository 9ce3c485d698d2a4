"""How long central keeps ended task trees: ``[tasks.retention]`` in central's config.

The task layer (router/task_prune.py) prunes by it; ``tca central --config`` reads it
(``Retention.load``) and hands it to :class:`router.central.Central`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from .access import ConfigError, read_config

__all__ = ["Retention"]


@dataclass(frozen=True)
class Retention:
    """How long central keeps ended task trees (``[tasks.retention]`` in tca.toml).

    An ended top-level tree (its root achieved, failed or killed) is pruned — from memory
    and from the database, its time points and its constraints' log included, a tombstone
    left for ``tca explain`` — once more than ``keep_trees`` ended trees are kept (the
    oldest ended first), or ``max_age`` seconds after it ended (0: no age limit)."""

    keep_trees: int = 1000
    max_age: float = 86400.0
    source: str = "defaults"

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "Retention":
        """The ``[tasks.retention]`` table of a TOML file (defaults without one);
        :class:`router.access.ConfigError` if it is unreadable or wrong."""
        return cls.from_dict(read_config(path), str(path))

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<dict>") -> "Retention":
        """From a parsed config document (its ``tasks.retention`` table)."""
        tasks = doc.get("tasks", {})
        if not isinstance(tasks, dict) or set(tasks) - {"retention"}:
            raise ConfigError(f"{source}: [tasks] may have only a [tasks.retention] table")
        r = tasks.get("retention", {})
        if not isinstance(r, dict) or set(r) - {"keep_trees", "max_age"}:
            raise ConfigError(f"{source}: [tasks.retention] takes keep_trees and max_age, got {sorted(r)}")
        keep, age = r.get("keep_trees", cls.keep_trees), r.get("max_age", cls.max_age)
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 0:
            raise ConfigError(f"{source}: [tasks.retention] keep_trees must be a whole number >= 0, got {keep!r}")
        if isinstance(age, bool) or not isinstance(age, (int, float)) or not 0 <= age < 1e10:
            raise ConfigError(f"{source}: [tasks.retention] max_age must be seconds >= 0 (0: no limit), got {age!r}")
        return cls(int(keep), float(age), source if "retention" in tasks else "defaults")

    def describe(self) -> str:
        age = f"{self.max_age:g} s after it ended" if self.max_age else "no age limit"
        return f"an ended tree is kept while among the newest {self.keep_trees} ended, {age} ({self.source})"

    def to_json(self) -> dict[str, Any]:
        return {"keep_trees": self.keep_trees, "max_age": self.max_age, "source": self.source}
