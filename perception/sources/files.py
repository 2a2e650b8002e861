"""BOP datasets (root, split folder or one scene folder) and PNG pairs as frame sources."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from perception.bop import (
    MAX_IMAGE_PIXELS,
    SPLIT,
    BopDataset,
    load_frame,
    read_camera_file,
)
from perception.sources.base import SourceBase, SourceError, SourceFrame

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and p.name.isdigit() and (p / "scene_camera.json").is_file()


def bop_layout(path: Path) -> tuple[Path, Path, int | None] | None:
    """(root, split folder, only this scene or None) when `path` is a BOP dataset root,
    a split folder (scene folders inside) or one scene folder; None otherwise."""
    if not path.is_dir():
        return None
    if (path / SPLIT).is_dir() and any(_is_scene_dir(p) for p in (path / SPLIT).iterdir()):
        return path, path / SPLIT, None
    if _is_scene_dir(path) and (path / "rgb").is_dir() and (path / "depth").is_dir():
        return path.parent.parent, path.parent, int(path.name)
    if any(_is_scene_dir(p) for p in path.iterdir()):
        return path.parent, path, None
    return None


class _SplitDataset(BopDataset):
    """A `BopDataset` over any split folder (`test/`, `val/`, `train_pbr/`, ...)."""

    def __init__(self, root: Path, split_dir: Path, max_pixels: int) -> None:
        self.root = root
        self.max_pixels = max_pixels
        self.split_dir = split_dir
        self.info: dict[str, Any] = {}
        self._scene_cache = {}


class BopSource(SourceBase):
    """Every image of a BOP dataset, scene by scene (`scene`: only that one)."""

    kind = "bop"

    def __init__(
        self, path: Path, scene: int | None = None, max_pixels: int = MAX_IMAGE_PIXELS
    ) -> None:
        super().__init__(path)
        layout = bop_layout(self.path)
        if layout is None:
            raise SourceError(
                f"{str(self.path)!r} is not a BOP dataset: expected a dataset root with "
                f"{SPLIT}/, a split folder of scene folders, or a scene folder with "
                "scene_camera.json, rgb/ and depth/"
            )
        root, split, only = layout
        if scene is not None and only is not None and scene != only:
            raise SourceError(f"{str(self.path)!r} is scene {only}, not scene {scene}")
        self.dataset = _SplitDataset(root, split, max_pixels)
        self.split_dir = split
        self.scene = scene if scene is not None else only
        self._models: dict[int, dict[str, Any]] | None = None

    def scene_ids(self) -> list[int]:
        return self.dataset.scene_ids() if self.scene is None else [self.scene]

    def info(self) -> dict[str, Any]:
        return {**super().info(), "split": str(self.split_dir), "scenes": self.scene_ids()}

    def ground_truth(self, scene_id: int, im_id: int) -> dict[str, Any]:
        """The image's ground truth from the scene's JSON (no image is read): `gt`, a list
        of {obj_id, cam_T_obj (4x4, metres), info (its scene_gt_info record)}; `planes`,
        {name: (n, d)} from `scene_planes.json` (ours; empty elsewhere); `models`, the
        `models_info.json` records by obj_id (empty without one)."""
        from perception.bop import pose_from_bop

        _, gt, gti, planes = self.dataset._scene(scene_id)
        key = str(im_id)
        infos = gti.get(key, [])
        if self._models is None:
            self._models = {}
            if (self.dataset.root / "models" / "models_info.json").is_file():
                self._models = self.dataset.models_info()
        models = self._models
        return {
            "gt": [
                {
                    "obj_id": int(rec["obj_id"]),
                    "cam_T_obj": pose_from_bop(rec),
                    "info": infos[i] if i < len(infos) else {},
                }
                for i, rec in enumerate(gt.get(key, []))
            ],
            "planes": {
                name: (list(map(float, p["n"])), float(p["d"]))
                for name, p in planes.get(key, {}).items()
            },
            "models": models,
        }

    def __iter__(self) -> Iterator[SourceFrame]:
        k = 0
        for sid in self.scene_ids():
            for iid in self.dataset.image_ids(sid):
                im = self.dataset.image(sid, iid)
                self._intrinsics = im.frame.intrinsics
                yield SourceFrame(im.frame, k, sid, iid, list(im.warnings))
                k += 1


class PngPairSource(SourceBase):
    """Colour/depth image pairs with one camera record (BOP style: cam_K, depth_scale).

    Either one pair (`path` = the colour image, `depth` = the 16-bit depth PNG) or a folder
    with `rgb/` and `depth/` of matching file stems; `camera` defaults to the folder's
    `camera.json` (or `scene_camera.json`)."""

    kind = "png"

    def __init__(
        self,
        path: Path,
        depth: Path | None = None,
        camera: Path | None = None,
        max_pixels: int = MAX_IMAGE_PIXELS,
    ) -> None:
        super().__init__(path)
        self.max_pixels = max_pixels
        if self.path.is_dir():
            rgb_dir, depth_dir = self.path / "rgb", self.path / "depth"
            if not (rgb_dir.is_dir() and depth_dir.is_dir()):
                raise SourceError(f"folder {str(self.path)!r} has no rgb/ and depth/ folders")
            depths = {p.stem: p for p in depth_dir.iterdir() if p.suffix.lower() == ".png"}
            self.pairs = [
                (p, depths[p.stem])
                for p in sorted(rgb_dir.iterdir())
                if p.suffix.lower() in _IMAGE_SUFFIXES and p.stem in depths
            ]
            if not self.pairs:
                raise SourceError(
                    f"folder {str(self.path)!r}: no colour image in rgb/ has a depth PNG of "
                    "the same name in depth/"
                )
            if camera is None:
                for name in ("camera.json", "scene_camera.json"):
                    if (self.path / name).is_file():
                        camera = self.path / name
                        break
        else:
            if depth is None:
                raise SourceError(f"colour image {str(self.path)!r}: give its depth image too")
            self.pairs = [(self.path, Path(depth))]
        if camera is None:
            raise SourceError(
                f"{str(self.path)!r}: no camera record (give --camera with cam_K and "
                "depth_scale, or put camera.json beside rgb/ and depth/)"
            )
        self.camera = Path(camera)
        self._record, self._record_source = read_camera_file(self.camera)

    def info(self) -> dict[str, Any]:
        return {**super().info(), "frames": len(self.pairs), "camera": str(self.camera)}

    def __iter__(self) -> Iterator[SourceFrame]:
        for k, (rgb, depth) in enumerate(self.pairs):
            loaded = load_frame(
                rgb,
                depth,
                self._record,
                self._record_source,
                frame_id=rgb.stem,
                stamp_s=float(k),
                max_pixels=self.max_pixels,
            )
            self._intrinsics = loaded.frame.intrinsics
            yield SourceFrame(loaded.frame, k, 0, k, list(loaded.warnings))
