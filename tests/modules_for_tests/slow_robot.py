"""A robot whose command takes long: to be killed in the middle of it."""
from __future__ import annotations

import sys
import time

from tca.sdk import Module


def main() -> int:
    m = Module("slow_robot")

    @m.handler("slow_move", cls="command", format="double")
    def slow_move(seconds):
        time.sleep(seconds)

    m.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
