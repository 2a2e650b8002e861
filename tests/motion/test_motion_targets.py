from __future__ import annotations

import numpy as np
import pytest

from motion.errors import MotionInputError, PoseError
from motion.model import RobotModel
from motion.targets import ArmCamera, BaseCamera, base_T_obj_from_camera, tool_targets
from rebar_common.se3 import inv, make_T, rot_x, rot_z, rotation_angle_rad


def _obj(yaw: float = 0.2, p: tuple[float, float, float] = (0.9, 0.1, 1.0)) -> np.ndarray:
    # An intersection facing the robot (object z = -x of the base), turned in its plane.
    R = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]], axis=1) @ rot_z(yaw)
    return make_T(R, p)


def test_tie_pose_geometry() -> None:
    b_T_o = _obj()
    t = tool_targets(b_T_o)
    assert np.allclose(t.tie[:3, 3], b_T_o[:3, 3])
    assert np.allclose(t.tie[:3, 2], -b_T_o[:3, 2])  # tool z into the layer
    # Jaws turned 45 deg from the object x about the tool z.
    cos = float(t.tie[:3, 0] @ b_T_o[:3, 0])
    assert np.isclose(abs(cos), np.cos(np.pi / 4))
    assert np.allclose(t.approach[:3, :3], t.tie[:3, :3])
    assert np.allclose(t.approach[:3, 3], b_T_o[:3, 3] + 0.10 * b_T_o[:3, 2])
    assert np.allclose(t.retract, t.approach)
    t2 = tool_targets(b_T_o, standoff_m=0.05, retract_m=0.2)
    assert np.allclose(t2.approach[:3, 3], b_T_o[:3, 3] + 0.05 * b_T_o[:3, 2])
    assert np.allclose(t2.retract[:3, 3], b_T_o[:3, 3] + 0.2 * b_T_o[:3, 2])


def test_roll_symmetry_follows_previous() -> None:
    b_T_o = _obj()
    t0 = tool_targets(b_T_o)
    flipped = t0.tie @ make_T(rot_z(np.pi), (0, 0, 0))
    # Starting near the flipped roll picks the flipped roll: less wrist motion.
    t1 = tool_targets(b_T_o, previous_base_T_tcp=flipped @ make_T(rot_z(0.3), (0, 0, 0)))
    assert np.isclose(t1.roll_rad, t0.roll_rad + np.pi)
    assert rotation_angle_rad(t1.tie[:3, :3].T @ flipped[:3, :3]) < 1e-9
    t2 = tool_targets(b_T_o, previous_base_T_tcp=t0.tie @ make_T(rot_x(0.2), (0, 0, 0)))
    assert np.isclose(t2.roll_rad, t0.roll_rad)


def test_camera_mounts(ur10e: RobotModel) -> None:
    b_T_o = _obj()
    base_T_cam = make_T(rot_x(-np.pi / 2) @ rot_z(0.1), (0.05, 0.0, 1.2))
    cam_T_obj = inv(base_T_cam) @ b_T_o
    assert np.allclose(base_T_obj_from_camera(cam_T_obj, BaseCamera(base_T_cam)), b_T_o)

    flange_T_cam = make_T(rot_z(0.5), (0.05, 0.02, 0.03))
    q = np.array([0.4, -1.2, 1.3, -1.0, -1.4, 0.6])
    base_T_cam_arm = ur10e.base_T_flange(q) @ flange_T_cam
    cam_T_obj2 = inv(base_T_cam_arm) @ b_T_o
    got = base_T_obj_from_camera(cam_T_obj2, ArmCamera(flange_T_cam), ur10e, q)
    assert np.allclose(got, b_T_o, atol=1e-12)
    with pytest.raises(MotionInputError):
        base_T_obj_from_camera(cam_T_obj2, ArmCamera(flange_T_cam))


def test_bad_target_inputs() -> None:
    bad = _obj()
    bad[0, 0] = np.nan
    with pytest.raises(PoseError, match="base_T_obj"):
        tool_targets(bad)
    sheared = _obj()
    sheared[:3, :3] *= 1.01
    with pytest.raises(PoseError, match="base_T_obj"):
        tool_targets(sheared)
    with pytest.raises(PoseError, match="cam_T_obj"):
        base_T_obj_from_camera(np.zeros((4, 4)), BaseCamera(np.eye(4)))
    with pytest.raises(PoseError, match="base_T_cam"):
        BaseCamera(np.zeros((4, 4)))
    with pytest.raises(MotionInputError, match="standoff_m"):
        tool_targets(_obj(), standoff_m=0.0)
    with pytest.raises(PoseError, match="reflection"):
        tool_targets(make_T(np.diag([1.0, 1.0, -1.0]), (1, 0, 0)))
