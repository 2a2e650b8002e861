"""The cell's side of a site: its leases, its place along the cage, and its tie records.

`SiteLink` is what the cell service hands its job runner for zone jobs
(`cell.jobs.site_zone.ZoneLink`) and what answers `rebar/<cell_id>/api/lease` and
`api/site`. Before every tie of a zone job it

1. checks the lease: held under the job's epoch with `site.lease_guard_s` left, else the
   zone stops (`LeaseGone`);
2. sends the site's ledger (`rebar/site/<site_id>/api/ties`) the tie `started` and waits for
   its acknowledgement: nothing is tied that the site does not know may be tied. A crossing
   the ledger holds tied or started by another zone job is refused (`TiedElsewhere`) and
   reported skipped. While the
   ledger is out of reach (a router restarting, the coordinator restarting) the cell holds
   where it is, checking the lease and the e-stop, and goes on when the ledger answers; a
   refusal (a stale epoch: the zone has moved on) stops the zone.

After every tie the result goes to the ledger; one that cannot be delivered waits in an
outbox, sent before the next record (the ledger keeps the `started` meanwhile, so the
crossing is never tied by anyone else).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.config import SiteCellConfig
from cell.jobs.context import JobContext
from cell.jobs.site_zone import LeaseGone
from cell.jobs.tie import TiedElsewhere
from cell.journal import Journal
from cell.schemas import ZoneJobSpec
from cell.site.leases import LeaseError, LeaseTable
from cell.site.schemas import CellSiteInfo, LeaseRequest, LeaseStatus, TieRecord, parse_request
from rebar_common.errors import CellError

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]

#: The ledger is asked again this often while it does not answer (s, wall).
HOLD_RETRY_S = 0.2

#: (key, JSON payload, timeout s) -> the reply body; raises `RemoteError` for an error
#: reply, `ServiceError` for none (`cell.service.ask`).
Ask = Callable[[str, str, float], dict[str, Any]]


def ledger_key(site_id: str) -> str:
    return f"rebar/site/{site_id}/api/ties"


class SiteLink:
    def __init__(self, cell_id: str, config: SiteCellConfig, journal: Journal, ask: Ask) -> None:
        self.cell_id = cell_id
        self.config = config
        self.journal = journal
        self._ask = ask
        self.instance = uuid.uuid4().hex
        epochs = journal.get_value("site_epochs")
        self.leases = LeaseTable(
            config.site_id,
            epochs={str(k): int(v) for k, v in epochs.items()} if isinstance(epochs, dict) else {},
            on_epochs=lambda e: journal.set_value("site_epochs", e),
        )
        self._outbox: list[TieRecord] = []
        # The runner's thread and the API's (a zone job's submit) both send the outbox.
        self._outbox_lock = threading.Lock()
        #: Set when the service stops: a zone holding for the ledger stops holding.
        self.stopping = threading.Event()

    # -- the API of the cell for its site --------------------------------------------------

    def lease_api(self, data: Any) -> dict[str, Any]:
        req = parse_request(LeaseRequest, data, "lease request")
        self.leases.apply(req)
        epoch, left = self.leases.status(req.zone_id)
        return LeaseStatus(
            cell_id=self.cell_id,
            site_id=req.site_id,
            zone_id=req.zone_id,
            epoch=epoch,
            held=left > 0.0,
            remaining_s=max(left, 0.0),
        ).model_dump(mode="json")

    def info(self) -> dict[str, Any]:
        c = self.config
        return CellSiteInfo(
            cell_id=self.cell_id,
            instance=self.instance,
            site_id=c.site_id,
            site_T_base_start=list(c.site_T_base_start),
            site_y_m=self.site_y_m(),
            reach_y_m=list(c.reach_y_m),
        ).model_dump(mode="json")

    # -- the zone job's needs (`ZoneLink`) ---------------------------------------------------

    def site_y_m(self) -> float:
        y = self.journal.get_value("site_y_m")
        return float(y) if isinstance(y, (int, float)) else float(self.config.site_T_base_start[1])

    def moved(self, lateral_m: float) -> None:
        self.journal.set_value("site_y_m", self.site_y_m() + float(lateral_m))

    def check_lease(self, spec: ZoneJobSpec) -> None:
        if spec.site_id != self.config.site_id:
            raise LeaseGone(
                f"zone job of site {spec.site_id!r}, but this cell works for site "
                f"{self.config.site_id!r}"
            )
        try:
            self.leases.check(spec.zone_id, spec.epoch, self.config.lease_guard_s)
        except LeaseError as err:
            raise LeaseGone(str(err)) from None
        self._flush()

    def before_tie(self, spec: ZoneJobSpec, ctx: JobContext, order: int, pos_site: F64) -> None:
        from cell.service import RemoteError

        rec = self._record(spec, ctx, order, pos_site, "started")
        held_since: float | None = None
        while True:
            self.check_lease(spec)
            try:
                self._send(rec)
            except _Unreachable as err:
                if held_since is None:
                    held_since = time.monotonic()
                    log.warning(
                        "job %s zone %s: the site's ledger is out of reach (%s): holding",
                        ctx.job_id,
                        spec.zone_id,
                        err,
                    )
                ctx.check()
                if self.stopping.wait(HOLD_RETRY_S):
                    raise LeaseGone("the cell service is stopping") from None
                continue
            except RemoteError as err:
                if err.code == TiedElsewhere.code:
                    raise TiedElsewhere(err.remote_message) from None
                raise LeaseGone(f"the site's ledger refused the tie: {err}") from None
            except CellError as err:
                raise LeaseGone(f"the site's ledger refused the tie: {err}") from None
            if held_since is not None:
                log.warning(
                    "job %s zone %s: the ledger answers again after %.1f s: going on",
                    ctx.job_id,
                    spec.zone_id,
                    time.monotonic() - held_since,
                )
            return

    def after_tie(
        self, spec: ZoneJobSpec, ctx: JobContext, order: int, pos_site: F64, status: str
    ) -> None:
        rec = self._record(spec, ctx, order, pos_site, status, truth=True)
        with self._outbox_lock:
            self._outbox.append(rec)
        self._flush()

    # -- records ---------------------------------------------------------------------------

    def _record(
        self,
        spec: ZoneJobSpec,
        ctx: JobContext,
        order: int,
        pos_site: F64,
        status: str,
        truth: bool = False,
    ) -> TieRecord:
        truth_m = None
        ties = getattr(ctx.cell.tool, "world_T_flange_at_ties", None)
        if truth and ties:
            truth_m = [float(v) for v in np.asarray(ties[-1])[:3, 3]]
        return TieRecord(
            site_id=spec.site_id,
            zone_id=spec.zone_id,
            epoch=spec.epoch,
            cell_id=self.cell_id,
            job_id=ctx.job_id,
            order=int(order),
            status=status,  # type: ignore[arg-type]
            position_m=[float(v) for v in pos_site],
            cell_clock_s=float(ctx.cell.now_s()),
            truth_site_m=truth_m,
        )

    def _send(self, rec: TieRecord) -> None:
        from cell.service import ServiceError

        try:
            self._ask(
                ledger_key(rec.site_id),
                json.dumps(rec.model_dump(mode="json")),
                self.config.ledger_timeout_s,
            )
        except ServiceError as err:
            raise _Unreachable(str(err)) from None

    def _flush(self) -> None:
        with self._outbox_lock:
            while self._outbox:
                try:
                    self._send(self._outbox[0])
                except _Unreachable:
                    return
                except CellError as err:  # refused: the ledger keeps `started`
                    log.warning("tie record refused by the site's ledger: %s", err)
                self._outbox.pop(0)


class _Unreachable(CellError):
    code = "ledger_unreachable"
