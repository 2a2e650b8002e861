"""`rebar-cell perceive`: run the perception front end on a dataset or on one frame."""

from __future__ import annotations

import json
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
    max_image_pixels: Annotated[
        int | None,
        typer.Option(help="refuse larger images, from the file header (default 16 MP)"),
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
        for w in loaded.warnings:
            console.print(f"warning: {w}", style="yellow", markup=False)
        result = pipe.run(frame)
        records.append(
            {"scene_id": sid, "im_id": iid, **result.to_json(), "warnings": list(loaded.warnings)}
        )
        if overlay is not None:
            write_png(overlay / f"{sid:06d}_{iid:06d}.png", perception_overlay(frame, result))
        console.print(
            f"scene {sid} image {iid}: {len(result.intersections)} intersections"
            + (f" ({'; '.join(result.diagnostics)})" if result.diagnostics else "")
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(records, indent=1) + "\n")
    console.print(f"wrote {out}")
