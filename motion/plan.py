"""Tying plans: for each ordered intersection approach -> tie (dwell for the tool cycle) ->
retract, joined by joint-space transits; unreachable or colliding intersections are skipped
with a reason instead of failing the plan."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from motion.collision import CagePlane, CollisionChecker
from motion.errors import MotionInputError, PoseError
from motion.ik import IKSolver
from motion.model import RobotModel
from motion.targets import DEFAULT_STANDOFF_M, tool_targets
from motion.trajectory import (
    DEFAULT_PERIOD_S,
    CartesianLimits,
    cartesian_line,
    dwell,
    joint_motion,
    limit_violations,
)
from motion.types import JointTrajectory
from rebar_common.errors import MotionError
from rebar_common.se3 import Mat4, check_pose

Vec = npt.NDArray[np.float64]
SegmentKind = Literal["transit", "approach", "tie", "retract"]


@dataclass(frozen=True)
class PlanOptions:
    period_s: float = DEFAULT_PERIOD_S
    standoff_m: float = DEFAULT_STANDOFF_M
    tie_dwell_s: float = 0.8  # one cycle of the tying tool
    # Transits run at a fraction of the arm's limits; the lines have their own tool limits.
    transit_velocity_scale: float = 0.6
    transit_acceleration_scale: float = 0.5
    transit_jerk_scale: float = 0.5
    line: CartesianLimits = field(default_factory=CartesianLimits)
    collision_step_rad: float = 0.05
    cage_margin_m: float = 0.02
    self_collision: bool = True
    return_to_start: bool = False


@dataclass(frozen=True)
class PlanSegment:
    kind: SegmentKind
    intersection: int | None  # position in the input order; None for the final return
    trajectory: JointTrajectory
    start_s: float

    @property
    def duration_s(self) -> float:
        return self.trajectory.duration_s

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass(frozen=True)
class SkippedIntersection:
    intersection: int
    reason: str


@dataclass(frozen=True)
class TyingPlan:
    segments: tuple[PlanSegment, ...]
    skipped: tuple[SkippedIntersection, ...]
    tied: tuple[int, ...]
    q_start_rad: Vec
    limits_violations: int = 0
    collision_checks: int = 0
    note: str = ""  # e.g. why the optional return to the start was left out

    @property
    def duration_s(self) -> float:
        return self.segments[-1].end_s if self.segments else 0.0

    @property
    def q_end_rad(self) -> Vec:
        return self.segments[-1].trajectory.q_end_rad if self.segments else self.q_start_rad

    def timing(self) -> list[dict[str, object]]:
        """Per-segment timing rows: kind, intersection, start, duration."""
        return [
            {
                "kind": s.kind,
                "intersection": s.intersection,
                "start_s": round(s.start_s, 6),
                "duration_s": round(s.duration_s, 6),
            }
            for s in self.segments
        ]

    def duration_by_kind(self) -> dict[str, float]:
        out: dict[str, float] = {"transit": 0.0, "approach": 0.0, "tie": 0.0, "retract": 0.0}
        for s in self.segments:
            out[s.kind] += s.duration_s
        return out

    def trajectory(self, label: str = "tying_plan") -> JointTrajectory:
        """The whole plan as one trajectory (segments meet at rest, so it is continuous)."""
        if not self.segments:
            raise MotionError("the plan has no segments")
        return JointTrajectory.concatenate([s.trajectory for s in self.segments], label)


def plan_tying(
    robot: RobotModel,
    base_T_objs: Sequence[npt.ArrayLike],
    q_start_rad: npt.ArrayLike,
    *,
    cage: CagePlane | None = None,
    options: PlanOptions | None = None,
    ik: IKSolver | None = None,
    checker: CollisionChecker | None = None,
    rng: np.random.Generator | None = None,
) -> TyingPlan:
    """Plan the tying of intersections `base_T_objs` in the given order from `q_start_rad`.

    `rng` feeds IK's random restarts (only used when the other seeds fail). `ik` and
    `checker` may be passed in to reuse them across plans.
    """
    opt = options or PlanOptions()
    q_start = robot.check_q(q_start_rad, "q_start_rad")
    q_now = q_start
    poses: list[Mat4] = [
        check_pose(T, f"base_T_objs[{i}]", error=PoseError) for i, T in enumerate(base_T_objs)
    ]
    if opt.tie_dwell_s < 0.0 or not np.isfinite(opt.tie_dwell_s):
        raise MotionInputError(f"tie_dwell_s={opt.tie_dwell_s}: must be >= 0")
    solver = ik or IKSolver(robot)
    coll = checker or CollisionChecker(
        robot, self_collision=opt.self_collision, cage_margin_m=opt.cage_margin_m
    )
    coll.set_cage(cage, opt.cage_margin_m)
    transit_limits = robot.limits.scaled(
        opt.transit_velocity_scale, opt.transit_acceleration_scale, opt.transit_jerk_scale
    )
    names = robot.joint_names
    period = opt.period_s

    hit0 = coll.first_collision(q_now)
    if hit0 is not None:
        raise MotionInputError(f"q_start_rad is in collision ({hit0[0]} with {hit0[1]})")

    segments: list[PlanSegment] = []
    skipped: list[SkippedIntersection] = []
    tied: list[int] = []
    t_now = 0.0
    n_checks = 0
    n_violations = 0
    prev_tcp = robot.base_T_tcp(q_now)

    for i, b_T_obj in enumerate(poses):
        try:
            tgt = tool_targets(b_T_obj, previous_base_T_tcp=prev_tcp, standoff_m=opt.standoff_m)
            res = solver.solve(tgt.approach, q_now, rng, name=f"approach[{i}]")
            if not res.converged:
                skipped.append(SkippedIntersection(i, res.reason))
                continue
            line = cartesian_line(
                solver,
                tgt.approach,
                tgt.tie,
                res.q_rad,
                robot.limits,
                cartesian=opt.line,
                period_s=period,
                label=f"approach[{i}]",
                check=False,
            )
            approach = line.trajectory
            q_tie = approach.q_end_rad
            if robot.manipulability(q_tie) < solver.options.min_manipulability:
                skipped.append(SkippedIntersection(i, f"tie[{i}]: pose is near a singularity"))
                continue
            transit = joint_motion(
                q_now,
                res.q_rad,
                transit_limits,
                period_s=period,
                joint_names=names,
                label=f"transit[{i}]",
                check=False,
            )
            tie = dwell(
                q_tie, opt.tie_dwell_s, period_s=period, joint_names=names, label=f"tie[{i}]"
            )
            retract = approach.reversed(label=f"retract[{i}]")
        except MotionError as e:
            skipped.append(SkippedIntersection(i, str(e)))
            continue

        bad = limit_violations(transit, transit_limits) + limit_violations(approach, robot.limits)
        if bad:
            n_violations += len(bad)
            v = bad[0]
            skipped.append(
                SkippedIntersection(
                    i, f"{len(bad)} limit violation(s), first {v.kind} of joint {v.joint}"
                )
            )
            continue
        # The retract retraces the approach's states, so checking those covers both.
        hit = None
        for traj in (transit, approach):
            n, hit = coll.check_path(traj.q_rad, opt.collision_step_rad)
            n_checks += n
            if hit is not None:
                hit = (f"{traj.label}: {hit[0]}", hit[1])
                break
        if hit is not None:
            skipped.append(SkippedIntersection(i, f"collision: {hit[0]} with {hit[1]}"))
            continue

        steps: tuple[tuple[SegmentKind, JointTrajectory], ...] = (
            ("transit", transit),
            ("approach", approach),
            ("tie", tie),
            ("retract", retract),
        )
        for kind, traj in steps:
            segments.append(PlanSegment(kind, i, traj, t_now))
            t_now += traj.duration_s
        tied.append(i)
        q_now = retract.q_end_rad
        prev_tcp = tgt.tie

    return_note = ""
    if opt.return_to_start and segments:
        home = joint_motion(
            q_now, q_start, transit_limits, period_s=period, joint_names=names, label="return"
        )
        n, hit = coll.check_path(home.q_rad, opt.collision_step_rad)
        n_checks += n
        if hit is None:
            segments.append(PlanSegment("transit", None, home, t_now))
        else:
            return_note = f"return to start collides ({hit[0]} with {hit[1]}); left out"

    return TyingPlan(
        segments=tuple(segments),
        skipped=tuple(skipped),
        tied=tuple(tied),
        q_start_rad=q_start,
        limits_violations=n_violations,
        collision_checks=n_checks,
        note=return_note,
    )
