"""The tying layer is chosen by grid evidence (perception.layer_evidence), not by nearness.

Scenes: a 16 mm mesh at 0.55 m with a tool frame (four 20 mm pipes: four crossings) and a
box between camera and cage, as on the real ToF frame where the near-to-far rule took the
clutter plane. Recorded with the former rule (`segment_near_to_far`, the code before this
change): on the tool-frame scenes it chose the frame plane (d 0.30 m) with 4 false
detections and 0 of the mesh's 9-12 crossings; the new choice finds them all.
"""

from dataclasses import replace

import numpy as np
import pytest

import perception.pipeline as pipeline_mod
from cell.bench.detect import evaluate_frame
from drivers.sim.cage import CageSpec, LayerSpec
from drivers.sim.presets import site_camera
from drivers.sim.render import Lighting, render
from drivers.sim.scene import (
    BoardSpec,
    SceneMesh,
    SceneSpec,
    SimScene,
    box_mesh,
    build_scene,
    tube_mesh,
)
from perception.camera_presets import camera_preset
from perception.frames import CameraIntrinsics, RGBDFrame
from perception.grid_detector import BarSet, GridDetector, GridParams
from perception.layer_evidence import (
    EvidenceParams,
    GridEvidence,
    _families,
    crossing_support,
    grid_evidence,
    periodicity,
)
from perception.layers import TopLayer, segment_near_to_far
from perception.pipeline import Perception
from perception.planes import Plane

D435 = camera_preset("d435")
#: A 512x424 depth-only time-of-flight camera, like the real frame's.
TOF = CameraIntrinsics(fx=365.0, fy=365.0, cx=256.0, cy=212.0, width=512, height=424)


def _cage_pt(scene, x, y, z):
    t = scene.world_T_cage
    return t[:3, 3] + x * t[:3, 0] + y * t[:3, 1] + z * t[:3, 2]


def _pipe(scene, p0, p1, d):
    v, t = tube_mesh(np.linspace(_cage_pt(scene, *p0), _cage_pt(scene, *p1), 20), d / 2)
    return SceneMesh("pipe", "box", "box", v, t)


def _tool_clutter(scene, gap=0.22, w=0.16, h=0.12, d=0.02):
    """A rectangular frame of pipes (four crossings) and a box, `gap` in front of the mesh."""
    x0, x1, y0, y1, e = 0.03 - w / 2, 0.03 + w / 2, -h / 2, h / 2, 0.05
    v, t = box_mesh(
        _cage_pt(scene, 0.03, -0.13, gap + 0.05), (0.12, 0.06, 0.1), scene.world_T_cage[:3, :3]
    )
    return [
        _pipe(scene, (x0 - e, y0, gap), (x1 + e, y0, gap), d),
        _pipe(scene, (x0 - e, y1, gap), (x1 + e, y1, gap), d),
        _pipe(scene, (x0, y0 - e, gap + d), (x0, y1 + e, gap + d), d),
        _pipe(scene, (x1, y0 - e, gap + d), (x1, y1 + e, gap + d), d),
        SceneMesh("tool_body", "box", "box", v, t),
    ]


def _mesh_frame(cam, seed, board=None, clutter=True, cage=True, depth_only=False):
    lay = LayerSpec(0.016, 0.016, (0.15,), (0.15,))
    back = replace(lay, spacing_horizontal_m=(0.2,), spacing_vertical_m=(0.2,))
    spec = SceneSpec(
        cage=CageSpec(front=lay, back=back, layer_gap_m=0.25), wall_gap_m=1.0, board=board
    )
    rng = np.random.default_rng(seed)
    pose = site_camera(
        spec, rng, 0.55, np.deg2rad(8.0), np.deg2rad(-4.0), np.deg2rad(2.0), (0.03, 0.02)
    )
    scene = build_scene(spec, np.random.default_rng(seed + 1), pose, cam)
    meshes = list(scene.meshes)
    if not cage:
        meshes = [m for m in meshes if m.kind != "bar"]
    if clutter:
        meshes += _tool_clutter(scene)
    scene = SimScene(spec, meshes, scene.targets if cage else [], scene.world_T_cage, scene.cage)
    frame = render(scene, pose, cam, rng, lighting=Lighting())
    if depth_only:
        rgbd = frame.rgbd
        frame = replace(
            frame,
            rgbd=RGBDFrame(np.zeros_like(rgbd.color), rgbd.depth_m, rgbd.intrinsics, rgbd.stamp_s),
        )
    return scene, frame


def _old_choice(frame):
    """The pipeline with the former near-to-far layer rule."""
    saved = pipeline_mod.segment_semantic
    pipeline_mod.segment_semantic = segment_near_to_far
    try:
        return Perception().run(frame.rgbd)
    finally:
        pipeline_mod.segment_semantic = saved


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "cam,seed,board",
    [
        (D435, 101, None),  # a grid behind pipe + box clutter (a tool frame)
        (TOF, 0, None),
        (D435, 102, BoardSpec(coverage=0.3, gap_m=0.12, side="left")),  # ... and a board
    ],
    ids=["clutter_d435", "clutter_tof", "board_and_clutter_d435"],
)
def test_grid_behind_clutter_wins_over_the_nearer_plane(cam, seed, board):
    scene, frame = _mesh_frame(cam, seed, board)
    old = evaluate_frame(_old_choice(frame), frame, scene)
    assert not old["layer_ok"] and old["fp"] >= 4, "the near-to-far rule took the clutter"
    result = Perception().run(frame.rgbd)
    ev = evaluate_frame(result, frame, scene)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0 and ev["tp"] >= 6
    # Why the layer won is in the diagnostics and the result's layer search.
    search = result.layer_search
    assert search is not None and search.chosen is not None
    won = search.scored[search.chosen].evidence
    assert won.is_grid and all(
        c.evidence.score < won.score for c in search.scored if c.distance_m < 0.45
    )
    assert any(d.startswith("tying layer") for d in result.diagnostics)
    assert result.to_json()["layer_candidates"]["chosen"] == search.chosen


@pytest.mark.timeout(120)
def test_depth_only_tof_frame():
    scene, frame = _mesh_frame(TOF, 3, depth_only=True)
    assert not frame.rgbd.color.any()
    ev = evaluate_frame(Perception().run(frame.rgbd), frame, scene)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 6


@pytest.mark.timeout(120)
def test_no_cage_gives_an_empty_result_with_a_diagnostic():
    # The tool frame's plane alone is grid-like (four crossings of 20 mm pipes); without it
    # there is only a board, a box and a wall: no candidate is a grid.
    _, frame = _mesh_frame(TOF, 5, BoardSpec(0.4, 0.15, "right"), clutter=False, cage=False)
    result = Perception().run(frame.rgbd)
    assert result.intersections == [] and result.plane is None
    assert result.diagnostics[0].startswith("no cage in view: no candidate plane looks like")
    assert result.layer_search is not None and result.layer_search.scored
    assert not any(c.evidence.is_grid for c in result.layer_search.scored)
    assert any("no grid:" in d for d in result.diagnostics)


def test_a_strip_of_a_grid_below_the_floor_is_named_in_the_refusal():
    """A plate hiding all but a strip of the cage (occ_plate 2/1: two crossings in a strip
    9 % of the view wide) leaves no grid: the refusal says that too little of a cage is in
    view, and where, rather than that there is none. A textured wall's few weakly
    supported "crossings" off its bars do not make it the one named."""
    from perception.layer_evidence import GridEvidence
    from perception.layers import LayerCandidate, LayerSearch
    from perception.pipeline import _no_grid_line

    def cand(
        d: float, crossings: int, support: float, coverage: float, reason: str
    ) -> LayerCandidate:
        ev = GridEvidence(
            angle_deg=89.0,
            crossings=crossings,
            support=support,
            coverage=coverage,
            reason=reason,
            bar_directions=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
        )
        return LayerCandidate(Plane.make([0.0, 0.0, -1.0], d), d, 10000, ev)

    search = LayerSearch(
        scored=[
            cand(0.64, 2, 0.92, 0.96, "2 supported crossings < 4"),
            cand(2.46, 3, 0.58, 0.68, "3 supported crossings < 4"),
        ]
    )
    line = _no_grid_line(search)
    assert line.startswith("no cage in view: no candidate plane looks like a rebar grid; ")
    assert "at 0.64 m, shows 2 crossing(s)" in line and "(2 supported crossings < 4)" in line
    assert line.endswith(
        "too little of a cage in view (hidden, or at the view's edge)? move the camera"
    )
    # Crossings enough, failing the floor for another reason: that reason, no hint.
    wide = LayerSearch(
        scored=[cand(0.56, 14, 0.96, 0.78, "bar width 3 mm outside the rebar range")]
    )
    line = _no_grid_line(wide)
    assert line.endswith(
        "shows 14 crossing(s) of two bar families at 89 deg (bar width 3 mm outside the rebar range)"
    )
    # No crossings, or one bar family: nothing of a grid to name.
    bare = LayerSearch(scored=[replace(search.scored[0], evidence=GridEvidence(crossings=2))])
    assert _no_grid_line(bare) == "no cage in view: no candidate plane looks like a rebar grid"


# -- the score components on synthetic rasters ------------------------------------------


def _layer_of(points_2d, z=0.8):
    """A TopLayer of points on the plane z = `z` facing the camera."""
    intr = CameraIntrinsics(fx=900.0, fy=900.0, cx=320.0, cy=240.0, width=640, height=480)
    depth = np.full((480, 640), z, dtype=np.float32)
    frame = RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, intr)
    pts = np.column_stack([points_2d, np.full(len(points_2d), z)])
    return TopLayer(
        frame, Plane.make([0, 0, -1], z), np.ones((480, 640), bool), pts, np.arange(len(pts)), "t"
    )


def _grid_points(spacing=0.12, d=0.012, n=5, extent=0.6, step=0.002):
    g = np.arange(-extent / 2, extent / 2, step)
    xx, yy = np.meshgrid(g, g)
    xx, yy = xx.ravel(), yy.ravel()
    offs = (np.arange(n) - (n - 1) / 2) * spacing
    on = np.zeros(len(xx), bool)
    for o in offs:
        on |= (np.abs(xx - o) <= d / 2) | (np.abs(yy - o) <= d / 2)
    return np.column_stack([xx[on], yy[on]]), np.column_stack([xx, yy])


@pytest.mark.timeout(30)
def test_periodicity_peaks_at_the_bar_spacing_and_not_on_a_plateau():
    cell = 0.002
    prof = np.zeros(400)
    prof[10::60] = 50.0  # bars every 0.12 m
    value, lag = periodicity(prof, cell, EvidenceParams())
    assert value > 0.8 and abs(lag - 0.12) < 0.005
    plateau = np.zeros(400)
    plateau[50:350] = 50.0  # a board: one wide step
    assert periodicity(plateau, cell, EvidenceParams())[0] < 0.1
    one = np.zeros(400)
    one[200] = 50.0  # a lone edge or pipe
    assert periodicity(one, cell, EvidenceParams())[0] < 0.05


@pytest.mark.timeout(60)
def test_two_sparse_parallel_layers_with_the_same_bars_are_a_cage():
    """d435_near, tuning seed 304 frame 0: a 200 mm mesh seen from 0.3 m shows three
    crossings in each layer, below the floor, and the frame read as no cage. The two
    layers carry the same bar families, one behind the other: the nearer is tied."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", 304, 0)
    result = Perception().run(sim.rgbd)
    assert any(n.startswith("paired layers:") for n in result.layer_search.notes)
    assert not any(c.evidence.is_grid for c in result.layer_search.scored)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0 and ev["tp"] >= 2


@pytest.mark.timeout(30)
def test_families_crossings_and_coverage_on_a_grid_raster():
    grid_pts, _ = _grid_points()
    ev = grid_evidence(_layer_of(grid_pts), 0.002)
    assert ev.is_grid, ev.reason
    assert 85 <= ev.angle_deg <= 90 and ev.families > 0.6
    assert ev.periodicity > 0.5 and abs(ev.spacing_m[0] - 0.12) < 0.01
    assert ev.crossings == 25 and ev.support > 0.9
    assert ev.coverage > 0.9
    assert 0.008 <= ev.bar_diameter_m <= 0.018


@pytest.mark.timeout(30)
def test_board_and_single_pipe_are_no_grid():
    _, board = _grid_points()
    ev = grid_evidence(_layer_of(board), 0.002)
    assert not ev.is_grid and ev.crossings == 0
    g = np.arange(-0.3, 0.3, 0.002)
    xx, yy = np.meshgrid(g, g)
    pipe = np.column_stack([xx.ravel(), yy.ravel()])[np.abs(yy.ravel()) <= 0.01]
    ev = grid_evidence(_layer_of(pipe), 0.002)
    assert not ev.is_grid and ev.score == 0.0
    assert isinstance(ev, GridEvidence) and "no grid" in ev.summary()


@pytest.mark.timeout(30)
def test_family_energy_and_arm_support_on_a_raster():
    occ = np.zeros((300, 300), np.uint8)
    for o in (50, 110, 170, 230):
        occ[:, o - 3 : o + 3] = 1
        occ[o - 3 : o + 3, :] = 1
    cell = 0.002
    lo = np.zeros(2)
    hi = np.array([0.6, 0.6])
    offs = (np.array([50, 110, 170, 230]) + 0.5) * cell
    a = BarSet(np.array([1.0, 0.0]), np.array([0.0, 1.0]), offs, 0.012)
    b = BarSet(np.array([0.0, 1.0]), np.array([1.0, 0.0]), offs, 0.012)
    assert _families(occ, (a, b), 10.0) > 0.9
    det = GridDetector(GridParams(cell_m=cell))
    sup = crossing_support(det, occ, lo, hi, a, b, 600)
    assert len(sup) == 16 and sup.min() > 0.9
    # Filled beside the bars (a board with bar-like edges): no crossing has support.
    board = occ.copy()
    board[40:240, 40:240] = 1
    assert len(crossing_support(det, board, lo, hi, a, b, 600)) <= 4


# -- pruned scoring (issue 16: the layer choice's cost) ----------------------------------


@pytest.mark.timeout(120)
def test_pruned_scoring_keeps_the_choice_and_the_scored_evidence():
    from perception.layers import Cloud, LayerParams, _choice_order, score_candidates, score_skipped

    _, frame = _mesh_frame(D435, 101)
    p = LayerParams()
    full = score_candidates(Cloud(frame.rgbd, 3), p, np.random.default_rng(0), prune=False)
    pruned = score_candidates(Cloud(frame.rgbd, 3), p, np.random.default_rng(0))
    assert _choice_order(pruned, p)[0] == _choice_order(full, p)[0]
    assert any(c.bound is not None for c in pruned), "the far layers are skipped"
    for a, b in zip(full, pruned, strict=True):
        if b.bound is None:
            assert b.evidence == a.evidence
        else:
            assert not b.evidence.is_grid and b.evidence.reason.startswith("not scored")
    # Scored after all, they are what the full scoring gives.
    assert [c.evidence for c in score_skipped(pruned)] == [c.evidence for c in full]


@pytest.mark.timeout(120)
def test_skipped_candidates_are_scored_when_the_winner_gives_too_few_detections():
    from perception.layers import LayerSearch, segment_semantic

    class Nothing:
        def detect(self, top):
            return []

    _, frame = _mesh_frame(D435, 101)
    search = LayerSearch()
    segment_semantic(frame.rgbd, Nothing(), np.random.default_rng(0), search=search)
    assert search.scored and all(c.sample is None for c in search.scored)
    assert not any(c.evidence.reason.startswith("not scored") for c in search.scored)
    # Every grid is tried but those behind a tried grid that carries their bars and fills
    # the view (the layer behind is never tied through it).
    behind = [n for n in search.notes if "not tried: it lies behind the grid" in n]
    assert behind
    assert len(search.candidates) + len(behind) == sum(c.evidence.is_grid for c in search.scored)


@pytest.mark.parametrize(("seed", "frame"), [(233, 1), (243, 1)])
def test_a_close_layer_takes_the_tilt_of_the_parallel_grid_behind(seed: int, frame: int):
    """d435_near tuning seeds 233 and 243: the front layer 0.26-0.28 m away shows two
    crossings, and the fit through its few bars tilts 2.4 and 4.6 deg off; the grid behind
    reads within 0.5 deg. The chosen layer takes that grid's normal (its offset its own),
    and the grid behind is not what it becomes: it stays the front layer, at its depth."""
    from drivers.sim.conditions import condition_frame
    from perception.pipeline import Perception

    cs, scene, sim = condition_frame("d435_near", seed, frame)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and result.layer.mid_plane is not None
    assert any(n.startswith("tilt:") for n in result.layer_search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0
    n_front, d_front = sim.planes_cam["front"]
    assert abs(result.layer.mid_plane.d - d_front) < 0.01
    # Without the grid behind to lean on, the layer's own fit is off by more than 2 deg.
    search = result.layer_search
    own_n = search.scored[search.chosen].plane.n
    assert np.degrees(np.arccos(min(1.0, abs(float(own_n @ n_front))))) > 2.0


@pytest.mark.parametrize(
    ("condition", "seed", "frame"), [("d435_near", 250, 0), ("bars_20_32mm", 248, 1)]
)
def test_a_front_grid_filling_the_view_is_the_outer_layer_however_few_its_crossings(
    condition: str, seed: int, frame: int
):
    """Tuning frames where the front layer (0.34 and 0.78 m away) is a grid of four and six
    crossings filling the view and the back one shows 13 and 21: the front scored 0.32-0.34
    of the back (under `front_ratio`), and the back layer was tied through it (11 and 18
    false crossings). Compared per unit of view, as the same mesh seen nearer, it is the
    outer layer."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame(condition, seed, frame)
    result = Perception().run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0 and ev["tp"] >= 2
    search = result.layer_search
    won = search.scored[search.chosen]
    behind = [c for c in search.scored if c.evidence.is_grid and c.distance_m > won.distance_m]
    assert behind and won.evidence.score < 0.35 * max(c.evidence.score for c in behind)


@pytest.mark.parametrize(("seed", "frame", "fitted"), [(421, 0, True), (433, 1, False)])
def test_no_cylinder_through_a_flat_layer_with_its_back_layer_inside(
    seed: int, frame: int, fitted: bool
):
    """d435_near tuning frames: a front layer at 0.28 and 0.35 m, the back layer 0.15 and
    0.25 m behind. A cylinder through the front layer's strip (radius 0.39 and 0.70 m)
    bent into the back layer at the view's edges and took its crossings: 2 false of 4
    each. A grid parallel to the layer, nearer behind it than the radius, lies inside
    the cylinder: the back layer of a flat cage. (On 433/1 the cylinder fit now finds
    none to begin with.)"""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", seed, frame)
    result = Perception().run(sim.rgbd)
    notes = result.layer_search.notes
    assert any(n.startswith("flat layer: no cylinder") for n in notes) is fitted
    assert result.layer is not None and result.layer.surface is None
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 1


@pytest.mark.parametrize(("seed", "frame"), [(508, 1), (558, 1)])
def test_a_close_layer_with_no_grid_behind_takes_the_normal_across_its_bars_axes(
    seed: int, frame: int
):
    """d435_near tuning frames at 0.32 m, tied as paired layers (no grid behind to lean
    on): the plane fitted to two or three bars a family read 2.0-2.2 deg off, over the
    bench's 2 deg. The normal across the two families' bar axes reads within 0.6 deg."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", seed, frame)
    result = Perception().run(sim.rgbd)
    search = result.layer_search
    assert any("normal across its bars' axes" in n for n in search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0
    n_front, _ = sim.planes_cam["front"]

    def off_deg(n: np.ndarray) -> float:
        return float(np.degrees(np.arccos(min(1.0, abs(float(n @ n_front))))))

    assert off_deg(result.layer.mid_plane.n) < 1.0
    assert off_deg(search.scored[search.chosen].plane.n) > 2.0  # the fit it replaces


def test_the_layer_behind_a_front_grid_with_too_few_detections_is_not_tried():
    """d435_near tuning frame 666/1: the front layer at 0.37 m is the best grid (7
    crossings, filling the view), but the detector kept fewer than `min_detections` of
    them; the next grid by score, the back layer at 0.64 m, was tied through it (6 false
    crossings, both front crossings missed). A grid behind a tried grid that carries its
    bars and fills the view is the layer behind: it is not tried, and the front grid
    stands with the crossings found."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", 666, 1)
    result = Perception().run(sim.rgbd)
    search = result.layer_search
    assert any("not tried: it lies behind the grid" in n for n in search.notes)
    won = search.scored[search.chosen]
    assert all(
        c.distance_m > won.distance_m for c in search.scored if c.evidence.is_grid and c is not won
    )
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 1


def test_the_layers_parallel_to_an_off_normal_grid_are_candidates_too():
    """occ_pipe tuning frame 1329/0: a pipe 0.33 m away is the dominant plane, so the
    histogram layers were cut along its normal; the cage's back layer came from a RANSAC
    plane and its front layer from one 4.5 deg off it (4 of its 12 crossings in its band),
    and the back layer was tied through the front one (15 false crossings, 12 missed). The
    layers along the back grid's own normal hold the front layer whole."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("occ_pipe", 1329, 0)
    result = Perception().run(sim.rgbd)
    search = result.layer_search
    assert any(n.startswith("parallel layers:") for n in search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0


def test_the_layer_behind_a_strip_of_the_outer_layer_is_not_tied(monkeypatch):
    """d435_near tuning frame 737/0: the D435 measures the front layer only where it lies
    beyond its 0.28 m range, a strip with one crossing whose plane reads 10 deg off; the
    back layer behind it is the best grid. It was tied through the front layer: 6 false
    crossings. The strip, carrying the grid's two bar families and spanning the view one
    way, is the tying layer instead. Its own front bar under the range, a lone band of
    invalid depth in front of it, once refused it too; a lone band is one thing under the
    range, not an outer layer (`near_occluders.is_lone_band`), and its crossing is tied."""
    import perception.layers as layers_mod
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", 737, 0)
    result = Perception().run(sim.rgbd)
    assert any(n.startswith("outer layer: the strip at") for n in result.layer_search.notes)
    assert any(d.startswith("clutter under range: one band") for d in result.diagnostics)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["tp"] == 1 and ev["fp"] == 0 and ev["fn"] == 0
    # Without the rule, the strip's bars still refuse the layer behind it
    # (`_outer_bars_in_front`); without both, that layer is tied.
    monkeypatch.setattr(layers_mod, "_sparse_outer_in_front", lambda *a, **k: None)
    refused = Perception().run(sim.rgbd)
    assert refused.intersections == [] and refused.diagnostics[0].startswith("layer refused")
    monkeypatch.setattr(layers_mod, "_outer_bars_in_front", lambda *a, **k: None)
    tied = Perception().run(sim.rgbd)
    assert evaluate_frame(tied, sim, scene, cs.noise.min_range_m)["fp"] >= 3


def test_a_strip_of_the_outer_layer_without_a_crossing_refuses_the_layer_behind():
    """d435_near tuning frame 1921/0: the front layer lies 0.27 m away, under the D435's
    range but for a strip whose bars (both families, on its bars: coverage 0.97) show no
    crossing. The back layer behind was tied through it: 8 false crossings. The frame is
    refused, asking for the camera to move back. A plate in front of a cage shows two
    families at right angles too, on its own edges, not on bars (coverage 0.24-0.27), and
    does not refuse the layer behind it (occ_plate tuning frame 1929/1: 23 crossings)."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", 1921, 0)
    result = Perception().run(sim.rgbd)
    assert result.intersections == []
    assert any("move the camera back" in d for d in result.diagnostics), result.diagnostics
    cs, scene, sim = condition_frame("occ_plate", 1929, 1)
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0, ev


def test_a_plane_cutting_across_the_layer_is_no_strip_of_its_outer_layer():
    """occ_pipe report frame 1908/0 (found on the report range, not tuned on: no tuning
    frame showed it): a plane 8.4 deg off the front layer through a pipe 81 mm in front
    and the layer's own near edge, below the grid floor with 14 crossings, was read as a
    strip of an outer layer, and the front layer's 41 crossings were refused. An outer
    layer lies wholly in front of the layer; this plane has a quarter of the layer's
    points in front of it or within a band behind (`_cuts_across`)."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("occ_pipe", 1908, 0)
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0, ev


@pytest.mark.parametrize(("seed", "frame"), [(314, 1), (683, 1)])
def test_a_strip_of_the_outer_layer_is_tied_parallel_to_the_grid_behind(seed: int, frame: int):
    """d435_near tuning frames at 0.26-0.32 m: the front layer is measured only as a strip
    beyond the D435's range, with one crossing in range; the back layer is the best grid.
    Refused, the crossing was missed; the strip cut parallel to the grid behind (a cage's
    layers are tied parallel) holds it, and its plane and mid-plane read within 2 deg."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("d435_near", seed, frame)
    result = Perception().run(sim.rgbd)
    search = result.layer_search
    assert any(n.startswith("outer layer: the strip at") for n in search.notes)
    won = search.scored[search.chosen]
    assert not won.evidence.is_grid and won.evidence.crossings <= 2
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0 and ev["tp"] >= 1


def test_the_strip_is_found_among_the_candidates_wherever_it_stands(monkeypatch):
    """The strip's index was looked up with `list.index`, whose `==` on a candidate before
    it compares their planes' arrays and raises (a traceback on cylinder_tof tuning frame
    992/0). With the strip put last among the scored candidates, it is still the one
    chosen, and its crossing is tied."""
    import perception.layers as layers_mod
    from drivers.sim.conditions import condition_frame

    real = layers_mod._sparse_outer_in_front

    def strip_last(cloud, layer, search, params, evidence_params):
        found = real(cloud, layer, search, params, evidence_params)
        if found is not None:
            chosen = search.scored[search.chosen]
            search.scored = [c for c in search.scored if c is not found[0]] + [found[0]]
            search.chosen = next(k for k, c in enumerate(search.scored) if c is chosen)
        return found

    monkeypatch.setattr(layers_mod, "_sparse_outer_in_front", strip_last)
    cs, scene, sim = condition_frame("d435_near", 314, 1)
    result = Perception().run(sim.rgbd)
    search = result.layer_search
    assert any(n.startswith("outer layer: the strip at") for n in search.notes)
    assert search.chosen == len(search.scored) - 1
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 1


def _evidence_second_family_from(monkeypatch, min_deg: float) -> None:
    """The grid evidence with its second bar family searched from `min_deg` off the first
    (as it was, at the detector's 30 deg floor), to reach the rules that backstop it."""
    import perception.layer_evidence as evidence_mod

    real = evidence_mod.GridParams

    def params(**kw):  # type: ignore[no-untyped-def]
        return real(**{**kw, "min_bar_angle_deg": min_deg})

    monkeypatch.setattr(evidence_mod, "GridParams", params)


@pytest.mark.parametrize(("seed", "frame", "front"), [(894, 0, 23), (907, 1, 26)])
def test_a_thick_bar_front_mesh_reads_both_families_and_is_tied(
    monkeypatch, seed: int, frame: int, front: int
):
    """bars_20_32mm tuning frames 894/0 and 907/1: searched from 30 deg off the first, the
    evidence's second family refined to 22 deg on the front mesh of 20-32 mm bars, which
    was then no grid, and the back layer was tied through it (32 and 33 false crossings,
    all in front missed). Searched where a grid's family can lie (60 deg on), it reads
    both, and the front mesh is the grid tied, without the rule that backstops it."""
    import perception.layers as layers_mod
    from drivers.sim.conditions import condition_frame

    monkeypatch.setattr(layers_mod, "_misread_outer_in_front", lambda *a, **k: None)
    cs, scene, sim = condition_frame("bars_20_32mm", seed, frame)
    result = Perception().run(sim.rgbd)
    chosen = result.layer_search.scored[result.layer_search.chosen]
    assert chosen.evidence.is_grid and chosen.evidence.angle_deg > 80.0
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] == front
    _evidence_second_family_from(monkeypatch, 30.0)
    tied = Perception().run(sim.rgbd)
    assert evaluate_frame(tied, sim, scene, cs.noise.min_range_m)["fp"] >= 10


def test_an_outer_layer_whose_second_family_was_misread_is_tied(monkeypatch):
    """bars_20_32mm tuning frame 894/0, its evidence's second family searched from 30 deg
    (as before it was searched from 60): it read the front mesh's second bar family 22 deg
    from its first (no grid), and the back layer was tied through it: 32 false crossings,
    the front layer's 23 missed. The detector run on the front layer reads both of the
    back grid's families there, and it is tied."""
    import perception.layers as layers_mod
    from drivers.sim.conditions import condition_frame

    _evidence_second_family_from(monkeypatch, 30.0)
    cs, scene, sim = condition_frame("bars_20_32mm", 894, 0)
    result = Perception().run(sim.rgbd)
    search = result.layer_search
    assert any(n.startswith("outer layer: candidate") for n in search.notes)
    assert not search.scored[search.chosen].evidence.is_grid
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 20
    monkeypatch.setattr(layers_mod, "_misread_outer_in_front", lambda *a, **k: None)
    tied = Perception().run(sim.rgbd)
    assert evaluate_frame(tied, sim, scene, cs.noise.min_range_m)["fp"] >= 10


def test_the_layer_behind_outer_bars_with_their_crossings_hidden_is_not_tied(monkeypatch):
    """occ_plate tuning frame 890/0: a plate hides every crossing of the front layer, whose
    bars stay in view round it; the back layer seen through them was the only grid and
    was tied (2 false crossings). The front layer's bars, both families across the view,
    refuse it."""
    import perception.layers as layers_mod
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("occ_plate", 890, 0)
    result = Perception().run(sim.rgbd)
    assert result.intersections == [] and result.layer is None
    assert result.diagnostics[0].startswith("layer refused: the bars of the cage's outer layer")
    assert evaluate_frame(result, sim, scene, cs.noise.min_range_m)["layer_ok"]
    monkeypatch.setattr(layers_mod, "_outer_bars_in_front", lambda *a, **k: None)
    tied = Perception().run(sim.rgbd)
    assert evaluate_frame(tied, sim, scene, cs.noise.min_range_m)["fp"] >= 1


def test_a_low_resolution_layer_at_range_is_sampled_finer_for_its_evidence():
    """The grid evidence's strided samples are pixels of any camera: 3 px of a 512x424
    ToF (focal length 365 px) at 1.2 m are 10 mm, wider than the raster's largest cell, so
    the band is taken at full resolution at the widest stride within it (2 px: 6.6 mm). A
    D435 at the same range keeps its subsample."""
    from perception.layers import Cloud

    plane = Plane.make([0.0, 0.0, -1.0], 1.2)
    for intr, stride in (
        (CameraIntrinsics(365.0, 365.0, 256.0, 212.0, 512, 424), 2),
        (CameraIntrinsics(910.0, 910.0, 640.0, 360.0, 1280, 720), 3),
    ):
        depth = np.full((intr.height, intr.width), 1.2, np.float32)
        cloud = Cloud(RGBDFrame(np.zeros((*depth.shape, 3), np.uint8), depth, intr), 3)
        sub = cloud.sub_layer(plane, 0.025)
        sample, got = cloud.evidence_sample(sub, 0.025, 0.008)
        assert got == stride
        assert len(sample.points_cam) == pytest.approx(depth.size / stride**2, rel=0.02)
        rows, cols = np.divmod(sample.pixel_idx, intr.width)
        assert (rows % stride == 0).all() and (cols % stride == 0).all()


@pytest.mark.parametrize("seed, frame", [(1551, 0), (1570, 1)])
def test_an_inclined_cage_through_a_low_resolution_tof_is_tied_on_its_front_layer(seed, frame):
    """tof_inclined tuning frames: sampled every 3 px the front layer's 8-10 mm bars at
    1.2 m were one dotted line each, its raster read its families 52 deg apart (no grid),
    and the back layer was tied (59 and 54 false crossings)."""
    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("tof_inclined", seed, frame)
    result = Perception().run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] <= 1
