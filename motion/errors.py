"""Typed motion errors. Each names the input that was wrong or the target that failed.

`MotionInputError` subclasses both `MotionError` and `InputError`, so the service's edge can
reply `bad_input` for what the caller sent and `motion_failed` for what the planner could not do.
"""

from __future__ import annotations

from rebar_common.errors import InputError, MotionError


class MotionInputError(MotionError, InputError):
    """A motion input (pose, joint state, limit, model file) is malformed."""

    code = "bad_motion_input"


class PoseError(MotionInputError):
    """A pose is not a finite 4x4 rigid transform."""

    code = "bad_pose"


class JointStateError(MotionInputError):
    """A joint vector has the wrong size, holds NaN, or lies outside the joint limits."""

    code = "bad_joint_state"


class LimitsError(MotionInputError):
    """Joint limits are missing, zero, negative or inconsistent."""

    code = "bad_limits"


class RobotModelError(MotionInputError):
    """A robot model (URDF file or text) is missing, malformed or lacks a needed frame."""

    code = "bad_robot_model"


class UnreachableError(MotionError):
    """A target has no acceptable IK solution (out of reach, singular or outside limits)."""

    code = "unreachable"


class TrajectoryError(MotionError):
    """A trajectory could not be computed, or its samples violate the joint limits."""

    code = "trajectory_failed"
