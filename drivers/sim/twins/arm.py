"""The arm twin: streams joint trajectories on the sim clock, with latency, tracking error,
protective stops and link drops to inject."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from drivers.errors import (
    ConnectionLost,
    DeviceTimeout,
    DriverConfigError,
    LimitExceeded,
    ProtectiveStop,
)
from drivers.interfaces import (
    ArmDriver,
    ArmLimits,
    ArmStatus,
    ExecutionResult,
    JointState,
    StopCounter,
    check_trajectory,
)
from drivers.sim.twins.lifecycle import SimLink
from drivers.sim.world import SimWorld
from motion.types import JointTrajectory

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SimArmConfig:
    limits: ArmLimits = field(default_factory=ArmLimits)
    #: Measured joints lag the streamed command by this much.
    latency_s: float = 0.0
    #: Standard deviation of the Gaussian error on measured joints.
    tracking_error_rad: float = 0.0
    #: Raise a protective stop when the sim clock reaches this time.
    protective_stop_at_s: float | None = None
    #: Wall-clock margin on top of the trajectory's duration before `execute` gives up.
    timeout_margin_s: float = 2.0
    timeout_s: float = 1.0


class SimArm(SimLink, ArmDriver):
    link_name = "sim arm"

    def __init__(
        self,
        config: SimArmConfig,
        world: SimWorld,
        rng: np.random.Generator | None = None,
    ) -> None:
        n = world.arm_state.q_rad.shape[0]
        lim = config.limits
        if not (len(lim.q_min_rad) == len(lim.q_max_rad) == len(lim.qd_max_rad_s) == n):
            raise DriverConfigError(f"SimArmConfig.limits must have {n} entries per joint")
        self.config = config
        self.world = world
        self._rng = rng if rng is not None else world.spawn_rng()
        self._pstop = False
        self._pstop_at_s = config.protective_stop_at_s
        self._stops = StopCounter()
        self._executing = False
        self._disconnect_at_sample: int | None = None

    # -- fault injection -----------------------------------------------------------------

    def inject_protective_stop(self, at_s: float) -> None:
        """Raise a protective stop when the sim clock reaches `at_s`."""
        self._pstop_at_s = at_s

    def inject_disconnect(self, after_samples: int = 0) -> None:
        """Drop the link after streaming `after_samples` samples of the next trajectory."""
        if after_samples <= 0 and not self._executing:
            self._lost = True
        else:
            self._disconnect_at_sample = after_samples

    @property
    def n_joints(self) -> int:
        return int(self.world.arm_state.q_rad.shape[0])

    # -- commands ------------------------------------------------------------------------

    def joint_state(self, timeout_s: float | None = None) -> JointState:
        self._check_link()
        s = self.world.arm_state
        return JointState(s.q_rad, s.qd_rad_s, s.stamp_s)

    def _measured(self, q_rad: FloatArray) -> FloatArray:
        if self.config.tracking_error_rad <= 0.0:
            return q_rad.copy()
        noise = self._rng.normal(0.0, self.config.tracking_error_rad, q_rad.shape)
        return np.asarray(q_rad + noise, dtype=np.float64)

    @property
    def stop_generation(self) -> int:
        return self._stops.value

    def execute(
        self,
        trajectory: JointTrajectory,
        timeout_s: float | None = None,
        *,
        stop_generation: int | None = None,
    ) -> ExecutionResult:
        generation = self._stops.resolve(stop_generation)
        self._check_link()
        if self._pstop:
            raise ProtectiveStop("sim arm is in a protective stop: clear_fault() first")
        q_now = self.world.arm_state.q_rad
        try:
            check_trajectory(trajectory, self.config.limits, q_now)
        except LimitExceeded as err:
            log.error("sim arm: refused trajectory: %s", err)
            raise
        clock = self.world.clock
        period_s = trajectory.period_s
        lag = round(self.config.latency_s / period_s)
        budget_s = timeout_s
        if budget_s is None:
            budget_s = (
                clock.wall_timeout_s(trajectory.duration_s + self.config.latency_s)
                + self.config.timeout_margin_s
            )
        wall_deadline = time.monotonic() + budget_s
        sent: list[FloatArray] = []
        measured: list[FloatArray] = []
        stamps: list[float] = []

        def result(completed: bool, reason: str) -> ExecutionResult:
            return ExecutionResult.from_samples(
                trajectory, period_s, sent, measured, stamps, completed, reason
            )

        self._executing = True
        try:
            t0_s = clock.now_s()
            n = trajectory.n_samples
            # Past the last sample the arm keeps converging for `lag` more periods.
            for k in range(n + lag):
                clock.sleep_until_s(t0_s + k * period_s)
                now_s = clock.now_s()
                if self._pstop_at_s is not None and now_s >= self._pstop_at_s:
                    self._pstop = True
                    self._pstop_at_s = None
                    s = self.world.arm_state
                    self.world.set_arm_state(s.q_rad, np.zeros_like(s.q_rad), now_s)
                    log.error("sim arm: protective stop at t=%.3f s", now_s)
                    raise ProtectiveStop(
                        f"sim arm: protective stop at t={now_s:.3f} s after {len(sent)} of "
                        f"{n} samples",
                        executed=result(False, "protective_stop"),
                    )
                if (
                    self._disconnect_at_sample is not None
                    and len(sent) >= self._disconnect_at_sample
                ):
                    self._disconnect_at_sample = None
                    self._lost = True
                    raise ConnectionLost(
                        f"sim arm: link lost after {len(sent)} of {n} samples",
                        executed=result(False, "connection_lost"),
                    )
                if self._stops.stopped_since(generation):
                    s = self.world.arm_state
                    self.world.set_arm_state(s.q_rad, np.zeros_like(s.q_rad), now_s)
                    return result(False, "stopped")
                if time.monotonic() > wall_deadline:
                    raise DeviceTimeout(
                        f"sim arm: trajectory {trajectory.label!r} overran its "
                        f"{budget_s:.3g} s budget",
                        executed=result(False, "timeout"),
                    )
                if k < n:
                    sent.append(trajectory.q_rad[k].copy())
                j = min(max(0, k - lag), n - 1)
                q_meas = self._measured(trajectory.q_rad[j])
                qd_meas = (
                    trajectory.qd_rad_s[j] if k - lag < n - 1 else np.zeros(trajectory.n_joints)
                )
                self.world.set_arm_state(q_meas, qd_meas, now_s)
                if k < n:
                    measured.append(q_meas)
                    stamps.append(now_s)
            s = self.world.arm_state
            self.world.set_arm_state(s.q_rad, np.zeros_like(s.q_rad), clock.now_s())
            return result(True, "")
        finally:
            self._executing = False

    def stop(self) -> bool:
        self._stops.bump()
        if not self._executing:
            s = self.world.arm_state
            self.world.set_arm_state(s.q_rad, np.zeros_like(s.q_rad), self.world.clock.now_s())
        return self.is_connected

    def status(self) -> ArmStatus:
        return ArmStatus(
            connected=self.is_connected,
            protective_stop=self._pstop,
            executing=self._executing,
            message="protective stop" if self._pstop else "",
        )

    def clear_fault(self) -> None:
        self._check_link()
        self._pstop = False
