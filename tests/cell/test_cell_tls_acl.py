"""deploy/zenoh/cell-tls-acl.json5 on loopback: only the fleet's certificate may submit.

The site's certificates come from deploy/tls/make-certs.sh (a per-cell bundle for the cell
`tls`, CN cell-tls); the rogue ones from tests/cell/tls_helpers.py. Skipped cleanly
without openssl. tests/cell/test_site_security.py checks the rest of the ACL.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tls_helpers import (
    HAVE_OPENSSL,
    ZENOH_DIR,
    client_config,
    deployed_config,
    make_rogue,
    make_site,
    wait_for,
)

from cell.config import config_from_dict
from cell.service import CellClient, CellService, ServiceError, free_tcp_endpoint

HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}

pytestmark = [
    pytest.mark.skipif(not HAVE_OPENSSL, reason="openssl not installed"),
    pytest.mark.timeout(60),
]


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """SITE_DIR as the admin machine has it, plus OUT/rogue (tests only)."""
    out = tmp_path_factory.mktemp("certs")
    make_site(out / "site")
    make_rogue(out / "rogue", cn="fleet-manager")
    return out


@pytest.fixture
def tls_service(certs: Path, tmp_path: Path) -> Iterator[tuple[CellService, str]]:
    ep = free_tcp_endpoint().replace("tcp/", "tls/")
    zconf = deployed_config(
        "cell-tls-acl.json5", certs / "site" / "cell-tls", "tls", tmp_path / "zenoh.json5"
    )
    cfg = config_from_dict(
        {
            "cell_id": "tls",
            "camera": {"intrinsics": HALF},
            "zenoh": {"config_file": str(zconf), "listen": [ep]},
            "journal_path": str(tmp_path / "journal.sqlite"),
        }
    )
    svc = CellService(cfg).start()
    try:
        yield svc, ep
    finally:
        svc.close()


def _client(certs: Path, ep: str, who: str) -> CellClient:
    if who.startswith("rogue"):  # a rogue leaf with the fleet's CN; trusting which CA
        rogue = certs / "rogue"
        ca = rogue / "rogue-ca.pem" if who == "rogue" else certs / "site" / "ca.pem"
        conf = client_config(rogue, "fleet-manager", [ep], ca=ca)
    else:
        conf = client_config(certs / "site" / who, who, [ep])
    return CellClient("tls", [ep], timeout_s=3.0, zenoh_config=conf)


def test_fleet_certificate_may_submit(certs: Path, tls_service: tuple[CellService, str]) -> None:
    _svc, ep = tls_service
    with _client(certs, ep, "fleet-manager") as c:
        assert c.wait_alive(10.0)
        rec = c.submit({"kind": "tie", "max_count": 1})
        assert rec["state"] == "queued"
        assert c.follow(rec["job_id"], 60.0)["state"] == "done"
        assert c.estop(True)["estop"] and not c.estop(False)["estop"]


@pytest.mark.parametrize(
    "who",
    ["rogue", "rogue-trusting-site", "observer"],
    ids=["other-ca", "other-ca-trusting-site", "site-not-fleet"],
)
def test_other_certificates_cannot_submit(
    certs: Path, tls_service: tuple[CellService, str], who: str
) -> None:
    svc, ep = tls_service
    with _client(certs, ep, who) as c:
        with pytest.raises(ServiceError):
            c.submit({"kind": "tie"})
        with pytest.raises(ServiceError):
            c.estop(False)
        if who != "observer":  # another CA's certificate, even with a fleet CN: no link
            assert not c.alive(1.0)
    assert svc.runner.list() == []
    if who == "observer":  # a site identity still sees the service and may engage the e-stop
        with _client(certs, ep, who) as c:
            assert c.alive(3.0)
            c.session.put("rebar/tls/estop", b"")
            assert wait_for(lambda: svc.runner.estop_engaged, 5.0)


def test_cli_with_the_fleet_zenoh_file(
    certs: Path, tls_service: tuple[CellService, str], tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    from cell.cli import app

    _svc, ep = tls_service
    for who in ("fleet-manager", "observer"):
        text = (ZENOH_DIR / "fleet-tls.json5").read_text()
        text = text.replace("/etc/rebar-fleet/tls", str(certs / "site" / who))
        text = text.replace("fleet-manager", who)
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
