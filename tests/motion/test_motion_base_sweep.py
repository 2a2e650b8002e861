"""Robot-to-cage clearance along base moves: exact geometry on simple parts, the UR arm's
own capsules, resuming part way, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motion.base_sweep import (
    BaseLeg,
    BaseSweepCollision,
    Footprint,
    RobotParts,
    check_base_sweep,
    robot_parts,
    sample_base_path,
    sweep_clearance,
)
from motion.collision import CagePlane
from motion.errors import MotionInputError
from motion.model import RobotModel

# Cage front 1.0 m ahead of the turning centre, facing the robot.
CAGE = CagePlane(np.array([1.0, 0.0, 0.5]), np.array([-1.0, 0.0, 0.0]))


def point(x: float, y: float, z: float = 0.5, r: float = 0.0) -> RobotParts:
    p = np.array([[x, y, z]])
    return RobotParts(p, p.copy(), np.array([r]), ("p",))


def test_standing_still_is_the_plain_distance() -> None:
    res = sweep_clearance(point(0.6, 0.0, r=0.05), CAGE, [])
    assert res.min_clearance_m == pytest.approx(0.35)
    assert res.samples == 1


def test_a_turn_swings_an_offset_point_toward_the_cage() -> None:
    # (0.5, 0.3) is 0.583 m from the turning centre at +31 deg: turning clockwise swings
    # it through straight ahead, where it is 1 - 0.583 m from the cage.
    parts = point(0.5, 0.3)
    radius = math.hypot(0.5, 0.3)
    away = sweep_clearance(parts, CAGE, [BaseLeg("turn", math.pi / 2)])
    assert away.min_clearance_m == pytest.approx(0.5)  # turning away: the start is nearest
    toward = sweep_clearance(parts, CAGE, [BaseLeg("turn", -math.pi / 2)], step_m=0.005)
    assert toward.min_clearance_m == pytest.approx(1.0 - radius, abs=1e-4)
    assert toward.pose_xy_yaw[2] == pytest.approx(-math.atan2(0.3, 0.5), abs=0.01)


def test_driving_toward_and_along_the_cage() -> None:
    parts = point(0.6, 0.0)
    res = sweep_clearance(parts, CAGE, [BaseLeg("drive", 0.3)])
    assert res.min_clearance_m == pytest.approx(0.1)
    # Turned to drive along the cage, the distance holds.
    along = [BaseLeg("turn", math.pi / 2), BaseLeg("drive", 0.45), BaseLeg("turn", -math.pi / 2)]
    res = sweep_clearance(point(0.0, 0.0), CAGE, along)
    assert res.min_clearance_m == pytest.approx(1.0)


def test_inclined_cage_uses_the_height_of_each_part() -> None:
    # Front surface leaning back 30 deg: a high part is further from it than a low one.
    n = np.array([-math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    cage = CagePlane(np.array([1.0, 0.0, 0.0]), n)
    low = sweep_clearance(point(0.5, 0.0, z=0.0), cage, []).min_clearance_m
    high = sweep_clearance(point(0.5, 0.0, z=1.0), cage, []).min_clearance_m
    assert high - low == pytest.approx(math.sin(math.radians(30)))


def test_check_raises_naming_the_part_and_leg() -> None:
    parts = point(0.5, 0.3)
    with pytest.raises(BaseSweepCollision, match=r"bring p to 0\.41\d m .*leg 1") as err:
        check_base_sweep(parts, CAGE, [BaseLeg("drive", 0.0), BaseLeg("turn", -math.pi / 2)], 0.45)
    assert err.value.code == "base_sweep_collision"
    ok = check_base_sweep(parts, CAGE, [BaseLeg("turn", math.pi / 2)], 0.45)
    assert ok.min_clearance_m >= 0.45


def test_resumed_part_way_checks_only_the_rest() -> None:
    parts = point(0.5, 0.3)
    legs = [BaseLeg("turn", -math.pi / 2)]
    full = sweep_clearance(parts, CAGE, legs).min_clearance_m
    # Resumed at -60 deg, past the nearest point (-31 deg): only the rest is swept.
    rest = sweep_clearance(
        parts, CAGE, [BaseLeg("turn", -math.pi / 6)], start_xy_yaw=(0.0, 0.0, -math.pi / 3)
    )
    assert rest.min_clearance_m > full + 0.05


def test_samples_bound_the_travel_of_the_farthest_part() -> None:
    poses, leg_of = sample_base_path(
        [BaseLeg("turn", math.pi / 2), BaseLeg("drive", 0.5)], reach_m=1.0, step_m=0.01
    )
    dyaw = np.abs(np.diff(poses[:, 2]))
    dxy = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    assert dyaw.max() * 1.0 <= 0.01 + 1e-12 and dxy.max() <= 0.01 + 1e-12
    assert list(np.unique(leg_of)) == [0, 1]
    assert poses[-1] == pytest.approx([0.0, 0.5, math.pi / 2])


def test_ur_survey_pose_parts_and_the_elbow_on_the_turn() -> None:
    from motion.ik import IKSolver

    robot = RobotModel.ur("ur10e", tcp_offset_m=0.25)
    seed = np.array([np.pi, -2.0, -1.9, -2.4, -np.pi / 2, 0.0])
    R = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], axis=1)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (0.6, 0.0, 0.72)
    q = IKSolver(robot).solve_or_raise(T, seed, np.random.default_rng(0), name="survey").q_rad
    parts = robot_parts(robot, q, tool_radius_m=0.06, footprint=Footprint())
    assert "tool" in parts.names and sum(n.startswith("chassis") for n in parts.names) == 8
    k = parts.names.index("tool")
    assert parts.b_m[k] == pytest.approx(robot.base_T_tcp(q)[:3, 3])
    assert parts.a_m[k] == pytest.approx(robot.base_T_flange(q)[:3, 3])
    cage = CagePlane(np.array([1.02, 0.0, 0.7]), np.array([-1.0, 0.0, 0.0]))
    still = sweep_clearance(parts, cage, []).min_clearance_m
    # The tool tip (0.6 m out, on the axis) is nearest at rest: 1.02 - 0.6 - 0.06.
    assert still == pytest.approx(0.36, abs=1e-6)
    # Turning a quarter swings the elbow (off the axis) nearer than anything was at rest.
    turned = sweep_clearance(parts, cage, [BaseLeg("turn", math.pi / 2)])
    assert turned.min_clearance_m < still - 0.02 and turned.part != "tool"


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: BaseLeg("hop", 1.0), "kind"),  # type: ignore[arg-type]
        (lambda: BaseLeg("drive", float("nan")), "finite"),
        (lambda: Footprint(front_m=-0.1), "front_m"),
        (lambda: sample_base_path([], reach_m=1.0, step_m=0.0), "step_m"),
        (
            lambda: robot_parts(RobotModel.ur("ur10e"), np.zeros(6), tool_radius_m=-1.0),
            "tool_radius_m",
        ),
        (lambda: robot_parts(RobotModel.ur("ur10e"), np.zeros(5)), "q_rad"),
    ],
)
def test_bad_input_is_a_typed_error(make: object, match: str) -> None:
    with pytest.raises(MotionInputError, match=match):
        make()  # type: ignore[operator]
