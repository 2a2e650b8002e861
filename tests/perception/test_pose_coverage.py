"""The pose stage on rendered cage frames with front-end masks: the estimator gives a pose
for (almost) every detected crossing, the pose is right (ADD-S), and the pose follows the
DESIGN §3 intersection frame (x along the bar closer to the image x axis) on rolled
cameras and inclined cages."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.cage import CageSpec, LayerSpec
from drivers.sim.presets import site_camera
from drivers.sim.render import Lighting, SimFrame, render
from drivers.sim.scene import SceneSpec, build_scene
from perception.camera_presets import camera_preset
from perception.metrics import adds
from perception.models import intersection_model
from perception.pipeline import BarMeasurement, Perception, PerceptionResult
from perception.pose.fuzzy import design_intersection_frame
from perception.pose.stages import FuzzyPoseStage

INTR = camera_preset("d435").scaled(0.5)  # 640 x 360
D = 0.010
MODEL = intersection_model(D, D)
PTS = MODEL.vertices[::5]


def _frame(orientation: str, incl_deg: float, roll_deg: float, seed: int) -> SimFrame:
    rng = np.random.default_rng(seed)
    lay = LayerSpec(D, D, (0.15,), (0.15,))
    spec = SceneSpec(
        cage=CageSpec(front=lay, back=lay, layer_gap_m=0.2),
        orientation=orientation,  # type: ignore[arg-type]
        inclination_rad=np.deg2rad(incl_deg),
    )
    scene = build_scene(spec, np.random.default_rng(seed + 1))
    pose = site_camera(
        spec, rng, 0.9, np.deg2rad(10.0), np.deg2rad(5.0), np.deg2rad(roll_deg), (0.02, 0.0)
    )
    return render(scene, pose, INTR, rng, lighting=Lighting())


def _run(frame: SimFrame) -> tuple[PerceptionResult, list[tuple[int, int]]]:
    result = Perception(pose_stage=FuzzyPoseStage()).run(frame.rgbd)
    return result, _pairs(result, frame)


def _pairs(result: PerceptionResult, frame: SimFrame) -> list[tuple[int, int]]:
    """(intersection, target) of each detection within 10 px of its nearest target."""
    pairs = []
    for i, it in enumerate(result.intersections):
        c = np.asarray(it.detection.center_px)
        d = [np.hypot(*(c - np.asarray(t.center_px))) for t in frame.targets]
        j = int(np.argmin(d))
        if d[j] < 10.0:
            pairs.append((i, j))
    return pairs


def _within_tenth_d(
    result: PerceptionResult, frame: SimFrame, pairs: list[tuple[int, int]], d_x: float, d_y: float
) -> int:
    """How many of the matched `pairs` carry a pose within 0.1 d (ADD-S) of their target
    (the GT in the DESIGN §3 frame, model of d_x on d_y bars)."""
    model = intersection_model(d_x, d_y)
    pts = model.vertices[::5]
    n = np.asarray(result.plane.n)  # type: ignore[union-attr]
    good = 0
    for i, j in pairs:
        T = result.intersections[i].cam_T_obj
        gt = frame.targets[j].cam_T_obj.copy()
        gt[:3, :3] = design_intersection_frame(gt[:3, :3], n)
        good += T is not None and adds(T, gt, pts) <= 0.1 * model.diameter_m
    return good


def _design_x(frame: SimFrame, j: int, n: np.ndarray) -> np.ndarray:
    """The DESIGN §3 x bar of target j: of its two bars, the one closer to image x
    projected into the layer."""
    R = frame.targets[j].cam_T_obj[:3, :3]
    ref = np.array([1.0, 0.0, 0.0]) - n[0] * n
    return max((R[:, 0], R[:, 1]), key=lambda a: abs(float(a @ ref)))


@pytest.mark.timeout(60)
def test_the_estimator_covers_the_detected_crossings_of_a_cage_frame() -> None:
    frame = _frame("vertical", 0.0, 3.0, 0)
    result, pairs = _run(frame)
    items = result.intersections
    assert len(items) >= 20 and len(pairs) == len(items)
    from_estimator = [it for it in items if it.pose_info.get("source") == "estimator"]
    assert len(from_estimator) >= 0.95 * len(items)
    # Where the estimator gives none, the plane pose stands in, marked as such.
    for it in items:
        assert it.cam_T_obj is not None
        assert it.pose_info["source"] in ("estimator", "plane")
        assert (it.pose_info["source"] == "plane") == (it.pose_info.get("fallback") == "plane")
    n = np.asarray(result.plane.n)  # type: ignore[union-attr]
    good = 0
    for i, j in pairs:
        if items[i].pose_info["source"] != "estimator":
            continue
        gt = frame.targets[j].cam_T_obj.copy()
        gt[:3, :3] = design_intersection_frame(gt[:3, :3], n)
        good += adds(items[i].cam_T_obj, gt, PTS) <= 0.1 * MODEL.diameter_m  # type: ignore[arg-type]
    assert good >= 0.9 * len(from_estimator)


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("orientation", "incl_deg", "roll_deg"),
    [("vertical", 0.0, 15.0), ("vertical", 0.0, 90.0), ("inclined", 45.0, 15.0)],
)
def test_x_runs_along_the_bar_closer_to_the_image_x_axis(
    orientation: str, incl_deg: float, roll_deg: float
) -> None:
    frame = _frame(orientation, incl_deg, roll_deg, 1)
    result, pairs = _run(frame)
    n = np.asarray(result.plane.n)  # type: ignore[union-attr]
    posed = [(i, j) for i, j in pairs if result.intersections[i].pose_info["source"] == "estimator"]
    assert len(posed) >= 0.9 * len(result.intersections) and len(posed) >= 10
    for i, j in posed:
        R = result.intersections[i].cam_T_obj[:3, :3]  # type: ignore[index]
        assert abs(float(R[:, 0] @ _design_x(frame, j, n))) > 0.95, (i, R[:, 0])
        assert float(R[:, 2] @ n) > 0.95  # z toward the camera, along the layer normal
        np.testing.assert_allclose(np.cross(R[:, 2], R[:, 0]), R[:, 1], atol=1e-6)


def _condition_frame(
    name: str, spec: SceneSpec, distance_m: float, seed: int, scale: float
) -> tuple[SimFrame, float]:
    """One frame of robustness condition `name` (its camera, noise and colour mode) of the
    cage `spec`, seen from `distance_m` at `scale` of the camera's resolution, and the
    target bar diameter (the mean of the two directions)."""
    from drivers.sim.conditions import CONDITIONS, ConditionFrame, ConditionSet, render_condition

    cond = CONDITIONS[name]
    rng = np.random.default_rng(seed)
    pose = site_camera(
        spec, rng, distance_m, np.deg2rad(8.0), np.deg2rad(3.0), np.deg2rad(2.0), (0.03, 0.02)
    )
    cs = ConditionSet(
        name, cond.camera, cond.noise, cond.colour, seed, (ConditionFrame(spec, pose, Lighting()),)
    )
    _, sim = next(iter(render_condition(cs, rng, scale)))
    d = 0.5 * (spec.cage.front.d_horizontal_m + spec.cage.front.d_vertical_m)
    return sim, d


def _cage(d: float, spacing: float) -> SceneSpec:
    lay = LayerSpec(d, d, (spacing,), (spacing,))
    return SceneSpec(cage=CageSpec(front=lay, back=lay, layer_gap_m=0.25))


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("name", "d", "spacing", "distance_m", "scale"),
    [
        ("d435_far", 0.010, 0.15, 1.6, 0.75),  # bars 4 px wide, D435 noise at 1.6 m
        ("tof_512x424", 0.010, 0.15, 1.0, 1.0),  # grey amplitude only, ToF noise, flying pixels
        # 28 mm bars at half resolution read ~16 mm wide and the model snapped to that is
        # too thin; the layer's depth bias is taken out against its mid-plane
        # (`onto_mid_surface`), so the poses still land within 0.1 d.
        ("bars_20_32mm", 0.028, 0.25, 1.1, 0.5),
    ],
)
def test_the_estimator_covers_far_tof_and_thick_bar_frames(
    name: str, d: float, spacing: float, distance_m: float, scale: float
) -> None:
    frame, _ = _condition_frame(name, _cage(d, spacing), distance_m, 7, scale)
    result, pairs = _run(frame)
    assert len(pairs) >= 6, len(pairs)
    posed = [(i, j) for i, j in pairs if result.intersections[i].pose_info["source"] == "estimator"]
    assert len(posed) >= 0.9 * len(pairs), (len(posed), len(pairs))
    good = _within_tenth_d(result, frame, posed, d, d)
    assert good >= 0.9 * len(posed), (good, len(posed))


@pytest.mark.timeout(60)
def test_far_tof_poses_land_on_their_crossings() -> None:
    """A 512 x 424 ToF at 1.4 m (3.8 mm a pixel): the bars are broken lines a pixel or
    two wide, the estimator's fit slides along them and its heights scatter by 2 mm with a
    tail past the 6 mm threshold. Placed on the detector's crossing point and with their
    heights fused with the ridges' reading, 98 % of the poses (estimator or plane) land
    within 0.1 d (131 of 132; the estimator's own positions: 125)."""
    frame, _ = _condition_frame("tof_512x424", _cage(0.010, 0.15), 1.4, 7, 1.0)
    result, pairs = _run(frame)
    assert len(pairs) >= 60, len(pairs)
    good = _within_tenth_d(result, frame, pairs, 0.010, 0.010)
    assert good >= 0.98 * len(pairs), (good, len(pairs))


@pytest.mark.timeout(60)
def test_thin_front_bars_on_thick_back_bars_get_a_model_of_both() -> None:
    """12 mm bars in front of 25 mm ones (a pile cage's hoops on its longitudinal bars,
    here flat): the detector reads which family lies in front and each one's width, the
    pose stage models the crossing as 12 on 25 mm, and every pose lands within 0.1 d."""
    lay = LayerSpec(0.012, 0.025, (0.15,), (0.15,))
    spec = SceneSpec(cage=CageSpec(front=lay, back=lay, layer_gap_m=0.25))
    frame, _ = _condition_frame("d435_far", spec, 0.9, 7, 1.0)
    stage = FuzzyPoseStage()
    perception = Perception(pose_stage=stage)
    result = perception.run(frame.rgbd)
    widths = perception.detector.last_front_back_widths_m  # type: ignore[attr-defined]
    assert widths is not None
    np.testing.assert_allclose(widths, (0.012, 0.025), atol=0.003)
    assert stage.fuzzy.diameters(  # type: ignore[attr-defined]
        BarMeasurement(result.bar_diameter_m, None, 0.012, 9.0, widths)
    ) == (0.012, 0.025)
    pairs = _pairs(result, frame)
    assert len(pairs) >= 20
    assert all(result.intersections[i].pose_info["source"] == "estimator" for i, _ in pairs)
    assert _within_tenth_d(result, frame, pairs, 0.012, 0.025) == len(pairs)


@pytest.mark.timeout(60)
def test_bowed_bars_crossings_are_reported_where_their_poses_are() -> None:
    """bent, tuning seed 103: bars bowed 12-25 mm put crossings up to 9 mm off the layer's
    smooth height model, and the detector's projection of them 5-7 px off at the image's
    sides (5 false and 5 missed at the 5 px match radius). Each crossing's pixel is where
    its pose projects (the heights from the estimator's and the ridges' readings): none
    false, none missed, and the detector's own pixel kept in `pose_info`."""
    from cell.bench.detect import evaluate_frame
    from drivers.sim.conditions import condition_rng, draw_condition, render_condition

    rng = condition_rng("bent", 103)
    cs = draw_condition("bent", 2, rng)
    scene, sim = next(iter(render_condition(cs, rng)))
    result = Perception(pose_stage=FuzzyPoseStage()).run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["tp"] >= 30 and ev["fp"] == 0 and ev["fn"] == 0, ev
    moved = [
        np.hypot(*(np.subtract(it.detection.center_px, it.pose_info["detector_px"])))
        for it in result.intersections
    ]
    assert max(moved) > 3.0  # some crossings did move off the detector's pixel


@pytest.mark.timeout(60)
def test_bars_bowed_apart_put_the_layer_at_their_axes_not_the_back_bars_top() -> None:
    """bent, tuning seed 1482: over the view's few bars, the bows stand the two families
    apart, and the ridges' median gap read 20 mm for 10 mm bars. Read with it, the layer's
    mid-plane lay 5 mm behind the crossings (the back bars' tops), every pose with it, and
    40 deg off the axis 5-6 px off in the image: 10 false and 10 missed of 45. Read with
    the front bars' width where the gap exceeds it by far: none false, none missed, and
    the crossings' heights within 2 mm of their origins in the median."""
    from cell.bench.detect import evaluate_frame
    from cell.bench.robustness import _matched_pairs
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("bent", 1482, 0)
    pipeline = Perception(pose_stage=FuzzyPoseStage())
    result = pipeline.run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["tp"] >= 40 and ev["fp"] == 0 and ev["fn"] == 0, ev
    assert pipeline.detector.last_bars_apart_diameter_m is not None  # type: ignore[attr-defined]
    assert result.layer is not None
    n = result.layer.plane.n
    dz = [
        float((result.intersections[i].cam_T_obj[:3, 3] - tg.cam_T_obj[:3, 3]) @ n)  # type: ignore[index]
        for i, tg in _matched_pairs(result, sim, scene, cs.noise.min_range_m)
    ]
    assert abs(float(np.median(dz))) < 0.002, np.median(dz)
