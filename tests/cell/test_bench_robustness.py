"""`bench robustness` and the simulator's robustness conditions (drivers.sim.conditions)."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
from typer.testing import CliRunner

from cell.bench.robustness import METRICS, parse_seeds
from cell.cli import app
from drivers.sim.conditions import CONDITIONS, condition_rng, draw_condition, render_condition
from drivers.sim.noise import DepthNoise
from drivers.sim.presets import GroupScenes, preset_groups
from drivers.sim.render import render
from perception.camera_presets import DEPTH_ONLY_CAMERAS, camera_preset

SCALE = 0.25


def _render(name: str, seed: int, frames: int = 1):
    rng = condition_rng(name, seed)
    cs = draw_condition(name, frames, rng)
    return cs, list(render_condition(cs, rng, SCALE))


def test_bench_robustness_json_layout(tmp_path):
    out = tmp_path / "r.json"
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "robustness",
            "--frames",
            "1",
            "--seeds",
            "0",
            "--conditions",
            "single_layer,occ_pipe",
            "--scale",
            "0.5",
            "--json",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert set(data["conditions"]) == {"single_layer", "occ_pipe"}
    for c in data["conditions"].values():
        assert set(METRICS) <= set(c)
        assert c["frames"] == 1
        for m in METRICS[:-1]:
            assert 0.0 <= c[m] <= (100.0 if m == "adds_01d_pct" else 1.0)
        assert c["ms_per_frame_median"] > 0
    assert set(data["worst"]) == set(METRICS)
    for m in METRICS:
        vals = [c[m] for c in data["conditions"].values()]
        assert data["worst"][m] == (max(vals) if m == "ms_per_frame_median" else min(vals))
    assert data["frames_total"] == 2
    assert data["crossings_total"] == sum(c["crossings"] for c in data["conditions"].values())


def test_bench_robustness_rejects_unknown_condition():
    res = CliRunner().invoke(
        app, ["bench", "robustness", "--frames", "1", "--seeds", "0", "--conditions", "nope"]
    )
    assert res.exit_code != 0


def test_parse_seeds():
    assert parse_seeds("0-2") == [0, 1, 2]
    assert parse_seeds("3") == [3]
    assert parse_seeds("0,4-5") == [0, 4, 5]


@pytest.mark.parametrize("name", list(CONDITIONS))
def test_condition_renders(name):
    cs, frames = _render(name, 0)
    intr = camera_preset(cs.camera).scaled(SCALE)
    assert len(frames) == 1
    scene, sim = frames[0]
    assert sim.rgbd.depth_m.shape == (intr.height, intr.width)
    assert sim.rgbd.depth_m.dtype == np.float32
    assert sim.rgbd.color.shape == (intr.height, intr.width, 3)
    assert sim.rgbd.color.dtype == np.uint8
    assert (sim.rgbd.depth_m > 0).mean() > 0.5
    assert sim.targets, "no ground-truth crossing in view"
    if cs.camera in DEPTH_ONLY_CAMERAS:
        c = sim.rgbd.color
        # No colour: a grey amplitude image (equal channels) or zeros.
        assert (c[..., 0] == c[..., 1]).all() and (c[..., 1] == c[..., 2]).all()
        if cs.colour == "none":
            assert not c.any()
    if name == "single_layer":
        assert set(sim.planes_cam) == {"front"}
        assert all(m.layer != "back" for m in scene.meshes)
    if name.startswith("occ_"):
        assert any(m.name.startswith(name[4:]) for m in scene.meshes)


def test_condition_seeds_repeat_and_differ():
    _, a = _render("occ_jaw", 1)
    _, b = _render("occ_jaw", 1)
    _, c = _render("occ_jaw", 2)
    fa, fb, fc = a[0][1], b[0][1], c[0][1]
    assert np.array_equal(fa.rgbd.depth_m, fb.rgbd.depth_m)
    assert np.array_equal(fa.rgbd.color, fb.rgbd.color)
    assert not np.array_equal(fa.rgbd.depth_m, fc.rgbd.depth_m)


def test_tof_amplitude_and_concave_effects():
    cs, frames = _render("tof_640x576", 0)
    assert cs.noise.needs_amplitude and cs.colour == "none"
    _, sim = frames[0]
    valid = sim.rgbd.depth_m > 0
    err = np.abs(sim.rgbd.depth_m[valid] - sim.depth_true_m[valid])
    assert np.median(err) < 0.01


def _preset_fingerprint(preset: str, seed: int) -> list[list[float]]:
    """Per frame of the preset: its targets' count and the sums of their poses' absolute
    translations and rotations, the share of valid depth, the 5th / 50th / 95th
    percentiles of valid depth (m) and the mean of each colour channel."""
    intr = camera_preset("d435").scaled(SCALE)
    rng = np.random.default_rng(seed)
    out = []
    for g in preset_groups(preset, 1, rng):
        scenes = GroupScenes(g, intr)
        for fs in g.frames:
            sim = render(scenes.scene_for(fs), fs.world_T_cam, intr, rng, lighting=fs.lighting)
            z = sim.rgbd.depth_m
            valid = z > 0
            poses = np.array([t.cam_T_obj for t in sim.targets])
            out.append(
                [
                    float(len(sim.targets)),
                    float(np.abs(poses[:, :3, 3]).sum()),
                    float(np.abs(poses[:, :3, :3]).sum()),
                    float(valid.mean()),
                    *np.percentile(z[valid], [5, 50, 95]).tolist(),
                    *sim.rgbd.color.reshape(-1, 3).mean(axis=0).tolist(),
                ]
            )
    return out


# Renders of today's presets, pinned when the robustness conditions were added (checked
# byte-identical against the code before them with `sim generate` on every file). They
# were pinned as a hash of the bytes until the CI machine changed: another CPU's float
# paths (open3d's ray casts, numpy's SIMD) move depths in their last bits, and a few
# pixels at noise thresholds with them (the hashes of 71a8b86 failed on an AMD EPYC with
# the code unchanged). So the fingerprint is what a change to the presets would move:
# the targets' poses, the valid share, the depth distribution and the colour, read back
# here (AMD EPYC, 2026-12-23) with the preset code as it was pinned.
PINNED = {
    "viewpoint": [
        "34 40.8515876 125.023819 0.8789757 0.8090342 2.2701159 3.2045229"
        " 83.3983507 76.2332986 68.7961806",
    ],
    "occlusion": [
        "36 43.5992942 125.0089587 0.8953472 0.4152676 2.1784033 2.6071763"
        " 114.612691 106.0994792 97.2386806",
        "40 51.3416614 133.6373942 0.8981771 0.5923836 2.3592284 2.5520592"
        " 93.7882292 89.1716146 83.5880035",
        "20 19.006514 61.7696412 0.9446701 0.385908 0.3892429 2.185741"
        " 114.6719097 111.1551736 105.9478646",
    ],
    "random": [
        "38 44.323882 167.05783 0.9277257 0.2954385 1.6274703 2.2209003"
        " 94.0305556 88.0602431 81.6360417",
    ],
}
#: Tolerances of the fingerprint's columns (see `_preset_fingerprint`).
FINGERPRINT_ATOL = [0, 1e-6, 1e-6, 1e-3, 1e-4, 1e-4, 1e-4, 0.05, 0.05, 0.05]


@pytest.mark.parametrize("preset", list(PINNED))
def test_presets_unchanged(preset):
    got = np.array(_preset_fingerprint(preset, 5))
    want = np.array([[float(v) for v in row.split()] for row in PINNED[preset]])
    assert got.shape == want.shape
    assert (np.abs(got - want) <= np.array(FINGERPRINT_ATOL)).all(), (got - want).tolist()


def test_stereo_noise_record_unchanged():
    # Datasets record asdict(DepthNoise()); the ToF fields live on ToFDepthNoise only.
    assert "amp_sigma_m" not in asdict(DepthNoise())
