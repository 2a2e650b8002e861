from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motion.errors import JointStateError, LimitsError, RobotModelError
from motion.model import JointLimits, RobotModel
from motion.robots import SHIPPED, ur_urdf, urdf_path
from rebar_common.se3 import make_T, rot_x, rot_z, translation

ur_analytic_ik = pytest.importorskip("ur_analytic_ik")


@pytest.mark.parametrize("name", ["ur5e", "ur7e", "ur10e", "ur12e"])
def test_fk_matches_ur_analytic_ik(name: str) -> None:
    robot = RobotModel.ur(name)
    analytic = getattr(ur_analytic_ik, name)
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.uniform(robot.limits.lower_rad, robot.limits.upper_rad)
        flange = robot.base_T_flange(q)
        ref = np.asarray(analytic.forward_kinematics(*q))
        assert np.abs(flange[:3, 3] - ref[:3, 3]).max() < 1e-9
        assert np.abs(flange[:3, :3] - ref[:3, :3]).max() < 1e-9
        tcp = robot.base_T_tcp(q)
        ref_tcp = np.asarray(analytic.forward_kinematics_with_tcp(*q, translation(0, 0, 0.25)))
        assert np.abs(tcp - ref_tcp).max() < 1e-9


def test_mount_tcp_and_camera_frames() -> None:
    base_T_arm = translation(0.1, -0.2, 0.7) @ make_T(rot_z(0.3), (0, 0, 0))
    flange_T_tcp = make_T(rot_x(0.2), (0.01, 0.0, 0.3))
    flange_T_cam = make_T(rot_z(np.pi / 2), (0.05, 0.0, 0.04))
    robot = RobotModel.ur(
        "ur10e", base_T_arm=base_T_arm, flange_T_tcp=flange_T_tcp, flange_T_cam=flange_T_cam
    )
    q = np.array([0.4, -1.2, 1.3, -1.0, -1.4, 0.6])
    arm_T_flange = np.asarray(ur_analytic_ik.ur10e.forward_kinematics(*q))
    assert np.allclose(robot.base_T_flange(q), base_T_arm @ arm_T_flange, atol=1e-9)
    assert np.allclose(robot.base_T_tcp(q), base_T_arm @ arm_T_flange @ flange_T_tcp, atol=1e-9)
    assert np.allclose(robot.base_T_camera(q), base_T_arm @ arm_T_flange @ flange_T_cam, atol=1e-9)
    assert np.allclose(robot.flange_T_tcp, flange_T_tcp, atol=1e-12)
    assert np.allclose(robot.base_T_arm, base_T_arm, atol=1e-12)


def test_tcp_offset_default_and_configurable() -> None:
    q = np.zeros(6)
    r25 = RobotModel.ur("ur5e")
    r10 = RobotModel.ur("ur5e", tcp_offset_m=0.10)
    f = r25.base_T_flange(q)
    assert np.allclose(r25.base_T_tcp(q), f @ translation(0, 0, 0.25))
    assert np.allclose(r10.base_T_tcp(q), f @ translation(0, 0, 0.10))


def test_limits_and_collision_geometry(ur10e: RobotModel) -> None:
    lim = ur10e.limits
    assert lim.n == 6
    assert np.allclose(lim.velocity_rad_s[:2], np.deg2rad(120))
    assert np.allclose(lim.upper_rad[2], np.pi)
    assert (lim.acceleration_rad_s2 > 0).all() and (lim.jerk_rad_s3 > 0).all()
    parents = {int(o.parentJoint) for o in ur10e.geometry.geometryObjects}
    assert parents == {0, 1, 2, 3, 4, 5, 6}  # geometry on the base and every link


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_urdf_files_match_the_generator(name: str) -> None:
    assert urdf_path(name).read_text() == ur_urdf(name)
    robot = RobotModel.from_urdf(urdf_path(name))
    ref = RobotModel.ur(name)
    q = np.array([0.1, -1.0, 1.2, -0.5, 0.7, -0.3])
    assert np.allclose(robot.base_T_tcp(q), ref.base_T_tcp(q), atol=1e-12)


def test_loads_example_robot_data_ur5(ur5_urdf_path: Path) -> None:
    share = ur5_urdf_path.parents[3]
    robot = RobotModel.from_urdf(ur5_urdf_path, package_dirs=[share, share.parent])
    assert robot.nq == 6
    assert robot.model.existFrame("tcp")
    assert robot.ur_type is None
    assert robot.geometry.ngeoms > 0
    q = np.array([0.3, -1.0, 1.0, -0.5, 0.5, 0.2])
    tool0 = robot.fk(q, "tool0")
    assert np.allclose(robot.base_T_tcp(q), tool0 @ translation(0, 0, 0.25), atol=1e-12)
    no_geom = RobotModel.from_urdf(ur5_urdf_path, collision=False)
    assert no_geom.geometry.ngeoms == 0


def test_missing_urdf(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="no such file"):
        RobotModel.from_urdf(tmp_path / "nope.urdf")


def test_malformed_urdf(tmp_path: Path) -> None:
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'><joint></robot")
    with pytest.raises(RobotModelError, match=r"bad\.urdf"):
        RobotModel.from_urdf(bad)
    junk = tmp_path / "junk.urdf"
    junk.write_text("not xml at all")
    with pytest.raises(RobotModelError, match=r"junk\.urdf"):
        RobotModel.from_urdf(junk)


def test_zero_velocity_limit_in_urdf(tmp_path: Path) -> None:
    text = ur_urdf("ur5e").replace('velocity="3.141592653589793"', 'velocity="0.0"', 1)
    p = tmp_path / "zero.urdf"
    p.write_text(text)
    with pytest.raises(LimitsError, match="velocity_rad_s"):
        RobotModel.from_urdf(p)


def test_bad_limits() -> None:
    ones = np.ones(6)
    with pytest.raises(LimitsError, match="acceleration_rad_s2"):
        JointLimits.create(-ones, ones, ones, np.zeros(6), ones)
    with pytest.raises(LimitsError, match="empty"):
        JointLimits.create(ones, ones, ones, ones, ones)
    with pytest.raises(LimitsError, match="jerk_rad_s3"):
        JointLimits.create(-ones, ones, ones, ones, [1, 1, np.nan, 1, 1, 1])
    lim = JointLimits.create(-ones, ones, ones, ones, ones)
    with pytest.raises(LimitsError):
        lim.scaled(velocity=0.0)


def test_joint_state_checks(ur10e: RobotModel) -> None:
    with pytest.raises(JointStateError, match="elbow_joint"):
        ur10e.check_q([0, 0, 3.5, 0, 0, 0], "q")
    with pytest.raises(JointStateError, match="NaN"):
        ur10e.check_q([0, 0, np.nan, 0, 0, 0], "q")
    with pytest.raises(JointStateError, match="5 values"):
        ur10e.check_q(np.zeros(5), "q")


def test_unknown_ur_type() -> None:
    with pytest.raises(RobotModelError, match="ur99"):
        RobotModel.ur("ur99")
