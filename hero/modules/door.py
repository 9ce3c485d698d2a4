"""Module ``hero.door``: whether the lab door is closed, from the overhead camera (the fact
``hero.door``, and the condition ``hero.door.changed`` the task's monitor polls)."""
from __future__ import annotations

from typing import Any

from .part import Part
from . import wire as w

__all__ = ["Door", "DOOR_BOX"]

DOOR_BOX = (8.03, 2.6, 8.12, 3.4)


class Door(Part):
    """``hero.door``: whether the lab door is closed, from the overhead camera."""

    name = "hero.door"
    capacity = 1

    def setup(self) -> None:
        self.known: str | None = None
        self.polled: str | None = None
        self.m.handler("hero.door.check", format=w.DOOR_CHECK, reply_format=w.DOOR_CHECK_REPLY)(lambda _: self.check())
        self.m.handler("hero.door.changed", reply_format=w.DOOR_CHANGED_REPLY)(self.changed)

    def check(self) -> dict[str, Any]:
        r = self.ask("hero.vision.region", {"box": list(DOOR_BOX)})
        state = "closed" if r["fraction"] > 0.5 else "open"
        with self.lock:
            if state != self.known:
                first = self.known is None
                self.known = state
                self.m.bb.set("hero.door.t", round(r["t"], 3))
                self.m.bb.set("hero.door", state)
                if state == "closed":
                    self.trace("perception", "the lab door is closed", f"the doorway is {r['fraction']:.0%} covered "
                               "in the overhead image", beat="door_closed", t=r["t"])
                else:
                    self.trace("perception", "the lab door is open" if first else "the lab door is open again",
                               "the doorway shows floor in the overhead image", t=r["t"])
        return {"state": state, "t": float(r["t"])}

    def changed(self, _: Any = None) -> bool:
        state = self.check()["state"]
        with self.lock:
            was, self.polled = self.polled, state
        return was is not None and was != state
