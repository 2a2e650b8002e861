"""The tie step: one zone through `perceiving`, `planning` and `tying`.

- perceiving: perceive from the survey pose; leave out crossings the image border cuts
  (`MIN_IN_IMAGE`); in a cage zone keep the crossings of the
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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.assembly import Cell
from cell.jobs.context import CAGE_FRONT_M, JobContext, Perceived
from cell.jobs.records import TieOutcome, ZonePose
from cell.jobs.registration import (
    REGISTER_TOL_M,
    SeamUnregistered,
    cage_heading,
    cage_T,
    carry,
    journal_orders,
    match_prior,
    predicted_pose,
    register,
    register_seam,
    select_in_cage,
    untied_in_bands,
)
from cell.jobs.states import Aborted
from cell.journal import Journal, TieRow
from cell.schemas import CageJobSpec, IntersectionResult, JobRecord, JobState, Progress
from drivers.interfaces import TieStatus
from motion.collision import CagePlane
from motion.plan import PlanOptions, TyingPlan, plan_tying
from motion.sequence import choose_s_variant
from motion.types import JointTrajectory
from perception.pipeline import PerceivedIntersection, PerceptionResult
from rebar_common.errors import CellError, JobError

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]

#: The straight line into a crossing starts this far in front of it (m): 4 cm in front of
#: the bars (CAGE_FRONT_M), where the jaws still clear them; everything farther out is a
#: transit, collision-checked against the bars' front.
LINE_STANDOFF_M = 0.06
#: Transits run at these fractions of the model's joint limits (velocity, acceleration,
#: jerk): the velocity kept under the arm's own limit by a margin, the accelerations and
#: jerks the model's planning limits, which are conservative already.
TRANSIT_SCALES = (0.9, 1.0, 1.0)


#: A crossing whose detection box lies less than this share inside the image is not
#: tied (nor journalled as seen): its centre is at or past the image border, where the
#: detector places it from the part in view, several centimetres inward (at an image
#: corner, between two rows). Crossings cut less than this keep their whole middle in view.
MIN_IN_IMAGE = 0.6


def in_image_fraction(box_xywh: Sequence[float], width_px: int, height_px: int) -> float:
    """The share of a detection box (x, y, w, h in pixels) inside a (height, width) image."""
    x, y, w, h = (float(v) for v in box_xywh)
    if w <= 0.0 or h <= 0.0:
        return 0.0
    iw = max(0.0, min(x + w, float(width_px)) - max(x, 0.0))
    ih = max(0.0, min(y + h, float(height_px)) - max(y, 0.0))
    return iw * ih / (w * h)


#: The tying plan's cage starts this far behind the crossings (m): the tool reaches into
#: the front layer to tie.
TIE_CAGE_BEHIND_M = 0.02


def cage_planes(point_m: F64, normal: F64) -> tuple[CagePlane, CagePlane]:
    """The planes a zone's tying plan is checked against, from a point on the layer's
    crossings and its normal (base frame): the lines' (behind the crossings, the tool
    reaches in) and the transits' (the bars' front, `CAGE_FRONT_M` in front)."""
    return (
        CagePlane(point_m - TIE_CAGE_BEHIND_M * normal, normal),
        CagePlane(point_m + CAGE_FRONT_M * normal, normal),
    )


def plan_options(cell: Cell) -> PlanOptions:
    """The cell's tying plans: the tool's own cycle as the tie, blended transits."""
    v, a, j = TRANSIT_SCALES
    return PlanOptions(
        standoff_m=LINE_STANDOFF_M,
        tie_dwell_s=cell.tool.nominal_cycle_s,
        transit_velocity_scale=v,
        transit_acceleration_scale=a,
        transit_jerk_scale=j,
        # Back to the survey pose the zone was seen from, blended out of the last retract:
        # the arm leaves the zone at speed instead of stopping there first.
        return_to_start=True,
        blend=True,
        cage_margin_m=cell.config.robot.arm_clearance_m,
    )


@dataclass
class ZoneOutcome:
    """What one zone's tie pass produced, kept for the demo's report."""

    zone: int
    perception: PerceptionResult | None
    plan: TyingPlan | None
    base_T_cam: F64 | None
    q_capture: F64 | None
    frame: Any = None
    #: CPU time of this zone's planning (s, the planning thread's own).
    plan_cpu_s: float = 0.0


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
    #: This capture's base pose in the job's cage frame (`registration`): tie rows are
    #: journalled in the cage frame.
    cage_T_base: F64 = field(default_factory=lambda: np.eye(4))

    def in_cage(self, p_base: F64) -> F64:
        return np.asarray(self.cage_T_base[:3, :3] @ p_base + self.cage_T_base[:3, 3])


#: Journal orders of the crossings other cells of a site tied (`adopt_prior`): far above
#: any perception order.
PRIOR_ORDER_BASE = 1_000_000


class TiedElsewhere(CellError):
    """A site zone's gate: the site's ledger holds this crossing tied or started by another
    zone job. It is reported skipped, not tied, and the zone goes on."""

    code = "tied_elsewhere"


def tie_zone(
    ctx: JobContext,
    zone: int,
    max_count: int | None,
    band_m: float | None,
    seam_side: float = 0.0,
    lateral_m: float = 0.0,
    prior_cage_m: Sequence[tuple[F64, str]] = (),
    fail_unreachable: bool = False,
) -> None:
    """Tie one zone (`band_m` None: everything in view, a `tie` job); `lateral_m` is the
    shift along the cage from one zone to the next (zone k's band is centred k times it
    along the cage frame's y). `prior_cage_m`: crossings another cell of the site tied or
    started here (position in this job's cage frame as predicted, status), never tied
    again (`adopt_prior`). `fail_unreachable`: a crossing the planner cannot tie fails
    the job before the zone's first tie (a cage job's `unreachable = "fail"`)."""
    z = _perceive(ctx, zone, band_m, seam_side, lateral_m)
    if prior_cage_m:
        adopt_prior(ctx, z, prior_cage_m)
    _match_journal(ctx, z, max_count)
    plan, order_of, pos_of = _plan(ctx, z, fail_unreachable)
    _tie_all(ctx, z, plan, order_of, pos_of)
    ctx.move_arm_to(ctx.q_survey, "survey")


# -- perceiving ------------------------------------------------------------------------


def _perceive(
    ctx: JobContext, zone: int, band_m: float | None, seam_side: float, lateral_m: float
) -> _Zone:
    ctx.check()
    ctx.machine.transition(JobState.PERCEIVING)
    seen = ctx.perceive()
    intr = seen.frame.intrinsics
    items = [
        i
        for i in seen.result.intersections
        if i.cam_T_obj is not None
        and in_image_fraction(i.detection.box_xywh, intr.width, intr.height) >= MIN_IN_IMAGE
    ]
    if not items:
        raise JobError(
            "perception: no intersections with a pose ("
            + "; ".join(seen.result.diagnostics or ["nothing detected"])
            + ")"
        )
    b_T_c = seen.base_T_cam
    poses: list[F64] = [b_T_c @ i.cam_T_obj for i in items if i.cam_T_obj is not None]
    n_b = (
        b_T_c[:3, :3] @ np.asarray(seen.result.plane.n, dtype=np.float64)
        if seen.result.plane is not None
        else None
    )
    c_T_b = _register(ctx, zone, [T[:3, 3] for T in poses], n_b, lateral_m)
    if band_m is not None:  # a cage zone: only its band along the cage
        others = [row for row in ctx.journal.ties(ctx.job_id) if row.zone != zone]
        keep, dropped = select_in_cage(
            list(carry([T[:3, 3] for T in poses], c_T_b)),
            zone * lateral_m,
            band_m,
            seam_side,
            others,
        )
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
    return _Zone(zone, seen, items, poses, cage_T_base=c_T_b)


def _register(
    ctx: JobContext, zone: int, seen_b: list[F64], normal_b: F64 | None, lateral_m: float
) -> F64:
    """Place this capture in the job's cage frame and journal it (`ZonePose`); returns
    cage_T_base. The first capture of a job defines the frame; every later one is
    predicted from the journalled zones and registered on the crossings it shares with
    them (`registration.register_seam`), never carried over by odometry (its origin is
    that of one process, or of one boot of the base controller)."""
    job_id = ctx.job_id
    pts = np.asarray(seen_b, dtype=np.float64).reshape(-1, 3)
    yaw, depth = cage_heading(normal_b, pts)
    try:
        poses = ZonePose.read_all(ctx.journal, job_id, zone + 1)
        if not poses and any(row.zone > 0 for row in ctx.journal.ties(job_id)):
            raise SeamUnregistered(
                "the journal has ties of this job's later zones but no registered zone "
                "poses (journalled before the cage frame): not resumed, inspect the cage"
            )
        pred, plane_x = predicted_pose(zone, poses, lateral_m, yaw, depth)
        if pred is None:  # the job's first capture: it defines the cage frame
            pose, shift, shared = (0.0, 0.0, yaw), np.zeros(3), 0
        else:
            before = np.array([q for p in poses.values() for q in p.seen_m]).reshape(-1, 3)
            now = carry(pts, cage_T(pred))
            shift = register_seam(now, before)
            gaps = np.linalg.norm((now + shift)[:, None] - before[None], axis=2)
            shared = int(np.sum(gaps.min(axis=1) <= REGISTER_TOL_M))
            pose = (pred[0] + float(shift[0]), pred[1] + float(shift[1]), pred[2])
    except SeamUnregistered as err:
        raise Aborted(JobState.FAILED, f"{err.code}: zone {zone}: {err}") from None
    c_T_b = cage_T(pose)
    ZonePose(
        pose,
        plane_x,
        [[float(v) for v in q] for q in carry(pts, c_T_b)],
        (float(shift[0]), float(shift[1]), float(shift[2])),
        shared,
    ).write(ctx.journal, job_id, zone)
    log.info(
        "job %s zone %d: at %s in the cage frame (registration shift %s m on %d crossings)",
        job_id,
        zone,
        np.round(pose, 4).tolist(),
        np.round(shift, 4).tolist(),
        shared,
    )
    return c_T_b


def _match_journal(ctx: JobContext, z: _Zone, max_count: int | None) -> None:
    """Resume: intersections already tied (or started: the tool may have fired) are
    matched by position and never tied again."""
    z.prior = ctx.journal.ties(ctx.job_id, z.zone)
    z.done_idx = match_prior([z.in_cage(T[:3, 3]) for T in z.poses], z.prior)
    z.todo = [k for k in range(len(z.poses)) if k not in z.done_idx]
    if max_count is not None:
        n_before = sum(1 for row in z.prior if row.status in ("ok", "started"))
        z.todo = z.todo[: max(0, max_count - max(n_before, len(z.done_idx)))]
    rec = ctx.rec
    with ctx.machine.lock:
        # This zone's results are rebuilt from the journal (a resumed job re-perceives).
        rec.results.intersections = [r for r in rec.results.intersections if r.zone != z.zone]
        b_T_c = np.asarray(np.linalg.inv(z.cage_T_base), dtype=np.float64)
        for row in z.done_idx.values():
            rec.results.intersections.append(result_from_row(row, b_T_c))
        recount(rec)
        ctx.save()


def adopt_prior(ctx: JobContext, z: _Zone, prior_cage_m: Sequence[tuple[F64, str]]) -> None:
    """Journal what other cells tied or started in this zone as this zone's own rows, so
    that the resume path (`_match_journal`) leaves them out, now and after any restart.

    Their positions come from another robot's docking and odometry: registered onto this
    capture's crossings first (`register_seam`; the median offset of the pairs where too
    few are shared to register, none where none pair up). Done once per job."""
    rows = ctx.journal.ties(ctx.job_id, z.zone)
    if any(row.order >= PRIOR_ORDER_BASE for row in rows):
        return
    before = np.asarray([p for p, _ in prior_cage_m], dtype=np.float64).reshape(-1, 3)
    now = np.asarray([z.in_cage(T[:3, 3]) for T in z.poses], dtype=np.float64).reshape(-1, 3)
    try:
        shift = register_seam(now, before)  # now + shift lies on before
    except SeamUnregistered:
        shift = -register(now, before)  # register: now - before
    for k, (p, status) in enumerate(prior_cage_m):
        q = np.asarray(p, dtype=np.float64) - shift
        order = PRIOR_ORDER_BASE + k
        ctx.journal.tie_started(ctx.job_id, z.zone, order, (q[0], q[1], q[2]))
        if status != "started":
            note = TieOutcome(None, "tied by another cell of the site", {}).to_json()
            ctx.journal.tie_finished(ctx.job_id, z.zone, order, status, note)
    log.info(
        "job %s zone %d: %d crossings tied or started by other cells (registered by %s m)",
        ctx.job_id,
        z.zone,
        len(prior_cage_m),
        np.round(shift, 4).tolist(),
    )


# -- planning --------------------------------------------------------------------------


def _plan(
    ctx: JobContext, z: _Zone, fail_unreachable: bool = False
) -> tuple[TyingPlan, dict[int, int], dict[int, F64]]:
    cell, rec, result, b_T_c = ctx.cell, ctx.rec, z.seen.result, z.seen.base_T_cam
    ctx.check()
    ctx.machine.transition(JobState.PLANNING)
    n_b = b_T_c[:3, :3] @ np.asarray(result.plane.n) if result.plane is not None else None
    cage_plane = None
    if n_b is not None and z.poses:
        p0 = np.mean([T[:3, 3] for T in z.poses], axis=0)
        # The moves around the tying plan keep clear of the bars' front.
        cage_plane, ctx.robot.cage_front = cage_planes(p0, n_b)
    q_start = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
    t0 = time.perf_counter()
    c0 = time.thread_time()
    opts = plan_options(cell)
    # The S variant (row- or column-wise, from which corner) the arm ties quickest.
    variant = choose_s_variant(
        cell.robot,
        [z.poses[k] for k in z.todo],
        q_start,
        opts.transit_limits(cell.robot.limits),
        ik=cell.ik,
        standoff_m=opts.standoff_m,
        rng=np.random.default_rng(z.zone),
    )
    z.todo = [z.todo[k] for k in variant.order]
    plan = plan_tying(
        cell.robot,
        [z.poses[k] for k in z.todo],
        q_start,
        cage=cage_plane,
        transit_cage=ctx.robot.cage_front,
        options=opts,
        ik=cell.ik,
        # One checker for the plans and the survey moves (plan_tying places its cage).
        checker=ctx.collision_checker(),
        rng=np.random.default_rng(z.zone),
    )
    plan_s = time.perf_counter() - t0
    plan_cpu_s = time.thread_time() - c0
    if ctx.on_zone is not None:
        ctx.on_zone(
            ctx.job_id,
            ZoneOutcome(z.zone, result, plan, b_T_c, z.seen.q_rad, z.seen.frame, plan_cpu_s),
        )
    order_of = {j: z.items[k].order for j, k in enumerate(z.todo)}
    z.jord = journal_orders(list(order_of.values()), {row.order for row in z.prior})
    pos_of = {j: z.poses[k][:3, 3] for j, k in enumerate(z.todo)}
    if fail_unreachable:
        _fail_if_out_of_reach(z.zone, plan, pos_of)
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
        "zone %d: %d intersections, %d already tied, %d planned, %d skipped, S variant %s, "
        "%d blend fallback(s) (plan %.0f ms)",
        z.zone,
        len(z.poses),
        len(z.done_idx),
        len(plan.tied),
        len(plan.skipped),
        variant.name,
        plan.blend_fallbacks,
        plan_s * 1e3,
    )
    return plan, order_of, pos_of


def _fail_if_out_of_reach(zone: int, plan: TyingPlan, pos_of: dict[int, F64]) -> None:
    """Stop before the zone's first tie when the planner cannot tie some crossing of its
    band: the site cannot be worked from this stand, and the reason says what is out of
    reach, where and why."""
    if not plan.skipped:
        return
    pts = np.array([pos_of[s.intersection] for s in plan.skipped])
    total = len(plan.skipped) + len(plan.tied)
    kinds: dict[str, int] = {}
    for s in plan.skipped:
        kind = s.reason.split(":")[0].split("[")[0].strip() or "planner"
        kinds[kind] = kinds.get(kind, 0) + 1
    raise Aborted(
        JobState.FAILED,
        f"out_of_reach: zone {zone}: {len(plan.skipped)} of {total} crossings in view cannot "
        f"be tied from the docked base ("
        + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
        + f"; base frame x {pts[:, 0].min():.2f}..{pts[:, 0].max():.2f} m, "
        f"z {pts[:, 2].min():.2f}..{pts[:, 2].max():.2f} m; first: {plan.skipped[0].reason}); "
        "nothing tied in this zone",
    )


# -- tying -----------------------------------------------------------------------------


def _tie_all(
    ctx: JobContext,
    z: _Zone,
    plan: TyingPlan,
    order_of: dict[int, int],
    pos_of: dict[int, F64],
) -> None:
    """Stream the plan one move at a time: each move (retract, transit, approach, joined
    at speed) is one trajectory from rest at one tie to rest at the next, so the arm never
    waits between two streamed pieces while moving. A move's sim time is shared out over
    its segments by their planned durations (the phase timings of each tie)."""
    cell = ctx.cell
    ctx.check()
    ctx.machine.transition(JobState.TYING)
    times: dict[int, dict[str, float]] = {}
    for move in plan.moves():
        first = move[0]
        if first.kind == "tie":
            i = first.intersection
            if i is not None:
                _tie_one(ctx, z, order_of[i], pos_of[i], times.setdefault(i, {}))
            continue
        if any(s.kind == "approach" for s in move):
            ctx.robot.tool_in_cage = True
        traj = (
            first.trajectory
            if len(move) == 1
            else JointTrajectory.concatenate(
                [s.trajectory for s in move], "+".join(s.trajectory.label for s in move)
            )
        )
        t0s = cell.now_s()
        ctx.execute(traj)
        took_s = cell.now_s() - t0s
        planned_s = sum(s.duration_s for s in move)
        for s in move:
            if s.intersection is None:
                continue
            t = times.setdefault(s.intersection, {})
            share = took_s * s.duration_s / planned_s if planned_s > 0 else 0.0
            t[f"{s.kind}_s"] = t.get(f"{s.kind}_s", 0.0) + share
        if move[-1].kind == "retract":
            ctx.robot.tool_in_cage = False
        for s in move:
            if s.kind == "retract" and s.intersection is not None:
                # The tie was reported already: add its retract.
                _add_timing(ctx, z, order_of[s.intersection], times[s.intersection])


def _tie_one(ctx: JobContext, z: _Zone, order: int, pos: F64, timings: dict[str, float]) -> None:
    cell, rec, zone = ctx.cell, ctx.rec, z.zone
    # Read before the last check: an e-stop during the journal write below still stops the
    # trigger (the tool refuses a tie after a stop since this generation).
    generation = cell.tool.stop_generation
    ctx.check()
    q = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
    base_T_tcp = cell.robot.base_T_tcp(q)
    jord = z.jord.get(order, order)
    # Journalled in the cage frame: what every zone, after any restart, matches against.
    pc = z.in_cage(pos)
    if ctx.tie_gate is not None:  # a site zone: the lease, then the site's ledger
        try:
            ctx.tie_gate(jord, pc)
        except TiedElsewhere as err:
            ir = IntersectionResult(
                zone=zone,
                order=order,
                position_base_m=[float(v) for v in pos],
                tie="skipped",
                message=f"tied_elsewhere: {err}",
            )
            with ctx.machine.lock:
                rec.results.intersections.append(ir)
                ctx.save()
                ctx.emit("intersection", intersection=ir)
            return
    ctx.journal.tie_started(ctx.job_id, zone, jord, (pc[0], pc[1], pc[2]))
    t0 = cell.now_s()
    result = cell.tool.tie(stop_generation=generation)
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
    if ctx.tie_done is not None:
        ctx.tie_done(jord, pc, ir.tie)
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


def result_from_row(row: TieRow, base_T_cage: F64 | None = None) -> IntersectionResult:
    """A per-intersection result from its journal row ("started": the tool may have fired);
    the row's position (cage frame) is given in the base frame `base_T_cage`."""
    res = TieOutcome.from_json(row.result)
    p = np.asarray(row.position_m, dtype=np.float64)
    if base_T_cage is not None:
        p = base_T_cage[:3, :3] @ p + base_T_cage[:3, 3]
    started = row.status == "started"
    return IntersectionResult(
        zone=row.zone,
        order=row.order,
        base_T_tcp=res.base_T_tcp,
        position_base_m=[float(v) for v in p],
        tie="unknown" if started else row.status,  # type: ignore[arg-type]
        message="the service stopped during this tie: not tied again, inspect it"
        if started
        else res.message,
        timings_s=res.timings_s,
    )


def results_from_rows(
    journal: Journal, job_id: str, rows: list[TieRow]
) -> list[IntersectionResult]:
    """Results of journalled tie rows, their positions in the base frame of their zone's
    last registered capture (`ZonePose`; the cage frame where a zone has none)."""
    out: list[IntersectionResult] = []
    poses: dict[int, ZonePose | None] = {}
    for row in rows:
        if row.zone not in poses:
            poses[row.zone] = ZonePose.read(journal, job_id, row.zone)
        pose = poses[row.zone]
        b_T_c = None if pose is None else np.asarray(np.linalg.inv(cage_T(pose.pose)), np.float64)
        out.append(result_from_row(row, b_T_c))
    return out


def check_cage_tied(ctx: JobContext, spec: CageJobSpec) -> None:
    """After the last zone: fail the job when a crossing some capture saw inside a zone's
    band was neither tied (or started) by any zone nor reported skipped, so a seam that
    went wrong is never silently `done`. Jobs capped by `max_count` leave crossings out on
    purpose and are not checked."""
    if spec.max_count is not None:
        return
    sign = -1.0 if spec.direction == "right" else 1.0
    poses = ZonePose.read_all(ctx.journal, ctx.job_id, spec.zones)
    skipped: list[F64] = []
    with ctx.machine.lock:
        for r in ctx.rec.results.intersections:
            if r.tie == "skipped" and r.zone in poses:
                p = np.asarray(r.position_base_m, dtype=np.float64)
                skipped.append(carry(p, cage_T(poses[r.zone].pose))[0])
    width = float(spec.zone_width_m or 0.0)  # the runner sets it before the first zone
    centres = [sign * width * k for k in range(spec.zones)]
    untied = untied_in_bands(poses, centres, width, ctx.journal.ties(ctx.job_id), skipped)
    if untied:
        what = "; ".join(
            f"zone {k}: {len(ps)} at y " + ", ".join(f"{float(p[1]):+.3f}" for p in ps) + " m"
            for k, ps in sorted(untied.items())
        )
        raise Aborted(
            JobState.FAILED,
            f"zone_untied: crossings seen in a zone's band were neither tied nor skipped "
            f"(cage frame): {what}",
        )
