"""Collision checks at sampled joint states: self-collision between non-adjacent links and the
robot against the cage, modelled as a half-space behind its front surface (coal through
Pinocchio's GeometryModel)."""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from motion.errors import MotionInputError, PoseError
from motion.model import RobotModel
from rebar_common.se3 import Mat4, check_pose, make_T

Vec = npt.NDArray[np.float64]

CAGE_NAME = "cage_halfspace"
# Where the half-space sits while no cage is set: far behind the robot, colliding with nothing.
_PARKED = make_T(np.eye(3), (0.0, 0.0, -1.0e3))
#: How many cage placements a checker keeps built (see `CollisionChecker.set_cage`).
PLACEMENTS_KEPT = 4


@dataclass(frozen=True)
class CagePlane:
    """The cage's front surface in the base frame: a point on it and its unit normal toward
    the robot. Everything behind the surface (against the normal) is cage."""

    point_m: Vec
    normal: Vec

    @classmethod
    def from_base_T_cage(
        cls,
        base_T_cage: npt.ArrayLike,
        front_offset_m: float = 0.02,
    ) -> CagePlane:
        """From the cage pose (z = front normal toward the robot, origin on the front layer's
        mid-plane); `front_offset_m` moves the surface out to the front of the bars."""
        T = check_pose(base_T_cage, "base_T_cage", error=PoseError)
        n = T[:3, 2]
        return cls(T[:3, 3] + front_offset_m * n, n.copy())

    def __post_init__(self) -> None:
        p = np.asarray(self.point_m, dtype=np.float64).reshape(-1)
        n = np.asarray(self.normal, dtype=np.float64).reshape(-1)
        if (
            p.shape != (3,)
            or n.shape != (3,)
            or not (np.isfinite(p).all() and np.isfinite(n).all())
        ):
            raise MotionInputError("CagePlane: point_m and normal must be finite 3-vectors")
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise MotionInputError("CagePlane: normal is zero")
        object.__setattr__(self, "point_m", p)
        object.__setattr__(self, "normal", n / norm)

    @property
    def origin_distance_m(self) -> float:
        """The base origin's signed distance from the surface (positive: in front of it),
        the `d` of n . p + d = 0."""
        return -float(self.normal @ self.point_m)

    def base_T_plane(self, margin_m: float = 0.0) -> Mat4:
        z = self.normal
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return make_T(np.stack([x, y, z], axis=1), self.point_m + margin_m * z)


class CollisionChecker:
    """Self- and cage-collision queries for one robot (owns its Pinocchio/coal data)."""

    def __init__(
        self,
        robot: RobotModel,
        *,
        self_collision: bool = True,
        cage: CagePlane | None = None,
        cage_margin_m: float = 0.02,
        cage_exempt: tuple[str, ...] = (),
    ) -> None:
        """`cage_exempt`: geometry names never checked against the cage (the tool that
        reaches into the layer, for the check of everything else against its front)."""
        self.robot = robot
        self._exempting: dict[tuple[str, ...], CollisionChecker] = {}
        self._data = robot.model.createData()
        geom = robot.geometry.copy()
        geom.removeAllCollisionPairs()
        robot_ids = list(range(geom.ngeoms))
        self._cage_id = int(
            geom.addGeometryObject(
                pin.GeometryObject(
                    CAGE_NAME,
                    0,
                    0,
                    pin.SE3(_PARKED[:3, :3], _PARKED[:3, 3]),
                    coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0),
                )
            )
        )
        parents = robot.model.parents
        objs = geom.geometryObjects
        if self_collision:
            for a in robot_ids:
                for b in robot_ids:
                    if b <= a:
                        continue
                    ja, jb = int(objs[a].parentJoint), int(objs[b].parentJoint)
                    # Neighbouring links touch at their joints by construction.
                    if ja == jb or int(parents[ja]) == jb or int(parents[jb]) == ja:
                        continue
                    geom.addCollisionPair(pin.CollisionPair(a, b))
        for a in robot_ids:
            # Geometry fixed to the base never moves toward the cage.
            if int(objs[a].parentJoint) != 0 and objs[a].name not in cage_exempt:
                geom.addCollisionPair(pin.CollisionPair(a, self._cage_id))
        self.geometry = geom
        self._gdata = pin.GeometryData(geom)
        self.cage_margin_m = cage_margin_m
        self._placements: list[tuple[CagePlane | None, float, pin.SE3]] = []
        self.set_cage(cage)

    @property
    def n_pairs(self) -> int:
        return len(self.geometry.collisionPairs)

    def exempting(self, names: tuple[str, ...]) -> CollisionChecker:
        """A cage-only checker of the same robot without `names` (built once, kept)."""
        if names not in self._exempting:
            self._exempting[names] = CollisionChecker(
                self.robot,
                self_collision=False,
                cage_margin_m=self.cage_margin_m,
                cage_exempt=names,
            )
        return self._exempting[names]

    def set_cage(self, cage: CagePlane | None, margin_m: float | None = None) -> None:
        """Place the cage half-space (None removes it); `margin_m` inflates it toward the robot."""
        m = self.cage_margin_m if margin_m is None else margin_m
        # A plan swaps between its two planes (the line's and the transits') around every
        # transit check: their placements are built once.
        placement = next((p for c, pm, p in self._placements if c is cage and pm == m), None)
        if placement is None:
            T = _PARKED if cage is None else cage.base_T_plane(m)
            placement = pin.SE3(T[:3, :3], T[:3, 3])
            self._placements = [(cage, m, placement), *self._placements[: PLACEMENTS_KEPT - 1]]
        self.geometry.geometryObjects[self._cage_id].placement = placement

    def first_collision(self, q_rad: Vec) -> tuple[str, str] | None:
        """Names of the first colliding pair at `q_rad`, or None when collision-free."""
        hit = pin.computeCollisions(
            self.robot.model, self._data, self.geometry, self._gdata, q_rad, True
        )
        if not hit:
            return None
        objs = self.geometry.geometryObjects
        for k, res in enumerate(self._gdata.collisionResults):
            if res.isCollision():
                pair = self.geometry.collisionPairs[k]
                return objs[pair.first].name, objs[pair.second].name
        return ("?", "?")

    def check_path(
        self, q_rad: npt.NDArray[np.float64], step_rad: float
    ) -> tuple[int, tuple[str, str] | None]:
        """Check states along a sampled path, one wherever the joints have moved `step_rad`
        (max norm) since the last check, plus both ends. Returns (checks, first hit or None)."""
        idx = sample_indices(q_rad, step_rad)
        for n, i in enumerate(idx):
            hit = self.first_collision(q_rad[i])
            if hit is not None:
                return n + 1, hit
        return len(idx), None


def sample_indices(q_rad: npt.NDArray[np.float64], step_rad: float) -> npt.NDArray[np.intp]:
    """Sample indices spaced by `step_rad` of joint travel (max norm), with both ends."""
    if q_rad.shape[0] <= 1:
        return np.zeros(1, dtype=np.intp)
    d = np.abs(np.diff(q_rad, axis=0)).max(axis=1)
    travel = np.concatenate(([0.0], np.cumsum(d)))
    last = q_rad.shape[0] - 1
    out = [0]
    # Greedy: the furthest sample still within step_rad of travel from the last check (at
    # least the next one), so no two consecutive checks are further apart than that.
    while out[-1] < last:
        i = out[-1]
        j = int(np.searchsorted(travel, travel[i] + step_rad + 1e-12, side="right")) - 1
        out.append(min(max(j, i + 1), last))
    return np.asarray(out, dtype=np.intp)
