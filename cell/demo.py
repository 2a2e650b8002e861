"""`rebar-cell demo`: the end-to-end dry run of what exists so far.

It grows with every issue. Now: build a simulated site (cage, wall, ground), render the
robot camera's RGB-D frame, run the perception front end on it (tying layer, intersections,
S-order, masks), score it against the simulator's ground truth, and write to
`runs/<timestamp>/`: `overlay.png` (the tying layer tinted, detections with their tying
order and the S-path), `ground_truth.png` (GT intersections with canonical axes),
`depth.png` and `summary.json`.
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console

console = Console()


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def run_demo(out_root: Path, seed: int) -> tuple[Path, dict[str, Any]]:
    from cell.bench.detect import evaluate_frame
    from cell.overlays import depth_colormap, draw_axes, perception_overlay
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.bop import write_png
    from perception.camera_presets import camera_preset
    from perception.pipeline import Perception

    t_start = time.perf_counter()
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    out = out_root / stamp
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    intr = camera_preset("d435")
    group = preset_groups("viewpoint", 1, rng)[0]
    fs = group.frames[0]
    scene = GroupScenes(group, intr).scene_for(fs)
    t0 = time.perf_counter()
    frame = render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)
    render_ms = (time.perf_counter() - t0) * 1e3

    result = Perception().run(frame.rgbd)
    score = evaluate_frame(result, frame, scene)
    write_png(out / "overlay.png", perception_overlay(frame.rgbd, result))

    overlay = frame.rgbd.color.copy()
    import cv2

    for g in frame.targets:
        u, v = g.center_px
        cv2.circle(overlay, (int(round(u)), int(round(v))), 7, (255, 255, 0), 2, cv2.LINE_AA)
        draw_axes(overlay, intr, g.cam_T_obj, 0.04)
    write_png(out / "ground_truth.png", overlay)
    write_png(out / "depth.png", depth_colormap(frame.rgbd.depth_m))
    n, d = frame.planes_cam["front"]
    summary: dict[str, Any] = {
        "seed": seed,
        "camera": {"preset": "d435", "height": intr.height, "width": intr.width},
        "scene": {
            "preset": "viewpoint",
            "bars": sum(1 for m in scene.meshes if m.kind == "bar"),
            "front_layer_intersections": len(scene.targets),
        },
        "frame": {
            "render_ms": render_ms,
            "valid_depth_fraction": frame.rgbd.valid_fraction,
            "intersections_in_view": len(frame.targets),
        },
        "front_plane_cam": {"n": [float(x) for x in n], "d": float(d)},
        "perception": {
            **result.to_json(),
            "vs_ground_truth": {k: v for k, v in score.items() if k != "errors"},
        },
        "intersections": [
            {
                "row": g.row,
                "col": g.col,
                "center_px": list(g.center_px),
                "visib_fract": g.visib_fract,
                "cam_T_obj": g.cam_T_obj.tolist(),
            }
            for g in frame.targets
        ],
        "wall_time_s": time.perf_counter() - t_start,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return out, summary


def demo(
    out_dir: Annotated[Path, typer.Option(help="where runs/<timestamp>/ goes")] = Path("runs"),
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Run the dry-run demo and write its report."""
    out, summary = run_demo(out_dir, seed)
    per = summary["perception"]
    gt = per["vs_ground_truth"]
    console.print(
        f"[bold]rebar-cell demo[/]: rendered a simulated cage "
        f"({summary['frame']['intersections_in_view']} intersections in view, "
        f"{summary['frame']['render_ms']:.0f} ms); perception found {len(per['intersections'])} "
        f"in S-order (true {gt['tp']}, false {gt['fp']}, missed {gt['fn']}; "
        f"front layer {'correct' if gt['layer_ok'] else 'WRONG'}) in "
        f"{sum(per['timings_ms'].values()):.0f} ms"
    )
    console.print(
        f"report written to [bold]{out}[/] (overlay.png, ground_truth.png, depth.png, summary.json)"
    )
