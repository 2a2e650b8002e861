"""The site zone job (`kind: "zone"`): one zone of a site's cage under a lease of the
site's coordinator (`cell.site`, docs/site.md).

- The lease is checked before anything moves.
- Where the zone's centre is not in front of the base, dock where it stands (the cage
  surface the base move is checked against), drive along the cage to face it (`moving`).
- Dock, perceive and tie the zone's band (widened by `seam_m` each side): before every tie
  the site link checks the lease (the job's epoch, held, with `lease_guard_s` left) and
  has the site's ledger journal the tie `started` (it holds while the ledger is out of
  reach and its lease lasts); after every tie it sends the result.
- What other cells tied or started here (`spec.prior`, from the ledger) is never tied again
  (`tie.adopt_prior`).

A lease that lapses or is refused ends the job `failed` with reason `lease_lost: ...`;
the coordinator gives the zone to a cell that holds a new epoch.
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cell.jobs.context import CAGE_FRONT_M, JobContext
from cell.jobs.dock import dock
from cell.jobs.move import move_along
from cell.jobs.records import MoveRecord
from cell.jobs.states import Aborted
from cell.jobs.tie import tie_zone
from cell.schemas import JobState, ZoneJobSpec
from motion.collision import CagePlane
from rebar_common.errors import CellError

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]

#: Closer than this to the zone's centre the base does not drive (m).
TRAVEL_MIN_M = 0.02


class LeaseGone(CellError):
    """The site link's refusal to tie (a lease not held, run out or fenced off)."""

    code = "lease_lost"


class ZoneLink(Protocol):
    """What a zone job needs of the site (the cell service's `cell.site.link.SiteLink`)."""

    def site_y_m(self) -> float: ...

    def moved(self, lateral_m: float) -> None: ...

    def check_lease(self, spec: ZoneJobSpec) -> None: ...

    def before_tie(self, spec: ZoneJobSpec, ctx: JobContext, order: int, pos_site: F64) -> None: ...

    def after_tie(
        self, spec: ZoneJobSpec, ctx: JobContext, order: int, pos_site: F64, status: str
    ) -> None: ...


def cage_to_site(spec: ZoneJobSpec, p_cage: F64) -> F64:
    """A position in the zone job's cage frame (the base docked in front of the zone's
    centre) as the site's ledger holds it: y along the cage in the site frame."""
    p = np.asarray(p_cage, dtype=np.float64)
    return np.array([p[0], p[1] + spec.centre_y_m, p[2]])


def site_to_cage(spec: ZoneJobSpec, p_site: F64) -> F64:
    p = np.asarray(p_site, dtype=np.float64)
    return np.array([p[0], p[1] - spec.centre_y_m, p[2]])


def site_zone(ctx: JobContext, spec: ZoneJobSpec, link: ZoneLink) -> None:
    rec, lock = ctx.rec, ctx.machine.lock
    t0 = ctx.cell.now_s()
    with lock:
        if not rec.results.clock_span_s:
            rec.results.clock_span_s = [t0, t0]
        ctx.save()
    try:
        _run(ctx, spec, link)
    finally:
        # Also when the zone stops: the site counts the clock time of every attempt.
        with lock:
            rec.results.clock_span_s = [rec.results.clock_span_s[0], ctx.cell.now_s()]
            ctx.save()


def _run(ctx: JobContext, spec: ZoneJobSpec, link: ZoneLink) -> None:
    rec, lock = ctx.rec, ctx.machine.lock
    _lease_or_abort(link, spec)

    def gate(order: int, p_cage: F64) -> None:
        # TiedElsewhere (the ledger holds the crossing tied by another job) goes through:
        # the tie step reports the crossing skipped and the zone goes on.
        try:
            link.before_tie(spec, ctx, order, cage_to_site(spec, p_cage))
        except LeaseGone as err:
            raise Aborted(JobState.FAILED, f"lease_lost: {err}") from None

    def done(order: int, p_cage: F64, status: str) -> None:
        link.after_tie(spec, ctx, order, cage_to_site(spec, p_cage), status)

    ctx.tie_gate, ctx.tie_done = gate, done
    if rec.results.zones_done == 0:
        lateral = spec.centre_y_m - link.site_y_m()
        moving = MoveRecord.read(ctx.journal, ctx.job_id) is not None
        if abs(lateral) > TRAVEL_MIN_M or moving:
            log.info("job %s: to zone %s, %.3f m along the cage", ctx.job_id, spec.zone_id, lateral)
            if not moving:
                # Docked, the cage's front is where the dock put it: the surface the drive
                # along the cage is clearance-checked against.
                dock(ctx, spec, 0)
                ctx.robot.cage_front = docked_front(ctx, spec)
            ctx.check()
            ctx.machine.transition(JobState.MOVING)
            move_along(ctx, 0, lateral)
            link.moved(lateral)
            MoveRecord.clear(ctx.journal, ctx.job_id)
        _lease_or_abort(link, spec)
        dock(ctx, spec, 0)
        prior = [
            (site_to_cage(spec, np.asarray(p.position_m, dtype=np.float64)), p.status)
            for p in spec.prior
        ]
        tie_zone(
            ctx,
            0,
            spec.max_count,
            band_m=spec.width_m + 2.0 * spec.seam_m,
            prior_cage_m=prior,
        )
        with lock:
            rec.results.zones_done = 1


def docked_front(ctx: JobContext, spec: ZoneJobSpec) -> CagePlane:
    """The cage's front surface in the base frame of a base docked `standoff` from the
    front layer, facing it: the bars' front CAGE_FRONT_M before the layer, normal toward
    the robot."""
    standoff = spec.standoff_m if spec.standoff_m is not None else ctx.cell.standoff_m
    return CagePlane(np.array([standoff - CAGE_FRONT_M, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))


def _lease_or_abort(link: ZoneLink, spec: ZoneJobSpec) -> None:
    try:
        link.check_lease(spec)
    except LeaseGone as err:
        raise Aborted(JobState.FAILED, f"lease_lost: {err}") from None
