"""Robust plane fitting on dense point clouds: the five baselines of paper 004 Table 1.

Every method has the same signature,

    fit(points (N, 3), threshold_m, rng, **params) -> PlaneFit

and the same conventions, so a benchmark can run them side by side on one cloud: the points
are used as given (downsample them once with `downsample` and pass the same cloud and the
same threshold delta to every method); non-finite rows are ignored; the returned inlier mask
covers every input row and means |distance| <= threshold_m from the returned plane; the
plane follows DESIGN §3 (unit n toward the camera, d > 0). Hypotheses are minimal samples
of 3 points, evaluated in vectorised batches, and every method stops adaptively once the
probability of having missed a better all-inlier sample drops below 1 - `confidence`
(at most `max_iterations` samples).

* `fit_ransac`: RANSAC (Fischler & Bolles 1981): uniform samples, score = inlier count,
  least-squares refit on the inliers of the best hypothesis.
* `fit_mlesac`: MLESAC (Torr & Zisserman 2000): residuals modelled as a mixture of a
  Gaussian for inliers (sigma = delta / 1.96) and a uniform density for outliers over the
  extent of the data; the mixing parameter is estimated by EM per hypothesis and the
  hypothesis of maximum likelihood wins; refit weighted by the posterior inlier
  probabilities.
* `fit_magsac_pp`: MAGSAC++ (Barath, Noskova, Ivashechkin & Matas 2020): sigma-consensus++.
  Instead of one threshold, the noise scale sigma is marginalised (uniform on
  [0, sigma_max], sigma_max = delta / k with k the 0.99 quantile of the residual's chi
  distribution, so residuals beyond delta weigh nothing). For a point-to-plane residual the
  chi distribution has 1 degree of freedom, which gives the weight
  w(r) = E1(r^2 / 2 sigma_max^2) - E1(k^2 / 2) (E1 the exponential integral, the upper
  incomplete gamma Gamma(0, .)), and the loss rho with rho'(r) = r w(r),
  rho(r) = sigma_max^2 / 2 [u E1(u) + 1 - exp(-u)] - E1(k^2/2) r^2 / 4, u = r^2 / 2 sigma_max^2,
  constant beyond delta. Hypotheses are ranked by the summed loss; the so-far-the-best
  model is polished by iteratively re-weighted least squares with w (the sigma-consensus++
  step) and the polished model replaces it when its loss is lower. Samples are uniform
  (the paper pairs MAGSAC++ with a progressive NAPSAC sampler; `fit_napsac` covers local
  sampling on its own).
* `fit_lo_ransac`: LO-RANSAC (Chum, Matas & Kittler 2003, with the inner-sample size of
  Lebeda et al. 2012): whenever a new so-far-the-best model is found, a local optimisation
  runs an inner RANSAC on its inliers with non-minimal samples (min(|I| / 2, 21) points,
  least squares), each inner model iteratively re-fitted by least squares on its inliers at
  a threshold shrinking from 3 delta to delta; the best inner model replaces the outer one
  when it has more inliers.
* `fit_napsac`: NAPSAC (Nasuto & Craddock 2002, Myatt et al.): the first point of a sample
  is uniform, the other two are drawn from its spatial neighbourhood (a ball of
  `radius_m`, neighbours from a scipy cKDTree), since points close to an inlier are likely
  inliers of the same structure; score = inlier count, least-squares refit.

`BASELINES` maps the benchmark's method names to the functions.

Over 500 lines on purpose: five baselines around one shared hypothesise-and-verify loop
(`_search`); split apart they would each need the loop's internals.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree
from scipy.special import exp1

from perception.planes import Plane, fit_plane_lsq, planes_from_triples
from rebar_common.errors import InputError, PerceptionError

F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
Idx = npt.NDArray[np.intp]

BATCH = 64  # hypotheses scored per vectorised step


class PlaneFitInputError(InputError):
    """Points or parameters given to a plane fitter are malformed."""

    code = "bad_plane_fit_input"


class PlaneFitError(PerceptionError):
    """No plane could be fitted to valid input (too few points, all collinear)."""

    code = "plane_fit_failed"


@dataclass(frozen=True)
class PlaneFit:
    """A fitted plane, its inliers over every input row (|distance| <= threshold_m), the
    number of samples drawn, and method-specific diagnostics."""

    plane: Plane
    inliers: Mask
    iterations: int
    diagnostics: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------
# Shared helpers


def downsample(
    points: npt.ArrayLike, voxel_m: float | None = None, max_points: int | None = None
) -> F64:
    """The same reduction for every method: optionally one point per voxel of `voxel_m`
    (the centroid of the voxel's points), then, if more than `max_points` remain, every k-th
    point (a deterministic stride, so no generator is needed). Non-finite rows are dropped."""
    p = _as_points(points)
    p = p[np.isfinite(p).all(axis=1)]
    if voxel_m is not None:
        if not (math.isfinite(voxel_m) and voxel_m > 0):
            raise PlaneFitInputError(f"voxel_m={voxel_m}: expected a positive number")
        if len(p):
            keys = np.floor(p / voxel_m).astype(np.int64)
            _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
            inverse = inverse.reshape(-1)
            sums = np.zeros((len(counts), 3))
            np.add.at(sums, inverse, p)
            p = sums / counts[:, None]
    if max_points is not None:
        if max_points < 1:
            raise PlaneFitInputError(f"max_points={max_points}: expected >= 1")
        if len(p) > max_points:
            stride = math.ceil(len(p) / max_points)
            p = p[::stride]
    return np.ascontiguousarray(p, dtype=np.float64)


def _as_points(points: npt.ArrayLike) -> F64:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise PlaneFitInputError(f"points: not a numeric array ({e})") from None
    if p.size == 0:
        return p.reshape(0, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PlaneFitInputError(f"points have shape {p.shape}: expected (N, 3)")
    return p


@dataclass(frozen=True)
class _Cloud:
    points: F64  # finite rows
    index: Idx  # their rows in the input
    n_input: int


def _prepare(points: npt.ArrayLike, threshold_m: float, rng: object) -> _Cloud:
    p = _as_points(points)
    if not isinstance(threshold_m, (int, float)) or not (
        math.isfinite(threshold_m) and threshold_m > 0
    ):
        raise PlaneFitInputError(f"threshold_m={threshold_m!r}: expected a positive number")
    if not isinstance(rng, np.random.Generator):
        raise PlaneFitInputError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
    idx = np.flatnonzero(np.isfinite(p).all(axis=1))
    if len(idx) < 3:
        raise PlaneFitError(f"a plane fit needs at least 3 finite points, got {len(idx)}")
    q = np.ascontiguousarray(p[idx])
    c = q - q.mean(axis=0)
    # Second singular value of the centred cloud ~ its extent across the best line.
    s = np.linalg.svd(c[:: max(1, len(c) // 20000)], compute_uv=False)
    if s[1] <= 1e-9 * max(s[0], 1e-12) or s[1] < 1e-9:
        raise PlaneFitError("the points are collinear (or all equal): no unique plane")
    return _Cloud(q, idx, len(p))


def _random_triples(rng: np.random.Generator, n: int, k: int) -> Idx:
    """k uniform samples of 3 distinct indices out of n."""
    i = rng.integers(0, n, k)
    j = rng.integers(0, n - 1, k)
    j = j + (j >= i)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    m = rng.integers(0, n - 2, k)
    m = m + (m >= lo)
    m = m + (m >= hi)
    return np.stack([i, j, m], axis=1).astype(np.intp)


def _residuals(p: F64, normals: F64, d: F64) -> F64:
    """|distance| of every point to every plane, (N, k)."""
    return np.abs(p @ normals.T + d[None, :])


def _needed_iterations(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """Samples needed to draw one all-inlier sample with probability `confidence`."""
    w = min(max(inlier_ratio, 0.0), 1.0) ** sample_size
    if w <= 0.0:
        return math.inf
    if w >= 1.0:
        return 1.0
    return math.log(1.0 - confidence) / math.log(1.0 - w)


def _fit_weighted(p: F64, w: F64) -> Plane | None:
    """Weighted total-least-squares plane (smallest eigenvector of the weighted scatter
    matrix); None if the weighted points do not span one."""
    keep = w > 0
    if keep.sum() < 3:
        return None
    q, ww = p[keep], w[keep]
    c = (ww[:, None] * q).sum(axis=0) / ww.sum()
    x = q - c
    scatter = (x * ww[:, None]).T @ x / ww.sum()
    evals, evecs = np.linalg.eigh(scatter)
    if evals[1] < 1e-18:
        return None
    n = evecs[:, 0]
    return Plane.make(n, -float(n @ c))


def _lsq(p: F64) -> Plane | None:
    try:
        return fit_plane_lsq(p)
    except InputError:
        return None


def _finish(
    cloud: _Cloud,
    plane: Plane,
    threshold_m: float,
    iterations: int,
    diag: dict[str, Any],
    refit: bool = True,
) -> PlaneFit:
    """Optional least-squares refit on the inliers, then the inlier mask over the input."""
    p = cloud.points
    inl = np.abs(plane.distance(p)) <= threshold_m
    if refit and inl.sum() >= 3:
        better = _lsq(p[inl])
        if better is not None:
            plane = better
            inl = np.abs(plane.distance(p)) <= threshold_m
    mask = np.zeros(cloud.n_input, dtype=bool)
    mask[cloud.index[inl]] = True
    diag.setdefault("n_points", len(p))
    diag["n_inliers"] = int(inl.sum())
    return PlaneFit(plane, mask, iterations, diag)


def _check_common(max_iterations: int, confidence: float) -> None:
    if max_iterations < 1:
        raise PlaneFitInputError(f"max_iterations={max_iterations}: expected >= 1")
    if not 0.0 < confidence < 1.0:
        raise PlaneFitInputError(f"confidence={confidence}: expected in (0, 1)")


Improve = Callable[[Plane, float, int], tuple[Plane, float, float]]


def _search(
    p: F64,
    max_iterations: int,
    sampler: Callable[[int], Idx],
    score: Callable[[F64, F64], F64],
    improve: Improve,
) -> tuple[Plane, float, int]:
    """The hypothesise-and-verify loop shared by the five baselines.

    Batches of minimal samples from `sampler` become planes; `score(normals, d)` rates all
    of a batch at once (lower is better). Each new so-far-the-best hypothesis j goes to
    `improve(plane, score, j)`, which may polish it and returns (plane, its score, the
    number of samples needed for the confidence), so the loop stops adaptively.
    Returns (best plane, its score, samples drawn).
    """
    best: Plane | None = None
    best_score = math.inf
    drawn = 0
    needed = float(max_iterations)
    while drawn < min(needed, max_iterations):
        k = int(min(BATCH, max_iterations - drawn))
        tri = sampler(k)
        drawn += k
        if len(tri) == 0:
            continue
        normals, d, valid = planes_from_triples(p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]])
        if not valid.any():
            continue
        normals, d = normals[valid], d[valid]
        scores = score(normals, d)
        j = int(np.argmin(scores))
        if scores[j] < best_score:
            best, best_score, needed = improve(Plane(normals[j], float(d[j])), float(scores[j]), j)
    if best is None:
        raise PlaneFitError("no valid (non-collinear) sample was drawn")
    return best, best_score, drawn


def _count_search(
    cloud: _Cloud,
    threshold_m: float,
    rng: np.random.Generator,
    max_iterations: int,
    confidence: float,
    sampler: Callable[[int], Idx],
    local_opt: Callable[[Plane, int], tuple[Plane, int]] | None = None,
) -> tuple[Plane, int, int, int]:
    """`_search` scored by inlier count (most inliers wins), with optional local
    optimisation of each new best. Returns (best plane, its inlier count, samples drawn,
    local optimisations run)."""
    p = cloud.points
    n = len(p)
    n_lo = 0

    def count_score(normals: F64, d: F64) -> F64:
        counts = (_residuals(p, normals, d) <= threshold_m).sum(axis=0)
        return np.asarray(-counts, dtype=np.float64)

    def improve(plane: Plane, score: float, _: int) -> tuple[Plane, float, float]:
        nonlocal n_lo
        best_count = int(-score)
        if local_opt is not None:
            plane, best_count = local_opt(plane, best_count)
            n_lo += 1
        return plane, -float(best_count), _needed_iterations(best_count / n, confidence)

    best, score, drawn = _search(p, max_iterations, sampler, count_score, improve)
    return best, int(-score), drawn, n_lo


# --------------------------------------------------------------------------------------
# The five baselines


def fit_ransac(
    points: npt.ArrayLike,
    threshold_m: float,
    rng: np.random.Generator,
    max_iterations: int = 1000,
    confidence: float = 0.99,
) -> PlaneFit:
    """Basic RANSAC (Fischler & Bolles 1981); see the module docstring."""
    _check_common(max_iterations, confidence)
    cloud = _prepare(points, threshold_m, rng)
    n = len(cloud.points)
    plane, count, drawn, _ = _count_search(
        cloud, threshold_m, rng, max_iterations, confidence, lambda k: _random_triples(rng, n, k)
    )
    return _finish(cloud, plane, threshold_m, drawn, {"method": "ransac", "best_count": count})


def fit_napsac(
    points: npt.ArrayLike,
    threshold_m: float,
    rng: np.random.Generator,
    radius_m: float = 0.1,
    max_neighbours: int = 64,
    max_iterations: int = 1000,
    confidence: float = 0.99,
) -> PlaneFit:
    """NAPSAC: the 2nd and 3rd sample points come from a ball of `radius_m` around the
    first (among its `max_neighbours` nearest); a first point with fewer than two
    neighbours in the ball wastes its sample, as in the original."""
    _check_common(max_iterations, confidence)
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise PlaneFitInputError(f"radius_m={radius_m}: expected a positive number")
    cloud = _prepare(points, threshold_m, rng)
    p = cloud.points
    n = len(p)
    tree = cKDTree(p)
    kq = min(max_neighbours + 1, n)
    wasted = [0]

    def sampler(k: int) -> Idx:
        first = rng.integers(0, n, k)
        dist, nb = tree.query(p[first], k=kq, distance_upper_bound=radius_m)
        dist, nb = np.asarray(dist).reshape(k, -1)[:, 1:], np.asarray(nb).reshape(k, -1)[:, 1:]
        ok_nb = np.isfinite(dist)  # missing neighbours come back at infinity
        cnt = ok_nb.sum(axis=1)
        good = cnt >= 2
        wasted[0] += int((~good).sum())
        first, nb, cnt = first[good], nb[good], cnt[good]
        if len(first) == 0:
            return np.zeros((0, 3), dtype=np.intp)
        # Two distinct neighbours uniformly among the cnt valid ones (sorted by distance,
        # so valid ones come first).
        a = (rng.random(len(first)) * cnt).astype(np.intp)
        b = (rng.random(len(first)) * (cnt - 1)).astype(np.intp)
        b = b + (b >= a)
        rows = np.arange(len(first))
        return np.stack([first, nb[rows, a], nb[rows, b]], axis=1).astype(np.intp)

    plane, count, drawn, _ = _count_search(
        cloud, threshold_m, rng, max_iterations, confidence, sampler
    )
    return _finish(
        cloud,
        plane,
        threshold_m,
        drawn,
        {
            "method": "napsac",
            "best_count": count,
            "wasted_samples": wasted[0],
            "radius_m": radius_m,
        },
    )


def fit_lo_ransac(
    points: npt.ArrayLike,
    threshold_m: float,
    rng: np.random.Generator,
    inner_iterations: int = 10,
    inner_sample_max: int = 21,
    shrink_steps: int = 4,
    shrink_from: float = 3.0,
    max_iterations: int = 1000,
    confidence: float = 0.99,
) -> PlaneFit:
    """LO-RANSAC: local optimisation of every new so-far-the-best model (inner RANSAC with
    non-minimal least-squares samples + iterative least squares at a shrinking threshold)."""
    _check_common(max_iterations, confidence)
    cloud = _prepare(points, threshold_m, rng)
    p = cloud.points
    n = len(p)

    def count(plane: Plane) -> int:
        return int((np.abs(plane.distance(p)) <= threshold_m).sum())

    def iterate_lsq(plane: Plane) -> Plane:
        for s in np.linspace(shrink_from, 1.0, shrink_steps):
            inl = np.abs(plane.distance(p)) <= s * threshold_m
            refit = _lsq(p[inl]) if inl.sum() >= 3 else None
            if refit is None:
                break
            plane = refit
        return plane

    def local_opt(plane: Plane, best_count: int) -> tuple[Plane, int]:
        inl = np.flatnonzero(np.abs(plane.distance(p)) <= threshold_m)
        if len(inl) < 6:
            return plane, best_count
        size = max(3, min(len(inl) // 2, inner_sample_max))
        best, best_n = plane, best_count
        cand = iterate_lsq(plane)
        if (c := count(cand)) > best_n:
            best, best_n = cand, c
        for _ in range(inner_iterations):
            sample = rng.choice(inl, size=size, replace=False)
            model = _lsq(p[sample])
            if model is None:
                continue
            model = iterate_lsq(model)
            if (c := count(model)) > best_n:
                best, best_n = model, c
        return best, best_n

    plane, best_count, drawn, n_lo = _count_search(
        cloud,
        threshold_m,
        rng,
        max_iterations,
        confidence,
        lambda k: _random_triples(rng, n, k),
        local_opt,
    )
    return _finish(
        cloud,
        plane,
        threshold_m,
        drawn,
        {"method": "lo_ransac", "best_count": best_count, "local_optimisations": n_lo},
    )


def fit_mlesac(
    points: npt.ArrayLike,
    threshold_m: float,
    rng: np.random.Generator,
    em_iterations: int = 5,
    max_iterations: int = 1000,
    confidence: float = 0.99,
) -> PlaneFit:
    """MLESAC: maximum likelihood under a Gaussian-inlier / uniform-outlier mixture whose
    mixing parameter gamma is estimated by EM for each hypothesis."""
    _check_common(max_iterations, confidence)
    cloud = _prepare(points, threshold_m, rng)
    p = cloud.points
    n = len(p)
    sigma = threshold_m / 1.96
    # The outlier density is uniform over the range a residual can take: the data's extent.
    nu = max(float(np.linalg.norm(np.ptp(p, axis=0))), 10.0 * threshold_m)
    norm_c = 1.0 / (math.sqrt(2.0 * math.pi) * sigma)

    def nll_and_gamma(res: F64) -> tuple[F64, F64, F64]:
        """(negative log-likelihood (k,), gamma (k,), posterior inlier prob. (N, k))."""
        p_in = norm_c * np.exp(-0.5 * (res / sigma) ** 2)
        p_out = 1.0 / nu
        gamma = np.full(res.shape[1], 0.5)
        z = p_in
        for _ in range(em_iterations):
            a = gamma * p_in
            z = a / (a + (1.0 - gamma) * p_out)
            gamma = z.mean(axis=0)
        lik = gamma * p_in + (1.0 - gamma) * p_out
        return -np.log(lik).sum(axis=0), gamma, z

    gammas: F64 = np.zeros(0)
    best_gamma = 0.0

    def nll_score(normals: F64, d: F64) -> F64:
        nonlocal gammas
        nll, gammas, _ = nll_and_gamma(_residuals(p, normals, d))
        return nll

    def improve(plane: Plane, score: float, j: int) -> tuple[Plane, float, float]:
        nonlocal best_gamma
        best_gamma = float(gammas[j])
        return plane, score, _needed_iterations(best_gamma, confidence)

    best, best_nll, drawn = _search(
        p, max_iterations, lambda k: _random_triples(rng, n, k), nll_score, improve
    )
    # Final estimate: re-weighted by the posterior inlier probabilities (the ML refinement).
    plane = best
    for _ in range(3):
        _, _, z = nll_and_gamma(np.abs(plane.distance(p))[:, None])
        refined = _fit_weighted(p, z[:, 0] * (z[:, 0] > 1e-3))
        if refined is None:
            break
        plane = refined
    return _finish(
        cloud,
        plane,
        threshold_m,
        drawn,
        {"method": "mlesac", "nll": best_nll, "gamma": best_gamma, "sigma_m": sigma},
        refit=False,
    )


_MAGSAC_TABLE = 4096

#: 0.99 quantile of the chi distribution with 1 degree of freedom (|N(0, 1)|).
MAGSAC_K_1DOF = 2.5758293035489004


def magsac_weights(res: F64, sigma_max: float, k: float = MAGSAC_K_1DOF) -> F64:
    """sigma-consensus++ weights of |residuals| for a 1-DoF residual (module docstring)."""
    u = np.maximum(res, 1e-6 * sigma_max) ** 2 / (2.0 * sigma_max**2)
    w = exp1(u) - float(exp1(k * k / 2.0))
    return np.asarray(np.where(res <= k * sigma_max, np.maximum(w, 0.0), 0.0), dtype=np.float64)


def magsac_loss(res: F64, sigma_max: float, k: float = MAGSAC_K_1DOF) -> F64:
    """sigma-consensus++ loss (integral of r w(r)); constant beyond k sigma_max."""
    r = np.minimum(res, k * sigma_max)
    u = r**2 / (2.0 * sigma_max**2)
    # u E1(u) -> 0 as u -> 0; E1 is finite for u > 0.
    ue1 = np.where(u > 0, u * exp1(np.maximum(u, 1e-300)), 0.0)
    loss = sigma_max**2 / 2.0 * (ue1 + 1.0 - np.exp(-u)) - float(exp1(k * k / 2.0)) * r**2 / 4.0
    return np.asarray(loss, dtype=np.float64)


def fit_magsac_pp(
    points: npt.ArrayLike,
    threshold_m: float,
    rng: np.random.Generator,
    irls_iterations: int = 10,
    max_iterations: int = 1000,
    confidence: float = 0.99,
) -> PlaneFit:
    """MAGSAC++: hypotheses ranked by the marginalised (sigma-consensus++) loss with
    sigma_max = threshold_m / k; the so-far-the-best model polished by IRLS."""
    _check_common(max_iterations, confidence)
    cloud = _prepare(points, threshold_m, rng)
    p = cloud.points
    n = len(p)
    sigma_max = threshold_m / MAGSAC_K_1DOF
    # Hypotheses are scored through a table of the loss (as MAGSAC++ implementations keep
    # precomputed incomplete-gamma values): E1 per residual would dominate the run time.
    table_r = np.linspace(0.0, threshold_m, _MAGSAC_TABLE + 1)
    table = magsac_loss(table_r, sigma_max)
    scale = _MAGSAC_TABLE / threshold_m

    def table_loss(res: F64) -> F64:
        return table[np.minimum((res * scale + 0.5).astype(np.intp), _MAGSAC_TABLE)]

    def total_loss(plane: Plane) -> float:
        return float(table_loss(np.abs(plane.distance(p))).sum())

    def irls(plane: Plane) -> Plane:
        for _ in range(irls_iterations):
            w = magsac_weights(np.abs(plane.distance(p)), sigma_max)
            refined = _fit_weighted(p, w)
            if refined is None:
                break
            done = refined.angle_to(plane) < 1e-7 and abs(refined.d - plane.d) < 1e-7
            plane = refined
            if done:
                break
        return plane

    n_polish = 0

    def loss_score(normals: F64, d: F64) -> F64:
        return np.asarray(table_loss(_residuals(p, normals, d)).sum(axis=0), dtype=np.float64)

    def improve(plane: Plane, score: float, _: int) -> tuple[Plane, float, float]:
        nonlocal n_polish
        polished = irls(plane)
        n_polish += 1
        if (pl := total_loss(polished)) < score:
            plane, score = polished, pl
        ratio = float((np.abs(plane.distance(p)) <= threshold_m).mean())
        return plane, score, _needed_iterations(ratio, confidence)

    best, best_loss, drawn = _search(
        p, max_iterations, lambda k: _random_triples(rng, n, k), loss_score, improve
    )
    return _finish(
        cloud,
        best,
        threshold_m,
        drawn,
        {"method": "magsac_pp", "loss": best_loss, "sigma_max_m": sigma_max, "polished": n_polish},
        refit=False,
    )


PlaneFitter = Callable[..., PlaneFit]

#: The benchmark's method names (paper 004 Table 1) -> fitters with the shared signature.
BASELINES: dict[str, PlaneFitter] = {
    "ransac": fit_ransac,
    "mlesac": fit_mlesac,
    "magsac_pp": fit_magsac_pp,
    "lo_ransac": fit_lo_ransac,
    "napsac": fit_napsac,
}
