"""A handler module: `add` sums, `slow` sleeps, `boom` raises, `note` records informs."""
from __future__ import annotations

import sys
import time

from tca.sdk import Module


def main() -> int:
    name = sys.argv[1] if len(sys.argv) > 1 else "adder"
    capacity = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    m = Module(name, capacity=capacity)
    m.define_format("Pair", "{a: int, b: int}")
    notes: list[str] = []

    @m.handler("add", format="Pair", reply_format="int")
    def add(p):
        return p["a"] + p["b"]

    @m.handler("slow", format="double", reply_format="double")
    def slow(seconds):
        time.sleep(seconds)
        return seconds

    @m.handler("boom", format="string", reply_format="string")
    def boom(text):
        raise ValueError(f"cannot handle {text!r}")

    @m.handler("note", cls="inform", format="string")
    def note(text):
        notes.append(text)

    @m.handler("notes", reply_format="<string:1>".replace("<string:1>", "{int, <string:1>}"))
    def get_notes(_):
        return (len(notes), list(notes))

    @m.handler("bad_reply", reply_format="int")
    def bad_reply(_):
        return "not an int"

    m.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
