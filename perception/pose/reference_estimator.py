"""Model-free 6-DoF pose from a `ReferenceModel` (paper 003, SFRF6D, §3.2-3.3, without its
attention networks), on the estimator template of `perception.pose.estimator`.

**Estimation** (`ReferenceEstimator.estimate`: the `PoseEstimator` template's pipeline,
the same `PoseEstimate` as the CAD estimators; the hooks named in brackets):

1. Observation: the CAD estimators' (`perception.pose.core.observe`).
2. Anchor views (§3.2): each reference camera's view of the fused model (points facing it,
   the front-most per cell of a z-buffer), in that camera's frame: P_j, with its centroid
   c_j (eq. 7) and principal axes F_j (covariance eigenvectors, eq. 8; smallest axis toward
   the camera).
3. Coarse alignment (eq. 7-9, 11): the query's centroid c_Q and axes F_Q. Candidate
   relative rotations camQ_R_camj = F_Q Rz(phi) F_j^T (principal axes aligned, the turn
   about the smallest axis, which the covariance of a near-symmetric object does not fix,
   searched on a `coarse_angles` grid) and Rq Rz(phi) Rj^T (the turn about the viewing ray,
   Rq, Rj the ray frames of the centroids) for the objects whose principal axes a partial
   view does not pin; every candidate at the scales `coarse_scales` (eq. 11's [s0, s1];
   the model is metric, so the scale only widens the basin). Each is scored by the IoU of
   eq. 9 on the scoring grid: the anchor cloud moved onto the query, projected; its cells
   that agree in depth within `coarse_depth_tol_m` with the observed masked pixels over the
   union of its cells and the mask's. The reference whose best candidate scores highest is
   the anchor (its view is the one most like the query's: §3.2's nearest viewpoint); the
   `hypotheses` best candidates, at least `nms_deg` apart in absolute rotation, go on,
   each turned into an absolute pose by eq. 12/17: cam_T_obj = (camQ_T_camj) camj_T_obj
   (`_hypotheses`, `_initial_poses`).
4. Fine alignment (eq. 10): the CAD estimators' robust point-to-plane Gauss-Newton
   (`refine_point_to_plane`), against a voxel field of the fused model's nearest points
   and normals (`PointIndex`).
5. Hypothesis selection (eq. 13-14): render and compare with the CAD estimators' score
   (`score_rendered`); the model is point-splatted into the scoring grid (z-buffer of the
   points facing the camera) instead of ray-cast (`_score`). The paper's self-attention
   scorer needs training data and a GPU: this geometric score stands in for it. The
   winner is polished with `polish_points` points, and resolved among the card's
   symmetries by eq. 7 of paper 000 when the card has them (`_symmetries`).
   Support prior (an addition to paper 003, the counterpart of the fuzzy CAD estimator's
   use of the layer plane): when the caller passes the plane the object rests on and the
   model has a support normal, hypotheses tilted more than `max_tilt_deg` off the plane
   lose to all others (`_rank`), and a winner within `align_max_deg` has its support
   normal turned onto the plane normal before a polish of the turn about it and the
   translation only (`_polish`).
   Without it, partial views admit near-ties: a square pyramid's nearly equilateral faces
   fit the observed pair of faces in a second pose that tips the apex 20 deg off the board
   (ADD-S ~8 mm), which the visible surface alone cannot rule out.

Bad input (an empty mask, mismatched shapes, a non-rigid pose in the card, a plane that is
not a unit normal) raises `PoseInputError` or `ReferenceInputError`, naming the input.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from perception.planes import Plane
from perception.pose.core import (
    F64,
    Mat4,
    Observation,
    PoseConfig,
    ReferenceInputError,
    even_subset,
    ray_frame,
    refine_point_to_plane,
    score_rendered,
)
from perception.pose.estimator import PoseEstimator
from perception.pose.reference_model import PointIndex, ReferenceModel
from rebar_common.se3 import check_pose, rodrigues_batch, rot_z_batch


@dataclass(frozen=True)
class ReferenceConfig:
    """Parameters of the reference-model estimator; `pose` holds the refiner and scorer
    parameters it shares with the CAD estimators (same defaults)."""

    pose: PoseConfig = field(default_factory=PoseConfig)
    coarse_points: int = 160
    anchor_points: int = 160
    coarse_angles: int = 12
    coarse_scales: tuple[float, ...] = (0.9, 1.0, 1.1)
    coarse_depth_tol_m: float = 0.008
    hypotheses: int = 10
    nms_deg: float = 20.0
    grazing_cos: float = 0.1
    max_tilt_deg: float = 10.0
    align_max_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.hypotheses < 1 or self.coarse_angles < 1 or not self.coarse_scales:
            raise ReferenceInputError("hypotheses, coarse_angles >= 1 and a scale are required")
        if min(self.coarse_scales) <= 0.0:
            raise ReferenceInputError(f"coarse_scales={self.coarse_scales}: must be positive")
        if self.coarse_points < 10 or self.anchor_points < 10:
            raise ReferenceInputError("coarse_points and anchor_points >= 10 required")


def _pca_frame(points: F64) -> tuple[F64, F64]:
    """Centroid (eq. 7) and principal axes [v1 v2 v3] (eq. 8), largest variance first, a
    right-handed frame with v3 toward the camera at the origin."""
    c = points.mean(axis=0)
    d = points - c
    _, vecs = np.linalg.eigh(d.T @ d / len(points))
    v1, v3 = vecs[:, 2], vecs[:, 0]
    if float(v3 @ c) > 0.0:
        v3 = -v3
    if v1[0] < 0.0:  # a fixed sign; the angle grid about v3 covers the other one
        v1 = -v1
    v2 = np.cross(v3, v1)
    return c, np.stack([v1, v2, v3], axis=1)


@dataclass(frozen=True)
class _Anchor:
    cam_T_obj: Mat4
    points: F64  # (m, 3) the model as this reference camera sees it, camera frame
    centroid: F64
    axes: F64  # principal axes (3, 3), columns
    ray_R: F64  # cam_R_ray of the centroid direction


def _visible_from(
    points: F64, normals: F64, cam_T_obj: Mat4, cell_rad: float, grazing_cos: float
) -> npt.NDArray[np.intp]:
    """Indices of the model points a camera at cam_T_obj sees: facing it, and within one
    cell of the front-most depth of their angular z-buffer cell."""
    R, t = cam_T_obj[:3, :3], cam_T_obj[:3, 3]
    p = points @ R.T + t
    n = normals @ R.T
    dist = np.linalg.norm(p, axis=1)
    facing = np.einsum("ij,ij->i", n, p) < grazing_cos * dist
    ok = np.flatnonzero(facing & (p[:, 2] > 0.0))
    if len(ok) == 0:
        return ok
    q = p[ok]
    u = np.floor(q[:, 0] / q[:, 2] / cell_rad).astype(np.int64)
    v = np.floor(q[:, 1] / q[:, 2] / cell_rad).astype(np.int64)
    u -= u.min()
    v -= v.min()
    key = v * (u.max() + 1) + u
    zmin = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(zmin, key, q[:, 2])
    front = q[:, 2] <= zmin[key] + 3.0 * cell_rad * q[:, 2]
    return np.asarray(ok[front], dtype=np.intp)


@dataclass(frozen=True)
class _Candidates:
    """The kept coarse candidates: cam_R_obj (h, 3, 3) and cam_t_obj (h, 3)."""

    R: F64
    t: F64

    def __len__(self) -> int:
        return len(self.R)


class ReferenceEstimator(PoseEstimator[_Candidates]):
    """Pose of an object from its `ReferenceModel` (see the module docstring), on the
    `PoseEstimator` template: coarse candidates as hypotheses, point-splatted scoring, the
    support prior in `_rank` and `_polish`, the card's symmetries (when given) at the end.
    `plane`: the plane the object rests on (n toward the camera), used by the support
    prior when the model has a support normal."""

    def __init__(self, model: ReferenceModel, config: ReferenceConfig | None = None) -> None:
        if not isinstance(model, ReferenceModel):
            raise ReferenceInputError(
                f"model: expected a ReferenceModel, got {type(model).__name__}"
            )
        self.model = model
        self.config = config if config is not None else ReferenceConfig()
        pc = self.config.pose
        self.index: PointIndex = PointIndex(model, pc.field_voxel_m, pc.field_pad_m)
        super().__init__(pc, self.index, model.diameter_m)
        found = [self._anchor(np.asarray(v["cam_T_obj"], dtype=np.float64)) for v in model.views]
        self.anchors: list[_Anchor] = [a for a in found if a is not None]
        if not self.anchors:
            raise ReferenceInputError(
                f"reference model {model.name!r}: no reference camera sees the fused points"
            )
        # The anchors' clouds, padded to one size, so the coarse search is one array op.
        m = self.config.anchor_points
        self._anchor_pts = np.stack([_resample(a.points, m) for a in self.anchors])
        angles = 2.0 * np.pi * np.arange(self.config.coarse_angles) / self.config.coarse_angles
        self._rz = rot_z_batch(angles)

    def _anchor(self, cam_T_obj: Mat4) -> _Anchor | None:
        T = check_pose(
            cam_T_obj,
            f"reference model {self.model.name!r} view pose",
            error=ReferenceInputError,
            tol=1e-4,
        )
        dist = float(np.linalg.norm(T[:3, 3]))
        cell = self.model.voxel_m / max(dist, 1e-6)
        idx = _visible_from(
            self.model.points_m, self.model.normals, T, cell, self.config.grazing_cos
        )
        if len(idx) < 10:
            return None
        p = self.model.points_m[idx] @ T[:3, :3].T + T[:3, 3]
        c, axes = _pca_frame(p)
        return _Anchor(T, p, c, axes, ray_frame(c / np.linalg.norm(c)))

    # -- coarse alignment (eq. 7-9, 11) -------------------------------------------------
    def _coarse(self, obs: Observation) -> tuple[F64, F64, F64, npt.NDArray[np.intp]]:
        """Candidate cam_R_obj (c, 3, 3), cam_t_obj (c, 3), their IoU (c,) and anchor ids."""
        cfg = self.config
        q = even_subset(obs.points, cfg.coarse_points)
        c_q, F_q = _pca_frame(q)
        R_q = ray_frame(c_q / np.linalg.norm(c_q))
        rels, anchors = [], []
        for j, a in enumerate(self.anchors):
            rels.append(F_q[None] @ self._rz @ a.axes.T[None])  # principal axes aligned
            rels.append(R_q[None] @ self._rz @ a.ray_R.T[None])  # turned about the ray
            anchors.append(np.full(2 * len(self._rz), j))
        R_rel = np.concatenate(rels)  # camQ_R_camj
        aid = np.concatenate(anchors)
        cents = np.stack([a.centroid for a in self.anchors])[aid]
        d = self._anchor_pts[aid] - cents[:, None]  # (c, m, 3) about the anchor centroid
        rot = np.einsum("cij,cmj->cmi", R_rel, d)
        ious = np.stack([self._iou(obs, c_q + s * rot) for s in cfg.coarse_scales]).max(axis=0)
        # eq. 7: centroids matched; eq. 12/17: the relative pose onto the anchor's pose.
        t_rel = c_q[None] - np.einsum("cij,cj->ci", R_rel, cents)
        A = np.stack([a.cam_T_obj for a in self.anchors])[aid]
        R = R_rel @ A[:, :3, :3]
        t = np.einsum("cij,cj->ci", R_rel, A[:, :3, 3]) + t_rel
        return R, t, ious, aid

    def _iou(self, obs: Observation, pts: F64) -> F64:
        """Eq. 9 on the scoring grid for point sets (c, m, 3) in the query camera."""
        c = pts.shape[0]
        cell, inside = _grid_cells(obs, pts)
        n_cells = obs.grid_shape[0] * obs.grid_shape[1]
        flat = (np.arange(c)[:, None] * n_cells + cell)[inside]
        covered = np.zeros(c * n_cells, dtype=bool)
        covered[flat] = True
        z_obs = obs.pix_depth[cell[inside]]
        target = obs.pix_mask & (obs.pix_depth > 0.0)
        agree = target[cell[inside]] & (
            np.abs(pts[..., 2][inside] - z_obs) < self.config.coarse_depth_tol_m
        )
        hit = np.zeros(c * n_cells, dtype=bool)
        hit[flat[agree]] = True
        covered = covered.reshape(c, n_cells)
        inter = hit.reshape(c, n_cells).sum(axis=1)
        union = (covered | target[None]).sum(axis=1)
        return np.asarray(inter / np.maximum(union, 1), dtype=np.float64)

    def _select(self, R: F64, ious: F64) -> list[int]:
        """The best candidates, at least `nms_deg` apart in rotation (greedy NMS)."""
        cos_min = np.cos(np.deg2rad(self.config.nms_deg))
        kept: list[int] = []
        for i in np.argsort(-ious, kind="stable"):
            if len(kept) >= self.config.hypotheses:
                break
            if kept:
                tr = np.einsum("kij,ij->k", R[kept], R[i])  # trace(R_k^T R_i)
                if np.any(0.5 * (tr - 1.0) > cos_min):
                    continue
            kept.append(int(i))
        return kept

    def _hypotheses(self, obs: Observation, plane: Plane | None) -> _Candidates:
        """The `hypotheses` best coarse candidates, `nms_deg` apart (steps 2-3)."""
        R_all, t_all, ious, _ = self._coarse(obs)
        keep = self._select(R_all, ious)
        return _Candidates(R_all[keep], t_all[keep])

    def _initial_poses(self, obs: Observation, hypotheses: _Candidates) -> tuple[F64, F64]:
        return hypotheses.R, hypotheses.t

    # -- render and compare (eq. 13-14, geometric) --------------------------------------
    def _render(self, obs: Observation, R: F64, t: F64) -> F64:
        """Point-splatted z-depth (h, p) of the model at the scoring grid (inf = empty)."""
        pts, nrm = self._render_points(obs)
        X = np.einsum("hij,mj->hmi", R, pts) + t[:, None]
        N = np.einsum("hij,mj->hmi", R, nrm)
        facing = np.einsum("hmi,hmi->hm", N, X) < self.config.grazing_cos * np.linalg.norm(
            X, axis=2
        )
        cell, inside = _grid_cells(obs, X)
        inside &= facing
        h = len(R)
        n_cells = obs.grid_shape[0] * obs.grid_shape[1]
        flat = (np.arange(h)[:, None] * n_cells + cell)[inside]
        z = np.full(h * n_cells, np.inf)
        np.minimum.at(z, flat, X[..., 2][inside])
        return z.reshape(h, n_cells)

    def _render_points(self, obs: Observation) -> tuple[F64, F64]:
        # Enough points for about four per grid cell, never more than the model has.
        cell_m = obs.grid_step_px * float(obs.t0[2]) / obs.fx
        n = int(len(self.model.points_m) * min(1.0, (2.0 * self.model.voxel_m / cell_m) ** 2))
        n = max(min(n, len(self.model.points_m)), min(500, len(self.model.points_m)))
        pick = np.linspace(0, len(self.model.points_m) - 1, n).astype(np.int64)
        return self.model.points_m[pick], self.model.normals[pick]

    def _score(self, obs: Observation, R: F64, t: F64) -> F64:
        pc = self.config.pose
        return score_rendered(obs, self._render(obs, R, t), pc.inlier_tol_m, pc.free_space_weight)

    def _rank(self, scores: F64, R: F64, plane: Plane | None) -> F64:
        """The support prior: a hypothesis that tips the object off the plane it rests on
        loses to every one that does not (unless none does)."""
        support = self._support(plane)
        if support is None:
            return scores
        tilt = np.arccos(np.clip(np.einsum("hij,j,i->h", R, support[0], support[1]), -1, 1))
        penalty = 10.0 * (tilt > np.deg2rad(self.config.max_tilt_deg))
        return np.asarray(scores - penalty, dtype=np.float64)

    def _support(self, plane: Plane | None) -> tuple[F64, F64] | None:
        """(support normal in the object frame, plane normal in the camera frame) when
        both the model and the caller know the plane the object rests on."""
        if plane is None or self.model.support_normal_obj is None:
            return None
        if not isinstance(plane, Plane):
            raise ReferenceInputError(f"plane: expected a Plane, got {type(plane).__name__}")
        n = np.asarray(plane.n, dtype=np.float64).reshape(-1)
        if n.shape != (3,) or not np.isfinite(n).all() or abs(np.linalg.norm(n) - 1.0) > 1e-6:
            raise ReferenceInputError(f"plane: normal {plane.n!r} is not a finite unit 3-vector")
        return self.model.support_normal_obj, n

    def _polish(self, obs: Observation, plane: Plane | None, R: F64, t: F64) -> tuple[F64, F64]:
        """Refine the winner with `polish_points` points. With a support plane and a
        winner within `align_max_deg` of it, first turn the model's support normal onto
        the plane normal and polish only the turn about it and the translation (the
        plane comes from many more points than the object offers; as the fuzzy CAD
        estimator does with the object z axis)."""
        pc = self.config.pose
        g = pc.polish_gate_m
        pts = even_subset(obs.points, pc.polish_points)
        support = self._support(plane)
        if support is not None:
            n_obj, n_cam = support
            z = R[0] @ n_obj
            axis = np.cross(z, n_cam)
            s, c = float(np.linalg.norm(axis)), float(z @ n_cam)
            angle = float(np.arctan2(s, c))
            if angle <= np.deg2rad(self.config.align_max_deg):
                R2 = R[0] if s < 1e-12 else rodrigues_batch((axis / s * angle)[None])[0] @ R[0]
                # Refine in a frame o' whose z is the support normal: p' = o'_R_obj p.
                Rz = ray_frame(n_obj).T  # takes n_obj onto (0, 0, 1)
                lookup = self.index.lookup

                def lookup_z(q: F64) -> tuple[F64, F64]:
                    cp, nr = lookup(q @ Rz)
                    return cp @ Rz.T, nr @ Rz.T

                Rp, tp = refine_point_to_plane(
                    lookup_z, (R2 @ Rz.T)[None], t, pts, pc.polish_iterations, g, g, tilt=False
                )
                return Rp @ Rz, tp
        return super()._polish(obs, plane, R, t)

    def _symmetries(self) -> F64 | None:
        return self.model.symmetries


def _resample(points: F64, m: int) -> F64:
    """Exactly `m` points spread evenly over `points` (repeats when there are fewer)."""
    return points[np.linspace(0, len(points) - 1, m).round().astype(np.int64)]


def _grid_cells(obs: Observation, pts: F64) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Scoring-grid cell (row-major) of camera-frame points (..., 3) and whether the point
    projects inside the grid (in front of the camera)."""
    z = pts[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = pts[..., 0] / z * obs.fx + obs.cx
        v = pts[..., 1] / z * obs.fy + obs.cy
    s = float(obs.grid_step_px)
    j = np.floor((u - obs.grid_x0_px) / s + 0.5)
    i = np.floor((v - obs.grid_y0_px) / s + 0.5)
    rows, cols = obs.grid_shape
    inside = (z > 0.0) & (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    cell = np.where(inside, i * cols + j, 0).astype(np.int64)
    return cell, inside
