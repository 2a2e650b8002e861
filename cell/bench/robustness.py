"""`rebar-cell bench robustness`: the real perception pipeline off our own presets.

Runs the cell's perception (`cell.assembly.make_perception` with the default config: the
model card's detector, semantic tying layer, `FuzzyPoseStage`) on the frames of each
robustness condition (`drivers.sim.conditions`: other cameras incl. depth-only ToF,
distances, camera roll, inclined cages, thin / thick / ribbed / bent bars, occluders, a
single-layer mesh), `--frames` per condition and seed, every seed of `--seeds`. Each
condition and seed draws from its own generator (`condition_rng`), so a condition's frames
do not depend on which other conditions run.

Per condition:

- `precision`, `recall`: detections matched to the GT crossings exactly as `bench detect`
  (`cell.bench.detect.evaluate_frame`: centre within max(5 px, half the projected bar
  diameter), counted GT visible >= 50 % and its arms in view, don't-care band);
- `layer_correct_rate`: frames whose chosen plane is the GT front layer (<= 2 deg, <= 15 mm
  in d, as `bench detect`); a frame whose front layer lies nearer than the camera's minimum
  range (the condition's `DepthNoise.min_range_m`: no depth there; none of its crossings
  counted) is right when perception reports no layer or the front layer itself, and its
  crossings are don't-care, as are single crossings nearer than that range; so is any
  frame whose front layer shows no counted crossing (hidden by a plate but for a strip,
  its crossings' arms out of view): there is nothing to tie; one that shows fewer than
  the grid floor asks of a layer (`EvidenceParams.min_crossings`, 4) is right refused
  too (its crossings still count as missed);
- `pose_coverage`: share of the true-positive crossings whose pose came from the estimator
  (a `cam_T_obj` without the plane fallback of `FuzzyPoseStage`);
- `adds_01d_pct`: % of true-positive crossings whose pose (estimator or plane fallback) is
  within 0.1 d of GT, d the GT intersection model's diameter, the GT taken in the DESIGN §3
  frame like the cell's poses, the error the smaller ADD over x's two signs (a missing
  pose fails);
- `canonical_rate`: share of true-positive crossings whose pose, canonicalised by paper 000
  eq. 7, is nearest (ADD) to the GT itself rather than to its x-flipped twin;
- `ms_per_frame_median`: wall time of `Perception.run` (pose stage included), median.

`worst` holds the minimum of each rate over the conditions (maximum for the time). A
metric with no denominator (no TP) is 0.
"""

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

METRICS = (
    "precision",
    "recall",
    "layer_correct_rate",
    "pose_coverage",
    "adds_01d_pct",
    "canonical_rate",
    "ms_per_frame_median",
)


def register(app: typer.Typer) -> None:
    app.command("robustness")(bench_robustness)


def parse_seeds(text: str) -> list[int]:
    """ "0-2" -> [0, 1, 2]; "3" -> [3]; "0,4-5" -> [0, 4, 5]."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out += list(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise typer.BadParameter(f"--seeds {text!r}: expected e.g. 0-2 or 0,3,5") from None
    if not out:
        raise typer.BadParameter(f"--seeds {text!r}: no seed")
    return out


def _matched_pairs(
    result: Any, sim: Any, scene: Any, min_range_m: float = 0.0
) -> list[tuple[int, Any]]:
    """(prediction index, GT target) of the true positives, with `bench detect`'s rule."""
    from cell.bench.detect import split_targets
    from perception.detection_metrics import match_centres

    split = split_targets(sim, scene, min_range_m)
    gt, dc, radius = split.counted, split.dont_care, split.radius_px
    preds = [i.detection.center_px for i in result.intersections]
    m = match_centres(
        preds,
        [t.center_px for t in gt],
        [radius(t) for t in gt],
        [t.center_px for t in dc],
        [2.0 * radius(t) for t in dc],
    )
    return [(i, gt[j]) for i, j in m.pairs]


def from_estimator(item: Any) -> bool:
    """Did the item's pose come from the estimator (not the plane fallback)?"""
    info = item.pose_info or {}
    return item.cam_T_obj is not None and "fallback" not in info and info.get("method") != "plane"


class _PoseScorer:
    """ADD-S and canonical agreement against GT in the DESIGN §3 frame, per model key.

    The cell's poses follow DESIGN §3 (z the layer normal toward the camera, x along the bar
    closer to the image x axis, then eq. 7), which on a rolled camera is not the simulator's
    object frame (x along the front bar). So the GT is relabelled into the same convention
    (`design_intersection_frame`) before comparing; the ambiguity left is x's sign (a turn
    of pi about z), which eq. 7 resolves and `canonical_rate` checks.
    """

    def __init__(self) -> None:
        self._pts: dict[str, Any] = {}

    def score(self, T: Any, gt: Any, model: Any, key: str) -> tuple[bool, bool]:
        from perception.pose.fuzzy import design_intersection_frame
        from perception.symmetry import canonical_pose

        if T is None:
            return False, False
        if key not in self._pts:
            self._pts[key] = model.sample_points(500, np.random.default_rng(0))
        p = self._pts[key]
        G = np.asarray(gt, dtype=np.float64).copy()
        z = G[:3, 2]
        toward_camera = z if float(z @ -G[:3, 3]) > 0.0 else -z
        G[:3, :3] = design_intersection_frame(G[:3, :3], toward_camera)
        syms = np.stack([np.eye(4), np.diag([-1.0, -1.0, 1.0, 1.0])])

        def add_all(E: Any) -> Any:
            pe = p @ E[:3, :3].T + E[:3, 3]
            Gs = G[None] @ syms
            pg = np.einsum("sij,nj->sni", Gs[:, :3, :3], p) + Gs[:, None, :3, 3]
            return np.linalg.norm(pg - pe[None], axis=2).mean(axis=1)

        ok = float(add_all(T).min()) <= 0.1 * model.diameter_m
        Tc, _ = canonical_pose(np.asarray(T, dtype=np.float64), syms)
        canonical = int(np.argmin(add_all(Tc))) == 0  # nearest to GT itself, not its x-flip
        return ok, canonical


def _new_tally() -> dict[str, Any]:
    return {
        "frames": 0,
        "crossings": 0,
        "tp": 0,
        "fp": 0,
        "fn": 0,
        "layer_ok": 0,
        "estimator": 0,
        "adds_ok": 0,
        "canonical": 0,
        "ms": [],
    }


def _summary(t: dict[str, Any]) -> dict[str, Any]:
    tp = t["tp"]
    return {
        "precision": t["tp"] / (t["tp"] + t["fp"]) if t["tp"] + t["fp"] else 0.0,
        "recall": t["tp"] / (t["tp"] + t["fn"]) if t["tp"] + t["fn"] else 0.0,
        "layer_correct_rate": t["layer_ok"] / t["frames"] if t["frames"] else 0.0,
        "pose_coverage": t["estimator"] / tp if tp else 0.0,
        "adds_01d_pct": 100.0 * t["adds_ok"] / tp if tp else 0.0,
        "canonical_rate": t["canonical"] / tp if tp else 0.0,
        "ms_per_frame_median": float(np.median(t["ms"])) if t["ms"] else 0.0,
        "frames": t["frames"],
        "crossings": t["crossings"],
        "tp": t["tp"],
        "fp": t["fp"],
        "fn": t["fn"],
    }


def run_robustness_bench(
    frames: int,
    seeds: list[int],
    conditions: list[str] | None = None,
    scale: float = 1.0,
    pipe: Any = None,
) -> dict[str, Any]:
    """Render every condition's frames for every seed, run perception, score them."""
    from cell.assembly import make_perception
    from cell.bench.detect import evaluate_frame
    from cell.config import CellConfig
    from drivers.sim.conditions import (
        CONDITIONS,
        condition_rng,
        draw_condition,
        render_condition,
    )

    names = list(CONDITIONS) if not conditions else list(conditions)
    for n in names:
        if n not in CONDITIONS:
            raise typer.BadParameter(f"condition {n!r}: expected one of {', '.join(CONDITIONS)}")
    pipe = pipe if pipe is not None else make_perception(CellConfig())
    scorer = _PoseScorer()
    out: dict[str, Any] = {}
    for name in names:
        t = _new_tally()
        for seed in seeds:
            rng = condition_rng(name, seed)
            cs = draw_condition(name, frames, rng)
            for scene, sim in render_condition(cs, rng, scale):
                t0 = time.perf_counter()
                result = pipe.run(sim.rgbd)
                t["ms"].append((time.perf_counter() - t0) * 1e3)
                ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
                t["frames"] += 1
                t["tp"] += ev["tp"]
                t["fp"] += ev["fp"]
                t["fn"] += ev["fn"]
                t["crossings"] += ev["tp"] + ev["fn"]
                t["layer_ok"] += ev["layer_ok"]
                for i, target in _matched_pairs(result, sim, scene, cs.noise.min_range_m):
                    item = result.intersections[i]
                    tgt = scene.targets[target.target_index]
                    t["estimator"] += from_estimator(item)
                    ok, canon = scorer.score(item.cam_T_obj, target.cam_T_obj, tgt.model, tgt.key)
                    t["adds_ok"] += ok
                    t["canonical"] += canon
        out[name] = _summary(t)
    worst = {
        m: (max if m == "ms_per_frame_median" else min)(c[m] for c in out.values()) for m in METRICS
    }
    return {
        "frames": frames,
        "seeds": seeds,
        "scale": scale,
        "frames_total": sum(c["frames"] for c in out.values()),
        "crossings_total": sum(c["crossings"] for c in out.values()),
        "conditions": out,
        "worst": worst,
    }


def bench_robustness(
    frames: Annotated[int, typer.Option(min=1, help="frames per condition and seed")] = 2,
    seeds: Annotated[str, typer.Option(help="seeds, e.g. 0-2 or 0,3")] = "0-2",
    conditions: Annotated[
        str | None, typer.Option(help="comma-separated conditions (default: all)")
    ] = None,
    scale: Annotated[
        float, typer.Option(min=0.1, max=1.0, help="resolution factor of every camera")
    ] = 1.0,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the JSON result here")
    ] = None,
) -> None:
    """Precision, recall, layer, pose coverage, ADD-S-0.1d, canonical agreement and speed
    of the cell's perception on each robustness condition (drivers.sim.conditions)."""
    names = [c.strip() for c in conditions.split(",") if c.strip()] if conditions else None
    result = run_robustness_bench(frames, parse_seeds(seeds), names, scale)
    table = Table(title=f"bench robustness: {frames} frames x seeds {seeds}")
    cols = ("condition", "P", "R", "layer", "pose cov", "ADD-S .1d %", "canon", "ms", "TP/GT")
    for col in cols:
        table.add_column(col, justify="left" if col == "condition" else "right")
    rows = [*result["conditions"].items(), ("worst", result["worst"])]
    for name, s in rows:
        table.add_row(
            name,
            f"{s['precision']:.3f}",
            f"{s['recall']:.3f}",
            f"{s['layer_correct_rate']:.2f}",
            f"{s['pose_coverage']:.3f}",
            f"{s['adds_01d_pct']:.1f}",
            f"{s['canonical_rate']:.3f}",
            f"{s['ms_per_frame_median']:.0f}",
            f"{s['tp']}/{s['crossings']}" if "tp" in s else "",
        )
    console.print(table)
    text = json.dumps(result, indent=1)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(text + "\n")
        console.print(f"wrote {json_out}")
    else:
        print(text)
