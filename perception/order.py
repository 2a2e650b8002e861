"""S-shaped (boustrophedon) tying order of the detected intersections (paper 000 §3.2.1).

- `pixel`: the paper's rule: centres whose image y differs by < 50 px form a row; odd rows
  (1st, 3rd, ...) by ascending x, even rows by descending x.
- `plane` (default): the same on layer-plane coordinates in metres (u along image x, v up),
  rows split where consecutive v differ by more than half the bar spacing, so inclined or
  rotated grids still form true rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from perception.frames import CameraIntrinsics
from perception.planes import Plane
from perception.surfaces import Surface
from rebar_common.errors import InputError

OrderMethod = Literal["plane", "pixel"]


@dataclass(frozen=True)
class Ordering:
    order: list[int]  # indices into the input, in tying order
    rows: list[list[int]]  # indices per row, each in tying order
    path_length: float  # in metres for "plane", pixels for "pixel"
    unit: str


def _rows(key_across: npt.NDArray[np.float64], gap: float) -> list[list[int]]:
    """Group indices whose sorted `key_across` values are within `gap` of the previous one."""
    idx = np.argsort(key_across, kind="stable")
    rows: list[list[int]] = []
    last = None
    for i in idx:
        if last is None or key_across[i] - last >= gap:
            rows.append([])
        rows[-1].append(int(i))
        last = key_across[i]
    return rows


def _snake(rows: list[list[int]], along: npt.NDArray[np.float64]) -> list[list[int]]:
    out = []
    for k, row in enumerate(rows):
        ordered = sorted(row, key=lambda i: along[i])
        out.append(ordered if k % 2 == 0 else ordered[::-1])
    return out


def s_order_pixel(centers_px: npt.ArrayLike, row_threshold_px: float = 50.0) -> Ordering:
    c = np.asarray(centers_px, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(c).all():
        raise InputError("detection centres hold NaN or infinite values")
    rows = _snake(_rows(c[:, 1], row_threshold_px), c[:, 0])
    order = [i for r in rows for i in r]
    return Ordering(order, rows, _path(c[order]), "px")


def plane_coordinates(
    centers_px: npt.ArrayLike, plane: Plane | Surface, intrinsics: CameraIntrinsics
) -> npt.NDArray[np.float64]:
    """(u, v) in metres on the plane of each pixel's ray: u along image x, v image-up; on a
    curved layer's surface, its own (u, v) (a cylinder unrolled)."""
    rays = intrinsics.rays(centers_px)
    if not isinstance(plane, Plane):
        return plane.to_uvh(plane.ray_intersection(rays))[:, :2]
    pts = plane.ray_intersection(rays)
    u_axis, v_axis = plane.basis()
    return np.stack([pts @ u_axis, pts @ v_axis], axis=1)


def row_direction(uv: npt.NDArray[np.float64]) -> float:
    """Angle (rad, within +-45 deg of the plane's u axis) of the grid rows: the dominant
    direction of the vectors from each intersection to its nearest neighbours."""
    if len(uv) < 3:
        return 0.0
    d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
    np.fill_diagonal(d, np.inf)
    k = min(4, len(uv) - 1)
    nn = np.argsort(d, axis=1)[:, :k]
    vec = uv[nn] - uv[:, None]
    ang = np.degrees(np.arctan2(vec[..., 1], vec[..., 0])).reshape(-1) % 180.0
    # Fold to [-45, 45) around the u axis: rows and columns both land there, 90 deg apart,
    # so the half-range that holds the row direction is the one near 0.
    folded = (ang + 45.0) % 90.0 - 45.0
    hist, edges = np.histogram(folded, bins=45, range=(-45.0, 45.0))
    peak = int(
        np.argmax(np.convolve(np.r_[hist[-1:], hist, hist[:1]], [1, 2, 1], mode="same")[1:-1])
    )
    centre = 0.5 * (edges[peak] + edges[peak + 1])
    near = np.abs(((folded - centre) + 45.0) % 90.0 - 45.0) < 4.0
    return float(np.deg2rad(np.median(folded[near]) if near.any() else centre))


def s_order_plane(
    centers_px: npt.ArrayLike,
    plane: Plane | Surface,
    intrinsics: CameraIntrinsics,
    spacing_m: float | None = None,
) -> Ordering:
    uv = plane_coordinates(centers_px, plane, intrinsics)
    if not np.isfinite(uv).all():
        raise InputError("a detection's ray does not meet the layer plane")
    # Rotate into the grid's own axes so rotated grids still form true rows.
    th = row_direction(uv)
    c, s_ = np.cos(th), np.sin(th)
    uv = uv @ np.array([[c, -s_], [s_, c]])
    gap = 0.5 * spacing_m if spacing_m else 0.05
    # Rows from the top of the image: descending v.
    rows = _snake(_rows(-uv[:, 1], gap), uv[:, 0])
    order = [i for r in rows for i in r]
    return Ordering(order, rows, _path(uv[order]), "m")


def _path(points: npt.NDArray[np.float64]) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0


def boustrophedon_from_grid(rows: npt.ArrayLike, cols: npt.ArrayLike) -> list[int]:
    """Reference S-order of items with integer grid indices (rows from the top, columns
    from the left): the ground-truth order for benchmarks."""
    r = np.asarray(rows)
    c = np.asarray(cols)
    out: list[int] = []
    for k, row in enumerate(sorted(set(r.tolist()))):
        members = [int(i) for i in np.flatnonzero(r == row)]
        members.sort(key=lambda i: c[i])
        out += members if k % 2 == 0 else members[::-1]
    return out
