"""`rebar-cell bench detect`: the perception front end on simulated frames, against GT.

Frames are rendered on the fly from a preset with a seeded generator; every detector runs
the whole front end (tying layer, detection, S-order, masks) on the same frames.

Matching: a prediction matches a ground-truth intersection when its centre lies within
max(5 px, half the projected bar diameter) of the GT centre, one to one (optimal
assignment). Counted GT: visible fraction >= 0.5 and centre at least max(12 px, 3.5 projected bar
diameters) inside the image (its arms are in view);
the other GT intersections in view are don't-care (a prediction within twice the radius of
one is neither a true nor a false positive: their centres are biased near the border). An S-order is correct when the frame has no false positive and no
missed GT, and the predicted sequence equals the boustrophedon order of the GT grid
indices (rows from the top, odd rows left to right) of the predictions.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

console = Console()


def register(app: typer.Typer) -> None:
    app.command("detect")(bench_detect)


@dataclass
class _Tally:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    frames: int = 0
    layer_ok: int = 0
    order_ok: int = 0

    def __post_init__(self) -> None:
        self.errors: list[float] = []
        self.ms: list[float] = []


def _frames(preset: str, frames: int, seed: int, camera: str):  # type: ignore[no-untyped-def]
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset

    rng = np.random.default_rng(seed)
    intr = camera_preset(camera)
    for group in preset_groups(preset, frames, rng):
        scenes = GroupScenes(group, intr)
        for fs in group.frames:
            scene = scenes.scene_for(fs)
            yield group.group, scene, render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)


class _GtTarget:
    """A BOP ground-truth instance with what `evaluate_frame` reads of a sim target."""

    def __init__(self, index: int, rec: dict[str, Any]) -> None:
        info = rec["info"]
        self.target_index = index
        self.cam_T_obj = np.asarray(rec["cam_T_obj"], dtype=np.float64)
        self.center_px = (float(info["center_px"][0]), float(info["center_px"][1]))
        self.row, self.col = int(info["row"]), int(info["col"])
        # The sim bench's visib_fract: visible share of the pixels inside the image (ours
        # records the counts); BOP's own visib_fract (whole silhouette) otherwise.
        n_in = info.get("px_count_in_image")
        if n_in is not None and "px_count_visib" in info:
            self.visib_fract = float(info["px_count_visib"]) / n_in if n_in else 0.0
        else:
            self.visib_fract = float(info.get("visib_fract", 1.0))


def _source_frames(source: Path, scene: int | None):  # type: ignore[no-untyped-def]
    """(group, scene-like, frame-like) of every image of a BOP recording with ground truth,
    through `perception.sources`: what `evaluate_frame` reads of the simulator's."""
    from types import SimpleNamespace

    from perception.sources import open_source
    from perception.sources.files import BopSource
    from rebar_common.errors import InputError

    src = open_source(source, scene=scene)
    if not isinstance(src, BopSource):
        src.close()
        raise InputError(
            f"--source {str(source)!r} is a {src.kind} source: the bench needs ground truth, "
            "i.e. a BOP dataset with scene_gt.json, scene_gt_info.json (center_px, row, col) "
            "and scene_planes.json (front), as `rebar-cell dataset` writes"
        )
    need = "center_px, row and col in scene_gt_info.json, a front plane in scene_planes.json"
    try:
        for sf in src:
            gt = src.ground_truth(sf.scene_id, sf.im_id)
            where = f"--source {str(source)!r} scene {sf.scene_id} image {sf.im_id}"
            try:
                targets = [_GtTarget(i, rec) for i, rec in enumerate(gt["gt"])]
                params = [dict(gt["models"][rec["obj_id"]].get("params", {})) for rec in gt["gt"]]
            except KeyError as err:
                raise InputError(
                    f"{where}: ground truth lacks {err} (the bench needs {need})"
                ) from None
            if "front" not in gt["planes"]:
                raise InputError(f"{where}: no front plane (the bench needs {need})")
            n, d = gt["planes"]["front"]
            frame = SimpleNamespace(
                rgbd=sf.frame, targets=targets, planes_cam={"front": (np.asarray(n), d)}
            )
            scene_like = SimpleNamespace(
                targets=[SimpleNamespace(model=SimpleNamespace(params=p)) for p in params]
            )
            yield f"scene{sf.scene_id:06d}", scene_like, frame
    finally:
        src.close()


#: A crossing seen more obliquely than this (its normal against the ray to it) is
#: don't-care: perception does not tie a layer beyond it (`PerceptionParams.
#: max_obliquity_deg`), and the sides of a cylindrical cage reach it within the image.
MAX_COUNTED_OBLIQUITY_DEG = 60.0


@dataclass(frozen=True)
class GroundTruthSplit:
    """A frame's GT crossings: those counted, the don't-care ones, and each one's match
    radius (px)."""

    counted: list[Any]
    dont_care: list[Any]
    radius_px: Callable[[Any], float]


def split_targets(sim_frame: Any, scene: Any, min_range_m: float = 0.0) -> GroundTruthSplit:
    """Counted GT crossings: at least half visible, in view with their arms (the centre at
    least 3.5 projected bar diameters and 12 px inside the image; the detector reports from
    2 diameters of its own, upward-biased, bar-width estimate, so the band between is
    don't-care), seen within `MAX_COUNTED_OBLIQUITY_DEG` of their normal, and no nearer
    than the camera's minimum range `min_range_m` (nearer, it has no depth to tie by)."""
    intr = sim_frame.rgbd.intrinsics
    cos_max = float(np.cos(np.deg2rad(MAX_COUNTED_OBLIQUITY_DEG)))

    def bar_px(t: Any) -> float:
        par = scene.targets[t.target_index].model.params
        d = max(float(par.get("d_x_m", 0.0)), float(par.get("d_y_m", 0.0)))
        return float(intr.fx * d / max(float(t.cam_T_obj[2, 3]), 1e-3))

    def facing(t: Any) -> bool:
        p = np.asarray(t.cam_T_obj[:3, 3], dtype=np.float64)
        z = np.asarray(t.cam_T_obj[:3, 2], dtype=np.float64)
        return abs(float(z @ p)) >= cos_max * float(np.linalg.norm(p))

    def counted(t: Any) -> bool:
        u, v = t.center_px
        m = max(12.0, 3.5 * bar_px(t))
        in_view = m <= u < intr.width - m and m <= v < intr.height - m
        in_range = float(t.cam_T_obj[2, 3]) >= min_range_m
        return bool(t.visib_fract >= 0.5 and in_view and facing(t) and in_range)

    def radius(t: Any) -> float:
        return max(5.0, 0.5 * bar_px(t))

    targets = sim_frame.targets
    return GroundTruthSplit(
        [t for t in targets if counted(t)], [t for t in targets if not counted(t)], radius
    )


def surface_layer_ok(result: Any, gt: list[Any]) -> bool:
    """On a cylindrical or stepped cage: the chosen layer's surface (a cylinder, a plane, or
    the two planes of a step) passes within the layer band (25 mm) of at least 90 % of the
    counted GT crossings (their mid-surface origins). A plane through a step's one side is
    right only where the other side shows next to none of them; a plane through a column
    cage only where the crossings in view lie on one (a local planar patch of the cage:
    its near side under a ToF's range, one flank in view), not through a strip of a
    cylinder whose crossings bend away from it."""
    return result.layer is not None and _surface_holds(result.layer.layer_surface, gt)


def _surface_holds(surface: Any, gt: list[Any]) -> bool:
    if not gt:
        return False
    origins = np.array([np.asarray(t.cam_T_obj[:3, 3], dtype=np.float64) for t in gt])
    h = surface.to_uvh(origins)[:, 2]
    return bool(np.mean(np.abs(h) <= 0.025) >= 0.9)


def evaluate_frame(
    result: Any, sim_frame: Any, scene: Any, min_range_m: float = 0.0
) -> dict[str, Any]:
    """Scores of one perception result against the simulator's ground truth.

    `min_range_m`: the camera's minimum range. Crossings nearer are don't-care; a frame
    whose front layer lies nearer (none of its crossings counted, some in view nearer)
    has its layer right when perception reports none, or the front layer itself (part of
    it may be in range): the layer behind must not be tied through it. A frame whose front
    layer shows no crossing counted for any other reason (a board or plate hides all but
    a strip of it, or its crossings' arms leave the view) has nothing to tie: reporting
    none is right there too, and a layer behind is wrong. So is a frame whose front layer
    shows fewer counted crossings than the grid floor asks of a layer
    (`EvidenceParams.min_crossings`): perception refuses it as too little of a cage in
    view, and its crossings count as missed."""
    from perception.detection_metrics import match_centres
    from perception.layer_evidence import EvidenceParams
    from perception.order import boustrophedon_from_grid
    from perception.planes import Plane

    split = split_targets(sim_frame, scene, min_range_m)
    gt, dc, radius = split.counted, split.dont_care, split.radius_px
    preds = [i.detection.center_px for i in result.intersections]
    m = match_centres(
        preds,
        [t.center_px for t in gt],
        [radius(t) for t in gt],
        [t.center_px for t in dc],
        [2.0 * radius(t) for t in dc],
    )
    n, d = sim_frame.planes_cam["front"]
    curved = getattr(getattr(scene, "cage", None), "wrap", None) is not None
    stepped = getattr(getattr(scene, "cage", None), "step", None) is not None
    under_range = (
        min_range_m > 0.0
        and not gt
        and any(float(t.cam_T_obj[2, 3]) < min_range_m for t in sim_frame.targets)
    )
    if curved or stepped:
        layer_ok = surface_layer_ok(result, gt)
        if under_range and not layer_ok:
            # The front surface itself, part of it in range, as for a flat layer below.
            layer_ok = surface_layer_ok(result, split_targets(sim_frame, scene, 0.0).counted)
    elif result.plane is not None:
        gt_plane = Plane.make(n, d)
        # The GT plane is the layer's mid-plane (its crossings): compared with the layer's
        # own mid-plane where the detector measured one, not with the fit through the
        # visible bar surfaces (half a 32 mm bar in front of it).
        mid = getattr(result.layer, "mid_plane", None)
        chosen = mid if mid is not None else result.plane
        layer_ok = (
            np.degrees(chosen.angle_to(gt_plane)) <= 2.0 and abs(chosen.d - gt_plane.d) <= 0.015
        )
    else:
        layer_ok = False
    if len(gt) < EvidenceParams().min_crossings and not layer_ok:
        # Nothing to tie (under the range, hidden or out of view), or fewer crossings than
        # the grid floor asks of a layer (a plate hiding all but two at the view's edge,
        # where the front layer cannot be told from the one behind): refusing the frame is
        # right too; a layer behind is not. Its crossings still count as missed.
        layer_ok = result.layer is None and not result.intersections
    order_ok = False
    if not m.false_positives and not m.missed and preds:
        # Each prediction's GT target (counted or don't-care), in predicted order.
        owner: dict[int, Any] = {i: gt[j] for i, j in m.pairs}
        for i in m.ignored:
            c = np.asarray(preds[i])
            owner[i] = min(dc, key=lambda t: float(np.linalg.norm(np.asarray(t.center_px) - c)))
        seq = [owner[i] for i in range(len(preds))]
        expected = boustrophedon_from_grid([t.row for t in seq], [t.col for t in seq])
        order_ok = expected == list(range(len(seq)))
    return {
        "tp": m.tp,
        "fp": len(m.false_positives),
        "fn": len(m.missed),
        "errors": m.errors_px.tolist(),
        "layer_ok": bool(layer_ok),
        "order_ok": bool(order_ok),
    }


def run_detect_bench(
    preset: str,
    frames: int,
    seed: int,
    detectors: dict[str, Any],
    camera: str = "d435",
    layer_method: str = "semantic",
    source: Path | None = None,
    scene: int | None = None,
) -> dict[str, Any]:
    """The bench on simulated frames (`preset`, `frames` per group, `seed`), or, with
    `source`, on every image of a BOP recording with ground truth (groups: its scenes)."""
    from perception.pipeline import Perception, PerceptionParams

    tallies = {name: _Tally() for name in detectors}
    groups: dict[str, dict[str, _Tally]] = {}
    pipes = {
        name: Perception(PerceptionParams(layer_method=layer_method), det)
        for name, det in detectors.items()
    }  # type: ignore[arg-type]
    stream = (
        _frames(preset, frames, seed, camera) if source is None else _source_frames(source, scene)
    )
    n_frames = 0
    for group, scene_like, frame in stream:
        n_frames += 1
        for name, pipe in pipes.items():
            t0 = time.perf_counter()
            result = pipe.run(frame.rgbd)
            ms = (time.perf_counter() - t0) * 1e3
            ev = evaluate_frame(result, frame, scene_like)
            for tally in (tallies[name], groups.setdefault(group, {}).setdefault(name, _Tally())):
                tally.frames += 1
                tally.tp += ev["tp"]
                tally.fp += ev["fp"]
                tally.fn += ev["fn"]
                tally.errors += ev["errors"]
                tally.layer_ok += ev["layer_ok"]
                tally.order_ok += ev["order_ok"]
                tally.ms.append(ms)

    def summary(t: _Tally) -> dict[str, Any]:
        err = np.asarray(t.errors)
        return {
            "precision": t.tp / (t.tp + t.fp) if t.tp + t.fp else 0.0,
            "recall": t.tp / (t.tp + t.fn) if t.tp + t.fn else 0.0,
            "center_err_px_mean": float(err.mean()) if len(err) else None,
            "center_err_px_p95": float(np.percentile(err, 95)) if len(err) else None,
            "front_layer_correct_rate": t.layer_ok / t.frames if t.frames else 0.0,
            "s_order_correct_rate": t.order_ok / t.frames if t.frames else 0.0,
            "ms_per_frame_median": float(np.median(t.ms)) if t.ms else None,
            "frames": t.frames,
            "tp": t.tp,
            "fp": t.fp,
            "fn": t.fn,
        }

    out: dict[str, Any] = {
        "preset": preset,
        "frames": frames,
        "seed": seed,
        "camera": camera,
        "layer_method": layer_method,
        "detectors": {name: summary(t) for name, t in tallies.items()},
        "groups": {g: {name: summary(t) for name, t in per.items()} for g, per in groups.items()},
    }
    if source is not None:
        # A recording: its images, not a preset's; the keys the sim run fixes say so.
        out.update(preset=None, frames=n_frames, seed=None, camera=None, source=str(source))
    return out


def bench_detect(
    preset: Annotated[
        str, typer.Option(help="viewpoint | diameter | occlusion | random")
    ] = "viewpoint",
    frames: Annotated[int, typer.Option(min=1, help="frames per scene group")] = 10,
    seed: Annotated[int, typer.Option()] = 0,
    detector: Annotated[str, typer.Option(help="grid | onnx | all")] = "all",
    model: Annotated[
        Path | None, typer.Option(help="ONNX model (default: the shipped one)")
    ] = None,
    layer_method: Annotated[str, typer.Option(help="semantic | histogram")] = "semantic",
    camera: Annotated[str, typer.Option()] = "d435",
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the JSON result here")
    ] = None,
    source: Annotated[
        Path | None,
        typer.Option(
            help="bench on a recording with ground truth instead of simulated frames: a BOP "
            "dataset (root, split or scene folder) as `rebar-cell dataset` writes "
            "(scene_gt, scene_gt_info with center_px/row/col, scene_planes); --preset, "
            "--frames, --seed and --camera are then unused"
        ),
    ] = None,
    scene: Annotated[int | None, typer.Option(help="with --source: only this BOP scene")] = None,
) -> None:
    """Precision, recall, centre error, layer and S-order correctness, and speed."""
    from perception.detect import SHIPPED_MODEL, GridDetector, OnnxDetector
    from rebar_common.errors import InputError

    if detector not in ("grid", "onnx", "all"):
        raise InputError(f"--detector {detector!r}: expected grid, onnx or all")
    if layer_method not in ("semantic", "histogram"):
        raise InputError(f"--layer-method {layer_method!r}: expected semantic or histogram")
    dets: dict[str, Any] = {}
    if detector in ("grid", "all"):
        dets["grid"] = GridDetector()
    model_path = model if model is not None else SHIPPED_MODEL
    if detector == "onnx" or (detector == "all" and (model is not None or SHIPPED_MODEL.is_file())):
        dets["onnx"] = OnnxDetector(model_path)
    if scene is not None and source is None:
        raise InputError("--scene applies to --source only")
    result = run_detect_bench(
        preset, frames, seed, dets, camera, layer_method, source=source, scene=scene
    )
    title = (
        f"bench detect: {preset}, {frames} frames/group, seed {seed}"
        if source is None
        else f"bench detect: {source} ({result['frames']} frames)"
    )
    table = Table(title=title)
    for col in (
        "detector",
        "precision",
        "recall",
        "err px mean",
        "err px p95",
        "layer ok",
        "S-order ok",
        "ms/frame",
    ):
        table.add_column(col, justify="right")
    for name, s in result["detectors"].items():
        table.add_row(
            name,
            f"{s['precision']:.4f}",
            f"{s['recall']:.4f}",
            "-" if s["center_err_px_mean"] is None else f"{s['center_err_px_mean']:.2f}",
            "-" if s["center_err_px_p95"] is None else f"{s['center_err_px_p95']:.2f}",
            f"{s['front_layer_correct_rate']:.3f}",
            f"{s['s_order_correct_rate']:.3f}",
            "-" if s["ms_per_frame_median"] is None else f"{s['ms_per_frame_median']:.1f}",
        )
    console.print(table)
    text = json.dumps(result, indent=1)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(text + "\n")
    else:
        print(text)
