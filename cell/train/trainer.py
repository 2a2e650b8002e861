"""Training loop, validation, ONNX export and model card of the intersection detector.

Imported only by `rebar-cell train-detector` (torch is the optional `train` extra).
Reproducible from its seed: torch's generator is seeded, and every crop's augmentation
draws from `np.random.default_rng([seed, epoch, position])`, so the data order and the
augmentations do not depend on worker scheduling.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import torch

from cell.train.data import (
    INPUT_PX,
    AugmentParams,
    DataSpec,
    Sample,
    augment,
    encode_targets,
    ray_grid,
)
from cell.train.model import STRIDE, ExportWrapper, IntersectionNet, count_macs, detection_loss
from rebar_common.errors import InputError

CONF_THRESHOLD = 0.25  # OnnxDetector's defaults: validation scores what the cell will run
IOU_THRESHOLD = 0.45


@dataclass(frozen=True)
class TrainParams:
    seed: int = 0
    epochs: int = 14
    batch: int = 16
    lr: float = 3e-3
    weight_decay: float = 5e-4
    warmup_iters: int = 150
    negative_share: float = 0.3  # of the crops in an epoch: top-layer images of non-cage planes
    threads: int = 2
    val_every: int = 3  # epochs
    loader_workers: int = 1  # augmentation in a worker process, overlapped with the step
    width: int = 1
    stride4_lateral: bool = True  # stride-4 features folded into the head (see model.py)
    offset_weight: float = 2.0  # centre offsets weigh double: the bench matches within ~5 px
    augment: AugmentParams = field(default_factory=AugmentParams)


class _CropSet(torch.utils.data.Dataset[tuple[torch.Tensor, ...]]):
    """Epoch-indexed crops: item k of epoch e is fully determined by (seed, e, k)."""

    def __init__(self, samples: list[Sample], params: TrainParams) -> None:
        self.samples = samples
        self.params = params
        self.items: list[tuple[int, int | None]] = []
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        rng = np.random.default_rng([self.params.seed, 104729, epoch])
        pos: list[tuple[int, int | None]] = [(i, None) for i in range(len(self.samples))]
        neg_all = [(i, k) for i, s in enumerate(self.samples) for k in range(len(s.negatives))]
        n_neg = min(
            len(neg_all),
            round(len(pos) * self.params.negative_share / (1 - self.params.negative_share)),
        )
        neg = [neg_all[j] for j in rng.choice(len(neg_all), n_neg, replace=False)] if n_neg else []
        items = pos + neg
        self.items = [items[j] for j in rng.permutation(len(items))]
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> tuple[torch.Tensor, ...]:
        i, neg = self.items[k]
        rng = np.random.default_rng([self.params.seed, self.epoch, k])
        crop = augment(self.samples[i], neg, rng, self.params.augment)
        t = encode_targets(crop, STRIDE)
        img = torch.from_numpy(np.ascontiguousarray(crop.image.transpose(2, 0, 1))).float() / 255.0
        rays = ray_grid(crop.image.shape[0], STRIDE, crop.principal_px, crop.focal_px)
        return (
            img,
            torch.from_numpy(rays),
            torch.from_numpy(t.heat),
            torch.from_numpy(t.heat_weight),
            torch.from_numpy(t.offset),
            torch.from_numpy(t.log_size),
            torch.from_numpy(t.reg_weight),
        )


def _decode(output: npt.NDArray[np.float32], sample: Sample) -> npt.NDArray[np.float64]:
    """Centres in original pixels of a 1x5xN output, as `OnnxDetector.decode` does."""
    pred = output[0].T
    scores = pred[:, 4]
    keep = scores >= CONF_THRESHOLD
    pred, scores = pred[keep], scores[keep]
    if len(pred) == 0:
        return np.zeros((0, 2))
    boxes = [[float(c - w / 2), float(r - h / 2), float(w), float(h)] for c, r, w, h in pred[:, :4]]
    idx = np.asarray(
        cv2.dnn.NMSBoxes(boxes, [float(s) for s in scores], CONF_THRESHOLD, IOU_THRESHOLD),
        dtype=int,
    ).reshape(-1)
    cx = (pred[idx, 0] - sample.pad_left) / sample.scale
    cy = (pred[idx, 1] - sample.pad_top) / sample.scale
    return np.stack([cx, cy], axis=1).astype(np.float64)


def validate(model: ExportWrapper, samples: list[Sample]) -> dict[str, Any]:
    """Bench-style precision/recall on the validation frames' top-layer images, and how
    often a non-cage plane gets >= 4 detections (the semantic search would accept it)."""
    from perception.detection_metrics import match_centres

    model.eval()
    tp = fp = fn = 0
    errors: list[float] = []
    neg_dets: list[int] = []
    with torch.no_grad():
        for s in samples:
            for k, img in enumerate([s.image, *s.negatives]):
                x = (
                    torch.from_numpy(
                        np.ascontiguousarray(s.letterboxed(img).transpose(2, 0, 1))[None]
                    ).float()
                    / 255.0
                )
                centres = _decode(model(x).numpy(), s)
                if k == 0:
                    m = match_centres(centres, s.gt_px, s.gt_radius_px, s.dc_px, s.dc_radius_px)
                    tp += m.tp
                    fp += len(m.false_positives)
                    fn += len(m.missed)
                    errors += m.errors_px.tolist()
                else:
                    neg_dets.append(len(centres))
    model.train()
    return {
        "precision": tp / (tp + fp) if tp + fp else 0.0,
        "recall": tp / (tp + fn) if tp + fn else 0.0,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "center_err_px_mean": float(np.mean(errors)) if errors else None,
        "negative_images": len(neg_dets),
        "negative_detections_mean": float(np.mean(neg_dets)) if neg_dets else 0.0,
        "negative_images_with_4plus": int(sum(d >= 4 for d in neg_dets)),
    }


def train(
    train_samples: list[Sample],
    val_samples: list[Sample],
    params: TrainParams,
    log: Callable[[str], None] = print,
    max_iters: int | None = None,
) -> tuple[ExportWrapper, dict[str, Any]]:
    """Train from scratch; returns the best (by validation F1) model and the history."""
    if not train_samples:
        raise InputError("no training samples")
    if params.epochs < 1 or params.batch < 1:
        raise InputError(f"epochs={params.epochs}, batch={params.batch}: expected >= 1")
    torch.set_num_threads(params.threads)
    torch.manual_seed(params.seed)
    net = IntersectionNet(params.width, params.stride4_lateral)
    model = ExportWrapper(net, INPUT_PX)
    data = _CropSet(train_samples, params)
    data.set_epoch(0)
    iters_per_epoch = max(1, len(data) // params.batch)
    total_iters = iters_per_epoch * params.epochs if max_iters is None else max_iters
    opt = torch.optim.AdamW(net.parameters(), lr=params.lr, weight_decay=params.weight_decay)

    def lr_at(it: int) -> float:
        # Linear warm-up, then cosine annealing to 2 % (paper 000 §3.1.3 uses cosine decay).
        if it < params.warmup_iters:
            return params.lr * (it + 1) / params.warmup_iters
        q = (it - params.warmup_iters) / max(1, total_iters - params.warmup_iters)
        return params.lr * (0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * min(q, 1.0))))

    history: list[dict[str, Any]] = []
    best: tuple[float, dict[str, torch.Tensor], dict[str, Any]] | None = None
    it = 0
    t0 = time.perf_counter()
    net.train()
    for epoch in range(params.epochs):
        data.set_epoch(epoch)
        loader = torch.utils.data.DataLoader(
            data,
            batch_size=params.batch,
            shuffle=False,
            num_workers=params.loader_workers,
            drop_last=True,
        )
        running: dict[str, float] = {"loss": 0.0, "focal": 0.0, "offset": 0.0, "size": 0.0}
        n = 0
        for batch in loader:
            img, rays, heat, hw, off, ls, rw = batch
            for g in opt.param_groups:
                g["lr"] = lr_at(it)
            out = net(img, rays)
            loss, parts = detection_loss(
                out, heat, hw, off, ls, rw, offset_weight=params.offset_weight
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            running["loss"] += float(loss.detach())
            for k, v in parts.items():
                running[k] += v
            n += 1
            it += 1
            if it % 50 == 0:
                log(
                    f"epoch {epoch + 1}/{params.epochs} iter {it}/{total_iters} loss {running['loss'] / n:.4f} "
                    f"(focal {running['focal'] / n:.4f} offset {running['offset'] / n:.4f} size {running['size'] / n:.4f}) "
                    f"lr {lr_at(it):.2e} {time.perf_counter() - t0:.0f} s"
                )
            if it >= total_iters:
                break
        entry: dict[str, Any] = {
            "epoch": epoch + 1,
            "iters": it,
            "elapsed_s": time.perf_counter() - t0,
        }
        entry.update({k: v / max(n, 1) for k, v in running.items()})
        last = epoch == params.epochs - 1 or it >= total_iters
        if val_samples and ((epoch + 1) % params.val_every == 0 or last):
            v = validate(model, val_samples)
            entry["val"] = v
            f1 = 2 * v["precision"] * v["recall"] / max(v["precision"] + v["recall"], 1e-9)
            # Non-cage planes with >= 4 detections would be taken for the tying layer.
            score = f1 - 0.01 * v["negative_images_with_4plus"]
            log(
                f"epoch {epoch + 1}: val precision {v['precision']:.4f} recall {v['recall']:.4f} "
                f"centre err {v['center_err_px_mean'] or 0:.2f} px, negatives with >=4 dets "
                f"{v['negative_images_with_4plus']}/{v['negative_images']}"
            )
            if best is None or score >= best[0]:
                best = (
                    score,
                    {k: t.detach().clone() for k, t in model.state_dict().items()},
                    {"epoch": epoch + 1, **v},
                )
        history.append(entry)
        if it >= total_iters:
            break
    if best is not None:
        model.load_state_dict(best[1])
    model.eval()
    return model, {
        "history": history,
        "iters": it,
        "train_s": time.perf_counter() - t0,
        "best": None if best is None else best[2],
        "macs_640": count_macs(net, INPUT_PX),
        "parameters": int(sum(p.numel() for p in net.parameters())),
    }


def export_onnx(model: ExportWrapper, path: Path) -> None:
    """Fixed 1x3x640x640 input named like ultralytics' (`images` -> `output0`), opset 17."""
    path.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    dummy = torch.zeros(1, 3, INPUT_PX, INPUT_PX)
    torch.onnx.export(
        model,
        (dummy,),
        str(path),
        input_names=["images"],
        output_names=["output0"],
        opset_version=17,
        dynamo=False,
    )


def onnx_speed(path: Path, runs: int = 30) -> dict[str, Any]:
    """Median ms of one 640x640 inference through onnxruntime as `OnnxDetector` sets it up."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    x = np.random.default_rng(0).random((1, 3, INPUT_PX, INPUT_PX), dtype=np.float32)
    out = sess.run(None, {name: x})[0]
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        sess.run(None, {name: x})
        times.append((time.perf_counter() - t0) * 1e3)
    return {
        "ms_median": float(np.median(times)),
        "ms_p90": float(np.percentile(times, 90)),
        "runs": runs,
        "output_shape": list(out.shape),
        "size_bytes": path.stat().st_size,
        "onnxruntime": ort.__version__,
        "machine": f"{platform.machine()}, {__import__('os').cpu_count()} CPUs",
    }


def model_card(
    out: Path,
    command: str,
    spec: DataSpec,
    data_summary: dict[str, Any],
    params: TrainParams,
    result: dict[str, Any],
    speed: dict[str, Any],
) -> dict[str, Any]:
    return {
        "model": out.name,
        "format": "ONNX opset 17, input images 1x3x640x640 float RGB /255 (letterbox, grey 114), "
        "output output0 1x5x6400: cx, cy, w, h (input px), score (class 'intersection')",
        "classes": ["intersection"],
        "command": command,
        "torch": torch.__version__,
        "data": {
            "source": "drivers.sim renderer, camera preset " + spec.camera,
            "spec": asdict(spec),
            "presets": "viewpoint 0.25, diameter 0.15, occlusion 0.20, random 0.40; half the frames with widened bar bow/jitter/tilt, clutter, materials and lighting",
            "positives": "top-layer image of the candidate plane matching the GT front layer (real plane search), else of the GT plane",
            "negatives": "top-layer images of the other candidate planes with < 1 % cage-bar pixels (boards, walls, ground, clutter); back layer excluded",
            "labels": "bench-counted crossings (visib >= 0.5, >= max(12 px, 3.5 bar diameters) inside the image) as boxes of side max(16 px, 6 bar diameters); other crossings in view are don't-care (no loss)",
            "seed_streams": "np.random.default_rng([seed, 7919, index]); validation index + 1000000 (bench uses default_rng(seed))",
            **data_summary,
        },
        "training": {
            "params": asdict(params),
            "iters": result["iters"],
            "wall_s": round(result["train_s"], 1),
            "history": result["history"],
            "best_epoch": None if result["best"] is None else result["best"]["epoch"],
        },
        "validation": result["best"],
        "network": {
            "architecture": "cell.train.model.IntersectionNet: depthwise-separable backbone to stride 32, top-down merge to stride 8, CenterNet heat map + offsets + log side; 3x3 max-pool peak extraction in the graph",
            "parameters": result["parameters"],
            "gmac_640": round(result["macs_640"] / 1e9, 3),
        },
        "onnxruntime": speed,
    }


def write_card(path: Path, card: dict[str, Any]) -> None:
    path.write_text(json.dumps(card, indent=1) + "\n")
