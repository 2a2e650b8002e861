"""Plane and 2-D geometry of SC-RANSAC (paper 004 eq. 3-6), one set and batched.

One set at a time (the reference loop): `frame_2d` (least-squares plane frame), `hull_area`
(Qhull) and `orthogonality_score` (S_ort). Batched over many inlier sets (`sc_ransac`):
`triple_planes` (the hypotheses), `batched_frames` (least-squares planes from batched
scatter matrices with closed-form 3x3 eigenvectors) and `compact_hull_areas` /
`batched_hull_areas` (an Akl-Toussaint octagon filter, then simultaneous removal of reflex
vertices). Both paths compute the same quantities up to floating-point rounding; see
`perception.docking.sc_ransac` for the choices they share.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.spatial import ConvexHull, QhullError

from perception.frames import CameraIntrinsics

F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

#: Paper 004 §2.2.2: K of the K-NN graph of S_ort.
DEFAULT_K_NEIGHBOURS = 4
ORT_BIN_DEG = 5.0
ORT_MIN_SEPARATION_DEG = 30.0


def triple_planes(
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


def frame_2d(pts: F64) -> tuple[F64, float, bool]:
    """2-D coordinates of points in their least-squares plane, that plane's distance from
    the camera centre, and whether the points span a plane at all (not collinear)."""
    c = pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts - c, full_matrices=False)
    spans = len(pts) >= 3 and s[1] > 1e-9
    n, basis = _canonical_basis(vt[2], c)
    q = (pts - c) @ basis[0].T
    return q, abs(float(n[0] @ c)), bool(spans)


def hull_area(q: F64) -> float:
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


def batched_frames(
    p: F64, masks: Mask
) -> tuple[F64, F64, Mask, npt.NDArray[np.intp], npt.NDArray[np.intp], F64]:
    """The least-squares plane of every row of `masks` (S, n), as `frame_2d` computes it one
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
    # lam_mid is the second singular value squared of the centred points (frame_2d's test).
    spans = (m >= 3) & (np.sqrt(np.maximum(lam_mid, 0.0)) > 1e-9)
    row, col = np.nonzero(masks)
    # Project every point on every basis in one product, then keep the members.
    proj = (basis.reshape(-1, 3) @ p.T).reshape(len(c), 2, len(p))
    origin = np.einsum("sjk,sk->sj", basis, c)
    q = np.stack([proj[row, 0, col], proj[row, 1, col]], axis=1) - origin[row]
    return c, dist, spans, row, col, q


def compact_hull_areas(q: F64, row: npt.NDArray[np.intp], counts: npt.NDArray[np.intp]) -> F64:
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
            area[sel] = batched_hull_areas(q[idx], member)
    return area


_OCTAGON_DIRS = np.stack(
    [np.cos(np.arange(8) * np.pi / 4.0), np.sin(np.arange(8) * np.pi / 4.0)], axis=1
)


def batched_hull_areas(q: F64, member: Mask) -> F64:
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
