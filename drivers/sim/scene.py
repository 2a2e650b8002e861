"""Simulated worlds: a rebar cage on site, or a tabletop turntable scene, as ray-castable meshes.

World frame W: z up, the ground (or table top) at z = 0. A site scene holds the cage
(drivers.sim.cage), the ground, a wall behind the cage, an optional white board in front of
it and optional clutter boxes. A tabletop scene (paper 000 §4.1.1) holds a 30x30 cm wooden
board with one object on it: a rebar intersection or one of the symmetric shapes.

Every mesh is added to one Open3D `RaycastingScene`; its geometry id indexes `meshes`, which
is how the renderer gets per-pixel instance ids, materials and bar membership.

Occluders (`OccluderSpec`: a plate, a tool-jaw-like box or a pipe) are placed for the
frame's camera like the board, between the camera and the front layer; they are added
after every other mesh and draw nothing from the scene's generator, so scenes without them
are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d

from drivers.sim.cage import Bar, Cage, CageSpec, build_cage
from perception.frames import CameraIntrinsics
from perception.models import (
    SHAPE_BUILDERS,
    ObjectModel,
    cylinder_mesh,
    intersection_half_length_m,
    intersection_model,
)
from rebar_common.se3 import Mat4, make_T, normalize, rot_x, transform_points


def o3d_tensor(array: npt.NDArray[Any]) -> Any:
    """An Open3D tensor sharing the array's data (its stubs reject numpy arrays)."""
    return o3d.core.Tensor(np.ascontiguousarray(array))  # type: ignore[call-overload]


SceneKind = Literal["site", "tabletop"]
CageOrientation = Literal["vertical", "inclined", "horizontal"]
MeshKind = Literal["bar", "ground", "wall", "board", "box", "table_board", "object"]
TABLE_BOARD_SIZE_M = 0.30
TABLE_BOARD_THICKNESS_M = 0.012


@dataclass(frozen=True)
class BoardSpec:
    """A white board between camera and cage, covering `coverage` of the image width."""

    coverage: float = 0.3
    gap_m: float = 0.25  # in front of the front layer, toward the camera
    side: Literal["left", "right"] = "left"


OccluderKind = Literal["plate", "jaw", "pipe"]


@dataclass(frozen=True)
class OccluderSpec:
    """An object between the camera and the cage, placed for the frame's camera.

    Its centre is where the ray through the image point (`u_frac` * width, `v_frac` *
    height) meets the plane `gap_m` in front of the front layer. `plate`: a flat plate
    parallel to the cage, `size_m` = (width, height, thickness), turned by `angle_rad` in
    its plane; `jaw`: a box (a tying tool's jaw) of `size_m` = (width, height, length),
    its length along the viewing ray, reaching toward the cage; `pipe`: a cylinder of
    diameter `size_m[0]` and length `size_m[1]` parallel to the cage, its axis at
    `angle_rad` from the cage x axis.
    """

    kind: OccluderKind
    u_frac: float = 0.5
    v_frac: float = 0.5
    gap_m: float = 0.15
    size_m: tuple[float, float, float] = (0.2, 0.2, 0.01)
    angle_rad: float = 0.0
    material: str = "white_board"


@dataclass(frozen=True)
class SceneSpec:
    kind: SceneKind = "site"
    cage: CageSpec = field(default_factory=CageSpec)
    orientation: CageOrientation = "vertical"
    inclination_rad: float = 0.0  # inclined cages: top leaning away from the robot
    cage_center_height_m: float = 0.95
    wall_gap_m: float = 0.8  # from the back layer to the wall
    wall: bool = True  # a wall behind the cage (not under a slab)
    #: World x of the front layer's centre (a slab: its centre); the robot faces +x.
    cage_distance_m: float = 1.5
    board: BoardSpec | None = None
    n_clutter: int = 0
    bar_material: str = "rusty_steel"
    # Tabletop scenes: which object stands on the board, and the bar diameter if a crossing.
    tabletop_object: str = "intersection"
    tabletop_bar_d_m: float = 0.012
    texture_seed: int = 0
    occluders: tuple[OccluderSpec, ...] = ()


@dataclass(frozen=True)
class SceneMesh:
    name: str
    kind: MeshKind
    material: str
    vertices_w: npt.NDArray[np.float64]
    triangles: npt.NDArray[np.int32]
    bar: Bar | None = None  # cage bars: their axis, for analytic normals and layer labels
    layer: str = ""


@dataclass(frozen=True)
class Target:
    """An object whose pose is ground truth: a front-layer intersection or a tabletop object."""

    key: str  # model key, e.g. "intersection_dx10_dy8_xf" or "cube"
    model: ObjectModel
    world_T_obj: Mat4
    mesh_indices: tuple[int, ...]
    crop_half_m: float | None = None  # intersections: half size of the cropped model
    row: int = -1
    col: int = -1


def intersection_key(d_x_m: float, d_y_m: float, x_front: bool) -> str:
    return (
        f"intersection_dx{round(d_x_m * 1000)}_dy{round(d_y_m * 1000)}_{'xf' if x_front else 'yf'}"
    )


class SimScene:
    """Meshes, ground-truth targets and the ray-casting scene of one simulated world."""

    def __init__(
        self,
        spec: SceneSpec,
        meshes: list[SceneMesh],
        targets: list[Target],
        world_T_cage: Mat4,
        cage: Cage | None,
    ) -> None:
        self.spec = spec
        self.meshes = meshes
        self.targets = targets
        self.world_T_cage = world_T_cage
        self.cage = cage
        self.raycaster = o3d.t.geometry.RaycastingScene()
        for m in meshes:
            self.raycaster.add_triangles(
                o3d_tensor(m.vertices_w.astype(np.float32)),
                o3d_tensor(m.triangles.astype(np.uint32)),
            )
        self.mesh_kind = np.array([m.kind for m in meshes])
        self._front_raycaster: o3d.t.geometry.RaycastingScene | None = None

    @property
    def front_raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """Only the meshes of the targets (front-layer bars or the tabletop object), with
        the same geometry ids as the full scene, to tell visible from occluded target pixels."""
        if self._front_raycaster is None:
            rc = o3d.t.geometry.RaycastingScene()
            keep = {i for t in self.targets for i in t.mesh_indices}
            degenerate = np.zeros((1, 3), dtype=np.uint32)
            far = np.full((3, 3), 1e6, dtype=np.float32)
            for i, m in enumerate(self.meshes):
                if i in keep:
                    rc.add_triangles(
                        o3d_tensor(m.vertices_w.astype(np.float32)),
                        o3d_tensor(m.triangles.astype(np.uint32)),
                    )
                else:  # a placeholder keeps the geometry ids aligned with the full scene
                    rc.add_triangles(o3d_tensor(far), o3d_tensor(degenerate))
            self._front_raycaster = rc
        return self._front_raycaster

    def planes_world(self) -> dict[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]:
        """Front and back layer mid-planes as (unit normal toward the front, point) in W."""
        if self.cage is None:
            n = np.array([0.0, 0.0, 1.0])
            return {"front": (n, np.array([0.0, 0.0, TABLE_BOARD_THICKNESS_M]))}
        R, t = self.world_T_cage[:3, :3], self.world_T_cage[:3, 3]
        n = R[:, 2]
        if self.spec.cage.single_layer:
            return {"front": (n, t.copy())}
        return {"front": (n, t.copy()), "back": (n, t - self.spec.cage.layer_gap_m * n)}


def world_T_cage_for(spec: SceneSpec, distance_x_m: float | None = None) -> Mat4:
    """Pose of the cage in W: the robot stands at the origin facing +x, the cage ahead
    (`spec.cage_distance_m` unless `distance_x_m` is given)."""
    if distance_x_m is None:
        distance_x_m = spec.cage_distance_m
    if spec.orientation == "horizontal":
        R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        return make_T(R, [distance_x_m, 0.0, spec.cage_center_height_m])
    # Vertical: cage x = -y_W (image right for a robot facing +x), y = up, z = -x_W.
    R = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    if spec.orientation == "inclined":
        R = R @ rot_x(-spec.inclination_rad)
    return make_T(R, [distance_x_m, 0.0, spec.cage_center_height_m])


def tube_mesh(
    axis_points: npt.NDArray[np.float64], radius_m: float, segments: int = 12
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """A closed tube of `radius_m` around a polyline (bowed bars)."""
    n = len(axis_points)
    t = np.gradient(axis_points, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[n // 2, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(t, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(t, u)
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = (
        np.cos(ang)[None, :, None] * u[:, None, :] + np.sin(ang)[None, :, None] * v[:, None, :]
    ) * radius_m
    verts = (axis_points[:, None, :] + ring).reshape(-1, 3)
    i = np.arange(n - 1)[:, None] * segments
    j = np.arange(segments)[None, :]
    a, b = i + j, i + (j + 1) % segments
    c, d = a + segments, b + segments
    side = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)]
    )
    caps_v = np.vstack([verts, axis_points[0], axis_points[-1]])
    c0, c1 = len(verts), len(verts) + 1
    jj = np.arange(segments)
    cap0 = np.stack([np.full(segments, c0), (jj + 1) % segments, jj], -1)
    last = (n - 1) * segments
    cap1 = np.stack([np.full(segments, c1), last + jj, last + (jj + 1) % segments], -1)
    return caps_v, np.concatenate([side, cap0, cap1]).astype(np.int32)


def ribbed_tube_mesh(
    axis_points: npt.NDArray[np.float64],
    radius_m: float,
    rib_height_m: float,
    rib_pitch_m: float,
    starts: int = 0,
    phase: float = 0.0,
    segments: int = 16,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """A ribbed bar: `tube_mesh` of the axis resampled every pitch / 6, with the radius
    r(s, a) = r + h * rib(s, a), rib = ((1 + cos(2 pi (s / pitch + starts * a / 2 pi +
    phase))) / 2)^3: ring ribs for `starts` = 0, a helix of `starts` starts otherwise, plus
    two longitudinal ribs (a = 0, pi) of half the height."""
    seg = np.linalg.norm(np.diff(axis_points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / (rib_pitch_m / 6.0))) + 1, len(axis_points))
    s_new = np.linspace(0.0, s[-1], n)
    axis = np.stack([np.interp(s_new, s, axis_points[:, j]) for j in range(3)], axis=1)
    verts, tris = tube_mesh(axis, radius_m, segments)
    ring = verts[: n * segments].reshape(n, segments, 3)
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    wave = (1.0 + np.cos(2 * np.pi * (s_new[:, None] / rib_pitch_m + phase) + starts * ang)) / 2.0
    rib = wave**3 + 0.5 * (np.abs(np.cos(ang)) > 0.97)[None, :]
    scale = (radius_m + rib_height_m * rib) / radius_m
    ring = axis[:, None, :] + (ring - axis[:, None, :]) * scale[..., None]
    verts[: n * segments] = ring.reshape(-1, 3)
    return verts, tris


def _occluder_mesh(
    spec: OccluderSpec,
    world_T_cage: Mat4,
    world_T_cam: Mat4,
    intr: CameraIntrinsics,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """An occluder's mesh in W, placed for the camera (see `OccluderSpec`)."""
    x_c, y_c, n = world_T_cage[:3, 0], world_T_cage[:3, 1], world_T_cage[:3, 2]
    p0 = world_T_cage[:3, 3] + spec.gap_m * n
    u, v = spec.u_frac * intr.width, spec.v_frac * intr.height
    ray = world_T_cam[:3, :3] @ np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])
    o = world_T_cam[:3, 3]
    centre = o + ((p0 - o) @ n) / (ray @ n) * ray
    c, s = np.cos(spec.angle_rad), np.sin(spec.angle_rad)
    a, b = c * x_c + s * y_c, -s * x_c + c * y_c
    if spec.kind == "plate":
        R = np.stack([a, b, n], axis=1)
        return box_mesh(centre, spec.size_m, R)
    if spec.kind == "jaw":
        z = -normalize(ray)  # the box's length along the ray, from the camera side
        x = normalize(np.cross(y_c, z))
        R = np.stack([x, np.cross(z, x), z], axis=1)
        return box_mesh(centre + 0.5 * spec.size_m[2] * z, spec.size_m, R)
    half = 0.5 * spec.size_m[1] * a
    return cylinder_mesh(0.5 * spec.size_m[0], centre - half, centre + half, 24)


def box_mesh(
    center: npt.ArrayLike, size: npt.ArrayLike, R: npt.NDArray[np.float64] | None = None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    c = np.asarray(center, dtype=np.float64)
    s = np.asarray(size, dtype=np.float64) / 2.0
    corners = (
        np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        * s
    )
    if R is not None:
        corners = corners @ R.T
    tris = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ],
        dtype=np.int32,
    )
    return corners + c, tris


def quad_mesh(
    center: npt.ArrayLike, u_half: npt.ArrayLike, v_half: npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (center, u_half, v_half))
    verts = np.array([c - u - v, c + u - v, c + u + v, c - u + v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def _board_in_view(
    spec: BoardSpec,
    plane_n: npt.NDArray[np.float64],
    plane_p: npt.NDArray[np.float64],
    world_T_cam: Mat4,
    intr: CameraIntrinsics,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """A board parallel to the cage whose image covers `coverage` of the width on one side."""
    n = plane_n
    p0 = plane_p + spec.gap_m * n
    w, h = intr.width, intr.height
    u_cut = spec.coverage * w if spec.side == "left" else (1.0 - spec.coverage) * w
    u_out = -0.6 * w if spec.side == "left" else 1.6 * w
    pix = np.array([[u_out, -0.3 * h], [u_cut, -0.3 * h], [u_cut, 1.3 * h], [u_out, 1.3 * h]])
    dirs_c = np.stack(
        [(pix[:, 0] - intr.cx) / intr.fx, (pix[:, 1] - intr.cy) / intr.fy, np.ones(4)], 1
    )
    o = world_T_cam[:3, 3]
    dirs_w = dirs_c @ world_T_cam[:3, :3].T
    s = ((p0 - o) @ n) / (dirs_w @ n)
    corners = o + s[:, None] * dirs_w
    thickness = 0.018
    back = corners - thickness * n
    verts = np.vstack([corners, back])
    tris = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ],
        dtype=np.int32,
    )
    return verts, tris


def build_scene(
    spec: SceneSpec,
    rng: np.random.Generator,
    world_T_cam_hint: Mat4 | None = None,
    intrinsics_hint: CameraIntrinsics | None = None,
) -> SimScene:
    """Build a world from `spec`; a board needs the camera pose it is placed for."""
    if spec.kind == "tabletop":
        return _build_tabletop(spec)
    cage = build_cage(spec.cage, rng)
    world_T_cage = world_T_cage_for(spec)
    meshes: list[SceneMesh] = []
    bar_mesh_index: dict[int, int] = {}
    c_spec = spec.cage
    for bar in cage.bars:
        if c_spec.rib_height_frac > 0:
            v, t = ribbed_tube_mesh(
                bar.axis_points_c,
                bar.diameter_m / 2.0,
                c_spec.rib_height_frac * bar.diameter_m,
                c_spec.rib_pitch_frac * bar.diameter_m,
                c_spec.rib_starts,
                phase=(0.618 * bar.bar_id) % 1.0,
            )
        else:
            v, t = tube_mesh(bar.axis_points_c, bar.diameter_m / 2.0)
        bar_mesh_index[bar.bar_id] = len(meshes)
        meshes.append(
            SceneMesh(
                f"bar{bar.bar_id}",
                "bar",
                spec.bar_material,
                transform_points(world_T_cage, v),
                t,
                bar=bar,
                layer=bar.layer,
            )
        )
    v, t = quad_mesh([0.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0, 15.0, 0.0])
    meshes.append(SceneMesh("ground", "ground", "ground", v, t))
    n_front = world_T_cage[:3, 2]
    if spec.orientation != "horizontal" and spec.wall:
        gap = 0.0 if spec.cage.single_layer else spec.cage.layer_gap_m
        back_p = world_T_cage[:3, 3] - (gap + spec.wall_gap_m) * n_front
        x_c = world_T_cage[:3, 0]
        up = np.cross(n_front, x_c)
        wall_c = back_p + up * (2.5 - back_p[2])
        v, t = quad_mesh(wall_c, 6.0 * x_c, 2.5 * normalize(up))
        meshes.append(SceneMesh("wall", "wall", "concrete", v, t))
    if spec.board is not None:
        if world_T_cam_hint is None or intrinsics_hint is None:
            raise ValueError(
                "a scene with a board needs the camera pose and intrinsics it is placed for"
            )
        v, t = _board_in_view(
            spec.board, n_front, world_T_cage[:3, 3], world_T_cam_hint, intrinsics_hint
        )
        meshes.append(SceneMesh("board", "board", "white_board", v, t))
    for k in range(spec.n_clutter):
        size = rng.uniform([0.2, 0.2, 0.15], [0.5, 0.5, 0.45])
        lateral = rng.uniform(-0.8, 0.8)
        ahead = rng.uniform(0.15, 0.6)
        base_pt = (
            world_T_cage[:3, 3]
            + ahead * np.array([n_front[0], n_front[1], 0.0])
            + lateral * world_T_cage[:3, 0]
        )
        yaw = rng.uniform(0, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        v, t = box_mesh([base_pt[0], base_pt[1], size[2] / 2.0], size, R)
        meshes.append(SceneMesh(f"box{k}", "box", "box", v, t))
    if spec.occluders:
        if world_T_cam_hint is None or intrinsics_hint is None:
            raise ValueError(
                "a scene with occluders needs the camera pose and intrinsics it is placed for"
            )
        for k, occ in enumerate(spec.occluders):
            v, t = _occluder_mesh(occ, world_T_cage, world_T_cam_hint, intrinsics_hint)
            kind: MeshKind = "board" if occ.kind == "plate" else "box"
            meshes.append(SceneMesh(f"{occ.kind}{k}", kind, occ.material, v, t))

    targets: list[Target] = []
    models: dict[str, ObjectModel] = {}
    for ix in cage.intersections:
        key = intersection_key(ix.d_x_m, ix.d_y_m, ix.x_front)
        if key not in models:
            models[key] = intersection_model(ix.d_x_m, ix.d_y_m, ix.x_front)
        targets.append(
            Target(
                key=key,
                model=models[key],
                world_T_obj=world_T_cage @ ix.cage_T_obj,
                mesh_indices=(bar_mesh_index[ix.bar_ids[0]], bar_mesh_index[ix.bar_ids[1]]),
                crop_half_m=intersection_half_length_m(ix.d_x_m, ix.d_y_m),
                row=ix.row,
                col=ix.col,
            )
        )
    return SimScene(spec, meshes, targets, world_T_cage, cage)


def _build_tabletop(spec: SceneSpec) -> SimScene:
    meshes: list[SceneMesh] = []
    v, t = quad_mesh([0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0])
    meshes.append(SceneMesh("table", "ground", "concrete", v, t))
    half = TABLE_BOARD_SIZE_M / 2.0
    v, t = box_mesh(
        [0.0, 0.0, TABLE_BOARD_THICKNESS_M / 2.0], [2 * half, 2 * half, TABLE_BOARD_THICKNESS_M]
    )
    meshes.append(SceneMesh("board", "table_board", "wood", v, t))
    top = TABLE_BOARD_THICKNESS_M
    if spec.tabletop_object == "intersection":
        d = spec.tabletop_bar_d_m
        r = d / 2.0
        L = 0.12
        z_back = top + r
        z_front = z_back + 2 * r
        vb, tb = cylinder_mesh(r, [0.0, -L, z_back], [0.0, L, z_back], 24)
        vf, tf = cylinder_mesh(r, [-L, 0.0, z_front], [L, 0.0, z_front], 24)
        meshes.append(SceneMesh("bar_front", "object", spec.bar_material, vf, tf))
        meshes.append(SceneMesh("bar_back", "object", spec.bar_material, vb, tb))
        model = intersection_model(d, d, x_front=True)
        world_T_obj = make_T(np.eye(3), [0.0, 0.0, 0.5 * (z_back + z_front)])
        target = Target(
            intersection_key(d, d, True),
            model,
            world_T_obj,
            (2, 3),
            crop_half_m=intersection_half_length_m(d, d),
        )
    else:
        if spec.tabletop_object not in SHAPE_BUILDERS:
            raise ValueError(
                f"unknown tabletop object {spec.tabletop_object!r}: expected "
                f"'intersection' or one of {sorted(SHAPE_BUILDERS)}"
            )
        model = SHAPE_BUILDERS[spec.tabletop_object]()
        world_T_obj = make_T(np.eye(3), [0.0, 0.0, top])
        meshes.append(
            SceneMesh(
                model.name,
                "object",
                "plastic",
                transform_points(world_T_obj, model.vertices),
                model.triangles,
            )
        )
        target = Target(model.name, model, world_T_obj, (2,))
    return SimScene(spec, meshes, [target], np.eye(4), None)
