"""Images a person checks by eye: GT overlays, contact sheets, perception overlays."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt

from perception.bop import BopDataset, read_png
from perception.frames import CameraIntrinsics, RGBDFrame

if TYPE_CHECKING:  # the pipeline is not needed to draw
    from perception.pipeline import PerceptionResult


def depth_colormap(
    depth_m: npt.NDArray[np.float32], max_m: float | None = None
) -> npt.NDArray[np.uint8]:
    """Turbo colour map of depth (RGB), invalid pixels black."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    top = (
        max_m
        if max_m is not None
        else (float(np.percentile(depth_m[valid], 98)) if valid.any() else 1.0)
    )
    scaled = np.clip(depth_m / max(top, 1e-3) * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return np.ascontiguousarray(bgr[:, :, ::-1])


def draw_axes(
    img: npt.NDArray[np.uint8],
    intr: CameraIntrinsics,
    cam_T_obj: npt.NDArray[np.float64],
    length_m: float,
    thickness: int = 2,
) -> None:
    """Object axes x red, y green, z blue (RGB image, in place)."""
    pts = np.array(
        [[0, 0, 0], [length_m, 0, 0], [0, length_m, 0], [0, 0, length_m]], dtype=np.float64
    )
    cam = pts @ cam_T_obj[:3, :3].T + cam_T_obj[:3, 3]
    if (cam[:, 2] <= 0).any():
        return
    uv = intr.project(cam)
    o = tuple(int(round(c)) for c in uv[0])
    for i, col in ((1, (255, 0, 0)), (2, (0, 255, 0)), (3, (0, 0, 255))):
        cv2.line(img, o, tuple(int(round(c)) for c in uv[i]), col, thickness, cv2.LINE_AA)


def instance_colormap(ids: npt.NDArray[np.integer]) -> npt.NDArray[np.uint8]:
    rng = np.random.default_rng(7)
    lut = rng.integers(40, 255, size=(int(ids.max()) + 2, 3)).astype(np.uint8)
    lut[0] = 0
    return lut[ids.astype(np.int64)]


def contact_sheet(
    dataset: str | Path, out: str | Path, max_images: int = 6, tile_width: int = 480
) -> int:
    """A sheet with one row per image: colour + GT, depth, instance ids. Returns rows drawn."""
    ds = BopDataset(dataset)
    rows: list[npt.NDArray[np.uint8]] = []
    for sid in ds.scene_ids():
        for iid in ds.image_ids(sid):
            if len(rows) >= max_images:
                break
            im = ds.image(sid, iid)
            intr = im.frame.intrinsics
            color = im.frame.color.copy()
            for g in im.gt:
                c = g.center_px
                if c is not None:
                    cv2.circle(
                        color,
                        (int(round(c[0])), int(round(c[1]))),
                        6,
                        (255, 255, 0),
                        2,
                        cv2.LINE_AA,
                    )
                draw_axes(color, intr, g.cam_T_obj, 0.03)
            label = (
                f"scene {sid} im {iid}: {len(im.gt)} GT, valid depth {im.frame.valid_fraction:.2f}"
            )
            cv2.putText(
                color,
                label,
                (12, 36),
                cv2.FONT_HERSHEY_SIMPLEX,
                1.0,
                (255, 255, 255),
                2,
                cv2.LINE_AA,
            )
            depth = depth_colormap(im.frame.depth_m)
            inst_path = ds.split_dir / f"{sid:06d}" / "instance" / f"{iid:06d}.png"
            inst = (
                instance_colormap(read_png(inst_path))
                if inst_path.is_file()
                else np.zeros_like(color)
            )
            h = int(round(intr.height * tile_width / intr.width))
            tiles = [
                cv2.resize(x, (tile_width, h), interpolation=cv2.INTER_AREA)
                for x in (color, depth, inst)
            ]
            rows.append(np.hstack(tiles))
    if not rows:
        raise ValueError(f"dataset {dataset} has no images")
    sheet = np.vstack(rows)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), sheet[:, :, ::-1])
    return len(rows)


def perception_overlay(frame: RGBDFrame, result: PerceptionResult) -> npt.NDArray[np.uint8]:
    """Colour frame with the tying-layer inliers tinted, boxes, order numbers, the S-path
    and, where estimated, each intersection's pose axes."""
    img = frame.color.copy()
    if result.layer is not None:
        m = result.layer.inlier_mask
        img[m] = (0.6 * img[m] + 0.4 * np.array([0, 200, 255])).astype(np.uint8)
    pts = []
    for item in result.intersections:
        x, y, w, h = item.detection.box_xywh
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), (255, 80, 0), 2)
        u, v = item.detection.center_px
        pts.append((int(round(u)), int(round(v))))
        cv2.putText(
            img,
            str(item.order + 1),
            (int(x), int(y) - 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (255, 255, 255),
            2,
            cv2.LINE_AA,
        )
        if item.cam_T_obj is not None:
            draw_axes(img, frame.intrinsics, item.cam_T_obj, 0.03)
    if len(pts) > 1:
        cv2.polylines(img, [np.array(pts, dtype=np.int32)], False, (255, 255, 0), 2, cv2.LINE_AA)
    for text_i, line in enumerate(result.diagnostics):
        cv2.putText(
            img,
            line,
            (12, 40 + 30 * text_i),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.9,
            (255, 60, 60),
            2,
            cv2.LINE_AA,
        )
    return img
