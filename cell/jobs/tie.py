"""The tie step: one zone through `perceiving`, `planning` and `tying`.

- perceiving: perceive from the survey pose; in a cage zone keep the crossings of the
  zone's band (and seam margin) that no other zone of the job tied (`registration`); match
  what the journal says this zone tied or started already (a resumed job) and leave it out.
- planning: place the cage planes, plan the rest with `motion.plan.plan_tying` (what is
  unreachable is `skipped` with the planner's reason), set the progress total.
- tying: stream the segments to the arm; at each tie journal the intersection `started`,
  trigger the tool, journal and report the result; a failed tie stops the job. Back to
  the survey pose at the end.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.jobs.context import CAGE_FRONT_M, JobContext, Perceived
from cell.jobs.records import TieOutcome, ZoneCapture
from cell.jobs.registration import journal_orders, match_prior, select_zone, tied_in_other_zones
from cell.jobs.states import Aborted
from cell.journal import TieRow
from cell.schemas import IntersectionResult, JobRecord, JobState, Progress
from drivers.interfaces import TieStatus
from motion.collision import CagePlane
from motion.plan import PlanOptions, TyingPlan, plan_tying
from perception.pipeline import PerceivedIntersection, PerceptionResult
from rebar_common.errors import JobError

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]


@dataclass
class ZoneOutcome:
    """What one zone's tie pass produced, kept for the demo's report."""

    zone: int
    perception: PerceptionResult | None
    plan: TyingPlan | None
    base_T_cam: F64 | None
    q_capture: F64 | None
    frame: Any = None


@dataclass
class _Zone:
    """A zone's crossings through the step (perception order, base frame)."""

    zone: int
    seen: Perceived
    items: list[PerceivedIntersection]
    poses: list[F64]
    prior: list[TieRow] = field(default_factory=list)
    done_idx: dict[int, TieRow] = field(default_factory=dict)
    todo: list[int] = field(default_factory=list)
    #: perception order -> journal key, where they differ (see `journal_orders`).
    jord: dict[int, int] = field(default_factory=dict)


def tie_zone(
    ctx: JobContext,
    zone: int,
    max_count: int | None,
    band_m: float | None,
    seam_side: float = 0.0,
) -> None:
    """Tie one zone (`band_m` None: everything in view, a `tie` job)."""
    z = _perceive(ctx, zone, band_m, seam_side)
    _match_journal(ctx, z, max_count)
    plan, order_of, pos_of = _plan(ctx, z)
    _tie_all(ctx, z, plan, order_of, pos_of)
    ctx.move_arm_to(ctx.cell.q_survey, "survey")


# -- perceiving ------------------------------------------------------------------------


def _perceive(ctx: JobContext, zone: int, band_m: float | None, seam_side: float) -> _Zone:
    ctx.check()
    ctx.machine.transition(JobState.PERCEIVING)
    seen = ctx.perceive()
    items = [i for i in seen.result.intersections if i.cam_T_obj is not None]
    if not items:
        raise JobError(
            "perception: no intersections with a pose ("
            + "; ".join(seen.result.diagnostics or ["nothing detected"])
            + ")"
        )
    b_T_c = seen.base_T_cam
    poses: list[F64] = [b_T_c @ i.cam_T_obj for i in items if i.cam_T_obj is not None]
    if band_m is not None:  # a cage zone: only the band in front of the base
        elsewhere = _tied_in_other_zones(ctx, zone, [T[:3, 3] for T in poses])
        keep, dropped = select_zone([T[:3, 3] for T in poses], band_m, seam_side, elsewhere)
        items = [items[k] for k in keep]
        poses = [poses[k] for k in keep]
        if dropped:
            log.info(
                "job %s zone %d: %d crossings at the seam were tied in another zone",
                ctx.job_id,
                zone,
                dropped,
            )
            with ctx.machine.lock:
                ctx.rec.results.tied_in_other_zone += dropped
                ctx.save()
    return _Zone(zone, seen, items, poses)


def _tied_in_other_zones(ctx: JobContext, zone: int, seen_m: list[F64]) -> list[F64]:
    """Journal this zone's capture, then carry the other zones' ties into its frame."""
    odo = ctx.cell.base.odometry()
    ZoneCapture((odo.x_m, odo.y_m, odo.yaw_rad), [p.tolist() for p in seen_m]).write(
        ctx.journal, ctx.job_id, zone
    )
    by_zone: dict[int, list[TieRow]] = {}
    for row in ctx.journal.ties(ctx.job_id):
        if row.zone != zone:
            by_zone.setdefault(row.zone, []).append(row)
    captures = {j: ZoneCapture.read(ctx.journal, ctx.job_id, j) for j in by_zone}
    carried, missing = tied_in_other_zones(odo.odom_T_base, seen_m, by_zone, captures)
    for j in missing:
        log.warning("job %s: zone %d has no journalled odometry: not matched", ctx.job_id, j)
    out: list[F64] = []
    for c in carried:
        log.info(
            "job %s zone %d: zone %d carried over by odometry, corrected by %s m",
            ctx.job_id,
            zone,
            c.zone,
            np.round(c.shift_m, 4).tolist(),
        )
        out.extend(c.ties_m)
    return out


def _match_journal(ctx: JobContext, z: _Zone, max_count: int | None) -> None:
    """Resume: intersections already tied (or started: the tool may have fired) are
    matched by position and never tied again."""
    z.prior = ctx.journal.ties(ctx.job_id, z.zone)
    z.done_idx = match_prior([T[:3, 3] for T in z.poses], z.prior)
    z.todo = [k for k in range(len(z.poses)) if k not in z.done_idx]
    if max_count is not None:
        n_before = sum(1 for row in z.prior if row.status in ("ok", "started"))
        z.todo = z.todo[: max(0, max_count - max(n_before, len(z.done_idx)))]
    rec = ctx.rec
    with ctx.machine.lock:
        # This zone's results are rebuilt from the journal (a resumed job re-perceives).
        rec.results.intersections = [r for r in rec.results.intersections if r.zone != z.zone]
        for row in z.done_idx.values():
            rec.results.intersections.append(result_from_row(row))
        recount(rec)
        ctx.save()


# -- planning --------------------------------------------------------------------------


def _plan(ctx: JobContext, z: _Zone) -> tuple[TyingPlan, dict[int, int], dict[int, F64]]:
    cell, rec, result, b_T_c = ctx.cell, ctx.rec, z.seen.result, z.seen.base_T_cam
    ctx.check()
    ctx.machine.transition(JobState.PLANNING)
    n_b = b_T_c[:3, :3] @ np.asarray(result.plane.n) if result.plane is not None else None
    cage_plane = None
    if n_b is not None and z.poses:
        p0 = np.mean([T[:3, 3] for T in z.poses], axis=0)
        # The tool reaches into the front layer to tie, so the tying plan's cage starts
        # behind the crossings; the moves around it keep clear of the bars' front.
        cage_plane = CagePlane(p0 - 0.02 * n_b, n_b)
        ctx.robot.cage_front = CagePlane(p0 + CAGE_FRONT_M * n_b, n_b)
    q_start = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
    t0 = time.perf_counter()
    plan = plan_tying(
        cell.robot,
        [z.poses[k] for k in z.todo],
        q_start,
        cage=cage_plane,
        options=PlanOptions(return_to_start=False),
        ik=cell.ik,
        # One checker for the plans and the survey moves (plan_tying places its cage).
        checker=ctx.collision_checker(),
        rng=np.random.default_rng(z.zone),
    )
    plan_s = time.perf_counter() - t0
    if ctx.on_zone is not None:
        ctx.on_zone(
            ctx.job_id,
            ZoneOutcome(z.zone, result, plan, b_T_c, z.seen.q_rad, z.seen.frame),
        )
    order_of = {j: z.items[k].order for j, k in enumerate(z.todo)}
    z.jord = journal_orders(list(order_of.values()), {row.order for row in z.prior})
    pos_of = {j: z.poses[k][:3, 3] for j, k in enumerate(z.todo)}
    with ctx.machine.lock:
        for s in plan.skipped:
            rec.results.intersections.append(
                IntersectionResult(
                    zone=z.zone,
                    order=order_of[s.intersection],
                    position_base_m=[float(v) for v in pos_of[s.intersection]],
                    tie="skipped",
                    message=s.reason,
                )
            )
        earlier = sum(
            1 for r in rec.results.intersections if r.zone < z.zone and r.tie != "skipped"
        )
        rec.progress = Progress(
            done=rec.progress.done, total=earlier + len(z.done_idx) + len(plan.tied)
        )
        ctx.save()
        ctx.emit("state")
    log.info(
        "zone %d: %d intersections, %d already tied, %d planned, %d skipped (plan %.0f ms)",
        z.zone,
        len(z.poses),
        len(z.done_idx),
        len(plan.tied),
        len(plan.skipped),
        plan_s * 1e3,
    )
    return plan, order_of, pos_of


# -- tying -----------------------------------------------------------------------------


def _tie_all(
    ctx: JobContext,
    z: _Zone,
    plan: TyingPlan,
    order_of: dict[int, int],
    pos_of: dict[int, F64],
) -> None:
    cell = ctx.cell
    ctx.check()
    ctx.machine.transition(JobState.TYING)
    times: dict[int, dict[str, float]] = {}
    for s in list(plan.segments):
        i = s.intersection
        if i is None:
            ctx.execute(s.trajectory)
            continue
        t = times.setdefault(i, {})
        if s.kind == "tie":
            _tie_one(ctx, z, order_of[i], pos_of[i], t)
            continue
        if s.kind == "approach":
            ctx.robot.tool_in_cage = True
        t0s = cell.now_s()
        ctx.execute(s.trajectory)
        t[f"{s.kind}_s"] = cell.now_s() - t0s
        if s.kind == "retract":
            ctx.robot.tool_in_cage = False
            # The tie was reported already: add its retract.
            _add_timing(ctx, z, order_of[i], t)


def _tie_one(ctx: JobContext, z: _Zone, order: int, pos: F64, timings: dict[str, float]) -> None:
    cell, rec, zone = ctx.cell, ctx.rec, z.zone
    ctx.check()
    q = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
    base_T_tcp = cell.robot.base_T_tcp(q)
    jord = z.jord.get(order, order)
    ctx.journal.tie_started(ctx.job_id, zone, jord, (pos[0], pos[1], pos[2]))
    t0 = cell.now_s()
    result = cell.tool.tie()
    timings["tie_s"] = cell.now_s() - t0
    timings["tool_cycle_s"] = result.cycle_time_s
    ir = IntersectionResult(
        zone=zone,
        order=order,
        base_T_tcp=base_T_tcp.tolist(),
        position_base_m=[float(v) for v in pos],
        tie=str(result.status.value),  # type: ignore[arg-type]
        message=result.message,
        timings_s=dict(timings),
    )
    outcome = TieOutcome(ir.base_T_tcp, ir.message, ir.timings_s)
    ctx.journal.tie_finished(ctx.job_id, zone, jord, ir.tie, outcome.to_json())
    with ctx.machine.lock:
        rec.results.intersections.append(ir)
        recount(rec)
        ctx.save()
        ctx.emit("intersection", intersection=ir)
    if result.status is not TieStatus.OK:
        cell.arm.stop()
        # A tie the e-stop aborted fails the job as `estop`, not as a tool fault.
        ctx.check()
        raise Aborted(JobState.FAILED, f"tool {result.status.value}: {result.message}")


def _add_timing(ctx: JobContext, z: _Zone, order: int, t: dict[str, float]) -> None:
    with ctx.machine.lock:
        for r in ctx.rec.results.intersections:
            if r.zone == z.zone and r.order == order and r.tie == "ok":
                r.timings_s = dict(t)
                outcome = TieOutcome(r.base_T_tcp, r.message, r.timings_s)
                jord = z.jord.get(order, order)
                ctx.journal.tie_finished(ctx.job_id, z.zone, jord, r.tie, outcome.to_json())
        ctx.save()


# -- results from the journal ----------------------------------------------------------


def recount(rec: JobRecord) -> None:
    done = sum(1 for r in rec.results.intersections if r.tie in ("ok", "unknown"))
    rec.progress = Progress(done=done, total=max(rec.progress.total, done))


def result_from_row(row: TieRow) -> IntersectionResult:
    """A per-intersection result from its journal row ("started": the tool may have fired)."""
    res = TieOutcome.from_json(row.result)
    started = row.status == "started"
    return IntersectionResult(
        zone=row.zone,
        order=row.order,
        base_T_tcp=res.base_T_tcp,
        position_base_m=[float(v) for v in row.position_base_m],
        tie="unknown" if started else row.status,  # type: ignore[arg-type]
        message="the service stopped during this tie: not tied again, inspect it"
        if started
        else res.message,
        timings_s=res.timings_s,
    )
