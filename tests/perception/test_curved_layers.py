"""Curved (cylindrical) tying layers: the surface, the cylinder fit, the simulator's pile
cage and the pipeline on it (issue 16 item 2)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.bench.detect import evaluate_frame, split_targets
from drivers.sim.cage import CageSpec, CylinderWrap, LayerSpec, build_cage
from drivers.sim.conditions import (
    condition_frame,
    condition_rng,
    draw_condition,
    render_condition,
)
from perception.curved_layers import fit_cylinder
from perception.grid_detector import GridDetector, mid_height_model
from perception.layers import Cloud, LayerParams, segment_semantic
from perception.pipeline import Perception
from perception.planes import Plane
from perception.pose.stages import FuzzyPoseStage
from perception.surfaces import CylinderSurface
from rebar_common.se3 import inv


def _frames(name: str, seed: int):  # type: ignore[no-untyped-def]
    rng = condition_rng(name, seed)
    return list(render_condition(draw_condition(name, 1, rng), rng))


def _true_cylinder(scene, sim) -> CylinderSurface:  # type: ignore[no-untyped-def]
    cam_T_cage = inv(sim.world_T_cam) @ scene.world_T_cage
    radius = scene.cage.spec.cylinder_radius_m
    centre = cam_T_cage[:3, :3] @ np.array([0.0, 0.0, -radius]) + cam_T_cage[:3, 3]
    return CylinderSurface.facing_camera(centre, cam_T_cage[:3, 1], radius)


def test_cylinder_surface_round_trip_and_local_frames() -> None:
    rng = np.random.default_rng(0)
    cyl = CylinderSurface.facing_camera([0.1, 0.05, 1.5], [0.05, 1.0, 0.1], 0.5)
    uvh = np.column_stack([rng.uniform(-0.3, 0.3, (40, 2)), rng.uniform(-0.02, 0.02, 40)])
    p = cyl.from_uvh(uvh)
    np.testing.assert_allclose(cyl.to_uvh(p), uvh, atol=1e-12)
    for q in uvh[:5]:
        origin, u, v, n = cyl.frame_at(q[:2])
        np.testing.assert_allclose(np.cross(u, v), n, atol=1e-12)  # right-handed
        assert n @ -origin > 0  # the normal faces the camera
        plane = cyl.tangent_plane(origin)
        assert abs(plane.distance(origin[None])[0]) < 1e-12
    on = cyl.from_uvh(np.column_stack([uvh[:, :2], np.zeros(40)]))
    hit = cyl.ray_intersection(on / on[:, 2:3])
    np.testing.assert_allclose(hit, on, atol=1e-9)
    assert cyl.u_along == "hoop"  # the hoops run nearer image x for a vertical axis


def test_wrap_is_exact_and_keeps_the_origin() -> None:
    wrap = CylinderWrap(0.6)
    p = np.random.default_rng(1).uniform(-0.5, 0.5, (30, 3)) * [1.0, 1.0, 0.05]
    np.testing.assert_allclose(wrap.to_flat(wrap.to_curved(p)), p, atol=1e-12)
    np.testing.assert_allclose(wrap.to_curved(np.zeros(3)), np.zeros(3), atol=1e-15)
    cage = build_cage(
        CageSpec(single_layer=True, cylinder_radius_m=0.6, front=LayerSpec()),
        np.random.default_rng(2),
    )
    # Every crossing's z is the outward normal of the cylinder through its origin.
    for ix in cage.intersections[:40]:
        o = ix.cage_T_obj[:3, 3]
        radial = np.array([o[0], 0.0, o[2] + 0.6])
        radial /= np.linalg.norm(radial)
        assert ix.cage_T_obj[:3, 2] @ radial > 0.999


def test_far_side_crossings_are_not_ground_truth() -> None:
    scene, sim = _frames("cylinder", 3)[0]
    assert scene.cage.wrap is not None and sim.targets
    for t in sim.targets:
        p, z = t.cam_T_obj[:3, 3], t.cam_T_obj[:3, 2]
        assert z @ -p > 0, "a crossing facing away from the camera is ground truth"
    split = split_targets(sim, scene)
    # The sides reach past 60 deg of obliquity: those are don't-care, not misses.
    oblique = [
        t
        for t in sim.targets
        if abs(t.cam_T_obj[:3, 2] @ t.cam_T_obj[:3, 3])
        < np.cos(np.deg2rad(60.0)) * np.linalg.norm(t.cam_T_obj[:3, 3])
    ]
    assert all(t in split.dont_care for t in oblique)


def test_fit_recovers_the_cylinder_and_a_flat_cage_gives_none() -> None:
    scene, sim = _frames("cylinder", 4)[0]
    truth = _true_cylinder(scene, sim)
    det = GridDetector()
    found = segment_semantic(sim.rgbd, det, np.random.default_rng(0), LayerParams(curved=False))
    assert found is not None
    strip, _ = found
    cloud = Cloud(sim.rgbd, 3)
    fits = [
        fit_cylinder(cloud.sub_points, strip.plane, a, 0.025, np.random.default_rng(0))
        for a in det.last_bar_directions
    ]
    ok = [f for f in fits if f is not None]
    assert ok
    # The bar direction along the axis holds the most points (`_best_cylinder` takes it);
    # a circle across the hoops holds only the strip's sagitta.
    fit = max(ok, key=lambda f: f.inliers).surface
    assert np.degrees(np.arccos(abs(fit.axis @ truth.axis))) < 2.0
    # The fit runs through the visible bar surfaces, a bar or two outside the mid-surface.
    assert abs(fit.radius_m - truth.radius_m) < 0.12 * truth.radius_m

    _, flat_sim = _frames("single_layer", 4)[0]
    det = GridDetector()
    found = segment_semantic(flat_sim.rgbd, det, np.random.default_rng(0))
    assert found is not None and found[0].surface is None


@pytest.mark.parametrize("seed", [5, 6])
def test_pipeline_ties_a_pile_cage_with_local_normals(seed: int) -> None:
    scene, sim = _frames("cylinder", seed)[0]
    result = Perception(pose_stage=FuzzyPoseStage()).run(sim.rgbd)
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    ev = evaluate_frame(result, sim, scene)
    assert ev["layer_ok"]
    assert ev["tp"] >= 0.8 * (ev["tp"] + ev["fn"])
    assert ev["fp"] <= 0.1 * max(ev["tp"], 1)
    truth = _true_cylinder(scene, sim)
    tilts = []
    for it in result.intersections:
        assert it.cam_T_obj is not None
        p = it.cam_T_obj[:3, 3]
        _, _, _, n_true = truth.frame_at(truth.to_uvh(p[None])[0, :2])
        tilts.append(np.degrees(np.arccos(np.clip(it.cam_T_obj[:3, 2] @ n_true, -1, 1))))
    # z is the local normal (a single plane's normal would be 20-50 deg off at the sides;
    # seed 6's 0.28 m cage is fitted ~30 % wide, which tilts its sides by up to ~9 deg).
    assert np.percentile(tilts, 90) < 12.0


def testmid_height_model_follows_the_crossings_readings():
    """The mid-surface height over a fitted cylinder grows toward the sides where its
    radius is off: a quadratic through the crossings' own readings gives it, an outlier
    reading trimmed, clamped to the range read."""
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.3, 0.3, 30)
    v = rng.uniform(-0.3, 0.3, 30)
    h = -0.004 + 0.05 * u**2 + rng.normal(0.0, 0.0005, 30)
    h[3] = 0.05  # a misread ridge
    accepted = [(np.array([a, b]), 1.0, float(c)) for a, b, c in zip(u, v, h, strict=True)]
    height = mid_height_model(accepted)
    assert height is not None
    for a in (-0.25, 0.0, 0.25):
        assert height(np.array([a, 0.1])) == pytest.approx(-0.004 + 0.05 * a * a, abs=0.0012)
    assert height(np.array([5.0, 0.0])) <= float(np.sort(h)[-2]) + 1e-9  # not extrapolated
    assert height.curvature_per_m == pytest.approx(0.1, abs=0.02)  # h = 0.05 u^2
    assert mid_height_model(accepted[:5]) is None  # too few: the median height stands


def test_rows_across_counts_the_bars_a_bend_is_read_through():
    """A strip's crossings on two longitudinal bars, slanted in (u, v): two rows, however
    long or short; a patch of a 3 x 4 mesh, turned any way: three or more."""
    from perception.grid_detector import rows_across

    rng = np.random.default_rng(1)
    v = np.linspace(-0.25, 0.35, 4)
    two = np.concatenate([np.column_stack([b - 0.05 * v, v]) for b in (-0.1, 0.05)])
    assert rows_across(two + rng.normal(0.0, 0.003, two.shape)) == 2
    # Two bars farther apart than the strip is long (the near side between them unmeasured).
    wide = np.array([(u, v) for u in (-0.27, 0.1) for v in (-0.2, -0.05, 0.1, 0.25)])
    assert rows_across(wide + rng.normal(0.0, 0.003, wide.shape)) == 2
    uu, vv = np.meshgrid([0.0, 0.15, 0.3], [0.0, 0.15, 0.3, 0.45])
    mesh = np.column_stack([uu.ravel(), vv.ravel()])
    for angle in (0.0, 0.4, np.pi / 4):
        c, s = np.cos(angle), np.sin(angle)
        turned = mesh @ np.array([[c, -s], [s, c]]).T
        assert rows_across(turned + rng.normal(0.0, 0.003, turned.shape)) >= 3


def test_a_column_cage_strip_on_two_bars_is_tried_as_a_cylinder() -> None:
    """cylinder_tof, tuning seed 318 frame 1: a 0.47 m column cage; the plane's strip
    holds 8 crossings on two longitudinal bars, whose height fit read 0.07 /m (flat), so
    no cylinder was tried: 4 of its 10 crossings tied."""
    cs, scene, sim = condition_frame("cylinder_tof", 318, 1)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 9


def test_a_column_cage_whose_near_side_is_under_the_range_is_tried_as_a_cylinder() -> None:
    """cylinder_tof, tuning seed 1621 frame 0: a 0.74 m column cage whose near side lies
    under the ToF's 0.5 m range. The plane cuts the cage along two longitudinal bars
    0.37 m apart, nothing measured between them, four crossings on each 0.15 m apart:
    their spread is wider than it is long, so two rows were read as four, the height fit's
    0.20 /m as flat, and the plane was tied alone (6 of 10 crossings)."""
    cs, scene, sim = condition_frame("cylinder_tof", 1621, 0)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0, ev


def test_a_cylinder_that_explains_the_unmeasured_bars_is_taken_over_a_step() -> None:
    """cylinder_tof, tuning seed 1618 frame 1: a 0.47 m column cage whose near side lies
    under the ToF's 0.5 m range, its longitudinal bars there bands without depth. A
    cylinder of the cage's radius through the flanks held 6 crossings, the plane 5 and a
    step between the flanks 7, and the step was tied; the cylinder passes under the range
    along the bands, the plane and the step in range, where they would have been seen."""
    from perception.near_occluders import under_range_along, unmeasured_bands
    from perception.surfaces import PlaneSurface

    cs, scene, sim = condition_frame("cylinder_tof", 1618, 1)
    result = Perception().run(sim.rgbd)
    layer = result.layer
    assert layer is not None and isinstance(layer.surface, CylinderSurface)
    assert layer.surface.radius_m == pytest.approx(
        cs.frames[1].spec.cage.cylinder_radius_m, rel=0.05
    )
    assert any("under the camera's range" in n for n in result.layer_search.notes)
    assert evaluate_frame(result, sim, scene, cs.noise.min_range_m)["layer_ok"]
    bands = unmeasured_bands(sim.rgbd, 0.6)
    assert under_range_along(sim.rgbd, layer.surface, bands) == len(bands) >= 1
    strip = result.layer_search.scored[result.layer_search.chosen].plane
    assert under_range_along(sim.rgbd, PlaneSurface(strip), bands) == 0
    # A frame that does not say its range explains nothing.
    unsaid = dataclasses.replace(sim.rgbd, min_range_m=None)
    assert under_range_along(unsaid, layer.surface, bands) == 0


def test_pile_cage_crossings_land_where_the_bars_cross():
    """cylinder_tof, tuning seed 104: a cylinder fitted 9 % small put the crossings toward
    the far side 6-8 px off (5 false, 5 missed) at the layer's one median height."""
    cs, scene, sim = condition_frame("cylinder_tof", 104, 0)
    result = Perception().run(sim.rgbd)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["tp"] >= 20 and ev["fp"] == 0 and ev["fn"] <= 1, ev


def test_a_large_column_cage_read_through_a_strip_is_tied_as_a_cylinder() -> None:
    """cylinder_tof, tuning seed 202 frame 0: a 0.93 m column cage on a 512x424 ToF. The
    plane cuts a strip from it whose crossings read a curvature of 0.42 /m (their heights
    at the strip's edges part-clipped by the band), under half its 1 / radius; read as flat,
    the plane was tied alone: 19 of 46 crossings."""
    cs, scene, sim = condition_frame("cylinder_tof", 202, 0)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0
    assert ev["tp"] >= 0.95 * (ev["tp"] + ev["fn"])


def test_a_cylinder_behind_the_cages_near_strips_is_refused() -> None:
    """cylinder_tof, tuning seed 258 frame 0: the planes through the column cage's near
    side (0.59 and 0.72 m) are strips with two bar families below the grid floor; the
    cage's far side, seen through its gaps, reads as a grid at 1.8 m, and the cylinder
    through it (its surface at 1.0 m) held 14 crossings, all false. The strips in front
    of that grid now seed the near side's own cylinder (`_cylinder_before_grid`). Where
    none holds and the far side's cylinder is fitted (as before `_grid_inside`, which now
    keeps it flat), a curved layer behind a strip carrying the cage's bars is not tied
    (`strip_in_front`: a candidate with two families at a grid's angle and crossings, two
    bands nearer than the layer's nearest points; none of 200 tuning frames reaches it
    with the two guards above taken out, so it is tested on candidates made up here)."""
    from perception.layer_evidence import GridEvidence
    from perception.layers import LayerCandidate, TopLayer, strip_in_front

    cs, scene, sim = condition_frame("cylinder_tof", 258, 0)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    assert float(np.percentile(result.layer.points_cam[:, 2], 2)) < 0.6
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 3

    rng = np.random.default_rng(5)
    far_side = np.column_stack(
        [rng.uniform(-0.3, 0.3, 2000), rng.uniform(-0.3, 0.3, 2000), rng.uniform(1.0, 1.3, 2000)]
    )
    plane = Plane.make([0.0, 0.0, -1.0], 1.0)
    layer = TopLayer(sim.rgbd, plane, sim.rgbd.valid, far_side, np.arange(2000), "test")

    def strip(distance_m: float, angle_deg: float, crossings: int) -> LayerCandidate:
        ev = GridEvidence(
            angle_deg=angle_deg,
            crossings=crossings,
            bar_directions=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
        )
        return LayerCandidate(Plane.make([0.0, 0.0, -1.0], distance_m), distance_m, 5000, ev)

    near = strip(0.6, 88.0, 5)
    assert strip_in_front(layer, [near, strip(0.7, 90.0, 3)]) is near
    # Its own near strip (within two bands of its nearest points), a strip whose two
    # directions are no grid's, or one without crossings: none is bars in front.
    assert strip_in_front(layer, [strip(1.02, 90.0, 5)]) is None
    assert strip_in_front(layer, [strip(0.6, 40.0, 5)]) is None
    assert strip_in_front(layer, [strip(0.6, 90.0, 1)]) is None


@pytest.mark.parametrize(("seed", "max_fp", "min_tp"), [(300, 1, 6), (1007, 0, 8)])
def test_a_column_cage_in_front_of_its_far_side_plane_is_tied_as_a_cylinder(
    seed: int, max_fp: int, min_tp: int
) -> None:
    """cylinder, tuning seeds 300 and 1007, frame 1: a 0.26 m column cage 0.7 m away, and
    a 0.65 m one 0.54 m away. A plane cut through its far side, seen through its near
    side, outscored the near side's strip: tilted 19 deg to it, 16 false crossings and
    none of the 7 in front; on 1007, 5 deg to it (the strip was not tried as a cylinder,
    being parallel, and the outer-layer rules pass a grid strip this narrow by), 23 false
    and the 10 in front missed. The strip in front seeds a cylinder that holds them. (With
    bar widths read on a split profile, 1007's strip itself outscores the far side and is
    fitted as the cylinder first: either way the cage in front is tied.)"""
    cs, scene, sim = condition_frame("cylinder", seed, 1)
    result = Perception().run(sim.rgbd)
    assert any(
        n.startswith(("column cage in front:", "curved layer: a cylinder of radius"))
        for n in result.layer_search.notes
    )
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] <= max_fp and ev["tp"] >= min_tp


@pytest.mark.parametrize(
    ("condition", "seed", "frame"), [("occ_jaw", 302, 0), ("occ_pipe", 314, 1)]
)
def test_clutter_at_an_angle_in_front_of_a_flat_cage_seeds_no_column_cage(
    condition: str, seed: int, frame: int
) -> None:
    """Tuning frames with the tool's jaws (0.29 m, two crossings, 50 deg to the cage) and
    a pipe in front of a flat cage: tried as the near side of a column cage, they seeded
    cylinders through the cage (7 crossings; 6 with 4 false), and the jaws' frame was then
    refused whole as a curved layer behind a strip. Only a grid carrying one of the
    winner's bar families is tried."""
    cs, scene, sim = condition_frame(condition, seed, frame)
    result = Perception().run(sim.rgbd)
    assert not any(n.startswith("column cage in front:") for n in result.layer_search.notes)
    assert result.layer is not None and result.layer.surface is None
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0


@pytest.mark.parametrize("seed", [463, 307])
def test_a_column_cage_in_front_of_a_far_false_grid_is_tied_as_a_cylinder(seed: int) -> None:
    """cylinder_tof, tuning seeds 463 and 307, frame 1: the ToF reads a wall 1.5 m behind
    a small column cage as a grid (3 and 21 false crossings tied), while the cage's near
    strips show two to four crossings each, below the floor. Strips in front of a flat
    grid seed cylinders whose crossings all lie clear in front of it. (On 307 one of the
    cage's two crossings in range reads 7.6 px off, its point 10 mm deep along the normal:
    the refit cylinder reads 1.07x long there; the wall's 21 are not tied.)

    The cylinder fit is a RANSAC fit: on 463 one draw in eight (the pipeline's default
    seed) seeds a 1.0 m cylinder of 15 crossings from a strip at 1.18 m, behind the strip
    at 0.59 m whose own 0.6 m cylinder holds 11. It won on its count, and the frame was
    refused behind the near strip, 2 crossings missed; a cylinder that would be refused so
    now gives way to one that would not. Each frame is run from three seeds, the default
    among them: the cage is tied on every one, and the wall never."""
    cs, scene, sim = condition_frame("cylinder_tof", seed, 1)
    for draw in range(3):
        result = Perception().run(sim.rgbd, np.random.default_rng(draw))
        ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
        assert result.layer is not None, result.diagnostics[:1]
        # By the rule of a plane far behind, or by another draw's first fit: a cylinder.
        assert isinstance(result.layer.surface, CylinderSurface)
        assert ev["layer_ok"] and ev["fp"] == 0 and ev["tp"] >= 2


@pytest.mark.parametrize(("seed", "frame"), [(921, 0), (1017, 1)])
def test_a_flank_only_view_fits_the_cylinders_radius(seed: int, frame: int) -> None:
    """cylinder_tof tuning frames whose column cage shows mostly one flank or, its apex
    under the ToF's range, both flanks without it. Scored by point count on each
    hypothesis's own normals at 72 deg, the fit read the radius 1.31x and 1.12x long (a
    wider circle through the same flank points turns them toward the camera, and one
    hugging the dense points beside the apex holds as many as the true one); scored by
    the arc it holds, it reads within 6 % over five RANSAC seeds (median)."""
    rng = condition_rng("cylinder_tof", seed)
    scene, sim = list(render_condition(draw_condition("cylinder_tof", 2, rng), rng))[frame]
    det = GridDetector()
    found = segment_semantic(sim.rgbd, det, np.random.default_rng(0), LayerParams(curved=False))
    assert found is not None
    cloud = Cloud(sim.rgbd, 3)
    ratios = []
    for k in range(5):
        fits = [
            fit_cylinder(cloud.sub_points, found[0].plane, a, 0.025, np.random.default_rng(k))
            for a in det.last_bar_directions
        ]
        ok = [f for f in fits if f is not None]
        assert ok, f"no cylinder fitted with RANSAC seed {k}"
        best = max(ok, key=lambda f: f.inliers).surface
        ratios.append(best.radius_m / scene.cage.spec.cylinder_radius_m)
    assert abs(float(np.median(ratios)) - 1.0) < 0.06, ratios


def test_a_crossing_two_bar_offsets_refine_onto_is_reported_once() -> None:
    """cylinder tuning frame 1032/0: with the cylinder read right (0.993 m for 0.994 m),
    a spurious profile peak beside the apex bar refined onto its crossings, and three of
    them were reported twice, to the pixel (3 false crossings)."""
    cs, scene, sim = condition_frame("cylinder", 1032, 0)
    result = Perception().run(sim.rgbd)
    centres = np.array([i.detection.center_px for i in result.intersections])
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2) + np.eye(len(centres)) * 1e9
    assert gaps.min() > 10.0
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0


def test_one_per_crossing_keeps_the_better_supported_of_two_in_place() -> None:
    from perception.grid_detector import _one_per_crossing

    a, b, c = np.array([0.0, 0.0]), np.array([0.004, 0.0]), np.array([0.15, 0.0])
    kept = _one_per_crossing([(a, 0.6), (b, 0.9), (c, 0.5)], 0.03)
    assert [float(s) for _, s in kept] == [0.9, 0.5]  # the better of the pair, order kept
    assert _one_per_crossing([], 0.03) == []


def test_a_refit_through_crossings_on_two_bars_is_not_taken() -> None:
    """Crossings on a few longitudinal bars project onto a few points across the axis. On
    two (a column cage's flanks, its near side under a ToF's range) any circle through both
    fits them: the refit read 0.515 m for a 0.575 m cage (cylinder_tof tuning frame 1725/0)
    and its surface passed 30 mm in front of the cage's near side. The radius's standard
    error tells such a refit from one through crossings spread round the cage."""
    from perception.curved_layers import _geometric, _kasa, _radius_se

    rng = np.random.default_rng(3)

    def cut(angles_deg: list[float]) -> np.ndarray:
        """Crossings (five per bar along the axis) cut across it: centre 0, radius 0.575."""
        a = np.repeat(np.deg2rad(angles_deg), 5)
        xy = 0.575 * np.column_stack([np.cos(a), np.sin(a)])
        return xy + rng.normal(0.0, 0.0015, xy.shape)

    for angles, precise in (([-42.0, 42.0], False), ([-42.0, -21.0, 0.0, 21.0, 42.0], True)):
        xy = cut(angles)
        start = _kasa(xy)
        assert start is not None
        c, r = _geometric(xy, *start)
        se = _radius_se(xy, c, r, 0.002)
        assert (se <= 0.05 * r) == precise, (angles, r, se)
        if precise:
            assert abs(r - 0.575) < 0.01

    scene, sim = _frames_of("cylinder_tof", 1725, 2)[0]
    ev = evaluate_frame(Perception().run(sim.rgbd), sim, scene, 0.5)
    assert ev["layer_ok"] and ev["fp"] == 0, ev


def test_the_refit_through_crossings_frees_a_tilted_axis() -> None:
    """The cloud fit takes its axis from the strip's bar direction, which a strip cut through
    a few hoops at a slant tilts (11 deg off behind a plate); each longitudinal bar's
    crossings then spread across the circle. Crossings on four bars and four hoops read the
    axis: the refit turns it back and reads the radius. On one hoop they do not, and the
    axis is kept."""
    from perception.curved_layers import CylinderParams, refit_through_crossings
    from perception.surfaces import CylinderSurface

    rng = np.random.default_rng(5)
    axis_true = np.array([0.0, 1.0, 0.0])
    centre_true = np.array([0.05, 0.0, 1.6])
    radius = 0.6

    def crossings(heights_m: list[float]) -> list[np.ndarray]:
        out = []
        for phi in np.deg2rad([-30.0, -10.0, 10.0, 30.0]):
            for y in heights_m:
                p = (
                    centre_true
                    + y * axis_true
                    + radius * np.array([np.sin(phi), 0.0, -np.cos(phi)])
                )
                out.append(p + rng.normal(0.0, 0.0015, 3))
        return out

    tilt = np.deg2rad(8.0)
    axis_tilted = np.array([np.sin(tilt), np.cos(tilt), 0.0])
    off_m = np.array([0.01, 0.0, 0.02])
    start = CylinderSurface.facing_camera(centre_true + off_m, axis_tilted, 0.62)
    refit = refit_through_crossings(start, crossings([-0.3, -0.1, 0.1, 0.3]), 0.0)
    assert refit is not None
    turned = np.degrees(np.arccos(min(1.0, abs(float(refit.axis @ axis_true)))))
    assert turned < 0.5, turned
    assert abs(refit.radius_m - radius) < 0.012, refit.radius_m  # over 60 deg of arc
    one_hoop = refit_through_crossings(start, crossings([0.0, 0.0, 0.0]), 0.0)
    assert one_hoop is not None
    assert float(one_hoop.axis @ start.axis) == pytest.approx(1.0, abs=1e-12)
    # The axis is freed only within its bound; kept, the 8 deg tilt spreads the crossings
    # across the circle, its radius reads imprecise, and no refit is taken.
    strict = CylinderParams(refit_max_axis_turn_deg=5.0)
    assert refit_through_crossings(start, crossings([-0.3, -0.1, 0.1, 0.3]), 0.0, strict) is None


def _frames_of(name: str, seed: int, n_frames: int):  # type: ignore[no-untyped-def]
    rng = condition_rng(name, seed)
    return list(render_condition(draw_condition(name, n_frames, rng), rng))


def test_a_plane_is_a_column_cages_layer_only_where_its_crossings_lie_on_it() -> None:
    """The layer of a column cage is scored by its surface, a cylinder or a plane (a local
    planar patch), holding 90 % of the counted crossings. cylinder_tof tuning frame 1714/0:
    the near side is under the ToF's range and one flank is in view, whose 4 crossings a
    plane holds: that is tied, and right. A plane tangent to the apex of a column cage
    seen whole is not: its crossings bend away from it."""
    from types import SimpleNamespace

    from perception.surfaces import PlaneSurface

    scene, sim = _frames_of("cylinder_tof", 1714, 2)[0]
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and result.layer.surface is None  # a plane
    ev = evaluate_frame(result, sim, scene, 0.5)
    assert ev["layer_ok"] and ev["tp"] >= 4 and ev["fp"] == 0, ev

    scene, sim = _frames_of("cylinder", 1710, 2)[0]
    result = Perception().run(sim.rgbd)
    assert result.layer is not None and isinstance(result.layer.surface, CylinderSurface)
    assert evaluate_frame(result, sim, scene)["layer_ok"]
    tangent = result.layer.surface.tangent_plane(
        result.layer.surface.axis_point + result.layer.surface.radius_m * result.layer.surface.e0
    )
    flat = SimpleNamespace(
        intersections=result.intersections,
        plane=tangent,
        layer=SimpleNamespace(layer_surface=PlaneSurface(tangent), surface=None),
    )
    assert not evaluate_frame(flat, sim, scene)["layer_ok"]
