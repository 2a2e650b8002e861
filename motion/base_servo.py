"""The base servo: one leg of a base move (turn in place or drive straight) on odometry.

A pure controller: it holds no driver and no clock. The caller reads the odometry, asks
`LegServo.step` for the next command, sends it and sleeps one control period. P control
on the remaining error, limited three ways: the leg's speed limit, the speed from which
the base can still stop in the remaining distance at `accel` (sqrt(2·a·|e|)), and a gain
of `GAIN_PER_S` near the goal. The leg is done when the error is under `tol` and the base has
stopped (`settle_speed`); `budget_s` bounds how long that may take before the caller
gives up.

Units: metres and m/s for a drive, radians and rad/s for a turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from motion.errors import MotionInputError

#: Speed limits of a servoed leg, under the base's own limits (m/s, rad/s).
DRIVE_SPEED_MAX_MPS = 0.15
TURN_SPEED_MAX_RADPS = 0.4
#: Fraction of the base's acceleration limit the servo plans with.
ACCEL_FRACTION = 0.8
#: Done when the remaining error is under this (m or rad) and the speed under SETTLE_SPEED.
TOL = 2e-4
SETTLE_SPEED = 5e-3
#: Proportional gain near the goal (1/s). The P tail is what a leg spends settling: 8/s
#: settles a quarter turn or a 0.65 m drive about 0.8 s sooner than 4/s, without
#: overshoot at the base's limits; at a 20 ms period its loop gain per period is 0.16, and
#: it stays stable with up to ~0.1 s of command latency (gain x delay < pi/2 with margin 2).
GAIN_PER_S = 8.0
#: Slack on top of the leg's nominal duration before it counts as not settling (s).
BUDGET_SLACK_S = 5.0


@dataclass(frozen=True)
class Pose2D:
    """Planar pose of the base in its odometry frame."""

    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True)
class ServoStep:
    """One control period: progress along the leg, what is left, and the command."""

    done: float
    error: float
    settled: bool
    #: The commanded speed along the leg (m/s forward or rad/s counter-clockwise); 0 when
    #: settled.
    command: float
    angular: bool

    @property
    def twist(self) -> tuple[float, float]:
        """The command as (v_mps, omega_rad_s)."""
        return (0.0, self.command) if self.angular else (self.command, 0.0)


@dataclass(frozen=True)
class LegServo:
    """Servo the base by `target` from `start`: a turn (`angular`) or a straight drive."""

    target: float
    angular: bool
    start: Pose2D
    speed_max: float
    accel_max: float

    @classmethod
    def for_leg(
        cls,
        target: float,
        angular: bool,
        start: Pose2D,
        *,
        v_max_mps: float,
        omega_max_rad_s: float,
        accel_max_mps2: float,
        alpha_max_rad_s2: float,
    ) -> LegServo:
        """A leg within the base's limits (those of `drivers.interfaces.BaseLimits`)."""
        if angular:
            speed = min(TURN_SPEED_MAX_RADPS, omega_max_rad_s)
            accel = ACCEL_FRACTION * alpha_max_rad_s2
        else:
            speed = min(DRIVE_SPEED_MAX_MPS, v_max_mps)
            accel = ACCEL_FRACTION * accel_max_mps2
        if not (speed > 0.0 and accel > 0.0 and math.isfinite(target)):
            raise MotionInputError(
                f"base servo: target {target!r}, speed {speed!r} and acceleration {accel!r} "
                "must be finite and the limits positive"
            )
        return cls(target, angular, start, speed, accel)

    @property
    def budget_s(self) -> float:
        """How long the leg may take: cruise, ramps with margin, and slack (s)."""
        return (
            abs(self.target) / self.speed_max
            + 3.0 * self.speed_max / self.accel_max
            + BUDGET_SLACK_S
        )

    def progress(self, pose: Pose2D) -> float:
        """How far along the leg `pose` is: the turn so far, or the drive along the start
        heading."""
        s = self.start
        if self.angular:
            return math.remainder(pose.yaw_rad - s.yaw_rad, 2 * math.pi)
        dx, dy = pose.x_m - s.x_m, pose.y_m - s.y_m
        return dx * math.cos(s.yaw_rad) + dy * math.sin(s.yaw_rad)

    def command_for(self, error: float) -> float:
        """The limited P command for the remaining `error`."""
        mag = min(
            self.speed_max, math.sqrt(2 * self.accel_max * abs(error)), GAIN_PER_S * abs(error)
        )
        return math.copysign(mag, error)

    def step(self, pose: Pose2D, speed: float) -> ServoStep:
        """The next command from the measured pose and speed (along the leg)."""
        done = self.progress(pose)
        err = self.target - done
        settled = abs(err) < TOL and abs(speed) < SETTLE_SPEED
        cmd = 0.0 if settled else self.command_for(err)
        return ServoStep(done, err, settled, cmd, self.angular)
