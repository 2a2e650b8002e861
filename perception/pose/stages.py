"""Pose stages of the pipeline: a 6-DoF `cam_T_obj` for every perceived intersection.

A pose stage is a `perception.pipeline.PoseStage`: called with the frame, the tying layer,
the ordered intersections and the pipeline's `BarMeasurement` of that layer (bar diameter
and spacing, None where not measured), it fills each item's `cam_T_obj` and `pose_info`.

- `IntersectionPoseStage`: each intersection's adaptive-threshold mask, the frame and the
  tying-layer plane go to the fuzzy-oriented estimator (paper 000 §3.3) with a procedural
  intersection model. The bar diameter comes from the job or the cell config when known;
  otherwise from the measurement passed in, snapped to the standard rebar sizes.
- `plane_pose_stage`: a pose from what the front end already knows: the origin is
  `point_cam` (the crossing on the layer plane), z is the plane normal toward the camera,
  and x is the grid's row direction (the in-plane direction of the rows found by the
  S-order, falling back on the camera x axis projected on the plane), turned to point
  along +x of the image (DESIGN §3).
- `FuzzyPoseStage`: the cell's stage (`cell.assembly.make_perception`): the fuzzy
  estimate where it is plausible, the plane pose where it is missing or tilted off its
  layer.
- `ReferencePoseStage`: a taught `ReferenceModel` instead of the procedural model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.layers import TopLayer
from perception.models import intersection_model
from perception.pipeline import BarMeasurement, PerceivedIntersection, PoseStage
from perception.planes import Plane
from perception.pose.core import PoseConfig
from perception.pose.fuzzy import (
    FuzzyOrientedEstimator,
    LayerAlignedEstimator,
    design_intersection_frame,
)
from perception.pose.reference_estimator import ReferenceConfig, ReferenceEstimator
from perception.pose.reference_model import ReferenceModel

F64 = npt.NDArray[np.float64]

#: Nominal rebar diameters (m) that estimates are snapped to.
STANDARD_DIAMETERS_M = (0.006, 0.008, 0.010, 0.012, 0.014, 0.016, 0.020, 0.025, 0.028, 0.032)
#: The grid detector's bar width comes from profile peaks on a 2 mm occupancy grid closed by
#: one cell, which widens bars by about 2 mm (measured on the simulator presets).
WIDTH_ESTIMATE_BIAS_M = 0.002
#: Bars narrower than this in the image (px) have their model diameter capped by the one
#: read in depth from the ridges (`IntersectionPoseStage.diameter`).
RIDGE_BELOW_PX = 5.0
#: The front and back bars get their own model diameters only this many standard sizes
#: apart (`IntersectionPoseStage.diameters`); closer, one model of the mean fits both.
SPLIT_MIN_STEPS = 2
#: The bar diameter used when neither the caller nor the pipeline's measurement gives one.
DEFAULT_DIAMETER_M = 0.010
#: Largest angle between an estimated intersection z axis and the layer normal that the
#: cell accepts; beyond it the plane pose stands in. Real layers bend and tilt a few
#: degrees between crossings, not tens.
MAX_TILT_DEG = 15.0
#: Fewest valid depth points in a crossing's mask that the layer-aligned estimator works
#: from: it moves 4 degrees of freedom (the turn about the layer normal and the
#: translation), the layer plane fixing the other two, so a far or low-resolution crossing
#: of a dozen points still pins them (the 6-DoF estimators keep `PoseConfig.min_points`).
LAYER_MIN_POINTS = 12
#: Neighbour distance hint (m) of the plane pose's row search (a fixed 0.15 m).
ROW_SPACING_HINT_M = 0.15


def nearest_standard(diameter_m: float) -> float:
    """The standard bar diameter nearest to `diameter_m`."""
    return min(STANDARD_DIAMETERS_M, key=lambda s: abs(s - diameter_m))


def snap_diameter(estimate_m: float) -> float:
    """The standard diameter nearest to a bar-width estimate corrected for its bias."""
    return nearest_standard(estimate_m - WIDTH_ESTIMATE_BIAS_M)


def local_plane(top: TopLayer, item: PerceivedIntersection) -> Plane:
    """The layer's plane at a crossing: the layer plane, or on a curved layer (a cylinder)
    its tangent plane there, so z is the local surface normal (DESIGN §3 locally)."""
    return top.plane if top.surface is None else top.surface.tangent_plane(item.point_cam)


#: A model to estimate crossings with: a function that gives its (cached) estimator, built
#: only when a crossing needs it (a new model takes 130-220 ms), and the `pose_info`
#: entries that name it.
ModelTry = tuple[Callable[[], FuzzyOrientedEstimator | ReferenceEstimator], dict[str, object]]


def _estimate_items(
    models: Sequence[ModelTry],
    frame: RGBDFrame,
    top: TopLayer,
    items: Sequence[PerceivedIntersection],
    design_frame: bool = False,
) -> None:
    """Estimate every item's pose from its mask; `cam_T_obj` only where the estimate is ok.

    `models`: the models to try, the first the one the measurement picked: a crossing
    whose estimate fails the gate with it is tried with the next
    (`IntersectionPoseStage.candidates`), and keeps the first that passes, else the first
    model's failed estimate. `design_frame`: relabel the model frame as the DESIGN §3
    intersection frame (`design_intersection_frame`: z toward the camera, x along the bar
    closer to image x)."""
    h, w = frame.shape
    for item in items:
        mask = item.mask.full(h, w)
        if not mask.any():
            item.pose_info = {"ok": False, "reason": "empty mask"}
            continue
        plane = local_plane(top, item)
        n = np.asarray(plane.n, dtype=np.float64)
        first, names = models[0]
        pose = first().estimate(frame, mask, plane)
        ms = pose.ms
        for estimator, named in models[1:]:
            if pose.ok:
                break
            tried = estimator().estimate(frame, mask, plane)
            ms += tried.ms
            if tried.ok:
                pose, names = tried, named
        item.pose_info = {
            "ok": pose.ok,
            "reason": pose.reason,
            "score": pose.score,
            "n_hypotheses": pose.n_hypotheses,
            "ms": ms,
            "source": "estimator" if pose.ok else None,
            **names,
        }
        T = pose.cam_T_obj if pose.ok else None
        if T is not None and design_frame:
            T = T.copy()
            T[:3, :3] = design_intersection_frame(T[:3, :3], n)
        item.cam_T_obj = T


class IntersectionPoseStage:
    """Pose stage with paper 000's fuzzy-oriented estimator and a procedural intersection
    model per bar diameter.

    bar_diameter_m: the cage's bar diameter when known (equal in both directions: the
    model is then symmetric under the swap of front and back bar, so which bar lies in
    front does not change the canonical pose); None uses the `BarMeasurement` each call
    gets, snapped to `STANDARD_DIAMETERS_M` (`DEFAULT_DIAMETER_M` when not measured).
    """

    def __init__(self, bar_diameter_m: float | None = None, config: PoseConfig | None = None):
        self.bar_diameter_m = bar_diameter_m
        self.config = config or PoseConfig(min_points=LAYER_MIN_POINTS)
        self._estimators: dict[tuple[float, float], FuzzyOrientedEstimator] = {}

    def estimator(
        self, diameter_m: float, back_diameter_m: float | None = None
    ) -> FuzzyOrientedEstimator:
        """The (cached) estimator of a crossing of two bars of `diameter_m` (the front
        bar, along the model's x; the back bar `back_diameter_m`, the same when None):
        the layer-aligned variant of the fuzzy estimator (`LayerAlignedEstimator`)."""
        key = (
            round(diameter_m, 4),
            round(diameter_m if back_diameter_m is None else back_diameter_m, 4),
        )
        if key not in self._estimators:
            model = intersection_model(key[0], key[1], x_front=True)
            self._estimators[key] = LayerAlignedEstimator(model, self.config)
        return self._estimators[key]

    def diameter(self, bars: BarMeasurement) -> float:
        """The bar diameter of the model: the given one, else the measured one snapped.

        On bars under `RIDGE_BELOW_PX` wide the width in pixels is unreliable: mixed and
        flying pixels at the edges read it 30 % short to 60 % long. There the diameter
        read in depth from the ridges (`BarMeasurement.ridge_diameter_m`, within ~2.5 mm)
        caps it: of the two, the smaller. A model wider than the bars as observed (the
        edges lost) fails the render-and-compare gate, one a size thinner does not, and
        the layer's depth bias it leaves is taken out against the mid-plane
        (`onto_mid_surface`)."""
        if self.bar_diameter_m is not None:
            return self.bar_diameter_m
        est = bars.diameter_m
        d = snap_diameter(est) if est is not None else DEFAULT_DIAMETER_M
        ridge = bars.ridge_diameter_m
        if ridge is not None and bars.width_px is not None and bars.width_px < RIDGE_BELOW_PX:
            d = min(d, nearest_standard(ridge))
        return d

    def diameters(self, bars: BarMeasurement) -> tuple[float, float]:
        """The model's front and back bar diameters.

        A pile cage's 12 mm hoops on 25 mm longitudinal bars: one model of their mean
        (18 mm) fails the render-and-compare gate on a third of the crossings. Where the
        detector read which family lies in front, each family's width is snapped to its
        standard size (the per-family widths read within about 1 mm of the bars', without
        the mean's closing bias), and the two are used where the back bar is at least
        `SPLIT_MIN_STEPS` standard sizes the thicker and the front bar's diameter read in
        depth from the ridges confirms the front one: within one size of it, or nearer it
        than the back size (a hoop's width read 8 mm for a 20 mm bar must not make the
        model). A back bar reading thinner is not split: the front bars and their shadows
        hide part of it, so it reads short (7-12 mm for 25 mm bars), never long.
        Elsewhere, and on bars under `RIDGE_BELOW_PX` wide, `diameter` for both."""
        d = self.diameter(bars)
        widths, ridge = bars.front_back_widths_m, bars.ridge_diameter_m
        resolved = bars.width_px is not None and bars.width_px >= RIDGE_BELOW_PX
        if self.bar_diameter_m is not None or widths is None or ridge is None or not resolved:
            return d, d
        front, back = (STANDARD_DIAMETERS_M.index(nearest_standard(w)) for w in widths)
        front_m, back_m = STANDARD_DIAMETERS_M[front], STANDARD_DIAMETERS_M[back]
        # Within one size of the ridges' snapped reading, or the reading itself nearer the
        # front size than the back one: near the midpoint of two sizes the snap flips with
        # a fraction of a mm of noise (cylinder 1400/1: 17.7 vs 18.1 mm for 16 mm hoops
        # read 14 mm wide on 25 mm bars), and the split flipped with it.
        within_one = abs(front - STANDARD_DIAMETERS_M.index(nearest_standard(ridge))) <= 1
        agrees = within_one or abs(ridge - front_m) < abs(ridge - back_m)
        if back - front < SPLIT_MIN_STEPS or not agrees:
            return d, d
        return front_m, back_m

    def candidates(self, bars: BarMeasurement) -> list[tuple[float, float]]:
        """The (front, back) model diameters a crossing is estimated with, in the order
        tried: `diameters`, then, where the diameter was measured rather than given, one
        model of both bars at `diameter` (where `diameters` split them), then that a
        standard size thinner.

        A measured size is a snap of a reading to the nearest standard size, and a
        reading near the midpoint of two sizes, or a back bar read long, picks the wrong
        one for the whole frame: ribbed bars read 2-3 mm wide (a 16 mm mesh snapped to
        20 mm), a D435 at 1.4 m read 8 mm back bars 13 mm (a 10-on-14 model for 10 and 8
        mm bars). A model wider than the bars as seen fails the render-and-compare gate
        on most crossings; one a size thinner passes where a wider one does not. Only
        crossings the first model fails are tried again, so a frame it fits costs the
        same."""
        first = self.diameters(bars)
        out = [first]
        if self.bar_diameter_m is None:
            d = self.diameter(bars)
            k = STANDARD_DIAMETERS_M.index(nearest_standard(d))
            thinner = STANDARD_DIAMETERS_M[max(0, k - 1)]
            for pair in ((d, d), (thinner, thinner)):
                if pair not in out:
                    out.append(pair)
        return out

    def __call__(
        self,
        frame: RGBDFrame,
        top: TopLayer,
        items: list[PerceivedIntersection],
        bars: BarMeasurement,
    ) -> None:
        models: list[ModelTry] = [
            (
                partial(self.estimator, front, back),
                {"model_diameters_mm": [round(front * 1e3, 1), round(back * 1e3, 1)]},
            )
            for front, back in self.candidates(bars)
        ]
        _estimate_items(models, frame, top, items, design_frame=True)


def _row_direction(points: F64, normal: F64, spacing_hint_m: float) -> F64 | None:
    """Median in-plane direction between neighbours that lie along image x (same row)."""
    if len(points) < 2:
        return None
    dirs: list[F64] = []
    for i, p in enumerate(points):
        d = points - p
        dist = np.linalg.norm(d, axis=1)
        dist[i] = np.inf
        j = int(np.argmin(dist))
        if not np.isfinite(dist[j]) or dist[j] > 3.0 * spacing_hint_m:
            continue
        v = d[j] - (d[j] @ normal) * normal
        v /= max(float(np.linalg.norm(v)), 1e-12)
        if abs(v[0]) < abs(v[1]):  # closer to the image y axis: a column neighbour
            v = np.cross(normal, v)
        if v[0] < 0:
            v = -v
        dirs.append(v)
    if not dirs:
        return None
    m = np.median(np.asarray(dirs), axis=0)
    m -= (m @ normal) * normal
    n = float(np.linalg.norm(m))
    return None if n < 1e-9 else m / n


def plane_pose_stage(
    frame: RGBDFrame,
    top: TopLayer,
    items: list[PerceivedIntersection],
    bars: BarMeasurement | None = None,
) -> None:
    """Fill `cam_T_obj` of every intersection from the plane, the crossing and the rows
    (module docstring). `bars` is accepted for the `PoseStage` signature: the row search
    uses the fixed `ROW_SPACING_HINT_M`, not the measured spacing."""
    if not items:
        return
    if top.surface is not None:
        _curved_pose(top, items)
        return
    n = np.asarray(top.plane.n, dtype=np.float64)  # toward the camera
    pts = np.asarray([it.point_cam for it in items], dtype=np.float64)
    x = _row_direction(pts, n, ROW_SPACING_HINT_M)
    if x is None:
        cam_x = np.array([1.0, 0.0, 0.0])
        x = cam_x - (cam_x @ n) * n
        x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R = np.stack([x, y, n], axis=1)
    for it in items:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = it.point_cam
        it.cam_T_obj = T
        it.pose_info = {"method": "plane", "source": "plane"}


def _curved_pose(top: TopLayer, items: list[PerceivedIntersection]) -> None:
    """The plane pose on a curved layer: z the local normal, x the surface direction (along
    the hoops or the axis) nearer image x, toward image +x."""
    assert top.surface is not None
    surface = top.surface
    for it in items:
        uv = surface.to_uvh(it.point_cam[None])[0, :2]
        _, u_axis, v_axis, n = surface.frame_at(uv)
        x = u_axis if abs(u_axis[0]) >= abs(v_axis[0]) else v_axis
        x = x if x[0] >= 0 else -x
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(n, x), n], axis=1)
        T[:3, 3] = it.point_cam
        it.cam_T_obj = T
        it.pose_info = {"method": "plane", "source": "plane"}


class FuzzyPoseStage:
    """The cell's pose stage: paper 000's fuzzy-oriented estimator (`IntersectionPoseStage`)
    for every intersection, and `plane_pose_stage` for those it cannot estimate (too few
    depth points on a thin bar, a score below its threshold) or whose z axis it tilts more
    than `MAX_TILT_DEG` off the layer normal, marked in `pose_info` so a report shows which.

    `bar_diameter_m`: as `IntersectionPoseStage` (None: the pipeline's measurement).
    The bar measurement comes with every call: the pipeline hands its `BarMeasurement`
    over, so the stage never reads it off a shared object.
    """

    fuzzy: PoseStage

    def __init__(
        self,
        bar_diameter_m: float | None = None,
        config: PoseConfig | None = None,
    ) -> None:
        self.fuzzy = IntersectionPoseStage(bar_diameter_m, config)

    def __call__(
        self,
        frame: RGBDFrame,
        top: TopLayer,
        items: list[PerceivedIntersection],
        bars: BarMeasurement,
    ) -> None:
        self.fuzzy(frame, top, items, bars)
        for item in items:
            if item.cam_T_obj is None:
                continue
            n = np.asarray(local_plane(top, item).n, dtype=np.float64)
            # A crossing lies in its layer: a z axis far off the layer normal (fitted to
            # thousands of points) is a refinement that slid on a few noisy bar pixels,
            # and would send the tool in from the side.
            tilt = float(np.degrees(np.arccos(np.clip(item.cam_T_obj[:3, 2] @ n, -1.0, 1.0))))
            if tilt > MAX_TILT_DEG:
                item.cam_T_obj = None
                item.pose_info = {**item.pose_info, "rejected_tilt_deg": round(tilt, 1)}
        onto_detected_crossing(top, items)
        missing = [i for i in items if i.cam_T_obj is None]
        if missing:
            before = [dict(i.pose_info) for i in missing]
            plane_pose_stage(frame, top, missing, bars)
            for item, info in zip(missing, before, strict=True):
                item.pose_info = {**info, **item.pose_info, "fallback": "plane", "source": "plane"}
        onto_mid_surface(top, items)
        heights_from_two_readings(top, items)


def onto_detected_crossing(top: TopLayer, items: Sequence[PerceivedIntersection]) -> None:
    """Place each estimator pose where the detector put its crossing within the pose's
    own plane: the pose keeps its rotation and its height along z, its in-plane position
    is the detector's.

    The detector places a crossing where two bars meet, each bar found from its whole
    length in the layer's raster (hundreds of pixels) and refined locally; the estimator
    fits its model to the few dozen masked pixels around the crossing, and on a far or
    low-resolution view (a 512 x 424 ToF past 1.1 m: 3-4 mm a pixel, flying pixels at
    every bar edge) slides 3-8 mm along the bars. Measured on the tuning seeds, the
    detector's in-plane error is at or below the estimator's on every flat condition
    (ToF 1.7 vs 3.2 mm, D435 at 1.5-2 m 0.7 vs 1.4 mm, median).

    The detector's crossing is its point at the crossing's (u, v) on the layer's surface
    (`Detection.ridge_mid_cam`, where its ridges were read; else `point_cam`, its pixel's
    ray on the mid-plane or the surface). The ray's point is off in the plane wherever
    the crossing is off the plane (bars bowed 12-25 mm, seen at 40 deg: 6-7 mm); the
    (u, v) point is off only along the normal, which the pose's own height replaces, as is
    a cylinder's whose radius is a few per cent off. Tuning seeds 115-124: the lateral
    error's p90 went from 2.6 to 1.0 mm on bent layers, 1.8 to 1.3 mm at 1.3-2 m; on the
    cylinder tuning seeds 105-114 the estimator poses within 0.1 d went from 97.6 to 100 %
    (D435) and from 94.2 to 100 % (512 x 424 ToF)."""
    for it in items:
        T = it.cam_T_obj
        if T is None or it.pose_info.get("source") != "estimator":
            continue
        z = T[:3, 2]
        p = np.asarray(it.point_cam, dtype=np.float64)
        if it.detection.ridge_mid_cam is not None:
            p = np.asarray(it.detection.ridge_mid_cam, dtype=np.float64)
        moved = T.copy()
        moved[:3, 3] = p + float((T[:3, 3] - p) @ z) * z
        it.cam_T_obj = moved
        it.pose_info = {
            **it.pose_info,
            "in_plane_shift_mm": round(float(np.linalg.norm(moved[:3, 3] - T[:3, 3])) * 1e3, 2),
        }


def onto_mid_surface(top: TopLayer, items: Sequence[PerceivedIntersection]) -> None:
    """Remove the depth bias the poses of a layer share: move them along their z so that,
    in the median, they lie on the layer's mid-plane (where the bars touch, the crossings'
    origins).

    The estimator places a crossing by fitting its model to the visible bar surfaces, so
    its depth is off by however far the model's diameter is off the bars' (snapped from a
    width that reads short where edge pixels drop out: 3-5 mm in front on a ToF or a far
    view); the plane pose sits on the visible surface itself. That error is the layer's,
    not the crossing's: the detector's mid-plane (`TopLayer.mid_plane`, through each
    crossing's height read from its two ridges) gives it, as the median height of the
    poses above it, for the estimator's poses and the plane poses apart. Each pose keeps
    its own height relative to the others (a bowed layer's crossings are not on one
    plane). A flat layer without the detector's mid-plane is left as it is; a curved one
    takes its bias from the ridge readings (`_curved_depth_bias`: on the 512 x 424 ToF
    cylinder tuning seeds the estimator's poses sat 5.9 mm behind, in the median)."""
    mid = top.mid_plane
    if top.surface is not None:
        _curved_depth_bias(top, items)
        return
    if mid is None:
        return
    for source in ("estimator", "plane"):
        group = [
            (it, it.cam_T_obj)
            for it in items
            if it.cam_T_obj is not None
            and it.pose_info.get("source") == source
            and abs(float(it.cam_T_obj[:3, 2] @ mid.n)) >= 0.5
        ]
        if not group:
            continue
        bias = float(np.median(mid.distance(np.array([T[:3, 3] for _, T in group]))))
        for it, T in group:
            it.cam_T_obj = _raised(T, -bias, mid.n)
            it.pose_info = {**it.pose_info, "layer_depth_bias_mm": round(bias * 1e3, 2)}


#: Fewest crossings with both height readings for `heights_from_two_readings` to weigh
#: them by their own covariance: their covariance from fewer is noise.
HEIGHT_MIN_CROSSINGS = 5
#: With fewer, these stand in for it (m): the true heights' spread about the layer's
#: median and each reading's noise, as measured on the tuning layers (a close view's few
#: crossings are near each other, where bows hardly part them).
HEIGHT_SPREAD_PRIOR_M = 0.001
ESTIMATOR_HEIGHT_NOISE_PRIOR_M = 0.002
RIDGE_HEIGHT_NOISE_PRIOR_M = 0.0025


def heights_from_two_readings(top: TopLayer, items: Sequence[PerceivedIntersection]) -> None:
    """Each estimator pose's height above its layer (a flat one's mid-plane), as the best linear
    predictor from the two independent readings of it: the estimator's (the pose's own
    height along its z) and the detector's (`Detection.ridge_mid_cam`, from the bars'
    ridges on the arms next to the crossing).

    A layer's crossings are not all at one height (bars bow by up to 25 mm, so a
    crossing is off the plane by a few mm), and each reading adds its own noise: on a
    far or low-resolution view the estimator's reaches 2 mm, its tail past 6 mm, where
    the true spread is about 1 mm. The two readings share only the true heights, so their
    covariance over the layer is the true heights' variance tau^2 and each reading's own
    variance beyond it is its noise; the heights are then predicted from both,
    w = [tau^2, tau^2] S^-1 (S the readings' covariance), the layer's median height the
    origin. A bowed layer (tau^2 large) keeps its bow; a noisy far one is drawn onto its
    mid-plane. On a curved layer the heights are above its surface, along its local
    normal (`_layer_heights`). Only estimator poses on a curved layer or a flat one with
    the detector's mid-plane are moved. Where fewer than `HEIGHT_MIN_CROSSINGS` crossings
    carry both readings, their covariance is noise, and the variances measured on the
    tuning layers stand in for it (`HEIGHT_SPREAD_PRIOR_M` and the readings' noise): seen
    from 0.3 m, a crossing of two the estimator put 11 mm in front of the mid-plane its
    ridges read (18 px off in the image; d435_near tuning seed 305) kept that height."""
    heights = _layer_heights(top)
    if heights is None:
        return
    poses = [
        it
        for it in items
        if it.cam_T_obj is not None
        and it.pose_info.get("source") == "estimator"
        and abs(float(it.cam_T_obj[:3, 2] @ heights(it.cam_T_obj[:3, 3][None])[1][0])) >= 0.5
    ]
    both = [it for it in poses if it.detection.ridge_mid_cam is not None]
    if not both:
        return
    h = heights(np.array([_pose(it)[:3, 3] for it in both]))[0]
    g = heights(np.array([it.detection.ridge_mid_cam for it in both]))[0]
    h0, g0 = float(np.median(h)), float(np.median(g))
    hc, gc = h - h0, g - g0
    if len(both) >= HEIGHT_MIN_CROSSINGS:
        tau2 = max(0.0, float(np.mean(hc * gc)))
        cov = np.array([[np.mean(hc * hc), tau2], [tau2, np.mean(gc * gc)]])
    else:
        # Too few crossings for their covariance: the variances measured on the tuning
        # layers stand in for it.
        tau2 = HEIGHT_SPREAD_PRIOR_M**2
        cov = np.array(
            [
                [tau2 + ESTIMATOR_HEIGHT_NOISE_PRIOR_M**2, tau2],
                [tau2, tau2 + RIDGE_HEIGHT_NOISE_PRIOR_M**2],
            ]
        )
    if np.linalg.det(cov) <= 1e-18:
        return
    w = np.clip(np.array([tau2, tau2]) @ np.linalg.inv(cov), 0.0, 1.0)
    # A crossing without the ridge reading: the predictor from its own reading alone.
    w_own = min(1.0, tau2 / float(cov[0, 0]))
    for it in poses:
        T = _pose(it)
        h_t, n_t = heights(T[:3, 3][None])
        hi = float(h_t[0]) - h0
        ridge = it.detection.ridge_mid_cam
        if ridge is None:
            target, weights = h0 + w_own * hi, [w_own, 0.0]
        else:
            gi = float(heights(np.asarray(ridge)[None])[0][0]) - g0
            target, weights = h0 + float(w[0] * hi + w[1] * gi), [float(w[0]), float(w[1])]
        it.cam_T_obj = _raised(T, target - (h0 + hi), n_t[0])
        it.pose_info = {**it.pose_info, "height_weights": [round(x, 3) for x in weights]}


def _layer_heights(
    top: TopLayer,
) -> Callable[[F64], tuple[F64, F64]] | None:
    """Heights (N,) of camera-frame points (N, 3) above a layer and its normals (N, 3)
    there: a flat layer's mid-plane, a curved layer's surface (its h, the local normal);
    None for a flat layer without the detector's mid-plane."""
    surface, mid = top.surface, top.mid_plane
    if surface is not None:
        curved = surface

        def on_surface(pts: F64) -> tuple[F64, F64]:
            uvh = curved.to_uvh(pts)
            normals = np.array([curved.frame_at(uv)[3] for uv in uvh[:, :2]])
            return uvh[:, 2], normals.reshape(-1, 3)

        return on_surface
    if mid is None:
        return None
    plane = mid

    def on_plane(pts: F64) -> tuple[F64, F64]:
        return plane.distance(pts), np.tile(plane.n, (len(pts), 1))

    return on_plane


def _curved_depth_bias(top: TopLayer, items: Sequence[PerceivedIntersection]) -> None:
    """`onto_mid_surface` on a curved layer: the estimator poses moved along their z by
    the median of their heights above the layer's surface less the median of the
    detector's ridge readings there (the mid-surface's height above the fitted one)."""
    heights = _layer_heights(top)
    assert heights is not None
    poses = [
        it for it in items if it.cam_T_obj is not None and it.pose_info.get("source") == "estimator"
    ]
    ridges = [it.detection.ridge_mid_cam for it in items if it.detection.ridge_mid_cam is not None]
    if not poses or len(ridges) < HEIGHT_MIN_CROSSINGS:
        return
    g0 = float(np.median(heights(np.array(ridges, dtype=np.float64))[0]))
    h, n = heights(np.array([_pose(it)[:3, 3] for it in poses]))
    bias = float(np.median(h)) - g0
    for it, n_i in zip(poses, n, strict=True):
        T = _pose(it)
        if abs(float(T[:3, 2] @ n_i)) < 0.5:
            continue
        it.cam_T_obj = _raised(T, -bias, n_i)
        it.pose_info = {**it.pose_info, "layer_depth_bias_mm": round(bias * 1e3, 2)}


def _raised(T: F64, dh_m: float, n: F64) -> F64:
    """Pose `T` moved along its own z so that its height above a plane of normal `n`
    changes by `dh_m`."""
    moved = T.copy()
    moved[:3, 3] = T[:3, 3] + (dh_m / float(T[:3, 2] @ n)) * T[:3, 2]
    return moved


def _pose(item: PerceivedIntersection) -> npt.NDArray[np.float64]:
    assert item.cam_T_obj is not None
    return item.cam_T_obj


class ReferencePoseStage:
    """Pose stage with a taught reference model instead of the procedural intersection
    model; the layer plane is its support prior. The bar measurement is not used: the
    reference model carries its own size."""

    def __init__(self, model: ReferenceModel, config: ReferenceConfig | None = None) -> None:
        self.estimator = ReferenceEstimator(model, config)

    def __call__(
        self,
        frame: RGBDFrame,
        top: TopLayer,
        items: list[PerceivedIntersection],
        bars: BarMeasurement | None = None,
    ) -> None:
        _estimate_items([(lambda: self.estimator, {})], frame, top, items)
