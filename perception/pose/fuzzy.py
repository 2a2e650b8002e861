"""Paper 000's fuzzy-oriented estimator (§3.3): observation-angle-guided icosphere
viewpoints, the upright in-plane range, a plane-aligned polish and eq. 7 symmetry
resolution, on the `CadEstimator` template (package docstring, steps 2, 4 and 5);
`LayerAlignedEstimator`, its layer-crossing variant with hypotheses in the layer plane
(any camera roll or cage inclination), and `design_intersection_frame` (DESIGN §3)."""

from __future__ import annotations

import numpy as np

from perception.icosphere import inplane_rotation, upright_inplane_rad
from perception.models import ObjectModel
from perception.planes import Plane
from perception.pose.core import (
    F64,
    ModelIndex,
    Observation,
    PoseConfig,
    PoseInputError,
    check_plane,
    even_subset,
    raycast_depth,
    score_gate,
    visible_centroid_translation,
)
from perception.pose.estimator import CadEstimator
from perception.symmetry import orientation_score
from rebar_common.se3 import rodrigues_batch


class FuzzyOrientedEstimator(CadEstimator):
    """Paper 000's fuzzy-oriented estimator: observation-angle-guided viewpoints, upright
    in-plane range, then eq. 7 symmetry resolution (needs the model's symmetries and the
    layer plane, n toward the camera)."""

    def __init__(
        self, model: ObjectModel, config: PoseConfig | None = None, index: ModelIndex | None = None
    ) -> None:
        syms = getattr(model, "symmetries", None)
        arr = None if syms is None else np.asarray(syms, dtype=np.float64)
        if arr is None or arr.ndim != 3 or arr.shape[1:] != (4, 4) or len(arr) == 0:
            raise PoseInputError(
                f"model {getattr(model, 'name', '?')!r} has no symmetry list: symmetry "
                "resolution needs (k, 4, 4) transforms with the identity first"
            )
        if not np.allclose(arr[0], np.eye(4)):
            raise PoseInputError(
                f"model {getattr(model, 'name', '?')!r}: "
                "the symmetry list must start with the identity"
            )
        super().__init__(model, config, index)
        cfg = self.config
        self.theta_prime = np.arccos(np.clip(-self.viewpoints[:, 2], -1.0, 1.0))  # eq. 4
        self.upright = upright_inplane_rad(self.view_R)
        beta = np.deg2rad(cfg.beta_deg)
        # The in-plane angles of the full grid inside (-β, β) around each view's upright turn.
        off = np.angle(np.exp(1j * (self.grid_rad[None] - self.upright[:, None])))
        self.inplane_ok = np.abs(off) < beta - 1e-9  # (views, grid)

    def _check_inputs(self, plane: Plane | None) -> None:
        check_plane(plane)  # bad planes are input errors even when the mask is also bad

    def observation_angle(self, frame_ray: F64, plane: Plane) -> float:
        """θ of eq. 2-3 in radians: the angle between the viewing ray and the plane normal."""
        return float(np.arccos(np.clip(float(plane.n @ frame_ray), -1.0, 1.0)))

    def _hypotheses(self, obs: Observation, plane: Plane | None) -> F64:
        pl = check_plane(plane)
        theta = self.observation_angle(obs.ray, pl)
        tol = np.deg2rad(self.config.angle_tolerance_deg)
        keep_view = np.abs(self.theta_prime - theta) <= tol  # eq. 5 within the tolerance
        out = []
        for i in np.flatnonzero(keep_view):
            for a in self.grid_rad[self.inplane_ok[i]]:
                out.append(self.view_R[i] @ inplane_rotation(a)[0])
        return np.asarray(out, dtype=np.float64).reshape(-1, 3, 3)

    def _polish(self, obs: Observation, plane: Plane | None, R: F64, t: F64) -> tuple[F64, F64]:
        """Turn the winner's z axis onto the layer normal when it is already within
        `align_z_max_deg` of it, then polish only the turn about z and the translation.

        DESIGN §3 defines the intersection z axis as the layer normal, and the objects of
        paper 000 rest on the plane; the plane is fitted to many more points than the
        object offers, so this removes most of the residual tilt (in the simulator the
        median rotation error drops from about 0.25 to 0.08 deg), which is what decides
        eq. 7 near its ties. An object tilted off the plane by more than the threshold
        keeps its own tilt (full 6-DoF polish). Not in paper 000; 0 turns it off.
        """
        limit = np.deg2rad(self.config.align_z_max_deg)
        if plane is None or limit <= 0.0:
            return super()._polish(obs, plane, R, t)
        z = R[0][:, 2]
        n = np.asarray(plane.n, dtype=np.float64)
        # A symmetric equivalent may carry z away from the camera: align with the nearer sign.
        n = n if float(n @ z) >= 0.0 else -n
        axis = np.cross(z, n)
        s, c = float(np.linalg.norm(axis)), float(z @ n)
        angle = float(np.arctan2(s, c))
        if angle > limit:
            return super()._polish(obs, plane, R, t)
        R2 = R if s < 1e-12 else (rodrigues_batch((axis / s * angle)[None])[0] @ R[0])[None]
        g = self.config.polish_gate_m
        pts = even_subset(obs.points, self.config.polish_points)
        return self._refine(R2, t, pts, self.config.polish_iterations, g, g, tilt=False)

    def _symmetries(self) -> F64:
        return np.asarray(self.model.symmetries, dtype=np.float64)


#: The layer-aligned gate's depth tolerance in robust sigmas of the fit residuals, and its
#: cap as a multiple of `PoseConfig.inlier_tol_m` (`LayerAlignedEstimator.gate_tolerance`).
GATE_NOISE_SIGMAS = 2.5
GATE_TOL_MAX_FACTOR = 3.0


class LayerAlignedEstimator(FuzzyOrientedEstimator):
    """The fuzzy-oriented estimator for crossings of a layer (the pipeline's pose stage):
    the hypotheses are the model lying in the layer (z = the layer normal toward the
    camera) turned about that normal by `layer_inplane_step_deg` steps over [0, 180)
    (the 180 deg turn about z is a symmetry of every crossing), starting from the image
    x axis projected into the layer.

    Paper 000's in-plane range is taken from an upright camera looking at an upright
    object (object +z up in the image). A crossing is seen face-on, where "+z up" says
    nothing about the turn about z, and a rolled camera or an inclined cage moves the bars
    in the image by the roll: the range is taken relative to the image x axis projected
    into the layer instead, which covers any roll and any inclination. Refinement,
    scoring, the plane-aligned polish and eq. 7 are the fuzzy estimator's.
    """

    no_hypotheses_reason = "no layer plane to align the hypotheses with"

    def __init__(
        self,
        model: ObjectModel,
        config: PoseConfig | None = None,
        index: ModelIndex | None = None,
        layer_inplane_step_deg: float = 30.0,
    ) -> None:
        super().__init__(model, config, index)
        if not 0.0 < layer_inplane_step_deg <= 90.0:
            raise PoseInputError(f"layer_inplane_step_deg={layer_inplane_step_deg}: need (0, 90]")
        self.layer_angles = np.deg2rad(np.arange(0.0, 180.0 - 1e-9, layer_inplane_step_deg))

    def _hypotheses(self, obs: Observation, plane: Plane | None) -> F64:
        """cam_R_obj (h, 3, 3) of the model lying in the layer (class docstring)."""
        n = np.asarray(check_plane(plane).n, dtype=np.float64)
        x_ref = layer_image_x(n)
        y_ref = np.cross(n, x_ref)
        c, s = np.cos(self.layer_angles), np.sin(self.layer_angles)
        x = c[:, None] * x_ref[None] + s[:, None] * y_ref[None]
        y = np.cross(n[None], x)
        return np.stack([x, y, np.broadcast_to(n, x.shape)], axis=2)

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
        """4 degrees of freedom (the turn about the layer normal and the translation): a
        crossing lies in its layer, whose normal is fitted to thousands of points, while
        a few hundred points on two thin bars let a 6-DoF refinement slide into a tilt."""
        return super()._refine(R, t, pts, iterations, g0, g1, tilt=False)

    def _initial_poses(self, obs: Observation, hypotheses: F64) -> tuple[F64, F64]:
        R = np.asarray(hypotheses, dtype=np.float64)
        t = visible_centroid_translation(self.index.samples, self.index.sample_normals, obs, R)
        return R, t

    def gate_tolerance(self, obs: Observation, R: F64, t: F64) -> F64:
        """The depth tolerance (h,) of the gate score: `inlier_tol_m`, widened to
        `GATE_NOISE_SIGMAS` robust sigmas of the observed points' distances to the fitted
        model surface (at most `GATE_TOL_MAX_FACTOR` x `inlier_tol_m`).

        A fixed 5 mm suits a D435 at 0.5-1 m; its depth noise grows with the square of the
        distance (about 10 mm at 2 m), and a ToF camera adds amplitude noise and multipath,
        so a right pose on two bars a few pixels wide scores below the gate on noise alone.
        The residual spread of the fit itself measures that noise, whatever the sensor."""
        cfg = self.config
        pts = even_subset(obs.points, cfg.n_points)
        Ro = R.transpose(0, 2, 1)
        q = pts[None] @ Ro.transpose(0, 2, 1) - np.einsum("hij,hj->hi", Ro, t)[:, None]
        cp, _ = self.index.lookup(q)
        dist = np.linalg.norm(q - cp, axis=2)
        sigma = 1.4826 * np.median(dist, axis=1)
        return np.asarray(
            np.clip(
                GATE_NOISE_SIGMAS * sigma, cfg.inlier_tol_m, GATE_TOL_MAX_FACTOR * cfg.inlier_tol_m
            ),
            dtype=np.float64,
        )

    def _gate_score(self, obs: Observation, R: F64, t: F64) -> F64:
        """`score_gate` with the noise-adapted depth tolerance (`gate_tolerance`)."""
        z_ren = raycast_depth(self.index.scene, obs, R, t, self.config.raycast_threads)
        tol = self.gate_tolerance(obs, R, t)
        fsw = self.config.free_space_weight
        return np.asarray(
            [score_gate(obs, z_ren[i : i + 1], float(tol[i]), fsw)[0] for i in range(len(R))],
            dtype=np.float64,
        )


def layer_image_x(n: F64) -> F64:
    """The image x axis (camera +x) projected into the plane of unit normal `n`, unit
    (the camera y axis turned onto the plane when x is along `n`)."""
    for ref in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        v = ref - (ref @ n) * n
        norm = float(np.linalg.norm(v))
        if norm > 1e-6:
            return v / norm if ref[0] else np.cross(v / norm, n)
    raise PoseInputError(f"plane normal {n!r} is not a unit vector")


def design_intersection_frame(cam_R_obj: F64, n: F64) -> F64:
    """The DESIGN §3 intersection frame of a crossing whose estimated model axes are the
    columns of `cam_R_obj`: z the model z turned toward the camera side of the layer
    (normal `n` toward the camera), x along the bar (model x or y) closer to the image x
    axis projected into the layer, y = z x x, and of x and -x the one eq. 7 prefers.

    A relabelling of the same crossing (its origin, the midpoint of the bars' common
    perpendicular, does not move): which bar lies in front does not enter, so the frame is
    the same whichever of the two bars the model's front bar was fitted to."""
    R = np.asarray(cam_R_obj, dtype=np.float64)
    x, y, z = R[:, 0], R[:, 1], R[:, 2]
    if float(z @ n) < 0.0:
        y, z = -y, -z  # 180 deg about x: z toward the camera
    ref = layer_image_x(z)
    a = x if abs(float(x @ ref)) >= abs(float(y @ ref)) else y
    cands = []
    for xx in (a, -a):
        cands.append(np.stack([xx, np.cross(z, xx), z], axis=1))
    scores = [float(orientation_score(c)) for c in cands]
    return cands[int(np.argmax(np.round(scores, 9)))]
