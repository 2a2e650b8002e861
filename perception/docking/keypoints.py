"""Semantic keypoints (paper 004 §2.1.3, eq. 1): one 3-D point per detected crossing.

Each detection's ROI is back-projected on the raw depth, cut to a band around the depth at
its centre, and condensed by its geometric median.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from perception.detection_types import Detection
from perception.docking.errors import DockingInputError
from perception.frames import RGBDFrame

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Keypoints:
    """3-D keypoints in the camera frame, one per kept detection.

    points: (n, 3) metres. detection_index: (n,) index into the detections passed in.
    cluster_sizes: (n,) ROI points that went into each geometric median.
    dropped: (detection index, reason) of the detections that gave no keypoint.
    """

    points: F64
    detection_index: npt.NDArray[np.intp]
    cluster_sizes: npt.NDArray[np.intp]
    dropped: list[tuple[int, str]] = field(default_factory=list)
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


def geometric_median(
    points: npt.ArrayLike, tol_m: float = 1e-7, max_iterations: int = 200
) -> tuple[F64, int]:
    """The point minimising the sum of Euclidean distances to `points` (paper 004 eq. 1).

    Weiszfeld's iteration with the Vardi-Zhang modification: when the estimate lands on a
    data point (where Weiszfeld's update divides by zero), that point's multiplicity eta is
    weighed against the pull r of the others; if r <= eta the data point is the median,
    otherwise the step moves off it by (1 - eta / r). Stops when the step is below `tol_m`
    or after `max_iterations`. Returns (median, iterations used).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise DockingInputError("geometric median of an empty point set")
    if not np.isfinite(p).all():
        raise DockingInputError("geometric median: points contain NaN or inf")
    if len(p) <= 2:
        return p.mean(axis=0), 0
    # The coordinate-wise median is already robust and close, so few iterations follow.
    y = np.median(p, axis=0)
    scale = max(float(np.ptp(p, axis=0).max()), 1e-12)
    coincide_m = 1e-12 * scale
    for it in range(1, max_iterations + 1):
        diff = p - y
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        at_y = dist <= coincide_m
        eta = int(at_y.sum())
        w = 1.0 / np.where(at_y, 1.0, dist)
        w[at_y] = 0.0
        w_sum = float(w.sum())
        if w_sum == 0.0:  # every point coincides with y
            return y, it
        t = (w[:, None] * p).sum(axis=0) / w_sum
        if eta == 0:
            y_new = t
        else:
            r = float(np.linalg.norm((w[:, None] * diff).sum(axis=0)))
            if r <= eta:  # the data point under y is the geometric median
                return y, it
            beta = eta / r
            y_new = (1.0 - beta) * t + beta * y
        step = float(np.linalg.norm(y_new - y))
        y = y_new
        if step <= tol_m:
            return y, it
    return y, max_iterations


def keypoints(
    frame: RGBDFrame,
    detections: list[Detection],
    bar_diameter_m: float,
    band_factor: float = 2.0,
    center_window_px: int = 2,
    min_points: int = 10,
) -> Keypoints:
    """One 3-D keypoint per detection (paper 004 §2.1.3).

    The detection's ROI box is back-projected on the raw depth (the same pinhole model as
    `perception.frames.backproject`, applied to the box only so the cost does not grow with
    the image). Points within +-`band_factor` x `bar_diameter_m` of the depth at the
    detection centre are kept (the bars of the crossing, not the layer behind); that depth is
    the median of the valid depth in a (2 `center_window_px` + 1)^2 window around the centre,
    because the exact centre pixel is often a depth hole on a thin bar. The cluster is then
    condensed by its geometric median. Detections with no valid centre depth or fewer than
    `min_points` band points are dropped, with the reason in `dropped`.
    """
    if not isinstance(frame, RGBDFrame):
        raise DockingInputError(f"frame: expected RGBDFrame, got {type(frame).__name__}")
    if not (isinstance(bar_diameter_m, (int, float)) and math.isfinite(bar_diameter_m)):
        raise DockingInputError(f"bar_diameter_m={bar_diameter_m!r}: expected a finite number")
    if not 0.0 < bar_diameter_m < 0.1:
        raise DockingInputError(
            f"bar_diameter_m={bar_diameter_m}: expected metres in (0, 0.1) (millimetres passed?)"
        )
    intr = frame.intrinsics
    depth = frame.depth_m
    h, w = depth.shape
    band_m = band_factor * bar_diameter_m
    pts: list[F64] = []
    det_idx: list[int] = []
    sizes: list[int] = []
    dropped: list[tuple[int, str]] = []
    for i, det in enumerate(detections):
        if not isinstance(det, Detection):
            raise DockingInputError(
                f"detections[{i}]: expected Detection, got {type(det).__name__}"
            )
        vals = np.asarray([*det.box_xywh, *det.center_px], dtype=np.float64)
        if not np.isfinite(vals).all():
            dropped.append((i, "box or centre is not finite"))
            continue
        bx, by, bw, bh = vals[:4]
        x0, y0 = max(int(math.floor(bx)), 0), max(int(math.floor(by)), 0)
        x1, y1 = min(int(math.ceil(bx + bw)), w), min(int(math.ceil(by + bh)), h)
        if x1 <= x0 or y1 <= y0:
            dropped.append((i, "box is empty or outside the image"))
            continue
        cu, cv = round(float(vals[4])), round(float(vals[5]))
        wu0, wu1 = max(cu - center_window_px, 0), min(cu + center_window_px + 1, w)
        wv0, wv1 = max(cv - center_window_px, 0), min(cv + center_window_px + 1, h)
        win = depth[wv0:wv1, wu0:wu1] if wu1 > wu0 and wv1 > wv0 else depth[0:0, 0:0]
        win_valid = frame.valid[wv0:wv1, wu0:wu1] if win.size else np.zeros((0, 0), bool)
        if not win_valid.any():
            dropped.append((i, "no valid depth at the detection centre"))
            continue
        z_c = float(np.median(win[win_valid]))
        roi = depth[y0:y1, x0:x1].astype(np.float64)
        keep = frame.valid[y0:y1, x0:x1] & (np.abs(roi - z_c) <= band_m)
        vv, uu = np.nonzero(keep)
        if len(vv) < min_points:
            dropped.append((i, f"{len(vv)} depth points within the band (< {min_points})"))
            continue
        z = roi[vv, uu]
        cluster = np.stack(
            [(uu + x0 - intr.cx) / intr.fx * z, (vv + y0 - intr.cy) / intr.fy * z, z], axis=1
        )
        median, _ = geometric_median(cluster)
        pts.append(median)
        det_idx.append(i)
        sizes.append(len(vv))
    points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    diag: dict[str, Any] = {
        "n_detections": len(detections),
        "n_keypoints": len(points),
        "band_m": band_m,
    }
    if not detections:
        diag["reason"] = "empty detection list"
    return Keypoints(
        points,
        np.asarray(det_idx, dtype=np.intp),
        np.asarray(sizes, dtype=np.intp),
        dropped,
        diag,
    )
