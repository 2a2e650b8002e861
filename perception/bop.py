"""Datasets on disk in the BOP layout, read and written by the project.

Layout (https://bop.felk.cvut.cz format, one split `test`):

    DIR/dataset_info.json               our metadata: preset, seed, camera, generator
    DIR/models/models_info.json         per obj_id: diameter, min/size, symmetries_discrete
    DIR/models/obj_000001.ply           meshes in millimetres
    DIR/test/000000/scene_camera.json   per im_id: cam_K, depth_scale, cam_R_w2c, cam_t_w2c
    DIR/test/000000/scene_gt.json       per im_id: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
    DIR/test/000000/scene_gt_info.json  per im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract, ...}]
    DIR/test/000000/scene_planes.json   per im_id: {"front": {"n", "d"}, "back": {...}} (metres)
    DIR/test/000000/rgb/000000.png      colour
    DIR/test/000000/depth/000000.png    uint16, depth_mm = value * depth_scale
    DIR/test/000000/mask_visib/000000_000000.png  per GT instance
    DIR/test/000000/instance/000000.png uint16 per-pixel mesh id + 1 (0 = nothing), ours

Millimetres exist only in these files; everything returned is in metres (DESIGN §3).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from perception.frames import CameraIntrinsics, ImageShape, RGBDFrame, depth_from_mm
from perception.models import ObjectModel
from perception.planes import Plane
from rebar_common.errors import DatasetError

SPLIT = "test"


def write_json(path: Path, data: Any) -> None:
    """Deterministic JSON (sorted keys, fixed float formatting via json) for same-seed, same-bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n", encoding="utf-8")


def read_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"missing dataset file {str(path)!r}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"dataset file {str(path)!r} is not valid JSON: {err}") from None


def write_png(path: Path, image: npt.NDArray[Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = image[:, :, ::-1] if image.ndim == 3 else image  # RGB -> OpenCV's BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise DatasetError(f"could not write image {str(path)!r}")


def read_png(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> npt.NDArray[Any]:
    if not path.is_file():
        raise DatasetError(f"missing image {str(path)!r}")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"image {str(path)!r} could not be decoded")
    if img.ndim == 3:
        img = np.ascontiguousarray(img[:, :, ::-1])
    return img


def pose_to_bop(cam_T_obj: npt.NDArray[np.float64]) -> dict[str, list[float]]:
    return {
        "cam_R_m2c": [float(v) for v in cam_T_obj[:3, :3].reshape(-1)],
        "cam_t_m2c": [float(v) * 1000.0 for v in cam_T_obj[:3, 3]],
    }


def pose_from_bop(rec: dict[str, Any]) -> npt.NDArray[np.float64]:
    try:
        R = np.asarray(rec["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(rec["cam_t_m2c"], dtype=np.float64).reshape(3) / 1000.0
    except (KeyError, ValueError) as err:
        raise DatasetError(f"malformed pose record {rec!r}: {err}") from None
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def write_ply(
    path: Path, vertices_mm: npt.NDArray[np.float64], triangles: npt.NDArray[np.int32]
) -> None:
    """ASCII PLY: tiny for procedural models, readable by every tool, byte-deterministic."""
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(vertices_mm)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(triangles)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines += [f"{v[0]:.6f} {v[1]:.6f} {v[2]:.6f}" for v in vertices_mm]
    lines += [f"3 {t[0]} {t[1]} {t[2]}" for t in triangles]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


def read_ply(path: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """Read an ASCII or binary PLY triangle mesh (vertices as stored, i.e. mm for BOP)."""
    if not path.is_file():
        raise DatasetError(f"missing model {str(path)!r}")
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))  # type: ignore[arg-type]
    v = np.asarray(mesh.vertices, dtype=np.float64)
    t = np.asarray(mesh.triangles, dtype=np.int32)
    if len(v) == 0 or len(t) == 0:
        raise DatasetError(f"model {str(path)!r} has no vertices or no triangles")
    return v, t


def model_info(model: ObjectModel) -> dict[str, Any]:
    v_mm = model.vertices * 1000.0
    lo, hi = v_mm.min(axis=0), v_mm.max(axis=0)
    syms = []
    for s in model.symmetries[1:]:
        m = s.copy()
        m[:3, 3] *= 1000.0
        syms.append([float(x) for x in m.reshape(-1)])
    info: dict[str, Any] = {
        "diameter": model.diameter_m * 1000.0,
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(hi[0] - lo[0]),
        "size_y": float(hi[1] - lo[1]),
        "size_z": float(hi[2] - lo[2]),
        "symmetries_discrete": syms,
        "name": model.name,
        "params": model.params,
    }
    if model.symmetries_continuous:
        info["symmetries_continuous"] = [dict(s) for s in model.symmetries_continuous]
    return info


@dataclass(frozen=True)
class GTInstance:
    """One ground-truth object instance in one image."""

    gt_index: int
    obj_id: int
    cam_T_obj: npt.NDArray[np.float64]
    info: dict[str, Any]

    @property
    def visib_fract(self) -> float:
        return float(self.info.get("visib_fract", 1.0))

    @property
    def center_px(self) -> tuple[float, float] | None:
        c = self.info.get("center_px")
        return (float(c[0]), float(c[1])) if c is not None else None


@dataclass(frozen=True)
class BopImage:
    scene_id: int
    im_id: int
    frame: RGBDFrame
    gt: list[GTInstance]
    planes: dict[str, Plane]
    depth_scale_mm: float


class BopDataset:
    """Reader of a BOP-layout dataset (ours or any other with the same files)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset directory {str(self.root)!r} does not exist")
        self.split_dir = self.root / SPLIT
        if not self.split_dir.is_dir():
            raise DatasetError(f"dataset {str(self.root)!r} has no {SPLIT}/ split folder")
        info_path = self.root / "dataset_info.json"
        self.info: dict[str, Any] = read_json(info_path) if info_path.is_file() else {}
        self._scene_cache: dict[
            int, tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]
        ] = {}

    def scene_ids(self) -> list[int]:
        return sorted(
            int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit()
        )

    def _scene(
        self, scene_id: int
    ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
        if scene_id not in self._scene_cache:
            d = self.split_dir / f"{scene_id:06d}"
            if not d.is_dir():
                raise DatasetError(f"dataset {str(self.root)!r} has no scene {scene_id}")
            cam = read_json(d / "scene_camera.json")
            gt = read_json(d / "scene_gt.json") if (d / "scene_gt.json").is_file() else {}
            gti = (
                read_json(d / "scene_gt_info.json") if (d / "scene_gt_info.json").is_file() else {}
            )
            planes = (
                read_json(d / "scene_planes.json") if (d / "scene_planes.json").is_file() else {}
            )
            self._scene_cache[scene_id] = (cam, gt, gti, planes)
        return self._scene_cache[scene_id]

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(int(k) for k in self._scene(scene_id)[0])

    def __iter__(self):  # type: ignore[no-untyped-def]
        for sid in self.scene_ids():
            for iid in self.image_ids(sid):
                yield self.image(sid, iid)

    def image(self, scene_id: int, im_id: int) -> BopImage:
        cam, gt, gti, planes = self._scene(scene_id)
        key = str(im_id)
        if key not in cam:
            raise DatasetError(f"scene {scene_id} has no image {im_id} in scene_camera.json")
        d = self.split_dir / f"{scene_id:06d}"
        rgb_path = d / "rgb" / f"{im_id:06d}.png"
        if not rgb_path.is_file():
            rgb_path = d / "rgb" / f"{im_id:06d}.jpg"
        color = read_png(rgb_path, cv2.IMREAD_COLOR)
        depth_raw = read_png(d / "depth" / f"{im_id:06d}.png")
        if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
            raise DatasetError(
                f"depth image of scene {scene_id} image {im_id} is not 16-bit single channel"
            )
        c = cam[key]
        scale = float(c.get("depth_scale", 1.0))
        intr = CameraIntrinsics.from_K(c["cam_K"], ImageShape(*depth_raw.shape))
        frame = RGBDFrame(
            color=color,
            depth_m=depth_from_mm(depth_raw, scale),
            intrinsics=intr,
            stamp_s=float(im_id),
            frame_id=f"{scene_id:06d}/{im_id:06d}",
        )
        infos = gti.get(key, [])
        insts = [
            GTInstance(
                i, int(rec["obj_id"]), pose_from_bop(rec), infos[i] if i < len(infos) else {}
            )
            for i, rec in enumerate(gt.get(key, []))
        ]
        pl = {name: Plane.make(p["n"], float(p["d"])) for name, p in planes.get(key, {}).items()}
        return BopImage(scene_id, im_id, frame, insts, pl, scale)

    def mask_visib(self, scene_id: int, im_id: int, gt_index: int) -> npt.NDArray[np.bool_]:
        p = self.split_dir / f"{scene_id:06d}" / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png"
        return read_png(p) > 0

    def models_info(self) -> dict[int, dict[str, Any]]:
        raw = read_json(self.root / "models" / "models_info.json")
        return {int(k): v for k, v in raw.items()}

    def model(self, obj_id: int) -> ObjectModel:
        info = self.models_info().get(obj_id)
        if info is None:
            raise DatasetError(f"dataset {str(self.root)!r} has no model obj_id={obj_id}")
        v_mm, tris = read_ply(self.root / "models" / f"obj_{obj_id:06d}.ply")
        syms = [np.eye(4)]
        for s in info.get("symmetries_discrete", []):
            m = np.asarray(s, dtype=np.float64).reshape(4, 4)
            m[:3, 3] /= 1000.0
            syms.append(m)
        return ObjectModel(
            name=str(info.get("name", f"obj_{obj_id:06d}")),
            vertices=v_mm / 1000.0,
            triangles=tris,
            symmetries=np.stack(syms),
            symmetries_continuous=tuple(info.get("symmetries_continuous", [])),
            params=dict(info.get("params", {})),
        )
