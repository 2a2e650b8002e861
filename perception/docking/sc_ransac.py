"""SC-RANSAC (paper 004 §2.2, eq. 2-7): the cage's front layer among the planes through
keypoint triples, by the structural congruence score T = S_cop x (w1 S_ort + w2 S_cov)
instead of the inlier count alone, refit by least squares on the winner's inliers. Both
implementations take their tunables as one `SCRansacParams`.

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
  within ~10 ms at n = 60, use the sampled mode, e.g.
  `SCRansacParams(max_exhaustive_n=30, max_hypotheses=3000)` (~10 ms at n = 60; it picked the exhaustive mode's inlier set on every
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

Near 500 lines on purpose: the two implementations and what only they share (input
preparation, hypotheses, parameters, result) change together to keep selecting the same
plane; the geometry they score with is in `perception.docking.geometry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from numbers import Integral, Real
from typing import Any

import numpy as np
import numpy.typing as npt

from perception.docking.errors import DockingError, DockingInputError, SCRansacParamsError
from perception.docking.geometry import (
    DEFAULT_K_NEIGHBOURS,
    F64,
    Mask,
    batched_frames,
    compact_hull_areas,
    fov_area_m2,
    frame_2d,
    hull_area,
    orthogonality_score,
    triple_planes,
)
from perception.frames import CameraIntrinsics
from perception.planes import Plane, fit_plane_lsq

#: Paper 004 §2.2.1: inlier threshold delta.
DEFAULT_THRESHOLD_M = 0.010
#: Paper 004 §2.2.2: weights w1 = w2 = 0.5, FOV pruning fraction.
DEFAULT_WEIGHTS = (0.5, 0.5)
DEFAULT_MIN_FOV_FRACTION = 0.10


def _is_finite(x: object) -> bool:
    return isinstance(x, Real) and not isinstance(x, bool) and math.isfinite(float(x))


def _is_int(x: object) -> bool:
    return isinstance(x, Integral) and not isinstance(x, bool)


@dataclass(frozen=True)
class SCRansacParams:
    """The tunables of `sc_ransac` and `sc_ransac_reference` (paper 004 §2.2).

    threshold_m: inlier threshold delta of eq. 3. k_neighbours: K of the S_ort graph.
    weights: (w1, w2) of eq. 7. min_fov_fraction: a candidate whose hull is below this
    fraction of the FOV area at its distance is pruned (only with intrinsics).
    collinear_tol_m: smallest triangle height of a usable triple (None: `threshold_m`).
    duplicate_tol_m: keypoints closer than this are merged. max_exhaustive_n: every triple
    up to this many keypoints; above it, `max_hypotheses` distinct triples are sampled. A
    field out of range raises `SCRansacParamsError` (a `DockingInputError`) naming it.
    """

    threshold_m: float = DEFAULT_THRESHOLD_M
    k_neighbours: int = DEFAULT_K_NEIGHBOURS
    weights: tuple[float, float] = DEFAULT_WEIGHTS
    min_fov_fraction: float = DEFAULT_MIN_FOV_FRACTION
    collinear_tol_m: float | None = None
    duplicate_tol_m: float = 1e-3
    max_exhaustive_n: int = 60
    max_hypotheses: int = 20000

    def __post_init__(self) -> None:
        def fail(name: str, expected: str) -> SCRansacParamsError:
            return SCRansacParamsError(name, f"{name}={getattr(self, name)!r}: expected {expected}")

        if not (_is_finite(self.threshold_m) and self.threshold_m > 0):
            raise fail("threshold_m", "a positive number")
        if not (_is_int(self.k_neighbours) and self.k_neighbours >= 1):
            raise fail("k_neighbours", "an integer >= 1")
        w: object = self.weights
        if not (
            isinstance(w, (tuple, list))
            and len(w) == 2
            and all(_is_finite(x) and x >= 0 for x in w)
        ):
            raise fail("weights", "two non-negative numbers")
        object.__setattr__(self, "weights", (w[0], w[1]))
        if not (_is_finite(self.min_fov_fraction) and self.min_fov_fraction >= 0):
            raise fail("min_fov_fraction", "a non-negative number")
        if self.collinear_tol_m is not None and not (
            _is_finite(self.collinear_tol_m) and self.collinear_tol_m >= 0
        ):
            raise fail("collinear_tol_m", "None or a non-negative number")
        if not (_is_finite(self.duplicate_tol_m) and self.duplicate_tol_m >= 0):
            raise fail("duplicate_tol_m", "a non-negative number")
        if not (_is_int(self.max_exhaustive_n) and self.max_exhaustive_n >= 0):
            raise fail("max_exhaustive_n", "an integer >= 0")
        if not (_is_int(self.max_hypotheses) and self.max_hypotheses >= 1):
            raise fail("max_hypotheses", "an integer >= 1")

    @property
    def collinear_tol(self) -> float:
        """The collinearity tolerance in effect: `collinear_tol_m`, or delta when None."""
        return self.threshold_m if self.collinear_tol_m is None else self.collinear_tol_m


#: The paper's settings: every triple up to 60 keypoints.
DEFAULT_PARAMS = SCRansacParams()


def _check_params_type(params: object) -> None:
    if not isinstance(params, SCRansacParams):
        raise DockingInputError(f"params: expected SCRansacParams, got {type(params).__name__}")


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


def _start(
    keypoints_cam: npt.ArrayLike, params: SCRansacParams, rng: np.random.Generator | None
) -> tuple[_Prepared, npt.NDArray[np.intp], str]:
    """What both SC-RANSACs do first: check the params, clean the keypoints, draw the
    hypothesis triples (the same draws for the same seed)."""
    _check_params_type(params)
    prep = _prepare(keypoints_cam, params.duplicate_tol_m)
    if len(prep.points) < 3:
        raise _too_few(prep)
    tri, mode = _hypotheses(len(prep.points), params.max_exhaustive_n, params.max_hypotheses, rng)
    return prep, tri, mode


def sc_ransac_reference(
    keypoints_cam: npt.ArrayLike,
    intrinsics: CameraIntrinsics | None = None,
    params: SCRansacParams = DEFAULT_PARAMS,
    rng: np.random.Generator | None = None,
) -> SCRansacResult:
    """SC-RANSAC as the literal per-hypothesis loop (paper 004 §2.2); see the module
    docstring for the choices. Same arguments and result as `sc_ransac`. Slow: use it for
    tests and the speed ratio only."""
    prep, tri, mode = _start(keypoints_cam, params, rng)
    p, tol = prep.points, params.collinear_tol
    n = len(p)
    threshold_m, weights, k_neighbours = params.threshold_m, params.weights, params.k_neighbours
    min_fov_fraction = params.min_fov_fraction
    records: list[tuple[int, Mask, float, float, float] | None] = []
    n_collinear = 0
    for h in range(len(tri)):
        nk, dk, ok = triple_planes(p, tri[h : h + 1], tol)
        if not ok[0]:
            n_collinear += 1
            records.append(None)
            continue
        inl = np.abs(p @ nk[0] + dk[0]) <= threshold_m  # eq. 3
        s_cop = float(inl.sum()) / n  # eq. 4
        q, dist_m, spans = frame_2d(p[inl])
        area = hull_area(q) if spans else 0.0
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
    if best is None:  # unreachable: `kept` is not empty, so the loop above set it
        raise DockingError("no candidate plane was scored")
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


def sc_ransac(
    keypoints_cam: npt.ArrayLike,
    intrinsics: CameraIntrinsics | None = None,
    params: SCRansacParams = DEFAULT_PARAMS,
    rng: np.random.Generator | None = None,
) -> SCRansacResult:
    """SC-RANSAC (paper 004 §2.2), vectorised; selects the same plane as
    `sc_ransac_reference`.

    keypoints_cam: (n, 3) keypoints in the camera frame (metres). intrinsics: for the FOV
    pruning (None: no pruning). params: the tunables (delta, weights, sampling limits, ...).
    rng: needed only in the sampled mode (more than `params.max_exhaustive_n` keypoints).
    Raises DockingInputError for malformed input and DockingError when no plane can be
    chosen (fewer than 3 usable keypoints, all collinear, everything pruned).
    """
    prep, tri, mode = _start(keypoints_cam, params, rng)
    p, tol = prep.points, params.collinear_tol
    n = len(p)
    threshold_m, weights, k_neighbours = params.threshold_m, params.weights, params.k_neighbours
    min_fov_fraction = params.min_fov_fraction
    normals, ds, ok = triple_planes(p, tri, tol)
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
    _, dist, spans, row, _, q = batched_frames(p, sets)
    start = np.zeros(len(first), dtype=np.intp)
    start[1:] = np.cumsum(size)[:-1]
    area = np.where(spans, compact_hull_areas(q, row, size), 0.0)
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
