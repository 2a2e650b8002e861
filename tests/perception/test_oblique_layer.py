"""A cage seen too obliquely to tie (> 60 deg) gives an empty result that says why."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.cage import CageSpec, LayerSpec
from drivers.sim.presets import site_camera
from drivers.sim.render import Lighting, SimFrame, render
from drivers.sim.scene import SceneSpec, build_scene
from perception.camera_presets import camera_preset
from perception.frames import CameraIntrinsics
from perception.pipeline import Perception, PerceptionParams, layer_obliquity_deg
from perception.planes import Plane

INTR = camera_preset("d435").scaled(0.5)


def _frame(yaw_deg: float) -> SimFrame:
    lay = LayerSpec(0.012, 0.012, (0.15,), (0.15,))
    spec = SceneSpec(cage=CageSpec(front=lay, back=lay, layer_gap_m=0.25))
    rng = np.random.default_rng(3)
    scene = build_scene(spec, np.random.default_rng(4))
    pose = site_camera(spec, rng, 0.8, np.deg2rad(yaw_deg), 0.0, 0.0, (0.0, 0.0))
    return render(scene, pose, INTR, rng, lighting=Lighting())


def test_obliquity_of_a_plane_is_measured_from_the_viewing_rays() -> None:
    intr = CameraIntrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    centre = np.array([[320.0, 240.0]])
    facing = Plane(np.array([0.0, 0.0, -1.0]), 1.0)
    assert layer_obliquity_deg(facing, intr, centre) == pytest.approx(0.0, abs=1e-9)
    a = np.deg2rad(70.0)
    tilted = Plane(np.array([np.sin(a), 0.0, -np.cos(a)]), 1.0)
    assert layer_obliquity_deg(tilted, intr, centre) == pytest.approx(70.0, abs=1e-6)


@pytest.mark.timeout(60)
def test_a_cage_seen_beyond_the_limit_is_refused_with_the_reason() -> None:
    frame = _frame(0.0)
    ok = Perception().run(frame.rgbd)
    assert ok.intersections, ok.diagnostics
    # The same view with the limit below its obliquity: nothing reported, and why.
    seen = layer_obliquity_deg(
        ok.plane,  # type: ignore[arg-type]
        frame.rgbd.intrinsics,
        [it.detection.center_px for it in ok.intersections],
    )
    strict = PerceptionParams(max_obliquity_deg=max(0.0, seen - 1.0))
    refused = Perception(params=strict).run(frame.rgbd)
    assert refused.intersections == []
    assert any("too oblique to tie" in d for d in refused.diagnostics), refused.diagnostics


@pytest.mark.timeout(60)
def test_a_cage_seen_at_70_deg_is_not_tied() -> None:
    frame = _frame(72.0)
    result = Perception().run(frame.rgbd)
    assert result.intersections == []
    assert any("too oblique to tie" in d for d in result.diagnostics), result.diagnostics
