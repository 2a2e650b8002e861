"""The site's router ACL (issue 21, deploy/zenoh/site-router-tls-acl.json5) on loopback
over mutual TLS: only the coordinator's identity may take leases and submit site jobs;
cells may record ties on the site's ledger and nothing else of the site. Each refusal has
a positive control (the same querier gets an allowed answer through the same router)."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tls_helpers import HAVE_OPENSSL, ZENOH_DIR, client_config, linked, make_site, wait_for

from cell.service import free_tcp_endpoint

pytestmark = [
    pytest.mark.skipif(not HAVE_OPENSSL, reason="openssl not installed"),
    pytest.mark.timeout(90),
]


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_site(
        tmp_path_factory.mktemp("site-acl") / "site",
        cells=("a", "b"),
        clients=("site-coordinator", "fleet-manager"),
        router=True,
    )


def _answer(body: str):  # type: ignore[no-untyped-def]
    def on(q: zenoh.Query) -> None:
        q.reply(q.key_expr, json.dumps({"from": body, "key": str(q.key_expr)}))
        q.drop()

    return on


def _answers(s: zenoh.Session, key: str) -> bool:
    return any(r.ok is not None for r in s.get(key, payload=b"{}", timeout=1.5))


@pytest.fixture(params=[True, False], ids=["acl", "no-acl"])
def sessions(
    certs: Path, tmp_path: Path, request: pytest.FixtureRequest
) -> Iterator[dict[str, zenoh.Session]]:
    ep = free_tcp_endpoint().replace("tcp/", "tls/").replace("127.0.0.1", "localhost")
    text = (ZENOH_DIR / "site-router-tls-acl.json5").read_text()
    conf_path = tmp_path / "router.json5"
    conf_path.write_text(text.replace("/etc/zenoh/tls/", f"{certs / 'router'}/"))
    rconf = zenoh.Config.from_file(str(conf_path))
    rconf.insert_json5("listen/endpoints", json.dumps([ep]))
    # Without the ACL (the control run) every refused query below is answered.
    rconf.insert_json5("access_control/enabled", json.dumps(bool(request.param)))
    out = {"router": zenoh.open(rconf)}
    for name, bundle, mode in (
        ("cell-a", certs / "cell-a", "peer"),
        # A client: what it may ask of cell a goes through the router either way (two
        # peers of one router need its brokering, which the control run does not test).
        ("cell-b", certs / "cell-b", "client"),
        ("site-coordinator", certs / "site-coordinator", "client"),
        ("fleet-manager", certs / "fleet-manager", "client"),
    ):
        out[name] = zenoh.open(client_config(bundle, name, [ep], mode=mode))
    try:
        for name, s in out.items():
            if name != "router":
                assert wait_for(lambda s=s: linked(s), 10.0), f"{name} did not link"
        yield out
    finally:
        for s in out.values():
            s.close()


def test_only_the_coordinator_leases_zones_and_takes_site_jobs(
    sessions: dict[str, zenoh.Session], request: pytest.FixtureRequest
) -> None:
    acl = request.node.callspec.params["sessions"]
    cell_a, cell_b = sessions["cell-a"], sessions["cell-b"]
    coordinator, fleet = sessions["site-coordinator"], sessions["fleet-manager"]
    decl = [
        cell_a.declare_queryable("rebar/a/api/**", _answer("cell a")),
        coordinator.declare_queryable("rebar/site/s/api/**", _answer("coordinator")),
    ]
    # The coordinator grants and renews leases, asks the cell's descriptor, submits.
    assert wait_for(lambda: _answers(coordinator, "rebar/a/api/lease"), 10.0)
    assert _answers(coordinator, "rebar/a/api/site") and _answers(coordinator, "rebar/a/api/jobs")
    # The fleet controls the cell (positive control) but takes no lease and no site job.
    assert _answers(fleet, "rebar/a/api/state")
    assert _answers(fleet, "rebar/a/api/lease") is not acl
    assert _answers(fleet, "rebar/site/s/api/state")
    assert _answers(fleet, "rebar/site/s/api/jobs") is not acl
    assert _answers(fleet, "rebar/site/s/api/ties") is not acl
    # A cell records its ties on the ledger, nothing more of the site, and no other
    # cell's lease.
    assert _answers(cell_b, "rebar/site/s/api/ties")
    assert _answers(cell_b, "rebar/site/s/api/jobs") is not acl
    assert _answers(cell_b, "rebar/a/api/lease") is not acl
    # Nobody but the coordinator can serve the site's API.
    rogue = cell_b.declare_queryable("rebar/site/s2/api/**", _answer("rogue"))
    # Waited for: without the ACL the new queryable's declaration reaches the fleet
    # through the router a moment later (a race on a loaded machine).
    assert wait_for(lambda: _answers(fleet, "rebar/site/s2/api/state"), 5.0) is not acl
    rogue.undeclare()
    for d in decl:
        d.undeclare()
