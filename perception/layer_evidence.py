"""How much a candidate layer looks like a rebar grid: the score the tying layer is chosen by.

A candidate plane's inlier band is rasterised in the plane (perspective removed) from the
frame's strided depth subsample, and measured with the grid detector's own machinery
(`GridDetector` bar sets and arm-support test):

- `families`: the share of the raster's gradient energy within `family_tol_deg` of the two
  bar families' normals, 0 unless the families are 60-120 deg apart (a mesh seen from any
  side; a rectangle's outline or one pipe has one direction or no narrow bars);
- `periodicity`: per family, the peak of the normalised autocorrelation of its top-hat
  projection profile at a lag within the bar-spacing range (0.05-0.4 m); the weaker
  family's value (a board's plateau or a lone edge has none);
- `crossings`: candidate crossings (pairs of bars) whose centre and at least three in-view
  arms are occupied and empty beside (GridDetector's `_support`);
- `coverage`: the share of the band's occupied cells that lie on a found bar (a board or
  machinery with a few bar-like edges has most of its cells elsewhere).

`score = crossings x support x families x periodicity x coverage`; a candidate below the
floor (`EvidenceParams`) is no grid. Thresholds are physical: bar diameter 6-32 mm,
spacing 0.05-0.4 m, angle between families 60-120 deg.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d

from perception.grid_detector import (
    WIDTH_BIAS_M,
    BarSet,
    GridDetector,
    GridParams,
    _box_any,
    _direction_3d,
    arm_support,
    top_hat,
)
from perception.layers import TopLayer


@dataclass(frozen=True)
class EvidenceParams:
    bar_diameter_m: tuple[float, float] = (0.006, 0.032)
    spacing_m: tuple[float, float] = (0.05, 0.40)
    family_angle_deg: tuple[float, float] = (60.0, 120.0)
    family_tol_deg: float = 10.0  # gradient energy this close to a family's normal is its
    cell_range_m: tuple[float, float] = (0.002, 0.008)  # raster cell: the sample footprint
    max_points: int = 8000  # larger bands (a wall, a board) are thinned to this many samples
    max_pairs: int = 600  # bar pairs tested for crossings (a 25 x 25 mesh)
    # The floor: below any of these the candidate is no grid.
    min_crossings: int = 4
    min_families: float = 0.25
    min_periodicity: float = 0.2
    min_coverage: float = 0.5
    min_score: float = 0.5


@dataclass(frozen=True)
class GridEvidence:
    """The grid evidence of one candidate layer; `is_grid` False (and `reason` set) when
    it is below the floor."""

    families: float = 0.0
    angle_deg: float = 0.0
    periodicity: float = 0.0
    spacing_m: tuple[float, float] = (0.0, 0.0)
    bar_diameter_m: float = 0.0
    crossings: int = 0
    support: float = 0.0
    coverage: float = 0.0
    score: float = 0.0
    is_grid: bool = False
    reason: str = ""
    #: The two bar directions (camera frame, unit), set A first: where a strip of a
    #: cylindrical cage fails the floor, a cylinder fit tries each as the axis.
    bar_directions: tuple[tuple[float, ...], ...] = ()

    def to_json(self) -> dict[str, object]:
        out = asdict(self)
        out.pop("bar_directions")
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}

    def summary(self) -> str:
        s = (
            f"score {self.score:.2f} = {self.crossings} crossings x support {self.support:.2f}"
            f" x families {self.families:.2f} ({self.angle_deg:.0f} deg)"
            f" x periodicity {self.periodicity:.2f}"
            f" (spacing {self.spacing_m[0] * 1000:.0f}/{self.spacing_m[1] * 1000:.0f} mm)"
            f" x coverage {self.coverage:.2f}"
        )
        return s if self.is_grid else f"{s}; no grid: {self.reason}"


def thin(
    top: TopLayer, stride_px: int, params: EvidenceParams, rng: np.random.Generator
) -> tuple[TopLayer, float]:
    """The layer thinned to at most `max_points` samples (at random: a regular thinning of
    the pixel lattice draws periodic patterns), and the raster cell for it: the samples'
    footprint on the plane at the layer's median depth, within `cell_range_m`."""
    n = len(top.points_cam)
    z = float(np.median(top.points_cam[::7, 2])) if n else 1.0
    base = stride_px * z / top.frame.intrinsics.fx
    # Never sparser than the largest cell: a filled surface sampled sparsely reads as bars.
    ratio = max(1.0, min(n / params.max_points, (params.cell_range_m[1] / base) ** 2))
    if ratio > 1.0:
        keep = np.sort(rng.choice(n, int(n / ratio), replace=False))
        top = replace(top, points_cam=top.points_cam[keep], pixel_idx=top.pixel_idx[keep])
    footprint = base * np.sqrt(ratio)
    return top, float(np.clip(footprint, *params.cell_range_m))


def _families(occ: npt.NDArray[np.uint8], sets: tuple[BarSet, BarSet], tol_deg: float) -> float:
    """Share of the raster's gradient energy across the two bar families."""
    blur = cv2.GaussianBlur(occ.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)
    mag = gx * gx + gy * gy
    strong = mag > mag.max() * 0.05 if mag.max() > 0 else mag > 0
    if strong.sum() < 20:
        return 0.0
    ang = np.degrees(np.arctan2(gy[strong], gx[strong])) % 180.0
    w = mag[strong]
    near = np.zeros(len(ang), dtype=bool)
    for s_ in sets:
        g = np.degrees(np.arctan2(s_.normal[1], s_.normal[0])) % 180.0
        near |= np.abs((ang - g + 90.0) % 180.0 - 90.0) <= tol_deg
    return float(w[near].sum() / w.sum())


def periodicity(
    profile: npt.NDArray[np.float64], cell_m: float, params: EvidenceParams
) -> tuple[float, float]:
    """(peak of the normalised autocorrelation of the top-hat profile within the spacing
    range, its lag in m). A plateau (a board) has no top-hat; one edge has no second peak."""
    th = top_hat(profile, cell_m)
    # Spacings are not exact (bowed bars, hand-placed meshes): tolerate a bar diameter.
    th = gaussian_filter1d(th, max(1.0, 0.5 * params.bar_diameter_m[0] / cell_m))
    lo_lag = int(params.spacing_m[0] / cell_m)
    hi_lag = min(len(th) - 1, int(np.ceil(params.spacing_m[1] / cell_m)))
    r0 = float(th @ th)
    if r0 <= 0 or hi_lag <= lo_lag:
        return 0.0, 0.0
    n = len(th)
    f = np.fft.rfft(th, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[: hi_lag + 1]
    k = lo_lag + int(np.argmax(ac[lo_lag : hi_lag + 1]))
    return float(np.clip(ac[k] / r0, 0.0, 1.0)), k * cell_m


def crossing_support(
    det: GridDetector,
    occ: npt.NDArray[np.uint8],
    lo: npt.NDArray[np.float64],
    hi: npt.NDArray[np.float64],
    a: BarSet,
    b: BarSet,
    max_pairs: int,
) -> npt.NDArray[np.float64]:
    """Mean arm occupancy of every supported crossing of the two bar sets.

    The test of `GridDetector._supports` (centre occupied; `arm_support`) for all bar
    pairs, without the per-crossing local refit.
    """
    cell = det.params.cell_m
    oa, ob = np.meshgrid(a.offsets_m, b.offsets_m, indexing="ij")
    offs = np.stack([oa.ravel(), ob.ravel()], axis=1)[:max_pairs]
    m = np.stack([a.normal, b.normal])
    if abs(np.linalg.det(m)) < 1e-6 or not len(offs):
        return np.zeros(0)
    x = np.asarray(np.linalg.solve(m, offs.T).T, dtype=np.float64)
    x = x[((lo < x) & (x < hi)).all(axis=1)]
    if not len(x):
        return np.zeros(0)
    integral = np.asarray(cv2.integral(occ), dtype=np.int32)
    d = max(a.diameter_m, b.diameter_m, 0.005)
    # Without the local refit the centre may sit a bar radius off a bowed bar.
    centre = _box_any(integral, lo, cell, x, 1.5 * d) == 1
    x = x[centre]
    if not len(x):
        return np.zeros(0)
    support = arm_support(integral, lo, cell, x, a, b, det.params.arm_support_min)
    return np.asarray(support[np.isfinite(support)], dtype=np.float64)


def coarse_bound(top: TopLayer, cell_m: float, params: EvidenceParams | None = None) -> float:
    """The coarse estimate of the score (see `coarse_evidence`)."""
    return coarse_evidence(top, cell_m, params).score


def coarse_evidence(
    top: TopLayer, cell_m: float, params: EvidenceParams | None = None
) -> GridEvidence:
    """A cheap estimate of a layer's score, to skip a far candidate that cannot win
    (`layers.score_candidates` multiplies it by a margin): the evidence on a raster of twice
    the cell from a quarter of the samples (drawn with a fixed seed, so the caller's random
    stream is untouched), i.e. the same samples per cell, so a filled surface stays filled
    and a mesh keeps its bars. An infinite score (no estimate) for a band too small to
    thin."""
    n = len(top.points_cam)
    if n < 4 * 400:
        return GridEvidence(score=float("inf"), reason="too small for a coarse estimate")
    keep = np.sort(np.random.default_rng(0).choice(n, n // 4, replace=False))
    coarse = replace(top, points_cam=top.points_cam[keep], pixel_idx=top.pixel_idx[keep])
    return grid_evidence(coarse, 2.0 * cell_m, params)


def grid_evidence(
    top: TopLayer, cell_m: float, params: EvidenceParams | None = None
) -> GridEvidence:
    """The grid evidence of a layer (usually its strided subsample, see `evidence_cell_m`)."""
    params = params or EvidenceParams()
    det = GridDetector(
        GridParams(
            cell_m=cell_m,
            min_spacing_m=params.spacing_m[0],
            # A bar's profile peak reads up to ~1.25 d wide (`GridParams.max_bar_width_m`).
            max_bar_width_m=1.25 * params.bar_diameter_m[1],
            footprint_cells=0.0,  # `thin` chose the cell from the footprint already
            # The second family is searched only where a grid's could lie: at 30 deg (the
            # detector's floor) a front mesh of 20-32 mm bars read it 22 deg from the first
            # after refinement, and was no grid (bars_20_32mm tuning frames 894/0, 907/1).
            min_bar_angle_deg=params.family_angle_deg[0],
        )
    )
    grid = det._layer_grid(top)
    if grid is None:
        return GridEvidence(reason="no two bar families")
    a_set, b_set = grid.sets
    cos = abs(float(a_set.direction @ b_set.direction))
    angle = float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))
    diameter = 0.5 * (a_set.diameter_m + b_set.diameter_m)
    fam = _families(grid.occ, grid.sets, params.family_tol_deg)
    cells = grid.cells
    per, lags = [], []
    for s_ in grid.sets:
        theta = float(np.arctan2(s_.direction[1], s_.direction[0]))
        prof, _, _ = det._profile(cells, theta)
        p_, lag = periodicity(prof, cell_m, params)
        per.append(p_)
        lags.append(lag)
    # Coverage: occupied cells within a bar radius (plus a cell) of a found bar.
    on_bar = np.zeros(len(cells), dtype=bool)
    for s_ in grid.sets:
        off = np.sort(s_.offsets_m)
        o = cells @ s_.normal
        j = np.clip(np.searchsorted(off, o), 1, max(1, len(off) - 1))
        nearest = np.minimum(np.abs(o - off[j - 1]), np.abs(o - off[np.minimum(j, len(off) - 1)]))
        on_bar |= nearest <= 0.5 * s_.diameter_m + cell_m
    coverage = float(on_bar.mean()) if len(cells) else 0.0
    # Crossings with arm support, as the detector tests them (all pairs at once).
    supports = crossing_support(det, grid.occ, grid.lo, grid.hi, a_set, b_set, params.max_pairs)
    n_cross = len(supports)
    support = float(np.mean(supports)) if n_cross else 0.0
    angle_ok = params.family_angle_deg[0] <= angle <= params.family_angle_deg[1]
    families = fam if angle_ok else 0.0
    period = min(per)
    score = n_cross * support * families * period * coverage
    reasons = []
    if not angle_ok:
        reasons.append(f"families {angle:.0f} deg apart")
    if n_cross < params.min_crossings:
        reasons.append(f"{n_cross} supported crossings < {params.min_crossings}")
    if families < params.min_families:
        reasons.append(f"families {families:.2f} < {params.min_families}")
    if period < params.min_periodicity:
        reasons.append(f"periodicity {period:.2f} < {params.min_periodicity}")
    if coverage < params.min_coverage:
        reasons.append(f"coverage {coverage:.2f} < {params.min_coverage}")
    if score < params.min_score:
        reasons.append(f"score {score:.2f} < {params.min_score}")
    if (
        not params.bar_diameter_m[0] - cell_m
        <= diameter
        <= params.bar_diameter_m[1] + WIDTH_BIAS_M + cell_m
    ):
        reasons.append(f"bar width {diameter * 1000:.0f} mm outside the rebar range")
    return GridEvidence(
        families=fam,
        angle_deg=angle,
        periodicity=period,
        spacing_m=(lags[0], lags[1]),
        bar_diameter_m=diameter,
        crossings=n_cross,
        support=support,
        coverage=coverage,
        score=score,
        is_grid=not reasons,
        reason="; ".join(reasons),
        bar_directions=tuple(
            tuple(float(x) for x in _direction_3d(grid.surface, grid.lo, grid.hi, s_.direction))
            for s_ in grid.sets
        ),
    )
