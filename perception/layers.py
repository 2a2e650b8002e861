"""Tying-layer segmentation: which points belong to the front layer of the cage.

Two methods, one result type (`TopLayer`: the plane, its inlier mask and the top-layer image
with everything else blacked out):

- `histogram` (paper 000 §3.1.1): a histogram of point distance along the dominant plane
  normal; the first dense peak from the sensor is the tying layer; RANSAC on that peak's
  band gives the plane; pixels come back by index. The bands are taken along the dominant
  normal rather than the optical axis, so a camera inclined by up to 30 deg to the cage
  still separates layers 0.1 m apart. The normal is re-estimated from the band once.
- `semantic` (paper 004 §2.1.1): candidate planes (sequential RANSAC plus the histogram
  peaks) scanned near to far; the first whose top-layer image holds intersections (the
  detector in the loop) is the tying layer. Boards, walls and the ground have none.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks

from perception.detection_types import Detection
from perception.frames import RGBDFrame
from perception.planes import Plane, ransac_plane
from rebar_common.errors import InputError

LayerMethod = Literal["histogram", "semantic"]


@dataclass(frozen=True)
class LayerParams:
    stride_px: int = 3  # subsampling of the cloud for plane search
    band_m: float = 0.025  # half thickness of the layer band around its plane
    bin_m: float = 0.005  # histogram bin along the normal
    ransac_threshold_m: float = 0.012
    ransac_iterations: int = 160
    ransac_eval_points: int = 2000  # hypotheses are scored on a subset of this size
    min_layer_points: int = 400  # at full resolution
    peak_fraction: float = 0.015  # a layer peak's band holds at least this share of the points
    max_planes: int = 4  # sequential RANSAC planes tried by the semantic method
    min_detections: int = 4  # semantic acceptance: at least this many intersections
    max_incidence_deg: float = 60.0  # planes seen more obliquely than this are not the cage


@dataclass(frozen=True)
class TopLayer:
    """The tying layer of one frame."""

    frame: RGBDFrame
    plane: Plane
    inlier_mask: npt.NDArray[np.bool_]  # (height, width)
    points_cam: npt.NDArray[np.float64]  # (N, 3) inlier points, camera frame
    pixel_idx: npt.NDArray[np.intp]  # (N,) flat pixel index of each point
    method: str

    @property
    def image(self) -> npt.NDArray[np.uint8]:
        """Colour image of the tying layer only, background removed (black)."""
        img = np.zeros_like(self.frame.color)
        img[self.inlier_mask] = self.frame.color[self.inlier_mask]
        return img


class LayerDetector(Protocol):
    def detect(self, top: TopLayer) -> list[Detection]: ...


@dataclass
class LayerSearch:
    """What a segmentation tried, for diagnostics."""

    candidates: list[dict[str, float]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


class Cloud:
    """The frame's depth as points: a strided subsample for the plane search, and the full
    resolution only where a layer is cut out (most pixels never need their 3-D point)."""

    def __init__(self, frame: RGBDFrame, stride_px: int) -> None:
        self.frame = frame
        intr = frame.intrinsics
        depth = frame.depth_m
        sub = depth[::stride_px, ::stride_px]
        vs, us = np.nonzero(np.isfinite(sub) & (sub > 0))
        z = sub[vs, us].astype(np.float64)
        us, vs = us * stride_px, vs * stride_px
        self.sub_points = np.stack(
            [(us - intr.cx) / intr.fx * z, (vs - intr.cy) / intr.fy * z, z], axis=1
        )
        # Per-column and per-row ray terms: n . ray(u, v) = n_x a_u + n_y b_v + n_z.
        self._a = (np.arange(intr.width) - intr.cx) / intr.fx
        self._b = (np.arange(intr.height) - intr.cy) / intr.fy

    def layer(self, plane: Plane, band_m: float, method: str) -> TopLayer:
        n = plane.n.astype(np.float32)
        depth = self.frame.depth_m
        ray_dot = (
            (np.float32(n[0]) * self._a.astype(np.float32))[None, :]
            + (np.float32(n[1]) * self._b.astype(np.float32))[:, None]
            + np.float32(n[2])
        )
        with np.errstate(invalid="ignore"):
            dist = depth * ray_dot + np.float32(plane.d)
            mask = self.frame.valid & (np.abs(dist) <= band_m)
        points, idx = self.frame.points(mask)
        return TopLayer(self.frame, plane, mask, points, idx, method)


def _facing_score(plane: Plane) -> float:
    return abs(float(plane.n[2]))


def sequential_planes(
    points: npt.NDArray[np.float64], params: LayerParams, rng: np.random.Generator
) -> list[tuple[Plane, float]]:
    """Largest planes one after the other (RANSAC, then remove its band): (plane, share of
    the points)."""
    out: list[tuple[Plane, float]] = []
    remaining = points
    for _ in range(params.max_planes):
        if len(remaining) < 100:
            break
        plane, _ = ransac_plane(
            remaining,
            params.ransac_threshold_m,
            rng,
            params.ransac_iterations,
            max_eval_points=params.ransac_eval_points,
        )
        band = np.abs(plane.distance(remaining)) <= params.band_m
        out.append((plane, float(band.sum()) / len(points)))
        remaining = remaining[~band]
    return out


def dominant_normal(planes: list[tuple[Plane, float]]) -> npt.NDArray[np.float64]:
    """Normal of the cage-like planes: among the three largest planes, the one facing the
    camera most; the ground is seen at a grazing angle, the cage and the wall behind it
    within about 30 deg of head-on."""
    if not planes:
        raise InputError("too few valid depth points to find a plane")
    scored = [(_facing_score(p) * (1.0 if share > 0.1 else 0.5), p.n) for p, share in planes[:3]]
    return max(scored, key=lambda t: t[0])[1]


def histogram_peaks(
    points: npt.NDArray[np.float64], normal: npt.NDArray[np.float64], params: LayerParams
) -> list[tuple[float, float]]:
    """Dense layers along `normal`: (offset s, mass) of each peak, nearest to the sensor first.

    s = -n . p is the distance from the sensor along the normal (the plane n.p + d = 0
    through the peak has d = s).
    """
    s = -(points @ normal)
    lo, hi = np.percentile(s, [0.5, 99.5])
    nbins = int(np.clip((hi - lo) / params.bin_m, 10, 4000))
    hist, edges = np.histogram(s, bins=nbins, range=(lo - 0.05, hi + 0.05))
    smooth = gaussian_filter1d(hist.astype(np.float64), 1.0)
    # A layer is a peak that stands out from its surroundings (prominence at least half its
    # height) and holds a real share of the points; the ground seen obliquely is a low
    # plateau and a wall a tall peak, so no fixed height threshold works for both.
    peaks, props = find_peaks(smooth, prominence=0.0, distance=max(1, int(0.06 / params.bin_m)))
    centres = 0.5 * (edges[:-1] + edges[1:])
    half = max(1, int(round(params.band_m / params.bin_m)))
    cumulative = np.concatenate([[0], np.cumsum(hist)])
    out = []
    for i, pk in enumerate(peaks):
        mass = cumulative[min(len(hist), pk + half + 1)] - cumulative[max(0, pk - half)]
        if props["prominences"][i] >= 0.5 * smooth[pk] and mass >= params.peak_fraction * len(s):
            out.append((float(centres[pk]), float(mass)))
    return sorted(out)


def _plane_in_band(
    cloud: Cloud,
    normal: npt.NDArray[np.float64],
    s: float,
    params: LayerParams,
    rng: np.random.Generator,
) -> Plane | None:
    """RANSAC plane on the subsample points within the band around offset `s`."""
    pts = cloud.sub_points
    band = np.abs(-(pts @ normal) - s) <= params.band_m
    if band.sum() < 30:
        return None
    plane, inl = ransac_plane(
        pts[band],
        params.ransac_threshold_m,
        rng,
        params.ransac_iterations,
        normal_hint=normal,
        max_angle_rad=np.deg2rad(35.0),
    )
    if inl.sum() < 30:
        return None
    return plane


def _plane_in_first_band(
    cloud: Cloud, normal: npt.NDArray[np.float64], params: LayerParams, rng: np.random.Generator
) -> Plane | None:
    """The plane in the nearest histogram band along `normal`; None when there is no band or
    no plane in it."""
    peaks = histogram_peaks(cloud.sub_points, normal, params)
    if not peaks:
        return None
    return _plane_in_band(cloud, normal, peaks[0][0], params, rng)


def segment_histogram(
    frame: RGBDFrame,
    rng: np.random.Generator,
    params: LayerParams | None = None,
    search: LayerSearch | None = None,
) -> TopLayer | None:
    """Paper 000 §3.1.1; None when no layer is found (no valid depth, nothing dense)."""
    params = params or LayerParams()
    cloud = Cloud(frame, params.stride_px)
    if len(cloud.sub_points) < 50:
        if search is not None:
            search.notes.append("too few valid depth points")
        return None
    normal = dominant_normal(
        sequential_planes(cloud.sub_points, replace(params, max_planes=3), rng)
    )
    plane = _plane_in_first_band(cloud, normal, params, rng)
    if plane is None:
        return None
    # Re-take the bands along the refined normal once.
    plane = _plane_in_first_band(cloud, plane.n, params, rng)
    if plane is None:
        return None
    top = cloud.layer(plane, params.band_m, "histogram")
    if search is not None:
        search.candidates.append({"d": plane.d, "points": float(len(top.points_cam))})
    return top if len(top.points_cam) >= params.min_layer_points else None


def candidate_planes(cloud: Cloud, params: LayerParams, rng: np.random.Generator) -> list[Plane]:
    """Planes worth testing for intersections, in the order to test them.

    First the layers along the dominant normal (histogram peaks), near to far: the cage
    layers, a board in front and the wall behind are parallel, and this is where the tying
    layer almost always is. Then the other sequential RANSAC planes, near to far, as a
    fallback for a cage that is not parallel to the dominant plane. A RANSAC plane can cut
    obliquely through bars of both layers and hold a few real crossings, which is why it
    must not be tried before the parallel layers.
    """
    pts = cloud.sub_points
    sequential = sequential_planes(pts, params, rng)
    normal = dominant_normal(sequential)
    sparse = pts[::4]  # enough to place and order planes
    layers: list[Plane] = []
    for s, _ in histogram_peaks(pts, normal, params):
        p = _plane_in_band(cloud, normal, s, params, rng)
        if p is not None:
            layers.append(p)
    max_cos = np.cos(np.deg2rad(params.max_incidence_deg))

    def usable(p: Plane, kept: list[Plane]) -> bool:
        # The ground seen at a grazing angle is no tying layer: the cage faces the camera
        # within ~40 deg.
        on = np.abs(p.distance(sparse)) <= params.band_m
        if not on.any():
            return False
        c = sparse[on].mean(axis=0)
        if abs(float(p.n @ c)) / max(float(np.linalg.norm(c)), 1e-9) < max_cos:
            return False
        return not any(p.angle_to(q) < np.deg2rad(3.0) and abs(p.d - q.d) < 0.02 for q in kept)

    def nearness(p: Plane) -> float:
        on = np.abs(p.distance(sparse)) <= params.band_m
        return float(np.median(np.linalg.norm(sparse[on], axis=1))) if on.any() else float("inf")

    out: list[Plane] = []
    for group in (layers, [p for p, _ in sequential]):
        fresh: list[Plane] = []
        for p in group:
            if usable(p, out + fresh):
                fresh.append(p)
        out += sorted(fresh, key=nearness)
    return out


def segment_semantic(
    frame: RGBDFrame,
    detector: LayerDetector,
    rng: np.random.Generator,
    params: LayerParams | None = None,
    search: LayerSearch | None = None,
) -> tuple[TopLayer, list[Detection]] | None:
    """Paper 004 §2.1.1: the nearest candidate plane whose top-layer image has intersections.

    Returns the layer with its detections, or None when no plane has any (no cage in view).
    """
    params = params or LayerParams()
    cloud = Cloud(frame, params.stride_px)
    if len(cloud.sub_points) < 50:
        if search is not None:
            search.notes.append("too few valid depth points")
        return None
    best: tuple[TopLayer, list[Detection]] | None = None
    rejected = np.zeros(frame.shape, dtype=bool)
    for plane in candidate_planes(cloud, params, rng):
        top = cloud.layer(plane, params.band_m, "semantic")
        if len(top.points_cam) < params.min_layer_points:
            continue
        # A plane that mostly re-cuts the pixels of a plane already rejected (a board seen
        # at a slightly different tilt) is that surface again, not a new layer.
        if (rejected & top.inlier_mask).sum() > 0.5 * top.inlier_mask.sum():
            continue
        dets = detector.detect(top)
        if search is not None:
            search.candidates.append(
                {"d": plane.d, "points": float(len(top.points_cam)), "detections": float(len(dets))}
            )
        if len(dets) >= params.min_detections:
            return top, dets
        rejected |= top.inlier_mask
        if dets and (best is None or len(dets) > len(best[1])):
            best = (top, dets)
    return best
