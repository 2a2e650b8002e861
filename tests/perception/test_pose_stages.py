"""Pose stages: the cell's fuzzy stage (the fuzzy estimate where it is plausible, the plane
pose where it is missing or tilted off its layer) and the bar measurement they are given."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from perception.pipeline import BarMeasurement, PerceivedIntersection
from perception.planes import Plane
from perception.pose.stages import (
    DEFAULT_DIAMETER_M,
    MAX_TILT_DEG,
    FuzzyPoseStage,
    IntersectionPoseStage,
    snap_diameter,
)


def _item(k: int, x_m: float) -> PerceivedIntersection:
    return PerceivedIntersection(
        order=k,
        detection=None,  # type: ignore[arg-type]
        mask=None,  # type: ignore[arg-type]
        point_cam=np.array([x_m, 0.0, 0.8]),
    )


def _rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_tilted_or_missing_estimates_fall_back_on_the_plane_pose() -> None:
    # Layer facing the camera: normal -z (toward the camera at the origin).
    top: Any = SimpleNamespace(plane=Plane.make([0.0, 0.0, -1.0], 0.8), surface=None)
    flip = np.diag([1.0, -1.0, -1.0])  # object z = -camera z: along the layer normal

    def fake_fuzzy(
        _frame: Any, _top: Any, items: list[PerceivedIntersection], _bars: BarMeasurement
    ) -> None:
        tilts = [2.0, MAX_TILT_DEG + 5.0, None, 180.0]
        for it, tilt in zip(items, tilts, strict=True):
            if tilt is None:
                continue
            T = np.eye(4)
            T[:3, :3] = flip @ _rot_x(tilt)
            T[:3, 3] = it.point_cam
            it.cam_T_obj = T
            it.pose_info = {"method": "fuzzy"}

    stage = FuzzyPoseStage.__new__(FuzzyPoseStage)
    stage.fuzzy = fake_fuzzy
    items = [_item(k, 0.15 * k) for k in range(4)]
    stage(None, top, items, BarMeasurement())  # type: ignore[arg-type]
    n = top.plane.n
    assert items[0].pose_info == {"method": "fuzzy"}
    assert np.degrees(np.arccos(items[0].cam_T_obj[:3, 2] @ n)) < 2.5  # type: ignore[index]
    for it in items[1:]:
        assert it.pose_info["fallback"] == "plane"
        assert it.cam_T_obj is not None and it.cam_T_obj[:3, 2] @ n > 0.999
    assert items[1].pose_info["rejected_tilt_deg"] == MAX_TILT_DEG + 5.0
    assert items[3].pose_info["rejected_tilt_deg"] == 180.0  # z pointing into the cage
    assert "rejected_tilt_deg" not in items[2].pose_info  # no estimate at all


def test_the_bar_diameter_comes_from_the_caller_or_the_measurement_passed_in() -> None:
    stage = IntersectionPoseStage()
    assert stage.diameter(BarMeasurement(0.014, 0.15)) == snap_diameter(0.014) == 0.012
    assert stage.diameter(BarMeasurement()) == DEFAULT_DIAMETER_M
    assert IntersectionPoseStage(0.016).diameter(BarMeasurement(0.010, None)) == 0.016
