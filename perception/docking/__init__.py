"""Docking perception: semantic keypoints, SC-RANSAC and the base docking estimate.

Paper 004 §2.1.3 and §2.2. Each detected crossing becomes one 3-D keypoint (the geometric
median of its ROI points on the raw depth, eq. 1); SC-RANSAC then picks the cage's front
layer among all planes through keypoint triples by a structural congruence score
T = S_cop x (w1 S_ort + w2 S_cov) (eq. 2-7) instead of the inlier count alone, and refits
the winner by least squares. `docking_estimate` turns that plane and the camera's mount
extrinsic into the heading error, stand-off distance and lateral offset the base servo
needs.

Modules, in data-flow order:

* `keypoints`: `Keypoints`, `geometric_median`, `keypoints` (eq. 1).
* `sc_ransac`: `SCRansacParams` (the tunables, validated), `SCRansacResult`, `sc_ransac`
  (vectorised, the one to use) and `sc_ransac_reference` (the literal loop); the choices the
  paper leaves open are in its docstring.
* `geometry`: the plane and 2-D geometry both SC-RANSACs score with, one set at a time and
  batched (least-squares frames, hull areas, S_ort, FOV area).
* `estimate`: `DockingEstimate`, `docking_estimate`, `estimate_docking` (one frame, end to
  end).
* `errors`: `DockingInputError` (malformed input; `SCRansacParamsError` for a bad
  parameter) and `DockingError` (no plane in valid input).

The public names are re-exported here, so `from perception.docking import X` works.
"""

from perception.docking.errors import DockingError, DockingInputError, SCRansacParamsError
from perception.docking.estimate import DockingEstimate, docking_estimate, estimate_docking
from perception.docking.geometry import DEFAULT_K_NEIGHBOURS, fov_area_m2, orthogonality_score
from perception.docking.keypoints import Keypoints, geometric_median, keypoints
from perception.docking.sc_ransac import (
    DEFAULT_MIN_FOV_FRACTION,
    DEFAULT_PARAMS,
    DEFAULT_THRESHOLD_M,
    DEFAULT_WEIGHTS,
    SCRansacParams,
    SCRansacResult,
    sc_ransac,
    sc_ransac_reference,
)

__all__ = [
    "DEFAULT_K_NEIGHBOURS",
    "DEFAULT_MIN_FOV_FRACTION",
    "DEFAULT_PARAMS",
    "DEFAULT_THRESHOLD_M",
    "DEFAULT_WEIGHTS",
    "DockingError",
    "DockingEstimate",
    "DockingInputError",
    "Keypoints",
    "SCRansacParams",
    "SCRansacParamsError",
    "SCRansacResult",
    "docking_estimate",
    "estimate_docking",
    "fov_area_m2",
    "geometric_median",
    "keypoints",
    "orthogonality_score",
    "sc_ransac",
    "sc_ransac_reference",
]
