"""6-DoF object pose from one masked RGB-D view: the fuzzy-oriented estimator of paper 000
§3.3 and the FoundationPose-style full search it is compared with.

Both estimators run one pipeline (`PoseEstimator.estimate`, `estimator.py`; the
reference-model estimator of paper 003 runs it too) and differ only in their hypotheses
and in the final symmetry resolution:

1. **Translation**: the mask's bounding-box centre back-projected at the median masked
   depth (as FoundationPose), then, per hypothesis, shifted so that the centroid of the
   model surface that faces the camera lands on the centroid of the observed points.
2. **Hypotheses**: OpenCV cameras on an icosphere (subdivision 1: 42 viewpoints) looking
   at the object, built with FoundationPose's look-at (up = object +z), each turned about
   its viewing axis. The full search keeps every viewpoint and the in-plane angles
   0, 60, ..., 300 deg: 252 hypotheses. The fuzzy-oriented one (§3.3.1) keeps a viewpoint
   only if its observation angle θ' (eq. 4, cos θ' = -ε_z) is within `angle_tolerance_deg`
   of θ measured from the layer plane (eq. 2-3: cos θ = n · a, n the plane normal toward
   the camera, a the viewing ray through the object; the paper's a = (0, 0, 1) is this ray
   at the image centre), eq. 5, and only the in-plane angles of the same 60 deg grid inside
   (-β, β) around the upright turn (the paper's quadrant rule, see
   `perception.icosphere.upright_inplane_rad`; with this look-at the upright turn is
   180 deg in every octant, so the fuzzy in-plane angle is 180 deg). With β = 30 deg that
   open interval holds exactly one grid angle, so the fuzzy set has one hypothesis per
   kept viewpoint: 12 to 16 for the 45-60 deg camera elevations of paper 000's turntable
   (16 at 45 deg, 12 at 52.5 deg, 13 at 60 deg), up to 24 for a camera at 30 deg
   elevation; the paper reports 16. Every hypothesis is placed in a frame whose z axis is
   the viewing ray to the object, so off-centre objects are seen from the same angle as
   the virtual camera saw them.
3. **Refinement** (stands in for FoundationPose's refiner network, which needs a GPU and
   weights): robust point-to-plane Gauss-Newton of every hypothesis at once, against
   `n_points` observed points. Closest model points and their face normals come from a
   voxel field precomputed once per model with Open3D's `compute_closest_points` (exact
   on the mesh at the voxel centres), so a correspondence is one array lookup. Tukey
   weights with a correspondence gate that shrinks from `gate_start_m` to `gate_end_m`.
4. **Scoring** (render and compare): each refined hypothesis is ray-cast (Open3D
   `RaycastingScene` on the model mesh) at a grid of about `score_pixels` pixels of the
   mask's box; score = (inliers - free_space_weight * violations) / valid mask pixels,
   where an inlier is a masked pixel whose observed and rendered depth agree within
   `inlier_tol_m`, and a violation any pixel where the model would sit in front of a
   surface the sensor saw through (observed depth behind the rendered one). Best wins; it
   is polished with `polish_points` points. The fuzzy estimator first turns the winner's
   z axis onto the layer normal when within `align_z_max_deg` (an addition to paper 000,
   see `FuzzyOrientedEstimator._polish`) and then polishes only yaw and translation.
5. **Symmetry resolution** (fuzzy only, §3.3.2): over R_est · S_i the eq. 7 maximum
   (`perception.symmetry.canonical_pose`). The full search returns whichever equivalent
   won, like FoundationPose.

Speed: everything after the inputs is vectorised over hypotheses (one Gauss-Newton step of
all of them is a handful of array operations on (h, n) arrays, one ray-casting call scores
them all), the observed points are subsampled evenly to `n_points` (`polish_points` for
the winner), and the voxel field, surface samples and ray-casting scene are built once per
model (`ModelIndex`, about 0.2 s; share one between estimators). Ray casting runs on
`raycast_threads` threads (1: the estimate is single-threaded, so its cost is the same
on a loaded machine and the time ratio between the two estimators is the work ratio).

Layout (every name below is re-exported here):

- `core`: the shared numerics: `observe` -> `Observation` (or `ObservationError`),
  `ModelIndex` / `SurfaceIndex`, `ray_frame`, `visible_centroid_translation`,
  `refine_point_to_plane`, `raycast_depth` + `score_rendered`, `PoseConfig`,
  `PoseEstimate`, the errors;
- `estimator`: the `PoseEstimator` template (the steps above as one `estimate()` with hook
  methods), `CadEstimator` and `FullSearchEstimator`;
- `fuzzy`: `FuzzyOrientedEstimator`;
- `fusion`, `reference_model`, `reference_estimator`: the model-free reference-model
  estimator of paper 003 (docs/reference_model.md) on the same template;
- `stages`: the pipeline's pose stages (`IntersectionPoseStage`, `FuzzyPoseStage`,
  `plane_pose_stage`, `ReferencePoseStage`).

Bad input (empty mask, wrong shapes, a plane facing away from the camera, a model without
symmetries) raises `PoseInputError`; a valid input that cannot give a pose (too few valid
depth points, no hypothesis that explains the data) returns `ok=False` with a reason, and
`cam_T_obj` None where there is no pose at all.
"""

from perception.pose.core import (
    Mat4,
    ModelIndex,
    Observation,
    ObservationError,
    PoseConfig,
    PoseError,
    PoseEstimate,
    PoseInputError,
    ReferenceInputError,
    ReferenceModelError,
    SurfaceIndex,
    check_plane,
    even_subset,
    o3d_tensor,
    observe,
    ray_frame,
    raycast_depth,
    refine_point_to_plane,
    score_rendered,
    visible_centroid_translation,
)
from perception.pose.estimator import CadEstimator, FullSearchEstimator, PoseEstimator
from perception.pose.fusion import FusionConfig, ReferenceView
from perception.pose.fuzzy import FuzzyOrientedEstimator
from perception.pose.reference_estimator import ReferenceConfig, ReferenceEstimator
from perception.pose.reference_model import PointIndex, ReferenceModel
from perception.pose.stages import (
    MAX_TILT_DEG,
    FuzzyPoseStage,
    IntersectionPoseStage,
    ReferencePoseStage,
    plane_pose_stage,
    snap_diameter,
)

__all__ = [
    "MAX_TILT_DEG",
    "CadEstimator",
    "FullSearchEstimator",
    "FusionConfig",
    "FuzzyOrientedEstimator",
    "FuzzyPoseStage",
    "IntersectionPoseStage",
    "Mat4",
    "ModelIndex",
    "Observation",
    "ObservationError",
    "PointIndex",
    "PoseConfig",
    "PoseError",
    "PoseEstimate",
    "PoseEstimator",
    "PoseInputError",
    "ReferenceConfig",
    "ReferenceEstimator",
    "ReferenceInputError",
    "ReferenceModel",
    "ReferenceModelError",
    "ReferencePoseStage",
    "ReferenceView",
    "SurfaceIndex",
    "check_plane",
    "even_subset",
    "o3d_tensor",
    "observe",
    "plane_pose_stage",
    "ray_frame",
    "raycast_depth",
    "refine_point_to_plane",
    "score_rendered",
    "snap_diameter",
    "visible_centroid_translation",
]
