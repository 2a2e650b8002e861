"""Render a simulated scene into an RGB-D frame with ground truth.

Depth, normals and per-pixel instance ids come from Open3D's CPU `RaycastingScene`;
colour is Blinn-Phong shading of procedural materials under a random key light plus a
camera-side fill; depth noise follows `drivers.sim.noise`. Ground truth is exact: every
target's canonical `cam_T_obj` (paper 000 eq. 7 among the model's symmetries), its visible
mask and fraction, and the front/back layer planes in the camera frame (DESIGN §3:
n.p + d = 0 with n toward the camera).

Over 500 lines on purpose: one render pass (rays, shading, noise, ground truth) over the
same per-frame buffers; splitting it would pass those buffers between modules.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.sim.materials import MATERIALS, surface_texture
from drivers.sim.noise import DepthNoise, apply_depth_noise
from drivers.sim.scene import SimScene, Target, o3d_tensor
from perception.frames import CameraIntrinsics, ImageShape, RGBDFrame
from perception.symmetry import canonical_pose
from rebar_common.se3 import Mat4, inv, normalize


@dataclass(frozen=True)
class Lighting:
    key_dir_w: tuple[float, float, float] = (-0.4, 0.3, 0.85)  # toward the light, in W
    key_intensity: float = 0.8
    fill_intensity: float = 0.35  # light at the camera (a headlamp / site floodlight)
    ambient: float = 0.25
    rgb_noise_sigma: float = 2.0  # sensor noise in 8-bit levels

    @staticmethod
    def random(rng: np.random.Generator) -> Lighting:
        az = rng.uniform(0, 2 * np.pi)
        el = rng.uniform(np.deg2rad(20), np.deg2rad(80))
        d = (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el)))
        return Lighting(
            d,
            float(rng.uniform(0.4, 1.0)),
            float(rng.uniform(0.15, 0.5)),
            float(rng.uniform(0.15, 0.35)),
            float(rng.uniform(1.0, 4.0)),
        )


@dataclass(frozen=True)
class TargetGT:
    """Ground truth of one target in one frame."""

    target_index: int
    key: str
    cam_T_obj: Mat4  # canonical among the model's symmetries
    center_px: tuple[float, float]  # projection of the object origin
    visib_pixels: npt.NDArray[np.intp]  # flat indices of the visible target pixels
    shape: ImageShape
    # As BOP's calc_gt_info: the whole silhouette if nothing occluded it, including the part
    # outside the image (cast on an enlarged canvas), and its unclipped box.
    px_count_all: int
    px_count_in_image: int  # the part of that silhouette inside the image
    px_count_visib: int
    px_count_valid: int  # visible pixels with valid (noisy) depth
    bbox_visib_xywh: tuple[int, int, int, int]  # inside the image
    bbox_obj_xywh: tuple[int, int, int, int]  # may extend past the image border
    row: int
    col: int

    @property
    def mask_visib(self) -> npt.NDArray[np.bool_]:
        """(height, width) mask of the visible target pixels."""
        m = np.zeros(self.shape.height * self.shape.width, dtype=bool)
        m[self.visib_pixels] = True
        return m.reshape(self.shape)

    @property
    def visib_fract(self) -> float:
        """Visible share of the target's unoccluded pixels *inside the image* (what the
        benches and training labels count with; the border is handled by their own margins)."""
        return self.px_count_visib / self.px_count_in_image if self.px_count_in_image else 0.0

    @property
    def bop_visib_fract(self) -> float:
        """BOP's visib_fract: visible pixels over the whole silhouette, the part cut off by
        the image border included (what scene_gt_info.json holds)."""
        return self.px_count_visib / self.px_count_all if self.px_count_all else 0.0


@dataclass(frozen=True)
class SimFrame:
    rgbd: RGBDFrame
    depth_true_m: npt.NDArray[np.float32]  # ideal depth, 0 where nothing was hit
    instance_ids: npt.NDArray[np.int32]  # (height, width) mesh index, -1 where nothing was hit
    world_T_cam: Mat4
    targets: list[TargetGT]
    planes_cam: dict[str, tuple[npt.NDArray[np.float64], float]]  # layer -> (n, d)


def plane_in_camera(
    cam_T_world: Mat4, n_w: npt.NDArray[np.float64], p_w: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], float]:
    n = cam_T_world[:3, :3] @ n_w
    p = cam_T_world[:3, :3] @ p_w + cam_T_world[:3, 3]
    d = -float(n @ p)
    if d < 0:  # orient toward the camera: the camera origin is on the positive side
        n, d = -n, -d
    return n, d


class _BarTable:
    """All cage bar axes as one array, so tube normals are computed for every bar pixel at
    once. Axis samples are uniform in the along-bar coordinate, so lookup is arithmetic."""

    def __init__(self, scene: SimScene) -> None:
        n = len(scene.meshes)
        bars = [m.bar for m in scene.meshes]
        first = next((b for b in bars if b is not None), None)
        self.is_bar = np.array([b is not None for b in bars], dtype=bool)
        # A cylindrical cage's normals are computed in its flat frame and turned back.
        self.wrap = None if scene.cage is None else scene.cage.wrap
        if first is None:
            return
        n_pts = len(first.axis_points_c)
        self.axes = np.zeros((n, n_pts, 3), dtype=np.float32)
        self.along = np.zeros(n, dtype=np.int64)
        self.s0 = np.zeros(n, dtype=np.float32)
        self.ds = np.ones(n, dtype=np.float32)
        for i, b in enumerate(bars):
            if b is None:
                continue
            k = 0 if b.orientation == "horizontal" else 1
            axis = b.axis_points_c if self.wrap is None else self.wrap.to_flat(b.axis_points_c)
            self.axes[i] = axis
            self.along[i] = k
            self.s0[i] = axis[0, k]
            self.ds[i] = (axis[-1, k] - axis[0, k]) / (n_pts - 1)
        self.n_pts = n_pts

    def normals(
        self,
        cage_T_pts: Mat4,
        out_R_cage: npt.NDArray[np.float64],
        mesh: npt.NDArray[np.int32],
        pts: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        """Analytic tube normals of bar pixels: `pts` in some frame F with `cage_T_pts`
        mapping F to the cage frame; normals returned rotated by `out_R_cage`."""
        R = cage_T_pts[:3, :3].astype(np.float32)
        p_c = pts @ R.T + cage_T_pts[:3, 3].astype(np.float32)
        if self.wrap is not None:
            p_c = self.wrap.to_flat(p_c).astype(np.float32)
        flat_axes = self.axes.reshape(-1, 3)
        nrm = np.empty_like(p_c)
        # Horizontal and vertical bars apart, so the along-bar coordinate is a plain column.
        for k in (0, 1):
            sel = np.flatnonzero(self.along[mesh] == k)
            if len(sel) == 0:
                continue
            m = mesh[sel]
            p = p_c[sel]
            f = np.clip((p[:, k] - self.s0[m]) / self.ds[m], 0.0, self.n_pts - 1.001)
            i0 = f.astype(np.int64)
            w = (f - i0)[:, None]
            row = m.astype(np.int64) * self.n_pts + i0
            q = (
                np.take(flat_axes, row, axis=0) * (1.0 - w)
                + np.take(flat_axes, row + 1, axis=0) * w
            )
            d = p - q
            d[:, k] = 0.0  # bars are nearly straight: drop the along-axis part
            nrm[sel] = d
        nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None], np.float32(1e-9))
        if self.wrap is not None:  # flat directions turned with the surface (about cage y)
            phi = p_c[:, 0] / np.float32(self.wrap.radius_m)
            c, s = np.cos(phi), np.sin(phi)
            nx, nz = nrm[:, 0].copy(), nrm[:, 2].copy()
            nrm[:, 0] = c * nx + s * nz
            nrm[:, 2] = -s * nx + c * nz
        out: npt.NDArray[np.float32] = (nrm @ out_R_cage.T.astype(np.float32)).astype(np.float32)
        return out


COLOUR_MODES = ("rgb", "amplitude", "none")

_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-render")

_RAY_CACHE: dict[CameraIntrinsics, tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]] = {}


def _camera_rays(intr: CameraIntrinsics) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Per-pixel camera-frame ray directions with z = 1 and their unit-length versions."""
    if intr not in _RAY_CACHE:
        d = intr.ray_directions().reshape(-1, 3)
        _RAY_CACHE.clear()  # one camera at a time in practice; keep memory bounded
        _RAY_CACHE[intr] = (d, (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32))
    return _RAY_CACHE[intr]


def _bbox(flat_idx: npt.NDArray[np.intp], width: int) -> tuple[int, int, int, int]:
    if len(flat_idx) == 0:
        return (-1, -1, -1, -1)
    ys, xs = np.divmod(flat_idx, width)
    return (
        int(xs.min()),
        int(ys.min()),
        int(xs.max() - xs.min() + 1),
        int(ys.max() - ys.min() + 1),
    )


class _HitsByMesh:
    """Hits on target meshes grouped by mesh, so a target gathers its pixels quickly."""

    def __init__(
        self,
        pixel_idx: npt.NDArray[np.intp],
        mesh: npt.NDArray[np.int32],
        pts_w: npt.NDArray[np.floating[Any]],
        is_target_mesh: npt.NDArray[np.bool_],
        width: int,
    ) -> None:
        keep = np.flatnonzero(is_target_mesh[mesh])
        order = keep[np.argsort(mesh[keep], kind="stable")]
        self.pixel_idx = pixel_idx[order]
        self.v, self.u = np.divmod(self.pixel_idx, width)
        # `pts_w` is either per hit (same length as pixel_idx) or per pixel of the image.
        self.pts_w = pts_w[order] if len(pts_w) == len(pixel_idx) else pts_w[self.pixel_idx]
        self.bounds = np.searchsorted(mesh[order], np.arange(len(is_target_mesh) + 1))

    def target_pixels(self, target: Target, box: tuple[int, int, int, int]) -> npt.NDArray[np.intp]:
        """Flat pixel indices of the hits on the target's meshes within the model crop;
        `box` (x0, y0, x1, y1) bounds where they can project."""
        parts = [np.arange(self.bounds[i], self.bounds[i + 1]) for i in target.mesh_indices]
        sel = np.concatenate(parts)
        x0, y0, x1, y1 = box
        u, v = self.u[sel], self.v[sel]
        sel = sel[(u >= x0) & (u < x1) & (v >= y0) & (v < y1)]
        if target.crop_half_m is not None and len(sel):
            obj_T_world = inv(target.world_T_obj).astype(np.float32)
            p = self.pts_w[sel] @ obj_T_world[:3, :3].T + obj_T_world[:3, 3]
            inside = (np.abs(p[:, 0]) <= target.crop_half_m) & (
                np.abs(p[:, 1]) <= target.crop_half_m
            )
            sel = sel[inside]
        return np.sort(self.pixel_idx[sel])


class _OutsideCanvas:
    """Target pixels outside the image, on a canvas enlarged by the largest candidate
    margin (bop_toolkit's calc_gt_info renders on a 3x canvas for the same purpose): rays
    through the out-of-image pixels of each candidate's box, cast against the target-only
    scene, so px_count_all and bbox_obj count the part of the object the border cuts off."""

    def __init__(
        self,
        scene: SimScene,
        cam_T_world: Mat4,
        intr: CameraIntrinsics,
        cands: list[tuple[int, Target, tuple[float, float], float]],
        origin_w: npt.NDArray[np.float32],
        is_target_mesh: npt.NDArray[np.bool_],
    ) -> None:
        self.w, self.h = intr.width, intr.height
        self.pad = int(np.ceil(max(m for *_, m in cands))) + 3
        self.cw = self.w + 2 * self.pad
        ch = self.h + 2 * self.pad
        mark = np.zeros((ch, self.cw), dtype=bool)
        for _, _, (u, v), m in cands:
            x0, y0, x1, y1 = self._box(u, v, m)
            mark[y0:y1, x0:x1] = True
        mark[self.pad : self.pad + self.h, self.pad : self.pad + self.w] = False
        idx = np.flatnonzero(mark)
        if len(idx):
            ys, xs = np.divmod(idx, self.cw)
            d_c = np.stack(
                [
                    (xs - self.pad - intr.cx) / intr.fx,
                    (ys - self.pad - intr.cy) / intr.fy,
                    np.ones(len(idx)),
                ],
                axis=1,
            ).astype(np.float32)
            rays = np.empty((len(idx), 6), dtype=np.float32)
            rays[:, :3] = origin_w
            rays[:, 3:] = d_c @ inv(cam_T_world)[:3, :3].T.astype(np.float32)
            fh = scene.front_raycaster.cast_rays(o3d_tensor(rays), nthreads=0)
            ft = fh["t_hit"].numpy()
            fg = fh["geometry_ids"].numpy()
            fhit = np.isfinite(ft) & (fg < len(scene.meshes))
            pts = rays[fhit, :3] + ft[fhit, None] * rays[fhit, 3:]
            idx, mesh = idx[fhit], fg[fhit].astype(np.int32)
        else:
            pts, mesh = np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
        self.hits = _HitsByMesh(idx, mesh, pts, is_target_mesh, self.cw)

    def _box(self, u: float, v: float, m: float) -> tuple[int, int, int, int]:
        """The candidate's box (x0, y0, x1, y1) in canvas pixels, as the in-image box."""
        p = self.pad
        return (
            max(0, int(np.floor(u - m - 2)) + p),
            max(0, int(np.floor(v - m - 2)) + p),
            min(self.cw, int(u + m + 3) + p),
            min(self.h + 2 * p, int(v + m + 3) + p),
        )

    def target_pixels(self, target: Target, u: float, v: float, m: float) -> npt.NDArray[np.intp]:
        """Canvas flat indices of the target's pixels outside the image."""
        return self.hits.target_pixels(target, self._box(u, v, m))

    def bbox(
        self, in_image: npt.NDArray[np.intp], outside: npt.NDArray[np.intp]
    ) -> tuple[int, int, int, int]:
        """Unclipped box (image pixel coordinates) of the in-image and outside pixels."""
        ys, xs = np.divmod(in_image, self.w)
        flat = np.concatenate([(ys + self.pad) * self.cw + xs + self.pad, outside])
        x, y, w, h = _bbox(flat, self.cw)
        return (x - self.pad, y - self.pad, w, h) if w > 0 else (x, y, w, h)


def render(
    scene: SimScene,
    world_T_cam: Mat4,
    intrinsics: CameraIntrinsics,
    rng: np.random.Generator,
    noise: DepthNoise | None = None,
    lighting: Lighting | None = None,
    stamp_s: float = 0.0,
    with_gt: bool = True,
    colour: str = "rgb",
) -> SimFrame:
    """One RGB-D frame of `scene` from an OpenCV camera at `world_T_cam`.

    `colour`: "rgb" (shaded colour), or for a depth-only (time-of-flight) camera
    "amplitude" (the active-IR amplitude as a grey image in all three channels) or "none"
    (zeros). The amplitude is albedo * texture * cos i / z^2 (the camera is the light);
    it also feeds the amplitude effects of the depth noise when `noise` has them."""
    if colour not in COLOUR_MODES:
        raise ValueError(f"colour {colour!r}: expected one of {', '.join(COLOUR_MODES)}")
    noise = noise if noise is not None else DepthNoise()
    lighting = lighting if lighting is not None else Lighting()
    shape = ImageShape(intrinsics.height, intrinsics.width)
    n_px = shape.height * shape.width
    n_mesh = len(scene.meshes)
    R = world_T_cam[:3, :3].astype(np.float32)
    origin = world_T_cam[:3, 3].astype(np.float32)
    dirs_c, unit_c = _camera_rays(intrinsics)
    dirs_w = dirs_c @ R.T  # z = 1 in the camera frame, so t_hit is the z-depth
    rays = np.empty((n_px, 6), dtype=np.float32)
    rays[:, 3:] = dirs_w
    rays[:, :3] = origin
    hits = scene.raycaster.cast_rays(o3d_tensor(rays), nthreads=0)
    t = hits["t_hit"].numpy()
    gid = hits["geometry_ids"].numpy()
    hit = np.isfinite(t) & (gid < n_mesh)
    # Whole-image arrays: most pixels hit something, so masking beats gathering. Pixels
    # that hit nothing use the extra table row `n_mesh` ("sky").
    mesh = np.where(hit, gid, n_mesh).astype(np.int32)
    depth_true = np.where(hit, t, np.float32(0.0)).astype(np.float32)
    # World points: float32 is ample (2.4e-7 relative is < 1 um at site distances).
    pts_w = dirs_w * depth_true[:, None]
    pts_w += origin
    normals_c = hits["primitive_normals"].numpy() @ R  # world -> camera: R^T n, row form n R
    table = _BarTable(scene)
    on_bar = np.flatnonzero(np.append(table.is_bar, False)[mesh])
    cam_T_world = inv(world_T_cam)
    if len(on_bar):
        cage_T_world = inv(scene.world_T_cage)
        cam_R_cage = (cam_T_world @ scene.world_T_cage)[:3, :3]
        normals_c[on_bar] = table.normals(cage_T_world, cam_R_cage, mesh[on_bar], pts_w[on_bar])
    facing = np.einsum("ij,ij->i", normals_c, unit_c)
    flip = facing > 0
    normals_c[flip] *= -1.0  # toward the camera
    cos_inc = np.abs(facing)

    # The depth noise runs in a worker thread while this thread shades the colour image
    # (numpy and OpenCV release the GIL on large arrays); it draws from its own generator,
    # seeded from `rng`, so results stay deterministic.
    noise_rng = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))
    metal_t = np.array([*[MATERIALS[m.material].metal for m in scene.meshes], False], dtype=bool)
    bar_d = np.array(
        [
            *[
                m.bar.diameter_m
                if m.bar is not None
                else (scene.spec.tabletop_bar_d_m if m.kind == "object" else 1.0)
                for m in scene.meshes
            ],
            1.0,
        ],
        dtype=np.float32,
    )
    width_px = np.float32(intrinsics.fx) * bar_d[mesh] / np.maximum(depth_true, np.float32(1e-3))
    depth_true = depth_true.reshape(shape)
    mesh_idx = np.where(hit, mesh, -1).astype(np.int32)
    hit_idx = np.flatnonzero(hit)
    mats = [MATERIALS[m.material] for m in scene.meshes]
    amplitude = None
    if colour != "rgb" or noise.needs_amplitude:
        grey_t = np.array([*[float(np.mean(m.albedo_rgb)) for m in mats], 0.0], dtype=np.float32)
        amp_t = np.array([*[m.texture_amplitude for m in mats], 0.0], dtype=np.float32)
        scale_t = np.array([*[m.texture_scale_m for m in mats], 1.0], dtype=np.float32)
        tex = 1.0 + amp_t[mesh] * surface_texture(pts_w, scale_t[mesh], scene.spec.texture_seed)
        z = np.maximum(depth_true.reshape(-1), np.float32(0.05))
        amplitude = np.where(hit, grey_t[mesh] * tex * cos_inc / (z * z), 0.0).astype(np.float32)

    def noise_and_truth() -> tuple[npt.NDArray[np.float32], list[TargetGT]]:
        depth = apply_depth_noise(
            depth_true,
            metal_t[mesh].reshape(shape),
            width_px.reshape(shape),
            cos_inc.reshape(shape),
            noise,
            noise_rng,
            None if amplitude is None else amplitude.reshape(shape),
        )
        if not with_gt:
            return depth, []
        return depth, _ground_truth(
            scene, cam_T_world, intrinsics, rays, mesh_idx, pts_w, hit_idx, depth_true, depth
        )

    # Depth noise and ground truth run in a worker thread while this thread shades the
    # colour image (numpy, OpenCV and Open3D release the GIL on large arrays).
    depth_job = _POOL.submit(noise_and_truth)

    def finish(color_u8: npt.NDArray[np.uint8]) -> SimFrame:
        return _finish(
            scene,
            world_T_cam,
            cam_T_world,
            intrinsics,
            stamp_s,
            noise.min_range_m,
            color_u8,
            depth_job,
            depth_true,
            mesh_idx,
            shape,
        )

    if colour != "rgb":
        if colour == "amplitude" and amplitude is not None:
            grey = np.float32(255.0) * np.sqrt(np.clip(amplitude, 0.0, 1.0))
            grey += np.float32(lighting.rgb_noise_sigma) * rng.standard_normal(
                n_px, dtype=np.float32
            )
            g8 = np.clip(grey, 0, 255).astype(np.uint8).reshape(shape.height, shape.width)
            color_u8 = np.repeat(g8[:, :, None], 3, axis=2)
        else:
            color_u8 = np.zeros((shape.height, shape.width, 3), dtype=np.uint8)
        return finish(color_u8)

    # Shading with per-pixel material parameters looked up by mesh.

    def table_of(values: list[float], sky: float) -> npt.NDArray[np.float32]:
        return np.array([*values, sky], dtype=np.float32)

    amp_t = table_of([m.texture_amplitude for m in mats], 0.0)
    scale_t = table_of([m.texture_scale_m for m in mats], 1.0)
    spec_t = table_of([m.specular for m in mats], 0.0)
    shin_t = table_of([m.shininess for m in mats], 1.0)
    albedo_t = np.array([*[m.albedo_rgb for m in mats], (0.08, 0.09, 0.11)], dtype=np.float32)
    # The texture is fixed to world positions, so it follows the surface as the camera moves.
    tex = 1.0 + amp_t[mesh] * surface_texture(pts_w, scale_t[mesh], scene.spec.texture_seed)
    key_c = (R.T @ normalize(np.asarray(lighting.key_dir_w)).astype(np.float32)).astype(np.float32)
    diff_key = np.clip(normals_c @ key_c, 0.0, None)
    half = key_c[None] - unit_c
    half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
    shin = shin_t[mesh]
    spec = np.clip(np.einsum("ij,ij->i", normals_c, half), 1e-6, None) ** shin
    gloss = spec_t[mesh] * (
        lighting.key_intensity * spec + lighting.fill_intensity * cos_inc ** (2.0 * shin)
    )
    shade = np.where(
        hit,
        lighting.ambient + lighting.key_intensity * diff_key + lighting.fill_intensity * cos_inc,
        1.0,
    )
    lum = np.float32(255.0) * (tex * shade)
    # Luma sensor noise: one draw per pixel shared by the three channels.
    offset = np.float32(255.0) * gloss + np.float32(lighting.rgb_noise_sigma) * rng.standard_normal(
        n_px, dtype=np.float32
    )
    # Per channel: three 1-D gathers are cheaper than one (N, 3) gather.
    color = np.empty((n_px, 3), dtype=np.float32)
    for ch in range(3):
        np.multiply(albedo_t[:, ch][mesh], lum, out=color[:, ch])
        color[:, ch] += offset
    color_u8 = np.clip(color, 0, 255).astype(np.uint8).reshape(shape.height, shape.width, 3)
    return finish(color_u8)


def _finish(
    scene: SimScene,
    world_T_cam: Mat4,
    cam_T_world: Mat4,
    intrinsics: CameraIntrinsics,
    stamp_s: float,
    min_range_m: float,
    color_u8: npt.NDArray[np.uint8],
    depth_job: Any,
    depth_true: npt.NDArray[np.float32],
    mesh_idx: npt.NDArray[np.int32],
    shape: ImageShape,
) -> SimFrame:
    depth, targets = depth_job.result()
    frame = RGBDFrame(
        color=color_u8,
        depth_m=depth,
        intrinsics=intrinsics,
        stamp_s=stamp_s,
        min_range_m=min_range_m,
    )
    planes = {
        name: plane_in_camera(cam_T_world, n_w, p_w)
        for name, (n_w, p_w) in scene.planes_world().items()
    }
    return SimFrame(frame, depth_true, mesh_idx.reshape(shape), world_T_cam, targets, planes)


def _ground_truth(
    scene: SimScene,
    cam_T_world: Mat4,
    intr: CameraIntrinsics,
    rays: npt.NDArray[np.float32],
    mesh_idx: npt.NDArray[np.int32],
    pts_w: npt.NDArray[np.floating[Any]],
    hit_idx: npt.NDArray[np.intp],
    depth_true: npt.NDArray[np.float32],
    depth: npt.NDArray[np.float32],
) -> list[TargetGT]:
    shape = ImageShape(intr.height, intr.width)
    # Candidate targets: origin in front of the camera and projecting near the image.
    cands = []
    wrap = None if scene.cage is None else scene.cage.wrap
    for i, tg in enumerate(scene.targets):
        p = cam_T_world[:3, :3] @ tg.world_T_obj[:3, 3] + cam_T_world[:3, 3]
        if p[2] <= 0.05:
            continue
        # On a cylindrical cage the crossings of the far side face away from the camera:
        # seen through the gaps from inside, they are not the tying layer.
        if wrap is not None and float(cam_T_world[:3, :3] @ tg.world_T_obj[:3, 2] @ p) >= 0.0:
            continue
        u, v = intr.project(p[None])[0]
        # The crop is a square of half size crop_half: its corners reach sqrt(2) times that.
        margin = intr.fx * 1.5 * (tg.crop_half_m or tg.model.diameter_m) / p[2]
        if -margin <= u <= intr.width + margin and -margin <= v <= intr.height + margin:
            cands.append((i, tg, (float(u), float(v)), margin))
    if not cands:
        return []
    # Unoccluded target pixels. A ray whose first hit is a target mesh sees the same hit in
    # a target-only scene; only rays that hit something else in front of the target layer
    # (a board, a box) can hide target pixels, so just those are cast again against the
    # target-only scene (same geometry ids).
    roi = np.zeros(shape, dtype=bool)
    boxes = []
    for _, _, (u, v), m in cands:
        x0, x1 = int(max(0, u - m - 2)), int(min(shape.width, u + m + 3))
        y0, y1 = int(max(0, v - m - 2)), int(min(shape.height, v + m + 3))
        roi[y0:y1, x0:x1] = True
        boxes.append((x0, y0, x1, y1))
    target_meshes = np.zeros(len(scene.meshes) + 1, dtype=bool)
    target_meshes[[i for tg in scene.targets for i in tg.mesh_indices]] = True
    flat_mesh = mesh_idx.reshape(-1)
    n_w, p_w = scene.planes_world()["front"]
    dirs = rays[:, 3:]
    denom = dirs @ n_w.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = ((p_w - rays[0, :3]).astype(np.float32) @ n_w.astype(np.float32)) / denom
    reach = max(float(tg.crop_half_m or tg.model.diameter_m) for tg in scene.targets)
    if wrap is not None:  # the sides of a cylinder lie up to its radius behind the front
        reach += wrap.radius_m
    depth_flat = depth_true.reshape(-1)
    occluder = (flat_mesh >= 0) & ~target_meshes[flat_mesh] & (depth_flat < t_plane + reach)
    recast = np.flatnonzero(roi.reshape(-1) & occluder)
    if len(recast):
        fh = scene.front_raycaster.cast_rays(o3d_tensor(rays[recast]), nthreads=0)
        ft = fh["t_hit"].numpy()
        fg = fh["geometry_ids"].numpy()
        fhit = np.isfinite(ft) & (fg < len(scene.meshes))
        r_idx = recast[fhit]
        r_mesh = fg[fhit].astype(np.int32)
        r_pts = rays[r_idx, :3] + ft[fhit, None] * rays[r_idx, 3:]
    else:
        r_idx = np.zeros(0, dtype=np.intp)
        r_mesh = np.zeros(0, dtype=np.int32)
        r_pts = np.zeros((0, 3), dtype=np.float32)
    visible = _HitsByMesh(hit_idx, mesh_idx[hit_idx], pts_w, target_meshes[:-1], shape.width)
    hidden = _HitsByMesh(r_idx, r_mesh, r_pts, target_meshes[:-1], shape.width)
    canvas = _OutsideCanvas(scene, cam_T_world, intr, cands, rays[0, :3], target_meshes[:-1])
    out = []
    valid_flat = depth.reshape(-1) > 0
    for (i, tg, (u, v), margin), box in zip(cands, boxes, strict=True):
        vis = visible.target_pixels(tg, box)
        occluded = hidden.target_pixels(tg, box)  # disjoint from vis: recast rays hit no target
        if len(vis) + len(occluded) == 0:
            continue
        full = np.concatenate([vis, occluded])
        outside = canvas.target_pixels(tg, u, v, margin)
        cam_T_obj, _ = canonical_pose(cam_T_world @ tg.world_T_obj, tg.model.symmetries)
        out.append(
            TargetGT(
                target_index=i,
                key=tg.key,
                cam_T_obj=cam_T_obj,
                center_px=(u, v),
                visib_pixels=vis,
                shape=shape,
                px_count_all=len(full) + len(outside),
                px_count_in_image=len(full),
                px_count_visib=len(vis),
                px_count_valid=int(valid_flat[vis].sum()),
                bbox_visib_xywh=_bbox(vis, shape.width),
                bbox_obj_xywh=canvas.bbox(full, outside),
                row=tg.row,
                col=tg.col,
            )
        )
    return out


def scene_render_fn(
    scene: SimScene,
    intrinsics: CameraIntrinsics,
    rng: np.random.Generator,
    noise: DepthNoise | None = None,
    lighting: Lighting | None = None,
) -> Callable[[Mat4, float], RGBDFrame]:
    """A `render_fn(world_T_cam, stamp_s) -> RGBDFrame` for `SimCamera`: the simulated scene
    from wherever the camera is now, without ground truth (a camera does not know it)."""

    def render_fn(world_T_cam: Mat4, stamp_s: float) -> RGBDFrame:
        return render(
            scene,
            world_T_cam,
            intrinsics,
            rng,
            noise=noise,
            lighting=lighting,
            stamp_s=stamp_s,
            with_gt=False,
        ).rgbd

    return render_fn
