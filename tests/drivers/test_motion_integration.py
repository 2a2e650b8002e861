"""The drivers against the motion layer's real types: a Ruckig trajectory on SimArm, and an
arm-mounted SimCamera posed by the robot model's forward kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from tests_drivers_helpers import synthetic_frame

from drivers.sim.twins import SimArm, SimArmConfig, SimCamera, SimCameraConfig
from drivers.sim.world import SimWorld
from perception.frames import RGBDFrame

motion_model = pytest.importorskip("motion.model")
motion_trajectory = pytest.importorskip("motion.trajectory")


def test_planned_motion_runs_on_the_sim_arm_and_moves_the_wrist_camera(world: SimWorld) -> None:
    robot = motion_model.RobotModel.ur("ur10e")
    q0 = world.arm_state.q_rad
    q1 = q0 + np.array([0.3, -0.2, 0.25, 0.1, -0.3, 0.5])
    traj = motion_trajectory.joint_motion(q0, q1, robot.limits)
    arm = SimArm(SimArmConfig(), world)
    poses: list[np.ndarray] = []

    def render(world_T_cam: np.ndarray, stamp_s: float) -> RGBDFrame:
        poses.append(world_T_cam)
        return synthetic_frame(stamp_s=stamp_s)

    cam = SimCamera(SimCameraConfig(mount="flange"), world, render, robot.base_T_flange)
    with arm, cam:
        result = arm.execute(traj)
        assert result.completed and result.n_sent == traj.n_samples
        cam.read(max_age_s=0.1)
    np.testing.assert_allclose(arm.world.arm_state.q_rad, q1, atol=1e-9)
    np.testing.assert_allclose(poses[-1], world.world_T_base @ robot.base_T_flange(q1), atol=1e-9)
