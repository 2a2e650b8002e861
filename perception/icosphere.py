"""Icosphere viewpoints and look-at rotations for pose hypotheses (paper 000 §3.3.1).

FoundationPose samples camera viewpoints on an icosphere around the object (subdivision 1:
42 vertices) and adds in-plane rotations about each viewing axis. The vertices here are
the standard golden-ratio icosahedron (the one trimesh builds), each subdivision adding
the normalised edge midpoints, so the vertex set matches what FoundationPose samples.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from rebar_common.errors import InputError


def icosphere_vertices(subdivisions: int = 1) -> npt.NDArray[np.float64]:
    """Unit vertices of an icosphere: 12 at 0, 42 at 1, 162 at 2 subdivisions."""
    if not 0 <= subdivisions <= 4:
        raise InputError(f"icosphere subdivisions={subdivisions}: expected 0..4")
    g = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            [-1, g, 0],
            [1, g, 0],
            [-1, -g, 0],
            [1, -g, 0],
            [0, -1, g],
            [0, 1, g],
            [0, -1, -g],
            [0, 1, -g],
            [g, 0, -1],
            [g, 0, 1],
            [-g, 0, -1],
            [-g, 0, 1],
        ],
        dtype=np.float64,
    )
    # The icosahedron's faces are exactly the triples of mutually adjacent vertices (edge 2).
    dist = np.linalg.norm(v[:, None] - v[None], axis=2)
    adj = np.isclose(dist, 2.0)
    faces = [
        f
        for f in itertools.combinations(range(12), 3)
        if adj[f[0], f[1]] and adj[f[1], f[2]] and adj[f[0], f[2]]
    ]
    verts = [p / np.linalg.norm(p) for p in v]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int, cache: dict[tuple[int, int], int] = cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    return np.asarray(verts, dtype=np.float64)


def look_at_rotations(
    viewpoints: npt.NDArray[np.float64], up: npt.ArrayLike = (0.0, 0.0, 1.0)
) -> npt.NDArray[np.float64]:
    """obj_R_cam (n, 3, 3) of OpenCV cameras at unit `viewpoints` (object frame) looking at
    the object origin, built like FoundationPose: x = up x z, y = z x x.

    Where the viewing axis is parallel to `up` the cross product vanishes and x falls back
    to the object x axis (FoundationPose does the same).
    """
    eps = np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3)
    z = -eps / np.linalg.norm(eps, axis=1, keepdims=True)
    x = np.cross(np.asarray(up, dtype=np.float64)[None], z)
    norm = np.linalg.norm(x, axis=1)
    degenerate = norm < 1e-9
    x[degenerate] = (1.0, 0.0, 0.0)
    # Re-orthogonalise the fallback against z so the frame stays a rotation.
    x -= np.einsum("ij,ij->i", x, z)[:, None] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def inplane_rotation(angles_rad: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotations (n, 3, 3) about the camera z (optical) axis by `angles_rad`."""
    a = np.atleast_1d(np.asarray(angles_rad, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def upright_inplane_rad(obj_R_cam: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Per view, 0 or pi: the in-plane turn about the optical axis that makes the object
    +z axis point up in the image (negative image y) rather than down.

    This is paper 000's quadrant rule in general form. Which octants need the half turn
    depends only on the look-at convention: with FoundationPose's construction and
    up = object +y it gives exactly the paper's table (octants I, II, VII, VIII: range
    around 0; III-VI: around 180 deg, i.e. the sign of eps_y * eps_z); with up = object
    +z, ψ = 0 renders every octant upside down, so every view needs the half turn.
    """
    R = np.asarray(obj_R_cam, dtype=np.float64).reshape(-1, 3, 3)
    # Image-y component of object +z: row 2 of obj_R_cam is object z in camera axes.
    z_img_y = R[:, 2, 1]
    return np.where(z_img_y > 0.0, np.pi, 0.0)
