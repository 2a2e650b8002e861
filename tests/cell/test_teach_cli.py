"""`rebar-cell teach`: a reference model from K posed views of a simulated BOP dataset."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cell.cli import app
from perception.pose import ReferenceModel
from rebar_common.errors import DatasetError, InputError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from drivers.sim.dataset import generate_dataset

    out = tmp_path_factory.mktemp("bop") / "tt"
    generate_dataset("turntable", 3, 4, out)
    return out


def test_teach_writes_the_ply_and_card(dataset, tmp_path):
    out = tmp_path / "models" / "crossing.ply"
    res = CliRunner().invoke(
        app,
        ["teach", "--dataset", str(dataset), "--views", "2", "--out", str(out), "--symmetries"],
    )
    assert res.exit_code == 0, res.output
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["format"] == "rebar-cell reference model" and card["ply"] == "crossing.ply"
    assert len(card["views"]) == 2 and card["name"] == "intersection"
    assert len(card["symmetries"]) == 4  # the crossing's discrete symmetries, given
    assert card["support_normal_obj"][2] > 0.99  # the board normal: object +z
    model = ReferenceModel.load(out)
    assert len(model.points_m) == card["n_points"] > 500
    # A 12 mm crossing cropped to +-36 mm: the taught extent is close to it.
    np.testing.assert_allclose(model.extent_m[:2], [0.072, 0.072], atol=0.008)


def test_teach_bad_input_is_a_typed_error(dataset, tmp_path):
    runner = CliRunner()
    out = str(tmp_path / "m.ply")
    res = runner.invoke(app, ["teach", "--dataset", str(dataset), "--views", "9", "--out", out])
    assert isinstance(res.exception, InputError) and "only 3 usable views" in str(res.exception)
    res = runner.invoke(
        app, ["teach", "--dataset", str(dataset), "--views", "1", "--obj-id", "7", "--out", out]
    )
    assert isinstance(res.exception, DatasetError) and "obj_id=7" in str(res.exception)
    res = runner.invoke(
        app, ["teach", "--dataset", str(tmp_path / "none"), "--views", "1", "--out", out]
    )
    assert isinstance(res.exception, DatasetError)
    res = runner.invoke(
        app, ["teach", "--dataset", str(dataset), "--views", "1", "--out", str(tmp_path / "m")]
    )
    assert isinstance(res.exception, InputError) and ".ply" in str(res.exception)


def test_bench_pose_reference_mode_json_layout(tmp_path):
    out = tmp_path / "ref.json"
    res = CliRunner().invoke(
        app,
        [
            "bench", "pose", "--preset", "turntable", "--mode", "reference", "--refs", "1,2",
            "--frames", "3", "--scale", "0.5", "--json", str(out),
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert (r["mode"], r["refs"], r["frames"]) == ("reference", [1, 2], 3)
    entry = r["objects"]["intersection"]
    assert set(entry["reference"]) == {"1", "2"} and entry["adds_metric"] == "ADD-S"
    keys = {
        "add_mean_m", "adds_mean_m", "add_01d_pct", "adds_01d_pct", "auc_adds",
        "ms_median", "hypotheses", "flips",
    }  # fmt: skip
    assert set(entry["fuzzy"]) == keys
    for k in ("1", "2"):
        e = entry["reference"][k]
        assert set(e) == keys
        assert 0.0 <= e["auc_adds"] <= e["adds_01d_pct"] <= 100.0
        assert e["ms_median"] > 0.0
    assert "full" not in entry


def test_auc_and_reference_camera_spread():
    from cell.bench.pose import auc_percent, reference_cameras, van_der_corput

    assert auc_percent([0.0, 0.0], 1.0) == pytest.approx(100.0)
    assert auc_percent([1.0], 1.0) == 0.0
    assert auc_percent([0.05], 1.0) == pytest.approx(50.0, abs=1.0)
    np.testing.assert_allclose(van_der_corput(4), [0.0, 0.5, 0.25, 0.75])
    cams = reference_cameras(4, np.random.default_rng(0))
    az = [np.arctan2(T[1, 3], T[0, 3]) for T, _ in cams]
    steps = np.sort(np.mod(np.diff(np.sort(az)), 2 * np.pi))
    np.testing.assert_allclose(steps, np.pi / 2, atol=1e-6)
