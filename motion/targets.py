"""Tool targets for one intersection: approach, tie and retract poses of the `tcp` in the base.

The tie pose puts the TCP on the crossing with the tool z opposite the object z (the tool
points into the layer) and the tool turned 45 deg about its z, so the jaws straddle both bars.
The tool is symmetric under a half turn about its z, so of the two equivalent rolls the one
nearer the previous tool orientation is kept: that is the one that needs less wrist motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from motion.errors import MotionInputError, PoseError
from motion.model import RobotModel
from rebar_common.se3 import Mat4, check_pose, make_T, rot_x, rot_z, rotation_angle_rad

DEFAULT_STANDOFF_M = 0.10
JAW_ROLL_RAD = np.pi / 4


@dataclass(frozen=True)
class BaseCamera:
    """A camera fixed on the robot base, calibrated as `base_T_cam`."""

    base_T_cam: Mat4

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "base_T_cam", check_pose(self.base_T_cam, "base_T_cam", error=PoseError)
        )


@dataclass(frozen=True)
class ArmCamera:
    """A camera on the arm flange, calibrated (hand-eye) as `flange_T_cam`."""

    flange_T_cam: Mat4

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "flange_T_cam", check_pose(self.flange_T_cam, "flange_T_cam", error=PoseError)
        )


CameraMount = BaseCamera | ArmCamera


def base_T_obj_from_camera(
    cam_T_obj: npt.ArrayLike,
    mount: CameraMount,
    robot: RobotModel | None = None,
    q_rad: npt.ArrayLike | None = None,
) -> Mat4:
    """`base_T_obj` of an object seen by a camera: `base_T_cam @ cam_T_obj` for a base camera,
    `base_T_flange(q) @ flange_T_cam @ cam_T_obj` for an arm camera (q when the image was taken)."""
    c_T_o = check_pose(cam_T_obj, "cam_T_obj", error=PoseError)
    if isinstance(mount, BaseCamera):
        return mount.base_T_cam @ c_T_o
    if robot is None or q_rad is None:
        raise MotionInputError("an arm camera needs the robot model and q_rad at capture time")
    q = robot.check_q(q_rad, "q_rad")
    return robot.base_T_flange(q) @ mount.flange_T_cam @ c_T_o


@dataclass(frozen=True)
class ToolTargets:
    """`base_T_tcp` poses for one intersection and the chosen jaw roll (rad about tool z)."""

    approach: Mat4
    tie: Mat4
    retract: Mat4
    roll_rad: float
    standoff_m: float


def tie_rotation(base_T_obj: Mat4, roll_rad: float) -> npt.NDArray[np.float64]:
    """`base_R_tcp` with tool z = -object z, turned `roll_rad` about the tool z."""
    # rot_x(pi) flips z (and y) while keeping the object x as the tool's zero-roll x.
    return np.asarray(base_T_obj[:3, :3] @ rot_x(np.pi) @ rot_z(roll_rad), dtype=np.float64)


def tool_targets(
    base_T_obj: npt.ArrayLike,
    *,
    previous_base_T_tcp: npt.ArrayLike | None = None,
    standoff_m: float = DEFAULT_STANDOFF_M,
    retract_m: float | None = None,
) -> ToolTargets:
    """Approach, tie and retract targets for the intersection at `base_T_obj`.

    Approach and retract stand off along the object +z (toward the robot) by `standoff_m`
    and `retract_m` (default: the stand-off). `previous_base_T_tcp` (the last tool target or
    the current tool pose) picks which of the two symmetric jaw rolls is used.
    """
    b_T_o = check_pose(base_T_obj, "base_T_obj", error=PoseError)
    if not (np.isfinite(standoff_m) and 0.0 < standoff_m <= 1.0):
        raise MotionInputError(f"standoff_m={standoff_m}: expected 0 < standoff_m <= 1 m")
    r_m = standoff_m if retract_m is None else retract_m
    if not (np.isfinite(r_m) and 0.0 < r_m <= 1.0):
        raise MotionInputError(f"retract_m={r_m}: expected 0 < retract_m <= 1 m")
    rolls = (JAW_ROLL_RAD, JAW_ROLL_RAD + np.pi)
    roll = rolls[0]
    if previous_base_T_tcp is not None:
        prev = check_pose(previous_base_T_tcp, "previous_base_T_tcp", error=PoseError)
        costs = [rotation_angle_rad(prev[:3, :3].T @ tie_rotation(b_T_o, r)) for r in rolls]
        roll = rolls[int(np.argmin(costs))]
    R = tie_rotation(b_T_o, roll)
    p = b_T_o[:3, 3]
    z_obj = b_T_o[:3, 2]
    return ToolTargets(
        approach=make_T(R, p + standoff_m * z_obj),
        tie=make_T(R, p),
        retract=make_T(R, p + r_m * z_obj),
        roll_rad=float(roll),
        standoff_m=float(standoff_m),
    )
