"""Stepped layers: a flat cage whose front layer steps back or forward along a line (a
wall cage changing thickness, two panels lapped at different depths, a cage on a stepped
footing).

Seen whole, such a layer is two parallel planes. The layer choice picks the best grid, one
side of the step; the other side is a parallel candidate a few cm nearer or farther that
carries the same two bar families and lies beside it in the image, not behind it (a back
layer, or a wall seen through the mesh, lies behind the chosen layer's own pixels). The two
sides are one `SteppedSurface`: both planes in the chosen plane's (u, v), the edge a line
along one bar family between the two sides' points. The grid detector rasterises it in
(u, v) like any surface, so a bar that crosses the step is one bar there, and every
crossing takes the plane of its side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.planes import Plane, fit_plane_lsq
from perception.surfaces import PlaneSurface
from rebar_common.errors import InputError

F64 = npt.NDArray[np.float64]

#: A parallel candidate is the other side of a step when it lies within these distances
#: (m) of the chosen plane: nearer is one band (the chosen layer's own bars), farther is
#: more than a step a robot ties across in one view.
STEP_RANGE_M = (0.03, 0.3)
#: ... within this angle of it ...
STEP_MAX_ANGLE_DEG = 3.0
#: ... and at least this many of its subsample points lie outside the chosen layer's pixels,
#: making up this share of its points (a layer behind has all of them inside).
STEP_MIN_BESIDE_POINTS = 300
STEP_MIN_BESIDE_SHARE = 0.3
#: The edge may leave at most this share of the smaller side's points on the wrong side
#: (the crank between them; a back layer's points seen through the mesh's gaps in the
#: other side's band).
STEP_EDGE_MAX_WRONG = 0.1
#: The side beyond the edge must hold this many of the stepped layer's crossings.
STEP_MIN_SIDE_CROSSINGS = 2
#: A side beside the chosen layer is taken with this many crossings more (than the plane,
#: and on its surface than a cylinder through the plane, `layers.on_surface`).
STEP_MIN_GAIN = 2
#: A layer's image region is the hull of the cells (this many pixels square) holding at
#: least `STEP_REGION_MIN_POINTS` of its points, grown by one cell.
STEP_REGION_CELL_PX = 16
STEP_REGION_MIN_POINTS = 2


@dataclass(frozen=True)
class SteppedSurface:
    """`base` where (u, v) . `side_uv` <= `edge_m`, and `base` moved `step_m` farther from
    the camera (negative: nearer) beyond the edge. (u, v) are those of `PlaneSurface(base)`
    on both sides; h is the height above the side's own plane, toward the camera."""

    base: Plane
    side_uv: F64
    edge_m: float
    step_m: float
    #: `PlaneSurface(base)`: both sides' (u, v), set once (its basis is computed on making).
    flat: PlaneSurface = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "flat", PlaneSurface(self.base))

    @property
    def beyond_plane(self) -> Plane:
        """The plane of the side beyond the edge."""
        return Plane(self.base.n, self.base.d + self.step_m)

    def beyond(self, uv: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return np.asarray(q @ self.side_uv > self.edge_m, dtype=bool)

    def to_uvh(self, points: npt.ArrayLike) -> F64:
        q = self.flat.to_uvh(points)
        q[:, 2] += self.step_m * self.beyond(q[:, :2])
        return q

    def from_uvh(self, uvh: npt.ArrayLike) -> F64:
        q = np.array(uvh, dtype=np.float64).reshape(-1, 3)
        q[:, 2] -= self.step_m * self.beyond(q[:, :2])
        return self.flat.from_uvh(q)

    def frame_at(self, uv: npt.ArrayLike) -> tuple[F64, F64, F64, F64]:
        p, u, v, n = self.flat.frame_at(uv)
        if bool(self.beyond(uv)[0]):
            p = p - self.step_m * n
        return p, u, v, n

    def ray_intersection(self, rays: npt.ArrayLike) -> F64:
        near = self.base.ray_intersection(rays)
        far = self.beyond_plane.ray_intersection(rays)
        # Each ray meets the plane of the side its hit on that plane lies on (both planes
        # have the same (u, v)); at the edge, where neither or both do, the base's.
        use_far = self.beyond(self.flat.to_uvh(far)[:, :2])
        return np.asarray(np.where(use_far[:, None], far, near), dtype=np.float64)

    def tangent_plane(self, point: npt.ArrayLike) -> Plane:
        uv = self.flat.to_uvh(point)[:, :2]
        return self.beyond_plane if bool(self.beyond(uv)[0]) else self.base

    def to_json(self) -> dict[str, object]:
        return {
            "kind": "stepped",
            "base": self.base.to_json(),
            "side_uv": [float(x) for x in self.side_uv],
            "edge_m": float(self.edge_m),
            "step_m": float(self.step_m),
        }


def region_of(frame: RGBDFrame, pixel_idx: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
    """The image region the pixels `pixel_idx` span: the convex hull of their cells on a
    coarse raster (`STEP_REGION_CELL_PX`), grown by a cell, at full resolution (height,
    width). A mesh's own pixels leave its holes open, and the layer behind it shows there;
    each side of a step spans a convex part of the view (a half-plane within the image)."""
    h, w = frame.shape
    k = STEP_REGION_CELL_PX
    coarse = np.zeros(((h + k - 1) // k, (w + k - 1) // k), np.uint8)
    if len(pixel_idx):
        rows, cols = np.divmod(np.asarray(pixel_idx, dtype=np.intp), w)
        n_cols = coarse.shape[1]
        count = np.bincount((rows // k) * n_cols + cols // k, minlength=coarse.size)
        count = count.reshape(coarse.shape)
        # A hull spans any stray point: only cells along a run of the layer's own (a bar
        # crosses three in a row) count.
        held = (count >= STEP_REGION_MIN_POINTS).astype(np.float32)
        run = cv2.boxFilter(held, -1, (3, 3), normalize=False)
        ys, xs = np.nonzero((held > 0) & (run >= 3))
        if len(xs) >= 3:
            cells = np.stack([xs, ys], axis=1).astype(np.int32).reshape(-1, 1, 2)
            cv2.fillConvexPoly(coarse, cv2.convexHull(cells), 1)
            coarse = np.asarray(cv2.dilate(coarse, np.ones((3, 3), np.uint8)), dtype=np.uint8)
    full = np.repeat(np.repeat(coarse, k, axis=0), k, axis=1)[:h, :w]
    return np.asarray(full > 0, dtype=bool)


#: The two sides' common normal is refitted this many times without the points farther
#: than `STEP_FIT_KEEP_M` from their side's plane (bars of a crank, a back layer's).
STEP_FIT_ROUNDS = 2
STEP_FIT_KEEP_M = 0.01


def parallel_planes(own_points: F64, other_points: F64) -> tuple[Plane, Plane] | None:
    """Two parallel planes (one normal, toward the camera) through two point sets: the
    normal of the set with more points (a total least-squares fit, refitted without the
    points farther than `STEP_FIT_KEEP_M`: bars of a crank, of a back layer), each plane at
    its own points' median along it. A side of a step seen on a small part of the view
    fits its normal a degree or two off: carried across the step, that put the far side's
    crossings 26 mm off its plane 0.7 m away, outside the band (stepped tuning frame
    1324/0); a joint fit of both sides let a narrow strip at the view's edge pull the
    step 2.4 cm off (1321/1)."""
    sets = [np.asarray(own_points, np.float64), np.asarray(other_points, np.float64)]
    if min(len(x) for x in sets) < 3:
        return None
    big = sets[0] if len(sets[0]) >= len(sets[1]) else sets[1]
    for _ in range(STEP_FIT_ROUNDS + 1):
        try:
            fit = fit_plane_lsq(big)
        except InputError:  # fewer than three points left, or collinear ones
            return None
        big = big[np.abs(fit.distance(big)) <= STEP_FIT_KEEP_M]
    n = fit.n
    pa, pb = (Plane(n, -float(np.median(x @ n))) for x in sets)
    return pa, pb


#: A flat layer's own points are split along a bar family at these quantiles of their
#: position across it (`split_sides`) ...
SPLIT_QUANTILES = np.linspace(0.1, 0.9, 17)
#: ... on at most this many of them (a random draw is not needed: the points are the
#: strided subsample, thinned regularly).
SPLIT_MAX_POINTS = 4000


@dataclass(frozen=True)
class StepSplit:
    """Where `split_sides` cut a flat layer's points: along the line (u, v) . `side_uv` =
    `cut_m` on `PlaneSurface(base)`, the plane through the points past it lying `step_m`
    behind the plane through the rest (negative: in front)."""

    base: Plane
    side_uv: F64
    cut_m: float
    step_m: float

    def past_cut_m(self, points: F64) -> F64:
        """How far past the cut each of `points` (N, 3) lies (m, negative before it)."""
        uv = PlaneSurface(self.base).to_uvh(np.asarray(points, np.float64))[:, :2]
        return np.asarray(uv @ self.side_uv - self.cut_m, dtype=np.float64)


def split_sides(
    base: Plane, points: F64, bar_directions: list[F64], min_step_m: float = STEP_RANGE_M[0]
) -> StepSplit | None:
    """The two sides of a step that one plane bridges: of a flat layer's `points` (N, 3),
    the cut along a bar family (3-D directions) whose two sides' parallel planes
    (`parallel_planes`) hold the most points within `STEP_FIT_KEEP_M`, and the step from
    the plane before the cut to the plane beyond it (m, positive behind); None where no
    split is a step (at least `min_step_m`, at most `STEP_RANGE_M`) with
    `STEP_MIN_BESIDE_POINTS` on each side.

    Across a step of 50 mm, a RANSAC plane tilted 5 deg holds both sides in its band and
    finds their crossings, but its surface lies up to 26 mm off them: 3 of its 9
    crossings' ridge readings lay within `layers.ON_SURFACE_TOL_M` of it (stepped frame
    5/0), where a flat layer's all do."""
    pts = np.asarray(points, np.float64)
    stride = max(1, int(np.ceil(len(pts) / SPLIT_MAX_POINTS)))
    sample = pts[::stride]
    if len(sample) < 2 * STEP_MIN_BESIDE_POINTS // stride:
        return None
    flat = PlaneSurface(base)
    uv = flat.to_uvh(sample)[:, :2]
    min_side = max(3, STEP_MIN_BESIDE_POINTS // stride)
    best: tuple[int, F64, float, float] | None = None
    for side_uv in _across_families(flat, bar_directions):
        across = uv @ side_uv
        for cut in np.quantile(across, SPLIT_QUANTILES):
            beyond = across > cut
            if min(int(beyond.sum()), int((~beyond).sum())) < min_side:
                continue
            fitted = parallel_planes(sample[~beyond], sample[beyond])
            if fitted is None:
                continue
            pa, pb = fitted
            held = int((np.abs(pa.distance(sample[~beyond])) <= STEP_FIT_KEEP_M).sum()) + int(
                (np.abs(pb.distance(sample[beyond])) <= STEP_FIT_KEEP_M).sum()
            )
            if best is None or held > best[0]:
                best = (held, side_uv, float(cut), float(pb.d - pa.d))
    if best is None:
        return None
    _, side_uv, cut, step = best
    if not min_step_m <= abs(step) <= STEP_RANGE_M[1]:
        return None
    return StepSplit(base, side_uv, cut, step)


#: The sides of a split are gathered again this many times from the whole cloud, each
#: within the band of its own plane refitted on the last gathering (`regather_sides`) ...
SPLIT_REGATHER_ROUNDS = 2
#: ... on its side of the cut or within this of it (m), nearer its own plane than the
#: other's: the cut is one of `SPLIT_QUANTILES`, and may fall a bar or two short of the
#: edge (a bar spacing is 0.1-0.2 m).
SPLIT_EDGE_MARGIN_M = 0.15


def regather_sides(
    split: StepSplit, points: F64, own: npt.NDArray[np.bool_], band_m: float
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_], tuple[Plane, Plane] | None]:
    """The two sides of `split` among `points` (N, 3: the cloud), before and past the cut,
    and their two parallel planes (`parallel_planes`; None where they fit none). From the
    bridging plane's own points (`own`, a mask over `points`) either side of the cut, each
    side is gathered again as the points within `band_m` of its plane, the two refitted
    with one normal on the last gathering, `SPLIT_REGATHER_ROUNDS` times. The bridging
    plane's band holds a side only where it passes within a band of it, and cuts its bars
    (a bar diameter or two deep) at a slant: sides fitted to those points kept a degree or
    more of the plane's tilt (a 43 mm step, both sides 3.4 deg off and the crossings along
    the crank missed: stepped tuning frame 1767/1)."""
    past = split.past_cut_m(points)
    a, b = own & (past <= 0.0), own & (past > 0.0)
    fitted = parallel_planes(points[a], points[b])
    for _ in range(SPLIT_REGATHER_ROUNDS):
        if fitted is None:
            break
        da, db = (np.abs(p.distance(points)) for p in fitted)
        a2 = (past <= SPLIT_EDGE_MARGIN_M) & (da <= band_m) & (da <= db)
        b2 = (past > -SPLIT_EDGE_MARGIN_M) & (db <= band_m) & (db < da)
        if int(a2.sum()) < STEP_MIN_BESIDE_POINTS or int(b2.sum()) < 3:
            break
        a, b = a2, b2
        fitted = parallel_planes(points[a], points[b])
    return a, b, fitted


def step_between(
    base: Plane,
    own_points: F64,
    beside_points: F64,
    step_m: float,
    bar_directions: list[F64],
) -> SteppedSurface | None:
    """The stepped surface of the chosen side (its layer's points `own_points`, its mid-plane
    `base`) and a parallel side about `step_m` behind it (`beside_points`: that side's
    points beside the chosen layer): both sides' planes refitted with one normal
    (`parallel_planes`), moved to the chosen side's mid-plane, the edge along whichever bar
    family (3-D directions) separates the two sides' points best (`_best_cut`); None where
    neither leaves fewer than `STEP_EDGE_MAX_WRONG` on the wrong side, and where the
    refitted sides lie less than `STEP_RANGE_M`[0] apart: one layer that the candidate
    planes cut at a tilt (occ_pipe 1472/1, unseen: a front plane 2.4 deg off, half hidden
    behind a pipe, put the layer's far half 41 mm behind it, 9 mm once refitted, and the
    "step" was taken, its surface off the crossings)."""
    fitted = parallel_planes(own_points, beside_points)
    if fitted is not None:
        own_plane, other_plane = fitted
        step_m = other_plane.d - own_plane.d
        if abs(step_m) < STEP_RANGE_M[0]:
            return None
        # The mid-plane lies behind the visible bar surfaces the points are on.
        behind = float(np.median(base.distance(own_points)))
        base = Plane(own_plane.n, own_plane.d + behind)
    flat = PlaneSurface(base)
    own = flat.to_uvh(own_points)[:, :2]
    other = flat.to_uvh(beside_points)[:, :2]
    best: tuple[float, F64, float] | None = None
    for m in _across_families(flat, bar_directions):
        for side in (m, -m):
            cut, wrong = _best_cut(own @ side, other @ side)
            if best is None or wrong < best[0]:
                best = (wrong, side, cut)
    if best is None or best[0] > STEP_EDGE_MAX_WRONG * min(len(own), len(other)):
        return None
    return SteppedSurface(base, best[1], best[2], float(step_m))


def _across_families(flat: PlaneSurface, bar_directions: list[F64]) -> list[F64]:
    """Per bar family (3-D direction) not along the plane's normal: the unit (u, v)
    direction across it on `flat` (an edge along the family is a line of constant
    position along it)."""
    out = []
    for d in bar_directions:
        along = np.array([float(d @ flat.u_axis), float(d @ flat.v_axis)])
        norm = float(np.linalg.norm(along))
        if norm >= 1e-6:
            out.append(np.array([-along[1], along[0]]) / norm)
    return out


def _best_cut(own: F64, other: F64) -> tuple[float, int]:
    """The cut along a line that leaves the fewest of `own` beyond it and of `other` before
    it, and how many it leaves (the midpoint of the widest gap among equals)."""
    a, b = np.sort(own), np.sort(other)
    cuts = np.unique(np.concatenate([a, b]))
    wrong = (len(a) - np.searchsorted(a, cuts, side="right")) + np.searchsorted(
        b, cuts, side="right"
    )
    k = int(np.argmin(wrong))
    # Between the cut point and the next one beyond it: the middle of the gap.
    nxt = cuts[k + 1] if k + 1 < len(cuts) else cuts[k]
    return 0.5 * float(cuts[k] + nxt), int(wrong[k])


def stepped_cut(
    frame: RGBDFrame, surface: SteppedSurface, band_m: float
) -> tuple[npt.NDArray[np.bool_], F64, npt.NDArray[np.intp]]:
    """The frame's valid pixels within `band_m` of the stepped surface: their mask
    (height, width), camera-frame points (N, 3) and flat pixel indices (N,)."""
    mask = np.zeros(frame.shape, dtype=bool)
    points, idx = frame.points(frame.valid)
    on = np.abs(surface.to_uvh(points)[:, 2]) <= band_m
    mask.flat[idx[on]] = True
    return mask, points[on], idx[on]


#: A side's mid-plane is re-read from its crossings' ridges where it has this many.
STEP_MIN_RIDGE_READINGS = 2


def refit_through_ridges(
    surface: SteppedSurface, ridge_mids_cam: list[F64]
) -> SteppedSurface | None:
    """The stepped surface with each side moved to the median height of its crossings' own
    mid-surface readings (`Detection.ridge_mid_cam`); None where neither side has
    `STEP_MIN_RIDGE_READINGS`. Each side's plane was placed by its points' median height
    less the chosen side's offset to its mid-plane, and a side seen obliquely shows more of
    its bars' flanks: a strip at the view's edge sat 6 mm behind its crossings, which then
    projected 7 px off (stepped tuning frame 1321/1)."""
    if not ridge_mids_cam:
        return None
    q = surface.to_uvh(np.asarray(ridge_mids_cam, dtype=np.float64))
    beyond = surface.beyond(q[:, :2])
    shifts = []
    for side in (~beyond, beyond):
        shifts.append(
            float(np.median(q[side, 2])) if int(side.sum()) >= STEP_MIN_RIDGE_READINGS else None
        )
    if shifts[0] is None and shifts[1] is None:
        return None
    own = shifts[0] or 0.0
    other = shifts[1] if shifts[1] is not None else own
    base = Plane(surface.base.n, surface.base.d - own)
    return SteppedSurface(base, surface.side_uv, surface.edge_m, surface.step_m - other + own)
