"""Paper 000's fuzzy-oriented estimator (§3.3): observation-angle-guided icosphere
viewpoints, the upright in-plane range, a plane-aligned polish and eq. 7 symmetry
resolution, on the `CadEstimator` template (package docstring, steps 2, 4 and 5)."""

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
)
from perception.pose.estimator import CadEstimator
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
