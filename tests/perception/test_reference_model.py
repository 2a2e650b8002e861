"""Model-free reference models (paper 003): fusion, files, estimation, bad input."""

from dataclasses import replace

import numpy as np
import pytest

from drivers.sim.presets import GroupScenes, orbit_camera, preset_groups
from drivers.sim.render import Lighting, render
from perception.camera_presets import camera_preset
from perception.frames import RGBDFrame
from perception.metrics import adds
from perception.planes import Plane
from perception.pose import (
    FusionConfig,
    ModelIndex,
    PoseEstimate,
    PoseInputError,
    ReferenceEstimator,
    ReferenceInputError,
    ReferenceModel,
    ReferenceModelError,
    ReferenceView,
    o3d_tensor,
)
from rebar_common.errors import DatasetError, InputError
from rebar_common.se3 import look_at

INTR = camera_preset("d435").scaled(0.5)


def _plane_of(sim) -> Plane:
    n, d = sim.planes_cam["front"]
    return Plane.make(n, d)


@pytest.fixture(scope="module")
def scene_data():
    """4 reference views at 90 deg around the turntable intersection and 3 query frames
    from the preset's own orbit (never the reference poses)."""
    rng = np.random.default_rng(21)
    group = preset_groups("turntable", 3, rng)[0]
    scenes = GroupScenes(group, INTR)
    scene = scenes.scene_for(group.frames[0])
    model = scene.targets[0].model
    ref_rng = np.random.default_rng(22)
    views = []
    for i, az in enumerate((0.3, 0.3 + np.pi, 0.3 + np.pi / 2, 0.3 + 1.5 * np.pi)):
        sim = render(scene, orbit_camera(0.45, np.deg2rad(52.5), az), INTR, ref_rng)
        tg = sim.targets[0]
        views.append(
            ReferenceView(sim.rgbd, tg.mask_visib, tg.cam_T_obj, f"ref {i}", _plane_of(sim))
        )
    queries = []
    for fs in group.frames:
        sim = render(scene, fs.world_T_cam, INTR, rng, lighting=fs.lighting)
        tg = sim.targets[0]
        queries.append((sim.rgbd, tg.mask_visib, tg.cam_T_obj, _plane_of(sim)))
    return model, views, queries


@pytest.fixture(scope="module")
def ref4(scene_data) -> ReferenceModel:
    model, views, _ = scene_data
    return ReferenceModel.from_views(views, name="intersection", symmetries=model.symmetries)


def test_from_views_points_lie_on_the_model_surface(scene_data, ref4):
    model, _, _ = scene_data
    index = ModelIndex(model)
    q = o3d_tensor(ref4.points_m.astype(np.float32))
    dist = index.scene.compute_distance(q).numpy()
    # The sensor's noise is ~1.3 mm on steel (raw points: p95 ~2.6 mm); the fused,
    # smoothed surface is much thinner even at this half resolution.
    assert np.mean(dist) < 0.6e-3 and np.percentile(dist, 95) < 2.0e-3
    closest = index.scene.compute_closest_points(q)
    n_true = closest["primitive_normals"].numpy()
    # Mesh winding is not guaranteed: compare normals up to sign, then check the sign
    # convention (outward = away from the bar axes) on the front bar's top.
    assert np.median(np.abs(np.einsum("ij,ij->i", n_true, ref4.normals))) > 0.9
    top = ref4.points_m[:, 2] > ref4.points_m[:, 2].max() - 1e-3
    assert np.mean(ref4.normals[top, 2] > 0.5) > 0.9
    assert len(ref4.views) == 4 and all(v["n_kept"] > 0 for v in ref4.views)
    # Support normal: the board's normal in the object frame is the intersection's +z.
    assert ref4.support_normal_obj is not None and ref4.support_normal_obj[2] > 0.999
    assert ref4.extent_m[0] == pytest.approx(model.extent_m[0], abs=0.006)


def test_scale_normalisation_round_trip(ref4):
    p_n = ref4.normalise(ref4.points_m)
    assert np.abs(p_n).max() == pytest.approx(1.0)
    assert p_n.min() >= -1.0 - 1e-12
    np.testing.assert_allclose(ref4.denormalise(p_n), ref4.points_m, atol=1e-12)


def test_save_load_round_trip(ref4, tmp_path):
    ply, card = ref4.save(tmp_path / "m.ply")
    assert ply.is_file() and card == tmp_path / "m.json"
    back = ReferenceModel.load(ply)
    # float32 in the PLY, normalised: well under a micrometre.
    np.testing.assert_allclose(back.points_m, ref4.points_m, atol=1e-6)
    np.testing.assert_allclose(back.normals, ref4.normals, atol=1e-6)
    np.testing.assert_array_equal(back.colors, ref4.colors)
    np.testing.assert_allclose(back.symmetries, ref4.symmetries)
    np.testing.assert_allclose(back.support_normal_obj, ref4.support_normal_obj)
    assert back.views == ref4.views and back.voxel_m == ref4.voxel_m
    assert back.name == "intersection"


def test_estimate_recovers_the_pose_within_a_tenth_of_the_diameter(scene_data, ref4):
    model, _, queries = scene_data
    est = ReferenceEstimator(ref4)
    pts = model.sample_points(1000, np.random.default_rng(0))
    for frame, mask, gt, plane in queries:
        e = est.estimate(frame, mask, plane)
        assert isinstance(e, PoseEstimate) and e.ok, e.reason
        assert adds(e.cam_T_obj, gt, pts) < 0.1 * model.diameter_m
        assert e.n_hypotheses == est.config.hypotheses
    # Without a plane the estimate still works (no support prior, full 6-DoF polish).
    frame, mask, gt, _ = queries[0]
    e = est.estimate(frame, mask)
    assert e.ok and adds(e.cam_T_obj, gt, pts) < 0.1 * model.diameter_m


def test_more_references_do_not_hurt(scene_data, ref4):
    model, views, queries = scene_data
    ref1 = ReferenceModel.from_views(views[:1], symmetries=model.symmetries)
    pts = model.sample_points(1000, np.random.default_rng(0))
    errs = {}
    for k, ref in ((1, ref1), (4, ref4)):
        est = ReferenceEstimator(ref)
        errs[k] = [adds(est.estimate(f, m, p).cam_T_obj, gt, pts) for f, m, gt, p in queries]
    limit = 0.1 * model.diameter_m
    assert np.mean(np.asarray(errs[4]) <= limit) >= np.mean(np.asarray(errs[1]) <= limit)
    assert np.mean(errs[4]) <= np.mean(errs[1]) + 0.2e-3
    assert len(ref4.points_m) > len(ref1.points_m)  # the other views add surface


def test_bad_views_are_typed_input_errors(scene_data):
    _, views, _ = scene_data
    v = views[0]
    with pytest.raises(ReferenceInputError, match="no reference views"):
        ReferenceModel.from_views([])
    with pytest.raises(ReferenceInputError, match="sequence"):
        ReferenceModel.from_views(v)  # type: ignore[arg-type]
    with pytest.raises(ReferenceInputError, match=r"views\[0\].*mask is empty"):
        ReferenceModel.from_views([replace(v, mask=np.zeros_like(v.mask))])
    with pytest.raises(ReferenceInputError, match=r"views\[1\].*mask has shape"):
        ReferenceModel.from_views([v, replace(v, mask=v.mask[:-1])])
    with pytest.raises(ReferenceInputError, match="dtype"):
        ReferenceModel.from_views([replace(v, mask=v.mask.astype(np.uint8))])
    bad_pose = v.cam_T_obj.copy()
    bad_pose[:3, :3] *= 2.0
    with pytest.raises(ReferenceInputError, match=r"cam_T_obj.*rotation"):
        ReferenceModel.from_views([replace(v, cam_T_obj=bad_pose)])
    with pytest.raises(ReferenceInputError, match=r"cam_T_obj: shape \(3, 3\)"):
        ReferenceModel.from_views([replace(v, cam_T_obj=np.eye(3))])
    with pytest.raises(ReferenceInputError, match="RGBDFrame"):
        ReferenceModel.from_views([replace(v, frame=v.frame.depth_m)])
    no_depth = RGBDFrame(v.frame.color, np.zeros_like(v.frame.depth_m), v.frame.intrinsics)
    with pytest.raises(ReferenceInputError, match="valid depth"):
        ReferenceModel.from_views([replace(v, frame=no_depth)])
    with pytest.raises(ReferenceInputError, match="symmetr"):
        ReferenceModel.from_views([v], symmetries=np.stack([np.diag([1.0, -1, -1, 1])]))
    with pytest.raises(ReferenceInputError):
        FusionConfig(voxel_m=0.0)
    assert issubclass(ReferenceInputError, InputError)


def test_corrupt_files_are_typed_model_errors(ref4, tmp_path):
    ply, card = ref4.save(tmp_path / "m.ply")
    with pytest.raises(ReferenceModelError, match="missing"):
        ReferenceModel.load(tmp_path / "none.ply")
    data = ply.read_bytes()
    ply.write_bytes(data[:-7])
    with pytest.raises(ReferenceModelError, match="truncated"):
        ReferenceModel.load(ply)
    ply.write_bytes(b"not a ply")
    with pytest.raises(ReferenceModelError, match="header"):
        ReferenceModel.load(ply)
    ply.write_bytes(data)
    text = card.read_text()
    card.write_text(text.replace('"n_points": ', '"n_points": 1', 1))
    with pytest.raises(ReferenceModelError, match="card says"):
        ReferenceModel.load(ply)
    card.write_text("{ not json")
    with pytest.raises(ReferenceModelError, match="not valid JSON"):
        ReferenceModel.load(ply)
    card.write_text('{"format": "something else"}')
    with pytest.raises(ReferenceModelError, match="not a"):
        ReferenceModel.load(ply)
    card.write_text(text.replace('"normalisation"', '"normalization"'))
    with pytest.raises(ReferenceModelError, match="malformed"):
        ReferenceModel.load(ply)
    assert issubclass(ReferenceModelError, DatasetError)
    with pytest.raises(ReferenceInputError, match=r"\.ply"):
        ref4.save(tmp_path / "m.txt")


def test_bad_estimation_input(scene_data, ref4):
    _, _, queries = scene_data
    est = ReferenceEstimator(ref4)
    frame, mask, _, plane = queries[0]
    with pytest.raises(PoseInputError, match="mask is empty"):
        est.estimate(frame, np.zeros_like(mask), plane)
    with pytest.raises(PoseInputError, match="mask has shape"):
        est.estimate(frame, mask[1:], plane)
    with pytest.raises(ReferenceInputError, match="plane"):
        est.estimate(frame, mask, "up")  # type: ignore[arg-type]
    with pytest.raises(ReferenceInputError, match="ReferenceModel"):
        ReferenceEstimator("model.ply")  # type: ignore[arg-type]
    # Too few depth points is a valid input that gives no pose: ok=False with a reason.
    sparse = RGBDFrame(
        frame.color, np.where(mask, 0.0, frame.depth_m).astype(np.float32), frame.intrinsics
    )
    e = est.estimate(sparse, mask, plane)
    assert not e.ok and "valid depth points" in (e.reason or "") and e.cam_T_obj is None


def test_reference_views_from_a_different_camera_still_fuse(scene_data):
    """A view from straight above (not on the orbit) fuses with the orbit views."""
    model, views, _ = scene_data
    rng = np.random.default_rng(5)
    group = preset_groups("turntable", 1, np.random.default_rng(21))[0]
    scene = GroupScenes(group, INTR).scene_for(group.frames[0])
    top = look_at(
        np.array([0.0, 0.001, 0.45]), np.array([0.0, 0.0, 0.02]), np.array([0.0, -1.0, 0.0])
    )
    sim = render(scene, top, INTR, rng, lighting=Lighting())
    tg = sim.targets[0]
    ref = ReferenceModel.from_views(
        [*views[:2], ReferenceView(sim.rgbd, tg.mask_visib, tg.cam_T_obj, "top")]
    )
    dist = ModelIndex(model).scene.compute_distance(o3d_tensor(ref.points_m.astype(np.float32)))
    assert float(np.mean(dist.numpy())) < 0.6e-3


def test_reference_pose_stage_fills_the_pipeline_items(scene_data, ref4):
    """`ReferencePoseStage` plugs into `Perception(pose_stage=...)` like the CAD stage."""
    from types import SimpleNamespace

    from perception.pipeline import BarMeasurement
    from perception.pose import ReferencePoseStage

    _, _, queries = scene_data
    frame, mask, _, plane = queries[0]
    full = SimpleNamespace(full=lambda h, w: mask)
    empty = SimpleNamespace(full=lambda h, w: np.zeros_like(mask))
    items = [SimpleNamespace(mask=full), SimpleNamespace(mask=empty)]
    ReferencePoseStage(ref4)(
        frame, SimpleNamespace(plane=plane, surface=None), items, BarMeasurement()
    )
    assert items[0].pose_info["ok"] and items[0].cam_T_obj.shape == (4, 4)
    assert items[1].pose_info == {"ok": False, "reason": "empty mask"}
