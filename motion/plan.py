"""Tying plans: for each ordered intersection approach -> tie (dwell for the tool cycle) ->
retract, joined by joint-space transits; unreachable or colliding intersections are skipped
with a reason instead of failing the plan.

Blending (`PlanOptions.blend`): the arm stops only where the tool path needs it, at each
tie. A retract leaves the layer along the tool axis and, instead of stopping at the
stand-off, runs on at its cruise speed into the transit, which is planned from that
moving state straight to the next approach entered at speed; the approach then slows to
rest on the crossing. The lines stay straight and at their own tool speed; only the
stand-off stops go. Where a blended transit cannot be planned inside the limits or
collides, the plan falls back to the stop at the stand-off for that transit
(`TyingPlan.blend_fallbacks`). Every segment, blended or not, is limit- and
collision-checked before it is kept.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from motion.collision import CagePlane, CollisionChecker
from motion.errors import MotionInputError, PoseError
from motion.ik import IKSolver
from motion.model import JointLimits, RobotModel
from motion.targets import DEFAULT_STANDOFF_M, tool_targets
from motion.trajectory import (
    DEFAULT_PERIOD_S,
    CartesianLimits,
    LinePath,
    State,
    cartesian_line,
    dwell,
    joint_motion,
    joint_motion_states,
    limit_violations,
)
from motion.types import JointTrajectory
from rebar_common.errors import MotionError
from rebar_common.se3 import Mat4, check_pose

Vec = npt.NDArray[np.float64]
SegmentKind = Literal["transit", "approach", "tie", "retract"]

#: The tying tool's nominal cycle (s), for plans made without the tool's own figure.
DEFAULT_TIE_DWELL_S = 1.2
#: The robot geometry that reaches into the layer to tie: the tool body on the flange.
REACHING_GEOMETRY = ("flange_0",)
#: A blended transit enters and leaves the lines at joint speeds and accelerations under
#: these fractions of the transit's own limits, so Ruckig has room to shape it.
BLEND_VELOCITY_FRACTION = 0.9
BLEND_ACCELERATION_FRACTION = 0.5


@dataclass(frozen=True)
class PlanOptions:
    period_s: float = DEFAULT_PERIOD_S
    standoff_m: float = DEFAULT_STANDOFF_M
    #: One cycle of the tying tool (the cell passes its tool's configured cycle).
    tie_dwell_s: float = DEFAULT_TIE_DWELL_S
    # Transits run at a fraction of the arm's limits; the lines have their own tool limits.
    transit_velocity_scale: float = 0.6
    transit_acceleration_scale: float = 0.5
    transit_jerk_scale: float = 0.5
    line: CartesianLimits = field(default_factory=CartesianLimits)
    collision_step_rad: float = 0.05
    cage_margin_m: float = 0.02
    self_collision: bool = True
    return_to_start: bool = False
    #: Leave each retract and enter each approach at speed (see the module docstring);
    #: False stops at every stand-off.
    blend: bool = True

    def transit_limits(self, limits: JointLimits) -> JointLimits:
        """The limits transits run at: the arm's `limits` scaled by the transit scales."""
        return limits.scaled(
            self.transit_velocity_scale, self.transit_acceleration_scale, self.transit_jerk_scale
        )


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
    #: Transits that had to stop at the stand-off because the blended one did not pass.
    blend_fallbacks: int = 0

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
        """The whole plan as one trajectory (segments meet in position and velocity)."""
        if not self.segments:
            raise MotionError("the plan has no segments")
        return JointTrajectory.concatenate([s.trajectory for s in self.segments], label)

    def moves(self) -> list[tuple[PlanSegment, ...]]:
        """The plan cut at its ties: each move runs from rest to rest (the start, a tie,
        the end), the tie segments alone. An arm driver streams each move as one
        trajectory: a blended join must never wait between two `execute` calls."""
        out: list[tuple[PlanSegment, ...]] = []
        run: list[PlanSegment] = []
        for s in self.segments:
            if s.kind == "tie":
                if run:
                    out.append(tuple(run))
                    run = []
                out.append((s,))
            else:
                run.append(s)
        if run:
            out.append(tuple(run))
        return out


@dataclass
class _Retract:
    """The last kept retract: its line, so it can be timed again to leave at speed."""

    index: int  # in the segment list
    path: LinePath
    label: str


def blend_speed(path: LinePath, at_end: bool, limits: JointLimits) -> float:
    """The tool speed (m/s) at which a transit under `limits` can take over from (or hand
    over to) the line at its end (or start): the line's cruise speed, or less where the
    joints' speeds or accelerations there would crowd the transit's limits."""
    _q, qd1, qdd1 = path.state(at_end, 1.0)  # per unit of tool speed (and its square)
    v = np.abs(qd1) + 1e-12
    a = np.abs(qdd1) + 1e-12
    return float(
        min(
            path.sd_max,
            np.min(BLEND_VELOCITY_FRACTION * limits.velocity_rad_s / v),
            np.min(np.sqrt(BLEND_ACCELERATION_FRACTION * limits.acceleration_rad_s2 / a)),
        )
    )


def _leave_retract(
    last: _Retract | None,
    q_now: Vec,
    sd_out: float,
    goal: State,
    limits: JointLimits,
    period_s: float,
    names: tuple[str, ...],
    label: str,
) -> tuple[JointTrajectory, JointTrajectory | None]:
    """The transit under `limits` from where the arm leaves the last retract (`last`,
    retimed to hand over at tool speed `sd_out`; at rest at `q_now` without one) to the
    state `goal`, and that retimed retract (None without one). Raises MotionError."""
    if last is None:
        zero = np.zeros_like(q_now)
        start: State = (q_now, zero, zero)
        retract = None
    else:
        retract = last.path.timed(0.0, sd_out, period_s=period_s, label=last.label)
        start = last.path.state(True, sd_out)
    transit = joint_motion_states(
        start, goal, limits, period_s=period_s, joint_names=names, label=label
    )
    return transit, retract


def _return_home(
    last: _Retract | None,
    q_now: Vec,
    q_start: Vec,
    limits: JointLimits,
    line_limits: JointLimits,
    period_s: float,
    names: tuple[str, ...],
    check: Callable[[JointTrajectory], tuple[str, str] | None],
) -> tuple[tuple[JointTrajectory, JointTrajectory | None] | None, tuple[str, str] | None]:
    """The move back to `q_start` after the last tie under `limits`, blended out of the
    last retract (`last`, kept under `line_limits`) where both keep their limits and the
    move clears the cage, else from rest: ((return, retimed retract or None), None), or
    (None, the colliding pair)."""
    if last is not None:
        zero = np.zeros_like(q_start)
        try:
            home, retract = _leave_retract(
                last,
                q_now,
                blend_speed(last.path, True, limits),
                (q_start, zero, zero),
                limits,
                period_s,
                names,
                "return",
            )
        except MotionError:
            pass
        else:
            assert retract is not None  # left from the last retract
            bad = limit_violations(home, limits) + limit_violations(retract, line_limits)
            if not bad and check(home) is None:
                return (home, retract), None
    home = joint_motion(
        q_now, q_start, limits, period_s=period_s, joint_names=names, label="return"
    )
    rest_hit = check(home)
    return ((home, None), None) if rest_hit is None else (None, rest_hit)


def plan_tying(
    robot: RobotModel,
    base_T_objs: Sequence[npt.ArrayLike],
    q_start_rad: npt.ArrayLike,
    *,
    cage: CagePlane | None = None,
    transit_cage: CagePlane | None = None,
    options: PlanOptions | None = None,
    ik: IKSolver | None = None,
    checker: CollisionChecker | None = None,
    rng: np.random.Generator | None = None,
) -> TyingPlan:
    """Plan the tying of intersections `base_T_objs` in the given order from `q_start_rad`.

    `cage` is what the lines into the layer are checked against (it starts behind the
    crossings: the tool reaches in to tie); `transit_cage` (default: `cage`) what the
    transits are checked against, the bars' front surface where it is known. `rng` feeds
    IK's random restarts (only used when the other seeds fail). `ik` and `checker` may be
    passed in to reuse them across plans.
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
    transit_plane = transit_cage if transit_cage is not None else cage
    coll.set_cage(cage, opt.cage_margin_m)
    transit_limits = opt.transit_limits(robot.limits)
    names = robot.joint_names
    period = opt.period_s

    hit0 = coll.first_collision(q_now)
    if hit0 is not None:
        raise MotionInputError(f"q_start_rad is in collision ({hit0[0]} with {hit0[1]})")

    # (kind, intersection, trajectory); start times are laid out at the end, since a kept
    # retract is timed again when the next transit blends out of it.
    parts: list[tuple[SegmentKind, int | None, JointTrajectory]] = []
    skipped: list[SkippedIntersection] = []
    tied: list[int] = []
    n_checks = 0
    n_violations = 0
    fallbacks = 0
    prev_tcp = robot.base_T_tcp(q_now)
    last: _Retract | None = None

    def check_transit(traj: JointTrajectory) -> tuple[str, str] | None:
        nonlocal n_checks
        coll.set_cage(transit_plane, opt.cage_margin_m)
        try:
            n, hit = coll.check_path(traj.q_rad, opt.collision_step_rad)
        finally:
            coll.set_cage(cage, opt.cage_margin_m)
        n_checks += n
        return hit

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
            approach_rest = line.trajectory
            path = line.path
            if path is None:  # cartesian_line always gives its path
                raise MotionError(f"approach[{i}]: the line has no path")
            q_tie = approach_rest.q_end_rad
            if robot.manipulability(q_tie) < solver.options.min_manipulability:
                skipped.append(SkippedIntersection(i, f"tie[{i}]: pose is near a singularity"))
                continue
            tie = dwell(
                q_tie, opt.tie_dwell_s, period_s=period, joint_names=names, label=f"tie[{i}]"
            )
        except MotionError as e:
            skipped.append(SkippedIntersection(i, str(e)))
            continue

        bad = limit_violations(approach_rest, robot.limits)
        if bad:
            n_violations += len(bad)
            v = bad[0]
            skipped.append(
                SkippedIntersection(
                    i, f"{len(bad)} limit violation(s), first {v.kind} of joint {v.joint}"
                )
            )
            continue
        # The line's states are the same however it is timed, and the retract retraces
        # them: checking them once covers the approach and the retract.
        n, hit = coll.check_path(approach_rest.q_rad, opt.collision_step_rad)
        n_checks += n
        if hit is None and transit_cage is not None:
            # Only the tool reaches into the layer: the rest of the arm keeps clear of the
            # bars' front on the lines too (on an inclined layer the forearm hangs toward
            # the layer below the crossing).
            front = coll.exempting(REACHING_GEOMETRY)
            front.set_cage(transit_cage, opt.cage_margin_m)
            n, hit = front.check_path(approach_rest.q_rad, opt.collision_step_rad)
            n_checks += n
        if hit is not None:
            skipped.append(
                SkippedIntersection(i, f"collision: approach[{i}]: {hit[0]} with {hit[1]}")
            )
            continue

        # The transit into this approach: blended first, then stopping at the stand-off.
        tries: list[tuple[float, float]] = []
        if opt.blend:
            sd_in = blend_speed(path, False, transit_limits)
            sd_out = 0.0 if last is None else blend_speed(last.path, True, transit_limits)
            tries.append((sd_in, sd_out))
        tries.append((0.0, 0.0))
        kept: tuple[JointTrajectory, JointTrajectory, JointTrajectory | None] | None = None
        reason = ""
        for k, (sd_in, sd_out) in enumerate(tries):
            rest = k == len(tries) - 1
            try:
                approach = path.timed(sd_in, 0.0, period_s=period, label=f"approach[{i}]")
                transit, prev_retract = _leave_retract(
                    last,
                    q_now,
                    sd_out,
                    path.state(False, sd_in),
                    transit_limits,
                    period,
                    names,
                    f"transit[{i}]",
                )
            except MotionError as e:
                reason = str(e)
                continue
            bad = limit_violations(transit, transit_limits) + limit_violations(
                approach, robot.limits
            )
            if prev_retract is not None:
                bad += limit_violations(prev_retract, robot.limits)
            if bad:
                if rest:
                    n_violations += len(bad)
                v = bad[0]
                reason = f"{len(bad)} limit violation(s), first {v.kind} of joint {v.joint}"
                continue
            hit = check_transit(transit)
            if hit is not None:
                reason = f"collision: transit[{i}]: {hit[0]} with {hit[1]}"
                continue
            kept = (transit, approach, prev_retract)
            fallbacks += int(opt.blend and rest)
            break
        if kept is None:
            skipped.append(SkippedIntersection(i, reason))
            continue

        transit, approach, prev_retract = kept
        if last is not None and prev_retract is not None:
            parts[last.index] = ("retract", parts[last.index][1], prev_retract)
        back = path.reversed()
        retract = back.timed(0.0, 0.0, period_s=period, label=f"retract[{i}]")
        parts += [
            ("transit", i, transit),
            ("approach", i, approach),
            ("tie", i, tie),
            ("retract", i, retract),
        ]
        last = _Retract(len(parts) - 1, back, f"retract[{i}]")
        tied.append(i)
        q_now = retract.q_end_rad
        prev_tcp = tgt.tie

    return_note = ""
    if opt.return_to_start and parts:
        home, hit = _return_home(
            last if opt.blend else None,
            q_now,
            q_start,
            transit_limits,
            robot.limits,
            period,
            names,
            check_transit,
        )
        if hit is None and home is not None:
            if last is not None and home[1] is not None:
                parts[last.index] = ("retract", parts[last.index][1], home[1])
            parts.append(("transit", None, home[0]))
        elif hit is not None:
            return_note = f"return to start collides ({hit[0]} with {hit[1]}); left out"

    segments: list[PlanSegment] = []
    t_now = 0.0
    for kind, idx, traj in parts:
        segments.append(PlanSegment(kind, idx, traj, t_now))
        t_now += traj.duration_s
    return TyingPlan(
        segments=tuple(segments),
        skipped=tuple(skipped),
        tied=tuple(tied),
        q_start_rad=q_start,
        limits_violations=n_violations,
        collision_checks=n_checks,
        note=return_note,
        blend_fallbacks=fallbacks,
    )
