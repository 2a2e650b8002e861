"""6-DoF object pose from one masked RGB-D view: the fuzzy-oriented estimator of paper 000
§3.3 and the FoundationPose-style full search it is compared with.

Both estimators share one pipeline and differ only in their hypotheses and in the final
symmetry resolution:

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
   180 deg in every octant, so the fuzzy in-plane angle is 180 deg). With β = 30 deg that open interval holds
   exactly one grid angle, so the fuzzy set has one hypothesis per kept viewpoint: 12 to 16
   for the 45-60 deg camera elevations of paper 000's turntable (16 at 45 deg, 12 at
   52.5 deg, 13 at 60 deg), up to 24 for a camera at 30 deg elevation; the paper reports
   16. Every hypothesis is placed in a frame whose z axis is the viewing ray to the object,
   so off-centre objects are seen from the same angle as the virtual camera saw them.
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

The steps are also module functions, reused by the model-free reference-model estimator
(`perception.reference`): `observe` (step 1 and the scoring grid), `refine_point_to_plane`
(step 3, against any closest-point lookup), `raycast_depth` + `score_rendered` (step 4,
the renderer and the comparison apart) and `visible_centroid_translation`.

Bad input (empty mask, wrong shapes, a plane facing away from the camera, a model without
symmetries) raises `PoseInputError`; a valid input that cannot give a pose (too few valid
depth points, no hypothesis that explains the data) returns `ok=False` with a reason.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d

from perception.frames import RGBDFrame
from perception.icosphere import (
    icosphere_vertices,
    inplane_rotation,
    look_at_rotations,
    upright_inplane_rad,
)
from perception.models import ObjectModel
from perception.planes import Plane
from perception.symmetry import canonical_pose
from rebar_common.errors import InputError, PerceptionError

Mat4 = npt.NDArray[np.float64]
F64 = npt.NDArray[np.float64]


class PoseInputError(InputError):
    """A pose-estimation input is unusable: which input, and what is wrong with it."""

    code = "bad_pose_input"


class PoseError(PerceptionError):
    """Pose estimation failed for a valid input (raised only by `PoseEstimate.require`)."""

    code = "pose_failed"


@dataclass(frozen=True)
class PoseConfig:
    """Parameters of both estimators (paper 000 §4.1.3 values where the paper gives them)."""

    icosphere_subdivisions: int = 1
    inplane_step_deg: float = 60.0
    angle_tolerance_deg: float = 30.0
    beta_deg: float = 30.0
    n_points: int = 300
    iterations: int = 8
    gate_start_m: float = 0.02
    gate_end_m: float = 0.004
    polish_points: int = 3000
    polish_iterations: int = 2
    polish_gate_m: float = 0.004
    score_pixels: int = 600
    inlier_tol_m: float = 0.005
    free_space_weight: float = 1.0
    min_points: int = 30
    min_score: float = 0.3
    field_voxel_m: float = 0.0015
    field_pad_m: float = 0.015
    raycast_threads: int = 1
    align_z_max_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.iterations < 3:
            raise PoseInputError(f"iterations={self.iterations}: at least 3 are required")
        if not 0.0 < self.beta_deg <= 180.0 or self.inplane_step_deg <= 0.0:
            raise PoseInputError(
                f"beta_deg={self.beta_deg}, inplane_step_deg={self.inplane_step_deg}: "
                "expected 0 < beta <= 180 and a positive step"
            )
        if self.n_points < 10 or self.polish_points < 10 or self.score_pixels < 16:
            raise PoseInputError("n_points, polish_points >= 10 and score_pixels >= 16 required")


@dataclass(frozen=True)
class PoseEstimate:
    """One pose: `cam_T_obj` (4x4, metres), the render-and-compare `score` of the winner
    (about 1 for a perfect fit), how many hypotheses were refined, Gauss-Newton
    `iterations` per hypothesis, wall time in `ms`, and `ok`/`reason` for a failure."""

    cam_T_obj: Mat4
    score: float
    n_hypotheses: int
    iterations: int
    ms: float
    ok: bool = True
    reason: str | None = None

    def require(self) -> PoseEstimate:
        """This estimate, or `PoseError` with its reason when it failed."""
        if not self.ok:
            raise PoseError(self.reason or "pose estimation failed")
        return self


def _o3d(a: npt.NDArray[np.generic]) -> Any:
    # Open3D's stubs reject numpy arrays, which it accepts (and shares) at run time.
    return o3d.core.Tensor(np.ascontiguousarray(a))  # type: ignore[call-overload]


class ModelIndex:
    """What the estimators precompute once per model: a voxel field of closest surface
    points and outward face normals, surface samples with normals, and a ray-casting
    scene of the mesh. Share one between estimators of the same model."""

    def __init__(self, model: ObjectModel, voxel_m: float = 0.0015, pad_m: float = 0.015) -> None:
        self.model = model
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            _o3d(model.vertices.astype(np.float32)), _o3d(model.triangles.astype(np.uint32))
        )
        lo = model.vertices.min(axis=0) - pad_m
        hi = model.vertices.max(axis=0) + pad_m
        dims = np.maximum(np.ceil((hi - lo) / voxel_m).astype(np.int64), 2)
        axes = [lo[i] + voxel_m * (np.arange(dims[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        c32 = _o3d(centres.astype(np.float32))
        closest = self.scene.compute_closest_points(c32)
        cp = closest["points"].numpy().astype(np.float64)
        nrm = closest["primitive_normals"].numpy().astype(np.float64)
        sd = self.scene.compute_signed_distance(c32).numpy().astype(np.float64)
        # Mesh winding is not guaranteed outward: orient each face normal by which side of
        # the surface its voxel centre lies on.
        side = np.einsum("ij,ij->i", centres - cp, nrm) * np.sign(sd)
        nrm[side < 0] *= -1.0
        self.origin = lo
        self.voxel_m = float(voxel_m)
        self.dims = dims
        # One (points, normals) row per voxel, so a correspondence is a single gather.
        self.table = np.ascontiguousarray(np.concatenate([cp, nrm], axis=1))
        # The shell of voxels just outside the surface gives near-uniform surface samples.
        shell = np.flatnonzero((sd > 0) & (sd <= voxel_m))
        # A couple of thousand samples pin a visible-surface centroid to well under 1 mm.
        if len(shell) > 2000:
            shell = shell[np.linspace(0, len(shell) - 1, 2000).astype(np.int64)]
        self.samples = cp[shell]
        self.sample_normals = nrm[shell]

    def lookup(self, q: F64) -> tuple[F64, F64]:
        """Closest surface points and outward normals for object-frame points (..., 3);
        points outside the field get those of the nearest boundary voxel."""
        idx = ((q - self.origin) * (1.0 / self.voxel_m)).astype(np.int64)
        np.clip(idx, 0, self.dims - 1, out=idx)
        flat = idx @ np.array([self.dims[1] * self.dims[2], self.dims[2], 1], dtype=np.int64)
        row = self.table[flat]
        return row[..., :3], row[..., 3:]


def _rodrigues(w: F64) -> F64:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3)."""
    theta = np.linalg.norm(w, axis=1)
    k = w / np.maximum(theta, 1e-12)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.asarray(np.eye(3)[None] + s * K + (1.0 - c) * (K @ K), dtype=np.float64)


def _ray_frame(a: F64) -> F64:
    """cam_R_ray: the smallest rotation taking the optical axis (0, 0, 1) onto unit `a`."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, a)
    s, c = float(np.linalg.norm(v)), float(z @ a)
    if s < 1e-12:
        return np.eye(3)
    return np.asarray(_rodrigues((v / s * np.arctan2(s, c))[None])[0], dtype=np.float64)


@dataclass(frozen=True)
class _Observation:
    points: F64  # (n, 3) camera-frame masked points, outliers in depth removed
    t0: F64  # bbox centre at the median masked depth
    ray: F64  # unit viewing ray through t0
    pix_rays: npt.NDArray[np.float32]  # (p, 3) camera rays (z = 1) of the scoring grid
    pix_depth: F64  # (p,) observed depth, 0 = invalid
    pix_mask: npt.NDArray[np.bool_]  # (p,) inside the mask
    # The scoring grid, for renderers that splat points instead of casting rays: pixel
    # (x0 + step * j, y0 + step * i) is grid cell (i, j) of a (rows, cols) grid, row-major.
    grid_x0_px: int = 0
    grid_y0_px: int = 0
    grid_step_px: int = 1
    grid_shape: tuple[int, int] = (0, 0)
    fx: float = 1.0
    fy: float = 1.0
    cx: float = 0.0
    cy: float = 0.0


def observe(
    frame: RGBDFrame, mask: npt.NDArray[np.bool_], config: PoseConfig, diameter_m: float
) -> _Observation | str:
    """The masked observation every estimator starts from (module docstring, step 1 and
    the scoring grid of step 4), or the reason a valid input cannot give a pose.

    `diameter_m`: the object's size, to drop flying pixels and background that leak into
    the mask (farther than one diameter from the median masked depth).
    """
    if not isinstance(frame, RGBDFrame):
        raise PoseInputError(f"frame: expected an RGBDFrame, got {type(frame).__name__}")
    m = np.asarray(mask)
    if m.shape != frame.shape:
        raise PoseInputError(f"mask has shape {m.shape}: expected {tuple(frame.shape)}")
    if m.dtype != np.bool_:
        raise PoseInputError(f"mask has dtype {m.dtype}: expected bool")
    rows = np.flatnonzero(m.any(axis=1))
    if len(rows) == 0:
        raise PoseInputError("mask is empty: no pixel selects the object")
    cols = np.flatnonzero(m.any(axis=0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    intr = frame.intrinsics
    depth = frame.depth_m[y0:y1, x0:x1]
    mcrop = m[y0:y1, x0:x1]
    good = mcrop & frame.valid[y0:y1, x0:x1]
    vv, uu = np.nonzero(good)
    cfg = config
    if len(vv) < cfg.min_points:
        return (
            f"only {len(vv)} valid depth points in the mask (need {cfg.min_points}): "
            "depth dropouts or a mask off the object"
        )
    z = depth[vv, uu].astype(np.float64)
    z_med = float(np.median(z))
    # Flying pixels and background leaking into the mask lie far off the object.
    keep = np.abs(z - z_med) <= diameter_m
    if keep.sum() < cfg.min_points:
        return f"only {int(keep.sum())} masked points near the median depth {z_med:.3f} m"
    # Nothing downstream uses more than the polish set: back-project only that many.
    sel = np.flatnonzero(keep)
    n_max = max(cfg.polish_points, cfg.n_points)
    if len(sel) > n_max:
        sel = sel[np.linspace(0, len(sel) - 1, n_max).astype(np.int64)]
    u = uu[sel] + x0
    v = vv[sel] + y0
    z = z[sel]
    pts = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], axis=1)
    uc, vc = 0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1)
    t0 = np.array([(uc - intr.cx) / intr.fx * z_med, (vc - intr.cy) / intr.fy * z_med, z_med])
    # Scoring grid over the box grown by a quarter of its size, so a hypothesis that
    # sticks out of the mask is seen sticking out.
    gy, gx = max(2, (y1 - y0) // 4), max(2, (x1 - x0) // 4)
    by0, by1 = max(0, y0 - gy), min(frame.shape.height, y1 + gy)
    bx0, bx1 = max(0, x0 - gx), min(frame.shape.width, x1 + gx)
    step = max(1, round(np.sqrt((by1 - by0) * (bx1 - bx0) / cfg.score_pixels)))
    ys = np.arange(by0 + step // 2, by1, step)
    xs = np.arange(bx0 + step // 2, bx1, step)
    grid_y, grid_x = np.meshgrid(ys, xs, indexing="ij")
    gyy, gxx = grid_y.ravel(), grid_x.ravel()
    pix_rays = np.stack(
        [(gxx - intr.cx) / intr.fx, (gyy - intr.cy) / intr.fy, np.ones(len(gxx))], axis=1
    ).astype(np.float32)
    pix_depth = frame.depth_m[gyy, gxx].astype(np.float64)
    pix_depth[~np.isfinite(pix_depth)] = 0.0
    return _Observation(
        points=pts,
        t0=t0,
        ray=t0 / np.linalg.norm(t0),
        pix_rays=pix_rays,
        pix_depth=pix_depth,
        pix_mask=m[gyy, gxx],
        grid_x0_px=int(xs[0]),
        grid_y0_px=int(ys[0]),
        grid_step_px=int(step),
        grid_shape=(len(ys), len(xs)),
        fx=float(intr.fx),
        fy=float(intr.fy),
        cx=float(intr.cx),
        cy=float(intr.cy),
    )


def refine_point_to_plane(
    lookup: Callable[[F64], tuple[F64, F64]],
    R: F64,
    t: F64,
    pts: F64,
    iterations: int,
    g0: float,
    g1: float,
    tilt: bool = True,
) -> tuple[F64, F64]:
    """Robust point-to-plane Gauss-Newton on all hypotheses at once (object frame).

    `lookup` maps object-frame points (h, n, 3) to their closest model points and
    outward normals (`ModelIndex.lookup` or any model with the same contract); R (h, 3, 3)
    and t (h, 3) are cam_R_obj and cam_t_obj; `pts` (n, 3) the observed camera-frame
    points. Tukey weights with a correspondence gate shrinking geometrically from `g0` to
    `g1` metres over `iterations` steps. `tilt=False` keeps the object z axis: only the
    turn about it and the translation move (4 degrees of freedom).
    """
    Ro = R.transpose(0, 2, 1)  # obj_R_cam
    to = -np.einsum("hij,hj->hi", Ro, t)
    gates = np.geomspace(g0, g1, iterations)
    eye6 = np.eye(6)[None]
    for c in gates:
        q = pts[None] @ Ro.transpose(0, 2, 1) + to[:, None]
        cp, nrm = lookup(q)
        diff = q - cp
        r = np.einsum("hnk,hnk->hn", diff, nrm)
        dist2 = np.einsum("hnk,hnk->hn", diff, diff)
        u = 1.0 - (r / c) ** 2
        w = np.where((dist2 < c * c) & (u > 0.0), u * u, 0.0)
        J = np.empty((*q.shape[:2], 6))
        J[..., 0] = q[..., 1] * nrm[..., 2] - q[..., 2] * nrm[..., 1]
        J[..., 1] = q[..., 2] * nrm[..., 0] - q[..., 0] * nrm[..., 2]
        J[..., 2] = q[..., 0] * nrm[..., 1] - q[..., 1] * nrm[..., 0]
        J[..., 3:] = nrm
        if not tilt:
            J[..., :2] = 0.0  # no rotation about the object x and y axes
        Jw = J * w[..., None]
        A = Jw.transpose(0, 2, 1) @ J
        b = np.einsum("hnk,hn->hk", Jw, r)
        # Levenberg damping keeps unobservable directions (the axis of a solid of
        # revolution, a hypothesis with no correspondences) still.
        diag = np.einsum("hii->hi", A)
        A = A + eye6 * (1e-3 * diag[:, :, None] + 1e-9)
        x = np.linalg.solve(A, -b[..., None])[..., 0]
        dR = _rodrigues(x[:, :3])
        Ro = dR @ Ro
        to = np.einsum("hij,hj->hi", dR, to) + x[:, 3:]
    R_out = Ro.transpose(0, 2, 1)
    return R_out, -np.einsum("hij,hj->hi", R_out, to)


def raycast_depth(scene: Any, obs: _Observation, R: F64, t: F64, threads: int = 1) -> F64:
    """Rendered z-depth (h, p) of a mesh ray-casting scene at the scoring grid, inf where
    a ray misses, for hypotheses cam_R_obj (h, 3, 3), cam_t_obj (h, 3)."""
    h, p = len(R), len(obs.pix_rays)
    Ro = R.transpose(0, 2, 1)
    origin = -np.einsum("hij,hj->hi", Ro, t)
    dirs = np.einsum("hij,pj->hpi", Ro, obs.pix_rays.astype(np.float64))
    rays = np.empty((h, p, 6), dtype=np.float32)
    rays[..., :3] = origin[:, None]
    rays[..., 3:] = dirs
    # Ray directions keep z = 1 in the camera frame, so t_hit is the rendered z-depth.
    hits = scene.cast_rays(_o3d(rays.reshape(-1, 6)), nthreads=threads)
    z_ren = hits["t_hit"].numpy()
    return np.asarray(z_ren.reshape(h, p).astype(np.float64), dtype=np.float64)


def score_rendered(
    obs: _Observation, z_ren: F64, inlier_tol_m: float, free_space_weight: float
) -> F64:
    """Render-and-compare score of every hypothesis from its rendered depth (h, p) at the
    scoring grid (inf where nothing is rendered); see the module docstring, step 4."""
    z_obs = obs.pix_depth[None]
    valid = z_obs > 0.0
    hit = np.isfinite(z_ren)
    tol = inlier_tol_m
    with np.errstate(invalid="ignore"):
        inlier = obs.pix_mask[None] & valid & hit & (np.abs(z_obs - z_ren) < tol)
        violation = valid & hit & (z_obs > z_ren + tol)
    n_mask = max(int((obs.pix_mask & (obs.pix_depth > 0.0)).sum()), 1)
    score = inlier.sum(axis=1) - free_space_weight * violation.sum(axis=1)
    return np.asarray(score / n_mask, dtype=np.float64)


def visible_centroid_translation(
    samples: F64, sample_normals: F64, obs: _Observation, R: F64
) -> F64:
    """cam_t_obj (h, 3) putting, per rotation cam_R_obj (h, 3, 3), the projected-area-
    weighted centroid of the model surface facing the camera on the centroid of the
    observed points: the observed points sample that surface, not the whole model."""
    view_obj = np.einsum("hji,j->hi", R, obs.ray)  # viewing direction in object axes
    w = np.clip(-(sample_normals @ view_obj.T), 0.0, None)  # (m, h)
    wsum = np.maximum(w.sum(axis=0), 1e-12)
    c_vis = (w.T @ samples) / wsum[:, None]
    c_obs = obs.points.mean(axis=0)
    return np.asarray(c_obs[None] - np.einsum("hij,hj->hi", R, c_vis), dtype=np.float64)


class _Estimator:
    """The shared pipeline; subclasses choose the hypotheses and the final resolution."""

    resolve_symmetry = False

    def __init__(
        self, model: ObjectModel, config: PoseConfig | None = None, index: ModelIndex | None = None
    ) -> None:
        if not isinstance(model, ObjectModel):
            raise PoseInputError(f"model: expected an ObjectModel, got {type(model).__name__}")
        self.model = model
        self.config = config if config is not None else PoseConfig()
        if index is not None and index.model is not model:
            raise PoseInputError("index: built for a different model")
        self.index = (
            index
            if index is not None
            else ModelIndex(model, self.config.field_voxel_m, self.config.field_pad_m)
        )
        cfg = self.config
        self.viewpoints = icosphere_vertices(cfg.icosphere_subdivisions)
        self.view_R = look_at_rotations(self.viewpoints)  # obj_R_vcam
        self.grid_rad = np.deg2rad(np.arange(0.0, 360.0, cfg.inplane_step_deg))

    # -- inputs -------------------------------------------------------------------------
    def _observe(self, frame: RGBDFrame, mask: npt.NDArray[np.bool_]) -> _Observation | str:
        return observe(frame, mask, self.config, self.model.diameter_m)

    # -- hypotheses ---------------------------------------------------------------------
    def _hypotheses(self, obs: _Observation, plane: Plane | None) -> F64:
        """obj_R_vcam (h, 3, 3) of the views to try."""
        raise NotImplementedError

    def _initial_poses(self, obs: _Observation, obj_R_vcam: F64) -> tuple[F64, F64]:
        """cam_R_obj (h, 3, 3) and cam_t_obj (h, 3) of the hypotheses."""
        cam_R_ray = _ray_frame(obs.ray)
        R = cam_R_ray[None] @ obj_R_vcam.transpose(0, 2, 1)
        t = visible_centroid_translation(self.index.samples, self.index.sample_normals, obs, R)
        return R, t

    # -- refinement ---------------------------------------------------------------------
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

    # -- scoring ------------------------------------------------------------------------
    def _score(self, obs: _Observation, R: F64, t: F64) -> F64:
        """Render-and-compare score of every hypothesis (see the module docstring)."""
        z_ren = raycast_depth(self.index.scene, obs, R, t, self.config.raycast_threads)
        cfg = self.config
        return score_rendered(obs, z_ren, cfg.inlier_tol_m, cfg.free_space_weight)

    # -- the pipeline -------------------------------------------------------------------
    def estimate(
        self, frame: RGBDFrame, mask: npt.NDArray[np.bool_], plane: Plane | None = None
    ) -> PoseEstimate:
        """The pose of the model in `frame` where `mask` (H, W bool) selects it; `plane`
        is the layer plane (n toward the camera) the object lies on."""
        start = time.perf_counter()
        cfg = self.config
        obs = self._observe(frame, mask)
        if isinstance(obs, str):
            return self._fail(obs, start, 0)
        views = self._hypotheses(obs, plane)
        if len(views) == 0:
            return self._fail("no icosphere viewpoint matches the observation angle", start, 0)
        R, t = self._initial_poses(obs, views)
        pts = even_subset(obs.points, cfg.n_points)
        R, t = self._refine(R, t, pts, cfg.iterations, cfg.gate_start_m, cfg.gate_end_m)
        scores = self._score(obs, R, t)
        best = int(np.argmax(scores))
        Rb, tb = self._polish(obs, plane, R[best : best + 1], t[best : best + 1])
        score = float(self._score(obs, Rb, tb)[0])
        cam_T_obj = np.eye(4)
        cam_T_obj[:3, :3] = Rb[0]
        cam_T_obj[:3, 3] = tb[0]
        if self.resolve_symmetry:
            cam_T_obj, _ = canonical_pose(cam_T_obj, self.model.symmetries)
        ms = (time.perf_counter() - start) * 1e3
        if not np.isfinite(cam_T_obj).all():
            return self._fail("refinement diverged (non-finite pose)", start, len(views))
        if score < cfg.min_score:
            return PoseEstimate(
                cam_T_obj,
                score,
                len(views),
                cfg.iterations,
                ms,
                ok=False,
                reason=f"best render-and-compare score {score:.2f} < {cfg.min_score}",
            )
        return PoseEstimate(cam_T_obj, score, len(views), cfg.iterations, ms)

    def _polish(self, obs: _Observation, plane: Plane | None, R: F64, t: F64) -> tuple[F64, F64]:
        """Refine the winner (1 hypothesis) against `polish_points` points."""
        g = self.config.polish_gate_m
        pts = even_subset(obs.points, self.config.polish_points)
        return self._refine(R, t, pts, self.config.polish_iterations, g, g)

    def _fail(self, reason: str, start: float, n_hyp: int) -> PoseEstimate:
        ms = (time.perf_counter() - start) * 1e3
        return PoseEstimate(np.eye(4), 0.0, n_hyp, 0, ms, ok=False, reason=reason)


def even_subset(points: F64, n: int) -> F64:
    """At most `n` points spread evenly over the (image-ordered) array: deterministic."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def _check_plane(plane: Plane | None) -> Plane:
    if plane is None:
        raise PoseInputError("plane: the fuzzy-oriented estimator needs the layer plane")
    if not isinstance(plane, Plane):
        raise PoseInputError(f"plane: expected a Plane, got {type(plane).__name__}")
    n = np.asarray(plane.n, dtype=np.float64).reshape(-1)
    if n.shape != (3,) or not np.isfinite(n).all() or not np.isfinite(plane.d):
        raise PoseInputError(f"plane: normal {plane.n!r}, d {plane.d!r} are not finite 3-vectors")
    norm = float(np.linalg.norm(n))
    if abs(norm - 1.0) > 1e-6:
        raise PoseInputError(f"plane: normal has length {norm:.6f}, expected a unit vector")
    if plane.d <= 0.0:
        raise PoseInputError(
            f"plane: normal {np.round(n, 4).tolist()} faces away from the camera (d = "
            f"{plane.d:.4f} <= 0); DESIGN §3 wants n toward the camera (use Plane.make)"
        )
    return plane


class FullSearchEstimator(_Estimator):
    """The FoundationPose-style baseline: all 42 x 6 = 252 icosphere hypotheses, no
    observation-angle restriction, no symmetry resolution. `plane` is ignored."""

    def _hypotheses(self, obs: _Observation, plane: Plane | None) -> F64:
        inplane = inplane_rotation(self.grid_rad)
        return (self.view_R[:, None] @ inplane[None]).reshape(-1, 3, 3)


class FuzzyOrientedEstimator(_Estimator):
    """Paper 000's fuzzy-oriented estimator: observation-angle-guided viewpoints, upright
    in-plane range, then eq. 7 symmetry resolution (needs the model's symmetries)."""

    resolve_symmetry = True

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
                f"model {getattr(model, 'name', '?')!r}: the symmetry list must start with the identity"
            )
        super().__init__(model, config, index)
        cfg = self.config
        self.theta_prime = np.arccos(np.clip(-self.viewpoints[:, 2], -1.0, 1.0))  # eq. 4
        self.upright = upright_inplane_rad(self.view_R)
        beta = np.deg2rad(cfg.beta_deg)
        # The in-plane angles of the full grid inside (-β, β) around each view's upright turn.
        off = np.angle(np.exp(1j * (self.grid_rad[None] - self.upright[:, None])))
        self.inplane_ok = np.abs(off) < beta - 1e-9  # (views, grid)

    def _polish(self, obs: _Observation, plane: Plane | None, R: F64, t: F64) -> tuple[F64, F64]:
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
        R2 = R if s < 1e-12 else (_rodrigues((axis / s * angle)[None])[0] @ R[0])[None]
        g = self.config.polish_gate_m
        pts = even_subset(obs.points, self.config.polish_points)
        return self._refine(R2, t, pts, self.config.polish_iterations, g, g, tilt=False)

    def observation_angle(self, frame_ray: F64, plane: Plane) -> float:
        """θ of eq. 2-3 in radians: the angle between the viewing ray and the plane normal."""
        return float(np.arccos(np.clip(float(plane.n @ frame_ray), -1.0, 1.0)))

    def _hypotheses(self, obs: _Observation, plane: Plane | None) -> F64:
        pl = _check_plane(plane)
        theta = self.observation_angle(obs.ray, pl)
        tol = np.deg2rad(self.config.angle_tolerance_deg)
        keep_view = np.abs(self.theta_prime - theta) <= tol  # eq. 5 within the tolerance
        out = []
        for i in np.flatnonzero(keep_view):
            for a in self.grid_rad[self.inplane_ok[i]]:
                out.append(self.view_R[i] @ inplane_rotation(a)[0])
        return np.asarray(out, dtype=np.float64).reshape(-1, 3, 3)

    def estimate(
        self, frame: RGBDFrame, mask: npt.NDArray[np.bool_], plane: Plane | None = None
    ) -> PoseEstimate:
        _check_plane(plane)  # bad planes are input errors even when the mask is also bad
        return super().estimate(frame, mask, plane)
