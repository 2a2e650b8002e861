"""`bench cycle` (issue 19): a seeded cage job in the sim, figures from the sim clock."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from cell.cli import app

pytestmark = pytest.mark.timeout(120)


def test_bench_cycle_one_zone_reports_sane_sim_clock_figures(tmp_path) -> None:
    out = tmp_path / "cycle.json"
    res = CliRunner().invoke(
        app,
        ["bench", "cycle", "--zones", "1", "--seed", "3", "--half-resolution", "--json", str(out)],
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["state"] == "done" and d["tied"] == d["total"] > 0
    tph, tie, zone = d["ties_per_hour"], d["seconds_per_tie"], d["seconds_per_zone"]
    assert set(tie) == {"transit", "approach", "tool", "retract", "sum"}
    assert {"docking", "perception", "planning", "tying", "base_shift"} <= set(zone)
    # The tool cycles for its configured time on the sim clock.
    assert tie["tool"] == pytest.approx(d["tool_cycle_s"], abs=0.01)
    # Sim-clock figures, consistent with each other: the zone's tying state holds its ties.
    assert zone["tying"] >= d["tied"] * tie["sum"] - 1e-6
    assert tph["in_zone"] == pytest.approx(3600 * d["tied"] / zone["tying"])
    assert tph["end_to_end"] == pytest.approx(3600 * d["tied"] / d["job_sim_s"])
    assert 0 < tph["end_to_end"] <= tph["in_zone"]
    assert d["limits_violations"] == 0 and d["trajectories_sent"] > 0
    assert 0.0 < d["min_clearance_m"] < 1.0
    assert d["planning_cpu_ms"]["per_zone_max"] > 0
    assert not d["zone_width_given"] and d["zone_width_m"] > 0.45
