"""The dashboard server's line protocol (recovery from a protective stop), bounded by socket
timeouts rather than ur_rtde's DashboardClient."""

from __future__ import annotations

import socket
import threading
import time

from drivers.errors import ConnectionLost, DeviceTimeout
from drivers.ur.precheck import open_socket, read_line


class DashboardLink:
    """The dashboard server's line protocol, every exchange bounded by `timeout_s`."""

    def __init__(self, host: str, port: int, timeout_s: float) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()

    def _connect(self) -> socket.socket:
        deadline = time.monotonic() + self.timeout_s
        sock = open_socket(self.host, self.port, "dashboard", deadline)
        read_line(sock, deadline, "dashboard welcome")
        return sock

    def command(self, line: str) -> str:
        with self._lock:
            for attempt in (0, 1):
                if self._sock is None:
                    self._sock = self._connect()
                try:
                    self._sock.sendall(line.encode() + b"\n")
                    return read_line(
                        self._sock, time.monotonic() + self.timeout_s, f"dashboard {line!r}"
                    )
                except (ConnectionLost, OSError):
                    # The dashboard drops idle clients; one fresh connection is worth a try.
                    self.close_locked()
                    if attempt == 1:
                        raise
                except DeviceTimeout:
                    self.close_locked()
                    raise
        raise ConnectionLost(f"dashboard {line!r}: no answer")  # pragma: no cover

    def close_locked(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None

    def close(self) -> None:
        with self._lock:
            self.close_locked()
