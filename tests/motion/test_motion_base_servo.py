"""The base servo (motion.base_servo): progress along a leg, limited P commands, settling,
and a closed loop on a simulated base with acceleration limits reaching its goal."""

from __future__ import annotations

import math

import pytest

from motion.base_servo import (
    BUDGET_SLACK_S,
    DRIVE_SPEED_MAX_MPS,
    GAIN_PER_S,
    TOL,
    TURN_SPEED_MAX_RADPS,
    LegServo,
    Pose2D,
)
from motion.errors import MotionInputError

LIMITS = {
    "v_max_mps": 0.5,
    "omega_max_rad_s": 1.0,
    "accel_max_mps2": 0.5,
    "alpha_max_rad_s2": 1.5,
}


def test_limits_are_the_servo_caps_under_the_base_limits() -> None:
    drive = LegServo.for_leg(0.45, False, Pose2D(0, 0, 0), **LIMITS)
    assert drive.speed_max == DRIVE_SPEED_MAX_MPS and drive.accel_max == pytest.approx(0.4)
    slow = LegServo.for_leg(0.45, False, Pose2D(0, 0, 0), **{**LIMITS, "v_max_mps": 0.1})
    assert slow.speed_max == 0.1
    turn = LegServo.for_leg(math.pi / 2, True, Pose2D(0, 0, 0), **LIMITS)
    assert turn.speed_max == TURN_SPEED_MAX_RADPS and turn.accel_max == pytest.approx(1.2)
    assert turn.budget_s == pytest.approx((math.pi / 2) / 0.4 + 3.0 * 0.4 / 1.2 + BUDGET_SLACK_S)


def test_progress_is_along_the_start_heading_and_turns_wrap() -> None:
    start = Pose2D(1.0, 2.0, math.pi / 2)
    drive = LegServo.for_leg(0.3, False, start, **LIMITS)
    assert drive.progress(Pose2D(1.05, 2.2, math.pi / 2)) == pytest.approx(0.2)
    turn = LegServo.for_leg(0.1, True, Pose2D(0, 0, math.pi - 0.05), **LIMITS)
    assert turn.progress(Pose2D(0, 0, -math.pi + 0.05)) == pytest.approx(0.1)


def test_command_is_limited_by_speed_braking_distance_and_gain() -> None:
    leg = LegServo.for_leg(1.0, False, Pose2D(0, 0, 0), **LIMITS)
    assert leg.command_for(1.0) == pytest.approx(DRIVE_SPEED_MAX_MPS)
    assert leg.command_for(-1.0) == pytest.approx(-DRIVE_SPEED_MAX_MPS)
    assert leg.command_for(0.01) == pytest.approx(GAIN_PER_S * 0.01)  # the gain near the goal
    step = leg.step(Pose2D(1.0 - TOL / 2, 0, 0), speed=0.0)
    assert step.settled and step.command == 0.0
    moving = leg.step(Pose2D(1.0 - TOL / 2, 0, 0), speed=0.1)
    assert not moving.settled  # on the goal but still moving
    assert LegServo.for_leg(0.2, True, Pose2D(0, 0, 0), **LIMITS).step(
        Pose2D(0, 0, 0), 0.0
    ).twist == (0.0, pytest.approx(0.4))


@pytest.mark.parametrize(
    ("target", "angular"), [(0.45, False), (-0.03, False), (-math.pi / 2, True)]
)
def test_closed_loop_on_an_acceleration_limited_base_settles_within_budget(
    target: float, angular: bool
) -> None:
    leg = LegServo.for_leg(target, angular, Pose2D(0, 0, 0), **LIMITS)
    dt, t, x, yaw, v = 0.02, 0.0, 0.0, 0.0, 0.0
    a_max = LIMITS["alpha_max_rad_s2"] if angular else LIMITS["accel_max_mps2"]
    while True:
        step = leg.step(Pose2D(0.0 if angular else x, 0.0, yaw), v)
        if step.settled:
            break
        assert t < leg.budget_s, (t, step)
        v += max(-a_max * dt, min(a_max * dt, step.command - v))
        if angular:
            yaw += v * dt
        else:
            x += v * dt
        t += dt
    assert abs((yaw if angular else x) - target) < TOL


def test_bad_limits_raise_a_typed_error() -> None:
    with pytest.raises(MotionInputError):
        LegServo.for_leg(0.1, False, Pose2D(0, 0, 0), **{**LIMITS, "v_max_mps": 0.0})
    with pytest.raises(MotionInputError):
        LegServo.for_leg(float("nan"), False, Pose2D(0, 0, 0), **LIMITS)
