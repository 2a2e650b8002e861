"""Curved tying layers: the hoop surface of a pile or column cage, from its planar strip.

A plane through a cylindrical cage holds only the strip of it nearest the camera (a 0.5 m
radius leaves the +-25 mm band 0.3 m from the apex). The planar layer choice still finds that
strip, and its grid gives the two bar directions; the longitudinal bars run along the axis.
For each direction taken as the axis, the points behind the strip are cut across the axis
and a circle is fitted to them by RANSAC (`fit_cylinder`): three points per hypothesis, one
of them in the strip, the inliers those within `tol_m` of the circle whose outward normal
faces the camera (the far side of the cage, seen from inside through the gaps, faces away),
each hypothesis scored by the length of arc its inliers hold (not their count: see
`CylinderParams.arc_bin_m`), then the best few refined geometrically on ever tighter
inliers and the one holding the most arc kept. A circle that holds at least `min_gain`
of the strip's points (both counted within the layer band) gives the cylinder layer
(`cylinder_layer`); the detector runs on it, the cylinder is refitted once through the
crossings it finds (`refit_through_crossings`), and it is the tying layer where it holds
clearly more crossings than the strip (`more_crossings`). A flat cage gives no such circle: its points lie on a line across any
axis, so the fit is a radius past `max_radius_m`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from perception.frames import RGBDFrame
from perception.layers import TopLayer
from perception.planes import Plane
from perception.surfaces import CylinderSurface

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CylinderParams:
    min_radius_m: float = 0.15
    #: Pile and column cages are 0.25-1.0 m in radius; a wider circle is a flat or bowed
    #: layer, which the plane already holds.
    max_radius_m: float = 1.6
    iterations: int = 240
    eval_points: int = 2500  # hypotheses are scored on a subset of this size
    tol_m: float = 0.012  # inlier distance from the circle
    #: Points seen more obliquely than this on the cylinder are not kept (grazing bars are
    #: mostly noise there, and the tool cannot reach them square-on).
    max_obliquity_deg: float = 72.0
    #: The fit's own facing test (`fit_cylinder`), near 90 deg: it is there to leave out
    #: the cage's far side, whose normals face away. At `max_obliquity_deg` it biased the
    #: fit wide wherever the apex is missing (under a ToF's range, or out of view): a wider
    #: circle through the same flank points turns their normals toward the camera, so it
    #: counts more of them (cylinder_tof tuning frame 921/0: 0.60 m for a 0.45 m cage).
    fit_max_obliquity_deg: float = 85.0
    #: Hypotheses are scored by the arc they hold: the number of `arc_bin_m` bins along the
    #: circle with `arc_bin_points` inliers or more (the inlier count, as a fraction below
    #: one bin, breaks ties). A count favours a circle hugging the densest patch (the
    #: surface nearest the camera, seen square-on) whichever way it bends beyond it; only
    #: the true circle runs on along the flanks (cylinder_tof 1034/0: 0.57 m for 0.95 m).
    arc_bin_m: float = 0.01
    arc_bin_points: int = 2
    #: This many of the best hypotheses are refined, and the one holding the most arc after
    #: refinement kept: the ranking on the evaluation subset is noisy near the top.
    refine_starts: int = 3
    #: Depth behind the strip searched for the rest of the cylinder.
    behind_m: float = 0.8
    #: The cylinder must hold at least this multiple of the strip's band points, both
    #: counted within `band_m` of their surface. A circle through a flat layer holds at
    #: most what its plane does: on tuning seeds 1080-1099, 0.54-1.00 x on 8 flat
    #: conditions but for four close-ups of a flat cage (1.08-1.36 x; the gates after the
    #: fit refuse those). Along a column cage's axis it held 1.45-2.96 x (5th-95th
    #: percentile), 1.1-1.4 x on small cages seen close; across the axis at most 1.16 x.
    #: At 0.8, a 1.5 m circle through a flat cage behind a plate, holding no more than the
    #: plane, was taken for a column cage and the frame refused (occ_plate report seed
    #: 8/0: 5 crossings missed).
    min_gain: float = 1.05
    #: ... and the detector must find this many more crossings on it (and `min_gain_frac`
    #: more) than on the strip.
    min_more_crossings: int = 2
    min_gain_frac: float = 0.15
    #: The refit through the crossings (`refit_through_crossings`) is kept only where it
    #: reads the radius to this fraction of it (one standard error). Crossings on a few
    #: longitudinal bars project onto a few points across the axis: on two (a column cage's
    #: flanks, its near side under a ToF's range) any circle through both fits them, and
    #: the refit read 0.515 m for a 0.575 m cage (cylinder_tof tuning frame 1725/0; on
    #: 1710-1729 the other refits read theirs to 0.4-2.9 %).
    refit_max_radius_se: float = 0.05
    #: The crossings' measurement noise (m) below which their scatter about the refit is
    #: not taken as its precision.
    refit_noise_floor_m: float = 0.002
    #: The refit frees the axis's direction too (`_free_axis_fit`) where the crossings
    #: read it to this (one standard error, deg) and it turns at most
    #: `refit_max_axis_turn_deg` from the cloud fit's; else the axis is kept. The cloud
    #: fit takes its axis from the strip's bar direction, which a strip cut through a few
    #: hoops at a slant tilts (11 deg off behind a plate), and a tilted axis spreads each
    #: longitudinal bar's crossings across the circle (+-11 mm about a right radius).
    refit_max_axis_se_deg: float = 1.5
    refit_max_axis_turn_deg: float = 15.0


@dataclass(frozen=True)
class CylinderFit:
    surface: CylinderSurface
    inliers: int  # points of the strided cloud on it


def _circles(p1: F64, p2: F64, p3: F64) -> tuple[F64, F64]:
    """Circumcircles (centres (K, 2), radii (K,)) of K point triples in 2-D."""
    ax, ay = p1[:, 0], p1[:, 1]
    bx, by = p2[:, 0], p2[:, 1]
    cx, cy = p3[:, 0], p3[:, 1]
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    with np.errstate(divide="ignore", invalid="ignore"):
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    centre = np.stack([ux, uy], axis=1)
    return centre, np.hypot(ax - ux, ay - uy)


def _kasa(sh: F64) -> tuple[F64, float] | None:
    """Algebraic least-squares circle through 2-D points."""
    if len(sh) < 3:
        return None
    A = np.column_stack([sh, np.ones(len(sh))])
    b = -(sh**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = -0.5 * sol[:2]
    r2 = float(c @ c - sol[2])
    return (c, float(np.sqrt(r2))) if r2 > 0 else None


def _geometric(sh: F64, c: F64, r: float, iterations: int = 5) -> tuple[F64, float]:
    """Gauss-Newton on the orthogonal distances |p - c| - r, from an algebraic start (the
    algebraic fit shrinks the radius of a short, noisy arc)."""
    x = np.array([c[0], c[1], r], dtype=np.float64)
    for _ in range(iterations):
        rho, J = _radial_jacobian(sh, x[:2])
        res = rho - x[2]
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        x += step
        if np.abs(step).max() < 1e-6:
            break
    return x[:2], float(x[2])


def _radial_jacobian(sh: F64, c: F64) -> tuple[F64, F64]:
    """The 2-D points' distances from the centre `c`, and the Jacobian (n, 3) of the
    orthogonal residuals |p - c| - r in (cx, cy, r)."""
    d = sh - c
    rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    J = np.column_stack([-d[:, 0] / rho, -d[:, 1] / rho, -np.ones(len(sh))])
    return rho, J


def _radius_se(xy: F64, c: F64, r: float, noise_floor_m: float) -> float:
    """The standard error (m) of a geometric circle fit's radius: the fit's residual scatter
    (at least `noise_floor_m`) through the inverse normal matrix of its Jacobian; inf where
    the points do not fix a circle."""
    rho, J = _radial_jacobian(xy, c)
    dof = len(xy) - 3
    if dof <= 0:
        return float("inf")
    sigma = max(float(np.sqrt(((rho - r) ** 2).sum() / dof)), noise_floor_m)
    normal = J.T @ J
    if np.linalg.cond(normal) > 1e12:
        return float("inf")
    return float(sigma * np.sqrt(np.linalg.inv(normal)[2, 2]))


def fit_cylinder(
    points: F64,
    strip: Plane,
    axis: F64,
    band_m: float,
    rng: np.random.Generator,
    params: CylinderParams | None = None,
) -> CylinderFit | None:
    """The cylinder about an axis along `axis` (unit, in the strip's plane) through the
    camera-facing part of `points` (a strided cloud, camera frame), or None when no circle
    holds `min_gain` times the strip's band points with a radius in range. `inliers` of
    the fit: the cut's points within `band_m` of it, facing the camera."""
    p = params or CylinderParams()
    n = np.asarray(strip.n, dtype=np.float64)
    a = axis - (axis @ n) * n
    a = a / np.linalg.norm(a)
    e = np.cross(a, n)
    h_all = strip.distance(points)
    strip_points = int((np.abs(h_all) <= band_m).sum())
    near = (h_all <= band_m) & (h_all >= -p.behind_m)
    pts = points[near]
    if len(pts) < 50 or strip_points < 20:
        return None
    sh = np.column_stack([pts @ e, h_all[near]])
    view = -pts / np.linalg.norm(pts, axis=1, keepdims=True)
    view2 = np.column_stack([view @ e, view @ n])
    cos_max = np.cos(np.deg2rad(p.fit_max_obliquity_deg))
    ev = rng.choice(len(sh), size=min(p.eval_points, len(sh)), replace=False)
    # One point of each triple in the strip itself: the circle passes through the layer.
    in_strip = np.flatnonzero(np.abs(sh[:, 1]) <= band_m)
    k = p.iterations
    i1 = in_strip[rng.integers(0, len(in_strip), k)]
    i2 = rng.integers(0, len(sh), k)
    i3 = rng.integers(0, len(sh), k)
    centre, radius = _circles(sh[i1], sh[i2], sh[i3])

    def plausible(c: F64, r: F64) -> npt.NDArray[np.bool_]:
        """Circles (centres (K, 2), radii (K,)) of a cage's size, seen from outside: the
        axis lies behind the strip."""
        return np.asarray(
            np.isfinite(r) & (r >= p.min_radius_m) & (r <= p.max_radius_m) & (c[:, 1] < -0.5 * r)
        )

    ok = plausible(centre, radius)
    if not ok.any():
        return None
    centre, radius = centre[ok], radius[ok]

    def inliers(c: F64, r: float, tol: float) -> npt.NDArray[np.bool_]:
        """Points of the cut within `tol` of the circle and facing the camera on it."""
        d = sh - c
        rho = np.hypot(d[:, 0], d[:, 1])
        facing = np.einsum("ij,ij->i", d, view2) / np.maximum(rho, 1e-9)
        return np.asarray((np.abs(rho - r) <= tol) & (facing >= cos_max))

    def refine(c: F64, r: float) -> tuple[F64, float] | None:
        """Refined on the inliers of the whole cut, tightening onto one bar surface."""
        for tol in (p.tol_m, p.tol_m, 0.6 * p.tol_m, 0.4 * p.tol_m):
            on = sh[inliers(c, r, tol)]
            fit = _kasa(on)
            if fit is None:
                return None
            c, r = _geometric(on, *fit)
        return c, r

    n_bins = int(np.ceil(2.0 * np.pi * p.max_radius_m / p.arc_bin_m)) + 1

    def arc_score(d: F64, on: npt.NDArray[np.bool_], r: F64) -> F64:
        """The arc score of K circles: `d` (K, M, 2) the points from their centres, `on`
        (K, M) which are inliers, `r` (K,) the radii. Bins held, plus the inliers' share."""
        phi = np.arctan2(d[..., 1], d[..., 0]) + np.pi
        b = np.minimum((phi * r[:, None] / p.arc_bin_m).astype(np.int64), n_bins - 1)
        k, m = np.nonzero(on)
        held = np.zeros((len(r), n_bins), dtype=np.int64)
        np.add.at(held, (k, b[k, m]), 1)
        bins = (held >= p.arc_bin_points).sum(axis=1)
        return np.asarray(bins + on.sum(axis=1) / (on.shape[1] + 1.0), dtype=np.float64)

    # Every hypothesis against the evaluation subset at once (the same test as `inliers`).
    d = sh[ev][None, :, :] - centre[:, None, :]
    rho = np.hypot(d[..., 0], d[..., 1])
    facing = np.einsum("kij,ij->ki", d, view2[ev]) / np.maximum(rho, 1e-9)
    on = (np.abs(rho - radius[:, None]) <= p.tol_m) & (facing >= cos_max)
    score = arc_score(d, on, radius)
    best: tuple[float, F64, float] | None = None
    for start in np.argsort(-score, kind="stable")[: p.refine_starts]:
        refined = refine(centre[start], float(radius[start]))
        if refined is None:
            continue
        c, r = refined
        if not plausible(c[None], np.array([r]))[0]:
            continue
        held = float(arc_score((sh - c)[None], inliers(c, r, p.tol_m)[None], np.array([r]))[0])
        if best is None or held > best[0]:
            best = (held, c, r)
    if best is None:
        return None
    _, c, r = best
    # Within the layer band, as the strip's points are counted.
    count = int(inliers(c, r, band_m).sum())
    if count < p.min_gain * strip_points:
        return None
    # The axis line: cross coordinate c[0] along e, height c[1] above the strip.
    axis_point = c[0] * e + (c[1] - strip.d) * n
    return CylinderFit(CylinderSurface.facing_camera(axis_point, a, r), count)


def cylinder_layer(
    frame: RGBDFrame,
    surface: CylinderSurface,
    band_m: float,
    params: CylinderParams | None = None,
) -> TopLayer:
    """The frame's points within `band_m` of the cylinder on its camera-facing side."""
    p = params or CylinderParams()
    intr = frame.intrinsics
    z = frame.depth_m.astype(np.float32)
    a_u = ((np.arange(intr.width) - intr.cx) / intr.fx).astype(np.float32)
    b_v = ((np.arange(intr.height) - intr.cy) / intr.fy).astype(np.float32)
    ax = surface.axis.astype(np.float32)
    c = surface.axis_point.astype(np.float32)
    with np.errstate(invalid="ignore"):
        x = z * a_u[None, :] - c[0]
        y = z * b_v[:, None] - c[1]
        w = z - c[2]
        t = x * ax[0] + y * ax[1] + w * ax[2]
        x -= t * ax[0]
        y -= t * ax[1]
        w -= t * ax[2]
        rho = np.sqrt(x * x + y * y + w * w)
        # Facing: the outward normal (x, y, w) / rho against the ray back to the camera.
        ray_norm = np.sqrt(a_u[None, :] ** 2 + b_v[:, None] ** 2 + 1.0)
        facing = -(x * a_u[None, :] + y * b_v[:, None] + w) / (rho * ray_norm)
        mask = (
            frame.valid
            & (np.abs(rho - np.float32(surface.radius_m)) <= np.float32(band_m))
            & (facing >= np.float32(np.cos(np.deg2rad(p.max_obliquity_deg))))
        )
    points, idx = frame.points(mask)
    if len(points):
        t_mid = float(np.median((points - surface.axis_point) @ surface.axis))
        apex = surface.axis_point + t_mid * surface.axis + surface.radius_m * surface.e0
        plane = surface.tangent_plane(apex)
    else:
        plane = surface.tangent_plane(surface.axis_point + surface.radius_m * surface.e0)
    return TopLayer(frame, plane, mask, points, idx, "cylinder", surface=surface)


def more_crossings(n_curved: int, n_flat: int, params: CylinderParams | None = None) -> bool:
    """Whether the cylinder's crossings clearly outnumber the strip's."""
    p = params or CylinderParams()
    return n_curved >= n_flat + max(p.min_more_crossings, int(np.ceil(p.min_gain_frac * n_flat)))


def refit_through_crossings(
    surface: CylinderSurface,
    crossings_cam: list[F64],
    mid_offset_m: float,
    params: CylinderParams | None = None,
) -> CylinderSurface | None:
    """The cylinder refitted through the detected crossings (on the mid-surface, where the
    detector put them), moved back out to the visible bar surfaces by the layer's mid
    offset. The cloud fit mixes the hoops' and the longitudinal bars' surfaces (a bar
    diameter apart) and mixed pixels at the bars' edges, which bends it (up to 10-30 % in
    radius on a small or sparse cage); the crossings are a bar's measured mid-points. None
    with fewer than 4 crossings, under 10 cm of arc between them (no curvature to fit) or
    a refit radius out of range, more than 35 % off the cloud fit, or read less precisely
    than `refit_max_radius_se` (`_radius_se`)."""
    p = params or CylinderParams()
    if len(crossings_cam) < 4:
        return None
    pts = np.asarray(crossings_cam, dtype=np.float64) - surface.axis_point
    xy = np.column_stack([pts @ surface.e0, pts @ surface.e1])
    angles = np.arctan2(xy[:, 1], xy[:, 0])
    if np.ptp(angles) * surface.radius_m < 0.1:
        return None
    start = _kasa(xy)
    if start is None:
        return None
    c, r_mid = _geometric(xy, *start)
    centre = surface.axis_point + c[0] * surface.e0 + c[1] * surface.e1
    axis = surface.axis
    # A tilted axis spreads the crossings across the circle, and the fixed-axis fit's
    # radius reads imprecise: the free fit is tried first, and checks its own radius.
    free = _free_axis_fit(np.asarray(crossings_cam, dtype=np.float64), surface, centre, r_mid, p)
    if free is not None:
        centre, axis, r_mid = free
    elif _radius_se(xy, c, r_mid, p.refit_noise_floor_m) > p.refit_max_radius_se * r_mid:
        return None
    r_vis = r_mid - mid_offset_m
    if not p.min_radius_m <= r_vis <= p.max_radius_m:
        return None
    if abs(r_vis - surface.radius_m) > 0.35 * surface.radius_m:
        return None
    return CylinderSurface.facing_camera(centre, axis, r_vis)


def _axis_residuals(points: F64, x: F64, centre: F64, axis: F64, e0: F64, e1: F64) -> F64:
    """The distances of `points` (N, 3) from the cylinder `x` = (c0, c1, t0, t1, r) less
    its radius: its axis through `centre` + c0 `e0` + c1 `e1`, along `axis` + t0 `e0` +
    t1 `e1` (normalised); `e0`, `e1` unit and perpendicular to `axis` and each other."""
    a = axis + x[2] * e0 + x[3] * e1
    a = a / np.linalg.norm(a)
    q = points - (centre + x[0] * e0 + x[1] * e1)
    radial = q - np.outer(q @ a, a)
    return np.asarray(np.linalg.norm(radial, axis=1) - x[4], dtype=np.float64)


def _free_axis_fit(
    points: F64,
    surface: CylinderSurface,
    centre: F64,
    radius_m: float,
    p: CylinderParams,
    iterations: int = 8,
) -> tuple[F64, F64, float] | None:
    """The cylinder through `points` (N, 3: crossings) with its axis's direction free
    too: Gauss-Newton (a numerical Jacobian in five parameters, about `surface`'s axis
    and across it in its `e0`, `e1`) from the fixed-axis circle fit (axis through
    `centre` along `surface.axis`, `radius_m`). Its axis point, unit direction
    and radius; None where the points do not read the direction to
    `refit_max_axis_se_deg` (crossings on one hoop, or a few close together along the
    axis), it turns more than `refit_max_axis_turn_deg`, or it does not fit better."""
    if len(points) < 6:
        return None
    axis, e0, e1 = surface.axis, surface.e0, surface.e1
    x = np.array([0.0, 0.0, 0.0, 0.0, radius_m])
    res = _axis_residuals(points, x, centre, axis, e0, e1)
    start_cost = float(res @ res)
    h = 1e-6
    J = np.zeros((len(points), 5))
    for _ in range(iterations):
        for k in range(5):
            dx = np.zeros(5)
            dx[k] = h
            J[:, k] = (_axis_residuals(points, x + dx, centre, axis, e0, e1) - res) / h
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        x = x + step
        res = _axis_residuals(points, x, centre, axis, e0, e1)
        if np.abs(step).max() < 1e-7:
            break
    normal = J.T @ J
    dof = len(points) - 5
    if dof <= 0 or not np.all(np.isfinite(x)) or np.linalg.cond(normal) > 1e12:
        return None
    sigma = max(float(np.sqrt((res @ res) / dof)), p.refit_noise_floor_m)
    cov = sigma**2 * np.linalg.inv(normal)
    # t0, t1 are the axis's tangent offsets: their standard errors are its angle's (rad).
    axis_se_deg = float(np.degrees(np.sqrt(max(cov[2, 2], cov[3, 3]))))
    turn_deg = float(np.degrees(np.arctan(np.hypot(x[2], x[3]))))
    if (
        axis_se_deg > p.refit_max_axis_se_deg
        or turn_deg > p.refit_max_axis_turn_deg
        or float(res @ res) >= start_cost
        or np.sqrt(cov[4, 4]) > p.refit_max_radius_se * x[4]
    ):
        return None
    a = axis + x[2] * e0 + x[3] * e1
    return centre + x[0] * e0 + x[1] * e1, a / np.linalg.norm(a), float(x[4])
