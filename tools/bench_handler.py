"""The handler side of `tca bench route`: a module that echoes, and a raw zenoh
queryable in the same process for the baseline. Run: python -m tca.tools.bench_handler."""
from __future__ import annotations

import sys

from tca.sdk import Module

FORMAT = "{int, [double:6]}"   # 52 bytes of body


def main() -> int:
    m = Module("bench-handler", capacity=64)

    @m.handler("bench.echo", format=FORMAT, reply_format=FORMAT, inline=True)
    def echo(data):  # noqa: ANN001
        return data

    @m.handler("bench.echo_threaded", format=FORMAT, reply_format=FORMAT)
    def echo_threaded(data):  # noqa: ANN001
        return data

    m.connect()

    def raw(q):  # noqa: ANN001
        q.reply(q.key_expr, q.payload)
        q.drop()

    import zenoh

    # The baseline replies on zenoh's own thread, like the module's inline handler.
    m.session.declare_queryable("bench/raw", zenoh.handlers.Callback(raw, indirect=False))
    m.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
