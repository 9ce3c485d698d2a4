"""A picture of the viewer for run reports: the rover and Hero runs embed one."""
from __future__ import annotations

import logging
from pathlib import Path

from .screenshot import full_name

__all__ = ["snapshot_view", "full_name"]

log = logging.getLogger("tca.view")


def snapshot_view(address: str, path: str | Path, *, db: str | None = None, width: int = 1400,
                  height: int = 900) -> Path | None:
    """Serve the viewer against central at ``address`` on a free loopback port and stop after
    two PNGs: at ``path`` the top ``width`` x ``height`` of the page, readable (ended task trees
    collapsed, as the page shows them), and the whole page beside it (``view.png`` ->
    ``view-full.png``, :func:`full_name`). Returns ``path``, or None (and logs why) if no
    browser is installed or the capture fails: a report is still written without it."""
    from tca.tools.procs import free_port

    from .screenshot import missing, screenshot
    from .server import serve

    why = missing()
    if why is not None:
        log.warning("no viewer screenshot: %s", why)
        return None
    server = serve(address, port=free_port(), db=db, background=True)
    try:
        return Path(screenshot(server.url, path, width=width, height=height, full_page=False,
                               full_path=full_name(path)))
    except Exception as e:  # a report must not fail for its picture
        log.warning("no viewer screenshot: %s", e)
        return None
    finally:
        server.close()
