from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motion.errors import JointStateError, PoseError, UnreachableError
from motion.ik import IKOptions, IKSolver
from motion.model import RobotModel
from rebar_common.se3 import make_T, pose_residual, translation


def _random_regular_q(robot: RobotModel, rng: np.random.Generator, w_min: float) -> np.ndarray:
    while True:
        q = rng.uniform(robot.limits.lower_rad, robot.limits.upper_rad)
        if robot.manipulability(q) > w_min:
            return q


def test_round_trip_from_far_seed(
    ur10e: RobotModel, ik10: IKSolver, rng: np.random.Generator, q_ready: np.ndarray
) -> None:
    assert ik10.has_analytic
    for _ in range(60):
        q = _random_regular_q(ur10e, rng, 2 * ik10.options.min_manipulability)
        T = ur10e.base_T_tcp(q)
        res = ik10.solve(T, q_ready, rng)
        assert res.converged, res.reason
        pos, rot = pose_residual(ur10e.base_T_tcp(res.q_rad), T)
        assert pos < 1e-6 and rot < 1e-6
        assert res.position_residual_m < 1e-6 and res.rotation_residual_rad < 1e-6
        assert res.manipulability >= ik10.options.min_manipulability
        assert (res.q_rad >= ur10e.limits.lower_rad).all()
        assert (res.q_rad <= ur10e.limits.upper_rad).all()


def test_dls_only_from_nearby_seed(ur10e: RobotModel, rng: np.random.Generator) -> None:
    ik = IKSolver(ur10e, IKOptions(use_analytic=False))
    assert not ik.has_analytic
    for _ in range(30):
        q = _random_regular_q(ur10e, rng, 0.01)
        seed = ur10e.clamp(q + rng.normal(0.0, 0.05, 6))
        res = ik.solve(ur10e.base_T_tcp(q), seed)
        assert res.converged and res.seed == "current"
        assert np.abs(res.q_rad - q).max() < 1e-5  # the nearby branch, not another one


def test_closest_solution_wins(ur10e: RobotModel, ik10: IKSolver, rng: np.random.Generator) -> None:
    for _ in range(20):
        q = _random_regular_q(ur10e, rng, 0.01)
        current = ur10e.clamp(q + rng.normal(0.0, 0.02, 6))
        res = ik10.solve(ur10e.base_T_tcp(q), current)
        # Every analytic branch is a candidate; the winner is at least as close as the answer
        # we started next to.
        assert ik10.distance(res.q_rad, current) <= ik10.distance(q, current) + 1e-6


def test_random_seeds_for_a_generic_urdf(ur5_urdf_path: Path, rng: np.random.Generator) -> None:
    robot = RobotModel.from_urdf(ur5_urdf_path, collision=False)
    ik = IKSolver(robot)
    assert not ik.has_analytic
    ok = 0
    for _ in range(10):
        q = _random_regular_q(robot, rng, 0.01)
        res = ik.solve(robot.base_T_tcp(q), np.zeros(6), rng)
        if res.converged:
            ok += 1
            assert pose_residual(robot.base_T_tcp(res.q_rad), robot.base_T_tcp(q))[0] < 1e-6
    assert ok >= 8


def test_out_of_reach(ik10: IKSolver, rng: np.random.Generator, q_ready: np.ndarray) -> None:
    far = translation(3.0, 0.0, 0.5)
    res = ik10.solve(far, q_ready, rng, name="far_target")
    assert not res.converged
    assert "far_target" in res.reason
    with pytest.raises(UnreachableError, match="far_target"):
        ik10.solve_or_raise(far, q_ready, rng, name="far_target")


def test_singular_solutions_rejected(ur10e: RobotModel, ik10: IKSolver) -> None:
    q = np.array([0.3, -1.2, 1.1, -1.5, 0.0, 0.2])  # wrist singularity: q5 = 0
    assert ur10e.manipulability(q) < 1e-9
    res = ik10.solve(ur10e.base_T_tcp(q), q)
    assert not res.converged or res.manipulability >= ik10.options.min_manipulability


def test_bad_inputs(ik10: IKSolver, q_ready: np.ndarray) -> None:
    T = translation(0.5, 0.0, 0.5)
    with pytest.raises(PoseError, match="goal"):
        ik10.solve(np.full((4, 4), np.nan), q_ready, name="goal")
    with pytest.raises(PoseError, match="orthonormal"):
        ik10.solve(make_T(2.0 * np.eye(3), (0.5, 0, 0.5)), q_ready)
    with pytest.raises(PoseError, match="shape"):
        ik10.solve(np.eye(3), q_ready)
    with pytest.raises(JointStateError, match="q_current"):
        ik10.solve(T, np.array([0, 0, 4.0, 0, 0, 0]))


def test_analytic_seeds_with_mount_and_tilted_tcp(rng: np.random.Generator) -> None:
    from rebar_common.se3 import rot_x, rot_z

    robot = RobotModel.ur(
        "ur5e",
        base_T_arm=make_T(rot_z(0.7), (0.2, -0.1, 0.6)),
        flange_T_tcp=make_T(rot_x(0.3), (0.02, 0.0, 0.2)),
    )
    ik = IKSolver(robot)
    for _ in range(20):
        q = _random_regular_q(robot, rng, 0.01)
        T = robot.base_T_tcp(q)
        # Analytic solutions are exact for this pose, so they land in 0 iterations.
        sols = ik.analytic_solutions(T, q)
        assert sols and min(pose_residual(robot.base_T_tcp(s), T)[0] for s in sols) < 1e-9
        res = ik.solve(T, np.zeros(6), rng)
        assert res.converged
        assert pose_residual(robot.base_T_tcp(res.q_rad), T)[0] < 1e-6
