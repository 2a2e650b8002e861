"""GridDetector and the layer choice off the presets (issue 16): one frame per fixed cause,
rendered from the robustness conditions (`drivers.sim.conditions`, tuning seeds >= 100)."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.sim.conditions import condition_rng, draw_condition, render_condition
from perception.grid_detector import GridDetector
from perception.layers import Cloud, LayerParams, bars_extent_m, segment_semantic
from perception.pipeline import Perception
from perception.planes import Plane


def _frame(name: str, seed: int, index: int, n_frames: int | None = None):
    """Frame `index` of a condition's seed drawn with `n_frames` (index + 1 by default; the
    bench and the tuning scans draw 2, and the draw differs with the count)."""
    rng = condition_rng(name, seed)
    cs = draw_condition(name, n_frames or index + 1, rng)
    for k, (scene, sim) in enumerate(render_condition(cs, rng)):
        if k == index:
            return scene, sim
    raise AssertionError("unreachable")


def _front(sim) -> Plane:
    n, d = sim.planes_cam["front"]
    return Plane.make(n, d)


def _layer_ok(plane: Plane, gt: Plane) -> bool:
    """`bench detect`'s front-layer test: <= 2 deg, <= 15 mm in d."""
    return bool(np.degrees(plane.angle_to(gt)) <= 2.0 and abs(plane.d - gt.d) <= 0.015)


@pytest.fixture(scope="module")
def thick_bars():
    # 20-32 mm bars, 150-300 mm spacing, seen from ~0.9 m: the front layer has 10 crossings
    # in view.
    return _frame("bars_20_32mm", 101, 1)


@pytest.fixture(scope="module")
def thick_bars_offset():
    # 20-32 mm bars whose fitted (visible-surface) plane lies 17 mm in front of the layer.
    return _frame("bars_20_32mm", 100, 1)


def test_thick_bars_are_bars(thick_bars):
    """28-32 mm bars read up to ~1.25 d wide in the projection profile; at a 30 mm width
    limit one family was lost (7 of the 10 crossings, and the layer choice fell through to the
    back layer)."""
    _, sim = thick_bars
    gt = _front(sim)
    top = Cloud(sim.rgbd, 3).layer(gt, LayerParams().band_m, "gt")
    det = GridDetector()
    dets = det.detect(top)
    assert len(dets) >= 10
    assert det.last_bar_diameter_m is not None and det.last_bar_diameter_m > 0.02


def test_thick_bars_front_layer_chosen(thick_bars):
    _, sim = thick_bars
    found = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert found is not None
    top, dets = found
    assert len(dets) >= 10
    # The chosen layer is the front one (its fitted plane within a bar diameter of it).
    assert abs(top.plane.d - _front(sim).d) <= 0.032


def test_mid_plane_through_crossings(thick_bars_offset):
    """With thick bars the visible-surface fit lies up to a bar diameter in front of the
    layer; the plane through the crossings' mid-plane points is the layer's."""
    _, sim = thick_bars_offset
    gt = _front(sim)
    found = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert found is not None
    top, _ = found
    assert not _layer_ok(top.plane, gt)  # the cause: the surface fit is 17 mm off
    assert top.mid_plane is not None
    assert _layer_ok(top.mid_plane, gt)


def test_a_thick_mesh_cut_at_its_mid_plane_is_re_cut_before_it_is_judged():
    """bars_20_32mm tuning frame 1270/1: a front mesh of 28 mm bars over 32 mm ones (60 mm
    deep) at 1.0 m, its candidate plane within 2 mm of the mid-plane. The band (25 mm either
    side) cut the front bars' ridges off: the detector read the families 7-9 mm wide and
    found 2 crossings where the evidence read 31, and the layer was tied with those 2 (all
    12 counted missed). Re-cut to the bars' own depth extent, it finds them."""
    from cell.bench.detect import evaluate_frame

    scene, sim = _frame("bars_20_32mm", 1270, 1)
    plane = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert plane is not None
    band = Cloud(sim.rgbd, 1).layer(plane[0].plane, LayerParams().band_m, "semantic")
    # The band alone no longer loses them: its bars' widths were read at half their
    # profile peaks' prominence, and the clipped plateaus' came out a few mm; read at half
    # their height, the band holds the crossings too. The re-cut must not lose them.
    assert len(GridDetector().detect(band)) >= LayerParams().min_detections
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 11


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 45.0, 90.0 + 45.0])
def test_bar_width_reads_the_same_at_any_angle_to_the_raster(angle_deg: float):
    """Cells of a 2 mm raster holding 8 mm bars, 150 mm apart, at `angle_deg` to the raster.
    At 45 deg the cells project onto offsets 0.71 of a bin apart; counted into the nearest
    bin the profile alternates one and two diagonals, and its tallest spike read the bars
    3 mm wide (roll_any tuning frame 1280/0, below)."""
    cell = 0.002
    g = (np.arange(-100, 100) + 0.5) * cell
    u, v = np.meshgrid(g, g)
    a = np.deg2rad(angle_deg)
    across = -u * np.sin(a) + v * np.cos(a)
    on = np.abs((across + 0.075) % 0.15 - 0.075) <= 0.004
    cells = np.column_stack([u[on], v[on]])
    bars = GridDetector()._bars_along(cells, a)
    assert bars is not None and len(bars.offsets_m) >= 2
    assert abs(bars.diameter_m - 0.008) <= 0.002


def test_a_cage_seen_rolled_45_deg_is_a_grid():
    """roll_any tuning frame 1280/0: the camera rolled 45 deg, the cage's 8 and 10 mm bars
    on the raster's diagonals. Every candidate read "bar width 3 mm outside the rebar
    range", and the frame had no cage in view (10 crossings missed)."""
    from cell.bench.detect import evaluate_frame

    scene, sim = _frame("roll_any", 1280, 0, n_frames=2)
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 9


def test_sparse_tof_raster_follows_the_pixel_footprint():
    """A 512x424 ToF at ~1.4 m samples the plane every ~4 mm: on a fixed 2 mm raster the
    bars broke into dots (4 of 137 crossings found, 17 false); the raster cell follows the
    pixel footprint."""
    from cell.bench.detect import evaluate_frame
    from perception.pipeline import Perception

    scene, sim = _frame("tof_512x424", 104, 0)
    res = Perception().run(sim.rgbd)
    ev = evaluate_frame(res, sim, scene)
    assert ev["layer_ok"]
    assert ev["tp"] >= 0.95 * (ev["tp"] + ev["fn"])
    assert ev["fp"] <= 0.02 * max(1, ev["tp"])


def test_the_raster_follows_the_sparse_part_of_a_layer_not_its_median():
    """An inclined layer's far part is sampled more sparsely than its median: z^2 / (fx d)
    per point, at the 90th percentile. Facing the camera it is z / fx everywhere."""
    from perception.grid_detector import _sparse_footprint_m

    flat = np.column_stack([np.zeros(100), np.zeros(100), np.full(100, 1.2)])
    assert _sparse_footprint_m(flat, Plane.make([0.0, 0.0, -1.0], 1.2), 365.0) == (
        pytest.approx(1.2 / 365.0)
    )
    # A plane 0.9 m away with points 0.8-1.2 m deep: the far tenth's footprint, 1 mm
    # above the median's.
    z = np.linspace(0.8, 1.2, 101)
    inclined = np.column_stack([np.zeros(101), np.zeros(101), z])
    got = _sparse_footprint_m(inclined, Plane.make([0.0, 0.6, -0.8], 0.9), 365.0)
    assert got == pytest.approx(np.percentile(z * z, 90) / (365.0 * 0.9))
    assert got > np.median(z * z) / (365.0 * 0.9) + 0.001


@pytest.mark.parametrize(
    ("condition", "seed", "frame"), [("tof_512x424", 1540, 0), ("tof_inclined", 1523, 1)]
)
def test_a_layer_sparser_than_its_median_keeps_its_crossings(condition, seed, frame):
    """Tuning frames whose 2 mm raster was holed over the layer's far part (its median
    footprint 2.6 mm): 14 of 123 crossings and 21 false, 16 of 44."""
    from cell.bench.detect import evaluate_frame
    from drivers.sim.conditions import condition_frame
    from perception.pipeline import Perception

    cs, scene, sim = condition_frame(condition, seed, frame)
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0
    assert ev["tp"] >= 0.98 * (ev["tp"] + ev["fn"])


def test_d435_raster_unchanged():
    """The D435 (fx 910) samples finer than 2 mm within 2 m: its raster stays at 2 mm, to
    within the far tenth of a layer 2 m away (2.05 mm on d435_far 100/0)."""
    from perception.grid_detector import GridParams

    _, sim = _frame("d435_far", 100, 0)
    top = Cloud(sim.rgbd, 3).layer(_front(sim), LayerParams().band_m, "gt")
    det = GridDetector()
    assert det._params_for(top).cell_m == pytest.approx(GridParams().cell_m, rel=0.05)


def _cand(d: float, score: float, periodicity: float):
    from perception.layer_evidence import GridEvidence
    from perception.layers import LayerCandidate

    ev = GridEvidence(periodicity=periodicity, score=score, is_grid=True, crossings=10)
    # A cage's layers span the view (an outer layer's bars must run across it one way).
    return LayerCandidate(Plane.make([0.0, 0.0, -1.0], d), d, 50000, ev, view_span=(0.95, 0.9))


def test_outer_layer_rule_ignores_periodicity():
    """The front layer with mixed 100 / 200 mm spacings reads half as periodic as the
    regular back mesh seen through it, and an occluder (a tool jaw) removes some of its
    crossings: its full score was 0.28 of the back layer's (< `front_ratio`), and the back
    layer was tied. The outer-layer rule compares the scores without periodicity (the
    numbers of occ_jaw's failing frame)."""
    from perception.layers import LayerParams, _choice_order

    front, back = _cand(0.498, 2.10, 0.28), _cand(0.790, 7.56, 0.62)
    assert _choice_order([front, back], LayerParams())[0] == 0
    # A nearer grid that is weak on crossings as well is still not the outer layer.
    weak = _cand(0.498, 0.9, 0.6)
    assert _choice_order([weak, back], LayerParams())[0] == 1
    # Nor is a grid whose bars span a patch of the view: a tool's frame of pipes in front.
    patch = dataclasses.replace(_cand(0.33, 2.10, 0.28), view_span=(0.52, 0.74))
    assert _choice_order([patch, back], LayerParams())[0] == 1


def test_of_two_outer_layers_turned_apart_the_better_grid_is_the_layer():
    """Two grids in front of the best grid, both within `front_parallel_deg` of it: the
    nearer turned 7 deg from it, the farther parallel to it and a better grid. The nearer
    is a plane cut across a step of the front layer, the farther the front layer's near
    side (the numbers of stepped frame 1604/0, where the nearer was tied: 24 of 45
    crossings and 10 false). Parallel ones stay nearest first, and so does a nearest one
    below the floor (a column cage's strips are turned from each other)."""
    from perception.layers import LayerParams, _choice_order

    back = _cand(1.316, 14.82, 0.67)
    near_side = _cand(1.106, 11.38, 0.49)
    across = dataclasses.replace(
        _cand(1.013, 3.96, 0.33),
        plane=Plane.make([np.sin(np.deg2rad(7.0)), 0.0, -np.cos(np.deg2rad(7.0))], 1.0),
    )
    assert _choice_order([across, near_side, back], LayerParams())[0] == 1
    # Parallel to each other, the nearer is the outer layer however it scores.
    outer = _cand(1.013, 3.96, 0.33)
    assert _choice_order([outer, near_side, back], LayerParams())[0] == 0
    xy = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    with_bars = [
        dataclasses.replace(c, evidence=dataclasses.replace(c.evidence, bar_directions=xy))
        for c in (near_side, back)
    ]
    strip = dataclasses.replace(_below_floor(1.007, 8, xy), plane=across.plane)
    assert _choice_order([strip, *with_bars], LayerParams())[0] == 0
    # Nor is a parallel grid behind the best one's band taken for its outer layer.
    beside = dataclasses.replace(near_side, plane=Plane.make([0.0, 0.0, -1.0], 1.30))
    assert _choice_order([across, beside, back], LayerParams())[0] == 0


def test_a_skipped_candidate_in_front_of_the_best_grid_may_be_its_outer_layer():
    """`_may_be_outer`: a candidate skipped against a nearer grid lies in front of the
    grid that scored best after it, parallel to it; one behind it, or turned, does not."""
    from perception.layers import LayerParams, _may_be_outer

    params = LayerParams()
    first = _cand(1.01, 3.96, 0.33)
    skipped = dataclasses.replace(_cand(1.11, 0.0, 0.0), evidence=_not_scored())
    back = _cand(1.37, 9.69, 0.70)
    assert _may_be_outer([first, skipped, back], 1, params)
    assert not _may_be_outer([first, skipped], 1, params)  # behind the best grid
    tilt = np.deg2rad(params.front_parallel_deg + 2.0)
    turned = dataclasses.replace(skipped, plane=Plane.make([np.sin(tilt), 0.0, -np.cos(tilt)], 1.0))
    assert not _may_be_outer([first, turned, back], 1, params)


def _not_scored():  # type: ignore[no-untyped-def]
    from perception.layer_evidence import GridEvidence

    return GridEvidence(reason="not scored: coarse bound 18.35 cannot change the choice")


def _below_floor(d: float, crossings: int, directions, span: float = 0.9):  # type: ignore[no-untyped-def]
    from perception.layer_evidence import GridEvidence
    from perception.layers import LayerCandidate

    ev = GridEvidence(
        families=0.8,
        angle_deg=90.0,
        periodicity=0.08,
        crossings=crossings,
        support=0.9,
        coverage=0.98,
        score=0.1,
        is_grid=False,
        reason="periodicity below the floor",
        bar_directions=directions,
    )
    return LayerCandidate(Plane.make([0.0, 0.0, -1.0], d), d, 30000, ev, view_span=(span, 0.3))


def test_a_close_front_layer_below_the_floor_is_still_the_outer_layer():
    """Seen from 0.35 m the front layer shows two or three crossings (no periodicity, below
    the grid floor) while the back layer behind it fills the view with a grid: the front,
    carrying the grid's two bar families, is the tying layer; the back is never tied
    through it (d435_near's failing frames, 0.82 precision before)."""
    from dataclasses import replace

    from perception.layers import LayerParams, _choice_order

    xy = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    grid = _cand(0.52, 2.31, 0.50)
    back = replace(grid, evidence=replace(grid.evidence, bar_directions=xy))
    front = _below_floor(0.35, 2, xy)
    assert _choice_order([front, back], LayerParams())[0] == 0
    # Bars turned 30 deg off the grid's are not that cage's outer layer.
    c, s = np.cos(np.deg2rad(30.0)), np.sin(np.deg2rad(30.0))
    turned = _below_floor(0.35, 2, ((c, s, 0.0), (-s, c, 0.0)))
    assert _choice_order([turned, back], LayerParams())[0] == 1
    # A band overlapping the grid's (its own thick bars cut again) is not another layer.
    recut = _below_floor(0.50, 12, xy)
    assert _choice_order([recut, back], LayerParams())[0] == 1
    # One crossing is no evidence of a layer, and a patch of the view is a tool frame.
    assert _choice_order([_below_floor(0.35, 1, xy), back], LayerParams())[0] == 1
    assert _choice_order([_below_floor(0.35, 3, xy, span=0.3), back], LayerParams())[0] == 1


def test_close_up_frame_ties_the_front_layer():
    _, sim = _frame("d435_near", 104, 0)
    found = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert found is not None
    top, _ = found
    gt = _front(sim)
    assert abs(top.plane.d - gt.d) < 0.03, "the back layer was chosen through the front"


def test_bars_extent_bridges_the_hidden_halves():
    """A crossing of a 32 mm front bar on 20 mm back bars shows the back bars' front half
    (-10..0 mm about the mid-plane) and the front bar's (16..32 mm): the extent spans both
    across the sparse 0..16 mm between, but not a layer 80 mm behind."""
    rng = np.random.default_rng(0)
    back = rng.uniform(-0.010, 0.0, 4000)
    front = rng.uniform(0.016, 0.032, 6000)
    sides = rng.uniform(0.0, 0.016, 60)  # silhouettes only
    behind = rng.uniform(-0.09, -0.075, 3000)
    extent = bars_extent_m(np.concatenate([back, front, sides, behind]))
    assert extent is not None
    lo, hi = extent
    assert -0.0125 <= lo <= -0.0075 and 0.032 <= hi <= 0.036
    assert bars_extent_m(np.zeros(10)) is None  # too few points near the plane


def test_thick_front_bar_is_held_whole():
    """32 mm horizontal bars in front of 20 mm vertical ones at 1.2 m: the layer band
    around the visible-surface plane cut off the front bars' ridges, their occupancy split
    into two strips, and every crossing came out ~12 mm off along the vertical bars (and
    its mask a single pixel). The layer re-cut to its bars' depth extent holds them whole."""
    _, sim = _frame("bars_20_32mm", 101, 0)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and result.layer.mid_plane is not None
    assert result.bar_diameter_m is not None and result.bar_diameter_m > 0.02
    errors = []
    for it in result.intersections:
        c = np.asarray(it.detection.center_px)
        d = [np.hypot(*(c - np.asarray(t.center_px))) for t in sim.targets]
        j = int(np.argmin(d))
        if d[j] < 15.0:
            gt = sim.targets[j].cam_T_obj
            e = it.point_cam - gt[:3, 3]
            n = gt[:3, 2]
            errors.append(float(np.linalg.norm(e - (e @ n) * n)))
    assert len(errors) >= 20
    assert np.percentile(errors, 90) < 0.005, np.percentile(errors, 90)
    assert min(it.mask.pixel_count for it in result.intersections) >= 50


def test_ridge_gap_reads_the_front_bars_diameter_on_a_thin_tof_mesh():
    """tof_512x424, tuning seed 101: 10 / 8 mm bars about 4 px wide read 5-21 mm wide in
    the raster (flying pixels at their edges, a family's angle a degree off); the gap
    between the two bars' ridges reads the front bar's diameter in depth."""
    _, sim = _frame("tof_512x424", 101, 1)
    found = segment_semantic(sim.rgbd, det := GridDetector(), np.random.default_rng(0))
    assert found is not None
    assert det.last_ridge_diameter_m is not None
    assert 0.007 <= det.last_ridge_diameter_m <= 0.0115


def test_close_up_layer_plane_follows_the_bars_ridges(monkeypatch):
    """d435_near, tuning seed 101: at 0.28 m the front layer shows one crossing and two
    bars a family; the plane fitted through both families' surfaces tilted 2.6 deg (past
    the 2 deg layer test). Its ridges, one offset per family, give the layer's tilt; with
    the grid behind it to lean on (`_parallel_tilt`), its plane takes that grid's tilt as
    well, and without it the normal across its bars' axes."""
    import perception.layers as layers_mod

    rng = condition_rng("d435_near", 101)
    _, sim = next(iter(render_condition(draw_condition("d435_near", 2, rng), rng)))
    gt = _front(sim)
    found = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert found is not None
    top, dets = found
    assert dets and top.mid_plane is not None
    assert _layer_ok(top.plane, gt) and _layer_ok(top.mid_plane, gt)
    # The grid behind not leant on: the normal across the bars' axes (`_bar_axes_tilt`).
    monkeypatch.setattr(layers_mod, "PARALLEL_MAX_DEG", 0.0)
    found = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert found is not None
    assert _layer_ok(found[0].plane, gt) and _layer_ok(found[0].mid_plane, gt)
    # The ridges alone.
    monkeypatch.setattr(layers_mod, "_bar_axes_tilt", lambda top, *a: top)
    found = segment_semantic(sim.rgbd, GridDetector(), np.random.default_rng(0))
    assert found is not None
    top, dets = found
    assert dets and top.mid_plane is not None
    assert np.degrees(top.plane.angle_to(gt)) > 2.0  # the cause: the surface fit's tilt
    assert _layer_ok(top.mid_plane, gt), np.degrees(top.mid_plane.angle_to(gt))


# -- far, sparse ToF meshes: bar angles, sparse arms, hollow centres ----------------------


def _mesh_raster(ring_cells: tuple[int, int] | None = None) -> np.ndarray:
    """A 0.6 m raster (2 mm cells) of 4 + 4 bars 6 px wide, 150 mm apart, 12 mm thick;
    with `ring_cells` (r0, r1), every arm emptied from r0 to r1 cells out of its crossing
    (the dropouts of a sparse far view around the crossings)."""
    occ = np.zeros((300, 300), np.uint8)
    offs = (50, 125, 200, 275)
    for o in offs:
        occ[:, o - 3 : o + 3] = 1
        occ[o - 3 : o + 3, :] = 1
    if ring_cells is not None:
        r0, r1 = ring_cells
        for oa in offs:
            for ob in offs:
                for lo_, hi_ in ((oa + r0, oa + r1 + 1), (max(0, oa - r1), oa - r0 + 1)):
                    occ[lo_:hi_, ob - 3 : ob + 3] = 0
                for lo_, hi_ in ((ob + r0, ob + r1 + 1), (max(0, ob - r1), ob - r0 + 1)):
                    occ[oa - 3 : oa + 3, lo_:hi_] = 0
    return occ


def _mesh_sets() -> tuple:
    from perception.grid_detector import BarSet

    offs = (np.array([50, 125, 200, 275]) + 0.5) * 0.002
    a = BarSet(np.array([1.0, 0.0]), np.array([0.0, 1.0]), offs, 0.012)
    b = BarSet(np.array([0.0, 1.0]), np.array([1.0, 0.0]), offs, 0.012)
    return a, b


def _crossings(a, b) -> np.ndarray:
    return np.array([[ob, oa] for oa in a.offsets_m for ob in b.offsets_m])


def test_bar_angle_search_follows_the_sharpest_profile_past_its_first_window():
    """The gradient histogram read bars of a far ToF mesh 3.2 deg off; one +-2 deg window
    stopped on its edge 1.2 deg short. The search moves its window until the best angle is
    inside it."""
    rng = np.random.default_rng(4)
    theta = np.deg2rad(12.0)
    t = rng.uniform(-0.5, 0.5, 20_000)
    off = rng.choice([-0.3, -0.15, 0.0, 0.15, 0.3], 20_000) + rng.normal(0, 0.002, 20_000)
    d, n = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    cells = t[:, None] * d + off[:, None] * n
    det = GridDetector()
    found = det._refine_angle(cells, theta + np.deg2rad(3.2))
    assert abs(np.degrees(found - theta)) <= 0.21
    # From inside the first window nothing changes: one window, the best angle.
    assert abs(np.degrees(det._refine_angle(cells, theta + np.deg2rad(1.0)) - theta)) <= 0.21


def test_sparse_bars_are_supported_on_long_arms_and_stray_pixels_are_not():
    """Bars emptied 12-44 mm around every crossing: the six short samples (to 4 d, at 0.5)
    refuse them all; the long arms (to 0.4 x spacing, at 0.3 above their flanks) reach the
    bars beyond and keep every crossing with its arms in view. Stray pixels (0.5-8 % of the
    cells: a long arm's boxes filled a fifth of the time to always) make at most one of
    16 crossings."""
    import cv2

    from perception.grid_detector import GridParams, arm_support

    a, b = _mesh_sets()
    x = _crossings(a, b)
    lo = np.zeros(2)
    occ = _mesh_raster((6, 22))
    integral = np.asarray(cv2.integral(occ), dtype=np.int32)
    assert not np.isfinite(arm_support(integral, lo, 0.002, x, a, b, 0.5)).any()
    long_ = np.isfinite(arm_support(integral, lo, 0.002, x, a, b, 0.3, reach_m=0.06))
    assert long_[(x < 0.5).all(axis=1)].all()  # the others have arms off the raster
    for seed, density in enumerate((0.005, 0.01, 0.02, 0.08)):
        stray = (np.random.default_rng(seed).random(occ.shape) < density).astype(np.uint8)
        integral_s = np.asarray(cv2.integral(stray), dtype=np.int32)
        noise = arm_support(integral_s, lo, 0.002, x, a, b, 0.3, reach_m=0.06)
        assert np.isfinite(noise).sum() <= 1, density  # the short arms at 0.5: 2-16 of 16
    # The detector tries the long arms where the short ones refuse; 0 turns that off.
    det = GridDetector(GridParams(cell_m=0.002))
    det.last_spacing_m = 0.15
    assert [s is not None for s in det._supports(integral, lo, list(x), a, b)] == list(long_)
    det.params = GridParams(cell_m=0.002, sparse_arm_support_min=0.0)
    assert all(s is None for s in det._supports(integral, lo, list(x), a, b))


def test_hollow_centre_needs_all_four_arms():
    """Multipath empties a ToF crossing's centre: kept when its four arms are in view and
    three occupied, refused at the raster's edge where only two are in view."""
    import cv2

    from perception.grid_detector import GridParams

    a, b = _mesh_sets()
    occ = _mesh_raster()
    for o in (50, 125, 200, 275):
        for p in (50, 125, 200, 275):
            occ[o - 7 : o + 8, p - 7 : p + 8] = 0  # past the centre box (1 d)
    integral = np.asarray(cv2.integral(occ), dtype=np.int32)
    lo = np.zeros(2)
    det = GridDetector(GridParams(cell_m=0.002))
    det.last_spacing_m = 0.15
    inner = [np.array([0.25, 0.25]), np.array([0.4, 0.1])]
    assert all(s is not None for s in det._supports(integral, lo, inner, a, b))
    # Cut to 0.58 m, the corner crossing's outer arms leave the raster: two in view.
    cut = np.asarray(cv2.integral(np.ascontiguousarray(occ[:290, :290])), dtype=np.int32)
    corner = [np.array([0.551, 0.551])]
    assert det._supports(cut, lo, corner, a, b) == [None]
    occ[270:282, 270:282] = 1  # its centre filled, the same two arms hold it
    cut = np.asarray(cv2.integral(np.ascontiguousarray(occ[:290, :290])), dtype=np.int32)
    assert det._supports(cut, lo, corner, a, b) != [None]
    det.params = GridParams(cell_m=0.002, hollow_centre=False)
    assert det._supports(integral, lo, inner, a, b) == [None, None]


@pytest.mark.parametrize(
    ("seed", "index", "missed_before"), [(106, 0, 20), (111, 0, 27), (143, 0, 116)]
)
def test_far_sparse_tof_mesh_keeps_its_crossings(seed, index, missed_before):
    """tof_512x424 tuning frames at 1.4-1.8 m with 8 mm bars: the bar angle 1.2 deg off
    (106/0), sparse arms (111/0) and a second family taken 64 deg off the real one from a
    spurious gradient-histogram peak (143/0: 36 false crossings) missed 20, 27 and 116
    crossings; now at most 3, none false."""
    from cell.bench.detect import evaluate_frame

    rng = condition_rng("tof_512x424", seed)
    cs = draw_condition("tof_512x424", 2, rng)  # as `bench robustness --frames 2` draws
    scene, sim = list(render_condition(cs, rng))[index]
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0
    assert ev["fn"] <= 3, (ev, f"{missed_before} missed before")


def test_a_crossings_mid_reading_holds_whether_its_bars_touch_or_not():
    """12 mm bars, the crossing's origin (midway between the axes) at height 0: touching,
    the back ridge is at 0 and the front one at 12 mm; bowed 8 mm apart, at -4 and 16 mm;
    pressed 6 mm into each other, at 3 and 9 mm. The mean less half the layer's gap reads
    0 for all three; the lower ridge read 0, -4 and 3 mm. Without a gap read, the lower
    ridge; without both ridges, nothing."""
    from perception.grid_detector import _crossing_mid_readings

    ridges = np.array([[0.0, 0.012], [0.016, -0.004], [0.003, 0.009], [0.001, np.nan]])
    both = np.isfinite(ridges).all(axis=1)
    got = _crossing_mid_readings(ridges, both, 0.012)
    np.testing.assert_allclose(got[:3], [0.0, 0.0, 0.0], atol=1e-12)
    assert got[3] is None
    assert _crossing_mid_readings(ridges, both, None)[:3] == [0.0, -0.004, 0.003]


def test_bars_standing_apart_are_read_with_the_front_width_not_the_gap():
    """10 mm bars, bowed each their own way: the ridges' median gap reads 20 mm, the front
    width 10.2 mm at 1 mm a pixel, so the bars stand apart and the mid-surface is read with
    the width. A ToF's 16 mm hoops read 10.2 mm wide with a gap of 17.6 mm at 1.55 mm a
    pixel: under `APART_MIN_PX` pixels, the width is short, the gap stands. Touching bars,
    and a front family read 5 mm wide against 27 mm (a misread front), keep the gap."""
    from perception.grid_detector import _crossing_mid_readings, bars_stand_apart

    assert bars_stand_apart(0.0203, 0.0102, 0.0097, 0.001) == 0.0102
    assert bars_stand_apart(0.0176, 0.0102, 0.0155, 0.00155) is None
    assert bars_stand_apart(0.0105, 0.0102, 0.0097, 0.001) is None
    assert bars_stand_apart(0.0176, 0.0050, 0.0268, 0.001) is None
    assert bars_stand_apart(0.0203, 0.0, 0.0, 0.001) is None  # no widths read
    # A crossing whose front bar (10 mm) stands 8 mm above the back one's top: its
    # origin is midway between the axes, 4 mm above the back bar's ridge.
    ridges, both = np.array([[0.0, 0.018]]), np.array([True])
    assert _crossing_mid_readings(ridges, both, None) == [0.0]
    assert _crossing_mid_readings(ridges, both, 0.010)[0] == pytest.approx(0.004)


def test_arms_hidden_behind_an_occluder_are_out_of_view_not_empty():
    """A pipe in front of the layer hides two arms of a crossing: read as empty, the
    crossing had two of four arms occupied and was refused; hidden, the two in view hold
    it, as at the image's edge. Arms that are truly empty still refuse it."""
    import cv2

    from perception.grid_detector import GridParams

    a, b = _mesh_sets()
    occ = _mesh_raster()
    occ[128:, 122:128] = 0  # below the crossing at (0.251, 0.251): its vertical bar gone
    occ[122:128, 128:] = 0  # and right of it, its horizontal one
    integral = np.asarray(cv2.integral(occ), dtype=np.int32)
    lo = np.zeros(2)
    det = GridDetector(GridParams(cell_m=0.002))
    det.last_spacing_m = 0.15
    x = [np.array([0.251, 0.251])]

    def pipe(uv: np.ndarray) -> np.ndarray:
        return (uv[:, 0] > 0.256) | (uv[:, 1] > 0.256)

    assert det._supports(integral, lo, x, a, b) == [None]
    assert det._supports(integral, lo, x, a, b, hidden=pipe) != [None]
    assert det._supports(integral, lo, x, a, b, hidden=lambda uv: np.zeros(len(uv), bool)) == [None]


def test_occlusion_test_reads_depth_nearer_than_the_layer():
    """A layer at 0.8 m: a pipe at 0.5 m hides it; the layer itself, a wall behind it and
    invalid depth do not."""
    from perception.frames import CameraIntrinsics, RGBDFrame
    from perception.grid_detector import _occlusion_test
    from perception.surfaces import PlaneSurface

    intr = CameraIntrinsics(fx=500.0, fy=500.0, cx=160.0, cy=120.0, width=320, height=240)
    depth = np.full((240, 320), 0.8, np.float32)
    depth[:, :80] = 0.5  # the pipe, left
    depth[:, 240:] = 1.2  # through a gap to the wall, right
    depth[:40, 80:240] = 0.0  # no depth, top
    frame = RGBDFrame(np.zeros((240, 320, 3), np.uint8), depth, intr)
    plane = Plane.make([0.0, 0.0, -1.0], 0.8)
    surface = PlaneSurface(plane)
    top = SimpleNamespace(frame=frame)
    hidden = _occlusion_test(top, surface, 0.04)  # type: ignore[arg-type]
    assert hidden is not None
    pts = np.array([[-0.2, 0.0, 0.8], [0.0, 0.0, 0.8], [0.2, 0.0, 0.8], [0.0, -0.18, 0.8]])
    uv = surface.to_uvh(pts)[:, :2]
    assert hidden(uv).tolist() == [True, False, False, False]
    assert _occlusion_test(top, surface, 0.0) is None  # type: ignore[arg-type]


def test_crossings_next_to_a_pipe_in_front_are_kept():
    """occ_pipe, tuning seed 105 frame 0: a pipe across the view hid two arms of two
    crossings, which were refused; their two arms in view hold them now."""
    from cell.bench.detect import evaluate_frame

    rng = condition_rng("occ_pipe", 105)
    cs = draw_condition("occ_pipe", 2, rng)
    scene, sim = next(iter(render_condition(cs, rng)))
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0, ev


def test_a_bars_plateau_reads_its_full_width_whichever_end_is_higher():
    """A bar's projection profile is a plateau: where its far end holds one count more
    than the end the peak was picked at, the peak's prominence is a count or two and
    scipy's width at half the prominence read a 16 mm bar 1.9 mm wide (ribbed 1458/0: no
    crossing found on the front layer). The width is taken at half the peak's own height."""
    from perception.grid_detector import _half_height_widths

    plateau = [66.2, 195.6, 200.2, 198.8, 198.2, 198.2, 200.0, 200.4, 67.6]
    profile = np.array([0.0] * 6 + plateau + [0.0] * 6)
    widths = _half_height_widths(profile, np.array([8]))  # the near end's 200.2
    assert 7.0 <= widths[0] <= 8.5  # bins: the plateau and half of each flank
    assert _half_height_widths(profile, np.array([13]))[0] == pytest.approx(widths[0], abs=0.05)


def _rastered_bars(angle_deg: float, cell_m: float = 0.002) -> np.ndarray:
    """Occupied cells (centres, m) of five 8 mm bars 0.15 m apart at `angle_deg` to the
    raster's a axis, drawn on a raster of `cell_m` cells as the detector bins a layer."""
    from perception.grid_detector import _occupied_cells

    theta = np.deg2rad(angle_deg)
    d, n = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    size = 400  # cells a side: 0.8 m
    jj, ii = np.mgrid[0:size, 0:size]
    xy = (np.stack([ii, jj], axis=-1) + 0.5) * cell_m - 0.4
    on = (np.abs(((xy @ n + 0.3) % 0.15) - 0.075) >= 0.071) & (np.abs(xy @ d) < 0.35)
    return _occupied_cells(on.astype(np.uint8), np.array([-0.4, -0.4]), cell_m)


def test_a_profile_along_the_rasters_axis_bins_each_column_once():
    """Along a raster axis the cells' centres lie on bin edges. Rounding put a column's
    cells in two bins at random, and that profile read sharper than a degree either side
    whatever the bars did: a local maximum that held the angle search on the axis (an
    inclined cage through a 640 x 576 ToF: bars 8.5 deg off read on the axis, 12 of 25
    crossings missed)."""
    cells = _rastered_bars(98.5)
    det = GridDetector()
    columns = np.unique(np.floor(cells[:, 0] / 0.002), return_counts=True)[1]
    for theta in (np.pi / 2, -np.pi / 2):
        prof, _, _ = det._profile(cells, theta)
        assert prof.max() == columns.max()
        assert (prof > 0).sum() == len(columns)


@pytest.mark.parametrize("true_deg", [98.5, 81.0, 4.0, 90.0, 0.0, 90.4])
def test_bar_angle_search_from_the_rasters_axis_finds_the_bars(true_deg: float):
    """The gradient histogram, biased toward the raster's axes by thin bars' staircases,
    may start the search on an axis 8.5 deg from the bars; bars on the axis stay there."""
    cells = _rastered_bars(true_deg)
    axis = float(np.deg2rad(90.0 * round(true_deg / 90.0)))
    found = np.degrees(GridDetector()._refine_angle(cells, axis))
    assert abs(found - true_deg) <= 0.3, found


def test_an_inclined_cage_through_a_640_tof_behind_a_pipe_keeps_its_crossings(monkeypatch):
    """An off-preset combination (the inclined cage through the 640 x 576 ToF, rolled, a
    pipe in front; tuning seed 1744, frame 1): its second bar family read on the raster's
    axis, 8.5 deg off, and 20 of 48 crossings were found, 2 false."""
    import drivers.sim.conditions as C
    from cell.bench.detect import evaluate_frame
    from drivers.sim.noise import TOF_NOISE

    name = "y_incl_tof640_pipe"  # the name seeds the frame: that of the tuning scan's
    cond = C.Condition(
        name,
        "tof_640x576",
        TOF_NOISE,
        "none",
        scene=C._inclined,
        view=C._View(dist=(0.6, 1.2), roll_deg=(-30.0, 30.0)),
        occluders=C._pipe,
    )
    monkeypatch.setitem(C.CONDITIONS, name, cond)
    scene, sim = _frame(name, 1744, 1, n_frames=2)
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, TOF_NOISE.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] <= 1, ev


def test_a_grid_turned_through_the_best_grid_is_not_its_outer_layer():
    """A grid nearer by median distance and turned 9 deg from the best grid, through it: a
    plane across a 77 mm step of the front layer, taken over the near side's 31 crossings
    (stepped tuning frame 1772/1: 20 crossings, 23 false). An outer layer has all of the
    best grid behind its plane; a front layer turned 5 deg, 0.2 m in front, is still the
    outer layer, and so is one whose extent is not known."""
    from perception.layers import LayerParams, _choice_order

    params = LayerParams()
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 8), np.linspace(-0.4, 0.4, 8))
    flat = np.column_stack([x.ravel(), y.ravel()])

    def on_plane(c, tilt_deg: float, z0: float):  # type: ignore[no-untyped-def]
        t = np.deg2rad(tilt_deg)
        n = np.array([np.sin(t), 0.0, -np.cos(t)])
        pts = np.column_stack([flat, z0 + np.tan(t) * flat[:, 0]])
        return dataclasses.replace(c, plane=Plane.make(n, float(-(n @ pts[0]))), extent_cam=pts)

    best = on_plane(_cand(1.07, 9.28, 0.46), 0.0, 1.10)
    across = on_plane(_cand(1.00, 6.39, 0.45), 9.0, 1.10)
    assert _choice_order([across, best], params)[0] == 1
    outer = on_plane(_cand(0.90, 6.39, 0.45), 5.0, 0.90)
    assert _choice_order([outer, best], params)[0] == 0
    unknown = dataclasses.replace(across, extent_cam=None)
    assert _choice_order([unknown, best], params)[0] == 0
