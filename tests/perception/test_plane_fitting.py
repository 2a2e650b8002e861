"""The five dense-cloud baselines of paper 004 Table 1 on planes with known outliers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.plane_fitting import (
    BASELINES,
    PlaneFitError,
    PlaneFitInputError,
    downsample,
    magsac_loss,
    magsac_weights,
)
from perception.planes import Plane
from rebar_common.errors import InputError, PerceptionError

THRESHOLD_M = 0.01


def points_on(
    plane_n: np.ndarray, d: float, n: int, half_m: float, noise_m: float, rng: np.random.Generator
) -> np.ndarray:
    plane = Plane.make(plane_n, d)
    u, v = plane.basis()
    origin = -plane.d * plane.n
    a = rng.uniform(-half_m, half_m, (n, 2))
    return origin + a[:, :1] * u + a[:, 1:] * v + rng.normal(0.0, noise_m, (n, 1)) * plane.n


def scene(
    rng: np.random.Generator, n_main: int = 1500, n_rival: int = 700, n_uniform: int = 800
) -> tuple[np.ndarray, Plane]:
    """A tilted main plane (50 % of the points), a rival plane behind it and uniform
    clutter: the main plane has the most support, so every method must find it."""
    main_n = np.array([0.15, -0.05, -1.0])
    main = Plane.make(main_n, 1.0 * np.linalg.norm(main_n))
    pts = [
        points_on(main_n, main.d * np.linalg.norm(main_n), n_main, 0.5, 0.002, rng),
        points_on(
            np.array([-0.3, 0.0, -1.0]), 1.5 * math.hypot(0.3, 1.0), n_rival, 0.5, 0.002, rng
        ),
        rng.uniform([-0.6, -0.6, 0.6], [0.6, 0.6, 1.8], (n_uniform, 3)),
    ]
    p = np.vstack(pts)
    return p, main


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_recovers_the_dominant_plane(name: str) -> None:
    rng = np.random.default_rng(20)
    pts, truth = scene(rng)
    fit = BASELINES[name](pts, THRESHOLD_M, np.random.default_rng(1))
    assert math.degrees(fit.plane.angle_to(truth)) < 1.0
    assert abs(fit.plane.d - truth.d) < 0.004
    assert fit.plane.d > 0  # DESIGN §3 orientation
    assert fit.inliers.shape == (len(pts),)
    # The inliers are (nearly) the main plane's points.
    assert fit.inliers[:1500].mean() > 0.95
    assert fit.inliers[1500:2200].mean() < 0.1
    assert 1 <= fit.iterations <= 1000


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_high_outlier_fraction(name: str) -> None:
    """25 % inliers (the rest uniform): the adaptive stop still draws enough samples."""
    rng = np.random.default_rng(21)
    pts, truth = scene(rng, n_main=600, n_rival=0, n_uniform=1800)
    fit = BASELINES[name](pts, THRESHOLD_M, np.random.default_rng(2))
    assert math.degrees(fit.plane.angle_to(truth)) < 1.5
    assert abs(fit.plane.d - truth.d) < 0.006


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_reproducible_and_ignores_nan(name: str) -> None:
    rng = np.random.default_rng(22)
    pts, _ = scene(rng, 600, 300, 300)
    pts[::50] = np.nan
    a = BASELINES[name](pts, THRESHOLD_M, np.random.default_rng(5))
    b = BASELINES[name](pts, THRESHOLD_M, np.random.default_rng(5))
    assert np.array_equal(a.plane.n, b.plane.n) and a.plane.d == b.plane.d
    assert np.array_equal(a.inliers, b.inliers)
    assert not a.inliers[::50].any()


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_bad_input(name: str) -> None:
    fit = BASELINES[name]
    rng = np.random.default_rng(0)
    with pytest.raises(PlaneFitError) as info:
        fit(np.zeros((2, 3)), THRESHOLD_M, rng)
    assert isinstance(info.value, PerceptionError)
    line = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.ones(50)])
    with pytest.raises(PlaneFitError, match="collinear"):
        fit(line, THRESHOLD_M, rng)
    with pytest.raises(PlaneFitError):
        fit(np.full((10, 3), np.nan), THRESHOLD_M, rng)
    good, _ = scene(rng, 100, 0, 0)
    for bad_points in (np.zeros((10, 2)), "xyz"):
        with pytest.raises(PlaneFitInputError):
            fit(bad_points, THRESHOLD_M, rng)
    for bad_threshold in (0.0, -1.0, math.nan):
        with pytest.raises(InputError):
            fit(good, bad_threshold, rng)
    with pytest.raises(PlaneFitInputError):
        fit(good, THRESHOLD_M, 42)  # not a Generator


def test_downsample_voxel_and_stride(rng: np.random.Generator) -> None:
    pts = rng.uniform(0, 1, (5000, 3))
    pts[0] = np.nan
    vox = downsample(pts, voxel_m=0.1)
    assert len(vox) <= 1000 and np.isfinite(vox).all()
    # Centroids of voxels stay inside their voxel.
    cube = np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [0.55, 0.55, 0.55]])
    np.testing.assert_allclose(
        sorted(map(tuple, downsample(cube, voxel_m=0.1))), [(0.02, 0.03, 0.04), (0.55, 0.55, 0.55)]
    )
    assert len(downsample(pts, max_points=700)) <= 700
    assert np.array_equal(downsample(pts, max_points=700), downsample(pts, max_points=700))
    with pytest.raises(PlaneFitInputError):
        downsample(pts, voxel_m=0.0)


def test_magsac_weights_and_loss_shape() -> None:
    sigma_max = THRESHOLD_M / 2.5758293035489004
    r = np.linspace(0.0, 2 * THRESHOLD_M, 201)
    w = magsac_weights(r, sigma_max)
    loss = magsac_loss(r, sigma_max)
    assert (np.diff(w[r <= THRESHOLD_M]) <= 0).all()  # closer is never less likely
    assert (w[r > THRESHOLD_M + 1e-12] == 0).all()
    assert (np.diff(loss) >= -1e-18).all() and loss[0] == 0.0
    assert np.allclose(loss[r >= THRESHOLD_M], loss[-1])  # outliers cost the same
    # rho'(r) = r w(r): the loss is the integral the weights come from.
    mid = (r[1:] + r[:-1]) / 2
    inside = (mid > 0.1 * THRESHOLD_M) & (mid < THRESHOLD_M)  # E1 is singular at 0
    np.testing.assert_allclose(
        (np.diff(loss) / np.diff(r))[inside],
        (mid * magsac_weights(mid, sigma_max))[inside] / 2,
        rtol=2e-2,
    )
