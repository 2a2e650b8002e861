"""Training smoke test (1 iteration on tiny synthetic images, export, onnxruntime) and the
typed error of `train-detector` when torch is missing."""

import builtins
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cell.train.data import AugmentParams, Sample
from rebar_common.errors import ConfigError


def _tiny_sample(rng: np.random.Generator) -> Sample:
    img = np.zeros((360, 640, 3), np.uint8)
    img[100:104, :] = rng.integers(60, 200, 3)
    img[:, 200:204] = rng.integers(60, 200, 3)
    return Sample(
        image=img,
        boxes=np.array([[202.0, 242.0, 24.0]], np.float32),
        ignore=np.zeros((0, 3), np.float32),
        negatives=np.zeros((1, 360, 640, 3), np.uint8),
        pad_left=0,
        pad_top=140,
        scale=0.5,
        gt_px=np.array([[404.0, 204.0]], np.float32),
        gt_radius_px=np.array([5.0], np.float32),
        dc_px=np.zeros((0, 2), np.float32),
        dc_radius_px=np.zeros(0, np.float32),
    )


def test_one_iteration_trains_exports_and_runs_in_onnxruntime(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from cell.train.trainer import TrainParams, export_onnx, train
    from perception.detect import OnnxDetector

    rng = np.random.default_rng(0)
    samples = [_tiny_sample(rng) for _ in range(3)]
    params = TrainParams(
        epochs=1,
        batch=2,
        threads=1,
        warmup_iters=1,
        loader_workers=0,
        augment=replace(AugmentParams(), crop_px=64),
    )
    model, result = train(samples, samples[:1], params, log=lambda _: None, max_iters=1)
    assert result["iters"] == 1 and result["best"] is not None
    path = tmp_path / "tiny.onnx"
    export_onnx(model, path)
    det = OnnxDetector(path)
    out = det.session.run(None, {det.input_name: np.zeros((1, 3, 640, 640), np.float32)})[0]
    assert out.shape == (1, 5, 6400)
    assert np.isfinite(out).all() and ((out[0, 4] >= 0) & (out[0, 4] <= 1)).all()
    assert isinstance(det.detect_image(samples[0].letterboxed()), list)


def test_train_detector_without_torch_is_a_config_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from cell.cli import train as train_cli

    real_import = builtins.__import__

    def no_torch(name: str, *args: object, **kwargs: object) -> object:
        if name == "torch" or name.startswith("torch."):
            raise ImportError("No module named 'torch'")
        return real_import(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(builtins, "__import__", no_torch)
    with pytest.raises(ConfigError, match=r"\.\[train\]"):
        train_cli.train_detector(out=tmp_path / "m.onnx")


def test_cli_module_does_not_import_torch() -> None:
    import subprocess
    import sys

    code = "import sys, cell.cli; assert 'torch' not in sys.modules, 'torch imported at CLI import'"
    subprocess.run(
        [sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2]
    )
