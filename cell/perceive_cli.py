"""`rebar-cell perceive`: run the perception front end on a dataset or on one frame."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console

console = Console()


def register(app: typer.Typer) -> None:
    app.command("perceive")(perceive)


def _camera_from_json(path: Path, shape: Any) -> tuple[Any, float]:
    from perception.bop import read_json
    from perception.frames import CameraIntrinsics
    from rebar_common.errors import InputError

    data = read_json(path)
    if isinstance(data, dict) and "cam_K" not in data and data:
        data = data[sorted(data, key=lambda k: int(k) if str(k).isdigit() else 0)[0]]
    if not isinstance(data, dict) or "cam_K" not in data:
        raise InputError(
            f"camera file {str(path)!r}: expected a BOP scene_camera record with cam_K and depth_scale"
        )
    return CameraIntrinsics.from_K(data["cam_K"], shape), float(data.get("depth_scale", 1.0))


def load_single_frame(rgb: Path, depth: Path, camera: Path) -> Any:
    from perception.bop import read_png
    from perception.frames import ImageShape, RGBDFrame, depth_from_mm
    from rebar_common.errors import InputError

    color = read_png(rgb, 1)  # cv2.IMREAD_COLOR
    raw = read_png(depth)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(
            f"depth image {str(depth)!r} is {raw.dtype} with shape {raw.shape}: expected 16-bit single channel"
        )
    intr, scale = _camera_from_json(camera, ImageShape(*raw.shape))
    return RGBDFrame(
        color=color, depth_m=depth_from_mm(raw, scale), intrinsics=intr, frame_id=rgb.stem
    )


def make_detector(detector: str, model: Path | None) -> Any:
    from perception.detect import SHIPPED_MODEL, GridDetector, OnnxDetector, default_detector
    from rebar_common.errors import InputError

    if detector == "default":
        # The bench-measured choice recorded in the shipped model card (docs/detector.md).
        return default_detector() if model is None else OnnxDetector(model)
    if detector == "grid":
        return GridDetector()
    if detector == "onnx":
        return OnnxDetector(model if model is not None else SHIPPED_MODEL)
    raise InputError(f"--detector {detector!r}: expected default, grid or onnx")


def perceive(
    out: Annotated[Path, typer.Option(help="results JSON to write")],
    dataset: Annotated[Path | None, typer.Option(help="BOP dataset directory")] = None,
    scene: Annotated[int | None, typer.Option(help="only this scene id")] = None,
    rgb: Annotated[
        Path | None, typer.Option(help="one colour image (with --depth, --camera)")
    ] = None,
    depth: Annotated[Path | None, typer.Option(help="one 16-bit depth PNG")] = None,
    camera: Annotated[
        Path | None, typer.Option(help="camera JSON: cam_K, depth_scale (BOP style)")
    ] = None,
    detector: Annotated[
        str, typer.Option(help="default (the model card's measured choice) | grid | onnx")
    ] = "default",
    model: Annotated[
        Path | None, typer.Option(help="ONNX model (default: the shipped one)")
    ] = None,
    layer_method: Annotated[str, typer.Option(help="semantic | histogram")] = "semantic",
    overlay: Annotated[Path | None, typer.Option(help="write overlay PNGs here")] = None,
    pose: Annotated[bool, typer.Option(help="estimate each intersection's 6-DoF pose")] = True,
    bar_diameter_mm: Annotated[
        float | None, typer.Option(help="bar diameter (default: estimated)")
    ] = None,
) -> None:
    """Tying layer, intersections, S-order and masks per frame, as JSON (and overlays)."""
    from cell.overlays import perception_overlay
    from perception.bop import BopDataset, write_png
    from perception.pipeline import Perception, PerceptionParams
    from rebar_common.errors import InputError

    if layer_method not in ("semantic", "histogram"):
        raise InputError(f"--layer-method {layer_method!r}: expected semantic or histogram")
    single = (rgb, depth, camera)
    if dataset is None and any(x is None for x in single):
        raise InputError("give --dataset DIR, or all of --rgb, --depth and --camera")
    if dataset is not None and any(x is not None for x in single):
        raise InputError("give either --dataset or --rgb/--depth/--camera, not both")
    params = PerceptionParams(layer_method=layer_method)  # type: ignore[arg-type]
    det = make_detector(detector, model)
    bar_d = None if bar_diameter_mm is None else bar_diameter_mm / 1000.0
    pipe = Perception.with_poses(params, det, bar_d) if pose else Perception(params, det)
    frames: list[tuple[int, int, Any]] = []
    if dataset is not None:
        ds = BopDataset(dataset)
        ids = ds.scene_ids() if scene is None else [scene]
        frames = [(sid, iid, None) for sid in ids for iid in ds.image_ids(sid)]
    else:
        frames = [(0, 0, load_single_frame(rgb, depth, camera))]  # type: ignore[arg-type]
    records = []
    for sid, iid, frame in frames:
        if frame is None:
            frame = ds.image(sid, iid).frame
        result = pipe.run(frame)
        records.append({"scene_id": sid, "im_id": iid, **result.to_json()})
        if overlay is not None:
            write_png(overlay / f"{sid:06d}_{iid:06d}.png", perception_overlay(frame, result))
        console.print(
            f"scene {sid} image {iid}: {len(result.intersections)} intersections"
            + (f" ({'; '.join(result.diagnostics)})" if result.diagnostics else "")
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(records, indent=1) + "\n")
    console.print(f"wrote {out}")
