"""`bench robustness` and the simulator's robustness conditions (drivers.sim.conditions)."""

from __future__ import annotations

import hashlib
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


def _preset_hash(preset: str, seed: int) -> str:
    intr = camera_preset("d435").scaled(SCALE)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    for g in preset_groups(preset, 1, rng):
        scenes = GroupScenes(g, intr)
        for fs in g.frames:
            sim = render(scenes.scene_for(fs), fs.world_T_cam, intr, rng, lighting=fs.lighting)
            h.update(sim.rgbd.color.tobytes())
            h.update(sim.rgbd.depth_m.tobytes())
            for t in sim.targets:
                h.update(np.round(t.cam_T_obj, 9).tobytes())
    return h.hexdigest()


# Renders of today's presets, pinned when the robustness conditions were added (checked
# byte-identical against the code before them with `sim generate` on every file).
PINNED = {
    "viewpoint": "84955546bad0f050f688fac56d3925b53908f81f2d24d524c7c3811e126c93af",
    "occlusion": "4e1b199bd248e4a3b0e11c411952041ad4b184acf23fbd8d030ad6dace79f81b",
    "random": "d953a07baee1326febd9a39cbbf0d81c8e485c9f01b83622dc744980e73c65cd",
}


@pytest.mark.parametrize("preset", list(PINNED))
def test_presets_unchanged(preset):
    assert _preset_hash(preset, 5) == PINNED[preset]


def test_stereo_noise_record_unchanged():
    # Datasets record asdict(DepthNoise()); the ToF fields live on ToFDepthNoise only.
    assert "amp_sigma_m" not in asdict(DepthNoise())
