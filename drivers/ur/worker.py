"""The ur_rtde worker process: `URLink` behind two pipes (commands, and state queries served
by a thread so they answer while a trajectory streams)."""

from __future__ import annotations

import logging
import os
import threading
from multiprocessing.connection import Connection
from typing import Any

from drivers.errors import (
    ConnectionLost,
    DeviceFault,
    DeviceTimeout,
    DriverConfigError,
    LimitExceeded,
    NotConnected,
    ProtectiveStop,
)
from drivers.ur.config import URArmConfig
from drivers.ur.link import URLink
from rebar_common.errors import DriverError

WORKER_ERRORS: dict[str, type[DriverError]] = {
    cls.__name__: cls
    for cls in (
        ConnectionLost,
        DeviceFault,
        DeviceTimeout,
        DriverConfigError,
        LimitExceeded,
        NotConnected,
        ProtectiveStop,
    )
}


#: Read-only calls, answered on the worker's second pipe even while a trajectory streams.
STATE_METHODS = frozenset({"joint_state", "safety_mode", "robot_mode", "status"})


def serve_calls(conn: Connection, link: URLink, allowed: frozenset[str] | None) -> None:
    """Answer `(method, args)` requests on `conn` until it closes or `close` is asked."""
    while True:
        try:
            method, args, kwargs = conn.recv()
        except (EOFError, OSError):
            return
        if method == "close":
            method = "close_for_exit"  # the worker exits right after: see close_for_exit
        try:
            if allowed is not None and method not in allowed:
                raise DriverConfigError(f"{method} is not a state query")
            value = getattr(link, method)(*args, **kwargs)
            reply: tuple[Any, ...] = ("ok", value, link.is_connected)
        except DriverError as err:
            executed = getattr(err, "executed", None)
            reply = ("err", type(err).__name__, str(err), executed, link.is_connected)
        except Exception as err:  # a library error must reach the parent, typed
            reply = ("err", "DeviceFault", f"{type(err).__name__}: {err}", None, False)
        try:
            conn.send(reply)
        except (OSError, ValueError):
            return
        if method == "close_for_exit":
            return


def worker_main(
    conn: Connection, state_conn: Connection, config: URArmConfig, stop_counter: Any
) -> None:
    """The worker process: commands on `conn`, state queries on `state_conn` (a thread)."""
    logging.basicConfig(level=logging.WARNING, format="ur-worker %(levelname)s %(message)s")
    link = URLink(config, stop_counter=stop_counter)
    threading.Thread(
        target=serve_calls, args=(state_conn, link, STATE_METHODS), daemon=True
    ).start()
    serve_calls(conn, link, None)
    # os._exit: the ur_rtde destructors of a lost link can crash (see URLink._bury); the
    # kernel closes the sockets just as well.
    os._exit(0)
