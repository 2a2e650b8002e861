"""The cell config: no file is the simulated cell; a bad file names key, value and expectation."""

from pathlib import Path

import numpy as np
import pytest

from cell.config import CellConfig, config_from_dict, load_config
from rebar_common.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "cell.example.toml"


def test_no_file_is_the_fully_simulated_loopback_cell():
    cfg = load_config(None)
    assert cfg.is_fully_simulated
    assert all(ep.startswith("tcp/127.0.0.1") for ep in cfg.zenoh.listen)
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.camera.camera_intrinsics().shape == (720, 1280)


def test_example_config_documents_every_key_and_loads():
    cfg = load_config(EXAMPLE)
    text = EXAMPLE.read_text()

    def keys(model, prefix=""):
        for name in type(model).model_fields:
            value = getattr(model, name)
            yield prefix + name
            if hasattr(type(value), "model_fields"):
                yield from keys(value, prefix + name + ".")

    for key in keys(CellConfig()):
        assert key.split(".")[-1] in text, f"{key} is not documented in {EXAMPLE.name}"
    assert cfg.cell_id


def test_toml_values_override_defaults(tmp_path):
    p = tmp_path / "cell.toml"
    p.write_text(
        'cell_id = "bay3"\n[camera]\nmount = "base"\n[drivers.arm]\ntype = "ur_rtde"\nparams = { host = "192.0.2.10" }\n'
    )
    cfg = load_config(p)
    assert cfg.cell_id == "bay3" and cfg.camera.mount == "base"
    assert cfg.drivers.arm.type == "ur_rtde" and cfg.drivers.arm.params["host"] == "192.0.2.10"
    assert not cfg.is_fully_simulated


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"camera": {"mount": "hand"}}, "camera.mount = 'hand'"),
        ({"camera": {"preset": "zed"}}, "unknown camera preset 'zed'"),
        ({"cell_id": "bad id!"}, "cell_id = 'bad id!'"),
        ({"robot": {"tcp_offset_m": -0.1}}, "robot.tcp_offset_m = -0.1"),
        ({"zenoh": {"listen": ["127.0.0.1:7447"]}}, "is not like 'tcp/127.0.0.1:7447'"),
        ({"perception": {"mask_block_px": 20}}, "must be odd"),
        (
            {"camera": {"mount_T_cam": np.diag([1.0, 1.0, 2.0, 1.0]).tolist()}},
            "not a proper rotation",
        ),
        ({"camera": {"mount_T_cam": [[1, 0, 0]]}}, "4x4"),
        ({"robotz": {}}, "robotz = {}: unknown key"),
        ({"sim": {"time_scale": -1}}, "sim.time_scale = -1"),
    ],
)
def test_bad_values_name_key_value_and_expectation(data, needle):
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert needle in str(err.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    p = tmp_path / "bad.toml"
    p.write_text("cell_id = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    p.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(p)


def test_survey_pose_and_standoff_come_from_the_config_with_todays_defaults():
    from cell.assembly import DEFAULT_STANDOFF_M, survey_q

    cfg = CellConfig()
    assert cfg.docking.standoff_m == DEFAULT_STANDOFF_M == 1.0
    assert cfg.survey.tcp_distance_m == 0.40 and cfg.survey.height_m == 0.72
    assert cfg.survey.q_rad is None
    from motion.ik import IKSolver
    from motion.model import RobotModel

    robot = RobotModel.ur("ur10e", tcp_offset_m=0.25)
    ik = IKSolver(robot)
    q = survey_q(robot, ik, 1.0, 0.72)
    # The TCP 0.40 m in front of a layer 1.0 m ahead, 0.72 m up.
    np.testing.assert_allclose(robot.base_T_tcp(q)[:3, 3], [0.60, 0.0, 0.72], atol=1e-6)


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"docking": {"standoff_m": 0.1}}, "docking.standoff_m = 0.1"),
        ({"survey": {"q_rad": [0.0, 1.0]}}, "expected 6 finite joint angles"),
        ({"survey": {"tcp_distance_m": 0}}, "survey.tcp_distance_m = 0"),
    ],
)
def test_bad_survey_and_docking_values(data, needle):
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert needle in str(err.value)


def test_job_bounds_come_from_the_config():
    cfg = load_config(None)
    assert cfg.jobs.max_queued == 32 and cfg.jobs.keep_finished == 200
    cfg = config_from_dict({"jobs": {"max_queued": 3, "keep_finished": 7}})
    assert (cfg.jobs.max_queued, cfg.jobs.keep_finished) == (3, 7)
    for bad in ({"max_queued": 0}, {"keep_finished": 0}, {"max_queued": "many"}, {"max": 1}):
        with pytest.raises(ConfigError) as ei:
            config_from_dict({"jobs": bad})
        assert "jobs." in str(ei.value)
