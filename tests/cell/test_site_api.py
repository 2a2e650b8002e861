"""The site API on loopback (issue 21): bad input gets an error reply and nothing moves;
leases, the ledger's fencing and a dropped cell's zone going to another cell, with fake
cells in front of the real coordinator."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cell.service import RemoteError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from site_helpers import Site, W, cage

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def site(tmp_path: Path) -> Iterator[Site]:
    s = Site(tmp_path)
    yield s
    s.close()


def _refused(site: Site, spec: Any, code: str, match: str) -> None:
    with pytest.raises(RemoteError) as err:
        site.ask("api/jobs", spec)
    assert err.value.code == code, err.value
    assert match in err.value.remote_message


def test_bad_site_jobs_are_refused_and_nothing_moves(site: Site) -> None:
    a = site.cell("a", 0.4, reach=(-1.0, 4.0))
    site.start_coordinator()
    site.known(1)
    overlapping = {"cage_id": "n", "zones": [{"zone_id": "p", "y0_m": 0.0, "y1_m": 1.0},
                                             {"zone_id": "q", "y0_m": 0.8, "y1_m": 1.6}]}  # fmt: skip
    _refused(
        site, {"new_cages": [overlapping]}, "overlapping_zones", "'n/p' [0.000, 1.000] m and 'n/q'"
    )
    _refused(site, {"new_cages": [cage(6, "far")]}, "unreachable_zone", "zone 'far/z4'")
    _refused(site, {"zones": ["c/z9"]}, "unknown_zone", "'c/z9'")
    _refused(site, {"cages": "c"}, "bad_payload", "cages: expected a JSON array")
    _refused(site, {}, "bad_payload", "at least one cage or zone")
    # A job over zones a running job holds overlaps it.
    site.ask("api/jobs", {"zones": ["c/z3"]})
    _refused(site, {"cages": ["c"]}, "overlapping_zones", "given twice")
    _refused(site, {"new_cages": [{"cage_id": "m", "zones": [{"zone_id": "x", "y0_m": 2.8, "y1_m": 3.0}]}]},
             "overlapping_zones", "running job")  # fmt: skip
    jobs = site.ask("api/jobs")["jobs"]
    assert [[z["zone_key"] for z in j["zones"]] for j in jobs] == [["c/z3"]]
    assert {req["zone_id"] for req in a.leases} <= {"c/z3"}


def test_a_cell_id_claimed_twice_gets_no_job_and_no_lease(site: Site) -> None:
    one = site.cell("a", 0.4)
    two = site.cell("a", 2.0)
    site.start_coordinator()
    site.wait(
        lambda: any(c["conflict"] for c in site.ask("api/state")["cells"]), "the conflict seen"
    )
    _refused(site, {"cages": ["c"]}, "duplicate_cell_id", "cell id 'a' is claimed by more than one")
    assert site.ask("api/jobs")["jobs"] == []
    assert one.leases == two.leases == []


def test_the_ledger_fences_off_stale_epochs_and_a_dropped_cell_zone_moves_on(site: Site) -> None:
    a = site.cell("a", 0.5 * W)
    b = site.cell("b", 3.5 * W)
    co = site.start_coordinator()
    site.known(2)
    job = site.ask("api/jobs", {"zones": ["c/z0", "c/z3"]})
    site.wait(lambda: len(a.jobs) == 1 and len(b.jobs) == 1, "both zones handed over")
    (spec,) = a.jobs.values()
    assert spec["kind"] == "zone" and spec["zone_id"] == "c/z0" and spec["epoch"] == 1
    assert spec["centre_y_m"] == pytest.approx(0.5 * W) and spec["prior"] == []
    tie = {"site_id": "s", "zone_id": "c/z0", "epoch": 1, "cell_id": "a", "job_id": next(iter(a.jobs)),
           "order": 0, "status": "started", "position_m": [1.1, 0.3, 1.0], "cell_clock_s": 5.0}  # fmt: skip
    assert site.ask("api/ties", tie)["accepted"]
    assert site.ask("api/ties", {**tie, "status": "ok", "cell_clock_s": 6.0})["accepted"]
    assert site.ask("api/ties", {**tie, "order": 1, "position_m": [1.1, 0.45, 1.0]})["accepted"]
    with pytest.raises(RemoteError) as err:  # another cell in a's zone
        site.ask("api/ties", {**tie, "cell_id": "b", "order": 2})
    assert err.value.code == "stale_epoch"
    # a drops off mid-zone: its lease runs out (1 s), then the zone goes to b (its z3 done).
    b.jobs_state = "done"
    a.drop()
    site.wait(lambda: any(s["zone_id"] == "c/z0" for s in b.jobs.values()), "z0 handed to b", 15.0)
    took = next(s for s in b.jobs.values() if s["zone_id"] == "c/z0")
    assert took["epoch"] == 2
    # b ties only what the ledger does not show: a's tie and a's started crossing are prior.
    assert sorted((p["status"], p["position_m"][1]) for p in took["prior"]) == [
        ("ok", 0.3),
        ("started", 0.45),
    ]
    # a's epoch is fenced off at the ledger from now on.
    with pytest.raises(RemoteError) as err:
        site.ask("api/ties", {**tie, "order": 3})
    assert err.value.code == "stale_epoch" and "epoch 2" in err.value.remote_message
    # b's own start at a's tied crossing (its registration missed it) is refused there;
    # one a bar spacing away is not.
    b_job = next(j for j, s in b.jobs.items() if s["zone_id"] == "c/z0")
    mine = {**tie, "cell_id": "b", "epoch": 2, "job_id": b_job, "order": 7}
    with pytest.raises(RemoteError) as err:
        site.ask("api/ties", {**mine, "position_m": [1.1, 0.32, 1.0]})
    assert err.value.code == "tied_elsewhere" and "ok by a" in err.value.remote_message
    assert site.ask("api/ties", {**mine, "position_m": [1.1, 0.15, 1.0]})["accepted"]
    rec = site.ask(f"api/jobs/{job['job_id']}")
    z0 = next(z for z in rec["zones"] if z["zone_key"] == "c/z0")
    assert z0["history"] == ["a"] and z0["cell_id"] == "b" and rec["reassignments"] == 1
    b.jobs_state = "done"
    site.wait(lambda: site.ask(f"api/jobs/{job['job_id']}")["state"] == "done", "the job done")
    assert co.journal.epoch("c/z0") == 2


def test_the_coordinator_resumes_its_jobs_after_a_restart(site: Site) -> None:
    a = site.cell("a", 0.5 * W)
    site.start_coordinator()
    site.known(1)
    job = site.ask("api/jobs", {"zones": ["c/z0", "c/z1"]})
    site.wait(lambda: len(a.jobs) == 1, "z0 handed over")
    assert site.coordinator is not None
    site.coordinator.close()
    site.start_coordinator()
    # The lease of z0 is renewed under the same epoch, the job picked up, nothing granted twice.
    site.wait(lambda: sum(1 for r in a.leases if r["action"] == "renew") >= 1, "the renewal")
    a.jobs_state = "done"
    site.wait(
        lambda: site.ask(f"api/jobs/{job['job_id']}")["state"] == "done", "the job done", 15.0
    )
    grants = [(r["zone_id"], r["epoch"]) for r in a.leases if r["action"] == "grant"]
    assert grants == [("c/z0", 1), ("c/z1", 1)]


def test_a_refused_renewal_takes_the_zone_back_at_once_under_a_new_epoch(tmp_path: Path) -> None:
    site = Site(tmp_path, lease_ttl_s=3.0)  # renewed after 1 s, run out after 3 s
    try:
        a = site.cell("a", 0.5 * W)
        a.refuse_renew = True  # the cell lost its lease (a restart): it ties there no more
        site.start_coordinator()
        site.known(1)
        job = site.ask("api/jobs", {"zones": ["c/z0"]})
        site.wait(lambda: len(a.jobs) == 1, "z0 handed over")
        # Back at the refused renewal, well before the lease would have run out.
        site.wait(lambda: len(a.jobs) == 2, "z0 handed over again", 2.5)
        assert [s["epoch"] for s in a.jobs.values()] == [1, 2]
        rec = site.ask(f"api/jobs/{job['job_id']}")
        assert rec["zones"][0]["history"] == ["a"] and rec["reassignments"] == 1
    finally:
        site.close()


def test_adjacent_zones_are_never_worked_at_once_whatever_the_separation(tmp_path: Path) -> None:
    """Each zone's band reaches seam_m past its edges: two neighbours worked at once would
    both tie the column on their seam. So min_separation_m 0 still keeps them apart."""
    site = Site(tmp_path, min_separation_m=0.0)
    try:
        a, b = site.cell("a", 0.5 * W), site.cell("b", 1.5 * W)
        assert site.config.working_gap_m == pytest.approx(0.12)
        site.start_coordinator()
        site.known(2)
        job = site.ask("api/jobs", {"zones": ["c/z0", "c/z1"]})
        assert [z["planned_cell"] for z in job["zones"]] == ["a", "b"]
        site.wait(lambda: len(a.jobs) + len(b.jobs) == 1, "one zone handed over")
        time.sleep(1.0)  # several loop periods: the neighbour's zone stays pending
        assert len(a.jobs) + len(b.jobs) == 1
        first, second = (a, b) if a.jobs else (b, a)
        first.jobs_state = "done"
        site.wait(lambda: len(second.jobs) == 1, "the other zone once the first is done")
    finally:
        site.close()
