"""`rebar-cell perceive`: run the perception front end on a dataset or on one frame."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

console = Console()


def register(app: typer.Typer) -> None:
    app.command("perceive")(perceive)


def load_single_frame(rgb: Path, depth: Path, camera: Path, max_pixels: int | None = None) -> Any:
    """`perception.bop.load_frame_files`: a `LoadedFrame` (frame, depth scale, warnings);
    every bad file or field is a typed error naming it."""
    from perception.bop import MAX_IMAGE_PIXELS, load_frame_files

    return load_frame_files(rgb, depth, camera, max_pixels=max_pixels or MAX_IMAGE_PIXELS)


def _source_frames(path: Path, **options: Any) -> Any:
    """(scene_id, im_id, SourceFrame) of every frame of `--source` (`perception.sources`);
    a SourceFrame has `.frame`, `.warnings` and `.info` (per-frame facts of the source,
    e.g. the reprojection residual of intrinsics fitted to a cloud)."""
    from perception.sources import open_source

    src = open_source(path, **options)
    try:
        for sf in src:
            yield sf.scene_id, sf.im_id, sf
    finally:
        src.close()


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
    source: Annotated[
        Path | None,
        typer.Option(
            help="any recording or dataset: BOP root/split/scene folder, PNG pairs, organized "
            ".pcd/.ply, ROS 2 bag (folder, .db3, .mcap), job.mcap (docs/recordings.md)"
        ),
    ] = None,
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
    max_image_pixels: Annotated[
        int | None,
        typer.Option(help="refuse larger images, from the file header (default 16 MP)"),
    ] = None,
    units: Annotated[
        str | None, typer.Option(help="point cloud units: m | mm (default: from the values)")
    ] = None,
    depth_topic: Annotated[str | None, typer.Option(help="recording: depth topic")] = None,
    color_topic: Annotated[str | None, typer.Option(help="recording: colour topic")] = None,
    info_topic: Annotated[
        str | None, typer.Option(help="recording: CameraInfo / calibration topic")
    ] = None,
    min_range_m: Annotated[
        float | None,
        typer.Option(
            help="the depth camera's minimum range, m (0.5 for a ToF of the Azure Kinect "
            "class): sizes the bars looked for in front of the tying layer; default: what the "
            "frames say, else a D435's"
        ),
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
    if source is not None and (dataset is not None or rgb is not None or depth is not None):
        raise InputError("give --source, or --dataset, or --rgb/--depth/--camera: one of them")
    if source is None and dataset is None and any(x is None for x in single):
        raise InputError("give --source PATH, --dataset DIR, or all of --rgb, --depth and --camera")
    if dataset is not None and any(x is not None for x in single):
        raise InputError("give either --dataset or --rgb/--depth/--camera, not both")
    if min_range_m is not None and not (math.isfinite(min_range_m) and min_range_m >= 0.0):
        raise InputError(f"--min-range-m {min_range_m}: expected metres >= 0")
    params = PerceptionParams(layer_method=layer_method)  # type: ignore[arg-type]
    det = make_detector(detector, model)
    bar_d = None if bar_diameter_mm is None else bar_diameter_mm / 1000.0
    pipe = Perception.with_poses(params, det, bar_d) if pose else Perception(params, det)
    frames: Any = []
    if source is not None:
        frames = _source_frames(
            source,
            scene=scene,
            camera=camera,
            units=units,
            depth_topic=depth_topic,
            color_topic=color_topic,
            info_topic=info_topic,
            max_pixels=max_image_pixels,
        )
    elif dataset is not None:
        ds = BopDataset(dataset, **({"max_pixels": max_image_pixels} if max_image_pixels else {}))
        ids = ds.scene_ids() if scene is None else [scene]
        frames = [(sid, iid, None) for sid in ids for iid in ds.image_ids(sid)]
    else:
        frames = [(0, 0, load_single_frame(rgb, depth, camera, max_image_pixels))]  # type: ignore[arg-type]
    records = []
    for sid, iid, loaded in frames:
        if loaded is None:
            loaded = ds.image(sid, iid)  # a BopImage: .frame and .warnings, as a LoadedFrame
        frame = loaded.frame
        if min_range_m is not None:
            frame = dataclasses.replace(frame, min_range_m=min_range_m)
        for w in loaded.warnings:
            console.print(f"warning: {w}", style="yellow", markup=False)
        result = pipe.run(frame)
        # Where each intersection's pose came from: the estimator, or the plane pose that
        # stands in where it gives none (`pose.source` per intersection says which).
        sources: dict[str, int] = {}
        for it in result.intersections:
            src = str(it.pose_info.get("source")) if it.cam_T_obj is not None else "none"
            sources[src] = sources.get(src, 0) + 1
        records.append(
            {
                "scene_id": sid,
                "im_id": iid,
                **result.to_json(),
                "pose_sources": sources,
                "warnings": list(loaded.warnings),
            }
        )
        if getattr(loaded, "info", None):  # --source: e.g. a fitted cloud's reprojection residual
            records[-1]["source"] = loaded.info
        if overlay is not None:
            write_png(overlay / f"{sid:06d}_{iid:06d}.png", perception_overlay(frame, result))
        console.print(
            f"scene {sid} image {iid}: {len(result.intersections)} intersections"
            + (f" ({'; '.join(result.diagnostics)})" if result.diagnostics else "")
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(records, indent=1) + "\n")
    console.print(f"wrote {out}")
