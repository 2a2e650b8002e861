"""Robot model: a Pinocchio kinematic model with joint limits, a `tcp` frame and collision
geometry, built from a generated UR description or from any URDF on disk."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from motion.errors import JointStateError, LimitsError, PoseError, RobotModelError
from motion.robots.ur import DEFAULT_TCP_OFFSET_M, ur_spec, ur_urdf
from rebar_common.se3 import Mat4, check_pose, translation

Vec = npt.NDArray[np.float64]

# Used for URDFs that carry no acceleration or jerk limits (URDF has no tags for them).
DEFAULT_ACCELERATION_RAD_S2 = 4.0
DEFAULT_JERK_RAD_S3 = 30.0


def _as_limit_vector(values: npt.ArrayLike, n: int, name: str) -> Vec:
    try:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise LimitsError(f"{name}: not numeric ({e})") from e
    if v.size == 1:
        v = np.full(n, float(v[0]))
    if v.shape != (n,):
        raise LimitsError(f"{name}: {v.size} values for {n} joints")
    if not np.isfinite(v).all():
        raise LimitsError(f"{name}: holds NaN or infinite values")
    return v


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits: positions (rad), and maxima of |velocity|, |acceleration|, |jerk|."""

    lower_rad: Vec
    upper_rad: Vec
    velocity_rad_s: Vec
    acceleration_rad_s2: Vec
    jerk_rad_s3: Vec

    @classmethod
    def create(
        cls,
        lower_rad: npt.ArrayLike,
        upper_rad: npt.ArrayLike,
        velocity_rad_s: npt.ArrayLike,
        acceleration_rad_s2: npt.ArrayLike,
        jerk_rad_s3: npt.ArrayLike,
    ) -> JointLimits:
        """Validated limits; zero, negative, NaN or crossed limits raise LimitsError."""
        n = np.asarray(lower_rad).size
        lo = _as_limit_vector(lower_rad, n, "lower_rad")
        hi = _as_limit_vector(upper_rad, n, "upper_rad")
        if not (lo < hi).all():
            j = int(np.argmax(lo >= hi))
            raise LimitsError(f"joint {j}: position limits [{lo[j]}, {hi[j]}] are empty")
        out = [lo, hi]
        for name, vals in (
            ("velocity_rad_s", velocity_rad_s),
            ("acceleration_rad_s2", acceleration_rad_s2),
            ("jerk_rad_s3", jerk_rad_s3),
        ):
            v = _as_limit_vector(vals, n, name)
            if not (v > 0.0).all():
                j = int(np.argmax(v <= 0.0))
                raise LimitsError(f"{name}[{j}] = {v[j]}: limits must be positive")
            out.append(v)
        return cls(*out)

    @property
    def n(self) -> int:
        return int(self.lower_rad.shape[0])

    def scaled(
        self, velocity: float = 1.0, acceleration: float = 1.0, jerk: float = 1.0
    ) -> JointLimits:
        """The same limits with the dynamic ones scaled by factors in (0, 1]."""
        for name, f in (("velocity", velocity), ("acceleration", acceleration), ("jerk", jerk)):
            if not (np.isfinite(f) and 0.0 < f <= 1.0):
                raise LimitsError(f"{name} scale {f}: expected a factor in (0, 1]")
        return JointLimits(
            self.lower_rad,
            self.upper_rad,
            self.velocity_rad_s * velocity,
            self.acceleration_rad_s2 * acceleration,
            self.jerk_rad_s3 * jerk,
        )


class RobotModel:
    """A serial arm: Pinocchio model and data, limits, named frames and collision geometry.

    Frames: the model root is the robot base (REP-103 for a mobile base); `tcp` is the tool
    point; `flange` the tool flange; `camera` (optional) an arm-mounted camera.
    """

    def __init__(
        self,
        model: pin.Model,
        geometry: pin.GeometryModel,
        limits: JointLimits,
        *,
        flange_frame: str,
        tcp_frame: str = "tcp",
        camera_frame: str | None = "camera",
        ur_type: str | None = None,
        source: str = "",
    ) -> None:
        self.model = model
        self.data = model.createData()
        self.geometry = geometry
        self.limits = limits
        self.source = source
        self.ur_type = ur_type
        if model.nq != model.nv:
            raise RobotModelError(f"{source}: only revolute/prismatic joints are supported")
        if limits.n != model.nq:
            raise LimitsError(f"{source}: {limits.n} joint limits for {model.nq} joints")
        self.joint_names: tuple[str, ...] = tuple(model.names[1:])
        self.tcp_frame_id = self._frame_id(tcp_frame)
        self.flange_frame_id = self._frame_id(flange_frame)
        self.camera_frame_id = (
            self._frame_id(camera_frame)
            if camera_frame is not None and model.existFrame(camera_frame)
            else None
        )
        q0 = self.clamp(np.zeros(self.nq))
        self.flange_T_tcp: Mat4 = np.linalg.inv(self.fk(q0, flange_frame)) @ self.fk(q0, tcp_frame)
        self.base_T_arm: Mat4 = np.eye(4)
        if ur_type is not None:
            if not model.existFrame("base_link"):
                raise RobotModelError(f"{source}: a UR model needs a base_link frame")
            self.base_T_arm = self.fk(q0, "base_link")

    # -- construction -------------------------------------------------------------------

    @classmethod
    def ur(
        cls,
        name: str = "ur10e",
        *,
        tcp_offset_m: float = DEFAULT_TCP_OFFSET_M,
        flange_T_tcp: npt.ArrayLike | None = None,
        flange_T_cam: npt.ArrayLike | None = None,
        base_T_arm: npt.ArrayLike | None = None,
    ) -> RobotModel:
        """A generated UR e-series model (ur5e/ur7e, ur10e/ur12e) with capsule geometry."""
        spec = ur_spec(name)
        text = ur_urdf(
            name,
            tcp_offset_m=tcp_offset_m,
            flange_T_tcp=flange_T_tcp,
            flange_T_cam=flange_T_cam,
            base_T_arm=base_T_arm,
        )
        model = pin.buildModelFromXML(text)
        geometry = pin.buildGeomFromUrdfString(model, text, pin.COLLISION)
        _cylinders_to_capsules(geometry)
        limits = JointLimits.create(
            spec.position_lower_rad,
            spec.position_upper_rad,
            spec.velocity_rad_s,
            spec.acceleration_rad_s2,
            spec.jerk_rad_s3,
        )
        return cls(
            model, geometry, limits, flange_frame="flange", ur_type=name.lower(), source=name
        )

    @classmethod
    def from_urdf(
        cls,
        path: str | os.PathLike[str],
        *,
        flange_frame: str | None = None,
        tcp_frame: str = "tcp",
        flange_T_tcp: npt.ArrayLike | None = None,
        acceleration_rad_s2: npt.ArrayLike = DEFAULT_ACCELERATION_RAD_S2,
        jerk_rad_s3: npt.ArrayLike = DEFAULT_JERK_RAD_S3,
        package_dirs: Sequence[str | os.PathLike[str]] = (),
        collision: bool = True,
    ) -> RobotModel:
        """Load any serial-arm URDF from `path`.

        When the file has no `tcp_frame`, one is added on `flange_frame` (default: `tool0`
        when present, otherwise the last frame) at `flange_T_tcp` (default 0.25 m along z).
        With `collision`, the collision meshes are loaded through `package_dirs`.
        """
        p = Path(path)
        if not p.is_file():
            raise RobotModelError(f"URDF {str(p)!r}: no such file")
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise RobotModelError(f"URDF {str(p)!r}: cannot read ({e})") from e
        return cls.from_urdf_string(
            text,
            source=str(p),
            flange_frame=flange_frame,
            tcp_frame=tcp_frame,
            flange_T_tcp=flange_T_tcp,
            acceleration_rad_s2=acceleration_rad_s2,
            jerk_rad_s3=jerk_rad_s3,
            package_dirs=[str(d) for d in package_dirs] + [str(p.parent)],
            collision=collision,
        )

    @classmethod
    def from_urdf_string(
        cls,
        text: str,
        *,
        source: str = "<urdf text>",
        flange_frame: str | None = None,
        tcp_frame: str = "tcp",
        flange_T_tcp: npt.ArrayLike | None = None,
        acceleration_rad_s2: npt.ArrayLike = DEFAULT_ACCELERATION_RAD_S2,
        jerk_rad_s3: npt.ArrayLike = DEFAULT_JERK_RAD_S3,
        package_dirs: Sequence[str] = (),
        collision: bool = True,
    ) -> RobotModel:
        if "<robot" not in text:
            raise RobotModelError(f"URDF {source!r}: no <robot> element")
        try:
            model = pin.buildModelFromXML(text)
        except (ValueError, RuntimeError) as e:
            raise RobotModelError(f"URDF {source!r}: malformed ({e})") from e
        if model.nq == 0:
            raise RobotModelError(f"URDF {source!r}: no movable joints")
        if flange_frame is None:
            flange_frame = "tool0" if model.existFrame("tool0") else model.frames[-1].name
        if not model.existFrame(flange_frame):
            raise RobotModelError(f"URDF {source!r}: no frame {flange_frame!r}")
        if not model.existFrame(tcp_frame):
            f_T_tcp = (
                translation(0.0, 0.0, DEFAULT_TCP_OFFSET_M)
                if flange_T_tcp is None
                else check_pose(flange_T_tcp, "flange_T_tcp", error=PoseError)
            )
            fid = model.getFrameId(flange_frame)
            parent = model.frames[fid]
            placement = parent.placement * pin.SE3(f_T_tcp[:3, :3], f_T_tcp[:3, 3])
            model.addFrame(
                pin.Frame(tcp_frame, parent.parentJoint, fid, placement, pin.FrameType.OP_FRAME)
            )
        if collision:
            try:
                geometry = pin.buildGeomFromUrdfString(
                    model, text, pin.COLLISION, package_dirs=list(package_dirs)
                )
            except (ValueError, RuntimeError, OSError) as e:
                raise RobotModelError(f"URDF {source!r}: collision geometry ({e})") from e
        else:
            geometry = pin.GeometryModel()
        limits = JointLimits.create(
            model.lowerPositionLimit,
            model.upperPositionLimit,
            model.velocityLimit,
            _as_limit_vector(acceleration_rad_s2, model.nq, "acceleration_rad_s2"),
            _as_limit_vector(jerk_rad_s3, model.nq, "jerk_rad_s3"),
        )
        return cls(
            model, geometry, limits, flange_frame=flange_frame, tcp_frame=tcp_frame, source=source
        )

    # -- queries ------------------------------------------------------------------------

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    def _frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise RobotModelError(f"{self.source}: no frame {name!r}")
        return int(self.model.getFrameId(name))

    def clamp(self, q: Vec) -> Vec:
        return np.clip(q, self.limits.lower_rad, self.limits.upper_rad)

    def check_q(self, q: npt.ArrayLike, name: str = "q", tol_rad: float = 1e-9) -> Vec:
        """`q` as a float64 vector inside the position limits, or JointStateError naming it."""
        try:
            v = np.asarray(q, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            raise JointStateError(f"{name}: not numeric ({e})") from e
        if v.shape != (self.nq,):
            raise JointStateError(f"{name}: {v.size} values for {self.nq} joints")
        if not np.isfinite(v).all():
            raise JointStateError(f"{name}: holds NaN or infinite values")
        bad = (v < self.limits.lower_rad - tol_rad) | (v > self.limits.upper_rad + tol_rad)
        if bad.any():
            j = int(np.argmax(bad))
            raise JointStateError(
                f"{name}[{j}] ({self.joint_names[j]}) = {v[j]:.6f} rad is outside its limits "
                f"[{self.limits.lower_rad[j]:.6f}, {self.limits.upper_rad[j]:.6f}]"
            )
        return v.copy()

    def fk(self, q: Vec, frame: str | int = "tcp") -> Mat4:
        """`base_T_frame` at joint positions `q` (not validated: callers check q first)."""
        fid = frame if isinstance(frame, int) else self._frame_id(frame)
        pin.framesForwardKinematics(self.model, self.data, q)
        return np.array(self.data.oMf[fid].homogeneous)

    def base_T_tcp(self, q: Vec) -> Mat4:
        return self.fk(q, self.tcp_frame_id)

    def base_T_flange(self, q: Vec) -> Mat4:
        return self.fk(q, self.flange_frame_id)

    def base_T_camera(self, q: Vec) -> Mat4:
        if self.camera_frame_id is None:
            raise RobotModelError(f"{self.source}: the model has no camera frame")
        return self.fk(q, self.camera_frame_id)

    def manipulability(self, q: Vec) -> float:
        """Yoshikawa manipulability sqrt(det(J J^T)) of the tcp (6 x n Jacobian)."""
        J = pin.computeFrameJacobian(self.model, self.data, q, self.tcp_frame_id, pin.LOCAL)
        return float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))


def _cylinders_to_capsules(geometry: pin.GeometryModel) -> None:
    # Capsules bound the cylinders and their distance tests are closed-form in coal, which
    # keeps per-state collision checks in the microseconds.
    for obj in geometry.geometryObjects:
        g = obj.geometry
        if isinstance(g, coal.Cylinder):
            obj.geometry = coal.Capsule(g.radius, 2.0 * g.halfLength)
