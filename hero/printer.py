"""The lab's printer: a job prints for a set time, then the printout lies on the tray.

States: ``"idle"`` -> (:meth:`Printer.submit`) ``"printing"`` -> (time passes,
:meth:`Printer.update`) ``"done"`` with a paper body on the tray ->
(:meth:`Printer.collected`, once the robot has taken it) ``"idle"``.
"""
from __future__ import annotations

from dataclasses import dataclass

from tca.errors import DataError

from .world import PLACES, TRAY_Z, World

__all__ = ["Printer", "PrintJob", "IDLE", "PRINTING", "DONE"]

IDLE = "idle"
PRINTING = "printing"
DONE = "done"


@dataclass(frozen=True)
class PrintJob:
    """A print request: ``name``, submitted at ``t_submit``, printing for ``duration`` s."""

    name: str
    t_submit: float
    duration: float

    @property
    def t_done(self) -> float:
        """When the printout will be on the tray."""
        return self.t_submit + self.duration


class Printer:
    """The printer in ``world`` (its tray at :data:`hero.world.PLACES` ``"printer_tray"``)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.status: str = IDLE
        self.job: PrintJob | None = None
        self.paper_id: int | None = None
        self.queue: list[PrintJob] = []

    @property
    def tray_xy(self) -> tuple[float, float]:
        """Where the printout lies (x, y)."""
        return PLACES["printer_tray"]

    @property
    def tray_z(self) -> float:
        """Height of the tray's top face."""
        return TRAY_Z

    @property
    def approach_xy(self) -> tuple[float, float]:
        """Where the robot stands to watch the printer and reach the tray."""
        return PLACES["printer_approach"]

    def submit(self, name: str, duration: float = 30.0, now: float | None = None) -> PrintJob:
        """Queue a job; it starts now if the printer is idle."""
        if duration <= 0:
            raise DataError(f"printer: job {name!r} duration must be positive, got {duration}")
        t = self.world.time if now is None else float(now)
        job = PrintJob(name, t, float(duration))
        self.queue.append(job)
        self.update(t)
        return job

    def update(self, now: float | None = None) -> str:
        """Advance to time ``now`` (default: the world's); returns the status."""
        t = self.world.time if now is None else float(now)
        if self.status == IDLE and self.queue:
            nxt = self.queue.pop(0)
            self.job = PrintJob(nxt.name, max(nxt.t_submit, t), nxt.duration)
            self.status = PRINTING
        if self.status == PRINTING and self.job is not None and t >= self.job.t_done - 1e-9:
            x, y = self.tray_xy
            self.paper_id = self.world.add_paper(x, y, TRAY_Z)
            self.status = DONE
        return self.status

    @property
    def done(self) -> bool:
        """Whether a printout is waiting on the tray."""
        return self.status == DONE

    def collected(self) -> PrintJob:
        """The robot took the printout: back to idle (next job, if any, starts)."""
        if self.status != DONE or self.job is None:
            raise DataError(f"printer: nothing to collect (status {self.status})")
        job = self.job
        self.job = None
        self.paper_id = None
        self.status = IDLE
        self.update()
        return job
