"""The bench commands run the real pipeline end to end and write the documented JSON."""

import json

from typer.testing import CliRunner

from cell.cli import app


def test_bench_detect_json_layout(tmp_path):
    out = tmp_path / "d.json"
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "detect",
            "--preset",
            "viewpoint",
            "--frames",
            "1",
            "--detector",
            "grid",
            "--json",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    g = d["detectors"]["grid"]
    for key in (
        "precision",
        "recall",
        "center_err_px_mean",
        "center_err_px_p95",
        "front_layer_correct_rate",
        "s_order_correct_rate",
        "ms_per_frame_median",
    ):
        assert key in g
    assert g["precision"] > 0.9 and g["recall"] > 0.9


def test_bench_docking_json_layout(tmp_path):
    out = tmp_path / "k.json"
    res = CliRunner().invoke(
        app, ["bench", "docking", "--preset", "viewpoint", "--frames", "1", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["success_criterion"] == {"angle_deg": 5.0, "distance_mm": 30.0}
    methods = d["presets"]["viewpoint"]
    assert set(methods) == {"sc_ransac", "ransac", "mlesac", "magsac_pp", "lo_ransac", "napsac"}
    assert methods["sc_ransac"]["success_rate"] == 1.0
    assert d["sc_ransac_same_selection_rate"] == 1.0
    assert d["sc_ransac_speedup_vs_reference"] > 1.0


def test_bench_detect_rejects_bad_options(tmp_path):
    res = CliRunner().invoke(app, ["bench", "detect", "--detector", "yolo", "--frames", "1"])
    assert res.exit_code != 0


def test_bench_detect_on_a_bop_source_matches_the_sim_bench(tmp_path):
    """`--source` benches a BOP dataset with ground truth through `perception.sources`;
    on the frames `rebar-cell dataset` rendered it scores like the sim bench."""
    from drivers.sim.dataset import generate_dataset

    generate_dataset("viewpoint", 1, 3, tmp_path / "ds")
    out = tmp_path / "d.json"
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "detect",
            "--source",
            str(tmp_path / "ds"),
            "--detector",
            "grid",
            "--json",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["source"] == str(tmp_path / "ds") and d["preset"] is None
    g = d["detectors"]["grid"]
    assert g["frames"] == d["frames"] > 0
    assert g["precision"] > 0.9 and g["recall"] > 0.9
    assert all(k.startswith("scene") for k in d["groups"])
    # A scene the dataset does not have is refused.
    res = CliRunner().invoke(
        app, ["bench", "detect", "--source", str(tmp_path / "ds" / "test"), "--scene", "99"]
    )
    assert res.exit_code != 0
