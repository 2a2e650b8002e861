"""6-DoF pose: hypotheses, accuracy on simulated turntable/shape frames, bad input."""

from dataclasses import dataclass

import numpy as np
import pytest

from drivers.sim.presets import GroupScenes, preset_groups
from drivers.sim.render import SimFrame, render
from perception.camera_presets import camera_preset
from perception.frames import RGBDFrame
from perception.icosphere import icosphere_vertices, look_at_rotations, upright_inplane_rad
from perception.metrics import add, adds, rotation_error_deg
from perception.models import ObjectModel, cube_model, intersection_model
from perception.planes import Plane, fit_plane_lsq
from perception.pose import (
    FullSearchEstimator,
    FuzzyOrientedEstimator,
    ModelIndex,
    ObservationError,
    PoseConfig,
    PoseError,
    PoseEstimate,
    PoseInputError,
    observe,
)
from perception.symmetry import canonical_pose
from rebar_common.errors import InputError, PerceptionError

INTR = camera_preset("d435").scaled(0.5)


@dataclass
class Case:
    sim: SimFrame
    model: ObjectModel
    mask: np.ndarray
    plane: Plane
    gt: np.ndarray


def _board_plane(sim: SimFrame, mask: np.ndarray) -> Plane:
    """A least-squares fit of the board pixels just around the object (not the GT plane)."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    ring = np.zeros_like(mask)
    ring[max(0, y0 - 40) : y1 + 40, max(0, x0 - 40) : x1 + 40] = True
    ring[max(0, y0 - 15) : y1 + 15, max(0, x0 - 15) : x1 + 15] = False
    pts, _ = sim.rgbd.points(ring)
    return fit_plane_lsq(pts)


def _cases(preset: str, n_frames: int, seed: int) -> dict[str, list[Case]]:
    rng = np.random.default_rng(seed)
    out: dict[str, list[Case]] = {}
    for group in preset_groups(preset, n_frames, rng):
        scenes = GroupScenes(group, INTR)
        for fs in group.frames:
            scene = scenes.scene_for(fs)
            sim = render(scene, fs.world_T_cam, INTR, rng, lighting=fs.lighting)
            tg = sim.targets[0]
            model = scene.targets[tg.target_index].model
            mask = tg.mask_visib
            gt, _ = canonical_pose(tg.cam_T_obj, model.symmetries)
            out.setdefault(group.group, []).append(
                Case(sim, model, mask, _board_plane(sim, mask), gt)
            )
    return out


@pytest.fixture(scope="module")
def turntable() -> list[Case]:
    return _cases("turntable", 3, 11)["intersection"]


@pytest.fixture(scope="module")
def shapes() -> dict[str, list[Case]]:
    return _cases("shapes", 1, 12)


@pytest.fixture(scope="module")
def intersection_index(turntable: list[Case]) -> ModelIndex:
    return ModelIndex(turntable[0].model)


# --- hypotheses ------------------------------------------------------------------------


def test_icosphere_vertex_counts_and_look_at_frames():
    for sub, n in ((0, 12), (1, 42), (2, 162)):
        v = icosphere_vertices(sub)
        assert v.shape == (n, 3)
        assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    v = icosphere_vertices(1)
    R = look_at_rotations(v)
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    # The camera z axis looks at the object origin.
    assert np.allclose(R[:, :, 2], -v)


def test_upright_rule_is_the_papers_octant_table_for_a_y_up_look_at():
    v = icosphere_vertices(2)
    v = v[np.abs(v[:, 1] * v[:, 2]) > 1e-3]  # off the octant boundaries
    turn = upright_inplane_rad(look_at_rotations(v, up=(0.0, 1.0, 0.0)))
    # Octants I, II, VII, VIII (eps_y * eps_z > 0): range around 0; III-VI: around 180.
    assert np.array_equal(turn == 0.0, v[:, 1] * v[:, 2] > 0)
    # With up = object z the base view is upside down everywhere.
    v1 = icosphere_vertices(1)
    off_pole = np.abs(v1[:, 2]) < 0.999
    assert np.all(upright_inplane_rad(look_at_rotations(v1))[off_pole] == np.pi)


def test_fuzzy_hypotheses_match_observation_angle_and_are_upright(turntable, intersection_index):
    case = turntable[0]
    est = FuzzyOrientedEstimator(case.model, index=intersection_index)
    full = FullSearchEstimator(case.model, index=intersection_index)
    obs = est._observe(case.sim.rgbd, case.mask)
    views = est._hypotheses(obs, case.plane)
    theta = est.observation_angle(obs.ray, case.plane)
    theta_prime = np.arccos(-(-views[:, :, 2])[:, 2])  # viewpoint eps = -camera z axis
    assert np.all(np.abs(theta_prime - theta) <= np.deg2rad(30.0) + 1e-9)
    # One in-plane angle per kept viewpoint: the 60 deg grid meets (-30, 30) only at 0.
    n_views = int(np.sum(np.abs(est.theta_prime - theta) <= np.deg2rad(30.0)))
    assert len(views) == n_views
    assert 8 <= len(views) <= 24
    # Upright: object +z points up in each virtual image (negative image y).
    assert np.all(views[:, 2, 1] <= 1e-9)
    assert len(full._hypotheses(obs, None)) == 252


# --- accuracy --------------------------------------------------------------------------


def test_fuzzy_intersection_turntable_frames_are_accurate(turntable, intersection_index):
    est = FuzzyOrientedEstimator(turntable[0].model, index=intersection_index)
    pts = turntable[0].model.sample_points(1000, np.random.default_rng(0))
    limit = 0.1 * turntable[0].model.diameter_m
    for case in turntable:
        out = est.estimate(case.sim.rgbd, case.mask, case.plane)
        assert out.ok, out.reason
        assert out.iterations >= 3
        assert add(out.cam_T_obj, case.gt, pts) < limit
        assert rotation_error_deg(out.cam_T_obj, case.gt) < 3.0
        assert np.linalg.norm(out.cam_T_obj[:3, 3] - case.gt[:3, 3]) < 0.003
        # z turned onto the fitted layer normal (up to the sign a symmetry gives it).
        assert abs(out.cam_T_obj[:3, 2] @ case.plane.n) > np.cos(np.deg2rad(0.01))
        # The output is already the eq. 7 canonical equivalent.
        canon, _ = canonical_pose(out.cam_T_obj, case.model.symmetries)
        assert np.allclose(canon, out.cam_T_obj)


def test_full_search_finds_an_equivalent_pose(turntable, intersection_index):
    case = turntable[1]
    out = FullSearchEstimator(case.model, index=intersection_index).estimate(
        case.sim.rgbd, case.mask, case.plane
    )
    assert out.ok and out.n_hypotheses == 252
    pts = case.model.sample_points(1000, np.random.default_rng(0))
    assert adds(out.cam_T_obj, case.gt, pts) < 0.1 * case.model.diameter_m


@pytest.mark.parametrize("name", ["cube", "pyramid", "cylinder", "cone"])
def test_fuzzy_resolves_symmetric_shapes(shapes, name):
    case = shapes[name][0]
    out = FuzzyOrientedEstimator(case.model).estimate(case.sim.rgbd, case.mask, case.plane)
    assert out.ok, out.reason
    pts = case.model.sample_points(1000, np.random.default_rng(0))
    assert add(out.cam_T_obj, case.gt, pts) < 0.1 * case.model.diameter_m


def test_plane_alignment_can_be_turned_off(turntable, intersection_index):
    case = turntable[0]
    cfg = PoseConfig(align_z_max_deg=0.0)
    out = FuzzyOrientedEstimator(case.model, cfg, index=intersection_index).estimate(
        case.sim.rgbd, case.mask, case.plane
    )
    assert out.ok
    assert rotation_error_deg(out.cam_T_obj, case.gt) < 3.0
    assert abs(out.cam_T_obj[:3, 2] @ case.plane.n) < 1.0 - 1e-12  # its own tilt


def test_estimates_are_deterministic(turntable, intersection_index):
    case = turntable[2]
    est = FuzzyOrientedEstimator(case.model, index=intersection_index)
    a = est.estimate(case.sim.rgbd, case.mask, case.plane)
    b = est.estimate(case.sim.rgbd, case.mask, case.plane)
    assert np.array_equal(a.cam_T_obj, b.cam_T_obj) and a.score == b.score


# --- bad input -------------------------------------------------------------------------


def test_empty_or_malformed_mask_is_an_input_error(turntable, intersection_index):
    case = turntable[0]
    est = FuzzyOrientedEstimator(case.model, index=intersection_index)
    with pytest.raises(PoseInputError, match="empty"):
        est.estimate(case.sim.rgbd, np.zeros_like(case.mask), case.plane)
    with pytest.raises(PoseInputError, match="shape"):
        est.estimate(case.sim.rgbd, case.mask[:-1], case.plane)
    with pytest.raises(PoseInputError, match="dtype"):
        est.estimate(case.sim.rgbd, case.mask.astype(np.uint8), case.plane)
    assert issubclass(PoseInputError, InputError)


def test_too_few_valid_depth_points_gives_not_ok(turntable, intersection_index):
    case = turntable[0]
    depth = case.sim.rgbd.depth_m.copy()
    ys, xs = np.nonzero(case.mask)
    depth[ys[10:], xs[10:]] = 0.0  # dropouts over all but 10 masked pixels
    frame = RGBDFrame(case.sim.rgbd.color, depth, case.sim.rgbd.intrinsics)
    for cls in (FuzzyOrientedEstimator, FullSearchEstimator):
        out = cls(case.model, index=intersection_index).estimate(frame, case.mask, case.plane)
        assert not out.ok and out.cam_T_obj is None  # no pose at all, not an identity
        assert "valid depth points" in out.reason
        with pytest.raises(PoseError, match="valid depth"):
            out.require()
    assert issubclass(PoseError, PerceptionError)
    # `observe` itself raises the typed error the estimators turn into ok=False.
    with pytest.raises(ObservationError, match="valid depth points"):
        observe(frame, case.mask, PoseConfig(), case.model.diameter_m)
    assert issubclass(ObservationError, PoseError)


def test_plane_facing_away_or_missing_is_an_input_error(turntable, intersection_index):
    case = turntable[0]
    est = FuzzyOrientedEstimator(case.model, index=intersection_index)
    away = Plane(-case.plane.n, -case.plane.d)
    with pytest.raises(PoseInputError, match="faces away"):
        est.estimate(case.sim.rgbd, case.mask, away)
    with pytest.raises(PoseInputError, match="needs the layer plane"):
        est.estimate(case.sim.rgbd, case.mask, None)
    with pytest.raises(PoseInputError, match="unit"):
        est.estimate(case.sim.rgbd, case.mask, Plane(2.0 * case.plane.n, case.plane.d))


def test_model_without_symmetries_is_an_input_error():
    model = intersection_model(0.012, 0.012)
    object.__setattr__(model, "symmetries", np.zeros((0, 4, 4)))
    with pytest.raises(PoseInputError, match="no symmetry list"):
        FuzzyOrientedEstimator(model)
    object.__setattr__(model, "symmetries", None)
    with pytest.raises(PoseInputError, match="no symmetry list"):
        FuzzyOrientedEstimator(model)
    with pytest.raises(PoseInputError, match="ObjectModel"):
        FullSearchEstimator("cube")  # type: ignore[arg-type]


def test_config_and_index_are_checked():
    with pytest.raises(PoseInputError, match="at least 3"):
        PoseConfig(iterations=2)
    cube = cube_model()
    with pytest.raises(PoseInputError, match="different model"):
        FullSearchEstimator(cube, index=ModelIndex(cube_model()))
    with pytest.raises(PoseError):
        PoseEstimate(np.eye(4), 0.0, 0, 0, 0.0, ok=False, reason="x").require()
    with pytest.raises(PoseInputError, match="needs a pose"):
        PoseEstimate(None, 1.0, 1, 8, 0.0)


# --- the benchmark ---------------------------------------------------------------------


def test_bench_pose_json_layout():
    from cell.bench.pose import run_pose_bench

    r = run_pose_bench("turntable", 2, 0, scale=0.5)
    assert (r["preset"], r["frames"], r["seed"]) == ("turntable", 2, 0)
    entry = r["objects"]["intersection"]
    for m in ("fuzzy", "full"):
        assert set(entry[m]) == {
            "add_mean_m",
            "adds_mean_m",
            "add_01d_pct",
            "adds_01d_pct",
            "ms_median",
            "hypotheses",
            "flips",
        }
    assert entry["full"]["hypotheses"] == 252
    assert entry["speedup"] > 0


def test_flip_count_ignores_turns_about_a_continuous_axis():
    from cell.bench.pose import count_flips
    from perception.models import cone_model, cylinder_model

    assert count_flips([0, 0, 1, 1, None, 2, 2], intersection_model(0.012, 0.012)) == 1
    assert count_flips([0, 35, 1, 0], cone_model()) == 0
    cyl = cylinder_model()
    assert count_flips([0, 3, 36, 40, 0], cyl) == 2  # end for end twice; turns are free
