"""Simulated twins of the arm, mobile base, tying tool and RGB-D camera.

All of them live in one `SimWorld` and run on its clock, so with `time_scale=0` a whole
job runs as fast as the CPU allows and stays deterministic for a given seed. They honour
the same contracts as the real drivers (limits, timeouts, typed errors), and each has
`inject_*` hooks for fault tests.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from drivers.errors import (
    ConnectionLost,
    DeviceFault,
    DeviceTimeout,
    DriverConfigError,
    LimitExceeded,
    NoFrame,
    NotConnected,
    ProtectiveStop,
    StaleFrame,
)
from drivers.interfaces import (
    ArmDriver,
    ArmLimits,
    ArmStatus,
    BaseDriver,
    BaseLimits,
    BaseStatus,
    CameraStats,
    ExecutionResult,
    JointState,
    Odometry,
    RGBDCamera,
    TieResult,
    TieStatus,
    ToolStatus,
    TyingTool,
    VelocityCommand,
    check_trajectory,
    clamp_symmetric,
)
from drivers.sim.world import FlangePoseFn, SimWorld
from motion.types import JointTrajectory
from perception.frames import CameraIntrinsics, RGBDFrame
from rebar_common.se3 import planar_from_T, planar_T, wrap_angle

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
#: Renders the scene: (world_T_cam 4x4, stamp_s) -> RGBDFrame.
RenderFn = Callable[[FloatArray, float], RGBDFrame]


# ============================================================================================
# Arm
# ============================================================================================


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


class SimArm(ArmDriver):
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
        self._connected = False
        self._pstop = False
        self._pstop_at_s = config.protective_stop_at_s
        self._stop_requested = threading.Event()
        self._executing = False
        self._disconnect_at_sample: int | None = None
        self._lost = False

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

    # -- lifecycle -----------------------------------------------------------------------

    def connect(self) -> None:
        self._connected = True
        self._lost = False

    def close(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected and not self._lost

    def _check_link(self) -> None:
        if not self._connected:
            raise NotConnected("sim arm: not connected (call connect() first)")
        if self._lost:
            raise ConnectionLost("sim arm: link lost")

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

    def execute(
        self, trajectory: JointTrajectory, timeout_s: float | None = None
    ) -> ExecutionResult:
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
            shape = (0, trajectory.n_joints)
            return ExecutionResult(
                label=trajectory.label,
                period_s=period_s,
                n_planned=trajectory.n_samples,
                q_sent_rad=np.array(sent) if sent else np.zeros(shape),
                q_measured_rad=np.array(measured) if measured else np.zeros(shape),
                stamps_s=np.array(stamps, dtype=np.float64),
                completed=completed,
                reason=reason,
            )

        self._stop_requested.clear()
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
                if self._stop_requested.is_set():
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
        self._stop_requested.set()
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


# ============================================================================================
# Mobile base
# ============================================================================================


@dataclass(frozen=True)
class UnicycleNoise:
    """Odometry error model: scale errors, a yaw drift rate and white velocity noise."""

    v_scale_error: float = 0.0
    omega_scale_error: float = 0.0
    yaw_drift_radps: float = 0.0
    v_noise_mps: float = 0.0
    omega_noise_radps: float = 0.0


class UnicycleModel:
    """Unicycle kinematics with rate-limited velocities, a command watchdog and odometry.

    Integrated lazily: `advance_to(t)` brings the state to time `t`. When no command arrived
    for `watchdog_timeout_s`, the target twist drops to zero (the base decelerates at its
    limits and stops by itself) and `watchdog_tripped` is set until the next command.
    """

    def __init__(
        self,
        limits: BaseLimits,
        watchdog_timeout_s: float,
        t0_s: float,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        noise: UnicycleNoise | None = None,
        rng: np.random.Generator | None = None,
        step_s: float = 0.005,
    ) -> None:
        self.limits = limits
        self.watchdog_timeout_s = watchdog_timeout_s
        self.noise = noise or UnicycleNoise()
        self._rng = rng
        self.step_s = step_s
        self.x_m, self.y_m, self.yaw_rad = pose
        self.v_mps = 0.0
        self.omega_radps = 0.0
        self.odom_x_m = self.odom_y_m = self.odom_yaw_rad = 0.0
        self.odom_v_mps = self.odom_omega_radps = 0.0
        self.target_v_mps = 0.0
        self.target_omega_radps = 0.0
        self.t_s = t0_s
        self.last_command_s = t0_s
        self.watchdog_tripped = False
        self.lock = threading.RLock()

    def command(self, v_mps: float, omega_radps: float, t_s: float) -> None:
        with self.lock:
            self.advance_to(t_s)
            self.target_v_mps = v_mps
            self.target_omega_radps = omega_radps
            self.last_command_s = t_s
            self.watchdog_tripped = False

    def stop(self, t_s: float) -> None:
        self.command(0.0, 0.0, t_s)

    def advance_to(self, t_s: float) -> None:
        with self.lock:
            if t_s <= self.t_s:
                return
            deadline_s = self.last_command_s + self.watchdog_timeout_s
            moving_target = self.target_v_mps != 0.0 or self.target_omega_radps != 0.0
            if moving_target and self.t_s < deadline_s <= t_s:
                self._integrate(deadline_s)
                self.target_v_mps = self.target_omega_radps = 0.0
                self.watchdog_tripped = True
                log.warning(
                    "base watchdog: no velocity command for %.3f s, stopping",
                    self.watchdog_timeout_s,
                )
            self._integrate(t_s)

    def _integrate(self, t_end_s: float) -> None:
        lim = self.limits
        nz = self.noise
        while self.t_s < t_end_s:
            dt = min(self.step_s, t_end_s - self.t_s)
            dv = self.target_v_mps - self.v_mps
            dw = self.target_omega_radps - self.omega_radps
            v0, w0 = self.v_mps, self.omega_radps
            self.v_mps += max(-lim.accel_max_mps2 * dt, min(lim.accel_max_mps2 * dt, dv))
            self.omega_radps += max(-lim.alpha_max_radps2 * dt, min(lim.alpha_max_radps2 * dt, dw))
            # Mean velocities over the step: exact under constant acceleration.
            v_mid, w_mid = 0.5 * (v0 + self.v_mps), 0.5 * (w0 + self.omega_radps)
            yaw_mid = self.yaw_rad + 0.5 * w_mid * dt
            self.x_m += v_mid * math.cos(yaw_mid) * dt
            self.y_m += v_mid * math.sin(yaw_mid) * dt
            self.yaw_rad = wrap_angle(self.yaw_rad + w_mid * dt)
            # Wheel odometry: what the encoders believe, with scale errors, drift and noise.
            ov = v_mid * (1.0 + nz.v_scale_error)
            ow = w_mid * (1.0 + nz.omega_scale_error) + nz.yaw_drift_radps
            if self._rng is not None and (nz.v_noise_mps > 0 or nz.omega_noise_radps > 0):
                ov += float(self._rng.normal(0.0, nz.v_noise_mps))
                ow += float(self._rng.normal(0.0, nz.omega_noise_radps))
            oyaw_mid = self.odom_yaw_rad + 0.5 * ow * dt
            self.odom_x_m += ov * math.cos(oyaw_mid) * dt
            self.odom_y_m += ov * math.sin(oyaw_mid) * dt
            self.odom_yaw_rad = wrap_angle(self.odom_yaw_rad + ow * dt)
            self.odom_v_mps, self.odom_omega_radps = ov, ow
            self.t_s += dt


@dataclass(frozen=True)
class SimBaseConfig:
    limits: BaseLimits = field(default_factory=BaseLimits)
    watchdog_timeout_s: float = 0.5
    noise: UnicycleNoise = field(default_factory=UnicycleNoise)
    timeout_s: float = 1.0


class SimBase(BaseDriver):
    """Holds the true base pose in the world; odometry drifts away from it."""

    def __init__(
        self, config: SimBaseConfig, world: SimWorld, rng: np.random.Generator | None = None
    ) -> None:
        self.config = config
        self.world = world
        x, y, yaw = planar_from_T(world.world_T_base)
        self._z_m = float(world.world_T_base[2, 3])
        self.model = UnicycleModel(
            config.limits,
            config.watchdog_timeout_s,
            world.clock.now_s(),
            pose=(x, y, yaw),
            noise=config.noise,
            rng=rng if rng is not None else world.spawn_rng(),
        )
        self._connected = False
        self._lost = False
        self._estop = False
        world.add_stepper(self._step)

    def _step(self, now_s: float) -> None:
        with self.model.lock:
            self.model.advance_to(now_s)
            T = planar_T(self.model.x_m, self.model.y_m, self.model.yaw_rad)
        # Keep the base's height above the world floor; the twin only moves in the plane.
        T[2, 3] = self._z_m
        self.world.set_world_T_base(T)

    def inject_disconnect(self) -> None:
        self._lost = True
        # The link dropped: the real base stops on its own through its watchdog.

    def inject_estop(self) -> None:
        self._estop = True
        self.model.stop(self.world.clock.now_s())

    @property
    def limits(self) -> BaseLimits:
        return self.config.limits

    @property
    def watchdog_timeout_s(self) -> float:
        return self.config.watchdog_timeout_s

    def connect(self) -> None:
        self._connected = True
        self._lost = False

    def close(self) -> None:
        if self._connected and not self._lost:
            self.stop()
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected and not self._lost

    def _check_link(self) -> None:
        if not self._connected:
            raise NotConnected("sim base: not connected (call connect() first)")
        if self._lost:
            raise ConnectionLost("sim base: link lost")

    def command_velocity(self, v_mps: float, omega_radps: float) -> VelocityCommand:
        self._check_link()
        lim = self.config.limits
        v, cv = clamp_symmetric("v_mps", v_mps, lim.v_max_mps, lim.strict, log)
        w, cw = clamp_symmetric("omega_radps", omega_radps, lim.omega_max_radps, lim.strict, log)
        if self._estop:
            raise DeviceFault("sim base: e-stop engaged: clear_faults() first")
        now_s = self.world.sync()
        self.model.command(v, w, now_s)
        self._step(now_s)
        return VelocityCommand(v, w, float(v_mps), float(omega_radps), cv or cw, now_s)

    def odometry(self, timeout_s: float | None = None) -> Odometry:
        self._check_link()
        now_s = self.world.sync()
        m = self.model
        with m.lock:
            return Odometry(
                m.odom_x_m, m.odom_y_m, m.odom_yaw_rad, m.odom_v_mps, m.odom_omega_radps, now_s
            )

    def stop(self) -> bool:
        now_s = self.world.sync()
        self.model.stop(now_s)
        return self.is_connected

    def status(self, timeout_s: float | None = None) -> BaseStatus:
        self._check_link()
        self.world.sync()
        m = self.model
        faults = (("watchdog",) if m.watchdog_tripped else ()) + (("estop",) if self._estop else ())
        return BaseStatus(
            connected=True,
            watchdog_tripped=m.watchdog_tripped,
            estop=self._estop,
            faults=faults,
            v_mps=m.v_mps,
            omega_radps=m.omega_radps,
        )

    def clear_faults(self) -> None:
        self._check_link()
        self._estop = False
        with self.model.lock:
            self.model.watchdog_tripped = False


# ============================================================================================
# Tying tool
# ============================================================================================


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


class SimTool(TyingTool):
    def __init__(self, config: SimToolConfig, world: SimWorld) -> None:
        if not config.control_period_s > 0:
            raise DriverConfigError("SimToolConfig.control_period_s must be positive")
        self.config = config
        self.world = world
        self._connected = False
        self._lost = False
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
        self._stop_lock = threading.Lock()
        self._stop_generation = 0
        self._stop_wake = threading.Event()
        self._stops = 0
        self._aborted_ties = 0
        self._last_status: TieStatus | None = None

    @property
    def stop_count(self) -> int:
        """How many times `stop()` was called (read-only, for tests and diagnostics)."""
        return self._stops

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

    def inject_disconnect(self) -> None:
        self._lost = True

    def reload_wire(self) -> None:
        self.wire_left = self.config.wire_capacity
        if self._fault == "no_wire":
            self._fault = None

    def connect(self) -> None:
        self._connected = True
        self._lost = False

    def close(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected and not self._lost

    def _check_link(self) -> None:
        if not self._connected:
            raise NotConnected("sim tool: not connected (call connect() first)")
        if self._lost:
            raise ConnectionLost("sim tool: link lost")

    def _run_for_s(self, duration_s: float, generation: int) -> bool:
        """Let the cycle run `duration_s` of sim time; False as soon as a stop came."""
        clock = self.world.clock
        end_s = clock.now_s() + duration_s
        while True:
            if self._stop_generation != generation:
                return False
            remaining_s = end_s - clock.now_s()
            if remaining_s <= 0.0:
                return True
            step_s = min(remaining_s, self.config.control_period_s)
            if clock.is_virtual:
                clock.advance_s(step_s)
            else:
                self._stop_wake.wait(clock.wall_timeout_s(step_s))

    def tie(self, timeout_s: float | None = None) -> TieResult:
        self._check_link()
        timeout = self.config.tie_timeout_s if timeout_s is None else timeout_s
        if self._fault is not None:
            status = TieStatus.NO_WIRE if self._fault == "no_wire" else TieStatus.JAM
            return TieResult(status, 0.0, f"tool faulted ({self._fault}) before the tie")
        with self._stop_lock:
            generation = self._stop_generation
            self._stop_wake.clear()
        self._busy = True
        t0_s = self.world.clock.now_s()
        try:
            result = self._cycle(timeout, generation)
        finally:
            self._busy = False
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
        with self._stop_lock:
            self._stop_generation += 1
            self._stops += 1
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


# ============================================================================================
# RGB-D camera
# ============================================================================================

_IDENTITY = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class SimCameraConfig:
    name: str = "camera"
    #: What the camera is fixed to: the mobile base, or the arm flange (eye-in-hand).
    mount: Literal["base", "flange"] = "flange"
    #: Camera pose in the mount frame (base_T_cam or flange_T_cam).
    mount_T_cam: tuple[tuple[float, ...], ...] = _IDENTITY
    frame_period_s: float = 1.0 / 30.0
    #: Capture-to-delivery latency: a frame delivered at t was captured at t - latency_s.
    latency_s: float = 0.0
    timeout_s: float = 1.0


class SimCamera(RGBDCamera):
    """Renders the scene from the current true pose of its mount.

    Frames exist at multiples of `frame_period_s`; reading twice within one period returns
    the same frame. The mount pose is sampled at read time (the twin keeps no pose history).
    """

    def __init__(
        self,
        config: SimCameraConfig,
        world: SimWorld,
        render_fn: RenderFn,
        flange_pose_fn: FlangePoseFn | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> None:
        mount_T_cam = np.asarray(config.mount_T_cam, dtype=np.float64)
        if mount_T_cam.shape != (4, 4) or not np.isfinite(mount_T_cam).all():
            raise DriverConfigError("SimCameraConfig.mount_T_cam: expected a 4x4 pose")
        if config.mount not in ("base", "flange"):
            raise DriverConfigError(f"SimCameraConfig.mount={config.mount!r}: base or flange")
        if not config.frame_period_s > 0:
            raise DriverConfigError("SimCameraConfig.frame_period_s must be positive")
        self.config = config
        self.world = world
        self.mount_T_cam = mount_T_cam
        self._render_fn = render_fn
        self._flange_pose_fn = flange_pose_fn
        self._intrinsics = intrinsics
        self._connected = False
        self._lost = False
        self._frozen = False
        self._dropped = False
        self._last: RGBDFrame | None = None
        self._stats = CameraStats()

    def inject_freeze(self, frozen: bool = True) -> None:
        """Stop producing new frames; the last one goes stale."""
        self._frozen = frozen

    def inject_no_frames(self, dropped: bool = True) -> None:
        """Produce no frames at all."""
        self._dropped = dropped

    def inject_disconnect(self) -> None:
        self._lost = True

    def world_T_cam(self) -> FloatArray:
        self.world.sync()
        if self.config.mount == "base":
            world_T_mount = self.world.world_T_base
        else:
            q = self.world.arm_state.q_rad
            if self._flange_pose_fn is not None:
                world_T_mount = self.world.world_T_base @ self._flange_pose_fn(q)
            else:
                world_T_mount = self.world.world_T_flange()
        return np.asarray(world_T_mount @ self.mount_T_cam, dtype=np.float64)

    def connect(self) -> None:
        self._connected = True
        self._lost = False
        if self._intrinsics is None:
            self._intrinsics = self._render(self.world.clock.now_s()).intrinsics

    def close(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected and not self._lost

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise NotConnected("sim camera: intrinsics are known after connect()")
        return self._intrinsics

    def _render(self, stamp_s: float) -> RGBDFrame:
        frame = self._render_fn(self.world_T_cam(), stamp_s)
        if not isinstance(frame, RGBDFrame):
            raise DriverConfigError(
                f"sim camera render function returned {type(frame).__name__}, not RGBDFrame"
            )
        self._stats.received += 1
        return frame

    def _latest(self, now_s: float) -> RGBDFrame | None:
        if self._dropped:
            return None
        if self._frozen:
            return self._last
        period = self.config.frame_period_s
        capture_s = math.floor((now_s - self.config.latency_s) / period + 1e-9) * period
        if self._last is None or abs(self._last.stamp_s - capture_s) > 1e-9:
            self._last = self._render(capture_s)
        return self._last

    def read(self, max_age_s: float, timeout_s: float | None = None) -> RGBDFrame:
        if not self._connected:
            raise NotConnected("sim camera: not connected (call connect() first)")
        if self._lost:
            raise ConnectionLost("sim camera: link lost")
        clock = self.world.clock
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        deadline_s = clock.now_s() + timeout
        wall_deadline = time.monotonic() + clock.wall_timeout_s(timeout) + 0.1
        frame: RGBDFrame | None = None
        while True:
            now_s = clock.now_s()
            frame = self._latest(now_s)
            if frame is not None and now_s - frame.stamp_s <= max_age_s:
                return frame
            if now_s >= deadline_s or time.monotonic() > wall_deadline:
                break
            clock.sleep_s(min(self.config.frame_period_s, deadline_s - now_s))
        if frame is None:
            raise NoFrame(f"sim camera {self.config.name!r}: no frame within {timeout:.3g} s")
        self._stats.stale_reads += 1
        age_s = clock.now_s() - frame.stamp_s
        raise StaleFrame(
            f"sim camera {self.config.name!r}: newest frame is {age_s:.3f} s old "
            f"(max_age_s={max_age_s})",
            age_s=age_s,
        )

    def stats(self) -> CameraStats:
        return CameraStats(
            received=self._stats.received,
            dropped=self._stats.dropped,
            late=self._stats.late,
            decode_errors=self._stats.decode_errors,
            stale_reads=self._stats.stale_reads,
        )


def wall_render_fn(
    intrinsics: CameraIntrinsics, wall_x_m: float = 1.5, square_m: float = 0.1
) -> RenderFn:
    """A stand-in renderer: a checkered wall on the world plane x = `wall_x_m`.

    Enough geometry to close a loop (depth changes with the camera pose) without the scene
    renderer; pixels whose rays miss the wall get depth 0 (invalid).
    """
    rays_cam = intrinsics.ray_directions().reshape(-1, 3).astype(np.float64)

    def render(world_T_cam: FloatArray, stamp_s: float) -> RGBDFrame:
        R = world_T_cam[:3, :3]
        origin = world_T_cam[:3, 3]
        rays_world = rays_cam @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wall_x_m - origin[0]) / rays_world[:, 0]
        hit = np.isfinite(t) & (t > 0)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        p = origin + rays_world * np.where(hit, t, 0.0)[:, None]
        checker = (np.floor(p[:, 1] / square_m) + np.floor(p[:, 2] / square_m)) % 2
        grey = np.where(hit, 80 + 120 * checker, 0).astype(np.uint8)
        shape = (intrinsics.height, intrinsics.width)
        color = np.repeat(grey.reshape(*shape, 1), 3, axis=2)
        return RGBDFrame(
            color=color,
            depth_m=depth.reshape(shape),
            intrinsics=intrinsics,
            stamp_s=stamp_s,
        )

    return render
