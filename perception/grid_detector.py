"""GridDetector: intersections from the geometry of the tying layer, no model needed.

The layer's points are mapped into the plane (metres, perspective removed), rasterised to an
occupancy grid, and the two dominant bar directions are found from the gradient-orientation
histogram and refined by projection-profile sharpness. Bars are the narrow peaks of each
direction's projection profile (a plateau such as a board gives none). Every pair of bars
gives a candidate crossing, refined locally (bent bars) and kept only when the centre and
the bar arms around it are occupied. Works for inclined views, rotated grids, bowed bars and
6 mm bars.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt
from scipy.ndimage import uniform_filter1d
from scipy.signal import find_peaks, peak_widths

from perception.detection_types import Detection
from perception.layers import TopLayer
from perception.planes import Plane
from perception.quantiles import median_1d, nanpercentile_rows
from perception.surfaces import PlaneSurface, Surface

#: Bar widths from profile peaks on the 2 mm grid (closed by one cell) read about 2 mm wide.
WIDTH_BIAS_M = 0.002


@dataclass(frozen=True)
class GridParams:
    cell_m: float = 0.002  # occupancy grid resolution in the plane
    min_spacing_m: float = 0.06  # bars closer than this are one bar
    min_bar_angle_deg: float = 30.0  # the two bar directions differ by at least this
    peak_rel_height: float = (
        0.12  # of the 90th percentile bar peak (short bars at the image corners are low)
    )
    # Wider profile peaks are not bars: the thickest rebar (32 mm) reads up to its diameter
    # plus `WIDTH_BIAS_M` and a bar's flank seen obliquely, i.e. up to ~1.25 d at half height
    # (at 0.03 the 28-32 mm bars of a heavy cage were dropped and the layer lost a family).
    max_bar_width_m: float = 0.04
    arm_support_min: float = 0.5  # fraction of an arm's samples that must be occupied
    # A crossing refused on its short arms is tried again on long ones, reaching this share
    # of the spacing, at this lower share occupied: on a 512 x 424 ToF at 1.5-1.8 m bars
    # are 1-2 px wide and every second sample along them is missing or flying, so six
    # samples at 0.5 refused a fifth of the crossings; over 15-24 samples a bar that is
    # there reads its own fill (0.4-0.9 there), one that is not reads the stray pixels'.
    # 0: no second try.
    sparse_arm_support_min: float = 0.3
    sparse_arm_reach_spacing: float = 0.4
    # A crossing whose centre is empty is kept when all four short arms are in view and
    # three of them are occupied (`_supports`); False: an empty centre refuses it.
    hollow_centre: bool = True
    # An arm sample whose pixel shows depth this much nearer than the layer (m) is hidden by
    # something in front (a pipe, a plate, the tool), so it neither supports nor refuses
    # the crossing: the arm is out of view, as past the image's edge. 0: no occlusion test.
    occluded_margin_m: float = 0.04
    box_bar_diameters: float = 6.0  # box side in bar diameters
    min_box_px: float = 16.0
    max_grid_cells: int = 2_000_000
    border_margin_px: float = 12.0
    border_margin_bar_diameters: float = 1.0
    # The cell is at least this many pixel footprints on the plane (at the layer's median
    # depth and incidence): a sparse camera (a 512 x 424 ToF at 1.5 m: 4 mm per pixel)
    # otherwise leaves the 2 mm raster holed between samples, wider than the one-cell
    # closing fills, and bars break into dots. 0: `cell_m` always (the grid evidence sets
    # its own cell from the footprint).
    footprint_cells: float = 0.75


#: The raster cell follows the pixel footprint of all but the layer's sparsest tenth: a
#: layer's median missed the far half of an inclined one (0.83-1.13 m through a 512 x 424
#: ToF), whose 2 mm raster was holed there and lost half its crossings.
FOOTPRINT_PERCENTILE = 90.0


def _sparse_footprint_m(points_cam: npt.NDArray[np.float64], plane: Plane, fx_px: float) -> float:
    """The spacing (m) of neighbouring pixels' samples on `plane` at the
    `FOOTPRINT_PERCENTILE` of the layer's points: z^2 / (fx d) for a point at depth z on a
    plane d from the camera (z / fx where it faces the camera), at most twice z / fx
    (60 deg incidence)."""
    z = points_cam[:, 2]
    d = max(abs(float(plane.d)), 1e-6)
    per_point = np.minimum(z * z / (fx_px * d), 2.0 * z / fx_px)
    return float(np.percentile(per_point, FOOTPRINT_PERCENTILE))


def top_hat(profile: npt.NDArray[np.float64], cell_m: float) -> npt.NDArray[np.float64]:
    """A projection profile (bins of `cell_m`) less its 60 mm running mean, floored at 0:
    a bar is a narrow excess over its surroundings; a board is a plateau."""
    background = uniform_filter1d(profile, size=int(0.06 / cell_m) | 1, mode="nearest")
    return np.asarray(np.clip(profile - background, 0.0, None), dtype=np.float64)


@dataclass(frozen=True)
class BarSet:
    direction: npt.NDArray[np.float64]  # unit 2-D direction of the bars in plane coords
    normal: npt.NDArray[np.float64]  # unit 2-D normal (offset axis)
    offsets_m: npt.NDArray[np.float64]  # ascending
    diameter_m: float

    @property
    def spacing_m(self) -> float | None:
        """The family's smallest spacing: the 10th percentile of the gaps between its
        bars (grids may mix 100 and 200 mm); None with fewer than two bars."""
        if len(self.offsets_m) < 2:
            return None
        return float(np.percentile(np.diff(self.offsets_m), 10))


@dataclass(frozen=True)
class _LayerGrid:
    """The layer's points binned on its plane (rows = b, cols = a), and its bar sets."""

    sets: tuple[BarSet, BarSet]
    surface: Surface
    lo: npt.NDArray[np.float64]
    hi: npt.NDArray[np.float64]
    occ: npt.NDArray[np.uint8]
    mean_h: npt.NDArray[np.float64]
    has: npt.NDArray[np.bool_]
    #: Centres (a, b) of the occupied cells of `occ`, row-major (`_occupied_cells`).
    cells: npt.NDArray[np.float64]


#: The second bar family is the sharpest of up to this many gradient-histogram peaks of
#: at least this share of the best one (`GridDetector._second_family`).
SECOND_FAMILY_PEAKS = 3
SECOND_FAMILY_REL = 0.3
SECOND_FAMILY_SHARPER = 1.5

#: The bar-angle search moves its +-2 deg window at most this many times (12 deg in all:
#: the gradient histogram read an inclined cage's bars 8.5 deg off on a 640 x 576 ToF).
ANGLE_SEARCH_STEPS = 6
#: Profile bins are taken as floor(x + BIN_EDGE_EPS) of a cell's offset in bins, x. Along
#: the raster's own axes the occupied cells' centres lie exactly on bin edges, and without
#: it rounding put a column's cells in two bins at random: that profile read sharper than
#: a degree either side whatever the bars did, a local maximum that held the angle search
#: on the axis (that ToF frame: bars 8.5 deg off read on the axis, 12 of 25 crossings
#: missed).
BIN_EDGE_EPS = 1e-6
#: The bar-angle search scores its profiles on a regular sample of at most this many
#: occupied cells (a 2 mm raster of a 3 x 1.2 m layer holds 60-80 thousand).
ANGLE_SAMPLE_CELLS = 40000

#: The ridge-gap diameter needs this many crossings with both ridges read.
RIDGE_MIN_CROSSINGS = 8


#: A layer's crossings sit at their own mid-surface heights, a quadratic in (u, v) over at
#: least this many crossings' readings (else the layer's median).
HEIGHT_MODEL_MIN_CROSSINGS = 8


@dataclass(frozen=True)
class MidHeightModel:
    """The mid-surface height above a layer's surface, h(u, v) = c . (1, du, dv, du^2,
    du dv, dv^2) about (u0, v0), clamped to the heights read [lo_m, hi_m]; `span_m` is
    the smaller extent of the readings along u and v, `rows_across` the fewer rows they
    form across either direction of their spread (the function `rows_across`)."""

    coef: npt.NDArray[np.float64]
    u0: float
    v0: float
    lo_m: float
    hi_m: float
    span_m: float
    rows_across: int = 0

    def __call__(self, x: npt.NDArray[np.float64]) -> float:
        du, dv = float(x[0]) - self.u0, float(x[1]) - self.v0
        val = float(self.coef @ np.array([1.0, du, dv, du * du, du * dv, dv * dv]))
        return min(max(val, self.lo_m), self.hi_m)

    @property
    def curvature_per_m(self) -> float:
        """The largest principal curvature of the height field (1/m): 1 / R where the
        surface bends with radius R away from the fitted one."""
        c = self.coef
        hessian = np.array([[2.0 * c[3], c[4]], [c[4], 2.0 * c[5]]])
        return float(np.abs(np.linalg.eigvalsh(hessian)).max())


def mid_height_model(
    accepted: list[tuple[npt.NDArray[np.float64], float, float | None]],
) -> MidHeightModel | None:
    """The mid-surface height above a layer's surface as a function of (u, v): a
    least-squares quadratic (1, u, v, u^2, uv, v^2) through the crossings' own readings,
    once trimmed of those more than 3 robust sigmas off. A cylinder fitted to the bars'
    surfaces is off by 5-30 % in radius (two bar families and mixed pixels); its height
    above the true mid-surface then grows toward the sides, where every crossing placed at
    the layer's one median height came out up to 8 px off in the image; bars bowed
    12-25 mm out of a flat layer put crossings at the image's sides 5-9 px off the same
    way. A single reading is noisy (+-2.5 mm); the model smooths it (the median residual
    of a crossing's nearest readings, tried on top, followed the bows no better and cost
    pose accuracy). None with too few readings (the median height stands)."""
    rows = [(x[0], x[1], o) for x, _, o in accepted if o is not None]
    if len(rows) < HEIGHT_MODEL_MIN_CROSSINGS:
        return None
    a = np.asarray(rows, dtype=np.float64)
    u, v, h = a[:, 0], a[:, 1], a[:, 2]
    u0, v0 = float(u.mean()), float(v.mean())
    du, dv = u - u0, v - v0
    A = np.column_stack([np.ones_like(du), du, dv, du * du, du * dv, dv * dv])
    keep = np.ones(len(h), dtype=bool)
    coef: npt.NDArray[np.float64] = np.zeros(6)
    for _ in range(2):
        coef = np.asarray(np.linalg.lstsq(A[keep], h[keep], rcond=None)[0], dtype=np.float64)
        r = h - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(r[keep]))) + 1e-4
        keep = np.abs(r) <= 3.0 * sigma
        if keep.sum() < HEIGHT_MODEL_MIN_CROSSINGS:
            return None
    # Beyond the crossings read, the model is not extrapolated past their range of heights.
    span = min(float(np.ptp(u[keep])), float(np.ptp(v[keep])))
    n_rows = rows_across(np.column_stack([u[keep], v[keep]]))
    return MidHeightModel(coef, u0, v0, float(h[keep].min()), float(h[keep].max()), span, n_rows)


#: Crossings whose positions across a direction of the readings lie this close (m)
#: are one row: a bar's crossings jitter by millimetres, bars lie 50 mm apart or more.
ROW_GAP_M = 0.025


def rows_across(uv: npt.NDArray[np.float64]) -> int:
    """How many rows the crossings at `uv` (n, 2) form across either principal direction
    of their spread, the fewer of the two. A bend is read only through three rows or more
    across it, and a column cage bends one way only: the crossings of a strip cut from it
    lie on two longitudinal bars (its height fit read 0.07 /m where the cage's 0.47 m
    radius bends it 2.1 /m), however long the strip. The two bars may also lie farther
    apart than the strip is long, where the cage's near side between them is under the
    camera's range (its height fit read 0.20 /m on two bars 0.37 m apart, four crossings
    each 0.15 m apart, where the 0.74 m cage bends it 1.4 /m: cylinder_tof tuning frame
    1621/0), so the rows are counted both ways."""
    if len(uv) < 2:
        return len(uv)
    centred = uv - uv.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    rows = []
    for k in range(2):
        along = np.sort(centred @ vecs[:, k])
        rows.append(1 + int((np.diff(along) > ROW_GAP_M).sum()))
    return min(rows)


class GridDetector:
    """Geometric intersection detector over a `TopLayer`."""

    name = "grid"

    def __init__(self, params: GridParams | None = None) -> None:
        self.params = params or GridParams()
        self._base_params = self.params
        self.last_bar_diameter_m: float | None = None
        self.last_mid_plane_offset_m: float | None = None
        #: The front bars' diameter read in depth: the median over the crossings of the
        #: gap between their two bars' ridges (the front bar's top stands its diameter
        #: above the back bar's); None with fewer than RIDGE_MIN_CROSSINGS read. On bars a
        #: few pixels wide the width in pixels reads 30 % short to 60 % long (mixed and
        #: flying pixels at the edges), the ridges within about 2.5 mm.
        self.last_ridge_diameter_m: float | None = None
        #: The two bar families' widths (m), the family in front first: the one whose
        #: ridges read higher at most crossings (its top stands its diameter above the
        #: back bar's). None without RIDGE_MIN_CROSSINGS crossings read on both bars.
        self.last_front_back_widths_m: tuple[float, float] | None = None
        #: The front bars' width where the last layer's bars stand apart at its crossings
        #: (`bars_stand_apart`), the diameter its mid-surface was read with; else None
        #: (the ridge gap's).
        self.last_bars_apart_diameter_m: float | None = None
        #: The last layer's mid-surface height model (`mid_height_model`), None when too
        #: few crossings were read.
        self.last_height_model: MidHeightModel | None = None
        self.last_spacing_m: float | None = None
        #: The last layer's mid-plane through its crossings (`_mid_plane`), None when the
        #: last `detect` found no crossing.
        self.last_mid_plane: Plane | None = None
        #: Whether that mid-plane was fitted through its crossings (six or more, spread
        #: both ways), not tilted from the fitted plane (`_mid_plane`'s fallback).
        self.last_mid_plane_fitted = False
        #: The last layer's two bar directions (camera frame, at the layer's centre): set A
        #: (rows) first. A cylinder fit tries each as the axis.
        self.last_bar_directions: tuple[npt.NDArray[np.float64], ...] = ()
        #: The last layer's crossings on its mid-surface (camera frame), in the raster's
        #: order; a curved layer is refitted through them.
        self.last_crossings_cam: list[npt.NDArray[np.float64]] = []
        #: The last layer's two bar families on its surface's (u, v): direction, offsets
        #: and width (`BarSet`); () when no grid was read.
        self.last_bar_sets: tuple[BarSet, ...] = ()

    def measure_bars(self, top: TopLayer) -> tuple[float | None, float | None]:
        """The layer's bar diameter and smallest spacing (m), without finding the crossings:
        what the cell needs from a detector that reports only boxes (a YOLO model) for
        docking keypoints and the pose model. (None, None) when no two bar sets are found."""
        grid = self._layer_grid(top)
        self.last_bar_diameter_m = self.last_spacing_m = None
        if grid is None:
            return None, None
        self._set_bar_stats(grid.sets)
        return self.last_bar_diameter_m, self.last_spacing_m

    def _set_bar_stats(self, sets: tuple[BarSet, BarSet]) -> None:
        a_set, b_set = sets
        self.last_bar_diameter_m = 0.5 * (a_set.diameter_m + b_set.diameter_m)
        # The smallest spacing of either family; rows are split at half of it.
        spacings = [s.spacing_m for s in sets if s.spacing_m is not None]
        self.last_spacing_m = float(np.min(spacings)) if spacings else None

    def _layer_grid(self, top: TopLayer) -> _LayerGrid | None:
        """The layer's points binned on the plane, and its two bar sets."""
        pts = top.points_cam
        self.params = p = self._params_for(top)
        if len(pts) < 200:
            return None
        surface = top.layer_surface
        uvh = surface.to_uvh(pts)
        ab = uvh[:, :2]
        q_lo, q_hi = np.percentile(ab, [0.2, 99.8], axis=0)
        lo, hi = q_lo - 0.02, q_hi + 0.02
        size = np.ceil((hi - lo) / p.cell_m).astype(int)
        if size[0] * size[1] > p.max_grid_cells or (size < 20).any():
            return None
        ij = np.floor((ab - lo) / p.cell_m).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < size[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < size[1])
        ij = ij[inside]
        # Mean height of the points above the plane per cell (toward the camera), to put
        # each crossing on the layer's mid-plane rather than on the fitted surface plane.
        flat = ij[:, 1] * size[0] + ij[:, 0]
        height = uvh[inside, 2]
        count = np.bincount(flat, minlength=size[0] * size[1])
        mean_h = (
            np.bincount(flat, weights=height, minlength=size[0] * size[1]) / np.maximum(count, 1)
        ).reshape(size[1], size[0])
        has = (count > 0).reshape(size[1], size[0])
        occ = np.zeros((size[1], size[0]), dtype=np.uint8)  # rows = b, cols = a
        occ[ij[:, 1], ij[:, 0]] = 1
        occ = np.asarray(
            cv2.morphologyEx(occ, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)), dtype=np.uint8
        )
        cells = _occupied_cells(occ, lo, p.cell_m)

        sets = self._bar_sets(occ, cells)
        if sets is None:
            return None
        return _LayerGrid(sets, surface, lo, hi, occ, mean_h, has, cells)

    def _params_for(self, top: TopLayer) -> GridParams:
        """The parameters for this layer: the cell widened to `footprint_cells` pixel
        footprints where the camera samples the plane more sparsely than `cell_m`."""
        base = self._base_params
        pts = top.points_cam
        if base.footprint_cells <= 0 or not len(pts):
            return base
        footprint = _sparse_footprint_m(pts[::7], top.plane, top.frame.intrinsics.fx)
        cell = base.footprint_cells * footprint
        return base if cell <= base.cell_m else replace(base, cell_m=cell)

    def detect(self, top: TopLayer) -> list[Detection]:
        p = self.params
        self.last_ridge_diameter_m = None
        self.last_front_back_widths_m = None
        self.last_bars_apart_diameter_m = None
        self.last_height_model = None
        self.last_mid_plane = None
        self.last_mid_plane_fitted = False
        self.last_bar_directions = ()
        self.last_crossings_cam = []
        self.last_bar_sets = ()
        grid = self._layer_grid(top)
        if grid is None:
            return []
        sets = grid.sets
        self.last_bar_sets = sets
        surface = grid.surface
        lo, hi, occ, mean_h, has = grid.lo, grid.hi, grid.occ, grid.mean_h, grid.has
        a_set, b_set = sets
        self._set_bar_stats(sets)

        intr = top.frame.intrinsics
        integral = np.asarray(cv2.integral(occ), dtype=np.int32)  # int32 for uint8 input
        dets: list[Detection] = []
        candidates = []
        for oa in a_set.offsets_m:
            for ob in b_set.offsets_m:
                x = _cross(a_set.normal, oa, b_set.normal, ob)
                if x is None or not ((lo < x) & (x < hi)).all():
                    continue
                candidates.append(self._refine(occ, lo, x, a_set, b_set))
        hidden = _occlusion_test(top, surface, p.occluded_margin_m)
        scores = self._supports(integral, lo, candidates, a_set, b_set, hidden)
        kept = _one_per_crossing(
            [(x, sc) for x, sc in zip(candidates, scores, strict=True) if sc is not None],
            0.5 * p.min_spacing_m,
        )
        ridges = self._ridge_heights(mean_h, has, lo, [x for x, _ in kept], a_set, b_set)
        both = np.asarray(np.isfinite(ridges).all(axis=1), dtype=bool)
        apart_d = None
        if both.sum() >= RIDGE_MIN_CROSSINGS:
            gaps = np.abs(ridges[both, 0] - ridges[both, 1])
            self.last_ridge_diameter_m = float(np.median(gaps))
            a_front = float(np.median(ridges[both, 0] - ridges[both, 1])) > 0.0
            front, back = (a_set, b_set) if a_front else (b_set, a_set)
            self.last_front_back_widths_m = (front.diameter_m, back.diameter_m)
            on_layer = surface.from_uvh(np.array([[x[0], x[1], 0.0] for x, _ in kept]))
            px_m = float(np.median(on_layer[:, 2])) / intr.fx
            apart_d = bars_stand_apart(
                self.last_ridge_diameter_m, front.diameter_m, back.diameter_m, px_m
            )
        self.last_bars_apart_diameter_m = apart_d
        # The mid-plane's readings: each crossing's lower ridge (the back bar's top, where
        # the bars touch), or its mid reading with the front width where they stand apart.
        lows = _crossing_mid_readings(ridges, both, apart_d)
        accepted = [(x, float(sc), o) for (x, sc), o in zip(kept, lows, strict=True)]
        # One mid-plane offset for the layer (the median over its crossings): a single
        # crossing's ridge reading is noisy (+-2.5 mm), the layer's is not.
        offsets = [o for _, _, o in accepted if o is not None]
        offset = float(np.median(offsets)) if offsets else 0.0
        self.last_mid_plane_offset_m = offset
        # Each crossing at its own mid-plane height (where its ridges were read).
        mids = surface.from_uvh(
            np.array([[x[0], x[1], o] for x, _, o in accepted if o is not None]).reshape(-1, 3)
        ).reshape(-1, 3)
        self.last_mid_plane = (
            self._mid_plane(top, mids, accepted, offset, grid) if top.surface is None else None
        )
        self.last_bar_directions = tuple(
            _direction_3d(surface, lo, hi, s_.direction) for s_ in sets
        )
        height = mid_height_model(accepted)
        self.last_height_model = height
        readings = (
            lows
            if apart_d is not None
            else _crossing_mid_readings(ridges, both, self.last_ridge_diameter_m)
        )
        for (x0, score, _), reading in zip(accepted, readings, strict=True):
            x = self._visible_half_correction(x0, surface, a_set, b_set)
            h = offset if height is None else height(x0)
            p3 = surface.from_uvh([[x[0], x[1], h]])[0]
            self.last_crossings_cam.append(p3)
            if p3[2] <= 0:
                continue
            uv = intr.project(p3[None])[0]
            dpx = intr.fx * max(a_set.diameter_m, b_set.diameter_m) / p3[2]
            # Crossings at the border have arms outside the image that cannot be verified,
            # and their centres come out biased inward: only crossings whose arms are in
            # view for `border_margin_bar_diameters` are reported (the robot sees the
            # others again after it moves).
            m = max(p.border_margin_px, p.border_margin_bar_diameters * dpx)
            if not (m <= uv[0] < intr.width - m and m <= uv[1] < intr.height - m):
                continue
            side = float(max(p.min_box_px, p.box_bar_diameters * dpx))
            box = (float(uv[0] - side / 2), float(uv[1] - side / 2), side, side)
            read = None
            if reading is not None:
                q = surface.from_uvh([[x[0], x[1], reading]])[0]
                read = (float(q[0]), float(q[1]), float(q[2]))
            dets.append(
                Detection(
                    box_xywh=box,
                    score=score,
                    center_px=(float(uv[0]), float(uv[1])),
                    ridge_mid_cam=read,
                )
            )
        return dets

    def _mid_plane(
        self,
        top: TopLayer,
        pts: npt.NDArray[np.float64],
        accepted: list[tuple[npt.NDArray[np.float64], float, float | None]],
        offset: float,
        grid: _LayerGrid,
    ) -> Plane | None:
        """The layer's mid-plane (where the crossings are tied): the plane through the
        crossings at their own mid-plane heights.

        The fitted plane runs through the visible bar surfaces; with thick bars (20-32 mm)
        the two families' surfaces are a bar diameter apart and the fit lies anywhere in
        between, at a tilt where bars are bowed. The crossings' mid-plane points (each
        crossing's `_mid_plane_offset`, noisy +-2.5 mm, averaged by the fit) give the layer's
        plane independent of which surface RANSAC took. Needs crossings spread over two
        dimensions (>= 6, in-plane spread >= 5 cm both ways) and a plane within 10 deg of
        the fit; otherwise the fitted plane moved by the layer's median offset, tilted to
        the bars' own ridges where they read a tilt (`_ridge_tilt`: seen close up, two or
        three bars a family, the fit through both families' surfaces tilts 2-4 deg). None
        without crossings."""
        if not accepted:
            return None
        n = top.plane.n

        def fallback() -> Plane:
            shifted = Plane(n.copy(), float(top.plane.d - offset))
            tilted = _ridge_tilt(grid, top.plane, self.params.cell_m)
            if tilted is None:
                return shifted
            # Through the crossings' mid points where read, else the shifted plane's.
            anchor = pts if len(pts) else (-shifted.d * shifted.n)[None]
            return Plane(tilted, -float(np.median(anchor @ tilted)))

        if len(pts) < 6:
            return fallback()
        c = pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(pts - c, full_matrices=False)
        if sv[1] / np.sqrt(len(pts)) < 0.05:
            return fallback()
        m = vt[2] if float(vt[2] @ n) > 0 else -vt[2]
        if np.degrees(np.arccos(min(1.0, float(m @ n)))) > 10.0:
            return fallback()
        self.last_mid_plane_fitted = True
        return Plane(m, -float(m @ c))

    def _visible_half_correction(
        self,
        x: npt.NDArray[np.float64],
        surface: Surface,
        a: BarSet,
        b: BarSet,
    ) -> npt.NDArray[np.float64]:
        """Move each bar's centre line back onto its axis.

        The camera sees the half of a bar facing it. Projected onto the plane, the visible
        surface spans [-r cos(theta), r] across the bar, theta the viewing angle in the plane
        across the bar, so the occupied cells' centre lies r (1 - cos theta) / 2 toward the
        camera: crossings seen obliquely came out pulled toward the image centre.
        """
        p, u_axis, v_axis, n = surface.frame_at(x)
        view = -p / max(float(np.linalg.norm(p)), 1e-9)  # toward the camera
        oa, ob = float(x @ a.normal), float(x @ b.normal)
        for k, s_ in enumerate((a, b)):
            across = s_.normal[0] * u_axis + s_.normal[1] * v_axis
            c_n, c_a = float(view @ n), float(view @ across)
            cos_t = abs(c_n) / max(float(np.hypot(c_n, c_a)), 1e-9)
            # The width bias is one raster cell (`WIDTH_BIAS_M` on the 2 mm raster).
            bias = WIDTH_BIAS_M * self.params.cell_m / 0.002
            r = 0.5 * max(s_.diameter_m - bias, 0.002)
            shift = 0.5 * r * (1.0 - cos_t) * float(np.sign(c_a))
            if k == 0:
                oa -= shift
            else:
                ob -= shift
        y = _cross(a.normal, oa, b.normal, ob)
        return x if y is None else y

    def _ridge_heights(
        self,
        mean_h: npt.NDArray[np.float64],
        has: npt.NDArray[np.bool_],
        lo: npt.NDArray[np.float64],
        xs: list[npt.NDArray[np.float64]],
        a: BarSet,
        b: BarSet,
    ) -> npt.NDArray[np.float64]:
        """The two bars' ridge heights (n, 2) above the fitted plane at each crossing, NaN where
        a bar's arms hold fewer than three readings.

        The fitted plane runs through the visible bar surfaces, a few mm in front of the
        crossing origin. The back bar of the crossing has its axis r_f/2 + r_b/2 below the
        mid-plane and its ridge r_b above its axis: with equal diameters the back bar's
        ridge is exactly on the mid-plane ((r_b - r_f)/2 off otherwise, 1 mm for 10 and
        8 mm bars). So the crossing's offset to its mid-plane is the height of the lower of the two
        ridges, read on their arms next to it; no diameter estimate is needed. The gap
        between the two is the front bar's diameter.
        """
        out = np.full((len(xs), 2), np.nan)
        if not xs:
            return out
        d = max(a.diameter_m, b.diameter_m, 0.005)
        cell = self.params.cell_m
        h, w = has.shape
        X = np.asarray(xs, dtype=np.float64)
        t = np.concatenate([np.linspace(1.5 * d, 4.0 * d, 8)[:, None] * [1.0, -1.0]]).ravel()
        for k, s_ in enumerate((a, b)):
            pts = X[:, None, :] + t[None, :, None] * s_.direction  # (n, 16, 2)
            c = np.floor((pts - lo) / cell).astype(int)
            inside = (c[..., 0] >= 0) & (c[..., 0] < w) & (c[..., 1] >= 0) & (c[..., 1] < h)
            cx, cy = np.clip(c[..., 0], 0, w - 1), np.clip(c[..., 1], 0, h - 1)
            on = inside & has[cy, cx]
            read = on.sum(axis=1) >= 3
            if read.any():
                vals = np.where(on[read], mean_h[cy[read], cx[read]], np.nan)
                # 90th percentile: cells at the silhouette average in side surfaces and
                # multipath pushes steel edges back, so lower readings are biased low.
                out[read, k] = nanpercentile_rows(vals, 90)
        return out

    # -- bar directions and positions -------------------------------------------------

    def _bar_sets(
        self, occ: npt.NDArray[np.uint8], cells: npt.NDArray[np.float64]
    ) -> tuple[BarSet, BarSet] | None:
        p = self.params
        blur = cv2.GaussianBlur(occ.astype(np.float32), (0, 0), 1.5)
        gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)
        mag = gx * gx + gy * gy
        strong = mag > mag.max() * 0.05
        if strong.sum() < 50:
            return None
        ang = np.degrees(np.arctan2(gy[strong], gx[strong])) % 180.0
        hist, _ = np.histogram(ang, bins=180, range=(0, 180), weights=mag[strong])
        hist = np.convolve(np.r_[hist[-3:], hist, hist[:3]], np.ones(5) / 5, mode="same")[3:-3]
        g1 = int(np.argmax(hist))
        dist = np.abs(((np.arange(180) - g1) + 90) % 180 - 90)
        masked = np.where(dist >= p.min_bar_angle_deg, hist, -1.0)
        g2 = int(np.argmax(masked))
        if masked[g2] <= 0:
            return None
        sets = []
        # The gradient is across the bar: the bar direction is 90 deg away.
        thetas = [
            self._refine_angle(cells, np.deg2rad(g1 + 90.0)),
            self._second_family(cells, masked, g2, g1),
        ]
        for theta in thetas:
            s = self._bars_along(cells, theta)
            if s is None or len(s.offsets_m) == 0:
                return None
            sets.append(s)
        # Set A: the bars closer to the plane's u axis (image x), so rows run along them.
        sets.sort(key=lambda s: -abs(s.direction[0]))
        return sets[0], sets[1]

    def _second_family(
        self, cells: npt.NDArray[np.float64], masked: npt.NDArray[np.float64], g2: int, g1: int
    ) -> float:
        """The second bar direction: the gradient histogram's best peak far enough from the
        first family (`masked`, its best `g2`; the first family's peak `g1`), unless another
        of its peaks of at least `SECOND_FAMILY_REL` of it (up to `SECOND_FAMILY_PEAKS`),
        nearer square to the first family, has a profile `SECOND_FAMILY_SHARPER` times
        sharper at its refined angle. On a 512 x 424 ToF at 1.4 m the sampling's staircases
        gave a peak 27 deg from the first family that outweighed the real bars' at 90 deg;
        their profile was 2.7 times the sharper. On a plane cut through a column cage the
        hoops' profiles blur, and a peak 19 deg from the first family read 1.5 times
        sharper than the real one square to it (cylinder_tof tuning seed 112)."""
        n = len(masked)
        peaks = [
            k
            for k in range(n)
            if masked[k] >= SECOND_FAMILY_REL * masked[g2]
            and masked[k] >= masked[(k - 1) % n]
            and masked[k] >= masked[(k + 1) % n]
        ]
        peaks = sorted(peaks, key=lambda k: -masked[k])[:SECOND_FAMILY_PEAKS]
        if g2 not in peaks:
            peaks = [g2, *peaks[: SECOND_FAMILY_PEAKS - 1]]
        sub = _angle_sample(cells)
        first = self._refine_angle(cells, np.deg2rad(g2 + 90.0))
        prof, _, _ = self._profile(sub, first)
        best_theta, best_score = first, SECOND_FAMILY_SHARPER * float((prof * prof).sum())

        def off_square(k: int) -> float:
            apart = abs(((k - g1) + 90) % 180 - 90)
            return abs(90.0 - apart)

        for k in peaks:
            if k == g2 or off_square(k) >= off_square(g2):
                continue
            theta = self._refine_angle(cells, np.deg2rad(k + 90.0))
            prof, _, _ = self._profile(sub, theta)
            score = float((prof * prof).sum())
            if score > best_score:
                best_theta, best_score = theta, score
        return best_theta

    def _profile(
        self, cells: npt.NDArray[np.float64], theta: float
    ) -> tuple[npt.NDArray[np.float64], float, npt.NDArray[np.float64]]:
        n = np.array([-np.sin(theta), np.cos(theta)])
        off = cells @ n
        bins, lo = _profile_bins(off, self.params.cell_m)
        nb = int((off.max() - lo) / (self.params.cell_m) + 2)
        prof = np.bincount(bins, minlength=nb).astype(np.float64)
        return prof, lo, n

    def _refine_angle(self, cells: npt.NDArray[np.float64], theta0: float) -> float:
        """The angle of the sharpest projection profile (largest sum of squared bin counts)
        near `theta0`: the best of +-2 deg in 0.2 deg steps, searched again about the best
        while it lies on the window's edge (up to `ANGLE_SEARCH_STEPS` windows).

        The gradient histogram that gives `theta0` is biased toward the raster's axes where
        bars are a cell or two wide (their edges are staircases): on a 512 x 424 ToF at
        1.5 m it read bars 3.2 deg off, the one window stopped at its edge 1.2 deg short,
        and the crossings at the ends of 1.8 m bars were 20-38 mm off their bars, so their
        arms missed them.
        """
        theta = theta0
        for _ in range(ANGLE_SEARCH_STEPS):
            theta, edge = self._sharpest_angle(cells, theta)
            if not edge:
                break
        return theta

    def _sharpest_angle(self, cells: npt.NDArray[np.float64], theta0: float) -> tuple[float, bool]:
        """The angle within +-2 deg of `theta0` (0.2 deg steps) with the sharpest projection
        profile, and whether it is on the window's edge.

        Each profile is binned and scored on its own: a profile's `bincount` stays in the
        cache, where one `bincount` of all 21 (a profile per row) did not, and cost twice
        the time. The offsets and bins are those of `_profile`, so the scores (sums of
        squared counts: exact integers) and the first best angle are the same.
        """
        sub = _angle_sample(cells)
        thetas = [theta0 + dt for dt in np.deg2rad(np.arange(-2.0, 2.01, 0.2))]
        if not len(sub):
            return theta0, False
        cell = self.params.cell_m
        scores = np.empty(len(thetas), dtype=np.int64)
        for k, theta in enumerate(thetas):
            off = sub @ np.array([-np.sin(theta), np.cos(theta)])
            prof = np.bincount(_profile_bins(off, cell)[0])
            scores[k] = prof @ prof
        best = int(np.argmax(scores))
        if scores[best] <= 0:
            return theta0, False
        return float(thetas[best]), best in (0, len(thetas) - 1)

    def _bars_along(self, cells: npt.NDArray[np.float64], theta: float) -> BarSet | None:
        p = self.params
        prof, lo, n = self._profile(cells, theta)
        th = top_hat(prof, p.cell_m)
        peaks, _ = find_peaks(th, distance=max(1, int(p.min_spacing_m / p.cell_m)))
        if len(peaks) == 0:
            return None
        heights = th[peaks]
        ref = np.percentile(heights, 90)
        keep = heights >= p.peak_rel_height * ref
        peaks = peaks[keep]
        widths = self._peak_widths_m(cells, lo, n, th, peaks)
        narrow = widths <= p.max_bar_width_m
        peaks, widths = peaks[narrow], widths[narrow]
        if len(peaks) == 0:
            return None
        # Sub-bin peak position: centroid of the profile within the peak's half width.
        offsets = []
        for pk, w in zip(peaks, widths, strict=True):
            r = max(1, int(round(w / p.cell_m)))
            sl = slice(max(0, pk - r), pk + r + 1)
            idx = np.arange(len(prof))[sl]
            wts = prof[sl]
            offsets.append(lo + (float((idx * wts).sum() / max(wts.sum(), 1e-9)) + 0.5) * p.cell_m)
        direction = np.array([np.cos(theta), np.sin(theta)])
        return BarSet(direction, n, np.asarray(offsets), float(np.median(widths)))

    def _peak_widths_m(
        self,
        cells: npt.NDArray[np.float64],
        lo: float,
        n: npt.NDArray[np.float64],
        nearest: npt.NDArray[np.float64],
        peaks: npt.NDArray[np.intp],
    ) -> npt.NDArray[np.float64]:
        """The half-height widths (m) of the profile's `peaks`, read on the profile with
        each cell split between its two nearest bins. Along a direction the raster's
        lattice is aligned to (45 deg), the cells project onto offsets 0.71 of a bin
        apart: nearest-bin counts alternate one and two diagonals, and the half-height
        width of the tallest spike read 8 and 10 mm bars 3 mm wide, so that no candidate
        of a cage seen rolled 45 deg was a grid (roll_any tuning frame 1280/0: "bar width
        3 mm outside the rebar range"). A bar's half-height edges stay where they were on
        a profile smoothed symmetrically: along the raster's axes the widths read as
        before. A peak the split profile does not hold (a bin-wide spike) keeps its width on
        the top-hat `nearest`."""
        cell = self.params.cell_m
        n_bins = len(nearest)
        f = (cells @ n - lo) / cell - 0.5
        k0 = np.floor(f).astype(np.int64)
        w1 = f - k0
        prof = np.bincount(np.clip(k0, 0, n_bins - 1), weights=1.0 - w1, minlength=n_bins)
        prof += np.bincount(np.clip(k0 + 1, 0, n_bins - 1), weights=w1, minlength=n_bins)
        th = top_hat(np.asarray(prof, dtype=np.float64), cell)
        # Each peak at the split profile's own top within a bin of it.
        at = np.clip(peaks[:, None] + np.arange(-1, 2)[None, :], 0, n_bins - 1)
        top = at[np.arange(len(peaks)), np.argmax(th[at], axis=1)]
        widths = np.zeros(len(peaks))
        held = th[top] > 0.0
        if held.any():
            widths[held] = _half_height_widths(th, top[held])
        lost = widths <= 0.0
        if lost.any():
            widths[lost] = _half_height_widths(nearest, peaks[lost])
        return widths * cell

    # -- crossings ---------------------------------------------------------------------

    def _refine(
        self,
        occ: npt.NDArray[np.uint8],
        lo: npt.NDArray[np.float64],
        x: npt.NDArray[np.float64],
        a: BarSet,
        b: BarSet,
    ) -> npt.NDArray[np.float64]:
        """Re-fit both bars from the cells near the crossing: bowed bars are straight locally."""
        d = max(a.diameter_m, b.diameter_m, 0.005)
        cell = self.params.cell_m
        win = max(0.03, 5.0 * d)
        c = np.floor((x - lo) / cell).astype(int)
        r = int(win / cell)
        r0, c0 = max(0, c[1] - r), max(0, c[0] - r)
        ys, xs = np.nonzero(occ[r0 : c[1] + r + 1, c0 : c[0] + r + 1])
        if len(xs) < 10:
            return x
        near = np.stack([xs + c0, ys + r0], axis=1) * cell + lo + cell / 2
        oa, ob = float(x @ a.normal), float(x @ b.normal)
        for _ in range(2):
            ra = near @ a.normal - oa
            rb = near @ b.normal - ob
            on_a = (np.abs(ra) < 1.5 * d) & (np.abs(rb) > 1.5 * d)
            on_b = (np.abs(rb) < 1.5 * d) & (np.abs(ra) > 1.5 * d)
            if on_a.sum() >= 5:
                oa += median_1d(ra[on_a])
            if on_b.sum() >= 5:
                ob += median_1d(rb[on_b])
        y = _cross(a.normal, oa, b.normal, ob)
        return x if y is None else y

    def _supports(
        self,
        integral: npt.NDArray[np.int32],
        lo: npt.NDArray[np.float64],
        xs: list[npt.NDArray[np.float64]],
        a: BarSet,
        b: BarSet,
        hidden: Occlusion | None = None,
    ) -> list[float | None]:
        """Mean occupancy of the four bar arms around each crossing of `xs`; None where
        unsupported: fewer than three of its arms in view (and one per bar) occupied along
        the axis and empty beside it (`arm_support`), on short arms or else on long ones
        (`GridParams.sparse_arm_support_min`); or its centre empty and not all four short
        arms in view with three occupied (`GridParams.hollow_centre`). Arm samples
        `hidden` (behind something in front of the layer) are out of view."""
        if not xs:
            return []
        p = self.params
        d = max(a.diameter_m, b.diameter_m, 0.005)
        X = np.asarray(xs, dtype=np.float64)
        centre = _box_any(integral, lo, p.cell_m, X, 1.0 * d) == 1
        support = arm_support(integral, lo, p.cell_m, X, a, b, p.arm_support_min, hidden=hidden)
        spacing = self.last_spacing_m
        weak = ~np.isfinite(support)
        if p.sparse_arm_support_min > 0 and spacing is not None and weak.any():
            support[weak] = arm_support(
                integral,
                lo,
                p.cell_m,
                X[weak],
                a,
                b,
                p.sparse_arm_support_min,
                reach_m=p.sparse_arm_reach_spacing * spacing,
                hidden=hidden,
            )
        hollow = ~centre
        if hollow.any():
            # Multipath pushes a ToF's depth at a crossing (a concave corner) out of the
            # layer's band, so its centre reads empty on the raster; its four arms, all in
            # view, say whether the bars cross there.
            support[hollow] = (
                arm_support(
                    integral,
                    lo,
                    p.cell_m,
                    X[hollow],
                    a,
                    b,
                    p.arm_support_min,
                    all_in_view=True,
                    hidden=hidden,
                )
                if p.hollow_centre
                else np.nan
            )
        return [float(f) if np.isfinite(f) else None for f in support]


#: Which (u, v) points of a layer's surface are hidden behind something in front of it.
Occlusion = Callable[[npt.NDArray[np.float64]], npt.NDArray[np.bool_]]


def _one_per_crossing(
    kept: list[tuple[npt.NDArray[np.float64], float]], min_apart_m: float
) -> list[tuple[npt.NDArray[np.float64], float]]:
    """The supported crossings, one per place: two bar offsets that `_refine` moves onto
    the same crossing (a spurious profile peak beside a bar whose window reaches it) are
    one crossing, kept at the better-supported candidate, in the original order. Tied
    twice otherwise (cylinder tuning frame 1032/0: three crossings along the apex bar
    reported twice, to the pixel)."""
    if len(kept) < 2:
        return kept
    xy = np.array([x for x, _ in kept], dtype=np.float64)
    close = np.linalg.norm(xy[:, None] - xy[None], axis=2) < min_apart_m
    np.fill_diagonal(close, False)
    if not close.any():
        return kept
    dropped = np.zeros(len(kept), dtype=bool)
    for k in sorted(range(len(kept)), key=lambda k: -kept[k][1]):
        if not dropped[k]:
            dropped |= close[k]
    return [kc for kc, d in zip(kept, dropped, strict=True) if not d]


def _occlusion_test(top: TopLayer, surface: Surface, margin_m: float) -> Occlusion | None:
    """The points (N, 2) in (u, v) on the layer's `surface` whose pixels show valid depth
    more than `margin_m` nearer than the surface there: hidden by something in front.
    None with `margin_m` <= 0 or no frame."""
    frame = getattr(top, "frame", None)
    if margin_m <= 0 or frame is None:
        return None
    intr = frame.intrinsics
    h, w = frame.shape

    def hidden(uv: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        pts = surface.from_uvh(np.column_stack([uv, np.zeros(len(uv))]))
        out = np.zeros(len(uv), dtype=bool)
        front = pts[:, 2] > 1e-3
        if not front.any():
            return out
        px = np.rint(intr.project(pts[front])).astype(np.int64)
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx = np.flatnonzero(front)[inside]
        r, c = px[inside, 1], px[inside, 0]
        seen = frame.valid[r, c] & (frame.depth_m[r, c] < pts[idx, 2] - margin_m)
        out[idx] = seen
        return out

    return hidden


def _half_height_widths(
    profile: npt.NDArray[np.float64], peaks: npt.NDArray[np.intp]
) -> npt.NDArray[np.float64]:
    """Each peak's width (bins) where `profile` (a top-hat: baseline 0) falls below half
    the peak's own height on either side. scipy's default measures at half the peak's
    prominence, and a bar's plateau with one bin a count higher at its far end gives the
    peak picked at the near end a prominence of a count or two: a 16 mm bar read 1.9 mm
    wide at 0.48 m, and no crossing of the layer was a grid's (ribbed 1458/0)."""
    if not len(peaks):
        return np.zeros(0)
    heights = np.asarray(profile[peaks], dtype=np.float64)
    left = np.zeros(len(peaks), dtype=np.intp)
    right = np.full(len(peaks), len(profile) - 1, dtype=np.intp)
    with warnings.catch_warnings():
        # A peak of height 0 reads width 0 (scipy warns): the caller's fallback takes it.
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.asarray(
            peak_widths(profile, peaks, rel_height=0.5, prominence_data=(heights, left, right))[0],
            dtype=np.float64,
        )


#: The ridge gap must exceed the front bars' width by this many pixels at the layer's
#: distance, and `APART_MIN_M`, before the bars are taken to stand apart: a bar's width
#: loses a pixel or two at each edge to mixed and flying pixels (a ToF's 16 mm hoops on a
#: cylinder read 10-12 mm wide, 5 px short), the gap does not.
APART_MIN_PX = 6.0
APART_MIN_M = 0.003


def bars_stand_apart(
    gap_m: float, front_width_m: float, back_width_m: float, px_m: float
) -> float | None:
    """The front bars' diameter where a layer's two families stand apart at its
    crossings, else None.

    Where the bars touch, the median gap between the two ridges is the front bar's
    diameter. Bars bowed each their own way (12-25 mm over a bar) stand apart or cross
    into each other at each crossing, and over the few bars in a view the median gap
    reads up to 13 mm more than the bar (20 mm for 10 mm bars): taken as the diameter, it
    put every crossing 5 mm behind its origin, 5-6 px off in the image 40 deg off axis.
    There the front family's width (read across its whole visible length) is the
    diameter: where the gap exceeds it by `APART_MIN_PX` pixels at the layer's distance
    `px_m` (m per pixel) and by `APART_MIN_M`. A front width under half the back one's is
    a misread front family (cut short where the bars are hidden), and the gap stands."""
    # No width read (0) is no diameter to read the layer with.
    misread = front_width_m <= 0.0 or front_width_m < 0.5 * back_width_m
    if misread or gap_m - front_width_m < max(APART_MIN_PX * px_m, APART_MIN_M):
        return None
    return front_width_m


def _crossing_mid_readings(
    ridges: npt.NDArray[np.float64],
    both: npt.NDArray[np.bool_],
    gap_m: float | None,
) -> list[float | None]:
    """Each crossing's own reading of its mid-surface height (`Detection.ridge_mid_cam`):
    the mean of its two bars' ridges less half the front bars' diameter `gap_m` (the
    layer's median ridge gap, or its front width where the bars stand apart:
    `bars_stand_apart`); the lower ridge where the layer has no gap read.

    The crossing's origin is midway between its two bars' axes, each a radius below its
    ridge, so the mean of the ridges less a diameter's half is it whether the bars touch
    or not. The lower ridge is it only where they touch: bars bowed 12-25 mm each their
    own way stand up to 10 mm apart or into each other at a crossing, and there it read
    the back bar's top, up to half the gap off. With touching bars the two agree (to
    the two bars' noise averaged)."""
    out: list[float | None] = []
    for r, ok in zip(ridges, both.tolist(), strict=True):
        if not ok:
            out.append(None)
        elif gap_m is None:
            out.append(float(r.min()))
        else:
            out.append(float(r.mean()) - 0.5 * gap_m)
    return out


def arm_support(
    integral: npt.NDArray[np.int32],
    lo: npt.NDArray[np.float64],
    cell_m: float,
    x: npt.NDArray[np.float64],
    a: BarSet,
    b: BarSet,
    arm_support_min: float,
    reach_m: float | None = None,
    all_in_view: bool = False,
    hidden: Occlusion | None = None,
) -> npt.NDArray[np.float64]:
    """Mean occupancy of the arms in view of each crossing `x` (n, 2) of bar sets `a`
    and `b`, NaN where unsupported.

    An arm is six box lookups along its bar from 1.5 to 4 diameters out (or, with
    `reach_m`, out to `reach_m`, one lookup per diameter, 6 to 24 of them); it is in view
    when three of them fall on the raster, and counts with its occupied share when the
    flanks beside it (1.5 diameters + 4 mm off the axis) are at least 60 % empty, else
    with 0 (a board is occupied beside its "bars" too). A crossing needs two arms in view,
    an occupied one (>= `arm_support_min`; long arms: that much above their flanks'
    share) on each bar and at least three occupied (or all
    in view; with `all_in_view`, all four in view and three occupied). Samples `hidden`
    says are behind something in front count as off the raster. All crossings are
    looked up at once in the occupancy's integral image."""
    n = len(x)
    d = max(a.diameter_m, b.diameter_m, 0.005)
    end = max(0.025, 4.0 * d)
    n_steps = 6
    long_arms = reach_m is not None and reach_m > end
    if reach_m is not None and long_arms:
        end = reach_m
        n_steps = int(np.clip(round((end - 1.5 * d) / d), 6, 24))
    steps = np.linspace(1.5 * d, end, n_steps)
    flank = 1.5 * d + 0.004
    fracs = np.zeros((n, 4))
    contrast = np.zeros((n, 4))
    used = np.zeros((n, 4), dtype=bool)
    for arm, (s_, sign) in enumerate(((a, 1.0), (a, -1.0), (b, 1.0), (b, -1.0))):
        side = np.array([-s_.direction[1], s_.direction[0]])
        axis_pts = x[:, None, :] + sign * steps[None, :, None] * s_.direction  # (n, 6, 2)
        known = _box_any(integral, lo, cell_m, axis_pts.reshape(-1, 2), 0.5 * d).reshape(n, -1)
        if hidden is not None:
            known = np.where(hidden(axis_pts.reshape(-1, 2)).reshape(n, -1), -1, known)
        beside_pts = np.concatenate(
            [axis_pts[:, 2:] + flank * side, axis_pts[:, 2:] - flank * side], axis=1
        )
        # Long arms look beside them with boxes of the arm's own size, so that stray pixels
        # fill both alike.
        beside_r = 0.5 * d if long_arms else 0.25 * d
        beside = _box_any(integral, lo, cell_m, beside_pts.reshape(-1, 2), beside_r)
        beside = beside.reshape(n, -1)
        n_known = (known >= 0).sum(axis=1)
        known_mean = np.where(known > 0, 1.0, 0.0).sum(axis=1) / np.maximum(n_known, 1)
        n_beside = (beside >= 0).sum(axis=1)
        beside_mean = np.where(beside > 0, 1.0, 0.0).sum(axis=1) / np.maximum(n_beside, 1)
        empty_beside = np.where(n_beside > 0, 1.0 - beside_mean, 1.0)
        used[:, arm] = n_known >= 3
        fracs[:, arm] = np.where(empty_beside >= 0.6, known_mean, 0.0)
        # Long arms at a low share: stray pixels fill an arm's boxes as often as its
        # flanks', a bar fills its own only, so the arm must read that much above them.
        contrast[:, arm] = fracs[:, arm] - (beside_mean if long_arms else 0.0)
    ok_arm = used & (contrast >= arm_support_min)
    n_used = used.sum(axis=1)
    good = (
        (n_used >= 2)
        & ok_arm[:, :2].any(axis=1)
        & ok_arm[:, 2:].any(axis=1)
        & (ok_arm.sum(axis=1) >= np.minimum(3, n_used))
    )
    if all_in_view:
        good &= (n_used == 4) & (ok_arm.sum(axis=1) >= 3)
    mean = np.where(used, fracs, 0.0).sum(axis=1) / np.maximum(n_used, 1)
    return np.where(good, mean, np.nan)


#: The ridge tilt needs this many raster cells on each family's ridges, spanning at
#: least RIDGE_TILT_SPAN_M along its bars, and is applied up to RIDGE_TILT_MAX_DEG.
RIDGE_TILT_MIN_CELLS = 30
RIDGE_TILT_SPAN_M = 0.05
RIDGE_TILT_MAX_DEG = 6.0


def _ridge_tilt(grid: _LayerGrid, plane: Plane, cell_m: float) -> npt.NDArray[np.float64] | None:
    """The normal of the plane the bars' ridges lie in, from the raster (cells of
    `cell_m`) of the layer fitted to `plane`: the cells on each family's ridges (within a
    quarter diameter of a bar's axis, clear of the other family's bars) fitted by heights
    h = alpha_family + beta u + gamma v, one tilt (beta, gamma) and one offset per family (the two families'
    ridges are a bar diameter apart). None where a family has too few ridge cells or the
    tilt is implausible."""
    a, b = grid.sets
    rows, cols = np.nonzero(grid.has)
    if not len(rows):
        return None
    uv = np.column_stack([cols, rows]) * cell_m + grid.lo + cell_m / 2
    h = grid.mean_h[rows, cols]
    d = max(a.diameter_m, b.diameter_m, 0.005)

    def dist_to_bars(s_: BarSet) -> npt.NDArray[np.float64]:
        off = uv @ s_.normal
        k = np.searchsorted(s_.offsets_m, off).clip(1, len(s_.offsets_m) - 1)
        near = np.minimum(np.abs(off - s_.offsets_m[k - 1]), np.abs(off - s_.offsets_m[k]))
        return np.asarray(near, dtype=np.float64)

    if len(a.offsets_m) < 2 or len(b.offsets_m) < 2:
        return None
    da, db = dist_to_bars(a), dist_to_bars(b)
    on_a = (da < 0.25 * a.diameter_m) & (db > 1.5 * d)
    on_b = (db < 0.25 * b.diameter_m) & (da > 1.5 * d)
    for on, s_ in ((on_a, a), (on_b, b)):
        if on.sum() < RIDGE_TILT_MIN_CELLS or np.ptp(uv[on] @ s_.direction) < RIDGE_TILT_SPAN_M:
            return None
    sel = on_a | on_b
    A = np.column_stack([on_a[sel], on_b[sel], uv[sel, 0], uv[sel, 1]]).astype(np.float64)
    sol = np.linalg.lstsq(A, h[sel], rcond=None)[0]
    beta, gamma = float(sol[2]), float(sol[3])
    _, u_axis, v_axis, n = PlaneSurface(plane).frame_at(np.zeros(2))
    m = n - beta * u_axis - gamma * v_axis
    m /= np.linalg.norm(m)
    if np.degrees(np.arccos(min(1.0, float(m @ n)))) > RIDGE_TILT_MAX_DEG:
        return None
    return np.asarray(m, dtype=np.float64)


def _profile_bins(
    off: npt.NDArray[np.float64], cell_m: float
) -> tuple[npt.NDArray[np.intp], float]:
    """The profile bin of each offset `off` (m), bins `cell_m` wide from `lo`, 10 mm short
    of the least offset (`BIN_EDGE_EPS`), and `lo`. The offsets lie above `lo`, so
    truncation is the floor."""
    lo = float(off.min()) - 0.01
    return ((off - lo) / cell_m + BIN_EDGE_EPS).astype(np.intp), lo


def _angle_sample(cells: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Every k-th of `cells`, k the least that leaves at most `ANGLE_SAMPLE_CELLS`. (The
    stride was rounded down: 79 thousand cells were all scored, at twice the cost.)"""
    return cells[:: max(1, -(-len(cells) // ANGLE_SAMPLE_CELLS))]


def _occupied_cells(
    occ: npt.NDArray[np.uint8], lo: npt.NDArray[np.float64], cell_m: float
) -> npt.NDArray[np.float64]:
    """Centres (a, b) of the occupied cells in row-major order: what
    `np.argwhere(occ > 0)[:, ::-1] * cell_m + lo + cell_m / 2` gives, from the flat indices
    (a 2-D `argwhere` is several times slower)."""
    flat = np.flatnonzero(occ)
    ij = np.empty((len(flat), 2), dtype=np.float64)
    ij[:, 1], ij[:, 0] = np.divmod(flat, occ.shape[1])
    return ij * cell_m + lo + cell_m / 2


def _box_any(
    integral: npt.NDArray[np.int32],
    lo: npt.NDArray[np.float64],
    cell_m: float,
    pts: npt.NDArray[np.float64],
    radius_m: float,
) -> npt.NDArray[np.int64]:
    """For each point: 1 if any occupied cell lies within the square of `radius_m`, 0 if
    none, -1 if the point is outside the grid."""
    h, w = integral.shape[0] - 1, integral.shape[1] - 1
    c = np.floor((pts - lo) / cell_m).astype(np.int64)
    r = max(1, int(radius_m / cell_m))
    outside = (c[:, 0] < 0) | (c[:, 1] < 0) | (c[:, 0] >= w) | (c[:, 1] >= h)
    x0 = np.clip(c[:, 0] - r, 0, w)
    x1 = np.clip(c[:, 0] + r + 1, 0, w)
    y0 = np.clip(c[:, 1] - r, 0, h)
    y1 = np.clip(c[:, 1] + r + 1, 0, h)
    total = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    return np.where(outside, -1, (total > 0).astype(np.int64))


def _cross(
    na: npt.NDArray[np.float64], oa: float, nb: npt.NDArray[np.float64], ob: float
) -> npt.NDArray[np.float64] | None:
    # Cramer's rule: the 2 x 2 solve is called hundreds of times per frame, and LAPACK's
    # dispatch cost more than the arithmetic.
    det = float(na[0] * nb[1] - na[1] * nb[0])
    if abs(det) < 1e-6:
        return None
    return np.array([(oa * nb[1] - na[1] * ob) / det, (na[0] * ob - oa * nb[0]) / det])


def _direction_3d(
    surface: Surface,
    lo: npt.NDArray[np.float64],
    hi: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """A bar direction of the raster (2-D, in (u, v)) in the camera frame, at the centre."""
    _, u_axis, v_axis, _ = surface.frame_at(0.5 * (lo + hi))
    d = direction[0] * u_axis + direction[1] * v_axis
    return np.asarray(d / np.linalg.norm(d), dtype=np.float64)
