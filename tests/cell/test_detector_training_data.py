"""Training data of the intersection detector (no torch): labels, seeds, negatives, errors,
augmentation geometry and the measured default-detector rule."""

import json
from pathlib import Path

import numpy as np
import pytest

from cell.train.card import decide_default, record_bench
from cell.train.data import (
    RAY_CENTRE_PX,
    RAY_FOCAL_PX,
    VAL_INDEX_OFFSET,
    AugmentParams,
    Crop,
    DataSpec,
    Sample,
    augment,
    encode_targets,
    ensure_cached,
    ray_grid,
    render_sample,
    sample_rng,
)
from perception.detect import default_detector_name
from rebar_common.errors import DatasetError, InputError

SPEC = DataSpec(seed=3)


@pytest.fixture(scope="module")
def sample() -> Sample:
    return render_sample(SPEC, 4, "train")


def test_boxes_land_on_ground_truth_crossings(sample: Sample) -> None:
    assert len(sample.boxes) >= 4
    # Letterbox boxes are the bench-counted GT centres mapped through the letterbox.
    lb = sample.gt_px * sample.scale + np.array([sample.pad_left, sample.pad_top])
    np.testing.assert_allclose(sample.boxes[:, :2], lb, atol=1e-3)
    assert (sample.boxes[:, 2] >= SPEC.min_box_px * sample.scale - 1e-6).all()
    # ...and each centre sits on bar pixels of the top-layer image (not on blacked-out
    # background): both bars cross there.
    full = sample.letterboxed()
    on_bar = 0
    for cx, cy, _ in sample.boxes:
        win = full[int(cy) - 2 : int(cy) + 3, int(cx) - 2 : int(cx) + 3]
        on_bar += int((win.max(axis=2) > 0).mean() > 0.5)
    assert on_bar >= 0.9 * len(sample.boxes)
    # A don't-care crossing is never also a positive.
    if len(sample.ignore):
        d = np.linalg.norm(sample.boxes[:, None, :2] - sample.ignore[None, :, :2], axis=2)
        assert d.min() > 1.0


def test_same_seed_same_sample_other_index_differs(sample: Sample) -> None:
    again = render_sample(SPEC, 4, "train")
    np.testing.assert_array_equal(again.image, sample.image)
    np.testing.assert_array_equal(again.boxes, sample.boxes)
    assert again.meta == sample.meta
    a = sample_rng(SPEC.seed, 4, "train").random(4)
    b = sample_rng(SPEC.seed, 4, "val").random(4)  # validation streams are disjoint
    c = sample_rng(SPEC.seed + 1, 4, "train").random(4)
    assert not np.allclose(a, b) and not np.allclose(a, c)
    # ...and from the bench's default_rng(seed) streams
    assert not np.allclose(a, np.random.default_rng(SPEC.seed).random(4))


def test_negatives_have_no_boxes(sample: Sample) -> None:
    assert len(sample.negatives) >= 1
    rng = np.random.default_rng(0)
    for k in range(len(sample.negatives)):
        crop = augment(sample, k, rng)
        assert len(crop.boxes) == 0
        t = encode_targets(crop)
        assert t.heat.max() == 0.0 and t.reg_weight.sum() == 0.0


def test_augment_moves_boxes_with_the_image() -> None:
    # A synthetic sample with one bright cross at a known box centre: wherever the random
    # scale/rotation/flip put it, the transformed box centre is on it.
    img = np.zeros((360, 640, 3), np.uint8)
    cx, cy = 300.0, 180.0 + 140.0  # letterbox px (content starts at row 140)
    img[178:183, 280:321] = 200
    img[160:201, 298:303] = 200
    s = Sample(
        image=img,
        boxes=np.array([[cx + 0.5, cy + 0.5, 40.0]], np.float32),
        ignore=np.zeros((0, 3), np.float32),
        negatives=np.zeros((0, 360, 640, 3), np.uint8),
        pad_left=0,
        pad_top=140,
        scale=0.5,
        gt_px=np.zeros((0, 2), np.float32),
        gt_radius_px=np.zeros(0, np.float32),
        dc_px=np.zeros((0, 2), np.float32),
        dc_radius_px=np.zeros(0, np.float32),
    )
    params = AugmentParams(crop_px=128, near_box_prob=1.0, jitter_prob=0.0, cutout_prob=0.0)
    rng = np.random.default_rng(1)
    seen = 0
    for _ in range(10):
        crop = augment(s, None, rng, params)
        if len(crop.boxes):
            bx, by, _side = crop.boxes[0]
            assert crop.image[int(by), int(bx)].max() > 100
            # The viewing ray of the crossing keeps its angle through the augmentation.
            r_crop = np.hypot(bx - crop.principal_px[0], by - crop.principal_px[1]) / crop.focal_px
            r_lb = np.hypot(cx + 0.5 - RAY_CENTRE_PX, cy + 0.5 - RAY_CENTRE_PX) / RAY_FOCAL_PX
            assert r_crop == pytest.approx(r_lb, rel=1e-4)
            seen += 1
    assert seen >= 5
    t = encode_targets(
        Crop(
            np.zeros((64, 64, 3), np.uint8),
            np.array([[20.0, 36.0, 16.0]], np.float32),
            np.zeros((0, 3), np.float32),
        )
    )
    assert t.heat[4, 2] == 1.0 and t.heat.sum() > 1.0
    rays = ray_grid(64, 8, (32.0, 32.0), 100.0)
    assert rays.shape == (2, 8, 8)
    np.testing.assert_allclose(rays[:, 0, 0], [(4 - 32) / 100, (4 - 32) / 100])
    np.testing.assert_allclose(t.offset[:, 4, 2], [20 / 8 - 2, 36 / 8 - 4])
    np.testing.assert_allclose(t.log_size[4, 2], np.log(2.0))


def test_bad_arguments_raise_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError):
        sample_rng(0, -1, "train")
    with pytest.raises(InputError):
        sample_rng(0, VAL_INDEX_OFFSET, "train")
    with pytest.raises(InputError):
        ensure_cached(SPEC, tmp_path, 0, 1)
    with pytest.raises(InputError):
        ensure_cached(SPEC, tmp_path, 1, 0, workers=0)
    with pytest.raises(InputError):
        render_sample(DataSpec(camera="no_such_camera"), 0, "train")
    with pytest.raises(InputError):
        encode_targets(
            Crop(
                np.zeros((60, 60, 3), np.uint8),
                np.zeros((0, 3), np.float32),
                np.zeros((0, 3), np.float32),
            )
        )
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(DatasetError):
        Sample.load(bad)
    # A cache made with another spec is refused rather than silently mixed.
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "spec.json").write_text(json.dumps({"seed": 99}))
    with pytest.raises(DatasetError):
        ensure_cached(SPEC, tmp_path / "c", 1, 0)


def test_sample_round_trips_through_the_cache(sample: Sample, tmp_path: Path) -> None:
    path = tmp_path / "s.npz"
    sample.save(path)
    back = Sample.load(path)
    np.testing.assert_array_equal(back.image, sample.image)
    np.testing.assert_array_equal(back.negatives, sample.negatives)
    assert back.meta == sample.meta and back.pad_top == sample.pad_top


def _bench(preset: str, grid: tuple[float, float, float], onnx: tuple[float, float, float]) -> dict:
    def det(p: float, r: float, ms: float) -> dict:
        return {
            "precision": p,
            "recall": r,
            "ms_per_frame_median": ms,
            "center_err_px_mean": 1.0,
            "s_order_correct_rate": 1.0,
            "tp": 1,
            "fp": 0,
            "fn": 0,
        }

    return {
        "preset": preset,
        "seed": 1,
        "frames": 10,
        "detectors": {"grid": det(*grid), "onnx": det(*onnx)},
    }


def test_default_detector_is_decided_by_measurement(tmp_path: Path) -> None:
    better = [
        _bench("viewpoint", (0.98, 0.98, 100), (1.0, 1.0, 90)),
        _bench("occlusion", (0.98, 0.98, 100), (0.99, 0.99, 90)),
    ]
    assert decide_default(better)["name"] == "onnx"
    worse_once = [*better, _bench("diameter", (1.0, 1.0, 100), (1.0, 0.97, 90))]
    assert decide_default(worse_once)["name"] == "grid"
    too_slow = [_bench("viewpoint", (0.9, 0.9, 100), (1.0, 1.0, 200))]
    assert decide_default(too_slow)["name"] == "grid"
    with pytest.raises(InputError):
        decide_default([{"preset": "viewpoint", "seed": 0, "detectors": {"grid": {}}}])
    # The card records it; the one default function reads it, falling back to grid.
    model, card = tmp_path / "m.onnx", tmp_path / "m.json"
    card.write_text("{}")
    assert default_detector_name(card, model) == "grid"  # no model file
    model.write_bytes(b"x")
    record_bench(card, better, ["cmd"])
    assert default_detector_name(card, model) == "onnx"
    record_bench(card, worse_once, ["cmd"])
    assert default_detector_name(card, model) == "grid"
    card.write_text("not json")
    assert default_detector_name(card, model) == "grid"
