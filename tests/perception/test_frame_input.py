"""`rebar-cell perceive` input files: every bad camera record, depth scale, image shape,
dtype, size or file is a typed error naming the file and the field; a depth scale that
looks wrong is a warning (log + the JSON output), not a silent "0 intersections"."""

from __future__ import annotations

import json
import logging
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cell.cli import app
from perception.bop import BopDataset, FrameFileError, image_header_shape, load_frame_files
from perception.frames import depth_plausibility_warnings
from rebar_common.errors import DatasetError, FrameError, InputError

H, W = 48, 64
K = [60.0, 0.0, 32.0, 0.0, 60.0, 24.0, 0.0, 0.0, 1.0]
SCALE = 0.1  # mm per count, as the simulator writes


def _files(
    tmp: Path,
    camera: object | None = None,
    depth_m: float = 0.6,
    depth: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
) -> tuple[Path, Path, Path]:
    rgb_p, depth_p, cam_p = tmp / "rgb.png", tmp / "depth.png", tmp / "camera.json"
    img = rgb if rgb is not None else np.full((H, W, 3), 90, np.uint8)
    assert cv2.imwrite(str(rgb_p), img)
    raw = depth if depth is not None else np.full((H, W), round(depth_m * 1000 / SCALE), np.uint16)
    assert cv2.imwrite(str(depth_p), raw)
    rec = {"cam_K": K, "depth_scale": SCALE} if camera is None else camera
    cam_p.write_text(json.dumps(rec))
    return rgb_p, depth_p, cam_p


def _perceive(tmp: Path, rgb: Path, depth: Path, cam: Path, *extra: str):
    out = tmp / "out.json"
    args = ["perceive", "--rgb", str(rgb), "--depth", str(depth), "--camera", str(cam)]
    args += ["--out", str(out), "--detector", "grid", "--no-pose", *extra]
    return CliRunner().invoke(app, args), out


@pytest.mark.parametrize(
    "value, why",
    [("abc", "number"), (None, "number"), (-0.1, "positive"), (0, "positive"), (True, "number")],
)
def test_cli_bad_depth_scale_is_a_typed_error_naming_file_and_field(tmp_path, value, why):
    rgb, depth, cam = _files(tmp_path, {"cam_K": K, "depth_scale": value})
    res, _ = _perceive(tmp_path, rgb, depth, cam)
    assert isinstance(res.exception, InputError), res.exception
    msg = str(res.exception)
    assert str(cam) in msg and "depth_scale" in msg and why in msg


def test_cli_missing_depth_scale_is_an_error_not_a_default(tmp_path):
    rgb, depth, cam = _files(tmp_path, {"cam_K": K})
    res, out = _perceive(tmp_path, rgb, depth, cam)
    assert isinstance(res.exception, InputError), (res.exception, res.output)
    assert str(cam) in str(res.exception) and "depth_scale" in str(res.exception)
    assert "missing" in str(res.exception)
    assert not out.exists()


@pytest.mark.parametrize(
    "cam_k",
    [
        "[60, 0, 32, 0, 60, 24, 0, 0, 1]",
        [60.0, 0.0, 32.0, 0.0, 60.0, 24.0, 0.0, 0.0],
        [[60.0, 0.0], [0.0, 60.0]],
        ["a", 0, 32, 0, 60, 24, 0, 0, 1],
        None,
        {"fx": 60},
    ],
)
def test_cli_bad_cam_k_is_a_typed_error(tmp_path, cam_k):
    rgb, depth, cam = _files(tmp_path, {"cam_K": cam_k, "depth_scale": SCALE})
    res, _ = _perceive(tmp_path, rgb, depth, cam)
    assert isinstance(res.exception, InputError), res.exception
    assert str(cam) in str(res.exception) and "cam_K" in str(res.exception)


def test_cam_k_3x3_nested_list_is_accepted(tmp_path):
    rgb, depth, cam = _files(
        tmp_path, {"cam_K": np.asarray(K).reshape(3, 3).tolist(), "depth_scale": SCALE}
    )
    loaded = load_frame_files(rgb, depth, cam)
    assert loaded.frame.intrinsics.fx == 60.0 and loaded.warnings == []
    assert loaded.depth_scale_mm == SCALE
    np.testing.assert_allclose(loaded.frame.depth_m, 0.6, atol=1e-6)


def test_dataset_bad_camera_records_name_file_and_field(tmp_path):
    scene = tmp_path / "ds" / "test" / "000000"
    (scene / "rgb").mkdir(parents=True)
    (scene / "depth").mkdir()
    _files(tmp_path)
    (tmp_path / "rgb.png").rename(scene / "rgb" / "000000.png")
    (tmp_path / "depth.png").rename(scene / "depth" / "000000.png")
    cam_json = scene / "scene_camera.json"
    for rec, field in (
        ({"cam_K": "60 0 32 0 60 24 0 0 1", "depth_scale": SCALE}, "cam_K"),
        ({"cam_K": K, "depth_scale": "abc"}, "depth_scale"),
        ({"cam_K": K, "depth_scale": None}, "depth_scale"),
        ({"cam_K": K}, "depth_scale"),
    ):
        cam_json.write_text(json.dumps({"0": rec}))
        with pytest.raises(DatasetError) as info:
            BopDataset(tmp_path / "ds").image(0, 0)
        assert str(cam_json) in str(info.value) and field in str(info.value)
        assert "image 0" in str(info.value)


def test_cli_mismatched_sizes_name_both_files(tmp_path):
    rgb, depth, cam = _files(tmp_path, rgb=np.zeros((H, W + 2, 3), np.uint8))
    res, _ = _perceive(tmp_path, rgb, depth, cam)
    assert isinstance(res.exception, FrameError), res.exception
    assert str(rgb) in str(res.exception) and str(depth) in str(res.exception)


@pytest.mark.parametrize(
    "raw, what",
    [
        (np.full((H, W), 100, np.uint8), "uint8"),
        (np.full((H, W, 3), 6000, np.uint16), "3 channels"),
    ],
)
def test_cli_depth_of_the_wrong_kind_names_the_file(tmp_path, raw, what):
    rgb, depth, cam = _files(tmp_path, depth=raw)
    res, _ = _perceive(tmp_path, rgb, depth, cam)
    assert isinstance(res.exception, FrameError), res.exception
    assert str(depth) in str(res.exception) and what in str(res.exception)


def test_unreadable_files_are_typed_errors_naming_the_file(tmp_path):
    rgb, depth, cam = _files(tmp_path)
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    for args in (
        (tmp_path / "missing.png", depth, cam),
        (rgb, tmp_path / "junk.png", cam),
        (rgb, depth, tmp_path / "missing.json"),
    ):
        res, _ = _perceive(tmp_path, *args)
        assert isinstance(res.exception, InputError), res.exception
        bad = next(str(a) for a in args if "missing" in a.name or "junk" in a.name)
        assert bad in str(res.exception)
    (tmp_path / "bad.json").write_text("{not json")
    res, _ = _perceive(tmp_path, rgb, depth, tmp_path / "bad.json")
    assert isinstance(res.exception, InputError) and "bad.json" in str(res.exception)


def _png_header_only(path: Path, width: int, height: int, bit_depth: int = 16) -> Path:
    """A PNG with a valid IHDR chunk (and a truncated body): enough to read its size."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    chunk += struct.pack(">I", zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk + b"\x00\x00\x00\x00IDAT")
    return path


def test_huge_images_are_refused_from_the_header_before_decoding(tmp_path):
    rgb, depth, cam = _files(tmp_path)
    huge = _png_header_only(tmp_path / "huge.png", 8000, 8000)
    assert image_header_shape(huge) == (8000, 8000)
    assert image_header_shape(rgb) == (H, W)
    res, _ = _perceive(tmp_path, rgb, huge, cam)
    assert isinstance(res.exception, FrameError), res.exception
    msg = str(res.exception)
    assert str(huge) in msg and "8000x8000" in msg and "limit" in msg
    # The limit is configurable: a tight one refuses the small frame too.
    with pytest.raises(FrameFileError, match="limit"):
        load_frame_files(rgb, depth, cam, max_pixels=H * W - 1)
    res, _ = _perceive(tmp_path, rgb, depth, cam, "--max-image-pixels", str(H * W - 1))
    assert isinstance(res.exception, FrameError) and "limit" in str(res.exception)


def test_jpeg_header_size_is_read_too(tmp_path):
    p = tmp_path / "c.jpg"
    assert cv2.imwrite(str(p), np.zeros((30, 50, 3), np.uint8))
    assert image_header_shape(p) == (30, 50)


@pytest.mark.parametrize(
    "scale, factor, direction",
    [(1.0, "10", "large"), (0.01, "10", "small"), (100.0, "1000", "large")],
)
def test_depth_scale_off_by_a_power_of_ten_warns_with_the_factor(
    tmp_path, scale, factor, direction
):
    rgb, depth, cam = _files(tmp_path, {"cam_K": K, "depth_scale": scale})
    if scale == 100.0:
        # 1000x: metres would be read as kilometres; RGBDFrame refuses that outright, and
        # the error names the files and the factor.
        with pytest.raises(FrameFileError, match=rf"{factor}x too {direction}") as info:
            load_frame_files(rgb, depth, cam)
        assert str(cam) in str(info.value) and "depth_scale" in str(info.value)
        return
    loaded = load_frame_files(rgb, depth, cam)
    assert len(loaded.warnings) == 1
    w = loaded.warnings[0]
    assert f"{factor}x too {direction}" in w and "depth_scale" in w and str(depth) in w


def test_saturated_depth_warns():
    raw = np.full((H, W), 65535, np.uint16)
    raw[:2] = 6000
    (w,) = depth_plausibility_warnings(raw, SCALE, source="d.png")
    assert "saturat" in w and "d.png" in w
    assert depth_plausibility_warnings(np.full((H, W), 6000, np.uint16), SCALE) == []
    assert depth_plausibility_warnings(np.zeros((H, W), np.uint16), SCALE) == []


def test_cli_warns_in_the_log_and_in_the_json(tmp_path, caplog):
    rgb, depth, cam = _files(tmp_path, {"cam_K": K, "depth_scale": 1.0})
    with caplog.at_level(logging.WARNING):
        res, out = _perceive(tmp_path, rgb, depth, cam)
    assert res.exit_code == 0, (res.output, res.exception)
    (rec,) = json.loads(out.read_text())
    assert any("10x too large" in w for w in rec["warnings"])
    assert any("10x too large" in r.getMessage() for r in caplog.records)
    rgb, depth, cam = _files(tmp_path)
    res, out = _perceive(tmp_path, rgb, depth, cam)
    assert res.exit_code == 0, (res.output, res.exception)
    assert json.loads(out.read_text())[0]["warnings"] == []


def test_cli_min_range_reaches_the_frame_and_a_bad_one_is_named(tmp_path, perceived_min_ranges):
    """A recording does not say its camera's minimum range; `--min-range-m` tells
    perception (the bars it looks for in front of the layer are sized by it)."""
    rgb, depth, cam = _files(tmp_path)
    res, _ = _perceive(tmp_path, rgb, depth, cam, "--min-range-m", "0.5")
    assert res.exit_code == 0, res.output
    res, _ = _perceive(tmp_path, rgb, depth, cam)
    assert res.exit_code == 0, res.output
    assert perceived_min_ranges == [0.5, None]
    for bad in ("-0.2", "nan"):
        res, _ = _perceive(tmp_path, rgb, depth, cam, "--min-range-m", bad)
        assert isinstance(res.exception, InputError) and "--min-range-m" in str(res.exception)
