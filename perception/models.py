"""Procedural object models: a triangle mesh, its discrete symmetries and its diameter.

The rebar intersection is two crossing cylinders (the bar along object x and the bar
along object y), cropped to a few bar diameters around the crossing; its frame follows
DESIGN §3: origin at the midpoint of the common perpendicular of the two bar axes, z
toward the front (camera side). The bar on top (toward +z) is the front bar. The shapes of
paper 000 Table 2 (cube, square pyramid, cylinder, cone) stand on their base at z = 0 with
z up (toward the camera looking down on the board).

Continuous symmetries (cylinder, cone) are listed in `symmetries_continuous` (BOP style)
and also discretised into `symmetries` at `CONTINUOUS_STEP_DEG`, which is what pose
estimation and symmetric metrics consume.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from rebar_common.errors import InputError
from rebar_common.se3 import axis_angle, make_T, rot_z

CONTINUOUS_STEP_DEG = 10.0


@dataclass(frozen=True)
class ObjectModel:
    """A rigid object model in metres.

    vertices (n, 3) float64, triangles (m, 3) int32, symmetries (k, 4, 4) object-frame
    transforms with the identity first, diameter_m the largest vertex-to-vertex distance.
    """

    name: str
    vertices: npt.NDArray[np.float64]
    triangles: npt.NDArray[np.int32]
    symmetries: npt.NDArray[np.float64]
    symmetries_continuous: tuple[dict[str, list[float]], ...] = ()
    params: dict[str, float | str | bool] = field(default_factory=dict)
    diameter_m: float = field(init=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        t = np.asarray(self.triangles, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise InputError(
                f"model {self.name!r}: vertices have shape {v.shape}, expected (n>=3, 3)"
            )
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or t.min() < 0 or t.max() >= len(v):
            raise InputError(f"model {self.name!r}: triangles are malformed (shape {t.shape})")
        s = np.asarray(self.symmetries, dtype=np.float64).reshape(-1, 4, 4)
        if len(s) == 0 or not np.allclose(s[0], np.eye(4)):
            raise InputError(f"model {self.name!r}: symmetries must start with the identity")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        object.__setattr__(self, "symmetries", s)
        object.__setattr__(self, "diameter_m", _diameter(v))

    def sample_points(self, n: int, rng: np.random.Generator) -> npt.NDArray[np.float64]:
        """`n` points uniformly on the surface (area-weighted)."""
        tri = self.vertices[self.triangles]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        pick = rng.choice(len(tri), size=n, p=area / area.sum())
        r1 = np.sqrt(rng.random(n))
        r2 = rng.random(n)
        a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
        pts = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
        return np.asarray(pts, dtype=np.float64)

    @property
    def extent_m(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.vertices.max(axis=0) - self.vertices.min(axis=0), dtype=np.float64)


def _diameter(v: npt.NDArray[np.float64]) -> float:
    # Hull-free exact diameter on a subsample is enough for models of a few thousand vertices.
    pts = v if len(v) <= 4000 else v[np.linspace(0, len(v) - 1, 4000).astype(int)]
    best = 0.0
    for start in range(0, len(pts), 512):
        d = np.linalg.norm(pts[start : start + 512, None, :] - pts[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best


def cylinder_mesh(
    radius_m: float, p0: npt.ArrayLike, p1: npt.ArrayLike, segments: int = 16, capped: bool = True
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """A closed cylinder between the axis points p0 and p1."""
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    axis = b - a
    length = float(np.linalg.norm(axis))
    w = axis / length
    u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = radius_m * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    verts = np.vstack([a + ring, b + ring, a[None], b[None]])
    tris = []
    n = segments
    for i in range(n):
        j = (i + 1) % n
        tris += [[i, j, n + i], [j, n + j, n + i]]
        if capped:
            tris += [[2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return verts, np.asarray(tris, dtype=np.int32)


def _merge(
    parts: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    verts, tris, off = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + off)
        off += len(v)
    return np.vstack(verts), np.vstack(tris).astype(np.int32)


def intersection_symmetries(d_x_m: float, d_y_m: float) -> npt.NDArray[np.float64]:
    """Proper symmetries of two crossing bars: 180 deg about z always; with equal diameters
    also 180 deg about the two in-plane diagonals (front and back bar swap places)."""
    syms = [np.eye(4), make_T(rot_z(np.pi))]
    if abs(d_x_m - d_y_m) < 1e-9:
        syms.append(make_T(axis_angle([1.0, 1.0, 0.0], np.pi)))
        syms.append(make_T(axis_angle([1.0, -1.0, 0.0], np.pi)))
    return np.stack(syms)


def intersection_half_length_m(d_x_m: float, d_y_m: float) -> float:
    """Half length of each bar in the cropped intersection model: 3 bar diameters, >= 25 mm."""
    return max(3.0 * max(d_x_m, d_y_m), 0.025)


def intersection_model(
    d_x_m: float, d_y_m: float, x_front: bool = True, segments: int = 24
) -> ObjectModel:
    """Two crossing bars: diameter `d_x_m` along object x, `d_y_m` along object y.

    `x_front`: the x bar lies in front (toward +z, the camera side).
    """
    if not (0.0 < d_x_m < 0.1 and 0.0 < d_y_m < 0.1):
        raise InputError(f"bar diameters ({d_x_m}, {d_y_m}) m: expected each in (0, 0.1)")
    # The bars touch, so their axes are r_x + r_y apart; the origin sits halfway.
    h = (d_x_m + d_y_m) / 4.0
    zx, zy = (h, -h) if x_front else (-h, h)
    L = intersection_half_length_m(d_x_m, d_y_m)
    bar_x = cylinder_mesh(d_x_m / 2.0, [-L, 0.0, zx], [L, 0.0, zx], segments)
    bar_y = cylinder_mesh(d_y_m / 2.0, [0.0, -L, zy], [0.0, L, zy], segments)
    v, t = _merge([bar_x, bar_y])
    return ObjectModel(
        name="intersection",
        vertices=v,
        triangles=t,
        symmetries=intersection_symmetries(d_x_m, d_y_m),
        params={"d_x_m": d_x_m, "d_y_m": d_y_m, "x_front": x_front, "half_length_m": L},
    )


def _continuous_z(step_deg: float, with_flip: bool) -> npt.NDArray[np.float64]:
    angles = np.deg2rad(np.arange(0.0, 360.0, step_deg))
    syms = [make_T(rot_z(a)) for a in angles]
    if with_flip:
        syms += [make_T(rot_z(a) @ axis_angle([1.0, 0.0, 0.0], np.pi)) for a in angles]
    return np.stack(syms)


def cube_model(edge_m: float = 0.05) -> ObjectModel:
    """Cube standing on its face at z = 0: the 24 rotations of the cube group about its centre."""
    e = edge_m / 2.0
    corners = np.array(list(itertools.product([-e, e], repeat=3)))
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, c, d in faces:
        tris += [[a, b, c], [a, c, d]]
    v = corners + np.array([0.0, 0.0, e])
    centre = np.array([0.0, 0.0, e])
    syms = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product([-1.0, 1.0], repeat=3):
            R = np.zeros((3, 3))
            for i, j in enumerate(perm):
                R[i, j] = signs[i]
            if np.linalg.det(R) > 0:
                syms.append(make_T(R, centre - R @ centre))
    syms.sort(key=lambda s: (not np.allclose(s, np.eye(4)),))
    return ObjectModel(
        "cube", v, np.asarray(tris, dtype=np.int32), np.stack(syms), params={"edge_m": edge_m}
    )


def pyramid_model(base_m: float = 0.06, height_m: float = 0.05) -> ObjectModel:
    """Square pyramid on its base at z = 0: 4 rotations about z."""
    b = base_m / 2.0
    v = np.array([[-b, -b, 0.0], [b, -b, 0.0], [b, b, 0.0], [-b, b, 0.0], [0.0, 0.0, height_m]])
    tris = [[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
    syms = np.stack([make_T(rot_z(k * np.pi / 2)) for k in range(4)])
    return ObjectModel(
        "pyramid",
        v,
        np.asarray(tris, dtype=np.int32),
        syms,
        params={"base_m": base_m, "height_m": height_m},
    )


def cylinder_model(
    radius_m: float = 0.025, height_m: float = 0.06, segments: int = 48
) -> ObjectModel:
    """Upright cylinder: continuous about z, plus the end-for-end flip about its centre."""
    v, t = cylinder_mesh(radius_m, [0.0, 0.0, 0.0], [0.0, 0.0, height_m], segments)
    centre = np.array([0.0, 0.0, height_m / 2.0])
    syms = _continuous_z(CONTINUOUS_STEP_DEG, with_flip=True)
    syms[:, :3, 3] = centre - np.einsum("kij,j->ki", syms[:, :3, :3], centre)
    return ObjectModel(
        "cylinder",
        v,
        t,
        syms,
        symmetries_continuous=({"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]},),
        params={"radius_m": radius_m, "height_m": height_m},
    )


def cone_model(radius_m: float = 0.03, height_m: float = 0.06, segments: int = 48) -> ObjectModel:
    """Upright cone on its base: continuous about z only."""
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius_m * np.cos(ang), radius_m * np.sin(ang), np.zeros_like(ang)], axis=1)
    v = np.vstack([ring, [[0.0, 0.0, 0.0]], [[0.0, 0.0, height_m]]])
    n = segments
    tris = []
    for i in range(n):
        j = (i + 1) % n
        tris += [[n, j, i], [i, j, n + 1]]
    return ObjectModel(
        "cone",
        v,
        np.asarray(tris, dtype=np.int32),
        _continuous_z(CONTINUOUS_STEP_DEG, with_flip=False),
        symmetries_continuous=({"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]},),
        params={"radius_m": radius_m, "height_m": height_m},
    )


SHAPE_BUILDERS: dict[str, Callable[[], ObjectModel]] = {
    "cube": cube_model,
    "pyramid": pyramid_model,
    "cylinder": cylinder_model,
    "cone": cone_model,
}
