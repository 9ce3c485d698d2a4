"""The Hero's battery: drains with distance, time and arm use; charges at the dock.

Charge is in watt-hours. :meth:`Battery.estimate_needed` prices a plan (its length,
optionally arm uses and a dwell time) so a task module can check whether the charge
suffices before committing to it (:meth:`Battery.suffices`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tca.errors import DataError

__all__ = ["Battery"]


@dataclass
class Battery:
    """A battery of ``capacity`` Wh holding ``charge`` Wh.

    ``per_metre``: Wh per metre driven; ``idle_per_second``: Wh per second for the
    electronics whether moving or not; ``per_arm_use``: Wh per grasp or release;
    ``charge_rate``: Wh per second on the dock; ``low_fraction``: below this the
    battery is low; ``reserve_fraction``: never plan to go below this.
    """

    capacity: float = 40.0
    charge: float = 40.0
    per_metre: float = 0.25
    idle_per_second: float = 0.004
    per_arm_use: float = 0.1
    charge_rate: float = 0.05
    low_fraction: float = 0.25
    reserve_fraction: float = 0.1
    nominal_speed: float = 0.3

    def __post_init__(self) -> None:
        if self.capacity <= 0:
            raise DataError(f"battery: capacity must be positive, got {self.capacity}")
        self.charge = min(max(float(self.charge), 0.0), self.capacity)

    @property
    def fraction(self) -> float:
        """Charge as a fraction of capacity, 0..1."""
        return self.charge / self.capacity

    @property
    def low(self) -> bool:
        """Whether the charge is below :attr:`low_fraction`."""
        return self.fraction < self.low_fraction

    @property
    def empty(self) -> bool:
        """Whether the charge is gone."""
        return self.charge <= 0.0

    def drain(self, distance: float = 0.0, dt: float = 0.0, arm_uses: int = 0) -> float:
        """Take the cost of driving ``distance`` m over ``dt`` s with ``arm_uses``; returns Wh used."""
        if distance < 0 or dt < 0 or arm_uses < 0:
            raise DataError(f"battery.drain: negative input ({distance}, {dt}, {arm_uses})")
        cost = distance * self.per_metre + dt * self.idle_per_second + arm_uses * self.per_arm_use
        used = min(self.charge, cost)
        self.charge -= used
        return used

    def recharge(self, dt: float) -> float:
        """Charge for ``dt`` s on the dock; returns Wh added."""
        if dt < 0:
            raise DataError(f"battery.recharge: negative dt {dt}")
        added = min(self.capacity - self.charge, dt * self.charge_rate)
        self.charge += added
        return added

    def update(self, dt: float, distance: float = 0.0, arm_uses: int = 0, docked: bool = False) -> None:
        """One tick: drain for what was done, then charge if ``docked``."""
        self.drain(distance, dt, arm_uses)
        if docked:
            self.recharge(dt)

    def set_fraction(self, fraction: float) -> None:
        """Set the charge to ``fraction`` of capacity (scenario events, tests)."""
        self.charge = min(max(float(fraction), 0.0), 1.0) * self.capacity

    def estimate_needed(self, path_length: float, speed: float | None = None, arm_uses: int = 0,
                        dwell: float = 0.0, margin: float = 1.2) -> float:
        """Wh needed to drive ``path_length`` m at ``speed`` (default nominal), use the arm
        ``arm_uses`` times and wait ``dwell`` s, times a safety ``margin``."""
        if path_length < 0:
            raise DataError(f"battery.estimate_needed: negative path length {path_length}")
        v = self.nominal_speed if speed is None else float(speed)
        if v <= 0:
            raise DataError(f"battery.estimate_needed: speed must be positive, got {v}")
        t = path_length / v + dwell
        return margin * (path_length * self.per_metre + t * self.idle_per_second + arm_uses * self.per_arm_use)

    def suffices(self, path_length: float, **kwargs: Any) -> bool:
        """Whether the charge covers :meth:`estimate_needed` and still keeps the reserve."""
        return self.charge - self.estimate_needed(path_length, **kwargs) >= self.reserve_fraction * self.capacity

    def time_to_charge(self, fraction: float = 1.0) -> float:
        """Seconds on the dock to reach ``fraction`` of capacity."""
        need = max(0.0, fraction * self.capacity - self.charge)
        return need / self.charge_rate
