"""The front end's small-array medians and percentiles give numpy's values bit for bit,
and the plane fit the SVD's plane."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from perception.planes import fit_plane_lsq
from perception.quantiles import median_1d, nanpercentile_rows
from rebar_common.errors import InputError


def test_median_1d_is_numpys_median() -> None:
    rng = np.random.default_rng(11)
    for n in (*range(1, 12), 37, 64, 501):
        for _ in range(20):
            values = rng.normal(size=n) * 10 ** rng.uniform(-4, 1)
            assert median_1d(values) == float(np.median(values))


def test_nanpercentile_rows_is_numpys_nanpercentile() -> None:
    rng = np.random.default_rng(12)
    for q in (10.0, 50.0, 90.0, 99.0):
        for _ in range(50):
            values = rng.normal(size=(int(rng.integers(1, 40)), 16)) * 0.004
            values[rng.random(values.shape) < 0.4] = np.nan
            values[0] = np.nan  # a row without readings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                want = np.nanpercentile(values, q, axis=1)
            got = nanpercentile_rows(values, q)
            assert np.array_equal(got, want, equal_nan=True)


def test_plane_fit_is_the_total_least_squares_plane() -> None:
    rng = np.random.default_rng(13)
    normal = np.array([0.2, -0.3, -0.93])
    normal /= np.linalg.norm(normal)
    uv = rng.uniform(-0.8, 0.8, size=(5000, 2))
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    points = np.array([0.1, 0.0, 1.4]) + uv[:, :1] * u + uv[:, 1:] * v
    points += rng.normal(0.0, 0.002, size=(5000, 1)) * normal
    plane = fit_plane_lsq(points)
    centred = points - points.mean(axis=0)
    svd_normal = np.linalg.svd(centred, full_matrices=False)[2][2]
    assert abs(abs(float(plane.n @ svd_normal)) - 1.0) < 1e-12
    assert plane.d > 0  # oriented toward the camera
    assert np.abs(plane.distance(points)).max() < 0.012


def test_plane_fit_refuses_collinear_points() -> None:
    line = np.outer(np.linspace(0.0, 1.0, 50), [0.3, 0.1, 1.0]) + np.array([0.0, 0.0, 1.0])
    with pytest.raises(InputError, match="collinear"):
        fit_plane_lsq(line)
