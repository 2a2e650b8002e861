"""Unicycle kinematics of the mobile base, shared by the base twin and the base controller's pty
emulator (`drivers.sim.serial_devices`)."""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from drivers.interfaces import BaseLimits
from rebar_common.se3 import wrap_angle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UnicycleNoise:
    """Odometry error model: scale errors, a yaw drift rate and white velocity noise."""

    v_scale_error: float = 0.0
    omega_scale_error: float = 0.0
    yaw_drift_rad_s: float = 0.0
    v_noise_mps: float = 0.0
    omega_noise_rad_s: float = 0.0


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
        self.omega_rad_s = 0.0
        self.odom_x_m = self.odom_y_m = self.odom_yaw_rad = 0.0
        self.odom_v_mps = self.odom_omega_rad_s = 0.0
        self.target_v_mps = 0.0
        self.target_omega_rad_s = 0.0
        self.t_s = t0_s
        self.last_command_s = t0_s
        self.watchdog_tripped = False
        self.lock = threading.RLock()

    def command(self, v_mps: float, omega_rad_s: float, t_s: float) -> None:
        with self.lock:
            self.advance_to(t_s)
            self.target_v_mps = v_mps
            self.target_omega_rad_s = omega_rad_s
            self.last_command_s = t_s
            self.watchdog_tripped = False

    def stop(self, t_s: float) -> None:
        self.command(0.0, 0.0, t_s)

    def reset_odometry(self, t_s: float) -> None:
        """A controller reboot: the twist command is dropped (the base decelerates at its
        limits) and the odometry integrators restart at (0, 0, 0); the true pose is kept."""
        with self.lock:
            self.advance_to(t_s)
            self.target_v_mps = self.target_omega_rad_s = 0.0
            self.odom_x_m = self.odom_y_m = self.odom_yaw_rad = 0.0
            self.odom_v_mps = self.odom_omega_rad_s = 0.0

    def advance_to(self, t_s: float) -> None:
        with self.lock:
            if t_s <= self.t_s:
                return
            deadline_s = self.last_command_s + self.watchdog_timeout_s
            moving_target = self.target_v_mps != 0.0 or self.target_omega_rad_s != 0.0
            if moving_target and self.t_s < deadline_s <= t_s:
                self._integrate(deadline_s)
                self.target_v_mps = self.target_omega_rad_s = 0.0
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
            dw = self.target_omega_rad_s - self.omega_rad_s
            v0, w0 = self.v_mps, self.omega_rad_s
            self.v_mps += max(-lim.accel_max_mps2 * dt, min(lim.accel_max_mps2 * dt, dv))
            self.omega_rad_s += max(-lim.alpha_max_rad_s2 * dt, min(lim.alpha_max_rad_s2 * dt, dw))
            # Mean velocities over the step: exact under constant acceleration.
            v_mid, w_mid = 0.5 * (v0 + self.v_mps), 0.5 * (w0 + self.omega_rad_s)
            yaw_mid = self.yaw_rad + 0.5 * w_mid * dt
            self.x_m += v_mid * math.cos(yaw_mid) * dt
            self.y_m += v_mid * math.sin(yaw_mid) * dt
            self.yaw_rad = wrap_angle(self.yaw_rad + w_mid * dt)
            # Wheel odometry: what the encoders believe, with scale errors, drift and noise.
            ov = v_mid * (1.0 + nz.v_scale_error)
            ow = w_mid * (1.0 + nz.omega_scale_error) + nz.yaw_drift_rad_s
            if self._rng is not None and (nz.v_noise_mps > 0 or nz.omega_noise_rad_s > 0):
                ov += float(self._rng.normal(0.0, nz.v_noise_mps))
                ow += float(self._rng.normal(0.0, nz.omega_noise_rad_s))
            oyaw_mid = self.odom_yaw_rad + 0.5 * ow * dt
            self.odom_x_m += ov * math.cos(oyaw_mid) * dt
            self.odom_y_m += ov * math.sin(oyaw_mid) * dt
            self.odom_yaw_rad = wrap_angle(self.odom_yaw_rad + ow * dt)
            self.odom_v_mps, self.odom_omega_rad_s = ov, ow
            self.t_s += dt
