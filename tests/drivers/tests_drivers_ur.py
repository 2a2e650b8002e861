"""Helpers for the UR driver tests: the controller emulator in a child process.

ur_rtde 1.6.5 connects to fixed ports (30004, 29999, 30003), so each emulator gets its own
loopback address (127.x.y.z, all local on Linux) instead of its own ports; tests skip when
no address has those ports free or ur_rtde is not importable.
"""

from __future__ import annotations

import importlib.util
import os
import random
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from drivers.sim.ursim import URSimProcess
from drivers.ur import URArm, URArmConfig

UR_PORTS = (30004, 29999, 30003)
#: Bound on waits that only catch a hang (an event that never comes); never a timing check.
HANG_S = 10.0
#: pytest-timeout bound for a test that drives an emulator: a hang fails, a slow run does not.
TEST_TIMEOUT_S = 120
HAVE_UR_RTDE = all(
    importlib.util.find_spec(m) is not None for m in ("rtde_control", "rtde_receive")
)


def ports_free(host: str, ports: tuple[int, ...] = UR_PORTS) -> bool:
    for port in ports:
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError:
                return False
    return True


def free_loopback_host(rng: random.Random | None = None) -> str:
    """A loopback address on which the UR ports are free, or skip the test."""
    rng = rng or random.SystemRandom()
    for _ in range(20):
        host = f"127.{rng.randint(100, 250)}.{rng.randint(0, 255)}.{rng.randint(2, 254)}"
        if ports_free(host):
            return host
    pytest.skip("no loopback address with the UR ports 30004/29999/30003 free")


def fast_config(host: str, **overrides: Any) -> URArmConfig:
    """Driver settings for the emulator: short timeouts so fault tests stay quick."""
    params: dict[str, Any] = {
        "host": host,
        "connect_timeout_s": 1.0,
        "reconnect_attempts": 1,
        "reconnect_backoff_s": 0.1,
        "stale_timeout_s": 0.2,
        "clear_fault_timeout_s": 3.0,
    }
    params.update(overrides)
    return URArmConfig(**params)


@contextmanager
def ursim(pstop_unlock_delay_s: float = 0.0) -> Iterator[URSimProcess]:
    if not HAVE_UR_RTDE:
        pytest.skip("ur_rtde is not installed")
    sim = URSimProcess(host=free_loopback_host(), pstop_unlock_delay_s=pstop_unlock_delay_s)
    try:
        yield sim
    finally:
        sim.close()


@contextmanager
def ur_arm(
    pstop_unlock_delay_s: float = 0.0, **overrides: Any
) -> Iterator[tuple[URArm, URSimProcess]]:
    """A connected URArm talking to a fresh emulator; both torn down afterwards."""
    with ursim(pstop_unlock_delay_s) as sim:
        arm = URArm(fast_config(sim.host, **overrides))
        arm.connect()
        try:
            yield arm, sim
        finally:
            arm.close()


@contextmanager
def hardware_arm() -> Iterator[URArm]:
    """A URArm on the real controller at $REBAR_UR_HOST (the arm will move: stand clear)."""
    host = os.environ.get("REBAR_UR_HOST")
    if not host:
        pytest.skip("set REBAR_UR_HOST to a real UR controller's address")
    arm = URArm(URArmConfig(host=host))
    arm.connect()
    try:
        yield arm
    finally:
        arm.stop()
        arm.close()
