"""Least-privilege site security (issue 18, items 6 and 7), on loopback.

- deploy/zenoh/cell-tls-acl.json5 (the cell as a TLS peer): no remote identity can put on
  the cell's state/events, declare its `alive` token or stand in for its API; observers
  watch and engage the e-stop only.
- deploy/zenoh/router-tls-acl.json5 (the site-router topology): a cell's certificate
  (CN cell-<id>) puts only under its own rebar/<id>/**.
- deploy/tls/make-certs.sh: one certificate per cell; a robot's bundle holds only the CA
  certificate and that robot's certificate and key; deploy/README.md installs only that.

Spoofed messages carry a sentinel payload; a test waits for them with a threading.Event,
after a positive control (the genuine publication reached the same subscriber) and, where
the spoofer may also send something allowed, after that later message arrived (zenoh keeps
a link's order), so that none of these tests can pass vacuously.
"""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tls_helpers import (
    HAVE_OPENSSL,
    MAKE_CERTS,
    REPO,
    ZENOH_DIR,
    Watch,
    client_config,
    deployed_config,
    linked,
    make_certs,
    make_site,
    router_config,
    wait_for,
)

from cell.config import config_from_dict
from cell.service import CellClient, CellService, ServiceError, free_tcp_endpoint

HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}
SENTINEL = b"SPOOFED-7f3c9a"

pytestmark = [
    pytest.mark.skipif(not HAVE_OPENSSL, reason="openssl not installed"),
    pytest.mark.timeout(60),
]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_site(
        tmp_path_factory.mktemp("site") / "site",
        cells=("tls", "b", "a"),
        clients=("fleet-manager", "observer"),
        router=True,
    )


def _state(key: str, raw: bytes, *, estop: bool | None = None) -> bool:
    """A genuine state publication of the cell (optionally with the e-stop engaged)."""
    if not key.endswith("/state"):
        return False
    try:
        body = json.loads(raw)
    except ValueError:
        return False
    return isinstance(body, dict) and (estop is None or body.get("estop") is estop)


def _service(cell_id: str, zconf: Path, tmp: Path, **zenoh_cfg: Any) -> CellService:
    cfg = config_from_dict(
        {
            "cell_id": cell_id,
            "camera": {"intrinsics": HALF},
            "zenoh": {"config_file": str(zconf), **zenoh_cfg},
            "journal_path": str(tmp / f"journal-{cell_id}.sqlite"),
        }
    )
    return CellService(cfg, state_period_s=0.05).start()


@pytest.fixture
def peer_cell(site: Path, tmp_path: Path) -> Iterator[tuple[CellService, str]]:
    """The cell `tls` as a TLS peer with deploy/zenoh/cell-tls-acl.json5."""
    ep = free_tcp_endpoint().replace("tcp/", "tls/")
    zconf = deployed_config("cell-tls-acl.json5", site / "cell-tls", "tls", tmp_path / "z.json5")
    svc = _service("tls", zconf, tmp_path, listen=[ep])
    try:
        yield svc, ep
    finally:
        svc.close()


def _session(site: Path, who: str, ep: str, mode: str = "client") -> zenoh.Session:
    return zenoh.open(client_config(site / who, who, [ep], mode=mode))


# -- the cell as a peer: cell-tls-acl.json5 -------------------------------------------------


@pytest.mark.parametrize("spoofer", ["observer", "cell-b"])
def test_remote_puts_on_state_and_events_never_reach_the_fleet(
    site: Path, peer_cell: tuple[CellService, str], spoofer: str
) -> None:
    svc, ep = peer_cell
    fleet = _session(site, "fleet-manager", ep)
    spoof = _session(site, spoofer, ep)
    try:
        watch = Watch(SENTINEL, _state)
        engaged = Watch(SENTINEL, lambda k, r: _state(k, r, estop=True))
        subs = [
            fleet.declare_subscriber("rebar/tls/state", watch),
            fleet.declare_subscriber("rebar/tls/events/**", watch),
            fleet.declare_subscriber("rebar/tls/state", engaged),
        ]
        # positive control: the cell's own state reaches the fleet's subscriber
        assert watch.genuine.wait(10.0), watch.seen
        assert wait_for(lambda: linked(spoof), 5.0)  # the spoofer's link is up (site CA)
        spoof.put("rebar/tls/state", SENTINEL)
        spoof.put("rebar/tls/events/jobs/spoof", SENTINEL)
        if spoofer == "observer":
            # An allowed put after the spoofs on the same link: once the cell has engaged
            # and the fleet has seen a state with the e-stop engaged, a relayed spoof would
            # have arrived before it.
            spoof.put("rebar/tls/estop", b"")
            assert wait_for(lambda: svc.runner.estop_engaged, 10.0)
            assert engaged.genuine.wait(10.0)
        else:
            # another cell's certificate is in no subject: nothing of it is allowed, so
            # only a bounded wait, after which the genuine state still flows
            assert not watch.sentinel.wait(2.0), watch.seen
            watch.genuine.clear()
            assert watch.genuine.wait(10.0)
        assert not watch.sentinel.is_set(), watch.seen
        del subs
    finally:
        spoof.close()
        fleet.close()


def test_observer_cannot_submit_or_release_but_can_engage(
    site: Path, peer_cell: tuple[CellService, str]
) -> None:
    svc, ep = peer_cell
    conf = client_config(site / "observer", "observer", [ep])
    with CellClient("tls", [ep], timeout_s=2.0, zenoh_config=conf) as obs:
        assert obs.wait_alive(10.0)  # it sees the cell
        with pytest.raises(ServiceError):
            obs.submit({"kind": "tie", "max_count": 1})
        with pytest.raises(ServiceError):
            obs.request("api/state")  # no API at all, not even reads
        obs.session.put("rebar/tls/estop", b"")  # the fast path engages
        assert wait_for(lambda: svc.runner.estop_engaged, 10.0)
        with pytest.raises(ServiceError):
            obs.estop(False)
        assert svc.runner.estop_engaged
    assert svc.runner.list() == []
    fconf = client_config(site / "fleet-manager", "fleet-manager", [ep])
    with CellClient("tls", [ep], timeout_s=5.0, zenoh_config=fconf) as fleet:
        assert not fleet.estop(False)["estop"]  # the fleet may release
        assert fleet.submit({"kind": "tie", "max_count": 1})["state"] == "queued"


def test_remotes_cannot_stand_in_for_the_cell(
    site: Path, peer_cell: tuple[CellService, str]
) -> None:
    """An observer's queryable on api/** and its liveliness token never reach the fleet."""
    svc, ep = peer_cell
    obs = _session(site, "observer", ep)
    fleet = _session(site, "fleet-manager", ep)
    try:
        assert wait_for(lambda: linked(obs) and linked(fleet), 5.0)
        fake = obs.declare_queryable("rebar/tls/api/**", lambda q: q.reply(q.key_expr, SENTINEL))
        token = obs.liveliness().declare_token("rebar/ghost/alive")
        # ordering marker: the declarations went before this put on the same link
        obs.put("rebar/tls/estop", b"")
        assert wait_for(lambda: svc.runner.estop_engaged, 10.0)
        replies = [
            (r.ok or r.err).payload.to_bytes()  # type: ignore[union-attr]
            for r in fleet.get(
                "rebar/tls/api/jobs",
                timeout=3.0,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        ]
        assert replies and all(SENTINEL not in r for r in replies), replies
        assert json.loads(replies[0])["jobs"] == []  # positive control: the genuine reply
        alive = fleet.liveliness().get("rebar/*/alive", timeout=3.0)
        keys = {str(r.ok.key_expr) for r in alive if r.ok is not None}
        assert keys == {"rebar/tls/alive"}, keys
        del fake, token
    finally:
        obs.close()
        fleet.close()


# -- the site-router topology: router-tls-acl.json5 -----------------------------------------


def test_router_confines_each_cell_to_its_own_keys(site: Path, tmp_path: Path) -> None:
    ep = free_tcp_endpoint().replace("tcp/", "tls/")
    router = zenoh.open(_router_conf(site, tmp_path, ep))
    zconf = deployed_config("cell-router-tls.json5", site / "cell-a", "a", tmp_path / "a.json5")
    svc = _service("a", zconf, tmp_path, mode="client", connect=[ep])
    fleet = _session(site, "fleet-manager", ep)
    cell_b = _session(site, "cell-b", ep)
    try:
        watch = Watch(SENTINEL, _state)
        own_b = Watch(SENTINEL, lambda k, r: r == b"B-OWN")
        subs = [
            fleet.declare_subscriber("rebar/a/state", watch),
            fleet.declare_subscriber("rebar/a/events/**", watch),
            fleet.declare_subscriber("rebar/b/state", own_b),
        ]
        assert watch.genuine.wait(10.0), watch.seen  # cell a's state reaches the fleet
        assert wait_for(lambda: linked(cell_b), 5.0)
        cell_b.put("rebar/a/state", SENTINEL)
        cell_b.put("rebar/a/events/jobs/spoof", SENTINEL)
        cell_b.put("rebar/b/state", b"B-OWN")  # allowed: under its own keys, and later
        assert own_b.genuine.wait(10.0), own_b.seen
        assert not watch.sentinel.is_set(), watch.seen
        # cell b can't use cell a's API either; the fleet can, through the router
        with pytest.raises(ServiceError):
            _no_reply(cell_b, "rebar/a/api/jobs", json.dumps({"kind": "tie"}))
        assert svc.runner.list() == []
        fconf = client_config(site / "fleet-manager", "fleet-manager", [ep], mode="client")
        with CellClient("a", [ep], timeout_s=5.0, zenoh_config=fconf) as c:
            assert c.submit({"kind": "tie", "max_count": 1})["state"] == "queued"
        del subs
    finally:
        cell_b.close()
        fleet.close()
        svc.close()
        router.close()


def _router_conf(site: Path, tmp: Path, ep: str) -> zenoh.Config:
    conf = router_config(site, tmp / "router.json5")
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    return conf


def _no_reply(session: zenoh.Session, key: str, payload: str) -> None:
    replies = list(session.get(key, payload=payload, timeout=2.0))
    if not replies:
        raise ServiceError(f"no answer from {key}")
    raise AssertionError(f"{key} answered: {replies}")


# -- certificates and install: make-certs.sh, deploy/README.md -------------------------------


def test_cell_bundle_holds_only_what_a_robot_needs(tmp_path: Path) -> None:
    site = tmp_path / "site"
    make_certs("ca", site)
    make_certs("cell", site, "bay3", "bay3.local")
    bundle = site / "cell-bay3"
    assert sorted(os.listdir(bundle)) == ["ca.pem", "cell-bay3-key.pem", "cell-bay3.pem"]
    assert stat.S_IMODE((bundle / "cell-bay3-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((site / "ca-key.pem").stat().st_mode) == 0o600
    assert (bundle / "ca.pem").read_bytes() == (site / "ca.pem").read_bytes()
    keys = [p.name for p in bundle.iterdir() if b"PRIVATE KEY" in p.read_bytes()]
    assert keys == ["cell-bay3-key.pem"]  # no CA key, no other identity's key
    text = _x509(bundle / "cell-bay3.pem")
    assert re.search(r"Subject: CN\s*=\s*cell-bay3\b", text), text
    assert "DNS:bay3.local" in text and "IP Address:127.0.0.1" in text
    assert "CA:FALSE" in text
    # one certificate per cell: another cell gets another CN, and a client can't take one
    make_certs("cell", site, "bay4", "bay4.local")
    assert re.search(r"CN\s*=\s*cell-bay4\b", _x509(site / "cell-bay4" / "cell-bay4.pem"))
    bad = subprocess.run(["bash", str(MAKE_CERTS), "client", str(site), "cell-bay3"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode != 0 and "reserved" in bad.stderr
    again = subprocess.run(["bash", str(MAKE_CERTS), "ca", str(site)],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    assert again.returncode != 0  # the site CA is never overwritten


def test_client_certificate_cannot_serve_as_a_cell(tmp_path: Path) -> None:
    site = tmp_path / "site"
    make_certs("ca", site)
    make_certs("client", site, "observer")
    assert sorted(os.listdir(site / "observer")) == ["ca.pem", "observer-key.pem", "observer.pem"]
    text = _x509(site / "observer" / "observer.pem")
    assert "TLS Web Client Authentication" in text
    assert "TLS Web Server Authentication" not in text and "Subject Alternative Name" not in text


def test_deploy_ships_no_rogue_certificates() -> None:
    script = MAKE_CERTS.read_text()
    assert "rogue" not in script.lower()
    assert not list((REPO / "deploy").rglob("*.pem"))


def test_robot_install_copies_only_its_own_bundle() -> None:
    readme = (REPO / "deploy" / "README.md").read_text()
    robot = _section(readme, "On the robot")
    assert robot, "deploy/README.md has no 'On the robot' install steps"
    assert "ca-key" not in robot and "fleet-manager" not in robot and "rogue" not in robot
    assert "make-certs.sh" not in robot  # certificates are made on the admin machine
    for name in ("ca.pem", "cell-$CELL_ID.pem", "cell-$CELL_ID-key.pem"):
        assert name in robot, name
    # the cell's zenoh configs name exactly those files
    for cfg in ("cell-tls-acl.json5", "cell-router-tls.json5"):
        text = (ZENOH_DIR / cfg).read_text()
        paths = set(re.findall(r'"(/etc/rebar-cell/tls/[^"]+)"', text))
        assert paths == {
            "/etc/rebar-cell/tls/ca.pem",
            "/etc/rebar-cell/tls/cell-CELL_ID.pem",
            "/etc/rebar-cell/tls/cell-CELL_ID-key.pem",
        }, (cfg, paths)


def test_acl_subjects_are_the_script_identities() -> None:
    cell_acl = zenoh.Config.from_file(str(ZENOH_DIR / "cell-tls-acl.json5"))
    subjects = json.loads(cell_acl.get_json("access_control/subjects"))
    cns = {s["id"]: s["cert_common_names"] for s in subjects}
    assert cns == {"fleet": ["fleet-manager"], "observer": ["observer"]}
    router = zenoh.Config.from_file(str(ZENOH_DIR / "router-tls-acl.json5"))
    rules = {r["id"]: r for r in json.loads(router.get_json("access_control/rules"))}
    for s in json.loads(router.get_json("access_control/subjects")):
        if s["id"].startswith("cell-"):
            cell_id = s["id"].removeprefix("cell-")
            assert s["cert_common_names"] == [f"cell-{cell_id}"]
            for flow in ("in", "out"):
                kes = rules[f"cell-{cell_id}-{flow}"]["key_exprs"]
                assert all(k.startswith(f"rebar/{cell_id}/") for k in kes), kes


def _x509(pem: Path) -> str:
    return subprocess.run(
        ["openssl", "x509", "-in", str(pem), "-noout", "-text"],
        check=True, capture_output=True, text=True, timeout=30,
    ).stdout  # fmt: skip


def _section(markdown: str, heading: str) -> str:
    """The text under the first heading that contains HEADING, to the next heading."""
    m = re.search(rf"^#+ [^\n]*{re.escape(heading)}[^\n]*\n(.*?)(?=^#+ |\Z)", markdown, re.M | re.S)
    return m.group(1) if m else ""
