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
    heights_from_two_readings,
    onto_detected_crossing,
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
    the plane poses' own bias is taken apart."""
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


def _layer_items(
    rng: np.random.Generator, true_h: np.ndarray, est_sd_m: float, ridge_sd_m: float
) -> tuple[list[PerceivedIntersection], np.ndarray]:
    """Estimator poses on the mid-plane z = 0.8 (normal -z) at heights `true_h` plus the
    estimator's noise, each with a ridge reading of the same height plus its own."""
    flip = np.diag([1.0, -1.0, -1.0])
    items = []
    for k, h in enumerate(true_h):
        x, y = 0.15 * (k % 6), 0.15 * (k // 6)
        ridge = (x, y, 0.8 - float(h + rng.normal(0.0, ridge_sd_m)))
        it = PerceivedIntersection(
            k,
            SimpleNamespace(ridge_mid_cam=ridge),
            None,
            np.array([x, y, 0.8]),  # type: ignore[arg-type]
        )
        T = np.eye(4)
        T[:3, :3] = flip
        T[:3, 3] = [x, y, 0.8 - float(h + rng.normal(0.0, est_sd_m))]
        it.cam_T_obj, it.pose_info = T, {"source": "estimator"}
        items.append(it)
    return items, true_h


def _height_errors(items: list[PerceivedIntersection], true_h: np.ndarray) -> np.ndarray:
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)
    got = np.array([mid.distance(it.cam_T_obj[:3, 3][None])[0] for it in items])  # type: ignore[index]
    return np.asarray(got - true_h)


def test_noisy_heights_on_a_flat_layer_are_drawn_onto_its_mid_plane() -> None:
    """A far view: the crossings lie on the plane, the estimator reads them +-2 mm, the
    ridges +-2.5 mm, independently. The readings share nothing, so the fused heights are
    pulled onto the plane: the error shrinks to well under half."""
    rng = np.random.default_rng(3)
    items, true_h = _layer_items(rng, np.zeros(36), 0.002, 0.0025)
    before = _height_errors(items, true_h)
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)
    top: Any = SimpleNamespace(plane=mid, surface=None, mid_plane=mid)
    heights_from_two_readings(top, items)
    after = _height_errors(items, true_h)
    assert np.sqrt(np.mean(after**2)) < 0.4 * np.sqrt(np.mean(before**2))
    assert all(it.pose_info["height_weights"][0] < 0.5 for it in items)


def test_a_bowed_layer_keeps_its_heights() -> None:
    """A bowed layer: heights spread +-6 mm, read to +-0.7 mm by both. The readings
    agree on the spread, so it is kept: the errors stay at the readings' noise, far under
    the bow."""
    rng = np.random.default_rng(4)
    true_h = rng.uniform(-0.006, 0.006, 36)
    items, _ = _layer_items(rng, true_h, 0.0007, 0.0007)
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)
    top: Any = SimpleNamespace(plane=mid, surface=None, mid_plane=mid)
    heights_from_two_readings(top, items)
    after = _height_errors(items, true_h)
    assert np.sqrt(np.mean(after**2)) < 0.0008
    assert np.abs(after).max() < 0.002


def test_height_fusion_needs_a_mid_plane() -> None:
    rng = np.random.default_rng(5)
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)
    items, _ = _layer_items(rng, np.zeros(12), 0.002, 0.002)
    top = SimpleNamespace(plane=mid, surface=None, mid_plane=None)
    before = [it.cam_T_obj.copy() for it in items]  # type: ignore[union-attr]
    heights_from_two_readings(top, items)  # type: ignore[arg-type]
    for it, T in zip(items, before, strict=True):
        np.testing.assert_array_equal(it.cam_T_obj, T)


def test_a_close_views_few_heights_are_fused_with_the_measured_variances() -> None:
    """Two crossings on the mid-plane (a close view): the estimator put one 11 mm in
    front, the ridges read both on the plane. Too few for their own covariance, the
    tuning layers' variances weigh them: after the layer's depth bias (the pipeline's
    order), both end within 3 mm of the plane, where the bias alone left them 5.5 mm
    off."""
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)
    items, true_h = _layer_items(np.random.default_rng(6), np.zeros(2), 0.0, 0.0)
    T = items[1].cam_T_obj
    assert T is not None
    T[2, 3] -= 0.011
    top: Any = SimpleNamespace(plane=mid, surface=None, mid_plane=mid)
    onto_mid_surface(top, items)
    assert np.abs(_height_errors(items, true_h)).min() > 0.005
    heights_from_two_readings(top, items)
    after = _height_errors(items, true_h)
    assert np.abs(after).max() < 0.003
    assert all(0.0 < it.pose_info["height_weights"][0] < 0.5 for it in items)


def test_estimator_poses_take_the_detected_crossing_in_their_plane() -> None:
    """The estimator's pose slid 5 mm along the bar: it moves onto the detector's crossing
    point within its own plane, keeping its rotation and its height; a plane pose is left
    alone. The detector's point is its (u, v) reading where it has one (a crossing 8 mm
    off the plane, whose pixel's ray met the plane 6 mm aside), else the ray's point."""
    mid = Plane.make([0.0, 0.0, -1.0], 0.8)
    R = np.diag([1.0, -1.0, -1.0]) @ _rot_x(3.0)
    it = _item(0, 0.1)
    it.detection = SimpleNamespace(ridge_mid_cam=None)  # type: ignore[assignment]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = it.point_cam + np.array([0.005, 0.0, -0.002])
    it.cam_T_obj, it.pose_info = T.copy(), {"source": "estimator"}
    plane_item = _item(1, 0.3)
    plane_item.cam_T_obj, plane_item.pose_info = T.copy(), {"source": "plane"}
    onto_detected_crossing(SimpleNamespace(surface=None, mid_plane=mid), [it, plane_item])  # type: ignore[arg-type]
    moved = it.cam_T_obj
    assert moved is not None
    np.testing.assert_array_equal(moved[:3, :3], R)
    z = R[:, 2]
    d = moved[:3, 3] - it.point_cam
    assert np.linalg.norm(d - (d @ z) * z) < 1e-12  # on the crossing's line along z
    assert abs((moved[:3, 3] - T[:3, 3]) @ z) < 1e-12  # its height along z kept
    np.testing.assert_array_equal(plane_item.cam_T_obj, T)
    read = _item(2, 0.5)
    reading = read.point_cam + np.array([-0.006, 0.0, -0.008])
    read.detection = SimpleNamespace(ridge_mid_cam=tuple(reading))  # type: ignore[assignment]
    T2 = T.copy()
    T2[:3, 3] = read.point_cam + np.array([0.005, 0.0, -0.002])
    read.cam_T_obj, read.pose_info = T2.copy(), {"source": "estimator"}
    onto_detected_crossing(SimpleNamespace(surface=None, mid_plane=mid), [read])  # type: ignore[arg-type]
    d = read.cam_T_obj[:3, 3] - reading  # type: ignore[index]
    assert np.linalg.norm(d - (d @ z) * z) < 1e-12  # on the reading's line along z


def test_poses_on_a_curved_layer_take_its_ridges_heights_and_the_detected_crossings() -> None:
    """A column cage (radius 0.5 m, axis vertical, front at 0.8 m): the fitted surface runs
    through the visible bars, the mid-surface 3 mm behind it. The estimator's poses sit
    5 mm in front of the mid-surface (+-2 mm) and 4 mm off along the hoops; the ridges read
    the mid-surface +-2.5 mm at the detector's crossings. The three stages move the poses
    onto the mid-surface (bias out, heights drawn in along each local normal) and onto the
    detector's crossing within each pose's own tangent plane."""
    from perception.surfaces import CylinderSurface

    rng = np.random.default_rng(6)
    surface = CylinderSurface.facing_camera([0.0, 0.0, 1.3], [0.0, 1.0, 0.0], 0.5)
    top: Any = SimpleNamespace(plane=None, surface=surface, mid_plane=None)
    items, true_pts = [], []
    for k in range(24):
        u, v = -0.3 + 0.12 * (k % 6), -0.2 + 0.13 * (k // 6)
        true_p = surface.from_uvh([[u, v, -0.003]])[0]
        ridge = surface.from_uvh([[u, v, -0.003 + rng.normal(0.0, 0.0025)]])[0]
        _, u_axis, _, n = surface.frame_at([u, v])
        T = np.eye(4)
        T[:3, :3] = np.column_stack([u_axis, np.cross(n, u_axis), n])
        T[:3, 3] = surface.from_uvh([[u + 0.004, v, 0.002 + rng.normal(0.0, 0.002)]])[0]
        it = PerceivedIntersection(
            k,
            SimpleNamespace(ridge_mid_cam=tuple(ridge)),  # type: ignore[arg-type]
            None,  # type: ignore[arg-type]
            surface.ray_intersection((true_p / np.linalg.norm(true_p))[None])[0],
        )
        it.cam_T_obj, it.pose_info = T, {"source": "estimator"}
        items.append(it)
        true_pts.append(true_p)
    truth = np.array(true_pts)

    def errors() -> tuple[np.ndarray, np.ndarray]:
        got = np.array([it.cam_T_obj[:3, 3] for it in items])  # type: ignore[index]
        dh = surface.to_uvh(got)[:, 2] - surface.to_uvh(truth)[:, 2]
        lateral = np.linalg.norm(surface.to_uvh(got)[:, :2] - surface.to_uvh(truth)[:, :2], axis=1)
        return dh, lateral

    dh0, lat0 = errors()
    onto_detected_crossing(top, items)
    onto_mid_surface(top, items)
    heights_from_two_readings(top, items)
    dh, lateral = errors()
    assert abs(np.median(dh0)) > 0.004 and np.median(lat0) > 0.0035
    assert abs(np.median(dh)) < 0.001
    assert np.sqrt(np.mean(dh**2)) < 0.5 * np.sqrt(np.mean(dh0**2))
    assert lateral.max() < 0.001  # on the ridges' (u, v), to the height's parallax
    for it in items:
        R = it.cam_T_obj[:3, :3]  # type: ignore[index]
        n = surface.frame_at(surface.to_uvh(it.cam_T_obj[:3, 3][None])[0, :2])[3]  # type: ignore[index]
        assert R[:, 2] @ n > 0.999  # still along the local normal


def test_front_and_back_bars_get_their_own_diameters_where_read_apart() -> None:
    """12 mm hoops on 25 mm longitudinal bars: the model takes both where the back bar
    reads thicker by two standard sizes and the ridges confirm the front bar; a back bar
    reading thinner (partly hidden), a front width the ridges contradict, bars one size
    apart, unresolved bars or a given diameter keep one model of the mean."""
    stage = IntersectionPoseStage()

    def bars(front: float, back: float, ridge: float | None, width_px: float = 9.0) -> Any:
        return BarMeasurement(0.5 * (front + back), 0.15, ridge, width_px, (front, back))

    def one_model(b: BarMeasurement) -> bool:
        return stage.diameters(b) == (stage.diameter(b),) * 2

    assert stage.diameters(bars(0.0121, 0.0246, 0.0135)) == (0.012, 0.025)
    # A ridge reading between two sizes (18.1 mm: nearer 20 than 16) still confirms a
    # 14 mm front bar on 25 mm ones, as 17.7 mm does (cylinder 1400/1's two readings).
    for ridge in (0.0177, 0.0181):
        assert stage.diameters(bars(0.0149, 0.0249, ridge)) == (0.014, 0.025)
    assert one_model(bars(0.0246, 0.0121, 0.0135))  # the back bar reads thin: hidden
    assert one_model(bars(0.0079, 0.0235, 0.020))  # the ridges say the front bar is 20 mm
    assert one_model(bars(0.0121, 0.0246, None))
    assert one_model(bars(0.016, 0.020, 0.016))  # one standard size apart
    assert one_model(bars(0.0121, 0.0246, 0.0135, width_px=3.0))
    assert one_model(BarMeasurement(0.016, 0.15, 0.016, 9.0))  # front and back not read
    assert IntersectionPoseStage(0.016).diameters(bars(0.0121, 0.0246, 0.0135)) == (0.016, 0.016)


def test_a_measured_size_is_tried_again_split_off_and_a_size_thinner() -> None:
    stage = IntersectionPoseStage()
    split = BarMeasurement(0.0184, 0.15, 0.0135, 9.0, (0.0121, 0.0246))
    d = stage.diameter(split)
    assert stage.candidates(split) == [(0.012, 0.025), (d, d), (0.014, 0.014)] and d == 0.016
    plain = BarMeasurement(0.0105, 0.15)  # snaps to 8 mm: then 8, then 6 mm
    assert stage.candidates(plain) == [(0.008, 0.008), (0.006, 0.006)]
    thinnest = BarMeasurement(0.0075, 0.15)
    assert stage.candidates(thinnest) == [(0.006, 0.006)]
    # A size the job gave is the size: nothing else is tried.
    assert IntersectionPoseStage(0.016).candidates(split) == [(0.016, 0.016)]


def test_a_crossing_the_first_model_fails_keeps_the_first_model_that_passes() -> None:
    from perception.pose.stages import _estimate_items

    def estimate(ok: bool, score: float) -> Any:
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        return SimpleNamespace(
            ok=ok,
            cam_T_obj=T,
            reason="" if ok else f"best render-and-compare score {score:.2f} < 0.3",
            score=score,
            n_hypotheses=4,
            ms=1.5,
        )

    class Fake:
        def __init__(self, results: dict[int, bool], score: float) -> None:
            self.results, self.score, self.calls = results, score, 0

        def estimate(self, _frame: Any, mask: np.ndarray, _plane: Plane) -> Any:
            self.calls += 1
            return estimate(self.results[int(mask.sum())], self.score)

    def item(k: int) -> PerceivedIntersection:
        it = _item(k, 0.1 * k)
        it.mask = SimpleNamespace(full=lambda h, w, k=k: np.arange(h * w).reshape(h, w) < k + 1)
        return it

    top: Any = SimpleNamespace(plane=Plane.make([0.0, 0.0, -1.0], 0.8), surface=None)
    frame: Any = SimpleNamespace(shape=(4, 4))
    # Crossing k has k + 1 mask pixels: crossing 0 passes the first model, 1 only the
    # second, 2 only the third, 3 none.
    first = Fake({1: True, 2: False, 3: False, 4: False}, 0.2)
    second = Fake({2: True, 3: False, 4: False}, 0.6)
    third = Fake({3: True, 4: False}, 0.5)
    items = [item(k) for k in range(4)]
    models = [
        (lambda: first, {"model": "a"}),
        (lambda: second, {"model": "b"}),
        (lambda: third, {"model": "c"}),
    ]
    _estimate_items(models, frame, top, items)  # type: ignore[arg-type]
    assert [it.pose_info["model"] for it in items] == ["a", "b", "c", "a"]
    assert [it.cam_T_obj is not None for it in items] == [True, True, True, False]
    assert items[3].pose_info["reason"].startswith("best render-and-compare score 0.20")
    assert [it.pose_info["ms"] for it in items] == [1.5, 3.0, 4.5, 4.5]
    assert (first.calls, second.calls, third.calls) == (4, 3, 2)
