"""A broadcast subscriber that answers how many broadcasts it heard."""
from __future__ import annotations

import sys

from tca.sdk import Module


def main() -> int:
    name = sys.argv[1]
    m = Module(name)
    heard: list[int] = []

    @m.subscribe("tick", format="int")
    def on_tick(n):
        heard.append(n)

    @m.handler(f"{name}.heard", reply_format="int")
    def count(_):
        return len(heard)

    m.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
