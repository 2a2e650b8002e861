from __future__ import annotations

import numpy as np
import pytest
from tests_motion_layout import CAGE_X_M, CAGE_Z_M, R_CAGE

from motion.collision import CagePlane, CollisionChecker, sample_indices
from motion.errors import MotionInputError, PoseError
from motion.ik import IKSolver
from motion.model import RobotModel
from motion.plan import PlanOptions, plan_tying
from motion.trajectory import limit_violations
from rebar_common.se3 import make_T


def _grid(rows: int = 2, cols: int = 3, pitch_m: float = 0.15) -> list[np.ndarray]:
    out = []
    for r in range(rows):
        for c in range(cols):
            x_c = (c - (cols - 1) / 2) * pitch_m
            y_c = ((rows - 1) / 2 - r) * pitch_m
            p = np.array([CAGE_X_M, -x_c, CAGE_Z_M + y_c])
            out.append(make_T(R_CAGE, p))
    return out


def _cage() -> CagePlane:
    return CagePlane.from_base_T_cage(make_T(R_CAGE, (CAGE_X_M, 0.0, CAGE_Z_M)))


def test_plan_structure_and_limits(setup: tuple[RobotModel, IKSolver, np.ndarray]) -> None:
    robot, ik, q_home = setup
    poses = _grid()
    plan = plan_tying(robot, poses, q_home, cage=_cage(), ik=ik, rng=np.random.default_rng(0))
    assert plan.tied == tuple(range(len(poses))) and not plan.skipped
    kinds = [s.kind for s in plan.segments]
    assert kinds == ["transit", "approach", "tie", "retract"] * len(poses)
    assert plan.limits_violations == 0 and plan.collision_checks > 0
    # Segments are back to back and the whole plan is continuous.
    for a, b in zip(plan.segments, plan.segments[1:], strict=False):
        assert np.isclose(a.end_s, b.start_s)
        assert np.allclose(a.trajectory.q_end_rad, b.trajectory.q_start_rad, atol=1e-6)
    whole = plan.trajectory()
    assert np.isclose(whole.duration_s, plan.duration_s)
    assert limit_violations(whole, robot.limits) == []
    ties = [s for s in plan.segments if s.kind == "tie"]
    # The dwell is one tool cycle (the tool's nominal 1.2 s unless the cell passes its own).
    assert all(np.isclose(s.duration_s, 1.2) for s in ties)
    # The TCP is on each crossing during its tie, tool z into the layer.
    for s in ties:
        T = robot.base_T_tcp(s.trajectory.q_start_rad)
        P = poses[s.intersection or 0]
        assert np.linalg.norm(T[:3, 3] - P[:3, 3]) < 1e-6
        assert np.allclose(T[:3, 2], -P[:3, 2], atol=1e-6)
    timing = plan.timing()
    assert len(timing) == len(plan.segments) and timing[0]["kind"] == "transit"
    assert np.isclose(sum(plan.duration_by_kind().values()), plan.duration_s)


def test_unreachable_intersection_is_skipped(
    setup: tuple[RobotModel, IKSolver, np.ndarray],
) -> None:
    robot, ik, q_home = setup
    poses = _grid(1, 2)
    far = make_T(R_CAGE, (3.0, 0.0, 0.9))
    plan = plan_tying(robot, [poses[0], far, poses[1]], q_home, cage=_cage(), ik=ik)
    assert plan.tied == (0, 2)
    assert len(plan.skipped) == 1 and plan.skipped[0].intersection == 1
    assert "approach[1]" in plan.skipped[0].reason


def test_cage_collision_is_skipped(setup: tuple[RobotModel, IKSolver, np.ndarray]) -> None:
    robot, ik, q_home = setup
    poses = _grid(1, 1)
    # A cage surface 0.2 m in front of the crossing: the tool body would have to enter it.
    near = CagePlane.from_base_T_cage(make_T(R_CAGE, (CAGE_X_M, 0.0, CAGE_Z_M)), front_offset_m=0.2)
    plan = plan_tying(robot, poses, q_home, cage=near, ik=ik)
    assert plan.tied == ()
    assert "collision" in plan.skipped[0].reason and "cage" in plan.skipped[0].reason


def test_self_collision_detected(ur10e: RobotModel) -> None:
    checker = CollisionChecker(ur10e)
    assert checker.first_collision(np.array([0.0, -1.5, 1.5, -1.5, -1.5, 0.0])) is None
    folded = np.array([0.0, -1.5, 2.95, -1.5, -1.5, 0.0])  # forearm folded onto the arm
    assert checker.first_collision(folded) is not None


def test_sample_indices_cover_the_path() -> None:
    q = np.linspace(0.0, 1.0, 101)[:, None] * np.ones((1, 6))
    idx = sample_indices(q, 0.1)
    assert idx[0] == 0 and idx[-1] == 100
    assert np.abs(np.diff(q[idx], axis=0)).max() <= 0.1 + 1e-9


def test_plan_bad_inputs(setup: tuple[RobotModel, IKSolver, np.ndarray]) -> None:
    robot, ik, q_home = setup
    bad = _grid(1, 1)[0].copy()
    bad[1, 3] = np.nan
    with pytest.raises(PoseError, match=r"base_T_objs\[0\]"):
        plan_tying(robot, [bad], q_home, ik=ik)
    with pytest.raises(MotionInputError, match="q_start_rad"):
        plan_tying(robot, _grid(1, 1), np.array([0, 0, 4.0, 0, 0, 0]), ik=ik)
    with pytest.raises(MotionInputError, match="tie_dwell_s"):
        plan_tying(robot, _grid(1, 1), q_home, ik=ik, options=PlanOptions(tie_dwell_s=-1.0))
    empty = plan_tying(robot, [], q_home, ik=ik)
    assert empty.duration_s == 0.0 and empty.tied == ()


def test_return_to_start(setup: tuple[RobotModel, IKSolver, np.ndarray]) -> None:
    robot, ik, q_home = setup
    plan = plan_tying(
        robot, _grid(1, 2), q_home, cage=_cage(), ik=ik, options=PlanOptions(return_to_start=True)
    )
    assert plan.segments[-1].intersection is None
    assert np.allclose(plan.q_end_rad, q_home) and plan.note == ""
