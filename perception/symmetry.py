"""Symmetry resolution among equivalent poses (paper 000 §3.3.2, eq. 6-7).

For a predicted rotation R_est and the model's discrete symmetries S_i (object frame),
the equivalent rotations are R_i = R_est S_i (eq. 6). The canonical one maximises
score(R_i) = <R_i[:, 1], -y_cam> + <R_i[:, 0], x_cam> (eq. 7): the object y axis as close
as possible to image-up and its x axis to image-right.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Mat4 = npt.NDArray[np.float64]


def orientation_score(R: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Eq. 7 for one (3, 3) or a stack (n, 3, 3) of camera-frame rotations."""
    R = np.asarray(R, dtype=np.float64)
    # <R[:,1], -y_cam> = -R[1,1]; <R[:,0], x_cam> = R[0,0].
    return -R[..., 1, 1] + R[..., 0, 0]


def canonical_pose(cam_T_obj: Mat4, symmetries: npt.NDArray[np.float64]) -> tuple[Mat4, int]:
    """The canonical equivalent of `cam_T_obj` and the index of the symmetry used.

    `symmetries` is (n, 4, 4) object-frame transforms including the identity; the pose
    with the highest eq. 7 score wins, ties broken by the lowest index (identity first).
    """
    syms = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    candidates = cam_T_obj[None] @ syms
    scores = orientation_score(candidates[:, :3, :3])
    # Round so numerically tied candidates (e.g. exactly side-on views) resolve stably.
    best = int(np.argmax(np.round(scores, 9)))
    return candidates[best], best
