"""Docking perception: semantic keypoints, SC-RANSAC and the base docking estimate.

Paper 004 §2.1.3 and §2.2. Each detected crossing becomes one 3-D keypoint (the geometric
median of its ROI points on the raw depth, eq. 1); SC-RANSAC then picks the cage's front
layer among all planes through keypoint triples by a structural congruence score
T = S_cop x (w1 S_ort + w2 S_cov) (eq. 2-7) instead of the inlier count alone, and refits
the winner by least squares. `docking_estimate` turns that plane and the camera's mount
extrinsic into the heading error, stand-off distance and lateral offset the base servo
needs.

Two SC-RANSAC implementations select the same plane:

* `sc_ransac_reference`: the literal loop, one hypothesis at a time, scored from scratch.
  Kept as the executable specification (tests) and as the baseline of the speed ratio.
* `sc_ransac`: the one to use. All hypotheses' inlier masks form one boolean matrix; the
  masks are packed into integer keys and de-duplicated, because many triples of a grid
  support exactly the same inlier set, and the scores below depend on the inlier set only.
  Coverage is computed for every distinct set in one batch (least-squares planes from
  batched scatter matrices with closed-form 3x3 eigenvectors; hull areas by an
  Akl-Toussaint octagon filter and simultaneous removal of reflex vertices); orthogonality
  (the costly part) only for the sets that can still beat the best score found so far
  (branch-and-bound on the bound S_cop x (w1 + w2 S_cov), exact since S_ort <= 1). Ties go
  to the earliest hypothesis in both. The two agree up to floating-point rounding of the
  same quantities (SVD vs closed-form eigenvectors, Qhull vs the batched hull), so a
  different selection needs a near-tie at the 1e-12 level; tests check equality on seeded
  sets.
* Cost: C(n, 3) hypotheses x n distances, then one hull per distinct inlier set. CPU time
  on the 2-core dev machine with one BLAS thread (OPENBLAS_NUM_THREADS=1; multi-threaded
  BLAS on these small products only spins and, on a busy machine, doubles the CPU and
  quadruples the wall time): about 2.5 ms at n = 20, 6 ms at 30, 13 ms at 40 and 45 ms at
  60 (34220 hypotheses, ~9900 distinct sets), 100-300x less than the reference. To stay
  within ~10 ms at n = 60, use the sampled mode, e.g. `max_exhaustive_n=30,
  max_hypotheses=3000` (~10 ms at n = 60; it picked the exhaustive mode's inlier set on every
  synthetic frame tried).

Choices the paper leaves open (both implementations share them):

* Collinear triple: its smallest triangle height is below `collinear_tol_m` (default: the
  inlier threshold delta). Below that, the plane's rotation about the triple's line is not
  determined within the noise the threshold allows for, so the hypothesis is skipped.
* Duplicate keypoints (closer than `duplicate_tol_m`, e.g. two detections of one crossing)
  are merged before hypotheses are formed, so they do not inflate S_cop; non-finite
  keypoints are dropped. Both are counted in the diagnostics.
* The 2-D frame that S_ort and S_cov are measured in is the least-squares plane of the
  candidate's inliers (the plane the candidate would be refined to), not the noisy
  three-point plane. The inliers lie within delta of both, so this changes the projection
  by a fraction of a degree, and it makes the two scores a function of the inlier set, which
  is what lets the fast version compute them once per distinct set.
* FOV pruning: the FOV area at distance z is (width / fx * z) * (height / fy * z), with z the
  distance of that least-squares plane from the camera centre; without intrinsics nothing
  is pruned. A_median is the median of A over the hypotheses that survive the pruning
  (each hypothesis counts, as in "all candidate planes").
* S_ort: every inlier is joined to its K = 4 nearest neighbours (in the plane's 2-D frame);
  edge angles mod 180 deg go into a 5 deg histogram (edge-angle noise is about 2-3 deg for
  2 mm keypoint noise over a 100 mm spacing, so one direction fills one or two bins). theta1
  is the circular mean (period 180 deg) of the angles in the fullest bin and its two
  neighbours; theta2 the same around the fullest bin at least 30 deg away from theta1. No
  edge that far away (a line of points) gives S_ort = 0.
* Exhaustive hypotheses up to `max_exhaustive_n` keypoints (default 60, C(60,3) = 34220);
  above it, `max_hypotheses` distinct triples: drawn uniformly with the generator passed
  as `rng`, or, without one, a systematic sample (evenly spaced in the lexicographic
  enumeration) so the call stays deterministic. Both implementations take the same
  triples from the same generator state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import ConvexHull, QhullError

from perception.detection_types import Detection
from perception.frames import CameraIntrinsics, RGBDFrame
from perception.planes import Plane, fit_plane_lsq
from rebar_common.errors import InputError, PerceptionError

F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

#: Paper 004 §2.2.1: inlier threshold delta.
DEFAULT_THRESHOLD_M = 0.010
#: Paper 004 §2.2.2: K of the K-NN graph, weights w1 = w2 = 0.5, FOV pruning fraction.
DEFAULT_K_NEIGHBOURS = 4
DEFAULT_WEIGHTS = (0.5, 0.5)
DEFAULT_MIN_FOV_FRACTION = 0.10
ORT_BIN_DEG = 5.0
ORT_MIN_SEPARATION_DEG = 30.0


class DockingInputError(InputError):
    """An input to docking perception (keypoints, extrinsic, detections) is malformed."""

    code = "bad_docking_input"


class DockingError(PerceptionError):
    """Docking perception could not find a plane in valid input (too few usable keypoints,
    all collinear, every candidate pruned)."""

    code = "docking_failed"


# --------------------------------------------------------------------------------------
# Keypoints (paper 004 §2.1.3, eq. 1)


@dataclass(frozen=True)
class Keypoints:
    """3-D keypoints in the camera frame, one per kept detection.

    points: (n, 3) metres. detection_index: (n,) index into the detections passed in.
    cluster_sizes: (n,) ROI points that went into each geometric median.
    dropped: (detection index, reason) of the detections that gave no keypoint.
    """

    points: F64
    detection_index: npt.NDArray[np.intp]
    cluster_sizes: npt.NDArray[np.intp]
    dropped: list[tuple[int, str]] = field(default_factory=list)
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


def geometric_median(
    points: npt.ArrayLike, tol_m: float = 1e-7, max_iterations: int = 200
) -> tuple[F64, int]:
    """The point minimising the sum of Euclidean distances to `points` (paper 004 eq. 1).

    Weiszfeld's iteration with the Vardi-Zhang modification: when the estimate lands on a
    data point (where Weiszfeld's update divides by zero), that point's multiplicity eta is
    weighed against the pull r of the others; if r <= eta the data point is the median,
    otherwise the step moves off it by (1 - eta / r). Stops when the step is below `tol_m`
    or after `max_iterations`. Returns (median, iterations used).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise DockingInputError("geometric median of an empty point set")
    if not np.isfinite(p).all():
        raise DockingInputError("geometric median: points contain NaN or inf")
    if len(p) <= 2:
        return p.mean(axis=0), 0
    # The coordinate-wise median is already robust and close, so few iterations follow.
    y = np.median(p, axis=0)
    scale = max(float(np.ptp(p, axis=0).max()), 1e-12)
    coincide_m = 1e-12 * scale
    for it in range(1, max_iterations + 1):
        diff = p - y
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        at_y = dist <= coincide_m
        eta = int(at_y.sum())
        w = 1.0 / np.where(at_y, 1.0, dist)
        w[at_y] = 0.0
        w_sum = float(w.sum())
        if w_sum == 0.0:  # every point coincides with y
            return y, it
        t = (w[:, None] * p).sum(axis=0) / w_sum
        if eta == 0:
            y_new = t
        else:
            r = float(np.linalg.norm((w[:, None] * diff).sum(axis=0)))
            if r <= eta:  # the data point under y is the geometric median
                return y, it
            beta = eta / r
            y_new = (1.0 - beta) * t + beta * y
        step = float(np.linalg.norm(y_new - y))
        y = y_new
        if step <= tol_m:
            return y, it
    return y, max_iterations


def keypoints(
    frame: RGBDFrame,
    detections: list[Detection],
    bar_diameter_m: float,
    band_factor: float = 2.0,
    center_window_px: int = 2,
    min_points: int = 10,
) -> Keypoints:
    """One 3-D keypoint per detection (paper 004 §2.1.3).

    The detection's ROI box is back-projected on the raw depth (the same pinhole model as
    `perception.frames.backproject`, applied to the box only so the cost does not grow with
    the image). Points within +-`band_factor` x `bar_diameter_m` of the depth at the
    detection centre are kept (the bars of the crossing, not the layer behind); that depth is
    the median of the valid depth in a (2 `center_window_px` + 1)^2 window around the centre,
    because the exact centre pixel is often a depth hole on a thin bar. The cluster is then
    condensed by its geometric median. Detections with no valid centre depth or fewer than
    `min_points` band points are dropped, with the reason in `dropped`.
    """
    if not isinstance(frame, RGBDFrame):
        raise DockingInputError(f"frame: expected RGBDFrame, got {type(frame).__name__}")
    if not (isinstance(bar_diameter_m, (int, float)) and math.isfinite(bar_diameter_m)):
        raise DockingInputError(f"bar_diameter_m={bar_diameter_m!r}: expected a finite number")
    if not 0.0 < bar_diameter_m < 0.1:
        raise DockingInputError(
            f"bar_diameter_m={bar_diameter_m}: expected metres in (0, 0.1) (millimetres passed?)"
        )
    intr = frame.intrinsics
    depth = frame.depth_m
    h, w = depth.shape
    band_m = band_factor * bar_diameter_m
    pts: list[F64] = []
    det_idx: list[int] = []
    sizes: list[int] = []
    dropped: list[tuple[int, str]] = []
    for i, det in enumerate(detections):
        if not isinstance(det, Detection):
            raise DockingInputError(
                f"detections[{i}]: expected Detection, got {type(det).__name__}"
            )
        vals = np.asarray([*det.box_xywh, *det.center_px], dtype=np.float64)
        if not np.isfinite(vals).all():
            dropped.append((i, "box or centre is not finite"))
            continue
        bx, by, bw, bh = vals[:4]
        x0, y0 = max(int(math.floor(bx)), 0), max(int(math.floor(by)), 0)
        x1, y1 = min(int(math.ceil(bx + bw)), w), min(int(math.ceil(by + bh)), h)
        if x1 <= x0 or y1 <= y0:
            dropped.append((i, "box is empty or outside the image"))
            continue
        cu, cv = round(float(vals[4])), round(float(vals[5]))
        wu0, wu1 = max(cu - center_window_px, 0), min(cu + center_window_px + 1, w)
        wv0, wv1 = max(cv - center_window_px, 0), min(cv + center_window_px + 1, h)
        win = depth[wv0:wv1, wu0:wu1] if wu1 > wu0 and wv1 > wv0 else depth[0:0, 0:0]
        win_valid = frame.valid[wv0:wv1, wu0:wu1] if win.size else np.zeros((0, 0), bool)
        if not win_valid.any():
            dropped.append((i, "no valid depth at the detection centre"))
            continue
        z_c = float(np.median(win[win_valid]))
        roi = depth[y0:y1, x0:x1].astype(np.float64)
        keep = frame.valid[y0:y1, x0:x1] & (np.abs(roi - z_c) <= band_m)
        vv, uu = np.nonzero(keep)
        if len(vv) < min_points:
            dropped.append((i, f"{len(vv)} depth points within the band (< {min_points})"))
            continue
        z = roi[vv, uu]
        cluster = np.stack(
            [(uu + x0 - intr.cx) / intr.fx * z, (vv + y0 - intr.cy) / intr.fy * z, z], axis=1
        )
        median, _ = geometric_median(cluster)
        pts.append(median)
        det_idx.append(i)
        sizes.append(len(vv))
    points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    diag: dict[str, Any] = {
        "n_detections": len(detections),
        "n_keypoints": len(points),
        "band_m": band_m,
    }
    if not detections:
        diag["reason"] = "empty detection list"
    return Keypoints(
        points,
        np.asarray(det_idx, dtype=np.intp),
        np.asarray(sizes, dtype=np.intp),
        dropped,
        diag,
    )


# --------------------------------------------------------------------------------------
# SC-RANSAC (paper 004 §2.2, eq. 2-7)


@dataclass(frozen=True)
class SCRansacResult:
    """The selected plane (least-squares refit on the winner's inliers), the winner's inlier
    mask over the keypoints passed in (non-finite and merged duplicates are False), its three
    scores and total score, the winning hypothesis (index in hypothesis order and its triple
    of input indices), and diagnostics (counts, mode, A_median, ...)."""

    plane: Plane
    inliers: Mask
    s_cop: float
    s_ort: float
    s_cov: float
    score: float
    hypothesis_index: int
    triple: tuple[int, int, int]
    diagnostics: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Prepared:
    points: F64  # (n, 3) usable keypoints
    input_index: npt.NDArray[np.intp]  # (n,) index of each into the input
    n_input: int
    n_nonfinite: int
    n_duplicates: int


def _prepare(keypoints_cam: npt.ArrayLike, duplicate_tol_m: float) -> _Prepared:
    try:
        p = np.asarray(keypoints_cam, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DockingInputError(f"keypoints: not a numeric array ({e})") from None
    if p.ndim != 2 or p.shape[1] != 3:
        if p.size == 0:
            p = p.reshape(0, 3)
        else:
            raise DockingInputError(f"keypoints have shape {p.shape}: expected (n, 3)")
    n_input = len(p)
    finite = np.isfinite(p).all(axis=1)
    idx = np.flatnonzero(finite)
    q = p[idx]
    keep = np.ones(len(q), dtype=bool)
    if len(q) > 1:
        # O(n^2) is nothing for tens of keypoints: a keypoint within the tolerance of an
        # earlier one is a duplicate.
        d2 = ((q[:, None, :] - q[None, :, :]) ** 2).sum(axis=2)
        keep = ~np.triu(d2 <= duplicate_tol_m**2, k=1).any(axis=0)
    return _Prepared(q[keep], idx[keep], n_input, int((~finite).sum()), int((~keep).sum()))


@lru_cache(maxsize=32)
def _all_triples(n: int) -> npt.NDArray[np.intp]:
    """All C(n, 3) index triples i < j < k, in lexicographic order (cached per n)."""
    if n < 3:
        return np.zeros((0, 3), dtype=np.intp)
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    sel = (i < j) & (j < k)
    out = np.stack([i[sel], j[sel], k[sel]], axis=1).astype(np.intp)
    out.setflags(write=False)
    return out


def _hypotheses(
    n: int, max_exhaustive_n: int, max_hypotheses: int, rng: np.random.Generator | None
) -> tuple[npt.NDArray[np.intp], str]:
    """Index triples to hypothesise planes from, and the mode.

    Up to `max_exhaustive_n` keypoints: all C(n, 3) triples (paper 004 §2.2.1). Above: at
    most `max_hypotheses` distinct triples, drawn uniformly with `rng`, or without one a
    systematic sample (every k-th triple of the lexicographic enumeration), so the result
    stays reproducible. Either way the triples are returned in lexicographic order.
    """
    if n <= max_exhaustive_n:
        return _all_triples(n), "exhaustive"
    if max_hypotheses < 1:
        raise DockingInputError(f"max_hypotheses={max_hypotheses}: expected >= 1")
    total = math.comb(n, 3)
    want = min(max_hypotheses, total)
    if total <= 2_000_000:
        every = _all_triples(n)
        if rng is None:
            pick = np.linspace(0, total - 1, want).round().astype(np.intp)
        else:
            pick = np.sort(rng.choice(total, size=want, replace=False))
        return np.ascontiguousarray(every[np.unique(pick)]), "sampled"
    if rng is None:
        raise DockingInputError(
            f"{n} keypoints: sampling from C(n, 3) = {total} triples needs rng=Generator"
        )
    got = np.zeros((0, 3), dtype=np.intp)
    while len(got) < want:
        draw = np.sort(rng.integers(0, n, size=(2 * want, 3)), axis=1)
        draw = draw[(draw[:, 0] != draw[:, 1]) & (draw[:, 1] != draw[:, 2])]
        got = np.unique(np.concatenate([got, draw]), axis=0)
    keep = np.sort(rng.choice(len(got), size=want, replace=False))
    return np.ascontiguousarray(got[keep].astype(np.intp)), "sampled"


def _triple_planes(
    p: F64, tri: npt.NDArray[np.intp], collinear_tol_m: float
) -> tuple[F64, F64, Mask]:
    """Planes through the triples (normals, d) and which triples are not collinear: the
    smallest triangle height (twice the area over the longest edge) is >= the tolerance."""
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    cr = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cr, axis=1)
    longest = np.sqrt(
        np.maximum.reduce([((b - a) ** 2).sum(1), ((c - a) ** 2).sum(1), ((c - b) ** 2).sum(1)])
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        height = np.where(longest > 0, area2 / np.where(longest > 0, longest, 1.0), 0.0)
    valid = height >= collinear_tol_m
    n = cr / np.where(area2 > 0, area2, 1.0)[:, None]
    d = -np.einsum("ij,ij->i", n, a)
    flip = d < 0
    n[flip] *= -1.0
    d[flip] *= -1.0
    return n, d, valid


def _canonical_basis(normal: F64, centroid: F64) -> tuple[F64, F64]:
    """Unit normal oriented toward the camera and an in-plane basis (S, 2, 3) whose first
    axis is the camera x axis made perpendicular to the normal (y when x is nearly normal).

    A fixed in-plane orientation keeps the edge-angle histogram of S_ort independent of how
    a decomposition happened to order or sign its vectors. Works on (3,) or (S, 3) input.
    """
    n = np.atleast_2d(normal).astype(np.float64)
    c = np.atleast_2d(centroid)
    n = np.where((np.einsum("ij,ij->i", n, c) > 0)[:, None], -n, n)
    ex = np.array([1.0, 0.0, 0.0])
    ey = np.array([0.0, 1.0, 0.0])
    u = ex - n[:, :1] * n
    small = np.linalg.norm(u, axis=1) < 1e-6
    u[small] = ey - n[small, 1:2] * n[small]
    u /= np.linalg.norm(u, axis=1)[:, None]
    v = np.cross(n, u)
    return n, np.stack([u, v], axis=1)


def _frame_2d(pts: F64) -> tuple[F64, float, bool]:
    """2-D coordinates of points in their least-squares plane, that plane's distance from
    the camera centre, and whether the points span a plane at all (not collinear)."""
    c = pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts - c, full_matrices=False)
    spans = len(pts) >= 3 and s[1] > 1e-9
    n, basis = _canonical_basis(vt[2], c)
    q = (pts - c) @ basis[0].T
    return q, abs(float(n[0] @ c)), bool(spans)


def _hull_area(q: F64) -> float:
    """Convex-hull area of 2-D points; 0 for fewer than 3 or degenerate (collinear) sets."""
    if len(q) < 3:
        return 0.0
    try:
        return float(ConvexHull(q).volume)
    except QhullError:
        return 0.0


def _circular_mean_deg(angles_deg: F64) -> float:
    """Mean of axial angles (period 180 deg), in [0, 180)."""
    t = np.deg2rad(2.0 * angles_deg)
    return float(np.rad2deg(np.arctan2(np.sin(t).sum(), np.cos(t).sum())) / 2.0) % 180.0


def orthogonality_score(
    q: F64, k_neighbours: int = DEFAULT_K_NEIGHBOURS
) -> tuple[float, float, float]:
    """S_ort = sin|theta1 - theta2| of 2-D points (paper 004 eq. 5); returns
    (S_ort, theta1_deg, theta2_deg), theta2 NaN when there is no second direction."""
    m = len(q)
    if m < 3:
        return 0.0, math.nan, math.nan
    k = min(k_neighbours, m - 1)
    diff = q[None, :, :] - q[:, None, :]
    d2 = (diff**2).sum(axis=2)
    np.fill_diagonal(d2, np.inf)
    nn = np.argpartition(d2, k - 1, axis=1)[:, :k]
    e = diff[np.arange(m)[:, None], nn].reshape(-1, 2)
    ang = np.rad2deg(np.arctan2(e[:, 1], e[:, 0])) % 180.0
    n_bins = round(180.0 / ORT_BIN_DEG)
    bins = np.minimum((ang / ORT_BIN_DEG).astype(np.intp), n_bins - 1)
    hist = np.bincount(bins, minlength=n_bins)

    def peak_mean(b: int) -> float:
        near = ((bins - b + 1) % n_bins) <= 2  # the bin and its two circular neighbours
        return _circular_mean_deg(ang[near])

    b1 = int(np.argmax(hist))
    theta1 = peak_mean(b1)
    centres = (np.arange(n_bins) + 0.5) * ORT_BIN_DEG
    sep = np.abs(centres - theta1) % 180.0
    sep = np.minimum(sep, 180.0 - sep)
    far = sep >= ORT_MIN_SEPARATION_DEG
    if not (far & (hist > 0)).any():
        return 0.0, theta1, math.nan
    b2 = int(np.flatnonzero(far)[np.argmax(hist[far])])
    theta2 = peak_mean(b2)
    return float(abs(math.sin(math.radians(theta1 - theta2)))), theta1, theta2


def fov_area_m2(intrinsics: CameraIntrinsics, distance_m: float | F64) -> float | F64:
    """Area of the camera's field of view on a fronto-parallel plane at `distance_m`."""
    return (intrinsics.width / intrinsics.fx * distance_m) * (
        intrinsics.height / intrinsics.fy * distance_m
    )


def _check_params(threshold_m: float, weights: tuple[float, float], k_neighbours: int) -> None:
    if not (math.isfinite(threshold_m) and threshold_m > 0):
        raise DockingInputError(f"threshold_m={threshold_m}: expected a positive number")
    if len(weights) != 2 or not all(math.isfinite(w) and w >= 0 for w in weights):
        raise DockingInputError(f"weights={weights}: expected two non-negative numbers")
    if k_neighbours < 1:
        raise DockingInputError(f"k_neighbours={k_neighbours}: expected >= 1")


def _finish(
    prep: _Prepared,
    tri: npt.NDArray[np.intp],
    h: int,
    mask_used: Mask,
    s_cop: float,
    s_ort: float,
    s_cov: float,
    score: float,
    diag: dict[str, Any],
) -> SCRansacResult:
    used = prep.points[mask_used]
    plane = fit_plane_lsq(used)
    inliers = np.zeros(prep.n_input, dtype=bool)
    inliers[prep.input_index[mask_used]] = True
    resid = plane.distance(used)
    diag["refit_rms_m"] = float(np.sqrt(np.mean(resid**2)))
    diag["n_inliers"] = int(mask_used.sum())
    t = tuple(int(prep.input_index[i]) for i in tri[h])
    return SCRansacResult(plane, inliers, s_cop, s_ort, s_cov, score, h, (t[0], t[1], t[2]), diag)


def _base_diag(prep: _Prepared, mode: str, n_hyp: int, n_collinear: int) -> dict[str, Any]:
    return {
        "n_input": prep.n_input,
        "n_nonfinite": prep.n_nonfinite,
        "n_duplicates": prep.n_duplicates,
        "n_keypoints": len(prep.points),
        "mode": mode,
        "n_hypotheses": n_hyp,
        "n_collinear": n_collinear,
    }


def _too_few(prep: _Prepared) -> DockingError:
    return DockingError(
        f"SC-RANSAC needs at least 3 distinct finite keypoints: got {prep.n_input} "
        f"({prep.n_nonfinite} not finite, {prep.n_duplicates} duplicates)"
    )


def sc_ransac_reference(
    keypoints_cam: npt.ArrayLike,
    intrinsics: CameraIntrinsics | None = None,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    k_neighbours: int = DEFAULT_K_NEIGHBOURS,
    weights: tuple[float, float] = DEFAULT_WEIGHTS,
    min_fov_fraction: float = DEFAULT_MIN_FOV_FRACTION,
    collinear_tol_m: float | None = None,
    duplicate_tol_m: float = 1e-3,
    max_exhaustive_n: int = 60,
    max_hypotheses: int = 20000,
    rng: np.random.Generator | None = None,
) -> SCRansacResult:
    """SC-RANSAC as the literal per-hypothesis loop (paper 004 §2.2); see the module
    docstring for the choices. Same arguments and result as `sc_ransac`. Slow: use it for
    tests and the speed ratio only."""
    _check_params(threshold_m, weights, k_neighbours)
    prep = _prepare(keypoints_cam, duplicate_tol_m)
    p = prep.points
    n = len(p)
    if n < 3:
        raise _too_few(prep)
    tol = threshold_m if collinear_tol_m is None else collinear_tol_m
    tri, mode = _hypotheses(n, max_exhaustive_n, max_hypotheses, rng)
    records: list[tuple[int, Mask, float, float, float] | None] = []
    n_collinear = 0
    for h in range(len(tri)):
        nk, dk, ok = _triple_planes(p, tri[h : h + 1], tol)
        if not ok[0]:
            n_collinear += 1
            records.append(None)
            continue
        inl = np.abs(p @ nk[0] + dk[0]) <= threshold_m  # eq. 3
        s_cop = float(inl.sum()) / n  # eq. 4
        q, dist_m, spans = _frame_2d(p[inl])
        area = _hull_area(q) if spans else 0.0
        if intrinsics is not None and area < min_fov_fraction * fov_area_m2(intrinsics, dist_m):
            records.append(None)
            continue
        s_ort = orthogonality_score(q, k_neighbours)[0] if spans else 0.0  # eq. 5
        records.append((h, inl, s_cop, s_ort, area))
    kept = [r for r in records if r is not None]
    diag = _base_diag(prep, mode, len(tri), n_collinear)
    if not kept:
        if n_collinear == len(tri):
            raise DockingError(f"all {n} keypoints are collinear: no plane")
        raise DockingError(
            f"every candidate plane's hull is below {min_fov_fraction:.0%} of the FOV area"
        )
    a_median = float(np.median([r[4] for r in kept]))
    best: tuple[float, int, Mask, float, float, float] | None = None
    for h, inl, s_cop, s_ort, area in kept:
        s_cov = area / (area + a_median) if area + a_median > 0 else 0.0  # eq. 6
        t = s_cop * (weights[0] * s_ort + weights[1] * s_cov)  # eq. 7
        if best is None or t > best[0]:
            best = (t, h, inl, s_cop, s_ort, s_cov)
    assert best is not None
    diag["n_pruned"] = len(tri) - n_collinear - len(kept)
    diag["a_median_m2"] = a_median
    t, h, inl, s_cop, s_ort, s_cov = best
    return _finish(prep, tri, h, inl, s_cop, s_ort, s_cov, t, diag)


def _pack_rows(m: Mask) -> npt.NDArray[np.void] | npt.NDArray[np.uint64]:
    """One hashable key per boolean row: a uint64 for up to 64 columns, else a byte string."""
    packed = np.packbits(m, axis=1, bitorder="little")
    width = -(-packed.shape[1] // 8) * 8
    buf = np.zeros((len(m), width), dtype=np.uint8)
    buf[:, : packed.shape[1]] = packed
    if width == 8:
        return buf.view(np.uint64)[:, 0]
    return buf.view(np.dtype((np.void, width)))[:, 0]


def _smallest_eigvecs_sym3(a: F64) -> tuple[F64, F64]:
    """Eigenvector of the smallest eigenvalue and the middle eigenvalue of many symmetric
    3x3 matrices (S, 3, 3), in closed form (trigonometric eigenvalues, eigenvector from the
    largest cross product of two rows of A - lambda_min I). np.linalg.eigh costs about 1 us
    a matrix in its loop; this is a few dozen array operations for all of them."""
    a00, a11, a22 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2]
    a01, a02, a12 = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01**2 + a02**2 + a12**2
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = b00 * (b11 * b22 - b12**2) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min
    r0 = np.stack([a00 - lam_min, a01, a02], axis=1)
    r1 = np.stack([a01, a11 - lam_min, a12], axis=1)
    r2 = np.stack([a02, a12, a22 - lam_min], axis=1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    pick = np.argmax(norms, axis=1)
    rows = np.arange(len(a))
    v = cands[rows, pick] / np.maximum(norms[rows, pick], 1e-300)[:, None]
    return v, lam_mid


def _batched_frames(
    p: F64, masks: Mask
) -> tuple[F64, F64, Mask, npt.NDArray[np.intp], npt.NDArray[np.intp], F64]:
    """The least-squares plane of every row of `masks` (S, n), as `_frame_2d` computes it one
    set at a time: centroids (S, 3), distances from the camera (S,), whether the set spans a
    plane (S,), and the members' 2-D coordinates packed row after row: the row (M,) and point
    index (M,) of each member and its coordinates (M, 2)."""
    w = masks.astype(np.float64)
    m = w.sum(axis=1)
    # Sums of p and of p p^T per set in one product.
    moments = w @ np.concatenate([p, (p[:, :, None] * p[:, None, :]).reshape(len(p), 9)], axis=1)
    c = moments[:, :3] / m[:, None]
    scatter = moments[:, 3:].reshape(-1, 3, 3) - m[:, None, None] * c[:, :, None] * c[:, None, :]
    normal, lam_mid = _smallest_eigvecs_sym3(scatter)
    normal, basis = _canonical_basis(normal, c)
    dist = np.abs(np.einsum("ij,ij->i", normal, c))
    # lam_mid is the second singular value squared of the centred points (_frame_2d's test).
    spans = (m >= 3) & (np.sqrt(np.maximum(lam_mid, 0.0)) > 1e-9)
    row, col = np.nonzero(masks)
    # Project every point on every basis in one product, then keep the members.
    proj = (basis.reshape(-1, 3) @ p.T).reshape(len(c), 2, len(p))
    origin = np.einsum("sjk,sk->sj", basis, c)
    q = np.stack([proj[row, 0, col], proj[row, 1, col]], axis=1) - origin[row]
    return c, dist, spans, row, col, q


def _compact_hull_areas(q: F64, row: npt.NDArray[np.intp], counts: npt.NDArray[np.intp]) -> F64:
    """Hull areas of point sets stored row after row (q (M, 2), row-major by `row`): sets of
    3 in closed form, larger ones in batches of similar size (padding costs work)."""
    s_count = len(counts)
    area = np.zeros(s_count)
    start = np.zeros(s_count, dtype=np.intp)
    start[1:] = np.cumsum(counts)[:-1]
    three = np.flatnonzero(counts == 3)
    if len(three):
        a, b, c = q[start[three]], q[start[three] + 1], q[start[three] + 2]
        e1, e2 = b - a, c - a
        area[three] = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    big = np.flatnonzero(counts >= 4)
    if len(big) == 0:
        return area
    top = int(counts[big].max())
    # Padding to the widest set wastes work when sizes vary a lot; one call per size class
    # costs a fixed overhead. Few sets: one call; many: size classes 4-8, 9-16, 17-32, ...
    if len(big) * top <= 20000:
        classes = [big]
    else:
        classes, lo = [], 4
        while lo <= top:
            hi = 8 if lo == 4 else 2 * lo - 2
            classes.append(big[(counts[big] >= lo) & (counts[big] <= hi)])
            lo = hi + 1
    for sel in classes:
        if len(sel):
            width = int(counts[sel].max())
            pos = np.arange(width)[None, :]
            member = pos < counts[sel][:, None]
            idx = np.where(member, start[sel][:, None] + pos, start[sel][:, None])
            area[sel] = _batched_hull_areas(q[idx], member)
    return area


_OCTAGON_DIRS = np.stack(
    [np.cos(np.arange(8) * np.pi / 4.0), np.sin(np.arange(8) * np.pi / 4.0)], axis=1
)


def _batched_hull_areas(q: F64, member: Mask) -> F64:
    """Convex-hull areas of many 2-D point sets at once: q (S, n, 2) with member (S, n).

    First (Akl-Toussaint) the points strictly inside the octagon of the extreme points in
    8 directions are dropped: they cannot be hull vertices, and on a grid that is most of
    them. The rest are sorted by angle about the set's centroid (inside the hull), which
    makes a star-shaped polygon; every reflex or flat vertex of it lies inside the hull of
    the others, so all of them can be dropped at once, and repeating that until none is left
    gives the convex hull. Area by the shoelace formula. Rows with fewer than 3 members, or
    collinear ones, come out as 0.
    """
    s_count, n = member.shape
    cnt_all = np.maximum(member.sum(axis=1), 1)
    qx = np.where(member, q[..., 0], 0.0)
    qy = np.where(member, q[..., 1], 0.0)
    rx = qx - (qx.sum(axis=1) / cnt_all)[:, None]
    ry = qy - (qy.sum(axis=1) / cnt_all)[:, None]
    base = (np.arange(s_count) * n)[:, None]
    keep = member.copy()
    if n > 12:  # on small sets the octagon test costs more than it saves
        flat_x, flat_y = rx.reshape(-1), ry.reshape(-1)
        ex = np.empty((s_count, 8))
        ey = np.empty((s_count, 8))
        for j, (cj, sj) in enumerate(_OCTAGON_DIRS):
            k = np.argmax(np.where(member, rx * cj + ry * sj, -np.inf), axis=1)
            ex[:, j] = flat_x[base[:, 0] + k]
            ey[:, j] = flat_y[base[:, 0] + k]
        inside = np.ones_like(member)
        for j in range(8):
            dx = ex[:, (j + 1) % 8] - ex[:, j]
            dy = ey[:, (j + 1) % 8] - ey[:, j]
            side = dx[:, None] * (ry - ey[:, j, None]) - dy[:, None] * (rx - ex[:, j, None])
            # A zero-length edge (two directions, one extreme point) constrains nothing.
            inside &= (side > 0.0) | ((dx * dx + dy * dy) <= 1e-24)[:, None]
        keep &= ~inside
    cnt = keep.sum(axis=1)
    order = np.argsort(np.where(keep, np.arctan2(ry, rx), np.inf), axis=1)
    # The survivors come first in each row: drop the columns no row needs any more.
    n = max(int(cnt.max()), 1) if s_count else 1
    order = order[:, :n]
    sx = np.take_along_axis(rx, order, axis=1)
    sy = np.take_along_axis(ry, order, axis=1)
    cols = np.arange(n)[None, :]
    alive = cols < cnt[:, None]

    def neighbours(alive: Mask) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """Column of each position's previous and next alive position in its row (cyclic)."""
        prev_incl = np.maximum.accumulate(np.where(alive, cols, -1), axis=1)
        prev = np.empty_like(prev_incl)
        prev[:, 0] = prev_incl[:, -1]
        prev[:, 1:] = np.where(prev_incl[:, :-1] < 0, prev_incl[:, -1:], prev_incl[:, :-1])
        next_incl = np.minimum.accumulate(np.where(alive, cols, n)[:, ::-1], axis=1)[:, ::-1]
        nxt = np.empty_like(next_incl)
        nxt[:, -1] = next_incl[:, 0]
        nxt[:, :-1] = np.where(next_incl[:, 1:] >= n, next_incl[:, :1], next_incl[:, 1:])
        return np.clip(prev, 0, n - 1), np.clip(nxt, 0, n - 1)

    # Only rows that changed in the last pass can change again: most are done after one or
    # two, so the work shrinks with the passes.
    active = np.arange(s_count)
    for _ in range(n):
        al, ax, ay = alive[active], sx[active], sy[active]
        prev, nxt = neighbours(al)
        px, py = np.take_along_axis(ax, prev, 1), np.take_along_axis(ay, prev, 1)
        nx_, ny_ = np.take_along_axis(ax, nxt, 1), np.take_along_axis(ay, nxt, 1)
        turn = (ax - px) * (ny_ - ay) - (ay - py) * (nx_ - ax)
        reflex = al & (turn <= 0.0)
        changed = reflex.any(axis=1)
        if not changed.any():
            break
        alive[active] = al & ~reflex
        active = active[changed]
    _, nxt = neighbours(alive)
    cross = sx * np.take_along_axis(sy, nxt, 1) - sy * np.take_along_axis(sx, nxt, 1)
    area = 0.5 * np.where(alive, cross, 0.0).sum(axis=1)
    return np.where(alive.sum(axis=1) >= 3, np.maximum(area, 0.0), 0.0)


def sc_ransac(
    keypoints_cam: npt.ArrayLike,
    intrinsics: CameraIntrinsics | None = None,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    k_neighbours: int = DEFAULT_K_NEIGHBOURS,
    weights: tuple[float, float] = DEFAULT_WEIGHTS,
    min_fov_fraction: float = DEFAULT_MIN_FOV_FRACTION,
    collinear_tol_m: float | None = None,
    duplicate_tol_m: float = 1e-3,
    max_exhaustive_n: int = 60,
    max_hypotheses: int = 20000,
    rng: np.random.Generator | None = None,
) -> SCRansacResult:
    """SC-RANSAC (paper 004 §2.2), vectorised; selects the same plane as
    `sc_ransac_reference`.

    keypoints_cam: (n, 3) keypoints in the camera frame (metres). intrinsics: for the FOV
    pruning (None: no pruning). threshold_m: delta of eq. 3. weights: (w1, w2) of eq. 7.
    rng: needed only in the sampled mode (more than `max_exhaustive_n` keypoints).
    Raises DockingInputError for malformed input and DockingError when no plane can be
    chosen (fewer than 3 usable keypoints, all collinear, everything pruned).
    """
    _check_params(threshold_m, weights, k_neighbours)
    prep = _prepare(keypoints_cam, duplicate_tol_m)
    p = prep.points
    n = len(p)
    if n < 3:
        raise _too_few(prep)
    tol = threshold_m if collinear_tol_m is None else collinear_tol_m
    tri, mode = _hypotheses(n, max_exhaustive_n, max_hypotheses, rng)
    normals, ds, ok = _triple_planes(p, tri, tol)
    n_collinear = int((~ok).sum())
    diag = _base_diag(prep, mode, len(tri), n_collinear)
    if n_collinear == len(tri):
        raise DockingError(f"all {n} keypoints are collinear: no plane")
    hyp = np.flatnonzero(ok)
    dist_hn = normals[hyp] @ p.T  # eq. 3 for all hypotheses at once, (H, n)
    # In place: the (H, n) temporaries are the largest arrays here.
    dist_hn += ds[hyp, None]
    np.abs(dist_hn, out=dist_hn)
    inl = dist_hn <= threshold_m
    del dist_hn
    keys = _pack_rows(inl)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # Representatives in hypothesis order, so ties resolve to the earliest hypothesis as in
    # the reference loop.
    rep_order = np.argsort(first, kind="stable")
    first = first[rep_order]
    remap = np.empty_like(rep_order)
    remap[rep_order] = np.arange(len(rep_order))
    inverse = remap[inverse]
    sets = inl[first]  # (S, n)
    mult = np.bincount(inverse, minlength=len(first))
    size = sets.sum(axis=1)
    _, dist, spans, row, _, q = _batched_frames(p, sets)
    start = np.zeros(len(first), dtype=np.intp)
    start[1:] = np.cumsum(size)[:-1]
    area = np.where(spans, _compact_hull_areas(q, row, size), 0.0)
    if intrinsics is not None:
        alive = area >= min_fov_fraction * np.asarray(fov_area_m2(intrinsics, dist))
    else:
        alive = np.ones(len(first), dtype=bool)
    diag["n_distinct_sets"] = len(first)
    if not alive.any():
        raise DockingError(
            f"every candidate plane's hull is below {min_fov_fraction:.0%} of the FOV area"
        )
    a_median = float(np.median(np.repeat(area[alive], mult[alive])))
    s_cop = size / n
    denom = area + a_median
    s_cov = np.divide(area, denom, out=np.zeros_like(area), where=denom > 0)
    bound = s_cop * (weights[0] * 1.0 + weights[1] * s_cov)
    cand = np.flatnonzero(alive)
    cand = cand[np.lexsort((first[cand], -bound[cand]))]
    best_t, best_s, best_ort = -math.inf, -1, 0.0
    n_ort = 0
    for s in cand:
        if bound[s] < best_t:
            break
        q_s = q[start[s] : start[s] + size[s]]
        s_ort = orthogonality_score(q_s, k_neighbours)[0] if spans[s] else 0.0
        n_ort += 1
        t = s_cop[s] * (weights[0] * s_ort + weights[1] * s_cov[s])
        if t > best_t or (t == best_t and first[s] < first[best_s]):
            best_t, best_s, best_ort = t, int(s), s_ort
    diag["n_pruned"] = int(mult[~alive].sum())
    diag["a_median_m2"] = a_median
    diag["n_ort_evaluations"] = n_ort
    h = int(hyp[first[best_s]])
    return _finish(
        prep,
        tri,
        h,
        sets[best_s],
        float(s_cop[best_s]),
        best_ort,
        float(s_cov[best_s]),
        float(best_t),
        diag,
    )


# --------------------------------------------------------------------------------------
# Docking estimate


@dataclass(frozen=True)
class DockingEstimate:
    """What the docking servo needs, in the base frame (REP-103: x forward, y left, z up).

    heading_err_rad: angle in the base x-y plane from base +x to -n (the direction into the
    cage), positive counter-clockwise: turn the base by +heading_err_rad to face the cage.
    distance_m: signed distance from the base origin to the plane along its normal
    (positive on the camera side). lateral_offset_m: offset of the base origin along the
    plane's horizontal in-plane axis (the base's +y when facing the cage) from the reference
    point, positive when the base is to the left of it. When `ok` is False the numbers are
    NaN and `reason` says why.
    """

    ok: bool
    reason: str | None
    heading_err_rad: float = math.nan
    distance_m: float = math.nan
    lateral_offset_m: float = math.nan
    normal_base: F64 | None = None
    reference_point_base: F64 | None = None
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def failed(reason: str, **diagnostics: Any) -> DockingEstimate:
        return DockingEstimate(False, reason, diagnostics=dict(diagnostics))

    def to_json(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "ok": self.ok,
            "reason": self.reason,
            "heading_err_rad": num(self.heading_err_rad),
            "distance_m": num(self.distance_m),
            "lateral_offset_m": num(self.lateral_offset_m),
        }


def _check_transform(t: npt.ArrayLike, name: str) -> F64:
    try:
        m = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError):
        raise DockingInputError(f"{name}: not a numeric array") from None
    if m.shape != (4, 4):
        raise DockingInputError(f"{name} has shape {m.shape}: expected (4, 4)")
    if not np.isfinite(m).all():
        raise DockingInputError(f"{name} contains NaN or inf")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise DockingInputError(f"{name}: the rotation block is not a proper rotation")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise DockingInputError(f"{name}: the last row is not [0, 0, 0, 1]")
    return m


def docking_estimate(
    plane: Plane,
    base_T_cam: npt.ArrayLike,
    reference_point_cam: npt.ArrayLike | None = None,
    max_normal_tilt_rad: float = math.radians(45.0),
) -> DockingEstimate:
    """Heading error, distance and lateral offset of the base relative to the cage plane.

    plane: the cage's front layer in the camera frame. base_T_cam: the camera's mount
    extrinsic. reference_point_cam: the point the lateral offset is measured from (e.g. the
    centroid of the inlier keypoints, as `estimate_docking` passes); None uses the point
    where the camera's optical axis meets the plane. The reference point is projected onto
    the plane first.

    Not ok when the plane's normal is more than `max_normal_tilt_rad` off the base's
    horizontal plane (a floor or a ceiling is nothing to dock against), when the base origin
    lies behind the plane, or when the optical axis is parallel to the plane and no reference
    point was given. A malformed plane or extrinsic raises DockingInputError.
    """
    if not isinstance(plane, Plane):
        raise DockingInputError(f"plane: expected Plane, got {type(plane).__name__}")
    n_c = np.asarray(plane.n, dtype=np.float64).reshape(-1)
    if n_c.shape != (3,) or not np.isfinite(n_c).all() or not math.isfinite(plane.d):
        raise DockingInputError("plane: normal or offset is not finite")
    if abs(float(np.linalg.norm(n_c)) - 1.0) > 1e-6:
        raise DockingInputError("plane: the normal is not a unit vector (build it with Plane.make)")
    b_T_c = _check_transform(base_T_cam, "base_T_cam")
    rot, t = b_T_c[:3, :3], b_T_c[:3, 3]
    n_b = rot @ n_c
    d_b = float(plane.d - n_b @ t)  # n_b . p_b + d_b = 0
    horiz = float(np.hypot(n_b[0], n_b[1]))
    tilt = math.atan2(abs(float(n_b[2])), horiz)
    diag: dict[str, Any] = {"normal_tilt_rad": tilt, "d_base_m": d_b}
    if tilt > max_normal_tilt_rad:
        return DockingEstimate.failed(
            f"plane normal is {math.degrees(tilt):.1f} deg off horizontal "
            f"(> {math.degrees(max_normal_tilt_rad):.1f}): not a wall-like cage face",
            **diag,
        )
    if d_b <= 0.0:
        return DockingEstimate.failed(
            "the base origin is on or behind the cage plane (distance <= 0)", **diag
        )
    if reference_point_cam is None:
        denom = float(n_c[2])
        if abs(denom) < 1e-9:
            return DockingEstimate.failed(
                "optical axis parallel to the plane and no reference point", **diag
            )
        ref_c = np.array([0.0, 0.0, -plane.d / denom])
    else:
        ref_c = np.asarray(reference_point_cam, dtype=np.float64).reshape(-1)
        if ref_c.shape != (3,) or not np.isfinite(ref_c).all():
            raise DockingInputError(
                f"reference_point_cam: expected 3 finite numbers, got {ref_c.tolist()}"
            )
        ref_c = plane.project(ref_c)[0]
    ref_b = rot @ ref_c + t
    into = -n_b
    heading = math.atan2(float(into[1]), float(into[0]))
    lat_axis = np.cross(n_b, [0.0, 0.0, 1.0])
    lat_axis /= np.linalg.norm(lat_axis)
    lateral = float(-ref_b @ lat_axis)  # (origin - reference) along the lateral axis
    return DockingEstimate(
        True,
        None,
        heading_err_rad=heading,
        distance_m=d_b,
        lateral_offset_m=lateral,
        normal_base=n_b,
        reference_point_base=ref_b,
        diagnostics=diag,
    )


def estimate_docking(
    frame: RGBDFrame,
    detections: list[Detection],
    bar_diameter_m: float,
    base_T_cam: npt.ArrayLike,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    rng: np.random.Generator | None = None,
) -> tuple[DockingEstimate, SCRansacResult | None, Keypoints | None]:
    """Keypoints -> SC-RANSAC -> docking estimate for one frame. Perception failures and
    bad keypoints (none, too few, collinear, duplicates) come back as an estimate with
    ok=False and the reason; a malformed frame, detection or extrinsic raises."""
    kps = keypoints(frame, detections, bar_diameter_m)
    if len(kps) == 0:
        return (
            DockingEstimate.failed(
                "no keypoints: "
                + ("empty detection list" if not detections else "every detection dropped"),
                dropped=kps.dropped,
            ),
            None,
            kps,
        )
    try:
        res = sc_ransac(kps.points, frame.intrinsics, threshold_m=threshold_m, rng=rng)
    except DockingError as e:
        return DockingEstimate.failed(str(e), dropped=kps.dropped), None, kps
    centroid = kps.points[res.inliers].mean(axis=0)
    est = docking_estimate(res.plane, base_T_cam, reference_point_cam=centroid)
    return est, res, kps
