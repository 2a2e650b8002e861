"""The tying-tool twin: tie cycles on the sim clock, wire spool, jams, hangs and stops."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.errors import DriverConfigError
from drivers.interfaces import StopCounter, TieResult, TieStatus, ToolStatus, TyingTool
from drivers.sim.twins.lifecycle import SimLink
from drivers.sim.world import SimWorld

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SimToolConfig:
    cycle_time_s: float = 1.2
    #: Time into a cycle at which a jam or a missing wire is detected.
    fault_detect_s: float = 0.4
    tie_timeout_s: float = 5.0
    wire_capacity: int = 300
    timeout_s: float = 1.0
    #: A running cycle checks for `stop()` this often (sim time), like the tool's controller.
    control_period_s: float = 0.008


class SimTool(SimLink, TyingTool):
    link_name = "sim tool"

    def __init__(self, config: SimToolConfig, world: SimWorld) -> None:
        if not config.control_period_s > 0:
            raise DriverConfigError("SimToolConfig.control_period_s must be positive")
        self.config = config
        self.world = world
        self._fault: str | None = None
        self._jam_next = False
        self._hang_next = False
        self._busy = False
        self.wire_left = config.wire_capacity
        self.ties_done = 0
        self.world_T_flange_at_ties: list[FloatArray] = []
        # A stop bumps the generation; a cycle aborts when it changed since the cycle began,
        # so a stop can never be lost between the check and the wait. The event only wakes
        # a wall-clock wait early.
        self._stops = StopCounter()
        self._stop_wake = threading.Event()
        self._aborted_ties = 0
        self._last_status: TieStatus | None = None
        #: Set while a cycle runs (tests wait on it rather than polling `busy`).
        self.cycle_running = threading.Event()

    @property
    def stop_count(self) -> int:
        """How many times `stop()` was called (read-only, for tests and diagnostics)."""
        return self._stops.value

    @property
    def aborted_ties(self) -> int:
        """How many tie cycles `stop()` interrupted."""
        return self._aborted_ties

    @property
    def last_tie_status(self) -> TieStatus | None:
        """The status of the last `tie()` that started a cycle (None before the first)."""
        return self._last_status

    @property
    def busy(self) -> bool:
        """A cycle is running (read without the link checks of `status()`)."""
        return self._busy

    def inject_jam(self) -> None:
        """The next tie jams."""
        self._jam_next = True

    def inject_no_wire(self) -> None:
        self.wire_left = 0

    def inject_hang(self) -> None:
        """The next tie never reports completion (the host sees a timeout)."""
        self._hang_next = True

    def reload_wire(self) -> None:
        self.wire_left = self.config.wire_capacity
        if self._fault == "no_wire":
            self._fault = None

    def _run_for_s(self, duration_s: float, generation: int) -> bool:
        """Let the cycle run `duration_s` of sim time; False as soon as a stop came."""
        clock = self.world.clock
        end_s = clock.now_s() + duration_s
        while True:
            if self._stops.stopped_since(generation):
                return False
            remaining_s = end_s - clock.now_s()
            if remaining_s <= 0.0:
                return True
            step_s = min(remaining_s, self.config.control_period_s)
            if clock.is_virtual:
                clock.advance_s(step_s)
            else:
                self._stop_wake.wait(clock.wall_timeout_s(step_s))

    @property
    def stop_generation(self) -> int:
        return self._stops.value

    @property
    def nominal_cycle_s(self) -> float:
        return self.config.cycle_time_s

    def tie(
        self, timeout_s: float | None = None, *, stop_generation: int | None = None
    ) -> TieResult:
        generation = self._stops.resolve(stop_generation)
        self._check_link()
        timeout = self.config.tie_timeout_s if timeout_s is None else timeout_s
        if self._fault is not None:
            status = TieStatus.NO_WIRE if self._fault == "no_wire" else TieStatus.JAM
            return TieResult(status, 0.0, f"tool faulted ({self._fault}) before the tie")
        with self._stops.lock:
            if self._stops.stopped_since(generation):
                # The point of command: a stop since the caller's last check wins.
                log.warning("sim tool: tie refused, a stop came before the trigger")
                self._last_status = TieStatus.ABORTED
                return TieResult(TieStatus.ABORTED, 0.0, "stopped before the trigger")
            self._stop_wake.clear()
        self._busy = True
        self.cycle_running.set()
        t0_s = self.world.clock.now_s()
        try:
            result = self._cycle(timeout, generation)
        finally:
            self._busy = False
            self.cycle_running.clear()
        if result is None:
            self._aborted_ties += 1
            elapsed_s = self.world.clock.now_s() - t0_s
            log.warning("sim tool: tie aborted by stop after %.3f s", elapsed_s)
            result = TieResult(TieStatus.ABORTED, elapsed_s, "stopped during the cycle")
        self._last_status = result.status
        return result

    def _cycle(self, timeout: float, generation: int) -> TieResult | None:
        """One cycle's outcome, or None when a stop interrupted it (nothing latched)."""
        if self._hang_next:
            self._hang_next = False
            if not self._run_for_s(timeout, generation):
                return None
            return TieResult(TieStatus.TIMEOUT, timeout, "no completion within the timeout")
        if self.wire_left <= 0:
            if not self._run_for_s(self.config.fault_detect_s, generation):
                return None
            self._fault = "no_wire"
            return TieResult(TieStatus.NO_WIRE, self.config.fault_detect_s, "wire spool empty")
        if self._jam_next:
            if not self._run_for_s(self.config.fault_detect_s, generation):
                return None  # stopped before the jam happened: the next tie still jams
            self._jam_next = False
            self._fault = "jam"
            self.wire_left -= 1
            return TieResult(TieStatus.JAM, self.config.fault_detect_s, "wire jammed")
        if self.config.cycle_time_s > timeout:
            if not self._run_for_s(timeout, generation):
                return None
            return TieResult(TieStatus.TIMEOUT, timeout, "cycle longer than the timeout")
        if not self._run_for_s(self.config.cycle_time_s, generation):
            return None
        self.wire_left -= 1
        self.ties_done += 1
        # Where the tool was when the wire went round: the ground truth a test checks
        # "never tied twice" against, independent of what the cell believes (a world
        # without arm kinematics, as in the tool's own tests, has nothing to record).
        if self.world.base_T_flange_fn is not None:
            self.world_T_flange_at_ties.append(self.world.world_T_flange())
        return TieResult(TieStatus.OK, self.config.cycle_time_s)

    def stop(self) -> bool:
        with self._stops.lock:
            self._stops.bump()
            self._stop_wake.set()
        return self.is_connected

    def status(self, timeout_s: float | None = None) -> ToolStatus:
        self._check_link()
        return ToolStatus(
            connected=True,
            ready=self._fault is None and not self._busy,
            busy=self._busy,
            wire_ok=self.wire_left > 0,
            fault=self._fault,
            ties_done=self.ties_done,
        )

    def clear_fault(self) -> None:
        self._check_link()
        # A missing wire is not cleared by a reset: the spool has to be reloaded.
        if self._fault == "jam":
            self._fault = None
