from __future__ import annotations

import numpy as np
import pytest
import ruckig

from motion.errors import LimitsError, MotionError, TrajectoryError, UnreachableError
from motion.ik import IKSolver
from motion.model import RobotModel
from motion.trajectory import (
    CartesianLimits,
    _sample_profiles,
    cartesian_line,
    check_limits,
    dwell,
    joint_motion,
    joint_motion_chain,
    limit_violations,
)
from motion.types import JointTrajectory

Q_A = np.array([0.2, -1.8, 1.7, -1.4, -1.1, -1.0])
Q_B = np.array([0.9, -1.4, 1.2, -1.0, -0.6, 0.5])


def test_joint_motion_rest_to_rest(ur10e: RobotModel) -> None:
    tr = joint_motion(Q_A, Q_B, ur10e.limits, joint_names=ur10e.joint_names)
    assert tr.period_s == 0.002 and tr.joint_names == ur10e.joint_names
    assert np.allclose(tr.q_rad[0], Q_A) and np.allclose(tr.q_rad[-1], Q_B)
    assert np.allclose(tr.qd_rad_s[0], 0.0) and np.allclose(tr.qd_rad_s[-1], 0.0)
    assert limit_violations(tr, ur10e.limits) == []
    # Time-synchronised and near time-optimal: some joint reaches its velocity limit or the
    # motion is short; either way the peak stays under it.
    assert (np.abs(tr.qd_rad_s).max(axis=0) <= ur10e.limits.velocity_rad_s + 1e-9).all()
    # The grid is the controller period: consecutive samples cannot jump.
    assert (
        np.abs(np.diff(tr.q_rad, axis=0)).max() <= ur10e.limits.velocity_rad_s.max() * 0.002 + 1e-9
    )


def test_numpy_sampler_matches_ruckig(ur10e: RobotModel) -> None:
    lim = ur10e.limits
    otg = ruckig.Ruckig(6, 0.002)
    inp = ruckig.InputParameter(6)
    inp.current_position = Q_A.tolist()
    inp.target_position = Q_B.tolist()
    inp.max_velocity = lim.velocity_rad_s.tolist()
    inp.max_acceleration = lim.acceleration_rad_s2.tolist()
    inp.max_jerk = lim.jerk_rad_s3.tolist()
    traj = ruckig.Trajectory(6)
    otg.calculate(inp, traj)
    t = np.linspace(0.0, traj.duration + 0.1, 301)
    q, qd = _sample_profiles(traj, t)
    ref = np.array([traj.at_time(min(float(x), traj.duration))[0] for x in t])
    ref_v = np.array([traj.at_time(min(float(x), traj.duration))[1] for x in t])
    assert np.abs(q - ref).max() < 1e-12
    assert np.abs(qd - ref_v).max() < 1e-12


def test_chain_and_dwell(ur10e: RobotModel) -> None:
    mid = 0.5 * (Q_A + Q_B) + 0.1
    chain = joint_motion_chain([Q_A, mid, Q_B], ur10e.limits)
    assert np.allclose(chain.q_rad[0], Q_A) and np.allclose(chain.q_rad[-1], Q_B)
    # It stops at the intermediate waypoint (state-to-state segments only).
    k = int(np.argmin(np.abs(chain.q_rad - mid).max(axis=1)))
    assert np.abs(chain.q_rad[k] - mid).max() < 1e-9 and np.abs(chain.qd_rad_s[k]).max() < 1e-9
    check_limits(chain, ur10e.limits)
    d = dwell(Q_B, 0.8)
    assert d.n_samples == 401 and np.isclose(d.duration_s, 0.8)
    assert np.allclose(d.q_rad, Q_B) and not d.qd_rad_s.any()
    with pytest.raises(TrajectoryError):
        joint_motion_chain([Q_A], ur10e.limits)


def test_joint_motion_bad_inputs(ur10e: RobotModel) -> None:
    with pytest.raises(TrajectoryError, match="q_goal_rad"):
        joint_motion(Q_A, np.array([0, 0, 4.0, 0, 0, 0]), ur10e.limits)
    with pytest.raises(TrajectoryError, match="q_start_rad"):
        joint_motion(np.full(6, np.nan), Q_B, ur10e.limits)
    with pytest.raises(TrajectoryError, match="period_s"):
        joint_motion(Q_A, Q_B, ur10e.limits, period_s=0.0)


def test_cartesian_line(ur10e: RobotModel, ik10: IKSolver) -> None:
    start = ur10e.base_T_tcp(Q_A)
    goal = start.copy()
    goal[:3, 3] += 0.10 * start[:3, 2]
    line = cartesian_line(ik10, start, goal, Q_A, ur10e.limits, cartesian=CartesianLimits(0.2))
    tr = line.trajectory
    assert np.diff(line.knots_s_m).max() <= 0.005 + 1e-12
    assert limit_violations(tr, ur10e.limits) == []
    p0, d = start[:3, 3], start[:3, 2]
    for q in tr.q_rad[::5]:
        T = ur10e.base_T_tcp(q)
        off = T[:3, 3] - p0
        assert np.linalg.norm(off - (off @ d) * d) < 1e-5  # on the line
        assert np.allclose(T[:3, :3], start[:3, :3], atol=1e-5)  # orientation held
    end = ur10e.base_T_tcp(tr.q_end_rad)
    assert np.linalg.norm(end[:3, 3] - goal[:3, 3]) < 1e-9
    # The tool speed along the line respects the Cartesian limit.
    p = np.array([ur10e.base_T_tcp(q)[:3, 3] for q in tr.q_rad])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / tr.period_s
    assert speed.max() <= 0.2 * 1.01
    back = tr.reversed()
    assert np.allclose(back.q_rad[0], tr.q_rad[-1]) and np.allclose(
        back.qd_rad_s, -tr.qd_rad_s[::-1]
    )
    both = JointTrajectory.concatenate([tr, back])
    assert both.n_samples == 2 * tr.n_samples - 1


def test_cartesian_line_out_of_reach(ur10e: RobotModel, ik10: IKSolver) -> None:
    start = ur10e.base_T_tcp(Q_A)
    goal = start.copy()
    goal[:3, 3] = start[:3, 3] + 3.0 * (start[:3, 3] / np.linalg.norm(start[:3, 3]))
    with pytest.raises(UnreachableError, match="line"):
        cartesian_line(ik10, start, goal, Q_A, ur10e.limits)


def test_limit_violations_found(ur10e: RobotModel) -> None:
    tr = joint_motion(Q_A, Q_B, ur10e.limits)
    fast = JointTrajectory(tr.q_rad, tr.qd_rad_s * 3.0, tr.period_s, label="fast")
    kinds = {v.kind for v in limit_violations(fast, ur10e.limits)}
    assert "velocity" in kinds
    with pytest.raises(TrajectoryError, match="fast"):
        check_limits(fast, ur10e.limits)
    jumpy = JointTrajectory(
        np.vstack([tr.q_rad, tr.q_rad[-1] + 10.0]),
        np.vstack([tr.qd_rad_s, tr.qd_rad_s[-1]]),
        tr.period_s,
    )
    assert any(v.kind == "position" for v in limit_violations(jumpy, ur10e.limits))
    with pytest.raises(LimitsError):
        limit_violations(JointTrajectory(np.zeros((3, 2)), np.zeros((3, 2)), 0.002), ur10e.limits)


def test_concatenate_rejects_gaps() -> None:
    a = JointTrajectory(np.zeros((3, 2)), np.zeros((3, 2)), 0.002, label="a")
    b = JointTrajectory(np.ones((3, 2)), np.zeros((3, 2)), 0.002, label="b")
    with pytest.raises(MotionError, match="b"):
        JointTrajectory.concatenate([a, b])


def test_zero_cartesian_limits() -> None:
    with pytest.raises(LimitsError, match="velocity_m_s"):
        CartesianLimits(velocity_m_s=0.0)


def test_cartesian_line_with_rotation(ur10e: RobotModel, ik10: IKSolver) -> None:
    from rebar_common.se3 import make_T, rot_x, rotation_angle_rad

    start = ur10e.base_T_tcp(Q_A)
    goal = start @ make_T(rot_x(0.2), (0.0, 0.0, 0.05))
    line = cartesian_line(ik10, start, goal, Q_A, ur10e.limits)
    end = ur10e.base_T_tcp(line.trajectory.q_end_rad)
    assert np.linalg.norm(end[:3, 3] - goal[:3, 3]) < 1e-9
    assert rotation_angle_rad(end[:3, :3].T @ goal[:3, :3]) < 1e-9
    mid = ur10e.base_T_tcp(line.knots_q_rad[len(line.knots_q_rad) // 2])
    assert np.isclose(rotation_angle_rad(start[:3, :3].T @ mid[:3, :3]), 0.1, atol=1e-6)
