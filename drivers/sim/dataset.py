"""Write simulated datasets in the BOP layout (see perception.bop for the files)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from drivers.sim.noise import DepthNoise
from drivers.sim.presets import GroupScenes, preset_groups
from drivers.sim.render import SimFrame, render
from perception import bop
from perception.camera_presets import camera_preset
from perception.frames import depth_to_mm_uint16
from perception.models import ObjectModel
from rebar_common.se3 import inv

#: Depth PNG units: 0.1 mm per count (BOP depth_scale), so sub-millimetre noise survives
#: and 6.5 m still fits in 16 bits.
DEPTH_SCALE_MM = 0.1


@dataclass(frozen=True)
class GenerateReport:
    out_dir: str
    preset: str
    seed: int
    images: int
    scenes: int
    objects: int
    render_ms_median: float
    seconds_total: float


class _ObjectRegistry:
    """obj_id per model key, in order of first appearance (deterministic for a seed)."""

    def __init__(self) -> None:
        self.ids: dict[str, int] = {}
        self.models: dict[int, ObjectModel] = {}

    def obj_id(self, key: str, model: ObjectModel) -> int:
        if key not in self.ids:
            self.ids[key] = len(self.ids) + 1
            self.models[self.ids[key]] = model
        return self.ids[key]


def _plane_json(n: np.ndarray, d: float) -> dict[str, object]:
    return {"n": [float(x) for x in n], "d": float(d)}


def generate_dataset(
    preset: str,
    frames: int,
    seed: int,
    out_dir: str | Path,
    camera: str = "d435",
    noise: DepthNoise | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> GenerateReport:
    """Render `frames` frames per scene group of `preset` into a BOP dataset at `out_dir`."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    intr = camera_preset(camera)
    groups = preset_groups(preset, frames, rng)
    registry = _ObjectRegistry()
    total = sum(len(g.frames) for g in groups)
    done = 0
    render_ms: list[float] = []
    for group in groups:
        scene_dir = out / bop.SPLIT / f"{group.scene_id:06d}"
        cams: dict[str, object] = {}
        gts: dict[str, object] = {}
        infos: dict[str, object] = {}
        planes: dict[str, object] = {}
        instances: dict[str, object] = {}
        scenes = GroupScenes(group, intr)
        for im_id, fs in enumerate(group.frames):
            scene = scenes.scene_for(fs)
            t0 = time.perf_counter()
            frame = render(
                scene,
                fs.world_T_cam,
                intr,
                rng,
                noise=noise,
                lighting=fs.lighting,
                stamp_s=float(im_id),
            )
            render_ms.append((time.perf_counter() - t0) * 1000.0)
            key = str(im_id)
            cam_T_world = inv(fs.world_T_cam)
            cams[key] = {
                "cam_K": [float(v) for v in intr.K.reshape(-1)],
                "depth_scale": DEPTH_SCALE_MM,
                "cam_R_w2c": [float(v) for v in cam_T_world[:3, :3].reshape(-1)],
                "cam_t_w2c": [float(v) * 1000.0 for v in cam_T_world[:3, 3]],
            }
            gt_list, info_list = [], []
            for gt_index, tg in enumerate(frame.targets):
                target = scene.targets[tg.target_index]
                obj_id = registry.obj_id(target.key, target.model)
                gt_list.append({"obj_id": obj_id, **bop.pose_to_bop(tg.cam_T_obj)})
                info_list.append(
                    {
                        "bbox_obj": list(tg.bbox_obj_xywh),
                        "bbox_visib": list(tg.bbox_visib_xywh),
                        # BOP: the whole silhouette, the part outside the image too
                        # (bbox_obj likewise); px_count_in_image is ours.
                        "px_count_all": tg.px_count_all,
                        "px_count_in_image": tg.px_count_in_image,
                        "px_count_valid": tg.px_count_valid,
                        "px_count_visib": tg.px_count_visib,
                        "visib_fract": tg.bop_visib_fract,
                        "center_px": [tg.center_px[0], tg.center_px[1]],
                        "row": tg.row,
                        "col": tg.col,
                        "target_index": tg.target_index,
                    }
                )
                bop.write_png(
                    scene_dir / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png",
                    tg.mask_visib.astype(np.uint8) * 255,
                )
            gts[key] = gt_list
            infos[key] = info_list
            planes[key] = {name: _plane_json(n, d) for name, (n, d) in frame.planes_cam.items()}
            instances[key] = [
                {"id": i + 1, "name": m.name, "kind": m.kind, "layer": m.layer}
                for i, m in enumerate(scene.meshes)
            ]
            _write_images(scene_dir, im_id, frame)
            done += 1
            if progress is not None:
                progress(done, total)
        bop.write_json(scene_dir / "scene_camera.json", cams)
        bop.write_json(scene_dir / "scene_gt.json", gts)
        bop.write_json(scene_dir / "scene_gt_info.json", infos)
        bop.write_json(scene_dir / "scene_planes.json", planes)
        bop.write_json(scene_dir / "scene_instances.json", instances)
    models_info = {}
    for obj_id, model in registry.models.items():
        bop.write_ply(
            out / "models" / f"obj_{obj_id:06d}.ply", model.vertices * 1000.0, model.triangles
        )
        models_info[str(obj_id)] = bop.model_info(model)
    bop.write_json(out / "models" / "models_info.json", models_info)
    bop.write_json(
        out / "dataset_info.json",
        {
            "generator": "rebar-cell sim",
            "preset": preset,
            "frames_per_group": frames,
            "seed": seed,
            "camera": camera,
            "depth_scale_mm": DEPTH_SCALE_MM,
            "split": bop.SPLIT,
            "groups": {str(g.scene_id): g.group for g in groups},
            "objects": {str(v): k for k, v in registry.ids.items()},
            "noise": asdict(noise if noise is not None else DepthNoise()),
        },
    )
    return GenerateReport(
        str(out),
        preset,
        seed,
        total,
        len(groups),
        len(registry.models),
        float(np.median(render_ms)),
        time.perf_counter() - t_start,
    )


def _write_images(scene_dir: Path, im_id: int, frame: SimFrame) -> None:
    bop.write_png(scene_dir / "rgb" / f"{im_id:06d}.png", frame.rgbd.color)
    bop.write_png(
        scene_dir / "depth" / f"{im_id:06d}.png",
        depth_to_mm_uint16(frame.rgbd.depth_m, DEPTH_SCALE_MM),
    )
    inst = (frame.instance_ids + 1).astype(np.uint16)
    bop.write_png(scene_dir / "instance" / f"{im_id:06d}.png", inst)
