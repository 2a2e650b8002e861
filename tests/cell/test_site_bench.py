"""bench site's figures (issue 21): the sim-clock schedule of measured zone durations by
the coordinator's planner, and the count of double ties."""

from __future__ import annotations

import pytest

from cell.site.bench import _toml, zone_layout
from cell.site.figures import count_double_ties, replay_schedule

pytestmark = pytest.mark.timeout(10)

W = 0.85


def test_one_cell_works_every_zone_in_turn_three_cells_a_third_each() -> None:
    layout = zone_layout(12, W)
    dur = {z.key: 80.0 for z in layout}
    ties = {z.key: 20 for z in layout}
    one = replay_schedule(layout, dur, ties, [("a", layout[0].centre_y_m)], 1.5, 4.0)
    assert one["makespan_s"] == pytest.approx(12 * 80.0) and one["ties"] == {"a": 240}
    starts = [("a", layout[0].centre_y_m), ("b", layout[4].centre_y_m), ("c", layout[8].centre_y_m)]
    three = replay_schedule(layout, dur, ties, starts, 1.5, 4.0)
    assert three["makespan_s"] == pytest.approx(4 * 80.0)
    assert three["busy_s"] == {"a": 320.0, "b": 320.0, "c": 320.0}
    # The separation holds at every moment of the schedule.
    zone = {z.key: z for z in layout}
    for p in three["order"]:
        for q in three["order"]:
            if p["cell"] != q["cell"] and p["start_s"] < q["end_s"] and q["start_s"] < p["end_s"]:
                a, b = zone[p["zone"]], zone[q["zone"]]
                assert max(a.y0_m, b.y0_m) - min(a.y1_m, b.y1_m) >= 1.5 - 1e-9


def test_a_killed_cells_zone_comes_free_a_lease_later_and_is_finished_by_another() -> None:
    layout = zone_layout(6, W)
    dur = {z.key: 60.0 for z in layout}
    ties = {z.key: 10 for z in layout}
    starts = [("a", layout[0].centre_y_m), ("b", layout[3].centre_y_m)]
    # b dies 20 s into its second zone, having tied 4 crossings there.
    res = replay_schedule(layout, dur, ties, starts, 0.0, 5.0, kill=("b", 20.0, 4, 1))
    got = {o["zone"]: o["cell"] for o in res["order"]}
    assert len(res["order"]) == 7 and sorted(set(got)) == sorted(z.key for z in layout)
    retaken = [o for o in res["order"] if o["zone"] == layout[4].key]
    assert [o["cell"] for o in retaken] == ["b", "a"]
    assert retaken[1]["start_s"] >= 60.0 + 20.0 + 5.0


def test_double_ties_are_counted_on_true_positions() -> None:
    t = [
        {"truth_site_m": [1.0, 0.0, 1.0]},
        {"truth_site_m": [1.0, 0.15, 1.0]},
        {"truth_site_m": None},
    ]
    assert count_double_ties(t) == 0
    assert count_double_ties([*t, {"truth_site_m": [1.0, 0.01, 1.0]}]) == 1


def test_the_bench_writes_toml_its_configs_load_from(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import tomllib

    data = {
        "a": 1,
        "b": [1.5, 2.0],
        "t": {"x": "y", "u": {"v": True}},
        "rows": [{"k": 1}, {"k": 2}],
    }
    assert tomllib.loads(_toml(data)) == data
