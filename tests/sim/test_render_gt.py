"""The simulator's ground truth agrees with what it renders."""

import numpy as np
import pytest

from drivers.sim.noise import NO_NOISE
from drivers.sim.presets import GroupScenes, preset_groups
from drivers.sim.render import render
from drivers.sim.scene import SceneSpec, build_scene
from perception.camera_presets import camera_preset
from perception.frames import backproject
from rebar_common.se3 import look_at

INTR = camera_preset("d435").scaled(0.5)


@pytest.fixture(scope="module")
def viewpoint_frames():
    rng = np.random.default_rng(3)
    group = preset_groups("viewpoint", 4, rng)[0]
    scenes = GroupScenes(group, INTR)
    out = []
    for fs in group.frames:
        scene = scenes.scene_for(fs)
        out.append((scene, render(scene, fs.world_T_cam, INTR, rng, lighting=fs.lighting)))
    return out


def test_gt_centres_land_on_their_bars(viewpoint_frames):
    checked = 0
    for scene, frame in viewpoint_frames:
        for g in frame.targets:
            if g.visib_fract < 0.95:
                continue
            u, v = (int(round(c)) for c in g.center_px)
            if not (2 <= u < INTR.width - 2 and 2 <= v < INTR.height - 2):
                continue
            patch = frame.instance_ids[v - 1 : v + 2, u - 1 : u + 2]
            bars = scene.targets[g.target_index].mesh_indices
            assert np.isin(patch, bars).any(), f"GT centre {g.center_px} is not on its bars"
            checked += 1
    assert checked > 20


def test_gt_pose_is_canonical_and_faces_camera(viewpoint_frames):
    for _, frame in viewpoint_frames:
        for g in frame.targets:
            R = g.cam_T_obj[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            assert R[2, 2] < 0, "object z must point toward the camera"
            assert R[0, 0] > 0 and R[1, 1] < 0, "x right, y up in the image (eq. 7)"


def test_front_plane_fits_rendered_front_layer(viewpoint_frames):
    for scene, frame in viewpoint_frames:
        front_ids = [
            i for i, m in enumerate(scene.meshes) if m.kind == "bar" and m.layer == "front"
        ]
        mask = np.isin(frame.instance_ids, front_ids)
        pts, _ = backproject(frame.depth_true_m, INTR, mask)
        n, d = frame.planes_cam["front"]
        assert d > 0 and np.isclose(np.linalg.norm(n), 1.0)
        dist = pts @ n + d
        # Bar surfaces lie within (r_h + r_v) of the crossing mid-plane, plus bow (5 mm).
        lim = (scene.spec.cage.front.d_horizontal_m + scene.spec.cage.front.d_vertical_m) + 0.006
        assert np.abs(dist).max() < lim
        # A least-squares plane through the front-layer points matches the GT normal.
        c = pts.mean(axis=0)
        normal = np.linalg.svd(pts - c, full_matrices=False)[2][-1]
        angle = np.degrees(np.arccos(min(1.0, abs(float(normal @ n)))))
        assert angle < 1.0
        # The back plane is behind it by the layer gap.
        _, db = frame.planes_cam["back"]
        assert db - d == pytest.approx(scene.spec.cage.layer_gap_m, abs=1e-9)


def test_noisy_depth_matches_ideal_depth_within_noise(viewpoint_frames):
    for _, frame in viewpoint_frames:
        both = (frame.rgbd.depth_m > 0) & (frame.depth_true_m > 0)
        err = frame.rgbd.depth_m[both] - frame.depth_true_m[both]
        # Axial noise is millimetres; large errors are flying pixels, which only occur at a
        # depth discontinuity of the ideal depth.
        assert np.median(np.abs(err)) < 0.004
        z = np.where(frame.depth_true_m > 0, frame.depth_true_m, 1e3)
        pad = np.pad(z, 1, mode="edge")
        neigh = np.maximum.reduce([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
        at_jump = (neigh - z) > 0.03
        outlier = np.zeros_like(both)
        outlier[both] = np.abs(err) > 0.05
        assert outlier.any()
        assert not (outlier & ~at_jump).any()


def test_board_occludes_the_cage_and_lowers_visibility():
    rng = np.random.default_rng(5)
    groups = preset_groups("occlusion", 1, rng)
    fracs = []
    for g in groups:
        fs = g.frames[0]
        scene = GroupScenes(g, INTR).scene_for(fs)
        frame = render(scene, fs.world_T_cam, INTR, rng, noise=NO_NOISE)
        board = [i for i, m in enumerate(scene.meshes) if m.kind == "board"]
        fracs.append(float(np.isin(frame.instance_ids, board).mean()))
        hidden = [t for t in frame.targets if t.visib_fract < 0.05]
        assert hidden, "a board must hide some intersections"
    # 10 %, 30 %, 50 % of the image width.
    assert fracs[0] < fracs[1] < fracs[2]
    np.testing.assert_allclose(fracs, [0.1, 0.3, 0.5], atol=0.05)


def test_tabletop_presets_have_one_target_each():
    rng = np.random.default_rng(0)
    for name in ("turntable", "shapes"):
        for g in preset_groups(name, 2, rng):
            scene = GroupScenes(g, INTR).scene_for(g.frames[0])
            frame = render(scene, g.frames[0].world_T_cam, INTR, rng)
            assert len(frame.targets) == 1
            t = frame.targets[0]
            assert t.visib_fract > 0.95
            # The object is 0.40-0.50 m away.
            assert 0.3 < np.linalg.norm(t.cam_T_obj[:3, 3]) < 0.6


def test_same_seed_same_frame_and_other_seed_differs():
    spec = SceneSpec()

    def one(seed):
        rng = np.random.default_rng(seed)
        scene = build_scene(spec, np.random.default_rng(1))
        T = scene.world_T_cage
        pose = look_at(T[:3, 3] + 0.7 * T[:3, 2], T[:3, 3], T[:3, 0])
        return render(scene, pose, INTR, rng)

    a, b, c = one(9), one(9), one(10)
    np.testing.assert_array_equal(a.rgbd.depth_m, b.rgbd.depth_m)
    np.testing.assert_array_equal(a.rgbd.color, b.rgbd.color)
    assert not np.array_equal(a.rgbd.depth_m, c.rgbd.depth_m)


def test_scene_render_fn_drives_a_sim_camera():
    from drivers.sim.clock import SimClock
    from drivers.sim.render import scene_render_fn
    from drivers.sim.twins import SimCamera, SimCameraConfig
    from drivers.sim.world import SimWorld

    scene = build_scene(SceneSpec(), np.random.default_rng(0))
    world = SimWorld(clock=SimClock(time_scale=0.0))
    base_T_cam = (
        (0.0, 0.0, 1.0, 0.0),
        (-1.0, 0.0, 0.0, 0.0),
        (0.0, -1.0, 0.0, 0.9),
        (0.0, 0.0, 0.0, 1.0),
    )
    cam = SimCamera(
        SimCameraConfig(name="sim", mount="base", mount_T_cam=base_T_cam),
        world,
        render_fn=scene_render_fn(scene, INTR, np.random.default_rng(1)),
        intrinsics=INTR,
    )
    with cam:
        frame = cam.read(max_age_s=10.0)
    assert frame.shape == (INTR.height, INTR.width)
    # The cage front layer is 1.5 m ahead of the base: most depth is the cage and the wall.
    z = frame.depth_m[frame.valid]
    assert 1.45 < float(np.percentile(z, 1)) < 1.56
