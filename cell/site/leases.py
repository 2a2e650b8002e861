"""Zone leases with fencing epochs: the cell's lease table and the coordinator's book.

Every zone has an epoch that only grows (the coordinator journals the next one before it
grants it). A cell ties in a zone only while it holds that zone's lease under the epoch its
zone job carries, with at least `guard_s` of it left (a tie started is finished before the
lease can run out). The two sides measure a lease on their own monotonic clocks:

- the cell: from the moment the grant (or renewal) arrives, `ttl_s`;
- the coordinator: from the moment the cell's reply came back, which is after the cell
  received it, `ttl_s * (1 + clock_drift)`. So the coordinator's end is never before the
  cell's, and a zone goes to another cell only after the first can no longer tie in it.

Refused, with an error naming the zone and both epochs, and nothing changed:
- a grant or renewal under an epoch older than the newest the cell has seen for the zone
  (`StaleEpoch`): a delayed message of a coordinator that has since moved on;
- a renewal of a lease the cell does not hold, or that has run out (`LeaseNotHeld`): a
  lapsed lease is never revived; the coordinator must grant a new epoch.
The newest epoch per zone survives a restart of the cell (`epochs`, journalled by the
caller); the leases do not: a restarted cell holds none.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from cell.site.schemas import LeaseRequest
from rebar_common.errors import JobError


class LeaseError(JobError):
    code = "lease_error"


class StaleEpoch(LeaseError):
    code = "stale_epoch"


class LeaseNotHeld(LeaseError):
    code = "lease_not_held"


class LeaseLost(LeaseError):
    """A tie was about to start without a current lease."""

    code = "lease_lost"


class WrongSite(LeaseError):
    code = "wrong_site"


@dataclass(frozen=True)
class Lease:
    zone_id: str
    epoch: int
    #: When it runs out, on the holder's monotonic clock (s).
    expires_s: float


class LeaseTable:
    """The cell's leases (thread-safe). `on_epochs` is called with the newest epoch per
    zone whenever it grows (the service journals it)."""

    def __init__(
        self,
        site_id: str | None,
        epochs: dict[str, int] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_epochs: Callable[[dict[str, int]], None] | None = None,
    ) -> None:
        self.site_id = site_id
        self._clock = clock
        self._epochs: dict[str, int] = dict(epochs or {})
        self._leases: dict[str, Lease] = {}
        self._on_epochs = on_epochs
        self._lock = threading.Lock()

    def apply(self, req: LeaseRequest) -> Lease | None:
        """Grant, renew or release; returns the lease held afterwards (None: none)."""
        if self.site_id is None or req.site_id != self.site_id:
            raise WrongSite(
                f"lease for site {req.site_id!r}, but this cell works for site "
                f"{self.site_id!r} (site.site_id)"
            )
        if req.action == "grant":
            return self.grant(req.zone_id, req.epoch, req.ttl_s)
        if req.action == "renew":
            return self.renew(req.zone_id, req.epoch, req.ttl_s)
        self.release(req.zone_id, req.epoch)
        return None

    def grant(self, zone_id: str, epoch: int, ttl_s: float) -> Lease:
        with self._lock:
            newest = self._epochs.get(zone_id, 0)
            held = self._held(zone_id)
            if epoch < newest or (epoch == newest and (held is None or held.epoch != epoch)):
                raise StaleEpoch(
                    f"grant of zone {zone_id!r} under epoch {epoch}: epoch {newest} was "
                    "granted already (a stale or repeated grant)"
                )
            lease = Lease(zone_id, epoch, self._clock() + ttl_s)
            self._leases[zone_id] = lease
            if epoch > newest:
                self._epochs[zone_id] = epoch
                self._saved()
            return lease

    def renew(self, zone_id: str, epoch: int, ttl_s: float) -> Lease:
        with self._lock:
            newest = self._epochs.get(zone_id, 0)
            if epoch < newest:
                raise StaleEpoch(
                    f"renewal of zone {zone_id!r} under epoch {epoch}, but epoch {newest} "
                    "is the newest granted: refused"
                )
            held = self._held(zone_id)
            if held is None or held.epoch != epoch:
                raise LeaseNotHeld(
                    f"renewal of zone {zone_id!r} under epoch {epoch}: not held (never "
                    "granted, released or run out): a lapsed lease is never revived"
                )
            lease = Lease(zone_id, epoch, self._clock() + ttl_s)
            self._leases[zone_id] = lease
            return lease

    def release(self, zone_id: str, epoch: int) -> None:
        with self._lock:
            held = self._leases.get(zone_id)
            if held is not None and held.epoch == epoch:
                del self._leases[zone_id]

    def check(self, zone_id: str, epoch: int, guard_s: float = 0.0) -> float:
        """The lease's time left (s) when it is held under `epoch` with more than
        `guard_s` left; else `LeaseLost` saying why."""
        with self._lock:
            newest = self._epochs.get(zone_id, 0)
            held = self._leases.get(zone_id)
            now = self._clock()
            if held is None or held.epoch != epoch:
                raise LeaseLost(
                    f"zone {zone_id!r} epoch {epoch}: no such lease held (newest epoch "
                    f"{newest}, held {held.epoch if held else None})"
                )
            left = held.expires_s - now
            if left <= guard_s:
                raise LeaseLost(
                    f"zone {zone_id!r} epoch {epoch}: {max(left, 0.0):.2f} s of lease left, "
                    f"a tie needs {guard_s:.2f} s"
                )
            return left

    def status(self, zone_id: str) -> tuple[int, float]:
        """(the newest epoch of the zone, the time its lease has left; 0 when not held)."""
        with self._lock:
            held = self._held(zone_id)
            left = 0.0 if held is None else held.expires_s - self._clock()
            return self._epochs.get(zone_id, 0), left

    @property
    def epochs(self) -> dict[str, int]:
        with self._lock:
            return dict(self._epochs)

    def _held(self, zone_id: str) -> Lease | None:
        held = self._leases.get(zone_id)
        if held is not None and held.expires_s <= self._clock():
            return None
        return held

    def _saved(self) -> None:
        if self._on_epochs is not None:
            self._on_epochs(dict(self._epochs))


@dataclass
class HeldLease:
    """The coordinator's view of one lease it granted."""

    cell_id: str
    zone_key: str
    epoch: int
    #: The coordinator's monotonic clock: when the lease has surely run out at the cell,
    #: and when it is next renewed.
    expires_s: float
    renew_at_s: float


class LeaseBook:
    """The leases the coordinator granted, on its monotonic clock (see the module)."""

    def __init__(
        self, ttl_s: float, clock_drift: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s = ttl_s
        self.clock_drift = clock_drift
        self._clock = clock
        self.leases: dict[str, HeldLease] = {}

    def now_s(self) -> float:
        return self._clock()

    def confirmed(self, cell_id: str, zone_key: str, epoch: int, replied_s: float) -> HeldLease:
        """A grant or renewal the cell acknowledged; `replied_s`: when its reply came."""
        lease = HeldLease(
            cell_id,
            zone_key,
            epoch,
            replied_s + self.ttl_s * (1.0 + self.clock_drift),
            replied_s + self.ttl_s / 3.0,
        )
        self.leases[zone_key] = lease
        return lease

    def assume_held(self, cell_id: str, zone_key: str, epoch: int) -> HeldLease:
        """After a restart of the coordinator: a lease it may have renewed just before it
        stopped, so it may still run for a whole ttl from now; renewed at once."""
        now = self._clock()
        lease = HeldLease(
            cell_id, zone_key, epoch, now + self.ttl_s * (1.0 + self.clock_drift), now
        )
        self.leases[zone_key] = lease
        return lease

    def expired(self, zone_key: str) -> bool:
        lease = self.leases.get(zone_key)
        return lease is None or lease.expires_s <= self._clock()

    def drop(self, zone_key: str) -> None:
        self.leases.pop(zone_key, None)

    def due(self) -> list[HeldLease]:
        now = self._clock()
        return [
            lease for lease in self.leases.values() if lease.renew_at_s <= now < lease.expires_s
        ]
