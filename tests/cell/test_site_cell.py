"""A cell as one robot of a site (issue 21), on loopback: its lease API refuses stale
epochs and changes nothing; a zone job needs its lease; the lease is checked before every
tie, so a superseded epoch or a lease run out stops the zone, and every tie started was
acknowledged by the site's ledger first (a fake ledger here)."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import pytest
import zenoh

from cell.service import RemoteError

pytestmark = pytest.mark.timeout(90)

SITE = {"site_id": "s", "site_T_base_start": [0.4, 0.0, 0.0], "lease_guard_s": 0.3}


class FakeLedger:
    """Acknowledges every tie record on rebar/site/s/api/ties and keeps them."""

    def __init__(
        self, session: zenoh.Session, refuse_every: int = 0, first_ack_delay_s: float = 0.0
    ) -> None:
        #: Refuse every n-th `started` as tied elsewhere (0: none).
        self.refuse_every = refuse_every
        #: Hold the first `started` acknowledgement this long (s), under the cell's
        #: `ledger_timeout_s`: a slow ledger, so a short lease runs out mid-zone however
        #: fast the cell ties.
        self.first_ack_delay_s = first_ack_delay_s
        self.records: list[dict[str, Any]] = []
        self.cv = threading.Condition()
        self._q = session.declare_queryable("rebar/site/s/api/ties", self._on)

    def _on(self, q: zenoh.Query) -> None:
        rec = json.loads(q.payload.to_bytes()) if q.payload else {}
        with self.cv:
            self.records.append(rec)
            self.cv.notify_all()
            n = sum(r["status"] == "started" for r in self.records)
        if rec["status"] == "started" and n == 1 and self.first_ack_delay_s > 0.0:
            time.sleep(self.first_ack_delay_s)
        if rec["status"] == "started" and self.refuse_every and n % self.refuse_every == 0:
            err = {"error": {"code": "tied_elsewhere", "message": "tied by x (zone c/z9)"}}
            q.reply_err(json.dumps(err))
            q.drop()
            return
        q.reply(
            q.key_expr,
            json.dumps(
                {"accepted": True, "zone_id": rec.get("zone_id"), "epoch": rec.get("epoch")}
            ),
        )
        q.drop()

    def wait_started(self, n: int, timeout_s: float = 60.0) -> None:
        with self.cv:
            assert self.cv.wait_for(
                lambda: sum(r["status"] == "started" for r in self.records) >= n, timeout_s
            )


def lease(
    client: Any, action: str, epoch: int, ttl_s: float = 30.0, zone: str = "c/z0"
) -> dict[str, Any]:
    body = {"site_id": "s", "zone_id": zone, "epoch": epoch, "action": action, "ttl_s": ttl_s}
    return client.request("api/lease", json.dumps(body))


def zone_spec(epoch: int, zone: str = "c/z0", **kw: Any) -> dict[str, Any]:
    return {
        "kind": "zone",
        "site_id": "s",
        "zone_id": zone,
        "epoch": epoch,
        "centre_y_m": 0.0,
        "width_m": 0.6,
        **kw,
    }


def test_a_stale_renewal_is_refused_and_changes_nothing(make_service: Any) -> None:
    _svc, client = make_service(site=SITE)
    assert lease(client, "grant", 2)["held"]
    with pytest.raises(RemoteError) as err:
        lease(client, "renew", 1)
    assert err.value.code == "stale_epoch"
    assert "zone 'c/z0' under epoch 1, but epoch 2 is the newest" in err.value.remote_message
    with pytest.raises(RemoteError) as err:
        lease(client, "grant", 1)
    assert err.value.code == "stale_epoch"
    st = lease(client, "renew", 2)
    assert st["epoch"] == 2 and st["held"] and st["remaining_s"] > 29.0
    with pytest.raises(RemoteError) as err:
        lease(client, "renew", 3)
    assert err.value.code == "lease_not_held"
    info = client.request("api/site")
    assert info["site_id"] == "s" and info["cell_id"] == "t" and len(info["instance"]) == 32


def test_a_zone_job_without_its_lease_is_refused(make_service: Any) -> None:
    _svc, client = make_service(site=SITE)
    with pytest.raises(RemoteError) as err:
        client.submit(zone_spec(1))
    assert err.value.code == "lease_lost" and "no such lease held" in err.value.remote_message
    lease(client, "grant", 1)
    with pytest.raises(RemoteError) as err:  # held, but under another epoch
        client.submit(zone_spec(2))
    assert err.value.code == "lease_lost"
    with pytest.raises(RemoteError) as err:
        client.submit({**zone_spec(1), "site_id": "other"})
    assert err.value.code == "lease_lost" and "site 'other'" in err.value.remote_message
    assert client.jobs() == []


def test_a_cell_outside_a_site_has_no_lease_api(make_service: Any) -> None:
    _svc, client = make_service()
    with pytest.raises(RemoteError) as err:
        lease(client, "grant", 1)
    assert err.value.code == "not_found"
    with pytest.raises(RemoteError) as err:
        client.submit(zone_spec(1))
    assert err.value.code == "bad_job"


def test_a_superseded_epoch_stops_the_zone_before_its_next_tie(
    make_service: Any, job_watch: Any
) -> None:
    svc, client = make_service(site=SITE)
    ledger = FakeLedger(client.session)
    watch = job_watch(svc.runner)
    lease(client, "grant", 1)
    job = client.submit(zone_spec(1))["job_id"]
    ledger.wait_started(2)
    # The coordinator moved the zone on (a newer epoch): no tie under epoch 1 starts now.
    lease(client, "grant", 2)
    with ledger.cv:
        started_before = sum(r["status"] == "started" for r in ledger.records)
    rec = svc.runner.wait(job, 60.0)
    assert rec.state == "failed" and rec.reason is not None and rec.reason.startswith("lease_lost")
    started = [r for r in ledger.records if r["status"] == "started"]
    # At most the tie whose start was acknowledged as the grant arrived.
    assert len(started) <= started_before + 1
    assert {r["epoch"] for r in ledger.records} == {1}
    # Every tie the cell made was acknowledged `started` by the ledger before it.
    tied = [i for i in rec.results.intersections if i.tie == "ok"]
    assert 2 <= len(tied) <= len(started)
    assert watch.ties(job) == len(tied)


def test_a_lease_run_out_stops_the_zone(make_service: Any) -> None:
    # The zone takes about as long as the 1 s lease (less its 0.3 s guard) on a warm
    # process: the ledger holds its first acknowledgement 0.8 s, so the lease runs out
    # before the next tie whatever the machine's speed.
    svc, client = make_service(site=SITE)
    ledger = FakeLedger(client.session, first_ack_delay_s=0.8)
    lease(client, "grant", 1, ttl_s=1.0)
    job = client.submit(zone_spec(1))["job_id"]
    rec = svc.runner.wait(job, 60.0)
    assert rec.state == "failed" and rec.reason is not None and "lease_lost" in rec.reason
    assert all(r["epoch"] == 1 for r in ledger.records)


def test_a_crossing_the_ledger_holds_tied_elsewhere_is_skipped_and_the_zone_goes_on(
    make_service: Any,
) -> None:
    svc, client = make_service(site=SITE)
    ledger = FakeLedger(client.session, refuse_every=3)
    lease(client, "grant", 1)
    job = client.submit(zone_spec(1))["job_id"]
    rec = svc.runner.wait(job, 60.0)
    assert rec.state == "done", rec.reason
    skipped = [i for i in rec.results.intersections if i.tie == "skipped"]
    tied = [i for i in rec.results.intersections if i.tie == "ok"]
    started = [r for r in ledger.records if r["status"] == "started"]
    assert len(skipped) == len(started) // 3 >= 1
    assert all(i.message.startswith("tied_elsewhere") for i in skipped)
    assert len(tied) == len(started) - len(skipped)
    # The cell journalled none of the refused ones (nothing to resume or report as tied).
    assert len(svc.journal.ties(job)) == len(tied)
