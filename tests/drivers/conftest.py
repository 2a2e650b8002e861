"""Fixtures shared by the driver tests: one harness per implementation of each interface.

A harness bundles the driver with the levers a test needs on the device side (advance
time, inject a fault, pull the cable), so one contract suite runs unchanged against the sim
twin and against the real serial driver talking to its pty emulator.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

# The suite runs with --import-mode=importlib, which does not put test folders on sys.path;
# the shared helpers live in a module with a name no other folder uses.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from tests_drivers_helpers import LIMITS, WATCHDOG_S, BaseHarness, ToolHarness

from drivers.chassis import SerialBase, SerialBaseConfig
from drivers.interfaces import BaseDriver, BaseLimits
from drivers.sim.clock import SimClock
from drivers.sim.serial_devices import BaseControllerEmulator, ToolEmulator
from drivers.sim.twins import SimBase, SimBaseConfig, SimTool, SimToolConfig
from drivers.sim.world import SimWorld
from drivers.tool import SerialTool, SerialToolConfig


@pytest.fixture
def world() -> SimWorld:
    return SimWorld(clock=SimClock(time_scale=0.0), rng=np.random.default_rng(7))


def _sim_base(world: SimWorld, limits: BaseLimits) -> BaseHarness:
    drv = SimBase(SimBaseConfig(limits=limits, watchdog_timeout_s=WATCHDOG_S), world)
    return BaseHarness(drv, world.clock.advance_s, drv.inject_disconnect, drv.inject_estop, "sim")


@pytest.fixture(params=["sim", "serial"])
def base_factory(
    request: pytest.FixtureRequest, world: SimWorld
) -> Iterator[Callable[[BaseLimits], BaseHarness]]:
    """Makes an unconnected base harness with the given driver limits."""
    emulators: list[BaseControllerEmulator] = []
    drivers: list[BaseDriver] = []

    def make(limits: BaseLimits = LIMITS) -> BaseHarness:
        if request.param == "sim":
            h = _sim_base(world, limits)
        else:
            emu = BaseControllerEmulator(limits=limits, watchdog_timeout_s=WATCHDOG_S).start()
            emulators.append(emu)
            from drivers.protocol import base_protocol as bp

            drv = SerialBase(SerialBaseConfig(port=emu.port, limits=limits, reply_timeout_s=0.2))
            h = BaseHarness(
                drv,
                time.sleep,
                emu.disconnect,
                lambda: emu.inject_fault(bp.FAULT_ESTOP),
                "serial",
            )
        drivers.append(h.driver)
        return h

    yield make
    for d in drivers:
        d.close()
    for e in emulators:
        e.stop()


@pytest.fixture
def base(base_factory: Callable[[BaseLimits], BaseHarness]) -> Iterator[BaseHarness]:
    h = base_factory(LIMITS)
    h.driver.connect()
    yield h


@pytest.fixture(params=["sim", "serial"])
def tool(request: pytest.FixtureRequest) -> Iterator[ToolHarness]:
    if request.param == "sim":
        # 10x real time rather than virtual: a tie must really be running while another
        # thread stops it (a virtual clock finishes the cycle before the stop can land).
        world = SimWorld(clock=SimClock(time_scale=10.0), rng=np.random.default_rng(7))
        sim = SimTool(SimToolConfig(cycle_time_s=1.0, tie_timeout_s=3.0), world)
        h = ToolHarness(
            sim,
            sim.inject_jam,
            sim.inject_no_wire,
            sim.reload_wire,
            sim.inject_hang,
            sim.inject_disconnect,
            "sim",
            sim.cycle_running,
            lambda: sim.aborted_ties,
        )
        sim.connect()
        yield h
        sim.close()
        return
    emu = ToolEmulator(cycle_time_s=0.08, fault_detect_s=0.03).start()
    drv = SerialTool(
        SerialToolConfig(port=emu.port, reply_timeout_s=0.2, tie_timeout_s=1.0, status_poll_s=0.1)
    )
    h = ToolHarness(
        drv,
        emu.inject_jam,
        emu.inject_no_wire,
        emu.reload_wire,
        emu.inject_hang,
        emu.disconnect,
        "serial",
        emu.cycle_running,
        lambda: emu.aborts,
    )
    drv.connect()
    yield h
    drv.close()
    emu.stop()
