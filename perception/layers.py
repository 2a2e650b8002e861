"""Tying-layer segmentation: which points belong to the front layer of the cage.

Two methods, one result type (`TopLayer`: the plane, its inlier mask and the top-layer image
with everything else blacked out):

- `histogram` (paper 000 §3.1.1): a histogram of point distance along the dominant plane
  normal; the first dense peak from the sensor is the tying layer; RANSAC on that peak's
  band gives the plane; pixels come back by index. The bands are taken along the dominant
  normal rather than the optical axis, so a camera inclined by up to 30 deg to the cage
  still separates layers 0.1 m apart. The normal is re-estimated from the band once.
- `semantic` (paper 004 §2.1.1, with the semantic check made structural): candidate planes
  (the histogram peaks along the dominant normal and along the optical axis, and the
  sequential RANSAC planes) are each scored by how much their band looks like a rebar grid
  (`perception.layer_evidence`: two bar families at 60-120 deg, periodic bar spacing,
  crossings with arm support, coverage), not by how near they are. The best-scoring
  candidate wins whatever is in front of it or behind it (a nearer layer of the same cage
  that scores at least `front_ratio` of it is preferred: the tying layer is the outer one);
  the detector then runs on the winner. No candidate above the floor: no cage in view.
  `segment_near_to_far` is the former rule (the nearest plane with intersections), kept for
  comparison.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Literal, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks

from perception.detection_types import Detection
from perception.frames import RGBDFrame
from perception.near_occluders import nearest_measured_m
from perception.planes import Plane, ransac_plane
from perception.surfaces import CylinderSurface, PlaneSurface, Surface
from rebar_common.errors import InputError

if TYPE_CHECKING:
    from perception.layer_evidence import EvidenceParams, GridEvidence
    from perception.stepped_layers import SteppedSurface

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
    # A nearer candidate parallel to the best grid (within `front_parallel_deg`) scoring at
    # least this share of it is the cage's outer layer, the one to tie.
    front_ratio: float = 0.35
    front_parallel_deg: float = 10.0
    axis_peaks: bool = True  # also propose the histogram peaks along the optical axis
    #: Try a cylinder through the chosen layer's strip (a pile or column cage,
    #: `perception.curved_layers`); it replaces the plane where it holds clearly more
    #: crossings.
    curved: bool = True


#: A crossing's bars lie between these many (mean) bar diameters behind and in front of
#: its mid-plane: the back bar's axis half a diameter behind, the front bar's top a
#: diameter in front, with room for a thicker bar in a mixed layer (its mean reads short).
BARS_BACK = 0.6
BARS_FRONT = 1.4
#: Depth noise allowed on top of the bars' extent (m).
BARS_MARGIN_M = 0.010


def plane_heights(frame: RGBDFrame, plane: Plane) -> npt.NDArray[np.float32]:
    """Each pixel's signed distance (m) from `plane` (positive toward the camera), from its
    depth along its ray, (height, width) float32: per-column and per-row ray terms,
    n . ray(u, v) = n_x a_u + n_y b_v + n_z, so no point is back-projected. Not finite
    where the depth is not."""
    intr = frame.intrinsics
    n = plane.n.astype(np.float32)
    a = ((np.arange(intr.width) - intr.cx) / intr.fx).astype(np.float32)
    b = ((np.arange(intr.height) - intr.cy) / intr.fy).astype(np.float32)
    ray_dot = (np.float32(n[0]) * a)[None, :] + (np.float32(n[1]) * b)[:, None] + np.float32(n[2])
    with np.errstate(invalid="ignore"):
        return np.asarray(frame.depth_m * ray_dot + np.float32(plane.d), dtype=np.float32)


@dataclass(frozen=True)
class TopLayer:
    """The tying layer of one frame."""

    frame: RGBDFrame
    plane: Plane
    inlier_mask: npt.NDArray[np.bool_]  # (height, width)
    points_cam: npt.NDArray[np.float64]  # (N, 3) inlier points, camera frame
    pixel_idx: npt.NDArray[np.intp]  # (N,) flat pixel index of each point
    method: str
    #: The layer's mid-plane through its crossings (where the ties go), when the detector
    #: measured one (`GridDetector.last_mid_plane`); `plane` is the fit through the visible
    #: bar surfaces, up to a bar diameter in front of it.
    mid_plane: Plane | None = None
    #: A curved layer's surface (a cylinder: `perception.curved_layers`); None: `plane`.
    #: `plane` is then the tangent plane at the layer's centre.
    surface: Surface | None = None

    @property
    def layer_surface(self) -> Surface:
        """The surface the layer's bars follow: `surface`, or `plane` as one."""
        return self.surface if self.surface is not None else PlaneSurface(self.plane)

    @property
    def image(self) -> npt.NDArray[np.uint8]:
        """Colour image of the tying layer only, background removed (black)."""
        img = np.zeros_like(self.frame.color)
        img[self.inlier_mask] = self.frame.color[self.inlier_mask]
        return img

    def bars_mask(self, bar_diameter_m: float | None) -> npt.NDArray[np.bool_]:
        """The layer's pixels with all of its bars' visible surfaces: `inlier_mask`, and
        on a flat layer with a mid-plane, every pixel from the back bars' axes to the
        front bars' tops around it (`BARS_BACK` and `BARS_FRONT` bar diameters, plus
        `BARS_MARGIN_M` of depth noise). The band around the fitted plane cuts the front
        bar of a crossing of thick bars (a 32 mm bar's top is 32 mm in front of the
        mid-plane, past the band), and a crossing's mask then lost its front bar."""
        mid = self.mid_plane
        if mid is None or self.surface is not None or bar_diameter_m is None:
            return self.inlier_mask
        lo = -(BARS_BACK * bar_diameter_m + BARS_MARGIN_M)
        hi = BARS_FRONT * bar_diameter_m + BARS_MARGIN_M
        with np.errstate(invalid="ignore"):
            h = plane_heights(self.frame, mid)
            return np.asarray(self.inlier_mask | (self.frame.valid & (h >= lo) & (h <= hi)), bool)


class LayerDetector(Protocol):
    def detect(self, top: TopLayer) -> list[Detection]: ...


@dataclass(frozen=True)
class LayerCandidate:
    """One candidate plane of the structural layer choice and its grid evidence."""

    plane: Plane
    distance_m: float  # median distance of its band's points from the sensor
    points: int  # band points at full resolution (estimated from the subsample)
    evidence: GridEvidence
    #: For a candidate not scored (see `score_candidates`): the upper bound on its score
    #: that could not change the choice.
    bound: float | None = None
    #: ... and the periodicity its outer-layer score was bounded with (`_skip_keeps_choice`).
    bound_periodicity: float = 1.0
    #: Its thinned band and raster cell, to score it after all where needed.
    sample: tuple[TopLayer, float] | None = field(default=None, compare=False, repr=False)
    #: The share of the image width and height its band's pixels span (2nd to 98th
    #: percentile): a layer seen close up fills the view, a tool frame or a box does not.
    view_span: tuple[float, float] = (0.0, 0.0)
    #: Up to `EXTENT_POINTS` of its band's points (camera frame), spread over it: where it
    #: lies against another candidate's plane (`_cuts_across`). None: not known.
    extent_cam: npt.NDArray[np.float64] | None = field(default=None, compare=False, repr=False)

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "plane": self.plane.to_json(),
            "distance_m": round(self.distance_m, 4),
            "points": self.points,
            "evidence": self.evidence.to_json(),
        }
        if self.bound is not None:
            out["bound"] = round(self.bound, 4)
        return out


@dataclass
class LayerSearch:
    """What a segmentation tried, for diagnostics."""

    candidates: list[dict[str, float]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    #: The structural choice: every candidate scored, and the index of the winner (None
    #: when no candidate is a grid).
    scored: list[LayerCandidate] = field(default_factory=list)
    chosen: int | None = None
    #: Why the layer found was not tied, where it was refused (`_refuse_behind_strip`).
    refusal: str | None = None


class Cloud:
    """The frame's depth as points: a strided subsample for the plane search, and the full
    resolution only where a layer is cut out (most pixels never need their 3-D point)."""

    def __init__(self, frame: RGBDFrame, stride_px: int) -> None:
        self.frame = frame
        self.stride_px = stride_px
        intr = frame.intrinsics
        depth = frame.depth_m
        sub = depth[::stride_px, ::stride_px]
        vs, us = np.nonzero(np.isfinite(sub) & (sub > 0))
        z = sub[vs, us].astype(np.float64)
        us, vs = us * stride_px, vs * stride_px
        self.sub_idx = (vs * intr.width + us).astype(np.intp)
        self.sub_points = np.stack(
            [(us - intr.cx) / intr.fx * z, (vs - intr.cy) / intr.fy * z, z], axis=1
        )

    def layer(self, plane: Plane, band_m: float, method: str) -> TopLayer:
        with np.errstate(invalid="ignore"):
            mask = self.frame.valid & (np.abs(plane_heights(self.frame, plane)) <= band_m)
        points, idx = self.frame.points(mask)
        return TopLayer(self.frame, plane, mask, points, idx, method)

    def subsample(self, layer: TopLayer, stride_px: int | None = None) -> TopLayer:
        """A full-resolution layer cut down to the pixels every `stride_px` (default: this
        cloud's stride, what the grid evidence is measured on, as `sub_layer` gives for a
        plane)."""
        stride = self.stride_px if stride_px is None else stride_px
        row, col = np.divmod(layer.pixel_idx, self.frame.intrinsics.width)
        on = (row % stride == 0) & (col % stride == 0)
        return replace(layer, points_cam=layer.points_cam[on], pixel_idx=layer.pixel_idx[on])

    def evidence_sample(
        self, sub: TopLayer, band_m: float, cell_max_m: float, full: TopLayer | None = None
    ) -> tuple[TopLayer, int]:
        """A layer's samples for its grid evidence and their stride (px): its strided
        subsample `sub`, or where the stride's footprint at the layer's median depth is
        wider than `cell_max_m`, the layer at full resolution (`full`, else its plane's
        band cut again) taken at the widest stride that is not. The stride is pixels of any
        camera: 3 px of a 512x424 ToF (focal length 365 px) at 1.2 m are 10 mm, one sample
        across an 8 mm bar, and the front layer's raster read a second family 52 deg from
        the first (two dotted lattices) while the layer behind, farther and no better, was
        tied."""
        if not len(sub.points_cam):
            return sub, self.stride_px
        fx = self.frame.intrinsics.fx
        z = float(np.median(sub.points_cam[:, 2]))
        stride = max(1, int(cell_max_m * fx / z)) if z > 0 else self.stride_px
        if stride >= self.stride_px:
            return sub, self.stride_px
        if full is None:
            full = self.layer(sub.plane, band_m, sub.method)
        return self.subsample(full, stride), stride

    def sub_layer(self, plane: Plane, band_m: float) -> TopLayer:
        """The layer's strided subsample (what the grid evidence is measured on); its mask
        holds only the sampled pixels."""
        on = np.abs(plane.distance(self.sub_points)) <= band_m
        idx = self.sub_idx[on]
        mask = np.zeros(self.frame.shape, dtype=bool)
        mask.flat[idx] = True
        return TopLayer(self.frame, plane, mask, self.sub_points[on], idx, "subsample")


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
    max_angle_deg: float = 35.0,
) -> Plane | None:
    """RANSAC plane on the subsample points within the band around offset `s` along
    `normal`, within `max_angle_deg` of it; None where the band or the plane holds fewer
    than 30 points, or no hypothesis lies that near the normal."""
    pts = cloud.sub_points
    band = np.abs(-(pts @ normal) - s) <= params.band_m
    if band.sum() < 30:
        return None
    try:
        plane, inl = ransac_plane(
            pts[band],
            params.ransac_threshold_m,
            rng,
            params.ransac_iterations,
            normal_hint=normal,
            max_angle_rad=np.deg2rad(max_angle_deg),
        )
    except InputError:  # no hypothesis near the normal: no plane in this band
        return None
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
    """Planes worth testing for intersections, in the order to test them
    (`candidate_planes_along`, without its normal)."""
    return candidate_planes_along(cloud, params, rng)[0]


def candidate_planes_along(
    cloud: Cloud, params: LayerParams, rng: np.random.Generator
) -> tuple[list[Plane], npt.NDArray[np.float64]]:
    """Planes worth testing for intersections, in the order to test them, and the dominant
    normal their first group was cut along.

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
    axis_layers: list[Plane] = []
    if params.axis_peaks:
        # Layers along the optical axis too (paper 000's z-histogram): when clutter or a
        # board is the largest plane, the dominant normal may not be the cage's.
        axis = np.array([0.0, 0.0, -1.0])
        if np.degrees(np.arccos(min(1.0, abs(float(normal @ axis))))) > 3.0:
            covered = np.zeros(len(sparse), dtype=bool)
            for q in layers:
                covered |= np.abs(q.distance(sparse)) <= params.band_m
            for s, _ in histogram_peaks(pts, axis, params):
                # A peak whose points are mostly those of a layer found already is that layer.
                band = np.abs(sparse[:, 2] - s) <= params.band_m
                if band.sum() and covered[band].mean() > 0.5:
                    continue
                p = _plane_in_band(cloud, axis, s, params, rng)
                if p is not None:
                    axis_layers.append(p)

    def usable(p: Plane, kept: list[Plane]) -> bool:
        return _usable_plane(p, kept, sparse, params)

    def nearness(p: Plane) -> float:
        on = np.abs(p.distance(sparse)) <= params.band_m
        return float(np.median(np.linalg.norm(sparse[on], axis=1))) if on.any() else float("inf")

    out: list[Plane] = []
    for group in (layers, axis_layers, [p for p, _ in sequential]):
        fresh: list[Plane] = []
        for p in group:
            if usable(p, out + fresh):
                fresh.append(p)
        out += sorted(fresh, key=nearness)
    return out, normal


def _usable_plane(
    p: Plane, kept: list[Plane], sparse: npt.NDArray[np.float64], params: LayerParams
) -> bool:
    """Whether `p` is a new candidate: facing the camera within `max_incidence_deg` where
    its band's `sparse` points lie (the ground seen at a grazing angle is no tying layer),
    and not within 3 deg and 20 mm of a plane `kept` already."""
    on = np.abs(p.distance(sparse)) <= params.band_m
    if not on.any():
        return False
    c = sparse[on].mean(axis=0)
    max_cos = np.cos(np.deg2rad(params.max_incidence_deg))
    if abs(float(p.n @ c)) / max(float(np.linalg.norm(c)), 1e-9) < max_cos:
        return False
    return not any(p.angle_to(q) < np.deg2rad(3.0) and abs(p.d - q.d) < 0.02 for q in kept)


#: A grid chosen off the dominant normal by more than this has its parallel layers looked
#: for along its own normal (`parallel_layers`).
PARALLEL_SEARCH_DEG = 3.0


def parallel_layers(
    cloud: Cloud, grid: Plane, kept: list[Plane], params: LayerParams, rng: np.random.Generator
) -> list[Plane]:
    """The layers parallel to `grid` not among the planes `kept`: the histogram peaks of the
    subsample along its normal, each a plane within `PARALLEL_MAX_DEG` of it, nearest
    first. A cage's layers are parallel, but where an occluder is the dominant plane the
    first candidates are cut along its normal, and the cage's other layer is left to a
    RANSAC plane through what the occluder leaves of it, tilted off it (occ_pipe tuning
    frame 1329/0: the front layer's plane 4.5 deg off, 4 of its 12 crossings in its band,
    and the back layer was tied through it)."""
    sparse = cloud.sub_points[::4]
    out: list[Plane] = []
    for s, _ in histogram_peaks(cloud.sub_points, grid.n, params):
        p = _plane_in_band(cloud, grid.n, s, params, rng, max_angle_deg=PARALLEL_MAX_DEG)
        if p is not None and _usable_plane(p, kept + out, sparse, params):
            out.append(p)
    return out


#: The periodicity floor of a grid (`EvidenceParams.min_periodicity`).
_MIN_PERIODICITY = 0.2


def _outer_score(c: LayerCandidate) -> float:
    """The score the outer-layer rule compares: the grid score without its periodicity
    factor. Periodicity tells a grid from a board or clutter (the floor), but it does not rank
    two layers of one cage: a front layer with mixed spacings (100 / 200 mm) reads half as
    periodic as the regular back mesh seen through it, and an occluder in front removes its
    crossings too, so its full score fell below `front_ratio` of the back layer's. A
    candidate below the floor (an outer layer seen close up, `_same_bars`) is scored by
    the same product of its factors, the periodicity of two bars a family left out."""
    ev = c.evidence
    if not ev.is_grid:
        return ev.crossings * ev.support * ev.families * ev.coverage
    return ev.score / max(ev.periodicity, _MIN_PERIODICITY)


#: A nearer parallel candidate below the grid floor is still the cage's outer layer when
#: its two bar families run within this angle of the grid's and it holds this many
#: supported crossings: seen close up (0.25-0.45 m) a front layer shows three or four
#: crossings and two bars a family, too few for the floor, while the back layer behind it
#: fills the view with a grid. Boards, plates and tool parts carry no two such families.
OUTER_FAMILY_TOL_DEG = 8.0
OUTER_MIN_CROSSINGS = 2


def _same_bars(c: LayerCandidate, grid: LayerCandidate, band_m: float) -> bool:
    """Whether `c` (below the floor) is another layer carrying the two bar families of
    `grid`: its band clear of the grid's (a plane through the front of the grid's own thick
    bars is that layer cut again), its families within `OUTER_FAMILY_TOL_DEG`."""
    ev, ref = c.evidence, grid.evidence
    if abs(c.plane.d - grid.plane.d) < 2.0 * band_m:
        return False
    if len(ev.bar_directions) != 2 or len(ref.bar_directions) != 2:
        return False
    if ev.families <= 0.0 or ev.crossings < OUTER_MIN_CROSSINGS:
        return False
    return _same_families(c, grid)


def _matched_families(
    c: LayerCandidate, other: LayerCandidate, normal: npt.NDArray[np.float64] | None = None
) -> npt.NDArray[np.bool_]:
    """Per bar family of `c`: whether one of `other`'s runs within `OUTER_FAMILY_TOL_DEG`
    of it (none where either lacks its two families); with a plane's `normal`, both cast
    onto that plane first (a strip's plane fitted off the layer's tilts its bars'
    directions with it: 9.5 deg on d435_near 0/0)."""
    return _directions_matched(c.evidence.bar_directions, other.evidence.bar_directions, normal)


def _directions_matched(
    directions: Sequence[npt.ArrayLike],
    others: Sequence[npt.ArrayLike],
    normal: npt.NDArray[np.float64] | None = None,
) -> npt.NDArray[np.bool_]:
    """Per bar direction of `directions` (two, 3-D): whether one of `others`' runs within
    `OUTER_FAMILY_TOL_DEG` of it, both cast onto the plane of `normal` if given; none
    where either is not two directions."""
    if len(directions) != 2 or len(others) != 2:
        return np.zeros(0, dtype=bool)

    def cast(ds: Sequence[npt.ArrayLike]) -> npt.NDArray[np.float64]:
        d = np.asarray(ds, np.float64)
        if normal is None:
            return d
        d = d - np.outer(d @ normal, normal)
        return np.asarray(d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12))

    cos = np.abs(cast(directions) @ cast(others).T)
    return np.asarray(cos.max(axis=1) >= np.cos(np.deg2rad(OUTER_FAMILY_TOL_DEG)))


def _same_families(
    c: LayerCandidate, other: LayerCandidate, normal: npt.NDArray[np.float64] | None = None
) -> bool:
    """Whether both of `c`'s two bar families match one of `other`'s
    (`_matched_families`)."""
    matched = _matched_families(c, other, normal)
    return len(matched) == 2 and bool(matched.all())


#: A layer below the floor spans at least this share of the view's width or height: seen
#: close up, its bars run across the view (a tool frame or a box covers a patch of it; a
#: front layer at an angle to the camera may leave its band in a strip of the other
#: direction).
OUTER_MIN_VIEW_SPAN = 0.6


#: A nearer grid that scores under `front_ratio` of the best is still its outer layer,
#: compared per unit of view like a layer below the floor, where it carries the grid's
#: bars and spans at least this share of the view both ways: a cage's front layer seen
#: from 0.3-0.8 m fills the view (0.92-0.95 both ways on the tuning frames) and shows
#: four to six crossings against the back layer's 13-21 (d435_near tuning seed 250,
#: bars_20_32mm 248: 0.32-0.34 of its score, tied through); a tool's frame of pipes in
#: front covers a patch of it (0.50-0.74).
OUTER_GRID_MIN_VIEW_SPAN = 0.8


def _view_span(layer: TopLayer) -> tuple[float, float]:
    if len(layer.pixel_idx) < 10:
        return (0.0, 0.0)
    intr = layer.frame.intrinsics
    rows, cols = np.divmod(layer.pixel_idx, intr.width)
    c_lo, c_hi = np.percentile(cols, [2.0, 98.0])
    r_lo, r_hi = np.percentile(rows, [2.0, 98.0])
    return (float(c_hi - c_lo) / intr.width, float(r_hi - r_lo) / intr.height)


#: An outer-layer grid turned more than this from the best grid (deg) is not a layer of
#: its cage where another outer grid parallel to it within this lies in front of it
#: (`_outer_pick`). The layers of a cage read parallel within about a degree (bows and
#: tilts of a few millimetres); two RANSAC planes through one layer are taken as one
#: within this and 20 mm (`_usable_plane`).
OUTER_SAME_CAGE_DEG = 3.0


#: Points of a candidate's band kept to place it against other candidates' planes.
EXTENT_POINTS = 64
#: A turned grid cuts across the best grid where more than this share of the best grid's
#: points lie in front of its plane or within a band behind it (`_cuts_across`).
CUT_ACROSS_SHARE = 0.1


def _cuts_across(c: LayerCandidate, b: LayerCandidate, band_m: float) -> bool:
    """Whether `c`, turned from `b`, cuts across it rather than lying in front of it: an
    outer layer has all of `b` behind its plane, by more than a band; a plane cut across a
    step or through one layer's edge and another's end has part of `b` in front of it or
    on it. Unknown extents cut nothing."""
    if b.extent_cam is None or c.extent_cam is None:
        return False
    behind = c.plane.distance(b.extent_cam) < -band_m
    return bool(np.mean(~behind) > CUT_ACROSS_SHARE)


def _best_grid(scored: list[LayerCandidate]) -> int | None:
    """The index of the best-scoring grid among `scored`, None without one."""
    grids = [i for i, c in enumerate(scored) if c.evidence.is_grid]
    return max(grids, key=lambda i: scored[i].evidence.score) if grids else None


def _in_front_parallel(c: LayerCandidate, b: LayerCandidate, params: LayerParams) -> bool:
    """Whether `c` lies where an outer layer of `b` may: nearer (median distance) and
    within `front_parallel_deg` of it."""
    return bool(
        c.distance_m < b.distance_m
        and c.plane.angle_to(b.plane) <= np.deg2rad(params.front_parallel_deg)
    )


def _outer_pick(scored: list[LayerCandidate], params: LayerParams) -> int | None:
    """The nearest outer layer of the best grid, if any: a nearer parallel candidate

    - that is a grid itself, spanning `OUTER_GRID_MIN_VIEW_SPAN` of the view at least one
      way, with an outer score (`_outer_score`) of at least `front_ratio` of the best
      grid's; or
    - below the floor, or a grid below that score filling the view both ways
      (`OUTER_GRID_MIN_VIEW_SPAN`), carrying the grid's bars (`_same_bars`) and spanning
      the view (`OUTER_MIN_VIEW_SPAN`), with an outer score per unit of view of at least
      `front_ratio` of the grid's: the same mesh seen nearer fills the image with fewer
      crossings, by the square of the distance ratio. A grid that covers only a patch of
      the view is not compared per unit of view: a small frame of pipes close in front
      (a tool) would then outrank the cage (test_layer_choice's clutter_d435).
    """
    best = _best_grid(scored)
    if best is None:
        return None
    b = scored[best]

    def per_view(c: LayerCandidate) -> float:
        return _outer_score(c) / max(c.distance_m, 1e-3) ** 2

    def turned_grid(c: LayerCandidate) -> bool:
        """A grid turned from the best grid by more than two layers of a cage are."""
        return c.evidence.is_grid and c.plane.angle_to(b.plane) > np.deg2rad(OUTER_SAME_CAGE_DEG)

    def is_outer(c: LayerCandidate) -> bool:
        if not _in_front_parallel(c, b, params):
            return False
        if turned_grid(c) and _cuts_across(c, b, params.band_m):
            # Nearer by median distance, but turned through the best grid (a plane across
            # a 77 mm step, 9 deg off both sides, was taken over the near side's 31
            # crossings: stepped tuning frame 1772/1).
            return False
        if c.evidence.is_grid:
            # A cage's bars run across the view at least one way; a tool's frame of pipes
            # close in front spans a patch (test_layer_choice's board_and_clutter_d435:
            # 0.52 x 0.74 of the view, its outer score 0.36 of the cage's).
            across = max(c.view_span) >= OUTER_GRID_MIN_VIEW_SPAN
            if across and _outer_score(c) >= params.front_ratio * _outer_score(b):
                return True
            span_ok = min(c.view_span) >= OUTER_GRID_MIN_VIEW_SPAN
        else:
            span_ok = max(c.view_span) >= OUTER_MIN_VIEW_SPAN
        return (
            span_ok
            and _same_bars(c, b, params.band_m)
            and per_view(c) >= params.front_ratio * per_view(b)
        )

    outer = sorted(
        (i for i, c in enumerate(scored) if is_outer(c)), key=lambda i: scored[i].distance_m
    )
    if not outer:
        return None
    nearest = outer[0]
    if not turned_grid(scored[nearest]):
        return nearest
    # The layers of one cage are parallel: a nearest outer grid turned from the best grid
    # is its outer layer cut across, where another outer grid parallel to the best lies in
    # front of it (by plane offset) and is the better grid of the two (a plane across a
    # 61 mm step of the front layer, 7.6 deg off the back layer, was nearer than the plane
    # through the step's near side, and read 17 crossings against its 37: stepped frame
    # 1604/0; one 3.6 deg off, through the near side's one column and the far side's end,
    # 12 against 24: stepped frame 1607/0). The strips of a column cage are turned from
    # each other too, but the nearest is below the floor there.
    for i in outer[1:]:
        c = scored[i]
        if (
            c.evidence.is_grid
            and not turned_grid(c)
            and c.plane.d < b.plane.d - 2.0 * params.band_m
            and _outer_score(c) > _outer_score(scored[nearest])
        ):
            return i
    return nearest


def _choice_order(scored: list[LayerCandidate], params: LayerParams) -> list[int]:
    """Indices of the candidates in the order to try them: the winner first (the outer
    layer of the best grid, `_outer_pick`, or the best grid), then the other grids by
    score."""
    grids = [i for i, c in enumerate(scored) if c.evidence.is_grid]
    if not grids:
        return []
    by_score = sorted(grids, key=lambda i: -scored[i].evidence.score)
    outer = _outer_pick(scored, params)
    first = outer if outer is not None else by_score[0]
    return [first] + [i for i in by_score if i != first]


def _first_choice(scored: list[LayerCandidate], params: LayerParams) -> int | None:
    order = _choice_order(scored, params)
    return order[0] if order else None


def _may_be_outer(scored: list[LayerCandidate], i: int, params: LayerParams) -> bool:
    """Whether candidate `i`, whatever its score, may be the outer layer of the best grid
    (`_outer_pick`): it lies nearer than that grid and parallel to it."""
    best = _best_grid(scored)
    return best is not None and _in_front_parallel(scored[i], scored[best], params)


def _skip_keeps_choice(
    scored: list[LayerCandidate],
    i: int,
    bound: float,
    params: LayerParams,
    min_score: float,
    periodicity: float = _MIN_PERIODICITY,
) -> bool:
    """Whether candidate `i` (farther than every candidate scored so far) leaves the winner
    unchanged whatever its score in [0, `bound`]: below the best score so far it can neither
    win nor be the outer layer of a nearer winner; above it, the outer layers that still
    qualify only shrink as its score grows, so checking just above the best and at `bound`
    covers the range (its unknown periodicity taken at the extremes that make its
    `_outer_score` smallest and largest)."""
    first = _first_choice(scored, params)
    grids = [c.evidence.score for c in scored if c.evidence.is_grid]
    best = max(grids) if grids else 0.0
    if bound <= best or bound < min_score:
        return True
    # Its periodicity is unknown too: the rule's score (`_outer_score`) is taken smallest at
    # the best score with periodicity 1 and largest at `bound` with `periodicity` (the
    # coarse estimate's, the floor's without one).
    for s, per in ((np.nextafter(best, np.inf), 1.0), (bound, periodicity)):
        trial = list(scored)
        ev = trial[i].evidence
        trial[i] = replace(
            trial[i], evidence=replace(ev, score=float(s), periodicity=per, is_grid=True)
        )
        if _first_choice(trial, params) != first:
            return False
    return True


#: A far candidate's score is bounded by this multiple of its coarse estimate.
COARSE_MARGIN = 2.0


def score_candidates(
    cloud: Cloud,
    params: LayerParams,
    rng: np.random.Generator,
    evidence_params: EvidenceParams | None = None,
    prune: bool = True,
    notes: list[str] | None = None,
) -> list[LayerCandidate]:
    """Every candidate plane with its grid evidence, measured on the strided subsample.

    Scored near to far. With `prune`, a candidate farther than a grid found already is first
    estimated on a coarse raster (twice the cell, a quarter of the samples: the same samples
    per cell; `coarse_bound`); when `COARSE_MARGIN` times that estimate cannot change the
    winner (it cannot beat the nearer grid by 1 / `front_ratio`, see `_skip_keeps_choice`),
    its full evidence is not computed (`evidence.reason` "not scored: ..."). The samples
    are drawn in the list order whether scored or not, so the scored candidates' evidence is
    the same as without pruning. Once all are scored, each skipped one is checked again
    against the whole list and scored where it may decide the choice now (`_may_be_outer`,
    `_skip_keeps_choice`): a grid scored after it may have become the best one.

    Where the winner lies more than `PARALLEL_SEARCH_DEG` off the dominant normal, the
    layers parallel to it (`parallel_layers`) are added after the others and scored in
    full; `notes` (if given) says so.
    """
    from perception.layer_evidence import (
        EvidenceParams,
        GridEvidence,
        coarse_evidence,
        grid_evidence,
    )

    ep = evidence_params or EvidenceParams()
    seen = np.zeros(len(cloud.sub_points), dtype=bool)
    planes, normal = candidate_planes_along(cloud, params, rng)
    out = _unscored(cloud, planes, seen, params, ep, rng)
    done: list[int] = []
    for i in sorted(range(len(out)), key=lambda j: out[j].distance_m):
        c = out[i]
        if c.sample is None:
            continue
        sample, cell_m = c.sample
        if prune and any(out[j].evidence.is_grid for j in done):
            coarse = coarse_evidence(sample, cell_m, ep)
            bound = COARSE_MARGIN * coarse.score
            # The outer-layer rule's score (`_outer_score`, the score over the periodicity)
            # is bounded like the score: `COARSE_MARGIN` times the coarse estimate's.
            per = min(1.0, max(coarse.periodicity, _MIN_PERIODICITY))
            if _skip_keeps_choice(out, i, bound, params, ep.min_score, per):
                out[i] = replace(
                    c,
                    evidence=GridEvidence(
                        reason=f"not scored: coarse bound {bound:.2f} cannot change the choice"
                    ),
                    bound=bound,
                    bound_periodicity=per,
                )
                continue
        out[i] = replace(c, evidence=grid_evidence(sample, cell_m, evidence_params), sample=None)
        done.append(i)
    # A candidate was skipped against the candidates scored before it; one scored after it
    # may have become the best grid since, with the skipped one in front of it, parallel:
    # its outer layer (a stepped front layer's near side, skipped against the plane across
    # its step scored first, that plane 10.5 deg off the back layer which won: stepped
    # frame 1604/0, the back layer tied, 25 false crossings). Each skipped one is checked
    # again against the whole list, and scored where it may decide the choice now.
    while prune:
        again = [
            i
            for i, c in enumerate(out)
            if c.sample is not None
            and c.bound is not None
            and (
                _may_be_outer(out, i, params)
                or not _skip_keeps_choice(
                    out, i, c.bound, params, ep.min_score, c.bound_periodicity
                )
            )
        ]
        if not again:
            break
        out = score_skipped(out, evidence_params, again)
    first = _first_choice(out, params)
    if first is None:
        return out
    off_deg = np.degrees(out[first].plane.angle_to(Plane(normal, 0.0)))
    if off_deg <= PARALLEL_SEARCH_DEG:
        return out
    # The choice is off the dominant normal: its cage's other layers are looked for along
    # its own normal, and scored in full (they may lie in front of the choice, where the
    # coarse bound does not hold).
    extra = parallel_layers(cloud, out[first].plane, [c.plane for c in out], params, rng)
    if notes is not None and extra:
        notes.append(
            f"parallel layers: {len(extra)} candidate(s) cut along the normal of candidate "
            f"{first}, {off_deg:.1f} deg off the dominant one"
        )
    for c in _unscored(cloud, extra, None, params, ep, rng):
        if c.sample is not None:
            c = replace(c, evidence=grid_evidence(*c.sample, evidence_params), sample=None)
        out.append(c)
    return out


def _unscored(
    cloud: Cloud,
    planes: list[Plane],
    seen: npt.NDArray[np.bool_] | None,
    params: LayerParams,
    ep: EvidenceParams,
    rng: np.random.Generator,
) -> list[LayerCandidate]:
    """The candidates of `planes` before their evidence, each with its thinned sample
    (`LayerCandidate.sample`) where its band holds `min_layer_points`. With `seen` (the
    subsample points in a band so far, updated), a plane that mostly re-cuts the bands of
    those before it (a RANSAC plane at a slight tilt through a histogram layer) is that
    layer again and is left out."""
    from perception.layer_evidence import GridEvidence, thin

    area = params.stride_px * params.stride_px
    out: list[LayerCandidate] = []
    for plane in planes:
        if seen is not None:
            on = np.abs(plane.distance(cloud.sub_points)) <= params.band_m
            if on.any() and (on & seen).sum() > 0.6 * on.sum():
                continue
            seen |= on
        sub = cloud.sub_layer(plane, params.band_m)
        n_full = len(sub.points_cam) * area
        dist = (
            float(np.median(np.linalg.norm(sub.points_cam, axis=1)))
            if len(sub.points_cam)
            else float("inf")
        )
        pts = sub.points_cam
        c = LayerCandidate(
            plane,
            dist,
            n_full,
            GridEvidence(reason=f"{n_full} points < {params.min_layer_points}"),
            view_span=_view_span(sub),
            extent_cam=pts[:: max(1, -(-len(pts) // EXTENT_POINTS))] if len(pts) else None,
        )
        if n_full >= params.min_layer_points:
            sample, stride = cloud.evidence_sample(sub, params.band_m, ep.cell_range_m[1])
            c = replace(c, evidence=GridEvidence(), sample=thin(sample, stride, ep, rng))
        out.append(c)
    return out


def score_skipped(
    scored: list[LayerCandidate],
    evidence_params: EvidenceParams | None = None,
    which: list[int] | None = None,
) -> list[LayerCandidate]:
    """The candidates with the full evidence of those `score_candidates` skipped (of the
    indices `which` only, where given)."""
    from perception.layer_evidence import grid_evidence

    out = []
    for i, c in enumerate(scored):
        if c.sample is not None and (which is None or i in which):
            c = replace(
                c, evidence=grid_evidence(*c.sample, evidence_params), bound=None, sample=None
            )
        out.append(c)
    return out


def segment_semantic(
    frame: RGBDFrame,
    detector: LayerDetector,
    rng: np.random.Generator,
    params: LayerParams | None = None,
    search: LayerSearch | None = None,
    evidence_params: EvidenceParams | None = None,
) -> tuple[TopLayer, list[Detection]] | None:
    """The candidate plane that looks most like a rebar grid, with its detections.

    Candidates are scored by grid evidence (`perception.layer_evidence`); the detector runs
    on the winner, and on the next grids by score while it finds fewer than
    `min_detections` there. A flat layer gives way to its cage's outer layer in front of
    it where the detector reads the outer layer's two bar families after the evidence
    misread one (`_misread_outer_in_front`), or where a strip of it is measured
    (`_sparse_outer_in_front`: cut parallel to the layer). Returns None when no candidate
    is a grid (no cage in view), when the layer found is a curved one behind a strip of
    the cage's bars, or a flat one behind an outer layer with no crossing detected or its
    bars with their crossings hidden (`_outer_bars_in_front`; `_refuse_behind_strip`,
    `search.refusal`); `search.scored` holds every candidate's evidence and
    `search.chosen` the winner.
    """
    from perception.layer_evidence import EvidenceParams

    params = params or LayerParams()
    evidence_params = evidence_params or EvidenceParams()
    search = search if search is not None else LayerSearch()
    cloud = Cloud(frame, params.stride_px)
    found = _semantic_choice(cloud, detector, rng, params, search, evidence_params)
    if found is None:
        return None
    misread = _misread_outer_in_front(
        cloud, found[0], detector, search, params, rng, evidence_params
    )
    if misread is not None:
        return misread
    sparse = _sparse_outer_in_front(cloud, found[0], search, params, evidence_params)
    outer = None if sparse is None else sparse[0]
    if sparse is not None and search.chosen is not None:
        strip = _outer_strip_layer(cloud, detector, params, sparse[1])
        if strip is not None:
            search.notes.append(
                f"outer layer: the strip at {sparse[0].distance_m:.2f} m in front of the layer "
                f"at {search.scored[search.chosen].distance_m:.2f} m is tied, parallel to it "
                f"({len(strip[1])} crossing(s)); the layer behind is not tied through it"
            )
            # By identity: a candidate's `==` compares its arrays, which raises.
            search.chosen = next(k for k, c in enumerate(search.scored) if c is sparse[0])
            return strip
    under_range = outer is not None
    if outer is None:
        outer = _outer_bars_in_front(found[0], search, params, evidence_params)
    return _refuse_behind_strip(found, outer, search, params, evidence_params, under_range)


def _candidates_in_front(
    layer: TopLayer, search: LayerSearch, params: LayerParams, max_deg: float
) -> list[tuple[int, LayerCandidate]]:
    """The candidates (index, candidate) two bands nearer than a flat chosen `layer`'s
    nearest points and within `max_deg` of its plane, nearest first: where the outer-layer
    rules and `_cylinder_in_front` look. Empty for a curved layer or with no candidate
    chosen."""
    if layer.surface is not None or search.chosen is None or not len(layer.points_cam):
        return []
    chosen = search.scored[search.chosen]
    near = _nearest_m(layer)
    max_angle = np.deg2rad(max_deg)
    ahead = [
        (k, c)
        for k, c in enumerate(search.scored)
        if c is not chosen
        and c.distance_m < near - 2.0 * params.band_m
        and c.plane.angle_to(layer.plane) <= max_angle
    ]
    return sorted(ahead, key=lambda kc: kc[1].distance_m)


def _outer_bars_in_front(
    layer: TopLayer, search: LayerSearch, params: LayerParams, evidence_params: EvidenceParams
) -> LayerCandidate | None:
    """The nearest candidate in front of a flat `layer` that is its cage's outer layer seen
    without its crossings: two bands nearer than the layer's nearest points, parallel to
    it (`front_parallel_deg`), carrying both of its bar families cast onto its plane
    (`_same_families`), mostly on its bars (`min_coverage`) and spanning
    `OUTER_MIN_VIEW_SPAN` of the view both ways. None where there is none.

    A plate in front of a cage hid every crossing of its front layer, leaving that
    layer's bars in view round it (occ_plate tuning frame 890/0: both families, coverage
    0.99, 0.94 x 0.87 of the view, no crossing); the back layer seen through it was the
    only grid and was tied (2 false crossings). A pipe across the view carries a family
    too, but spans a strip of it (0.26 of its height on occ_pipe 897/1 and 899/1), and a
    plate's own edges are not on bars (coverage 0.25-0.37)."""
    ahead = _candidates_in_front(layer, search, params, params.front_parallel_deg)
    if not ahead or search.chosen is None:
        return None
    chosen = search.scored[search.chosen]
    for _, c in ahead:
        if (
            not c.evidence.is_grid
            and two_families(c, evidence_params)
            and c.evidence.coverage >= evidence_params.min_coverage
            and min(c.view_span) >= OUTER_MIN_VIEW_SPAN
            and _same_families(c, chosen, layer.plane.n)
        ):
            return c
    return None


def _misread_outer_in_front(
    cloud: Cloud,
    layer: TopLayer,
    detector: LayerDetector,
    search: LayerSearch,
    params: LayerParams,
    rng: np.random.Generator,
    evidence_params: EvidenceParams,
) -> tuple[TopLayer, list[Detection]] | None:
    """The cage's outer layer in front of a flat `layer`, where the grid evidence read one
    of its two bar families wrong and the detector reads both: the tying layer, in place
    of the layer behind it. None where there is no such layer.

    The candidate lies two bands nearer than the layer's nearest points, parallel to it
    (`front_parallel_deg`), fills the view both ways (`OUTER_GRID_MIN_VIEW_SPAN`), is
    periodic and covered as a grid must be (`min_periodicity`, `min_coverage`) and carries
    one of the layer's families (`_matched_families`); and the detector run on it finds
    `min_detections` crossings with both of the layer's bar families
    (`OUTER_FAMILY_TOL_DEG`). The evidence's second family is the strongest direction
    after the first, and on a front mesh of 20-32 mm bars at 1.3 m it read 22 deg from
    the first: no grid, and the back layer was tied through it (bars_20_32mm tuning frame
    894/0: 32 false crossings, the front layer's 23 missed; the detector there reads both
    families and finds all 23). Without the detector's two families nothing changes: a
    tool's frame of pipes carries the cage's ways too, but covers a patch of the view."""
    ahead = _candidates_in_front(layer, search, params, params.front_parallel_deg)
    if not ahead or search.chosen is None:
        return None
    chosen = search.scored[search.chosen]
    ways = chosen.evidence.bar_directions
    if len(ways) != 2:
        return None
    for k, c in ahead:
        if not (
            not c.evidence.is_grid
            and min(c.view_span) >= OUTER_GRID_MIN_VIEW_SPAN
            and c.evidence.periodicity >= evidence_params.min_periodicity
            and c.evidence.coverage >= evidence_params.min_coverage
            and bool(_matched_families(c, chosen).any())
        ):
            continue
        top = cloud.layer(c.plane, params.band_m, "semantic")
        state = _detector_state(detector)
        dets = detector.detect(top)
        read = tuple(getattr(detector, "last_bar_directions", ()))
        if len(dets) >= params.min_detections:
            both = _directions_matched(read, ways)
            if len(both) == 2 and both.all() and _directions_matched(ways, read).all():
                search.notes.append(
                    f"outer layer: candidate {k} at {c.distance_m:.2f} m, in front of the grid "
                    f"at {chosen.distance_m:.2f} m, carries its two bar families as the "
                    f"detector reads them ({len(dets)} crossings; the evidence read its "
                    f"families {c.evidence.angle_deg:.0f} deg apart); the layer behind is "
                    "not tied through it"
                )
                search.chosen = k
                return _chosen(cloud, top, dets, detector, params, rng, search, evidence_params)
        _restore_detector(detector, state)
    return None


def _outer_strip_layer(
    cloud: Cloud, detector: LayerDetector, params: LayerParams, plane: Plane
) -> tuple[TopLayer, list[Detection]] | None:
    """The outer layer cut on `plane` (`_sparse_outer_in_front`), with its detections;
    None where the detector finds none there."""
    top = cloud.layer(plane, params.band_m, "semantic")
    dets = detector.detect(top)
    if not dets:
        return None
    # The mid-plane through a strip's few crossings tilts as its plane did: both take the
    # grid's normal, each through its own points (`_retilted`).
    return _retilted(_with_mid_plane(top, detector), plane.n, detector), dets


def _semantic_choice(
    cloud: Cloud,
    detector: LayerDetector,
    rng: np.random.Generator,
    params: LayerParams,
    search: LayerSearch,
    evidence_params: EvidenceParams,
) -> tuple[TopLayer, list[Detection]] | None:
    """`segment_semantic`'s choice, before a curved layer is checked against the strips
    in front of it."""
    if len(cloud.sub_points) < 50:
        search.notes.append("too few valid depth points")
        return None
    scored = score_candidates(cloud, params, rng, evidence_params, notes=search.notes)
    search.scored = scored
    fallback: tuple[int, TopLayer, list[Detection]] | None = None
    fallback_state: dict[str, object] = {}
    tried: set[int] = set()
    order = _choice_order(scored, params)
    outer = _outer_pick(scored, params)
    while order:
        i = order.pop(0)
        if i in tried:
            continue
        tried.add(i)
        front = _grid_in_front(scored, i, tried, params)
        if front is not None:
            search.notes.append(
                f"candidate {i} at {scored[i].distance_m:.2f} m not tried: it lies behind the "
                f"grid at {scored[front].distance_m:.2f} m, which carries its bars and fills "
                "the view (too few crossings detected there); it is not tied through it"
            )
            continue
        top = cloud.layer(scored[i].plane, params.band_m, "semantic")
        state = _detector_state(detector)
        dets = detector.detect(top)
        top, dets = _thick_bars_retry(cloud, top, dets, detector, params)
        search.candidates.append(
            {"d": top.plane.d, "points": float(len(top.points_cam)), "detections": float(len(dets))}
        )
        # The outer layer of a grid is the tying layer however few crossings it shows:
        # the layer behind it is never tied through it.
        if len(dets) >= params.min_detections or i == outer:
            search.chosen = i
            return _chosen(cloud, top, dets, detector, params, rng, search, evidence_params)
        if fallback is None:
            fallback = (i, top, dets)
            fallback_state = _detector_state(detector)
        _restore_detector(detector, state)
        if any(c.sample is not None for c in scored):
            # The winner was chosen without the skipped candidates; the next ones are taken
            # by score, so score those now (as without pruning).
            scored = score_skipped(scored, evidence_params)
            search.scored = scored
            order = [j for j in _choice_order(scored, params) if j not in tried]
            outer = _outer_pick(scored, params)
            if fallback is not None and outer == fallback[0]:
                # The grid scored now has the candidate tried first as its outer layer
                # (it was the best grid while the rest were unscored): that one is tied.
                search.chosen = outer
                _restore_detector(detector, fallback_state)
                return _chosen(
                    cloud, fallback[1], fallback[2], detector, params, rng, search, evidence_params
                )
    if fallback is None:
        curved = _curved_from_strips(cloud, scored, detector, params, rng, evidence_params, search)
        if curved is not None:
            return curved
        return _paired_layers(cloud, scored, detector, params, rng, evidence_params, search)
    # The grid evidence stands even where the detector finds few crossings (a box-only
    # detector on an unfamiliar view): the best grid is still the tying layer.
    search.chosen = fallback[0]
    _restore_detector(detector, fallback_state)
    return _cylinder_before_grid(
        cloud, fallback[1], fallback[2], detector, params, rng, search, evidence_params
    )


def _grid_in_front(
    scored: list[LayerCandidate], i: int, tried: set[int], params: LayerParams
) -> int | None:
    """A grid tried before candidate `i` that is the outer layer of its cage: nearer by two
    bands, parallel to it (`front_parallel_deg`), carrying its two bar families and
    filling the view both ways (`OUTER_GRID_MIN_VIEW_SPAN`). The detector found too few
    crossings there (crossings under the camera's range, say), and the next grid by score
    is the layer behind it: tied, the tool goes through the outer layer (d435_near tuning
    seed 666/1: the front grid at 0.37 m scored best, the detector kept too few of its 7
    crossings, and the back layer at 0.64 m was tied, 6 false crossings)."""
    c = scored[i]
    max_angle = np.deg2rad(params.front_parallel_deg)
    for t in tried:
        g = scored[t]
        if t == i or not g.evidence.is_grid:
            continue
        if g.plane.angle_to(c.plane) > max_angle or min(g.view_span) < OUTER_GRID_MIN_VIEW_SPAN:
            continue
        if abs(c.plane.d - g.plane.d) < 2.0 * params.band_m or g.distance_m >= c.distance_m:
            continue
        if _same_families(g, c):
            return t
    return None


def _chosen(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
    rng: np.random.Generator,
    search: LayerSearch,
    evidence_params: EvidenceParams,
) -> tuple[TopLayer, list[Detection]]:
    """The chosen plane's layer as it is tied: with its mid-plane, the cylinder through
    it where that holds clearly more (`_curved_or_flat`) or the column cage in front of
    it (`_cylinder_in_front`, `_cylinder_before_grid`), stepped where a parallel layer
    beside it carries its bars and that holds clearly more than both (`_stepped_or_flat`),
    its bars held whole
    (`_whole_bars`) after the cylinder test: a curved layer seen as a plane has a deep
    extent, and a re-cut to it would hold the crossings the cylinder is chosen for."""
    flat, flat_dets = _with_mid_plane(top, detector), dets
    flat_state, chosen = _detector_state(detector), search.chosen
    top, dets = _curved_or_flat(cloud, flat, flat_dets, detector, params, rng, search)
    # A cylinder through the chosen plane bends round a step; a column cage's strips side
    # by side read as steps: the step is tied where it holds clearly more than the cylinder
    # too. A column cage in front of the plane (below) makes the plane no tying layer.
    rival = None if top.surface is None else (top, dets)
    if top.surface is None:
        top, dets = _cylinder_in_front(
            cloud, top, dets, detector, params, rng, search, evidence_params
        )
    if top.surface is None:
        top, dets = _cylinder_before_grid(
            cloud, top, dets, detector, params, rng, search, evidence_params
        )
    if rival is not None or top.surface is None:
        curved_state, curved_chosen = _detector_state(detector), search.chosen
        _restore_detector(detector, flat_state)
        stepped = _stepped_or_flat(cloud, flat, flat_dets, detector, params, search, chosen, rival)
        if stepped[0] is not flat:
            search.chosen = chosen
            return stepped
        _restore_detector(detector, curved_state)
        search.chosen = curved_chosen
    top, dets = _whole_bars(cloud, top, dets, detector, params)
    tilted = _parallel_tilt(top, detector, search)
    if tilted is top:
        tilted = _bar_axes_tilt(top, detector, search)
    return tilted, dets


def _stepped_or_flat(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
    search: LayerSearch,
    chosen_index: int | None,
    rival: tuple[TopLayer, list[Detection]] | None = None,
) -> tuple[TopLayer, list[Detection]]:
    """The chosen flat layer, or the stepped layer of it and a parallel candidate beside it
    (`perception.stepped_layers`) where that holds more crossings (`STEP_MIN_GAIN`)
    and no band of invalid depth lies in front of it (the side beside would be the layer
    behind an outer one nearer than the camera measures). Tried nearest step first; the
    detector's measurements stay those of the layer returned. With `rival` (a cylinder
    through the chosen plane, with its crossings) it must also hold more crossings on its
    surface (`on_surface`) than that does: a cylinder bent round a step finds the same
    crossings with its surface off them by up to 2 cm, read 5-9 px off; and the cylinder
    must not explain the frame's bands of unmeasured depth better (`_range_explainer`)."""
    from perception.near_occluders import bands_in_front
    from perception.stepped_layers import (
        STEP_MAX_ANGLE_DEG,
        STEP_MIN_BESIDE_POINTS,
        STEP_MIN_BESIDE_SHARE,
        STEP_MIN_GAIN,
        STEP_MIN_SIDE_CROSSINGS,
        STEP_RANGE_M,
        regather_sides,
        split_sides,
        step_between,
    )

    if chosen_index is None or not params.curved or len(dets) < 1:
        return top, dets
    directions = [np.asarray(a) for a in getattr(detector, "last_bar_directions", ())]
    if len(directions) != 2:
        return top, dets
    chosen = search.scored[chosen_index].plane
    base = top.mid_plane if top.mid_plane is not None else top.plane
    own_on = np.abs(chosen.distance(cloud.sub_points)) <= params.band_m
    own_region = _region_at_samples(cloud, own_on)

    def beside_chosen(on: npt.NDArray[np.bool_], step: float) -> npt.NDArray[np.bool_]:
        # The points `on` (a band `step` behind the chosen one) outside the chosen layer's
        # region and its shadow: seen obliquely, its back layer shows beside its pixels too.
        return on & ~_hidden_at_samples(cloud, own_on, step, chosen.n, own_region)

    steps: list[_StepTry] = []
    for j, c in enumerate(search.scored):
        step = float(c.plane.d - chosen.d)
        if j == chosen_index or not STEP_RANGE_M[0] <= abs(step) <= STEP_RANGE_M[1]:
            continue
        if np.degrees(c.plane.angle_to(chosen)) > STEP_MAX_ANGLE_DEG:
            continue
        on = np.abs(c.plane.distance(cloud.sub_points)) <= params.band_m
        # The far side's band also holds the near side's back layer where the step is as
        # deep as the layer gap: its points beside the near side's pixels (and their
        # shadow) are the far side, the rest lies behind the near side. `beside`: the far
        # side's points outside the near side's region.
        if step > 0:
            own, other = own_on, beside_chosen(on, step)
            far_on, beside = on, other
        else:
            other_region = _region_at_samples(cloud, on)
            hidden = _hidden_at_samples(cloud, on, -step, chosen.n, other_region)
            own, other = own_on & ~hidden, on
            far_on, beside = own_on, own & ~other
        n_beside = int(beside.sum())
        if n_beside < STEP_MIN_BESIDE_POINTS or n_beside < STEP_MIN_BESIDE_SHARE * far_on.sum():
            # A chosen plane tilted across the step spans both sides' pixels, and nothing
            # of the other side lies beside it; it passes through the other side's band
            # where it bridges the step (a layer behind it, a band or more back, shares
            # no points with it): the chosen plane's points off the other side's band are
            # its own side (stepped report frame 1/1: a plane tilted 2.1 deg across a 45 mm
            # step, 442 of the far side's 5628 points in its band, 6 of 14 crossings tied).
            if int((own_on & on).sum()) >= STEP_MIN_BESIDE_POINTS:
                steps.append(_StepTry(2, abs(step), step, own_on & ~on, on, "across"))
            continue
        # A near side in front of the chosen plane's points: the plane ties the layer
        # behind it there (its back layer, as deep as the step), and the step is taken
        # with the crossings it finds, not only where it finds more.
        through = step < 0 and int((own_on & other_region).sum()) >= STEP_MIN_BESIDE_POINTS
        kind: StepKind = "through" if through else "beside"
        steps.append(_StepTry(0 if through else 2, abs(step), step, own, other, kind))
    # The other side may be too small to be a candidate plane of its own (a strip of it
    # at the view's edge), and a candidate fitted through a side and its crank tilts: the
    # densest layers parallel to the chosen one among the points beside its pixels are
    # tried too, densest first, after the near sides the chosen plane is tied through and
    # before the other candidates (nearest step first).
    for rank, side in enumerate(_beside_planes(cloud, chosen, own_region, params)):
        step = float(side.d - chosen.d)
        on = np.abs(side.distance(cloud.sub_points)) <= params.band_m
        other = beside_chosen(on, step)
        # A layer behind the chosen one shows a few of its points beside the chosen layer's
        # region at the region's edge (a back layer 0.285 m behind: 314 of its 8946,
        # bars_20_32mm frame 1347/0, 3 false crossings); a side of a step has most there.
        if STEP_RANGE_M[0] <= abs(step) and other.sum() >= STEP_MIN_BESIDE_SHARE * on.sum():
            # Densest first: a crank's bars make a thin layer between the two sides.
            steps.append(_StepTry(1, float(rank), step, own_on, other, "beside"))
    # Crossings off the chosen plane: it may bridge a step, both sides in its band (a
    # plane tilted a few degrees across a 50 mm step), and its own points are split into
    # the two sides first.
    flat_on = on_surface(top, dets)
    if flat_on <= len(dets) - STEP_MIN_GAIN:
        # Two surfaces less than a bar apart beyond the layer's own band are its bars at
        # two depths (a mesh of 20 and 32 mm bars reads its ridges off its plane, and
        # split at a 30 mm "step": bars_20_32mm tuning frame 248/1, 1 false crossing).
        thickest = max(
            (float(b.diameter_m) for b in getattr(detector, "last_bar_sets", ())), default=0.0
        )
        min_step = STEP_RANGE_M[0] + thickest
        # The plane's band holds each side only where it passes near it, and the split of
        # its points reads the step short (a 41 mm step read 25 mm): the split is looked
        # for down to a fraction of the least step, and the step read again on the sides
        # gathered off the band (`regather_sides`).
        split = split_sides(
            chosen, cloud.sub_points[own_on], directions, SPLIT_READS_SHORT * min_step
        )
        if split is not None:
            before_cut, beyond_cut, sides = regather_sides(
                split, cloud.sub_points, own_on, params.band_m
            )
            step = 0.0 if sides is None else float(sides[1].d - sides[0].d)
            # The larger side is the chosen one, the step taken from it to the other.
            if int(beyond_cut.sum()) > int(before_cut.sum()):
                before_cut, beyond_cut, step = beyond_cut, before_cut, -step
            if min_step <= abs(step) <= STEP_RANGE_M[1]:
                steps.append(_StepTry(-1, 0.0, step, before_cut, beyond_cut, "split"))
    rival_on = None if rival is None else on_surface(*rival)
    rival_explains = None if rival is None else _range_explainer(cloud, rival[0])
    flat_state = _detector_state(detector)
    tried = 0
    for t in sorted(steps, key=lambda t: (t.priority, t.key)):
        if tried >= MAX_STEP_TRIES:
            break
        if t.step_m > 0 and _behind_another_side(cloud, t, steps, params, chosen.n):
            continue
        if t.step_m > 0 and _chosen_under_range_over(cloud, chosen, t.other):
            continue
        if _filled(cloud, t.other):
            continue
        tried += 1
        own_points, other_points = cloud.sub_points[t.own], cloud.sub_points[t.other]
        surface = step_between(base, own_points, other_points, t.step_m, directions)
        if surface is None:
            continue
        layer, step_dets = _stepped_detect(cloud, top, surface, detector, params)
        held = on_surface(layer, step_dets)
        # A side beside the chosen layer must add crossings: only a cage's bars show
        # them (a plate, a pipe or the tool's jaws do not), and a side of two or three
        # crossings at the view's edge is still to be tied (stepped tuning frame 1359/0:
        # 4 of 31 there, where `more_crossings` asked for 5 more). A split of the plane's
        # own points must put more of them on its surface, and hold nearly all of its own
        # there: on bent bars the readings spread off any surface, and a split that moves
        # a few onto its planes is no step (bent tuning frame 1390/0: 13 of 30 on the
        # plane, 17 of 30 on a split's sides, and one crossing lost).
        if t.kind == "through":
            gains = len(step_dets) >= params.min_detections
        elif t.kind == "split":
            gains = held >= flat_on + STEP_MIN_GAIN and held >= len(step_dets) - STEP_MIN_GAIN
        else:
            gains = len(step_dets) >= len(dets) + STEP_MIN_GAIN
        # The other side is a cage's side only with crossings of its own (a plate in
        # front, beside the chosen layer, held none: occ_plate frame 1337/0).
        gains = gains and _crossings_beyond(detector, layer) >= STEP_MIN_SIDE_CROSSINGS
        if rival_on is not None and rival_explains is not None:
            gains = gains and held >= rival_on + STEP_MIN_GAIN
            # A cylinder under the range where bars show no depth, and the step in range
            # there, explains them: the step is not taken (`_range_explainer`).
            gains = gains and not rival_explains(layer)
        if gains and not bands_in_front(
            cloud.frame,
            layer.layer_surface,
            layer.points_cam,
            getattr(detector, "last_bar_sets", ()),
        ):
            if t.kind == "split":
                search.notes.append(
                    f"stepped layer: the chosen plane bridges a step of {abs(t.step_m):.3f} m; "
                    f"its two sides hold {held} crossings on their surface against the "
                    f"plane's {flat_on} of {len(dets)}"
                )
            else:
                where = ", which cuts across it," if t.kind == "across" else " beside it"
                search.notes.append(
                    f"stepped layer: a parallel layer {abs(t.step_m):.3f} m "
                    f"{'behind' if t.step_m > 0 else 'in front of'} the chosen plane{where} "
                    f"carries its bars; the two hold {len(step_dets)} crossings against "
                    f"the plane's {len(dets)}"
                )
            return layer, step_dets
        _restore_detector(detector, flat_state)
    return top, dets


#: A plane's own points split into two sides are looked for down to this share of the
#: least step (`_stepped_or_flat`): the split reads it short.
SPLIT_READS_SHORT = 0.5


#: A crossing is on its layer's surface where its ridge reading (`Detection.ridge_mid_cam`)
#: lies within this height of the layer's median reading: the readings of a surface
#: through the bars spread 1-3 mm (MAD), those of a cylinder bent round a 64 mm step 8 mm
#: (stepped tuning frame 1360/0).
ON_SURFACE_TOL_M = 0.005


def on_surface(layer: TopLayer, dets: list[Detection]) -> int:
    """How many of the layer's crossings lie on its surface (`ON_SURFACE_TOL_M`); those
    without a ridge reading are not counted."""
    readings = [d.ridge_mid_cam for d in dets if d.ridge_mid_cam is not None]
    if not readings:
        return 0
    h = layer.layer_surface.to_uvh(np.asarray(readings, dtype=np.float64))[:, 2]
    return int((np.abs(h - np.median(h)) <= ON_SURFACE_TOL_M).sum())


StepKind = Literal["through", "beside", "split", "across"]


class _StepTry(NamedTuple):
    """A side of a step to try: tried by `priority`, then `key`; the step from the chosen
    plane to it (m, positive behind), the subsample points of each side (`own`, `other`)
    and where it came from (`StepKind`)."""

    priority: int
    key: float
    step_m: float
    own: npt.NDArray[np.bool_]
    other: npt.NDArray[np.bool_]
    kind: StepKind


#: Sides of a step detected (each a full cut and detection), in the order tried.
MAX_STEP_TRIES = 3
#: A side whose points fill more than this share of the subsample pixels of its image
#: region is a surface (a board, a plate), not a mesh: a mesh of 10 mm bars at 150 mm
#: fills 0.15-0.25 of its region, of 32 mm bars 0.4.
STEP_MAX_FILL = 0.6


def _filled(cloud: Cloud, side: npt.NDArray[np.bool_]) -> bool:
    """Whether the side's subsample points (`side`) fill its image region like a surface
    (`STEP_MAX_FILL`): the boards in front of a cage were tried as steps, a cut and two
    detections each (0.3-0.7 s on the occlusion preset's frames)."""
    from perception.stepped_layers import region_of

    region = region_of(cloud.frame, cloud.sub_idx[side])
    stride = cloud.stride_px
    # The subsample's pixel lattice within the region (valid or not).
    lattice = int(region[::stride, ::stride].sum())
    return lattice > 0 and int(side.sum()) > STEP_MAX_FILL * lattice


def _crossings_beyond(detector: LayerDetector, layer: TopLayer) -> int:
    """How many of the crossings the detector last found lie beyond the stepped layer's
    edge (on the side that is not the chosen plane's)."""
    from perception.stepped_layers import SteppedSurface

    surface = layer.surface
    crossings = getattr(detector, "last_crossings_cam", [])
    if not isinstance(surface, SteppedSurface) or not len(crossings):
        return 0
    uv = surface.to_uvh(np.asarray(crossings, dtype=np.float64))[:, :2]
    return int(surface.beyond(uv).sum())


def _region_at_samples(cloud: Cloud, on: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Per subsample point of `cloud`: whether it lies in the image region of the
    subsample points `on` (`stepped_layers.region_of`)."""
    return _samples_in_region(cloud, cloud.sub_idx[on])


def _samples_in_region(cloud: Cloud, pixel_idx: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
    """Per subsample point of `cloud`: whether it lies in the image region
    (`stepped_layers.region_of`) of the flat pixel indices `pixel_idx`."""
    from perception.stepped_layers import region_of

    return np.asarray(region_of(cloud.frame, pixel_idx).ravel()[cloud.sub_idx], bool)


def _hidden_at_samples(
    cloud: Cloud,
    on: npt.NDArray[np.bool_],
    depth_m: float,
    normal: npt.NDArray[np.float64],
    region: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.bool_]:
    """Per subsample point of `cloud`: whether it lies where the subsample points `on`
    hide a layer `depth_m` behind them: in their image region (`region`, when already
    read) or, for `depth_m` > 0, in that region moved `depth_m` behind along `normal`
    (unit, toward the camera) and reprojected, where such a layer shows by parallax."""
    hidden = _region_at_samples(cloud, on) if region is None else region
    if depth_m <= 0.0:
        return hidden
    intr = cloud.frame.intrinsics
    pts = cloud.sub_points[on] - depth_m * np.asarray(normal, dtype=np.float64)
    pts = pts[pts[:, 2] > 1e-6]
    u, v = np.rint(intr.project(pts)).astype(np.intp).T
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    return hidden | _samples_in_region(cloud, v[inside] * intr.width + u[inside])


def _behind_another_side(
    cloud: Cloud,
    side: _StepTry,
    steps: list[_StepTry],
    params: LayerParams,
    normal: npt.NDArray[np.float64],
) -> bool:
    """Whether most of a far side's points beside the chosen layer (`side.other`) lie
    behind the points of a nearer side (another of `steps`, a band or more nearer, in
    front of the chosen layer or behind it): in its image region or its shadow, that
    region moved back by the depth between them along `normal` (`_hidden_at_samples`).
    That is the other side's back layer (stepped tuning frame 1347/0: the far side's front
    failed its edge, and its back layer, 0.285 m behind the chosen plane, was tied, 16
    false crossings; 1392/1: the back layer of the near side in front of the chosen one
    showed beside the chosen layer by parallax, 2 false)."""
    n_other = int(side.other.sum())
    for t in steps:
        if t.step_m == 0.0 or t.step_m >= side.step_m - params.band_m:
            continue
        behind = _hidden_at_samples(cloud, t.other, side.step_m - t.step_m, normal)
        if int((side.other & behind).sum()) > 0.5 * n_other:
            return True
    return False


#: A far side is not tried where the chosen plane, carried over this share of its points'
#: pixels, lies nearer than the frame measures (`_chosen_under_range_over`).
STEP_UNDER_RANGE_SHARE = 0.5


def _chosen_under_range_over(cloud: Cloud, chosen: Plane, other: npt.NDArray[np.bool_]) -> bool:
    """Whether the chosen plane, along the rays to the subsample points `other` (a far
    side's), lies nearer than the depth sensor's minimum range (`RGBDFrame.min_range_m`;
    False where the frame does not give it) over `STEP_UNDER_RANGE_SHARE` of them: the
    chosen layer is not measured there, and what shows behind it is its back layer
    through the unmeasured mesh, not the far side of a step (d435_near tuning frame
    1932/1: the front layer at 0.28 m, in range over half the view; its back layer 0.21 m
    behind, beside it, was tied as a step's far side, 3 false crossings). The nearest
    depth measured is no stand-in for the range: carried over a far side seen obliquely,
    a step's near side passes nearer than anything in view (stepped tuning frames 1928/1,
    1931/0-1, 1932/1, 1936/1, 1939/0 lost their far sides with it)."""
    limit = cloud.frame.min_range_m
    pts = cloud.sub_points[other]
    if limit is None or not len(pts):
        return False
    under = _nearer_than(chosen, pts / np.maximum(pts[:, 2:3], 1e-9), limit)
    return bool(np.mean(under) >= STEP_UNDER_RANGE_SHARE)


#: Layers beside the chosen one tried as the other side of a step, densest first.
MAX_BESIDE_LAYERS = 3


def _stepped_detect(
    cloud: Cloud,
    top: TopLayer,
    surface: SteppedSurface,
    detector: LayerDetector,
    params: LayerParams,
) -> tuple[TopLayer, list[Detection]]:
    """The stepped layer's detections, and the layer with its sides moved to their
    crossings' ridge readings (`refit_through_ridges`) where that finds at least as many."""
    from perception.stepped_layers import refit_through_ridges, stepped_cut

    def cut(s: SteppedSurface) -> TopLayer:
        mask, points, idx = stepped_cut(cloud.frame, s, params.band_m)
        return TopLayer(cloud.frame, top.plane, mask, points, idx, "stepped", surface=s)

    layer = cut(surface)
    dets = detector.detect(layer)
    ridges = [np.asarray(d.ridge_mid_cam) for d in dets if d.ridge_mid_cam is not None]
    refit = refit_through_ridges(surface, ridges)
    if refit is None:
        return layer, dets
    state = _detector_state(detector)
    layer2 = cut(refit)
    dets2 = detector.detect(layer2)
    if len(dets2) >= len(dets):
        return layer2, dets2
    _restore_detector(detector, state)
    return layer, dets


def _beside_planes(
    cloud: Cloud, chosen: Plane, own_region: npt.NDArray[np.bool_], params: LayerParams
) -> list[Plane]:
    """The planes parallel to `chosen` through the densest layers (up to
    `MAX_BESIDE_LAYERS`, a band apart, each of at least `STEP_MIN_BESIDE_POINTS` points) of
    the subsample points outside the chosen layer's pixels (`own_region`, per subsample
    point) at a step's distance from it (`STEP_RANGE_M`)."""
    from perception.stepped_layers import STEP_MIN_BESIDE_POINTS, STEP_RANGE_M

    pts = cloud.sub_points[~own_region]
    h = chosen.distance(pts)
    near = (np.abs(h) >= STEP_RANGE_M[0]) & (np.abs(h) <= STEP_RANGE_M[1])
    if int(near.sum()) < STEP_MIN_BESIDE_POINTS:
        return []
    pts, h = pts[near], h[near]
    bins = np.arange(-STEP_RANGE_M[1], STEP_RANGE_M[1] + params.bin_m, params.bin_m)
    hist, edges = np.histogram(h, bins=bins)
    # Points within a band of each bin's centre; peaks a band apart.
    half = max(1, int(round(params.band_m / params.bin_m)))
    mass = np.convolve(hist, np.ones(2 * half + 1, dtype=np.int64), mode="same")
    peaks, _ = find_peaks(np.r_[0, mass, 0], distance=2 * half)
    peaks = [k - 1 for k in peaks if mass[k - 1] >= STEP_MIN_BESIDE_POINTS]
    out = []
    for k in sorted(peaks, key=lambda j: -mass[j])[:MAX_BESIDE_LAYERS]:
        # The two sides of a step are parallel: the other side is the chosen plane moved by
        # its points' median height (a plane fitted to a strip at the view's edge, cranked
        # bars and all, tilted 5 deg and sat 3 cm off).
        offset = 0.5 * (edges[k] + edges[k + 1])
        for _ in range(2):
            band = np.abs(h - offset) <= params.band_m
            offset = float(np.median(h[band]))
        out.append(Plane(chosen.n, chosen.d - offset))
    return out


#: Strips in front of a flat winner tried as the near side of a column cage, nearest first.
MAX_FRONT_STRIPS = 2


def _cylinder_in_front(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
    rng: np.random.Generator,
    search: LayerSearch,
    evidence_params: EvidenceParams,
) -> tuple[TopLayer, list[Detection]]:
    """The flat winner, or the column cage in front of it: a grid nearer than the winner's
    nearest points by two bands and carrying one of its bar families (`_matched_families`:
    the cage's longitudinal bars) is tried as the seed of a cylinder (`_curved_or_flat`);
    the cylinder is tied where it holds `min_detections` and its layer passes the grid
    floor (`_curved_is_grid`). A flat cage's outer layer, parallel in front, seeds no
    cylinder (its points lie on a line across either axis), and the outer-layer rules
    have it.

    Why: the plane a RANSAC cut takes through a column cage's far side, seen through the
    gaps of its near side, can outscore the near side's strip. A 0.26 m cage at 0.7 m was
    tied through its near side: its far side tilted 19 deg, 16 false crossings and none of
    the 7 in front (cylinder tuning seed 300). The far side can lie parallel to the strip
    too, which the outer-layer rules pass by where the strip is a grid this narrow
    (cylinder tuning frame 1007/1: 5 deg, 23 false crossings, the 10 in front missed).
    Strips below the floor are not tried: the tool's jaws at 0.29 m (two crossings, 50 deg
    to the cage) seeded a 1 m cylinder through the cage with 7 crossings (occ_jaw tuning
    seed 302), and a pipe across the cage one of 6, 4 of them false (occ_pipe 314)."""
    if not params.curved or search.chosen is None:
        return top, dets
    winner = search.scored[search.chosen]
    # At any angle to the winner: `angle_to` is at most 90 deg.
    strips = [
        (i, c)
        for i, c in _candidates_in_front(top, search, params, 90.0)
        if c.evidence.is_grid and _matched_families(c, winner).any()
    ][:MAX_FRONT_STRIPS]
    state = _detector_state(detector)
    n_notes = len(search.notes)
    for i, c in strips:
        strip = cloud.layer(c.plane, params.band_m, "semantic")
        strip_dets = detector.detect(strip)
        curved, curved_dets = _curved_or_flat(
            cloud, _with_mid_plane(strip, detector), strip_dets, detector, params, rng, search
        )
        if (
            curved.surface is not None
            and len(curved_dets) >= params.min_detections
            and _curved_is_grid(cloud, curved, params, rng, evidence_params)
        ):
            search.notes.append(
                f"column cage in front: the strip at {c.distance_m:.2f} m, "
                f"{np.degrees(c.plane.angle_to(top.plane)):.0f} deg to the plane chosen "
                f"behind it, is the near side of a cylinder with {len(curved_dets)} crossings"
            )
            search.chosen = i
            return curved, curved_dets
        # A cylinder not taken leaves no note of it.
        del search.notes[n_notes:]
        _restore_detector(detector, state)
    return top, dets


#: A flat layer whose mid-plane could not be fitted through its crossings (fewer than six,
#: or not spread both ways: a close view) takes the normal of a grid behind it within
#: PARALLEL_MAX_DEG of its own.
PARALLEL_MAX_DEG = 6.0


def _parallel_tilt(top: TopLayer, detector: LayerDetector, search: LayerSearch) -> TopLayer:
    """The chosen layer tilted to the normal of the grid behind it where its own tilt is
    poorly read: a cage's layers are tied parallel, and a layer seen close up shows two or
    three bars a family, whose fit tilts 2-5 deg (d435_near tuning seeds 233, 239 and 243
    at 0.28 m: 2.4, 2.2 and 4.6 deg) where the plane through the grid behind, spanning
    more of the view, reads within 0.5-0.8 deg. Its plane and mid-plane keep their offsets through
    the layer's points and crossings; its band and detections are not re-cut."""
    if top.surface is not None or getattr(detector, "last_mid_plane_fitted", True):
        return top
    chosen = search.chosen
    n = top.plane.n
    behind = [
        c
        for i, c in enumerate(search.scored)
        if i != chosen
        and c.evidence.is_grid
        and c.plane.d > top.plane.d
        and np.degrees(c.plane.angle_to(top.plane)) <= PARALLEL_MAX_DEG
    ]
    if not behind:
        return top
    grid = max(behind, key=lambda c: c.evidence.crossings)
    m = grid.plane.n if float(grid.plane.n @ n) > 0 else -grid.plane.n
    tilted = _retilted(top, m, detector)
    search.notes.append(
        f"tilt: the tying layer's few crossings read its tilt poorly; it takes the normal "
        f"of the grid behind it at {grid.distance_m:.2f} m "
        f"({np.degrees(tilted.plane.angle_to(top.plane)):.1f} deg from its own)"
    )
    return tilted


def _retilted(top: TopLayer, normal: npt.NDArray[np.float64], detector: LayerDetector) -> TopLayer:
    """`top` with its plane and mid-plane turned to `normal` (unit, on the plane's side),
    each keeping its offset: the plane through the median of the layer's points, the
    mid-plane through the median of the crossings (its own point where none)."""
    plane = _plane_through(top.points_cam, normal)
    mid = top.mid_plane
    if mid is not None:
        crossings = getattr(detector, "last_crossings_cam", [])
        anchor = np.asarray(crossings) if len(crossings) else (-mid.d * mid.n)[None]
        mid = _plane_through(anchor, normal)
    return replace(top, plane=plane, mid_plane=mid)


def _plane_through(points: npt.NDArray[np.float64], normal: npt.NDArray[np.float64]) -> Plane:
    """The plane with `normal` through the median of `points` (N, 3) along it."""
    return Plane(normal.copy(), -float(np.median(points @ normal)))


#: A bar's axis is read from its points (`_bar_axes_tilt`) where it holds this many of
#: the layer's full-resolution points over this length (m); a family's direction is the
#: length-weighted mean of its bars' axes.
AXIS_MIN_POINTS = 2000
AXIS_MIN_LENGTH_M = 0.15
#: ... and the normal across the two families' axes is taken within this of the plane's.
AXIS_TILT_MAX_DEG = 8.0


def _bar_axes_tilt(top: TopLayer, detector: LayerDetector, search: LayerSearch) -> TopLayer:
    """The chosen flat layer tilted to the normal across its two bar families' axes, where
    its mid-plane could not be fitted through its crossings and no grid behind lends it
    one (`_parallel_tilt`). A plane fitted to a layer's few bars seen close up tilts by
    where they lie: one family's front faces are a bar diameter nearer than the other's,
    and with two or three bars a family the fit leans toward whichever lies off centre
    (d435_near tuning seeds 508/1, 512/1, 529/1 and 558/1 at 0.32 m, tied as paired
    layers: 2.0-2.5 deg off). Each bar's axis, the main direction of its points, does not
    depend on its diameter: the normal across the two families' axes read 0.2-0.6 deg
    off there. Its plane and mid-plane keep their offsets through the layer's points and
    crossings."""
    if top.surface is not None or getattr(detector, "last_mid_plane_fitted", True):
        return top
    bar_sets = list(getattr(detector, "last_bar_sets", ()))
    if len(bar_sets) != 2 or not len(top.points_cam):
        return top
    uv = PlaneSurface(top.plane).to_uvh(top.points_cam)[:, :2]
    axes = []
    for bars in bar_sets:
        total = np.zeros(3)
        for offset in bars.offsets_m:
            on = np.abs(uv @ bars.normal - offset) < 0.4 * bars.diameter_m
            if on.sum() < AXIS_MIN_POINTS:
                continue
            p = top.points_cam[on]
            p = p - p.mean(axis=0)
            axis = np.linalg.eigh(p.T @ p)[1][:, -1]
            length_m = float(np.ptp(p @ axis))
            if length_m < AXIS_MIN_LENGTH_M:
                continue
            if total @ axis < 0:
                axis = -axis
            total += length_m * axis
        if not total.any():
            return top
        axes.append(total / np.linalg.norm(total))
    m = np.cross(axes[0], axes[1])
    if np.linalg.norm(m) < np.sin(np.deg2rad(60.0)):
        return top  # the families' axes are not at a grid's angle
    m /= np.linalg.norm(m)
    n = top.plane.n
    if float(m @ n) < 0:
        m = -m
    tilt_deg = float(np.degrees(np.arccos(min(1.0, float(m @ n)))))
    if tilt_deg > AXIS_TILT_MAX_DEG:
        return top
    search.notes.append(
        f"tilt: the tying layer's few crossings read its tilt poorly; it takes the normal "
        f"across its bars' axes ({tilt_deg:.1f} deg from its own)"
    )
    return _retilted(top, m, detector)


#: Strips (candidates with two bar families but below the grid floor) tried as the seed
#: of a cylinder when no plane is a grid, nearest first.
MAX_CURVE_SEEDS = 3


def _curved_from_strips(
    cloud: Cloud,
    scored: list[LayerCandidate],
    detector: LayerDetector,
    params: LayerParams,
    rng: np.random.Generator,
    evidence_params: EvidenceParams,
    search: LayerSearch,
    clear_of: Plane | None = None,
) -> tuple[TopLayer, list[Detection]] | None:
    """A cylindrical cage seen close up: the plane through it holds a strip too narrow to
    read as a grid (two or three longitudinal bars: no periodicity). A candidate with two
    bar families at a grid's angle seeds a cylinder along each family; the cylinder's layer
    must itself pass the grid floor and hold `min_detections` crossings, and with
    `clear_of` (a plane behind the strips) every crossing must lie two bands in front of
    that plane."""
    if not params.curved:
        return None
    from perception.curved_layers import cylinder_layer

    seeds = sorted(
        (c for c in scored if two_families(c, evidence_params)),
        key=lambda c: c.distance_m,
    )[:MAX_CURVE_SEEDS]
    best: tuple[TopLayer, list[Detection]] | None = None
    best_state: dict[str, object] = {}
    best_behind = True
    for seed in seeds:
        directions = [np.asarray(a) for a in seed.evidence.bar_directions]
        surface = _best_cylinder(cloud, seed.plane, directions, params, rng)
        if surface is None:
            continue
        layer = cylinder_layer(cloud.frame, surface, params.band_m)
        if not _curved_is_grid(cloud, layer, params, rng, evidence_params):
            continue
        layer, dets = _refined_cylinder(cloud, layer, detector, params)
        if clear_of is not None and not _clear_in_front(detector, clear_of, params.band_m):
            continue
        if len(dets) < params.min_detections:
            continue
        # A cylinder behind a strip of the cage's bars is refused (`_refuse_behind_strip`):
        # one seeded by a far strip gives way to one that is not, however many crossings
        # it holds (cylinder_tof tuning frame 463/1: on one RANSAC draw in eight, the strip
        # at 1.18 m seeded a 1.0 m cylinder of 15 crossings, behind the strip at 0.59 m
        # whose own 0.6 m cylinder held 11, and the frame was refused).
        behind = _strip_in_front(layer, search.scored, params, evidence_params) is not None
        if (
            best is None
            or (best_behind and not behind)
            or (behind == best_behind and len(dets) > len(best[1]))
        ):
            best, best_state, best_behind = (layer, dets), _detector_state(detector), behind
    if best is not None:
        # The detector's measurements are the returned layer's, not the last seed's.
        _restore_detector(detector, best_state)
        assert isinstance(best[0].surface, CylinderSurface)
        grids = "no plane is a grid" if clear_of is None else "a plane far behind is a grid"
        search.notes.append(
            f"curved layer: {grids}, but a cylinder of radius {best[0].surface.radius_m:.3f} m "
            f"through a strip in front is, with {len(best[1])} crossings"
        )
    return best


def _clear_in_front(detector: LayerDetector, plane: Plane, band_m: float) -> bool:
    """Whether every crossing the detector last found lies two bands nearer the camera
    than `plane` (none found: no)."""
    crossings = getattr(detector, "last_crossings_cam", [])
    if not len(crossings):
        return False
    p = np.asarray(crossings, np.float64)
    # Heights toward the camera: the camera (origin) is on the side where n.x + d > 0.
    heights = (p @ plane.n + plane.d) * np.sign(plane.d)
    return bool(np.all(heights > 2.0 * band_m))


def _cylinder_before_grid(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
    rng: np.random.Generator,
    search: LayerSearch,
    evidence_params: EvidenceParams,
) -> tuple[TopLayer, list[Detection]]:
    """The chosen flat grid, or a column cage in front of it: where strips below the grid
    floor with two bar families and `OUTER_MIN_CROSSINGS` crossings lie two bands nearer
    than the grid's nearest points, they seed cylinders as where no plane is a grid
    (`_curved_from_strips`), and one is tied where every crossing of it lies two bands in
    front of the grid.

    Why: a ToF camera reads a wall 1.5 m behind a small column cage as a grid of the
    pixel axes, while the cage's near strips, 0.5 m from the camera, show two to four
    crossings each; the wall was tied: 3 false crossings, none of the cage's (cylinder_tof
    tuning seed 463/1). The clearance keeps the flat cage where a strip in front of it
    (the tool's jaws, a pipe) seeds a cylinder through that cage, which takes the cage's
    own crossings for its own (occ_jaw tuning seed 302/0, occ_pipe 314/1)."""
    if not params.curved or not len(top.points_cam) or search.chosen is None:
        return top, dets
    front = [
        c
        for c in _strips_ahead(top, search.scored, params, evidence_params)
        if not c.evidence.is_grid and c.plane.d < top.plane.d
    ]
    if not front:
        return top, dets
    state = _detector_state(detector)
    chosen = search.chosen
    curved = _curved_from_strips(
        cloud, front, detector, params, rng, evidence_params, search, clear_of=top.plane
    )
    if curved is None:
        _restore_detector(detector, state)
        search.chosen = chosen
        return top, dets
    search.chosen = None
    return curved


#: Two candidates below the floor whose planes lie at most this far apart (m) can be the
#: two layers of one cage (layer gaps are 0.1-0.3 m).
PAIR_MAX_GAP_M = 0.5


def _paired_layers(
    cloud: Cloud,
    scored: list[LayerCandidate],
    detector: LayerDetector,
    params: LayerParams,
    rng: np.random.Generator,
    evidence_params: EvidenceParams,
    search: LayerSearch,
) -> tuple[TopLayer, list[Detection]] | None:
    """Where no candidate is a grid: the nearer of two parallel candidates that carry the
    same two bar families (`_same_bars`), both spanning the view (`OUTER_MIN_VIEW_SPAN`),
    mostly on their bars (`min_coverage`), of rebar width, within `PAIR_MAX_GAP_M`.

    Why: seen from 0.3 m, a 200 mm mesh shows two bars a family and two or three crossings
    in each layer: too few for the floor (`min_crossings`, periodicity), so the frame read
    as no cage (d435_near tuning seed 304: both layers at three crossings, support 0.96 and
    1.00). One such layer is no proof of a cage; two parallel layers with the same bars
    one behind the other are a cage's structure, which a board, a tool or a pipe does not
    repeat. The nearer is the outer layer, tied where the detector finds
    `OUTER_MIN_CROSSINGS` crossings."""

    def sparse_layer(c: LayerCandidate) -> bool:
        ev = c.evidence
        return (
            not ev.is_grid
            and two_families(c, evidence_params)
            and ev.crossings >= OUTER_MIN_CROSSINGS
            and ev.coverage >= evidence_params.min_coverage
            and "bar width" not in ev.reason
            and max(c.view_span) >= OUTER_MIN_VIEW_SPAN
        )

    sparse = sorted(
        ((i, c) for i, c in enumerate(scored) if sparse_layer(c)), key=lambda ic: ic[1].distance_m
    )
    max_angle = np.deg2rad(params.front_parallel_deg)
    for k, (i, near) in enumerate(sparse):
        partner = next(
            (
                far
                for _, far in sparse[k + 1 :]
                if far.plane.angle_to(near.plane) <= max_angle
                and abs(far.plane.d - near.plane.d) <= PAIR_MAX_GAP_M
                and _same_bars(near, far, params.band_m)
            ),
            None,
        )
        if partner is None:
            continue
        top = cloud.layer(near.plane, params.band_m, "semantic")
        state = _detector_state(detector)
        dets = detector.detect(top)
        if len(dets) < OUTER_MIN_CROSSINGS:
            _restore_detector(detector, state)
            continue
        search.chosen = i
        search.notes.append(
            f"paired layers: no plane is a grid, but the layers at {near.distance_m:.2f} and "
            f"{partner.distance_m:.2f} m carry the same two bar families; the nearer is tied "
            f"({len(dets)} crossings)"
        )
        return _chosen(cloud, top, dets, detector, params, rng, search, evidence_params)
    return None


def _curved_is_grid(
    cloud: Cloud,
    layer: TopLayer,
    params: LayerParams,
    rng: np.random.Generator,
    evidence_params: EvidenceParams,
) -> bool:
    """Whether a cylinder's layer passes the grid floor, at half its periodicity: a close
    view of a pile cage holds three bars a family, too few periods for the full floor; the
    circle through the points is the structural evidence the periodicity gives a plane."""
    from perception.layer_evidence import grid_evidence, thin

    sub = cloud.subsample(layer)
    if len(sub.points_cam) * cloud.stride_px**2 < params.min_layer_points:
        return False
    curved_floor = replace(evidence_params, min_periodicity=0.5 * evidence_params.min_periodicity)
    sample, stride = cloud.evidence_sample(
        sub, params.band_m, evidence_params.cell_range_m[1], full=layer
    )
    sample, cell_m = thin(sample, stride, evidence_params, rng)
    return grid_evidence(sample, cell_m, curved_floor).is_grid


def _strip_in_front(
    layer: TopLayer,
    scored: list[LayerCandidate],
    params: LayerParams,
    evidence_params: EvidenceParams,
) -> LayerCandidate | None:
    """`strip_in_front` of a curved `layer`. The planes through a column cage's near side
    are strips below the floor at angles to each other; the cage's far side, seen through
    its gaps, can read as a grid behind them, and a cylinder through it held 14 crossings,
    all false (cylinder_tof tuning seed 258: the cage's front at 0.59 m, the cylinder's
    surface at 1.0 m)."""
    if layer.surface is None:
        return None
    return strip_in_front(layer, scored, params, evidence_params)


def strip_in_front(
    layer: TopLayer,
    scored: list[LayerCandidate],
    params: LayerParams | None = None,
    evidence_params: EvidenceParams | None = None,
) -> LayerCandidate | None:
    """The nearest candidate with two bar families at a grid's angle and
    `OUTER_MIN_CROSSINGS` crossings that lies in front of `layer` (by two bands: the
    candidate's median distance against the layer's nearest points', their 2nd
    percentile; a cage's own near strip lies at its nearest points): bars of a cage
    between the camera and the layer."""
    from perception.layer_evidence import EvidenceParams

    ahead = _strips_ahead(
        layer, scored, params or LayerParams(), evidence_params or EvidenceParams()
    )
    return min(ahead, key=lambda c: c.distance_m) if ahead else None


def _strips_ahead(
    layer: TopLayer,
    scored: list[LayerCandidate],
    params: LayerParams,
    evidence_params: EvidenceParams,
) -> list[LayerCandidate]:
    """The candidates with two bar families at a grid's angle and `OUTER_MIN_CROSSINGS`
    crossings lying two bands nearer than `layer`'s nearest points (`strip_in_front`)."""
    if not len(layer.points_cam):
        return []
    dist = _nearest_m(layer)
    return [
        c
        for c in scored
        if two_families(c, evidence_params)
        and c.evidence.crossings >= OUTER_MIN_CROSSINGS
        and c.distance_m < dist - 2.0 * params.band_m
    ]


def _nearest_m(layer: TopLayer) -> float:
    """The distance of a layer's nearest points (the 2nd percentile: a cage's own near
    strip lies there, a candidate in front lies two bands nearer)."""
    return float(np.percentile(np.linalg.norm(layer.points_cam[::7], axis=1), 2.0))


def two_families(c: LayerCandidate, evidence_params: EvidenceParams) -> bool:
    """Whether the candidate shows two bar families at a grid's angle to each other."""
    lo, hi = evidence_params.family_angle_deg
    return len(c.evidence.bar_directions) == 2 and lo <= c.evidence.angle_deg <= hi


def _refuse_behind_strip(
    found: tuple[TopLayer, list[Detection]],
    outer: LayerCandidate | None,
    search: LayerSearch,
    params: LayerParams,
    evidence_params: EvidenceParams,
    under_range: bool = False,
) -> tuple[TopLayer, list[Detection]] | None:
    """`found`, or None where it is a curved layer behind a strip of the cage's bars
    (`_strip_in_front`) or a flat one behind `outer`, a strip of its cage's outer layer
    where no crossing was detected (`_sparse_outer_in_front`, `under_range`: the rest of
    it nearer than the camera measures) or its bars with their crossings hidden
    (`_outer_bars_in_front`): the outer layer is the tying layer, and the layer behind
    would be tied through it."""
    in_front = _strip_in_front(found[0], search.scored, params, evidence_params)
    if in_front is not None:
        search.refusal = (
            f"curved layer refused: a strip with two bar families at {in_front.distance_m:.2f} "
            "m lies in front of the curved layer found behind it, which is not tied through it"
        )
    elif outer is not None and outer.evidence.crossings == 0 and not under_range:
        search.refusal = (
            f"layer refused: the bars of the cage's outer layer at {outer.distance_m:.2f} m "
            "(both of its bar families across the view, no crossing of them seen: hidden?) "
            "lie in front of the layer found behind it, which is not tied through it"
        )
    elif outer is not None:
        search.refusal = (
            f"layer refused: a strip of the cage's outer layer at {outer.distance_m:.2f} m "
            f"({outer.evidence.crossings} crossing(s), the rest of it nearer than the camera "
            "measures?) lies in front of the layer found behind it, which is not tied "
            "through it: move the camera back"
        )
    else:
        return found
    search.notes.append(search.refusal)
    search.chosen = None
    return None


#: A strip of an outer layer in front of a flat layer (`_sparse_outer_in_front`) runs
#: within this angle of it: fitted through the part of a layer beyond the camera's range
#: (a band along one edge of the view) its plane tilts away from the layer's, 10 deg on
#: d435_near 0/0's outer layer, measured 0.28-0.32 m away over a fifth of the view.
SPARSE_OUTER_MAX_DEG = 15.0
#: ... and, cut parallel to the layer through its own points, it passes nearer than the
#: frame's nearest measured depth over at least this share of the view (the rest of the
#: outer layer, under the camera's range: 0.28-0.74 on the d435_near tuning frames), or it
#: fills the view both ways (`OUTER_GRID_MIN_VIEW_SPAN`). A tool's frame of pipes in front
#: of the cage, as near, reads 0.08-0.13 and spans 0.52 x 0.74 of the view.
SPARSE_OUTER_UNDER_RANGE_SHARE = 0.2
#: A plane passes under the range where it lies this much nearer than the nearest depth.
UNDER_RANGE_TOL_M = 0.005


def _sparse_outer_in_front(
    cloud: Cloud,
    layer: TopLayer,
    search: LayerSearch,
    params: LayerParams,
    evidence_params: EvidenceParams,
) -> tuple[LayerCandidate, Plane] | None:
    """The nearest candidate in front of a flat `layer` (two bands nearer than its nearest
    points) that is a strip of the cage's outer layer, too little of it measured to be
    its outer layer by `_outer_pick`, and the plane to cut the outer layer on: parallel
    to `layer` (a cage's layers are tied parallel) through the strip's points.

    The strip shows two bar families at a grid's angle running the chosen grid's two
    ways on `layer`'s plane (within `OUTER_FAMILY_TOL_DEG`), a crossing at least or,
    with none, a strip's shape (`_crossless_strip`), spans
    `OUTER_MIN_VIEW_SPAN` of the view one way and lies within `SPARSE_OUTER_MAX_DEG` of
    the layer, with all of the layer's points behind its plane (`_cuts_across`); and the
    rest of it is under the camera's range, or it fills the view
    (`SPARSE_OUTER_UNDER_RANGE_SHARE`). Seen from 0.25-0.3 m, the D435 measures a cage's
    front layer only where it lies beyond its 0.28 m range; the layer behind is then the
    best grid, and was tied through the front one (d435_near tuning frame 737/0: 6 false
    crossings)."""
    ahead = _candidates_in_front(layer, search, params, SPARSE_OUTER_MAX_DEG)
    if not ahead or search.chosen is None:
        return None
    chosen = search.scored[search.chosen]
    normal = layer.plane.n
    for _, c in ahead:
        crossless = c.evidence.crossings == 0
        if not (
            two_families(c, evidence_params)
            and (not crossless or _crossless_strip(c, evidence_params))
            and max(c.view_span) >= OUTER_MIN_VIEW_SPAN
            and _same_families(c, chosen, normal)
        ):
            continue
        if _cuts_across(c, chosen, params.band_m):
            # A strip of an outer layer lies wholly in front of the layer; a plane through
            # clutter in front and the layer's own near edge cuts across it (occ_pipe
            # report frame 1908/0: 8.4 deg off, through a pipe 81 mm in front, a quarter
            # of the layer's points in front of it or within a band behind; the layer's
            # 41 crossings refused).
            continue
        strip = cloud.layer(c.plane, params.band_m, "semantic")
        if not len(strip.points_cam):
            continue
        plane = _plane_through(strip.points_cam, normal)
        # Filling the view with no crossing, it is an outer layer whose crossings are
        # hidden (`_outer_bars_in_front`: a plate in front), not one under the range.
        fills = min(c.view_span) >= OUTER_GRID_MIN_VIEW_SPAN and not crossless
        if fills or _share_under_range(layer.frame, plane) >= SPARSE_OUTER_UNDER_RANGE_SHARE:
            return c, plane
    return None


#: A strip of an outer layer with no crossing detected spans at least this share of the
#: view both ways (`_crossless_strip`).
CROSSLESS_STRIP_MIN_SPAN = 0.2


def _crossless_strip(c: LayerCandidate, evidence_params: EvidenceParams) -> bool:
    """Whether a candidate with no crossing detected may still be a strip of an outer
    layer (`_sparse_outer_in_front`): its edges mostly on bars (`min_coverage`), and
    spanning `CROSSLESS_STRIP_MIN_SPAN` of the view both ways. A strip of 10 mm bars mostly
    under the D435's range showed no crossing (coverage 0.94-0.97, 0.26-0.27 of the view
    across), and the layer behind was tied through it (8 false crossings: d435_near
    tuning frame 1921/0). Taken without these, such a strip refused the layer behind a
    plate (two families at right angles on its own edges, off any bar: coverage 0.24-0.27
    on occ_plate 1929/1, 1931/1, 1938/0, 1617/1) and behind a pipe (coverage 0.78 and 0.51
    over 0.05 and 0.11 of the view across: occ_pipe 1920/0, 1924/0), 3-37 crossings each."""
    return bool(
        c.evidence.coverage >= evidence_params.min_coverage
        and min(c.view_span) >= CROSSLESS_STRIP_MIN_SPAN
    )


def _share_under_range(frame: RGBDFrame, plane: Plane, step_px: int = 8) -> float:
    """The share of the view (pixels every `step_px`) where `plane` lies in front of the
    camera and nearer than the frame's nearest measured depth (`nearest_measured_m`)."""
    nearest = nearest_measured_m(frame)
    if nearest is None:
        return 0.0
    h, w = frame.shape
    vs, us = np.mgrid[0:h:step_px, 0:w:step_px]
    rays = frame.intrinsics.rays(np.column_stack([us.ravel(), vs.ravel()]))
    return float(np.mean(_nearer_than(plane, rays, nearest - UNDER_RANGE_TOL_M)))


def _nearer_than(
    plane: Plane, rays: npt.NDArray[np.float64], depth_m: float
) -> npt.NDArray[np.bool_]:
    """Per ray from the camera (N, 3): whether it meets `plane` in front of the camera
    at a depth (z) under `depth_m`."""
    z = plane.ray_intersection(rays)[:, 2]
    return np.asarray(np.isfinite(z) & (z > 0.0) & (z < depth_m), dtype=bool)


def _best_cylinder(
    cloud: Cloud,
    strip: Plane,
    directions: list[npt.NDArray[np.float64]],
    params: LayerParams,
    rng: np.random.Generator,
) -> CylinderSurface | None:
    """The cylinder through `strip` along whichever bar direction holds the most points."""
    from perception.curved_layers import fit_cylinder

    fits = [fit_cylinder(cloud.sub_points, strip, a, params.band_m, rng) for a in directions]
    found = [f for f in fits if f is not None]
    return max(found, key=lambda f: f.inliers).surface if found else None


def _detector_state(detector: LayerDetector) -> dict[str, object]:
    """What a trial `detect` overwrites (its `last_*` measurements, its parameters): kept
    so the layer that is not chosen leaves the detector as the chosen one left it."""
    return dict(vars(detector))


def _restore_detector(detector: LayerDetector, state: dict[str, object]) -> None:
    vars(detector).clear()
    vars(detector).update(state)


def _refined_cylinder(
    cloud: Cloud, layer: TopLayer, detector: LayerDetector, params: LayerParams
) -> tuple[TopLayer, list[Detection]]:
    """A cylinder layer's detections, and the layer refitted once through the crossings
    found (`refit_through_crossings`) where that finds at least as many."""
    from perception.curved_layers import cylinder_layer, refit_through_crossings

    assert isinstance(layer.surface, CylinderSurface)
    dets = detector.detect(layer)
    for _ in range(CYLINDER_REFITS):
        crossings = getattr(detector, "last_crossings_cam", None)
        offset = getattr(detector, "last_mid_plane_offset_m", None)
        if not crossings or offset is None:
            break
        assert isinstance(layer.surface, CylinderSurface)
        refit = refit_through_crossings(layer.surface, list(crossings), float(offset))
        if refit is None:
            break
        state = _detector_state(detector)
        layer2 = cylinder_layer(cloud.frame, refit, params.band_m)
        dets2 = detector.detect(layer2)
        if len(dets2) < len(dets):
            _restore_detector(detector, state)
            break
        grew = len(dets2) > len(dets)
        layer, dets = layer2, dets2
        if not grew:
            break
    return layer, dets


#: A cylinder is refitted through its crossings up to this many times, again while each
#: refit finds more of them (a refit with its axis freed finds crossings its first
#: fit's tilted axis missed, and they read the axis better again).
CYLINDER_REFITS = 2


#: The layer's depth profile is read this far (m) either side of its mid-plane, in bins
#: of BARS_BIN_M; its extent is the run of bins round the densest holding at least
#: BARS_RUN_FRACTION of the densest's points.
BARS_SEARCH_M = 0.07
BARS_BIN_M = 0.0025
BARS_RUN_FRACTION = 0.08
#: Sparse bins the run bridges between two dense ones (m): half a 32 mm front bar.
BARS_GAP_M = 0.016
#: The extent is clipped to what a crossing of 32 mm bars spans about its mid-plane (m):
#: the back bar's axis 16 mm behind, the front bar's top 32 mm in front, plus noise.
BARS_MAX_BACK_M = 0.03
BARS_MAX_FRONT_M = 0.045


def bars_extent_m(heights_m: npt.NDArray[np.float64]) -> tuple[float, float] | None:
    """The depth extent (lo, hi) of a layer's bars from the heights of its points above
    its mid-plane: the run of dense bins around the densest, bridging gaps of up to
    `BARS_GAP_M`, within what 32 mm bars span (module constants). None without points
    near the plane."""
    h = heights_m[np.abs(heights_m) <= BARS_SEARCH_M]
    if len(h) < 50:
        return None
    edges = np.arange(-BARS_SEARCH_M, BARS_SEARCH_M + BARS_BIN_M / 2, BARS_BIN_M)
    counts, _ = np.histogram(h, bins=edges)
    # Smoothed over three bins: depth noise leaves single thin bins inside a bar's extent.
    smooth = np.convolve(counts, np.ones(3) / 3.0, mode="same")
    peak = int(np.argmax(smooth))
    dense = np.flatnonzero(smooth >= BARS_RUN_FRACTION * smooth[peak])
    # The front bar of a thick crossing shows only its front half, the back bar too: the
    # two families' surfaces are apart by up to half the front bar's diameter, a gap of
    # sparse bins (silhouettes only) the run bridges.
    gap = int(round(BARS_GAP_M / BARS_BIN_M))
    k = int(np.searchsorted(dense, peak))
    lo_k = hi_k = k
    while lo_k > 0 and dense[lo_k] - dense[lo_k - 1] <= gap + 1:
        lo_k -= 1
    while hi_k < len(dense) - 1 and dense[hi_k + 1] - dense[hi_k] <= gap + 1:
        hi_k += 1
    # No bar reaches farther than the thickest's axis behind or its top in front (a long
    # tail of flying pixels toward the background would read as more bar).
    lo = max(float(edges[dense[lo_k]]), -BARS_MAX_BACK_M)
    hi = min(float(edges[dense[hi_k] + 1]), BARS_MAX_FRONT_M)
    return lo, hi


def _whole_bars(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
) -> tuple[TopLayer, list[Detection]]:
    """The chosen flat layer re-cut to hold its bars whole where they are thicker than
    its band: a crossing of 25-32 mm bars spans up to 50 mm of depth, and the band (twice
    `band_m` around the plane through the visible surfaces) cut off the front bar's ridge,
    so its occupancy split in two strips and its width, its centre line and the crossings
    read wrong; a plane through the visible surfaces tilted off the mid-plane leaves the
    far side of a wide view out of its band the same way. The re-cut band is the layer's
    own depth extent round its mid-plane (`bars_extent_m`), where the band missed more
    than `BARS_MISSED_FRACTION` of the points in it; it is kept where the detector finds
    about as many crossings (`BARS_RECUT_SLACK`)."""
    mid = top.mid_plane
    if mid is None or top.surface is not None or not dets:
        return top, dets
    slack = max(BARS_RECUT_SLACK, BARS_RECUT_SLACK_FRACTION * len(dets))
    whole = _bars_redetected(cloud, top, mid, detector, params, lambda n: n >= len(dets) - slack)
    return (top, dets) if whole is None else (_with_mid_plane(whole[0], detector), whole[1])


def _thick_bars_retry(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
) -> tuple[TopLayer, list[Detection]]:
    """A flat candidate where the detector found fewer than `min_detections`, re-cut to
    its bars' depth extent about its own plane (`_bars_redetected`; no mid-plane is read
    from so few crossings) and detected again; the re-cut stands where it finds more.

    A front mesh of 28 mm bars over 32 mm ones spans 60 mm of depth. With the candidate's
    plane near its mid-plane, the band (25 mm either side) cut the front bars' ridges
    off, the detector read the families 7-9 mm wide and found 2 crossings on a grid the
    evidence read 31 on, and the layer was tied with them (bars_20_32mm tuning frame
    1270/1: 12 crossings missed). `_whole_bars`, which re-cuts the chosen layer about its
    mid-plane, needs the crossings that this cut lost."""
    if len(dets) >= params.min_detections or top.surface is not None:
        return top, dets
    whole = _bars_redetected(cloud, top, top.plane, detector, params, lambda n: n > len(dets))
    return (top, dets) if whole is None else whole


def _bars_redetected(
    cloud: Cloud,
    top: TopLayer,
    ref: Plane,
    detector: LayerDetector,
    params: LayerParams,
    keep: Callable[[int], bool],
) -> tuple[TopLayer, list[Detection]] | None:
    """A flat layer `top` re-cut to its bars' own depth extent about `ref` (its mid-plane,
    or its own plane; `bars_extent_m`), holding at least what its band held, with the
    detector's crossings on it where `keep` takes their number; None (the detector's
    state as it was) where the band missed no more than `BARS_MISSED_FRACTION` of the
    bars' points, or `keep` refuses the re-cut."""
    heights = ref.distance(cloud.sub_points)
    extent = bars_extent_m(heights)
    if extent is None:
        return None
    lo, hi = extent
    # The bars' points the band missed: past it in depth (thick bars) or, where the plane
    # through the visible surfaces is tilted off the mid-plane, at the view's far side.
    in_bars = (heights >= lo) & (heights <= hi)
    in_band = np.abs(top.plane.distance(cloud.sub_points)) <= params.band_m
    if (in_bars & ~in_band).sum() <= BARS_MISSED_FRACTION * max(int(in_bars.sum()), 1):
        return None
    band_lo = -(top.plane.d - ref.d) - params.band_m
    band_hi = -(top.plane.d - ref.d) + params.band_m
    lo, hi = min(lo, band_lo), max(hi, band_hi)
    centre = Plane(ref.n.copy(), float(ref.d - 0.5 * (lo + hi)))
    whole = replace(cloud.layer(centre, 0.5 * (hi - lo), top.method), plane=top.plane)
    state = _detector_state(detector)
    dets = detector.detect(whole)
    if keep(len(dets)):
        return whole, dets
    _restore_detector(detector, state)
    return None


#: The re-cut layer stands while its detector finds no more than this many crossings
#: fewer (or this share of them): a crossing at the image border comes and goes with the
#: band; a wrong re-cut loses the grid.
BARS_RECUT_SLACK = 2
BARS_RECUT_SLACK_FRACTION = 0.1
#: The layer is re-cut when the band missed more than this share of its bars' points.
BARS_MISSED_FRACTION = 0.03


def _with_mid_plane(top: TopLayer, detector: LayerDetector) -> TopLayer:
    mid = getattr(detector, "last_mid_plane", None)
    return replace(top, mid_plane=mid) if isinstance(mid, Plane) else top


#: A layer whose crossings' mid-surface heights (`GridDetector.last_height_model`), read
#: over at least FLAT_SPAN_M both ways, bend less than FLAT_CURVATURE_PER_M (a radius
#: over 4 m) is flat: no cylinder is fitted to it. Flat layers read under 0.1 /m, bowed
#: bars up to 0.65. A column cage read through the strip a plane cuts from it reads well
#: under its 1 / radius: the crossings toward the strip's edges leave the plane's band
#: and read their heights part-clipped (a 0.93 m cage read 0.42 /m, cylinder_tof tuning
#: seed 202, at the former 0.5 tied as a plane: 19 of 46 crossings). Where a cylinder is
#: tried on a bowed flat layer, `more_crossings` keeps the plane unless it holds clearly
#: more crossings.
FLAT_SPAN_M = 0.25
FLAT_CURVATURE_PER_M = 0.25
#: ... and through at least this many rows of crossings across either direction
#: (`grid_detector.rows_across`): through two, no bend is read (a strip of a 0.47 m column
#: cage on two longitudinal bars read 0.07 /m; cylinder_tof tuning seed 318).
FLAT_MIN_ROWS = 3


def _reads_flat(detector: LayerDetector) -> bool:
    model = getattr(detector, "last_height_model", None)
    if model is None or not hasattr(model, "curvature_per_m"):
        return False
    return bool(
        model.span_m >= FLAT_SPAN_M
        and model.rows_across >= FLAT_MIN_ROWS
        and model.curvature_per_m < FLAT_CURVATURE_PER_M
    )


def _curved_or_flat(
    cloud: Cloud,
    top: TopLayer,
    dets: list[Detection],
    detector: LayerDetector,
    params: LayerParams,
    rng: np.random.Generator,
    search: LayerSearch,
) -> tuple[TopLayer, list[Detection]]:
    """The chosen plane's layer, or the cylinder through its strip where that holds clearly
    more crossings (`perception.curved_layers`). The detector's measurements (bar diameter,
    spacing, mid-plane) stay those of the layer returned."""
    if not params.curved or _reads_flat(detector):
        return top, dets
    from perception.curved_layers import cylinder_layer, more_crossings

    directions = list(getattr(detector, "last_bar_directions", ()))
    if len(directions) != 2:
        from perception.grid_detector import GridDetector

        probe = GridDetector()
        probe.detect(top)
        directions = list(probe.last_bar_directions)
    surface = _best_cylinder(cloud, top.plane, directions, params, rng)
    if surface is None:
        return top, dets
    inside = _grid_inside(cloud, top, surface, search, params.band_m)
    if inside is not None:
        search.notes.append(
            f"flat layer: no cylinder of radius {surface.radius_m:.3f} m through it, since "
            f"a grid parallel to it lies {inside.plane.d - top.plane.d:.3f} m behind, "
            f"inside that cylinder"
        )
        return top, dets
    flat_state = _detector_state(detector)
    curved, curved_dets = _refined_cylinder(
        cloud, cylinder_layer(cloud.frame, surface, params.band_m), detector, params
    )
    if more_crossings(len(curved_dets), len(dets)):
        search.notes.append(
            f"curved layer: a cylinder of radius {surface.radius_m:.3f} m through the chosen "
            f"plane's strip holds {len(curved_dets)} crossings against the strip's {len(dets)}"
        )
        return curved, curved_dets
    if len(curved_dets) >= len(dets) and _range_explainer(cloud, curved)(top):
        search.notes.append(
            f"curved layer: a cylinder of radius {surface.radius_m:.3f} m through the chosen "
            f"plane's strip holds {len(curved_dets)} crossings against the strip's "
            f"{len(dets)}, and passes under the camera's range where bars show no depth"
        )
        return curved, curved_dets
    _restore_detector(detector, flat_state)
    return top, dets


def _range_explainer(cloud: Cloud, curved: TopLayer) -> Callable[[TopLayer], bool]:
    """A test of whether the curved layer passes under the camera's range along more of
    the frame's bands of unmeasured depth (`near_occluders.unmeasured_bands`) than another
    layer does: the bars there are unmeasured because they are nearer than the camera
    measures. A column cage seen closer than a ToF's range shows its flanks only; a plane
    or a step through the flanks lies in range where the near side's bars show no depth,
    the cylinder under it (cylinder_tof tuning frame 1618/1: a cylinder of the cage's 0.47 m
    radius held 6 crossings against the plane's 5 and the step's 7, and the step was tied).
    The bands and the curved layer's count are found on the first test and kept for the
    next (each step tried against the same cylinder)."""
    from perception.near_occluders import UnmeasuredBand, under_range_along, unmeasured_bands

    frame = cloud.frame
    found: list[tuple[list[UnmeasuredBand], int]] = []

    def explains_more(other: TopLayer) -> bool:
        if frame.min_range_m is None or not len(curved.points_cam):
            return False
        if not found:
            bands = unmeasured_bands(frame, float(np.median(curved.points_cam[:, 2])))
            found.append((bands, under_range_along(frame, curved.layer_surface, bands)))
        bands, n_curved = found[0]
        return bool(bands) and n_curved > under_range_along(frame, other.layer_surface, bands)

    return explains_more


def _grid_inside(
    cloud: Cloud, top: TopLayer, surface: CylinderSurface, search: LayerSearch, band_m: float
) -> LayerCandidate | None:
    """A grid behind the layer, parallel to it, nearer behind it than the cylinder's
    radius and mostly off the cylinder (`GRID_OFF_CYLINDER_FRACTION` of its points): the
    back layer of a flat cage. A cylinder fitted through a close flat layer's strip bends
    into such a back layer at the view's edges and takes its crossings for its own
    (d435_near tuning seed 421/0: a 0.39 m cylinder through a front layer at 0.28 m and
    the grid 0.16 m behind it, 2 of 4 crossings false). A plane cut through a column
    cage's flanks lies inside its radius too, but on the cylinder."""
    for c in search.scored:
        gap_m = c.plane.d - top.plane.d
        if not (
            c.evidence.is_grid
            and band_m < gap_m < surface.radius_m
            and np.degrees(c.plane.angle_to(top.plane)) <= PARALLEL_MAX_DEG
        ):
            continue
        pts = cloud.sub_layer(c.plane, band_m).points_cam
        if not len(pts):
            continue
        on = float(np.mean(np.abs(surface.to_uvh(pts)[:, 2]) <= band_m))
        if on < 1.0 - GRID_OFF_CYLINDER_FRACTION:
            return c
    return None


#: ... of its points outside the cylinder's band: a flat back layer the cylinder only
#: meets at the view's edges.
GRID_OFF_CYLINDER_FRACTION = 0.5


def segment_near_to_far(
    frame: RGBDFrame,
    detector: LayerDetector,
    rng: np.random.Generator,
    params: LayerParams | None = None,
    search: LayerSearch | None = None,
) -> tuple[TopLayer, list[Detection]] | None:
    """The former rule (paper 004 §2.1.1 as written): the nearest candidate plane whose
    top-layer image has intersections. Kept for comparison; it takes a nearer plane through
    clutter with a few false crossings over the grid behind it.

    Returns the layer with its detections, or None when no plane has any (no cage in view).
    """
    params = replace(params or LayerParams(), axis_peaks=False)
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
