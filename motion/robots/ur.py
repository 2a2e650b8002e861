"""UR e-series robot descriptions generated from the published DH parameters.

The kinematic chain follows the DH convention link by link: a URDF joint rotates about the z
axis of the previous DH frame, and the fixed part of that DH transform (d along z, a along x,
alpha about x) becomes the origin of the next joint. So `base_link` is the DH base frame (the
frame of the UR controller's `base`), `flange` is DH frame 6 and FK equals the DH product
exactly, which lets tests compare against ur-analytic-ik to 1e-9 m.

Joint limits: positions and velocities from the UR datasheets (the elbow is limited to +-pi as
in Universal Robots' own ROS description, because the arm folds into itself beyond that).
Accelerations and jerks are not published; the values here are conservative planning limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from motion.errors import PoseError, RobotModelError
from rebar_common.se3 import Mat4, check_pose, translation

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
LINK_NAMES: tuple[str, ...] = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class URSpec:
    """DH parameters (m), limits and collision radii (m) of one UR model."""

    name: str
    d1: float
    d4: float
    d5: float
    d6: float
    a2: float
    a3: float
    velocity_rad_s: tuple[float, ...]
    acceleration_rad_s2: tuple[float, ...]
    jerk_rad_s3: tuple[float, ...]
    radius_base_m: float
    radius_shoulder_m: float
    radius_upper_arm_m: float
    radius_forearm_m: float
    radius_wrist_m: float
    # Height of the forearm tube above the DH plane along the elbow axis: the shoulder offset
    # minus the elbow offset of the real arm, which the DH model folds into d4.
    forearm_offset_m: float

    @property
    def position_lower_rad(self) -> tuple[float, ...]:
        return (-TWO_PI, -TWO_PI, -np.pi, -TWO_PI, -TWO_PI, -TWO_PI)

    @property
    def position_upper_rad(self) -> tuple[float, ...]:
        return (TWO_PI, TWO_PI, np.pi, TWO_PI, TWO_PI, TWO_PI)

    @property
    def dh_alpha_rad(self) -> tuple[float, ...]:
        return (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)

    @property
    def dh_a_m(self) -> tuple[float, ...]:
        return (0.0, self.a2, self.a3, 0.0, 0.0, 0.0)

    @property
    def dh_d_m(self) -> tuple[float, ...]:
        return (self.d1, 0.0, 0.0, self.d4, self.d5, self.d6)


_DEG = np.pi / 180.0

UR10E = URSpec(
    name="ur10e",
    d1=0.1807,
    d4=0.17415,
    d5=0.11985,
    d6=0.11655,
    a2=-0.6127,
    a3=-0.57155,
    velocity_rad_s=(120 * _DEG, 120 * _DEG, 180 * _DEG, 180 * _DEG, 180 * _DEG, 180 * _DEG),
    acceleration_rad_s2=(2.5, 2.5, 4.0, 6.0, 6.0, 6.0),
    jerk_rad_s3=(15.0, 15.0, 25.0, 40.0, 40.0, 40.0),
    radius_base_m=0.095,
    radius_shoulder_m=0.075,
    radius_upper_arm_m=0.054,
    radius_forearm_m=0.045,
    radius_wrist_m=0.045,
    forearm_offset_m=0.04,
)

UR5E = URSpec(
    name="ur5e",
    d1=0.1625,
    d4=0.1333,
    d5=0.0997,
    d6=0.0996,
    a2=-0.425,
    a3=-0.3922,
    velocity_rad_s=(180 * _DEG,) * 6,
    acceleration_rad_s2=(4.0, 4.0, 6.0, 8.0, 8.0, 8.0),
    jerk_rad_s3=(25.0, 25.0, 40.0, 60.0, 60.0, 60.0),
    radius_base_m=0.075,
    radius_shoulder_m=0.06,
    radius_upper_arm_m=0.045,
    radius_forearm_m=0.038,
    radius_wrist_m=0.038,
    forearm_offset_m=0.007,
)

# UR renamed the UR5e to UR7e and the UR10e to UR12e in 2025; the arms are the same.
UR_SPECS: dict[str, URSpec] = {"ur5e": UR5E, "ur7e": UR5E, "ur10e": UR10E, "ur12e": UR10E}

DEFAULT_TCP_OFFSET_M = 0.25
# Length of the tying jaws beyond the tool body: they straddle the bars at the tie, so they
# are left out of the collision model on purpose.
TOOL_JAW_LENGTH_M = 0.08
TOOL_RADIUS_M = 0.04


def ur_spec(name: str) -> URSpec:
    key = name.lower()
    if key not in UR_SPECS:
        raise RobotModelError(
            f"robot model {name!r}: unknown UR type, expected one of {sorted(UR_SPECS)}"
        )
    return UR_SPECS[key]


def _fmt(v: float) -> str:
    return repr(float(v))


def _origin(T: Mat4) -> str:
    """URDF <origin> for a 4x4 transform (roll-pitch-yaw as fixed axes X, Y, Z)."""
    R = T[:3, :3]
    pitch = float(np.arcsin(-np.clip(R[2, 0], -1.0, 1.0)))
    if abs(abs(R[2, 0]) - 1.0) < 1e-12:
        # Gimbal lock: put the whole in-plane rotation on yaw.
        roll = 0.0
        yaw = float(np.arctan2(-R[0, 1], R[1, 1]))
    else:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    xyz = " ".join(_fmt(v) for v in T[:3, 3])
    return f'<origin xyz="{xyz}" rpy="{_fmt(roll)} {_fmt(pitch)} {_fmt(yaw)}"/>'


def _cyl(
    xyz: tuple[float, float, float], rpy: tuple[float, float, float], radius: float, length: float
) -> str:
    return (
        "    <collision>\n"
        f'      <origin xyz="{" ".join(_fmt(v) for v in xyz)}" rpy="{" ".join(_fmt(v) for v in rpy)}"/>\n'
        f'      <geometry><cylinder radius="{_fmt(radius)}" length="{_fmt(length)}"/></geometry>\n'
        "    </collision>\n"
    )


def _z_cyl(z0: float, z1: float, radius: float) -> str:
    return _cyl((0.0, 0.0, 0.5 * (z0 + z1)), (0.0, 0.0, 0.0), radius, abs(z1 - z0))


def _dh_fixed(d: float, a: float, alpha: float) -> Mat4:
    """The fixed part Tz(d) Tx(a) Rx(alpha) of a DH transform."""
    c, s = np.cos(alpha), np.sin(alpha)
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
    T[:3, 3] = (a, 0.0, d)
    return T


def ur_urdf(
    name: str = "ur10e",
    *,
    tcp_offset_m: float = DEFAULT_TCP_OFFSET_M,
    flange_T_tcp: npt.ArrayLike | None = None,
    flange_T_cam: npt.ArrayLike | None = None,
    base_T_arm: npt.ArrayLike | None = None,
) -> str:
    """URDF text of a UR arm mounted on the robot base, with `tcp` and `camera` frames.

    The root link `base` is the mobile base frame (REP-103); `base_T_arm` places the arm's DH
    base in it (identity by default). `flange_T_tcp` overrides the default tool point
    `tcp_offset_m` along the flange z; `flange_T_cam` is the hand-eye extrinsic of an
    arm-mounted camera (the `camera` frame sits on the flange when none is given).
    """
    spec = ur_spec(name)
    if flange_T_tcp is None:
        if not (np.isfinite(tcp_offset_m) and 0.0 <= tcp_offset_m <= 1.0):
            raise RobotModelError(f"tcp_offset_m={tcp_offset_m}: expected 0..1 m")
        f_T_tcp = translation(0.0, 0.0, tcp_offset_m)
    else:
        f_T_tcp = check_pose(flange_T_tcp, "flange_T_tcp", error=PoseError)
    f_T_cam = (
        np.eye(4)
        if flange_T_cam is None
        else check_pose(flange_T_cam, "flange_T_cam", error=PoseError)
    )
    b_T_arm = (
        np.eye(4) if base_T_arm is None else check_pose(base_T_arm, "base_T_arm", error=PoseError)
    )

    s = spec
    lo, hi = s.position_lower_rad, s.position_upper_rad
    alphas, a_m, d_m = s.dh_alpha_rad, s.dh_a_m, s.dh_d_m
    half_pi = np.pi / 2

    # Collision geometry per link, each in that link's frame (the previous DH frame turned by
    # the joint angle). Cylinders here; the model turns them into capsules.
    rw = s.radius_wrist_m
    link_geom = {
        "base_link": _z_cyl(0.0, 0.55 * s.d1, s.radius_base_m),
        "shoulder_link": _z_cyl(0.55 * s.d1, s.d1, s.radius_shoulder_m)
        + _cyl((0.0, -0.5 * s.d4, s.d1), (half_pi, 0.0, 0.0), s.radius_shoulder_m, s.d4),
        "upper_arm_link": _cyl(
            (0.5 * s.a2, 0.0, s.d4), (0.0, half_pi, 0.0), s.radius_upper_arm_m, abs(s.a2)
        ),
        "forearm_link": _cyl(
            (0.5 * s.a3, 0.0, s.forearm_offset_m),
            (0.0, half_pi, 0.0),
            s.radius_forearm_m,
            abs(s.a3),
        ),
        "wrist_1_link": _z_cyl(s.forearm_offset_m + rw, s.d4, rw),
        "wrist_2_link": _z_cyl(0.0, s.d5, rw),
        "wrist_3_link": _z_cyl(0.0, s.d6 - 0.5 * rw, rw),
    }
    tool_body_m = max(float(f_T_tcp[2, 3]) - TOOL_JAW_LENGTH_M, 2.0 * TOOL_RADIUS_M)

    out = [f'<?xml version="1.0"?>\n<robot name="{s.name}">\n', '  <link name="base"/>\n']
    out.append(
        '  <joint name="arm_mount" type="fixed">\n    <parent link="base"/>\n'
        f'    <child link="base_link"/>\n    {_origin(b_T_arm)}\n  </joint>\n'
    )
    out.append(f'  <link name="base_link">\n{link_geom["base_link"]}  </link>\n')
    parent = "base_link"
    for i, (jname, lname) in enumerate(zip(JOINT_NAMES, LINK_NAMES, strict=True)):
        T_origin = np.eye(4) if i == 0 else _dh_fixed(d_m[i - 1], a_m[i - 1], alphas[i - 1])
        out.append(
            f'  <joint name="{jname}" type="revolute">\n    <parent link="{parent}"/>\n'
            f'    <child link="{lname}"/>\n    {_origin(T_origin)}\n    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_fmt(lo[i])}" upper="{_fmt(hi[i])}" '
            f'velocity="{_fmt(s.velocity_rad_s[i])}" effort="330.0"/>\n  </joint>\n'
        )
        out.append(f'  <link name="{lname}">\n{link_geom[lname]}  </link>\n')
        parent = lname
    T_flange = _dh_fixed(d_m[5], a_m[5], alphas[5])
    out.append(
        '  <joint name="flange_joint" type="fixed">\n    <parent link="wrist_3_link"/>\n'
        f'    <child link="flange"/>\n    {_origin(T_flange)}\n  </joint>\n'
    )
    # The body cylinder stops one radius short so that, as a capsule, it ends at tool_body_m.
    tool_geom = _z_cyl(0.0, tool_body_m - TOOL_RADIUS_M, TOOL_RADIUS_M)
    out.append(f'  <link name="flange">\n{tool_geom}  </link>\n')
    for frame, T in (("tcp", f_T_tcp), ("camera", f_T_cam)):
        out.append(
            f'  <joint name="{frame}_joint" type="fixed">\n    <parent link="flange"/>\n'
            f'    <child link="{frame}"/>\n    {_origin(T)}\n  </joint>\n  <link name="{frame}"/>\n'
        )
    out.append("</robot>\n")
    return "".join(out)
