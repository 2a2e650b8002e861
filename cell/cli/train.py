"""`rebar-cell train-detector` and `rebar-cell detector-card`: train the intersection
detector on simulated top-layer images, export it as ONNX with a model card, and record
the bench figures that decide the default detector.

torch is the optional `train` extra; it is imported inside the command only, so the CLI
(and the cell) run without it.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from rebar_common.errors import ConfigError

console = Console()


def register(app: typer.Typer) -> None:
    app.command("train-detector")(train_detector)
    app.command("detector-card")(detector_card)


def require_torch() -> Any:
    """torch, or a typed error that says how to install the `train` extra."""
    try:
        import torch
    except ImportError:
        raise ConfigError(
            "train-detector needs torch (the 'train' extra): pip install -e '.[train]' "
            "(CPU wheel torch==2.13.0)"
        ) from None
    return torch


def train_detector(
    out: Annotated[
        Path, typer.Option(help="ONNX model to write; the model card goes beside it (.json)")
    ],
    seed: Annotated[int, typer.Option(help="data and training seed")] = 0,
    epochs: Annotated[int, typer.Option(min=1)] = 14,
    frames: Annotated[int, typer.Option(min=1, help="rendered training frames")] = 2400,
    val_frames: Annotated[
        int, typer.Option(min=0, help="rendered validation frames (held-out seeds)")
    ] = 160,
    cache: Annotated[
        Path | None,
        typer.Option(help="data cache root (default ~/.cache/rebar-cell/detector-data)"),
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="render processes")] = 2,
    batch: Annotated[int, typer.Option(min=1)] = 16,
    crop: Annotated[int, typer.Option(min=64, help="training crop side, px (multiple of 8)")] = 192,
    threads: Annotated[int, typer.Option(min=1, help="torch intra-op threads")] = 2,
    lr: Annotated[float, typer.Option(min=0.0)] = 3e-3,
    val_every: Annotated[
        int, typer.Option(min=1, help="validate every N epochs (and at the end)")
    ] = 5,
) -> None:
    """Render (or reuse) the simulated set, train, export ONNX, write the model card."""
    torch = require_torch()
    from dataclasses import replace

    from cell.train.data import (
        AugmentParams,
        DataSpec,
        default_cache_root,
        ensure_cached,
        load_split,
    )
    from cell.train.trainer import (
        TrainParams,
        export_onnx,
        model_card,
        onnx_speed,
        train,
        write_card,
    )
    from rebar_common.errors import InputError

    if crop % 8:
        raise InputError(f"--crop {crop}: expected a multiple of 8")
    if out.suffix != ".onnx":
        raise InputError(f"--out {str(out)!r}: expected a .onnx path")
    t_start = time.perf_counter()
    spec = DataSpec(seed=seed)
    cache_dir = (cache if cache is not None else default_cache_root()) / spec.key()

    def log(msg: str) -> None:
        console.print(f"[dim]{time.strftime('%H:%M:%S')}[/] {msg}", highlight=False)

    log(f"data: {frames} training + {val_frames} validation frames in {cache_dir}")
    summary = ensure_cached(spec, cache_dir, frames, val_frames, workers, log)
    train_set = load_split(cache_dir, "train", frames)
    val_set = load_split(cache_dir, "val", val_frames)
    summary["negatives_train"] = int(sum(len(s.negatives) for s in train_set))
    summary["negatives_val"] = int(sum(len(s.negatives) for s in val_set))
    summary["boxes_train"] = int(sum(len(s.boxes) for s in train_set))
    summary["front_from_segmentation"] = float(
        sum(s.meta.get("front_source") == "segmentation" for s in train_set) / len(train_set)
    )
    presets: dict[str, int] = {}
    for s in train_set:
        presets[s.meta["preset"]] = presets.get(s.meta["preset"], 0) + 1
    summary["frames_per_preset"] = presets
    log(
        f"loaded {len(train_set)} frames ({summary['boxes_train']} boxes, {summary['negatives_train']} negatives)"
    )
    params = TrainParams(
        seed=seed,
        epochs=epochs,
        batch=batch,
        lr=lr,
        threads=threads,
        val_every=val_every,
        augment=replace(AugmentParams(), crop_px=crop),
    )
    log(f"training on torch {torch.__version__}, {threads} threads")
    model, result = train(train_set, val_set, params, log)
    export_onnx(model, out)
    speed = onnx_speed(out)
    command = "rebar-cell " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    card = model_card(out, command, spec, summary, params, result, speed)
    card["wall_s_total"] = round(time.perf_counter() - t_start, 1)
    card["default_detector"] = {
        "name": "grid",
        "rule": "not benched yet: run `rebar-cell bench detect --detector all` and `rebar-cell detector-card`",
        "reasons": [],
    }
    card_path = out.with_suffix(".json")
    write_card(card_path, card)
    best = result["best"] or {}
    log(
        f"wrote {out} ({speed['size_bytes'] / 1e6:.2f} MB, {speed['ms_median']:.1f} ms per 640x640 "
        f"on onnxruntime) and {card_path}; val precision {best.get('precision', 0):.4f} "
        f"recall {best.get('recall', 0):.4f}; {card['wall_s_total'] / 60:.1f} min in all"
    )


def detector_card(
    bench: Annotated[list[Path], typer.Option(help="`bench detect --detector all --json` results")],
    card: Annotated[
        Path | None, typer.Option(help="model card to update (default: the shipped one)")
    ] = None,
) -> None:
    """Record bench figures in the model card and decide the default detector from them."""
    from cell.train.card import record_bench
    from perception.detect import SHIPPED_CARD
    from rebar_common.errors import InputError

    results = []
    for p in bench:
        try:
            results.append(json.loads(p.read_text()))
        except (OSError, ValueError) as err:
            raise InputError(f"bench result {str(p)!r} is unreadable: {err}") from None
    commands = [
        f"rebar-cell bench detect --preset {r['preset']} --frames {r['frames']} --seed {r['seed']} "
        f"--detector all --layer-method {r.get('layer_method', 'semantic')}"
        for r in results
    ]
    updated = record_bench(card if card is not None else SHIPPED_CARD, results, commands)
    decision = updated["default_detector"]
    console.print(f"default detector: [bold]{decision['name']}[/]")
    for line in decision["reasons"]:
        console.print(f"  {line}", highlight=False)
