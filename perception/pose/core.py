"""The numeric core every pose estimator shares (see the package docstring for the method).

- `observe`: the masked observation (step 1 and the scoring grid of step 4), an
  `Observation`, or `ObservationError` when the mask holds too few usable depth points;
- `ModelIndex`: what is precomputed once per CAD mesh (voxel field of closest points and
  normals, surface samples, ray-casting scene); `SurfaceIndex` is its contract, which the
  reference model's `PointIndex` also meets;
- `ray_frame`, `visible_centroid_translation`: placing a hypothesis on the viewing ray;
- `refine_point_to_plane`: step 3, against any closest-point lookup;
- `raycast_depth` + `score_rendered`: step 4, the renderer and the comparison apart;
- `PoseConfig`, `PoseEstimate` and the errors.

Bad input (empty mask, wrong shapes, a plane facing away from the camera, a model without
symmetries) raises `PoseInputError`; a valid input that cannot give a pose returns an
estimate with `ok=False` and a reason (`ObservationError` is caught by the estimators).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy import ndimage

from perception.frames import RGBDFrame
from perception.models import ObjectModel
from perception.planes import Plane
from rebar_common.errors import DatasetError, InputError, PerceptionError
from rebar_common.se3 import rodrigues_batch

Mat4 = npt.NDArray[np.float64]
F64 = npt.NDArray[np.float64]


class PoseInputError(InputError):
    """A pose-estimation input is unusable: which input, and what is wrong with it."""

    code = "bad_pose_input"


class PoseError(PerceptionError):
    """Pose estimation failed for a valid input (`PoseEstimate.require`, `observe`)."""

    code = "pose_failed"


class ObservationError(PoseError):
    """A valid mask and frame hold too few usable depth points to estimate a pose from
    (depth dropouts, a mask off the object). The estimators turn it into `ok=False`."""

    code = "pose_unobservable"


class ReferenceInputError(InputError):
    """A reference view or estimation input is unusable: which one, and what is wrong."""

    code = "bad_reference_input"


class ReferenceModelError(DatasetError):
    """A reference model on disk (PLY or card) is missing, corrupt or inconsistent."""

    code = "bad_reference_model"


@dataclass(frozen=True)
class PoseConfig:
    """Parameters of the estimators (paper 000 §4.1.3 values where the paper gives them)."""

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
    """One pose estimate.

    `cam_T_obj` (4x4, metres): the winner, also when `ok` is False because its render-
    and-compare `score` (about 1 for a perfect fit) is below `PoseConfig.min_score`; None
    when there is no pose at all (too few depth points, no hypothesis, a refinement that
    diverged). `n_hypotheses`: how many hypotheses were refined; `iterations`: Gauss-Newton
    steps per hypothesis; `ms`: wall time; `ok`/`reason`: whether to use it, and why not.
    """

    cam_T_obj: Mat4 | None
    score: float
    n_hypotheses: int
    iterations: int
    ms: float
    ok: bool = True
    reason: str | None = None

    def __post_init__(self) -> None:
        if self.ok and self.cam_T_obj is None:
            raise PoseInputError("cam_T_obj: an estimate with ok=True needs a pose")

    def require(self) -> PoseEstimate:
        """This estimate, or `PoseError` with its reason when it failed."""
        if not self.ok:
            raise PoseError(self.reason or "pose estimation failed")
        return self


def o3d_tensor(a: npt.NDArray[np.generic]) -> Any:
    """An Open3D tensor sharing `a` (made contiguous)."""
    # Open3D's stubs reject numpy arrays, which it accepts (and shares) at run time.
    return o3d.core.Tensor(np.ascontiguousarray(a))  # type: ignore[call-overload]


class SurfaceIndex(Protocol):
    """What the refinement and the initial translation need of a model: closest surface
    points and outward normals for object-frame points, and surface samples with normals."""

    samples: F64
    sample_normals: F64

    def lookup(self, q: F64) -> tuple[F64, F64]: ...


class ModelIndex:
    """What the CAD estimators precompute once per model: a voxel field of closest surface
    points and outward face normals, surface samples with normals, and a ray-casting
    scene of the mesh. Share one between estimators of the same model."""

    def __init__(self, model: ObjectModel, voxel_m: float = 0.0015, pad_m: float = 0.015) -> None:
        self.model = model
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d_tensor(model.vertices.astype(np.float32)),
            o3d_tensor(model.triangles.astype(np.uint32)),
        )
        lo = model.vertices.min(axis=0) - pad_m
        hi = model.vertices.max(axis=0) + pad_m
        dims = np.maximum(np.ceil((hi - lo) / voxel_m).astype(np.int64), 2)
        axes = [lo[i] + voxel_m * (np.arange(dims[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        c32 = o3d_tensor(centres.astype(np.float32))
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
        self.samples: F64 = cp[shell]
        self.sample_normals: F64 = nrm[shell]

    def lookup(self, q: F64) -> tuple[F64, F64]:
        """Closest surface points and outward normals for object-frame points (..., 3);
        points outside the field get those of the nearest boundary voxel."""
        return voxel_lookup(self.table, self.origin, self.voxel_m, self.dims, q)


def voxel_lookup(
    table: F64, origin: F64, voxel_m: float, dims: npt.NDArray[np.int64], q: F64
) -> tuple[F64, F64]:
    """The (points, normals) rows of a voxel `table` (row-major `dims` voxels of `voxel_m`
    from `origin`) for points (..., 3); points outside get the nearest boundary voxel's."""
    idx = ((q - origin) * (1.0 / voxel_m)).astype(np.int64)
    np.clip(idx, 0, dims - 1, out=idx)
    flat = idx @ np.array([dims[1] * dims[2], dims[2], 1], dtype=np.int64)
    row = table[flat]
    return row[..., :3], row[..., 3:]


def ray_frame(a: F64) -> F64:
    """cam_R_ray: the smallest rotation taking the optical axis (0, 0, 1) onto unit `a`."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, a)
    s, c = float(np.linalg.norm(v)), float(z @ a)
    if s < 1e-12:
        return np.eye(3)
    return np.asarray(rodrigues_batch((v / s * np.arctan2(s, c))[None])[0], dtype=np.float64)


@dataclass(frozen=True)
class Observation:
    """The masked view every estimator starts from (`observe`)."""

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
) -> Observation:
    """The masked observation every estimator starts from (package docstring, step 1 and
    the scoring grid of step 4).

    `diameter_m`: the object's size, to drop flying pixels and background that leak into
    the mask (farther than one diameter from the median masked depth). Raises
    `PoseInputError` for a malformed input and `ObservationError` (with the reason) when a
    valid one holds too few usable depth points.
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
        raise ObservationError(
            f"only {len(vv)} valid depth points in the mask (need {cfg.min_points}): "
            "depth dropouts or a mask off the object"
        )
    z = depth[vv, uu].astype(np.float64)
    z_med = float(np.median(z))
    # Flying pixels and background leaking into the mask lie far off the object.
    keep = np.abs(z - z_med) <= diameter_m
    if keep.sum() < cfg.min_points:
        raise ObservationError(
            f"only {int(keep.sum())} masked points near the median depth {z_med:.3f} m"
        )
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
    return Observation(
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
    outward normals (`SurfaceIndex.lookup`); R (h, 3, 3) and t (h, 3) are cam_R_obj and
    cam_t_obj; `pts` (n, 3) the observed camera-frame points. Tukey weights with a
    correspondence gate shrinking geometrically from `g0` to `g1` metres over `iterations`
    steps. `tilt=False` keeps the object z axis: only the turn about it and the
    translation move (4 degrees of freedom).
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
        dR = rodrigues_batch(x[:, :3])
        Ro = dR @ Ro
        to = np.einsum("hij,hj->hi", dR, to) + x[:, 3:]
    R_out = Ro.transpose(0, 2, 1)
    return R_out, -np.einsum("hij,hj->hi", R_out, to)


def raycast_depth(scene: Any, obs: Observation, R: F64, t: F64, threads: int = 1) -> F64:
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
    hits = scene.cast_rays(o3d_tensor(rays.reshape(-1, 6)), nthreads=threads)
    z_ren = hits["t_hit"].numpy()
    return np.asarray(z_ren.reshape(h, p).astype(np.float64), dtype=np.float64)


def score_rendered(
    obs: Observation, z_ren: F64, inlier_tol_m: float, free_space_weight: float
) -> F64:
    """Render-and-compare score of every hypothesis from its rendered depth (h, p) at the
    scoring grid (inf where nothing is rendered); see the package docstring, step 4."""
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


def score_gate(obs: Observation, z_ren: F64, inlier_tol_m: float, free_space_weight: float) -> F64:
    """The score an estimate is accepted by (`PoseConfig.min_score`), for hypotheses with
    rendered depth (h, p) at the scoring grid: like `score_rendered`, but

    - normalised by what the hypothesis can explain: the smaller of the valid masked
      pixels and the valid pixels it renders, so a mask larger than the model (a front-end
      mask that follows the bars past the model's cropped arms) does not lower it;
    - counting free-space violations only where the render is not on its silhouette (a
      rendered grid cell whose four grid neighbours are rendered too): on bars a grid cell
      or two wide, a silhouette cell that misses the observed bar by a fraction of a pixel
      sees the background behind it, which is the pixel grid, not a misfit; and, where
      the grid's cells are pixels, not beside a pixel where the observation meets the
      render (a thin bar's edge pixels, mixed or flying on a ToF).

    The ranking of hypotheses keeps `score_rendered` (one denominator for all of them)."""
    z_obs = obs.pix_depth[None]
    valid = z_obs > 0.0
    hit = np.isfinite(z_ren)
    tol = inlier_tol_m
    with np.errstate(invalid="ignore"):
        met = valid & hit & (np.abs(z_obs - z_ren) < tol)
        violation = valid & hit & (z_obs > z_ren + tol)
    inlier = obs.pix_mask[None] & met
    rows, cols = obs.grid_shape
    if rows * cols == hit.shape[1]:
        grid = (len(hit), rows, cols)
        # Per hypothesis (no structure across the first axis): the render's core, cells
        # whose four grid neighbours are rendered too (cells off the grid are not).
        cross = np.zeros((3, 3, 3), dtype=bool)
        cross[1, 1, :] = cross[1, :, 1] = True
        core = ndimage.binary_erosion(hit.reshape(grid), structure=cross, border_value=0)
        violation &= core.reshape(hit.shape)
        if obs.grid_step_px == 1:
            # Where the cells are pixels, a rendered pixel beside one where the observation
            # meets the render is the bar's edge: a ToF's mixed and flying pixels lie there
            # (an observed 6 mm bar two pixels wide of the three or four rendered), and a
            # pose a pixel off puts the render's edge there. On bars three or four pixels
            # wide the core rule leaves one such column in, and right poses scored -0.3 to
            # 0.3 (6 mm bars through a 512 x 424 ToF: ADD-S 99.6 %, a quarter gated out).
            box = np.zeros((3, 3, 3), dtype=bool)
            box[1] = True
            beside = ndimage.binary_dilation(met.reshape(grid), structure=box)
            violation &= ~beside.reshape(hit.shape)
    n_mask = int((obs.pix_mask & (obs.pix_depth > 0.0)).sum())
    n_ren = (hit & valid).sum(axis=1)
    denom = np.maximum(np.minimum(n_mask, n_ren), 1)
    score = inlier.sum(axis=1) - free_space_weight * violation.sum(axis=1)
    return np.asarray(score / denom, dtype=np.float64)


def visible_centroid_translation(
    samples: F64, sample_normals: F64, obs: Observation, R: F64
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


def even_subset(points: F64, n: int) -> F64:
    """At most `n` points spread evenly over the (image-ordered) array: deterministic."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def check_plane(plane: Plane | None) -> Plane:
    """`plane` when it is a finite plane with a unit normal toward the camera (DESIGN §3),
    else `PoseInputError` (the fuzzy estimator needs it)."""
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
