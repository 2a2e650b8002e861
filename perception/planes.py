"""Planes `n . p + d = 0` (unit n toward the camera, DESIGN §3), fitting and RANSAC."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rebar_common.errors import InputError

Points = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Plane:
    """n . p + d = 0 in the camera frame; unit n points toward the camera, so d > 0."""

    n: npt.NDArray[np.float64]
    d: float

    @staticmethod
    def make(n: npt.ArrayLike, d: float) -> Plane:
        """Normalise and orient toward the camera (origin on the positive side)."""
        v = np.asarray(n, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(v))
        if not np.isfinite(norm) or norm < 1e-12:
            raise InputError(f"plane normal {v.tolist()} is zero or not finite")
        v, d = v / norm, float(d) / norm
        if d < 0:
            v, d = -v, -d
        return Plane(v, d)

    def distance(self, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Signed distance of (N, 3) points, positive on the camera side."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.asarray(p @ self.n + self.d, dtype=np.float64)

    def angle_to(self, other: Plane) -> float:
        """Angle between the normals in radians (0 .. pi/2, orientation-free)."""
        return float(np.arccos(np.clip(abs(float(self.n @ other.n)), 0.0, 1.0)))

    def project(self, points: npt.ArrayLike) -> Points:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.asarray(p - np.outer(self.distance(p), self.n), dtype=np.float64)

    def basis(
        self, right_hint: npt.ArrayLike = (1.0, 0.0, 0.0)
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """In-plane unit axes (u, v): u is `right_hint` (image x by default) made
        perpendicular to n, v = n x u (image-up-ish for a plane facing the camera)."""
        u = np.asarray(right_hint, dtype=np.float64) - (np.asarray(right_hint) @ self.n) * self.n
        if np.linalg.norm(u) < 1e-9:
            u = np.array([0.0, 1.0, 0.0]) - self.n[1] * self.n
        u /= np.linalg.norm(u)
        return u, np.cross(self.n, u)

    def ray_intersection(self, rays: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Where camera rays (N, 3) from the origin meet the plane, (N, 3)."""
        r = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -self.d / (r @ self.n)
        return np.asarray(r * t[:, None], dtype=np.float64)

    def to_json(self) -> dict[str, object]:
        return {"n": [float(x) for x in self.n], "d": float(self.d)}


def fit_plane_lsq(points: npt.ArrayLike) -> Plane:
    """Least-squares (total) plane through >= 3 points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise InputError(f"a plane fit needs at least 3 points, got {len(p)}")
    # The normal is the scatter matrix's least eigenvector: the SVD of the centred (N, 3)
    # points gives the same axis (singular values squared are the eigenvalues) at four
    # times the cost on the front end's 10-60k point layers.
    c = np.einsum("ij->j", p) / len(p)
    q = p - c
    eigval, eigvec = np.linalg.eigh(q.T @ q)
    # The scatter's eigenvalues carry an absolute error of ~1e-16 of the largest: a line
    # reads a middle one of that, not 0 (the singular value's 1e-9 was absolute).
    if np.sqrt(max(float(eigval[1]), 0.0)) < max(1e-9, 1e-7 * np.sqrt(float(eigval[2]))):
        raise InputError("the points are collinear: no unique plane")
    n = eigvec[:, 0]
    return Plane.make(n, -float(n @ c))


def planes_from_triples(
    p0: Points, p1: Points, p2: Points
) -> tuple[Points, npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Vectorised planes through point triples: (normals (k, 3), d (k,), valid (k,))."""
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(n, axis=1)
    valid = norm > 1e-9
    n = n / np.where(valid, norm, 1.0)[:, None]
    d = -np.einsum("ij,ij->i", n, p0)
    flip = d < 0
    n[flip] *= -1.0
    d[flip] *= -1.0
    return n, d, valid


def ransac_plane(
    points: npt.ArrayLike,
    threshold_m: float,
    rng: np.random.Generator,
    iterations: int = 256,
    max_eval_points: int = 6000,
    normal_hint: npt.ArrayLike | None = None,
    max_angle_rad: float | None = None,
) -> tuple[Plane, npt.NDArray[np.bool_]]:
    """Basic RANSAC plane (Fischler & Bolles): most inliers within `threshold_m`, then a
    least-squares refit on the inliers. Hypotheses are scored on a random subset of at most
    `max_eval_points` points, all at once; the returned inlier mask covers every point.

    With `normal_hint` and `max_angle_rad`, hypotheses whose normal is further than that
    from the hint are discarded (used to look for planes parallel to a known one).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise InputError(f"RANSAC needs at least 3 points, got {len(p)}")
    sub = p if len(p) <= max_eval_points else p[rng.choice(len(p), max_eval_points, replace=False)]
    idx = rng.integers(0, len(sub), size=(iterations, 3))
    n, d, valid = planes_from_triples(sub[idx[:, 0]], sub[idx[:, 1]], sub[idx[:, 2]])
    if normal_hint is not None and max_angle_rad is not None:
        h = np.asarray(normal_hint, dtype=np.float64)
        valid &= np.abs(n @ h) >= np.cos(max_angle_rad)
    if not valid.any():
        raise InputError(
            "RANSAC found no valid plane hypothesis (degenerate or no points near the hint)"
        )
    n, d = n[valid], d[valid]
    # float32 scoring: the (points x hypotheses) matrix is the cost of RANSAC, and
    # millimetre thresholds are far above float32 resolution.
    dist = sub.astype(np.float32) @ n.T.astype(np.float32)
    dist += d.astype(np.float32)
    # A uint8 sum down the columns vectorises; `count_nonzero(axis=0)` does not.
    near = np.abs(dist) <= np.float32(threshold_m)
    counts = near.view(np.uint8).sum(axis=0, dtype=np.int32)
    best = int(np.argmax(counts))
    plane = Plane(n[best], float(d[best]))
    inliers = np.abs(plane.distance(p)) <= threshold_m
    if inliers.sum() >= 3:
        try:
            refit = fit_plane_lsq(p[inliers])
            if refit.angle_to(plane) < np.deg2rad(10.0):
                plane = refit
                inliers = np.abs(plane.distance(p)) <= threshold_m
        except InputError:
            pass
    return plane, inliers
