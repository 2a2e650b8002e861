"""Rigid-transform helpers on 4x4 float64 `a_T_b` poses, with validation that names the input."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from motion.errors import PoseError

Mat4 = npt.NDArray[np.float64]
Vec = npt.NDArray[np.float64]

# Loose enough for poses composed from float32 sensor data, tight enough to catch a scale or
# shear that would move the tool by millimetres.
RIGID_TOL = 1e-6


def check_pose(pose: npt.ArrayLike, name: str) -> Mat4:
    """Return `pose` as a float64 4x4 rigid transform, or raise PoseError naming `name`."""
    try:
        T = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise PoseError(f"{name}: not a numeric array ({e})") from e
    if T.shape != (4, 4):
        raise PoseError(f"{name}: shape {T.shape}, expected (4, 4)")
    if not np.isfinite(T).all():
        raise PoseError(f"{name}: holds NaN or infinite values")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > RIGID_TOL:
        raise PoseError(f"{name}: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    ortho_err = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho_err > RIGID_TOL:
        raise PoseError(f"{name}: rotation is not orthonormal (|R^T R - I| = {ortho_err:.2e})")
    if np.linalg.det(R) < 0.0:
        raise PoseError(f"{name}: rotation is a reflection (det R < 0)")
    return T.copy()


def make_T(R: npt.ArrayLike, t: npt.ArrayLike) -> Mat4:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def rot_x(angle_rad: float) -> Vec:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> Vec:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> Vec:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def translation(x: float, y: float, z: float) -> Mat4:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def inv(T: Mat4) -> Mat4:
    """Inverse of a rigid transform (transpose the rotation; no general matrix inverse)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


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
