"""The model card's bench record and the measured choice of the default detector.

`decide_default` is the one rule: the ONNX model becomes the cell's default detector only
when, on every benched preset and seed, its F1 is at least `GridDetector`'s and its median
front-end time is within the 150 ms budget. A tie keeps `GridDetector` (no model file to
ship and load, and it reports bar diameter and spacing to the later stages).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rebar_common.errors import InputError

FRONT_END_BUDGET_MS = 150.0


def _f1(s: dict[str, Any]) -> float:
    p, r = float(s["precision"]), float(s["recall"])
    return 2 * p * r / (p + r) if p + r else 0.0


def bench_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (preset, seed, detector) of `rebar-cell bench detect` JSON results."""
    rows = []
    for res in results:
        if "detectors" not in res or "preset" not in res:
            raise InputError(
                "bench result without 'preset'/'detectors': expected `rebar-cell bench detect --json` output"
            )
        for name, s in res["detectors"].items():
            rows.append(
                {
                    "preset": res["preset"],
                    "seed": res["seed"],
                    "frames_per_group": res["frames"],
                    "detector": name,
                    "precision": s["precision"],
                    "recall": s["recall"],
                    "f1": _f1(s),
                    "center_err_px_mean": s["center_err_px_mean"],
                    "s_order_correct_rate": s["s_order_correct_rate"],
                    "ms_per_frame_median": s["ms_per_frame_median"],
                    "tp": s["tp"],
                    "fp": s["fp"],
                    "fn": s["fn"],
                }
            )
    return rows


def decide_default(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The default detector from bench results that ran both `grid` and `onnx`."""
    if not results:
        raise InputError("no bench results to decide the default detector from")
    reasons = []
    onnx_wins = True
    for res in results:
        dets = res.get("detectors", {})
        if "grid" not in dets or "onnx" not in dets:
            raise InputError(
                f"bench result for {res.get('preset')!r} seed {res.get('seed')}: run with --detector all"
            )
        g, o = dets["grid"], dets["onnx"]
        tag = f"{res['preset']} seed {res['seed']}"
        if _f1(o) < _f1(g):
            onnx_wins = False
            reasons.append(f"{tag}: onnx F1 {_f1(o):.4f} < grid {_f1(g):.4f}")
        else:
            reasons.append(f"{tag}: onnx F1 {_f1(o):.4f} >= grid {_f1(g):.4f}")
        ms = o.get("ms_per_frame_median")
        if ms is None or ms > FRONT_END_BUDGET_MS:
            onnx_wins = False
            reasons.append(
                f"{tag}: onnx front end {'no' if ms is None else f'{ms:.1f}'} ms over the "
                f"{FRONT_END_BUDGET_MS:.0f} ms budget"
            )
    return {
        "name": "onnx" if onnx_wins else "grid",
        "rule": "onnx iff its F1 >= grid's on every benched preset/seed and its median front-end ms <= 150; ties keep grid",
        "reasons": reasons,
    }


def record_bench(
    card_path: Path, results: list[dict[str, Any]], commands: list[str]
) -> dict[str, Any]:
    """Write the bench rows and the default decision into the model card."""
    if not card_path.is_file():
        raise InputError(f"model card {str(card_path)!r} does not exist")
    card = json.loads(card_path.read_text())
    card["bench"] = {"commands": commands, "rows": bench_rows(results)}
    card["default_detector"] = decide_default(results)
    card_path.write_text(json.dumps(card, indent=1) + "\n")
    return card
