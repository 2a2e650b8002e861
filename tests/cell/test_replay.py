"""`rebar-cell replay`: the demo's job.mcap replays to the same intersections."""

import json

import pytest
from typer.testing import CliRunner

from cell.cli import app
from cell.cli.replay import compare
from cell.demo import run_demo

pytestmark = pytest.mark.timeout(120)

KEYS = (
    "frames",
    "intersections_recorded",
    "intersections_matched",
    "max_center_px_delta",
    "max_position_mm_delta",
)


@pytest.fixture(scope="module")
def job_mcap(tmp_path_factory):
    out, _summary = run_demo(tmp_path_factory.mktemp("demo"), seed=3, show_progress=False)
    return out / "job.mcap"


def test_replay_of_the_demo_matches_every_intersection(job_mcap, tmp_path):
    out = tmp_path / "replay.json"
    res = CliRunner().invoke(app, ["replay", str(job_mcap), "--json", str(out)])
    assert res.exit_code == 0, res.output
    rep = json.loads(out.read_text())
    assert all(k in rep for k in KEYS)
    assert rep["frames"] == 2 and rep["intersections_recorded"] > 10
    assert rep["intersections_matched"] == rep["intersections_recorded"]
    assert rep["max_center_px_delta"] <= 1.0 and rep["max_position_mm_delta"] <= 1.0
    # Tolerances below any delta: nothing matches, and the exit code says so.
    res = CliRunner().invoke(app, ["replay", str(job_mcap), "--tol-px", "-1"])
    assert res.exit_code == 1, res.output


def test_the_record_carries_the_frames_minimum_range_and_replay_runs_with_it(
    job_mcap, perceived_min_ranges
):
    """The camera messages do not say the depth's minimum range, and perception sizes the
    bars it looks for in front of the layer by it: the perception record carries it."""
    from cell.cli.replay import recorded_results

    recs = recorded_results(job_mcap, "/perception/result")
    assert recs and all(r["min_range_m"] == pytest.approx(0.28) for r in recs)
    res = CliRunner().invoke(app, ["replay", str(job_mcap)])
    assert res.exit_code == 0, res.output
    assert perceived_min_ranges == [pytest.approx(0.28)] * len(recs)


def test_compare_counts_a_moved_or_lost_intersection():
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0.5], [0, 0, 0, 1.0]]
    moved = [[1.0, 0, 0, 0.003], [0, 1.0, 0, 0], [0, 0, 1.0, 0.5], [0, 0, 0, 1.0]]
    rec = {
        "plane": {"n": [0, 0, -1], "d": 0.5},
        "intersections": [
            {"order": 0, "center_px": [10.0, 10.0], "cam_T_obj": eye},
            {"order": 1, "center_px": [50.0, 10.0], "cam_T_obj": eye},
            {"order": 2, "center_px": [90.0, 10.0], "cam_T_obj": None},
        ],
    }
    now = {
        "plane": {"n": [0, 0, -1], "d": 0.5},
        "intersections": [
            {"order": 0, "center_px": [10.2, 10.0], "cam_T_obj": eye},
            {"order": 1, "center_px": [50.0, 10.0], "cam_T_obj": moved},
        ],
    }
    c = compare(rec, now, tol_px=1.0, tol_mm=1.0)
    assert c["intersections_recorded"] == 3 and c["intersections_matched"] == 1
    assert c["max_position_mm_delta"] == pytest.approx(3.0)
    assert c["plane_angle_deg"] == pytest.approx(0.0)
