"""The S (boustrophedon) variant with the least estimated time for one zone.

A zone's crossings form rows and columns on the layer. An S path can run row-wise or
column-wise and start from any of the four corners: eight variants, all of them S paths
(each hop to a neighbour). Which is quickest depends on where the arm starts and on which
joints a hop moves, so each variant is costed on the arm: IK of every approach pose once
(seeded from the start, each from its neighbour), then per hop the slowest joint's
jerk-limited rest-to-rest time, plus the first move from the start and the last back to
it.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from motion.errors import MotionInputError
from motion.ik import IKSolver
from motion.model import JointLimits, RobotModel
from motion.targets import DEFAULT_STANDOFF_M, tool_targets
from rebar_common.se3 import Mat4, check_pose

Vec = npt.NDArray[np.float64]

#: Crossings whose coordinate across a row (or column) differs by less than this are in
#: the same row (column), m.
LINE_TOL_M = 0.05


@dataclass(frozen=True)
class SVariant:
    name: str  # e.g. "rows from top-left"
    order: tuple[int, ...]  # indices into the input, in tying order
    estimate_s: float


def _groups(coord: Vec) -> list[list[int]]:
    """Indices grouped into lines by `coord` (sorted ascending), gaps over LINE_TOL_M."""
    idx = list(np.argsort(coord, kind="stable"))
    out: list[list[int]] = []
    for k in idx:
        if out and coord[k] - coord[out[-1][-1]] <= LINE_TOL_M:
            out[-1].append(int(k))
        else:
            out.append([int(k)])
    return out


def s_variants(u_m: Vec, v_m: Vec) -> dict[str, tuple[int, ...]]:
    """The eight S orders of points at in-plane coordinates (u across, v up): row-wise or
    column-wise, from each corner."""
    u = np.asarray(u_m, dtype=np.float64)
    v = np.asarray(v_m, dtype=np.float64)
    if u.shape != v.shape or u.ndim != 1:
        raise MotionInputError("s_variants: u_m and v_m must be 1-D and of one length")
    out: dict[str, tuple[int, ...]] = {}
    for lines_by, along in (("rows", u), ("columns", v)):
        across = v if lines_by == "rows" else u
        lines = _groups(across)
        for first_line in ("low", "high"):
            for first_dir in ("low", "high"):
                seq = lines if first_line == "low" else lines[::-1]
                order: list[int] = []
                for n, line in enumerate(seq):
                    pts = sorted(line, key=lambda k: along[k])
                    rev = (first_dir == "high") != (n % 2 == 1)
                    order += pts[::-1] if rev else pts
                out[f"{lines_by}, first {first_line} then {first_dir}"] = tuple(order)
    return out


def hop_time_s(dq_rad: Vec, limits: JointLimits) -> float:
    """A lower bound-like estimate of a rest-to-rest move's time: the slowest joint's time
    under its velocity, acceleration and jerk limits taken one at a time."""
    d = np.abs(np.asarray(dq_rad, dtype=np.float64))
    t = np.maximum.reduce(
        [
            d / limits.velocity_rad_s,
            2.0 * np.sqrt(d / limits.acceleration_rad_s2),
            np.cbrt(32.0 * d / limits.jerk_rad_s3),
        ]
    )
    return float(t.max())


def choose_s_variant(
    robot: RobotModel,
    base_T_objs: Sequence[npt.ArrayLike],
    q_start_rad: npt.ArrayLike,
    limits: JointLimits,
    *,
    ik: IKSolver | None = None,
    standoff_m: float = DEFAULT_STANDOFF_M,
    rng: np.random.Generator | None = None,
) -> SVariant:
    """The S variant of the crossings `base_T_objs` with the least estimated time from
    `q_start_rad` (ties in the estimate keep the earlier variant). The rows and columns
    are read on the layer: u along it (horizontal), v up it. A crossing whose approach
    has no IK solution costs nothing here; the planner reports it."""
    poses: list[Mat4] = [check_pose(T, f"base_T_objs[{i}]") for i, T in enumerate(base_T_objs)]
    q0 = robot.check_q(q_start_rad, "q_start_rad")
    if len(poses) < 2:
        return SVariant("single", tuple(range(len(poses))), 0.0)
    solver = ik or IKSolver(robot)
    n = np.mean([T[:3, 2] for T in poses], axis=0)  # layer normal toward the robot
    n /= np.linalg.norm(n)
    up = np.array([0.0, 0.0, 1.0])
    u_ax = np.cross(up, n)
    if np.linalg.norm(u_ax) < 1e-6:  # a horizontal layer: any in-plane axis
        u_ax = np.cross(np.array([1.0, 0.0, 0.0]), n)
    u_ax /= np.linalg.norm(u_ax)
    v_ax = np.cross(n, u_ax)
    P = np.array([T[:3, 3] for T in poses])
    variants = s_variants(P @ u_ax, P @ v_ax)
    # IK once per crossing, in a row-wise S so each solve starts from a neighbour.
    qs: dict[int, Vec] = {}
    q_seed = q0
    prev = robot.base_T_tcp(q0)
    for k in next(iter(variants.values())):
        tgt = tool_targets(poses[k], previous_base_T_tcp=prev, standoff_m=standoff_m)
        res = solver.solve(tgt.approach, q_seed, rng, name=f"approach[{k}]")
        if res.converged:
            qs[k] = res.q_rad
            q_seed = res.q_rad
            prev = tgt.tie
    best: SVariant | None = None
    for name, order in variants.items():
        reach = [k for k in order if k in qs]
        if not reach:
            est = 0.0
        else:
            # From the start, hop by hop, and back (a zone ends where it started).
            est = (
                hop_time_s(qs[reach[0]] - q0, limits)
                + sum(hop_time_s(qs[b] - qs[a], limits) for a, b in itertools.pairwise(reach))
                + hop_time_s(q0 - qs[reach[-1]], limits)
            )
        if best is None or est < best.estimate_s - 1e-9:
            best = SVariant(name, order, est)
    return best if best is not None else SVariant("single", tuple(range(len(poses))), 0.0)
