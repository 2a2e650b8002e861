"""Bars in front of the tying layer without depth (`perception.near_occluders`): a cage seen
nearer than the camera's minimum range, whose outer layer reads as bands of invalid depth
while the layer behind it reads as a good grid (issue 16, d435_near)."""

import numpy as np
import pytest

from cell.bench.detect import evaluate_frame
from drivers.sim.conditions import condition_rng, draw_condition, render_condition
from perception.frames import CameraIntrinsics, RGBDFrame
from perception.near_occluders import bands_in_front, unmeasured_bands
from perception.pipeline import Perception
from perception.planes import Plane
from perception.surfaces import PlaneSurface

INTR = CameraIntrinsics(fx=910.0, fy=910.0, cx=640.0, cy=360.0, width=1280, height=720)


def _frame(depth: np.ndarray) -> RGBDFrame:
    color = np.full((*depth.shape, 3), 90, np.uint8)
    return RGBDFrame(color, depth.astype(np.float32), INTR)


def _wall(z_m: float) -> np.ndarray:
    rng = np.random.default_rng(0)
    return z_m + rng.normal(0.0, 0.002, (INTR.height, INTR.width))


def _layer_points(z_m: float) -> np.ndarray:
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.3, 0.3, (5000, 2))
    return np.column_stack([xy, np.full(5000, z_m)])


def test_bars_under_range_are_found_across_the_view():
    depth = _wall(1.5)  # a wall behind the layer at 0.55 m
    depth[300:326, :] = 0.0  # a horizontal bar 26 px wide, nearer than the range
    depth[:, 700:724] = 0.0  # a vertical one
    bands = unmeasured_bands(_frame(depth), 0.55)
    angles = sorted(b.angle_deg for b in bands)
    assert 0.0 in angles and 90.0 in angles
    wide = next(b for b in bands if b.angle_deg == 0.0)
    assert 16.0 <= wide.width_px <= 40.0 and wide.span > 0.9
    # In front of a layer at 0.55 m: the layer would have been measured along them.
    surface = PlaneSurface(Plane.make([0.0, 0.0, -1.0], 0.55))
    assert len(bands_in_front(_frame(depth), surface, _layer_points(0.55))) >= 2


def test_a_lone_band_is_one_thing_and_an_outer_layer_shows_more():
    """One conduit under the range along the bars: a lone band. Two bars a spacing apart
    the same way: one band (the widest) with both runs; bars both ways: two bands."""
    from perception.near_occluders import is_lone_band

    conduit = _wall(1.5)
    conduit[:, 600:640] = 0.0
    (band,) = unmeasured_bands(_frame(conduit), 0.55)
    assert band.runs == 1 and is_lone_band([band])
    two = _wall(1.5)
    two[:, 400:426] = 0.0
    two[:, 700:728] = 0.0  # 0.15 m apart at 0.45 m
    (band,) = unmeasured_bands(_frame(two), 0.55)
    assert band.runs == 2 and not is_lone_band([band])
    two[300:326, :] = 0.0
    bands = unmeasured_bands(_frame(two), 0.55)
    assert len(bands) == 2 and not is_lone_band(bands)
    assert not is_lone_band([])


def test_band_sizes_are_angles_seen_from_the_camera_not_pixels():
    """On a 512 x 424 ToF (focal length 365 px): a 60 mm pipe 0.4 m away, 55 px wide, is
    wider than a band (43 px: the D435's 108 px at its 910 px focal length), though under
    0.15 of the image's 424 px short side; a 16 mm bar 0.42 m away (14 px) is a band."""
    tof = CameraIntrinsics(fx=365.0, fy=365.0, cx=256.0, cy=212.0, width=512, height=424)
    rng = np.random.default_rng(2)

    def frame(c0: int, c1: int) -> RGBDFrame:
        depth = 1.5 + rng.normal(0.0, 0.002, (tof.height, tof.width))
        depth[:, c0:c1] = 0.0
        return RGBDFrame(np.full((*depth.shape, 3), 90, np.uint8), depth.astype(np.float32), tof)

    assert unmeasured_bands(frame(230, 285), 0.6) == []
    (bar,) = unmeasured_bands(frame(250, 264), 0.6)
    assert bar.angle_deg == 90.0 and 10.0 <= bar.width_px <= 18.0


def test_a_longer_minimum_range_lets_thinner_bars_count():
    """A 6 mm bar just under a 640 x 576 ToF's 0.5 m range is 6 px wide (focal length 504
    px): under the least band width seen from the camera alone (12 px x 504/910 = 6.6 px),
    so the layer behind was tied through it. Told the camera's minimum range, the least
    width is a bar's at that range (3.7 px); a 2 px seam of flying pixels is still none."""
    tof = CameraIntrinsics(fx=504.0, fy=504.0, cx=320.0, cy=288.0, width=640, height=576)
    rng = np.random.default_rng(3)
    depth = (0.9 + rng.normal(0.0, 0.002, (tof.height, tof.width))).astype(np.float32)
    depth[:, 300:306] = 0.0
    depth[200:206, :] = 0.0
    depth[:, 500:502] = 0.0
    grey = np.zeros((*depth.shape, 3), np.uint8)

    def bands(min_range_m: float | None) -> list[float]:
        frame = RGBDFrame(grey, depth, tof, min_range_m=min_range_m)
        return sorted(b.angle_deg for b in unmeasured_bands(frame, 0.6))

    assert bands(0.5) == [0.0, 90.0]
    # Not told, or a range no longer than the D435's: sized as before.
    assert bands(None) == [] and bands(0.28) == [] and bands(0.0) == []
    frame = RGBDFrame(grey, depth, tof, min_range_m=0.5)
    (vertical,) = [b for b in unmeasured_bands(frame, 0.6) if b.angle_deg == 90.0]
    assert abs(vertical.centre_px[0] - 303.0) <= 3.0


@pytest.mark.parametrize("seed, frame", [(1522, 0), (1528, 1)])
def test_perception_refuses_the_layer_behind_thin_bars_under_a_tofs_range(seed, frame):
    """tof_6mm_near: the front layer's 6 mm bars 0.40-0.47 m from the 640 x 576 ToF, under
    its 0.5 m range. Told the range (the sim, the Kinect and RealSense drivers, the zenoh
    codec carry it), perception refuses the layer behind; not told, it ties it through
    them (14 and 13 false crossings)."""
    import dataclasses

    from drivers.sim.conditions import condition_frame

    cs, scene, sim = condition_frame("tof_6mm_near", seed, frame)
    assert sim.rgbd.min_range_m == cs.noise.min_range_m == 0.5
    told = Perception().run(sim.rgbd)
    assert told.intersections == [] and told.layer is None
    assert any("bars in front without depth" in d for d in told.diagnostics)
    assert evaluate_frame(told, sim, scene, cs.noise.min_range_m)["layer_ok"]
    not_told = Perception().run(dataclasses.replace(sim.rgbd, min_range_m=None))
    ev = evaluate_frame(not_told, sim, scene, cs.noise.min_range_m)
    assert not ev["layer_ok"] and ev["fp"] >= 10


def test_bars_under_range_between_the_coarse_angles_are_found():
    """A vertical bar 32 px wide turned 2.6 deg (a yawed, rolled cage at 0.26 m, d435_near
    tuning seed 126): at the 5 deg steps it drifts 33 px across its columns over the
    image's height, so no column read it invalid enough and the layer behind was tied
    through it. The angles about a coarse candidate are searched in 1 deg steps."""
    depth = _wall(1.5)
    rows, cols = np.mgrid[0 : INTR.height, 0 : INTR.width]
    centre = 640.0 + np.tan(np.deg2rad(2.6)) * (rows - 360.0)
    depth[np.abs(cols - centre) < 16.0] = 0.0
    bands = unmeasured_bands(_frame(depth), 0.55)
    assert len(bands) == 1 and abs(abs(bands[0].angle_deg - 90.0) - 2.6) <= 1.0
    assert 24.0 <= bands[0].width_px <= 40.0


@pytest.mark.parametrize("angle_deg", [30.0, 60.0, 100.0, 150.0])
def test_an_oblique_band_is_read_at_its_own_angle_and_its_centre_line_runs_along_it(
    angle_deg: float,
):
    """Angles count from image x toward image y (rows down). The search once turned the
    image the other way: a band at 30 deg read 150 deg, its centre line crossed it (2 %
    of the line invalid), and the depth test and the along-the-bars test read the wrong
    pixels (cylinder_tof 6/1: a column cage's own near bar, 94 deg in the image, read
    84 deg, 10 deg off its family, and refused the layer)."""
    from perception.near_occluders import _centre_line_px

    depth = _wall(1.5)
    rows, cols = np.mgrid[0 : INTR.height, 0 : INTR.width]
    a = np.deg2rad(angle_deg)
    across = np.abs(-(cols - 640.0) * np.sin(a) + (rows - 360.0) * np.cos(a))
    depth[across < 14.0] = 0.0
    frame = _frame(depth)
    bands = unmeasured_bands(frame, 0.55)
    assert len(bands) == 1 and abs(bands[0].angle_deg - angle_deg) <= 1.0
    line = _centre_line_px(bands[0], frame)
    assert len(line) > 20
    assert (~frame.valid)[line[:, 1].astype(int), line[:, 0].astype(int)].mean() > 0.95


def test_speckle_shadows_and_board_edges_are_not_bars():
    depth = _wall(1.5)
    rng = np.random.default_rng(2)
    depth[rng.random(depth.shape) < 0.05] = 0.0  # speckle
    depth[:, 400:404] = 0.0  # a 4 px shadow line
    assert unmeasured_bands(_frame(depth), 0.55) == []
    board = _wall(1.5)
    board[:, :500] = 0.0  # a board out of range over the left of the view
    assert unmeasured_bands(_frame(board), 0.55) == []
    # A band beside measured depth at the layer itself is a shadow of the layer's bars.
    shadow = np.full((INTR.height, INTR.width), 1.8)
    shadow[:, 600:640] = 0.55
    shadow[:, 640:670] = 0.0
    assert unmeasured_bands(_frame(shadow), 0.55) == []


def test_a_layer_passing_under_the_range_is_not_its_own_occluder():
    """Vertical bars of a layer seen at an angle, a wall behind: on the layer's near side
    its bars are under the range, invalid bands with the wall either side. They are the
    layer itself (the plane there lies nearer than any point it shows), not bars in front;
    a bar under the range in front of the layer's measured side is."""
    n = np.array([0.35, 0.0, -1.0])
    n /= np.linalg.norm(n)
    plane = Plane.make(n, 0.36 * abs(n[2]))
    u = (np.arange(INTR.width) - INTR.cx) / INTR.fx
    z_col = -plane.d / (n[0] * u + n[2])  # the plane's depth down each image column
    depth = _wall(1.5)
    bar_cols = [c for c in range(40, INTR.width - 40, 160)]
    for c in bar_cols:
        depth[:, c : c + 26] = z_col[c : c + 26][None]
    depth[(depth < 0.3) & (depth > 0.0)] = 0.0  # the camera's minimum range
    frame = _frame(depth)
    measured = [c for c in bar_cols if z_col[c] >= 0.3]
    assert len(measured) < len(bar_cols)  # some bars are under the range
    pts = np.column_stack([np.zeros(len(measured)), np.zeros(len(measured)), z_col[measured]])
    bands = unmeasured_bands(frame, float(np.median(z_col[measured])))
    assert any(b.angle_deg == 90.0 for b in bands)  # the under-range bars are bands...
    assert bands_in_front(frame, PlaneSurface(plane), pts) == []  # ...of the layer itself
    # A horizontal bar in front of the measured side is in front.
    depth[340:366, :] = 0.0
    assert any(b.angle_deg == 0.0 for b in bands_in_front(_frame(depth), PlaneSurface(plane), pts))


def _tied_not_refused(condition: str, seed: int, frame: int) -> dict:
    """The scores of a robustness frame's perception, which must not refuse its layer as
    behind bars in front."""
    rng = condition_rng(condition, seed)
    cs = draw_condition(condition, 2, rng)
    scene, sim = list(render_condition(cs, rng))[frame]
    result = Perception().run(sim.rgbd)
    assert not any("bars in front without depth" in d for d in result.diagnostics)
    return evaluate_frame(result, sim, scene, cs.noise.min_range_m)


def test_a_band_is_as_wide_as_its_cross_sections():
    """A band's width is read again across it, at full resolution: a pipe wider than any
    band, a few degrees off the angle searched, can leave a run of turned columns narrow
    enough to pass (occ_pipe 1445/1, below). Cross-sections through a crossing bar, or
    cut off by the image's edge, are not bounded and do not count."""
    from perception.near_occluders import UnmeasuredBand, cross_section_px

    depth = _wall(1.5)
    depth[:, 560:742] = 0.0  # 182 px unmeasured
    depth[300:330, :] = 0.0  # a bar across it: those cross-sections run along the bar
    band = UnmeasuredBand(90.0, 108.0, 1.0, (651.0, 360.0))
    assert cross_section_px(_frame(depth), band, 216.0) == 182.0
    bar = _wall(1.5)
    bar[:, 640:666] = 0.0
    assert (
        cross_section_px(_frame(bar), UnmeasuredBand(90.0, 26.0, 1.0, (653.0, 360.0)), 216.0)
        == 26.0
    )
    # Wider than the reach, or running off the image: no bounded cross-section.
    assert cross_section_px(_frame(depth), band, 60.0) is None
    edge = _wall(1.5)
    edge[:, :100] = 0.0
    assert (
        cross_section_px(_frame(edge), UnmeasuredBand(90.0, 100.0, 1.0, (50.0, 360.0)), 216.0)
        is None
    )


@pytest.mark.parametrize(("seed", "frame", "crossings"), [(1445, 1, 11), (1924, 1, 6)])
def test_a_pipe_under_range_along_the_bars_wider_than_a_band_is_not_one(seed, frame, crossings):
    """occ_pipe tuning frames: pipes of 57 and 43 mm at 0.25 m, under the D435's range,
    run within 4 deg of a bar family. Searched a few degrees off their own angle, they
    left runs of turned columns 104 px wide (the widest band is 108 px, 0.15 of the view),
    and the layers of 11 and 6 crossings were refused as behind bars in front. Across the
    pipes the invalid runs are 119-187 px: wider than any band, as a board is."""
    ev = _tied_not_refused("occ_pipe", seed, frame)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= crossings - 1


@pytest.fixture(scope="module")
def under_range_frame():
    # d435_near, tuning seed 111: the front layer at 0.27 m, under the D435's 0.28 m; the
    # back layer at 0.54 m was tied through it (8 false crossings).
    rng = condition_rng("d435_near", 111)
    cs = draw_condition("d435_near", 2, rng)
    scene, sim = next(iter(render_condition(cs, rng)))
    return cs, scene, sim


def test_perception_refuses_the_layer_behind_unmeasured_bars(under_range_frame):
    cs, scene, sim = under_range_frame
    result = Perception().run(sim.rgbd)
    assert result.intersections == []
    assert result.layer is None
    assert any("bars in front without depth" in d for d in result.diagnostics)
    # The bench scores the refusal right, and the back layer tied through it wrong.
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0
    no_check = Perception()
    no_check.params = type(no_check.params)(check_unmeasured_bars=False)
    tied_through = no_check.run(sim.rgbd)
    ev2 = evaluate_frame(tied_through, sim, scene, cs.noise.min_range_m)
    assert tied_through.intersections and not ev2["layer_ok"] and ev2["fp"] > 0


def test_a_front_layer_partly_in_range_is_scored_right_when_found_or_refused():
    """d435_near, tuning seed 110: of the front layer's crossings one is under the 0.28 m
    range and the rest are not counted (arms out of view), so none is counted. Perception
    finds the front layer itself (within 2 deg and 15 mm); that is right, as refusing the
    frame would be."""
    rng = condition_rng("d435_near", 110)
    cs = draw_condition("d435_near", 2, rng)
    scene, sim = next(iter(render_condition(cs, rng)))
    result = Perception().run(sim.rgbd)
    assert result.layer is not None
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0
    refused = type(result)(None, [], {}, ["refused"])
    assert evaluate_frame(refused, sim, scene, cs.noise.min_range_m)["layer_ok"]


def test_a_curved_front_partly_in_range_is_scored_right_when_found_or_refused():
    """cylinder_tof, tuning seed 114 frame 0: the column cage's near side is under the ToF's
    0.5 m range and no crossing is counted. Finding the cylinder itself is right, as
    refusing is (perception now refuses it: the cage's near bars under the range cross
    the view in front of the strip it finds); a cylinder 10 cm farther out (through the
    cage's far side) is not."""
    from dataclasses import replace

    from perception.curved_layers import cylinder_layer
    from perception.surfaces import CylinderSurface
    from rebar_common.se3 import inv

    rng = condition_rng("cylinder_tof", 114)
    cs = draw_condition("cylinder_tof", 2, rng)
    scene, sim = next(iter(render_condition(cs, rng)))
    result = Perception().run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] == 0
    cam_T_cage = inv(sim.world_T_cam) @ scene.world_T_cage
    radius = scene.cage.spec.cylinder_radius_m
    centre = cam_T_cage[:3, :3] @ np.array([0.0, 0.0, -radius]) + cam_T_cage[:3, 3]
    truth = CylinderSurface.facing_camera(centre, cam_T_cage[:3, 1], radius)
    refused = type(result)(None, [], {}, ["refused"])
    assert evaluate_frame(refused, sim, scene, cs.noise.min_range_m)["layer_ok"]
    for surface, right in ((truth, True), (truth.shifted(-0.1), False)):
        found = replace(refused, layer=cylinder_layer(sim.rgbd, surface, 0.025))
        assert evaluate_frame(found, sim, scene, cs.noise.min_range_m)["layer_ok"] is right


def test_a_column_cages_near_side_under_range_is_not_its_own_occluder():
    """cylinder_tof, tuning seed 112 frame 0: a 0.38 m column cage whose near side is under
    the ToF's 0.5 m range. The cylinder fitted to its flanks reads 0.47 m, so along the
    band its surface lies only 7 mm nearer than the flanks' nearest point; a flat layer's
    1 cm margin called the band bars in front and refused the cage. On a curved layer the
    band is the layer itself wherever its surface there is nearer than its points.

    Since the grid evidence samples a band at full resolution where every 3rd pixel is
    wider than 8 mm (`Cloud.evidence_sample`), the cage's far side at 1.2 m reads as a grid
    behind the near side's strip and the frame is refused by the strip rule instead (its
    one counted crossing missed, none tied through)."""
    rng = condition_rng("cylinder_tof", 112)
    cs = draw_condition("cylinder_tof", 2, rng)
    scene, sim = next(iter(render_condition(cs, rng)))
    result = Perception().run(sim.rgbd)
    assert not any("bars in front without depth" in d for d in result.diagnostics)
    assert any("a strip of the cage's outer layer" in d for d in result.diagnostics)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["fp"] == 0 and ev["tp"] + ev["fn"] == 1


@pytest.mark.parametrize(("seed", "frame"), [(207, 0), (203, 1)])
def test_the_layers_own_front_bar_under_range_is_not_a_bar_in_front(seed: int, frame: int):
    """d435_near tuning seeds 207 and 203: the camera 0.29 m from the front layer, whose
    nearest front bar lies at 0.273-0.281 m, partly under the D435's 0.28 m: a band of
    invalid depth along one of the layer's own bars, at its place in the grid and as wide
    as its bars. The layer reaches the camera's range there (its nearest point is the
    frame's), so it is tied, not refused as lying behind bars in front."""
    ev = _tied_not_refused("d435_near", seed, frame)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0 and ev["tp"] >= 2


def test_an_outer_layer_under_range_is_not_taken_for_the_layers_own_bar(under_range_frame):
    """The seed-111 frame (the front layer under range, the back one square on at 0.47 m):
    its bands miss the own-bar depth test by only 6 and 15 mm. Where depth could not tell
    them apart at all, one still runs off the back layer's grid and the other reads twice
    as wide as the back layer's bars."""
    from perception.grid_detector import GridDetector
    from perception.layers import segment_semantic
    from perception.near_occluders import FRONT_FACE_PERCENTILE, own_bar

    sim = under_range_frame[2]
    det = GridDetector()
    found = segment_semantic(sim.rgbd, det, np.random.default_rng(0))
    assert found is not None
    top, _ = found
    surface = top.layer_surface
    bands = bands_in_front(sim.rgbd, surface, top.points_cam, det.last_bar_sets)
    assert len(bands) >= 2
    pts = top.points_cam
    front = float(np.percentile(surface.to_uvh(pts)[:, 2], FRONT_FACE_PERCENTILE))
    nearest = float(np.percentile(pts[:, 2], 1.0))
    for b in bands:
        assert not own_bar(sim.rgbd, surface, b, det.last_bar_sets, front, nearest, nearest)
        # The layer's nearest point put behind every band: the depth test passes.
        assert not own_bar(sim.rgbd, surface, b, det.last_bar_sets, front, 1.0, 1.0)


def test_a_front_layer_with_nothing_to_tie_is_scored_right_when_refused():
    """occ_plate, tuning seed 261 frame 1: a plate 0.5 m away hides all but a strip of the
    front layer and no crossing of it is counted. Nothing is to be tied: perception's
    refusal ("no cage in view") scores right, as finding the front layer would; the layer
    behind does not."""
    from perception.pipeline import PerceptionResult

    rng = condition_rng("occ_plate", 261)
    cs = draw_condition("occ_plate", 2, rng)
    scene, sim = list(render_condition(cs, rng))[1]
    result = Perception().run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["tp"] == ev["fn"] == ev["fp"] == 0
    assert result.layer is None and ev["layer_ok"]
    n, d = sim.planes_cam["back"]

    class _Layer:
        mid_plane = None

    behind = PerceptionResult(Plane.make(n, d), [], {}, [], _Layer())
    assert not evaluate_frame(behind, sim, scene, cs.noise.min_range_m)["layer_ok"]
    front = PerceptionResult(Plane.make(*sim.planes_cam["front"]), [], {}, [], _Layer())
    assert evaluate_frame(front, sim, scene, cs.noise.min_range_m)["layer_ok"]


def test_a_front_layer_with_fewer_crossings_than_a_grid_is_scored_right_when_refused():
    """occ_plate, tuning seed 1616 frame 0: a plate hides all but two crossings of the
    front layer at the view's edge, fewer than the grid floor asks of a layer, and
    perception refuses the frame (too little of a cage in view). That scores right, the two
    crossings missed; the layer behind still scores wrong."""
    from drivers.sim.conditions import condition_frame
    from perception.pipeline import PerceptionResult

    cs, scene, sim = condition_frame("occ_plate", 1616, 0)
    result = Perception().run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert result.layer is None and not result.intersections
    assert 0 < ev["fn"] < 4 and ev["tp"] == ev["fp"] == 0 and ev["layer_ok"]

    class _Layer:
        mid_plane = None

    behind = PerceptionResult(Plane.make(*sim.planes_cam["back"]), [], {}, [], _Layer())
    assert not evaluate_frame(behind, sim, scene, cs.noise.min_range_m)["layer_ok"]


@pytest.mark.parametrize(("seed", "frame"), [(453, 1), (323, 0)])
def test_a_pipe_under_range_across_the_bars_is_clutter_not_an_outer_layer(
    under_range_frame, seed, frame, monkeypatch
):
    """occ_pipe tuning frames: a 53 and a 44 mm pipe 0.27 m from the camera, under the
    D435's range, cross the view 10-28 deg off the layer's nearest bar family. They were
    refused as bars in front, and none of the layers' 8 and 10 crossings was tied. A
    cage's outer layer carries bars the layer's two ways (the seed-111 frame: still
    refused).

    Read across (`cross_section_px`), both pipes are wider than any band, and the layers
    are tied with nothing said of them. Read by their runs of turned columns alone, as
    something narrower across the bars would be (a cable), they are bands, set aside as
    clutter because they do not run along the bars."""
    import perception.near_occluders as near
    from perception.near_occluders import along_bars

    rng = condition_rng("occ_pipe", seed)
    cs = draw_condition("occ_pipe", 2, rng)
    scene, sim = list(render_condition(cs, rng))[frame]
    result = Perception().run(sim.rgbd)
    assert not any("under range" in d or "without depth" in d for d in result.diagnostics)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] <= 1 and ev["tp"] >= 8
    monkeypatch.setattr(near, "cross_section_px", lambda *_: None)
    result = Perception().run(sim.rgbd)
    assert not any("bars in front without depth" in d for d in result.diagnostics)
    assert any(d.startswith("clutter under range:") for d in result.diagnostics)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] <= 1 and ev["tp"] >= 8
    # The pipe is found as a band, and it is not along the layer's bars.
    top = result.layer
    bands = unmeasured_bands(sim.rgbd, float(np.median(top.points_cam[:, 2])))
    assert bands
    det = Perception().detector
    det.detect(top)
    assert not any(along_bars(sim.rgbd, top.layer_surface, b, det.last_bar_sets) for b in bands)
    # The outer layer's bands under range run along the layer's bars.
    _, _, sim111 = under_range_frame
    behind = Perception()
    behind.params = type(behind.params)(check_unmeasured_bars=False)
    back = behind.run(sim111.rgbd).layer
    det.detect(back)
    bands = unmeasured_bands(sim111.rgbd, float(np.median(back.points_cam[:, 2])))
    assert bands and all(
        along_bars(sim111.rgbd, back.layer_surface, b, det.last_bar_sets) for b in bands
    )


@pytest.mark.parametrize("seed", [552])
def test_a_band_across_the_bars_of_a_column_cage_still_counts(seed: int, monkeypatch):
    """cylinder_tof tuning frame 552/1: the far side of a column cage at 1.0 m reads as a
    grid behind the near side's strips (0.56-0.64 m, two bar families), and a band under
    the ToF's range crosses the view off the far side's bars. Taken for clutter, the far
    side was tied through the cage: 20 false crossings. Where a cage's bars show in front
    of the layer, every band counts. (Frame 636/1 was a second case while band angles
    were read mirrored; read at its own angle, that band lies where the cylinder itself
    passes under the range.) With the cylinder fit scored by arc, the strips in front now
    seed a cylinder (0.31 m for the cage's 0.27 m), which the band refuses in turn; the
    strip's bars in front refuse the far side too (`layers._outer_bars_in_front`), and
    without that rule the band does."""
    import perception.layers as layers_mod

    rng = condition_rng("cylinder_tof", seed)
    cs = draw_condition("cylinder_tof", 2, rng)
    scene, sim = list(render_condition(cs, rng))[1]
    refused = Perception().run(sim.rgbd)
    assert refused.intersections == []
    assert any(
        d.startswith("layer refused") or d.startswith("bars in front without depth")
        for d in refused.diagnostics
    )
    monkeypatch.setattr(layers_mod, "_outer_bars_in_front", lambda *a, **k: None)
    result = Perception().run(sim.rgbd)
    assert result.intersections == []
    assert any("bars in front without depth" in d for d in result.diagnostics)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["fp"] == 0
