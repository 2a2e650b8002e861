"""One RGB-D frame in, the ordered intersections of the tying layer out.

`Perception.run(frame)`: tying layer (histogram or semantic) -> detections -> S-order ->
masks, with per-stage timings and diagnostics. A frame with no cage in view gives an empty
result with a diagnostic, not an exception. 6-DoF poses (`cam_T_obj`) are filled in by the
pose stage when one is attached (`perception.pose.stages`); it gets the bar measurement of
the frame's tying layer (`BarMeasurement`) as an argument.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from perception.detect import Detector, GridDetector
from perception.detection_types import Detection
from perception.frames import CameraIntrinsics, RGBDFrame
from perception.layer_evidence import EvidenceParams
from perception.layers import (
    LayerParams,
    LayerSearch,
    TopLayer,
    segment_histogram,
    segment_semantic,
    strip_in_front,
    two_families,
)
from perception.masks import IntersectionMask, intersection_masks
from perception.near_occluders import UnmeasuredBand, bands_in_front, is_lone_band
from perception.order import Ordering, s_order_pixel, s_order_plane
from perception.planes import Plane


@dataclass(frozen=True)
class PerceptionParams:
    layer_method: Literal["histogram", "semantic"] = "semantic"
    order_method: Literal["plane", "pixel"] = "plane"
    row_threshold_px: float = 50.0
    mask_block_px: int = 21
    mask_c: float = 5.0
    #: A crossing's mask component under this many pixels is replaced by the layer mask in
    #: its box (`intersection_masks`): the pose stage needs a dozen depth points.
    mask_min_px: int = 12
    layer: LayerParams = field(default_factory=LayerParams)
    seed: int = 0  # RANSAC draws: every frame starts from this seed, so results are repeatable
    #: A layer seen more obliquely than this (the angle between its normal and the viewing
    #: rays through the crossings) is not tied: the tool cannot reach a crossing square-on
    #: and the depth on the bars is mostly grazing-angle noise (issue 16's bad-input list).
    max_obliquity_deg: float = 60.0
    #: Refuse a layer with bands of invalid depth across the view in front of it (bars
    #: nearer than the camera's minimum range: `perception.near_occluders`).
    check_unmeasured_bars: bool = True


@dataclass
class PerceivedIntersection:
    order: int
    detection: Detection
    mask: IntersectionMask
    point_cam: npt.NDArray[np.float64]  # the crossing's ray on the layer plane, camera frame
    cam_T_obj: npt.NDArray[np.float64] | None = None
    pose_info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "order": self.order,
            "box_xywh": [float(v) for v in self.detection.box_xywh],
            "score": float(self.detection.score),
            "center_px": [float(v) for v in self.detection.center_px],
            "cam_T_obj": None if self.cam_T_obj is None else self.cam_T_obj.tolist(),
            "pose": dict(self.pose_info) if self.pose_info else None,
        }


@dataclass
class PerceptionResult:
    plane: Plane | None
    intersections: list[PerceivedIntersection]
    timings_ms: dict[str, float]
    diagnostics: list[str]
    layer: TopLayer | None = None
    ordering: Ordering | None = None
    bar_diameter_m: float | None = None
    bar_spacing_m: float | None = None
    #: The layer choice: every candidate plane with its grid evidence (semantic method).
    layer_search: LayerSearch | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "plane": None if self.plane is None else self.plane.to_json(),
            "intersections": [i.to_json() for i in self.intersections],
            "timings_ms": dict(self.timings_ms),
            "diagnostics": list(self.diagnostics),
            "path_length": None
            if self.ordering is None
            else {"value": self.ordering.path_length, "unit": self.ordering.unit},
            "bar_diameter_m": self.bar_diameter_m,
            "layer_candidates": None
            if self.layer_search is None
            else {
                "chosen": self.layer_search.chosen,
                "candidates": [c.to_json() for c in self.layer_search.scored],
            },
        }


def _layer_choice_lines(search: LayerSearch) -> list[str]:
    """Why the tying layer won: one line per scored candidate, the winner marked."""
    lines = []
    for i, c in enumerate(search.scored):
        mark = "tying layer" if i == search.chosen else "candidate"
        lines.append(
            f"{mark} {i} at {c.distance_m:.2f} m ({c.points} points): {c.evidence.summary()}"
        )
    return lines


@dataclass(frozen=True)
class BarMeasurement:
    """The bars of a frame's tying layer as the pipeline measured them (m): diameter (the
    mean of the two directions) and the smallest spacing; None where not measured."""

    diameter_m: float | None = None
    spacing_m: float | None = None
    #: The front bars' diameter read in depth (`GridDetector.last_ridge_diameter_m`), and
    #: how many pixels wide the bars are in the image (the smaller of the two diameters at
    #: the layer's median distance); None where not measured.
    ridge_diameter_m: float | None = None
    width_px: float | None = None
    #: The front and the back family's bar widths (m) where the detector read which
    #: family lies in front (`GridDetector.last_front_back_widths_m`), else None.
    front_back_widths_m: tuple[float, float] | None = None


#: A pose stage fills `cam_T_obj` and `pose_info` of the items, given the frame, the tying
#: layer and the bar measurement of that layer.
PoseStage = Callable[[RGBDFrame, TopLayer, list[PerceivedIntersection], BarMeasurement], None]


class Perception:
    """The perception front end; optionally with a pose stage that fills `cam_T_obj`."""

    def __init__(
        self,
        params: PerceptionParams | None = None,
        detector: Detector | None = None,
        pose_stage: PoseStage | None = None,
    ) -> None:
        self.params = params or PerceptionParams()
        self.detector: Detector = detector if detector is not None else GridDetector()
        self.pose_stage = pose_stage
        # Measures the bars for detectors that do not (see `run`).
        self._bar_probe = GridDetector()
        #: The bar diameter of the last frame's tying layer (m); the pose stage gets it
        #: (with the spacing) as its `BarMeasurement` argument.
        self.last_bar_diameter_m: float | None = None

    @classmethod
    def with_poses(
        cls,
        params: PerceptionParams | None = None,
        detector: Detector | None = None,
        bar_diameter_m: float | None = None,
    ) -> Perception:
        """The front end plus the cell's pose stage (`FuzzyPoseStage`: paper 000 §3.3's
        fuzzy-oriented estimator, the plane pose where it gives none, marked
        `pose_info["source"] == "plane"`)."""
        from perception.pose.stages import FuzzyPoseStage

        return cls(params, detector, FuzzyPoseStage(bar_diameter_m))

    def run(self, frame: RGBDFrame, rng: np.random.Generator | None = None) -> PerceptionResult:
        p = self.params
        rng = rng if rng is not None else np.random.default_rng(p.seed)
        timings: dict[str, float] = {}
        diagnostics: list[str] = []
        t0 = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t0
            now = time.perf_counter()
            timings[name] = (now - t0) * 1e3
            t0 = now

        if frame.valid_fraction < 0.01:
            diagnostics.append(
                f"no valid depth: only {frame.valid_fraction:.1%} of the pixels have depth"
            )
            return PerceptionResult(None, [], timings, diagnostics)
        search = LayerSearch()
        if p.layer_method == "semantic":
            found = segment_semantic(frame, self.detector, rng, p.layer, search)
            lap("layer+detect")
            diagnostics += _layer_choice_lines(search)
            if found is None:
                diagnostics.insert(
                    0,
                    search.refusal or _no_grid_line(search),
                )
                diagnostics += search.notes
                return PerceptionResult(None, [], timings, diagnostics, layer_search=search)
            top, dets = found
        else:
            top_or_none = segment_histogram(frame, rng, p.layer, search)
            lap("layer")
            if top_or_none is None:
                diagnostics.append("no cage in view: no dense layer in the depth histogram")
                diagnostics += search.notes
                return PerceptionResult(None, [], timings, diagnostics)
            top = top_or_none
            dets = self.detector.detect(top)
            lap("detect")
        if isinstance(self.detector, GridDetector):
            # The grid detector measured the bars while it found the crossings.
            bar_d = self.detector.last_bar_diameter_m
            spacing = self.detector.last_spacing_m
        else:
            # A detector that reports boxes only (a YOLO model): docking keypoints, the
            # plane S-order and the pose model still need the bars' diameter and spacing.
            bar_d, spacing = self._bar_probe.measure_bars(top)
            lap("bars")
        self.last_bar_diameter_m = bar_d
        if not dets:
            diagnostics.append("no intersections detected on the tying layer")
            return PerceptionResult(
                top.plane, [], timings, diagnostics, top, None, bar_d, spacing, search
            )

        if p.check_unmeasured_bars:
            bar_sets = getattr(self.detector, "last_bar_sets", ())
            # A band across a flat layer's bars is clutter, not an outer layer, only where
            # no cage's bars show between the camera and the layer: behind a column cage's
            # near strips (its far side read as a grid) any band may be that cage's. On a
            # curved layer a straight band casts to a curve, not a bar's direction, so
            # every band counts there. (A band across the bars is never the layer's own
            # bar, which runs along one.)
            across: list[UnmeasuredBand] = []
            in_front = bands_in_front(
                frame,
                top.layer_surface,
                top.points_cam,
                bar_sets,
                clutter=across if top.surface is None else None,
            )
            # A lone band along a flat layer's bars is clutter too (a conduit run along
            # them, the layer's own bar passing under the range), not an outer layer. Not
            # on a curved one: there it was the column cage's own near bar, the cylinder
            # fitted through the strips in front of the far side off by 4 cm
            # (cylinder_tof 552/1).
            lone = top.surface is None and not across and is_lone_band(in_front)
            if lone:
                across, in_front = in_front, []
            if across and strip_in_front(top, search.scored, p.layer) is not None:
                in_front = sorted(in_front + across, key=lambda b: b.angle_deg)
                across = []
            if across and not in_front:
                angles = ", ".join(f"{b.angle_deg:.0f}" for b in across)
                if lone:
                    seen = (
                        f"one band of invalid depth crosses the view ({angles} deg, "
                        f"{across[0].width_px:.0f} px wide)"
                    )
                    why = (
                        "alone: one thing nearer than the camera measures (a pipe, a "
                        "conduit, a bar of the layer itself passing under the range), not an "
                        "outer layer, whose bars show a spacing apart or both ways"
                    )
                else:
                    seen = f"{len(across)} band(s) of invalid depth cross the view ({angles} deg)"
                    why = (
                        "not along its bars: something nearer than the camera measures (a "
                        "pipe, a cable), not a layer"
                    )
                diagnostics.append(
                    f"clutter under range: {seen} in front of the tying layer at "
                    f"{_layer_distance_m(top):.2f} m, {why}; the tool's path is checked "
                    "against the cage, not against it"
                )
            if in_front:
                diagnostics.append(
                    f"bars in front without depth: {len(in_front)} band(s) of invalid depth "
                    f"cross the view ({', '.join(f'{b.angle_deg:.0f}' for b in in_front)} deg) "
                    f"in front of the tying layer at {_layer_distance_m(top):.2f} m, nearer "
                    "than the camera measures (under its minimum range?); the layer behind "
                    f"is not tied through them ({len(dets)} crossings detected, none "
                    "reported): move the camera back"
                )
                # No tying layer: the one found is behind what the camera cannot see.
                return PerceptionResult(None, [], timings, diagnostics, layer_search=search)
            lap("near")
        centers = np.array([d.center_px for d in dets])
        obliquity_deg = layer_obliquity_deg(top.plane, frame.intrinsics, centers)
        if obliquity_deg > p.max_obliquity_deg:
            diagnostics.append(
                f"cage too oblique to tie: the tying layer is seen at {obliquity_deg:.0f} deg "
                f"from its normal (limit {p.max_obliquity_deg:.0f} deg); {len(dets)} crossings "
                "detected, none reported"
            )
            return PerceptionResult(
                top.plane, [], timings, diagnostics, top, None, bar_d, spacing, search
            )
        if p.order_method == "plane":
            surface = top.plane if top.surface is None else top.surface
            ordering = s_order_plane(centers, surface, frame.intrinsics, spacing)
        else:
            ordering = s_order_pixel(centers, p.row_threshold_px)
        lap("order")
        ordered = [dets[i] for i in ordering.order]
        bars_mask = top.bars_mask(bar_d)
        masks = intersection_masks(
            frame.color, bars_mask, ordered, p.mask_block_px, p.mask_c, p.mask_min_px
        )
        lap("masks")
        intr = frame.intrinsics
        rays = intr.rays([d.center_px for d in ordered])
        # Each crossing where its ray meets the layer's mid-plane (where the bars touch),
        # not the plane through the visible surfaces: off the optical axis, a few mm of
        # depth between the two is as much again sideways.
        on = (
            top.layer_surface if top.mid_plane is None or top.surface is not None else top.mid_plane
        )
        points = on.ray_intersection(rays)
        items = [
            PerceivedIntersection(k, d, m, points[k])
            for k, (d, m) in enumerate(zip(ordered, masks, strict=True))
        ]
        if self.pose_stage is not None:
            ridge_d = getattr(self.detector, "last_ridge_diameter_m", None)
            dist = _layer_distance_m(top)
            # The narrower reading says how thin the bars are (a wide one may be the edges'
            # flying pixels).
            readings = [d for d in (bar_d, ridge_d) if d]
            width_px = min(readings) * intr.fx / dist if readings and dist > 0 else None
            widths = getattr(self.detector, "last_front_back_widths_m", None)
            bars = BarMeasurement(bar_d, spacing, ridge_d, width_px, widths)
            self.pose_stage(frame, top, items, bars)
            if top.surface is None:
                _centres_from_poses(items, intr)
            lap("pose")
        return PerceptionResult(
            top.plane, items, timings, diagnostics, top, ordering, bar_d, spacing, search
        )


def _centres_from_poses(items: list[PerceivedIntersection], intr: CameraIntrinsics) -> None:
    """Each posed crossing's pixel (`detection.center_px`, its box moved with it) where
    its pose's origin projects; the detector's pixel is kept as `pose_info["detector_px"]`.

    The detector projects each crossing from the layer's smooth height model, and a bar
    bowed 12-25 mm puts the crossing up to 9 mm off it: seen 40 deg off the optical axis
    that is 5-7 px in the image. The pose stage's height, from the estimator's and the
    ridges' readings together (`heights_from_two_readings`), follows the bow. Flat layers
    only: on a curved one the estimator's pose keeps its own in-plane position, a few mm
    off the detector's (and 5 % more of its pixels fall outside the match radius). Any
    pose stage: the crossing is reported where its pose is."""
    for it in items:
        T = it.cam_T_obj
        if T is None or T[2, 3] <= 0.0:
            continue
        u, v = (float(c) for c in intr.project(T[:3, 3][None])[0])
        d = it.detection
        du, dv = u - d.center_px[0], v - d.center_px[1]
        x, y, w, h = d.box_xywh
        it.detection = replace(d, center_px=(u, v), box_xywh=(x + du, y + dv, w, h))
        it.pose_info = {**it.pose_info, "detector_px": [round(c, 2) for c in d.center_px]}


def _no_grid_line(search: LayerSearch) -> str:
    """Why no layer was chosen where no candidate is a grid; and where one below the floor
    shows crossings of two bar families at a grid's angle, where it is, what it shows and
    why it is no grid, and, with fewer crossings than a grid needs, that too little of a
    cage is in view (hidden behind a plate, or at the view's edge) rather than none, so
    that the operator moves the camera instead of looking for the cage elsewhere."""
    line = "no cage in view: no candidate plane looks like a rebar grid"
    ep = EvidenceParams()
    partial = [c for c in search.scored if c.evidence.crossings >= 1 and two_families(c, ep)]
    if not partial:
        return line
    # Ranked by the grid score less its periodicity, which a strip (a bar or two each
    # way) cannot show: a textured wall's few "crossings" are weakly supported and off
    # its bars.
    c = max(partial, key=lambda k: k.evidence.crossings * k.evidence.support * k.evidence.coverage)
    seen = (
        f"{line}; the best below the floor, at {c.distance_m:.2f} m, shows "
        f"{c.evidence.crossings} crossing(s) of two bar families at "
        f"{c.evidence.angle_deg:.0f} deg ({c.evidence.reason or 'below the floor'})"
    )
    if c.evidence.crossings >= ep.min_crossings:
        return seen
    return f"{seen}: too little of a cage in view (hidden, or at the view's edge)? move the camera"


def _layer_distance_m(top: TopLayer) -> float:
    """The median distance of the layer's points along the optical axis (m)."""
    pts = top.points_cam
    return float(np.median(pts[:: max(1, len(pts) // 5000), 2])) if len(pts) else 0.0


def layer_obliquity_deg(
    plane: Plane, intrinsics: CameraIntrinsics, centers_px: npt.ArrayLike
) -> float:
    """How obliquely the layer is seen (deg): the angle between its normal (toward the
    camera) and the mean viewing ray through the detected crossings `centers_px` (n, 2)."""
    mean = intrinsics.rays(centers_px).mean(axis=0)
    mean /= np.linalg.norm(mean)
    n = np.asarray(plane.n, dtype=np.float64)
    cos = float(np.clip(abs(n @ -mean), 0.0, 1.0))
    return float(np.degrees(np.arccos(cos)))
