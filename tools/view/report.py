"""A picture of the viewer for run reports: the rover and Hero runs embed one."""
from __future__ import annotations

import logging
from pathlib import Path

__all__ = ["snapshot_view"]

log = logging.getLogger("tca.view")


def snapshot_view(address: str, path: str | Path, *, db: str | None = None) -> Path | None:
    """Serve the viewer against central at ``address`` on a free loopback port, save a
    full-page PNG of it at ``path`` and stop. Returns None (and logs why) if no browser is
    installed or the capture fails: a report is still written without it."""
    from tools.procs import free_port

    from .screenshot import missing, screenshot
    from .server import serve

    why = missing()
    if why is not None:
        log.warning("no viewer screenshot: %s", why)
        return None
    server = serve(address, port=free_port(), db=db, background=True)
    try:
        return Path(screenshot(server.url, path))
    except Exception as e:  # a report must not fail for its picture
        log.warning("no viewer screenshot: %s", e)
        return None
    finally:
        server.close()
