"""BOP datasets: what the simulator writes, the reader loads back exactly."""

import filecmp
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cell.cli import app
from drivers.sim.dataset import DEPTH_SCALE_MM, generate_dataset
from perception.bop import BopDataset
from rebar_common.errors import DatasetError


@pytest.fixture(scope="module")
def turntable(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tt")
    generate_dataset("turntable", 3, 4, out)
    return out


def test_reader_loads_what_was_written(turntable):
    ds = BopDataset(turntable)
    assert ds.scene_ids() == [0]
    assert ds.image_ids(0) == [0, 1, 2]
    im = ds.image(0, 1)
    assert im.frame.shape == (720, 1280)
    assert im.depth_scale_mm == DEPTH_SCALE_MM
    assert len(im.gt) == 1
    g = im.gt[0]
    R = g.cam_T_obj[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert 0.3 < g.cam_T_obj[2, 3] < 0.6
    assert 0.95 < g.visib_fract <= 1.0
    mask = ds.mask_visib(0, 1, 0)
    assert mask.sum() == g.info["px_count_visib"]
    # The GT centre projects from the pose origin.
    uv = im.frame.intrinsics.project(g.cam_T_obj[:3, 3][None])[0]
    np.testing.assert_allclose(uv, g.center_px, atol=1e-6)
    assert set(im.planes) == {"front"}
    model = ds.model(g.obj_id)
    assert model.name == "intersection" and len(model.symmetries) == 4
    assert model.diameter_m == pytest.approx(
        ds.models_info()[g.obj_id]["diameter"] / 1000.0, rel=1e-6
    )


def test_depth_png_roundtrip_precision(tmp_path):
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset

    out = tmp_path / "ds"
    generate_dataset("turntable", 1, 8, out)
    # Re-render the same frame with the same seed draws and compare to the PNG.
    rng = np.random.default_rng(8)
    intr = camera_preset("d435")
    group = preset_groups("turntable", 1, rng)[0]
    fs = group.frames[0]
    frame = render(
        GroupScenes(group, intr).scene_for(fs), fs.world_T_cam, intr, rng, lighting=fs.lighting
    )
    loaded = BopDataset(out).image(0, 0).frame
    valid = frame.rgbd.depth_m > 0
    np.testing.assert_array_equal(loaded.depth_m > 0, valid)
    err = np.abs(loaded.depth_m[valid] - frame.rgbd.depth_m[valid])
    assert err.max() <= DEPTH_SCALE_MM / 1000.0 / 2 + 1e-6
    np.testing.assert_array_equal(loaded.color, frame.rgbd.color)


def test_same_seed_same_bytes(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for d, seed in ((a, 2), (b, 2), (c, 3)):
        generate_dataset("shapes", 1, seed, d)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 20
    assert sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file()) == files
    _, mismatch, errors = filecmp.cmpfiles(a, b, [str(f) for f in files], shallow=False)
    assert mismatch == [] and errors == []
    _, mismatch, _ = filecmp.cmpfiles(a, c, [str(f) for f in files], shallow=False)
    assert any("rgb" in m for m in mismatch)


def test_cli_generate_viewpoint_and_view(tmp_path):
    out = tmp_path / "vp"
    res = CliRunner().invoke(
        app,
        [
            "sim",
            "generate",
            "--preset",
            "viewpoint",
            "--frames",
            "5",
            "--seed",
            "1",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    ds = BopDataset(out)
    images = list(ds)
    assert len(images) == 5
    assert all(len(im.gt) > 5 for im in images)
    assert all({"front", "back"} <= set(im.planes) for im in images)
    info = json.loads((out / "dataset_info.json").read_text())
    assert info["preset"] == "viewpoint" and info["seed"] == 1
    sheet = tmp_path / "sheet.png"
    res = CliRunner().invoke(
        app, ["sim", "view", str(out), "--out", str(sheet), "--max-images", "2"]
    )
    assert res.exit_code == 0, res.output
    assert sheet.stat().st_size > 10_000


def test_reader_errors_name_the_problem(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        BopDataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="split"):
        BopDataset(tmp_path / "empty")
    root = tmp_path / "broken"
    (root / "test" / "000000").mkdir(parents=True)
    (root / "test" / "000000" / "scene_camera.json").write_text("{not json")
    ds = BopDataset(root)
    with pytest.raises(DatasetError, match="not valid JSON"):
        ds.image(0, 0)
    (root / "test" / "000000" / "scene_camera.json").write_text(
        '{"0": {"cam_K": [1,0,1,0,1,1,0,0,1], "depth_scale": 1}}'
    )
    ds = BopDataset(root)
    with pytest.raises(DatasetError, match="missing image"):
        ds.image(0, 0)
    with pytest.raises(DatasetError, match="no image 7"):
        ds.image(0, 7)


def test_cli_rejects_unknown_preset(tmp_path):
    import subprocess
    import sys

    from cell.cli import main

    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "cell.cli",
            "sim",
            "generate",
            "--preset",
            "nope",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2
    assert "--preset 'nope'" in res.stderr
    assert main is not None


def test_gt_info_counts_the_part_cut_off_by_the_border_as_bop_does(tmp_path):
    """BOP (bop_toolkit calc_gt_info): px_count_all counts the whole silhouette, rendered in
    an enlarged canvas, and bbox_obj is its unclipped box; visib_fract = visib / all.
    bbox_visib and mask_visib stay inside the image."""
    out = tmp_path / "vp"
    generate_dataset("viewpoint", 1, 1, out)
    ds = BopDataset(out)
    im = next(iter(ds))
    H, W = im.frame.shape
    straddling = 0
    for g in im.gt:
        info = g.info
        x, y, w, h = info["bbox_obj"]
        xv, yv, wv, hv = info["bbox_visib"]
        assert 0 <= xv and 0 <= yv and xv + wv <= W and yv + hv <= H
        assert ds.mask_visib(im.scene_id, im.im_id, g.gt_index).sum() == info["px_count_visib"]
        assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
        assert x <= xv and y <= yv and x + w >= xv + wv and y + h >= yv + hv
        if x < 0 or y < 0 or x + w > W or y + h > H:
            straddling += 1
            # Cut off by the border: more pixels in all than the image holds of it.
            assert info["px_count_all"] > info["px_count_in_image"]
            assert info["visib_fract"] < info["px_count_visib"] / info["px_count_in_image"]
        else:
            assert info["px_count_all"] == info.get("px_count_in_image", info["px_count_all"])
    assert straddling >= 2, "no object's bbox_obj extends past the image border"
