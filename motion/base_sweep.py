"""Clearance of the whole robot to the cage while the mobile base moves.

A base move (dock corrections, the shift to the next zone: turn, drive, turn back) carries
the arm, the tool and the chassis with it. Turning in place swings every point that sits
off the turning axis, and an elbow, a tool or a chassis corner that is clear at the start
can sweep into the bars halfway through. The arm holds one joint state during the move, so
the robot is a fixed set of capsules in the base frame; the cage is the half-space behind
its front surface (`CagePlane`). The signed distance of a capsule to a plane is exact and
cheap (its nearer end's distance minus its radius), so every sample of the path is checked
against every part at once.

Path samples are spaced at most `step_m` of travel for any part of the robot (a turn of dθ
moves a point at radius r by r·dθ), so no part can slip more than that between checks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from motion.collision import CagePlane
from motion.errors import MotionInputError
from motion.model import RobotModel
from rebar_common.errors import MotionError

Vec = npt.NDArray[np.float64]


class BaseSweepCollision(MotionError):
    """A planned base move would bring part of the robot closer to the cage than allowed."""

    code = "base_sweep_collision"


@dataclass(frozen=True)
class Footprint:
    """The chassis as a box in the base frame (x forward, z up from the floor), metres.

    The base frame's origin is the turning centre of the base (between the drive wheels
    of a differential base)."""

    front_m: float = 0.45
    rear_m: float = 0.45
    half_width_m: float = 0.32
    height_m: float = 0.40

    def __post_init__(self) -> None:
        for name in ("front_m", "rear_m", "half_width_m", "height_m"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0.0:
                raise MotionInputError(f"Footprint.{name} = {v}: expected a finite value >= 0")

    def corners_base(self) -> Vec:
        """(8, 3) corners of the box in the base frame."""
        xs = (self.front_m, -self.rear_m)
        ys = (self.half_width_m, -self.half_width_m)
        zs = (0.0, self.height_m)
        return np.array([[x, y, z] for x in xs for y in ys for z in zs], dtype=np.float64)


@dataclass(frozen=True)
class BaseLeg:
    """One primitive of a base move: a turn in place (`amount` in rad, counter-clockwise
    positive) or a straight drive along the current heading (`amount` in m)."""

    kind: Literal["turn", "drive"]
    amount: float

    def __post_init__(self) -> None:
        if self.kind not in ("turn", "drive"):
            raise MotionInputError(f"BaseLeg.kind {self.kind!r}: expected 'turn' or 'drive'")
        if not math.isfinite(self.amount):
            raise MotionInputError(f"BaseLeg.amount {self.amount}: expected a finite number")


@dataclass(frozen=True)
class RobotParts:
    """The robot as capsules in the base frame: segment ends `a_m`, `b_m` (M, 3), radii
    (M,) and names; a point is a capsule of zero length and radius."""

    a_m: Vec
    b_m: Vec
    radius_m: Vec
    names: tuple[str, ...]


def robot_parts(
    robot: RobotModel,
    q_rad: Vec,
    *,
    tool_radius_m: float = 0.06,
    footprint: Footprint | None = None,
) -> RobotParts:
    """The arm's collision capsules at `q_rad`, the tool body (a capsule from the flange to
    the TCP: the arm model carries no tool geometry) and the chassis corners."""
    q = robot.check_q(q_rad, "q_rad")
    if not math.isfinite(tool_radius_m) or tool_radius_m < 0.0:
        raise MotionInputError(f"tool_radius_m = {tool_radius_m}: expected a finite value >= 0")
    data = robot.model.createData()
    gdata = pin.GeometryData(robot.geometry)
    pin.updateGeometryPlacements(robot.model, data, robot.geometry, gdata, q)
    a, b, r, names = [], [], [], []
    for k, obj in enumerate(robot.geometry.geometryObjects):
        shape = obj.geometry
        M = gdata.oMg[k]
        if hasattr(shape, "halfLength"):  # capsule / cylinder along its local z
            h = float(shape.halfLength)
            axis = np.asarray(M.rotation[:, 2], dtype=np.float64)
            c = np.asarray(M.translation, dtype=np.float64)
            a.append(c - h * axis)
            b.append(c + h * axis)
            r.append(float(shape.radius))
        elif hasattr(shape, "radius"):  # sphere
            c = np.asarray(M.translation, dtype=np.float64)
            a.append(c)
            b.append(c)
            r.append(float(shape.radius))
        else:
            raise MotionInputError(
                f"robot geometry {obj.name!r} is a {type(shape).__name__}: the base sweep "
                "handles capsules, cylinders and spheres"
            )
        names.append(str(obj.name))
    a.append(robot.base_T_flange(q)[:3, 3])
    b.append(robot.base_T_tcp(q)[:3, 3])
    r.append(float(tool_radius_m))
    names.append("tool")
    if footprint is not None:
        for k, p in enumerate(footprint.corners_base()):
            a.append(p)
            b.append(p)
            r.append(0.0)
            names.append(f"chassis_corner_{k}")
    return RobotParts(
        np.asarray(a, dtype=np.float64),
        np.asarray(b, dtype=np.float64),
        np.asarray(r, dtype=np.float64),
        tuple(names),
    )


def end_pose(
    legs: Sequence[BaseLeg], start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> tuple[float, float, float]:
    """The base pose (x_m, y_m, yaw_rad) after driving `legs` from `start_xy_yaw`."""
    x, y, yaw = (float(v) for v in start_xy_yaw)
    for leg in legs:
        if leg.kind == "turn":
            yaw += leg.amount
        else:
            x, y = x + leg.amount * math.cos(yaw), y + leg.amount * math.sin(yaw)
    return x, y, yaw


def sample_base_path(
    legs: Sequence[BaseLeg],
    reach_m: float,
    step_m: float = 0.01,
    start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[Vec, npt.NDArray[np.intp]]:
    """Base poses (x_m, y_m, yaw_rad) along the legs, in the frame the path starts from
    (`start_xy_yaw` is the pose within it where sampling begins, for a move resumed part
    way), spaced so that no point within `reach_m` of the turning centre moves more than
    `step_m` between samples; both ends of every leg included. Returns (K, 3) poses and
    the (K,) leg index of each sample."""
    if not (math.isfinite(step_m) and step_m > 0.0):
        raise MotionInputError(f"step_m = {step_m}: expected a finite value > 0")
    if not (math.isfinite(reach_m) and reach_m >= 0.0):
        raise MotionInputError(f"reach_m = {reach_m}: expected a finite value >= 0")
    x, y, yaw = (float(v) for v in start_xy_yaw)
    poses = [(x, y, yaw)]
    leg_of = [0]
    for k, leg in enumerate(legs):
        if leg.kind == "turn":
            n = max(1, math.ceil(abs(leg.amount) * max(reach_m, 1e-3) / step_m))
            for s in range(1, n + 1):
                poses.append((x, y, yaw + leg.amount * s / n))
                leg_of.append(k)
            yaw += leg.amount
        else:
            n = max(1, math.ceil(abs(leg.amount) / step_m))
            c, si = math.cos(yaw), math.sin(yaw)
            for s in range(1, n + 1):
                d = leg.amount * s / n
                poses.append((x + d * c, y + d * si, yaw))
                leg_of.append(k)
            x, y = x + leg.amount * c, y + leg.amount * si
    return np.asarray(poses, dtype=np.float64), np.asarray(leg_of, dtype=np.intp)


@dataclass(frozen=True)
class SweepClearance:
    """The closest the robot comes to the cage along a base path."""

    min_clearance_m: float  # signed: negative means inside the cage half-space
    part: str  # which capsule or corner
    leg: int  # index of the leg where it happens
    pose_xy_yaw: tuple[float, float, float]  # base pose there, in the path's start frame
    samples: int

    def to_json(self) -> dict[str, object]:
        return {
            "min_clearance_m": self.min_clearance_m,
            "part": self.part,
            "leg": self.leg,
            "pose_xy_yaw": list(self.pose_xy_yaw),
            "samples": self.samples,
        }


def sweep_clearance(
    parts: RobotParts,
    cage: CagePlane,
    legs: Sequence[BaseLeg],
    step_m: float = 0.01,
    start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> SweepClearance:
    """The minimum signed distance of any robot part to the cage front surface along the
    path; `cage` is given in the base frame the path starts from."""
    ends = np.concatenate([parts.a_m, parts.b_m])  # (2M, 3)
    reach = float(np.max(np.linalg.norm(ends[:, :2], axis=1) + np.tile(parts.radius_m, 2)))
    poses, leg_of = sample_base_path(legs, reach, step_m, start_xy_yaw)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    n, p = cage.normal, cage.point_m
    # n . (R_k x + t_k - p) with R_k a yaw: rotate n into each sample's base frame instead.
    n_k = np.stack([c * n[0] + s * n[1], -s * n[0] + c * n[1], np.full_like(c, n[2])], axis=1)
    offset = (poses[:, 0] - p[0]) * n[0] + (poses[:, 1] - p[1]) * n[1] - p[2] * n[2]
    da = n_k @ parts.a_m.T + offset[:, None]  # (K, M)
    db = n_k @ parts.b_m.T + offset[:, None]
    dist = np.minimum(da, db) - parts.radius_m[None, :]
    k, m = np.unravel_index(int(np.argmin(dist)), dist.shape)
    x, y, yaw = (float(v) for v in poses[k])
    return SweepClearance(
        min_clearance_m=float(dist[k, m]),
        part=parts.names[m],
        leg=int(leg_of[k]),
        pose_xy_yaw=(x, y, yaw),
        samples=int(poses.shape[0]),
    )


def check_base_sweep(
    parts: RobotParts,
    cage: CagePlane,
    legs: Sequence[BaseLeg],
    clearance_m: float,
    step_m: float = 0.01,
    start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> SweepClearance:
    """`sweep_clearance`, raising `BaseSweepCollision` below `clearance_m`."""
    res = sweep_clearance(parts, cage, legs, step_m, start_xy_yaw)
    if res.min_clearance_m < clearance_m:
        legs_txt = ", ".join(
            f"{leg.kind} {math.degrees(leg.amount):.1f} deg"
            if leg.kind == "turn"
            else f"{leg.kind} {leg.amount:.3f} m"
            for leg in legs
        )
        raise BaseSweepCollision(
            f"base move [{legs_txt}] would bring {res.part} to {res.min_clearance_m:.3f} m "
            f"of the cage (leg {res.leg}, at x {res.pose_xy_yaw[0]:.3f} m, y "
            f"{res.pose_xy_yaw[1]:.3f} m, yaw {math.degrees(res.pose_xy_yaw[2]):.1f} deg); "
            f"at least {clearance_m:.3f} m is required"
        )
    return res


def cage_after(cage: CagePlane, legs: Sequence[BaseLeg]) -> CagePlane:
    """The cage surface `cage` (in the base frame the legs start in) carried into the base
    frame they end in; `cage` itself when there are no legs."""
    if not legs:
        return cage
    x, y, yaw = end_pose(legs)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p = cage.point_m - np.array([x, y, 0.0])
    return CagePlane(R.T @ p, R.T @ cage.normal)
