"""The rover modules' process entry: ``python -m tca.rover.modules sim|mapper|planner ...``.

:func:`parse` reads the command line into a :class:`~rover.modules.config.RunConfig`;
:func:`main` builds the named module, connects it to central (``$TCA_CENTRAL``) and runs
it until SIGTERM.
"""

from __future__ import annotations

import argparse
import logging

from tca.host import Part, host
from tca.rover.modules.config import RunConfig
from tca.rover.modules.mapper import Mapper
from tca.rover.modules.planner import Planner
from tca.rover.modules.rig_planner import RigPlanner
from tca.rover.modules.sim import Sim

__all__ = ["DESCRIPTION", "parse", "part", "main"]

#: The command line's description (``--help``).
DESCRIPTION = "The rover as tca modules, one process each: ``python -m tca.rover.modules sim|mapper|planner ...``."


def parse(argv: list[str] | None = None) -> tuple[str, RunConfig]:
    """``NAME --terrain K --seed N --distance M --testbed T``."""
    ap = argparse.ArgumentParser(prog="python -m tca.rover.modules", description=DESCRIPTION)
    ap.add_argument("name", choices=("sim", "mapper", "planner"))
    ap.add_argument("--terrain", default="flat")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distance", type=float, default=5.0)
    ap.add_argument("--testbed", default="walker", choices=("walker", "single-leg"))
    ap.add_argument("--token", default="", help=argparse.SUPPRESS)  # ignored: old command lines still parse
    ap.add_argument("--start-x", type=float, default=1.0)
    a = ap.parse_args(argv)
    return a.name, RunConfig(a.terrain, a.seed, a.distance, a.testbed, a.start_x)


def part(name: str, cfg: RunConfig) -> Part:
    """The rover module ``name`` (sim, mapper or planner) for ``cfg``, to host."""
    if name == "sim":
        return Sim(cfg)
    if name == "mapper":
        return Mapper(cfg)
    return RigPlanner(cfg) if cfg.testbed == "single-leg" else Planner(cfg)


def main(argv: list[str] | None = None) -> int:
    """Run one rover module until SIGTERM (central from $TCA_CENTRAL), hosted by
    :func:`tca.host.host` (ready once it handles the message rover/system.toml names)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    name, cfg = parse(argv)
    return host([part(name, cfg)])
