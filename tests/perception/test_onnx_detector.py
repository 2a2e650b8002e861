"""OnnxDetector: letterbox and decode maths checked exactly with small real ONNX models."""

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from perception.detect import OnnxDetector, OnnxModelError, letterbox
from perception.frames import ImageShape


def _model(
    path: Path,
    boxes_letterboxed: np.ndarray,
    input_shape=(1, 3, 640, 640),
    n_classes: int = 1,
    output_shape: tuple | None = None,
) -> Path:
    """A model whose output is a fixed 1x(4+nc)xN tensor (plus 0 x the input, so the graph
    really consumes the image)."""
    out = boxes_letterboxed.astype(np.float32)
    shape = output_shape or out.shape
    const = helper.make_node(
        "Constant",
        [],
        ["boxes"],
        value=helper.make_tensor("v", TensorProto.FLOAT, out.shape, out.reshape(-1).tolist()),
    )
    mean = helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0)
    zero = helper.make_node(
        "Constant", [], ["zero"], value=helper.make_tensor("z", TensorProto.FLOAT, [], [0.0])
    )
    mul = helper.make_node("Mul", ["m", "zero"], ["mz"])
    add = helper.make_node("Add", ["boxes", "mz"], ["output0"])
    graph = helper.make_graph(
        [const, mean, zero, mul, add],
        "fixed_boxes",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, list(input_shape))],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(shape))],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_letterbox_keeps_height_and_width_apart():
    img = np.zeros((720, 1280, 3), np.uint8)
    boxed, lb = letterbox(img, ImageShape(height=640, width=640))
    assert boxed.shape == (640, 640, 3)
    assert lb.scale == pytest.approx(0.5)
    assert (lb.pad_left, lb.pad_top) == (0, 140)
    assert (boxed[:140] == 114).all() and (boxed[500:] == 114).all()
    tall = np.zeros((800, 400, 3), np.uint8)
    boxed, lb = letterbox(tall, ImageShape(height=480, width=640))
    assert boxed.shape == (480, 640, 3)
    assert lb.scale == pytest.approx(0.6) and (lb.pad_left, lb.pad_top) == (200, 0)


def test_decode_maps_boxes_back_through_the_letterbox(tmp_path):
    # Two boxes in 640x640 letterbox pixels for a 1280x720 image (scale 0.5, top pad 140),
    # plus one below the confidence threshold and one duplicate that NMS removes.
    cols = np.array(
        [
            # cx, cy, w, h, score
            [100.0, 240.0, 20.0, 30.0, 0.9],
            [500.0, 400.0, 40.0, 40.0, 0.8],
            [300.0, 300.0, 10.0, 10.0, 0.1],
            [501.0, 401.0, 40.0, 40.0, 0.7],
        ]
    ).T[None]
    det = OnnxDetector(_model(tmp_path / "m.onnx", cols))
    img = np.zeros((720, 1280, 3), np.uint8)
    out = sorted(det.detect_image(img), key=lambda d: -d.score)
    assert len(out) == 2
    a, b = out
    # x = (cx - pad_left)/scale - w/(2 scale); y likewise with pad_top.
    np.testing.assert_allclose(a.box_xywh, [180.0, 170.0, 40.0, 60.0], atol=1e-4)
    np.testing.assert_allclose(a.center_px, [200.0, 200.0], atol=1e-4)
    np.testing.assert_allclose(b.box_xywh, [960.0, 480.0, 80.0, 80.0], atol=1e-4)
    assert a.score == pytest.approx(0.9)


def test_multiclass_and_dynamic_input(tmp_path):
    cols = np.array([[320.0, 320.0, 64.0, 32.0, 0.2, 0.95]]).T[None]  # 2 classes
    det = OnnxDetector(_model(tmp_path / "d.onnx", cols, input_shape=(1, 3, "h", "w"), n_classes=2))
    assert det.input_shape == ImageShape(640, 640)
    out = det.detect_image(np.zeros((480, 640, 3), np.uint8))  # scale 1, top pad 80
    assert len(out) == 1
    np.testing.assert_allclose(out[0].box_xywh, [288.0, 224.0, 64.0, 32.0], atol=1e-4)
    assert out[0].score == pytest.approx(0.95)


def test_bad_models_name_the_model_and_shape(tmp_path):
    cols = np.zeros((1, 5, 3))
    with pytest.raises(OnnxModelError, match=r"bad_in.onnx.*\[1, 1, 640, 640\]"):
        OnnxDetector(_model(tmp_path / "bad_in.onnx", cols, input_shape=(1, 1, 640, 640)))
    with pytest.raises(OnnxModelError, match=r"bad_out.onnx.*\[1, 3\]"):
        OnnxDetector(_model(tmp_path / "bad_out.onnx", np.zeros((1, 3)), output_shape=(1, 3)))
    with pytest.raises(OnnxModelError, match="does not exist"):
        OnnxDetector(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(OnnxModelError, match="could not be loaded"):
        OnnxDetector(tmp_path / "junk.onnx")
    det = OnnxDetector(_model(tmp_path / "ok.onnx", np.zeros((1, 5, 2))))
    with pytest.raises(ValueError, match="uint8"):
        det.detect_image(np.zeros((10, 10, 3), np.float32))


@pytest.mark.parametrize(
    "shape, says",
    [
        ((1, 300, 6), r"1x300x6.*nms=True.*nms=False"),  # ultralytics end-to-end / nms=True
        ((1, 100, 7), r"1x100x7.*nms=True"),
        ((1, 8400, 5), r"1x8400x5.*transposed"),  # 1xNx(4+nc) (or YOLOv5's 1xNx(5+nc))
    ],
)
def test_other_output_layouts_are_refused_by_name(tmp_path, shape, says):
    with pytest.raises(OnnxModelError, match=says) as info:
        OnnxDetector(_model(tmp_path / "x.onnx", np.zeros(shape)))
    assert "x.onnx" in str(info.value)


def test_dynamic_output_layout_is_checked_on_the_first_run(tmp_path):
    # Declared symbolic; onnxruntime may infer the static shape (refused at load) or not
    # (refused on the first run): either way the layout is named.
    path = _model(tmp_path / "dyn.onnx", np.zeros((1, 300, 6)), output_shape=("b", "r", "c"))
    with pytest.raises(OnnxModelError, match=r"dyn.onnx.*1x300x6.*nms=True"):
        OnnxDetector(path).detect_image(np.zeros((64, 64, 3), np.uint8))
    from perception.detect import Letterbox

    ok = OnnxDetector(_model(tmp_path / "ok.onnx", np.zeros((1, 5, 2))))
    lb = Letterbox(1.0, 0, 0, ImageShape(640, 640), ImageShape(640, 640))
    with pytest.raises(OnnxModelError, match=r"ok.onnx.*1x300x6.*nms=True"):
        ok.decode(np.zeros((1, 300, 6), np.float32), lb)  # what a dynamic model may return


def _three_class_model(tmp_path: Path) -> Path:
    cols = np.array(
        [
            # cx, cy, w, h, class 0, class 1, class 2
            [100.0, 100.0, 40.0, 40.0, 0.9, 0.1, 0.0],  # class 0
            [102.0, 101.0, 40.0, 40.0, 0.1, 0.8, 0.0],  # class 1 on top of it: kept
            [103.0, 102.0, 40.0, 40.0, 0.7, 0.0, 0.0],  # class 0 duplicate: suppressed
            [400.0, 400.0, 40.0, 40.0, 0.0, 0.2, 0.6],  # class 2
        ]
    ).T[None]
    return _model(tmp_path / "three.onnx", cols, n_classes=3)


def test_class_id_is_kept_and_nms_is_per_class(tmp_path):
    from perception.detect import OnnxParams

    img = np.zeros((640, 640, 3), np.uint8)
    det = OnnxDetector(_three_class_model(tmp_path))
    assert det.num_classes == 3
    out = sorted(det.detect_image(img), key=lambda d: -d.score)
    assert [(d.class_id, round(d.score, 3)) for d in out] == [(0, 0.9), (1, 0.8), (2, 0.6)]
    assert out[1].to_json()["class_id"] == 1
    only1 = OnnxDetector(_three_class_model(tmp_path), OnnxParams(classes=(1,)))
    assert [(d.class_id, round(d.score, 3)) for d in only1.detect_image(img)] == [(1, 0.8)]
    some = OnnxDetector(_three_class_model(tmp_path), OnnxParams(classes=(0, 2)))
    assert sorted(d.class_id for d in some.detect_image(img)) == [0, 2]
    with pytest.raises(OnnxModelError, match=r"classes.*5.*3 classes"):
        OnnxDetector(_three_class_model(tmp_path), OnnxParams(classes=(5,)))
