"""A small pose stage for the perception pipeline: `cam_T_obj` from the layer plane.

Until the 6-DoF fuzzy-oriented estimator (`perception.pose`) is wired in, each intersection's
pose is built from what the front end already knows: the origin is `point_cam` (the crossing
on the layer plane), z is the plane normal toward the camera, and x is the grid's row
direction (the in-plane direction of the rows found by the S-order, falling back on the
camera x axis projected on the plane), turned to point along +x of the image (DESIGN §3).

Swapping in another estimator is one line: `make_perception(..., pose_stage=...)` in
`cell.sim_cell` takes any callable of the `perception.pipeline.PoseStage` signature.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.layers import TopLayer
from perception.pipeline import PerceivedIntersection

F64 = npt.NDArray[np.float64]

#: Largest angle between an estimated intersection z axis and the layer normal that the
#: cell accepts; beyond it the plane pose stands in. Real layers bend and tilt a few
#: degrees between crossings, not tens.
MAX_TILT_DEG = 15.0


def _row_direction(points: F64, normal: F64, spacing_hint_m: float) -> F64 | None:
    """Median in-plane direction between neighbours that lie along image x (same row)."""
    if len(points) < 2:
        return None
    dirs: list[F64] = []
    for i, p in enumerate(points):
        d = points - p
        dist = np.linalg.norm(d, axis=1)
        dist[i] = np.inf
        j = int(np.argmin(dist))
        if not np.isfinite(dist[j]) or dist[j] > 3.0 * spacing_hint_m:
            continue
        v = d[j] - (d[j] @ normal) * normal
        v /= max(float(np.linalg.norm(v)), 1e-12)
        if abs(v[0]) < abs(v[1]):  # closer to the image y axis: a column neighbour
            v = np.cross(normal, v)
        if v[0] < 0:
            v = -v
        dirs.append(v)
    if not dirs:
        return None
    m = np.median(np.asarray(dirs), axis=0)
    m -= (m @ normal) * normal
    n = float(np.linalg.norm(m))
    return None if n < 1e-9 else m / n


def plane_pose_stage(frame: RGBDFrame, top: TopLayer, items: list[PerceivedIntersection]) -> None:
    """Fill `cam_T_obj` of every intersection from the plane, the crossing and the rows."""
    if not items:
        return
    n = np.asarray(top.plane.n, dtype=np.float64)  # toward the camera
    pts = np.asarray([it.point_cam for it in items], dtype=np.float64)
    x = _row_direction(pts, n, 0.15)
    if x is None:
        cam_x = np.array([1.0, 0.0, 0.0])
        x = cam_x - (cam_x @ n) * n
        x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R = np.stack([x, y, n], axis=1)
    for it in items:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = it.point_cam
        it.cam_T_obj = T
        it.pose_info = {"method": "plane"}


class FuzzyPoseStage:
    """The cell's pose stage: paper 000's fuzzy-oriented estimator for every intersection,
    and the plane pose above for those it cannot estimate (too few depth points on a thin
    bar, a score below its threshold), marked in `pose_info` so a report shows which."""

    def __init__(self, perception: object, bar_diameter_m: float | None = None) -> None:
        from perception.pose_stage import IntersectionPoseStage

        self.fuzzy = IntersectionPoseStage(
            bar_diameter_m,
            diameter_source=lambda: getattr(perception, "last_bar_diameter_m", None),
        )

    def __call__(self, frame: RGBDFrame, top: TopLayer, items: list[PerceivedIntersection]) -> None:
        self.fuzzy(frame, top, items)
        n = np.asarray(top.plane.n, dtype=np.float64)
        for item in items:
            if item.cam_T_obj is None:
                continue
            # A crossing lies in its layer: a z axis far off the layer normal (fitted to
            # thousands of points) is a refinement that slid on a few noisy bar pixels,
            # and would send the tool in from the side.
            tilt = float(np.degrees(np.arccos(np.clip(item.cam_T_obj[:3, 2] @ n, -1.0, 1.0))))
            if tilt > MAX_TILT_DEG:
                item.cam_T_obj = None
                item.pose_info = {**item.pose_info, "rejected_tilt_deg": round(tilt, 1)}
        missing = [i for i in items if i.cam_T_obj is None]
        if missing:
            before = [dict(i.pose_info) for i in missing]
            plane_pose_stage(frame, top, missing)
            for item, info in zip(missing, before, strict=True):
                item.pose_info = {**info, **item.pose_info, "fallback": "plane"}
