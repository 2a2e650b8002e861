"""What an intersection detector returns, in original-image pixels."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Detection:
    """One detected intersection.

    box_xywh: top-left x, y and width, height in pixels of the original image.
    center_px: (u, v) of the crossing (not necessarily the box centre for a grid detector).
    score: confidence in [0, 1].
    class_id: the model's class index (0 for a single-class model and `GridDetector`).
    ridge_mid_cam: the crossing's origin (camera frame, m) at the height its two bars'
    ridges read there (`GridDetector`: the midpoint of the bars' common perpendicular,
    the mean of the ridges less half the layer's ridge gap: `_crossing_mid_readings`),
    None where they were not read or the detector reads no depth. A second measurement
    of the crossing's height, independent of the pose estimator's fit.
    """

    box_xywh: tuple[float, float, float, float]
    score: float
    center_px: tuple[float, float]
    class_id: int = 0
    ridge_mid_cam: tuple[float, float, float] | None = None

    def to_json(self) -> dict[str, object]:
        return {
            "box_xywh": list(self.box_xywh),
            "score": self.score,
            "center_px": list(self.center_px),
            "class_id": self.class_id,
        }
