"""Pose error metrics (paper 003 §4.2, the BOP toolkit's `add`, `adi`, `re`, `te`).

- ADD (eq. 15): mean distance between model points under the estimated and the true pose.
- ADD-S (eq. 16): mean over model points x under the estimate of the distance to the
  nearest model point y under the true pose. The BOP toolkit's `adi` queries the other
  way (each true-pose point to its nearest estimated point); both are 0 for poses related
  by a symmetry and agree closely near the truth. Ours is eq. 16 as printed.
- Recall at 0.1 d: the share of errors at most 0.1 x the model diameter d.
- Rotation error: the angle of R_est R_gt^T in degrees; translation error: |t_est - t_gt|.

Poses are 4x4 `cam_T_obj`; model points are (n, 3) object-frame metres (dense surface
samples rather than mesh vertices, whose density is uneven on procedural meshes).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from rebar_common.errors import InputError

Mat4 = npt.NDArray[np.float64]


def _check(cam_T_est: Mat4, cam_T_gt: Mat4, pts: npt.ArrayLike) -> npt.NDArray[np.float64]:
    for name, T in (("cam_T_est", cam_T_est), ("cam_T_gt", cam_T_gt)):
        if np.shape(T) != (4, 4):
            raise InputError(f"{name} has shape {np.shape(T)}: expected (4, 4)")
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise InputError(f"model points have shape {p.shape}: expected (n >= 1, 3)")
    return p


def _transform(T: Mat4, p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(p @ T[:3, :3].T + T[:3, 3], dtype=np.float64)


def add(cam_T_est: Mat4, cam_T_gt: Mat4, pts: npt.ArrayLike) -> float:
    """ADD (paper 003 eq. 15) in metres."""
    p = _check(cam_T_est, cam_T_gt, pts)
    return float(np.linalg.norm(_transform(cam_T_est, p) - _transform(cam_T_gt, p), axis=1).mean())


def adds(cam_T_est: Mat4, cam_T_gt: Mat4, pts: npt.ArrayLike) -> float:
    """ADD-S (paper 003 eq. 16) in metres: estimated points to their nearest true points."""
    p = _check(cam_T_est, cam_T_gt, pts)
    tree = cKDTree(_transform(cam_T_gt, p))
    d, _ = tree.query(_transform(cam_T_est, p), k=1)
    return float(np.mean(d))


def rotation_error_deg(R_est: npt.ArrayLike, R_gt: npt.ArrayLike) -> float:
    """Angle of the rotation taking R_gt to R_est, in degrees (0 .. 180)."""
    Re = np.asarray(R_est, dtype=np.float64)[:3, :3]
    Rg = np.asarray(R_gt, dtype=np.float64)[:3, :3]
    c = 0.5 * (float(np.trace(Re @ Rg.T)) - 1.0)
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, c)))))


def translation_error_m(t_est: npt.ArrayLike, t_gt: npt.ArrayLike) -> float:
    """Euclidean distance between two translations (3-vectors or 4x4 poses), metres."""
    a = np.asarray(t_est, dtype=np.float64)
    b = np.asarray(t_gt, dtype=np.float64)
    a = a[:3, 3] if a.shape == (4, 4) else a.reshape(-1)
    b = b[:3, 3] if b.shape == (4, 4) else b.reshape(-1)
    if a.shape != (3,) or b.shape != (3,):
        raise InputError(f"translations have shapes {a.shape}, {b.shape}: expected 3-vectors")
    return float(np.linalg.norm(a - b))


def recall_at(errors_m: npt.ArrayLike, diameter_m: float, fraction: float = 0.1) -> float:
    """Share (0..1) of errors at most `fraction` x `diameter_m` (Recall@0.1d by default)."""
    e = np.asarray(errors_m, dtype=np.float64).reshape(-1)
    if diameter_m <= 0 or not np.isfinite(diameter_m):
        raise InputError(f"diameter_m={diameter_m}: expected a positive number")
    if len(e) == 0:
        return 0.0
    return float(np.mean(e <= fraction * diameter_m))
