"""The perception front end on simulated frames: layers, detection, S-order, masks, bad input."""

import numpy as np
import pytest

from cell.bench.detect import evaluate_frame
from drivers.sim.cage import CageSpec, LayerSpec
from drivers.sim.presets import GroupScenes, preset_groups, site_camera
from drivers.sim.render import Lighting, render
from drivers.sim.scene import SceneSpec, build_scene
from perception.camera_presets import camera_preset
from perception.detection_types import Detection
from perception.frames import RGBDFrame
from perception.masks import intersection_masks
from perception.order import boustrophedon_from_grid, s_order_pixel, s_order_plane
from perception.pipeline import Perception, PerceptionParams
from perception.planes import Plane
from rebar_common.errors import FrameError
from rebar_common.se3 import look_at

INTR = camera_preset("d435")


def _sim(preset: str, n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for g in preset_groups(preset, n, rng):
        scenes = GroupScenes(g, INTR)
        for fs in g.frames:
            scene = scenes.scene_for(fs)
            out.append(
                (g.group, scene, render(scene, fs.world_T_cam, INTR, rng, lighting=fs.lighting))
            )
    return out


@pytest.fixture(scope="module")
def viewpoint():
    return _sim("viewpoint", 3, 11)


def test_viewpoint_frames_are_detected_and_ordered(viewpoint):
    pipe = Perception()
    for _, scene, frame in viewpoint:
        result = pipe.run(frame.rgbd)
        ev = evaluate_frame(result, frame, scene)
        assert ev["layer_ok"], "front layer not selected"
        assert ev["fp"] == 0 and ev["fn"] <= 1
        assert ev["tp"] >= 10
        assert np.mean(ev["errors"]) < 3.0
        assert set(result.timings_ms) >= {"layer+detect", "order", "masks"}
        assert len(result.intersections) == len(result.ordering.order)
        assert [i.order for i in result.intersections] == list(range(len(result.intersections)))


def test_histogram_method_finds_the_front_layer(viewpoint):
    pipe = Perception(PerceptionParams(layer_method="histogram"))
    for _, scene, frame in viewpoint:
        ev = evaluate_frame(pipe.run(frame.rgbd), frame, scene)
        assert ev["layer_ok"]
        assert ev["tp"] >= 10 and ev["fp"] == 0


def test_semantic_method_rejects_the_board():
    pipe = Perception()
    for group, scene, frame in _sim("occlusion", 1, 4):
        ev = evaluate_frame(pipe.run(frame.rgbd), frame, scene)
        assert ev["layer_ok"], f"{group}: the board or another plane was taken as the tying layer"
        assert ev["fp"] == 0


def test_six_mm_bars_and_rotated_inclined_grid():
    rng = np.random.default_rng(2)
    lay = LayerSpec(0.006, 0.006, (0.12,), (0.15,))
    spec = SceneSpec(cage=CageSpec(front=lay, back=lay, layer_gap_m=0.2))
    scene = build_scene(spec, np.random.default_rng(3))
    pose = site_camera(
        spec, rng, 0.6, np.deg2rad(25.0), np.deg2rad(8.0), np.deg2rad(35.0), (0.05, 0.0)
    )
    frame = render(scene, pose, INTR, rng, lighting=Lighting())
    result = Perception().run(frame.rgbd)
    ev = evaluate_frame(result, frame, scene)
    assert ev["layer_ok"]
    assert ev["tp"] >= 15 and ev["fp"] == 0 and ev["fn"] == 0
    # The grid is rolled 35 deg in the image: rows still follow the bars.
    assert ev["order_ok"]


def test_no_cage_in_view_gives_an_empty_result_with_a_diagnostic():
    rng = np.random.default_rng(0)
    scene = build_scene(SceneSpec(), np.random.default_rng(0))
    # Look at the ground beside the robot, away from the cage.
    pose = look_at([0.0, 0.0, 1.0], [0.0, 2.0, 0.0], [1.0, 0.0, 0.0])
    frame = render(scene, pose, INTR, rng)
    result = Perception().run(frame.rgbd)
    assert result.intersections == []
    assert any("no cage in view" in d for d in result.diagnostics)


def test_bad_frames():
    empty_color = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    nan = np.full((INTR.height, INTR.width), np.nan, np.float32)
    result = Perception().run(RGBDFrame(empty_color, nan, INTR))
    assert result.intersections == [] and "no valid depth" in result.diagnostics[0]
    zeros = np.zeros((INTR.height, INTR.width), np.float32)
    assert "no valid depth" in Perception().run(RGBDFrame(empty_color, zeros, INTR)).diagnostics[0]
    with pytest.raises(FrameError, match="millimetres"):
        RGBDFrame(empty_color, np.full((INTR.height, INTR.width), 900.0, np.float32), INTR)
    with pytest.raises(FrameError, match="aligned"):
        RGBDFrame(empty_color[:100], zeros, INTR)
    with pytest.raises(FrameError, match="intrinsics are for"):
        RGBDFrame(empty_color, zeros, INTR.scaled(0.5))
    with pytest.raises(FrameError, match="empty"):
        RGBDFrame(empty_color, np.zeros((0, 0), np.float32), INTR)


def test_pixel_s_order_follows_the_paper_rule():
    # Two rows 100 px apart, jittered within 20 px; row 1 left to right, row 2 right to left.
    pts = [(300, 110), (100, 100), (200, 95), (110, 210), (310, 205), (205, 190)]
    o = s_order_pixel(pts, 50.0)
    assert o.order == [1, 2, 0, 4, 5, 3]
    assert o.path_length > 0 and o.unit == "px"


def test_plane_s_order_handles_a_rotated_grid():
    # A 3x4 grid on a plane at 1 m, rotated 40 deg in the image: pixel rows would mix,
    # plane rows do not (rows are along the bar closer to image x).
    plane = Plane.make([0.0, 0.0, -1.0], 1.0)
    ang = np.deg2rad(20.0)
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    pts, rows, cols = [], [], []
    for r in range(3):
        for c in range(4):
            xy = R @ np.array([0.15 * c - 0.2, -0.15 * r + 0.15])
            # Image y grows downward; plane v grows upward.
            pts.append((INTR.cx + INTR.fx * xy[0], INTR.cy - INTR.fy * xy[1]))
            rows.append(r)
            cols.append(c)
    perm = np.random.default_rng(0).permutation(len(pts))
    shuffled = [pts[i] for i in perm]
    o = s_order_plane(shuffled, plane, INTR, spacing_m=0.15)
    got = [int(perm[i]) for i in o.order]
    assert got == boustrophedon_from_grid(rows, cols)
    assert o.path_length == pytest.approx(0.15 * 3 * 3 + 0.15 * 2, rel=1e-6)


def test_masks_keep_the_crossing_component_only():
    img = np.zeros((100, 100, 3), np.uint8)
    layer = np.zeros((100, 100), bool)
    img[45:55, 10:90] = 150  # horizontal bar
    img[10:90, 45:55] = 150  # vertical bar
    img[5:12, 80:95] = 150  # a blob not connected to the crossing
    layer[img[:, :, 0] > 0] = True
    det = Detection(box_xywh=(5.0, 5.0, 90.0, 90.0), score=1.0, center_px=(50.0, 50.0))
    (m,) = intersection_masks(img, layer, [det], block_px=21, c=5.0)
    full = m.full(100, 100)
    assert full[50, 50] and full[50, 15] and full[15, 50]
    assert not full[8, 85], "an unconnected blob must not join the mask"
    assert not full[20, 20], "the removed background must stay background"


def test_a_crossing_broken_into_specks_takes_the_layer_mask_in_its_box():
    """A far crossing: two bars one pixel wide, broken every other pixel (flying edge
    pixels), so the component under the centre is a speck. Under `min_px` the mask is the
    layer mask in the box; without the floor it stays the speck."""
    img = np.zeros((60, 60, 3), np.uint8)
    layer = np.zeros((60, 60), bool)
    layer[30, 10:50:2] = True
    layer[10:50:2, 30] = True
    img[layer] = 120
    det = Detection(box_xywh=(8.0, 8.0, 44.0, 44.0), score=1.0, center_px=(30.0, 30.0))
    (speck,) = intersection_masks(img, layer, [det], block_px=21, c=5.0)
    assert speck.pixel_count < 12
    (m,) = intersection_masks(img, layer, [det], block_px=21, c=5.0, min_px=12)
    np.testing.assert_array_equal(m.full(60, 60), layer)


def test_pose_stage_fills_cam_T_obj(viewpoint):
    from perception.detection_metrics import match_centres

    pipe = Perception.with_poses()
    _, _, frame = viewpoint[0]
    result = pipe.run(frame.rgbd)
    posed = [i for i in result.intersections if i.cam_T_obj is not None]
    assert len(posed) >= 0.5 * len(result.intersections) and "pose" in result.timings_ms
    m = match_centres(
        [i.detection.center_px for i in posed], [t.center_px for t in frame.targets], 8.0
    )
    t_err = [
        np.linalg.norm(posed[i].cam_T_obj[:3, 3] - frame.targets[j].cam_T_obj[:3, 3])
        for i, j in m.pairs
    ]
    assert np.median(t_err) < 0.004
    for i, _ in m.pairs:
        R = posed[i].cam_T_obj[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert R[2, 2] < 0  # z toward the camera
    records = result.to_json()["intersections"]
    assert any(r["cam_T_obj"] is not None and r["pose"]["ok"] for r in records)


class _BoxesOnly:
    """A detector that reports boxes and nothing about the bars, as a YOLO model does:
    the grid detector's boxes, without its bar measurements."""

    name = "boxes_only"

    def __init__(self) -> None:
        from perception.grid_detector import GridDetector

        self._grid = GridDetector()

    def detect(self, top):
        return self._grid.detect(top)


def test_bars_are_measured_for_a_detector_that_reports_boxes_only(viewpoint):
    # Docking keypoints, the plane S-order and the pose model need the bar diameter and
    # spacing; a box detector gives neither, so the pipeline measures them from the layer.
    for _, scene, frame in viewpoint:
        grid = Perception().run(frame.rgbd)
        boxes = Perception(detector=_BoxesOnly())
        result = boxes.run(frame.rgbd)
        front = scene.spec.cage.front
        gt_d = 0.5 * (front.d_horizontal_m + front.d_vertical_m)
        assert result.bar_diameter_m == pytest.approx(grid.bar_diameter_m)
        assert result.bar_diameter_m == pytest.approx(gt_d, abs=0.003)
        assert result.bar_spacing_m == pytest.approx(grid.bar_spacing_m)
        assert boxes.last_bar_diameter_m == result.bar_diameter_m
        assert "bars" in result.timings_ms
