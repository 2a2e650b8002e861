"""Bars in front of the tying layer that the depth camera cannot measure.

A stereo D4xx gives no depth nearer than its minimum range (0.28 m at 1280x720), a ToF
camera none nearer than its own (0.5 m for the Azure Kinect class). A cage seen from
closer than that shows its outer layer as bands of invalid depth across the image, and the
layer behind it, which does have depth, reads as a good grid: tied, the tool would go
through the outer bars to reach it. So the layer choice is checked for such bands: long,
straight runs of invalid depth, wider than speckle, with measured depth on both sides
behind the chosen layer (a band beside a measured object at the layer or nearer is that
object's stereo shadow or a dark patch on it, not a bar in front; a band with unmeasured
depth on one side is the edge of a larger surface out of range, a board, not a bar).

The test runs on the invalid-depth mask cut down `DOWNSAMPLE` times, turned through
`ANGLE_STEP_DEG` steps; at each angle a column is a band where at least
`BAND_INVALID_FRACTION` of its pixels inside the image are invalid and it spans at least
`BAND_LENGTH_FRACTION` of the image along that direction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.surfaces import PlaneSurface, Surface

if TYPE_CHECKING:
    from perception.grid_detector import BarSet

#: The invalid-depth mask is tested at 1/DOWNSAMPLE of the resolution of a camera of
#: `REFERENCE_FX_PX` (fewer times on a camera of a shorter focal length, in proportion).
DOWNSAMPLE = 4
#: The focal length (px) the pixel sizes here were set on: the D435 at 1280 x 720. A band
#: is a size seen from the camera (an angle), not a number of pixels: on a camera of focal
#: length f the pixel sizes are scaled by f / REFERENCE_FX_PX. Sized in pixels of any
#: camera, a 512 x 424 ToF (f 365) took a 60 mm pipe 0.4 m away (55 px, under 0.15 of its
#: 424 px short side) for a bar in front.
REFERENCE_FX_PX = 910.0
#: ... and the short side of that camera's image (px), which `BAND_MAX_WIDTH_FRACTION`
#: is a share of.
REFERENCE_SHORT_SIDE_PX = 720.0
ANGLE_STEP_DEG = 5.0
#: A coarse angle with a run of columns this invalid is searched again in these steps.
NOMINATE_FRACTION = 0.4
FINE_STEP_DEG = 1.0
#: A band column is this invalid over its length in the image...
BAND_INVALID_FRACTION = 0.8
#: ...and the column spans this share of the image's extent along the band.
BAND_LENGTH_FRACTION = 0.6
#: A band is at least this wide (full-resolution pixels of the reference camera): a 6 mm
#: bar at a D4xx's 0.28 m minimum range is 19 px wide; speckle and thin-structure losses
#: are narrower.
BAND_MIN_WIDTH_PX = 12.0
#: ... on a camera whose minimum range is this (m). A bar under a longer minimum range
#: may stand farther away, so thinner: the least width is scaled by this over the frame's
#: `min_range_m` where that is longer (a 6 mm bar just under a ToF's 0.5 m is 6 px at f
#: 504, 7.5 px at 0.4 m). A frame that does not say its minimum range is sized as if it
#: were this.
REFERENCE_MIN_RANGE_M = 0.28
#: ... and at most this share of the reference camera's short side (108 px: a wall or a
#: board out of range is not a bar; a 32 mm bar 0.27 m away is as wide).
BAND_MAX_WIDTH_FRACTION = 0.15
#: The measured depth beside a band must lie this far (m) behind the chosen layer...
SHADOW_MARGIN_M = 0.03
#: ... and cover this share of the strip either side of it (as wide as the band).
SIDE_VALID_FRACTION = 0.5


@dataclass(frozen=True)
class UnmeasuredBand:
    """A band of invalid depth crossing the view: its direction in the image (deg, 0 =
    image x), its width (full-resolution px), the share of the image it spans, and a
    pixel (u, v) on its centre line (full resolution)."""

    angle_deg: float
    width_px: float
    span: float
    centre_px: tuple[float, float]
    #: How many separate runs at this angle pass as bands (the widest is this one): an
    #: outer layer's bars a spacing apart, or one object.
    runs: int = 1


def unmeasured_bands(frame: RGBDFrame, layer_distance_m: float) -> list[UnmeasuredBand]:
    """Bands of invalid depth in front of a layer `layer_distance_m` from the camera
    (module docstring): at most one per direction, the widest."""
    h, w = frame.shape
    scale = frame.intrinsics.fx / REFERENCE_FX_PX
    ds = max(1, int(round(DOWNSAMPLE * scale)))
    hs, ws = max(1, h // ds), max(1, w // ds)
    invalid = cv2.resize((~frame.valid).astype(np.uint8), (ws, hs), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(
        np.where(frame.valid, frame.depth_m, 0.0).astype(np.float32),
        (ws, hs),
        interpolation=cv2.INTER_NEAREST,
    )
    min_w = band_min_width_px(frame) / ds
    max_w = BAND_MAX_WIDTH_FRACTION * REFERENCE_SHORT_SIDE_PX * scale / ds
    found: list[UnmeasuredBand] = []
    size = int(np.ceil(np.hypot(hs, ws)))

    def turned(
        img: npt.NDArray[np.integer | np.floating], angle: float
    ) -> npt.NDArray[np.integer | np.floating]:
        """`img` turned so that the direction `angle` runs down the columns."""
        return np.asarray(cv2.warpAffine(img, turn(angle), (size, size), flags=cv2.INTER_NEAREST))

    def turn(angle: float) -> npt.NDArray[np.float64]:
        return _turn(hs, ws, angle)

    def columns(angle: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Each column's invalid share and its length inside the image at `angle`."""
        length = _turned_lengths(hs, ws, angle)
        frac = turned(invalid, angle).sum(axis=0) / np.maximum(length, 1.0)
        return np.asarray(frac, dtype=np.float64), length

    def band_at(angle: float) -> UnmeasuredBand | None:
        frac, length = columns(angle)
        full = length.max()
        band_cols = (frac >= BAND_INVALID_FRACTION) & (length >= BAND_LENGTH_FRACTION * full)
        runs = [(c0, c1) for c0, c1 in _runs(band_cols) if min_w <= c1 - c0 <= max_w]
        if not runs:
            return None
        # The depth and the image's extent are turned only where a band may be (most
        # frames have none).
        M = turn(angle)
        in_r = np.asarray(turned(np.ones((hs, ws), np.uint8), angle), dtype=np.uint8)
        dep_r = np.asarray(turned(depth, angle), dtype=np.float32)
        best: UnmeasuredBand | None = None
        passed = 0
        for c0, c1 in runs:
            width = c1 - c0
            if not _far_on_both_sides(dep_r, in_r, c0, c1, layer_distance_m):
                continue
            col = 0.5 * (c0 + c1)
            rows = np.flatnonzero(in_r[:, int(col)])
            row = 0.5 * (rows[0] + rows[-1]) if rows.size else size / 2.0
            back = cv2.invertAffineTransform(M)
            u, v = back @ np.array([col, row, 1.0])
            band = UnmeasuredBand(
                float(angle),
                width * ds,
                float(length[c0:c1].mean() / full),
                (float(u) * ds, float(v) * ds),
            )
            across = cross_section_px(frame, band, 2.0 * max_w * ds)
            if across is not None and across > max_w * ds:
                continue
            passed += 1
            if best is None or band.width_px > best.width_px:
                best = band
        return None if best is None else replace(best, runs=passed)

    for coarse in np.arange(0.0, 180.0, ANGLE_STEP_DEG):
        # A band a few degrees off the coarse angle drifts across its columns along the
        # image (2.5 deg: 31 px over 720 rows, more than a bar at the minimum range is
        # wide), so no column reads it invalid enough: angles with a looser candidate are
        # searched at `FINE_STEP_DEG` about it.
        frac, length = columns(float(coarse))
        loose = (frac >= NOMINATE_FRACTION) & (length >= BAND_LENGTH_FRACTION * length.max())
        if not any(min_w <= c1 - c0 for c0, c1 in _runs(loose)):
            continue
        reach = FINE_STEP_DEG * np.floor(0.5 * ANGLE_STEP_DEG / FINE_STEP_DEG)
        fine = np.arange(coarse - reach, coarse + reach + 1e-9, FINE_STEP_DEG)
        bands = [b for b in (band_at(float(a) % 180.0) for a in fine) if b is not None]
        if bands:
            found.append(max(bands, key=lambda b: b.width_px))
    # Neighbouring coarse angles may find one band twice: the widest of those within a
    # coarse step of each other.
    found.sort(key=lambda b: -b.width_px)
    kept: list[UnmeasuredBand] = []
    for b in found:
        if all(_angle_apart(b.angle_deg, k.angle_deg) > ANGLE_STEP_DEG for k in kept):
            kept.append(b)
    found = sorted(kept, key=lambda b: b.angle_deg)
    return found


def band_min_width_px(frame: RGBDFrame) -> float:
    """The least width (full-resolution px) of a band in `frame`: `BAND_MIN_WIDTH_PX` seen
    from its camera's focal length, and from its minimum range where that is longer than
    the reference's (module constants)."""
    width = BAND_MIN_WIDTH_PX * (frame.intrinsics.fx / REFERENCE_FX_PX)
    r = frame.min_range_m
    if r is not None and r > REFERENCE_MIN_RANGE_M:
        width *= REFERENCE_MIN_RANGE_M / r
    return width


def _turn(hs: int, ws: int, angle: float) -> npt.NDArray[np.float64]:
    """The affine map that turns an (hs, ws) image so that the direction `angle` (deg from
    image x toward y) runs down the columns of a square image its diagonal wide."""
    size = int(np.ceil(np.hypot(hs, ws)))
    centre = (ws / 2.0, hs / 2.0)
    # OpenCV's positive angle turns the image counter-clockwise on screen (rows run
    # down): a direction `angle` from +x toward +y comes to +y when turned by
    # angle - 90 (90 - angle would mirror it, and the centre line would cross an
    # oblique band instead of running along it).
    M = np.asarray(cv2.getRotationMatrix2D(centre, float(angle) - 90.0, 1.0), np.float64)
    M[:, 2] += np.array([size / 2.0 - centre[0], size / 2.0 - centre[1]])
    return M


@lru_cache(maxsize=1024)
def _turned_lengths(hs: int, ws: int, angle: float) -> npt.NDArray[np.float64]:
    """Each column's length inside an (hs, ws) image turned for `angle` (`_turn`). It
    depends on the frame's size alone (a camera streams one size), and turning the image's
    extent was half the band search's warps. Read-only: it is shared."""
    size = int(np.ceil(np.hypot(hs, ws)))
    extent = cv2.warpAffine(
        np.ones((hs, ws), np.uint8), _turn(hs, ws, angle), (size, size), flags=cv2.INTER_NEAREST
    )
    length = np.asarray(np.asarray(extent, dtype=np.uint8).sum(axis=0), dtype=np.float64)
    length.flags.writeable = False
    return length


def cross_section_px(frame: RGBDFrame, band: UnmeasuredBand, reach_px: float) -> float | None:
    """The width (full-resolution px) of the invalid run across `band`: the median over
    cross-sections of its centre line, each the run through the centre pixel bounded by
    measured depth within `reach_px` either side. None where no cross-section is bounded.

    The band's own width is a run of turned columns, at its angle. A pipe wider than any
    band (`BAND_MAX_WIDTH_FRACTION`), a few degrees off the angle searched, can leave a
    run of columns narrow enough to pass (occ_pipe tuning frames 1445/1, 1924/1: pipes of
    57 and 43 mm at 0.25 m read 104 px, their cross-sections 119-187 px; an outer layer's
    bars under the range read 22-37 px either way on the d435_near tuning frames). Where
    the band crosses a bar of the other way, a cross-section runs along that bar and is
    not bounded: the median is over the rest."""
    h, w = frame.shape
    a = np.deg2rad(band.angle_deg)
    normal = np.array([-np.sin(a), np.cos(a)])
    reach = int(np.ceil(reach_px))
    t = np.arange(-reach, reach + 1)
    centre = _centre_line_px(band, frame)
    if not len(centre):
        return None
    px = centre[:, None, :] + t[None, :, None] * normal[None, None, :]
    u = np.rint(px[..., 0]).astype(np.int64)
    v = np.rint(px[..., 1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    measured = frame.valid[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)] & inside
    # Cut off at the image's edge, a run is not bounded there.
    bounded = measured | ~inside
    widths = []
    for k in range(len(centre)):
        if bounded[k, reach]:
            continue
        left = np.flatnonzero(bounded[k, :reach])
        right = np.flatnonzero(bounded[k, reach:])
        if not left.size or not right.size:
            continue
        i0, i1 = int(left[-1]), reach + int(right[0])
        if not (measured[k, i0] and measured[k, i1]):
            continue
        widths.append(i1 - i0 - 1)
    return float(np.median(widths)) if widths else None


def _angle_apart(a_deg: float, b_deg: float) -> float:
    """The angle between two image directions (deg, modulo 180)."""
    d = abs(a_deg - b_deg) % 180.0
    return min(d, 180.0 - d)


def _runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, end) of each run of True."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _far_on_both_sides(
    depth: npt.NDArray[np.float32],
    inside: npt.NDArray[np.uint8],
    c0: int,
    c1: int,
    layer_distance_m: float,
) -> bool:
    """Whether the strips either side of columns [c0, c1) are mostly measured
    (`SIDE_VALID_FRACTION`: a bar has background on both sides; the edge of a board out of
    range has more of the board on one) and lie behind the layer (by `SHADOW_MARGIN_M`)."""
    width = max(2, c1 - c0)
    for a, b in ((c0 - width, c0), (c1, c1 + width)):
        a, b = max(0, a), min(depth.shape[1], b)
        if b <= a:
            return False
        seen = inside[:, a:b] > 0
        measured = seen & (depth[:, a:b] > 0.0)
        if measured.sum() < SIDE_VALID_FRACTION * max(int(seen.sum()), 1):
            return False
        if float(np.median(depth[:, a:b][measured])) < layer_distance_m + SHADOW_MARGIN_M:
            return False
    return True


#: A band along which the chosen layer itself would lie nearer than its own nearest
#: measured point, less this (m), is that layer passing under the camera's range (a layer
#: seen at an angle, its near side too close), not a bar in front of it.
UNDER_RANGE_MARGIN_M = 0.01
#: ... on a curved layer, none: along a column cage's apex under the range, the surface
#: lies only just nearer than the measured flanks' nearest point (cylinder_tof tuning seed
#: 112: 0.494 m on the band against 0.501 m, where the fit read the radius 10-25 % long; a
#: fit that reads it right puts the band nearer still).
UNDER_RANGE_MARGIN_CURVED_M = 0.0
#: The layer's nearest measured point: this low percentile of its points' depths.
NEAREST_PERCENTILE = 1.0


def _centre_line_px(band: UnmeasuredBand, frame: RGBDFrame) -> npt.NDArray[np.float64]:
    """Up to 64 pixels (N, 2) along the band's centre line, inside the image."""
    h, w = frame.shape
    a = np.deg2rad(band.angle_deg)
    t = np.linspace(-np.hypot(h, w) / 2, np.hypot(h, w) / 2, 64)
    u = band.centre_px[0] + t * np.cos(a)
    v = band.centre_px[1] + t * np.sin(a)
    on = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return np.column_stack([u[on], v[on]])


def under_range_along(frame: RGBDFrame, surface: Surface, bands: Sequence[UnmeasuredBand]) -> int:
    """How many of `bands` `surface` explains: along a band's centre line it lies, in the
    median, nearer than the frame's minimum range, so the camera could not measure it
    there. 0 where the frame does not say its range."""
    if frame.min_range_m is None:
        return 0
    n = 0
    for b in bands:
        line = _centre_line_px(b, frame)
        if not len(line):
            continue
        z = surface.ray_intersection(frame.intrinsics.rays(line))[:, 2]
        z = z[np.isfinite(z) & (z > 0)]
        n += bool(z.size and float(np.median(z)) < frame.min_range_m)
    return n


#: A band is the tying layer's own front bar passing under the range (`own_bar`) when it
#: runs along one of the layer's bar families (within OWN_BAR_ANGLE_DEG on the surface)
#: at a place the family's spacing puts a bar (within OWN_BAR_LATTICE_FRACTION of a
#: spacing, at most OWN_BAR_MAX_SPACINGS from a bar read), as wide as that family's bars
#: at the layer's depth (OWN_BAR_WIDTH_RATIO of the width expected), and the layer's
#: front face along it lies no farther than OWN_BAR_DEPTH_TOL_M behind the layer's
#: nearest measured point, which is itself the nearest depth the frame measures (within
#: OWN_BAR_NEAREST_TOL_M): the layer reaches the camera's range there.
OWN_BAR_ANGLE_DEG = 6.0
OWN_BAR_LATTICE_FRACTION = 0.2
OWN_BAR_MAX_SPACINGS = 2
OWN_BAR_WIDTH_RATIO = (0.3, 1.25)
OWN_BAR_DEPTH_TOL_M = 0.002
OWN_BAR_NEAREST_TOL_M = 0.005
#: The layer's front face: this percentile of its points' heights above its surface.
FRONT_FACE_PERCENTILE = 95.0


def _band_on_surface(
    frame: RGBDFrame, surface: Surface, band: UnmeasuredBand
) -> npt.NDArray[np.float64] | None:
    """The band's centre line cast onto the layer's surface, as (N, 3) surface
    coordinates (u, v, height); None where fewer than 8 of its rays meet the surface."""
    p = surface.ray_intersection(frame.intrinsics.rays(_centre_line_px(band, frame)))
    p = p[np.isfinite(p).all(axis=1) & (p[:, 2] > 0)]
    return None if len(p) < 8 else surface.to_uvh(p)


def _surface_direction(uvh: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The unit (u, v) direction of points along a line on the surface."""
    uv = uvh[:, :2] - uvh[:, :2].mean(axis=0)
    return np.asarray(np.linalg.svd(uv, full_matrices=False)[2][0], np.float64)


def _degrees_between(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    """The angle between two undirected 2-D directions (deg, 0-90)."""
    cos = abs(float(a @ b)) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
    return float(np.degrees(np.arccos(min(1.0, cos))))


#: A band is a bar of an outer layer only where, cast onto the layer, it runs within this
#: of one of the layer's bar families (the tolerance `layers.OUTER_FAMILY_TOL_DEG` gives
#: two layers with the same bars): a cage's layers carry bars the same two ways, and cast
#: between parallel planes through the camera centre a line keeps its direction (the
#: outer layer under range of d435_near tuning seed 111: 0.1-1.1 deg off). Anything
#: else under the range (a pipe or a cable across the view) is clutter in front of the
#: layer, not a layer it would be tied through (occ_pipe tuning seeds 453/1 and 323/0:
#: pipes of 53 and 44 mm at 0.27 m, read as bands 10-28 and 12-25 deg off the nearest
#: family, refused layers of 8 and 10 crossings).
ALONG_BAR_MAX_DEG = 8.0


def along_bars(
    frame: RGBDFrame, surface: Surface, band: UnmeasuredBand, bar_sets: Sequence[BarSet]
) -> bool:
    """Whether `band`, cast onto `surface`, runs along one of `bar_sets`
    (`ALONG_BAR_MAX_DEG`); with no bar families read, every band does (the safe side)."""
    if not bar_sets:
        return True
    uvh = _band_on_surface(frame, surface, band)
    if uvh is None:
        return True
    direction = _surface_direction(uvh)
    return any(_degrees_between(direction, b.direction) <= ALONG_BAR_MAX_DEG for b in bar_sets)


def own_bar(
    frame: RGBDFrame,
    surface: Surface,
    band: UnmeasuredBand,
    bar_sets: Sequence[BarSet],
    front_m: float,
    nearest_m: float,
    frame_nearest_m: float,
) -> bool:
    """Whether `band` is the layer's own front bar under the camera's range, not a bar in
    front of it (the module constants above). A camera close to a layer seen slightly
    turned has the layer's nearest front bar just under its range (d435_near tuning seed
    207: a bar at 0.273-0.281 m, the D435's range 0.28 m), its crossings in view behind.

    A bar of an outer layer fully under the range in front of a layer seen square on meets
    the depth test as well; it is told apart by its width (an outer layer 10 cm or more
    in front, at 0.4 m or less, reads 1.3 times wider or more than the layer's own bars)
    and by where it lies (the layer's spacing would put a bar there by chance)."""
    if not bar_sets or nearest_m > frame_nearest_m + OWN_BAR_NEAREST_TOL_M:
        return False
    uvh = _band_on_surface(frame, surface, band)
    if uvh is None:
        return False
    intr = frame.intrinsics
    uvh[:, 2] = front_m
    z_front = float(np.median(surface.from_uvh(uvh)[:, 2]))
    if z_front > nearest_m + OWN_BAR_DEPTH_TOL_M:
        return False
    # The widest family's width: a family seen as two or three bars can read half its
    # width (d435_near tuning seed 203: 4.5 mm for 10 mm bars), seldom more.
    expected_px = intr.fx * max(s_.diameter_m for s_ in bar_sets) / z_front
    lo, hi = OWN_BAR_WIDTH_RATIO
    if not lo <= band.width_px / max(expected_px, 1e-6) <= hi:
        return False
    direction = _surface_direction(uvh)
    for bars in bar_sets:
        spacing = bars.spacing_m
        if spacing is None or spacing <= 0.0:
            continue
        if _degrees_between(direction, bars.direction) > OWN_BAR_ANGLE_DEG:
            continue
        o = float(np.median(uvh[:, :2] @ bars.normal))
        k = (o - bars.offsets_m[np.argmin(np.abs(bars.offsets_m - o))]) / spacing
        reach = OWN_BAR_MAX_SPACINGS + OWN_BAR_LATTICE_FRACTION
        if abs(k) <= reach and abs(k - round(k)) <= OWN_BAR_LATTICE_FRACTION:
            return True
    return False


def is_lone_band(bands: Sequence[UnmeasuredBand]) -> bool:
    """Whether `bands` is a single band, the only run at its angle: one object under the
    range (a pipe, a conduit, a cable, a tool's arm), not an outer layer.

    A cage's outer layer under the range shows its bars a spacing apart or both ways:
    on the d435_near tuning frames whose front layer lies under the D435's 0.28 m, two
    directions every time (111/0, 112/0, 121/1), as on cylinder_tof 114/0. The refusals
    on a lone band were all wrong but one: on flat layers, the front layer's own bar
    passing under the D435's range in front of the one crossing it shows in range
    (d435_near 737/0); on column cages, a 60 mm PVC pipe 0.2 m in front on the 512 x 424
    ToF (55 px wide, under its 64 px limit) and the cage's own near bar passing under the
    ToF's range (cylinder_tof 112/1, 1404/1). The one right refusal, cylinder_tof 552/1,
    was a column cage's near bar in front of a cylinder fitted 4 cm off through the near
    strips, so the pipeline applies this to flat layers only."""
    return len(bands) == 1 and bands[0].runs == 1


def nearest_measured_m(frame: RGBDFrame) -> float | None:
    """The nearest depth the frame measures (the 0.1th percentile, every 4th pixel): the
    camera's minimum range, about, wherever something in view lies nearer. None where
    nothing is measured."""
    valid = frame.depth_m[::4, ::4][frame.valid[::4, ::4]]
    return float(np.percentile(valid, 0.1)) if valid.size else None


def bands_in_front(
    frame: RGBDFrame,
    surface: Surface,
    layer_points_cam: npt.NDArray[np.float64],
    bar_sets: Sequence[BarSet] = (),
    clutter: list[UnmeasuredBand] | None = None,
) -> list[UnmeasuredBand]:
    """The `unmeasured_bands` that lie in front of the layer on `surface` whose measured
    points are `layer_points_cam` (N, 3): those along which the layer, were it there,
    would have been measured (its depth on the band's centre line, in the median, within
    what it shows elsewhere), and that are not its own front bar under the range
    (`own_bar`, with the layer's `bar_sets` on `surface`). Given a `clutter` list, bands in
    front that do not run along its bars (`along_bars`) are moved there (something under
    the range across the view: not a layer, still in the tool's way); without one they
    count as bars in front."""
    if not len(layer_points_cam):
        return []
    sub = layer_points_cam[:: max(1, len(layer_points_cam) // 5000)]
    z_layer = sub[:, 2]
    bands = unmeasured_bands(frame, float(np.median(z_layer)))
    if not bands:
        return []
    nearest = float(np.percentile(z_layer, NEAREST_PERCENTILE))
    flat = isinstance(surface, PlaneSurface)
    margin = UNDER_RANGE_MARGIN_M if flat else UNDER_RANGE_MARGIN_CURVED_M
    intr = frame.intrinsics
    out = []
    for b in bands:
        line = _centre_line_px(b, frame)
        if not len(line):
            continue
        z = surface.ray_intersection(intr.rays(line))[:, 2]
        z = z[np.isfinite(z) & (z > 0)]
        if z.size and float(np.median(z)) < nearest - margin:
            continue
        out.append(b)
    if clutter is not None:
        across = [b for b in out if not along_bars(frame, surface, b, bar_sets)]
        clutter.extend(across)
        out = [b for b in out if b not in across]
    if out and bar_sets:
        front_m = float(np.percentile(surface.to_uvh(sub)[:, 2], FRONT_FACE_PERCENTILE))
        measured = nearest_measured_m(frame)
        frame_nearest = nearest if measured is None else measured
        out = [
            b
            for b in out
            if not own_bar(frame, surface, b, bar_sets, front_m, nearest, frame_nearest)
        ]
    return out
