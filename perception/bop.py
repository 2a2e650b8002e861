"""Datasets on disk in the BOP layout, read and written by the project.

Layout (https://bop.felk.cvut.cz format, one split `test`):

    DIR/dataset_info.json               our metadata: preset, seed, camera, generator
    DIR/models/models_info.json         per obj_id: diameter, min/size, symmetries_discrete
    DIR/models/obj_000001.ply           meshes in millimetres
    DIR/test/000000/scene_camera.json   per im_id: cam_K, depth_scale, cam_R_w2c, cam_t_w2c
    DIR/test/000000/scene_gt.json       per im_id: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
    DIR/test/000000/scene_gt_info.json  per im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract, ...}]
                                        (as bop_toolkit's calc_gt_info: px_count_all and
                                        bbox_obj include the part outside the image;
                                        visib_fract = px_count_visib / px_count_all)
    DIR/test/000000/scene_planes.json   per im_id: {"front": {"n", "d"}, "back": {...}} (metres)
    DIR/test/000000/rgb/000000.png      colour
    DIR/test/000000/depth/000000.png    uint16, depth_mm = value * depth_scale
    DIR/test/000000/mask_visib/000000_000000.png  per GT instance
    DIR/test/000000/instance/000000.png uint16 per-pixel mesh id + 1 (0 = nothing), ours

Millimetres exist only in these files; everything returned is in metres (DESIGN §3).

Over 500 lines on purpose: the reader and the writer of the same files stay together, so a
field's meaning (units, BOP's counts) is defined once for both.
"""

from __future__ import annotations

import json
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from perception.frames import (
    CameraIntrinsics,
    DepthPlausibility,
    ImageShape,
    RGBDFrame,
    depth_from_mm,
    depth_plausibility_warnings,
    parse_cam_k,
    parse_depth_scale,
)
from perception.models import ObjectModel
from perception.planes import Plane
from rebar_common.errors import DatasetError, FrameError

SPLIT = "test"

log = logging.getLogger(__name__)

#: Largest image (pixels) the frame loaders decode: 16 MP, i.e. 4096 x 4096. The largest
#: RGB-D streams in use are well below it (D435 1280x720 = 0.9 MP; Zivid 2+ 2448x2048 = 5 MP;
#: Azure Kinect colour 4096x3072 = 12.6 MP), and perception's per-pixel arrays (rays, points,
#: masks) cost ~35 bytes a pixel, so 16 MP bounds one frame at ~0.6 GB where the 64 MP
#: frame that prompted the limit took 2.3 GB. Counted in pixels, not per side, because memory
#: scales with the pixel count.
MAX_IMAGE_PIXELS = 4096 * 4096


class FrameFileError(FrameError, DatasetError):
    """A frame's file (colour or depth image, camera record) is missing, unreadable, too
    large or inconsistent; the message names the file and the field. Both an `InputError`
    (single-frame input) and a `DatasetError` (a frame of a dataset)."""

    code = "bad_frame"


def image_header_shape(path: Path) -> ImageShape | None:
    """(height, width) from a PNG's IHDR or a JPEG's SOF header, without decoding; None
    for another format (or a header too short to tell)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return ImageShape(height=int(h), width=int(w))
            if head[:2] != b"\xff\xd8":
                return None
            f.seek(2)
            while True:  # JPEG markers up to the first start-of-frame
                b = f.read(1)
                while b == b"\xff":
                    b = f.read(1)
                if not b:
                    return None
                marker = b[0]
                if marker in (0x01, *range(0xD0, 0xD8)):  # stand-alone markers
                    continue
                seg = f.read(2)
                if len(seg) < 2:
                    return None
                (length,) = struct.unpack(">H", seg)
                if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                    sof = f.read(5)
                    if len(sof) < 5:
                        return None
                    h, w = struct.unpack(">HH", sof[1:5])
                    return ImageShape(height=int(h), width=int(w))
                f.seek(length - 2, 1)
    except OSError as err:
        raise FrameFileError(f"image {str(path)!r} could not be read: {err}") from None


def read_image(
    path: Path, kind: Literal["colour", "depth"], max_pixels: int = MAX_IMAGE_PIXELS
) -> npt.NDArray[Any]:
    """A colour image (HxWx3 uint8 RGB) or a raw depth image (HxW uint16), with its size
    checked against `max_pixels` from the file header before the whole image is decoded."""
    if not path.is_file():
        raise FrameFileError(f"missing image {str(path)!r} (the {kind} image: no such file)")
    shape = image_header_shape(path)
    if shape is not None:
        _check_size(path, kind, shape, max_pixels)
    flags = cv2.IMREAD_COLOR if kind == "colour" else cv2.IMREAD_UNCHANGED
    img = cv2.imread(str(path), flags)
    if img is None:
        raise FrameFileError(f"{kind} image {str(path)!r} could not be decoded")
    _check_size(path, kind, ImageShape(*img.shape[:2]), max_pixels)
    if kind == "depth":
        channels = 1 if img.ndim == 2 else img.shape[2]
        if img.dtype != np.uint16 or channels != 1:
            raise FrameFileError(
                f"depth image {str(path)!r} is {img.dtype} with {channels} "
                f"channel{'s' if channels != 1 else ''} (shape {img.shape}): expected 16-bit "
                "single-channel (uint16) depth"
            )
        return img
    return np.ascontiguousarray(img[:, :, ::-1])


def _check_size(path: Path, kind: str, shape: ImageShape, max_pixels: int) -> None:
    if shape.height * shape.width > max_pixels:
        raise FrameFileError(
            f"{kind} image {str(path)!r} is {shape.width}x{shape.height} "
            f"({shape.width * shape.height / 1e6:.1f} MP): over the limit of {max_pixels} "
            f"pixels ({max_pixels / 1e6:.1f} MP; max_pixels / --max-image-pixels)"
        )


def camera_from_record(
    record: object, shape: ImageShape, source: str
) -> tuple[CameraIntrinsics, float]:
    """Intrinsics and depth_scale (mm per unit) of one BOP scene_camera record, validated;
    errors name `source` (the file and record) and the field."""
    if not isinstance(record, dict):
        raise FrameFileError(
            f"camera record {source}: expected an object with cam_K and depth_scale, got "
            f"{type(record).__name__}"
        )
    if "cam_K" not in record:
        raise FrameFileError(f"camera record {source}: cam_K is missing")
    try:
        k = parse_cam_k(record["cam_K"])
        intr = CameraIntrinsics.from_K(k, shape)
    except FrameError as err:
        raise FrameFileError(f"camera record {source}: cam_K: {err}") from None
    try:
        scale = parse_depth_scale(record)
    except FrameError as err:
        raise FrameFileError(f"camera record {source}: {err}") from None
    return intr, scale


def read_camera_file(path: Path) -> tuple[dict[str, Any], str]:
    """The camera record of a single-frame camera JSON: one record (cam_K, depth_scale), or
    a BOP scene_camera.json (its lowest image id is used). Returns it and its source name."""
    try:
        data = read_json(path)
    except FrameFileError:
        raise
    except DatasetError as err:
        raise FrameFileError(f"camera file: {err}") from None
    if isinstance(data, dict) and "cam_K" not in data and data:
        keys = sorted(data, key=lambda k: (0, int(k)) if str(k).isdigit() else (1, 0))
        return data[keys[0]], f"{str(path)!r} (image {keys[0]})"
    if not isinstance(data, dict):
        raise FrameFileError(
            f"camera file {str(path)!r}: expected a BOP scene_camera record with cam_K and "
            f"depth_scale, got {type(data).__name__}"
        )
    return data, repr(str(path))


@dataclass(frozen=True)
class LoadedFrame:
    """A frame read from files, its depth scale and the plausibility warnings."""

    frame: RGBDFrame
    depth_scale_mm: float
    warnings: list[str] = field(default_factory=list)


def load_frame(
    rgb_path: Path,
    depth_path: Path,
    camera: object,
    camera_source: str,
    frame_id: str = "camera",
    stamp_s: float = 0.0,
    max_pixels: int = MAX_IMAGE_PIXELS,
    plausibility: DepthPlausibility | None = None,
) -> LoadedFrame:
    """One RGB-D frame from a colour image, a 16-bit depth image and a camera record.

    Every problem is a `FrameFileError` naming the file and the field; a depth scale that
    looks off by a power of ten is a warning (logged and returned), not an error.
    """
    color = read_image(rgb_path, "colour", max_pixels)
    raw = read_image(depth_path, "depth", max_pixels)
    if color.shape[:2] != raw.shape:
        raise FrameFileError(
            f"colour image {str(rgb_path)!r} is {color.shape[1]}x{color.shape[0]} but depth "
            f"image {str(depth_path)!r} is {raw.shape[1]}x{raw.shape[0]} (width x height): "
            "depth must be aligned to colour"
        )
    intr, scale = camera_from_record(camera, ImageShape(*raw.shape), camera_source)
    warnings = depth_plausibility_warnings(raw, scale, str(depth_path), plausibility)
    try:
        frame = RGBDFrame(
            color=color,
            depth_m=depth_from_mm(raw, scale),
            intrinsics=intr,
            stamp_s=stamp_s,
            frame_id=frame_id,
        )
    except FrameError as err:
        hint = f"; {warnings[-1]}" if warnings else ""
        raise FrameFileError(
            f"depth image {str(depth_path)!r} with depth_scale {scale:g} from camera record "
            f"{camera_source}: {err}{hint}"
        ) from None
    for w in warnings:
        log.warning("%s", w)
    return LoadedFrame(frame, scale, warnings)


def load_frame_files(
    rgb: Path,
    depth: Path,
    camera: Path,
    max_pixels: int = MAX_IMAGE_PIXELS,
    plausibility: DepthPlausibility | None = None,
) -> LoadedFrame:
    """`rebar-cell perceive --rgb --depth --camera`: one frame from three files."""
    record, source = read_camera_file(camera)
    return load_frame(
        rgb,
        depth,
        record,
        source,
        frame_id=rgb.stem,
        max_pixels=max_pixels,
        plausibility=plausibility,
    )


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
    warnings: list[str] = field(default_factory=list)  # depth plausibility (load_frame)


class BopDataset:
    """Reader of a BOP-layout dataset (ours or any other with the same files)."""

    def __init__(self, root: str | Path, max_pixels: int = MAX_IMAGE_PIXELS) -> None:
        self.root = Path(root)
        self.max_pixels = max_pixels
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
        loaded = load_frame(
            rgb_path,
            d / "depth" / f"{im_id:06d}.png",
            cam[key],
            f"{str(d / 'scene_camera.json')!r} (scene {scene_id} image {im_id})",
            frame_id=f"{scene_id:06d}/{im_id:06d}",
            stamp_s=float(im_id),
            max_pixels=self.max_pixels,
        )
        frame, scale = loaded.frame, loaded.depth_scale_mm
        infos = gti.get(key, [])
        insts = [
            GTInstance(
                i, int(rec["obj_id"]), pose_from_bop(rec), infos[i] if i < len(infos) else {}
            )
            for i, rec in enumerate(gt.get(key, []))
        ]
        pl = {name: Plane.make(p["n"], float(p["d"])) for name, p in planes.get(key, {}).items()}
        return BopImage(scene_id, im_id, frame, insts, pl, scale, loaded.warnings)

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
