"""Jerk-limited trajectories sampled at the controller period.

Joint-space motions use the community Ruckig (state-to-state only: a motion through several
waypoints is a chain of rest-to-rest segments; Ruckig Pro and its cloud API are never used).
Straight-line Cartesian motions solve IK every few millimetres along the line, fit a spline
q(s) over the arc length s and time-parameterise s(t) with a one-dimensional Ruckig profile
whose limits keep every joint inside its own. Every trajectory is checked against the joint
limits after sampling.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import ruckig
from scipy.interpolate import CubicSpline

from motion.errors import LimitsError, PoseError, TrajectoryError, UnreachableError
from motion.ik import IKSolver
from motion.model import JointLimits
from motion.types import JointTrajectory
from rebar_common.se3 import Mat4, check_pose, make_T, rotation_angle_rad

Vec = npt.NDArray[np.float64]

DEFAULT_PERIOD_S = 0.002  # a UR e-series controller runs at 500 Hz
MAX_LINE_STEP_M = 0.005

_OK = (ruckig.Result.Working, ruckig.Result.Finished)


@dataclass(frozen=True)
class CartesianLimits:
    """Limits on the tool's speed along a straight line (m/s, m/s^2, m/s^3)."""

    velocity_m_s: float = 0.15
    acceleration_m_s2: float = 0.8
    jerk_m_s3: float = 8.0

    def __post_init__(self) -> None:
        for name in ("velocity_m_s", "acceleration_m_s2", "jerk_m_s3"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise LimitsError(f"CartesianLimits.{name}={v}: must be positive")


@dataclass(frozen=True)
class LimitViolation:
    kind: str  # "position" | "velocity" | "acceleration"
    joint: int
    sample: int
    value: float
    limit: float


def _check_period(period_s: float) -> None:
    if not (np.isfinite(period_s) and 0.0 < period_s <= 0.1):
        raise TrajectoryError(f"period_s={period_s}: expected 0 < period_s <= 0.1 s")


def _sample_profiles(traj: ruckig.Trajectory, t_s: Vec) -> tuple[Vec, Vec]:
    """Positions and velocities of a Ruckig trajectory at times `t_s`, vectorised.

    Each DOF's profile is seven constant-jerk phases; evaluating the polynomials with numpy
    costs far less than one `at_time` call per sample from Python.
    """
    profiles = traj.profiles[0]
    n = len(profiles)
    q = np.empty((t_s.size, n))
    qd = np.empty((t_s.size, n))
    for k, pr in enumerate(profiles):
        if pr.brake.duration > 0.0 or pr.accel.duration > 0.0:
            # Only for starts outside the limits, which rest-to-rest motions never have.
            for i, t in enumerate(t_s):
                p, v, _ = traj.at_time(float(t))
                q[i, k], qd[i, k] = p[k], v[k]
            continue
        dur = np.asarray(pr.t, dtype=np.float64)
        bounds = np.concatenate(([0.0], np.cumsum(dur)))
        idx = np.clip(np.searchsorted(bounds, t_s, side="right") - 1, 0, 6)
        dt = np.minimum(t_s - bounds[idx], dur[idx])
        j = np.asarray(pr.j)[idx]
        a0 = np.asarray(pr.a)[idx]
        v0 = np.asarray(pr.v)[idx]
        p0 = np.asarray(pr.p)[idx]
        q[:, k] = p0 + dt * (v0 + dt * (a0 / 2.0 + dt * j / 6.0))
        qd[:, k] = v0 + dt * (a0 + dt * j / 2.0)
    return q, qd


def _ruckig_rest_to_rest(
    start: Vec, goal: Vec, v_max: Vec, a_max: Vec, j_max: Vec, period_s: float, what: str
) -> tuple[Vec, Vec]:
    zero = np.zeros_like(start)
    return _ruckig_states(
        (start, zero, zero), (goal, zero, zero), v_max, a_max, j_max, period_s, what
    )


State = tuple[Vec, Vec, Vec]  # position, velocity, acceleration


def _ruckig_states(
    start: State, goal: State, v_max: Vec, a_max: Vec, j_max: Vec, period_s: float, what: str
) -> tuple[Vec, Vec]:
    """A time-synchronised jerk-limited motion between two full states (positions,
    velocities, accelerations), sampled at `period_s`; the last sample is the goal."""
    n = start[0].size
    otg = ruckig.Ruckig(n, period_s)
    inp = ruckig.InputParameter(n)
    inp.current_position = start[0].tolist()
    inp.current_velocity = start[1].tolist()
    inp.current_acceleration = start[2].tolist()
    inp.target_position = goal[0].tolist()
    inp.target_velocity = goal[1].tolist()
    inp.target_acceleration = goal[2].tolist()
    inp.max_velocity = v_max.tolist()
    inp.max_acceleration = a_max.tolist()
    inp.max_jerk = j_max.tolist()
    # Durations on the controller grid, so the last sample lands exactly on the goal.
    inp.duration_discretization = ruckig.DurationDiscretization.Discrete
    traj = ruckig.Trajectory(n)
    try:
        res = otg.calculate(inp, traj)
    except RuntimeError as e:
        raise TrajectoryError(f"{what}: Ruckig rejected the input ({e})") from e
    if res not in _OK:
        raise TrajectoryError(f"{what}: Ruckig failed ({res})")
    n_steps = round(traj.duration / period_s)
    t = np.minimum(np.arange(n_steps + 1) * period_s, traj.duration)
    q, qd = _sample_profiles(traj, t)
    q[-1], qd[-1] = goal[0], goal[1]
    return q, qd


def joint_motion(
    q_start_rad: npt.ArrayLike,
    q_goal_rad: npt.ArrayLike,
    limits: JointLimits,
    *,
    period_s: float = DEFAULT_PERIOD_S,
    joint_names: tuple[str, ...] = (),
    label: str = "joint_motion",
    check: bool = True,
) -> JointTrajectory:
    """Time-synchronised, jerk-limited rest-to-rest motion in joint space.

    With `check`, the samples are checked against `limits` (TrajectoryError on a violation);
    callers that count violations themselves pass False.
    """
    _check_period(period_s)
    q0 = _joint_vector(q_start_rad, limits, "q_start_rad")
    q1 = _joint_vector(q_goal_rad, limits, "q_goal_rad")
    q, qd = _ruckig_rest_to_rest(
        q0,
        q1,
        limits.velocity_rad_s,
        limits.acceleration_rad_s2,
        limits.jerk_rad_s3,
        period_s,
        label,
    )
    traj = JointTrajectory(q, qd, period_s, joint_names, label)
    if check:
        check_limits(traj, limits)
    return traj


def joint_motion_states(
    start: State,
    goal: State,
    limits: JointLimits,
    *,
    period_s: float = DEFAULT_PERIOD_S,
    joint_names: tuple[str, ...] = (),
    label: str = "joint_motion",
) -> JointTrajectory:
    """A jerk-limited joint motion from one moving state to another (a transit that
    leaves a line and enters the next at speed instead of stopping at either end).

    Both states must lie inside `limits` (velocity and acceleration); the samples are not
    checked here: the caller counts the violations."""
    _check_period(period_s)
    q0 = _joint_vector(start[0], limits, "start position")
    q1 = _joint_vector(goal[0], limits, "goal position")
    vecs = [np.asarray(v, dtype=np.float64).reshape(-1) for v in (*start[1:], *goal[1:])]
    for v, lim, what in zip(
        vecs,
        (limits.velocity_rad_s, limits.acceleration_rad_s2) * 2,
        ("start velocity", "start acceleration", "goal velocity", "goal acceleration"),
        strict=True,
    ):
        if v.shape != (limits.n,) or not np.isfinite(v).all():
            raise TrajectoryError(f"{label}: {what} is not {limits.n} finite values")
        if (np.abs(v) > lim).any():
            raise TrajectoryError(f"{label}: {what} {v.round(4).tolist()} exceeds the limits")
    q, qd = _ruckig_states(
        (q0, vecs[0], vecs[1]),
        (q1, vecs[2], vecs[3]),
        limits.velocity_rad_s,
        limits.acceleration_rad_s2,
        limits.jerk_rad_s3,
        period_s,
        label,
    )
    return JointTrajectory(q, qd, period_s, joint_names, label)


def joint_motion_chain(
    waypoints_rad: Sequence[npt.ArrayLike],
    limits: JointLimits,
    *,
    period_s: float = DEFAULT_PERIOD_S,
    joint_names: tuple[str, ...] = (),
    label: str = "joint_chain",
) -> JointTrajectory:
    """Rest-to-rest segments through each waypoint in turn (state-to-state Ruckig only)."""
    if len(waypoints_rad) < 2:
        raise TrajectoryError(f"{label}: a chain needs at least two waypoints")
    parts = [
        joint_motion(
            a, b, limits, period_s=period_s, joint_names=joint_names, label=f"{label}[{i}]"
        )
        for i, (a, b) in enumerate(itertools.pairwise(waypoints_rad))
    ]
    return JointTrajectory.concatenate(parts, label)


def dwell(
    q_rad: npt.ArrayLike,
    duration_s: float,
    *,
    period_s: float = DEFAULT_PERIOD_S,
    joint_names: tuple[str, ...] = (),
    label: str = "dwell",
) -> JointTrajectory:
    """Hold `q_rad` for `duration_s` (rounded up to the controller period)."""
    _check_period(period_s)
    if not (np.isfinite(duration_s) and duration_s >= 0.0):
        raise TrajectoryError(f"{label}: duration_s={duration_s} must be >= 0")
    q = np.asarray(q_rad, dtype=np.float64).reshape(1, -1)
    n = int(np.ceil(duration_s / period_s - 1e-9)) + 1
    return JointTrajectory(
        np.repeat(q, n, axis=0), np.zeros((n, q.shape[1])), period_s, joint_names, label
    )


@dataclass(frozen=True)
class CartesianLine:
    """A straight tool line: the sampled trajectory and the IK knots along it."""

    trajectory: JointTrajectory
    knots_q_rad: Vec  # (n_knots, n_joints), IK at each knot
    knots_s_m: Vec  # arc length of each knot along the line
    path: LinePath | None = None  # to time the same line again (`LinePath.timed`)


def _interpolate_pose(a_T_b: Mat4, a_T_c: Mat4, u: float) -> Mat4:
    """Linear in position, geodesic (constant angular rate) in orientation."""
    p = (1.0 - u) * a_T_b[:3, 3] + u * a_T_c[:3, 3]
    R_bc = a_T_b[:3, :3].T @ a_T_c[:3, :3]
    if rotation_angle_rad(R_bc) < 1e-12:
        return make_T(a_T_b[:3, :3], p)
    return make_T(a_T_b[:3, :3] @ pin.exp3(u * pin.log3(R_bc)), p)


def cartesian_line(
    ik: IKSolver,
    base_T_start: npt.ArrayLike,
    base_T_goal: npt.ArrayLike,
    q_start_rad: npt.ArrayLike,
    limits: JointLimits,
    *,
    cartesian: CartesianLimits | None = None,
    period_s: float = DEFAULT_PERIOD_S,
    max_step_m: float = MAX_LINE_STEP_M,
    max_step_rad: float = 0.05,
    label: str = "line",
    check: bool = True,
) -> CartesianLine:
    """Straight-line tool motion from `base_T_start` (reached at `q_start_rad`) to `base_T_goal`.

    IK is solved at knots at most `max_step_m` apart (seeded by the previous knot, so the arm
    stays on one branch); a jump of more than `max_step_rad` between knots (a branch switch
    or a singularity) raises UnreachableError.
    """
    _check_period(period_s)
    lim_c = cartesian or CartesianLimits()
    if not (np.isfinite(max_step_m) and 0.0 < max_step_m <= MAX_LINE_STEP_M):
        raise TrajectoryError(f"{label}: max_step_m={max_step_m}: expected 0 < step <= 5 mm")
    T0 = check_pose(base_T_start, "base_T_start", error=PoseError)
    T1 = check_pose(base_T_goal, "base_T_goal", error=PoseError)
    q = _joint_vector(q_start_rad, limits, "q_start_rad")
    length_m = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    if length_m < 1e-6:
        raise TrajectoryError(f"{label}: start and goal are the same point")
    n_int = max(int(np.ceil(length_m / max_step_m - 1e-9)), 2)
    knots = np.empty((n_int + 1, q.size))
    # The start pose itself is polished, so the line starts exactly where the arm is asked to.
    q, ok, pos, _, _ = ik.refine(T0, q, 10)
    if not ok:
        raise UnreachableError(f"{label}: q_start_rad does not reach base_T_start ({pos:.2e} m)")
    knots[0] = q
    q_prev = q
    for k in range(1, n_int + 1):
        Tk = _interpolate_pose(T0, T1, k / n_int)
        # Linear extrapolation from the last two knots starts each solve within O(step^2),
        # and the inner knots only need to be far below the path tolerance.
        q_guess = 2.0 * q - q_prev if k > 1 else q
        q_next, ok, pos, rot, _ = ik.refine(Tk, q_guess, 20, None if k == n_int else 1e-8)
        if not ok:
            raise UnreachableError(
                f"{label}: IK fails at {k}/{n_int} along the line ({pos:.2e} m, {rot:.2e} rad)"
            )
        jump = float(np.abs(q_next - q).max())
        if jump > max_step_rad:
            raise UnreachableError(
                f"{label}: joints jump {jump:.3f} rad between knots {k - 1} and {k} "
                "(singularity or branch switch on the line)"
            )
        q_prev = q
        knots[k] = q = q_next
    path = LinePath.from_knots(knots, length_m, limits, lim_c, ik.robot.joint_names)
    traj = path.timed(period_s=period_s, label=label)
    if check:
        check_limits(traj, limits)
    return CartesianLine(traj, knots, path.knots_s_m, path)


class _MirroredSpline:
    """q(L - s) of a spline q(s) on [0, L], with its derivatives: the path of a line run
    backwards, without fitting a second spline (the mirror of a not-a-knot cubic spline is
    the not-a-knot spline of the mirrored knots)."""

    def __init__(self, spline: CubicSpline | _MirroredSpline, length_m: float) -> None:
        self._spline = spline
        self._length_m = length_m

    def __call__(self, s: npt.ArrayLike, nu: int = 0) -> Vec:
        d = self._spline(self._length_m - np.asarray(s, dtype=np.float64), nu)
        return np.asarray(-d if nu % 2 else d, dtype=np.float64)


@dataclass(frozen=True)
class LinePath:
    """A straight tool line as a joint path q(s) over its arc length s, with the limits
    on s(t) that keep every joint inside its own; timed with any speeds at its ends
    (`timed`), so a line can be entered or left at speed and blended into a transit."""

    knots_q_rad: Vec
    knots_s_m: Vec
    spline: CubicSpline | _MirroredSpline
    sd_max: float
    sdd_max: float
    sddd_max: float
    joint_names: tuple[str, ...] = ()

    @property
    def length_m(self) -> float:
        return float(self.knots_s_m[-1])

    @classmethod
    def from_knots(
        cls,
        knots: Vec,
        length_m: float,
        limits: JointLimits,
        cartesian: CartesianLimits,
        joint_names: tuple[str, ...] = (),
    ) -> LinePath:
        s = np.linspace(0.0, length_m, knots.shape[0])
        spline = CubicSpline(s, knots, axis=0)
        d1 = spline(s, 1)
        d2 = spline(s, 2)
        d3 = spline(s, 3)
        dq_ds = np.abs(d1).max(axis=0) + 1e-12
        d2q_ds2 = np.abs(d2).max(axis=0) + 1e-12
        d3q_ds3 = np.abs(d3).max(axis=0) + 1e-12
        v_j, a_j, j_j = limits.velocity_rad_s, limits.acceleration_rad_s2, limits.jerk_rad_s3
        # Chain rule: qd = q' sd, qdd = q' sdd + q'' sd^2, qddd = q' sddd + 3 q'' sd sdd +
        # q''' sd^3. Share each joint limit between the terms so the sum stays under it.
        sd = min(
            cartesian.velocity_m_s,
            float(np.min(0.95 * v_j / dq_ds)),
            float(np.min(np.sqrt(0.25 * a_j / d2q_ds2))),
            float(np.min(np.cbrt(0.2 * j_j / d3q_ds3))),
        )
        sdd = min(cartesian.acceleration_m_s2, float(np.min(0.7 * a_j / dq_ds)))
        sdd = min(sdd, float(np.min(0.3 * j_j / (3.0 * d2q_ds2 * sd))))
        sddd = min(cartesian.jerk_m_s3, float(np.min(0.45 * j_j / dq_ds)))
        return cls(np.asarray(knots, dtype=np.float64), s, spline, sd, sdd, sddd, joint_names)

    def reversed(self) -> LinePath:
        """The same line run from its end to its start."""
        knots = self.knots_q_rad[::-1].copy()
        s = self.knots_s_m
        return LinePath(
            knots,
            s.copy(),
            _MirroredSpline(self.spline, self.length_m),
            self.sd_max,
            self.sdd_max,
            self.sddd_max,
            self.joint_names,
        )

    def state(self, at_end: bool, sd: float) -> State:
        """Joint position, velocity and acceleration at the start (or the end) of the line
        while the tool moves along it at `sd` (m/s) without accelerating."""
        s = self.length_m if at_end else 0.0
        q = np.asarray(self.knots_q_rad[-1 if at_end else 0], dtype=np.float64)
        return (
            q,
            np.asarray(self.spline(s, 1) * sd, dtype=np.float64),
            np.asarray(self.spline(s, 2) * sd * sd, dtype=np.float64),
        )

    def timed(
        self,
        sd_start: float = 0.0,
        sd_end: float = 0.0,
        *,
        period_s: float = DEFAULT_PERIOD_S,
        label: str = "line",
    ) -> JointTrajectory:
        """The line timed from tool speed `sd_start` to `sd_end` (m/s, at most `sd_max`)."""
        _check_period(period_s)
        for what, v in (("sd_start", sd_start), ("sd_end", sd_end)):
            if not (np.isfinite(v) and 0.0 <= v <= self.sd_max * (1 + 1e-9)):
                raise TrajectoryError(
                    f"{label}: {what}={v} m/s: expected 0 <= speed <= {self.sd_max:.4f}"
                )
        L = self.length_m
        z = np.zeros(1)
        s_t, sd_t = _ruckig_states(
            (z, np.array([min(sd_start, self.sd_max)]), z),
            (np.array([L]), np.array([min(sd_end, self.sd_max)]), z),
            np.array([self.sd_max]),
            np.array([self.sdd_max]),
            np.array([self.sddd_max]),
            period_s,
            label,
        )
        s_t = np.clip(s_t[:, 0], 0.0, L)
        q_t = self.spline(s_t)
        qd_t = self.spline(s_t, 1) * sd_t[:, 0:1]
        q_t[0], q_t[-1] = self.knots_q_rad[0], self.knots_q_rad[-1]
        if sd_start == 0.0:
            qd_t[0] = 0.0
        if sd_end == 0.0:
            qd_t[-1] = 0.0
        return JointTrajectory(q_t, qd_t, period_s, self.joint_names, label)


def _joint_vector(q: npt.ArrayLike, limits: JointLimits, name: str) -> Vec:
    try:
        v = np.asarray(q, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise TrajectoryError(f"{name}: not numeric ({e})") from e
    if v.shape != (limits.n,) or not np.isfinite(v).all():
        raise TrajectoryError(f"{name}: expected {limits.n} finite joint values, got {v.tolist()}")
    bad = (v < limits.lower_rad - 1e-9) | (v > limits.upper_rad + 1e-9)
    if bad.any():
        j = int(np.argmax(bad))
        raise TrajectoryError(
            f"{name}[{j}] = {v[j]:.6f} rad is outside [{limits.lower_rad[j]:.6f}, "
            f"{limits.upper_rad[j]:.6f}]"
        )
    return v


def limit_violations(
    traj: JointTrajectory, limits: JointLimits, *, rel_tol: float = 1e-6
) -> list[LimitViolation]:
    """Samples outside the position, velocity or (finite-difference) acceleration limits.

    The acceleration check allows one period of jerk on top, because the finite difference
    of sampled velocities lags the true acceleration by up to that much.
    """
    if traj.n_joints != limits.n:
        raise LimitsError(f"{traj.label}: {traj.n_joints} joints but {limits.n} joint limits")
    q, qd, qdd = traj.q_rad, traj.qd_rad_s, traj.qdd_rad_s2()
    tol_q = 1e-9
    masks = (
        q < limits.lower_rad - tol_q,
        q > limits.upper_rad + tol_q,
        np.abs(qd) > limits.velocity_rad_s * (1 + rel_tol) + 1e-9,
        np.abs(qdd)
        > limits.acceleration_rad_s2 * (1 + rel_tol) + limits.jerk_rad_s3 * traj.period_s,
    )
    if not any(m.any() for m in masks):
        return []
    out: list[LimitViolation] = []
    kinds = ("position", "position", "velocity", "acceleration")
    values = (q, q, qd, qdd)
    lims = (
        limits.lower_rad,
        limits.upper_rad,
        limits.velocity_rad_s,
        limits.acceleration_rad_s2,
    )
    for kind, mask, vals, lim in zip(kinds, masks, values, lims, strict=True):
        for i, j in zip(*np.nonzero(mask), strict=True):
            out.append(LimitViolation(kind, int(j), int(i), float(vals[i, j]), float(lim[j])))
    return out


def check_limits(traj: JointTrajectory, limits: JointLimits) -> None:
    """Raise TrajectoryError naming the first violation, if any."""
    bad = limit_violations(traj, limits)
    if bad:
        v = bad[0]
        raise TrajectoryError(
            f"{traj.label}: {len(bad)} limit violation(s); first: {v.kind} of joint {v.joint} "
            f"at sample {v.sample} is {v.value:.6f} (limit {v.limit:.6f})"
        )
