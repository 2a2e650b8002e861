"""The faster tying cycle (issue 19): blended plans keep every check. Joint limits on the
blended joins, a collision check for every move, the e-stop within one control period on
a blended move, and the S variant chosen by estimated time."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest
from tests_motion_layout import CAGE_X_M, CAGE_Z_M, R_CAGE

from drivers.sim.clock import HandOverClock
from drivers.sim.twins.arm import SimArm, SimArmConfig
from drivers.sim.world import SimWorld
from motion.collision import CagePlane, CollisionChecker
from motion.ik import IKSolver
from motion.model import RobotModel
from motion.plan import PlanOptions, TyingPlan, plan_tying
from motion.sequence import choose_s_variant, s_variants
from motion.trajectory import limit_violations
from motion.types import JointTrajectory
from rebar_common.se3 import make_T

FAST = PlanOptions(
    standoff_m=0.06,
    transit_velocity_scale=0.9,
    transit_acceleration_scale=1.0,
    transit_jerk_scale=1.0,
)


def _grid(rows: int = 2, cols: int = 3, pitch_m: float = 0.15) -> list[np.ndarray]:
    return [
        make_T(
            R_CAGE,
            (CAGE_X_M, -(c - (cols - 1) / 2) * pitch_m, CAGE_Z_M + ((rows - 1) / 2 - r) * pitch_m),
        )
        for r in range(rows)
        for c in range(cols)
    ]


def _cage(offset_m: float = 0.0) -> CagePlane:
    return CagePlane.from_base_T_cage(make_T(R_CAGE, (CAGE_X_M - offset_m, 0.0, CAGE_Z_M)))


@pytest.fixture(scope="module")
def blended(setup: tuple[RobotModel, IKSolver, np.ndarray]) -> TyingPlan:
    robot, ik, q_home = setup
    return plan_tying(
        robot, _grid(), q_home, cage=_cage(), ik=ik, options=FAST, rng=np.random.default_rng(0)
    )


def test_blended_plan_keeps_the_limits_and_stops_only_at_the_ties(
    setup: tuple[RobotModel, IKSolver, np.ndarray], blended: TyingPlan
) -> None:
    robot, _ik, _q = setup
    plan = blended
    assert plan.tied == tuple(range(6)) and not plan.skipped and plan.blend_fallbacks == 0
    whole = plan.trajectory()
    # Position, velocity and acceleration of every sample, joins included.
    assert limit_violations(whole, robot.limits) == []
    assert plan.limits_violations == 0
    segs = plan.segments
    for a, b in itertools.pairwise(segs):
        np.testing.assert_allclose(a.trajectory.qd_rad_s[-1], b.trajectory.qd_rad_s[0], atol=1e-9)
    # No stop at the stand-off: the arm moves where a retract hands over to a transit and
    # a transit to an approach; it stands still at the ties (and at both ends).
    for s in segs:
        speed_in = np.abs(s.trajectory.qd_rad_s[0]).max()
        if s.kind == "approach":
            assert speed_in > 1e-3
        if s.kind == "tie":
            assert np.abs(s.trajectory.qd_rad_s).max() == 0.0
    for move in plan.moves()[1:-1]:
        if move[0].kind != "tie":
            kinds = [s.kind for s in move]
            assert kinds == ["retract", "transit", "approach"]
            assert np.abs(move[0].trajectory.qd_rad_s[-1]).max() > 1e-3
    stopped = plan_tying(
        robot,
        _grid(),
        _q,
        cage=_cage(),
        ik=_ik,
        options=PlanOptions(**{**FAST.__dict__, "blend": False}),
        rng=np.random.default_rng(0),
    )
    assert plan.duration_s < stopped.duration_s


def test_the_return_to_the_start_blends_out_of_the_last_retract(
    setup: tuple[RobotModel, IKSolver, np.ndarray],
) -> None:
    """The cell's zone plans end back at the survey pose: the last retract hands over to
    the return at speed (no stop at the last stand-off), the return ends at rest on the
    start, limits kept; without blending it starts from rest."""
    robot, ik, q_home = setup
    opts = PlanOptions(**{**FAST.__dict__, "return_to_start": True})
    plan = plan_tying(
        robot, _grid(), q_home, cage=_cage(), ik=ik, options=opts, rng=np.random.default_rng(0)
    )
    *_, retract, home = plan.segments
    assert (retract.kind, home.kind, home.intersection) == ("retract", "transit", None)
    assert np.abs(retract.trajectory.qd_rad_s[-1]).max() > 1e-3
    np.testing.assert_allclose(retract.trajectory.qd_rad_s[-1], home.trajectory.qd_rad_s[0])
    np.testing.assert_allclose(home.trajectory.q_rad[-1], q_home, atol=1e-9)
    assert np.abs(home.trajectory.qd_rad_s[-1]).max() == 0.0
    assert limit_violations(plan.trajectory(), robot.limits) == []
    rest = plan_tying(
        robot,
        _grid(),
        q_home,
        cage=_cage(),
        ik=ik,
        options=PlanOptions(**{**opts.__dict__, "blend": False}),
        rng=np.random.default_rng(0),
    )
    assert np.abs(rest.segments[-1].trajectory.qd_rad_s[0]).max() == 0.0
    assert plan.duration_s < rest.duration_s


def test_every_move_of_the_plan_is_collision_checked(
    setup: tuple[RobotModel, IKSolver, np.ndarray],
) -> None:
    robot, ik, q_home = setup
    checked: list[np.ndarray] = []

    class Spy(CollisionChecker):
        def check_path(
            self, q_rad: np.ndarray, step_rad: float
        ) -> tuple[int, tuple[str, str] | None]:
            checked.append(np.asarray(q_rad).copy())
            return super().check_path(q_rad, step_rad)

    plan = plan_tying(
        robot, _grid(1, 3), q_home, cage=_cage(), ik=ik, options=FAST, checker=Spy(robot)
    )
    assert plan.tied == (0, 1, 2)

    def was_checked(traj: JointTrajectory) -> bool:
        # The same path (the retract retraces its approach, timed differently: its ends).
        ends = {(tuple(np.round(c[0], 9)), tuple(np.round(c[-1], 9))) for c in checked}
        fwd = (tuple(np.round(traj.q_rad[0], 9)), tuple(np.round(traj.q_rad[-1], 9)))
        return fwd in ends or fwd[::-1] in ends

    for s in plan.segments:
        if s.kind != "tie":
            assert was_checked(s.trajectory), s.trajectory.label
    # A transit cage (the bars' front) that a transit would enter: that crossing is
    # skipped with the collision as its reason, never planned through.
    front = CagePlane(np.array([CAGE_X_M - 0.20, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    plan2 = plan_tying(
        robot, _grid(1, 3), q_home, cage=_cage(), transit_cage=front, ik=ik, options=FAST
    )
    assert not plan2.tied
    assert all("collision: transit" in s.reason for s in plan2.skipped)


@pytest.mark.timeout(30)
def test_estop_stops_a_blended_move_within_one_control_period(blended: TyingPlan) -> None:
    move = next(
        m for m in blended.moves() if [s.kind for s in m] == ["retract", "transit", "approach"]
    )
    traj = JointTrajectory.concatenate([s.trajectory for s in move], "move")
    # Stop in the transit, where the arm is at speed (the blend at the stand-off).
    t_stop_s = move[0].duration_s + 0.5 * move[1].duration_s
    k_stop = round(t_stop_s / traj.period_s)
    assert np.abs(traj.qd_rad_s[k_stop]).max() > 0.05
    clock = HandOverClock(at_s=t_stop_s)
    world = SimWorld(clock=clock, q0_rad=tuple(traj.q_rad[0]))
    arm = SimArm(SimArmConfig(), world)
    arm.connect()

    def stop_then_resume() -> None:
        if clock.reached.wait(5.0):
            arm.stop()
        clock.resume.set()

    stopper = threading.Thread(target=stop_then_resume)
    stopper.start()
    res = arm.execute(traj)
    stopper.join(5.0)
    assert not res.completed and res.reason == "stopped"
    # No sample was streamed more than one control period after the stop.
    assert res.n_sent <= k_stop + 2
    assert res.stamps_s[-1] <= t_stop_s + traj.period_s + 1e-9
    np.testing.assert_array_equal(arm.joint_state().qd_rad_s, np.zeros(6))


def test_s_variants_are_eight_boustrophedons() -> None:
    u, v = np.meshgrid(np.arange(4) * 0.15, np.arange(3) * 0.15)
    u, v = u.ravel(), v.ravel()
    vs = s_variants(u, v)
    assert len(vs) == 8 and len(set(vs.values())) == 8
    for order in vs.values():
        assert sorted(order) == list(range(12))
        # Every hop is to a neighbour (one bar spacing): an S, never a jump back.
        hops = np.hypot(np.diff(u[list(order)]), np.diff(v[list(order)]))
        assert np.allclose(hops, 0.15)


def test_the_quickest_s_variant_begins_or_ends_at_the_corner_nearest_the_arm(
    setup: tuple[RobotModel, IKSolver, np.ndarray],
) -> None:
    robot, ik, _q = setup
    poses = _grid(3, 4)
    lim = robot.limits.scaled(0.9, 1.0, 1.0)
    for corner in (0, 3, 8, 11):  # the four corners of the 3 x 4 grid
        T = poses[corner].copy()
        T[:3, 3] += 0.10 * T[:3, 2]
        R_tool = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        q = ik.solve_or_raise(make_T(R_tool, T[:3, 3]), _q).q_rad
        best = choose_s_variant(robot, poses, q, lim, ik=ik, rng=np.random.default_rng(0))
        # A zone ends back where it started (the survey pose), so an S that ends at the
        # corner costs what one that starts there does.
        assert corner in (best.order[0], best.order[-1]), best.name
        assert best.estimate_s > 0.0
