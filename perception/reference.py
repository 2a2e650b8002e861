"""Model-free 6-DoF pose from a few posed RGB-D reference views: the geometric skeleton of
paper 003 (SFRF6D) §3.2-3.3, without its attention networks.

A new kind of object (a ribbed bar crossing, unequal diameters, tie wire already on, a
coupler) is taught from K views with known `cam_T_obj` (a calibration board, or confident
estimates of the CAD-based estimator) instead of a CAD model.

**Reference model** (`ReferenceModel.from_views`, §3.2 eq. 5-6). Per view the masked depth
pixels (mask eroded by `erode_px`, so the sensor's mixed and multipath edge pixels stay
out; depth within one mask-box size of the median) are smoothed by a robust local plane
fit in the depth image (a window of `smooth_m`: the sensor's axial noise, ~1.3 mm on steel
at 0.45 m, is as large as the voxel and runs along the pixel rays), back-projected (eq. 5)
with the fitted plane's normal toward that camera, and carried into the object frame with
obj_T_cam = cam_T_obj^-1 (eq. 6). The fused cloud is cleaned by free-space carving (a
point that another reference camera sees through, i.e. whose depth there lies more than
`carve_tol_m` behind the point, is an outlier or a pose error), voxel-downsampled
(`voxel_m`, averaging points, normals and colour per voxel and normal bin, so the faces
at an edge keep their own points) and filtered by neighbour distance.
It is stored scale-normalised as the paper does (O_N in [-1, 1]: centre of the
axis-aligned box and half its largest side), with centre and scale in the card to undo
it. On disk: a binary PLY (x, y, z normalised, normals, colour) and a JSON card beside it
(views used with their poses, point counts and planes, extent, diameter, normalisation,
support normal, symmetries when given at teach time). When views come with the plane the
object rests on (a board, the tying layer), the mean of their normals in the object frame
is the model's `support_normal_obj` (not in paper 003, see step 5 below).

**Estimation** (`ReferenceEstimator.estimate`, the same `PoseEstimate` as the CAD
estimators):

1. Observation: the CAD pipeline's (`perception.pose.observe`).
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
   each turned into an absolute pose by eq. 12/17: cam_T_obj = (camQ_T_camj) camj_T_obj.
4. Fine alignment (eq. 10): the CAD estimators' robust point-to-plane Gauss-Newton
   (`refine_point_to_plane`), against a voxel field of the fused model's nearest points
   and normals (`PointIndex`).
5. Hypothesis selection (eq. 13-14): render and compare with the CAD estimators' score
   (`score_rendered`); the model is point-splatted into the scoring grid (z-buffer of the
   points facing the camera) instead of ray-cast. The paper's self-attention scorer needs
   training data and a GPU: this geometric score stands in for it. The winner is polished
   with `polish_points` points, and resolved among the card's symmetries by eq. 7 of paper
   000 when the card has them.
   Support prior (an addition to paper 003, the counterpart of the fuzzy CAD estimator's
   use of the layer plane): when the caller passes the plane the object rests on and the
   model has a support normal, hypotheses tilted more than `max_tilt_deg` off the plane
   lose to all others, and a winner within `align_max_deg` has its support normal turned
   onto the plane normal before a polish of the turn about it and the translation only.
   Without it, partial views admit near-ties: a square pyramid's nearly equilateral faces
   fit the observed pair of faces in a second pose that tips the apex 20 deg off the board
   (ADD-S ~8 mm), which the visible surface alone cannot rule out.

Bad input (no views, an empty mask, mismatched shapes, a non-rigid pose, a corrupt PLY or
card) raises `ReferenceInputError` or `ReferenceModelError`, naming the input.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from perception.frames import RGBDFrame
from perception.planes import Plane
from perception.pose import (
    PoseConfig,
    PoseEstimate,
    PoseInputError,
    _Observation,
    _ray_frame,
    _rodrigues,
    even_subset,
    observe,
    refine_point_to_plane,
    score_rendered,
)
from perception.symmetry import canonical_pose
from rebar_common.errors import DatasetError, InputError

Mat4 = npt.NDArray[np.float64]
F64 = npt.NDArray[np.float64]

CARD_FORMAT = "rebar-cell reference model"
CARD_VERSION = 1


class ReferenceInputError(InputError):
    """A reference view or estimation input is unusable: which one, and what is wrong."""

    code = "bad_reference_input"


class ReferenceModelError(DatasetError):
    """A reference model on disk (PLY or card) is missing, corrupt or inconsistent."""

    code = "bad_reference_model"


@dataclass(frozen=True)
class ReferenceView:
    """One posed reference view: an RGB-D frame (or crop), the object's mask in it and the
    object's pose `cam_T_obj` in that camera; `source` names it in the card. `plane`,
    optional: the plane the object rests on in this camera (a board, the tying layer),
    n toward the camera; the views' planes give the model's support normal."""

    frame: RGBDFrame
    mask: npt.NDArray[np.bool_]
    cam_T_obj: Mat4
    source: str = ""
    plane: Plane | None = None


@dataclass(frozen=True)
class FusionConfig:
    """How reference views are fused (see the module docstring)."""

    voxel_m: float = 0.0015
    erode_px: int = 2
    smooth_m: float = 0.003
    normal_bins: bool = True
    outlier_neighbours: int = 12
    outlier_std_ratio: float = 2.5
    carve_tol_m: float = 0.006
    min_view_points: int = 30

    def __post_init__(self) -> None:
        if not 0.0002 <= self.voxel_m <= 0.05:
            raise ReferenceInputError(f"voxel_m={self.voxel_m}: expected 0.0002 .. 0.05 m")
        if self.erode_px < 0 or self.smooth_m < 0.0 or self.outlier_neighbours < 2:
            raise ReferenceInputError(
                "erode_px >= 0, smooth_m >= 0, outlier_neighbours >= 2 required"
            )


def _check_pose(T: Any, what: str) -> Mat4:
    A = np.asarray(T, dtype=np.float64)
    if A.shape != (4, 4) or not np.isfinite(A).all():
        raise ReferenceInputError(f"{what}: expected a finite 4x4 pose, got shape {A.shape}")
    R = A[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0.0:
        raise ReferenceInputError(f"{what}: the rotation part is not a proper rotation")
    if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0]):
        raise ReferenceInputError(f"{what}: the last row is {A[3].tolist()}, not [0, 0, 0, 1]")
    return A


def _erode(mask: npt.NDArray[np.bool_], px: int) -> npt.NDArray[np.bool_]:
    if px <= 0:
        return mask
    import cv2

    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return np.asarray(cv2.erode(mask.astype(np.uint8), k).astype(bool))


def _local_plane_depth(
    depth: F64, sel: npt.NDArray[np.bool_], window_px: int
) -> tuple[F64, F64, F64, npt.NDArray[np.bool_]]:
    """Per selected pixel, the plane z = a + b du + c dv fitted to the selected depths in
    its window (a 2-D Savitzky-Golay filter of order 1, one robust refit): smoothed depth
    a, slopes b, c (m per pixel) and whether the fit was determined.

    Why: the sensor's axial noise on steel (about 1.3 mm at 0.45 m in the simulator) is
    as large as the model's voxel, so fusing raw pixels leaves a shell as thick as the
    noise. Noise runs along the pixel's ray, so it is removed best in the depth image,
    where a window of ~3 mm averages 50 pixels; the plane keeps the slope of the surface
    (a mean would not) and biases a curved surface by only w^2 / 24R (0.03 mm for 3 mm
    on a 12 mm bar)."""
    import cv2

    h, w = depth.shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    m = sel.astype(np.float64)
    z = np.where(sel, depth, 0.0)
    k = (window_px, window_px)

    def box(a: F64) -> F64:
        return np.asarray(
            cv2.boxFilter(a, cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        )

    ok = sel.copy()
    out: tuple[F64, F64, F64] = (z, np.zeros_like(z), np.zeros_like(z))
    for _ in range(2):
        m = ok.astype(np.float64)
        zm = z * m
        S = [
            box(x)
            for x in (
                m,
                m * uu,
                m * vv,
                m * uu * uu,
                m * uu * vv,
                m * vv * vv,
                zm,
                zm * uu,
                zm * vv,
            )
        ]
        Sm, Su, Sv, Suu, Suv, Svv, Sz, Suz, Svz = (x[sel] for x in S)
        u, v = uu[sel], vv[sel]
        # Moments about the centre pixel, from the absolute ones.
        Sx, Sy = Su - u * Sm, Sv - v * Sm
        Sxx = Suu - 2 * u * Su + u * u * Sm
        Sxy = Suv - u * Sv - v * Su + u * v * Sm
        Syy = Svv - 2 * v * Sv + v * v * Sm
        Sxz, Syz = Suz - u * Sz, Svz - v * Sz
        M = np.stack(
            [
                np.stack([Sm, Sx, Sy], -1),
                np.stack([Sx, Sxx, Sxy], -1),
                np.stack([Sy, Sxy, Syy], -1),
            ],
            -2,
        )
        det = np.linalg.det(M)
        good = (Sm >= 6) & (np.abs(det) > 1e-9)
        M[~good] = np.eye(3)
        abc = np.linalg.solve(M, np.stack([Sz, Sxz, Syz], -1)[..., None])[..., 0]
        a_full = np.zeros_like(z)
        a_full[sel] = abc[:, 0]
        res = np.abs(depth[sel] - abc[:, 0])
        res_good = res[good]
        mad = float(np.median(res_good)) * 1.4826 if len(res_good) else 0.0
        # Flying pixels and multipath pull the fit: drop them and fit again.
        ok_sel = good & (res <= max(3.0 * mad, 1e-4))
        ok = np.zeros_like(sel)
        ok[sel] = ok_sel
        b_full = np.zeros_like(z)
        c_full = np.zeros_like(z)
        b_full[sel], c_full[sel] = abc[:, 1], abc[:, 2]
        out = (a_full, b_full, c_full)
    return out[0], out[1], out[2], ok


@dataclass
class _ViewCloud:
    obj_points: F64
    obj_normals: F64
    colors: npt.NDArray[np.uint8]


def _view_cloud(view: ReferenceView, i: int, cfg: FusionConfig) -> _ViewCloud:
    what = f"views[{i}]" + (f" ({view.source})" if view.source else "")
    if not isinstance(view, ReferenceView):
        raise ReferenceInputError(f"{what}: expected a ReferenceView, got {type(view).__name__}")
    if not isinstance(view.frame, RGBDFrame):
        raise ReferenceInputError(
            f"{what}.frame: expected an RGBDFrame, got {type(view.frame).__name__}"
        )
    m = np.asarray(view.mask)
    if m.shape != view.frame.shape:
        raise ReferenceInputError(
            f"{what}.mask has shape {m.shape}: expected {tuple(view.frame.shape)}"
        )
    if m.dtype != np.bool_:
        raise ReferenceInputError(f"{what}.mask has dtype {m.dtype}: expected bool")
    if not m.any():
        raise ReferenceInputError(f"{what}.mask is empty: no pixel selects the object")
    cam_T_obj = _check_pose(view.cam_T_obj, f"{what}.cam_T_obj")
    frame = view.frame
    intr = frame.intrinsics
    sel = _erode(m, cfg.erode_px) & frame.valid
    if sel.sum() < cfg.min_view_points:
        sel = m & frame.valid  # a thin mask: keep its edge rather than lose the view
    vv, uu = np.nonzero(sel)
    if len(vv) < cfg.min_view_points:
        raise ReferenceInputError(
            f"{what}: only {len(vv)} valid depth pixels in the mask (need {cfg.min_view_points})"
        )
    z = frame.depth_m[vv, uu].astype(np.float64)
    z_med = float(np.median(z))
    # The object's size from the mask box at its median depth: background and flying
    # pixels that leak into the mask lie farther off than that.
    ys, xs = np.nonzero(m)
    size_m = z_med * max((np.ptp(ys) + 1) / intr.fy, (np.ptp(xs) + 1) / intr.fx)
    keep = np.abs(z - z_med) <= size_m
    vv, uu = vv[keep], uu[keep]
    if len(vv) < cfg.min_view_points:
        raise ReferenceInputError(f"{what}: only {len(vv)} masked points near the median depth")
    # Smooth in the crop around the mask (a window of `smooth_m` at the median depth).
    pad = 8
    y0, y1 = max(0, int(vv.min()) - pad), int(vv.max()) + pad + 1
    x0, x1 = max(0, int(uu.min()) - pad), int(uu.max()) + pad + 1
    sel = np.zeros((min(y1, frame.shape.height) - y0, min(x1, frame.shape.width) - x0), bool)
    sel[vv - y0, uu - x0] = True
    crop = frame.depth_m[y0 : y0 + sel.shape[0], x0 : x0 + sel.shape[1]].astype(np.float64)
    win = 2 * int(round(0.5 * cfg.smooth_m * intr.fx / z_med)) + 1
    if win >= 3:
        a, b, c, ok = _local_plane_depth(crop, sel, win)
    else:
        a, b, c, ok = crop, np.zeros_like(crop), np.zeros_like(crop), sel
    ok &= sel
    ly, lx = np.nonzero(ok)
    z = a[ly, lx]
    u = (lx + x0).astype(np.float64)
    v = (ly + y0).astype(np.float64)
    if len(z) < cfg.min_view_points:
        raise ReferenceInputError(f"{what}: only {len(z)} masked depth pixels fit a surface")
    ray = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=1)
    cam_pts = ray * z[:, None]
    # Tangents of P(u, v) = z(u, v) ray(u, v) from the fitted slopes; normal toward the camera.
    du = ray * b[ly, lx][:, None] + z[:, None] * np.array([1.0 / intr.fx, 0.0, 0.0])
    dv = ray * c[ly, lx][:, None] + z[:, None] * np.array([0.0, 1.0 / intr.fy, 0.0])
    nrm = np.cross(du, dv)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    nrm[np.einsum("ij,ij->i", nrm, cam_pts) > 0.0] *= -1.0
    obj_T_cam = np.linalg.inv(cam_T_obj)
    R, t = obj_T_cam[:3, :3], obj_T_cam[:3, 3]
    return _ViewCloud(
        obj_points=cam_pts @ R.T + t,  # eq. 6
        obj_normals=nrm @ R.T,
        colors=np.asarray(frame.color[v.astype(np.int64), u.astype(np.int64)], dtype=np.uint8),
    )


def _carve(
    obj_points: F64, owner: npt.NDArray[np.intp], views: Sequence[ReferenceView], tol_m: float
) -> npt.NDArray[np.bool_]:
    """Keep-mask of the fused points that no other reference camera sees through."""
    keep = np.ones(len(obj_points), dtype=bool)
    for j, view in enumerate(views):
        T = np.asarray(view.cam_T_obj, dtype=np.float64)
        p = obj_points @ T[:3, :3].T + T[:3, 3]
        intr = view.frame.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(p[:, 0] / p[:, 2] * intr.fx + intr.cx)
            v = np.round(p[:, 1] / p[:, 2] * intr.fy + intr.cy)
        h, w = view.frame.shape
        inside = (owner != j) & (p[:, 2] > 0.0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ii = np.flatnonzero(inside)
        z_obs = view.frame.depth_m[v[ii].astype(np.int64), u[ii].astype(np.int64)]
        z_obs = z_obs.astype(np.float64)
        seen_through = np.isfinite(z_obs) & (z_obs > 0.0) & (z_obs > p[ii, 2] + tol_m)
        keep[ii[seen_through]] = False
    return keep


def _voxel_average(
    points: F64,
    normals: F64,
    colors: npt.NDArray[np.uint8],
    voxel_m: float,
    normal_bins: bool = True,
) -> tuple[F64, F64, npt.NDArray[np.uint8]]:
    """Mean point, normal and colour per voxel and normal bin (the nearest of the six
    axis directions): at an edge or a corner the faces keep their own points, where one
    average would cut the edge off and mix the faces' normals."""
    axis = np.argmax(np.abs(normals), axis=1)
    side = normals[np.arange(len(normals)), axis] > 0.0
    bins = (2 * axis + side) if normal_bins else np.zeros(len(normals), dtype=np.int64)
    keys = np.concatenate([np.floor(points / voxel_m).astype(np.int64), bins[:, None]], axis=1)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    n = len(counts)

    def mean(a: F64) -> F64:
        out = np.zeros((n, a.shape[1]))
        np.add.at(out, inv, a)
        return out / counts[:, None]

    p = mean(points)
    nr = mean(normals)
    nr /= np.maximum(np.linalg.norm(nr, axis=1, keepdims=True), 1e-12)
    c = np.clip(np.round(mean(colors.astype(np.float64))), 0, 255).astype(np.uint8)
    # Deterministic order independent of the views' order: sort by voxel key.
    order = np.lexsort(np.floor(p / voxel_m).astype(np.int64).T[::-1])
    return p[order], nr[order], c[order]


def _diameter(p: F64) -> float:
    pts = p if len(p) <= 2000 else p[np.linspace(0, len(p) - 1, 2000).astype(np.int64)]
    best = 0.0
    for s in range(0, len(pts), 512):
        d = np.linalg.norm(pts[s : s + 512, None, :] - pts[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best


def _symmetries(syms: Any, what: str) -> F64 | None:
    if syms is None:
        return None
    s = np.asarray(syms, dtype=np.float64)
    if s.size == 0:
        return None
    if s.ndim != 3 or s.shape[1:] != (4, 4) or not np.isfinite(s).all():
        raise ReferenceInputError(f"{what}: expected (k, 4, 4) finite transforms")
    if not np.allclose(s[0], np.eye(4)):
        raise ReferenceInputError(f"{what}: the symmetry list must start with the identity")
    return s


@dataclass
class ReferenceModel:
    """A model-free object model fused from posed reference views (object frame, metres).

    points_m, normals (n, 3) float64, colors (n, 3) uint8; views: per reference view its
    `source`, `cam_T_obj` and how many points it gave; symmetries (k, 4, 4) object-frame
    transforms with the identity first, or None when not given at teach time.
    """

    name: str
    points_m: F64
    normals: F64
    colors: npt.NDArray[np.uint8]
    views: list[dict[str, Any]]
    voxel_m: float
    symmetries: F64 | None = None
    symmetries_continuous: tuple[dict[str, list[float]], ...] = ()
    support_normal_obj: F64 | None = None
    diameter_m: float = field(init=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.points_m, dtype=np.float64)
        n = np.asarray(self.normals, dtype=np.float64)
        c = np.asarray(self.colors)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 10 or not np.isfinite(p).all():
            raise ReferenceInputError(
                f"reference model {self.name!r}: points have shape {p.shape}, expected "
                "(n >= 10, 3) finite"
            )
        if n.shape != p.shape or c.shape != p.shape:
            raise ReferenceInputError(
                f"reference model {self.name!r}: normals {n.shape} and colours {c.shape} "
                f"must match the points {p.shape}"
            )
        self.points_m, self.normals = p, n
        self.colors = c.astype(np.uint8)
        self.symmetries = _symmetries(self.symmetries, f"reference model {self.name!r} symmetries")
        if self.support_normal_obj is not None:
            sn = np.asarray(self.support_normal_obj, dtype=np.float64).reshape(-1)
            if sn.shape != (3,) or not np.isfinite(sn).all() or np.linalg.norm(sn) < 1e-9:
                raise ReferenceInputError(
                    f"reference model {self.name!r}: support normal {sn.tolist()} is not a "
                    "finite non-zero 3-vector"
                )
            self.support_normal_obj = sn / np.linalg.norm(sn)
        self.diameter_m = _diameter(p)

    # -- building ------------------------------------------------------------------------
    @classmethod
    def from_views(
        cls,
        views: Sequence[ReferenceView],
        config: FusionConfig | None = None,
        name: str = "object",
        symmetries: Any = None,
        symmetries_continuous: Sequence[dict[str, list[float]]] = (),
    ) -> ReferenceModel:
        """Fuse posed views into the object frame (eq. 5-6), carve, filter, downsample."""
        cfg = config if config is not None else FusionConfig()
        if isinstance(views, ReferenceView) or not isinstance(views, Sequence):
            raise ReferenceInputError("views: expected a sequence of ReferenceView")
        if len(views) == 0:
            raise ReferenceInputError("views: no reference views given (need at least 1)")
        clouds = [_view_cloud(v, i, cfg) for i, v in enumerate(views)]
        pts = np.concatenate([c.obj_points for c in clouds])
        nrm = np.concatenate([c.obj_normals for c in clouds])
        col = np.concatenate([c.colors for c in clouds])
        owner = np.concatenate([np.full(len(c.obj_points), i) for i, c in enumerate(clouds)])
        keep = _carve(pts, owner, views, cfg.carve_tol_m) if len(views) > 1 else None
        if keep is not None:
            pts, nrm, col, owner = pts[keep], nrm[keep], col[keep], owner[keep]
        # Voxel first (cheap neighbour search afterwards), then drop isolated voxels.
        p, n, c = _voxel_average(pts, nrm, col, cfg.voxel_m, cfg.normal_bins)
        if len(p) > cfg.outlier_neighbours + 1:
            d, _ = cKDTree(p).query(p, k=cfg.outlier_neighbours + 1)
            mean_d = d[:, 1:].mean(axis=1)
            ok = mean_d <= mean_d.mean() + cfg.outlier_std_ratio * mean_d.std()
            p, n, c = p[ok], n[ok], c[ok]
        if len(p) < 10:
            raise ReferenceInputError(
                f"views: only {len(p)} points survive fusion; are the poses consistent?"
            )
        records: list[dict[str, Any]] = []
        support: list[F64] = []
        for i, (v, cl) in enumerate(zip(views, clouds, strict=True)):
            rec: dict[str, Any] = {
                "source": v.source or f"view {i}",
                "cam_T_obj": np.asarray(v.cam_T_obj, dtype=np.float64).tolist(),
                "n_points": int(len(cl.obj_points)),
                "n_kept": int((owner == i).sum()),
            }
            if v.plane is not None:
                if not isinstance(v.plane, Plane):
                    raise ReferenceInputError(
                        f"views[{i}].plane: expected a Plane, got {type(v.plane).__name__}"
                    )
                # The plane normal in the object frame: obj_R_cam n.
                n_obj = np.asarray(v.cam_T_obj)[:3, :3].T @ np.asarray(v.plane.n, dtype=float)
                support.append(n_obj)
                rec["plane"] = {"n": [float(x) for x in v.plane.n], "d": float(v.plane.d)}
            records.append(rec)
        support_n = None
        if support:
            mean_n = np.mean(support, axis=0)
            support_n = mean_n / max(float(np.linalg.norm(mean_n)), 1e-12)
        return cls(
            name=name,
            points_m=p,
            normals=n,
            colors=c,
            views=records,
            voxel_m=cfg.voxel_m,
            symmetries=symmetries,
            symmetries_continuous=tuple(dict(s) for s in symmetries_continuous),
            support_normal_obj=support_n,
        )

    # -- scale normalisation (paper 003 §3.2: O_N in [-1, 1]) ---------------------------
    @property
    def center_m(self) -> F64:
        """Centre of the axis-aligned box of the points (object frame, metres)."""
        return np.asarray(0.5 * (self.points_m.min(axis=0) + self.points_m.max(axis=0)))

    @property
    def scale_m(self) -> float:
        """Half the largest side of the box: points_m = center_m + scale_m * normalised."""
        return float(max(0.5 * self.extent_m.max(), 1e-9))

    @property
    def extent_m(self) -> F64:
        return np.asarray(self.points_m.max(axis=0) - self.points_m.min(axis=0))

    def normalise(self, points_m: npt.ArrayLike) -> F64:
        """Object-frame metres -> the normalised frame of O_N."""
        return (np.asarray(points_m, dtype=np.float64) - self.center_m) / self.scale_m

    def denormalise(self, points_n: npt.ArrayLike) -> F64:
        """The normalised frame of O_N -> object-frame metres."""
        return np.asarray(points_n, dtype=np.float64) * self.scale_m + self.center_m

    # -- files ---------------------------------------------------------------------------
    def card(self, ply_name: str = "model.ply") -> dict[str, Any]:
        c = self.center_m
        return {
            "format": CARD_FORMAT,
            "version": CARD_VERSION,
            "name": self.name,
            "ply": ply_name,
            "n_points": int(len(self.points_m)),
            "voxel_m": self.voxel_m,
            "normalisation": {
                "center_m": [float(x) for x in c],
                "scale_m": self.scale_m,
                "note": "PLY x, y, z are normalised: metres = center_m + scale_m * xyz",
            },
            "extent_m": [float(x) for x in self.extent_m],
            "diameter_m": self.diameter_m,
            "views": self.views,
            "symmetries": None if self.symmetries is None else self.symmetries.tolist(),
            "symmetries_continuous": [dict(s) for s in self.symmetries_continuous],
            "support_normal_obj": None
            if self.support_normal_obj is None
            else [float(x) for x in self.support_normal_obj],
        }

    def save(self, ply_path: str | Path) -> tuple[Path, Path]:
        """Write the PLY (normalised points, normals, colour) and its JSON card beside it
        (same name, `.json`); returns both paths."""
        ply = Path(ply_path)
        if ply.suffix.lower() != ".ply":
            raise ReferenceInputError(f"out {str(ply)!r}: expected a .ply path")
        ply.parent.mkdir(parents=True, exist_ok=True)
        rec = np.empty(len(self.points_m), dtype=_PLY_DTYPE)
        xyz = self.normalise(self.points_m).astype(np.float32)
        for i, k in enumerate("xyz"):
            rec[k] = xyz[:, i]
            rec["n" + k] = self.normals[:, i].astype(np.float32)
        for i, k in enumerate(("red", "green", "blue")):
            rec[k] = self.colors[:, i]
        header = "\n".join(
            [
                "ply",
                "format binary_little_endian 1.0",
                f"comment {CARD_FORMAT} {self.name}; normalised, see the JSON card",
                f"element vertex {len(rec)}",
                *[f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz")],
                *[f"property uchar {k}" for k in ("red", "green", "blue")],
                "end_header",
            ]
        )
        ply.write_bytes(header.encode("ascii") + b"\n" + rec.tobytes())
        card_path = ply.with_suffix(".json")
        card_path.write_text(json.dumps(self.card(ply.name), indent=1) + "\n", encoding="utf-8")
        return ply, card_path

    @classmethod
    def load(cls, ply_path: str | Path) -> ReferenceModel:
        """Read a model written by `save` (the PLY and the card beside it)."""
        ply = Path(ply_path)
        card_path = ply.with_suffix(".json")
        for p in (ply, card_path):
            if not p.is_file():
                raise ReferenceModelError(f"missing reference model file {str(p)!r}")
        try:
            card = json.loads(card_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ReferenceModelError(f"card {str(card_path)!r} is not valid JSON: {err}") from None
        if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
            raise ReferenceModelError(f"card {str(card_path)!r} is not a {CARD_FORMAT!r} card")
        try:
            norm = card["normalisation"]
            center = np.asarray(norm["center_m"], dtype=np.float64).reshape(3)
            scale = float(norm["scale_m"])
            n_points = int(card["n_points"])
            voxel = float(card["voxel_m"])
            views = list(card["views"])
            for i, v in enumerate(views):
                _check_pose(v["cam_T_obj"], f"views[{i}].cam_T_obj")
            name = str(card.get("name", ply.stem))
        except (KeyError, TypeError, ValueError) as err:
            raise ReferenceModelError(
                f"card {str(card_path)!r} is malformed ({type(err).__name__}: {err})"
            ) from None
        if not (np.isfinite(center).all() and np.isfinite(scale) and scale > 0.0):
            raise ReferenceModelError(f"card {str(card_path)!r}: bad normalisation {norm!r}")
        rec = _read_ply(ply)
        if len(rec) != n_points:
            raise ReferenceModelError(
                f"PLY {str(ply)!r} holds {len(rec)} points, its card says {n_points}"
            )
        xyz = np.stack([rec[k] for k in "xyz"], axis=1).astype(np.float64)
        nrm = np.stack([rec["n" + k] for k in "xyz"], axis=1).astype(np.float64)
        col = np.stack([rec[k] for k in ("red", "green", "blue")], axis=1).astype(np.uint8)
        if not (np.isfinite(xyz).all() and np.isfinite(nrm).all()):
            raise ReferenceModelError(f"PLY {str(ply)!r} holds non-finite values")
        try:
            return cls(
                name=name,
                points_m=xyz * scale + center,
                normals=nrm,
                colors=col,
                views=views,
                voxel_m=voxel,
                symmetries=card.get("symmetries"),
                symmetries_continuous=tuple(card.get("symmetries_continuous") or ()),
                support_normal_obj=card.get("support_normal_obj"),
            )
        except (ReferenceInputError, ValueError) as err:
            raise ReferenceModelError(f"reference model {str(ply)!r}: {err}") from None


_PLY_DTYPE = np.dtype(
    [(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")]
    + [(k, "u1") for k in ("red", "green", "blue")]
)


def _read_ply(path: Path) -> npt.NDArray[Any]:
    """The vertex records of a PLY in exactly the layout `ReferenceModel.save` writes."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ReferenceModelError(f"PLY {str(path)!r}: no PLY header")
    lines = [ln.strip() for ln in data[:end].decode("ascii", "replace").splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("comment")]
    if "format binary_little_endian 1.0" not in lines:
        raise ReferenceModelError(f"PLY {str(path)!r}: expected binary_little_endian 1.0")
    try:
        n = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
    except (StopIteration, ValueError, IndexError):
        raise ReferenceModelError(f"PLY {str(path)!r}: no vertex count in the header") from None
    props = [tuple(ln.split()[1:3]) for ln in lines if ln.startswith("property")]
    expected = [("float", k) for k in ("x", "y", "z", "nx", "ny", "nz")] + [
        ("uchar", k) for k in ("red", "green", "blue")
    ]
    if props != expected:
        raise ReferenceModelError(f"PLY {str(path)!r}: vertex properties {props} are not ours")
    body = data[end + len(b"end_header\n") :]
    if len(body) != n * _PLY_DTYPE.itemsize:
        raise ReferenceModelError(
            f"PLY {str(path)!r}: {len(body)} data bytes for {n} vertices "
            f"(expected {n * _PLY_DTYPE.itemsize}): truncated or corrupt"
        )
    return np.frombuffer(body, dtype=_PLY_DTYPE)


# ---------------------------------------------------------------------------------------
# Estimation
# ---------------------------------------------------------------------------------------


class PointIndex:
    """The `ModelIndex` contract for a point model: a voxel field of each voxel centre's
    nearest model point and its normal (one gather per correspondence), and surface
    samples with normals. The voxel grows for large objects so the field stays under
    `max_voxels` cells (64 MB of table at the default)."""

    def __init__(
        self,
        model: ReferenceModel,
        voxel_m: float = 0.0015,
        pad_m: float = 0.015,
        max_voxels: int = 1_500_000,
    ) -> None:
        self.model = model
        lo = model.points_m.min(axis=0) - pad_m
        hi = model.points_m.max(axis=0) + pad_m
        voxel_m = max(voxel_m, float(np.cbrt(np.prod(hi - lo) / max_voxels)))
        dims = np.maximum(np.ceil((hi - lo) / voxel_m).astype(np.int64), 2)
        axes = [lo[i] + voxel_m * (np.arange(dims[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        _, nearest = cKDTree(model.points_m).query(centres, k=1)
        self.origin = lo
        self.voxel_m = float(voxel_m)
        self.dims = dims
        self.table = np.ascontiguousarray(
            np.concatenate([model.points_m[nearest], model.normals[nearest]], axis=1)
        )
        pick = even_subset(np.arange(len(model.points_m), dtype=np.float64), 2000).astype(int)
        self.samples = model.points_m[pick]
        self.sample_normals = model.normals[pick]

    def lookup(self, q: F64) -> tuple[F64, F64]:
        """Nearest model points and their normals for object-frame points (..., 3)."""
        idx = ((q - self.origin) * (1.0 / self.voxel_m)).astype(np.int64)
        np.clip(idx, 0, self.dims - 1, out=idx)
        flat = idx @ np.array([self.dims[1] * self.dims[2], self.dims[2], 1], dtype=np.int64)
        row = self.table[flat]
        return row[..., :3], row[..., 3:]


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


def _rz(phi: F64) -> F64:
    c, s = np.cos(phi), np.sin(phi)
    R = np.zeros((len(phi), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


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


class ReferenceEstimator:
    """Pose of an object from its `ReferenceModel` (see the module docstring)."""

    def __init__(self, model: ReferenceModel, config: ReferenceConfig | None = None) -> None:
        if not isinstance(model, ReferenceModel):
            raise ReferenceInputError(
                f"model: expected a ReferenceModel, got {type(model).__name__}"
            )
        self.model = model
        self.config = config if config is not None else ReferenceConfig()
        pc = self.config.pose
        self.index = PointIndex(model, pc.field_voxel_m, pc.field_pad_m)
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
        self._rz = _rz(angles)
        self.last_anchor: int | None = None

    def _anchor(self, cam_T_obj: Mat4) -> _Anchor | None:
        T = _check_pose(cam_T_obj, f"reference model {self.model.name!r} view pose")
        dist = float(np.linalg.norm(T[:3, 3]))
        cell = self.model.voxel_m / max(dist, 1e-6)
        idx = _visible_from(
            self.model.points_m, self.model.normals, T, cell, self.config.grazing_cos
        )
        if len(idx) < 10:
            return None
        p = self.model.points_m[idx] @ T[:3, :3].T + T[:3, 3]
        c, axes = _pca_frame(p)
        return _Anchor(T, p, c, axes, _ray_frame(c / np.linalg.norm(c)))

    # -- coarse alignment (eq. 7-9, 11) -------------------------------------------------
    def _coarse(self, obs: _Observation) -> tuple[F64, F64, F64, npt.NDArray[np.intp]]:
        """Candidate cam_R_obj (c, 3, 3), cam_t_obj (c, 3), their IoU (c,) and anchor ids."""
        cfg = self.config
        q = even_subset(obs.points, cfg.coarse_points)
        c_q, F_q = _pca_frame(q)
        R_q = _ray_frame(c_q / np.linalg.norm(c_q))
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

    def _iou(self, obs: _Observation, pts: F64) -> F64:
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

    # -- render and compare (eq. 13-14, geometric) --------------------------------------
    def _render(self, obs: _Observation, R: F64, t: F64) -> F64:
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

    def _render_points(self, obs: _Observation) -> tuple[F64, F64]:
        # Enough points for about four per grid cell, never more than the model has.
        cell_m = obs.grid_step_px * float(obs.t0[2]) / obs.fx
        n = int(len(self.model.points_m) * min(1.0, (2.0 * self.model.voxel_m / cell_m) ** 2))
        n = max(min(n, len(self.model.points_m)), min(500, len(self.model.points_m)))
        pick = np.linspace(0, len(self.model.points_m) - 1, n).astype(np.int64)
        return self.model.points_m[pick], self.model.normals[pick]

    def _score(self, obs: _Observation, R: F64, t: F64) -> F64:
        pc = self.config.pose
        return score_rendered(obs, self._render(obs, R, t), pc.inlier_tol_m, pc.free_space_weight)

    # -- the pipeline -------------------------------------------------------------------
    def estimate(
        self, frame: RGBDFrame, mask: npt.NDArray[np.bool_], plane: Plane | None = None
    ) -> PoseEstimate:
        """The pose of the taught object in `frame` where `mask` (H, W bool) selects it.
        `plane` is accepted for the CAD estimators' signature and not used: the reference
        model carries no support-plane convention."""
        start = time.perf_counter()
        pc = self.config.pose
        obs = observe(frame, mask, pc, self.model.diameter_m)
        if isinstance(obs, str):
            return self._fail(obs, start, 0)
        R_all, t_all, ious, aid = self._coarse(obs)
        keep = self._select(R_all, ious)
        self.last_anchor = int(aid[keep[0]])
        R, t = R_all[keep], t_all[keep]
        pts = even_subset(obs.points, pc.n_points)
        R, t = refine_point_to_plane(
            self.index.lookup, R, t, pts, pc.iterations, pc.gate_start_m, pc.gate_end_m
        )
        scores = self._score(obs, R, t)
        support = self._support(plane)
        if support is not None:
            # A hypothesis that tips the object off the plane it rests on loses to every
            # one that does not (unless none does).
            tilt = np.arccos(np.clip(np.einsum("hij,j,i->h", R, support[0], support[1]), -1, 1))
            scores = scores - 10.0 * (tilt > np.deg2rad(self.config.max_tilt_deg))
        best = int(np.argmax(scores))
        Rb, tb = self._polish(obs, support, R[best : best + 1], t[best : best + 1])
        score = float(self._score(obs, Rb, tb)[0])
        cam_T_obj = np.eye(4)
        cam_T_obj[:3, :3] = Rb[0]
        cam_T_obj[:3, 3] = tb[0]
        if self.model.symmetries is not None:
            cam_T_obj, _ = canonical_pose(cam_T_obj, self.model.symmetries)
        ms = (time.perf_counter() - start) * 1e3
        if not np.isfinite(cam_T_obj).all():
            return self._fail("refinement diverged (non-finite pose)", start, len(keep))
        if score < pc.min_score:
            return PoseEstimate(
                cam_T_obj,
                score,
                len(keep),
                pc.iterations,
                ms,
                ok=False,
                reason=f"best render-and-compare score {score:.2f} < {pc.min_score}",
            )
        return PoseEstimate(cam_T_obj, score, len(keep), pc.iterations, ms)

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

    def _polish(
        self, obs: _Observation, support: tuple[F64, F64] | None, R: F64, t: F64
    ) -> tuple[F64, F64]:
        """Refine the winner with `polish_points` points. With a support plane and a
        winner within `align_max_deg` of it, first turn the model's support normal onto
        the plane normal and polish only the turn about it and the translation (the
        plane comes from many more points than the object offers; as the fuzzy CAD
        estimator does with the object z axis)."""
        pc = self.config.pose
        g = pc.polish_gate_m
        pts = even_subset(obs.points, pc.polish_points)
        if support is not None:
            n_obj, n_cam = support
            z = R[0] @ n_obj
            axis = np.cross(z, n_cam)
            s, c = float(np.linalg.norm(axis)), float(z @ n_cam)
            angle = float(np.arctan2(s, c))
            if angle <= np.deg2rad(self.config.align_max_deg):
                R2 = R[0] if s < 1e-12 else _rodrigues((axis / s * angle)[None])[0] @ R[0]
                # Refine in a frame o' whose z is the support normal: p' = o'_R_obj p.
                Rz = _ray_frame(n_obj).T  # takes n_obj onto (0, 0, 1)
                lookup = self.index.lookup

                def lookup_z(q: F64) -> tuple[F64, F64]:
                    cp, nr = lookup(q @ Rz)
                    return cp @ Rz.T, nr @ Rz.T

                Rp, tp = refine_point_to_plane(
                    lookup_z, (R2 @ Rz.T)[None], t, pts, pc.polish_iterations, g, g, tilt=False
                )
                return Rp @ Rz, tp
        return refine_point_to_plane(self.index.lookup, R, t, pts, pc.polish_iterations, g, g)

    def _fail(self, reason: str, start: float, n_hyp: int) -> PoseEstimate:
        ms = (time.perf_counter() - start) * 1e3
        return PoseEstimate(np.eye(4), 0.0, n_hyp, 0, ms, ok=False, reason=reason)


def _resample(points: F64, m: int) -> F64:
    """Exactly `m` points spread evenly over `points` (repeats when there are fewer)."""
    return points[np.linspace(0, len(points) - 1, m).round().astype(np.int64)]


def _grid_cells(obs: _Observation, pts: F64) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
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


class ReferencePoseStage:
    """Callable pose stage for `perception.pipeline.Perception(pose_stage=...)` with a
    taught reference model instead of the procedural intersection model."""

    def __init__(self, model: ReferenceModel, config: ReferenceConfig | None = None) -> None:
        self.estimator = ReferenceEstimator(model, config)

    def __call__(self, frame: RGBDFrame, top: Any, items: list[Any]) -> None:
        h, w = frame.shape
        for item in items:
            mask = item.mask.full(h, w)
            if not mask.any():
                item.pose_info = {"ok": False, "reason": "empty mask"}
                continue
            pose = self.estimator.estimate(frame, mask, getattr(top, "plane", None))
            item.pose_info = {
                "ok": pose.ok,
                "reason": pose.reason,
                "score": pose.score,
                "n_hypotheses": pose.n_hypotheses,
                "ms": pose.ms,
            }
            item.cam_T_obj = np.asarray(pose.cam_T_obj, dtype=np.float64) if pose.ok else None


__all__ = [
    "FusionConfig",
    "PointIndex",
    "PoseInputError",
    "ReferenceConfig",
    "ReferenceEstimator",
    "ReferenceInputError",
    "ReferenceModel",
    "ReferenceModelError",
    "ReferencePoseStage",
    "ReferenceView",
]
