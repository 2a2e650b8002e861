"""deploy/zenoh/cell-tls-acl.json5 on loopback: only the fleet's certificate may submit.

Certificates come from deploy/tls/make-certs.sh (openssl); skipped cleanly without openssl.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cell.config import config_from_dict
from cell.service import CellClient, CellService, ServiceError, free_tcp_endpoint

REPO = Path(__file__).resolve().parents[2]
HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(
        ["bash", str(REPO / "deploy" / "tls" / "make-certs.sh"), str(out), "localhost"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return out


@pytest.fixture
def tls_service(certs: Path, tmp_path: Path) -> Iterator[tuple[CellService, str]]:
    ep = free_tcp_endpoint().replace("tcp/", "tls/")
    text = (REPO / "deploy" / "zenoh" / "cell-tls-acl.json5").read_text()
    text = text.replace("/etc/rebar-cell/tls", str(certs))
    (tmp_path / "zenoh.json5").write_text(text)
    cfg = config_from_dict(
        {
            "cell_id": "tls",
            "camera": {"intrinsics": HALF},
            "zenoh": {"config_file": str(tmp_path / "zenoh.json5"), "listen": [ep]},
            "journal_path": str(tmp_path / "journal.sqlite"),
        }
    )
    svc = CellService(cfg).start()
    try:
        yield svc, ep
    finally:
        svc.close()


def _client(certs: Path, ep: str, name: str, ca: str = "ca") -> CellClient:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5(
        "transport/link/tls",
        json.dumps(
            {
                "root_ca_certificate": str(certs / f"{ca}.pem"),
                "connect_certificate": str(certs / f"{name}.pem"),
                "connect_private_key": str(certs / f"{name}-key.pem"),
                "enable_mtls": True,
            }
        ),
    )
    return CellClient("tls", [ep], timeout_s=3.0, zenoh_config=c)


def test_fleet_certificate_may_submit(certs: Path, tls_service: tuple[CellService, str]) -> None:
    _svc, ep = tls_service
    with _client(certs, ep, "fleet-manager") as c:
        assert c.wait_alive(10.0)
        rec = c.submit({"kind": "tie", "max_count": 1})
        assert rec["state"] == "queued"
        assert c.follow(rec["job_id"], 60.0)["state"] == "done"
        assert c.estop(True)["estop"] and not c.estop(False)["estop"]


@pytest.mark.parametrize(
    "name, ca",
    [("rogue", "rogue-ca"), ("rogue", "ca"), ("observer", "ca")],
    ids=["other-ca", "other-ca-trusting-site", "site-not-fleet"],
)
def test_other_certificates_cannot_submit(
    certs: Path, tls_service: tuple[CellService, str], name: str, ca: str
) -> None:
    svc, ep = tls_service
    with _client(certs, ep, name, ca) as c:
        with pytest.raises(ServiceError):
            c.submit({"kind": "tie"})
        with pytest.raises(ServiceError):
            c.estop(False)
    assert svc.runner.list() == []
    if name == "observer":  # a site identity still sees the service and may engage the e-stop
        with _client(certs, ep, name, ca) as c:
            assert c.alive(3.0)
            c.session.put("rebar/tls/estop", b"")
            for _ in range(100):
                if svc.runner.estop_engaged:
                    break
                import time

                time.sleep(0.02)
            assert svc.runner.estop_engaged


def test_cli_with_the_fleet_zenoh_file(
    certs: Path, tls_service: tuple[CellService, str], tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    from cell.cli import app

    _svc, ep = tls_service
    for who in ("fleet-manager", "observer"):
        text = (REPO / "deploy" / "zenoh" / "fleet-tls.json5").read_text()
        text = text.replace("/etc/rebar-cell/tls", str(certs)).replace("fleet-manager", who)
        (tmp_path / f"{who}.json5").write_text(text)
        (tmp_path / f"{who}.toml").write_text(
            f'cell_id = "tls"\n[zenoh]\nconfig_file = "{tmp_path / (who + ".json5")}"\n'
        )
        args = ["--config", str(tmp_path / f"{who}.toml"), "--connect", ep]
        res = CliRunner().invoke(app, ["submit", "tie", "--max-count", "1", *args])
        if who == "fleet-manager":
            assert res.exit_code == 0, res.output
        else:
            assert res.exit_code != 0
