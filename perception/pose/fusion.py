"""Fusing posed reference views into one object-frame cloud (paper 003 §3.2 eq. 5-6): the
steps behind `ReferenceModel.from_views` (`perception.pose.reference_model`).

Per view (`ReferenceView`: frame, mask, `cam_T_obj`, optional plane) the masked depth
pixels (mask eroded by `erode_px`, so the sensor's mixed and multipath edge pixels stay
out; depth within one mask-box size of the median) are smoothed by a robust local plane
fit in the depth image (a window of `smooth_m`: the sensor's axial noise, ~1.3 mm on steel
at 0.45 m, is as large as the voxel and runs along the pixel rays), back-projected (eq. 5)
with the fitted plane's normal toward that camera, and carried into the object frame with
obj_T_cam = cam_T_obj^-1 (eq. 6): `view_cloud`. The fused cloud is cleaned by free-space
carving (`carve`: a point that another reference camera sees through, i.e. whose depth
there lies more than `carve_tol_m` behind the point, is an outlier or a pose error) and
voxel-downsampled (`voxel_average`: `voxel_m`, averaging points, normals and colour per
voxel and normal bin, so the faces at an edge keep their own points); `from_views` then
filters it by neighbour distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.planes import Plane
from perception.pose.core import F64, Mat4, ReferenceInputError
from rebar_common.se3 import check_pose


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
class ViewCloud:
    """One view's points, normals (toward its camera) and colours in the object frame."""

    obj_points: F64
    obj_normals: F64
    colors: npt.NDArray[np.uint8]


def view_cloud(view: ReferenceView, i: int, cfg: FusionConfig) -> ViewCloud:
    """The smoothed, back-projected masked depth of `views[i]` in the object frame (eq. 5-6),
    or `ReferenceInputError` naming the view and what is wrong with it."""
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
    cam_T_obj = check_pose(view.cam_T_obj, f"{what}.cam_T_obj", error=ReferenceInputError, tol=1e-4)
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
    return ViewCloud(
        obj_points=cam_pts @ R.T + t,  # eq. 6
        obj_normals=nrm @ R.T,
        colors=np.asarray(frame.color[v.astype(np.int64), u.astype(np.int64)], dtype=np.uint8),
    )


def carve(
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


def voxel_average(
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
