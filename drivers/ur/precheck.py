"""The bounded connect pre-check, and the socket helpers it shares with the dashboard client.

Plain Python sockets with one deadline, so no ur_rtde call (which holds the GIL and blocks
without limit against a silent host) runs before the controller has answered.
"""

from __future__ import annotations

import socket
import struct
import time

from drivers.errors import ConnectionLost, DeviceFault, DeviceTimeout


def remaining_s(deadline_s: float) -> float:
    return max(deadline_s - time.monotonic(), 0.001)


def open_socket(host: str, port: int, what: str, deadline_s: float) -> socket.socket:
    try:
        return socket.create_connection((host, port), timeout=remaining_s(deadline_s))
    except TimeoutError:
        raise DeviceTimeout(f"UR {what} at {host}:{port}: no TCP connection in time") from None
    except ConnectionRefusedError:
        raise ConnectionLost(f"UR {what} at {host}:{port}: connection refused") from None
    except OSError as err:
        raise ConnectionLost(f"UR {what} at {host}:{port}: {err}") from None


def read_line(sock: socket.socket, deadline_s: float, what: str) -> str:
    buf = b""
    while b"\n" not in buf:
        sock.settimeout(remaining_s(deadline_s))
        try:
            chunk = sock.recv(4096)
        except TimeoutError:
            raise DeviceTimeout(f"UR {what}: no answer in time") from None
        except OSError as err:
            raise ConnectionLost(f"UR {what}: {err}") from None
        if not chunk:
            raise ConnectionLost(f"UR {what}: the controller closed the connection")
        buf += chunk
        if time.monotonic() > deadline_s:
            raise DeviceTimeout(f"UR {what}: no complete answer in time")
    return buf.split(b"\n", 1)[0].decode("utf-8", "replace").strip()


def precheck(host: str, rtde_port: int, dashboard_port: int, timeout_s: float) -> str:
    """Check that the dashboard greets and RTDE answers a version request, within `timeout_s`.

    Returns the dashboard's welcome line. Raises `DeviceTimeout` for a silent or slow host,
    `ConnectionLost` for a refused or reset connection, `DeviceFault` for a wrong answer.
    """
    deadline = time.monotonic() + timeout_s
    with open_socket(host, dashboard_port, "dashboard", deadline) as sock:
        welcome = read_line(sock, deadline, f"dashboard at {host}:{dashboard_port}")
    if "dashboard" not in welcome.lower():
        raise DeviceFault(f"UR dashboard at {host}:{dashboard_port} greeted with {welcome!r}")
    with open_socket(host, rtde_port, "RTDE", deadline) as sock:
        # RTDE_REQUEST_PROTOCOL_VERSION ('V') for protocol 2; the answer is 'V' + accepted.
        sock.sendall(struct.pack(">HBH", 5, ord("V"), 2))
        reply = b""
        while len(reply) < 4:
            sock.settimeout(remaining_s(deadline))
            try:
                chunk = sock.recv(4 - len(reply))
            except TimeoutError:
                raise DeviceTimeout(
                    f"UR RTDE at {host}:{rtde_port}: no protocol-version answer within "
                    f"{timeout_s} s"
                ) from None
            except OSError as err:
                raise ConnectionLost(f"UR RTDE at {host}:{rtde_port}: {err}") from None
            if not chunk:
                raise ConnectionLost(f"UR RTDE at {host}:{rtde_port}: closed the connection")
            reply += chunk
        _, kind, accepted = struct.unpack(">HBB", reply)
        if kind != ord("V") or accepted != 1:
            raise DeviceFault(f"UR RTDE at {host}:{rtde_port}: protocol 2 refused ({reply!r})")
    return welcome
