"""deploy/: the zenoh configs load, the unit and the udev rules say what the docs say."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from cell.config import load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.mark.parametrize("name", ["cell-peer.json5", "cell-client.json5", "cell-tls-acl.json5"])
def test_zenoh_configs_load(name: str) -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
    assert "multicast" in conf.get_json("scouting")


def test_fleet_client_config_loads() -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "fleet-tls.json5"))
    assert conf.get_json("transport/link/tls/enable_mtls") == "true"


def test_tls_acl_config_denies_by_default_and_requires_mtls() -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "cell-tls-acl.json5"))
    assert '"deny"' in conf.get_json("access_control/default_permission")
    assert conf.get_json("transport/link/tls/enable_mtls") == "true"


def test_systemd_unit_restarts_and_runs_as_a_service_user() -> None:
    text = (DEPLOY / "rebar-cell.service").read_text()
    for line in ("Restart=on-failure", "User=rebar", "ExecStart=", "rebar-cell serve --config"):
        assert line in text


def test_udev_rules_name_the_serial_devices() -> None:
    text = (DEPLOY / "99-rebar-cell.rules").read_text()
    assert 'SYMLINK+="rebar-base"' in text and 'SYMLINK+="rebar-tool"' in text


def test_example_cell_config_loads() -> None:
    cfg = load_config(DEPLOY / "cell.example.toml")
    assert cfg.is_fully_simulated
