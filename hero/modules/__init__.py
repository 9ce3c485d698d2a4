"""The Hero 2000 scenario as tca modules: the simulated world and the robot's software.

Every module is a :class:`modules.Module` talking only through central. Processes
(``python -m tca.hero.modules NAME ...``, see :func:`hero.modules.host.main`);
:mod:`hero.tca_run` starts three:

* ``sim`` — module ``hero.sim``, the one process that owns pybullet (World, Robot, sonar
  ring, overhead camera, Printer, Battery) and the scenario's Timeline. It answers the
  sensing queries (camera image, sonar ring, head-sonar measure, odometry and gripper
  state, the printer's status), executes the base's commands (drive a leg, grasp,
  release, dock, charge, dwell) on its resource ``hero.base`` (capacity 1), publishes
  the battery meter as the facts ``hero.battery`` / ``hero.battery.t`` and records the
  trace (inform ``hero.trace``, stamped with simulated time).
* ``vision navigation door`` — overhead vision (cups, obstacles, occupancy grid from the
  image), grid/route planning with replanning, door detection.
* ``task manipulation printer battery`` — goals and priorities, sonar verification and
  pick/place, the printer's polling monitor, the battery's monitor and estimate.

Simulated time runs in lockstep with the robot's work: it advances only while the base
executes a command (as fast as the computer can simulate while driving; paced at
``IDLE_PACE`` wall seconds per simulated second while dwelling or charging). Between two
commands the world waits for the robot's software: a drive is cut into legs of at most
``LEG`` metres, each preceded by a look of the camera (command ``hero.nav.check``). Nor does
the clock race the software's wall-clock monitors: an event they must notice (a printer
request, the door closing or opening, the charge falling below the low mark) holds it until
the module that reacts has (``hero.sim.ack``), and a dwell at the printer stops it once the
printout is on the tray until the monitor ends the dwell; milestones are queries, stamped
with the time the task layer reached them. So a run unfolds the same on a slow machine.

The files, one tca module each, and what they share:

* ``sim.py`` — ``hero.sim``;
* ``vision.py`` — ``hero.vision``; ``door.py`` — ``hero.door``; ``navigation.py`` — ``hero.navigation``;
* ``manipulation.py`` — ``hero.manipulation``; ``printer.py`` — ``hero.printer``;
  ``battery.py`` — ``hero.battery``;
* ``task.py`` — ``hero.task``, built on ``agenda.py`` (its roots and their scheduling);
* ``part.py`` — the base of the robot's modules (:class:`Part`, :class:`Tracer`);
  ``wire.py`` — every message's format (named fields, arrays, enums; the camera image and
  the occupancy grid as typed arrays) and the encoders and decoders beside them;
* ``host.py`` — which module each process name is, and ``main`` (``__main__.py`` runs it).

Every name this package had as a single file is still importable from ``hero.modules``.
"""
from __future__ import annotations

from .battery import BatteryModule
from .door import Door
from .host import MODULES, main
from .manipulation import Manipulation
from .navigation import Navigation
from .printer import PrinterModule
from .sim import Sim
from .task import Task
from .vision import Vision

# the rest of what hero/modules.py (one file until now) defined, importable from here as before
from .agenda import DOOR_CLOSED, GRIPPER_BUSY, Root, procs_wait  # noqa: F401
from .battery import LOW  # noqa: F401
from .door import DOOR_BOX  # noqa: F401
from .navigation import LEG, GotoState, plan_between, split_legs  # noqa: F401
from .part import RESERVE, STALE, Part, Tracer, in_lab, log  # noqa: F401
from .sim import DT, IDLE_PACE, IDLE_STEP, REFLEX  # noqa: F401
from .task import STAND_OFF  # noqa: F401
from .vision import BIN_ZONE  # noqa: F401
from .wire import FORMATS, decode_image, dumps  # noqa: F401

__all__ = ["Sim", "Vision", "Navigation", "Door", "Manipulation", "PrinterModule", "BatteryModule", "Task",
           "MODULES", "main"]
