"""The one set of rigid-transform helpers, on 4x4 float64 `a_T_b` poses (DESIGN §3).

Every package imports these from here: perception and motion may import only
`rebar_common`, so this is the one place they can share with the drivers and the cell.

Conventions: `p_a = a_T_b @ p_b`; rotations are 3x3 float64; planar poses are REP-103
(x forward, y left, yaw about z up).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from rebar_common.errors import CellError, InputError

Mat4 = npt.NDArray[np.float64]
Mat3 = npt.NDArray[np.float64]
Vec3 = npt.NDArray[np.float64]
F64 = npt.NDArray[np.float64]

# Loose enough for poses composed from float32 sensor data, tight enough to catch a scale or
# shear that would move the tool by millimetres.
RIGID_TOL = 1e-6


class PoseInputError(InputError):
    """A pose is not a finite 4x4 rigid transform (the default error of `check_pose`)."""

    code = "bad_pose"


def check_pose(
    pose: npt.ArrayLike,
    name: str,
    *,
    error: type[CellError] = PoseInputError,
    tol: float = RIGID_TOL,
) -> Mat4:
    """Return `pose` as a float64 4x4 rigid transform, or raise `error` naming `name`.

    `error` lets each package raise its own typed error (motion's `PoseError`, docking's
    input error) from one check; `tol` bounds |R^T R - I| and the last row's deviation.
    """
    try:
        T = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise error(f"{name}: not a numeric array ({e})") from e
    if T.shape != (4, 4):
        raise error(f"{name}: shape {T.shape}, expected (4, 4)")
    if not np.isfinite(T).all():
        raise error(f"{name}: holds NaN or infinite values")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise error(f"{name}: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    ortho_err = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho_err > tol:
        raise error(f"{name}: rotation is not orthonormal (|R^T R - I| = {ortho_err:.2e})")
    if np.linalg.det(R) < 0.0:
        raise error(f"{name}: rotation is a reflection (det R < 0)")
    return T.copy()


def make_T(R: npt.ArrayLike, t: npt.ArrayLike = (0.0, 0.0, 0.0)) -> Mat4:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def translation(x: float, y: float, z: float) -> Mat4:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rot_x(angle_rad: float) -> Mat3:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> Mat3:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> Mat3:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_z_batch(angles_rad: npt.ArrayLike) -> F64:
    """Rotations (n, 3, 3) about z by each of `angles_rad` (n,)."""
    phi = np.asarray(angles_rad, dtype=np.float64)
    c, s = np.cos(phi), np.sin(phi)
    R = np.zeros((len(phi), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def axis_angle(axis: npt.ArrayLike, angle_rad: float) -> Mat3:
    """Rotation matrix about `axis` (normalised here) by `angle_rad` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.asarray(
        np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k), dtype=np.float64
    )


def rodrigues_batch(rotvecs: npt.ArrayLike) -> F64:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3) (axis * angle in rad)."""
    w = np.asarray(rotvecs, dtype=np.float64)
    theta = np.linalg.norm(w, axis=1)
    k = w / np.maximum(theta, 1e-12)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.asarray(np.eye(3)[None] + s * K + (1.0 - c) * (K @ K), dtype=np.float64)


def inv(T: Mat4) -> Mat4:
    """Inverse of a rigid transform (transpose the rotation; no general matrix inverse)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: Mat4, points: npt.ArrayLike) -> F64:
    """Points (n, 3) mapped by `T`: each row p becomes R p + t."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.asarray(p @ T[:3, :3].T + T[:3, 3], dtype=np.float64)


def normalize(v: npt.ArrayLike) -> Vec3:
    a = np.asarray(v, dtype=np.float64)
    return np.asarray(a / np.linalg.norm(a), dtype=np.float64)


def look_at(position: npt.ArrayLike, target: npt.ArrayLike, right_hint: npt.ArrayLike) -> Mat4:
    """world_T_cam of an OpenCV camera at `position` looking at `target`.

    The camera x axis (image right) is `right_hint` made perpendicular to the optical axis.
    """
    p = np.asarray(position, dtype=np.float64)
    z = normalize(np.asarray(target, dtype=np.float64) - p)
    x = np.asarray(right_hint, dtype=np.float64)
    x = x - np.dot(x, z) * z
    if np.linalg.norm(x) < 1e-9:
        raise InputError("look_at: right_hint is parallel to the optical axis")
    x = normalize(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), p)


def rotation_angle_rad(R: npt.ArrayLike) -> float:
    """Angle of a rotation matrix, robust near 0 and pi."""
    Rm = np.asarray(R, dtype=np.float64)
    # atan2 of the sine and cosine parts stays accurate at small angles where acos does not.
    s = 0.5 * np.linalg.norm(
        np.array([Rm[2, 1] - Rm[1, 2], Rm[0, 2] - Rm[2, 0], Rm[1, 0] - Rm[0, 1]])
    )
    c = 0.5 * (np.trace(Rm) - 1.0)
    return float(np.arctan2(s, c))


def pose_residual(a_T_b: Mat4, a_T_c: Mat4) -> tuple[float, float]:
    """(position error m, rotation error rad) between two poses of the same frame."""
    pos = float(np.linalg.norm(a_T_b[:3, 3] - a_T_c[:3, 3]))
    rot = rotation_angle_rad(a_T_b[:3, :3].T @ a_T_c[:3, :3])
    return pos, rot


def planar_T(x_m: float, y_m: float, yaw_rad: float) -> Mat4:
    """4x4 pose of a planar (x, y, yaw) in REP-103 axes (z up)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = x_m, y_m
    return T


def planar_from_T(T: Mat4) -> tuple[float, float, float]:
    """(x_m, y_m, yaw_rad) of a pose, dropping z, roll and pitch."""
    return float(T[0, 3]), float(T[1, 3]), math.atan2(float(T[1, 0]), float(T[0, 0]))


def wrap_angle(a_rad: float) -> float:
    """`a_rad` wrapped into [-pi, pi)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi
