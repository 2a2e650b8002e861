"""Whole jobs on simulated sites (`bench jobs`, `demo --site`): an inclined cage tied
from a survey pose tilted to face it, a column docked to its axis, sites that cannot be
worked failing early with what is out of reach; the zone seam sized to the grid; the
pieces these rest on (the level stand-off, the tilted survey pose, the planner's check
of the arm against the bars' front)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cell.assembly import build_cell, survey_q
from cell.bench.jobs import MIN_TIED_OVER_REACHABLE, run_site, worst_of
from cell.config import config_from_dict
from cell.jobs.zones import (
    SEAM_OVERLAP_M,
    GridSeen,
    grid_seen,
    level_distance_m,
    seam_overlap_m,
)
from cell.sim_site import shipped_sites
from perception.docking.estimate import DockingEstimate

pytestmark = pytest.mark.timeout(300)

SITES = shipped_sites()


def _assert_done_and_scored(row: dict[str, object]) -> None:
    assert row["state"] == "done", row["reason"]
    assert row["expected"] and row["ok"], row
    ratio = row["tied_over_reachable"]
    assert isinstance(ratio, float) and ratio >= MIN_TIED_OVER_REACHABLE
    assert row["double_ties"] == 0 and row["false_ties"] == 0
    clear = row["min_clearance_m"]
    assert isinstance(clear, float) and clear >= row["configured_clearance_m"]  # type: ignore[operator]


def test_an_inclined_cage_is_docked_faced_and_tied() -> None:
    row = run_site(SITES["inclined_30"], seed=5)
    _assert_done_and_scored(row)
    assert int(row["reachable"]) >= 12  # type: ignore[call-overload]
    # Docked level at the survey height to the stand-off, in truth too.
    for d in row["docking"]:  # type: ignore[attr-defined]
        assert abs(d["true_heading_err_deg"]) < 0.5
        assert d["true_distance_m"] == pytest.approx(1.0, abs=0.015)
    # What the planner cannot tie (the views' lowest rows) is reported, not dropped.
    assert int(row["skipped"]) > 0  # type: ignore[call-overload]


def test_an_inclined_cage_out_of_reach_fails_before_its_first_tie(tmp_path: Path) -> None:
    text = SITES["inclined_30"].read_text().replace('unreachable = "skip"', "")
    site = tmp_path / "inclined_30_fail.toml"
    site.write_text(text)
    row = run_site(site, seed=5)
    assert row["state"] == "failed" and row["tied"] == 0
    reason = str(row["reason"])
    assert reason.startswith("out_of_reach: zone 0:") and "cannot be tied" in reason
    assert "nothing tied in this zone" in reason


def test_a_layer_no_survey_pose_faces_fails_in_docking_with_the_reason() -> None:
    row = run_site(SITES["inclined_60"], seed=6)
    assert row["state"] == "failed" and row["expected"] and row["ok"]
    reason = str(row["reason"])
    assert "docking: the layer is inclined" in reason and "no survey pose faces it" in reason
    assert row["tied"] == 0 and row["docking"] == []


def test_a_column_is_docked_to_its_axis() -> None:
    row = run_site(SITES["column"], seed=7)
    _assert_done_and_scored(row)
    (d,) = row["docking"]  # type: ignore[misc]
    assert abs(d["true_heading_err_deg"]) < 0.6
    assert d["true_distance_m"] == pytest.approx(1.0, abs=0.015)


def test_worst_is_the_worst_over_the_sites() -> None:
    base = {
        "state": "done",
        "ok": True,
        "expected": True,
        "double_ties": 0,
        "false_ties": 0,
        "docking": [],
        "ties_per_hour": 900.0,
    }
    rows = [
        {**base, "tied_over_reachable": 1.0, "min_clearance_m": 0.12},
        {**base, "tied_over_reachable": 0.95, "min_clearance_m": 0.04, "ok": False},
        {**base, "state": "failed", "tied_over_reachable": None, "min_clearance_m": None},
    ]
    w = worst_of(rows)
    assert w["tied_over_reachable"] == 0.95 and w["min_clearance_m"] == 0.04
    assert not w["all_ok"] and w["done"] == 2 and w["failed_as_expected"] == 1


def test_demo_runs_on_a_site_file(tmp_path: Path) -> None:
    from cell.demo import run_demo

    out, summary = run_demo(
        tmp_path, seed=3, half_resolution=True, show_progress=False, site=SITES["column"]
    )
    assert summary["site"] == "column"
    assert summary["job"]["state"] == "done", summary["job"].get("reason")
    assert summary["job"]["spec"]["zones"] == 1  # the site's job
    assert json.loads((out / "summary.json").read_text())["site"] == "column"


def test_the_seam_covers_enough_columns_for_the_grid() -> None:
    assert seam_overlap_m(None) == SEAM_OVERLAP_M
    # The usual grid keeps the seam it always had.
    assert seam_overlap_m(GridSeen(0.15, 4)) == SEAM_OVERLAP_M
    # A wider grid: a column and a quarter; with two rows in view, two columns' worth.
    assert seam_overlap_m(GridSeen(0.2, 3)) == pytest.approx(0.25)
    assert seam_overlap_m(GridSeen(0.2, 2)) == pytest.approx(0.45)
    # Crossings of a 0.2 m grid, seen from a camera looking along base +x.
    ys, zs = np.meshgrid([-0.2, 0.0, 0.2, 0.4], [0.5, 0.7], indexing="ij")
    p_b = np.stack([np.full(ys.size, 1.0), ys.ravel(), zs.ravel()], axis=1)
    b_T_c = np.array([[0, 0, 1, 0.3], [-1, 0, 0, 0], [0, -1, 0, 0.8], [0, 0, 0, 1.0]])
    p_c = (p_b - b_T_c[:3, 3]) @ b_T_c[:3, :3]
    g = grid_seen(p_c, b_T_c)
    assert g is not None and g.spacing_m == pytest.approx(0.2) and g.rows == 2
    assert grid_seen(p_c[:2], b_T_c) is None  # one column
    # A view 0.3 m up the layer holds one row of a 0.2 m grid wherever it is, not two.
    g1 = grid_seen(p_c, b_T_c, view_height_m=0.3)
    assert g1 is not None and g1.rows == 1
    assert seam_overlap_m(g1) == pytest.approx((3 - 1 + 1.25) * 0.2)


def test_the_stand_off_is_level_at_the_survey_height() -> None:
    vertical = DockingEstimate(True, None, 0.0, 1.0, 0.0, normal_base=np.array([-1.0, 0, 0]))
    assert level_distance_m(vertical.normal_base, vertical.distance_m, 0.72) == pytest.approx(1.0)
    t = math.radians(30.0)
    n = np.array([-math.cos(t), 0.0, math.sin(t)])
    # A plane 1.0 m from the base origin along its normal, seen 0.72 m up.
    est = DockingEstimate(True, None, 0.0, 1.0, 0.0, normal_base=n)
    s = level_distance_m(est.normal_base, est.distance_m, 0.72)
    p = np.array([s, 0.0, 0.72])
    assert float(n @ p) + 1.0 == pytest.approx(0.0, abs=1e-12)  # on the plane


def test_the_tilted_survey_faces_the_layer_and_the_level_one_is_unchanged() -> None:
    cell = build_cell(config_from_dict({}))
    sv = cell.config.survey
    q0 = survey_q(cell.robot, cell.ik, cell.standoff_m, sv.height_m, sv.tcp_distance_m, 0.0)
    np.testing.assert_allclose(q0, cell.q_survey, atol=1e-9)
    t = math.radians(30.0)
    q = survey_q(cell.robot, cell.ik, cell.standoff_m, sv.height_m, sv.tcp_distance_m, t)
    T = cell.robot.base_T_tcp(q)
    np.testing.assert_allclose(T[:3, 2], [math.cos(t), 0.0, -math.sin(t)], atol=1e-6)
    n = np.array([-math.cos(t), 0.0, math.sin(t)])
    np.testing.assert_allclose(
        T[:3, 3], np.array([cell.standoff_m, 0.0, sv.height_m]) + sv.tcp_distance_m * n, atol=1e-5
    )


COARSE_GRID = """
name = "coarse"
[cage]
height_m = 1.49
distance_m = 1.37
centre_height_m = 0.82
layer_gap_m = 0.19
[cage.front]
d_horizontal_m = 0.012
d_vertical_m = 0.02
spacing_horizontal_m = [0.245]
spacing_vertical_m = [0.239]
[surroundings]
wall_gap_m = 0.69
[job]
zones = {zones}
"""


def test_a_grid_too_coarse_for_the_seams_fails_before_tying(tmp_path: Path) -> None:
    # 240 mm both ways seen from 0.6 m: one row in view after docking (SC-RANSAC's
    # keypoints are collinear: the layer's plane docks), too few crossings for a seam.
    two = tmp_path / "coarse2.toml"
    two.write_text(COARSE_GRID.format(zones=2))
    row = run_site(two, seed=4010)
    assert row["state"] == "failed" and row["tied"] == 0
    assert str(row["reason"]).startswith("seam_unworkable: ")
    assert all(d["ok"] for d in row["docking"])  # type: ignore[attr-defined]
    # One zone has no seam: it is tied.
    one = tmp_path / "coarse1.toml"
    one.write_text(COARSE_GRID.format(zones=1))
    _assert_done_and_scored(run_site(one, seed=4010))


def test_the_carried_cage_is_read_level_at_the_survey_height() -> None:
    from motion.collision import CagePlane

    def carried(plane: CagePlane, height_m: float) -> float:
        # As the docking reads the cage carried from the zone before.
        return level_distance_m(plane.normal, plane.origin_distance_m, height_m)

    vertical = CagePlane(np.array([1.02, 0.3, 0.5]), np.array([-1.0, 0.0, 0.0]))
    assert carried(vertical, 0.72) == pytest.approx(1.02)
    t = math.radians(30.0)
    n = np.array([-math.cos(t), 0.0, math.sin(t)])
    inclined = CagePlane(
        np.array([1.0, 0.0, 0.72]) - 0.1 * np.array([math.sin(t), 0, math.cos(t)]), n
    )
    assert carried(inclined, 0.72) == pytest.approx(1.0)


def test_a_crossing_the_image_border_cuts_is_not_tied() -> None:
    from cell.jobs.tie import MIN_IN_IMAGE, in_image_fraction

    assert in_image_fraction((100, 100, 120, 120), 640, 576) == 1.0
    # At a corner, half the box out on each axis: a quarter in view.
    assert in_image_fraction((-60, -60, 120, 120), 640, 576) == pytest.approx(0.25)
    assert in_image_fraction((580, 500, 120, 120), 640, 576) < MIN_IN_IMAGE
    assert in_image_fraction((560, 200, 120, 120), 640, 576) > MIN_IN_IMAGE
    assert in_image_fraction((0, 0, 0, 10), 640, 576) == 0.0


CORNER_PHANTOMS = """
name = "corner_phantoms"
[cage]
height_m = 1.21
distance_m = 1.31
centre_height_m = 0.71
layer_gap_m = 0.15
[cage.front]
d_horizontal_m = 0.02
d_vertical_m = 0.025
spacing_horizontal_m = [0.205]
spacing_vertical_m = [0.1, 0.2]
[cage.ribs]
height_frac = 0.07
[surroundings]
clutter = 1
wall_gap_m = 0.68
[surroundings.lighting]
key_intensity = 0.82
ambient = 0.12
[camera]
model = "tof_640x576"
[job]
zones = 2
unreachable = "skip"
"""


def test_crossings_cut_at_the_image_corner_do_not_fail_the_seam(tmp_path: Path) -> None:
    # Zone 1's image corners showed crossings placed 7-9 cm inside the image, in zone 0's
    # band: nobody tied them and the job's own check failed it (zone_untied).
    site = tmp_path / "corner.toml"
    site.write_text(CORNER_PHANTOMS)
    _assert_done_and_scored(run_site(site, seed=6013))
