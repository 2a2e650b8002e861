"""A zenoh router as a Python session in router mode (where `zenohd` is not installed).

`rebar-cell site router --listen tcp/0.0.0.0:7447 [--config router.json5]`: the site's
router between the cells (peers) and the coordinator (a client). With a zenoh config file
(TLS, ACL: deploy/zenoh/site-router-tls-acl.json5) the listen endpoints given override the
file's.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from types import FrameType

import zenoh

from cell.service import session_config

log = logging.getLogger(__name__)


def open_router(
    listen: list[str], connect: list[str], config_file: Path | None = None
) -> zenoh.Session:
    conf = session_config("router", listen or None, connect or None, config_file=config_file)
    return zenoh.open(conf)


def run_router(listen: list[str], connect: list[str], config_file: Path | None = None) -> None:
    """Serve until SIGINT or SIGTERM."""
    stop = threading.Event()

    def on_signal(_sig: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    session = open_router(listen, connect, config_file)
    log.info("zenoh router up on %s", ", ".join(listen) or "its config's endpoints")
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped
