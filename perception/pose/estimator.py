"""The estimator template and the CAD-model estimators built on it.

`PoseEstimator.estimate` is the one pipeline of every estimator (package docstring):
observe -> hypotheses -> initial poses -> refine -> score (and rank) -> polish the winner
-> symmetry resolution -> the result. Subclasses fill in the hooks:

- `_check_inputs(plane)`: input checks that come first (the fuzzy estimator's plane);
- `_hypotheses(obs, plane)`: the hypotheses to try (anything with a length);
- `_initial_poses(obs, hypotheses)`: cam_R_obj (h, 3, 3) and cam_t_obj (h, 3);
- `_score(obs, R, t)`: render and compare; `_rank(scores, R, plane)`: priors on top;
- `_gate_score(obs, R, t)`: the winner's score that `min_score` gates;
- `_polish(obs, plane, R, t)`: the winner's final refinement;
- `_symmetries()`: the symmetries to resolve the winner among (None: return it as found).

`CadEstimator` is the CAD-mesh base (a `ModelIndex`, icosphere hypotheses placed on the
viewing ray, ray-cast scoring); `FullSearchEstimator` is the FoundationPose-style baseline
and `perception.pose.fuzzy.FuzzyOrientedEstimator` paper 000's method. The model-free
`perception.pose.reference_estimator.ReferenceEstimator` is the third subclass.
"""

from __future__ import annotations

import time
from collections.abc import Sized
from typing import Generic, TypeVar

import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.icosphere import icosphere_vertices, inplane_rotation, look_at_rotations
from perception.models import ObjectModel
from perception.planes import Plane
from perception.pose.core import (
    F64,
    ModelIndex,
    Observation,
    ObservationError,
    PoseConfig,
    PoseEstimate,
    PoseInputError,
    SurfaceIndex,
    even_subset,
    observe,
    ray_frame,
    raycast_depth,
    refine_point_to_plane,
    score_gate,
    score_rendered,
    visible_centroid_translation,
)
from perception.symmetry import canonical_pose
from rebar_common.se3 import make_T

H = TypeVar("H", bound=Sized)


class PoseEstimator(Generic[H]):
    """The estimation template: `estimate` runs the pipeline, subclasses fill the hooks
    (module docstring). `pose_config` holds the refiner and scorer parameters, `index`
    the model's closest-point lookup and surface samples, `object_diameter_m` the model's
    size (to drop masked pixels far off the object)."""

    #: The failure reason when `_hypotheses` gives none.
    no_hypotheses_reason = "no hypothesis to try"

    def __init__(
        self, pose_config: PoseConfig, index: SurfaceIndex, object_diameter_m: float
    ) -> None:
        self.pose_config = pose_config
        self.index = index
        self.object_diameter_m = float(object_diameter_m)

    # -- the pipeline -------------------------------------------------------------------
    def estimate(
        self, frame: RGBDFrame, mask: npt.NDArray[np.bool_], plane: Plane | None = None
    ) -> PoseEstimate:
        """The pose of the model in `frame` where `mask` (H, W bool) selects it; `plane`
        is the plane the object rests on (n toward the camera), when known."""
        self._check_inputs(plane)
        start = time.perf_counter()
        cfg = self.pose_config
        try:
            obs = self._observe(frame, mask)
        except ObservationError as err:
            return self._fail(str(err), start, 0)
        hypotheses = self._hypotheses(obs, plane)
        n_hyp = len(hypotheses)
        if n_hyp == 0:
            return self._fail(self.no_hypotheses_reason, start, 0)
        R, t = self._initial_poses(obs, hypotheses)
        pts = even_subset(obs.points, cfg.n_points)
        R, t = self._refine(R, t, pts, cfg.iterations, cfg.gate_start_m, cfg.gate_end_m)
        scores = self._rank(self._score(obs, R, t), R, plane)
        best = int(np.argmax(scores))
        Rb, tb = self._polish(obs, plane, R[best : best + 1], t[best : best + 1])
        score = float(self._gate_score(obs, Rb, tb)[0])
        cam_T_obj = make_T(Rb[0], tb[0])
        symmetries = self._symmetries()
        if symmetries is not None:
            cam_T_obj, _ = canonical_pose(cam_T_obj, symmetries)
        ms = (time.perf_counter() - start) * 1e3
        if not np.isfinite(cam_T_obj).all():
            return self._fail("refinement diverged (non-finite pose)", start, n_hyp)
        if score < cfg.min_score:
            return PoseEstimate(
                cam_T_obj,
                score,
                n_hyp,
                cfg.iterations,
                ms,
                ok=False,
                reason=f"best render-and-compare score {score:.2f} < {cfg.min_score}",
            )
        return PoseEstimate(cam_T_obj, score, n_hyp, cfg.iterations, ms)

    # -- hooks --------------------------------------------------------------------------
    def _check_inputs(self, plane: Plane | None) -> None:
        """Input checks before anything else (none by default)."""

    def _observe(self, frame: RGBDFrame, mask: npt.NDArray[np.bool_]) -> Observation:
        return observe(frame, mask, self.pose_config, self.object_diameter_m)

    def _hypotheses(self, obs: Observation, plane: Plane | None) -> H:
        """The hypotheses to try."""
        raise NotImplementedError

    def _initial_poses(self, obs: Observation, hypotheses: H) -> tuple[F64, F64]:
        """cam_R_obj (h, 3, 3) and cam_t_obj (h, 3) of the hypotheses."""
        raise NotImplementedError

    def _refine(
        self,
        R: F64,
        t: F64,
        pts: F64,
        iterations: int,
        g0: float,
        g1: float,
        tilt: bool = True,
    ) -> tuple[F64, F64]:
        """Robust point-to-plane Gauss-Newton on all hypotheses at once (object frame);
        `tilt=False` keeps the object z axis: only the turn about it and the translation
        move (4 degrees of freedom). See `refine_point_to_plane`."""
        return refine_point_to_plane(self.index.lookup, R, t, pts, iterations, g0, g1, tilt)

    def _score(self, obs: Observation, R: F64, t: F64) -> F64:
        """Render-and-compare score (h,) of every hypothesis."""
        raise NotImplementedError

    def _gate_score(self, obs: Observation, R: F64, t: F64) -> F64:
        """The winner's score that `min_score` gates (the ranking score by default)."""
        return self._score(obs, R, t)

    def _rank(self, scores: F64, R: F64, plane: Plane | None) -> F64:
        """The scores the winner is picked by (the render-and-compare ones by default)."""
        return scores

    def _polish(self, obs: Observation, plane: Plane | None, R: F64, t: F64) -> tuple[F64, F64]:
        """Refine the winner (1 hypothesis) against `polish_points` points."""
        g = self.pose_config.polish_gate_m
        pts = even_subset(obs.points, self.pose_config.polish_points)
        return self._refine(R, t, pts, self.pose_config.polish_iterations, g, g)

    def _symmetries(self) -> F64 | None:
        """(k, 4, 4) object-frame symmetries, identity first, to return the eq. 7
        canonical equivalent among; None returns the winner as it is."""
        return None

    def _fail(self, reason: str, start: float, n_hyp: int) -> PoseEstimate:
        ms = (time.perf_counter() - start) * 1e3
        return PoseEstimate(None, 0.0, n_hyp, 0, ms, ok=False, reason=reason)


class CadEstimator(PoseEstimator[F64]):
    """The CAD-mesh estimators' base: a `ModelIndex` of `model`, icosphere viewpoints
    (obj_R_vcam of the look-at cameras) as hypotheses, each placed in a frame whose z axis
    is the viewing ray with its visible-surface centroid on the observed one, and ray-cast
    render-and-compare scoring. `index`: share one between estimators of the same model."""

    no_hypotheses_reason = "no icosphere viewpoint matches the observation angle"

    def __init__(
        self, model: ObjectModel, config: PoseConfig | None = None, index: ModelIndex | None = None
    ) -> None:
        if not isinstance(model, ObjectModel):
            raise PoseInputError(f"model: expected an ObjectModel, got {type(model).__name__}")
        self.model = model
        self.config = config if config is not None else PoseConfig()
        if index is not None and index.model is not model:
            raise PoseInputError("index: built for a different model")
        self.index: ModelIndex = (
            index
            if index is not None
            else ModelIndex(model, self.config.field_voxel_m, self.config.field_pad_m)
        )
        super().__init__(self.config, self.index, model.diameter_m)
        cfg = self.config
        self.viewpoints = icosphere_vertices(cfg.icosphere_subdivisions)
        self.view_R = look_at_rotations(self.viewpoints)  # obj_R_vcam
        self.grid_rad = np.deg2rad(np.arange(0.0, 360.0, cfg.inplane_step_deg))

    def _initial_poses(self, obs: Observation, hypotheses: F64) -> tuple[F64, F64]:
        """cam_R_obj and cam_t_obj of the views obj_R_vcam (h, 3, 3), seen along the ray."""
        cam_R_ray = ray_frame(obs.ray)
        R = cam_R_ray[None] @ hypotheses.transpose(0, 2, 1)
        t = visible_centroid_translation(self.index.samples, self.index.sample_normals, obs, R)
        return R, t

    def _score(self, obs: Observation, R: F64, t: F64) -> F64:
        """Ray-cast render and compare (package docstring, step 4)."""
        z_ren = raycast_depth(self.index.scene, obs, R, t, self.config.raycast_threads)
        cfg = self.config
        return score_rendered(obs, z_ren, cfg.inlier_tol_m, cfg.free_space_weight)

    def _gate_score(self, obs: Observation, R: F64, t: F64) -> F64:
        """`score_gate`: normalised by what the model can explain, silhouettes forgiven."""
        z_ren = raycast_depth(self.index.scene, obs, R, t, self.config.raycast_threads)
        cfg = self.config
        return score_gate(obs, z_ren, cfg.inlier_tol_m, cfg.free_space_weight)


class FullSearchEstimator(CadEstimator):
    """The FoundationPose-style baseline: all 42 x 6 = 252 icosphere hypotheses, no
    observation-angle restriction, no symmetry resolution. `plane` is ignored."""

    def _hypotheses(self, obs: Observation, plane: Plane | None) -> F64:
        inplane = inplane_rotation(self.grid_rad)
        return np.asarray((self.view_R[:, None] @ inplane[None]).reshape(-1, 3, 3))
