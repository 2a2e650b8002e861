"""Docking perception: geometric median, keypoints, SC-RANSAC (fast == reference), docking
estimate, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.camera_presets import camera_preset
from perception.detection_types import Detection
from perception.docking.errors import DockingError, DockingInputError, SCRansacParamsError
from perception.docking.estimate import docking_estimate, estimate_docking
from perception.docking.geometry import batched_hull_areas, orthogonality_score
from perception.docking.keypoints import geometric_median, keypoints
from perception.docking.sc_ransac import (
    SCRansacParams,
    SCRansacResult,
    sc_ransac,
    sc_ransac_reference,
)
from perception.frames import RGBDFrame
from perception.planes import Plane, ransac_plane
from rebar_common.errors import InputError, PerceptionError

INTR = camera_preset("d435").scaled(0.5)


def grid_on_plane(
    rng: np.random.Generator,
    nx: int,
    ny: int,
    spacing_m: float,
    z_m: float,
    yaw_rad: float = 0.0,
    noise_m: float = 0.0015,
    offset: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, Plane]:
    """A grid of crossings on a plane facing the camera turned by yaw about camera y."""
    u = np.array([math.cos(yaw_rad), 0.0, -math.sin(yaw_rad)])
    v = np.array([0.0, 1.0, 0.0])
    centre = np.array([offset[0], offset[1], z_m])
    gx = (np.arange(nx) - (nx - 1) / 2) * spacing_m
    gy = (np.arange(ny) - (ny - 1) / 2) * spacing_m
    pts = np.array([centre + a * u + b * v for a in gx for b in gy])
    pts += rng.normal(0.0, noise_m, pts.shape)
    n = np.cross(u, v)
    return pts, Plane.make(n, -float(n @ centre))


def make_scene(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, Plane]:
    """Front-layer grid keypoints plus the distractors SC-RANSAC has to see through."""
    z = float(rng.uniform(0.8, 1.2))
    yaw = float(rng.uniform(-0.3, 0.3))
    front, plane = grid_on_plane(rng, int(rng.integers(4, 6)), int(rng.integers(3, 5)), 0.2, z, yaw)
    parts = [front]
    if kind in ("back", "mixed"):  # the back layer of the cage, sparser
        back, _ = grid_on_plane(rng, 3, 2, 0.3, z + 0.2, yaw, offset=(0.1, 0.1))
        parts.append(back)
    if kind in ("wall", "mixed"):  # points on a far wall
        parts.append(
            np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-0.6, 0.6, 5), np.full(5, z + 1.0)])
        )
    if kind == "board":  # a compact foreground board
        parts.append(
            np.column_stack(
                [rng.uniform(-0.1, 0.1, 6), rng.uniform(-0.1, 0.1, 6), np.full(6, z - 0.3)]
            )
        )
    if kind == "collinear":  # a line of points sticking out toward the camera
        t = np.linspace(0.0, 0.3, 4)
        parts.append(np.column_stack([0.05 + 0 * t, 0.02 + 0 * t, z - 0.05 - t]))
    if kind == "duplicates":
        parts.append(front[:3] + rng.normal(0, 1e-5, (3, 3)))
    pts = np.vstack(parts)
    return pts[rng.permutation(len(pts))], plane


def assert_same_selection(fast: SCRansacResult, ref: SCRansacResult) -> None:
    assert fast.hypothesis_index == ref.hypothesis_index
    assert fast.triple == ref.triple
    assert np.array_equal(fast.inliers, ref.inliers)
    assert fast.plane.angle_to(ref.plane) < 1e-9
    assert abs(fast.plane.d - ref.plane.d) < 1e-12
    for a, b in [
        (fast.s_cop, ref.s_cop),
        (fast.s_ort, ref.s_ort),
        (fast.s_cov, ref.s_cov),
        (fast.score, ref.score),
    ]:
        assert a == pytest.approx(b, abs=1e-9)


# --- geometric median --------------------------------------------------------------------


def test_geometric_median_known_cases(rng: np.random.Generator) -> None:
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0], [11, 0, 0]])
    m, _ = geometric_median(line)
    np.testing.assert_allclose(m, [2.0, 0, 0], atol=1e-6)
    # A point with enough multiplicity is the median itself (the Vardi-Zhang case where
    # plain Weiszfeld would divide by zero).
    heavy = np.vstack([np.zeros((5, 3)), rng.normal(0, 1, (4, 3))])
    m, _ = geometric_median(heavy)
    np.testing.assert_allclose(m, 0.0, atol=1e-9)
    # Robust: a few far outliers barely move it, unlike the mean.
    cloud = np.vstack([rng.normal(0, 0.002, (200, 3)), np.full((20, 3), 0.5)])
    m, it = geometric_median(cloud)
    assert np.linalg.norm(m) < 0.002 and it <= 200


def test_geometric_median_minimises_sum_of_distances(rng: np.random.Generator) -> None:
    pts = rng.normal(0, 1, (50, 3)) * [1.0, 2.0, 0.5]
    m, _ = geometric_median(pts)

    def cost(y: np.ndarray) -> float:
        return float(np.linalg.norm(pts - y, axis=1).sum())

    for _ in range(20):
        assert cost(m) <= cost(m + rng.normal(0, 1e-3, 3)) + 1e-9


def test_geometric_median_bad_input() -> None:
    with pytest.raises(DockingInputError):
        geometric_median(np.zeros((0, 3)))
    with pytest.raises(DockingInputError):
        geometric_median([[np.nan, 0.0, 0.0], [1.0, 1.0, 1.0]])


# --- building blocks ----------------------------------------------------------------------


def test_batched_hull_areas_match_scipy(rng: np.random.Generator) -> None:
    from scipy.spatial import ConvexHull

    q = rng.normal(size=(300, 25, 2))
    member = rng.random((300, 25)) < 0.4
    member[:, :3] = True
    got = batched_hull_areas(q, member)
    want = [ConvexHull(q[i][member[i]]).volume for i in range(300)]
    np.testing.assert_allclose(got, want, atol=1e-12)
    # Collinear and tiny sets have no area.
    line = np.zeros((1, 5, 2))
    line[0, :, 0] = np.arange(5)
    assert batched_hull_areas(line, np.ones((1, 5), bool))[0] == 0.0


def test_orthogonality_score_grid_vs_skewed(rng: np.random.Generator) -> None:
    g = np.array([(x, y) for x in range(5) for y in range(4)], float) * 0.1
    s, t1, t2 = orthogonality_score(g + rng.normal(0, 0.001, g.shape))
    assert s > 0.99 and abs(abs(t1 - t2) - 90.0) < 3.0
    shear = g @ np.array([[1.0, 0.0], [0.5, 1.0]])  # second axis at ~63 deg to the first
    assert orthogonality_score(shear)[0] == pytest.approx(math.sin(math.atan2(1, 0.5)), abs=0.03)
    line = np.column_stack([np.arange(6) * 0.1, np.zeros(6)])
    assert orthogonality_score(line)[0] == 0.0


# --- SC-RANSAC ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kind", ["clean", "back", "wall", "board", "collinear", "duplicates", "mixed"]
)
def test_fast_and_reference_select_the_same_plane(kind: str) -> None:
    for seed in range(2):
        rng = np.random.default_rng(1000 + seed)
        pts, truth = make_scene(rng, kind)
        fast = sc_ransac(pts, INTR)
        ref = sc_ransac_reference(pts, INTR)
        assert_same_selection(fast, ref)
        assert fast.plane.angle_to(truth) < math.radians(1.0)
        assert abs(fast.plane.d - truth.d) < 0.005


def test_sampled_mode_same_selection_and_reproducible() -> None:
    rng = np.random.default_rng(7)
    front, truth = grid_on_plane(rng, 9, 7, 0.12, 1.0, 0.2)
    pts = np.vstack([front, rng.uniform([-0.5, -0.4, 1.2], [0.5, 0.4, 2.0], (8, 3))])
    params = SCRansacParams(max_exhaustive_n=40, max_hypotheses=400)
    fast = sc_ransac(pts, INTR, params, rng=np.random.default_rng(3))
    ref = sc_ransac_reference(pts, INTR, params, rng=np.random.default_rng(3))
    assert fast.diagnostics["mode"] == "sampled" and fast.diagnostics["n_hypotheses"] == 400
    assert_same_selection(fast, ref)
    assert fast.plane.angle_to(truth) < math.radians(1.0)
    det1 = sc_ransac(pts, INTR, params)
    det2 = sc_ransac(pts, INTR, params)
    assert det1.hypothesis_index == det2.hypothesis_index


def test_structure_beats_inlier_count(rng: np.random.Generator) -> None:
    """More keypoints on a compact, non-grid cluster (e.g. detections on a board) than on
    the front grid: the count alone would choose the cluster; coverage and orthogonality
    choose the grid."""
    front, truth = grid_on_plane(rng, 4, 3, 0.25, 1.0, 0.1)
    clutter = np.column_stack(
        [rng.uniform(-0.12, 0.12, 14), rng.uniform(-0.12, 0.12, 14), np.full(14, 1.5)]
    )
    pts = np.vstack([front, clutter])
    by_count, _ = ransac_plane(pts, 0.01, rng, iterations=3000)
    assert by_count.angle_to(Plane.make([0.0, 0.0, -1.0], 1.5)) < math.radians(1.0)
    res = sc_ransac(pts, None)
    assert res.plane.angle_to(truth) < math.radians(1.0)
    assert res.inliers[:12].all() and not res.inliers[12:].any()
    assert_same_selection(res, sc_ransac_reference(pts, None))


def test_fov_pruning(rng: np.random.Generator) -> None:
    small, _ = grid_on_plane(rng, 3, 3, 0.05, 1.0)  # 0.01 m^2 << 10 % of ~1.1 m^2
    with pytest.raises(DockingError, match="FOV"):
        sc_ransac(small, INTR)
    assert sc_ransac(small, None).diagnostics["n_inliers"] == 9


def test_nan_and_duplicate_keypoints_are_dropped(rng: np.random.Generator) -> None:
    pts, truth = grid_on_plane(rng, 5, 4, 0.2, 1.0)
    bad = np.vstack([pts, [[np.nan, 0.0, 1.0]], pts[:2]])
    res = sc_ransac(bad, INTR)
    assert res.diagnostics["n_nonfinite"] == 1 and res.diagnostics["n_duplicates"] == 2
    assert res.inliers.shape == (len(bad),) and not res.inliers[20:].any()
    assert res.s_cop == pytest.approx(1.0)
    assert res.plane.angle_to(truth) < math.radians(1.0)


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.zeros((0, 3)), "at least 3"),
        (np.array([[0.0, 0, 1], [0.1, 0, 1]]), "at least 3"),
        (np.array([[0.0, 0, 1], [0.1, 0, 1], [0.0, 0, 1], [0.1, 0, 1]]), "at least 3"),
        (np.full((5, 3), np.nan), "at least 3"),
        (np.column_stack([np.linspace(-0.5, 0.5, 8), np.zeros(8), np.ones(8)]), "collinear"),
    ],
)
def test_sc_ransac_degenerate_keypoints(points: np.ndarray, match: str) -> None:
    for fn in (sc_ransac, sc_ransac_reference):
        with pytest.raises(DockingError, match=match) as info:
            fn(points, INTR)
        assert isinstance(info.value, PerceptionError)


@pytest.mark.parametrize("points", [np.zeros((4, 2)), np.zeros((2, 3, 3)), "abc"])
def test_sc_ransac_malformed_keypoints(points: object) -> None:
    with pytest.raises(DockingInputError) as info:
        sc_ransac(points, INTR)  # type: ignore[arg-type]
    assert isinstance(info.value, InputError)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("threshold_m", 0.0),
        ("threshold_m", math.nan),
        ("k_neighbours", 0),
        ("k_neighbours", 2.5),
        ("weights", (0.5, -1.0)),
        ("weights", (0.5,)),
        ("min_fov_fraction", -0.1),
        ("collinear_tol_m", math.inf),
        ("duplicate_tol_m", -1e-3),
        ("max_exhaustive_n", -1),
        ("max_hypotheses", 0),
    ],
)
def test_sc_ransac_params_name_the_bad_field(field: str, value: object) -> None:
    with pytest.raises(SCRansacParamsError, match=field) as info:
        SCRansacParams(**{field: value})  # type: ignore[arg-type]
    assert info.value.field == field
    assert isinstance(info.value, DockingInputError) and isinstance(info.value, InputError)


def test_sc_ransac_params_defaults_and_type(rng: np.random.Generator) -> None:
    params = SCRansacParams()
    assert params.collinear_tol == params.threshold_m
    assert SCRansacParams(collinear_tol_m=0.002).collinear_tol == 0.002
    assert SCRansacParams(weights=[0.3, 0.7]).weights == (0.3, 0.7)  # type: ignore[arg-type]
    pts, _ = grid_on_plane(rng, 4, 4, 0.2, 1.0)
    with pytest.raises(DockingInputError, match="SCRansacParams"):
        sc_ransac(pts, INTR, {"threshold_m": 0.01})  # type: ignore[arg-type]


# --- keypoints ----------------------------------------------------------------------------


def crossing_frame(rng: np.random.Generator) -> tuple[RGBDFrame, list[Detection], np.ndarray]:
    """A wall at 1.6 m with square 'crossings' (bar-sized patches) at 1.0 m."""
    h, w = INTR.height, INTR.width
    depth = np.full((h, w), 1.6, np.float32)
    centres = [(100, 80), (300, 80), (500, 250), (200, 280)]
    truth = []
    for u, v in centres:
        z = 1.0 + 0.02 * (u / w)
        patch = np.s_[v - 4 : v + 5, u - 12 : u + 13]
        depth[patch] = z + rng.normal(0, 0.001, depth[patch].shape)
        depth[v - 12 : v + 13, u - 4 : u + 5] = z + rng.normal(0, 0.001, (25, 9))
        truth.append([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z])
    depth[275:285, 195:205] = 0.0  # a depth hole at the last crossing's centre
    frame = RGBDFrame(np.zeros((h, w, 3), np.uint8), depth, INTR)
    dets = [
        Detection((u - 20.0, v - 20.0, 40.0, 40.0), 0.9, (float(u), float(v))) for u, v in centres
    ]
    return frame, dets, np.array(truth)


def test_keypoints_condense_crossings(rng: np.random.Generator) -> None:
    frame, dets, truth = crossing_frame(rng)
    dets.append(Detection((2000.0, 10.0, 30.0, 30.0), 0.5, (2015.0, 25.0)))  # off the image
    kps = keypoints(frame, dets, bar_diameter_m=0.01)
    assert list(kps.detection_index) == [0, 1, 2]
    np.testing.assert_allclose(kps.points, truth[:3], atol=0.002)
    reasons = dict(kps.dropped)
    assert "centre" in reasons[3] and "outside" in reasons[4]
    assert (kps.cluster_sizes >= 10).all()


def test_keypoints_empty_and_bad(rng: np.random.Generator) -> None:
    frame, _, _ = crossing_frame(rng)
    kps = keypoints(frame, [], bar_diameter_m=0.01)
    assert len(kps) == 0 and kps.points.shape == (0, 3)
    with pytest.raises(DockingInputError):
        keypoints(frame, [], bar_diameter_m=10.0)  # millimetres
    with pytest.raises(DockingInputError):
        keypoints(frame, ["not a detection"], bar_diameter_m=0.01)  # type: ignore[list-item]


# --- docking estimate ---------------------------------------------------------------------


def mount(x_m: float = 0.2, y_m: float = 0.05, z_m: float = 0.5) -> np.ndarray:
    """base_T_cam of a forward-looking camera: cam z = base x, cam x = -base y."""
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    t[:3, 3] = [x_m, y_m, z_m]
    return t


def cage_plane_cam(base_T_cam: np.ndarray, dist_m: float, yaw_rad: float) -> Plane:
    """The cage face in the camera frame: its normal toward the robot at yaw from -x,
    passing through (dist_m, 0, 0) of the base frame."""
    n_b = np.array([-math.cos(yaw_rad), -math.sin(yaw_rad), 0.0])
    d_b = -float(n_b @ [dist_m, 0.0, 0.0])
    r, t = base_T_cam[:3, :3], base_T_cam[:3, 3]
    return Plane.make(r.T @ n_b, d_b + float(n_b @ t))


@pytest.mark.parametrize("yaw_deg", [-20.0, 0.0, 12.0])
def test_docking_estimate_geometry(yaw_deg: float) -> None:
    yaw = math.radians(yaw_deg)
    b_T_c = mount()
    plane = cage_plane_cam(b_T_c, 1.3, yaw)
    s = 0.25  # reference point 0.25 m to the left along the face
    ref_b = np.array([1.3, 0.0, 0.7]) + s * np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    ref_c = np.linalg.inv(b_T_c) @ np.append(ref_b, 1.0)
    est = docking_estimate(plane, b_T_c, reference_point_cam=ref_c[:3])
    assert est.ok and est.reason is None
    assert est.heading_err_rad == pytest.approx(yaw, abs=1e-9)
    assert est.distance_m == pytest.approx(1.3 * math.cos(yaw), abs=1e-9)
    assert est.lateral_offset_m == pytest.approx(1.3 * math.sin(yaw) - s, abs=1e-9)
    # Without a reference point: measured from where the optical axis meets the face.
    assert docking_estimate(plane, b_T_c).ok


def test_docking_estimate_not_ok_and_bad_input() -> None:
    b_T_c = mount()
    floor = Plane.make(np.linalg.inv(b_T_c)[:3, :3] @ [0.0, 0.0, 1.0], 0.5)
    est = docking_estimate(floor, b_T_c)
    assert not est.ok and "horizontal" in (est.reason or "") and math.isnan(est.distance_m)
    behind = cage_plane_cam(b_T_c, 0.1, 0.0)  # the face passes between camera and base origin
    assert not docking_estimate(behind, b_T_c).ok
    good = cage_plane_cam(b_T_c, 1.0, 0.0)
    for bad in (np.eye(3), np.full((4, 4), np.nan), np.diag([1.0, 1.0, -1.0, 1.0])):
        with pytest.raises(DockingInputError):
            docking_estimate(good, bad)
    with pytest.raises(DockingInputError):
        docking_estimate(good, b_T_c, reference_point_cam=[np.nan, 0.0, 1.0])


def test_estimate_docking_bad_inputs_come_back_not_ok(rng: np.random.Generator) -> None:
    frame, dets, _ = crossing_frame(rng)
    b_T_c = mount()
    est, res, _ = estimate_docking(frame, [], 0.01, b_T_c)
    assert not est.ok and "empty detection list" in (est.reason or "") and res is None
    est, res, _ = estimate_docking(frame, dets[:2], 0.01, b_T_c)  # two keypoints
    assert not est.ok and "at least 3" in (est.reason or "")
    line = [Detection((u - 20.0, 60.0, 40.0, 40.0), 0.9, (float(u), 80.0)) for u in (100, 300)]
    est, _, _ = estimate_docking(frame, dets[:2] + line, 0.01, b_T_c)  # duplicates of two
    assert not est.ok


# --- on a simulated frame ----------------------------------------------------------------


def test_sim_frame_end_to_end() -> None:
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render

    rng = np.random.default_rng(4)
    group = preset_groups("viewpoint", 1, rng)[0]
    fs = group.frames[0]
    sim = render(
        GroupScenes(group, INTR).scene_for(fs), fs.world_T_cam, INTR, rng, lighting=fs.lighting
    )
    from cell.bench.docking import detections_from_targets

    dets = detections_from_targets(sim.targets, INTR.fx, 0.01)
    kps = keypoints(sim.rgbd, dets, bar_diameter_m=0.01)
    assert len(kps) >= 6
    res = sc_ransac(kps.points, INTR)
    n_gt, d_gt = sim.planes_cam["front"]
    gt = Plane.make(n_gt, d_gt)
    assert math.degrees(res.plane.angle_to(gt)) < 2.0
    assert abs(res.plane.d - gt.d) < 0.02


def test_run_docking_methods_on_a_sim_frame() -> None:
    from cell.bench.docking import METHODS, detections_from_targets, run_docking_methods, summarise
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render

    rng = np.random.default_rng(11)
    group = preset_groups("occlusion", 1, rng)[1]  # 30 % board
    fs = group.frames[0]
    scene = GroupScenes(group, INTR).scene_for(fs)
    sim = render(scene, fs.world_T_cam, INTR, rng, lighting=fs.lighting)
    dets = detections_from_targets(sim.targets, INTR.fx, 0.01)
    out = run_docking_methods(
        sim.rgbd, dets, 0.01, sim.planes_cam["front"], np.random.default_rng(0), max_points=4000
    )
    assert set(out["methods"]) == set(METHODS)
    sc = out["methods"]["sc_ransac"]
    assert sc["ok"] and sc["success"] and sc["angle_err_deg"] < 2.0 and sc["dist_err_mm"] < 20.0
    assert out["sc_ransac_reference"]["same_selection"] is True
    assert out["speedup_vs_reference"] > 0  # a ratio of times: its size is not tested
    assert out["cloud"]["n_points"] <= 4000
    for name in METHODS:
        entry = out["methods"][name]
        assert entry["ms"] >= 0 and isinstance(entry["success"], bool)
        if entry["ok"]:
            assert math.isfinite(entry["angle_err_deg"]) and math.isfinite(entry["dist_err_mm"])
    summary = summarise([out, out])
    assert summary["sc_ransac"]["success_rate"] == 1.0
    assert summary["sc_ransac_same_selection_rate"] == 1.0
    assert set(summary) >= set(METHODS)
