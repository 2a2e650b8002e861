"""Small helpers for the driver tests (a module name no other test folder uses)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.interfaces import BaseDriver, BaseLimits, RGBDCamera, TyingTool
from perception.frames import CameraIntrinsics, RGBDFrame


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes; every test wait is bounded.

    For state that only a foreign thread changes and that has no event to wait on (frames
    arriving over zenoh); the sleep paces the poll, it orders nothing.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


LIMITS = BaseLimits(v_max_mps=0.5, omega_max_rad_s=1.0, accel_max_mps2=2.0, alpha_max_rad_s2=4.0)
WATCHDOG_S = 0.2


@dataclass
class BaseHarness:
    driver: BaseDriver
    advance: Callable[[float], None]
    disconnect: Callable[[], None]
    estop: Callable[[], None]
    kind: str


@dataclass
class ToolHarness:
    driver: TyingTool
    inject_jam: Callable[[], None]
    inject_no_wire: Callable[[], None]
    reload_wire: Callable[[], None]
    inject_hang: Callable[[], None]
    disconnect: Callable[[], None]
    kind: str
    #: Set on the device side while a tie cycle runs.
    cycle_running: threading.Event
    #: Tie cycles a stop interrupted, counted on the device side.
    aborts: Callable[[], int]


def free_tcp_endpoint() -> str:
    """A zenoh endpoint on a loopback port that was free a moment ago."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def small_intrinsics() -> CameraIntrinsics:
    return CameraIntrinsics(fx=120.0, fy=120.0, cx=40.0, cy=30.0, width=80, height=60)


def synthetic_frame(stamp_s: float = 0.0, depth_m: float = 1.2) -> RGBDFrame:
    """A small RGB-D frame with structure in both channels (for codecs and fakes)."""
    k = small_intrinsics()
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    color = np.stack([u * 3 % 256, v * 4 % 256, (u + v) % 256], axis=2).astype(np.uint8)
    depth = (depth_m + 0.001 * u + 0.002 * v).astype(np.float32)
    depth[:3, :3] = 0.0  # a few invalid pixels
    return RGBDFrame(color=color, depth_m=depth, intrinsics=k, stamp_s=stamp_s)


def look_forward_T(x_m: float = 0.0, z_m: float = 0.5) -> npt.NDArray[np.float64]:
    """base_T_cam of a camera looking along base +x (camera z forward, y down)."""
    T = np.eye(4)
    T[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    T[0, 3], T[2, 3] = x_m, z_m
    return T


@dataclass
class CameraHarness:
    driver: RGBDCamera
    #: Make one new frame available now (and wait, bounded, until the driver has it).
    feed: Callable[[], None]
    #: Let time pass without new frames.
    stall: Callable[[float], None]
    kind: str
