"""Small rigid-transform helpers for the simulator (4x4 float64 `a_T_b` poses)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Mat4 = npt.NDArray[np.float64]
Vec3 = npt.NDArray[np.float64]


def rot_x(angle_rad: float) -> npt.NDArray[np.float64]:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> npt.NDArray[np.float64]:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> npt.NDArray[np.float64]:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle(axis: npt.ArrayLike, angle_rad: float) -> npt.NDArray[np.float64]:
    """Rotation matrix about a unit `axis` by `angle_rad` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.asarray(
        np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k), dtype=np.float64
    )


def make_T(R: npt.ArrayLike, t: npt.ArrayLike) -> Mat4:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def inv_T(T: Mat4) -> Mat4:
    """Inverse of a rigid transform."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: Mat4, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def normalize(v: npt.ArrayLike) -> Vec3:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def look_at(position: npt.ArrayLike, target: npt.ArrayLike, right_hint: npt.ArrayLike) -> Mat4:
    """world_T_cam of an OpenCV camera at `position` looking at `target`.

    The camera x axis (image right) is `right_hint` made perpendicular to the optical axis.
    """
    p = np.asarray(position, dtype=np.float64)
    z = normalize(np.asarray(target, dtype=np.float64) - p)
    x = np.asarray(right_hint, dtype=np.float64)
    x = x - np.dot(x, z) * z
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: right_hint is parallel to the optical axis")
    x = normalize(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), p)
