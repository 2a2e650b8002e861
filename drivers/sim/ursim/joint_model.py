"""`JointSim`: the emulated joints (servoj, speedj, movej, stops) inside the joint limits."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from drivers.sim.ursim.config import URSimConfig

FloatArray = npt.NDArray[np.float64]


class JointSim:
    """Joint positions that follow servoj/speedj/movej/stopj, inside the joint limits.

    Models, chosen to be exact and simple rather than faithful to UR's controller:
    servoj reaches each setpoint linearly in its `t` (as `SimArm`, which follows the
    streamed samples), speedj ramps each joint's speed with `a`, movej runs a trapezoidal
    speed profile along the straight line in joint space (leading axis at `v`, `a`, scaled
    by the speed fraction), stopj/servo stop ramp the speeds down with `a`. Every mode is
    capped at the joint speed limits; a joint reaching its position limit stops the arm
    and is reported as a protective stop by the controller.
    """

    def __init__(self, config: URSimConfig) -> None:
        self.q_min = np.asarray(config.q_min_rad, dtype=np.float64)
        self.q_max = np.asarray(config.q_max_rad, dtype=np.float64)
        self.qd_max = np.asarray(config.qd_max_rad_s, dtype=np.float64)
        self.q = np.asarray(config.q0_rad, dtype=np.float64).copy()
        self.qd = np.zeros_like(self.q)
        self.target_q = self.q.copy()
        self.mode = "idle"  # idle | servo | speed | movej | stop
        self._servo_target = self.q.copy()
        self._servo_left_s = 0.0
        self._speed_target = np.zeros_like(self.q)
        self._accel = 1.0
        self._speed_left_s = math.inf
        self._move_from = self.q.copy()
        self._move_to = self.q.copy()
        self._move_t_s = 0.0
        self._move_profile: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.limit_hit = ""

    # -- commands --------------------------------------------------------------------------

    def servo(self, q_rad: FloatArray, t_s: float) -> None:
        self.mode = "servo"
        self._servo_target = q_rad.copy()
        self._servo_left_s = max(t_s, 1e-6)

    def speed(self, qd_rad_s: FloatArray, accel_rad_s2: float, t_s: float) -> None:
        self.mode = "speed"
        self._speed_target = np.clip(qd_rad_s, -self.qd_max, self.qd_max)
        self._accel = max(accel_rad_s2, 1e-6)
        self._speed_left_s = t_s if t_s > 0 else math.inf

    def movej(self, q_rad: FloatArray, v_rad_s: float, a_rad_s2: float) -> None:
        """Plan a trapezoid along the joint-space line; the leading axis runs at v and a."""
        self._move_from = self.q.copy()
        self._move_to = q_rad.copy()
        delta = self._move_to - self._move_from
        dist = float(np.max(np.abs(delta)))
        self.mode = "movej"
        self._move_t_s = 0.0
        if dist <= 0.0:
            self._move_profile = (0.0, 0.0, 0.0, 0.0)
            return
        # The joint whose limit binds first sets the line's speed cap.
        ratio = np.abs(delta) / dist
        with np.errstate(divide="ignore"):
            cap = float(np.min(np.where(ratio > 0, self.qd_max / ratio, np.inf)))
        v = max(min(v_rad_s, cap), 1e-6)
        a = max(a_rad_s2, 1e-6)
        t_acc = v / a
        if a * t_acc * t_acc > dist:  # triangular profile
            t_acc = math.sqrt(dist / a)
            v = a * t_acc
        t_flat = (dist - a * t_acc * t_acc) / v
        self._move_profile = (dist, v, a, t_acc + t_flat + t_acc)

    def stop(self, accel_rad_s2: float) -> None:
        self.mode = "stop"
        self._accel = max(accel_rad_s2, 1e-6)

    def halt(self) -> None:
        """Stop dead (protective stop, program stopped)."""
        self.mode = "idle"
        self.qd[:] = 0.0
        self.target_q = self.q.copy()

    @property
    def moving(self) -> bool:
        return self.mode != "idle" or bool(np.any(self.qd != 0.0))

    # -- time ------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        q_prev = self.q.copy()
        kind = self.mode
        if self.mode == "servo":
            if self._servo_left_s <= dt_s:
                q_new = self._servo_target.copy()
                self._servo_left_s = 0.0
            else:
                q_new = self.q + (self._servo_target - self.q) * (dt_s / self._servo_left_s)
                self._servo_left_s -= dt_s
            q_new = self._cap_speed(q_prev, q_new, dt_s)
            self.target_q = self._servo_target.copy()
        elif self.mode == "speed":
            dq = np.clip(self._speed_target - self.qd, -self._accel * dt_s, self._accel * dt_s)
            self.qd = self.qd + dq
            q_new = self.q + self.qd * dt_s
            self._speed_left_s -= dt_s
            if self._speed_left_s <= 0.0:
                self.mode = "stop"
            self.target_q = q_new.copy()
        elif self.mode == "movej":
            self._move_t_s += dt_s
            dist, v, a, total = self._move_profile
            if self._move_t_s >= total:
                q_new = self._move_to.copy()
                self.mode = "idle"
            else:
                s = _trapezoid_s(self._move_t_s, dist, v, a, total)
                q_new = self._move_from + (self._move_to - self._move_from) * (s / dist)
            self.target_q = q_new.copy()
        elif self.mode == "stop":
            speed = np.abs(self.qd)
            new_speed = np.maximum(speed - self._accel * dt_s, 0.0)
            self.qd = np.sign(self.qd) * new_speed
            q_new = self.q + self.qd * dt_s
            if not np.any(new_speed > 0.0):
                self.mode = "idle"
            self.target_q = q_new.copy()
        else:
            q_new = self.q
        if kind in ("servo", "movej"):
            self.qd = (q_new - q_prev) / dt_s
        elif kind == "idle":
            self.qd = np.zeros_like(self.q)
        clipped = np.clip(q_new, self.q_min, self.q_max)
        if np.any(clipped != q_new):
            j = int(np.argmax(np.abs(clipped - q_new)))
            self.limit_hit = f"joint {j} reached its position limit"
            self.q = clipped
            self.halt()
            return
        self.q = q_new

    def _cap_speed(self, q_prev: FloatArray, q_new: FloatArray, dt_s: float) -> FloatArray:
        step = q_new - q_prev
        limit = self.qd_max * dt_s
        return np.asarray(q_prev + np.clip(step, -limit, limit), dtype=np.float64)


def _trapezoid_s(t_s: float, dist: float, v: float, a: float, total: float) -> float:
    t_acc = v / a
    if t_s < t_acc:
        return 0.5 * a * t_s * t_s
    if t_s > total - t_acc:
        left = total - t_s
        return dist - 0.5 * a * left * left
    return 0.5 * a * t_acc * t_acc + v * (t_s - t_acc)
