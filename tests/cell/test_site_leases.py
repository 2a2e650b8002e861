"""Zone leases with fencing epochs (issue 21): the cell's table and the coordinator's book,
on a fake clock."""

from __future__ import annotations

import pytest

from cell.site.leases import LeaseBook, LeaseLost, LeaseNotHeld, LeaseTable, StaleEpoch, WrongSite
from cell.site.schemas import LeaseRequest

pytestmark = pytest.mark.timeout(10)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_grant_renew_and_check_before_a_tie() -> None:
    clock = Clock()
    saved: list[dict[str, int]] = []
    table = LeaseTable("s", clock=clock, on_epochs=saved.append)
    table.grant("c/z0", 1, ttl_s=10.0)
    assert table.check("c/z0", 1, guard_s=3.0) == pytest.approx(10.0)
    clock.t += 6.0
    table.renew("c/z0", 1, ttl_s=10.0)
    clock.t += 6.0
    assert table.check("c/z0", 1, guard_s=3.0) == pytest.approx(4.0)
    assert saved == [{"c/z0": 1}]  # the newest epoch journalled once, when it grew


def test_an_expired_lease_cannot_tie_and_is_never_revived() -> None:
    clock = Clock()
    table = LeaseTable("s", clock=clock)
    table.grant("c/z0", 1, ttl_s=5.0)
    clock.t += 4.0
    # 1 s left, a tie needs 2: refused before the tie starts.
    with pytest.raises(LeaseLost, match=r"1\.00 s of lease left, a tie needs 2\.00 s"):
        table.check("c/z0", 1, guard_s=2.0)
    clock.t += 2.0
    with pytest.raises(LeaseLost):
        table.check("c/z0", 1)
    with pytest.raises(LeaseNotHeld, match="never revived"):
        table.renew("c/z0", 1, ttl_s=5.0)
    # The same epoch granted again (a repeated, late grant) is stale too.
    with pytest.raises(StaleEpoch):
        table.grant("c/z0", 1, ttl_s=5.0)


def test_stale_epochs_are_refused_and_change_nothing() -> None:
    clock = Clock()
    table = LeaseTable("s", clock=clock)
    table.grant("c/z0", 2, ttl_s=10.0)
    with pytest.raises(StaleEpoch, match="epoch 1, but epoch 2 is the newest"):
        table.renew("c/z0", 1, ttl_s=10.0)
    with pytest.raises(StaleEpoch):
        table.grant("c/z0", 1, ttl_s=10.0)
    assert table.status("c/z0") == (2, pytest.approx(10.0))
    # The old holder's epoch no longer ties.
    with pytest.raises(LeaseLost):
        table.check("c/z0", 1)
    # A newer epoch replaces the lease (the zone went to this cell again).
    table.grant("c/z0", 3, ttl_s=10.0)
    with pytest.raises(LeaseLost):
        table.check("c/z0", 2)
    table.check("c/z0", 3)


def test_epochs_survive_a_restart_leases_do_not() -> None:
    clock = Clock()
    first = LeaseTable("s", clock=clock)
    first.grant("c/z0", 4, ttl_s=10.0)
    again = LeaseTable("s", epochs=first.epochs, clock=clock)
    with pytest.raises(LeaseLost):
        again.check("c/z0", 4)
    with pytest.raises(StaleEpoch):
        again.grant("c/z0", 3, ttl_s=10.0)
    with pytest.raises(LeaseNotHeld):
        again.renew("c/z0", 4, ttl_s=10.0)


def test_release_and_wrong_site() -> None:
    table = LeaseTable("s", clock=Clock())
    req = LeaseRequest(site_id="s", zone_id="c/z0", epoch=1, action="grant", ttl_s=5.0)
    assert table.apply(req) is not None
    table.apply(req.model_copy(update={"action": "release"}))
    with pytest.raises(LeaseLost):
        table.check("c/z0", 1)
    with pytest.raises(WrongSite):
        table.apply(req.model_copy(update={"site_id": "other"}))
    with pytest.raises(WrongSite):
        LeaseTable(None).apply(req)


def test_the_coordinator_never_counts_a_lease_out_before_the_cell_does() -> None:
    """The cell's lease starts when the grant arrives, before the reply comes back; the
    coordinator's starts at the reply and is stretched by the clock drift."""
    clock = Clock()
    cell = LeaseTable("s", clock=clock)
    book = LeaseBook(ttl_s=10.0, clock_drift=0.01, clock=clock)
    cell.grant("c/z0", 1, ttl_s=10.0)  # received at t
    clock.t += 0.2  # the reply travels back
    lease = book.confirmed("a", "c/z0", 1, clock())
    assert lease.renew_at_s == pytest.approx(clock() + 10.0 / 3)
    clock.t += 9.9
    with pytest.raises(LeaseLost):
        cell.check("c/z0", 1)  # gone at the cell ...
    assert not book.expired("c/z0")  # ... still counted at the coordinator
    clock.t += 0.5
    assert book.expired("c/z0")
    assert book.due() == []
