"""Intersection detectors: one protocol, a YOLO-format ONNX model and a geometric one.

Every detector returns `Detection`s in original-image pixels. `GridDetector` lives in
`perception.grid_detector`; `OnnxDetector` runs an ultralytics-exported YOLO model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol, cast

import cv2
import numpy as np
import numpy.typing as npt

from perception.detection_types import Detection
from perception.frames import ImageShape
from perception.grid_detector import GridDetector, GridParams
from perception.layers import TopLayer
from rebar_common.errors import InputError, PerceptionError

__all__ = [
    "SHIPPED_CARD",
    "SHIPPED_MODEL",
    "Detection",
    "Detector",
    "GridDetector",
    "GridParams",
    "Letterbox",
    "OnnxDetector",
    "OnnxModelError",
    "default_detector",
    "default_detector_name",
    "letterbox",
]

#: The intersection model shipped with the package and its model card (docs/detector.md).
SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "intersections.onnx"
SHIPPED_CARD = SHIPPED_MODEL.with_suffix(".json")


class Detector(Protocol):
    name: str

    def detect(self, top: TopLayer) -> list[Detection]: ...


class OnnxModelError(InputError):
    """The ONNX file is missing, unreadable, or its input/output layout is not YOLO's."""

    code = "bad_model"


class Letterbox(NamedTuple):
    """How an image was fitted into the network input: scale, then padding (pixels)."""

    scale: float
    pad_left: int
    pad_top: int
    input_shape: ImageShape  # network input (height, width)
    image_shape: ImageShape  # original image (height, width)


def letterbox(
    image: npt.NDArray[np.uint8], input_shape: ImageShape, pad_value: int = 114
) -> tuple[npt.NDArray[np.uint8], Letterbox]:
    """Resize keeping the aspect ratio, pad with grey to `input_shape` (as ultralytics does).

    Shapes are (height, width) throughout: swapping them is the classic YOLO ONNX bug.
    """
    img_shape = ImageShape(height=image.shape[0], width=image.shape[1])
    scale = min(input_shape.height / img_shape.height, input_shape.width / img_shape.width)
    new_w = round(img_shape.width * scale)
    new_h = round(img_shape.height * scale)
    pad_w, pad_h = input_shape.width - new_w, input_shape.height - new_h
    left, top = round(pad_w / 2 - 0.1), round(pad_h / 2 - 0.1)
    resized = (
        cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        if (new_w, new_h) != (img_shape.width, img_shape.height)
        else image
    )
    out = cv2.copyMakeBorder(
        resized, top, pad_h - top, left, pad_w - left, cv2.BORDER_CONSTANT, value=(pad_value,) * 3
    )
    # OpenCV keeps the dtype: uint8 in, uint8 out (its stubs only say MatLike).
    return cast(npt.NDArray[np.uint8], out), Letterbox(scale, left, top, input_shape, img_shape)


@dataclass(frozen=True)
class OnnxParams:
    """`classes`: the class ids to keep (None: all). As ultralytics does, each box takes its
    best class, then boxes of other classes are dropped; NMS is per class."""

    conf_threshold: float = 0.25
    iou_threshold: float = 0.45
    default_input: ImageShape = ImageShape(640, 640)  # noqa: RUF009 (immutable)  used when the input is dynamic
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    classes: tuple[int, ...] | None = None


def _output_layout_problem(shape: list[Any]) -> str | None:
    """Why an output shape is not the raw YOLO layout 1 x (4 + nc) x N, or None when it is
    (or may be: symbolic dimensions are checked again on the first run)."""
    if len(shape) != 3:
        return f"has shape {shape}, expected [1, 4 + classes, boxes]"
    b, a, n = (d if isinstance(d, int) else None for d in shape)
    layout = "x".join(str(d) for d in shape)
    if b is not None and b != 1:
        return f"has shape {shape} ({layout}): expected batch 1, [1, 4 + classes, boxes]"
    if a is not None and n is not None and a > n:
        if n in (6, 7):
            return (
                f"is {layout}, which looks like an ultralytics export with nms=True (boxes "
                "already suppressed, one row per box: x1, y1, x2, y2, score, class); export "
                "with nms=False so the output is 1 x (4 + classes) x boxes"
            )
        if n >= 5:
            return (
                f"is {layout}, which looks transposed (one row per box: 1 x boxes x (4 + "
                "classes), or YOLOv5's 1 x boxes x (5 + classes) with objectness); expected "
                "1 x (4 + classes) x boxes as ultralytics YOLOv8/11 exports"
            )
    if a is not None and a < 5:
        return f"has shape {shape} ({layout}), expected [1, 4 + classes, boxes]"
    return None


class OnnxDetector:
    """A YOLO-format ONNX detector (ultralytics `export format=onnx` layout).

    Input: 1x3xHxW float32 RGB in [0, 1], letterboxed with grey (114) padding.
    Output: 1x(4+nc)xN with rows cx, cy, w, h (input pixels) then class scores.
    Providers are tried in order; unavailable ones (CUDA, TensorRT) are skipped.
    """

    name = "onnx"

    def __init__(self, model_path: str | Path, params: OnnxParams | None = None) -> None:
        import onnxruntime as ort

        self.params = params or OnnxParams()
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise OnnxModelError(f"ONNX model {str(self.model_path)!r} does not exist")
        available = set(ort.get_available_providers())
        providers = [p for p in self.params.providers if p in available] or ["CPUExecutionProvider"]
        try:
            self.session = ort.InferenceSession(str(self.model_path), providers=providers)
        except Exception as err:  # onnxruntime raises its own exception types
            raise OnnxModelError(
                f"ONNX model {str(self.model_path)!r} could not be loaded: {err}"
            ) from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 1:
            raise OnnxModelError(
                f"ONNX model {self.model_path.name}: expected 1 input and >= 1 output, got {len(inputs)} and {len(outputs)}"
            )
        shape = list(inputs[0].shape)
        if (
            len(shape) != 4
            or shape[1] not in (3, "3")
            or (isinstance(shape[0], int) and shape[0] != 1)
        ):
            raise OnnxModelError(
                f"ONNX model {self.model_path.name}: input {inputs[0].name!r} has shape {shape}, expected [1, 3, height, width]"
            )
        h = shape[2] if isinstance(shape[2], int) else self.params.default_input.height
        w = shape[3] if isinstance(shape[3], int) else self.params.default_input.width
        self.input_name = inputs[0].name
        self.input_shape = ImageShape(height=int(h), width=int(w))
        self.output_name = outputs[0].name
        out_shape = list(outputs[0].shape)
        #: Number of classes: from the output shape, or from the first run if it is dynamic.
        self.num_classes: int | None = None
        self._check_output(out_shape)

    def _check_output(self, shape: list[Any]) -> None:
        problem = _output_layout_problem(shape)
        if problem is not None:
            raise OnnxModelError(
                f"ONNX model {self.model_path.name}: output {self.output_name!r} {problem}"
            )
        if isinstance(shape[1], int):
            self.num_classes = shape[1] - 4
            wanted = self.params.classes
            if wanted is not None:
                bad = [c for c in wanted if not 0 <= c < self.num_classes]
                if bad or not wanted:
                    raise OnnxModelError(
                        f"OnnxParams.classes={wanted!r}: ONNX model {self.model_path.name} "
                        f"has {self.num_classes} classes (ids 0-{self.num_classes - 1})"
                    )

    def detect(self, top: TopLayer) -> list[Detection]:
        return self.detect_image(top.image)

    def detect_image(self, image_rgb: npt.NDArray[np.uint8]) -> list[Detection]:
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
            raise InputError(
                f"detector image has shape {image_rgb.shape} and dtype {image_rgb.dtype}: expected (height, width, 3) uint8 RGB"
            )
        boxed, lb = letterbox(image_rgb, self.input_shape)
        x = np.ascontiguousarray(boxed.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(
            255.0
        )
        out: Any = self.session.run(None, {self.input_name: x})[0]
        return self.decode(np.asarray(out), lb)

    def decode(self, output: npt.NDArray[np.floating[Any]], lb: Letterbox) -> list[Detection]:
        """Boxes from a 1x(4+nc)xN output, per-class NMS, mapped back through the letterbox.

        Each box takes its best class (its score is that class's); `OnnxParams.classes`
        then keeps only the wanted classes."""
        if output.ndim != 3:
            raise PerceptionError(
                f"ONNX model {self.model_path.name} produced output of shape {list(output.shape)}, expected [1, 4 + classes, boxes]"
            )
        if self.num_classes != output.shape[1] - 4:
            self._check_output([int(d) for d in output.shape])
        pred = output[0].T  # (N, 4 + nc)
        class_ids = pred[:, 4:].argmax(axis=1)
        scores = pred[np.arange(len(pred)), 4 + class_ids]
        keep = scores >= self.params.conf_threshold
        if self.params.classes is not None:
            keep &= np.isin(class_ids, self.params.classes)
        pred, scores, class_ids = pred[keep], scores[keep], class_ids[keep]
        if len(pred) == 0:
            return []
        cx = (pred[:, 0] - lb.pad_left) / lb.scale
        cy = (pred[:, 1] - lb.pad_top) / lb.scale
        w = pred[:, 2] / lb.scale
        h = pred[:, 3] / lb.scale
        x0 = np.clip(cx - w / 2, 0, lb.image_shape.width)
        y0 = np.clip(cy - h / 2, 0, lb.image_shape.height)
        x1 = np.clip(cx + w / 2, 0, lb.image_shape.width)
        y1 = np.clip(cy + h / 2, 0, lb.image_shape.height)
        boxes = [
            [float(a), float(b), float(c - a), float(d - b)]
            for a, b, c, d in zip(x0, y0, x1, y1, strict=True)
        ]
        idx = cv2.dnn.NMSBoxesBatched(
            boxes,
            [float(s) for s in scores],
            [int(c) for c in class_ids],
            self.params.conf_threshold,
            self.params.iou_threshold,
        )
        out = []
        for i in np.asarray(idx, dtype=int).reshape(-1):
            bx, by, bw, bh = boxes[i]
            out.append(
                Detection(
                    box_xywh=(bx, by, bw, bh),
                    score=float(scores[i]),
                    center_px=(bx + bw / 2, by + bh / 2),
                    class_id=int(class_ids[i]),
                )
            )
        return out


def default_detector_name(card_path: Path = SHIPPED_CARD, model_path: Path = SHIPPED_MODEL) -> str:
    """'onnx' or 'grid': the detector the model card's bench measurement chose.

    The one place that decides the cell's default detector. `GridDetector` whenever the
    model or its card is missing or unreadable, so a stripped install still perceives.
    """
    if not model_path.is_file() or not card_path.is_file():
        return "grid"
    try:
        card = json.loads(card_path.read_text())
        name = card.get("default_detector", {}).get("name")
    except (OSError, ValueError, AttributeError):
        return "grid"
    return "onnx" if name == "onnx" else "grid"


def default_detector() -> Detector:
    """The default detector instance (see `default_detector_name`)."""
    if default_detector_name() == "onnx":
        return OnnxDetector(SHIPPED_MODEL)
    return GridDetector()
