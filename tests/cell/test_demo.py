"""`rebar-cell demo` runs end to end and writes its report."""

import json

from typer.testing import CliRunner

from cell.cli import app


def test_demo_writes_overlay_and_summary(tmp_path):
    res = CliRunner().invoke(app, ["demo", "--out-dir", str(tmp_path), "--seed", "3"])
    assert res.exit_code == 0, res.output
    (run,) = list(tmp_path.iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frame"]["intersections_in_view"] > 5
    assert len(summary["intersections"]) == summary["frame"]["intersections_in_view"]
    assert (run / "overlay.png").stat().st_size > 10_000
    assert (run / "depth.png").is_file() and (run / "ground_truth.png").is_file()
    per = summary["perception"]
    assert per["vs_ground_truth"]["layer_ok"]
    assert per["vs_ground_truth"]["tp"] >= 5 and per["vs_ground_truth"]["fp"] == 0
    assert [i["order"] for i in per["intersections"]] == list(range(len(per["intersections"])))


def test_bench_sim_writes_json(tmp_path):
    out = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "sim", "--frames", "2", "--json", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["render_ms_median"] > 0 and data["image"] == {"height": 720, "width": 1280}
