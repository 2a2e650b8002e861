"""The pose stage of the pipeline: a 6-DoF `cam_T_obj` for every perceived intersection.

Each intersection's adaptive-threshold mask, the frame and the tying-layer plane go to the
fuzzy-oriented estimator (paper 000 §3.3) with a procedural intersection model. The bar
diameter comes from the job or the cell config when known; otherwise from the detector's
estimate, snapped to the standard rebar sizes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from perception.frames import RGBDFrame
from perception.layers import TopLayer
from perception.models import intersection_model
from perception.pose import FuzzyOrientedEstimator, PoseConfig

#: Nominal rebar diameters (m) that estimates are snapped to.
STANDARD_DIAMETERS_M = (0.006, 0.008, 0.010, 0.012, 0.014, 0.016, 0.020, 0.025)
#: The grid detector's bar width comes from profile peaks on a 2 mm occupancy grid closed by
#: one cell, which widens bars by about 2 mm (measured on the simulator presets).
WIDTH_ESTIMATE_BIAS_M = 0.002


def snap_diameter(estimate_m: float) -> float:
    """The standard diameter nearest to a bar-width estimate corrected for its bias."""
    d = estimate_m - WIDTH_ESTIMATE_BIAS_M
    return min(STANDARD_DIAMETERS_M, key=lambda s: abs(s - d))


class IntersectionPoseStage:
    """Callable pose stage for `perception.pipeline.Perception(pose_stage=...)`.

    bar_diameter_m: the cage's bar diameter when known (equal in both directions: the
    model is then symmetric under the swap of front and back bar, so which bar lies in
    front does not change the canonical pose); None uses `diameter_source()`.
    """

    def __init__(
        self,
        bar_diameter_m: float | None = None,
        diameter_source: Callable[[], float | None] | None = None,
        config: PoseConfig | None = None,
    ) -> None:
        self.bar_diameter_m = bar_diameter_m
        self.diameter_source = diameter_source
        self.config = config or PoseConfig()
        self._estimators: dict[float, FuzzyOrientedEstimator] = {}

    def estimator(self, diameter_m: float) -> FuzzyOrientedEstimator:
        key = round(diameter_m, 4)
        if key not in self._estimators:
            model = intersection_model(key, key, x_front=True)
            self._estimators[key] = FuzzyOrientedEstimator(model, self.config)
        return self._estimators[key]

    def diameter(self) -> float:
        if self.bar_diameter_m is not None:
            return self.bar_diameter_m
        est = self.diameter_source() if self.diameter_source is not None else None
        return snap_diameter(est) if est is not None else 0.010

    def __call__(self, frame: RGBDFrame, top: TopLayer, items: list[Any]) -> None:
        est = self.estimator(self.diameter())
        h, w = frame.shape
        for item in items:
            mask = item.mask.full(h, w)
            if not mask.any():
                item.pose_info = {"ok": False, "reason": "empty mask"}
                continue
            pose = est.estimate(frame, mask, top.plane)
            item.pose_info = {
                "ok": pose.ok,
                "reason": pose.reason,
                "score": pose.score,
                "n_hypotheses": pose.n_hypotheses,
                "ms": pose.ms,
            }
            item.cam_T_obj = np.asarray(pose.cam_T_obj, dtype=np.float64) if pose.ok else None
