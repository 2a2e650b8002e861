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
    onto_mid_surface,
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
    top: Any = SimpleNamespace(
        plane=Plane.make([0.0, 0.0, -1.0], 0.8), surface=None, mid_plane=None
    )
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


def test_thin_bars_model_is_capped_by_the_ridge_diameter() -> None:
    """On bars a few pixels wide the width reads long where flying pixels line the edges
    (15 mm for 10/8 mm bars on a 512x424 ToF at 0.9 m): the ridge gap caps the model; a
    ridge reading larger than the width does not widen it, and wide bars keep the width."""
    stage = IntersectionPoseStage()
    over = BarMeasurement(0.0152, 0.15, ridge_diameter_m=0.0083, width_px=3.0)
    assert stage.diameter(over) == 0.008
    under = BarMeasurement(0.0066, 0.15, ridge_diameter_m=0.0105, width_px=2.4)
    assert stage.diameter(under) == snap_diameter(0.0066)
    wide = BarMeasurement(0.0152, 0.15, ridge_diameter_m=0.0083, width_px=12.0)
    assert stage.diameter(wide) == snap_diameter(0.0152)
    assert stage.diameter(BarMeasurement(0.0152, 0.15, None, 3.0)) == snap_diameter(0.0152)


def test_the_layers_depth_bias_is_taken_out_against_its_mid_plane() -> None:
    """Poses all 4 mm in front of the mid-plane (a model too thin for the bars), on a
    layer bowed by +-3 mm: they move back by the shared 4 mm and keep their own heights;
    the plane poses' own bias is taken apart; a curved layer is left alone."""
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)  # the mid-plane at z = 0.8, normal -z
    bow = np.array([-3.0, -1.0, 0.0, 1.0, 3.0]) * 1e-3
    flip = np.diag([1.0, -1.0, -1.0])  # object z along the layer normal
    items = []
    for k, b in enumerate(bow):
        it = _item(k, 0.15 * k)
        T = np.eye(4)
        T[:3, :3] = flip
        T[:3, 3] = [0.15 * k, 0.0, 0.8 - 0.004 - b]  # 4 mm toward the camera, plus the bow
        it.cam_T_obj = T
        it.pose_info = {"source": "estimator"}
        items.append(it)
    plane_item = _item(9, 0.9)
    Tp = np.eye(4)
    Tp[:3, :3] = flip
    Tp[:3, 3] = [0.9, 0.0, 0.8 - 0.009]  # on the visible surface, 9 mm in front
    plane_item.cam_T_obj, plane_item.pose_info = Tp, {"source": "plane"}
    top: Any = SimpleNamespace(plane=mid, surface=None, mid_plane=mid)
    onto_mid_surface(top, [*items, plane_item])
    heights = np.array([mid.distance(it.cam_T_obj[:3, 3][None])[0] for it in items])  # type: ignore[index]
    np.testing.assert_allclose(heights, bow, atol=1e-12)
    assert items[0].pose_info["layer_depth_bias_mm"] == 4.0
    assert abs(mid.distance(plane_item.cam_T_obj[:3, 3][None])[0]) < 1e-12  # type: ignore[index]

    curved: Any = SimpleNamespace(plane=mid, surface=object(), mid_plane=mid)
    before = items[0].cam_T_obj.copy()  # type: ignore[union-attr]
    onto_mid_surface(curved, items)
    np.testing.assert_array_equal(items[0].cam_T_obj, before)
