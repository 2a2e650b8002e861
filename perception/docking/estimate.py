"""The base docking estimate: the cage plane and the camera's mount extrinsic as heading
error, stand-off distance and lateral offset in the base frame; `estimate_docking` runs
keypoints -> SC-RANSAC -> estimate on one frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from perception.detection_types import Detection
from perception.docking.errors import DockingError, DockingInputError
from perception.docking.geometry import F64
from perception.docking.keypoints import Keypoints, keypoints
from perception.docking.sc_ransac import (
    DEFAULT_THRESHOLD_M,
    SCRansacParams,
    SCRansacResult,
    sc_ransac,
)
from perception.frames import RGBDFrame
from perception.planes import Plane
from rebar_common.se3 import check_pose


@dataclass(frozen=True)
class DockingEstimate:
    """What the docking servo needs, in the base frame (REP-103: x forward, y left, z up).

    heading_err_rad: angle in the base x-y plane from base +x to -n (the direction into the
    cage), positive counter-clockwise: turn the base by +heading_err_rad to face the cage.
    distance_m: signed distance from the base origin to the plane along its normal
    (positive on the camera side). lateral_offset_m: offset of the base origin along the
    plane's horizontal in-plane axis (the base's +y when facing the cage) from the reference
    point, positive when the base is to the left of it. When `ok` is False the numbers are
    NaN and `reason` says why.
    """

    ok: bool
    reason: str | None
    heading_err_rad: float = math.nan
    distance_m: float = math.nan
    lateral_offset_m: float = math.nan
    normal_base: F64 | None = None
    reference_point_base: F64 | None = None
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def failed(reason: str, **diagnostics: Any) -> DockingEstimate:
        return DockingEstimate(False, reason, diagnostics=dict(diagnostics))

    def to_json(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "ok": self.ok,
            "reason": self.reason,
            "heading_err_rad": num(self.heading_err_rad),
            "distance_m": num(self.distance_m),
            "lateral_offset_m": num(self.lateral_offset_m),
        }


def docking_estimate(
    plane: Plane,
    base_T_cam: npt.ArrayLike,
    reference_point_cam: npt.ArrayLike | None = None,
    max_normal_tilt_rad: float = math.radians(45.0),
) -> DockingEstimate:
    """Heading error, distance and lateral offset of the base relative to the cage plane.

    plane: the cage's front layer in the camera frame. base_T_cam: the camera's mount
    extrinsic. reference_point_cam: the point the lateral offset is measured from (e.g. the
    centroid of the inlier keypoints, as `estimate_docking` passes); None uses the point
    where the camera's optical axis meets the plane. The reference point is projected onto
    the plane first.

    Not ok when the plane's normal is more than `max_normal_tilt_rad` off the base's
    horizontal plane (a floor or a ceiling is nothing to dock against), when the base origin
    lies behind the plane, or when the optical axis is parallel to the plane and no reference
    point was given. A malformed plane or extrinsic raises DockingInputError.
    """
    if not isinstance(plane, Plane):
        raise DockingInputError(f"plane: expected Plane, got {type(plane).__name__}")
    n_c = np.asarray(plane.n, dtype=np.float64).reshape(-1)
    if n_c.shape != (3,) or not np.isfinite(n_c).all() or not math.isfinite(plane.d):
        raise DockingInputError("plane: normal or offset is not finite")
    if abs(float(np.linalg.norm(n_c)) - 1.0) > 1e-6:
        raise DockingInputError("plane: the normal is not a unit vector (build it with Plane.make)")
    b_T_c = check_pose(base_T_cam, "base_T_cam", error=DockingInputError)
    rot, t = b_T_c[:3, :3], b_T_c[:3, 3]
    n_b = rot @ n_c
    d_b = float(plane.d - n_b @ t)  # n_b . p_b + d_b = 0
    horiz = float(np.hypot(n_b[0], n_b[1]))
    tilt = math.atan2(abs(float(n_b[2])), horiz)
    diag: dict[str, Any] = {"normal_tilt_rad": tilt, "d_base_m": d_b}
    if tilt > max_normal_tilt_rad:
        return DockingEstimate.failed(
            f"plane normal is {math.degrees(tilt):.1f} deg off horizontal "
            f"(> {math.degrees(max_normal_tilt_rad):.1f}): not a wall-like cage face",
            **diag,
        )
    if d_b <= 0.0:
        return DockingEstimate.failed(
            "the base origin is on or behind the cage plane (distance <= 0)", **diag
        )
    if reference_point_cam is None:
        denom = float(n_c[2])
        if abs(denom) < 1e-9:
            return DockingEstimate.failed(
                "optical axis parallel to the plane and no reference point", **diag
            )
        ref_c = np.array([0.0, 0.0, -plane.d / denom])
    else:
        ref_c = np.asarray(reference_point_cam, dtype=np.float64).reshape(-1)
        if ref_c.shape != (3,) or not np.isfinite(ref_c).all():
            raise DockingInputError(
                f"reference_point_cam: expected 3 finite numbers, got {ref_c.tolist()}"
            )
        ref_c = plane.project(ref_c)[0]
    ref_b = rot @ ref_c + t
    into = -n_b
    heading = math.atan2(float(into[1]), float(into[0]))
    lat_axis = np.cross(n_b, [0.0, 0.0, 1.0])
    lat_axis /= np.linalg.norm(lat_axis)
    lateral = float(-ref_b @ lat_axis)  # (origin - reference) along the lateral axis
    return DockingEstimate(
        True,
        None,
        heading_err_rad=heading,
        distance_m=d_b,
        lateral_offset_m=lateral,
        normal_base=n_b,
        reference_point_base=ref_b,
        diagnostics=diag,
    )


def estimate_docking(
    frame: RGBDFrame,
    detections: list[Detection],
    bar_diameter_m: float,
    base_T_cam: npt.ArrayLike,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    rng: np.random.Generator | None = None,
) -> tuple[DockingEstimate, SCRansacResult | None, Keypoints | None]:
    """Keypoints -> SC-RANSAC -> docking estimate for one frame. Perception failures and
    bad keypoints (none, too few, collinear, duplicates) come back as an estimate with
    ok=False and the reason; a malformed frame, detection or extrinsic raises."""
    kps = keypoints(frame, detections, bar_diameter_m)
    if len(kps) == 0:
        return (
            DockingEstimate.failed(
                "no keypoints: "
                + ("empty detection list" if not detections else "every detection dropped"),
                dropped=kps.dropped,
            ),
            None,
            kps,
        )
    try:
        params = SCRansacParams(threshold_m=threshold_m)
        res = sc_ransac(kps.points, frame.intrinsics, params, rng=rng)
    except DockingError as e:
        return DockingEstimate.failed(str(e), dropped=kps.dropped), None, kps
    centroid = kps.points[res.inliers].mean(axis=0)
    est = docking_estimate(res.plane, base_T_cam, reference_point_cam=centroid)
    return est, res, kps
