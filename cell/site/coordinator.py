"""The site coordinator: one process anywhere on the site network, a zenoh client.

| key (under `rebar/site/<site_id>/`) | kind        | payload                                  |
|-------------------------------------|-------------|------------------------------------------|
| `api/jobs`                          | queryable   | `SiteJobSpec` -> `SiteJobRecord`; none -> `SiteJobList` |
| `api/jobs/<job_id>`                 | queryable   | -> `SiteJobRecord`                       |
| `api/state`                         | queryable   | -> `SiteState`                           |
| `api/ties`                          | queryable   | `TieRecord` -> `TieAck` (the cells); none -> the ledger |
| `events/jobs/<job_id>`              | publisher   | `SiteEvent`                              |
| `state`                             | publisher   | `SiteState` (1 Hz)                       |

Cells are found by their liveliness tokens `rebar/<cell_id>/alive`; each is asked
`rebar/<cell_id>/api/site` (every reply: two service instances answering for one id is a
cell id claimed twice, and that cell gets no lease). One loop (`_step`, every
`period_s`) does everything that talks to cells, in this order: renew the leases due,
follow the zone jobs, take back the zones whose lease ran out, finish jobs, and give each
idle cell its next zone (`planner.next_zone`): journal the zone assigned with its next
epoch, grant the lease, submit the zone job with what the ledger says is tied or started
around it. Everything is journalled (`SiteJournal`) before it acts, so a restarted
coordinator picks its jobs up: a lease it may have renewed just before it stopped is
assumed to run a whole ttl from the restart, and renewed at once.

Over 500 lines on purpose: the loop's steps, the API's submit and the ledger share one lock
and the zones' invariants (a zone is assigned to one cell under its newest epoch, journalled
before the grant leaves; a `started` is acknowledged only under that epoch), so they stay
in one class; the choices are the planner's (`cell.site.planner`), the leases' arithmetic
the lease book's (`cell.site.leases`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from cell.jobs.registration import MATCH_TOL_M, STARTED_KEEPOUT_M
from cell.jobs.tie import TiedElsewhere
from cell.schemas import ErrorReply
from cell.service import (
    JSON,
    BadPayload,
    NotFound,
    RemoteError,
    Route,
    ServiceError,
    ask,
    find_route,
    json_depth,
    session_config,
    undeclare_all,
)
from cell.site.journal import SiteJournal
from cell.site.leases import LeaseBook, StaleEpoch
from cell.site.planner import (
    CellPlace,
    DuplicateCellId,
    OverlappingZones,
    UnknownZone,
    Zone,
    check_cages,
    check_reach,
    check_zones,
    hull,
    idle_occupied,
    next_zone,
    plan_blocks,
)
from cell.site.schemas import (
    CageGeometry,
    CellSiteInfo,
    LeaseAction,
    LeaseRequest,
    SiteCellView,
    SiteConfig,
    SiteEvent,
    SiteJobList,
    SiteJobRecord,
    SiteJobSpec,
    SiteJobState,
    SiteState,
    TieAck,
    TieRecord,
    ZoneAssignment,
    ZoneState,
    parse_request,
)
from rebar_common.errors import CellError

log = logging.getLogger(__name__)

MAX_PAYLOAD = 1_000_000
#: Cells are asked for their site descriptor this often (s): a second claimant of an id.
DISCOVERY_PERIOD_S = 2.0
#: A zone job's state is read this often (s).
POLL_PERIOD_S = 0.3
STATE_PERIOD_S = 1.0
#: A cell that refused a zone (or did not answer) is offered none for this long (s).
HANDOVER_COOLDOWN_S = 2.0
#: Weight of the newest zone in the measured speed (exponential mean).
SPEED_WEIGHT = 0.5


@dataclass
class _Cell:
    cell_id: str
    alive: bool = False
    instances: set[str] = field(default_factory=set)
    info: CellSiteInfo | None = None
    y_m: float = 0.0
    occupied: tuple[float, float] = (0.0, 0.0)
    zone_key: str | None = None
    dropped_s: float | None = None
    s_per_zone: float | None = None
    s_per_tie: float | None = None
    checked_s: float = -1e9
    polled_s: float = -1e9
    #: No zone is offered to the cell before this (after a refused hand-over).
    cooldown_until_s: float = -1e9

    @property
    def conflict(self) -> bool:
        return len(self.instances) > 1

    @property
    def usable(self) -> bool:
        return self.alive and self.info is not None and not self.conflict


class SiteCoordinator:
    def __init__(
        self,
        config: SiteConfig,
        *,
        zenoh_config: zenoh.Config | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.prefix = f"rebar/site/{config.site_id}"
        self.journal = SiteJournal(config.journal_path)
        self.book = LeaseBook(config.lease_ttl_s, config.clock_drift, clock)
        self._clock = clock
        self._zconf = zenoh_config
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="site-api")
        self.cells: dict[str, _Cell] = {}
        self.jobs: dict[str, SiteJobRecord] = {j.job_id: j for j in self.journal.jobs()}
        self._seq: dict[str, int] = {}
        speeds = self.journal.get_value("speeds", {})
        self._speeds: dict[str, float] = dict(speeds) if isinstance(speeds, dict) else {}
        self._routes = (
            Route("api/jobs", self._api_jobs),
            Route("api/jobs/<job_id>", self._api_job),
            Route("api/state", self._api_state),
            Route("api/ties", self._api_ties),
        )
        self._cages = {c.cage_id: c for c in config.cages}
        self._state_s = -1e9
        # A restart: every lease of an assigned zone may still run at its cell.
        for job in self.jobs.values():
            if job.state is not SiteJobState.RUNNING:
                continue
            for z in job.zones:
                if z.state is ZoneState.ASSIGNED and z.cell_id is not None:
                    self.book.assume_held(z.cell_id, z.zone_key, z.epoch)
                    cell = self._cell(z.cell_id)
                    cell.zone_key = z.zone_key
                    cell.y_m = 0.5 * (z.y0_m + z.y1_m)
                    log.warning(
                        "resuming: zone %s held by %s under epoch %d",
                        z.zone_key,
                        z.cell_id,
                        z.epoch,
                    )

    # -- lifecycle -----------------------------------------------------------------------

    def start(self) -> SiteCoordinator:
        z = self.config.zenoh
        conf = self._zconf or session_config(
            z.mode, list(z.listen) or None, list(z.connect) or None, config_file=z.config_file
        )
        self._session = zenoh.open(conf)
        s = self._session
        self._decls.append(s.declare_queryable(f"{self.prefix}/api/**", self._on_query))
        self._decls.append(
            s.liveliness().declare_subscriber("rebar/*/alive", self._on_alive, history=True)
        )
        self._thread = threading.Thread(target=self._loop, name="site-loop", daemon=True)
        self._thread.start()
        log.info("site coordinator %r up", self.config.site_id)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._pool.shutdown(wait=True, cancel_futures=True)
        undeclare_all(list(reversed(self._decls)))
        self._decls.clear()
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped
            self._session = None
        self.journal.close()

    def __enter__(self) -> SiteCoordinator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self) -> None:
        while not self._stop.wait(0.5):
            pass

    # -- discovery -----------------------------------------------------------------------

    def _cell(self, cell_id: str) -> _Cell:
        cell = self.cells.get(cell_id)
        if cell is None:
            cell = self.cells[cell_id] = _Cell(cell_id, s_per_zone=self._speeds.get(cell_id))
        return cell

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3 or parts[1] == "site":
            return
        with self._lock:
            cell = self._cell(parts[1])
            if sample.kind == zenoh.SampleKind.DELETE:
                cell.alive = False
                cell.dropped_s = self._clock()
                cell.instances.clear()
                log.warning("cell %s dropped off the site", cell.cell_id)
            else:
                cell.alive = True
                cell.dropped_s = None
                cell.checked_s = -1e9  # ask for its descriptor at once
                log.info("cell %s is on the site", cell.cell_id)

    def _discover(self, cell: _Cell) -> None:
        s = self._session
        if s is None:
            return
        infos: list[CellSiteInfo] = []
        try:
            replies = s.get(
                f"rebar/{cell.cell_id}/api/site",
                timeout=self.config.request_timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,
                target=zenoh.QueryTarget.ALL,
            )
            for reply in replies:
                if reply.ok is not None:
                    infos.append(CellSiteInfo.model_validate_json(reply.ok.payload.to_bytes()))
        except Exception as err:
            log.warning("cell %s: its site descriptor: %s", cell.cell_id, err)
            return
        with self._lock:
            cell.checked_s = self._clock()
            mine = [i for i in infos if i.site_id == self.config.site_id]
            if not mine:
                cell.info = None
                return
            was = cell.conflict
            cell.instances = {i.instance for i in mine}
            if cell.conflict and not was:
                log.error(
                    "cell id %r is claimed by %d services: no lease for it until one goes",
                    cell.cell_id,
                    len(cell.instances),
                )
            first = cell.info is None
            cell.info = mine[0]
            if first and cell.zone_key is None:
                cell.y_m = mine[0].site_y_m
                cell.occupied = idle_occupied(cell.y_m)

    # -- the API ---------------------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._pool.submit(self._answer, query)
        except RuntimeError:
            query.drop()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            body = self._handle(key, query.payload)
            query.reply(query.key_expr, json.dumps(body), encoding=JSON)
        except CellError as err:
            self._reply_err(query, err.code, str(err))
        except Exception as err:
            log.exception("site query %s failed", key)
            self._reply_err(query, "internal_error", f"{type(err).__name__}: {err}")
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

    @staticmethod
    def _reply_err(query: zenoh.Query, code: str, message: str) -> None:
        try:
            query.reply_err(json.dumps(ErrorReply.of(code, message).model_dump()), encoding=JSON)
        except Exception as err:
            log.error("could not send an error reply: %s", err)

    def _handle(self, key: str, payload: zenoh.ZBytes | None) -> dict[str, Any]:
        if any(c in key for c in "*$?"):
            raise BadPayload(f"wildcard queries are not served: {key!r}")
        rel = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else ""
        data: Any = None
        if payload is not None:
            if len(payload) > MAX_PAYLOAD:
                raise BadPayload(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD} bytes")
            raw = payload.to_bytes()
            if raw.strip():
                if json_depth(raw) > 32:
                    raise BadPayload("payload nests arrays/objects deeper than 32")
                try:
                    data = json.loads(raw)
                except (ValueError, RecursionError) as err:
                    raise BadPayload(f"payload is not JSON: {err}") from None
        found = find_route(self._routes, rel)
        if found is None:
            raise NotFound(f"no such site API key {key!r}")
        route, params = found
        return route.handler(data, **params)

    def _api_jobs(self, data: Any) -> dict[str, Any]:
        if data is None:
            with self._lock:
                return SiteJobList(jobs=list(self.jobs.values())).model_dump(mode="json")
        spec = parse_request(SiteJobSpec, data, "site job spec")
        return self.submit(spec).model_dump(mode="json")

    def _api_job(self, data: Any, job_id: str) -> dict[str, Any]:
        with self._lock:
            job = self.jobs.get(job_id)
            if job is None:
                raise NotFound(f"no site job {job_id!r}")
            return job.model_dump(mode="json")

    def _api_state(self, data: Any) -> dict[str, Any]:
        return self.state().model_dump(mode="json")

    def _api_ties(self, data: Any) -> dict[str, Any]:
        if data is None:
            return {
                "ties": [
                    {
                        "zone_key": r.zone_key,
                        "cell_id": r.cell_id,
                        "job_id": r.job_id,
                        "order": r.order,
                        "epoch": r.epoch,
                        "status": r.status,
                        "position_m": list(r.position_m),
                        "clock_s": r.clock_s,
                        "started_clock_s": r.started_clock_s,
                        "truth_site_m": r.truth_site_m,
                    }
                    for r in self.journal.ties()
                ]
            }
        rec = parse_request(TieRecord, data, "tie record")
        return self.record_tie(rec).model_dump(mode="json")

    # -- submitting ------------------------------------------------------------------------

    def submit(self, spec: SiteJobSpec) -> SiteJobRecord:
        """Validate and queue a site job; every refusal names the input and changes nothing."""
        zones = self._resolve(spec)
        with self._lock:
            running = {
                z.zone_key: j.job_id
                for j in self.jobs.values()
                if j.state is SiteJobState.RUNNING
                for z in j.zones
                if z.state in (ZoneState.PENDING, ZoneState.ASSIGNED)
            }
            taken = [
                Zone(z.zone_key, z.y0_m, z.y1_m)
                for j in self.jobs.values()
                for z in j.zones
                if z.zone_key in running
            ]
            try:
                check_zones([*zones, *taken])
            except OverlappingZones as err:
                raise OverlappingZones(
                    f"{err} (a running job holds the zones it overlaps)"
                ) from None
            conflicts = sorted(c.cell_id for c in self.cells.values() if c.alive and c.conflict)
            if conflicts:
                raise DuplicateCellId(
                    f"cell id {conflicts[0]!r} is claimed by more than one service on the "
                    "site: no job is started until only one answers for it"
                )
            places = self._places()
            check_reach(zones, places)
            blocks = plan_blocks(zones, places)
            owner = {k: cid for cid, keys in blocks.items() for k in keys}
            now = time.time()
            job = SiteJobRecord(
                job_id=uuid.uuid4().hex[:12],
                spec=spec.model_dump(mode="json"),
                zones=[
                    ZoneAssignment(
                        zone_key=z.key, y0_m=z.y0_m, y1_m=z.y1_m, planned_cell=owner.get(z.key)
                    )
                    for z in sorted(zones, key=lambda z: z.y0_m)
                ],
                progress={"done": 0, "total": len(zones)},
                created_s=now,
                updated_s=now,
            )
            self.jobs[job.job_id] = job
            self.journal.put_job(job)
            self._emit(job, "job", message=f"{len(zones)} zones over {len(blocks)} cells")
            return job.model_copy(deep=True)

    def _resolve(self, spec: SiteJobSpec) -> list[Zone]:
        if spec.new_cages:
            check_cages(spec.new_cages)
        cages: dict[str, CageGeometry] = dict(self._cages)
        for c in spec.new_cages:
            if c.cage_id in cages:
                raise OverlappingZones(
                    f"new cage {c.cage_id!r}: the site has a cage of that id already"
                )
            cages[c.cage_id] = c
        out: dict[str, Zone] = {}
        for cid in [*spec.cages, *(c.cage_id for c in spec.new_cages)]:
            cage = cages.get(cid)
            if cage is None:
                raise UnknownZone(f"cage {cid!r}: no such cage on the site ({sorted(cages)})")
            for z in cage.zones:
                out[f"{cid}/{z.zone_id}"] = Zone(f"{cid}/{z.zone_id}", z.y0_m, z.y1_m)
        for key in spec.zones:
            cid, _, zid = key.partition("/")
            cage = cages.get(cid)
            geo = next((z for z in cage.zones if z.zone_id == zid), None) if cage else None
            if geo is None:
                raise UnknownZone(f"zone {key!r}: no such zone (expected <cage_id>/<zone_id>)")
            out[key] = Zone(key, geo.y0_m, geo.y1_m)
        return list(out.values())

    # -- the ledger ------------------------------------------------------------------------

    def record_tie(self, rec: TieRecord) -> TieAck:
        """A cell's tie record. A `started` is acknowledged only under the zone's current
        epoch, from the cell holding the zone, with its lease running; a result is always
        journalled (the tie happened) and acknowledged."""
        with self._lock:
            zone = self._zone(rec.zone_id)
            current = self.journal.epoch(rec.zone_id)
            if rec.status == "started":
                if zone is None or zone.state is not ZoneState.ASSIGNED:
                    raise StaleEpoch(
                        f"tie in zone {rec.zone_id!r} under epoch {rec.epoch}: the zone is not "
                        "assigned (done, failed or taken back)"
                    )
                if rec.epoch != current or zone.cell_id != rec.cell_id:
                    raise StaleEpoch(
                        f"tie in zone {rec.zone_id!r} by {rec.cell_id} under epoch {rec.epoch}: "
                        f"the zone is held by {zone.cell_id} under epoch {current}"
                    )
                if self.book.expired(rec.zone_id):
                    raise StaleEpoch(
                        f"tie in zone {rec.zone_id!r} under epoch {rec.epoch}: its lease has run "
                        "out at the coordinator"
                    )
                self._check_not_tied(rec)
            self.journal.record_tie(rec.zone_id, rec)
            if zone is not None and rec.status == "ok":
                zone.tied = sum(1 for r in self.journal.ties(rec.zone_id) if r.status == "ok")
            return TieAck(accepted=True, zone_id=rec.zone_id, epoch=rec.epoch)

    def _check_not_tied(self, rec: TieRecord) -> None:
        """The ledger's last word on a crossing: a `started` is refused (`TiedElsewhere`)
        where another zone job's record lies within MATCH_TOL_M (STARTED_KEEPOUT_M of a
        `started` one), in the site frame as the cells reckon it. The zone job's `prior`
        should have left it out; this is for what a registration or a seam missed."""
        p = np.asarray(rec.position_m, dtype=np.float64)
        for r in self.journal.ties():
            if r.job_id == rec.job_id and r.cell_id == rec.cell_id:
                continue
            tol = STARTED_KEEPOUT_M if r.status == "started" else MATCH_TOL_M
            d = float(np.linalg.norm(np.asarray(r.position_m) - p))
            if d <= tol and r.status in ("started", "ok"):
                raise TiedElsewhere(
                    f"crossing at {np.round(p, 3).tolist()} m (site frame) is {r.status} by "
                    f"{r.cell_id} (zone {r.zone_key}, job {r.job_id}) {d:.3f} m away"
                )

    def _zone(self, zone_key: str) -> ZoneAssignment | None:
        found = self._job_zone(zone_key)
        return None if found is None else found[1]

    def _job_zone(self, zone_key: str) -> tuple[SiteJobRecord, ZoneAssignment] | None:
        with self._lock:
            for job in self.jobs.values():
                if job.state is not SiteJobState.RUNNING:
                    continue
                for z in job.zones:
                    if z.zone_key == zone_key:
                        return job, z
        return None

    # -- the loop --------------------------------------------------------------------------

    def _loop(self) -> None:
        while not self._stop.wait(self.config.period_s):
            try:
                self._step()
            except Exception:
                log.exception("site loop step failed")

    def _step(self) -> None:
        now = self._clock()
        with self._lock:
            stale = [
                c for c in self.cells.values() if c.alive and now - c.checked_s > DISCOVERY_PERIOD_S
            ]
        for cell in stale:
            self._discover(cell)
        self._renew()
        self._follow()
        self._take_back()
        self._finish_jobs()
        self._assign()
        if now - self._state_s >= STATE_PERIOD_S:
            self._state_s = now
            self._put("state", self.state().model_dump(mode="json"))

    def _lease(
        self, cell_id: str, zone_key: str, epoch: int, action: LeaseAction
    ) -> dict[str, Any]:
        req = LeaseRequest(
            site_id=self.config.site_id,
            zone_id=zone_key,
            epoch=epoch,
            action=action,
            ttl_s=self.config.lease_ttl_s,
        )
        return self._ask(f"rebar/{cell_id}/api/lease", json.dumps(req.model_dump(mode="json")))

    def _ask(self, key: str, payload: str | None) -> dict[str, Any]:
        s = self._session
        if s is None:
            raise ServiceError("the coordinator is not running")
        return ask(s, key, payload, self.config.request_timeout_s)

    def _renew(self) -> None:
        for lease in self.book.due():
            with self._lock:
                cell = self.cells.get(lease.cell_id)
                if cell is None or not cell.alive:
                    continue  # a dropped cell keeps its lease until it runs out
            try:
                self._lease(lease.cell_id, lease.zone_key, lease.epoch, "renew")
                self.book.confirmed(lease.cell_id, lease.zone_key, lease.epoch, self._clock())
            except RemoteError as err:
                # Not held (it ran out, the cell restarted, or the grant never reached it
                # before a restart of the coordinator): the cell checks its lease before
                # every tie, so it ties there no more. The zone goes back at once; where
                # the cell stands nobody else enters (the planner's obstacle rule).
                log.warning("renewal of %s at %s refused: %s", lease.zone_key, lease.cell_id, err)
                lease.renew_at_s = lease.expires_s
                found = self._job_zone(lease.zone_key)
                if found is not None and found[1].cell_id == lease.cell_id:
                    self._zone_back(*found, f"{lease.cell_id}: renewal refused: {err.code}")
            except ServiceError:
                lease.renew_at_s = self._clock() + self.config.period_s * 3

    def _assigned(self, keep: Callable[[Any], bool]) -> list[tuple[Any, Any]]:
        """(job, zone) of the running jobs' assigned zones that `keep` selects."""
        with self._lock:
            return [
                (job, z)
                for job in self.jobs.values()
                if job.state is SiteJobState.RUNNING
                for z in job.zones
                if z.state is ZoneState.ASSIGNED and keep(z)
            ]

    def _follow(self) -> None:
        now = self._clock()
        todo = self._assigned(lambda z: z.cell_id is not None)
        self._follow_attempts(now)
        for job, z in todo:
            assert z.cell_id is not None
            cell = self.cells.get(z.cell_id)
            if cell is None or not cell.alive or now - cell.polled_s < POLL_PERIOD_S:
                continue
            cell.polled_s = now
            try:
                if z.cell_job_id is None:
                    rec = self._find_zone_job(z)
                    if rec is None:
                        continue
                else:
                    rec = self._ask(f"rebar/{z.cell_id}/api/jobs/{z.cell_job_id}", None)
            except RemoteError as err:
                if err.code == "not_found":
                    self._zone_back(job, z, f"its job is gone from {z.cell_id}", job_ended=True)
                continue
            except ServiceError:
                continue
            self._on_cell_job(job, z, rec)

    def _follow_attempts(self, now: float) -> None:
        """The clock time of attempts taken back before their job ended (a refused
        renewal, a lapsed lease): added to the zone's `spent_s` once they end."""
        with self._lock:
            todo = [
                (z, attempt)
                for job in self.jobs.values()
                for z in job.zones
                for attempt in z.open_attempts
            ]
        for z, attempt in todo:
            cell_id, job_id = attempt
            cell = self.cells.get(cell_id)
            if cell is None or not cell.alive:
                continue
            try:
                rec = self._ask(f"rebar/{cell_id}/api/jobs/{job_id}", None)
            except CellError:
                continue
            if rec.get("state") not in ("done", "failed", "cancelled"):
                continue
            span = list(rec.get("results", {}).get("clock_span_s", []))
            with self._lock:
                if len(span) == 2:
                    z.spent_s += float(span[1]) - float(span[0])
                z.open_attempts.remove(attempt)

    def _find_zone_job(self, z: ZoneAssignment) -> dict[str, Any] | None:
        """After a restart between the grant and the submit's answer: the cell's zone job
        under this epoch, if it took one."""
        jobs = self._ask(f"rebar/{z.cell_id}/api/jobs", None)["jobs"]
        for rec in jobs:
            spec = rec.get("spec", {})
            if (
                rec.get("kind") == "zone"
                and spec.get("zone_id") == z.zone_key
                and spec.get("epoch") == z.epoch
            ):
                with self._lock:
                    z.cell_job_id = str(rec["job_id"])
                return dict(rec)
        return None

    def _on_cell_job(self, job: SiteJobRecord, z: ZoneAssignment, rec: dict[str, Any]) -> None:
        state = rec.get("state")
        if state not in ("done", "failed", "cancelled"):
            return
        span = list(rec.get("results", {}).get("clock_span_s", []))
        with self._lock:
            z.clock_span_s = [float(v) for v in span]
            if len(span) == 2:
                z.spent_s += float(span[1]) - float(span[0])
            cell_id = z.cell_id
        assert cell_id is not None
        try:
            self._lease(cell_id, z.zone_key, z.epoch, "release")
        except CellError as err:
            log.warning("release of %s at %s: %s", z.zone_key, cell_id, err)
        with self._lock:
            self.book.drop(z.zone_key)
            cell = self.cells.get(cell_id)
            if cell is not None and cell.zone_key == z.zone_key:
                cell.zone_key = None
                cell.occupied = (z.y0_m, z.y1_m)
            if state == "done":
                z.state = ZoneState.DONE
                z.finished_s = time.time()
                z.tied = sum(1 for r in self.journal.ties(z.zone_key) if r.status == "ok")
                self._measure(cell_id, z, rec)
                self._save(job, "zone", z, f"zone {z.zone_key} done by {cell_id}")
            else:
                self._zone_back(job, z, f"{cell_id}: {rec.get('reason')}", job_ended=True)

    def _measure(self, cell_id: str, z: ZoneAssignment, rec: dict[str, Any]) -> None:
        """The cell's speed: its clock's seconds for a zone (and per tie), from zones it
        tied from the start."""
        if len(z.clock_span_s) != 2 or z.history:
            return
        took = z.clock_span_s[1] - z.clock_span_s[0]
        ties = sum(
            1 for r in self.journal.ties(z.zone_key) if r.status == "ok" and r.cell_id == cell_id
        )
        cell = self._cell(cell_id)
        if took <= 0:
            return
        cell.s_per_zone = (
            took
            if cell.s_per_zone is None
            else (SPEED_WEIGHT * took + (1 - SPEED_WEIGHT) * cell.s_per_zone)
        )
        if ties:
            cell.s_per_tie = took / ties
        self._speeds[cell_id] = cell.s_per_zone
        self.journal.put_value("speeds", self._speeds)

    def _zone_back(
        self, job: SiteJobRecord, z: ZoneAssignment, why: str, job_ended: bool = False
    ) -> None:
        """The zone goes back to the pool (or fails, after max_attempts)."""
        with self._lock:
            if z.cell_id is not None:
                z.history.append(z.cell_id)
                if z.cell_job_id is not None and not job_ended:
                    # Taken back before its job ended: its clock time is fetched later.
                    z.open_attempts.append([z.cell_id, z.cell_job_id])
                cell = self.cells.get(z.cell_id)
                if cell is not None and cell.zone_key == z.zone_key:
                    cell.zone_key = None
            self.book.drop(z.zone_key)
            z.attempts += 1
            z.reason = why
            z.cell_id, z.cell_job_id = None, None
            if z.attempts >= self.config.max_attempts:
                z.state = ZoneState.FAILED
            else:
                z.state = ZoneState.PENDING
                job.reassignments += 1
            self._save(job, "zone", z, f"zone {z.zone_key} back: {why}")

    def _take_back(self) -> None:
        """Zones whose lease ran out (their cell dropped off, or could not be renewed)."""
        todo = self._assigned(lambda z: self.book.expired(z.zone_key))
        for job, z in todo:
            cell = self.cells.get(z.cell_id or "")
            if cell is not None and cell.alive:
                # Alive but not renewed: its job stops at its next tie (lease_lost) and is
                # followed to its end; the zone is taken back then, where the cell stands.
                try:
                    rec = (
                        self._ask(f"rebar/{z.cell_id}/api/jobs/{z.cell_job_id}", None)
                        if z.cell_job_id
                        else None
                    )
                except CellError:
                    rec = None
                if rec is not None and rec.get("state") not in ("done", "failed", "cancelled"):
                    continue
                if rec is not None:
                    self._on_cell_job(job, z, rec)
                    continue
            self._zone_back(job, z, f"the lease of {z.cell_id} under epoch {z.epoch} ran out")

    def _finish_jobs(self) -> None:
        with self._lock:
            for job in self.jobs.values():
                if job.state is not SiteJobState.RUNNING:
                    continue
                states = [z.state for z in job.zones]
                done = sum(1 for s in states if s is ZoneState.DONE)
                job.progress = {"done": done, "total": len(states)}
                if all(s in (ZoneState.DONE, ZoneState.FAILED) for s in states):
                    failed = [z.zone_key for z in job.zones if z.state is ZoneState.FAILED]
                    job.state = SiteJobState.FAILED if failed else SiteJobState.DONE
                    job.reason = f"zones failed: {', '.join(failed)}" if failed else None
                    self._save(job, "job", None, f"job {job.state.value}")

    def _places(self) -> list[CellPlace]:
        """Every cell present on the line: usable ones, and dropped ones whose lease runs."""
        out = []
        for c in self.cells.values():
            present = c.usable or (c.zone_key is not None and not self.book.expired(c.zone_key))
            if not present or c.info is None:
                continue
            out.append(
                CellPlace(
                    c.cell_id,
                    c.y_m,
                    (float(c.info.reach_y_m[0]), float(c.info.reach_y_m[1])),
                    occupied=c.occupied,
                    busy=c.zone_key is not None,
                    s_per_zone=c.s_per_zone,
                )
            )
        return out

    def _assign(self) -> None:
        with self._lock:
            jobs = [j for j in self.jobs.values() if j.state is SiteJobState.RUNNING]
            if not jobs:
                return
            places = {p.cell_id: p for p in self._places()}
            pending: dict[str, Zone] = {}
            zone_of: dict[str, tuple[SiteJobRecord, ZoneAssignment]] = {}
            owners: dict[str, str | None] = {}
            for job in jobs:
                for z in job.zones:
                    zone_of[z.zone_key] = (job, z)
                    if z.state is ZoneState.PENDING:
                        pending[z.zone_key] = Zone(z.zone_key, z.y0_m, z.y1_m)
                    if z.state in (ZoneState.PENDING, ZoneState.ASSIGNED):
                        owner = z.planned_cell
                        owners[z.zone_key] = owner if owner in places else None
                        if owner in places:
                            places[owner].block.append(z.zone_key)
            for p in places.values():
                p.block.sort(key=lambda k: zone_of[k][1].y0_m)
            now = self._clock()
            idle = [
                c
                for c in self.cells.values()
                if c.usable
                and c.zone_key is None
                and c.cell_id in places
                and c.cooldown_until_s <= now
            ]
        for cell in sorted(idle, key=lambda c: c.y_m):
            with self._lock:
                me = places[cell.cell_id]
                others = [p for cid, p in places.items() if cid != cell.cell_id]
                key = next_zone(me, pending, others, self.config.working_gap_m, owners)
                if key is None:
                    continue
                job, z = zone_of[key]
                epoch = self.journal.next_epoch(key)
                # Journalled before the grant leaves: a restart never loses who may hold it.
                z.state, z.cell_id, z.epoch, z.cell_job_id = (
                    ZoneState.ASSIGNED,
                    cell.cell_id,
                    epoch,
                    None,
                )
                z.assigned_s = time.time()
                self.journal.put_job(job)
                prior = self._prior(z)
            if not self._hand_over(job, z, cell, prior):
                continue
            with self._lock:
                pending.pop(key, None)
                sweep = hull(cell.y_m, Zone(key, z.y0_m, z.y1_m))
                cell.zone_key = key
                cell.y_m = 0.5 * (z.y0_m + z.y1_m)
                cell.occupied = sweep
                me.y_m, me.occupied, me.busy = cell.y_m, sweep, True
                self._save(job, "zone", z, f"zone {key} to {cell.cell_id} under epoch {epoch}")

    def _hand_over(
        self, job: SiteJobRecord, z: ZoneAssignment, cell: _Cell, prior: list[dict[str, Any]]
    ) -> bool:
        """Grant the lease and submit the zone job; on a failure the zone goes back."""
        try:
            self._lease(cell.cell_id, z.zone_key, z.epoch, "grant")
            self.book.confirmed(cell.cell_id, z.zone_key, z.epoch, self._clock())
            spec = {
                "kind": "zone",
                "site_id": self.config.site_id,
                "zone_id": z.zone_key,
                "epoch": z.epoch,
                "centre_y_m": 0.5 * (z.y0_m + z.y1_m),
                "width_m": z.y1_m - z.y0_m,
                "seam_m": self.config.seam_m,
                "prior": prior,
            }
            max_count = job.spec.get("max_count")
            if max_count is not None:
                spec["max_count"] = max_count
            rec = self._ask(f"rebar/{cell.cell_id}/api/jobs", json.dumps(spec))
        except CellError as err:
            log.warning("zone %s to %s: %s", z.zone_key, cell.cell_id, err)
            try:
                self._lease(cell.cell_id, z.zone_key, z.epoch, "release")
            except CellError:
                pass
            with self._lock:
                self.book.drop(z.zone_key)
                z.state, z.cell_id = ZoneState.PENDING, None
                self.journal.put_job(job)
                cell.cooldown_until_s = self._clock() + HANDOVER_COOLDOWN_S
            return False
        with self._lock:
            z.cell_job_id = str(rec["job_id"])
        return True

    def _prior(self, z: ZoneAssignment) -> list[dict[str, Any]]:
        """What the ledger holds tied or started in and around the zone (any cell, any
        epoch), for the zone job to leave out."""
        m = self.config.prior_margin_m
        out = []
        for r in self.journal.ties():
            if z.y0_m - m <= r.position_m[1] <= z.y1_m + m and r.status in (
                "started",
                "ok",
                "jam",
                "no_wire",
                "timeout",
                "fault",
                "aborted",
            ):
                out.append({"position_m": list(r.position_m), "status": r.status})
        return out

    # -- state and events --------------------------------------------------------------------

    def state(self) -> SiteState:
        with self._lock:
            cells = [
                SiteCellView(
                    cell_id=c.cell_id,
                    alive=c.alive,
                    conflict=c.conflict,
                    site_y_m=c.y_m if c.info is not None else None,
                    reach_y_m=list(c.info.reach_y_m) if c.info is not None else [],
                    zone_key=c.zone_key,
                    s_per_tie=c.s_per_tie,
                )
                for c in sorted(self.cells.values(), key=lambda c: c.cell_id)
            ]
            running = sum(1 for j in self.jobs.values() if j.state is SiteJobState.RUNNING)
        return SiteState(
            site_id=self.config.site_id, cells=cells, jobs_running=running, stamp_s=time.time()
        )

    def _save(
        self, job: SiteJobRecord, kind: str, zone: ZoneAssignment | None, message: str
    ) -> None:
        job.updated_s = time.time()
        self.journal.put_job(job)
        log.info("site job %s: %s", job.job_id, message)
        self._emit(job, kind, zone, message)

    def _emit(
        self, job: SiteJobRecord, kind: str, zone: ZoneAssignment | None = None, message: str = ""
    ) -> None:
        seq = self._seq.get(job.job_id, 0) + 1
        self._seq[job.job_id] = seq
        ev = SiteEvent(
            job_id=job.job_id,
            seq=seq,
            type=kind,  # type: ignore[arg-type]
            zone=zone,
            state=job.state,
            message=message,
            stamp_s=time.time(),
        )
        self._put(f"events/jobs/{job.job_id}", ev.model_dump(mode="json"))

    def _put(self, suffix: str, payload: dict[str, Any]) -> None:
        s = self._session
        if s is None:
            return
        try:
            s.put(f"{self.prefix}/{suffix}", json.dumps(payload), encoding=JSON)
        except Exception as err:
            log.error("publishing %s failed: %s", suffix, err)
