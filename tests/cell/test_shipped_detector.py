"""The shipped intersection model: YOLO layout through the unchanged `OnnxDetector`, and it
finds the crossings of a viewpoint frame rendered from a stream training never used."""

import json

import numpy as np
import pytest

from perception.detect import SHIPPED_CARD, SHIPPED_MODEL, OnnxDetector, default_detector_name


def test_shipped_model_has_the_yolo_layout_and_a_card() -> None:
    assert SHIPPED_MODEL.stat().st_size <= 5 * 1024 * 1024
    det = OnnxDetector(SHIPPED_MODEL)
    assert (det.input_shape.height, det.input_shape.width) == (640, 640)
    out = det.session.run(None, {det.input_name: np.zeros((1, 3, 640, 640), np.float32)})[0]
    assert out.shape == (1, 5, 6400)
    card = json.loads(SHIPPED_CARD.read_text())
    assert {"data", "command", "training", "validation", "onnxruntime", "default_detector"} <= set(
        card
    )
    assert default_detector_name() == card["default_detector"]["name"]
    # An all-grey input (the letterbox padding) holds no crossing.
    assert det.detect_image(np.full((720, 1280, 3), 114, np.uint8)) == []


@pytest.mark.parametrize("seed", [20261213])
def test_shipped_model_finds_intersections_on_an_unseen_viewpoint_frame(seed: int) -> None:
    from cell.bench.detect import evaluate_frame
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset
    from perception.pipeline import Perception, PerceptionParams

    # default_rng(seed): a bench-style stream; training draws from default_rng([s, 7919, i]).
    rng = np.random.default_rng(seed)
    intr = camera_preset("d435")
    group = preset_groups("viewpoint", 1, rng)[0]
    fs = group.frames[0]
    scene = GroupScenes(group, intr).scene_for(fs)
    frame = render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)
    result = Perception(PerceptionParams(), OnnxDetector(SHIPPED_MODEL)).run(frame.rgbd)
    ev = evaluate_frame(result, frame, scene)
    assert ev["tp"] >= 8
    assert ev["tp"] / (ev["tp"] + ev["fp"]) >= 0.95
    assert ev["tp"] / (ev["tp"] + ev["fn"]) >= 0.95
    assert ev["layer_ok"]
