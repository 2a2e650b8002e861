"""Stepped layers: the cage model's step, the two-plane surface, and a stepped cage tied on
both sides of its step (`perception.stepped_layers`, `layers._stepped_or_flat`)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.bench.detect import evaluate_frame
from drivers.sim.cage import CageSpec, build_cage
from drivers.sim.conditions import (
    condition_frame,
    condition_rng,
    draw_condition,
    render_condition,
)
from perception.pipeline import Perception
from perception.planes import Plane
from perception.stepped_layers import SteppedSurface, step_between
from perception.surfaces import PlaneSurface


def _surface(step_m: float = 0.1) -> SteppedSurface:
    base = Plane.make([0.05, -0.02, -1.0], 0.8)
    return SteppedSurface(base, np.array([1.0, 0.0]), 0.1, step_m)


def _two_sides(
    seed: int, d_m: float, cut_u_m: tuple[float, float], counts: tuple[int, int]
) -> tuple[np.random.Generator, Plane, PlaneSurface, np.ndarray, np.ndarray]:
    """A plane facing the camera `d_m` away and (u, v) points of its two sides, the first
    up to u = `cut_u_m`[0], the second from `cut_u_m`[1] (`counts` of each), and the
    generator they were drawn from."""
    rng = np.random.default_rng(seed)
    base = Plane.make([0.0, 0.0, -1.0], d_m)
    flat = SteppedSurface(base, np.array([1.0, 0.0]), 0.0, 0.0).flat
    first = rng.uniform([-0.6, -0.4], [cut_u_m[0], 0.4], size=(counts[0], 2))
    second = rng.uniform([cut_u_m[1], -0.4], [0.6, 0.4], size=(counts[1], 2))
    return rng, base, flat, first, second


def test_a_stepped_cage_steps_between_two_bars_and_keeps_its_crossing_frames() -> None:
    spec = CageSpec(step_m=0.12, step_x_m=0.03)
    flat = build_cage(CageSpec(), np.random.default_rng(5))
    cage = build_cage(spec, np.random.default_rng(5))
    assert cage.step is not None
    verticals = sorted(
        float(np.median(b.axis_points_c[:, 0]))
        for b in cage.bars
        if b.layer == "front" and b.orientation == "vertical"
    )
    k = int(np.searchsorted(verticals, cage.step.x_m))
    # Midway between two bars, its crank clear of both.
    assert cage.step.x_m == pytest.approx(0.5 * (verticals[k - 1] + verticals[k]))
    assert cage.step.ramp_m < verticals[k] - verticals[k - 1]
    for a, b in zip(flat.intersections, cage.intersections, strict=True):
        beyond = a.cage_T_obj[0, 3] > cage.step.x_m
        dz = b.cage_T_obj[2, 3] - a.cage_T_obj[2, 3]
        # (The stepped cage's bars are sampled finer: their bows interpolate a few um apart.)
        assert dz == pytest.approx(-0.12 if beyond else 0.0, abs=1e-5)
        # Frames unchanged, to the finer sampling's tangents (under 0.1 deg).
        for axis in (0, 2):
            assert float(a.cage_T_obj[:3, axis] @ b.cage_T_obj[:3, axis]) > np.cos(np.deg2rad(0.1))


def test_stepped_surface_coordinates_round_trip_on_both_sides() -> None:
    s = _surface()
    uvh = np.array([[-0.3, 0.2, 0.004], [0.0, -0.1, -0.01], [0.25, 0.05, 0.002], [0.6, 0.3, 0.0]])
    back = s.to_uvh(s.from_uvh(uvh))
    assert np.allclose(back, uvh, atol=1e-12)
    # Beyond the edge (u > 0.1) a point on the surface lies the step behind the base plane.
    p = s.from_uvh([[0.25, 0.05, 0.0]])
    assert s.base.distance(p)[0] == pytest.approx(-0.1)
    assert s.tangent_plane(p).d == pytest.approx(s.base.d + 0.1)
    assert s.to_json()["kind"] == "stepped"


def test_a_ray_meets_the_plane_of_the_side_it_looks_at() -> None:
    s = _surface()
    pts = s.from_uvh([[-0.4, 0.1, 0.0], [0.0, 0.0, 0.0], [0.3, -0.2, 0.0], [0.5, 0.2, 0.0]])
    rays = pts / pts[:, 2:3]
    hit = s.ray_intersection(rays)
    assert np.allclose(hit, pts, atol=1e-9)


def test_the_edge_runs_along_the_bar_family_that_splits_the_sides() -> None:
    rng = np.random.default_rng(3)
    base = Plane.make([0.0, 0.0, -1.0], 0.7)
    flat = SteppedSurface(base, np.array([1.0, 0.0]), 0.0, 0.0).flat
    own_uv = rng.uniform([-0.6, -0.4], [0.05, 0.4], size=(2000, 2))
    other_uv = rng.uniform([0.12, -0.4], [0.6, 0.4], size=(1500, 2))
    own = flat.from_uvh(np.c_[own_uv, np.zeros(len(own_uv))])
    other = flat.from_uvh(np.c_[other_uv, np.full(len(other_uv), -0.09)])
    bars = [flat.u_axis, flat.v_axis]  # 3-D bar directions: along u and along v
    s = step_between(base, own, other, 0.09, bars)
    assert s is not None
    assert abs(abs(float(s.side_uv[0])) - 1.0) < 1e-9
    assert 0.05 <= s.edge_m * float(np.sign(s.side_uv[0])) <= 0.12
    assert s.step_m == pytest.approx(0.09, abs=1e-3)
    # Sides that interleave (a layer seen through another) have no edge.
    mixed = flat.from_uvh(np.c_[rng.uniform(-0.6, 0.6, size=(1500, 2)), np.full(1500, -0.09)])
    assert step_between(base, own, mixed, 0.09, bars) is None


def test_one_layer_cut_by_a_tilted_plane_is_no_step() -> None:
    """One flat layer whose far half a candidate plane tilted 2.4 deg puts 41 mm off:
    refitted with one normal, its two halves lie together, and no step is made of them
    (occ_pipe 1472/1). The same halves 60 mm apart are a step."""
    rng, base, flat, own_uv, other_uv = _two_sides(4, 0.75, (0.05, 0.12), (2000, 1500))
    own = flat.from_uvh(np.c_[own_uv, rng.normal(0.0, 0.002, len(own_uv))])
    bars = [flat.u_axis, flat.v_axis]
    for depth_m, stepped in ((0.0, False), (-0.005, False), (-0.06, True)):
        h = depth_m + rng.normal(0.0, 0.002, len(other_uv))
        other = flat.from_uvh(np.c_[other_uv, h])
        s = step_between(base, own, other, 0.041, bars)
        assert (s is not None) == stepped, depth_m
        if s is not None:
            assert s.step_m == pytest.approx(-depth_m, abs=0.003)


@pytest.mark.parametrize(
    ("seed", "frame"),
    [
        (1318, 0),
        (1324, 0),
        (1317, 0),
        (1360, 0),
        (1359, 0),
        (1604, 0),
        (1607, 0),
        (1600, 1),
        (1772, 1),
        (1767, 1),
    ],
)
def test_a_stepped_cage_is_tied_on_both_sides_of_its_step(seed: int, frame: int) -> None:
    """stepped tuning frames: 1318/0 steps 105 mm forward, as deep as its layer gap, so
    the plane chosen held the far side and the near side's back layer (12 right and 9
    false crossings tied as one plane); 1324/0 steps 139 mm forward and its chosen side is
    small (8 crossings; its normal, carried across, put the far side 26 mm off); on 1317/0
    the far side is a strip at the view's edge, too small to be a candidate plane. On
    1360/0 a cylinder bent round the 64 mm step found 15 crossings, 7 of them 9-23 px off,
    against the step's 13 (its ridge readings spread 8 mm against 1.4); on 1359/0 the far
    side holds 4 of the 31 crossings, at the view's edge. On 1604/0 the plane through the
    near side was skipped against a plane across the step scored before it, which the back
    layer then outscored, and the back layer was tied (25 false crossings); on 1607/0
    (and 1600/1) a plane 3.6 deg (8 deg) off the far side, across the near side's one
    column and the far side's end, was nearer and taken as the outer layer (15 of 23). On
    1772/1 a plane 9 deg off both sides of a 77 mm step, nearer by median distance, was
    taken as the outer layer of the near side though it cuts through it (20 of 45, 23
    false). On 1767/1 the sides split from a plane bridging a 43 mm step kept its tilt
    (3.4 deg) and missed the 4 crossings along the crank."""
    cs, scene, sim = condition_frame("stepped", seed, frame)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None
    assert isinstance(result.layer.surface, SteppedSurface)
    assert any(n.startswith("stepped layer:") for n in result.layer_search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["fp"] == 0 and ev["fn"] == 0 and ev["layer_ok"]


def test_a_plane_tilted_across_a_step_is_split_on_the_other_sides_band(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A chosen plane tilted across a small step spans both sides' pixels, so nothing of the
    far side lies beside it, and the far side's candidate plane was never tried: an
    off-preset combination (steps of 35-70 mm, the camera rolled through +-180 deg; tuning
    seed 1935, frame 1) tied 33 of 42 crossings on one plane. The plane's points off the
    far side's band are its own side."""
    from dataclasses import replace

    import drivers.sim.conditions as C

    def small_step(rng: np.random.Generator) -> C.SceneSpec:
        spec = C._viewpoint_spec(rng)
        depth = float(rng.uniform(0.035, 0.07)) * float(rng.choice([-1.0, 1.0]))
        cage = replace(spec.cage, step_m=depth, step_x_m=float(rng.uniform(-0.15, 0.15)))
        return replace(spec, cage=cage)

    name = "y_stepped_small_roll"  # the name seeds the frame: that of the tuning scan's
    cond = C.Condition(name, scene=small_step, view=C._View(roll_deg=(-180.0, 180.0)))
    monkeypatch.setitem(C.CONDITIONS, name, cond)
    cs, scene, sim = condition_frame(name, 1935, 1)
    result = Perception().run(sim.rgbd)
    assert result.layer is not None
    assert isinstance(result.layer.surface, SteppedSurface)
    assert any("which cuts across it" in n for n in result.layer_search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["fp"] == 0 and ev["fn"] == 0 and ev["layer_ok"], ev


def test_the_back_layer_beside_a_front_layer_partly_under_range_is_no_step() -> None:
    """d435_near tuning frame 1932/1: the front layer, 0.28 m away, is measured over half
    the view; beside that half its back layer shows through the unmeasured front mesh,
    0.21 m behind, and was tied as a step's far side (3 false crossings). Carried over the
    back layer's pixels, the front plane lies nearer than the frame measures: the front
    layer is there, under the range, and no step is taken."""
    cs, scene, sim = condition_frame("d435_near", 1932, 1)
    result = Perception().run(sim.rgbd)
    assert not any(n.startswith("stepped layer:") for n in result.layer_search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["fp"] == 0 and ev["layer_ok"], ev


def test_a_flat_cage_is_not_stepped() -> None:
    """A flat cage's back layer and the wall behind are parallel to its front layer, but
    they lie behind the front layer's pixels, not beside them."""
    for seed in (3, 4):
        rng = condition_rng("roll_any", seed)
        cs = draw_condition("roll_any", 2, rng)
        for scene, sim in render_condition(cs, rng):
            result = Perception().run(sim.rgbd)
            assert result.layer is not None and result.layer.surface is None
            ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
            assert ev["layer_ok"] and ev["fp"] == 0


@pytest.mark.parametrize(
    ("condition", "seed", "frame"),
    [("cylinder", 1339, 1), ("occ_plate", 1337, 0), ("occ_pipe", 1472, 1)],
)
def test_a_column_cage_or_a_plate_beside_the_layer_is_no_step(
    condition: str, seed: int, frame: int
) -> None:
    """Frames that took a step: on cylinder 1339/1 the plane behind a column cage and a
    strip of the cage 58 mm in front of it (36 "crossings", then refused behind the strip:
    the cage's 7 lost); on occ_plate 1337/0 a plate 0.25 m in front beside the layer (it
    holds no crossing; 2 of the layer's were lost); on occ_pipe 1472/1 the layer's own far
    half, 41 mm behind a front plane tilted 2.4 deg by the pipe hiding the rest (9 mm
    once refitted: its surface missed a third of the crossings)."""
    cs, scene, sim = condition_frame(condition, seed, frame)
    result = Perception().run(sim.rgbd)
    assert not any(n.startswith("stepped layer:") for n in result.layer_search.notes)
    ev = evaluate_frame(result, sim, scene, cs.noise.min_range_m)
    assert ev["layer_ok"] and ev["fp"] == 0 and ev["fn"] == 0


def test_crossings_on_a_surface_are_those_whose_ridges_lie_on_it() -> None:
    """`on_surface` counts the crossings whose ridge readings lie within
    `ON_SURFACE_TOL_M` of the layer's median reading; crossings without one do not count."""
    from perception.detection_types import Detection
    from perception.frames import CameraIntrinsics, RGBDFrame
    from perception.layers import ON_SURFACE_TOL_M, TopLayer, on_surface

    intr = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
    frame = RGBDFrame(np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 0.8, np.float32), intr)
    plane = Plane.make([0.0, 0.0, -1.0], 0.8)
    layer = TopLayer(
        frame, plane, np.zeros((48, 64), bool), np.zeros((0, 3)), np.zeros(0, np.intp), "test"
    )
    heights = [0.0, 0.001, -0.002, 0.003, 2.5 * ON_SURFACE_TOL_M, -3.0 * ON_SURFACE_TOL_M]

    def det(h: float | None) -> Detection:
        mid = None if h is None else (0.1, 0.0, 0.8 - h)
        return Detection((0.0, 0.0, 4.0, 4.0), 1.0, (2.0, 2.0), ridge_mid_cam=mid)

    dets = [det(h) for h in heights] + [det(None)]
    assert on_surface(layer, dets) == 4
    assert on_surface(layer, [det(None)]) == 0


def test_a_plane_bridging_a_step_is_split_into_its_two_sides() -> None:
    """`split_sides` finds the cut along a bar family between two parallel sides 50 mm
    apart (the points a plane tilted across the step holds in its band), and finds none
    on one flat side."""
    from perception.stepped_layers import split_sides

    rng, base, flat, near_uv, far_uv = _two_sides(8, 0.7, (0.1, 0.1), (3000, 2000))
    near = flat.from_uvh(np.c_[near_uv, rng.normal(0.0, 0.002, len(near_uv))])
    far = flat.from_uvh(np.c_[far_uv, rng.normal(-0.05, 0.002, len(far_uv))])
    bars = [flat.u_axis, flat.v_axis]
    # The plane a RANSAC fit through both would give: tilted about the v axis.
    tilted = Plane.make(base.n + 0.07 * flat.u_axis, 0.7)
    found = split_sides(tilted, np.r_[near, far], bars)
    assert found is not None
    beyond, step = found.past_cut_m(np.r_[near, far]) > 0.0, found.step_m
    truth = np.r_[np.zeros(len(near), bool), np.ones(len(far), bool)]
    assert np.mean(beyond == truth) > 0.97 or np.mean(beyond != truth) > 0.97
    assert abs(abs(step) - 0.05) < 0.005
    assert split_sides(base, near, bars) is None


def test_the_sides_of_a_bridged_step_are_gathered_again_off_the_bridging_band() -> None:
    """A plane tilted across a 60 mm step holds each side only where it passes within a
    band of it, and cuts each side's bars (front and back, 16 mm apart) at a slant: the
    sides fitted to those points keep part of its tilt. Gathered again from the whole
    cloud within their own planes' bands, they lie parallel to the cage (stepped tuning
    frame 1767/1: 3.4 deg off, the crossings along the crank missed)."""
    from perception.stepped_layers import parallel_planes, regather_sides, split_sides

    rng, base, flat, near_uv, far_uv = _two_sides(11, 0.9, (0.02, 0.02), (6000, 6000))
    depth = rng.choice([0.0, -0.016], len(near_uv) + len(far_uv))  # front and back bars
    near = flat.from_uvh(np.c_[near_uv, depth[: len(near_uv)] + rng.normal(0, 0.001, len(near_uv))])
    far = flat.from_uvh(
        np.c_[far_uv, depth[len(near_uv) :] - 0.06 + rng.normal(0, 0.001, len(far_uv))]
    )
    cloud = np.r_[near, far]
    bars = [flat.u_axis, flat.v_axis]
    tilt = np.deg2rad(2.5)
    tilted = Plane.make(np.cos(tilt) * base.n + np.sin(tilt) * flat.u_axis, 0.9)
    tilted = Plane(tilted.n, tilted.d - float(np.median(tilted.distance(cloud))))
    band = 0.025
    own_on = np.abs(tilted.distance(cloud)) <= band
    split = split_sides(tilted, cloud[own_on], bars)
    assert split is not None
    beyond = own_on & (split.past_cut_m(cloud) > 0.0)
    before = own_on & ~beyond

    def off_deg(a: np.ndarray, b: np.ndarray) -> float:
        fitted = parallel_planes(cloud[a], cloud[b])
        assert fitted is not None
        return float(np.degrees(fitted[0].angle_to(base)))

    assert off_deg(before, beyond) > 0.5  # the band's slant, kept
    assert abs(split.step_m) < 0.045  # and the step read short
    a, b, fitted = regather_sides(split, cloud, own_on, band)
    assert off_deg(a, b) < 0.2
    assert fitted is not None
    assert abs(abs(fitted[1].d - fitted[0].d) - 0.06) < 0.005
    truth = np.r_[np.zeros(len(near), bool), np.ones(len(far), bool)]
    if a[truth].any():  # which side is before the cut depends on the split's direction
        a, b = b, a
    assert not a[truth].any() and not b[~truth].any()
    assert a.sum() > 0.9 * len(near) and b.sum() > 0.9 * len(far)
