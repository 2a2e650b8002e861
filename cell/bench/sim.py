"""`rebar-cell bench sim`: how fast the simulator renders, and what its depth looks like."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

console = Console()


def register(app: typer.Typer) -> None:
    app.command("sim")(bench_sim)


def run_sim_bench(preset: str, frames: int, seed: int, camera: str = "d435") -> dict[str, Any]:
    """Render `frames` frames of the preset's first group; time them with and without GT."""
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset

    rng = np.random.default_rng(seed)
    intr = camera_preset(camera)
    group = preset_groups(preset, frames, rng)[0]
    build_ms, gt_ms, plain_ms, valid, bar_valid = [], [], [], [], []
    scenes = GroupScenes(group, intr)
    for fs in group.frames:
        t0 = time.perf_counter()
        scene = scenes.scene_for(fs)
        build_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        frame = render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)
        gt_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting, with_gt=False)
        plain_ms.append((time.perf_counter() - t0) * 1e3)
        valid.append(frame.rgbd.valid_fraction)
        bars = np.isin(
            frame.instance_ids,
            [i for i, m in enumerate(scene.meshes) if m.kind in ("bar", "object")],
        )
        if bars.any():
            bar_valid.append(float(frame.rgbd.valid[bars].mean()))
    return {
        "preset": preset,
        "frames": frames,
        "seed": seed,
        "camera": camera,
        "image": {"height": intr.height, "width": intr.width},
        "render_ms_median": float(np.median(gt_ms)),
        "render_no_gt_ms_median": float(np.median(plain_ms)),
        "scene_build_ms_median": float(np.median(build_ms)),
        "valid_depth_fraction_mean": float(np.mean(valid)),
        "bar_valid_depth_fraction_mean": float(np.mean(bar_valid)) if bar_valid else None,
    }


def bench_sim(
    preset: Annotated[str, typer.Option(help="a simulator preset")] = "viewpoint",
    frames: Annotated[int, typer.Option(min=1)] = 10,
    seed: Annotated[int, typer.Option()] = 0,
    camera: Annotated[str, typer.Option()] = "d435",
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the JSON result here")
    ] = None,
) -> None:
    """Render time per frame (median) with and without ground truth."""
    result = run_sim_bench(preset, frames, seed, camera)
    table = Table(
        title=f"simulator: {preset}, {frames} frames, {result['image']['width']}x{result['image']['height']}"
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in (
        "render_ms_median",
        "render_no_gt_ms_median",
        "scene_build_ms_median",
        "valid_depth_fraction_mean",
        "bar_valid_depth_fraction_mean",
    ):
        v = result[k]
        table.add_row(k, "-" if v is None else f"{v:.3f}")
    console.print(table)
    text = json.dumps(result, indent=1)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(text + "\n")
    else:
        print(text)
